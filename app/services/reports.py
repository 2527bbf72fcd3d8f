"""Read models for the dashboard: a trip's summary, a driver's profile, the fleet overview.

Every figure is derived from the stored rows, over the **scored** minutes (leaf green, yellow or red: the
minutes that have both the driver's and the eco-driver's litres):

- ``fuel_l`` = Σ ``observed_l``, ``eco_l`` = Σ ``eco_l`` [l];
- ``distance_km`` = Σ ``explanation.distance_m`` / 1000 [km], so ``l_per_100km`` = 100 · fuel_l / distance_km
  compares like with like (stop-and-go and sensor-gap minutes have no litres, so their distance is left out too);
- ``saved_l`` = Σ max(observed_l − eco_l, 0) [l]: the litres the eco-driver would have saved; a minute where the
  driver beat the eco-driver counts 0, not a negative saving; ``saved_l_per_100km`` = 100 · saved_l / distance_km;
- ``co2_kg`` = factor · fuel_l with the factor of the vehicle's fuel type (:data:`CO2_KG_PER_L`, from the fuel
  type of its profile in ``app/engine/data/vehicles``); null for a profile of unknown fuel;
- ``green_share`` = green / scored minutes [-].

A trip's summary sums its minute rows (:func:`app.services.trip_totals.minute_totals`); the scoring job stores the
same sums on the trip row when it writes the minutes, and every report over many trips sums those stored trip
totals (:func:`grouped_totals`: one narrow ``SELECT`` over ``trips``, grouped per driver, vehicle or UTC day; no
minute row is read). The fleet overview reads the matching trips once and groups them three ways, the grand
total the sum of its days; a driver's ISO weeks are the sums of their days. A day or ISO week is that of the
trip's start (UTC; the upload time when the start is unknown, as in the trip list's date filter). Tenancy is the
trip list's (:func:`app.services.trips.visible_trips`): a driver user's figures cover only their own trips, a
vehicle's only its own.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import date, datetime
from functools import lru_cache
from typing import Any

import numpy as np
import pandas as pd
from sqlalchemy import (
    Date,
    Float,
    Integer,
    Select,
    String,
    and_,
    bindparam,
    func,
    or_,
    select,
)
from sqlalchemy.dialects.postgresql import ARRAY
from sqlalchemy.ext.compiler import compiles
from sqlalchemy.orm import Session
from sqlalchemy.sql.functions import FunctionElement

from app.engine import car_following, lmm
from app.engine import fuel_models as engine_fuel_models
from app.engine.lmm.formula import INTERCEPT
from app.engine.vehicle import load_profile
from app.models import (
    AccCalibration,
    Driver,
    DriverEffects,
    DriverStats,
    FuelModelVersion,
    MinuteScore,
    Trip,
    Vehicle,
)
from app.services import fuel_models as fuel_model_service
from app.services.auth import Principal
from app.services.trip_totals import SCORED_LEAVES, minute_totals
from app.services.trips import visible_trips

CO2_KG_PER_L: dict[str, float] = {"diesel": 2.64, "petrol": 2.31}
"""Tank-to-wheel CO₂ per litre burnt [kg/l], by fuel type.

From the fuel's chemistry, full combustion of fossil fuel without biofuel share: CO₂ = ρ · w_C · 44.01/12.011
with ρ the density and w_C the carbon mass fraction — diesel (EN 590) 0.832 kg/l × 0.865 × 3.664 ≈ 2.64 kg/l,
petrol (EN 228) 0.745 kg/l × 0.847 × 3.664 ≈ 2.31 kg/l; the same values (2.639 and 2.304 kg/l) are the ones
UK fleet tools quote (comcar.co.uk, "CO2 per litre"). Exhaust only: no well-to-tank share, no blend credit."""

#: the instant a trip is dated by: its start, else the upload time (the trip list's date filter)
TRIP_WHEN = func.coalesce(Trip.started_at, Trip.created_at)


@lru_cache(maxsize=64)
def fuel_type(profile: str) -> str | None:
    """The fuel of vehicle profile ``profile`` ("diesel", "petrol"), None for an unknown profile."""
    try:
        return str(load_profile(profile).fuel)
    except (ValueError, KeyError, FileNotFoundError):
        return None


def co2_factor(profile: str) -> float | None:
    """CO₂ per litre of the profile's fuel [kg/l] (:data:`CO2_KG_PER_L`), None when unknown."""
    fuel = fuel_type(profile)
    return None if fuel is None else CO2_KG_PER_L.get(fuel)


def _per_100km(litres: float, distance_km: float) -> float | None:
    return 100.0 * litres / distance_km if distance_km > 0 else None


