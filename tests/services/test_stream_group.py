"""The group commit of the stream (PostgreSQL, :func:`app.services.stream.store_group`): the common batches of
several vehicles in one transaction, each stored exactly as :func:`store_batch` would, and everything else left to
the per-batch path with nothing of it stored."""

from __future__ import annotations

import time
from datetime import UTC, datetime, timedelta

import psycopg
import pytest
from sqlalchemy import select, update

from app.db import psycopg_conninfo, unit_of_work
from app.errors import TooManyRequests
from app.jobs.runner import JOBS_CHANNEL
from app.models import ApiToken, Job, LiveEvent, StreamSample, Trip
from app.services import stream
from app.services.live_events import event_message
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
        stream.GroupItem(token["vehicle"], batch(21, 10, t0, end=True)),  # the end of the session
        stream.GroupItem(token["manager"], batch(1, 10, t0)),  # not a vehicle token
        stream.GroupItem(hash_token(other.tokens["vehicle"]), batch(1, 10, t0, rpm=0.0)),  # off, no trip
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
    session_factory, tenant, pg, settings
):
    t0 = time.time() - 90
    per_batch(session_factory, tenant, "vehicle", batch(1, 10, t0))  # the trip starts at t0 + 0.1
    per_batch(session_factory, tenant, "other_vehicle", batch(1, 10, t0))
    token = hash_token(tenant.tokens["vehicle"])
    dispatched: list[int] = []
    listener = psycopg.connect(psycopg_conninfo(settings.sqlalchemy_url), autocommit=True)
    listener.execute(f"LISTEN {JOBS_CHANNEL}")
    # 600 > 60 s after the start: minute 0 closed
    out = stream.store_group(pg, [stream.GroupItem(token, batch(600, 10, t0))], dispatch=dispatched.append)
    assert isinstance(out[0], stream.StoreResult)
    # announced at the commit to a listening `ecoleaf worker` (it starts the job at once)
    assert [n.channel for n in listener.notifies(timeout=5.0, stop_after=1)] == [JOBS_CHANNEL]
    listener.close()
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


def _trip_columns(trip: Trip) -> dict:
    """What a first batch sets in its trip, without what differs between two trips anyway."""
    skip = {"id", "vehicle_id", "blob_sha256", "created_at", "updated_at", "last_sample_at"}
    return {c.key: getattr(trip, c.key) for c in Trip.__table__.columns if c.key not in skip}


def test_a_first_batch_opens_its_trip_in_the_group_exactly_as_the_per_batch_path_and_its_event_is_published(
    session_factory, tenant, pg
):
    t0 = time.time() - 30
    assert per_batch(session_factory, tenant, "vehicle", batch(1, 10, t0)).opened  # the reference
    published: list[dict] = []
    token = hash_token(tenant.tokens["other_vehicle"])
    [result] = stream.store_group(pg, [stream.GroupItem(token, batch(1, 10, t0))], publish=published.append)
    opened = trip_of(session_factory, tenant.other_vehicle_id)
    assert result == stream.StoreResult(
        acked=[[1, 10]], stored=10, already=0, ignored=0, trip_id=opened.id, opened=True
    )
    reference = trip_of(session_factory, tenant.vehicle_id)
    assert _trip_columns(opened) == _trip_columns(reference)
    assert (opened.live, opened.status, opened.samples_received, opened.feeder_session) == (
        True,
        "processing",
        10,
        1,
    )
    assert opened.last_sample_at is not None and opened.blob_sha256 != reference.blob_sha256
    assert [r[1:] for r in rows(session_factory, tenant.other_vehicle_id)] == [
        r[1:3] + (opened.id,) for r in rows(session_factory, tenant.vehicle_id)
    ]
    with session_factory() as session:
        events = session.scalars(select(LiveEvent).order_by(LiveEvent.id)).all()
    assert [(e.vehicle_id, e.trip_id, e.kind, e.data) for e in events] == [
        (v, trip.id, "trip", {"state": "opened", "status": "processing", "samples_received": 0})
        for v, trip in ((tenant.vehicle_id, reference), (tenant.other_vehicle_id, opened))
    ]
    assert published == [event_message(events[1])]
    # the next batch is the common case on that trip; a resend of the first is the per-batch path's
    [nxt] = stream.store_group(pg, [stream.GroupItem(token, batch(11, 10, t0))])
    assert (nxt.trip_id, nxt.opened, trip_of(session_factory, tenant.other_vehicle_id).samples_received) == (
        opened.id,
        False,
        20,
    )


