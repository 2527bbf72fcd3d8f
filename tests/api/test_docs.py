"""The API documentation works offline: every asset /docs needs is served by ecoleaf itself."""

from __future__ import annotations

import re


def test_docs_page_loads_only_local_assets(client) -> None:
    r = client.get("/docs")
    assert r.status_code == 200
    urls = re.findall(r"""(?:src|href)=["']([^"']+)["']""", r.text) + re.findall(r"url: ?'([^']+)'", r.text)
    assert urls, "no asset found in the docs page"
    assert all(u.startswith("/") for u in urls), urls
    for url in urls:
        asset = client.get(url)
        assert asset.status_code == 200, url
    assert "SwaggerUIBundle" in client.get("/static/swagger-ui/swagger-ui-bundle.js").text


def test_openapi_describes_every_schema_field(client) -> None:
    spec = client.get("/openapi.json").json()
    undocumented = [
        f"{name}.{field}"
        for name, schema in spec["components"]["schemas"].items()
        for field, prop in schema.get("properties", {}).items()
        if not prop.get("description")
    ]
    assert undocumented == []


def test_openapi_documents_every_error_as_problem_json(client) -> None:
    """Found by schemathesis: the schema promised application/json (and FastAPI's HTTPValidationError for 422)
    where the API answers application/problem+json; every operation also declares a problem+json default."""
    spec = client.get("/openapi.json").json()
    problem = {"application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}}
    operations = [op for item in spec["paths"].values() for op in item.values()]
    assert len(operations) > 40
    errors = [r for op in operations for status, r in op["responses"].items() if status[0] in "45"]
    assert len(errors) > 100 and all(r["content"] == problem for r in errors)
    assert all(op["responses"]["default"]["content"] == problem for op in operations)
    assert {"HTTPValidationError", "ValidationError"}.isdisjoint(spec["components"]["schemas"])
    assert {"type", "title", "status", "detail", "code"} <= set(
        spec["components"]["schemas"]["Problem"]["required"]
    )
    assert spec["paths"]["/api/v1/trips/{trip_id}"]["get"]["parameters"][0]["schema"] == {
        "type": "integer",
        "minimum": 1,
        "maximum": 2**31 - 1,
        "title": "Trip Id",
    }