@dataclass(frozen=True)
class Totals:
    """Leaf counts and litres over the scored minutes of one or more trips (module docstring)."""

    trips: int
    green: int
    yellow: int
    red: int
    unscored: int
    fuel_l: float
    eco_l: float
    saved_l: float
    distance_km: float
    co2_kg: float | None
    saved_co2_kg: float | None

    @property
    def scored(self) -> int:
        return self.green + self.yellow + self.red

    @property
    def green_share(self) -> float | None:
        return self.green / self.scored if self.scored else None

    @property
    def ratio(self) -> float | None:
        return self.fuel_l / self.eco_l if self.eco_l > 0 else None

    @property
    def l_per_100km(self) -> float | None:
        return _per_100km(self.fuel_l, self.distance_km)

    @property
    def saved_l_per_100km(self) -> float | None:
        return _per_100km(self.saved_l, self.distance_km)

    @classmethod
    def combine(cls, parts: Iterable[Totals]) -> Totals:
        """The totals of disjoint sets of trips added up (CO₂ None only when no part has one)."""
        parts = list(parts)
        co2 = [p.co2_kg for p in parts if p.co2_kg is not None]
        saved_co2 = [p.saved_co2_kg for p in parts if p.saved_co2_kg is not None]
        return cls(
            trips=sum(p.trips for p in parts),
            green=sum(p.green for p in parts),
            yellow=sum(p.yellow for p in parts),
            red=sum(p.red for p in parts),
            unscored=sum(p.unscored for p in parts),
            fuel_l=math.fsum(p.fuel_l for p in parts),
            eco_l=math.fsum(p.eco_l for p in parts),
            saved_l=math.fsum(p.saved_l for p in parts),
            distance_km=math.fsum(p.distance_km for p in parts),
            co2_kg=math.fsum(co2) if co2 else None,
            saved_co2_kg=math.fsum(saved_co2) if saved_co2 else None,
        )

    def as_dict(self) -> dict[str, Any]:
        """Every field and derived figure, for the read schemas."""
        return {
            "trips": self.trips,
            "green": self.green,
            "yellow": self.yellow,
            "red": self.red,
            "unscored": self.unscored,
            "green_share": self.green_share,
            "fuel_l": self.fuel_l,
            "eco_l": self.eco_l,
            "ratio": self.ratio,
            "saved_l": self.saved_l,
            "distance_km": self.distance_km,
            "l_per_100km": self.l_per_100km,
            "saved_l_per_100km": self.saved_l_per_100km,
            "co2_kg": self.co2_kg,
            "saved_co2_kg": self.saved_co2_kg,
        }


# --- one trip ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReasonTotal:
    """One plain-words reason summed over a trip's scored minutes: litres it cost [l], minutes giving it."""

    message: str
    litres: float
    minutes: int


@dataclass(frozen=True)
class TripReport:
    """A trip's summary: its totals, the fuel type and factor used for CO₂, and the reasons with their litres."""

    trip: Trip
    fuel_type: str | None
    co2_kg_per_l: float | None
    totals: Totals
    reasons: tuple[ReasonTotal, ...]


def trip_report(session: Session, trip: Trip, minutes: Sequence[MinuteScore] | None = None) -> TripReport:
    """The summary of ``trip`` (load it with ``trips.get_trip`` for the caller) from its minute rows: ``minutes``
    when the caller has read them already (``trips.list_minutes``), else read here."""
    vehicle = session.get(Vehicle, trip.vehicle_id)
    profile = vehicle.profile if vehicle is not None else ""
    factor = co2_factor(profile)
    rows = minutes
    if rows is None:
        rows = session.scalars(
            select(MinuteScore).where(MinuteScore.trip_id == trip.id).order_by(MinuteScore.minute_index)
        ).all()
    sums = minute_totals(rows)  # the sums the scoring job stores on the trip, over the same rows
    reasons: dict[str, list[float]] = {}
    for r in rows:
        if r.leaf not in SCORED_LEAVES:
            continue
        for reason in (r.explanation or {}).get("reasons") or ():
            acc = reasons.setdefault(str(reason["message"]), [0.0, 0])
            acc[0] += float(reason.get("litres") or 0.0)
            acc[1] += 1
    totals = Totals(
        trips=1,
        green=sums.green,
        yellow=sums.yellow,
        red=sums.red,
        unscored=sums.unscored,
        fuel_l=sums.fuel_l,
        eco_l=sums.eco_l,
        saved_l=sums.saved_l,
        distance_km=sums.distance_km,
        co2_kg=None if factor is None else factor * sums.fuel_l,
        saved_co2_kg=None if factor is None else factor * sums.saved_l,
    )
    ranked = sorted(
        (ReasonTotal(message, litres, int(n)) for message, (litres, n) in reasons.items()),
        key=lambda r: (-r.litres, r.message),
    )
    return TripReport(trip, fuel_type(profile), factor, totals, tuple(ranked))


def stored_trip_totals(trip: Trip, factor: float | None) -> Totals:
    """The totals of one trip from the sums stored on its row (:mod:`app.services.trip_totals`, written with its
    minutes; NULL litres, a trip not scored yet, count 0): :func:`trip_report`'s ``totals`` without reading the
    minutes. ``factor``: CO₂ per litre of the vehicle's fuel [kg/l] (:func:`co2_factor`), None when unknown."""
    summed = [getattr(trip, c.key) or 0 for c in (*_COUNTS, *_LITRES)]
    fuel_l, saved_l = float(trip.scored_fuel_l or 0.0), float(trip.saved_l or 0.0)
    co2 = (None, None) if factor is None else (factor * fuel_l, factor * saved_l)
    return _group_totals(1, summed, *co2)


# --- many trips: sums of the stored trip totals in SQL ----------------------------------------------------


@dataclass(frozen=True)
class TripFilter:
    """Which visible trips a report covers: date range on the trip's start (``from`` inclusive, ``to``
    exclusive, timezone-aware), vehicle, driver."""

    date_from: datetime | None = None
    date_to: datetime | None = None
    vehicle_id: int | None = None
    driver_id: int | None = None


class utc_day(FunctionElement):
    """The UTC calendar day of a stored timestamp, as a date (SQLite keeps UTC text, PostgreSQL timestamptz)."""

    type = Date()
    name = "utc_day"
    inherit_cache = True


@compiles(utc_day)
def _utc_day_sqlite(element, compiler, **kw) -> str:
    # UtcDateTime stores 'YYYY-MM-DD HH:MM:SS.ffffff' in UTC on SQLite: the day is the first ten characters
    return f"substr({compiler.process(element.clauses, **kw)}, 1, 10)"


