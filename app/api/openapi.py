"""The OpenAPI schema says what the error handler does: every 4xx/5xx answer is ``application/problem+json``.

FastAPI documents its own request-validation answer as ``application/json`` ``HTTPValidationError`` and the
``responses=`` of the routes as ``application/json`` too; app/api/errors.py answers all of them as problem+json
(``Problem``). :func:`install` rewrites the generated schema once: each declared 4xx/5xx response gets the one
problem+json content, and each operation a ``default`` response for the errors it does not list (500, 503, a 400
of a service). Found by schemathesis (tests/reliability/test_schemathesis.py).
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI

from app.api.errors import PROBLEM_MEDIA_TYPE
from app.schemas.common import Problem

PROBLEM_REF = "#/components/schemas/Problem"


def _document_problems(schema: dict[str, Any]) -> None:
    content = {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": PROBLEM_REF}}}
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    components.setdefault("Problem", Problem.model_json_schema(ref_template="#/components/schemas/{model}"))
    for name in ("HTTPValidationError", "ValidationError"):
        components.pop(name, None)
    for item in schema["paths"].values():
        for operation in item.values():
            responses = operation["responses"]
            for status, response in responses.items():
                if status.startswith(("4", "5")):
                    response["content"] = content
            if "422" in responses and responses["422"]["description"] == "Validation Error":
                responses["422"]["description"] = (
                    "The request is malformed (validation-error, the fields in errors)."
                )
            responses["default"] = {"description": "Any other error, as problem+json.", "content": content}


def install(app: FastAPI) -> None:
    """Serve the schema with its error answers documented as problem+json."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            _document_problems(generate())
        return app.openapi_schema

    app.openapi = openapi
