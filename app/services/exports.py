"""Tabular exports of minutes, trips and drivers as CSV or XLSX, tenancy-scoped like every read.

A table is built in memory, bounded by :data:`MAX_EXPORT_ROWS` (a larger request is refused with 400
``export-too-large`` before any row is read: narrow ``from``/``to``). Header names carry their unit in brackets
(``observed_fuel [l]``, ``consumption [l/100 km]``, ``started_at [UTC]``); the figures are those of the API
(:mod:`app.services.reports`): the trips and drivers tables hold the same numbers as the trip summaries and
the fleet overview's driver ranking. CSV: UTF-8, comma-separated, one header row, empty cells for nulls,
floats with every digit (``repr``), times ISO 8601 with offset. XLSX: one sheet of the same rows, floats to 16
significant digits (openpyxl's; Excel keeps 15), times as Excel date-times in UTC (Excel has no time zones).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from openpyxl import Workbook
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.errors import BadRequest
from app.models import MinuteScore, Trip
from app.services import reports
from app.services.auth import Principal

MAX_EXPORT_ROWS = 200_000
"""Most rows one export builds in memory (≈ 140 days of one vehicle's minutes, or 200,000 trips)."""

TABLES = ("minutes", "trips", "drivers")
FORMATS = ("csv", "xlsx")
XLSX_MEDIA_TYPE = "application/vnd.openxmlformats-officedocument.spreadsheetml.sheet"

TOTAL_COLUMNS = (
    ("green [minutes]", "green"),
    ("yellow [minutes]", "yellow"),
    ("red [minutes]", "red"),
    ("unscored [minutes]", "unscored"),
    ("green_share [-]", "green_share"),
    ("observed_fuel [l]", "fuel_l"),
    ("eco_fuel [l]", "eco_l"),
    ("saved_fuel [l]", "saved_l"),
    ("distance [km]", "distance_km"),
    ("consumption [l/100 km]", "l_per_100km"),
    ("savings_potential [l/100 km]", "saved_l_per_100km"),
    ("co2 [kg]", "co2_kg"),
    ("saved_co2 [kg]", "saved_co2_kg"),
)
"""Columns of a :class:`app.services.reports.Totals` in the trips and drivers tables: (header, field)."""

MINUTE_HEADER = (
    "trip_id",
    "vehicle_id",
    "driver_id",
    "trip_started_at [UTC]",
    "minute_index",
    "t_start [s]",
    "leaf",
    "reason",
    "observed_fuel [l]",
    "eco_fuel [l]",
    "saved_fuel [l]",
    "ratio [-]",
    "model_ratio [-]",
    "distance [m]",
    "mean_speed [km/h]",
    "reasons",
)


@dataclass(frozen=True)
class Table:
    """An export: its name (``minutes``, ``trips``, ``drivers``), header and rows."""

    name: str
    header: tuple[str, ...]
    rows: list[tuple[Any, ...]]


def _bounded(n: int, what: str) -> None:
    if n > MAX_EXPORT_ROWS:
        raise BadRequest(
            f"The export would hold {n} {what}, more than the {MAX_EXPORT_ROWS} one export may; narrow the "
            "date range (from, to).",
            code="export-too-large",
        )


def _num(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _filtered(query, principal: Principal, where: reports.TripFilter):
    return reports.filtered_trips(query, principal, where)


def reasons_text(explanation: dict[str, Any] | None) -> str:
    """A minute's reasons in one cell: ``message: 0.0123 l; message: ...``."""
    parts = []
    for r in (explanation or {}).get("reasons") or ():
        litres = _num(r.get("litres"))
        parts.append(f"{r.get('message')}: {litres!r} l" if litres is not None else str(r.get("message")))
    return "; ".join(parts)


def minutes_table(session: Session, principal: Principal, where: reports.TripFilter) -> Table:
    """One row per minute of the visible trips in range, by trip start, trip and minute."""
    join = select(MinuteScore.id).join(Trip, Trip.id == MinuteScore.trip_id)
    n = session.scalar(select(func.count()).select_from(_filtered(join, principal, where).subquery())) or 0
    _bounded(n, "minutes")
    m = MinuteScore
    query = select(
        Trip.id,
        Trip.vehicle_id,
        Trip.driver_id,
        reports.TRIP_WHEN,
        m.minute_index,
        m.t_start_s,
        m.leaf,
        m.reason,
        m.observed_l,
        m.eco_l,
        m.ratio,
        m.model_ratio,
        m.explanation,
    ).join(Trip, Trip.id == m.trip_id)
    query = _filtered(query, principal, where).order_by(reports.TRIP_WHEN, Trip.id, m.minute_index)
    rows = []
    for (
        trip_id,
        vehicle_id,
        driver_id,
        when,
        index,
        t0,
        leaf,
        reason,
        obs,
        eco,
        ratio,
        mratio,
        expl,
    ) in session.execute(query):
        expl = expl or {}
        saved = (
            max(obs - eco, 0.0)
            if leaf in reports.SCORED_LEAVES and obs is not None and eco is not None
            else None
        )
        rows.append(
            (
                trip_id,
                vehicle_id,
                driver_id,
                when,
                index,
                t0,
                leaf,
                reason,
                obs,
                eco,
                saved,
                ratio,
                mratio,
                _num(expl.get("distance_m")),
                _num(expl.get("mean_speed_kmh")),
                reasons_text(expl),
            )
        )
    return Table("minutes", MINUTE_HEADER, rows)


def _totals_cells(totals: reports.Totals) -> tuple[Any, ...]:
    values = totals.as_dict()
    return tuple(values[field] for _, field in TOTAL_COLUMNS)


def trips_table(session: Session, principal: Principal, where: reports.TripFilter) -> Table:
    """One row per visible trip in range with its summary figures, by start."""
    n = session.scalar(
        select(func.count()).select_from(_filtered(select(Trip.id), principal, where).subquery())
    )
    _bounded(n or 0, "trips")
    frame = reports.trip_totals(session, principal, where)
    vehicles = reports.vehicle_names(session, principal.fleet_id)
    drivers = reports.driver_names(session, [int(d) for d in frame["driver_id"].dropna().unique()])
    header = (
        "trip_id",
        "vehicle_id",
        "vehicle",
        "fuel_type",
        "driver_id",
        "driver",
        "started_at [UTC]",
        "status",
        *(h for h, _ in TOTAL_COLUMNS),
    )
    rows = []
    for trip in reversed(reports.trip_rows(frame)):  # oldest first, like the minutes
        vehicle = vehicles.get(trip.vehicle_id, ("", "", None))
        rows.append(
            (
                trip.trip_id,
                trip.vehicle_id,
                vehicle[0],
                reports.fuel_type(vehicle[1]),
                trip.driver_id,
                drivers.get(trip.driver_id) if trip.driver_id is not None else None,
                trip.started_at,
                trip.status,
                *_totals_cells(trip.totals),
            )
        )
    return Table("trips", header, rows)


def drivers_table(session: Session, principal: Principal, where: reports.TripFilter) -> Table:
    """The fleet overview's driver ranking over the visible trips in range, one row per driver."""
    n = session.scalar(
        select(func.count()).select_from(_filtered(select(Trip.id), principal, where).subquery())
    )
    _bounded(n or 0, "trips")
    header = ("rank", "driver_id", "driver", "trips", *(h for h, _ in TOTAL_COLUMNS))
    rows = [
        (d.rank, d.driver_id, d.name, d.totals.trips, *_totals_cells(d.totals))
        for d in reports.driver_ranking(session, principal, where)
    ]
    return Table("drivers", header, rows)


BUILDERS = {"minutes": minutes_table, "trips": trips_table, "drivers": drivers_table}


def build_table(session: Session, principal: Principal, name: str, where: reports.TripFilter) -> Table:
    """The export ``name`` (one of :data:`TABLES`)."""
    if name not in BUILDERS:
        raise BadRequest(f"Unknown export {name!r}; one of {', '.join(TABLES)}.", code="unknown-export")
    return BUILDERS[name](session, principal, where)


def _csv_cell(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, datetime):
        return value.astimezone(UTC).isoformat()
    if isinstance(value, float):
        return repr(float(value))  # a numpy float's repr would be "np.float64(...)"
    return value


def csv_chunks(table: Table, rows_per_chunk: int = 5000) -> Iterator[bytes]:
    """The table as UTF-8 CSV, in chunks (for a streamed response)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(table.header)
    for start in range(0, max(len(table.rows), 1), rows_per_chunk):
        writer.writerows([_csv_cell(v) for v in row] for row in table.rows[start : start + rows_per_chunk])
        yield buffer.getvalue().encode()
        buffer.seek(0)
        buffer.truncate()


def _xlsx_cell(value: Any) -> Any:
    if isinstance(value, datetime):
        return value.astimezone(UTC).replace(tzinfo=None)
    return value


def to_xlsx(table: Table) -> bytes:
    """The table as an XLSX workbook of one sheet named after it (write-only mode: rows are not kept twice)."""
    workbook = Workbook(write_only=True)
    sheet = workbook.create_sheet(title=table.name)
    sheet.append(list(table.header))
    for row in table.rows:
        sheet.append([_xlsx_cell(v) for v in row])
    out = io.BytesIO()
    workbook.save(out)
    return out.getvalue()


def export_filename(name: str, fmt: str, where: reports.TripFilter) -> str:
    """``ecoleaf-<name>[-<from>][-<to>].<fmt>`` with the dates of the range (UTC days)."""
    parts = [f"ecoleaf-{name}"]
    for value in (where.date_from, where.date_to):
        if value is not None:
            parts.append(value.astimezone(UTC).strftime("%Y%m%dT%H%M%SZ"))
    return "-".join(parts) + f".{fmt}"