def test_a_first_batch_is_left_to_the_per_batch_path_when_its_vehicle_is_locked_or_an_older_session_is_live(
    session_factory, tenant, pg, settings
):
    t0 = time.time() - 30
    assert per_batch(session_factory, tenant, "vehicle", batch(1, 10, t0)).opened  # session 1 live
    newer = stream.GroupItem(hash_token(tenant.tokens["vehicle"]), batch(11, 10, t0, session=2))
    assert stream.store_group(pg, [newer]) == [
        stream.FALLBACK
    ]  # session 1's trip is the per-batch path's to close
    first = stream.GroupItem(hash_token(tenant.tokens["other_vehicle"]), batch(1, 10, t0))
    with psycopg.connect(psycopg_conninfo(settings.sqlalchemy_url)) as holder:
        holder.execute("SELECT id FROM vehicles WHERE id = %s FOR NO KEY UPDATE", (tenant.other_vehicle_id,))
        started = time.monotonic()
        assert stream.store_group(pg, [first]) == [stream.FALLBACK]
        assert time.monotonic() - started < 5  # no wait for the lock
        holder.rollback()
    assert rows(session_factory, tenant.other_vehicle_id) == []
    assert [r[0] for r in rows(session_factory, tenant.vehicle_id)] == list(range(1, 11))
    with session_factory() as session:
        assert session.scalars(select(Trip.feeder_session).where(Trip.live.is_(True))).all() == [1]
    # once the lock is free the group opens it
    assert stream.store_group(pg, [first])[0].opened


def test_last_sample_at_is_written_again_only_once_it_is_the_policys_resolution_old(
    session_factory, tenant, pg
):
    t0 = time.time() - 30
    per_batch(session_factory, tenant, "vehicle", batch(1, 10, t0))
    token = hash_token(tenant.tokens["vehicle"])
    opened = trip_of(session_factory, tenant.vehicle_id)
    coarse = stream.StreamPolicy(last_sample_at_resolution_s=60.0)
    stream.store_group(pg, [stream.GroupItem(token, batch(11, 10, t0))], policy=coarse)
    kept = trip_of(session_factory, tenant.vehicle_id)
    assert (kept.last_sample_at, kept.samples_received) == (opened.last_sample_at, 20)
    later = opened.last_sample_at + timedelta(seconds=61)
    stream.store_group(pg, [stream.GroupItem(token, batch(21, 10, t0))], policy=coarse, now=later)
    assert trip_of(session_factory, tenant.vehicle_id).last_sample_at == later
    # the per-batch path follows the same rule
    per_batch(
        session_factory,
        tenant,
        "vehicle",
        batch(31, 10, t0),
        policy=coarse,
        now=later + timedelta(seconds=30),
    )
    assert trip_of(session_factory, tenant.vehicle_id).last_sample_at == later


def test_vehicle_tokens_finds_the_valid_vehicle_tokens_of_a_handshake_group_and_writes_their_last_use(
    session_factory, tenant, pg
):
    with unit_of_work(session_factory) as session:
        session.execute(
            update(ApiToken)
            .where(ApiToken.vehicle_id == tenant.other_vehicle_id)
            .values(revoked_at=datetime.now(UTC))
        )
    hashes = [hash_token(tenant.tokens[k]) for k in ("vehicle", "manager", "other_vehicle")]
    now = datetime.now(UTC)
    found = stream.vehicle_tokens(pg, [*hashes, hash_token("elv_unknown")], now=now)
    with session_factory() as session:
        tokens = {t.token_hash: t for t in session.scalars(select(ApiToken))}
    mine = tokens[hashes[0]]
    assert found == [
        (mine.id, tenant.vehicle_id, tenant.fleet_id),
        None,
        None,
        None,
    ]  # manager, revoked, unknown
    assert mine.last_used_at == now and tokens[hashes[2]].last_used_at is None
    # within a minute the last use is not written again
    assert stream.vehicle_tokens(pg, hashes[:1], now=now + timedelta(seconds=30))[0] == found[0]
    with session_factory() as session:
        assert session.get(ApiToken, mine.id).last_used_at == now


def test_a_resend_in_the_group_tries_it_again_without_that_batch_and_a_refused_batch_stays_refused(
    session_factory, tenant, pg
):
    t0 = time.time() - 30
    for vehicle in ("vehicle", "other_vehicle"):
        per_batch(session_factory, tenant, vehicle, batch(1, 10, t0))
    other = make_tenant(session_factory, "Delta Fleet")
    with unit_of_work(session_factory) as session:
        stream.store_batch(session, other.vehicle_id, other.fleet_id, batch(1, 10, t0))
    refused = TooManyRequests("slow down", headers={"Retry-After": "3"})
    asked: list[int] = []

    def admit(i: int, token_id: int):
        asked.append(i)
        return refused if i == 0 else None

    items = [
        stream.GroupItem(hash_token(tenant.tokens["vehicle"]), batch(11, 10, t0)),  # refused by admit
        stream.GroupItem(hash_token(tenant.tokens["other_vehicle"]), batch(5, 10, t0)),  # 5..10 stored before
        stream.GroupItem(hash_token(other.tokens["vehicle"]), batch(11, 10, t0)),  # stored
    ]
    out = stream.store_group(pg, items, admit=admit)
    assert out[:2] == [refused, stream.FALLBACK] and out[2].acked == [[11, 20]]
    assert sorted(asked) == [0, 1, 2]  # once each, whatever the tries
    assert [r[0] for r in rows(session_factory, tenant.vehicle_id)] == list(range(1, 11))
    assert [r[0] for r in rows(session_factory, tenant.other_vehicle_id)] == list(range(1, 11))
    assert [r[0] for r in rows(session_factory, other.vehicle_id)] == list(range(1, 21))
    assert trip_of(session_factory, other.vehicle_id).samples_received == 20
