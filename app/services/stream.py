"""The server side of the stream protocol (docs/api.md "Streaming"): a batch parsed, stored durably and once, and
the live trip it belongs to kept up to date.

:func:`parse_batch` reads one NDJSON body: an optional header line (``feeder``, ``session``, and the additions
``end`` and ``driver_id``), then samples ``{"seq", "t", <canonical column>: number, ...}``. Any bad line refuses
the whole batch (422 with ``location: "line N"``, nothing stored); columns that are not canonical are ignored.

:func:`store_batch`, in the caller's transaction (the request's: it commits before the answer is sent, so an
acknowledged sample is a committed one):

1. locks the live trip of (vehicle, feeder, session) (PostgreSQL ``SELECT … FOR NO KEY UPDATE``), or without
   one the vehicle's row and then reads the trip (SQLite: the vehicle's row, the database's write lock), so the
   batches of one recording — from any number of API processes — are stored one after the other, and each takes
   the lock before it inserts anything (the sweeper and the live-minutes job lock only the trip's row; opening a
   trip locks the vehicle, then the trips it closes: no two lock orders can cross);
2. inserts the batch's samples with ``INSERT … ON CONFLICT DO NOTHING RETURNING seq`` on the primary key
   (vehicle, feeder, seq): a number stored before is looked up, acknowledged again and not stored if its ``t``
   and columns are the same, else the batch is refused with 409 ``seq-conflict`` and rolled back (the Traccar
   bridge, whose numbers are time stamps, keeps the first instead);
3. without a live trip, opens one when a new sample shows the engine running or the car moving (rpm, speed or
   GPS speed > 0) and gives it the batch's new samples; samples while no trip is open and the engine is off
   stay without a trip.
   Opening a trip closes the live trips of older sessions of the same feeder;
4. updates the trip: ``samples_received``, ``last_sample_at`` (server clock: the idle timeout; written again
   once it is :data:`LAST_SAMPLE_AT_RESOLUTION_S` old, so most updates change no indexed column),
   ``last_sample_unix_s`` and ``engine_off_since_unix_s`` (sample clock);
5. closes the trip when the header says ``"end": true`` or the engine has been off (rpm 0, no speed) for
   ``stream_engine_off_s`` of sample time; else, when a minute of the trip (every 60 s from its first sample)
   has just closed, queues a ``score_live_minutes`` job (:mod:`app.services.live`).

:func:`store_group` (PostgreSQL, the group commit of ``app/api/routes/stream.py``) does the same for the common
batches of many vehicles in one transaction, a first batch's trip opening included; everything else is left to
:func:`store_batch`.

A closed trip is no longer live and a ``finish_live_trip`` job turns its samples into a trace and scores it as a
whole (:mod:`app.services.live`); the sweeper closes trips idle for ``stream_idle_timeout_s``. The state is in the
database only, so it holds with several API processes.
"""

from __future__ import annotations

import hashlib
import json
import math
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from functools import lru_cache
from typing import Any, Literal, NamedTuple

import orjson
from sqlalchemy import exists, select, text, update
from sqlalchemy.orm import Session

from app.config import Settings
from app.errors import Conflict, UnprocessableContent
from app.jobs.runner import JOBS_CHANNEL, Dispatch, enqueue
from app.models import Driver, Job, StreamSample, Trip, Vehicle, utcnow
from app.services.auth import LAST_USED_RESOLUTION
from app.services.live_events import Publish, add_event, live_message

SCORE_LIVE_MINUTES = "score_live_minutes"
FINISH_LIVE_TRIP = "finish_live_trip"

DEFAULT_FEEDER = "default"
MAX_FEEDER_CHARS = 64
#: a minute counts as closed once a sample this much past its end arrived (samples of several sources
#: interleave, so their time stamps are not strictly increasing line to line) [s]
MINUTE_GRACE_S = 0.2
MINUTE_S = 60.0
#: a trip's ``last_sample_at`` (server clock, read by the idle timeout's sweeper) is written again only once it is
#: this old, and at most this share of ``stream_idle_timeout_s``: most batches then change no indexed column of
#: the trip's row (``ix_trips_live_last_sample_at``), so PostgreSQL updates it in place (HOT), without a new
#: entry in each of the trips table's indexes (an UPDATE 2–3× cheaper, measured) [s]
LAST_SAMPLE_AT_RESOLUTION_S = 5.0
IDLE_TIMEOUT_SHARE = 0.05


@lru_cache(maxsize=1)
def canonical_columns() -> frozenset[str]:
    """The canonical column names of docs/nomenclature.md (the ingest's column table)."""
    from app.ingest.units import column_table

    return frozenset(column_table())


@dataclass(frozen=True)
class StreamHeader:
    """The batch's header line: which feeder and recording, and the server's additions."""

    feeder: str = DEFAULT_FEEDER
    session: int = 0
    end: bool = False  # close the live trip of this session once this batch is stored
    driver_id: int | None = None  # the trip's driver (a driver of the vehicle's fleet)
    info: dict[str, Any] = field(default_factory=dict)  # source, software, vin...


class StreamSampleIn(NamedTuple):
    """One sample: its sequence number, time stamp [Unix s] and canonical columns (SI units), and its line (a
    tuple: a batch makes ten a second per vehicle, and a frozen dataclass costs 4× the time to make)."""

    seq: int
    t: float
    values: dict[str, float]
    line: int


@dataclass(frozen=True)
class Batch:
    header: StreamHeader
    samples: list[StreamSampleIn]


def _bad(code: str, detail: str, line: int) -> UnprocessableContent:
    return UnprocessableContent(detail, code=code, location=f"line {line}")


#: orjson for the hot path (a sample line decodes in ≈ 1.5 µs against 7 µs with the standard library's decoder,
#: a row's JSON encodes 10× faster); it refuses NaN and Infinity as strict JSON does
_DECODE = orjson.loads


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not a finite number")


_STRICT_DECODE = json.JSONDecoder(parse_constant=_refuse_constant).decode


