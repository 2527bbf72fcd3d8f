"""Scoring a stored trip: from a queued ``score_trip`` job to minute leaves, driver state and library candidates.

``score_trip_job(session, trip_id, settings)`` (registered for the ``score_trip`` job kind) loads the trip, its
vehicle (profile, class) and driver, reads the canonical trace the upload stored (Parquet under
``<data_dir>/traces``; the raw blob is re-parsed if the Parquet file is gone), loads the fleet's active
fuel model (the thesis default model 42 when none, see :mod:`app.services.fuel_models`), the driver's
accumulated statistics under it and the eco library of fleet + vehicle class, and runs the pure
``app.engine.pipeline.score_trip``. Everything is then written in the caller's transaction (flush only;
the job runner commits):

- ``minute_scores`` and ``acc_calibrations`` of the trip: deleted, then inserted (re-scoring replaces); each
  minute's ``fuel_source`` is the trip's (``trips.fuel_source``, set at upload) where it has fuel, else none;
  an ACC window is stored with ``refused`` (not fitted) or, fitted, with ``flag`` (not trusted, the reason in
  words: ``car_following.AccCalibration.flag``), which keeps it out of the driver's summary;
- ``driver_stats``: this trip's share of the driver's sufficient statistics upserted (its ``driver_trip_stats``
  row) and the total updated by the difference;
- ``driver_effects``: the random effects used for this trip (BLUP with a fitted model, zeros with the
  built-in one) upserted;
- ``eco_library_entries``: the trip's candidates (minutes with ratio < 1.0) replaced;
- ``<data_dir>/traces/<trip_id>.eco.parquet``: the eco-driver's simulated trajectory for the dashboard's
  plots (:mod:`app.services.trajectories`), replaced;
- ``trips``: status ``scored``, ``error`` cleared, scoring warnings in ``problems`` (prefixed
  ``"scoring: "`` and replaced on every run); the totals of the new minute rows (leaf counts, observed, eco and
  saved litres, scored distance: :func:`app.services.trip_totals.write_trip_totals`) and the data-quality grade
  and report of the trace with these minute results (:func:`app.services.quality.write_trip_quality`).

``minute_scores.explanation`` (JSON, no NaN) holds ``reasons`` [{message, litres [l]}], ``t_end_s`` [s],
``predicted_observed_l`` [l], ``distance_m`` and ``eco_distance_m`` [m], ``mean_speed_kmh`` [km/h],
``min_eco_gap_m`` [m] (None without a leader: free-flow eco cruise), ``eco_entry`` (the eco ACC parameters
used, ``EcoEntry.to_dict()``), ``candidate`` (bool), ``fuel_model`` {id, version, method} (the fleet's model) and,
when the minute was scored with a vehicle calibration, ``calibration`` {source ``vehicle`` | ``trip``, version,
engine_version, provisional, fuel_model, replay_error_pct}.

**Vehicle calibrations** (:mod:`app.services.vehicle_calibration`): a vehicle with an active calibration is
scored with it — the eco car is the calibrated vehicle and both sides of the ratio use its fuel model (the
engine's ``pipeline.score_trip(calibration=...)``, the path of ``ecoleaf score --vehicle-calibration``); without
one (and ``calibration_self_calibrate``), with the trip's own calibration (``--self-calibrate``), its minutes
``provisional``. The minute rows store ``calibration_version`` (the vehicle's version; None for the trip's own
or none) and ``provisional``. The driver's fleet-model statistics and random effects are kept as before. Called
by the job (with its settings), a scored trip may queue a ``calibrate_vehicle`` job of its vehicle
(:func:`app.services.vehicle_calibration.enqueue_if_due`).

The fleet-wide reports sum those trip totals; a trip's own summary sums its minute rows with the same helper.
A trace that cannot be scored raises :class:`ScoringError` with the reason in plain words;
the runner then marks both the job and the trip ``failed`` with that message (after the class name).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import numpy as np
import pandas as pd
from sqlalchemy import and_, delete, insert, or_, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.blobstore import BlobStore
from app.config import Settings
from app.engine import lmm, pipeline, signals, vehicle
from app.engine.eco_driver import ScoreConfig, TripScore
from app.ingest import IngestError, read_trace
from app.ingest.registry import READERS
from app.jobs.registry import SCORE_TRIP, register_handler
from app.jobs.runner import enqueue_scoring
from app.metrics import ENGINE_CPU_SECONDS
from app.models import SCORING_KINDS, AccCalibration, DriverEffects, Job, MinuteScore, Trip, Vehicle
from app.serialize import json_safe
from app.services import eco_library as eco_library_service
from app.services import fuel_models as fuel_model_service
from app.services import vehicle_calibration as vehicle_calibration_service
from app.services.quality import write_trip_quality
from app.services.trajectories import write_eco_trajectory
from app.services.trip_totals import write_trip_totals
from app.services.trips import Storage, upload_options

PROBLEM_PREFIX = "scoring: "


class ScoringError(ValueError):
    """A trip that cannot be scored; the message says why in plain words."""


def driver_label(trip: Trip) -> str:
    """Group label of the trip's driver in the engine (statistics group and eco-library source)."""
    return f"driver:{trip.driver_id}" if trip.driver_id is not None else f"vehicle:{trip.vehicle_id}"


