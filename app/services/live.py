"""Live trips after their samples are stored (:mod:`app.services.stream`): minutes scored as they close, idle
trips closed, a closed trip scored again as a whole.

Job handlers (``fn(session, trip_id, settings)``, registered with :mod:`app.jobs.registry`):

- ``score_live_minutes``: every minute of a live trip that has closed (a sample 0.2 s past its end arrived),
  has no row yet and ended less than ``live_max_minute_age_s`` ago (at most :data:`MAX_MINUTES_PER_RUN`, the
  latest) is scored by :func:`app.engine.live_minute.score_live_minute` on its samples and the
  :data:`WARMUP_S` before it, read through ``app.ingest`` exactly like an upload (the vehicle's profile and
  column mappings), with the vehicle's profile, the fleet's active fuel model, the driver's stored statistics
  and the fleet's eco library — or, when the vehicle has an active calibration
  (:mod:`app.services.vehicle_calibration`, read once per run), with that calibration as the whole-trip scoring
  uses it (the row's ``calibration_version`` and ``provisional`` as there). Its ``minute_scores`` row (``explanation.live`` true, the recursive ACC estimate
  in ``explanation.acc``), the trip's totals and a ``minute`` event are written under the trip's row lock, and
  only while the trip is still live; a minute whose samples cannot be scored gets an unscored row saying why.
- ``finish_live_trip`` (a trip that stopped being live): its samples become the raw blob (canonical NDJSON,
  :func:`app.services.stream.samples_ndjson`) and, through the same reader as an upload, the canonical trace
  Parquet; the trip takes the trace's figures (start, duration, distance, fuel, segments, signals, problems) and
  is scored like an upload (:func:`app.services.scoring.score_stored_trip`, which replaces the live minute rows
  with the whole-trip ones). A ``trip`` event says ``scored`` or ``failed``. Samples that cannot make a trace
  (no speed, nothing but engine-off samples) fail the trip with the reader's reason; samples identical to another
  trip of the vehicle (a log streamed twice) reject it, naming that trip.

:func:`close_idle_trips` (run by :class:`LiveSweeper` in every API process) closes the live trips without a new
sample for ``stream_idle_timeout_s`` and deletes live events older than ``live_event_retention_s``.
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
import time
from dataclasses import replace
from datetime import UTC, datetime, timedelta
from types import SimpleNamespace
from typing import Any

from sqlalchemy import delete, select
from sqlalchemy.orm import Session, sessionmaker

from app.blobstore import BlobStore
from app.config import Settings
from app.db import after_rollback, unit_of_work
from app.engine import vehicle as engine_vehicle
from app.engine.live_minute import score_live_minute
from app.ingest import IngestError, read_trace
from app.jobs.registry import register_handler
from app.jobs.runner import Dispatch
from app.models import MinuteScore, Trip, Vehicle, utcnow
from app.services import eco_library as eco_library_service
from app.services import fuel_models as fuel_model_service
from app.services import vehicle_calibration as vehicle_calibration_service
from app.services.live_events import Publish, add_event, prune_events, publisher_for
from app.services.scoring import driver_label, minute_score_rows, score_stored_trip
from app.services.stream import (
    FINISH_LIVE_TRIP,
    SCORE_LIVE_MINUTES,
    StreamPolicy,
    close_live_trip,
    closed_minutes,
    lock_trip,
    samples_ndjson,
    trip_sample_rows,
)
from app.services.trip_totals import write_trip_totals
from app.services.trips import Storage, apply_trace_meta, upload_options

log = logging.getLogger(__name__)

#: seconds of samples before a minute that settle the causal filter [s]
WARMUP_S = 5.0
#: a backlog is not scored minute by minute: at most this many minutes per run, the latest
MAX_MINUTES_PER_RUN = 5


def _iso(unix_s: float) -> str:
    return datetime.fromtimestamp(unix_s, UTC).isoformat().replace("+00:00", "Z")


def _f(x: Any) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


def _unscored_row(trip: Trip, index: int, minute_s: float, reason: str) -> MinuteScore:
    return MinuteScore(
        trip_id=trip.id,
        minute_index=index,
        t_start_s=index * minute_s,
        leaf="unscored",
        reason=reason,
        explanation={"reasons": [], "t_end_s": (index + 1) * minute_s, "live": True},
        fuel_source="none",
    )


class _MinuteContext:
    """What every minute of one run shares: the car, the fuel model, the driver's statistics, the library, and
    the vehicle's active calibration (None without one: a minute never calibrates the car itself)."""

    def __init__(self, session: Session, trip: Trip) -> None:
        self.car = session.get(Vehicle, trip.vehicle_id)
        self.profile = engine_vehicle.load_profile(self.car.profile)
        self.active = fuel_model_service.active_fuel_model(session, trip.fleet_id)
        self.prior = None
        if trip.driver_id is not None:
            self.prior = fuel_model_service.driver_stats_excluding(
                session, trip.driver_id, self.active.row.id, self.active.formula, exclude_trip_id=trip.id
            )
        self.library = eco_library_service.load_eco_library(
            session, trip.fleet_id, self.car.vehicle_class, exclude_trip_id=trip.id
        )
        self.options = upload_options(session, self.car, dbc=False)  # the stream's samples are NDJSON
        self.label = driver_label(trip)
        self.calibration, warning = vehicle_calibration_service.scoring_calibration(
            session, trip, None, driver=self.label, segments=None, self_calibrate=False
        )
        if warning is not None:
            log.warning("live minutes of trip %s: %s", trip.id, warning)