def _ENCODE(obj: Any) -> str:
    return orjson.dumps(obj).decode()


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def parse_header(obj: dict[str, Any], line: int = 1) -> StreamHeader:
    """The header line ``obj`` checked (422 ``bad-header``); unknown fields kept as information."""
    feeder = obj.get("feeder", DEFAULT_FEEDER)
    if not isinstance(feeder, str) or not (0 < len(feeder) <= MAX_FEEDER_CHARS) or not feeder.isprintable():
        raise _bad(
            "bad-header", f"feeder must be a text of 1 to {MAX_FEEDER_CHARS} printable characters", line
        )
    session = obj.get("session", 0)
    if not _is_int(session) or session < 0:
        raise _bad("bad-header", "session must be an integer >= 0", line)
    end = obj.get("end", False)
    if not isinstance(end, bool):
        raise _bad("bad-header", "end must be true or false", line)
    driver_id = obj.get("driver_id")
    if driver_id is not None and not _is_int(driver_id):
        raise _bad("bad-header", "driver_id must be an integer id", line)
    info = {k: v for k, v in obj.items() if k not in ("feeder", "session", "end", "driver_id")}
    return StreamHeader(feeder=feeder, session=int(session), end=end, driver_id=driver_id, info=info)


def parse_sample(obj: dict[str, Any], line: int) -> StreamSampleIn:
    """A sample line checked (422 ``bad-sample``): ``seq`` ≥ 1, a finite ``t`` ≥ 0, at least one column, every
    canonical column a finite number; other columns are ignored."""
    seq, t = obj.get("seq"), obj.get("t")
    if not _is_int(seq) or seq < 1:
        raise _bad("bad-sample", "seq must be an integer >= 1", line)
    if not _is_number(t) or t < 0:
        raise _bad("bad-sample", "t must be a finite number >= 0 (Unix time [s])", line)
    if len(obj) < 3:
        raise _bad("bad-sample", "a sample needs at least one column besides seq and t", line)
    known = canonical_columns()
    values = {key: value for key, value in obj.items() if key in known and key not in ("seq", "t")}
    for key, value in values.items():
        if type(value) is not float or not math.isfinite(value):  # 1e999 decodes to inf
            if not _is_number(value):
                raise _bad("bad-sample", f"{key} must be a finite number", line)
            values[key] = float(value)
    return StreamSampleIn(int(seq), float(t), values, line)


def parse_batch(body: bytes) -> Batch:
    """Parse one NDJSON stream body (module docstring); 422 problems name the line."""
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UnprocessableContent(f"The body is not UTF-8: {exc.reason}.", code="bad-encoding") from exc
    header: StreamHeader | None = None
    samples: list[StreamSampleIn] = []
    for number, raw in enumerate(text.split("\n"), start=1):
        raw = raw.strip()
        if not raw:
            continue
        try:
            obj = _DECODE(raw)
        except orjson.JSONDecodeError:
            try:  # the standard decoder tells an out-of-range number (1e999: inf, refused below) from not JSON
                obj = _STRICT_DECODE(raw)
            except ValueError as exc:
                raise _bad("bad-line", f"the line is not JSON: {exc}", number) from exc
        if not isinstance(obj, dict):
            raise _bad("bad-line", "the line is not a JSON object", number)
        if "seq" not in obj:
            if header is not None or samples:
                raise _bad("bad-sample", "a sample needs seq (only the first line may be a header)", number)
            header = parse_header(obj, number)
            continue
        sample = parse_sample(obj, number)
        if samples and sample.seq <= samples[-1].seq:
            raise _bad("seq-not-ascending", "sequence numbers must ascend within a batch", number)
        samples.append(sample)
    return Batch(header or StreamHeader(), samples)


def ranges(seqs: Iterable[int]) -> list[list[int]]:
    """Inclusive [first, last] ranges of the integers ``seqs``."""
    out: list[list[int]] = []
    for s in sorted(set(seqs)):
        if out and s == out[-1][1] + 1:
            out[-1][1] = s
        else:
            out.append([s, s])
    return out


@dataclass(frozen=True)
class StreamPolicy:
    """The live-trip rules' figures (settings ``stream_*`` and ``live_max_minute_age_s``)."""

    engine_off_s: float = 180.0
    max_minute_age_s: float = 600.0
    minute_s: float = MINUTE_S
    grace_s: float = MINUTE_GRACE_S
    #: ``last_sample_at`` is written again only once it is this old [s] (:data:`LAST_SAMPLE_AT_RESOLUTION_S`)
    last_sample_at_resolution_s: float = 0.0

    @classmethod
    def from_settings(cls, settings: Settings) -> StreamPolicy:
        return cls(
            engine_off_s=settings.stream_engine_off_s,
            max_minute_age_s=settings.live_max_minute_age_s,
            last_sample_at_resolution_s=min(
                LAST_SAMPLE_AT_RESOLUTION_S, settings.stream_idle_timeout_s * IDLE_TIMEOUT_SHARE
            ),
        )


@dataclass(frozen=True)
class StoreResult:
    """What a batch did: the acknowledged ranges, samples stored now, samples stored before, samples whose
    number was taken by other content and that were not stored (the Traccar bridge only), and the live trip."""

    acked: list[list[int]]
    stored: int
    already: int
    ignored: int
    trip_id: int | None
    opened: bool = False  # this batch opened the live trip


_VEHICLES = Vehicle.__table__


def lock_vehicle(session: Session, vehicle_id: int) -> None:
    """Serialise the stream writes of one vehicle (module docstring, step 1)."""
    if session.get_bind().dialect.name == "sqlite":
        session.execute(update(_VEHICLES).where(_VEHICLES.c.id == vehicle_id).values(id=_VEHICLES.c.id))
    else:
        session.execute(
            select(_VEHICLES.c.id).where(_VEHICLES.c.id == vehicle_id).with_for_update(key_share=True)
        )


def _running(values: dict[str, float]) -> bool:
    """The engine turns or the car moves (the OBD or the GPS speed)."""
    return any(values.get(c, 0.0) > 0.0 for c in ("rpm", "speed_mps", "gps_speed_mps"))


def _placeholder_sha256(vehicle_id: int, header: StreamHeader) -> str:
    """A unique stand-in for the blob a live trip gets when it closes (no blob has it)."""
    return hashlib.sha256(
        f"live {vehicle_id} {header.feeder} {header.session} {uuid.uuid4()}".encode()
    ).hexdigest()


def stream_filename(feeder: str, session: int) -> str:
    return f"stream-{feeder}-{session}.ndjson"[:255]


