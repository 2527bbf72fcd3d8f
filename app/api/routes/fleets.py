"""The caller's fleet, its vehicles and drivers (read-only; the admin CLI creates them)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import MAX_ROW_ID, CurrentPrincipal, DriverDep, SessionDep, VehicleDep
from app.schemas.common import PROBLEM_RESPONSES
from app.schemas.tenancy import DriverList, DriverRead, FleetRead, MeRead, VehicleList, VehicleRead
from app.schemas.vehicle_calibration import VehicleCalibrationRead, VehicleDetail
from app.services import tenancy, vehicle_calibration

router = APIRouter(prefix="/api/v1", tags=["fleet"])

Limit = Annotated[int, Query(ge=1, le=500, description="Page size.")]
Offset = Annotated[int, Query(ge=0, le=MAX_ROW_ID, description="Items to skip.")]


@router.get("/me", response_model=MeRead, responses=PROBLEM_RESPONSES, summary="Who am I")
def me(session: SessionDep, principal: CurrentPrincipal) -> MeRead:
    """The token's owner and fleet."""
    fleet = tenancy.get_fleet(session, principal)
    return MeRead(
        kind=principal.kind,
        role=principal.role,
        user_id=principal.user_id,
        vehicle_id=principal.vehicle_id,
        driver_id=principal.driver_id,
        fleet=FleetRead.model_validate(fleet),
    )


@router.get("/fleets/me", response_model=FleetRead, responses=PROBLEM_RESPONSES, summary="My fleet")
def my_fleet(session: SessionDep, principal: CurrentPrincipal) -> FleetRead:
    """The one fleet the caller belongs to."""
    return FleetRead.model_validate(tenancy.get_fleet(session, principal))


@router.get("/vehicles", response_model=VehicleList, responses=PROBLEM_RESPONSES, summary="List vehicles")
def list_vehicles(
    session: SessionDep, principal: CurrentPrincipal, limit: Limit = 100, offset: Offset = 0
) -> VehicleList:
    """The fleet's vehicles (a vehicle token sees only itself)."""
    rows, total = tenancy.list_vehicles(session, principal, limit=limit, offset=offset)
    return VehicleList(items=[VehicleRead.model_validate(r) for r in rows], total=total)


@router.get(
    "/vehicles/{vehicle_id}",
    response_model=VehicleDetail,
    responses=PROBLEM_RESPONSES,
    summary="Get a vehicle",
)
def get_vehicle(vehicle: VehicleDep, session: SessionDep) -> VehicleDetail:
    """One vehicle of the fleet, with its active calibration (GET /api/v1/vehicles/{id}/calibrations: all)."""
    active = vehicle_calibration.active_version(session, vehicle.id)
    return VehicleDetail(
        **VehicleRead.model_validate(vehicle).model_dump(),
        calibration=None if active is None else VehicleCalibrationRead(**vehicle_calibration.summary(active)),
    )


@router.get("/drivers", response_model=DriverList, responses=PROBLEM_RESPONSES, summary="List drivers")
def list_drivers(
    session: SessionDep, principal: CurrentPrincipal, limit: Limit = 100, offset: Offset = 0
) -> DriverList:
    """The fleet's drivers (a driver user sees only their own record)."""
    rows, total = tenancy.list_drivers(session, principal, limit=limit, offset=offset)
    return DriverList(items=[DriverRead.model_validate(r) for r in rows], total=total)


@router.get(
    "/drivers/{driver_id}", response_model=DriverRead, responses=PROBLEM_RESPONSES, summary="Get a driver"
)
def get_driver(driver: DriverDep) -> DriverRead:
    """One driver of the fleet."""
    return DriverRead.model_validate(driver)
