"""Eco-library use cases: the engine ``EcoLibrary`` of a fleet and vehicle class, and storing new candidates.

Each ``eco_library_entries`` row is one minute that beat the eco-driver (ratio < 1.0, thesis §4.2): the
driver's calibrated ACC β of that minute, its speed band, ratio and source trip/minute. Rows hold
``params`` = the engine ``EcoEntry.to_dict()`` of the candidate. :func:`load_eco_library` turns a fleet's
rows of one vehicle class into engine entries (one supporting minute each) and merges them with
``EcoLibrary.with_candidates`` — per (source driver, band), β and ratio weighted by minutes — so the
selection rule of ``app.engine.eco_library`` (support ≥ ``min_support`` minutes, lowest ratio) applies
to the fleet's real history. A trip being re-scored is left out of its own library, so re-scoring gives the
same result as the first scoring.

A manager can *retire* an entry (:func:`set_retired`): it keeps its row and provenance (``retired_at`` set) but
:func:`load_eco_library` no longer reads it, so later scoring chooses another entry or the built-in default;
*restoring* clears ``retired_at``. :func:`list_entries` is the library as the API shows it, with provenance.
"""

from __future__ import annotations

import math
import threading
import weakref
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import case, delete, func, insert, select
from sqlalchemy.orm import Session

from app.engine.eco_library import EcoEntry, EcoLibrary, band_limits_kmh, refusal
from app.errors import NotFound
from app.models import EcoLibraryEntry, MinuteScore, Trip, utcnow
from app.services.auth import Principal
from app.services.fuel_models import json_safe
from app.services.trips import visible_trips


def band_label(band: int) -> str:
    """Speed band as stored in ``speed_band``: ``"0-30"``, ``"30-60"``, ``"60-90"``, ``"90+"`` [km/h]."""
    lo, hi = band_limits_kmh(band)
    return f"{lo:g}+" if math.isinf(hi) else f"{lo:g}-{hi:g}"


def entry_of_row(row) -> EcoEntry:
    """The engine entry (one supporting minute) of a stored candidate row (an ``EcoLibraryEntry`` or a row of
    its ``beta``, ``params`` and ``ratio``)."""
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


def unusable_because(row) -> str | None:
    """Why scoring never merges stored candidate ``row`` into the library (``eco_library.refusal``), in words;
    None when it does (retired or not: retiring is said apart)."""
    try:
        entry = entry_of_row(row)
    except (KeyError, TypeError, ValueError) as exc:
        return f"its stored parameters cannot be read ({exc})"
    return refusal(entry)


@dataclass(frozen=True)
class _Loaded:
    """A library as loaded, with the signature of the rows it was built from (their count, largest and summed id)
    and each row's entry by id (to take a row out again when it is retired or replaced)."""

    count: int
    max_id: int
    id_sum: int
    library: EcoLibrary
    entries: dict[int, EcoEntry]


_LOADED: weakref.WeakKeyDictionary[Any, dict[tuple[int, str], _Loaded]] = weakref.WeakKeyDictionary()
_LOADED_LOCK = threading.Lock()
_MAX_ADDED_BY_ID = 500  # more rows added below the kept largest id (restored entries) than this: a whole load


def load_eco_library(
    session: Session, fleet_id: int, vehicle_class: str, *, exclude_trip_id: int | None = None
) -> EcoLibrary:
    """The eco library of ``fleet_id`` and ``vehicle_class`` (built-in defaults plus learned entries that are
    not retired).

    Every scoring job needs it and the rows change little between jobs, so the library is kept per database
    engine and brought up to date from what changed: one aggregate (count, largest and summed id of the rows in
    use) tells whether it is unchanged; else the ids in use tell which rows came (merged in with
    ``with_candidates``, the same merge as a whole load) and which went (retired, or replaced by a re-score:
    taken out with ``without_candidates``). A trip that has rows of its own (a re-score) gets the library
    without them: its first scoring did not see them either.
    """
    in_use = (
        EcoLibraryEntry.fleet_id == fleet_id,
        EcoLibraryEntry.vehicle_class == vehicle_class,
        EcoLibraryEntry.retired_at.is_(None),  # a retired entry keeps its provenance but is never chosen
    )
    own = EcoLibraryEntry.source_trip_id == (-1 if exclude_trip_id is None else exclude_trip_id)
    count, max_id, id_sum, n_own = session.execute(
        select(
            func.count(),
            func.coalesce(func.max(EcoLibraryEntry.id), 0),
            func.coalesce(func.sum(EcoLibraryEntry.id), 0),
            func.coalesce(func.sum(case((own, 1), else_=0)), 0),
        ).where(*in_use)
    ).one()
    loaded = _kept(session, fleet_id, vehicle_class, in_use, (count, max_id, id_sum))
    if n_own:  # a re-score: the trip's own rows taken out again
        ids = session.scalars(select(EcoLibraryEntry.id).where(*in_use, own))
        return loaded.library.without_candidates(loaded.entries[i] for i in ids if i in loaded.entries)
    return loaded.library