def _driver_id(session: Session, fleet_id: int, header: StreamHeader) -> int | None:
    if header.driver_id is None:
        return None
    driver = session.get(Driver, header.driver_id)
    if driver is None or driver.fleet_id != fleet_id:
        raise UnprocessableContent(
            f"driver_id {header.driver_id} is not a driver of this vehicle's fleet.",
            code="bad-header",
            location="line 1",
        )
    return driver.id


def close_live_trip(
    session: Session,
    trip: Trip,
    reason: str,
    *,
    dispatch: Dispatch | None = None,
    publish: Publish | None = None,
) -> bool:
    """End a live trip (the caller holds its vehicle's or its own row lock): no longer live, ``finish_live_trip`` queued,
    a ``trip`` event ``closed``. False when it was not live."""
    if not trip.live:
        return False
    trip.live = False
    session.flush()
    enqueue(session, FINISH_LIVE_TRIP, trip.id, dispatch)
    add_event(
        session,
        trip,
        "trip",
        {
            "state": "closed",
            "reason": reason,
            "status": trip.status,
            "samples_received": trip.samples_received,
        },
        publish,
    )
    return True


def _open_trip(
    session: Session,
    vehicle_id: int,
    fleet_id: int,
    header: StreamHeader,
    t0: float,
    driver_id: int | None,
    dispatch: Dispatch | None,
    publish: Publish | None,
) -> Trip:
    older = session.scalars(  # ids (a Core statement): nearly always none, and no ORM load for none
        select(_TRIPS.c.id).where(
            _TRIPS.c.vehicle_id == vehicle_id,
            _TRIPS.c.feeder_id == header.feeder,
            _TRIPS.c.feeder_session < header.session,
            _TRIPS.c.live.is_(True),
        )
    ).all()
    for trip in (session.get(Trip, trip_id) for trip_id in older):
        close_live_trip(
            session, trip, "a new session of the feeder started", dispatch=dispatch, publish=publish
        )
    trip = Trip(
        fleet_id=fleet_id,
        vehicle_id=vehicle_id,
        driver_id=driver_id,
        status="processing",
        source_format="stream",
        filename=stream_filename(header.feeder, header.session),
        blob_sha256=_placeholder_sha256(vehicle_id, header),
        size_bytes=0,
        started_at=datetime.fromtimestamp(t0, UTC),
        duration_s=0.0,
        segments=[],
        signals={},
        problems=[],
        live=True,
        feeder_id=header.feeder,
        feeder_session=header.session,
        samples_received=0,
        last_sample_unix_s=t0,
    )
    session.add(trip)
    session.flush()
    add_event(
        session, trip, "trip", {"state": "opened", "status": trip.status, "samples_received": 0}, publish
    )
    return trip


def closed_minutes(started_at: datetime | None, t_unix_s: float | None, policy: StreamPolicy) -> int:
    """How many minutes of a trip that started at ``started_at`` have closed once a sample at ``t_unix_s`` [Unix
    s] arrived."""
    if t_unix_s is None or started_at is None:
        return 0
    return max(0, math.floor((t_unix_s - policy.grace_s - started_at.timestamp()) / policy.minute_s))


def _queue_live_minutes(session: Session, trip_id: int, dispatch: Dispatch | None) -> None:
    queued = session.scalar(
        select(exists().where(Job.trip_id == trip_id, Job.kind == SCORE_LIVE_MINUTES, Job.status == "queued"))
    )
    if not queued:
        enqueue(session, SCORE_LIVE_MINUTES, trip_id, dispatch)


def _stored(
    session: Session, vehicle_id: int, feeder: str, seqs: Sequence[int]
) -> dict[int, tuple[float, dict]]:
    rows = session.execute(
        select(StreamSample.seq, StreamSample.unix_s, StreamSample.data).where(
            StreamSample.vehicle_id == vehicle_id,
            StreamSample.feeder_id == feeder,
            StreamSample.seq >= seqs[0],
            StreamSample.seq <= seqs[-1],
        )
    ).all()
    wanted = set(seqs)
    return {seq: (t, data) for seq, t, data in rows if seq in wanted}


@dataclass
class _LiveState:
    """The live-trip columns a batch reads and writes (a Core row, not the ORM ``Trip``: the common batch loads
    and flushes no object)."""

    id: int
    started_at: datetime
    last_sample_unix_s: float | None
    engine_off_since_unix_s: float | None
    driver_id: int | None
    last_sample_at: datetime | None

    @classmethod
    def of(cls, row) -> _LiveState:
        return cls(*row)


#: the trips table (Core statements: no ORM compilation on the hot path)
_TRIPS = Trip.__table__
_LIVE_COLUMNS = tuple(
    _TRIPS.c[name]
    for name in (
        "id",
        "started_at",
        "last_sample_unix_s",
        "engine_off_since_unix_s",
        "driver_id",
        "last_sample_at",
    )
)


def _lock_and_find_trip(session: Session, vehicle_id: int, header: StreamHeader) -> _LiveState | None:
    """The live trip of (feeder, session), locked, or None with the vehicle's row locked (to open one).

    PostgreSQL: the common batch locks the live trip's row alone (``FOR NO KEY UPDATE``, one round trip; a trip
    closed meanwhile no longer matches once the lock is granted). Without one, the vehicle's row is locked, then
    the trip read (and locked) again: under read committed a statement that waited for a row lock still reads
    the other tables as they were when it started, so a trip that the batch holding the lock opened would not be
    seen by a lock-and-join. Lock order: vehicle before trip, or the trip alone (the sweeper and the live-minutes
    job too), so no two orders cross. SQLite: the vehicle's row (the database's write lock) then the read."""
    query = (
        select(*_LIVE_COLUMNS)
        .where(
            _TRIPS.c.vehicle_id == vehicle_id,
            _TRIPS.c.feeder_id == header.feeder,
            _TRIPS.c.feeder_session == header.session,
            _TRIPS.c.live.is_(True),
        )
        .limit(1)
    )
    if session.get_bind().dialect.name != "sqlite":
        query = query.with_for_update(key_share=True)
        row = session.execute(query).first()
        if row is not None:
            return _LiveState.of(row)
    lock_vehicle(session, vehicle_id)
    row = session.execute(query).first()
    return None if row is None else _LiveState.of(row)


def lock_trip(session: Session, trip_id: int) -> None:
    """Serialise changes of one live trip (the batches, the sweeper, the live-minutes job)."""
    if session.get_bind().dialect.name == "sqlite":
        session.execute(update(Trip).where(Trip.id == trip_id).values(id=Trip.id))
    else:
        session.execute(select(Trip.id).where(Trip.id == trip_id).with_for_update(key_share=True))