@compiles(utc_day, "postgresql")
def _utc_day_postgresql(element, compiler, **kw) -> str:
    return f"CAST(({compiler.process(element.clauses, **kw)}) AT TIME ZONE 'UTC' AS DATE)"


class utc_day_text(FunctionElement):
    """The UTC calendar day of a stored timestamp as ISO text (``2026-11-01``): numpy reads text into
    ``datetime64[D]`` ten times faster than a Python date object per row (PostgreSQL's DATE)."""

    type = String()
    name = "utc_day_text"
    inherit_cache = True


@compiles(utc_day_text)
def _utc_day_text_sqlite(element, compiler, **kw) -> str:
    return f"substr({compiler.process(element.clauses, **kw)}, 1, 10)"  # UtcDateTime's UTC text, as utc_day


@compiles(utc_day_text, "postgresql")
def _utc_day_text_postgresql(element, compiler, **kw) -> str:
    return f"to_char(({compiler.process(element.clauses, **kw)}) AT TIME ZONE 'UTC', 'YYYY-MM-DD')"


class utc_epoch_day(FunctionElement):
    """The UTC calendar day of a stored timestamp as days since 1970-01-01, an integer (PostgreSQL only: the
    day key :func:`grouped_totals_statement` groups by)."""

    type = Integer()
    name = "utc_epoch_day"
    inherit_cache = True


@compiles(utc_epoch_day, "postgresql")
def _utc_epoch_day_postgresql(element, compiler, **kw) -> str:
    clauses = compiler.process(element.clauses, **kw)
    return f"(CAST(({clauses}) AT TIME ZONE 'UTC' AS DATE) - DATE '1970-01-01')"


#: a trip's stored totals (app.services.trip_totals); NULL litres (not scored yet) count 0
_COUNTS = (Trip.minutes_green, Trip.minutes_yellow, Trip.minutes_red, Trip.minutes_unscored)
_LITRES = (Trip.scored_fuel_l, Trip.scored_eco_l, Trip.saved_l, Trip.scored_distance_km)

TRIP_COLUMNS = (
    "trip_id",
    "driver_id",
    "vehicle_id",
    "when",
    "status",
    "green",
    "yellow",
    "red",
    "unscored",
    "fuel_l",
    "eco_l",
    "saved_l",
    "distance_km",
)


def _in_range(column, date_from: datetime | None, date_to: datetime | None) -> list:
    bounds = []
    if date_from is not None:
        bounds.append(column >= date_from)
    if date_to is not None:
        bounds.append(column < date_to)
    return bounds


def when_in_range(date_from: datetime | None, date_to: datetime | None):
    """:data:`TRIP_WHEN` in [``date_from``, ``date_to``) (either bound optional; None without both), written as
    ``started_at`` in range, or no start and ``created_at`` in range: the same trips, but planners estimate it from
    the columns' statistics and can use the start index (a condition on ``coalesce(...)`` they cannot: PostgreSQL
    then expected 150 of 30,000 trips and joined the vehicles row by row)."""
    if date_from is None and date_to is None:
        return None
    return or_(
        and_(*_in_range(Trip.started_at, date_from, date_to)),
        and_(Trip.started_at.is_(None), *_in_range(Trip.created_at, date_from, date_to)),
    )


def filtered_trips(query, principal: Principal, where: TripFilter):
    """``query`` (over ``trips``) cut to the trips ``principal`` may see that match ``where``."""
    query = visible_trips(query, principal)
    if where.vehicle_id is not None:
        query = query.where(Trip.vehicle_id == where.vehicle_id)
    if where.driver_id is not None:
        query = query.where(Trip.driver_id == where.driver_id)
    when = when_in_range(where.date_from, where.date_to)
    return query if when is None else query.where(when)


def trip_totals_query(principal: Principal, where: TripFilter):
    """``SELECT`` one row per visible trip matching ``where`` with its stored totals (:data:`TRIP_COLUMNS`;
    a trip not scored yet has zeros), newest first."""
    query = select(
        Trip.id,
        Trip.driver_id,
        Trip.vehicle_id,
        TRIP_WHEN,
        Trip.status,
        *_COUNTS,
        *(func.coalesce(c, 0.0) for c in _LITRES),
    )
    return filtered_trips(query, principal, where).order_by(TRIP_WHEN.desc(), Trip.id.desc())


def vehicle_names(session: Session, fleet_id: int) -> dict[int, tuple[str, str, float | None]]:
    """{vehicle id: (name, profile, CO₂ factor [kg/l] or None)} of the fleet's vehicles."""
    rows = session.execute(
        select(Vehicle.id, Vehicle.name, Vehicle.profile).where(Vehicle.fleet_id == fleet_id)
    ).all()
    return {vid: (name, profile, co2_factor(profile)) for vid, name, profile in rows}


def trip_totals(
    session: Session, principal: Principal, where: TripFilter, *, limit: int | None = None
) -> pd.DataFrame:
    """The per-trip totals of :func:`trip_totals_query` (the newest ``limit``, default all) as a DataFrame,
    with ``factor`` (CO₂ [kg/l] of the vehicle's fuel, NaN when unknown), ``co2_kg`` and ``saved_co2_kg``."""
    query = trip_totals_query(principal, where)
    rows = session.execute(query if limit is None else query.limit(limit)).all()
    frame = pd.DataFrame([tuple(r) for r in rows], columns=list(TRIP_COLUMNS))
    factors = {vid: f for vid, (_, _, f) in vehicle_names(session, principal.fleet_id).items()}
    frame["factor"] = frame["vehicle_id"].map(factors).astype(float)
    for col in ("green", "yellow", "red", "unscored"):
        frame[col] = frame[col].astype("int64")
    for col in ("fuel_l", "eco_l", "saved_l", "distance_km"):
        frame[col] = frame[col].astype(float)
    frame["co2_kg"] = frame["factor"] * frame["fuel_l"]
    frame["saved_co2_kg"] = frame["factor"] * frame["saved_l"]
    return frame


