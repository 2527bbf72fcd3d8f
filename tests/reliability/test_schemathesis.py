"""Schemathesis over the OpenAPI schema of the app served for real on 127.0.0.1 (issue 14).

The schema is read from the running server's ``/openapi.json``. Every operation is called with cases that
schemathesis generates from it, once as a fleet's manager (a bearer token of a fleet with a scored trip, an
uploaded one, a PEMS validation, a column mapping, an eco-library entry and a fuel-model version) and once with
no credentials. Each answer must hold:

- no 5xx (``not_a_server_error``);
- the answer conforms to the schema where the schema declares its status: content type and body
  (``content_type_conformance``, ``response_schema_conformance``; each operation also declares a problem+json
  ``default``, so an undeclared status is checked against ``Problem``);
- every 4xx/5xx is ``application/problem+json`` with ``type``, ``title``, ``status`` (the answer's) and
  ``detail``.

The manager's cases run twice per operation: with generated path parameters (nearly always ids that do not exist)
and with the fleet's own ids, so that the 2xx answers are checked against their schema too. Generation is
derandomized (the same cases on every run) and bounded (``EXAMPLES``), and failing cases are not shrunk.

Not run: an allowed Server-Sent Events stream (``/api/v1/fleet/live``, ``/api/v1/vehicles/{id}/live`` as the
manager) never ends, so those two operations are run only without credentials, where they answer 401.
The database is PostgreSQL when reachable (its 32-bit ids and strict types find more), else SQLite.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given
from hypothesis import settings as hypothesis_settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import content_type_conformance, response_schema_conformance

from app.config import Settings
from app.db import make_engine, make_session_factory, migrate
from app.main import create_app
from tests.api.test_tenancy_matrix import populate
from tests.conftest import _postgres_url, empty_database_url, make_tenant
from tests.live_server import serve

pytestmark = pytest.mark.slow

#: generated cases per operation and run: the manager's with generated ids, with the fleet's ids, anonymous
EXAMPLES = {"generated": 12, "own-ids": 6, "anonymous": 3}
SSE = {"GET /api/v1/fleet/live", "GET /api/v1/vehicles/{vehicle_id}/live"}
CHECKS = [not_a_server_error, content_type_conformance, response_schema_conformance]
#: writes last, deletes at the very end: the fleet's own objects are still there for the reads
_ORDER = {"GET": 0, "PUT": 1, "POST": 1, "DELETE": 2}
#: which object each path parameter names, for the runs with the fleet's own ids
PARAM_OBJECT = {
    "trip_id": "trip",
    "vehicle_id": "vehicle",
    "driver_id": "driver",
    "validation_id": "pems",
    "mapping_id": "mapping",
    "entry_id": "entry",
    "version_id": "fuel_model",
}


@schemathesis.serializer("application/x-ndjson")
def _ndjson(_context, value) -> dict:
    """The stream's body: a string as its UTF-8 bytes (the schema says only ``string``)."""
    return {"data": value.encode() if isinstance(value, str) else value}


def _labels() -> list[str]:
    paths = create_app(Settings(_env_file=None)).openapi()["paths"]
    labels = [f"{method.upper()} {path}" for path, item in paths.items() for method in item]
    return sorted(labels, key=lambda label: _ORDER[label.split()[0]])


LABELS = _labels()


@dataclass(frozen=True)
class Served:
    url: str
    schema: schemathesis.BaseSchema
    token: str
    ids: dict[str, int]


@pytest.fixture(scope="module")
def served(tmp_path_factory, request) -> Iterator[Served]:
    backend = "postgresql" if _postgres_url() else "sqlite"
    database_url = empty_database_url(backend, tmp_path_factory.mktemp("schemathesis-db"), request)
    migrate(database_url)
    settings = Settings(
        _env_file=None,
        data_dir=tmp_path_factory.mktemp("schemathesis-var"),
        database_url=database_url,
        workers=0,
        rate_limit_per_minute=0,
        live_sweep_s=0,
    )
    engine = make_engine(database_url)
    factory = make_session_factory(engine)
    tenant = make_tenant(factory, "Schema Fleet")
    with serve(settings) as url, httpx.Client(base_url=url, timeout=30) as client:
        ids = populate(client, factory, tenant, day=datetime(2026, 3, 2, 8, tzinfo=UTC), ratio=1.2, tag="st")
        schema = schemathesis.openapi.from_url(f"{url}/openapi.json")
        yield Served(url, schema, tenant.tokens["manager"], ids)
    engine.dispose()


def assert_problem(response) -> None:
    """A 4xx/5xx answer is problem+json with type, title, status (the answer's own) and detail."""
    if response.status_code < 400:
        return
    media_type = response.headers.get("content-type", [""])[0].split(";")[0].strip()
    assert media_type == "application/problem+json", (response.status_code, media_type, response.text[:300])
    body = response.json()
    assert {"type", "title", "status", "detail"} <= body.keys(), body
    assert body["status"] == response.status_code, body
    assert all(isinstance(body[k], str) and body[k] for k in ("type", "title", "detail")), body


def run_cases(served: Served, label: str, run: str) -> int:
    """Call ``label`` with the run's generated cases; returns how many were sent."""
    method, path = label.split(" ", 1)
    operation = served.schema[path][method]
    path_parameters = None
    if run == "own-ids":
        path_parameters = {
            name: served.ids[PARAM_OBJECT[name]] for name in PARAM_OBJECT if f"{{{name}}}" in path
        }
    headers = {} if run == "anonymous" else {"Authorization": f"Bearer {served.token}"}
    sent = [0]

    @hypothesis_settings(
        max_examples=EXAMPLES[run],
        derandomize=True,
        database=None,
        deadline=None,
        phases=[Phase.explicit, Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(case=operation.as_strategy(path_parameters=path_parameters))
    def check(case) -> None:
        response = case.call(base_url=served.url, headers=headers, timeout=30)
        sent[0] += 1
        case.validate_response(response, checks=CHECKS, headers=headers)
        assert_problem(response)

    check()
    return sent[0]


def test_every_operation_is_run(served: Served) -> None:
    """The served schema has exactly the operations parametrized below (none forgotten, none stale)."""
    served_labels = {op.ok().label for op in served.schema.get_all_operations()}
    assert served_labels == set(LABELS)
    assert len(LABELS) > 40


@pytest.mark.parametrize("label", [label for label in LABELS if label not in SSE])
def test_manager(served: Served, label: str) -> None:
    assert run_cases(served, label, "generated") >= 1
    if "{" in label:
        assert run_cases(served, label, "own-ids") >= 1


@pytest.mark.parametrize("label", LABELS)
def test_anonymous(served: Served, label: str) -> None:
    assert run_cases(served, label, "anonymous") >= 1