def _score_minute(session: Session, trip: Trip, index: int, ctx: _MinuteContext, policy: StreamPolicy):
    """(minute row, event data) of minute ``index`` of a live trip."""
    t0 = trip.started_at.timestamp()
    start = t0 + index * policy.minute_s
    rows = trip_sample_rows(session, trip.id, start - WARMUP_S, start + policy.minute_s)
    data = samples_ndjson(rows)
    acc: dict[str, Any] = {}
    try:
        if not data:
            raise ValueError("no samples in this minute")
        trace = read_trace(data, "live-minute.ndjson", "ndjson", options=ctx.options)
        first = next(t for t, _, d in rows if d)
        live = score_live_minute(
            trace.data,
            ctx.profile,
            ctx.active.model,
            ctx.library,
            minute_start_s=start - first,
            driver_stats=ctx.prior,
            driver=ctx.label,
            fuel_source=trace.meta.fuel_source,
            calibration=None if ctx.calibration is None else ctx.calibration.calibration,
        )
    except IngestError as exc:
        row = _unscored_row(trip, index, policy.minute_s, f"live: {exc.detail}")
    except ValueError as exc:
        row = _unscored_row(trip, index, policy.minute_s, f"live: {exc}")
    except Exception as exc:  # a live minute never fails its trip; the whole-trip score says more
        log.exception("live minute %s of trip %s could not be scored", index, trip.id)
        row = _unscored_row(trip, index, policy.minute_s, f"live: {type(exc).__name__}: {exc}"[:500])
    else:
        minute = replace(
            live.minute,
            index=index,
            t_start_s=first + live.minute.t_start_s - t0,
            t_end_s=first + live.minute.t_end_s - t0,
        )
        scored = SimpleNamespace(minutes=(minute,), totals={})
        [row] = minute_score_rows(trip.id, scored, ctx.active.row, ctx.calibration)
        acc = {
            "time_gap_s": _f(live.time_gap_s),
            "standstill_gap_m": _f(live.standstill_gap_m),
            "samples": live.acc_samples,
        }
        row.explanation = {**row.explanation, "live": True, "acc": acc}
    explanation = row.explanation or {}
    event = {
        "minute_index": index,
        "t_start": _iso(start),
        "t_end": _iso(start + policy.minute_s),
        "t_end_unix_s": start + policy.minute_s,
        "leaf": row.leaf,
        "ratio": row.ratio,
        "model_ratio": row.model_ratio,
        "reason": row.reason,
        "observed_l": row.observed_l,
        "eco_l": row.eco_l,
        "mean_speed_kmh": explanation.get("mean_speed_kmh"),
        "reasons": explanation.get("reasons", []),
        "acc": acc or None,
        "live": True,
    }
    return row, event