def iso_weeks(when: pd.Series) -> pd.Series:
    """ISO 8601 week labels (``2026-W53``) of UTC timestamps."""
    iso = when.dt.isocalendar()
    return iso["year"].astype(str) + "-W" + iso["week"].astype(str).str.zfill(2)


GROUP_KEYS = ("driver", "vehicle", "day")
"""What :func:`grouped_totals` groups by: the trip's driver, vehicle, or UTC day of its start."""

_SUMMED = ("green", "yellow", "red", "unscored", "fuel_l", "eco_l", "saved_l", "distance_km")


_ROW_DTYPE = np.dtype(
    [("driver", "f8"), ("vehicle", "i8"), ("day", "M8[D]")] + [(name, "f8") for name in _SUMMED]
)
"""One trip of :func:`grouped_totals`' statement: NULL (no driver, not scored yet) is NaN in the float fields."""

_EPOCH = date(1970, 1, 1)
_KEY_PARSERS: dict[str, Callable[[Any], Any]] = {
    "driver": int,
    "vehicle": int,
    "day": lambda days: date.fromordinal(_EPOCH.toordinal() + int(days)),
}


def grouped_totals(
    session: Session,
    principal: Principal,
    where: TripFilter,
    *by: str,
    factors: Mapping[int, float | None] | None = None,
) -> dict[str, dict[Any, Totals]]:
    """{``by`` key: {driver id | vehicle id | UTC day: :class:`Totals`}} of the visible trips matching
    ``where`` (``by``: keys of :data:`GROUP_KEYS`; trips without a driver are left out of ``"driver"``), each
    key's groups in ascending order.

    One statement over the matching trips' stored totals (narrow: keys, counts, litres; no JSON column is read,
    and the trips index covers them, migration 0011). CO₂ sums factor · litres over the trips of vehicles of
    known fuel (None when the group has none); ``factors`` is {vehicle id: CO₂ [kg/l] or None}
    (:func:`vehicle_names`; read here when not given).

    - PostgreSQL groups in the server (:func:`grouped_totals_statement`: ``GROUPING SETS``, one scan, one row per
      group back): reading 30,000 trips into the client cost more than the grouping (BENCHMARKS.md, dashboard).
    - SQLite, which aggregates by sorting, returns the trips' rows ungrouped, straight from the DB-API cursor
      into a numpy record array (:data:`_ROW_DTYPE`: no SQLAlchemy row, no Python list of them), grouped here
      once per key with ``np.unique`` and ``np.bincount``.

    Both give the same figures (the sums to the last bits: the order the trips are added in may differ)."""
    if not by or any(b not in GROUP_KEYS for b in by):
        raise ValueError(f"by must name keys of {GROUP_KEYS}, got {by!r}")
    if factors is None:
        factors = {vid: f for vid, (_, _, f) in vehicle_names(session, principal.fleet_id).items()}
    connection = session.connection()
    if connection.dialect.name == "postgresql":
        return _grouped_in_sql(connection, grouped_totals_statement(principal, where, by, factors), by)
    query = select(Trip.driver_id, Trip.vehicle_id, utc_day_text(TRIP_WHEN), *_COUNTS, *_LITRES).select_from(
        Trip
    )
    result = connection.execute(filtered_trips(query, principal, where))
    try:  # the DB-API cursor's tuples (int, float, None): no type processing
        rows = np.fromiter(result.cursor, dtype=_ROW_DTYPE)
    finally:
        result.close()
    out: dict[str, dict[Any, Totals]] = {name: {} for name in by}
    if not len(rows):
        return out
    vehicles, which = np.unique(rows["vehicle"], return_inverse=True)
    factor = np.array([factors.get(int(v)) for v in vehicles], dtype=np.float64)[which]  # None → NaN
    weights = {name: np.nan_to_num(rows[name]) for name in _SUMMED}  # a trip not scored yet adds 0
    weights["co2_kg"] = np.nan_to_num(factor * weights["fuel_l"])
    weights["saved_co2_kg"] = np.nan_to_num(factor * weights["saved_l"])
    weights["known"] = np.isfinite(factor).astype(np.float64)  # trips of vehicles of known fuel
    keys_of = {"driver": rows["driver"], "vehicle": rows["vehicle"], "day": rows["day"].astype(np.int64)}
    for name in by:
        column = keys_of[name]
        kept = ~np.isnan(column) if name == "driver" else np.ones(len(column), dtype=bool)
        keys, group = np.unique(column[kept], return_inverse=True)
        counts = np.bincount(group, minlength=len(keys)).tolist()
        sums = {
            k: np.bincount(group, weights=w[kept], minlength=len(keys)).tolist() for k, w in weights.items()
        }
        parse = _KEY_PARSERS[name]
        for i, key in enumerate(keys.tolist()):
            known = sums["known"][i] > 0
            out[name][parse(key)] = _group_totals(
                counts[i],
                [sums[k][i] for k in _SUMMED],
                sums["co2_kg"][i] if known else None,
                sums["saved_co2_kg"][i] if known else None,
            )
    return out


def _group_totals(trips: int, summed: Sequence[Any], co2_kg: Any, saved_co2_kg: Any) -> Totals:
    """A group's :class:`Totals` from its trip count, the sums of :data:`_SUMMED` in that order and its CO₂
    sums (None: no trip of a vehicle of known fuel)."""
    green, yellow, red, unscored, fuel_l, eco_l, saved_l, distance_km = summed
    return Totals(
        trips=trips,
        green=round(green),
        yellow=round(yellow),
        red=round(red),
        unscored=round(unscored),
        fuel_l=float(fuel_l),
        eco_l=float(eco_l),
        saved_l=float(saved_l),
        distance_km=float(distance_km),
        co2_kg=None if co2_kg is None else float(co2_kg),
        saved_co2_kg=None if saved_co2_kg is None else float(saved_co2_kg),
    )


