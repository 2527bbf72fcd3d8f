"""``POST /api/v1/stream`` through the real app: acknowledged means committed, a resend is stored once, the same
number with other content is 409, a bad batch stores nothing, and the live-trip rules (open, end, engine off)."""

from __future__ import annotations

import gzip
import json
import time

import pytest
from sqlalchemy import func, select

from app.db import make_engine, make_session_factory
from app.models import Job, StreamSample, Trip
from tests.conftest import Tenant

pytestmark = pytest.mark.timeout(120)

NDJSON = {"Content-Type": "application/x-ndjson"}


def body(samples: list[dict], header: dict | None = None) -> bytes:
    lines = ([json.dumps(header)] if header is not None else []) + [json.dumps(s) for s in samples]
    return ("\n".join(lines) + "\n").encode()


def samples(first: int, n: int, t0: float, **columns) -> list[dict]:
    cols = columns or {"speed_mps": 12.5, "rpm": 1500.0}
    return [{"seq": k, "t": t0 + 0.1 * k, **cols} for k in range(first, first + n)]


def post(client, tenant: Tenant, data: bytes, *, who: str = "vehicle", gzip_it: bool = False):
    headers = {**tenant.auth(who), **NDJSON}
    if gzip_it:
        data = gzip.compress(data)
        headers["Content-Encoding"] = "gzip"
    return client.post("/api/v1/stream", content=data, headers=headers)


def stored(session_factory) -> list[tuple[str, int, float, dict]]:
    with session_factory() as session:
        rows = session.execute(
            select(StreamSample.feeder_id, StreamSample.seq, StreamSample.unix_s, StreamSample.data).order_by(
                StreamSample.feeder_id, StreamSample.seq
            )
        ).all()
    return [tuple(r) for r in rows]


HEADER = {"feeder": "7005820b-3e9e-4f61-8113-532475d7f837", "session": 3, "source": "test", "software": "t"}


def test_an_acknowledged_batch_is_committed_and_read_back_by_a_new_session_factory(client, tenant, settings):
    t0 = time.time() - 30
    r = post(client, tenant, body(samples(1, 50, t0), HEADER), gzip_it=True)
    assert r.status_code == 200, r.text
    assert r.json() == {"acked": [[1, 50]]}
    engine = make_engine(settings.sqlalchemy_url)  # another connection pool: only committed rows are visible
    try:
        rows = stored(make_session_factory(engine))
    finally:
        engine.dispose()
    assert [(f, s) for f, s, _, _ in rows] == [(HEADER["feeder"], k) for k in range(1, 51)]
    assert rows[0][2] == pytest.approx(t0 + 0.1) and rows[0][3] == {"speed_mps": 12.5, "rpm": 1500.0}


def test_a_resend_is_acknowledged_again_and_stored_once(client, tenant, session_factory):
    t0 = time.time() - 30
    first = body(samples(1, 20, t0), HEADER)
    assert post(client, tenant, first).json() == {"acked": [[1, 20]]}
    again = body(samples(11, 20, t0), HEADER)  # 11..20 a resend, 21..30 new
    assert post(client, tenant, again, gzip_it=True).json() == {"acked": [[11, 30]]}
    assert post(client, tenant, again).json() == {"acked": [[11, 30]]}
    rows = stored(session_factory)
    assert [s for _, s, _, _ in rows] == list(range(1, 31))
    with session_factory() as session:
        [trip] = session.scalars(select(Trip)).all()
    assert trip.samples_received == 30 and trip.live
    got = client.get(f"/api/v1/trips/{trip.id}", headers=tenant.auth("manager")).json()
    assert (got["live"], got["samples_received"], got["feeder_id"], got["feeder_session"]) == (
        True,
        30,
        HEADER["feeder"],
        3,
    )
    assert got["status"] == "processing" and got["source_format"] == "stream"