@register_handler(SCORE_LIVE_MINUTES)
def score_live_minutes_job(session: Session, trip_id: int, settings: Settings) -> None:
    """Job handler of ``score_live_minutes`` (module docstring)."""
    trip = session.get(Trip, trip_id)
    if trip is None or not trip.live or trip.started_at is None:
        return
    policy = StreamPolicy.from_settings(settings)
    t0 = trip.started_at.timestamp()
    closed = closed_minutes(trip.started_at, trip.last_sample_unix_s, policy)
    have = set(session.scalars(select(MinuteScore.minute_index).where(MinuteScore.trip_id == trip.id)))
    now = time.time()
    todo = [
        k
        for k in range(closed)
        if k not in have and now - (t0 + (k + 1) * policy.minute_s) <= policy.max_minute_age_s
    ][-MAX_MINUTES_PER_RUN:]
    if not todo:
        return
    try:
        ctx = _MinuteContext(session, trip)
    except (ValueError, KeyError, FileNotFoundError, TypeError) as exc:
        log.warning("live minutes of trip %s not scored: %s", trip.id, exc)
        return
    scored = [_score_minute(session, trip, k, ctx, policy) for k in todo]

    lock_trip(session, trip.id)
    session.refresh(trip)
    if not trip.live:
        return  # closed meanwhile: the whole-trip score follows
    have = set(session.scalars(select(MinuteScore.minute_index).where(MinuteScore.trip_id == trip.id)))
    publish = publisher_for(settings)
    for row, event in scored:
        if row.minute_index in have:
            continue
        session.add(row)
        session.flush()
        add_event(session, trip, "minute", event, publish)
    write_trip_totals(trip, session.scalars(select(MinuteScore).where(MinuteScore.trip_id == trip.id)).all())
    session.flush()


def _fail(session: Session, trip: Trip, status: str, error: str, publish: Publish | None) -> None:
    session.execute(delete(MinuteScore).where(MinuteScore.trip_id == trip.id))
    write_trip_totals(trip, [])
    trip.status = status
    trip.error = error
    session.flush()
    add_event(session, trip, "trip", {"state": "failed", "status": status, "error": error}, publish)


@register_handler(FINISH_LIVE_TRIP)
def finish_live_trip_job(session: Session, trip_id: int, settings: Settings) -> None:
    """Job handler of ``finish_live_trip`` (module docstring)."""
    trip = session.get(Trip, trip_id)
    if trip is None or trip.live:
        return
    publish = publisher_for(settings)
    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    car = session.get(Vehicle, trip.vehicle_id)
    data = samples_ndjson(trip_sample_rows(session, trip.id))
    if not data:
        _fail(session, trip, "failed", "The stream gave no sample with a canonical column.", publish)
        return
    try:
        trace = read_trace(data, trip.filename, "ndjson", options=upload_options(session, car, dbc=False))
    except IngestError as exc:
        _fail(session, trip, "failed", f"The streamed samples do not make a trace: {exc.detail}", publish)
        return
    sha256 = hashlib.sha256(data).hexdigest()
    twin = session.scalar(
        select(Trip.id).where(
            Trip.vehicle_id == trip.vehicle_id, Trip.blob_sha256 == sha256, Trip.id != trip.id
        )
    )
    if twin is not None:
        _fail(session, trip, "rejected", f"The same samples were already stored as trip {twin}.", publish)
        return
    trace_path = storage.trace_path(trip.id)
    new_blob = False

    def undo_files() -> None:
        trace_path.unlink(missing_ok=True)
        if new_blob:
            storage.blobs.delete(sha256)

    after_rollback(session, undo_files)  # before the first write: a full disk at the trace takes the blob too
    _, new_blob = storage.blobs.put(data)
    trip.trace_sha256 = storage.write_trace(trip.id, trace.data)
    meta = trace.meta
    trip.blob_sha256 = sha256
    trip.size_bytes = len(data)
    trip.started_at = meta.started_at or trip.started_at
    apply_trace_meta(trip, meta)
    trip.status = "processing"
    trip.error = None
    session.flush()
    try:
        with session.begin_nested():
            score_stored_trip(session, storage, trip.id)
    except Exception as exc:  # noqa: BLE001 - any scoring failure fails the trip, its trace stays for a re-score
        log.warning("streamed trip %s could not be scored: %s", trip_id, exc)
        session.refresh(trip)
        _fail(session, trip, "failed", f"{type(exc).__name__}: {exc}"[:2000], publish)
        return
    session.refresh(trip)
    add_event(
        session,
        trip,
        "trip",
        {
            "state": "scored",
            "status": trip.status,
            "samples_received": trip.samples_received,
            "minutes": {
                "green": trip.minutes_green,
                "yellow": trip.minutes_yellow,
                "red": trip.minutes_red,
                "unscored": trip.minutes_unscored,
            },
        },
        publish,
    )