def grouped_totals_statement(
    principal: Principal, where: TripFilter, by: Sequence[str], factors: Mapping[int, float | None]
) -> Select:
    """PostgreSQL's statement of :func:`grouped_totals`: the matching trips' keys and stored totals (NULL litres
    as 0), each joined to its vehicle's CO₂ factor (``unnest`` of two array parameters: NULL for a vehicle of
    unknown fuel) and grouped by ``GROUPING SETS`` of the ``by`` keys. One row per group: ``GROUPING()`` of the
    keys (which set the row is of), the keys, the trip count, the sums of :data:`_SUMMED`, the CO₂ sums and the
    count of trips of known fuel."""
    scope = filtered_trips(
        select(
            Trip.driver_id.label("driver"),
            Trip.vehicle_id.label("vehicle"),
            utc_epoch_day(TRIP_WHEN).label("day"),
            *(c.label(name) for c, name in zip(_COUNTS, _SUMMED[:4], strict=True)),
            *(func.coalesce(c, 0.0).label(name) for c, name in zip(_LITRES, _SUMMED[4:], strict=True)),
        ).select_from(Trip),
        principal,
        where,
    ).subquery("scope")
    known = {int(v): float(f) for v, f in factors.items() if f is not None}
    co2 = (
        func.unnest(
            bindparam("co2_vehicle_ids", list(known), type_=ARRAY(Integer)),
            bindparam("co2_factors", list(known.values()), type_=ARRAY(Float)),
        )
        .table_valued("vehicle_id", "factor")
        .render_derived(name="co2")
    )
    keys = [scope.c[name] for name in by]
    factor = co2.c.factor
    return (
        select(
            func.grouping(*keys),
            *keys,
            func.count(),
            *(func.sum(scope.c[name]) for name in _SUMMED),
            func.sum(factor * scope.c.fuel_l),
            func.sum(factor * scope.c.saved_l),
            func.count(factor),
        )
        .select_from(scope.outerjoin(co2, co2.c.vehicle_id == scope.c.vehicle))
        .group_by(func.grouping_sets(*keys))
    )


def _grouped_in_sql(connection, statement: Select, by: Sequence[str]) -> dict[str, dict[Any, Totals]]:
    """:func:`grouped_totals` from the rows of :func:`grouped_totals_statement` (a few per driver, vehicle and
    day), through the DB-API cursor."""
    n = len(by)
    # GROUPING() has a bit per key, the first the highest; a set of one key has that key's bit 0
    which = {(2**n - 1) ^ (1 << (n - 1 - i)): i for i in range(n)}
    out: dict[str, dict[Any, Totals]] = {name: {} for name in by}
    result = connection.execute(statement)
    try:
        rows = result.cursor.fetchall()
    finally:
        result.close()
    groups: list[list[tuple]] = [[] for _ in by]
    for row in rows:
        i = which[row[0]]
        key = row[1 + i]
        if key is not None:  # the driver set's trips without a driver
            groups[i].append((key, row[1 + n :]))
    for i, name in enumerate(by):
        parse = _KEY_PARSERS[name]
        for key, (trips, *summed, co2_kg, saved_co2_kg, known) in sorted(groups[i], key=lambda g: g[0]):
            if not known:
                co2_kg = saved_co2_kg = None
            out[name][parse(key)] = _group_totals(trips, summed, co2_kg, saved_co2_kg)
    return out


def optional_int(value: Any) -> int | None:
    """``value`` as an int, None for None/NaN/NA (pandas turns a nullable integer column into floats)."""
    if value is None or pd.isna(value):
        return None
    return int(value)


@dataclass(frozen=True)
class TripRow:
    """One trip of :func:`trip_totals` in plain Python values."""

    trip_id: int
    driver_id: int | None
    vehicle_id: int
    started_at: datetime | None
    status: str
    totals: Totals


def trip_rows(frame: pd.DataFrame) -> list[TripRow]:
    """The rows of a :func:`trip_totals` frame, in its order (newest first)."""
    out = []
    for record in frame.to_dict("records"):
        when = record["when"]
        out.append(
            TripRow(
                trip_id=int(record["trip_id"]),
                driver_id=optional_int(record["driver_id"]),
                vehicle_id=int(record["vehicle_id"]),
                started_at=None if pd.isna(when) else pd.Timestamp(when).to_pydatetime(),
                status=str(record["status"]),
                totals=_row_totals(record),
            )
        )
    return out


def _row_totals(row: Mapping[str, Any]) -> Totals:
    factor = row["factor"]
    known = factor is not None and math.isfinite(factor)
    return Totals(
        trips=1,
        green=int(row["green"]),
        yellow=int(row["yellow"]),
        red=int(row["red"]),
        unscored=int(row["unscored"]),
        fuel_l=float(row["fuel_l"]),
        eco_l=float(row["eco_l"]),
        saved_l=float(row["saved_l"]),
        distance_km=float(row["distance_km"]),
        co2_kg=float(row["co2_kg"]) if known else None,
        saved_co2_kg=float(row["saved_co2_kg"]) if known else None,
    )


# --- the fleet overview ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class DriverRank:
    rank: int
    driver_id: int
    name: str
    totals: Totals


@dataclass(frozen=True)
class VehicleTotals:
    vehicle_id: int
    name: str
    profile: str
    fuel_type: str | None
    totals: Totals