def test_the_same_number_with_other_content_is_a_409_and_nothing_of_the_batch_is_stored(
    client, tenant, session_factory
):
    t0 = time.time() - 30
    post(client, tenant, body(samples(1, 10, t0), HEADER))
    changed = samples(5, 10, t0)  # 5..10 stored, 11..14 new
    changed[2]["rpm"] = 1999.0  # seq 7
    r = post(client, tenant, body(changed, HEADER))
    assert r.status_code == 409
    problem = r.json()
    assert r.headers["content-type"].startswith("application/problem+json")
    assert (problem["code"], problem["location"]) == ("seq-conflict", "line 4")
    assert [s for _, s, _, _ in stored(session_factory)] == list(range(1, 11))  # 11..14 not stored either
    other_feeder = body(changed, {**HEADER, "feeder": "another-feeder"})
    assert post(client, tenant, other_feeder).json() == {"acked": [[5, 14]]}  # numbering is per feeder


@pytest.mark.parametrize(
    ("line", "code"),
    [
        ("{not json", "bad-line"),
        ("[1, 2]", "bad-line"),
        ('{"seq": 101, "t": 1772781275.1, "speed_mps": NaN}', "bad-line"),
        ('{"seq": 101, "t": 1772781275.1, "speed_mps": "fast"}', "bad-sample"),
        ('{"seq": 101, "t": 1772781275.1, "rpm": 1e999}', "bad-sample"),
        ('{"seq": 101, "t": 1772781275.1, "rpm": null}', "bad-sample"),
        ('{"seq": 101, "t": 1772781275.1, "rpm": true}', "bad-sample"),
        ('{"seq": 0, "t": 1772781275.1, "rpm": 800}', "bad-sample"),
        ('{"seq": "101", "t": 1772781275.1, "rpm": 800}', "bad-sample"),
        ('{"seq": 101, "rpm": 800}', "bad-sample"),
        ('{"seq": 101, "t": -1, "rpm": 800}', "bad-sample"),
        ('{"seq": 101, "t": 1772781275.1}', "bad-sample"),
        ('{"feeder": "late"}', "bad-sample"),
        ('{"seq": 50, "t": 1772781275.2, "rpm": 800}', "seq-not-ascending"),
        ('{"seq": 100, "t": 1772781275.2, "rpm": 800}', "seq-not-ascending"),
    ],
)
def test_a_bad_batch_is_refused_whole_with_the_line_named(client, tenant, session_factory, line, code):
    good = '{"seq": 100, "t": 1772781270.0, "speed_mps": 3.0}'
    r = post(client, tenant, "\n".join([json.dumps(HEADER), good, line, good.replace("100", "102")]).encode())
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    problem = r.json()
    assert (problem["code"], problem["location"]) == (code, "line 3")
    assert "fast" not in problem["detail"]  # request values are never repeated
    assert stored(session_factory) == []  # not even the good sample before the bad line
    r = post(client, tenant, b"\xff\xfe not utf-8")
    assert (r.status_code, r.json()["code"]) == (422, "bad-encoding")
    headers = {**tenant.auth("vehicle"), **NDJSON, "Content-Encoding": "gzip"}
    r = client.post("/api/v1/stream", content=b"not gzip at all", headers=headers)
    assert (r.status_code, r.json()["code"]) == (422, "bad-compression")


def test_a_bad_header_and_a_foreign_driver_are_refused(client, tenant, other_tenant, session_factory):
    sample = '{"seq": 1, "t": 1772781275.1, "rpm": 800}'
    for header in ({"feeder": ""}, {"feeder": "x" * 65}, {"session": -1}, {"session": "3"}, {"end": "yes"}):
        r = post(client, tenant, f"{json.dumps(header)}\n{sample}\n".encode())
        assert (r.status_code, r.json()["code"], r.json()["location"]) == (422, "bad-header", "line 1")
    r = post(client, tenant, f"{json.dumps({'driver_id': other_tenant.driver_id})}\n{sample}\n".encode())
    assert (r.status_code, r.json()["code"]) == (422, "bad-header")
    assert stored(session_factory) == []


