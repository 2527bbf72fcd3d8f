"""A trip's data-quality grade, stored on the trip, and a vehicle's summary of its trips' grades.

The scoring job grades every trip it scores (:func:`write_trip_quality`) with :func:`app.engine.quality.
assess_quality` on the same canonical trace and the minute results it has just computed, with what the upload
stored of the source: the trip's fuel source, its signals' source rates (``trips.signals``) and its recording
segments. ``trips.quality_grade`` is the grade A–D and ``trips.quality`` the engine's report as JSON (``grade``,
``reasons`` most severe first, ``findings`` [{grade, check, signal, text}], ``signals`` with the per-signal
figures, ``checks``, ``segments``, ``unscored`` minutes with the data problems inside each, ``unchecked``,
``warnings``). Re-scoring grades again.

The plausibility bands of the fuel checks are those of the vehicle's class when ``vehicles.vehicle_class`` names
one of :data:`app.engine.quality.VEHICLE_CLASSES` (``car``, ``van``, ``truck``), else those of a ``car`` (the
built-in profiles, a diesel MPV and a petrol compact, are passenger cars).

:func:`vehicle_quality` counts the grades over a vehicle's visible trips and the most common findings.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import pandas as pd
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.engine.quality import GRADES, VEHICLE_CLASSES, TripQuality, assess_quality
from app.models import MinuteScore, Trip, Vehicle
from app.serialize import json_safe
from app.services.auth import Principal
from app.services.reports import TRIP_WHEN, TripFilter, filtered_trips

DEFAULT_CLASS = "car"


def quality_class(vehicle: Vehicle) -> str:
    """The plausibility class of ``vehicle`` (module docstring)."""
    return vehicle.vehicle_class if vehicle.vehicle_class in VEHICLE_CLASSES else DEFAULT_CLASS


def assess_trip(trace: pd.DataFrame, trip: Trip, vehicle: Vehicle, minutes: Sequence | None) -> TripQuality:
    """The engine's quality report of ``trip`` from its canonical ``trace`` and its ``minutes`` (engine
    minute results, or mappings as :func:`stored_minutes` makes them)."""
    rates = {
        name: stats.get("rate_hz")
        for name, stats in (trip.signals or {}).items()
        if isinstance(stats, Mapping) and stats.get("rate_hz") is not None
    }
    segments = [(float(s["t_start_s"]), float(s["t_end_s"])) for s in trip.segments or ()]
    return assess_quality(
        trace,
        fuel_source=trip.fuel_source,
        source_rate_hz=rates,
        segments=segments or None,
        vehicle_class=quality_class(vehicle),
        minutes=minutes,
    )


def write_trip_quality(
    trip: Trip, trace: pd.DataFrame, vehicle: Vehicle, minutes: Sequence | None
) -> str | None:
    """Grade ``trip`` (``quality_grade``, ``quality``; no flush). Returns None, or why it could not be graded
    (then both are NULL): a trace the checks refuse never fails the scoring."""
    try:
        report = assess_trip(trace, trip, vehicle, minutes)
    except ValueError as exc:
        trip.quality_grade = None
        trip.quality = None
        return f"data quality not graded: {exc}"
    trip.quality_grade = report.grade
    trip.quality = json_safe(report.to_dict())
    return None


def stored_minutes(rows: Iterable[MinuteScore]) -> list[dict[str, Any]]:
    """Stored minute rows as the minute results :func:`assess_trip` reads (``t_end_s`` from the explanation)."""
    out = []
    for r in rows:
        t_end = (r.explanation or {}).get("t_end_s")
        out.append(
            {
                "index": r.minute_index,
                "t_start_s": r.t_start_s,
                "t_end_s": float(t_end) if t_end is not None else r.t_start_s + 60.0,
                "leaf": r.leaf,
                "reason": r.reason,
            }
        )
    return out


def stored_trip_grader(storage):
    """``quality(session, trip, rows)`` for :func:`app.services.trip_totals.backfill_trip_totals`: grades a trip
    from its stored trace (the Parquet, else the raw upload) and stored minute rows."""
    from app.services.scoring import ScoringError, read_stored_trace
    from app.services.trips import upload_options

    def grade(session: Session, trip: Trip, rows: list[MinuteScore]) -> str | None:
        vehicle = session.get(Vehicle, trip.vehicle_id)
        try:
            trace = read_stored_trace(storage, trip, lambda: upload_options(session, vehicle))
        except ScoringError as exc:
            return str(exc)
        return write_trip_quality(trip, trace, vehicle, stored_minutes(rows))

    return grade


# --- a vehicle's summary ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FindingCount:
    """One kind of finding (check and signal) over a vehicle's trips: how many trips have it, the most severe
    grade it capped one at, and the words of its latest trip."""

    check: str
    signal: str | None
    grade: str
    trips: int
    example: str


@dataclass(frozen=True)
class VehicleQuality:
    vehicle: Vehicle
    trips: int
    grades: dict[str, int]
    ungraded: int
    findings: tuple[FindingCount, ...]


def vehicle_quality(
    session: Session, principal: Principal, vehicle: Vehicle, where: TripFilter, *, top: int = 10
) -> VehicleQuality:
    """Grades A–D counted over ``vehicle``'s trips visible to ``principal`` in ``where``'s date range, and the
    ``top`` most common findings (by trips, then severity); ungraded trips are not scored yet, failed, or scored
    before grades were stored."""
    scope = TripFilter(where.date_from, where.date_to, vehicle.id, where.driver_id)
    base = filtered_trips(select(Trip.quality_grade, func.count()), principal, scope)
    counts = dict(session.execute(base.group_by(Trip.quality_grade)).all())
    grades = {g: int(counts.get(g, 0)) for g in GRADES}
    total = int(sum(counts.values()))
    graded = sum(grades.values())

    severity = {g: i for i, g in enumerate(GRADES)}
    found: dict[tuple[str, str | None], list[Any]] = {}
    reports = base.with_only_columns(Trip.quality).where(Trip.quality_grade.in_(GRADES[1:]))
    for (quality,) in session.execute(reports.order_by(TRIP_WHEN, Trip.id)):
        seen = set()
        for f in (quality or {}).get("findings") or ():
            key = (str(f.get("check")), f.get("signal"))
            grade = str(f.get("grade"))
            entry = found.setdefault(key, [GRADES[0], 0, ""])
            if severity.get(grade, 0) > severity[entry[0]]:
                entry[0] = grade
            if key not in seen:
                entry[1] += 1
                seen.add(key)
            entry[2] = str(f.get("text") or "")
    ranked = sorted(found.items(), key=lambda kv: (-kv[1][1], -severity[kv[1][0]], kv[0][0], kv[0][1] or ""))
    findings = tuple(
        FindingCount(check=check, signal=signal, grade=grade, trips=n, example=text)
        for (check, signal), (grade, n, text) in ranked[:top]
    )
    return VehicleQuality(vehicle, total, grades, total - graded, findings)
