"""Operations (issue 14): health and readiness, request ids and structured access logs, Prometheus metrics, and
no secret (password, token, session cookie) in the logs or in an error body."""

from __future__ import annotations

import gc
import json
import logging
import re
import time

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import text

from app import main
from app.db import make_engine
from app.main import create_app
from app.observability import RedactTokens
from tests.api.helpers import canonical_csv
from tests.signin import PASSWORD, give_password, sign_in

pytestmark = pytest.mark.timeout(120)


def _metric(body: str, name: str, **labels) -> float:
    """The value of one sample of the exposition ``body`` (0 when absent)."""
    for line in body.splitlines():
        if line.startswith("#") or not line.startswith(name):
            continue
        sample, _, value = line.rpartition(" ")
        got = dict(re.findall(r'(\w+)="([^"]*)"', sample))
        if sample.split("{")[0] == name and got == {k: str(v) for k, v in labels.items()}:
            return float(value)
    return 0.0


def test_health_and_readiness(client, settings) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200, r.text
    assert r.json() == {
        "status": "ready",
        "checks": {"database": "ok", "migrations": "ok", "blobs": "ok", "traces": "ok"},
    }
    assert not any(p.name.startswith(".tmp-ready") for p in settings.blob_dir.iterdir())


def test_a_serving_process_freezes_its_start_up_objects(settings) -> None:
    """gc_freeze (the default outside the tests' fixture): the app's start-up ends with gc.freeze(), so the
    cyclic collector's full collections no longer scan the imported stack (a 225 ms pause each, measured)."""
    gc.unfreeze()
    try:
        with TestClient(create_app(settings.model_copy(update={"gc_freeze": True}))) as served:
            assert served.get("/healthz").status_code == 200
            frozen = gc.get_freeze_count()
            t0 = time.perf_counter()
            gc.collect()
            full_s = time.perf_counter() - t0
        assert frozen > 100_000  # the imported stack: numpy, pandas, SQLAlchemy, FastAPI, the app
        print(f"frozen {frozen:,} objects; a full collection then took {1000 * full_s:.1f} ms")
    finally:
        gc.unfreeze()


def test_a_serving_process_freezes_again_after_its_warm_up(settings, monkeypatch) -> None:
    """gc_freeze: at the request counts of REFREEZE_AFTER the process freezes what serving loaded since start-up
    (here at 3 and 5 requests; 20,000 lists made before each stand for the templates, caches and modules the
    first requests load), and at no other count; without gc_freeze never."""
    monkeypatch.setattr(main, "REFREEZE_AFTER", (3, 5))
    gc.unfreeze()
    try:
        with TestClient(create_app(settings.model_copy(update={"gc_freeze": True}))) as served:
            counts, kept = [], []
            for k in range(6):
                if k in (2, 4):
                    kept.append(
                        [[i] for i in range(20_000)]
                    )  # made while serving, alive after it (lists: tracked)
                assert served.get("/healthz").status_code == 200
                counts.append(gc.get_freeze_count())
        # a frozen object freed since (its last reference gone) leaves the count: between freezes it only falls
        assert counts[1] <= counts[0], counts  # the start-up's freeze only
        assert counts[2] - counts[1] >= 20_000, counts  # the third request froze what was loaded before it
        assert counts[3] <= counts[2], counts
        assert counts[4] - counts[3] >= 20_000, counts  # and the fifth
        assert counts[5] <= counts[4], counts
        assert [len(k) for k in kept] == [20_000, 20_000]
        gc.unfreeze()
        with TestClient(create_app(settings.model_copy(update={"gc_freeze": False}))) as plain:
            for _ in range(6):
                assert plain.get("/healthz").status_code == 200
            assert gc.get_freeze_count() == 0
    finally:
        gc.unfreeze()


def test_not_ready_when_the_schema_is_behind(client, settings) -> None:
    engine = make_engine(settings.sqlalchemy_url)
    try:
        with engine.begin() as conn:
            (head,) = conn.execute(text("SELECT version_num FROM alembic_version")).one()
            conn.execute(text("UPDATE alembic_version SET version_num = 'older'"))
        r = client.get("/readyz")
        assert r.status_code == 503 and r.headers["content-type"] == "application/problem+json"
        body = r.json()
        assert body["code"] == "not-ready" and body["checks"]["database"] == "ok"
        assert body["checks"]["migrations"].startswith("at ['older'], head is")
        assert head in body["checks"]["migrations"]
    finally:
        with engine.begin() as conn:
            conn.execute(text("UPDATE alembic_version SET version_num = :v"), {"v": head})
        engine.dispose()
    assert client.get("/readyz").status_code == 200


