"""Rejected uploads: the right status and problem+json, and nothing left behind (no row, no blob)."""

from __future__ import annotations

import gzip
import io
import zipfile

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from tests.api.helpers import canonical_csv, counts

# 10 Hz rows t = 0.0 .. 1.0 (lines 2-12), then line 13 jumps back 0.8 s: far beyond jitter, not repairable
BACKWARDS = (
    "t_s,speed_kmh\n" + "".join(f"{i / 10:.1f},10\n" for i in range(11)) + "0.2,10\n1.1,10\n"
).encode()
NOTHING = {"trips": 0, "jobs": 0, "blobs": 0, "traces": 0}


def _post(client, tenant, name: str, data: bytes, **kw):
    return client.post("/api/v1/trips", files={"file": (name, data)}, headers=tenant.auth("vehicle"), **kw)


def _assert_problem(r, status: int, code: str) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert body["status"] == status
    assert body["code"] == code
    assert body["type"] == f"urn:ecoleaf:problem:{code}"
    assert body["title"] and body["detail"]
    assert body["instance"] == "/api/v1/trips"
    return body


@pytest.mark.parametrize(
    ("name", "data", "status", "code", "location"),
    [
        ("trip.bin", b"\x00\x01\x02 not a log", 415, "unknown-format", None),
        ("trip.csv", b"t_s,speed_kmh\n0,10\n0.1,-5\n0.2,12\n", 422, "negative-speed", "trip.csv line 3"),
        ("trip.csv", b"t_s,speed_kmh\n0,10\n0.1,500\n", 422, "speed-out-of-range", "trip.csv line 3"),
        # an rpm out of range only degrades the trip (tests/ingest); no vehicle speed at all rejects it
        ("trip.csv", b"t_s,rpm\n0,800\n0.1,900\n", 422, "no-speed", None),
        ("trip.csv", b"t_s,speed_kmh\n0,nan\n0.1,nan\n", 422, "all-nan", None),
        ("trip.csv", BACKWARDS, 422, "non-monotonic-time", "trip.csv line 13"),
    ],
    ids=[
        "unknown-format",
        "negative-speed",
        "speed-too-high",
        "no-speed",
        "nan-everywhere",
        "time-backwards",
    ],
)
def test_rejected_content(
    client, tenant, settings, session_factory, name, data, status, code, location
) -> None:
    body = _assert_problem(_post(client, tenant, name, data), status, code)
    assert body["filename"] == name
    if location is not None:
        assert body["location"] == location
    assert counts(session_factory, settings.data_dir) == NOTHING


def test_can_log_without_obd_responses(client, tenant, settings, session_factory) -> None:
    log = b"".join(b"(1600000000.%06d) can0 123#0102030405060708\n" % i for i in range(50))
    body = _assert_problem(_post(client, tenant, "drive.log", log), 422, body_code := "no-obd-responses")
    assert body["code"] == body_code
    assert counts(session_factory, settings.data_dir) == NOTHING


@pytest.fixture
def small_client(settings):
    limited = settings.model_copy(update={"max_upload_bytes": 20_000, "max_inflated_bytes": 50_000})
    with TestClient(create_app(limited)) as test_client:
        yield test_client


def test_upload_over_the_size_limit(small_client, tenant, settings, session_factory) -> None:
    body = _assert_problem(
        _post(small_client, tenant, "big.csv", canonical_csv(n=3000)), 413, "payload-too-large"
    )
    assert body["limit_bytes"] == 20_000
    raw = small_client.post(
        "/api/v1/trips?filename=big.csv", content=canonical_csv(n=3000), headers=tenant.auth("vehicle")
    )
    _assert_problem(raw, 413, "payload-too-large")
    assert counts(session_factory, settings.data_dir) == NOTHING


def test_unauthenticated_upload_is_refused_before_the_body_is_read(small_client, settings, session_factory):
    """Authentication comes first: an over-limit body from an unknown caller gets 401, not 413."""
    big = canonical_csv(n=3000)
    for headers in ({}, {"Authorization": "Bearer not-a-token"}):
        r = small_client.post("/api/v1/trips", files={"file": ("big.csv", big)}, headers=headers)
        assert r.status_code == 401, r.text
        assert r.headers["content-type"] == "application/problem+json"
    assert counts(session_factory, settings.data_dir) == NOTHING