def read_stored_trace(
    storage: Storage,
    trip: Trip,
    options: dict[str, object] | Callable[[], dict[str, object]] | None = None,
    columns: tuple[str, ...] | list[str] | None = None,
) -> pd.DataFrame:
    """The trip's canonical trace: the stored Parquet, else the raw upload parsed again (with ``options``,
    the upload's: :func:`app.services.trips.upload_options`, or a function returning them, called only when
    the raw upload is read: the Parquet needs none). With ``columns``, only those of them the stored Parquet
    has are decoded (:meth:`~app.services.trips.Storage.read_trace`); a raw upload is parsed whole.

    Both are checked against their SHA-256 (the trace's ``trips.trace_sha256``, the blob's address): a file whose
    bytes changed raises :class:`app.errors.CorruptFile` naming it and both checksums, so nothing is scored from
    it (a job then fails with that message on the job and the trip).
    """
    path = storage.trace_path(trip.id)
    if path.exists():
        return storage.read_trace(trip, columns)
    if not storage.blobs.exists(trip.blob_sha256):
        raise ScoringError(
            f"The trace of trip {trip.id} is no longer stored (neither {path.name} nor the raw "
            "upload exists), so it cannot be scored."
        )
    fmt = trip.source_format if trip.source_format in READERS else None
    if callable(options):
        options = options()
    try:
        return read_trace(storage.blobs.read(trip.blob_sha256), trip.filename, fmt, options=options).data
    except IngestError as exc:
        raise ScoringError(f"The raw upload of trip {trip.id} could not be read again: {exc.detail}") from exc


def _plain_engine_error(exc: ValueError, trace_df: pd.DataFrame) -> str:
    text = str(exc)
    if "speed_mps" in text:
        present = ", ".join(map(str, trace_df.columns)) or "none"
        return (
            f"The trace has no usable vehicle speed (speed_mps), which every minute's comparison needs; "
            f"signals present: {present}."
        )
    return f"The trace could not be scored: {text}"


def trip_fuel_dataset(trace_df: pd.DataFrame, profile, driver: str) -> signals.FuelDataset:
    """The trip's 1 Hz fuel-model dataset (thesis §3.3) with its vehicle's cylinders and fuel density.

    The one way a stored trip becomes fuel-model rows: the driver's statistics (:func:`trip_fuel_stats`) and
    fleet fits (:mod:`app.services.fuel_model_fits`) both use it. Raises ValueError (a missing signal) in words.
    """
    return signals.build_fuel_dataset(
        trace_df,
        cylinders=int(profile.cylinders),
        fuel_density_g_per_l=float(profile.fuel_density_g_per_l),
        driver=driver,
    )


def trip_fuel_stats(
    dataset: signals.FuelDataset | ValueError, formula: str, driver: str
) -> tuple[Any, str | None]:
    """This trip's sufficient statistics of its fuel-model dataset (:func:`trip_fuel_dataset`, thesis §3.3)
    over ``formula``'s columns; ``dataset`` is the ValueError that building it raised when it could not be.

    Returns (``lmm.GroupStats`` or None, warning or None): None when the trace yields no fuel-model rows
    (no fuel signal, no pedal, all rows filtered out).
    """
    if isinstance(dataset, ValueError):
        return None, f"driver statistics not updated: {dataset}"
    if dataset.n_out == 0:
        return None, "driver statistics not updated: no fuel-model rows left after the filter rules"
    parsed = lmm.parse_formula(formula)
    try:
        stats = lmm.group_stats(dataset.data.assign(**{parsed.group: driver}), parsed).get(driver)
    except ValueError as exc:
        return None, f"driver statistics not updated: {exc}"
    return stats, None