def test_unknown_columns_are_ignored_and_a_sample_with_only_unknown_ones_is_still_acknowledged(
    client, tenant, session_factory
):
    data = body(
        [
            {"seq": 1, "t": 1772781275.1, "rpm": 800, "turbo_whistle_db": 12, "note": "x"},
            {"seq": 2, "t": 1772781275.2, "future_signal": 1.0},
        ]
    )
    assert post(client, tenant, data).json() == {"acked": [[1, 2]]}
    assert [(f, s, d) for f, s, _, d in stored(session_factory)] == [
        ("default", 1, {"rpm": 800.0}),
        ("default", 2, {}),
    ]


def test_only_vehicle_tokens_stream_and_a_missing_or_unknown_token_is_401(client, tenant, session_factory):
    data = body(samples(1, 3, 1772781275.0))
    assert client.post("/api/v1/stream", content=data, headers=NDJSON).status_code == 401
    bad = {"Authorization": "Bearer ecl_nope", **NDJSON}
    r = client.post("/api/v1/stream", content=data, headers=bad)
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    for who in ("admin", "manager", "viewer", "driver"):
        assert post(client, tenant, data, who=who).status_code == 403
    assert stored(session_factory) == []
    assert post(client, tenant, data, who="other_vehicle").status_code == 200
    with session_factory() as session:
        vehicles = set(session.scalars(select(StreamSample.vehicle_id)))
    assert vehicles == {tenant.other_vehicle_id}  # a vehicle token's samples are its own vehicle's


def test_a_batch_over_the_limit_is_413_on_the_wire_and_once_inflated(tenant, settings, session_factory):
    from app.main import create_app
    from tests.conftest import TestClient

    small = settings.model_copy(update={"stream_max_batch_bytes": 2000})
    with TestClient(create_app(small)) as c:
        big = body(samples(1, 60, 1772781275.0))
        assert len(big) > 2000 and len(gzip.compress(big)) < 2000
        assert post(c, tenant, big).status_code == 413
        r = post(c, tenant, big, gzip_it=True)
        assert (r.status_code, r.json()["limit_bytes"]) == (413, 2000)
        assert post(c, tenant, body(samples(1, 5, 1772781275.0))).status_code == 200
    assert len(stored(session_factory)) == 5


def test_samples_of_an_engine_that_is_off_are_stored_without_opening_a_trip(client, tenant, session_factory):
    t0 = time.time() - 30
    assert post(client, tenant, body(samples(1, 5, t0, rpm=0.0, speed_mps=0.0))).status_code == 200
    assert post(client, tenant, body(samples(6, 5, t0, coolant_c=80.0))).status_code == 200
    with session_factory() as session:
        assert session.scalar(select(func.count()).select_from(Trip)) == 0
        assert (
            session.scalar(
                select(func.count()).select_from(StreamSample).where(StreamSample.trip_id.is_(None))
            )
            == 10
        )
    post(client, tenant, body(samples(11, 5, t0, rpm=800.0)))  # the engine starts: a trip opens
    with session_factory() as session:
        [trip] = session.scalars(select(Trip)).all()
        assert trip.live and trip.samples_received == 5
        assert trip.started_at.timestamp() == pytest.approx(t0 + 1.1)


def test_the_end_header_closes_the_live_trip_and_queues_its_whole_trip_score(client, tenant, session_factory):
    t0 = time.time() - 30
    post(client, tenant, body(samples(1, 5, t0), HEADER))
    r = post(client, tenant, body([], {**HEADER, "end": True}))
    assert r.status_code == 200 and r.json() == {"acked": []}
    with session_factory() as session:
        [trip] = session.scalars(select(Trip)).all()
        kinds = [j.kind for j in session.scalars(select(Job).order_by(Job.id))]
    assert not trip.live and kinds == ["finish_live_trip"]
    post(client, tenant, body(samples(6, 5, t0), HEADER))  # the same session again: a new trip
    with session_factory() as session:
        assert [t.live for t in session.scalars(select(Trip).order_by(Trip.id))] == [False, True]