def _kept(session: Session, fleet_id: int, vehicle_class: str, in_use: tuple, signature: tuple) -> _Loaded:
    """The library of every row in use, kept for this engine and brought up to date (``signature``: the rows'
    count, largest and summed id now)."""
    count, max_id, id_sum = signature
    engine = session.get_bind()
    key = (fleet_id, vehicle_class)
    with _LOADED_LOCK:
        loaded = _LOADED.setdefault(engine, {}).get(key)
    if loaded is not None and (loaded.count, loaded.max_id, loaded.id_sum) == (count, max_id, id_sum):
        return loaded
    if loaded is not None:
        new_rows = (
            _rows(session, *in_use, EcoLibraryEntry.id > loaded.max_id) if max_id > loaded.max_id else []
        )
        added = {r.id: entry_of_row(r) for r in new_rows}  # in use when read
        if loaded.count + len(added) == count and loaded.id_sum + sum(added) == id_sum:  # rows only came
            library = loaded.library.with_candidates(added.values())
            return _remember(engine, key, library, {**loaded.entries, **added})
        # rows went too (retired, replaced by a re-score): the ids in use say which
        now = set(session.scalars(select(EcoLibraryEntry.id).where(*in_use)))
        below = [i for i in now if i <= loaded.max_id and i not in loaded.entries]  # restored entries
        if len(below) <= _MAX_ADDED_BY_ID:
            if below:
                added.update(
                    (r.id, entry_of_row(r)) for r in _rows(session, *in_use, EcoLibraryEntry.id.in_(below))
                )
            gone = [e for i, e in loaded.entries.items() if i not in now]
            library = loaded.library.without_candidates(gone).with_candidates(added.values())
            entries = {i: e for i, e in loaded.entries.items() if i in now} | added
            return _remember(engine, key, library, entries)
    rows = _rows(session, *in_use)
    entries = {r.id: entry_of_row(r) for r in rows}
    base = EcoLibrary(fleet=str(fleet_id), vehicle_class=vehicle_class)
    return _remember(engine, key, base.with_candidates(entries.values()), entries)


def _rows(session: Session, *where) -> list:
    """The library rows matching ``where`` by id (columns, not ORM objects: the library grows)."""
    query = select(EcoLibraryEntry.id, EcoLibraryEntry.beta, EcoLibraryEntry.params, EcoLibraryEntry.ratio)
    return list(session.execute(query.where(*where).order_by(EcoLibraryEntry.id)))


def _remember(engine, key: tuple[int, str], library: EcoLibrary, entries: dict[int, EcoEntry]) -> _Loaded:
    ids = entries.keys()
    loaded = _Loaded(len(ids), max(ids, default=0), sum(ids), library, entries)
    with _LOADED_LOCK:
        _LOADED.setdefault(engine, {})[key] = loaded
    return loaded


def replace_trip_candidates(
    session: Session,
    *,
    fleet_id: int,
    vehicle_class: str,
    trip_id: int,
    candidates: Iterable[tuple[int, EcoEntry]],
) -> int:
    """Replace trip ``trip_id``'s candidates by ``candidates`` = (minute index, EcoEntry) pairs; returns how many
    rows were stored (one executemany, no RETURNING: psycopg parses a multi-row INSERT's text on every call).

    A minute whose entry was retired stays retired when the trip is scored again (same ``retired_at``)."""
    retired = dict(
        session.execute(
            select(EcoLibraryEntry.source_minute, EcoLibraryEntry.retired_at).where(
                EcoLibraryEntry.source_trip_id == trip_id, EcoLibraryEntry.retired_at.is_not(None)
            )
        ).all()
    )
    session.execute(delete(EcoLibraryEntry).where(EcoLibraryEntry.source_trip_id == trip_id))
    rows: list[dict[str, Any]] = [
        {
            "fleet_id": fleet_id,
            "vehicle_class": vehicle_class,
            "speed_band": band_label(entry.band),
            "beta": [float(b) for b in entry.beta],
            "source_trip_id": trip_id,
            "source_minute": int(minute),
            "ratio": float(entry.ratio),
            "params": json_safe(entry.to_dict()),
            "retired_at": retired.get(int(minute)),
        }
        for minute, entry in candidates
        if math.isfinite(entry.ratio)
    ]
    if rows:
        session.execute(insert(EcoLibraryEntry.__table__), rows)
    return len(rows)


