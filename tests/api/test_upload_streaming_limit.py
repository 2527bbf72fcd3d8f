"""Chunked multipart uploads (no Content-Length): the body limit holds while the body streams in.

Starlette's TestClient reads a generator body whole before handing it to the app (one ASGI message),
so the early stop is measured through httpx's ASGITransport, which pulls the request body chunk by
chunk from an async generator only as the app asks for it; it runs on the TestClient's event loop
after the TestClient ran the app's lifespan.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Iterator

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from app.api.uploads import MULTIPART_OVERHEAD
from app.main import create_app
from app.models import Trip
from tests.api.helpers import canonical_csv, counts

LIMIT_BYTES = 20_000
CHUNK_BYTES = 4096
BOUNDARY = "ecoleaf-test-boundary"
NOTHING = {"trips": 0, "jobs": 0, "blobs": 0, "traces": 0}


def multipart_body(filename: str, data: bytes, fields: dict[str, str] | None = None) -> bytes:
    """A multipart/form-data body with ``data`` in the field ``file`` (and text ``fields`` before it)."""
    parts = [
        f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode()
        for name, value in (fields or {}).items()
    ]
    parts.append(
        f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="file"; filename="{filename}"\r\n'
        "Content-Type: text/csv\r\n\r\n".encode()
        + data
        + b"\r\n"
    )
    parts.append(f"--{BOUNDARY}--\r\n".encode())
    return b"".join(parts)


def _chunks(body: bytes) -> Iterator[bytes]:
    for start in range(0, len(body), CHUNK_BYTES):
        yield body[start : start + CHUNK_BYTES]


def _headers(tenant) -> dict[str, str]:
    return {**tenant.auth("vehicle"), "Content-Type": f"multipart/form-data; boundary={BOUNDARY}"}


@pytest.fixture
def small_client(settings) -> Iterator[TestClient]:
    limited = settings.model_copy(update={"max_upload_bytes": LIMIT_BYTES})
    with TestClient(create_app(limited)) as test_client:
        yield test_client


def _assert_too_large(r: httpx.Response) -> None:
    assert r.status_code == 413, r.text
    assert r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert (body["status"], body["code"], body["limit_bytes"]) == (413, "payload-too-large", LIMIT_BYTES)
    assert body["detail"] == f"The upload exceeds the limit of {LIMIT_BYTES} bytes."


class CountingBody:
    """An async body that records how many bytes the app pulled from it."""

    def __init__(self, body: bytes) -> None:
        self.body = body
        self.sent_bytes = 0
        self.finished = False

    async def __aiter__(self) -> AsyncIterator[bytes]:
        for chunk in _chunks(self.body):
            self.sent_bytes += len(chunk)
            yield chunk
        self.finished = True


def _post_streamed(client: TestClient, tenant, body: CountingBody) -> httpx.Response:
    """POST ``body`` chunked (no Content-Length) to the app behind ``client``, pulled lazily."""

    async def post() -> httpx.Response:
        transport = httpx.ASGITransport(app=client.app)
        async with httpx.AsyncClient(transport=transport, base_url="http://testserver") as http:
            request = http.build_request("POST", "/api/v1/trips", content=body, headers=_headers(tenant))
            assert "content-length" not in request.headers
            assert request.headers["transfer-encoding"] == "chunked"
            response = await http.send(request)
            await response.aread()
            return response

    return client.portal.call(post)


def test_chunked_multipart_over_the_limit_stops_reading_early(
    small_client, tenant, settings, session_factory
) -> None:
    body = CountingBody(multipart_body("big.csv", canonical_csv(n=60_000)))
    assert len(body.body) > 10 * (LIMIT_BYTES + MULTIPART_OVERHEAD)
    r = _post_streamed(small_client, tenant, body)
    _assert_too_large(r)
    # the app stopped at the first chunk past limit + overhead: the rest of the body was never pulled
    assert not body.finished
    assert (
        LIMIT_BYTES + MULTIPART_OVERHEAD < body.sent_bytes <= LIMIT_BYTES + MULTIPART_OVERHEAD + CHUNK_BYTES
    )
    assert counts(session_factory, settings.data_dir) == NOTHING


def test_chunked_multipart_over_the_limit_through_the_test_client(
    small_client, tenant, settings, session_factory
) -> None:
    # The TestClient hands the generator's bytes over as one ASGI message: refused as a whole.
    body = multipart_body("big.csv", canonical_csv(n=60_000))
    r = small_client.post("/api/v1/trips", content=_chunks(body), headers=_headers(tenant))
    assert "content-length" not in r.request.headers
    _assert_too_large(r)
    assert counts(session_factory, settings.data_dir) == NOTHING


def test_chunked_multipart_file_over_the_limit_within_the_overhead(
    small_client, tenant, settings, session_factory
) -> None:
    # body under limit + overhead, but the file itself over the limit: the per-file check answers
    data = canonical_csv(n=1500)
    assert LIMIT_BYTES < len(data) < LIMIT_BYTES + MULTIPART_OVERHEAD - 1000
    body = CountingBody(multipart_body("big.csv", data))
    _assert_too_large(_post_streamed(small_client, tenant, body))
    assert body.finished
    assert counts(session_factory, settings.data_dir) == NOTHING


def test_chunked_multipart_under_the_limit_is_accepted(
    small_client, tenant, settings, session_factory
) -> None:
    data = canonical_csv(n=600, seed=5)
    assert len(data) < LIMIT_BYTES
    body = CountingBody(multipart_body("trip.csv", data, {"driver_id": str(tenant.driver_id)}))
    r = _post_streamed(small_client, tenant, body)
    assert r.status_code == 202, r.text
    assert body.finished and body.sent_bytes == len(body.body)
    assert counts(session_factory, settings.data_dir) == {"trips": 1, "jobs": 1, "blobs": 1, "traces": 1}
    with session_factory() as session:
        trip = session.scalars(select(Trip)).one()
        assert (trip.id, trip.filename, trip.size_bytes) == (r.json()["id"], "trip.csv", len(data))
        assert (trip.vehicle_id, trip.driver_id) == (tenant.vehicle_id, tenant.driver_id)

    # the same bytes chunked through the TestClient: the same trip again (200), nothing new stored
    again = small_client.post(
        "/api/v1/trips", content=_chunks(multipart_body("trip.csv", data)), headers=_headers(tenant)
    )
    assert "content-length" not in again.request.headers
    assert (again.status_code, again.json()["id"]) == (200, trip.id)
    assert counts(session_factory, settings.data_dir) == {"trips": 1, "jobs": 1, "blobs": 1, "traces": 1}
