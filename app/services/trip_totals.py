"""A trip's totals over its scored minutes, stored on the trip row so fleet-wide reads sum trips, not minutes.

The one place the sums are made (the scoring job when it writes the minutes, the trip summary, the minute list's
totals, the backfill of trips scored before migration 0005, and tests that build minute rows by hand all call
:func:`minute_totals`):

- ``minutes_green|yellow|red|unscored``: the minutes per leaf;
- over the **scored** minutes (green, yellow, red): ``scored_fuel_l`` = Σ ``observed_l``, ``scored_eco_l`` =
  Σ ``eco_l`` [l], ``saved_l`` = Σ max(observed_l − eco_l, 0) [l] and ``scored_distance_km`` = Σ
  ``explanation.distance_m`` / 1000 [km] (a missing litre counts 0, a missing or non-finite distance 0 m);
- ``max_excess_l`` = max(observed_l − eco_l) over the scored minutes where it is > 0 [l], None when the driver
  used no more than the eco-driver in any minute: the fleet's worst minutes are looked for in the trips with the
  largest (migration 0008 computed it for the trips scored before it).

Trips scored before migration 0005 have NULL litres (and zero counts) until ``ecoleaf backfill-trip-totals``
(:func:`backfill_trip_totals`) computes them from their stored minute rows; a trip without minute rows keeps
NULL litres, which the reports read as 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from sqlalchemy import exists, select
from sqlalchemy.orm import Session

from app.models import MinuteScore, Trip

SCORED_LEAVES = ("green", "yellow", "red")
LEAF_COLUMNS = {
    "green": "minutes_green",
    "yellow": "minutes_yellow",
    "red": "minutes_red",
    "unscored": "minutes_unscored",
}


class MinuteLike(Protocol):
    """What the sums read of a minute (a ``MinuteScore`` row)."""

    leaf: str
    observed_l: float | None
    eco_l: float | None
    explanation: Mapping[str, Any] | None


@dataclass(frozen=True)
class MinuteTotals:
    """Leaf counts and the sums over the scored minutes of one trip (module docstring) [l], [km]."""

    green: int
    yellow: int
    red: int
    unscored: int
    fuel_l: float
    eco_l: float
    saved_l: float
    distance_km: float
    max_excess_l: float | None = None

    @property
    def scored(self) -> int:
        return self.green + self.yellow + self.red


def minute_distance_m(explanation: Mapping[str, Any] | None) -> float:
    """The distance a minute's explanation gives [m]; 0 when missing or not finite."""
    value = (explanation or {}).get("distance_m")
    if value is None:
        return 0.0
    value = float(value)
    return value if math.isfinite(value) else 0.0


def minute_totals(minutes: Iterable[MinuteLike]) -> MinuteTotals:
    """The totals of a trip's minute rows (module docstring)."""
    counts = dict.fromkeys(LEAF_COLUMNS, 0)
    fuel = eco = saved = distance_m = 0.0
    worst: float | None = None
    for m in minutes:
        counts[m.leaf] += 1
        if m.leaf not in SCORED_LEAVES:
            continue
        observed, eco_l = float(m.observed_l or 0.0), float(m.eco_l or 0.0)
        fuel += observed
        eco += eco_l
        excess = observed - eco_l
        saved += max(excess, 0.0)
        both = m.observed_l is not None and m.eco_l is not None  # as the worst-minutes query reads them
        if both and excess > 0.0 and (worst is None or excess > worst):
            worst = excess
        distance_m += minute_distance_m(m.explanation)
    return MinuteTotals(
        **counts, fuel_l=fuel, eco_l=eco, saved_l=saved, distance_km=distance_m / 1000.0, max_excess_l=worst
    )


def write_trip_totals(trip: Trip, minutes: Iterable[MinuteLike]) -> MinuteTotals:
    """Set ``trip``'s totals columns from ``minutes`` (all of its minute rows; no flush) and return them."""
    totals = minute_totals(minutes)
    trip.minutes_green = totals.green
    trip.minutes_yellow = totals.yellow
    trip.minutes_red = totals.red
    trip.minutes_unscored = totals.unscored
    trip.scored_fuel_l = totals.fuel_l
    trip.scored_eco_l = totals.eco_l
    trip.saved_l = totals.saved_l
    trip.scored_distance_km = totals.distance_km
    trip.max_excess_l = totals.max_excess_l
    return totals


@dataclass
class BackfillResult:
    """What :func:`backfill_trip_totals` did: trips given totals, trips given a quality grade, and the trips
    whose grade could not be made (id, why)."""

    totals: int = 0
    quality: int = 0
    quality_skipped: list[tuple[int, str]] = field(default_factory=list)


def backfill_trip_totals(
    session: Session,
    *,
    batch: int = 500,
    quality: Callable[[Session, Trip, list[MinuteScore]], str | None] | None = None,
    commit: Callable[[], None] | None = None,
) -> BackfillResult:
    """Give every trip with minute rows and NULL totals its totals from those rows (:func:`write_trip_totals`).

    ``quality(session, trip, rows)``, when given, also grades each such trip whose ``quality_grade`` is NULL
    (``app.services.quality.grade_stored_trip``); it returns None, or why the trip could not be graded.
    ``commit`` is called after each ``batch`` of trips (the CLI commits there, so a long backfill keeps its
    progress); without it, everything stays in the caller's transaction (flushed). Idempotent: a second run
    finds nothing to do.
    """
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch!r}")
    result = BackfillResult()
    done_upto = 0
    while True:
        ids = [
            tid
            for tid in session.scalars(
                select(Trip.id)
                .where(
                    Trip.scored_fuel_l.is_(None),
                    Trip.id > done_upto,
                    exists().where(MinuteScore.trip_id == Trip.id),
                )
                .order_by(Trip.id)
                .limit(batch)
            )
        ]
        if not ids:
            return result
        rows_of: dict[int, list[MinuteScore]] = {tid: [] for tid in ids}
        for row in session.scalars(
            select(MinuteScore).where(MinuteScore.trip_id.in_(ids)).order_by(MinuteScore.minute_index)
        ):
            rows_of[row.trip_id].append(row)
        for trip in session.scalars(select(Trip).where(Trip.id.in_(ids))):
            write_trip_totals(trip, rows_of[trip.id])
            result.totals += 1
            if quality is not None and trip.quality_grade is None:
                why = quality(session, trip, rows_of[trip.id])
                if why is None:
                    result.quality += 1
                else:
                    result.quality_skipped.append((trip.id, why))
        session.flush()
        done_upto = ids[-1]
        if commit is not None:
            commit()
