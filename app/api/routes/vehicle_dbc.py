"""A vehicle's DBC file (``app/services/vehicle_dbc.py``): its CAN uploads' manufacturer and logger signals.

Admins and managers save and delete it; every role that sees the vehicle reads what it maps. Trips stored before
it was saved are read again with it on request (``POST /api/v1/vehicles/{id}/reread``, ``app/services/reread.py``).
"""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from app.api.deps import CurrentPrincipal, ExecutorDep, ManagerPrincipal, RowId, SessionDep
from app.schemas.common import PROBLEM_RESPONSES, Problem
from app.schemas.trip import RereadAccepted
from app.schemas.vehicle_dbc import VehicleDbcPut, VehicleDbcRead
from app.services import reread, vehicle_dbc

router = APIRouter(prefix="/api/v1/vehicles", tags=["fleet"])


@router.put(
    "/{vehicle_id}/dbc",
    response_model=VehicleDbcRead,
    responses={
        **PROBLEM_RESPONSES,
        201: {"model": VehicleDbcRead, "description": "The vehicle's first DBC was saved."},
        403: {"model": Problem, "description": "Only admins and managers save a DBC."},
    },
    summary="Save a vehicle's DBC",
)
def put_dbc(
    vehicle_id: RowId,
    body: VehicleDbcPut,
    response: Response,
    session: SessionDep,
    principal: ManagerPrincipal,
) -> VehicleDbcRead:
    """Decode every later CAN upload of the vehicle with this DBC (201 when it is the vehicle's first, 200 when it
    replaces one; trips already stored are unchanged until POST /api/v1/vehicles/{id}/reread). Refused with 422 when it does not parse (`bad-dbc`), when
    a signal that maps onto a canonical column has a unit the unit table does not know for it (`bad-dbc-unit`),
    or when `dbc_map` names a signal the file lacks or a column that does not exist (`bad-dbc-map`)."""
    row, created = vehicle_dbc.put_dbc(session, principal, vehicle_id, body.filename, body.dbc, body.dbc_map)
    if created:
        response.status_code = status.HTTP_201_CREATED
    return VehicleDbcRead(**vehicle_dbc.summary(row))


@router.get(
    "/{vehicle_id}/dbc",
    response_model=VehicleDbcRead,
    responses={
        **PROBLEM_RESPONSES,
        404: {"model": Problem, "description": "No such vehicle, or no DBC (`no-dbc`)."},
    },
    summary="A vehicle's DBC",
)
def get_dbc(vehicle_id: RowId, session: SessionDep, principal: CurrentPrincipal) -> VehicleDbcRead:
    """What the vehicle's DBC maps: each signal that becomes a canonical column, with its frame."""
    return VehicleDbcRead(**vehicle_dbc.summary(vehicle_dbc.get_dbc(session, principal, vehicle_id)))


@router.delete(
    "/{vehicle_id}/dbc",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=PROBLEM_RESPONSES,
    summary="Delete a vehicle's DBC",
)
def delete_dbc(vehicle_id: RowId, session: SessionDep, principal: ManagerPrincipal) -> Response:
    """Later CAN uploads of the vehicle are read for their OBD-II responses only."""
    vehicle_dbc.delete_dbc(session, principal, vehicle_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post(
    "/{vehicle_id}/reread",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=RereadAccepted,
    responses={
        **PROBLEM_RESPONSES,
        403: {"model": Problem, "description": "Only admins and managers have trips read again."},
    },
    summary="Read a vehicle's trips again",
)
def reread_vehicle_trips(
    vehicle_id: RowId, session: SessionDep, principal: ManagerPrincipal, executor: ExecutorDep
) -> RereadAccepted:
    """Queue a reread_trip job for each of the vehicle's stored trips (after its DBC was saved or changed, or a
    column mapping added): each raw upload is read again with the vehicle's current settings and scored again.
    Trips still streaming, or with a job queued or running, are skipped and counted."""
    car, trip_ids, job_ids, skipped = reread.request_vehicle_reread(
        session, principal, vehicle_id, dispatch=executor.submit
    )
    return RereadAccepted(vehicle_id=car.id, trip_ids=trip_ids, job_ids=job_ids, skipped=skipped)