#: rows per INSERT statement (bind parameters stay far below SQLite's limit)
_INSERT_ROWS = 1000

#: PostgreSQL: the batch as arrays, one statement whatever its length (one prepared plan, little to compile)
_PG_INSERT = text(
    "INSERT INTO stream_samples (vehicle_id, feeder_id, seq, session, unix_s, data, trip_id) "
    "SELECT :vehicle_id, :feeder_id, s.seq, :session, s.unix_s, CAST(s.data AS JSON), :trip_id "
    "FROM unnest(CAST(:seqs AS BIGINT[]), CAST(:unix_s AS DOUBLE PRECISION[]), CAST(:data AS TEXT[])) "
    "AS s(seq, unix_s, data) "
    "ON CONFLICT (vehicle_id, feeder_id, seq) DO NOTHING RETURNING seq"
)


def _insert_new(session: Session, rows: list[dict]) -> set[int]:
    """INSERT … ON CONFLICT DO NOTHING RETURNING seq: the sequence numbers this call stored."""
    if session.get_bind().dialect.name == "postgresql":
        first = rows[0]
        params = {
            "vehicle_id": first["vehicle_id"],
            "feeder_id": first["feeder_id"],
            "session": first["session"],
            "trip_id": first["trip_id"],
            "seqs": [r["seq"] for r in rows],
            "unix_s": [r["unix_s"] for r in rows],
            "data": [_ENCODE(r["data"]) for r in rows],
        }
        return set(session.scalars(_PG_INSERT, params))
    from sqlalchemy.dialects.sqlite import insert as sqlite_insert

    inserted: set[int] = set()
    for i in range(0, len(rows), _INSERT_ROWS):
        statement = (
            sqlite_insert(StreamSample)
            .values(rows[i : i + _INSERT_ROWS])
            .on_conflict_do_nothing(index_elements=["vehicle_id", "feeder_id", "seq"])
            .returning(StreamSample.seq)
        )
        inserted.update(session.scalars(statement))
    return inserted


#: PostgreSQL: the new samples given to the trip their batch opened (an array, not an IN list of parameters)
_PG_GIVE_TRIP = text(
    "UPDATE stream_samples SET trip_id = :trip_id WHERE vehicle_id = :vehicle_id AND feeder_id = :feeder_id "
    "AND seq = ANY(CAST(:seqs AS BIGINT[]))"
)


def _give_trip(session: Session, vehicle_id: int, feeder: str, seqs: list[int], trip_id: int) -> None:
    if session.get_bind().dialect.name == "postgresql":
        params = {"trip_id": trip_id, "vehicle_id": vehicle_id, "feeder_id": feeder, "seqs": seqs}
        session.execute(_PG_GIVE_TRIP, params)
        return
    session.execute(
        update(StreamSample)
        .where(
            StreamSample.vehicle_id == vehicle_id,
            StreamSample.feeder_id == feeder,
            StreamSample.seq.in_(seqs),
        )
        .values(trip_id=trip_id)
    )


def store_batch(
    session: Session,
    vehicle_id: int,
    fleet_id: int,
    batch: Batch,
    *,
    policy: StreamPolicy | None = None,
    dispatch: Dispatch | None = None,
    publish: Publish | None = None,
    conflicts: Literal["refuse", "keep-first"] = "refuse",
    now: datetime | None = None,
) -> StoreResult:
    """Store ``batch`` of vehicle ``vehicle_id`` (of fleet ``fleet_id``) and keep its live trip (module
    docstring); flush only. Round trips in the common case (a live trip, new samples; PostgreSQL): the trip's
    columns read and its row locked, one INSERT … RETURNING, the trip's UPDATE (``samples_received`` added to in
    the statement) — Core statements, no ORM object (the ORM ``Trip`` is loaded only to open or close a trip).

    Raises
    ------
    Conflict
        409 ``seq-conflict``: a sequence number already stored with other content (``conflicts="refuse"``).
    UnprocessableContent
        422 ``bad-header``: the header's driver is not of this fleet.
    """
    policy = policy or StreamPolicy()
    now = now or utcnow()
    header = batch.header
    trip = _lock_and_find_trip(session, vehicle_id, header)
    driver_id = _driver_id(session, fleet_id, header)
    rows = [
        {
            "vehicle_id": vehicle_id,
            "feeder_id": header.feeder,
            "seq": s.seq,
            "session": header.session,
            "unix_s": s.t,
            "data": s.values,
            "trip_id": trip.id if trip is not None else None,
        }
        for s in batch.samples
    ]
    inserted = _insert_new(session, rows) if rows else set()
    ignored = 0
    seen = [s for s in batch.samples if s.seq not in inserted]
    if seen:  # numbers stored before: a resend (the same content) or a conflict
        stored = _stored(session, vehicle_id, header.feeder, [s.seq for s in seen])
        for s in seen:
            if stored.get(s.seq) != (s.t, s.values):
                if conflicts == "refuse":
                    raise Conflict(
                        f"Sequence number {s.seq} of feeder {header.feeder!r} was already stored with other "
                        "content.",
                        code="seq-conflict",
                        location=f"line {s.line}",
                    )
                ignored += 1
    new = [s for s in batch.samples if s.seq in inserted]
    opened = False
    if trip is None and any(_running(s.values) for s in new):
        opened_trip = _open_trip(
            session, vehicle_id, fleet_id, header, min(s.t for s in new), driver_id, dispatch, publish
        )
        trip = _LiveState.of(getattr(opened_trip, c.key) for c in _LIVE_COLUMNS)
        opened = True
        _give_trip(session, vehicle_id, header.feeder, [s.seq for s in new], trip.id)
    if trip is not None:
        _update_trip(session, trip, new, header, driver_id, policy, now, dispatch, publish)
    return StoreResult(
        acked=ranges(s.seq for s in batch.samples),
        stored=len(new),
        already=len(seen) - ignored,
        ignored=ignored,
        trip_id=trip.id if trip is not None else None,
        opened=opened,
    )