@dataclass(frozen=True)
class DayLeaves:
    day: Any
    totals: Totals


@dataclass(frozen=True)
class Overview:
    totals: Totals
    drivers: tuple[DriverRank, ...]
    days: tuple[DayLeaves, ...]
    vehicles: tuple[VehicleTotals, ...]


def _rank_key(item: tuple[int, Totals]) -> tuple:
    driver_id, t = item
    share = t.green_share
    saving = t.saved_l_per_100km
    return (share is None, -(share or 0.0), saving is None, saving or 0.0, driver_id)


_NAMES_BY_ID_MAX = 50
"""Up to this many drivers, :func:`rank_drivers` reads their names by id."""


def rank_drivers(
    session: Session, per_driver: Mapping[int, Totals], *, fleet_id: int | None = None
) -> tuple[DriverRank, ...]:
    """Drivers ranked by green share (highest first), then by savings potential per 100 km (lowest first),
    then id; drivers without a scored minute come last. Given ``fleet_id``, many drivers' names are read as the
    fleet's drivers (one ``WHERE fleet_id`` instead of an ``IN`` of a thousand ids), any other id by its id."""
    ids = [int(d) for d in per_driver]
    if fleet_id is not None and len(ids) > _NAMES_BY_ID_MAX:
        names = dict(session.execute(select(Driver.id, Driver.name).where(Driver.fleet_id == fleet_id)).all())
        names.update(driver_names(session, [d for d in ids if d not in names]))
    else:
        names = driver_names(session, ids)
    ranked = sorted(((int(d), t) for d, t in per_driver.items()), key=_rank_key)
    return tuple(DriverRank(i + 1, d, names.get(d, ""), t) for i, (d, t) in enumerate(ranked))


def driver_ranking(session: Session, principal: Principal, where: TripFilter) -> tuple[DriverRank, ...]:
    """The drivers of the visible trips matching ``where``, ranked (:func:`rank_drivers`)."""
    per_driver = grouped_totals(session, principal, where, "driver")["driver"]
    return rank_drivers(session, per_driver, fleet_id=principal.fleet_id)


def fleet_overview(session: Session, principal: Principal, where: TripFilter) -> Overview:
    """Drivers ranked by green share, leaf mix per day, vehicles with their totals (module docstring): one
    read of the trips' stored totals grouped per driver, vehicle and day; the grand total is the sum of the
    days."""
    vehicles = vehicle_names(session, principal.fleet_id)
    factors = {vid: f for vid, (_, _, f) in vehicles.items()}
    groups = grouped_totals(session, principal, where, "driver", "vehicle", "day", factors=factors)
    vehicle_rows = tuple(
        VehicleTotals(v, vehicles[v][0], vehicles[v][1], fuel_type(vehicles[v][1]), t)
        for v, t in sorted(groups["vehicle"].items())
    )
    days = tuple(DayLeaves(d, t) for d, t in sorted(groups["day"].items()))
    totals = Totals.combine(d.totals for d in days)
    drivers = rank_drivers(session, groups["driver"], fleet_id=principal.fleet_id)
    return Overview(totals, drivers, days, vehicle_rows)


# --- a driver's profile ---------------------------------------------------------------------------------

TERM_WORDS: dict[str, tuple[str, str]] = {
    "v2": ("(m/s)²/100 of squared speed", "(m/s)²/100"),
    "acc": ("m/s² of acceleration", "m/s²"),
    "GasPedal": ("% of accelerator pedal", "%"),
    "IntakeAir": ("mg/cycle of intake air", "mg/cycle"),
    "RPM": ("1/min of engine speed", "1/min"),
}
"""How a slope term reads in words (what one unit of it is) and its unit."""

SAME_AS_FLEET = 0.005
"""Relative differences below this (0.5 %) read "as much fuel as the fleet"."""


@dataclass(frozen=True)
class EffectTerm:
    """One random effect b of the driver against the population (fixed effect β of the same term)."""

    term: str
    value: float
    unit: str
    fixed_effect: float | None
    population_sd: float | None
    z: float | None
    relative: float | None
    meaning: str


@dataclass(frozen=True)
class DriverEffectsReport:
    model: FuelModelVersion
    builtin: bool
    response: str
    method: str | None
    n_obs: int | None
    last_trip_id: int | None
    updated_at: datetime | None
    reference_fm: float | None
    terms: tuple[EffectTerm, ...]


@dataclass(frozen=True)
class GapStats:
    """Median, its 95 % distribution-free confidence interval (order statistics, ``car_following.summary``;
    None below 6 windows, ``ci_coverage`` its exact coverage) and quartiles of one ACC parameter over the
    accepted calibration windows (neither refused nor flagged)."""

    windows: int
    median: float | None
    q25: float | None
    q75: float | None
    ci_low: float | None = None
    ci_high: float | None = None
    ci_coverage: float | None = None


@dataclass(frozen=True)
class AccFlagReason:
    """Flagged windows of one kind (the flag's words before the colon, e.g. "not physical"), with the latest
    window's full reason as an example."""

    reason: str
    windows: int
    example: str


@dataclass(frozen=True)
class AccPeriod:
    key: Any
    started_at: datetime | None
    time_gap_s: GapStats
    standstill_gap_m: GapStats


@dataclass(frozen=True)
class DriverProfile:
    driver: Driver
    effects: DriverEffectsReport | None
    effects_note: str | None
    acc_trips: tuple[AccPeriod, ...]
    acc_weeks: tuple[AccPeriod, ...]
    refused_windows: int
    acc_time_gap_s: GapStats
    acc_standstill_gap_m: GapStats
    flagged_windows: int
    flag_reasons: tuple[AccFlagReason, ...]
    weeks: tuple[tuple[str, Any, Totals], ...]
    totals: Totals
    trips: tuple[TripRow, ...]
    trips_total: int


