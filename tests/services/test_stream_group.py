"""The group commit of the stream (PostgreSQL, :func:`app.services.stream.store_group`): the common batches of
several vehicles in one transaction, each stored exactly as :func:`store_batch` would, and everything else left to
the per-batch path with nothing of it stored."""

from __future__ import annotations

import time

import psycopg
import pytest
from sqlalchemy import select

from app.api.routes.stream import psycopg_conninfo
from app.db import unit_of_work
from app.errors import TooManyRequests
from app.models import Job, StreamSample, Trip
from app.services import stream
from app.services.security import hash_token
from tests.conftest import make_tenant

pytestmark = [
    pytest.mark.timeout(60),
    pytest.mark.parametrize(
        "migrated_url", [pytest.param("postgresql", marks=pytest.mark.postgres)], indirect=True
    ),
]

FEEDER = "f-1"


def batch(first: int, n: int, t0: float, *, session: int = 1, end: bool = False, **cols) -> stream.Batch:
    values = cols or {"speed_mps": 12.5, "rpm": 1500.0}
    header = stream.StreamHeader(feeder=FEEDER, session=session, end=end)
    return stream.Batch(
        header, [stream.StreamSampleIn(k, t0 + 0.1 * k, dict(values), k + 1) for k in range(first, first + n)]
    )


def per_batch(session_factory, tenant, vehicle: str, b: stream.Batch, **kw) -> stream.StoreResult:
    vehicle_id = tenant.vehicle_id if vehicle == "vehicle" else tenant.other_vehicle_id
    with unit_of_work(session_factory) as session:
        return stream.store_batch(session, vehicle_id, tenant.fleet_id, b, **kw)


@pytest.fixture
def pg(settings):
    with psycopg.connect(psycopg_conninfo(settings.sqlalchemy_url)) as conn:
        yield conn


def rows(session_factory, vehicle_id: int) -> list[tuple[int, float, dict, int | None]]:
    with session_factory() as session:
        q = select(StreamSample.seq, StreamSample.unix_s, StreamSample.data, StreamSample.trip_id)
        q = q.where(StreamSample.vehicle_id == vehicle_id).order_by(StreamSample.seq)
        return [tuple(r) for r in session.execute(q)]


def trip_of(session_factory, vehicle_id: int) -> Trip:
    with session_factory() as session:
        return session.scalars(select(Trip).where(Trip.vehicle_id == vehicle_id)).one()


def test_common_batches_of_several_vehicles_are_stored_as_the_per_batch_path_would_and_the_rest_left_to_it(
    session_factory, tenant, pg
):
    other = make_tenant(session_factory, "Gamma Fleet")
    t0 = time.time() - 30
    for vehicle in ("vehicle", "other_vehicle"):  # the per-batch path opens the live trips
        assert per_batch(session_factory, tenant, vehicle, batch(1, 10, t0)).opened
    token = {k: hash_token(v) for k, v in tenant.tokens.items()}
    items = [
        stream.GroupItem(token["vehicle"], batch(11, 10, t0)),  # common: stored here
        stream.GroupItem(token["other_vehicle"], batch(5, 10, t0)),  # 5..10 stored before: the per-batch path
        stream.GroupItem(hash_token("elv_unknown"), batch(1, 10, t0)),  # no such token
        stream.GroupItem(hash_token(other.tokens["vehicle"]), batch(1, 10, t0)),  # no live trip yet
        stream.GroupItem(token["vehicle"], batch(21, 10, t0, end=True)),  # the end of the session
        stream.GroupItem(token["manager"], batch(1, 10, t0)),  # not a vehicle token
    ]
    before = trip_of(session_factory, tenant.vehicle_id)
    out = stream.store_group(pg, items)
    assert out[1:] == [stream.FALLBACK] * 5
    assert out[0] == stream.StoreResult(acked=[[11, 20]], stored=10, already=0, ignored=0, trip_id=before.id)
    got = rows(session_factory, tenant.vehicle_id)
    assert [r[0] for r in got] == list(range(1, 21))
    assert got[-1][1:] == (pytest.approx(t0 + 2.0), {"speed_mps": 12.5, "rpm": 1500.0}, before.id)
    after = trip_of(session_factory, tenant.vehicle_id)
    assert (after.live, after.samples_received, after.engine_off_since_unix_s) == (True, 20, None)
    assert after.last_sample_unix_s == pytest.approx(t0 + 2.0)
    assert after.duration_s == pytest.approx(2.0 - 0.1)
    assert after.last_sample_at > before.last_sample_at and after.updated_at > before.updated_at
    # nothing of the others: the resend's new numbers 11..14 are not stored (its try was rolled back)
    assert [r[0] for r in rows(session_factory, tenant.other_vehicle_id)] == list(range(1, 11))
    assert rows(session_factory, other.vehicle_id) == []
    # the per-batch path then does what it always did
    again = per_batch(session_factory, tenant, "other_vehicle", batch(5, 10, t0))
    assert (again.acked, again.stored, again.already) == ([[5, 14]], 4, 6)
    # and a batch acknowledged by the group is acknowledged again, not stored twice, by either path
    assert stream.store_group(pg, [items[0]]) == [stream.FALLBACK]
    resent = per_batch(session_factory, tenant, "vehicle", batch(11, 10, t0))
    assert (resent.acked, resent.stored, resent.already) == ([[11, 20]], 0, 10)
    assert trip_of(session_factory, tenant.vehicle_id).samples_received == 20