def _advance(
    trip: _LiveState, new: list[StreamSampleIn], now: datetime, policy: StreamPolicy
) -> dict[str, Any]:
    """Module docstring, step 4: ``trip`` moved on by its ``new`` samples (``last_sample_unix_s``,
    ``engine_off_since_unix_s``, and ``last_sample_at`` when it is ``policy.last_sample_at_resolution_s`` old) and
    the values its row's UPDATE sets (``samples_received`` as the count to add; ``last_sample_at`` only when it
    changes)."""
    before = trip.last_sample_unix_s
    latest = max(s.t for s in new)
    trip.last_sample_unix_s = latest if before is None else max(before, latest)
    off = trip.engine_off_since_unix_s
    for s in sorted(new, key=lambda s: (s.t, s.seq)):
        if _running(s.values):
            off = None
        elif s.values.get("rpm") == 0.0 and off is None:
            off = s.t
    trip.engine_off_since_unix_s = off
    values = {
        "samples_received": len(new),
        "last_sample_unix_s": trip.last_sample_unix_s,
        "duration_s": max(0.0, trip.last_sample_unix_s - trip.started_at.timestamp()),
        "engine_off_since_unix_s": off,
    }
    at = trip.last_sample_at
    if at is None or (now - at).total_seconds() >= policy.last_sample_at_resolution_s:
        values["last_sample_at"] = trip.last_sample_at = now
    return values


def _next_step(
    trip: _LiveState, before: float | None, header: StreamHeader, policy: StreamPolicy, now: datetime
) -> tuple[str, str | None]:
    """Module docstring, step 5, for ``trip`` after a batch (its last sample time was ``before``): ``("close",
    reason)``, ``("minutes", None)`` (a minute closed: score it live) or ``("none", None)``."""
    off = trip.engine_off_since_unix_s
    if header.end:
        return "close", "the feeder ended the session"
    if off is not None and trip.last_sample_unix_s - off >= policy.engine_off_s:
        return "close", "engine off"
    closed = closed_minutes(trip.started_at, trip.last_sample_unix_s, policy)
    last_end = trip.started_at.timestamp() + closed * policy.minute_s
    if (
        closed > closed_minutes(trip.started_at, before, policy)
        and now.timestamp() - last_end <= policy.max_minute_age_s
    ):
        return "minutes", None
    return "none", None


def _update_trip(
    session: Session,
    trip: _LiveState,
    new: list[StreamSampleIn],
    header: StreamHeader,
    driver_id: int | None,
    policy: StreamPolicy,
    now: datetime,
    dispatch: Dispatch | None,
    publish: Publish | None,
) -> None:
    """Module docstring, steps 4 and 5: one UPDATE of the trip's columns, then (rarely) closing it or queueing
    its live minutes, through the ORM ``Trip``."""
    before = trip.last_sample_unix_s
    values: dict[str, Any] = {}
    if new:
        values = _advance(trip, new, now, policy)
        values["samples_received"] = _TRIPS.c.samples_received + values["samples_received"]
    if driver_id is not None and trip.driver_id != driver_id:
        values["driver_id"] = trip.driver_id = driver_id
    if values:
        session.execute(update(_TRIPS).where(_TRIPS.c.id == trip.id).values(**values))
    step, reason = _next_step(trip, before, header, policy, now)
    if step == "minutes":
        _queue_live_minutes(session, trip.id, dispatch)
    if step != "close":
        return
    row = session.get(Trip, trip.id, populate_existing=True)  # the UPDATE above is not in a loaded object
    close_live_trip(session, row, reason, dispatch=dispatch, publish=publish)


# ------------------------------------------------------------------------------------------ group store (PostgreSQL)
# The parameters go in binary (``%b``): an array of texts in the text format costs the client ≈ 20 µs an element
# to quote, in binary ≈ 1 µs.