def close_idle_trips(
    factory: sessionmaker[Session], settings: Settings, dispatch: Dispatch | None = None, now=None
) -> list[int]:
    """Close the live trips without a new sample for ``settings.stream_idle_timeout_s``; returns their ids."""
    now = now or utcnow()
    cutoff = now - timedelta(seconds=settings.stream_idle_timeout_s)
    with factory() as session:
        idle = session.execute(
            select(Trip.id, Trip.vehicle_id).where(Trip.live.is_(True), Trip.last_sample_at < cutoff)
        ).all()
    closed = []
    publish = publisher_for(settings)
    for trip_id, _vehicle_id in idle:
        with unit_of_work(factory) as session:
            lock_trip(session, trip_id)
            trip = session.get(Trip, trip_id, populate_existing=True)
            if trip is None or not trip.live or trip.last_sample_at is None or trip.last_sample_at >= cutoff:
                continue
            reason = f"no new sample for {settings.stream_idle_timeout_s:g} s"
            if close_live_trip(session, trip, reason, dispatch=dispatch, publish=publish):
                closed.append(trip_id)
    return closed


_warm_up_started = threading.Event()


def warm_up_in_background() -> None:
    """Score a synthetic minute once per process in a daemon thread, so that the first live minute does not pay
    for loading the compiled kernels (about a second); called when a live trip opens (its first minute closes a
    minute later)."""
    if _warm_up_started.is_set():
        return
    _warm_up_started.set()

    def run() -> None:
        import numpy as np

        from app.engine.synth.traffic import make_trip

        try:
            trace, _ = make_trip("urban", 65.0, rng=np.random.default_rng(0))
            score_live_minute(trace, minute_start_s=float(trace.index[0]))
        except Exception:
            log.exception("live scoring warm-up failed")

    threading.Thread(target=run, name="ecoleaf-live-warm-up", daemon=True).start()


class LiveSweeper:
    """A daemon thread closing idle live trips every ``settings.live_sweep_s`` (and pruning old live events)."""

    def __init__(self, factory: sessionmaker[Session], settings: Settings, dispatch: Dispatch | None) -> None:
        self.factory = factory
        self.settings = settings
        self.dispatch = dispatch
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_prune = 0.0

    def start(self) -> None:
        if self.settings.live_sweep_s <= 0 or self._thread is not None:
            return
        self._thread = threading.Thread(target=self._loop, name="ecoleaf-live-sweeper", daemon=True)
        self._thread.start()

    def sweep(self) -> list[int]:
        closed = close_idle_trips(self.factory, self.settings, self.dispatch)
        if time.monotonic() - self._last_prune > 60.0:
            self._last_prune = time.monotonic()
            with unit_of_work(self.factory) as session:
                prune_events(session, self.settings.live_event_retention_s)
        return closed

    def _loop(self) -> None:
        while not self._stop.wait(self.settings.live_sweep_s):
            try:
                self.sweep()
            except Exception:
                log.exception("live sweeper: closing idle trips failed")

    def shutdown(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
