"""The fleet's worst minutes: where the most fuel went beyond the eco-driver, with the reasons in words.

:func:`worst_minutes` ranks the **scored** minutes (green, yellow, red) of the visible trips matching a
:class:`~app.services.reports.TripFilter` by the litres the eco-driver would have saved in them,
``observed_l − eco_l`` (the minute's share of ``saved_l`` in the reports), highest first, ties by the higher
ratio, then trip and minute. It looks at one window of ``days`` days (7: "the week"): the days up to and
including the start of the newest matching trip (a trip starting at or after ``newest − days`` counts; the
dates are the trips', as in every report), so that the week shown is the last week with driving in the
range, not an empty calendar week. A minute where the driver beat the eco-driver saves nothing and is never
listed; ``per_trip`` keeps at most that many minutes of one trip (its worst).

Only the minutes of a few trips are ranked: the ``limit`` worst minutes come from at most ``limit`` trips, and a
trip whose worst minute (``trips.max_excess_l``, stored with the trip's totals) is below that of ``limit`` other
trips cannot hold one of them (those trips' worst minutes come first, at most ``per_trip`` ≥ 1 each). So the
trips of the window whose ``max_excess_l`` is at least the ``limit``-th largest are the candidates (ties
included), and their minutes are ranked — the same answer as ranking every minute of the window.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.models import Driver, MinuteScore, Trip, Vehicle
from app.services.auth import Principal
from app.services.reports import TRIP_WHEN, TripFilter, filtered_trips

SCORED_LEAVES = ("green", "yellow", "red")


@dataclass(frozen=True)
class WorstMinute:
    """One scored minute with the litres above the eco-driver [l] and its trip's context."""

    trip_id: int
    minute_index: int
    t_start_s: float
    trip_started_at: datetime | None
    driver_id: int | None
    driver_name: str | None
    vehicle_id: int
    vehicle_name: str
    leaf: str
    ratio: float | None
    observed_l: float
    eco_l: float
    excess_l: float
    mean_speed_kmh: float | None
    reasons: tuple[tuple[str, float | None], ...]


@dataclass(frozen=True)
class WorstMinutes:
    """The window looked at ([window_from, window_to], None when no trip matches) and its worst minutes."""

    window_from: datetime | None
    window_to: datetime | None
    minutes: tuple[WorstMinute, ...]


def _reasons(explanation: dict[str, Any] | None) -> tuple[tuple[str, float | None], ...]:
    out = []
    for reason in (explanation or {}).get("reasons") or ():
        litres = reason.get("litres")
        out.append((str(reason.get("message")), None if litres is None else float(litres)))
    return tuple(out)


def worst_minutes(
    session: Session,
    principal: Principal,
    where: TripFilter,
    *,
    limit: int = 10,
    days: float = 7.0,
    per_trip: int | None = None,
) -> WorstMinutes:
    """The ``limit`` scored minutes with the most litres above the eco-driver over the last ``days`` days of
    driving among the visible trips matching ``where`` (module docstring); at most ``per_trip`` of one trip
    (its worst), so that one bad trip does not fill the list (None: no limit)."""
    if not limit >= 1:
        raise ValueError(f"limit must be >= 1, got {limit!r}")
    if not days > 0:
        raise ValueError(f"days must be > 0, got {days!r}")
    if per_trip is not None and not per_trip >= 1:
        raise ValueError(f"per_trip must be >= 1 or None, got {per_trip!r}")
    newest = session.scalar(filtered_trips(select(func.max(TRIP_WHEN)), principal, where))
    if newest is None:
        return WorstMinutes(None, None, ())
    start = newest - timedelta(days=days)
    if where.date_from is not None and where.date_from > start:
        start = where.date_from
    threshold = session.scalar(
        filtered_trips(select(Trip.max_excess_l), principal, where)
        .where(Trip.max_excess_l > 0, TRIP_WHEN >= start)
        .order_by(Trip.max_excess_l.desc())
        .offset(limit - 1)
        .limit(1)
    )  # the limit-th largest worst minute of a trip (None: fewer trips than limit have one)
    candidates = filtered_trips(select(Trip.id), principal, where).where(
        Trip.max_excess_l >= (threshold if threshold is not None else 0.0),
        Trip.max_excess_l > 0,
        TRIP_WHEN >= start,
    )
    excess = MinuteScore.observed_l - MinuteScore.eco_l
    order = (excess.desc(), MinuteScore.ratio.desc(), MinuteScore.trip_id, MinuteScore.minute_index)
    # First the ids of the worst minutes, each ranked within its trip by a window function, in a statement whose
    # only FROM is that ranking; then their rows by id. Joined to the minute rows in one statement, the ranking
    # could become the inner side of a nested loop and be scanned again for every minute: on PostgreSQL with
    # stale statistics the fleet page of a test fleet (107 trips, 11,000 minutes) then took 778 s instead of
    # 25 ms (forcing that join order: 6.3 s; a CI run, 2026-12-18).
    ranked = filtered_trips(
        select(
            MinuteScore.id,
            excess.label("excess"),
            MinuteScore.ratio,
            MinuteScore.trip_id,
            MinuteScore.minute_index,
        )
        .join(Trip, Trip.id == MinuteScore.trip_id)
        .where(MinuteScore.leaf.in_(SCORED_LEAVES), excess > 0, MinuteScore.trip_id.in_(candidates)),
        principal,
        where,
    )
    if per_trip is not None:
        ranked = ranked.add_columns(
            func.row_number().over(partition_by=MinuteScore.trip_id, order_by=order).label("place")
        )
    ranked = ranked.subquery()
    worst = select(ranked.c.id)
    if per_trip is not None:
        worst = worst.where(ranked.c.place <= per_trip)
    worst = worst.order_by(
        ranked.c.excess.desc(), ranked.c.ratio.desc(), ranked.c.trip_id, ranked.c.minute_index
    ).limit(limit)
    ids = list(session.scalars(worst))
    query = (
        select(MinuteScore, Trip.started_at, Trip.driver_id, Driver.name, Trip.vehicle_id, Vehicle.name)
        .join(Trip, Trip.id == MinuteScore.trip_id)
        .join(Vehicle, Vehicle.id == Trip.vehicle_id)
        .outerjoin(Driver, Driver.id == Trip.driver_id)
        .where(MinuteScore.id.in_(ids))
        .order_by(*order)
    )
    rows = session.execute(query).all() if ids else []
    minutes = []
    for minute, started_at, driver_id, driver_name, vehicle_id, vehicle_name in rows:
        explanation = minute.explanation or {}
        speed = explanation.get("mean_speed_kmh")
        minutes.append(
            WorstMinute(
                trip_id=minute.trip_id,
                minute_index=minute.minute_index,
                t_start_s=float(minute.t_start_s),
                trip_started_at=started_at,
                driver_id=driver_id,
                driver_name=driver_name,
                vehicle_id=vehicle_id,
                vehicle_name=vehicle_name,
                leaf=minute.leaf,
                ratio=minute.ratio,
                observed_l=float(minute.observed_l),
                eco_l=float(minute.eco_l),
                excess_l=float(minute.observed_l) - float(minute.eco_l),
                mean_speed_kmh=None if speed is None else float(speed),
                reasons=_reasons(explanation),
            )
        )
    return WorstMinutes(start, newest, tuple(minutes))