#: a valid vehicle token of the hash ``k.h``, looked up by its index (``OFFSET 0`` keeps the planner from turning
#: the lookups into a hash join over a sequential scan of all the tokens, which it chose for small groups: 20 %
#: more CPU per call with a thousand tokens, and growing with them)
_TOKEN_OF = (
    "CROSS JOIN LATERAL (SELECT a.id, a.vehicle_id, a.fleet_id, a.last_used_at FROM api_tokens a "
    "WHERE a.token_hash = k.h AND a.revoked_at IS NULL AND a.vehicle_id IS NOT NULL OFFSET 0) a "
)
#: the items' vehicle tokens and live trips: the trips locked in id order, a trip locked by someone else skipped
#: (its batch takes the per-batch path and waits there), so the group never waits for a row lock
_GROUP_LOCK = (
    "SELECT k.i, a.id, a.vehicle_id, a.fleet_id, a.last_used_at, "
    "t.id, t.started_at, t.last_sample_unix_s, t.engine_off_since_unix_s, t.driver_id, t.last_sample_at "
    "FROM unnest(%b::text[], %b::text[], %b::bigint[]) WITH ORDINALITY AS k(h, f, s, i) "
    + _TOKEN_OF
    + "JOIN trips t ON t.vehicle_id = a.vehicle_id AND t.feeder_id = k.f AND t.feeder_session = k.s AND t.live "
    "ORDER BY t.id FOR NO KEY UPDATE OF t SKIP LOCKED"
)
#: the vehicles of the items without a live trip, locked as :func:`store_batch` locks them to open one (in id
#: order, one locked by someone else skipped)
_GROUP_LOCK_VEHICLES = (
    "SELECT k.i, a.id, a.vehicle_id, a.fleet_id, a.last_used_at "
    "FROM unnest(%b::text[]) WITH ORDINALITY AS k(h, i) "
    + _TOKEN_OF
    + "JOIN vehicles v ON v.id = a.vehicle_id ORDER BY v.id FOR NO KEY UPDATE OF v SKIP LOCKED"
)
#: which of those feeders have a live trip, read once their vehicles are locked (a statement of its own: it sees
#: a trip that another transaction opened and committed while this one waited for nothing); such a batch takes
#: the per-batch path (a trip opened meanwhile, or an older session's trip to close)
_GROUP_LIVE_FEEDERS = (
    "SELECT DISTINCT t.vehicle_id, t.feeder_id FROM trips t "
    "JOIN unnest(%b::int[], %b::text[]) AS u(v, f) ON t.vehicle_id = u.v AND t.feeder_id = u.f WHERE t.live"
)
#: the trips the group opens, in the state :func:`store_batch` leaves a trip its batch opened
_GROUP_OPEN = (
    "INSERT INTO trips (fleet_id, vehicle_id, status, source_format, filename, blob_sha256, size_bytes, "
    "started_at, duration_s, segments, signals, problems, live, feeder_id, feeder_session, samples_received, "
    "last_sample_at, last_sample_unix_s, engine_off_since_unix_s, created_at, updated_at) "
    "SELECT u.fleet, u.v, 'processing', 'stream', u.filename, u.sha, 0, u.started, u.duration, '[]', '{}', '[]', "
    "true, u.f, u.session, u.n, %s, u.last, u.off, %s, %s "
    "FROM unnest(%b::int[], %b::int[], %b::text[], %b::text[], %b::timestamptz[], %b::float8[], %b::text[], "
    "%b::bigint[], %b::int[], %b::float8[], %b::float8[]) "
    "AS u(fleet, v, filename, sha, started, duration, f, session, n, last, off) "
    "RETURNING id, vehicle_id, feeder_id"
)
#: their ``trip`` events ``opened`` (as :func:`_open_trip`'s)
_OPENED = {"state": "opened", "status": "processing", "samples_received": 0}
_GROUP_OPENED_EVENTS = (
    "INSERT INTO live_events (fleet_id, vehicle_id, trip_id, driver_id, kind, data, created_at) "
    "SELECT u.fleet, u.v, u.trip, NULL, 'trip', CAST(%s AS JSON), %s "
    "FROM unnest(%b::int[], %b::int[], %b::int[]) AS u(fleet, v, trip) "
    "RETURNING id, fleet_id, vehicle_id, trip_id"
)
#: one statement: the trips that were live before moved on (``last_sample_at`` set only where it is due,
#: ``touch``: the other rows keep every indexed column, so the update is HOT), and the samples inserted (a row of
#: ``s`` per sample, of ``b`` per batch: its ordinal ``k``). A plain INSERT: a number stored before fails it (a
#: unique violation, the try rolled back), and the try again takes :data:`_GROUP_STORE_RESENDS`, which tells
#: whose (``ON CONFLICT``'s check of the key before each row costs 13 % more, measured)
_GROUP_MOVE = (
    "moved AS (UPDATE trips AS t SET samples_received = t.samples_received + u.n, "
    "last_sample_at = CASE WHEN u.touch THEN %s ELSE t.last_sample_at END, last_sample_unix_s = u.last, "
    "duration_s = u.duration, engine_off_since_unix_s = u.off, updated_at = %s "
    "FROM unnest(%b::int[], %b::int[], %b::float8[], %b::float8[], %b::float8[], %b::bool[]) "
    "AS u(id, n, last, duration, off, touch) WHERE t.id = u.id)"
)
_GROUP_ROWS = (
    "INSERT INTO stream_samples (vehicle_id, feeder_id, seq, session, unix_s, data, trip_id) "
    "SELECT b.v, b.f, s.seq, b.session, s.unix_s, CAST(s.data AS JSON), b.trip "
    "FROM unnest(%b::int[], %b::bigint[], %b::float8[], %b::text[]) AS s(k, seq, unix_s, data) "
    "JOIN unnest(%b::int[], %b::text[], %b::bigint[], %b::int[]) WITH ORDINALITY AS b(v, f, session, trip, k) "
    "USING (k)"
)
_GROUP_STORE = f"WITH {_GROUP_MOVE} {_GROUP_ROWS}"
#: the same with ``ON CONFLICT DO NOTHING``, answered with the count stored per (vehicle, feeder)
_GROUP_STORE_RESENDS = (
    f"WITH {_GROUP_MOVE}, new AS ({_GROUP_ROWS} ON CONFLICT (vehicle_id, feeder_id, seq) DO NOTHING "
    "RETURNING vehicle_id, feeder_id) SELECT vehicle_id, feeder_id, count(*) FROM new GROUP BY vehicle_id, feeder_id"
)
#: the primary key a number stored before violates
_SAMPLES_KEY = "pk_stream_samples"
#: a token's last use, at most once a minute (as app.services.auth), skipped when another transaction has its row
_GROUP_TOKENS = (
    "UPDATE api_tokens SET last_used_at = %s WHERE id IN "
    "(SELECT id FROM api_tokens WHERE id = ANY(%b::int[]) FOR NO KEY UPDATE SKIP LOCKED)"
)

#: a ``score_live_minutes`` job for each trip that has none queued (as :func:`_queue_live_minutes`, under the
#: trip's lock)
_GROUP_JOBS = (
    "INSERT INTO jobs (kind, trip_id, status, attempts, created_at, updated_at) "
    "SELECT %s, u.id, 'queued', 0, %s, %s FROM unnest(%b::int[]) AS u(id) "
    "WHERE NOT EXISTS (SELECT 1 FROM jobs j WHERE j.trip_id = u.id AND j.kind = %s AND j.status = 'queued') "
    "RETURNING id"
)

#: the valid vehicle tokens among hashes (a WebSocket's handshake)
_VEHICLE_TOKENS = (
    "SELECT k.i, a.id, a.vehicle_id, a.fleet_id, a.last_used_at FROM unnest(%b::text[]) WITH ORDINALITY AS k(h, i) "
    + _TOKEN_OF
)


def vehicle_tokens(
    conn, hashes: Sequence[str], now: datetime | None = None
) -> list[tuple[int, int, int] | None]:
    """``(token id, vehicle id, fleet id)`` of each of the token ``hashes`` that is a vehicle's and not revoked,
    else None, in one transaction of the psycopg connection ``conn`` (committed): the tokens' last use written as
    :func:`app.services.auth.authenticate_token` writes it (at most once a minute; a row another transaction
    holds is skipped). The WebSocket handshakes of a fleet reconnecting at once, in one round trip."""
    now = now or utcnow()
    out: list[tuple[int, int, int] | None] = [None] * len(hashes)
    with conn.cursor() as cur:
        cur.execute(_VEHICLE_TOKENS, (list(hashes),))
        due = []
        for k, token_id, vehicle_id, fleet_id, last_used in cur.fetchall():
            out[k - 1] = (token_id, vehicle_id, fleet_id)
            if last_used is None or now - last_used > LAST_USED_RESOLUTION:
                due.append(token_id)
        if due:
            cur.execute(_GROUP_TOKENS, (now, due))
    conn.commit()
    return out


#: an item of :func:`store_group` that the per-batch path (:func:`store_batch`) has to take
FALLBACK = None