def _zip(data: bytes) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("bomb.csv", data)
    return buffer.getvalue()


@pytest.mark.parametrize("how", ["gz-file", "content-encoding", "zip-file"])
def test_compressed_upload_inflating_past_the_limit(
    small_client, tenant, settings, session_factory, how
) -> None:
    inflated = b"t_s,speed_kmh\n" + b"0" * 5_000_000  # 5 MB of zeros compress to a few kB
    packed = _zip(inflated) if how == "zip-file" else gzip.compress(inflated)
    assert len(packed) < 20_000
    if how == "content-encoding":
        r = small_client.post(
            "/api/v1/trips?filename=bomb.csv",
            content=packed,
            headers={**tenant.auth("vehicle"), "Content-Encoding": "gzip"},
        )
    else:
        r = _post(small_client, tenant, "bomb.csv.gz" if how == "gz-file" else "bomb.zip", packed)
    body = _assert_problem(r, 413, "payload-too-large")
    assert body["limit_bytes"] == 50_000
    assert counts(session_factory, settings.data_dir) == NOTHING


def test_corrupt_gzip(client, tenant, settings, session_factory) -> None:
    packed = gzip.compress(canonical_csv())[:-20]
    _assert_problem(_post(client, tenant, "trip.csv.gz", packed), 422, "bad-compression")
    assert counts(session_factory, settings.data_dir) == NOTHING


@pytest.mark.parametrize(
    ("kwargs", "code"),
    [
        ({"files": {"other": ("a.csv", b"t_s,speed_kmh\n0,1\n")}}, "missing-file"),
        ({"files": {"file": ("a.csv", b"")}}, "empty-file"),
        ({"content": b"t_s,speed_kmh\n0,1\n"}, "missing-filename"),
        (
            {"files": {"file": ("a.csv", canonical_csv())}, "data": {"started_at": "2026-03-06T07:00:00"}},
            "validation-error",
        ),
        ({"files": {"file": ("a.csv", canonical_csv())}, "data": {"driver_id": "abc"}}, "validation-error"),
        # schemathesis: an id beyond PostgreSQL's integer was a 500 (integer out of range)
        (
            {"files": {"file": ("a.csv", canonical_csv())}, "data": {"driver_id": str(2**31)}},
            "validation-error",
        ),
        (
            {"files": {"file": ("a.csv", canonical_csv())}, "data": {"vehicle_id": str(-(2**70))}},
            "validation-error",
        ),
    ],
    ids=[
        "no-file-field",
        "empty",
        "raw-without-filename",
        "naive-started-at",
        "bad-driver-id",
        "driver-id-out-of-range",
        "vehicle-id-out-of-range",
    ],
)
def test_malformed_requests(client, tenant, settings, session_factory, kwargs, code) -> None:
    r = client.post("/api/v1/trips", headers=tenant.auth("vehicle"), **kwargs)
    _assert_problem(r, 422, code)
    assert counts(session_factory, settings.data_dir) == NOTHING


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("GET", f"/api/v1/trips/{2**31}"),
        ("GET", f"/api/v1/vehicles/{-(2**63) - 1}/pems"),
        ("GET", "/api/v1/drivers/0"),
        ("DELETE", f"/api/v1/column-mappings/{2**80}"),
        ("POST", f"/api/v1/eco-library/{2**31}/retire"),
        ("GET", f"/api/v1/trips?vehicle_id={2**40}"),
        ("GET", f"/api/v1/fleet/overview?driver_id={2**31}"),
        ("GET", f"/api/v1/eco-library?offset={2**98}"),
        ("GET", f"/api/v1/vehicles?offset={2**63}"),
    ],
)
def test_ids_and_offsets_outside_the_database_integers(client, tenant, method, path) -> None:
    """Found by schemathesis: an id or offset PostgreSQL cannot hold (integer out of range; SQLite: beyond 64
    bits) was a 500. It is refused before the database, as a malformed request, and the limit is in the schema."""
    r = client.request(method, path, headers=tenant.auth("manager"))
    assert r.status_code == 422, r.text
    assert r.headers["content-type"] == "application/problem+json"
    assert r.json()["code"] == "validation-error"
