"""The fleet's eco library: learned eco ACC parameters with provenance; retire and restore entries."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import MAX_ROW_ID, CurrentPrincipal, ManagerPrincipal, RowId, SessionDep
from app.models import EcoLibraryEntry
from app.schemas.common import PROBLEM_RESPONSES, Problem
from app.schemas.eco_library import EcoLibraryEntryRead, EcoLibraryList
from app.services import eco_library
from app.services.auth import Principal

router = APIRouter(prefix="/api/v1/eco-library", tags=["eco library"])


WRITE_RESPONSES = {
    **PROBLEM_RESPONSES,
    403: {"model": Problem, "description": "Only admins and managers retire or restore entries."},
}


def _read(
    entry: EcoLibraryEntry, driver_id=None, trip_started_at=None, minute_t_start_s=None
) -> EcoLibraryEntryRead:
    params = entry.params or {}
    why = eco_library.unusable_because(entry)
    return EcoLibraryEntryRead(
        id=entry.id,
        vehicle_class=entry.vehicle_class,
        speed_band=entry.speed_band,
        beta=[float(b) for b in entry.beta],
        time_gap_s=params.get("time_gap_s"),
        standstill_gap_m=params.get("standstill_gap_m"),
        ratio=entry.ratio,
        source=params.get("source"),
        source_trip_id=entry.source_trip_id,
        source_minute=entry.source_minute,
        driver_id=driver_id,
        trip_started_at=trip_started_at,
        minute_t_start_s=minute_t_start_s,
        created_at=entry.created_at,
        retired=entry.retired_at is not None,
        retired_at=entry.retired_at,
        usable=entry.retired_at is None and why is None,
        unusable_because=None if entry.retired_at is not None else why,
    )


def _provenance(session, principal: Principal, entry: EcoLibraryEntry) -> EcoLibraryEntryRead:
    rows, _ = eco_library.list_entries(session, principal, entry_id=entry.id, limit=1)
    return _read(*rows[0]) if rows else _read(entry)


@router.get("", response_model=EcoLibraryList, responses=PROBLEM_RESPONSES, summary="List the eco library")
def list_entries(
    session: SessionDep,
    principal: CurrentPrincipal,
    vehicle_class: Annotated[str | None, Query(description="Only entries of this vehicle class.")] = None,
    speed_band: Annotated[
        str | None, Query(description="Only this speed band: 0-30, 30-60, 60-90 or 90+.")
    ] = None,
    retired: Annotated[
        bool | None,
        Query(description="true: only retired entries; false: only entries in use; omitted: all."),
    ] = None,
    limit: Annotated[int, Query(ge=1, le=500, description="Page size.")] = 100,
    offset: Annotated[int, Query(ge=0, le=MAX_ROW_ID, description="Items to skip.")] = 0,
) -> EcoLibraryList:
    """The minutes that beat the eco-driver and whose calibrated ACC parameters the eco-driver may use, with
    their provenance (driver, trip, minute, when) and whether they are retired. A driver user or a vehicle token
    sees only entries learned on its own trips."""
    rows, total = eco_library.list_entries(
        session,
        principal,
        vehicle_class=vehicle_class,
        speed_band=speed_band,
        retired=retired,
        limit=limit,
        offset=offset,
    )
    return EcoLibraryList(items=[_read(*r) for r in rows], total=total)


@router.post(
    "/{entry_id}/retire",
    response_model=EcoLibraryEntryRead,
    responses=WRITE_RESPONSES,
    summary="Retire an entry",
)
def retire_entry(entry_id: RowId, session: SessionDep, principal: ManagerPrincipal) -> EcoLibraryEntryRead:
    """Keep the entry and its provenance but never choose it again when scoring (trips scored from now on pick
    another entry or the built-in default; already scored trips change only when re-scored). Admins and managers
    only; retiring a retired entry changes nothing."""
    entry = eco_library.set_retired(session, principal, entry_id, True)
    return _provenance(session, principal, entry)


@router.post(
    "/{entry_id}/restore",
    response_model=EcoLibraryEntryRead,
    responses=WRITE_RESPONSES,
    summary="Restore an entry",
)
def restore_entry(entry_id: RowId, session: SessionDep, principal: ManagerPrincipal) -> EcoLibraryEntryRead:
    """Put a retired entry back in use. Admins and managers only."""
    entry = eco_library.set_retired(session, principal, entry_id, False)
    return _provenance(session, principal, entry)