@dataclass
class GroupItem:
    """One batch for :func:`store_group`: the hash of its vehicle token and the batch."""

    token_hash: str
    batch: Batch


@dataclass
class _Taken:
    """An item :func:`store_group` stores: its (vehicle, feeder), token, fleet and live trip (``trip.id`` None:
    the group opens it)."""

    key: tuple[int, str]
    fleet_id: int
    token_id: int
    last_used: datetime | None
    trip: _LiveState
    values: dict[str, Any] = field(default_factory=dict)


def _common(batch: Batch) -> bool:
    """A batch :func:`store_group` may take: samples, no end of the session, no driver named."""
    return bool(batch.samples) and not batch.header.end and batch.header.driver_id is None


def store_group(
    conn,
    items: Sequence[GroupItem],
    *,
    policy: StreamPolicy | None = None,
    admit: Callable[[int, int], Exception | None] | None = None,
    dispatch: Dispatch | None = None,
    publish: Publish | None = None,
    now: datetime | None = None,
) -> list[StoreResult | Exception | None]:
    """The common batches of several vehicles stored in one transaction of the psycopg connection ``conn``,
    committed before this returns (PostgreSQL; group commit).

    Per item: its :class:`StoreResult` (committed), an exception to answer (``admit(index, token_id)``'s: the
    rate limit) or :data:`FALLBACK` — the batch is left to :func:`store_batch` (in a transaction of its own):
    whatever is not the common case of a live trip taking new samples or of a first batch opening one (no token
    or a revoked one, the end of a session, a driver, a number stored before, an engine off for long or off with
    no trip, the trip's or the vehicle's row locked by another transaction, a live trip of the feeder's older
    session to close). Nothing of a FALLBACK item is stored here, and a stored item did exactly what
    :func:`store_batch` would have: the same rows, the same trip columns and ``trip`` event, one commit.
    Round trips: the tokens and trips (locked); with first batches, their vehicles (locked), their feeders' live
    trips, one INSERT of the trips and one of their events; one statement that UPDATEs the other trips and
    INSERTs all the samples, (once a minute per token) its last use, (once a minute per trip) the ``score_live_minutes``
    jobs, handed to ``dispatch(job_id)`` once committed, the commit; then ``publish(message)`` of each event. A
    database error is raised (nothing committed, or the commit's fate unknown: a batch sent again is
    acknowledged again, not stored twice).
    """
    policy = policy or StreamPolicy()
    now = now or utcnow()
    out: list[StoreResult | Exception | None] = [FALLBACK] * len(items)
    todo = [i for i, item in enumerate(items) if _common(item.batch)]
    admitted: set[int] = set()
    from psycopg.errors import UniqueViolation

    resends = False  # a number was stored before: tell whose (_GROUP_STORE_RESENDS)
    for _attempt in range(4):  # each try to repeat after the first resend leaves at least one item out
        if not todo:
            break
        try:
            todo = _store_group_once(
                conn, items, todo, policy, admit, admitted, dispatch, publish, now, out, resends
            )
        except UniqueViolation as exc:
            conn.rollback()
            if resends or exc.diag.constraint_name != _SAMPLES_KEY:
                raise
            resends = True
            todo = [i for i in todo if out[i] is FALLBACK]  # not those refused (admit) already
    return out


def _lock_group(cur, items: Sequence[GroupItem], todo: list[int]) -> dict[int, _Taken]:
    """The items of ``todo`` the group can take, locked: those with a live trip, and the first batches whose
    vehicle's lock was granted and whose feeder has no live trip (one item per (vehicle, feeder))."""
    cur.execute(
        _GROUP_LOCK,
        (
            [items[i].token_hash for i in todo],
            [items[i].batch.header.feeder for i in todo],
            [items[i].batch.header.session for i in todo],
        ),
    )
    taken: dict[int, _Taken] = {}
    keys: set[tuple[int, str]] = set()
    for k, token_id, vehicle_id, fleet_id, last_used, *live in cur.fetchall():
        i = todo[k - 1]
        key = (vehicle_id, items[i].batch.header.feeder)
        if key in keys or i in taken:  # two batches of one feeder: the other takes the per-batch path
            continue
        keys.add(key)
        taken[i] = _Taken(key, fleet_id, token_id, last_used, _LiveState(*live))
    first = [i for i in todo if i not in taken and any(_running(s.values) for s in items[i].batch.samples)]
    if not first:
        return taken
    cur.execute(_GROUP_LOCK_VEHICLES, ([items[i].token_hash for i in first],))
    opening: dict[int, tuple] = {}
    for k, token_id, vehicle_id, fleet_id, last_used in sorted(cur.fetchall()):
        i = first[k - 1]
        key = (vehicle_id, items[i].batch.header.feeder)
        if key not in keys:
            keys.add(key)
            opening[i] = (key, fleet_id, token_id, last_used)
    if not opening:
        return taken
    cur.execute(
        _GROUP_LIVE_FEEDERS,
        ([key[0] for key, *_ in opening.values()], [key[1] for key, *_ in opening.values()]),
    )
    live_feeders = set(cur.fetchall())
    for i, (key, fleet_id, token_id, last_used) in opening.items():
        if key not in live_feeders:
            t0 = min(s.t for s in items[i].batch.samples)
            trip = _LiveState(None, datetime.fromtimestamp(t0, UTC), t0, None, None, None)
            taken[i] = _Taken(key, fleet_id, token_id, last_used, trip)
    return taken


def _open_group_trips(
    cur, items: Sequence[GroupItem], opened: list[tuple[int, _Taken]], now: datetime
) -> list[tuple]:
    """INSERT the trips of the items ``opened`` ((index, take); each take's ``trip.id`` set) and their ``trip``
    events: the events' (id, fleet, vehicle, trip)."""
    headers = [items[i].batch.header for i, _ in opened]
    takes = [t for _, t in opened]
    cur.execute(
        _GROUP_OPEN,
        (
            now,
            now,
            now,
            [t.fleet_id for t in takes],
            [t.key[0] for t in takes],
            [stream_filename(h.feeder, h.session) for h in headers],
            [_placeholder_sha256(t.key[0], h) for t, h in zip(takes, headers, strict=True)],
            [t.trip.started_at for t in takes],
            [t.values["duration_s"] for t in takes],
            [h.feeder for h in headers],
            [h.session for h in headers],
            [t.values["samples_received"] for t in takes],
            [t.values["last_sample_unix_s"] for t in takes],
            [t.values["engine_off_since_unix_s"] for t in takes],
        ),
    )
    ids = {(vehicle_id, feeder): trip_id for trip_id, vehicle_id, feeder in cur.fetchall()}
    for t in takes:
        t.trip.id = ids[t.key]
    cur.execute(
        _GROUP_OPENED_EVENTS,
        (
            _ENCODE(_OPENED),
            now,
            [t.fleet_id for t in takes],
            [t.key[0] for t in takes],
            [t.trip.id for t in takes],
        ),
    )
    return cur.fetchall()