# --- the library as the API shows it ---------------------------------------------------------------------


def _visible_entries(query, principal: Principal):
    """Entries of the caller's fleet; a driver user or a vehicle sees only entries learned on its own trips."""
    query = query.where(EcoLibraryEntry.fleet_id == principal.fleet_id)
    if principal.is_vehicle or principal.has_role("driver"):
        query = visible_trips(query.join(Trip, Trip.id == EcoLibraryEntry.source_trip_id), principal)
    return query


def list_entries(
    session: Session,
    principal: Principal,
    *,
    vehicle_class: str | None = None,
    speed_band: str | None = None,
    retired: bool | None = None,
    entry_id: int | None = None,
    limit: int = 100,
    offset: int = 0,
) -> tuple[list[tuple[EcoLibraryEntry, int | None, Any, float | None]], int]:
    """One page of the visible entries, by vehicle class, speed band, ratio (best first) and id, with the total.

    Each item is (entry, driver id of the source trip, source trip's start, the source minute's start in trip
    time [s]); the last three are None when the source trip was deleted. ``retired``: None = all, True = only
    retired entries, False = only entries in use; ``entry_id``: only that entry.
    """
    query = _visible_entries(select(EcoLibraryEntry.id), principal)
    if entry_id is not None:
        query = query.where(EcoLibraryEntry.id == entry_id)
    if vehicle_class is not None:
        query = query.where(EcoLibraryEntry.vehicle_class == vehicle_class)
    if speed_band is not None:
        query = query.where(EcoLibraryEntry.speed_band == speed_band)
    if retired is not None:
        query = query.where(
            EcoLibraryEntry.retired_at.is_not(None) if retired else EcoLibraryEntry.retired_at.is_(None)
        )
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    ids = select(query.subquery().c.id)
    source = Trip.__table__.alias("source_trip")
    minute = MinuteScore.__table__.alias("source_minute_row")
    rows = session.execute(
        select(EcoLibraryEntry, source.c.driver_id, source.c.started_at, minute.c.t_start_s)
        .outerjoin(source, source.c.id == EcoLibraryEntry.source_trip_id)
        .outerjoin(
            minute,
            (minute.c.trip_id == EcoLibraryEntry.source_trip_id)
            & (minute.c.minute_index == EcoLibraryEntry.source_minute),
        )
        .where(EcoLibraryEntry.id.in_(ids))
        .order_by(
            EcoLibraryEntry.vehicle_class,
            EcoLibraryEntry.speed_band,
            EcoLibraryEntry.ratio,
            EcoLibraryEntry.id,
        )
        .limit(limit)
        .offset(offset)
    ).all()
    return [tuple(r) for r in rows], total


def get_entry(session: Session, principal: Principal, entry_id: int) -> EcoLibraryEntry:
    """The entry if ``principal`` may see it, else NotFound (also for another fleet's id)."""
    entry = session.scalars(
        _visible_entries(select(EcoLibraryEntry).where(EcoLibraryEntry.id == entry_id), principal)
    ).first()
    if entry is None:
        raise NotFound(f"Eco-library entry {entry_id} not found.")
    return entry


def set_retired(session: Session, principal: Principal, entry_id: int, retired: bool) -> EcoLibraryEntry:
    """Retire (``retired``) or restore entry ``entry_id`` of the caller's fleet; idempotent (retiring a retired
    entry keeps its first ``retired_at``); flush."""
    entry = get_entry(session, principal, entry_id)
    if retired and entry.retired_at is None:
        entry.retired_at = utcnow()
    elif not retired:
        entry.retired_at = None
    session.flush()
    return entry