def _model_terms(model: Any) -> tuple[dict[str, float], dict[str, float], str]:
    """(fixed effects {term: β}, population random SD {term: sd}, response) of an engine fuel model."""
    if isinstance(model, lmm.LmmFit):
        return dict(model.fixed_effects), dict(model.random_sd), model.response
    if isinstance(model, engine_fuel_models.LinearFuelModel):
        sd = np.sqrt(np.clip(np.diag(np.asarray(model.random_cov, dtype=float)), 0.0, None))
        return (
            dict(zip(model.fixed_terms, model.beta, strict=True)),
            dict(zip(model.random_terms, (float(s) for s in sd), strict=True)),
            model.response,
        )
    return {}, {}, "FM"


def _model_row(session: Session, fleet_id: int) -> tuple[FuelModelVersion | None, Any, bool]:
    """The fleet's active model row and engine model, else its built-in row (never created here: a GET does
    not write) with the thesis default model; (None, default, True) when the fleet never scored a trip."""
    row = session.scalars(
        select(FuelModelVersion)
        .where(FuelModelVersion.fleet_id == fleet_id, FuelModelVersion.active.is_(True))
        .order_by(FuelModelVersion.version.desc())
    ).first()
    if row is not None and row.method != fuel_model_service.BUILTIN_METHOD:
        label = f"fleet model v{row.version}"
        return (
            row,
            fuel_model_service.fuel_model_from_params(row.formula, row.params or {}, label=label),
            False,
        )
    builtin = session.scalars(
        select(FuelModelVersion).where(
            FuelModelVersion.fleet_id == fleet_id,
            FuelModelVersion.version == fuel_model_service.BUILTIN_VERSION,
        )
    ).first()
    return builtin, engine_fuel_models.thesis_default_model(), True


def _reference_fm(stats: Mapping[str, Any] | None, fixed: Mapping[str, float]) -> float | None:
    """The population model's mean prediction over the driver's own rows, Σ β_j · mean(x_j) [response unit],
    from the driver's sufficient statistics (row 0 of Σ u uᵀ holds Σ x_j); None without usable statistics."""
    if not stats:
        return None
    columns = list(stats.get("columns") or ())
    try:
        first = np.asarray(stats["crossprod"], dtype=float)[0]
    except (KeyError, IndexError, TypeError, ValueError):
        return None
    if not columns or first.shape != (len(columns),) or not first[0] > 0:
        return None
    means = dict(zip(columns, first / first[0], strict=True))
    if any(term not in means for term in fixed):
        return None
    value = float(sum(beta * means[term] for term, beta in fixed.items()))
    return value if math.isfinite(value) and value > 0 else None


def _more_less(relative: float) -> str:
    if abs(relative) < SAME_AS_FLEET:
        return "as much fuel as"
    return f"{abs(relative) * 100:.0f} % {'more' if relative > 0 else 'less'} fuel than"


def effect_meaning(
    term: str, value: float, fixed: float | None, reference_fm: float | None, response: str
) -> tuple[float | None, str]:
    """(relative difference to the fleet [-], the effect in plain words) of random effect ``value`` of ``term``.

    The intercept b0 [response unit, mg/injection for FM] is read against ``reference_fm``, the population's
    prediction at the driver's own speeds, accelerations and pedal; a slope b_j against its fixed effect β_j.
    """
    unit = "mg/injection" if response == "FM" else response
    if term == INTERCEPT:
        if reference_fm is None:
            more = "more" if value >= 0 else "less"
            return None, (
                f"uses {abs(value):.2f} {unit} {more} fuel than the fleet at the same speed and acceleration"
            )
        relative = value / reference_fm
        return relative, f"uses {_more_less(relative)} the fleet at the same speed and acceleration"
    label, _ = TERM_WORDS.get(term, (f"unit of {term}", ""))
    if fixed is None or fixed == 0.0:
        sign = "more" if value >= 0 else "less"
        return None, f"per {label} uses {abs(value):.3g} {unit} {sign} fuel than the fleet"
    relative = value / fixed
    return relative, (
        f"per {label} uses {_more_less(relative)} the fleet ({fixed + value:.4g} vs {fixed:.4g} {unit})"
    )


def driver_effects_report(session: Session, driver: Driver) -> tuple[DriverEffectsReport | None, str | None]:
    """The driver's random effects under the fleet's active fuel model, each read against the population."""
    try:
        row, model, builtin = _model_row(session, driver.fleet_id)
    except (TypeError, ValueError) as exc:
        return None, f"the fleet's active fuel model cannot be read: {exc}"
    if row is None:
        return None, "no trip of this fleet has been scored yet"
    stored = session.scalars(
        select(DriverEffects).where(
            DriverEffects.driver_id == driver.id, DriverEffects.fuel_model_id == row.id
        )
    ).first()
    if stored is None or not (stored.effects or {}).get("values"):
        return None, f"no trip of this driver has been scored under fuel model version {row.version} yet"
    stats_row = session.scalars(
        select(DriverStats).where(DriverStats.driver_id == driver.id, DriverStats.fuel_model_id == row.id)
    ).first()
    fixed, sds, response = _model_terms(model)
    reference = _reference_fm(stats_row.stats if stats_row is not None else None, fixed)
    effects = stored.effects
    terms = []
    for term, value in zip(effects.get("terms") or (), effects.get("values") or (), strict=False):
        if value is None:
            continue
        value = float(value)
        beta = fixed.get(term)
        sd = sds.get(term)
        relative, meaning = effect_meaning(term, value, beta, reference, response)
        unit = "mg/injection" if response == "FM" else response
        if term != INTERCEPT:
            unit = f"{unit} per {TERM_WORDS.get(term, ('', term))[1] or term}"
        terms.append(
            EffectTerm(
                term=term,
                value=value,
                unit=unit,
                fixed_effect=beta,
                population_sd=sd,
                z=value / sd if sd else None,
                relative=relative,
                meaning=meaning,
            )
        )
    report = DriverEffectsReport(
        model=row,
        builtin=builtin,
        response=response,
        method=effects.get("method"),
        n_obs=effects.get("n_obs"),
        last_trip_id=effects.get("last_trip_id"),
        updated_at=stored.updated_at,
        reference_fm=reference,
        terms=tuple(terms),
    )
    return report, None