def test_a_closed_minute_queues_one_live_minutes_job_dispatched_after_the_commit_and_engine_off_is_left(
    session_factory, tenant, pg
):
    t0 = time.time() - 90
    per_batch(session_factory, tenant, "vehicle", batch(1, 10, t0))  # the trip starts at t0 + 0.1
    per_batch(session_factory, tenant, "other_vehicle", batch(1, 10, t0))
    token = hash_token(tenant.tokens["vehicle"])
    dispatched: list[int] = []
    # 600 > 60 s after the start: minute 0 closed
    out = stream.store_group(pg, [stream.GroupItem(token, batch(600, 10, t0))], dispatch=dispatched.append)
    assert isinstance(out[0], stream.StoreResult)
    with session_factory() as session:
        jobs = session.scalars(select(Job).where(Job.kind == stream.SCORE_LIVE_MINUTES)).all()
    assert [(j.id, j.status, j.trip_id) for j in jobs] == [
        (dispatched[0], "queued", trip_of(session_factory, tenant.vehicle_id).id)
    ]
    # the same minute again, the job still queued: no second job
    out = stream.store_group(pg, [stream.GroupItem(token, batch(610, 10, t0))], dispatch=dispatched.append)
    assert isinstance(out[0], stream.StoreResult) and len(dispatched) == 1
    # an engine off for longer than engine_off_s closes the trip: the per-batch path does it
    policy = stream.StreamPolicy(engine_off_s=0.5)
    off = batch(11, 10, t0, rpm=0.0, speed_mps=0.0)
    other = hash_token(tenant.tokens["other_vehicle"])
    assert stream.store_group(pg, [stream.GroupItem(other, off)], policy=policy) == [stream.FALLBACK]
    assert per_batch(session_factory, tenant, "other_vehicle", off, policy=policy).stored == 10
    assert not trip_of(session_factory, tenant.other_vehicle_id).live


def test_a_trip_locked_elsewhere_is_skipped_at_once_and_a_refusal_of_admit_is_the_answer(
    session_factory, tenant, pg, settings
):
    t0 = time.time() - 30
    per_batch(session_factory, tenant, "vehicle", batch(1, 10, t0))
    per_batch(session_factory, tenant, "other_vehicle", batch(1, 10, t0))
    trip_id = trip_of(session_factory, tenant.vehicle_id).id
    items = [
        stream.GroupItem(hash_token(tenant.tokens["vehicle"]), batch(11, 10, t0)),
        stream.GroupItem(hash_token(tenant.tokens["other_vehicle"]), batch(11, 10, t0)),
    ]
    with psycopg.connect(psycopg_conninfo(settings.sqlalchemy_url)) as holder:
        holder.execute("SELECT id FROM trips WHERE id = %s FOR NO KEY UPDATE", (trip_id,))
        started = time.monotonic()
        refused = TooManyRequests("slow down", headers={"Retry-After": "3"})
        out = stream.store_group(pg, items, admit=lambda i, token_id: refused)
        assert time.monotonic() - started < 5  # no wait for the lock
        holder.rollback()
    assert out == [stream.FALLBACK, refused]
    assert [r[0] for r in rows(session_factory, tenant.vehicle_id)] == list(range(1, 11))
    assert [r[0] for r in rows(session_factory, tenant.other_vehicle_id)] == list(range(1, 11))
