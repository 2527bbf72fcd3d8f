"""Per-vehicle calibrations in the service: versioned, stored, recomputed as trips arrive (issue 10).

The engine (:mod:`app.engine.calibration`) keeps a vehicle's data as additive statistics per trip
(``VehicleStats``) on a *basis* (the base profile and the regressors' reference constants, ``PowerParams``):
a calibration is :func:`app.engine.calibration.calibrate` of their sum. The service stores

- one ``vehicle_trip_calibration_stats`` row per trip and basis (``VehicleStats.to_dict()``; a trip without
  usable fuel data gets a row with its reason, so it is not read again on that basis);
- one ``vehicle_calibrations`` row per version (``version`` from 1 per vehicle, ``status`` calibrated |
  provisional, ``fuel_type``, the engine's document, the trips it used, the held-out replay error), at most one
  ``active`` per vehicle (the newest);
- one ``vehicle_calibration_jobs`` row per ``calibrate_vehicle`` job: the vehicle, whether to re-score after.

**The job** (:func:`calibrate_vehicle_job`, registered ``by_job_id``): under the vehicle's row lock, the
vehicle's newest scored trips up to ``calibration_max_hours`` of driving (the bound: older trips are left out);
the basis of the active version (so its trips' rows are reused), else of the profile nearest the car
(``dynamics.nearest_profile`` from the fuel type and the top-gear N/v of the newest traces; petrol when a trip's
fuel came from intake air); each trip's row, computed from its stored trace if missing; the sum calibrated; the
replay error held out (each of the newest :data:`HELD_OUT_TRIPS` trips replayed by a calibration of the
others; one trip alone: 4 time blocks, :func:`app.engine.calibration.block_cross_validation`); the new version
stored and made active. With ``rescore`` the vehicle's trips are then queued for re-scoring
(:func:`app.services.scoring.enqueue_rescoring`), so a new version re-scores them in one call.

**When it is queued**: ``POST /api/v1/vehicles/{id}/calibration`` (:func:`request_calibration`), and after a
trip of the vehicle is scored (:func:`enqueue_if_due`) once the trips uploaded since the active version (all
trips when there is none) hold ``calibration_min_new_minutes`` minutes and no calibration job of the vehicle
is queued or running. Trips re-scored after a calibration were uploaded before it, so they never queue another.

**Scoring** (:func:`scoring_calibration`, used by :mod:`app.services.scoring`): the active version, or without
one the trip's own calibration (``calibrate_vehicle`` on the trip, as ``ecoleaf score --self-calibrate``), its
minutes provisional.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from sqlalchemy import case, func, or_, select, update
from sqlalchemy.orm import Session

from app.blobstore import BlobStore
from app.config import Settings
from app.engine import calibration as cal
from app.engine import vehicle
from app.engine.calibration import dynamics as dyn
from app.errors import Conflict
from app.jobs.registry import CALIBRATE_VEHICLE, register_handler
from app.jobs.runner import Dispatch, enqueue
from app.models import (
    Job,
    MinuteScore,
    Trip,
    Vehicle,
    VehicleCalibrationJob,
    VehicleCalibrationVersion,
    VehicleTripCalibrationStats,
)
from app.serialize import json_safe
from app.services import tenancy
from app.services.auth import Principal
from app.services.trips import Storage, upload_options

#: held-out replay: this many of the newest trips, each replayed by a calibration of the others
HELD_OUT_TRIPS = 3
#: traces read for the choice of the nearest profile (first calibration of a vehicle)
PROFILE_CHOICE_TRACES = 3
_PETROL_SOURCES = frozenset({"maf", "speed_density"})


class CalibrationError(ValueError):
    """A calibration that cannot be made; the message says why in plain words (the job's error)."""


@dataclass(frozen=True)
class ScoringCalibration:
    """What a trip is scored with: the engine's calibration, the stored version (None: the trip's own)."""

    calibration: cal.VehicleCalibration
    version: int | None
    provisional: bool
    source: str  # "vehicle" (a stored version) | "trip" (the trip's own)

    def explanation(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "version": self.version,
            "engine_version": self.calibration.version,
            "provisional": self.provisional,
            "fuel_model": self.calibration.fuel_model.name,
        }


def basis_key(base_profile: str, power: cal.PowerParams) -> str:
    """The basis of a trip's statistics: a hash of the base profile, the regressors' constants and the
    statistics' columns (rows stored under other columns are recomputed, not added)."""
    doc = {"profile": base_profile, "power": power.to_dict(), "columns": list(cal.STAT_COLUMNS)}
    text = json.dumps(doc, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def active_version(session: Session, vehicle_id: int) -> VehicleCalibrationVersion | None:
    return session.scalars(
        select(VehicleCalibrationVersion).where(
            VehicleCalibrationVersion.vehicle_id == vehicle_id, VehicleCalibrationVersion.active.is_(True)
        )
    ).first()


def scoring_calibration(
    session: Session,
    trip: Trip,
    trace_df: pd.DataFrame,
    *,
    driver: str,
    segments,
    self_calibrate: bool,
) -> tuple[ScoringCalibration | None, str | None]:
    """The calibration trip ``trip`` is scored with, and a warning (module docstring, "Scoring").

    Returns (None, warning-or-None) when the vehicle has no active version and the trip cannot calibrate
    itself (or ``self_calibrate`` is off): the caller scores with the profile and the fleet's fuel model.
    """
    row = active_version(session, trip.vehicle_id)
    if row is not None:
        try:
            c = cal.VehicleCalibration.from_dict(row.document)
        except (KeyError, TypeError, ValueError) as exc:
            return None, f"vehicle calibration version {row.version} cannot be read ({exc}): profile used"
        return ScoringCalibration(c, row.version, row.status != "calibrated", "vehicle"), None
    if not self_calibrate:
        return None, None
    try:
        c = cal.calibrate_vehicle(
            [trace_df], drivers=[driver], segments=[segments], fuel_sources=[trip.fuel_source]
        )
    except (ValueError, np.linalg.LinAlgError) as exc:
        return None, f"no vehicle calibration and the trip cannot calibrate itself ({exc}): profile used"
    return ScoringCalibration(c, None, True, "trip"), None


# ----------------------------------------------------------------------------------------- requests


def _busy(session: Session, vehicle_id: int) -> bool:
    return (
        session.scalar(
            select(func.count())
            .select_from(VehicleCalibrationJob)
            .join(Job, Job.id == VehicleCalibrationJob.job_id)
            .where(VehicleCalibrationJob.vehicle_id == vehicle_id, Job.status.in_(("queued", "running")))
        )
        or 0
    ) > 0


def enqueue_calibration(
    session: Session, vehicle_id: int, *, reason: str, rescore: bool = False, dispatch: Dispatch | None = None
) -> Job:
    """Queue a ``calibrate_vehicle`` job of the vehicle (its subject row in the same transaction)."""
    job = enqueue(session, CALIBRATE_VEHICLE, None, dispatch)
    session.add(VehicleCalibrationJob(job_id=job.id, vehicle_id=vehicle_id, rescore=rescore, reason=reason))
    session.flush()
    return job


def request_calibration(
    session: Session,
    principal: Principal,
    vehicle_id: int,
    *,
    rescore: bool = False,
    dispatch: Dispatch | None = None,
) -> tuple[Vehicle, Job]:
    """``POST /api/v1/vehicles/{id}/calibration``: a job of the caller's vehicle (404 for another fleet's; 409
    ``no-trips`` when it has no scored trip)."""
    car = tenancy.get_vehicle(session, principal, vehicle_id)
    scored = session.scalar(
        select(func.count()).select_from(Trip).where(Trip.vehicle_id == car.id, Trip.status == "scored")
    )
    if not scored:
        raise Conflict(
            f"Vehicle {car.id} has no scored trip to calibrate from; upload trips first.",
            code="no-trips",
            vehicle_id=car.id,
        )
    return car, enqueue_calibration(session, car.id, reason="request", rescore=rescore, dispatch=dispatch)


def enqueue_if_due(session: Session, trip: Trip, settings: Settings | None) -> Job | None:
    """After trip ``trip`` was scored: queue a calibration of its vehicle when enough new data arrived."""
    need_min = 30.0 if settings is None else float(settings.calibration_min_new_minutes)
    if need_min <= 0 or _busy(session, trip.vehicle_id):
        return None
    row = active_version(session, trip.vehicle_id)
    query = select(func.coalesce(func.sum(Trip.duration_s), 0.0)).where(
        Trip.vehicle_id == trip.vehicle_id, Trip.status == "scored"
    )
    if row is not None:
        query = query.where(Trip.created_at > row.created_at)
    new_s = float(session.scalar(query) or 0.0)  # the trip just scored included
    if new_s < 60.0 * need_min:
        return None
    return enqueue_calibration(session, trip.vehicle_id, reason=f"trip:{trip.id}")


# ------------------------------------------------------------------------------------------ the job


def _window(session: Session, vehicle_id: int, max_hours: float) -> list[Trip]:
    """The vehicle's newest scored trips up to ``max_hours`` of driving (at least one), newest first."""
    when = func.coalesce(Trip.started_at, Trip.created_at)
    rows = session.scalars(
        select(Trip)
        .where(Trip.vehicle_id == vehicle_id, Trip.status == "scored")
        .order_by(when.desc(), Trip.id.desc())
    )
    out, total = [], 0.0
    for trip in rows:
        if out and total + float(trip.duration_s or 0.0) > 3600.0 * max_hours:
            break
        out.append(trip)
        total += float(trip.duration_s or 0.0)
    return out


def _segments(trip: Trip):
    return [(s["t_start_s"], s["t_end_s"]) for s in trip.segments or ()] or None


def _driver(trip: Trip) -> str:
    from app.services.scoring import driver_label

    return driver_label(trip)


class _Traces:
    """Stored traces read once per job (a bounded cache of the few read twice)."""

    def __init__(self, session: Session, storage: Storage, car: Vehicle) -> None:
        self.session, self.storage, self.car = session, storage, car
        self.options = upload_options(session, car)
        self.kept: dict[int, pd.DataFrame] = {}

    def get(self, trip: Trip, keep: bool = False) -> pd.DataFrame:
        from app.services.scoring import read_stored_trace

        if trip.id in self.kept:
            return self.kept[trip.id]
        df = read_stored_trace(self.storage, trip, self.options)
        if keep:
            self.kept[trip.id] = df
        return df


def _basis(trips: list[Trip], active: VehicleCalibrationVersion | None, traces: _Traces):
    """(base profile, fuel type, its source, PowerParams) of this calibration (module docstring)."""
    if active is not None:
        doc = active.document
        return (
            vehicle.load_profile(doc["base_profile"]),
            active.fuel_type,
            str(doc.get("fuel_type_source", "")),
            cal.PowerParams.from_dict(doc["power"]),
        )
    if any(t.fuel_source in _PETROL_SOURCES for t in trips):
        ftype, source = "petrol", "fuel source (fuel from intake air: a petrol engine)"
    else:
        ftype, source = None, "profile default"
    newest = []
    for trip in trips[:PROFILE_CHOICE_TRACES]:
        try:
            newest.append(traces.get(trip, keep=True))
        except ValueError:
            continue
    base = dyn.nearest_profile(ftype, cal.raw_top_ratio(newest))
    return base, ftype or base.fuel, source, cal.PowerParams.from_profile(base)


def _trip_stats(session, traces, car, trip, basis, power, base) -> cal.VehicleStats | None:
    row = session.scalars(
        select(VehicleTripCalibrationStats).where(
            VehicleTripCalibrationStats.vehicle_id == car.id,
            VehicleTripCalibrationStats.trip_id == trip.id,
            VehicleTripCalibrationStats.basis == basis,
        )
    ).first()
    if row is not None:
        return None if row.stats is None else cal.VehicleStats.from_dict(row.stats)
    error, stats = None, None
    try:
        df = traces.get(trip, keep=trip.id in traces.kept)
        stats = cal.trip_statistics(
            df, power, base, driver=_driver(trip), segments=_segments(trip), fuel_source=trip.fuel_source
        )
    except ValueError as exc:  # ScoringError (trace gone) and the engine's "no usable fuel signal"
        error = str(exc)[:500]
    session.add(
        VehicleTripCalibrationStats(
            vehicle_id=car.id,
            trip_id=trip.id,
            basis=basis,
            stats=None if stats is None else json_safe(stats.to_dict()),
            n_rows=0 if stats is None else stats.n_rows,
            error=error,
        )
    )
    session.flush()
    return stats


def _sum(stats: list[cal.VehicleStats]) -> cal.VehicleStats:
    total = stats[0]
    for s in stats[1:]:
        total = total + s
    return total


def _held_out(used, traces: _Traces, options: dict) -> dict:
    """The replay error on data not used to fit (module docstring)."""
    if len(used) == 1:
        trip, _ = used[0]
        cv = cal.block_cross_validation(traces.get(trip), blocks=4, driver=_driver(trip), **options)
        return {
            "method": "4 time blocks of the one trip, each replayed by a calibration of the other three",
            "trip_pct": cv["trip_pct"],
            "block_pct": [b["trip_pct"] for b in cv["blocks"]],
            "minute_median_abs_pct": cv["minute_median_abs_pct"],
        }
    errors, minutes, obs, pred = [], [], 0.0, 0.0
    for j, (trip, _) in enumerate(used[:HELD_OUT_TRIPS]):
        rest = _sum([s for i, (_, s) in enumerate(used) if i != j])
        c = cal.calibrate(rest, **options)
        r = cal.replay_error(c, traces.get(trip), driver=_driver(trip), segments=_segments(trip))
        errors.append({"trip_id": trip.id, "trip_pct": r["trip_pct"]})
        minutes += r["minutes_pct"]
        obs += r["observed_l"]
        pred += r["predicted_l"]
    return {
        "method": f"each of the newest {len(errors)} trips replayed by a calibration of the other trips",
        "trip_pct": 100.0 * (pred - obs) / obs if obs > 0 else math.nan,
        "per_trip_pct": errors,
        "minute_median_abs_pct": float(np.median(np.abs(minutes))) if minutes else math.nan,
    }


def run_calibration(
    session: Session, storage: Storage, job_id: int, settings: Settings
) -> VehicleCalibrationVersion:
    """The ``calibrate_vehicle`` job's work (module docstring); raises :class:`CalibrationError` in words."""
    subject = session.get(VehicleCalibrationJob, job_id)
    if subject is None:
        raise CalibrationError(f"Job {job_id} has no vehicle to calibrate.")
    car = session.scalars(select(Vehicle).where(Vehicle.id == subject.vehicle_id).with_for_update()).first()
    if car is None:
        raise CalibrationError(f"Vehicle {subject.vehicle_id} no longer exists.")
    trips = _window(session, car.id, settings.calibration_max_hours)
    if not trips:
        raise CalibrationError(f"Vehicle {car.id} has no scored trip to calibrate from.")
    traces = _Traces(session, storage, car)
    active = active_version(session, car.id)
    base, ftype, fsource, power = _basis(trips, active, traces)
    basis = basis_key(base.name, power)
    used = []
    for trip in trips:
        s = _trip_stats(session, traces, car, trip, basis, power, base)
        if s is not None and s.n_rows > 0:
            used.append((trip, s))
    if not used:
        raise CalibrationError(
            f"None of the {len(trips)} newest scored trips of vehicle {car.id} has usable fuel data "
            "(speed, acceleration and a fuel rate, or fuel per injection with RPM)."
        )
    options = {"fuel_type": ftype, "fuel_type_source": fsource, "power": power, "base_profile": base.name}
    try:
        c = cal.calibrate(_sum([s for _, s in used]), **options)
        if len(used) == 1:
            replay = _held_out(used, traces, {"fuel_type": ftype, "base_profile": base.name})
        else:
            replay = _held_out(used, traces, options)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise CalibrationError(f"Vehicle {car.id} cannot be calibrated from its trips: {exc}") from exc
    c = c.with_replay(replay)
    version = (
        session.scalar(
            select(func.max(VehicleCalibrationVersion.version)).where(
                VehicleCalibrationVersion.vehicle_id == car.id
            )
        )
        or 0
    ) + 1
    session.execute(
        update(VehicleCalibrationVersion)
        .where(VehicleCalibrationVersion.vehicle_id == car.id, VehicleCalibrationVersion.active.is_(True))
        .values(active=False)
    )
    session.flush()
    row = VehicleCalibrationVersion(
        vehicle_id=car.id,
        version=version,
        status=c.status,
        fuel_type=c.fuel_type,
        active=True,
        engine_version=c.version,
        basis=basis,
        document=json_safe(c.to_dict()),
        trip_ids=[t.id for t, _ in used],
        replay_error=json_safe(replay),
        n_minutes=float(c.n_minutes),
        job_id=job_id,
    )
    session.add(row)
    session.flush()
    subject.calibration_id = row.id
    if subject.rescore:
        from app.services.scoring import enqueue_rescoring

        vehicle_trips = list(session.scalars(select(Trip.id).where(Trip.vehicle_id == car.id)))
        enqueue_rescoring(session, car.fleet_id, trip_ids=vehicle_trips)
    session.flush()
    return row


@register_handler(CALIBRATE_VEHICLE, by_job_id=True)
def calibrate_vehicle_job(session: Session, job_id: int, settings: Settings) -> None:
    """Job handler of ``calibrate_vehicle`` (module docstring)."""
    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    run_calibration(session, storage, job_id, settings)


# ------------------------------------------------------------------------------------------ reads


def list_versions(session: Session, principal: Principal, vehicle_id: int) -> list[VehicleCalibrationVersion]:
    """The vehicle's versions, newest first (404 for a vehicle the caller does not see)."""
    car = tenancy.get_vehicle(session, principal, vehicle_id)
    return list(
        session.scalars(
            select(VehicleCalibrationVersion)
            .where(VehicleCalibrationVersion.vehicle_id == car.id)
            .order_by(VehicleCalibrationVersion.version.desc())
        )
    )


def calibration_states(session: Session, vehicle_ids: list[int]) -> dict[int, tuple[dict | None, Job | None]]:
    """Per vehicle id (the caller's, already checked): (the :func:`summary` of its active version or None, its
    newest calibration job or None). Two statements for any number of vehicles (the vehicles page)."""
    if not vehicle_ids:
        return {}
    rows = session.scalars(
        select(VehicleCalibrationVersion).where(
            VehicleCalibrationVersion.vehicle_id.in_(vehicle_ids), VehicleCalibrationVersion.active.is_(True)
        )
    )
    active = {row.vehicle_id: summary(row) for row in rows}
    newest = (
        select(VehicleCalibrationJob.vehicle_id, func.max(VehicleCalibrationJob.job_id).label("job_id"))
        .where(VehicleCalibrationJob.vehicle_id.in_(vehicle_ids))
        .group_by(VehicleCalibrationJob.vehicle_id)
        .subquery()
    )
    jobs = dict(session.execute(select(newest.c.vehicle_id, Job).join(Job, Job.id == newest.c.job_id)).all())
    return {vid: (active.get(vid), jobs.get(vid)) for vid in vehicle_ids}


def calibrations_used(session: Session, trip_ids: list[int]) -> list[tuple[int, int | None, bool]]:
    """(vehicle id, version or None for a trip's own calibration, provisional) of the calibrations that scored
    the minutes of ``trip_ids`` (the caller's, already checked), by vehicle and version; one statement."""
    if not trip_ids:
        return []
    rows = session.execute(
        select(
            Trip.vehicle_id,
            MinuteScore.calibration_version,
            func.max(case((MinuteScore.provisional, 1), else_=0)),
        )
        .join(Trip, Trip.id == MinuteScore.trip_id)
        .where(
            MinuteScore.trip_id.in_(trip_ids),
            or_(MinuteScore.calibration_version.is_not(None), MinuteScore.provisional.is_(True)),
        )
        .group_by(Trip.vehicle_id, MinuteScore.calibration_version)
        .order_by(Trip.vehicle_id, MinuteScore.calibration_version)
    ).all()
    return [(int(vid), version, bool(provisional)) for vid, version, provisional in rows]


def summary(row: VehicleCalibrationVersion) -> dict[str, Any]:
    """A version's summary (the keys of ``ecoleaf calibrate-vehicle --json``, from the stored document)."""
    doc = row.document
    candidates = doc.get("candidates", {})
    fits = {f["name"]: f for f in candidates.get("fits", ())}
    chosen = fits.get(candidates.get("chosen"), {})
    return {
        "id": row.id,
        "version": row.version,
        "active": row.active,
        "created_at": row.created_at,
        "status": row.status,
        "fuel_type": row.fuel_type,
        "base_profile": doc.get("base_profile"),
        "engine_version": row.engine_version,
        "signals": sorted(doc.get("stats", {}).get("signals", ())),
        "fuel_model": {
            "name": chosen.get("name", doc.get("fuel_model", {}).get("name")),
            "formula": chosen.get("formula", doc.get("fuel_model", {}).get("formula")),
            "fixed_effects": chosen.get("fixed_effects", {}),
            "aic": chosen.get("aic"),
            "bic": chosen.get("bic"),
            "aic_vs_m42": candidates.get("delta_aic_vs_reference"),
            "m42_reference": candidates.get("reference"),
            "aic_vs_fleet_m42": candidates.get("delta_aic_vs_fleet_m42"),
        },
        "dynamics": doc.get("dynamics", {}),
        "replay_error": row.replay_error,
        "n_minutes": row.n_minutes,
        "n_trips": len(row.trip_ids or ()),
        "trip_ids": list(row.trip_ids or ()),
        "job_id": row.job_id,
        "warnings": list(doc.get("warnings", ())),
    }