def _gap_stats(values: pd.Series) -> GapStats:
    spread = car_following.parameter_spread(values.dropna().to_numpy(dtype=float), level=0.95)
    return GapStats(
        spread.n, spread.median, spread.q25, spread.q75, spread.ci_low, spread.ci_high, spread.coverage
    )


def _flag_reasons(flagged: pd.DataFrame) -> tuple[AccFlagReason, ...]:
    """Flagged windows grouped by the kind of reason (the words before the colon), most frequent first."""
    if flagged.empty:
        return ()
    frame = flagged.sort_values("when", kind="stable").assign(
        kind=flagged["flag"].str.split(":", n=1).str[0].str.strip()
    )
    out = [
        AccFlagReason(reason=str(kind), windows=len(group), example=str(group["flag"].iloc[-1]))
        for kind, group in frame.groupby("kind", sort=True)
    ]
    return tuple(sorted(out, key=lambda r: -r.windows))


def _acc_frame(session: Session, principal: Principal, driver_id: int, where: TripFilter) -> pd.DataFrame:
    query = (
        select(
            AccCalibration.trip_id,
            TRIP_WHEN,
            AccCalibration.time_gap_s,
            AccCalibration.standstill_gap_m,
            AccCalibration.refused,
            AccCalibration.flag,
        )
        .join(Trip, Trip.id == AccCalibration.trip_id)
        .where(Trip.driver_id == driver_id)
    )
    query = visible_trips(query, principal)
    if where.vehicle_id is not None:
        query = query.where(Trip.vehicle_id == where.vehicle_id)
    if where.date_from is not None:
        query = query.where(TRIP_WHEN >= where.date_from)
    if where.date_to is not None:
        query = query.where(TRIP_WHEN < where.date_to)
    rows = session.execute(query).all()
    return pd.DataFrame(
        [tuple(r) for r in rows],
        columns=["trip_id", "when", "time_gap_s", "standstill_gap_m", "refused", "flag"],
    )


def _acc_periods(frame: pd.DataFrame, key: str) -> tuple[AccPeriod, ...]:
    out = []
    for k, group in frame.groupby(key, sort=True):
        out.append(
            AccPeriod(
                key=k,
                started_at=group["when"].min(),
                time_gap_s=_gap_stats(group["time_gap_s"]),
                standstill_gap_m=_gap_stats(group["standstill_gap_m"]),
            )
        )
    return tuple(out)


def driver_profile(
    session: Session, principal: Principal, driver: Driver, where: TripFilter, *, limit: int = 100
) -> DriverProfile:
    """A driver's random effects in words, ACC time gap and stand-still gap over time, leaf trend per ISO week
    and trips (newest first, at most ``limit``), over the trips ``where`` selects."""
    where = TripFilter(where.date_from, where.date_to, where.vehicle_id, driver.id)
    effects, note = driver_effects_report(session, driver)
    acc = _acc_frame(session, principal, driver.id, where)
    refused = int(acc["refused"].notna().sum()) if not acc.empty else 0
    # flagged windows (fitted, not trusted) are kept in the table for the researcher, not in the summary
    flagged = acc[acc["refused"].isna() & acc["flag"].notna()]
    accepted = acc[acc["refused"].isna() & acc["flag"].isna() & acc["time_gap_s"].notna()].copy()
    if not accepted.empty:
        when = pd.to_datetime(accepted["when"], utc=True)
        accepted["week"] = iso_weeks(when)
    acc_trips = _acc_periods(accepted, "trip_id") if not accepted.empty else ()
    acc_weeks = _acc_periods(accepted, "week") if not accepted.empty else ()
    by_week: dict[tuple[int, int], list[Totals]] = {}
    for day, t in grouped_totals(session, principal, where, "day")["day"].items():
        by_week.setdefault(day.isocalendar()[:2], []).append(t)
    weeks = tuple(
        (f"{year}-W{week:02d}", date.fromisocalendar(year, week, 1), Totals.combine(parts))
        for (year, week), parts in sorted(by_week.items())
    )
    totals = Totals.combine(t for _, _, t in weeks)
    trips = tuple(trip_rows(trip_totals(session, principal, where, limit=limit)))
    return DriverProfile(
        driver=driver,
        effects=effects,
        effects_note=note,
        acc_trips=acc_trips,
        acc_weeks=acc_weeks,
        refused_windows=refused,
        acc_time_gap_s=_gap_stats(accepted["time_gap_s"]),
        acc_standstill_gap_m=_gap_stats(accepted["standstill_gap_m"]),
        flagged_windows=len(flagged),
        flag_reasons=_flag_reasons(flagged),
        weeks=weeks,
        totals=totals,
        trips=trips,
        trips_total=totals.trips,
    )


def driver_names(session: Session, ids: Sequence[int]) -> dict[int, str]:
    """{driver id: name} of ``ids``."""
    if not ids:
        return {}
    return dict(session.execute(select(Driver.id, Driver.name).where(Driver.id.in_(list(ids)))).all())