def _f(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def minute_score_rows(trip_id: int, result: TripScore, model_row, calibration=None) -> list[MinuteScore]:
    """The minute rows of ``result`` as ORM objects (:func:`_minute_values`; the live minutes add to them)."""
    return [MinuteScore(**values) for values in _minute_values(trip_id, result, model_row, calibration)]


def _minute_values(trip_id: int, result: TripScore, model_row, calibration=None) -> list[dict[str, Any]]:
    """The ``minute_scores`` rows of ``result`` (column → value); ``calibration`` (a
    ``vehicle_calibration.ScoringCalibration``) when the trip was scored with one."""
    rows = []
    note = None
    if calibration is not None:
        note = {**calibration.explanation(), "replay_error_pct": _f(result.totals.get("replay_error_pct"))}
    for m in result.minutes:
        d = m.to_dict()
        explanation = {
            "reasons": d["explanation"],
            "t_end_s": d["t_end_s"],
            "predicted_observed_l": d["predicted_observed_l"],
            "distance_m": d["distance_m"],
            "eco_distance_m": d["eco_distance_m"],
            "mean_speed_kmh": d["mean_speed_kmh"],
            "min_eco_gap_m": d["min_eco_gap_m"],
            "eco_entry": d["eco_entry"],
            "candidate": d["candidate"] is not None,
            "fuel_model": {"id": model_row.id, "version": model_row.version, "method": model_row.method},
        }
        if note is not None:
            explanation["calibration"] = note
        rows.append(
            {
                "trip_id": trip_id,
                "minute_index": int(m.index),
                "t_start_s": float(m.t_start_s),
                "observed_l": _f(m.observed_l),
                "eco_l": _f(m.eco_l),
                "model_ratio": _f(m.model_ratio),
                "ratio": _f(m.ratio),
                "leaf": m.leaf,
                "reason": m.reason,
                "explanation": json_safe(explanation),
                "fuel_source": m.fuel_source,
                "calibration_version": None if calibration is None else calibration.version,
                "provisional": bool(getattr(m, "provisional", False)),
            }
        )
    return rows


def _calibration_rows(trip_id: int, result: TripScore) -> list[dict[str, Any]]:
    """The ``acc_calibrations`` rows of ``result`` (column → value)."""
    rows = []
    for m in result.minutes:
        cal = m.calibration
        if cal is None:
            continue
        beta = None if cal.refused else [_f(b) for b in np.asarray(cal.beta, dtype=float)]
        if beta is not None and any(b is None for b in beta):
            beta = None
        rows.append(
            {
                "trip_id": trip_id,
                "minute_index": int(m.index),
                "window_start_s": float(cal.t_start_s),
                "window_s": float(cal.t_end_s - cal.t_start_s),
                "beta": beta,
                "time_gap_s": _f(cal.time_gap_s),
                "standstill_gap_m": _f(cal.standstill_gap_m),
                "rmse_m": _f(cal.rmse_gap_m),
                "refused": cal.refused,
                "flag": None if cal.refused else cal.flag,
            }
        )
    return rows


def _insert_all(session: Session, model, rows: list[dict[str, Any]]) -> None:
    """Insert ``rows`` (column → value) of ``model``'s table as one Core executemany: nothing reads their ids,
    and ORM objects (and the ORM's multi-row INSERT ... RETURNING) cost more CPU than the statement itself."""
    if rows:
        session.execute(insert(model.__table__), rows)


def _built(dataset: signals.FuelDataset | ValueError | None) -> signals.FuelDataset | None:
    """The fuel dataset for the engine: None when it was not built or could not be (the engine then tries
    itself and says why in its warnings)."""
    return None if isinstance(dataset, ValueError) else dataset


def _upsert_effects(session: Session, driver_id: int, fuel_model_id: int, effects: dict[str, Any]) -> None:
    query = select(DriverEffects).where(
        DriverEffects.driver_id == driver_id, DriverEffects.fuel_model_id == fuel_model_id
    )
    row = session.scalars(query.with_for_update()).first()
    if row is None:
        try:
            with session.begin_nested():
                session.add(DriverEffects(driver_id=driver_id, fuel_model_id=fuel_model_id, effects=effects))
                session.flush()
            return
        except IntegrityError:
            # another worker stored this driver's effects first: overwrite them with this trip's
            row = session.scalars(query.with_for_update()).one()
    row.effects = effects
    session.flush()


def score_stored_trip(
    session: Session,
    storage: Storage,
    trip_id: int,
    config: ScoreConfig | None = None,
    *,
    settings: Settings | None = None,
    self_calibrate: bool | None = None,
) -> TripScore:
    """Score trip ``trip_id`` from its stored trace and persist the results in ``session`` (module docstring).

    ``self_calibrate``: score a vehicle without an active calibration with the trip's own (default
    ``settings.calibration_self_calibrate``; without settings: off). With ``settings`` (the job), a
    calibration of the vehicle is queued when enough new data arrived.

    Raises
    ------
    ScoringError
        The trip does not exist, its trace is gone, or the trace cannot be scored (reason in plain words).
    """
    # One scoring of a trip at a time: a second job of the same trip (a re-read, a re-score queued in the same
    # moment) waits here for this one's commit instead of inserting its minutes beside this one's (PostgreSQL's
    # row lock; SQLite runs one writer at a time anyway).
    trip = session.scalars(select(Trip).where(Trip.id == trip_id).with_for_update()).first()
    if trip is None:
        raise ScoringError(f"Trip {trip_id} does not exist.")
    car = session.get(Vehicle, trip.vehicle_id)
    if car is None:
        raise ScoringError(f"The vehicle of trip {trip_id} does not exist.")
    try:
        profile = vehicle.load_profile(car.profile)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        raise ScoringError(f"Vehicle {car.name!r} has the unknown profile {car.profile!r}: {exc}") from exc
    trace_df = read_stored_trace(storage, trip, lambda: upload_options(session, car))
    try:
        active = fuel_model_service.active_fuel_model(session, trip.fleet_id)
    except (TypeError, ValueError) as exc:
        raise ScoringError(f"The fleet's active fuel model cannot be used: {exc}") from exc
    label = driver_label(trip)
    prior = None
    fuel_dataset: signals.FuelDataset | ValueError | None = None
    if trip.driver_id is not None:
        # built once: the driver's statistics and (an LMM fit) the engine's random effects read it
        try:
            fuel_dataset = trip_fuel_dataset(trace_df, profile, label)
        except ValueError as exc:
            fuel_dataset = exc
        prior = fuel_model_service.driver_stats_excluding(
            session, trip.driver_id, active.row.id, active.formula, exclude_trip_id=trip.id
        )
    library = eco_library_service.load_eco_library(
        session, trip.fleet_id, car.vehicle_class, exclude_trip_id=trip.id
    )
    segments = [(seg["t_start_s"], seg["t_end_s"]) for seg in trip.segments or ()] or None
    if self_calibrate is None:
        self_calibrate = settings is not None and settings.calibration_self_calibrate
    vcal, vcal_warning = vehicle_calibration_service.scoring_calibration(
        session, trip, trace_df, driver=label, segments=segments, self_calibrate=self_calibrate
    )
    engine_cpu = time.thread_time()
    try:
        result = pipeline.score_trip(
            trace_df,
            profile,
            active.model,
            prior,
            library,
            driver=label,
            fuel_source=trip.fuel_source,
            segments=segments,
            calibration=None if vcal is None else vcal.calibration,
            fuel_dataset=_built(fuel_dataset),
            config=config or ScoreConfig(),
        )
    except ValueError as exc:
        raise ScoringError(_plain_engine_error(exc, trace_df)) from exc
    finally:
        ENGINE_CPU_SECONDS.inc(time.thread_time() - engine_cpu)

    warnings = list(result.warnings)
    if vcal_warning is not None:
        warnings.append(vcal_warning)
    fleet_effects = result.random_effects
    if vcal is not None and trip.driver_id is not None:
        # the calibration's driver intercept scored the trip; the driver's fleet-model effects stay the fleet's
        fleet_effects, _, _ = pipeline.driver_random_effects(
            active.model, trace_df, profile, label, prior, fuel_dataset=_built(fuel_dataset)
        )
    if trip.driver_id is not None:
        trip_stats, warning = trip_fuel_stats(fuel_dataset, active.formula, label)
        if warning is not None and not any(w.startswith("driver statistics not updated") for w in warnings):
            warnings.append(warning)
        stats_row = fuel_model_service.save_driver_trip_stats(
            session, trip.driver_id, active.row.id, trip.id, trip_stats
        )
        total = fuel_model_service.stats_of_total(stats_row, active.formula)
        effects = fuel_model_service.random_effects_record(active.model, fleet_effects, total, trip.id)
        _upsert_effects(session, trip.driver_id, active.row.id, effects)

    session.execute(delete(MinuteScore).where(MinuteScore.trip_id == trip.id))
    session.execute(delete(AccCalibration).where(AccCalibration.trip_id == trip.id))
    session.flush()
    minute_rows = _minute_values(trip.id, result, active.row, vcal)
    _insert_all(session, MinuteScore, minute_rows)
    _insert_all(session, AccCalibration, _calibration_rows(trip.id, result))
    write_trip_totals(trip, [SimpleNamespace(**row) for row in minute_rows])
    quality_warning = write_trip_quality(trip, trace_df, car, result.minutes)
    if quality_warning is not None:
        warnings.append(quality_warning)
    eco_library_service.replace_trip_candidates(
        session,
        fleet_id=trip.fleet_id,
        vehicle_class=car.vehicle_class,
        trip_id=trip.id,
        candidates=[(m.index, m.candidate) for m in result.minutes if m.candidate is not None],
    )

    kept = [p for p in (trip.problems or []) if not str(p).startswith(PROBLEM_PREFIX)]
    if active.builtin and vcal is None:
        warnings.append("no fitted fuel model for this fleet: scored with the thesis default model (42)")
    trip.problems = kept + [PROBLEM_PREFIX + w for w in dict.fromkeys(warnings)]
    trip.status = "scored"
    trip.error = None
    session.flush()
    if settings is not None:
        vehicle_calibration_service.enqueue_if_due(session, trip, settings)
    # the dashboard's eco overlay beside the trace, and the trip page's binned view of both
    write_eco_trajectory(storage, trip, car.profile, trace_df, result.eco)
    return result


@register_handler(SCORE_TRIP)
def score_trip_job(session: Session, trip_id: int, settings: Settings) -> None:
    """Job handler of ``score_trip``: score the stored trip with the storage of ``settings``."""
    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    score_stored_trip(session, storage, trip_id, settings=settings)


def enqueue_rescoring(
    session: Session, fleet_id: int, *, trip_ids: list[int] | None = None, dispatch=None
) -> list[int]:
    """Queue a ``score_trip`` job for the fleet's stored trips (all, or ``trip_ids``) that have no scoring queued.

    Use after a new fuel model is activated, the eco library has grown or a calibration is new: a trip whose
    scoring is *running* gets one more, which scores it after that one with what is now current (the running one
    may have read the model before it changed). Trips with another job queued or running (a live trip's, a
    calibration's) are left out. ``dispatch(job_id)`` (an executor's ``submit``) runs once the caller commits.
    Returns the new job ids.
    """
    busy = select(Job.trip_id).where(
        Job.trip_id.is_not(None),
        or_(Job.status == "queued", and_(Job.status == "running", Job.kind.not_in(SCORING_KINDS))),
    )
    being_scored = select(Job.trip_id).where(Job.status == "running", Job.kind.in_(SCORING_KINDS))
    query = select(Trip.id).where(
        Trip.fleet_id == fleet_id,
        Trip.live.is_(False),
        or_(Trip.status.in_(("scored", "failed")), Trip.id.in_(being_scored)),
        Trip.id.not_in(busy),
    )
    if trip_ids is not None:
        query = query.where(Trip.id.in_(trip_ids))
    trips = session.scalars(query.order_by(Trip.id)).all()
    jobs = [enqueue_scoring(session, SCORE_TRIP, tid, dispatch) for tid in trips]
    return [job.id for job in jobs if job is not None]