def test_rpm_zero_at_standstill_for_the_engine_off_time_closes_the_trip(client, tenant, session_factory):
    t0 = time.time() - 400
    post(client, tenant, body(samples(1, 10, t0), HEADER))
    off = [{"seq": 10 + k, "t": t0 + 1.0 + k, "rpm": 0.0, "speed_mps": 0.0} for k in range(1, 200)]
    post(client, tenant, body(off[:100], HEADER))
    with session_factory() as session:
        [trip] = session.scalars(select(Trip)).all()
        assert trip.live and trip.engine_off_since_unix_s == pytest.approx(t0 + 2.0)
    post(client, tenant, body(off[100:], HEADER))  # 198 s of engine off > 180 s
    with session_factory() as session:
        [trip] = session.scalars(select(Trip)).all()
        assert not trip.live and trip.samples_received == 209


def test_a_new_session_of_the_feeder_closes_the_older_sessions_trip(client, tenant, session_factory):
    t0 = time.time() - 30
    post(client, tenant, body(samples(1, 5, t0), HEADER))
    post(client, tenant, body(samples(6, 5, t0 + 1), {**HEADER, "session": 4}))
    with session_factory() as session:
        trips = session.scalars(select(Trip).order_by(Trip.id)).all()
    assert [(t.feeder_session, t.live, t.samples_received) for t in trips] == [(3, False, 5), (4, True, 5)]


def test_a_websocket_acknowledges_each_message_in_order_stores_once_and_stays_open_after_a_refusal(
    client, tenant, session_factory
):
    t0 = time.time() - 30
    first = body(samples(1, 10, t0), HEADER)
    with client.websocket_connect("/api/v1/stream/ws", headers=tenant.auth("vehicle")) as ws:
        ws.send_bytes(gzip.compress(first))  # a binary message is gzip NDJSON
        assert json.loads(ws.receive_text()) == {"acked": [[1, 10]]}
        ws.send_text(first.decode())  # a text message is NDJSON; a resend is acknowledged again
        assert json.loads(ws.receive_text()) == {"acked": [[1, 10]]}
        ws.send_text(body(samples(10, 2, t0, speed_mps=3.0), HEADER).decode())
        conflict = json.loads(ws.receive_text())
        assert (conflict["status"], conflict["code"], conflict["location"]) == (409, "seq-conflict", "line 2")
        ws.send_text('{"feeder": "f"}\n{"seq": 1, "t": "soon", "rpm": 1}\n')
        bad = json.loads(ws.receive_text())
        assert (bad["status"], bad["code"], bad["location"]) == (422, "bad-sample", "line 2")
        ws.send_bytes(gzip.compress(body(samples(11, 5, t0), HEADER)))
        assert json.loads(ws.receive_text()) == {"acked": [[11, 15]]}
    rows = stored(session_factory)
    assert [s for _, s, _, _ in rows] == list(range(1, 16))  # each once, nothing of the refused batches
    assert {d["speed_mps"] for _, _, _, d in rows} == {12.5}


def test_a_websocket_needs_a_vehicle_token_and_a_revoked_one_is_refused_at_its_next_message(
    client, tenant, session_factory
):
    from starlette.testclient import WebSocketDenialResponse
    from starlette.websockets import WebSocketDisconnect

    from app.db import unit_of_work
    from app.models import Vehicle
    from app.services import tenancy

    for headers, status in (
        ({}, 401),
        ({"Authorization": "Bearer ecl_nope"}, 401),
        (tenant.auth("admin"), 403),
    ):
        with (
            pytest.raises(WebSocketDenialResponse) as refused,
            client.websocket_connect("/api/v1/stream/ws", headers=headers),
        ):
            pass
        assert refused.value.status_code == status and refused.value.json()["status"] == status
    t0 = time.time() - 30
    with client.websocket_connect("/api/v1/stream/ws", headers=tenant.auth("vehicle")) as ws:
        ws.send_text(body(samples(1, 5, t0), HEADER).decode())
        assert json.loads(ws.receive_text()) == {"acked": [[1, 5]]}
        with unit_of_work(session_factory) as session:
            assert tenancy.revoke_tokens(session, vehicle=session.get(Vehicle, tenant.vehicle_id)) == 1
        ws.send_text(body(samples(6, 5, t0), HEADER).decode())
        assert json.loads(ws.receive_text())["status"] == 401
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_text()
        assert closed.value.code == 1008
    assert [s for _, s, _, _ in stored(session_factory)] == [1, 2, 3, 4, 5]