def test_not_ready_when_the_blob_path_is_a_file(client, settings) -> None:
    """A regular file where the blob folder should be (unwritable even for root)."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    if settings.blob_dir.exists():
        settings.blob_dir.rmdir()
    settings.blob_dir.write_bytes(b"not a folder")
    r = client.get("/readyz")
    assert r.status_code == 503
    assert r.json()["checks"]["blobs"].startswith("not writable") and r.json()["checks"]["database"] == "ok"


def test_not_ready_when_the_database_is_away(settings, tmp_path) -> None:
    gone = settings.model_copy(
        update={"database_url": "postgresql+psycopg://nobody@127.0.0.1:9/none?connect_timeout=1"}
    )
    with TestClient(create_app(gone)) as client:
        r = client.get("/readyz")
    assert r.status_code == 503
    assert r.json()["checks"]["database"].startswith("unreachable")


def test_request_id_in_and_out_and_in_the_access_log(client, tenant, caplog) -> None:
    caplog.set_level(logging.INFO, logger="ecoleaf.access")
    r = client.get("/api/v1/me", headers={**tenant.auth("viewer"), "X-Request-ID": "abc-123.x"})
    assert r.headers["x-request-id"] == "abc-123.x"
    generated = client.get("/api/v1/me", headers=tenant.auth("viewer")).headers["x-request-id"]
    assert re.fullmatch(r"[0-9a-f]{32}", generated)
    hostile = client.get("/healthz", headers={"X-Request-ID": "x" * 500}).headers["x-request-id"]
    assert hostile != "x" * 500 and re.fullmatch(r"[0-9a-f]{32}", hostile)  # a new id, not the client's junk
    lines = [json.loads(rec.getMessage()) for rec in caplog.records if rec.name == "ecoleaf.access"]
    first = next(line for line in lines if line["request_id"] == "abc-123.x")
    assert first["method"] == "GET" and first["path"] == "/api/v1/me" and first["status"] == 200
    assert first["duration_ms"] >= 0
    # the app's time to the response's start, as a browser's developer tools show it: no more than the whole
    timing = re.fullmatch(r"app;dur=(\d+\.\d)", r.headers["server-timing"])
    assert timing and 0 <= float(timing[1]) <= first["duration_ms"] + 0.1
    assert any(line["request_id"] == generated for line in lines)
    assert all(rec.request_id is None for rec in caplog.records if rec.name != "ecoleaf.access")


def test_metrics_count_uploads_jobs_and_stream(client, tenant) -> None:
    before = client.get("/metrics").text
    ok = client.post(
        "/api/v1/trips", files={"file": ("t.csv", canonical_csv(seed=3))}, headers=tenant.auth("vehicle")
    )
    assert ok.status_code == 202
    bad = client.post(
        "/api/v1/trips",
        files={"file": ("t.csv", b"t_s,speed_kmh\n0,10\n0.1,-5\n")},
        headers=tenant.auth("vehicle"),
    )
    assert bad.json()["code"] == "negative-speed"
    body = "\n".join(
        ['{"feeder": "f", "session": 1}']
        + [json.dumps({"seq": k, "t": 1.7e9 + 0.1 * k, "speed_mps": 5.0, "rpm": 1200.0}) for k in range(1, 8)]
    )
    assert client.post("/api/v1/stream", content=body, headers=tenant.auth("vehicle")).status_code == 200
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    after = r.text
    for labels, delta in ((("accepted", "ok"), 1), (("rejected", "negative-speed"), 1)):
        outcome, reason = labels
        grown = _metric(after, "ecoleaf_uploads_total", outcome=outcome, reason=reason) - _metric(
            before, "ecoleaf_uploads_total", outcome=outcome, reason=reason
        )
        assert grown == delta, labels
    assert (
        _metric(after, "ecoleaf_stream_samples_acked_total")
        - _metric(before, "ecoleaf_stream_samples_acked_total")
        == 7
    )
    assert _metric(after, "ecoleaf_jobs", kind="score_trip", status="queued") == 1  # from the database
    assert _metric(after, "ecoleaf_live_trips") == 1
    assert _metric(after, "ecoleaf_stream_lag_seconds") > 0
    assert "ecoleaf_job_seconds_bucket" in after or "# TYPE ecoleaf_job_seconds histogram" in after


def test_metrics_token_when_set_is_required_and_never_echoed(settings, tenant, caplog) -> None:
    secret = "metrics-scraper-7f3a9c"
    with TestClient(create_app(settings.model_copy(update={"metrics_token": secret}))) as client:
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {secret}"},
                        tenant.auth("admin")):  # fmt: skip
            r = client.get("/metrics", headers=headers)
            assert r.status_code == 401 and r.headers["content-type"] == "application/problem+json", headers
            assert r.json()["code"] == "unauthorized" and secret not in r.text
            assert r.headers["www-authenticate"] == "Bearer"
        r = client.get("/metrics", headers={"Authorization": f"Bearer {secret}"})
        assert r.status_code == 200 and "ecoleaf_uploads_total" in r.text
        assert client.get("/healthz").status_code == 200  # the health checks stay open
    assert secret not in caplog.text
    with TestClient(create_app(settings)) as client:  # unset: open, as the health checks
        assert client.get("/metrics").status_code == 200


def test_job_run_time_is_observed(client, tenant, session_factory, settings) -> None:
    from app.jobs import JOB_HANDLERS
    from app.metrics import JOB_SECONDS

    assert getattr(JOB_HANDLERS["score_trip"], "_ecoleaf_timed", False)

    def count(status: str) -> float:
        return JOB_SECONDS.labels("score_trip", status)._sum.get(), sum(
            b.get() for b in JOB_SECONDS.labels("score_trip", status)._buckets
        )

    _, n_before = count("failed")
    with session_factory() as session, pytest.raises(Exception):  # noqa: B017  (no such trip: the handler raises)
        JOB_HANDLERS["score_trip"](session, 999_999, settings)
    _, n_after = count("failed")
    assert n_after == n_before + 1


def test_redaction_filter_for_uvicorns_access_line() -> None:
    record = logging.LogRecord(
        "uvicorn.access",
        logging.INFO,
        __file__,
        1,
        '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:5000", "GET", "/api/v1/traccar/osmand?id=1&token=ecl_SECRET&lat=1", "1.1", 200),
        None,
    )
    RedactTokens().filter(record)
    assert "ecl_SECRET" not in record.getMessage() and "token=[redacted]&lat=1" in record.getMessage()


def test_no_secret_in_logs_or_error_bodies(client, tenant, session_factory, caplog) -> None:
    """A whole flow: sign-in (right and wrong password), uploads with a token (good and bad), failed bearer
    and cookie auth, the Traccar bridge's ?token=, an unhandled error; neither the password, a token nor a
    session cookie appears in any log record or any answer's body."""
    caplog.set_level(logging.DEBUG)
    email = "manager@alpha-fleet.test"
    give_password(session_factory, email)
    secrets = [PASSWORD, "wrong horse battery staple", *tenant.tokens.values()]
    bodies: list[str] = []
    bad = sign_in(client, email, "wrong horse battery staple")
    bodies.append(bad.text)
    good = sign_in(client, email)
    assert good.status_code == 303
    cookie = client.cookies.get("ecoleaf_session")
    secrets.append(cookie)
    client.cookies.clear()
    for r in (
        client.post(
            "/api/v1/trips", files={"file": ("t.csv", canonical_csv(seed=5))}, headers=tenant.auth("vehicle")
        ),
        client.post(
            "/api/v1/trips", files={"file": ("t.csv", b"t_s,speed_kmh\n0,-1\n")}, headers=tenant.auth("admin")
        ),
        client.get("/api/v1/me", headers={"Authorization": f"Bearer {tenant.tokens['vehicle']}x"}),
        client.get("/api/v1/me", headers={"Authorization": f"Basic {PASSWORD}"}),
        client.get("/api/v1/me", headers={"Cookie": f"ecoleaf_session={cookie}x"}),
        client.post("/api/v1/column-mappings", headers={"Cookie": f"ecoleaf_session={cookie}"}),
        client.get(f"/api/v1/traccar/osmand?token={tenant.tokens['vehicle']}&lat=x"),
        client.get(f"/api/v1/traccar/osmand?token={tenant.tokens['manager']}&lat=1&lon=2"),
        client.get("/api/v1/trips/999999", headers=tenant.auth("viewer")),
    ):
        assert r.status_code < 500, r.text
        bodies.append(r.text + json.dumps(dict(r.headers)).replace(r.headers.get("set-cookie", "-"), ""))
    logged = "\n".join(
        f"{rec.name} {rec.getMessage()} {rec.exc_text or ''} {getattr(rec, 'request_id', '')}"
        for rec in caplog.records
        if not rec.name.startswith(("httpx", "httpcore"))  # the test's own HTTP client, logging its URLs
    )
    assert len(caplog.records) > 10  # the flow did log (the access lines at least)
    for secret in secrets:
        assert secret not in logged
        assert all(secret not in body for body in bodies)