def _store_group_once(
    conn, items, todo, policy, admit, admitted, dispatch, publish, now, out, resends: bool
) -> list[int]:
    """One try of :func:`store_group` over the indices ``todo``: committed (returns []), or — ``resends`` — rolled
    back because some batch's numbers were stored before (those items left as FALLBACK; returns the others, to
    try again); without ``resends`` such a batch fails the try (UniqueViolation)."""
    with conn.cursor() as cur:
        taken = _lock_group(cur, items, todo)
        tokens: list[int] = []
        minutes: list[_Taken] = []
        kept: list[int] = []
        for i, take in taken.items():
            batch = items[i].batch
            before = take.trip.last_sample_unix_s
            take.values = _advance(take.trip, batch.samples, now, policy)
            step = _next_step(take.trip, before, batch.header, policy, now)[0]
            if step == "close":
                continue  # the per-batch path closes the trip
            if admit is not None and i not in admitted:
                admitted.add(i)
                refused = admit(i, take.token_id)
                if refused is not None:
                    out[i] = refused
                    continue
            kept.append(i)
            if step == "minutes":
                minutes.append(take)
            if take.last_used is None or now - take.last_used > LAST_USED_RESOLUTION:
                tokens.append(take.token_id)
        if not kept:
            conn.rollback()
            return []
        opened = [(i, taken[i]) for i in kept if taken[i].trip.id is None]
        events = _open_group_trips(cur, items, opened, now) if opened else []
        rows: tuple[list, ...] = ([], [], [], [])
        for k, i in enumerate(kept, start=1):
            for s in items[i].batch.samples:
                rows[0].append(k)
                rows[1].append(s.seq)
                rows[2].append(s.t)
                rows[3].append(_ENCODE(s.values))
        first = {i for i, _ in opened}
        moved = [taken[i] for i in kept if i not in first]  # the trips opened were inserted as they are
        headers = [items[i].batch.header for i in kept]
        cur.execute(
            _GROUP_STORE_RESENDS if resends else _GROUP_STORE,
            (
                now,
                now,
                [t.trip.id for t in moved],
                [t.values["samples_received"] for t in moved],
                [t.values["last_sample_unix_s"] for t in moved],
                [t.values["duration_s"] for t in moved],
                [t.values["engine_off_since_unix_s"] for t in moved],
                ["last_sample_at" in t.values for t in moved],
                *rows,
                [taken[i].key[0] for i in kept],
                [h.feeder for h in headers],
                [h.session for h in headers],
                [taken[i].trip.id for i in kept],
            ),
        )
        if resends:
            stored = {(vehicle_id, feeder): n for vehicle_id, feeder, n in cur.fetchall()}
            seen_before = [i for i in kept if stored.get(taken[i].key, 0) != len(items[i].batch.samples)]
            if seen_before:  # a resend: its numbers need the per-batch path's comparison
                conn.rollback()
                return [i for i in kept if i not in seen_before]
        if tokens:
            cur.execute(_GROUP_TOKENS, (now, tokens))
        jobs = []
        if minutes:
            trip_ids = [t.trip.id for t in minutes]
            cur.execute(_GROUP_JOBS, (SCORE_LIVE_MINUTES, now, now, trip_ids, SCORE_LIVE_MINUTES))
            jobs = [job_id for (job_id,) in cur.fetchall()]
            if jobs:  # announced at the commit, as enqueue does (a separate worker starts them at once)
                cur.execute(f"NOTIFY {JOBS_CHANNEL}")
    conn.commit()
    if dispatch is not None:
        for job_id in jobs:
            dispatch(job_id)
    if publish is not None:
        for event_id, fleet_id, vehicle_id, trip_id in events:
            publish(live_message(event_id, "trip", fleet_id, vehicle_id, trip_id, None, now, _OPENED))
    for i in kept:
        seqs = [s.seq for s in items[i].batch.samples]  # ascending (parse_batch): one range when unbroken
        acked = [[seqs[0], seqs[-1]]] if seqs[-1] - seqs[0] == len(seqs) - 1 else ranges(seqs)
        out[i] = StoreResult(
            acked=acked, stored=len(seqs), already=0, ignored=0, trip_id=taken[i].trip.id, opened=i in first
        )
    return []


def trip_sample_rows(
    session: Session, trip_id: int, t_from: float | None = None, t_to: float | None = None
) -> list[tuple[float, int, dict]]:
    """``(unix_s, seq, data)`` of a trip's samples in time order, optionally within [t_from, t_to) [Unix s]."""
    query = select(StreamSample.unix_s, StreamSample.seq, StreamSample.data).where(
        StreamSample.trip_id == trip_id
    )
    if t_from is not None:
        query = query.where(StreamSample.unix_s >= t_from)
    if t_to is not None:
        query = query.where(StreamSample.unix_s < t_to)
    return [tuple(r) for r in session.execute(query.order_by(StreamSample.unix_s, StreamSample.seq))]


def samples_ndjson(rows: Iterable[tuple[float, int, dict]]) -> bytes:
    """Samples ``(unix_s, seq, data)`` in time order as canonical NDJSON, one line per instant: ``{"unix_s": t,
    <column>: value, ...}`` (samples of the same instant merged, the first value of a column kept; samples without
    a canonical column left out). The NDJSON reader (``app.ingest``) reads it into the trip's canonical trace."""
    lines: list[str] = []
    current_t: float | None = None
    current: dict[str, float] = {}

    def flush() -> None:
        if current:
            lines.append(json.dumps({"unix_s": current_t, **current}, separators=(",", ":")))

    for t, _seq, data in rows:
        if not data:
            continue
        if t != current_t:
            flush()
            current_t, current = t, {}
        for key, value in data.items():
            current.setdefault(key, value)
    flush()
    return ("\n".join(lines) + "\n").encode() if lines else b""
