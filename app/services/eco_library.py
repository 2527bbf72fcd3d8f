"""Eco-library use cases: the engine ``EcoLibrary`` of a fleet and vehicle class, and storing new candidates.

Each ``eco_library_entries`` row is one minute that beat the eco-driver (ratio < 1.0, thesis §4.2): the
driver's calibrated ACC β of that minute, its speed band, ratio and source trip/minute. Rows hold
``params`` = the engine ``EcoEntry.to_dict()`` of the candidate. :func:`load_eco_library` turns a fleet's
rows of one vehicle class into engine entries (one supporting minute each) and merges them with
``EcoLibrary.with_candidates`` — per (source driver, band), β and ratio weighted by minutes — so the
selection rule of ``app.engine.eco_library`` (support ≥ ``min_support`` minutes, lowest ratio) applies
to the fleet's real history. A trip being re-scored is left out of its own library, so re-scoring gives the
same result as the first scoring.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from app.engine.eco_library import EcoEntry, EcoLibrary, band_limits_kmh
from app.models import EcoLibraryEntry
from app.services.fuel_models import json_safe


def band_label(band: int) -> str:
    """Speed band as stored in ``speed_band``: ``"0-30"``, ``"30-60"``, ``"60-90"``, ``"90+"`` [km/h]."""
    lo, hi = band_limits_kmh(band)
    return f"{lo:g}+" if math.isinf(hi) else f"{lo:g}-{hi:g}"


def entry_of_row(row: EcoLibraryEntry) -> EcoEntry:
    """The engine entry (one supporting minute) of a stored candidate row."""
    p = row.params or {}
    return EcoEntry(
        beta=tuple(float(b) for b in row.beta),
        band=int(p["band"]),
        time_gap_s=float(p["time_gap_s"]),
        standstill_gap_m=float(p["standstill_gap_m"]),
        source=str(p.get("source") or "unknown"),
        ratio=float(row.ratio),
        n_minutes=1,
    )


def load_eco_library(
    session: Session, fleet_id: int, vehicle_class: str, *, exclude_trip_id: int | None = None
) -> EcoLibrary:
    """The eco library of ``fleet_id`` and ``vehicle_class`` (built-in defaults plus learned entries)."""
    query = select(EcoLibraryEntry).where(
        EcoLibraryEntry.fleet_id == fleet_id, EcoLibraryEntry.vehicle_class == vehicle_class
    )
    if exclude_trip_id is not None:
        query = query.where(
            (EcoLibraryEntry.source_trip_id.is_(None)) | (EcoLibraryEntry.source_trip_id != exclude_trip_id)
        )
    rows = session.scalars(query.order_by(EcoLibraryEntry.id)).all()
    base = EcoLibrary(fleet=str(fleet_id), vehicle_class=vehicle_class)
    return base.with_candidates(entry_of_row(r) for r in rows)


def replace_trip_candidates(
    session: Session,
    *,
    fleet_id: int,
    vehicle_class: str,
    trip_id: int,
    candidates: Iterable[tuple[int, EcoEntry]],
) -> list[EcoLibraryEntry]:
    """Replace trip ``trip_id``'s candidates by ``candidates`` = (minute index, EcoEntry) pairs; flush."""
    session.execute(delete(EcoLibraryEntry).where(EcoLibraryEntry.source_trip_id == trip_id))
    rows: list[EcoLibraryEntry] = []
    for minute, entry in candidates:
        if not math.isfinite(entry.ratio):
            continue
        params: dict[str, Any] = json_safe(entry.to_dict())
        rows.append(
            EcoLibraryEntry(
                fleet_id=fleet_id,
                vehicle_class=vehicle_class,
                speed_band=band_label(entry.band),
                beta=[float(b) for b in entry.beta],
                source_trip_id=trip_id,
                source_minute=int(minute),
                ratio=float(entry.ratio),
                params=params,
            )
        )
    session.add_all(rows)
    session.flush()
    return rows