def test_a_websocket_message_over_the_tokens_rate_limit_is_a_429_with_its_wait_and_the_socket_stays_open(
    tenant, settings, session_factory
):
    from app.main import create_app
    from tests.conftest import TestClient

    limited = settings.model_copy(update={"rate_limit_per_minute": 3})  # the handshake and two messages
    t0 = time.time() - 30
    with (
        TestClient(create_app(limited)) as c,
        c.websocket_connect("/api/v1/stream/ws", headers=tenant.auth("vehicle")) as ws,
    ):
        for first in (1, 6):
            ws.send_text(body(samples(first, 5, t0), HEADER).decode())
            assert json.loads(ws.receive_text()) == {"acked": [[first, first + 4]]}
        ws.send_text(body(samples(11, 5, t0), HEADER).decode())
        problem = json.loads(ws.receive_text())
        assert (problem["status"], problem["code"]) == (429, "rate-limited")
        assert 1 <= problem["retry_after_s"] <= 60
        ws.send_text(body(samples(11, 5, t0), HEADER).decode())  # still open: answered again, still 429
        assert json.loads(ws.receive_text())["status"] == 429
    assert [s for _, s, _, _ in stored(session_factory)] == list(range(1, 11))


@pytest.mark.parametrize(
    "migrated_url", [pytest.param("postgresql", marks=pytest.mark.postgres)], indirect=True
)
def test_on_postgresql_the_common_batches_of_posts_and_websockets_go_through_the_group_commit(
    client, tenant, session_factory
):
    t0 = time.time() - 30
    other = {**HEADER, "feeder": "second-feeder"}
    assert post(client, tenant, body(samples(1, 10, t0), HEADER)).json() == {"acked": [[1, 10]]}  # opens
    writer = client.app.state.stream_writer
    assert writer.stored == 1  # the first batch opened the trip in the group too
    assert post(client, tenant, body(samples(11, 10, t0), HEADER), gzip_it=True).json() == {
        "acked": [[11, 20]]
    }
    with client.websocket_connect("/api/v1/stream/ws", headers=tenant.auth("vehicle")) as ws:
        ws.send_bytes(gzip.compress(body(samples(21, 10, t0), HEADER)))
        assert json.loads(ws.receive_text()) == {"acked": [[21, 30]]}
        ws.send_text(body(samples(1, 5, t0), other).decode())  # another feeder's first batch: a trip opened
        assert json.loads(ws.receive_text()) == {"acked": [[1, 5]]}
        ws.send_text(body(samples(25, 10, t0), HEADER).decode())  # a resend in part: the per-batch path
        assert json.loads(ws.receive_text()) == {"acked": [[25, 34]]}
        ws.send_text(body(samples(35, 10, t0), HEADER).decode())
        assert json.loads(ws.receive_text()) == {"acked": [[35, 44]]}
    assert writer.stored == 5
    assert writer.authenticated == 1  # the WebSocket's handshake
    rows = stored(session_factory)
    assert [(f, s) for f, s, _, _ in rows] == [(HEADER["feeder"], k) for k in range(1, 45)] + [
        ("second-feeder", k) for k in range(1, 6)
    ]
    with session_factory() as session:
        trips = {t.feeder_id: t for t in session.scalars(select(Trip))}
    assert trips[HEADER["feeder"]].samples_received == 44 and trips["second-feeder"].samples_received == 5
