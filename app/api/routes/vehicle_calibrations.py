"""A vehicle's calibration: recompute it (a job), list its versions (``app/services/vehicle_calibration.py``).

``GET /api/v1/vehicles/{id}`` (app/api/routes/fleets.py) shows the active version. Admins and managers ask for a
calibration; every role that sees the vehicle reads its versions.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response, status
from sqlalchemy import select

from app.api.deps import CurrentPrincipal, ExecutorDep, ManagerPrincipal, RowId, SessionDep
from app.models import Job, VehicleCalibrationJob
from app.schemas.common import PROBLEM_RESPONSES, Problem
from app.schemas.vehicle_calibration import (
    CalibrationAccepted,
    CalibrationJobRead,
    VehicleCalibrationList,
    VehicleCalibrationRead,
)
from app.services import vehicle_calibration

router = APIRouter(prefix="/api/v1/vehicles", tags=["fleet"])


@router.post(
    "/{vehicle_id}/calibration",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=CalibrationAccepted,
    responses={
        **PROBLEM_RESPONSES,
        403: {"model": Problem, "description": "Only admins and managers recalibrate a vehicle."},
        409: {"model": Problem, "description": "The vehicle has no scored trip (`no-trips`)."},
    },
    summary="Recompute a vehicle's calibration",
)
def request_calibration(
    vehicle_id: RowId,
    session: SessionDep,
    principal: ManagerPrincipal,
    executor: ExecutorDep,
    response: Response,
    rescore: Annotated[
        bool,
        Query(description="When the new version is made, queue the vehicle's trips for re-scoring with it."),
    ] = False,
) -> CalibrationAccepted:
    """Queue a calibrate_vehicle job: the vehicle's newest scored trips (up to ECOLEAF_CALIBRATION_MAX_HOURS of
    driving) give a new version, which becomes the active one."""
    car, job = vehicle_calibration.request_calibration(
        session, principal, vehicle_id, rescore=rescore, dispatch=executor.submit
    )
    response.headers["Location"] = f"/api/v1/vehicles/{car.id}/calibrations"
    return CalibrationAccepted(vehicle_id=car.id, job_id=job.id, status=job.status, rescore=rescore)


@router.get(
    "/{vehicle_id}/calibrations",
    response_model=VehicleCalibrationList,
    responses=PROBLEM_RESPONSES,
    summary="A vehicle's calibration versions",
)
def list_calibrations(
    vehicle_id: RowId, session: SessionDep, principal: CurrentPrincipal
) -> VehicleCalibrationList:
    """Every version, newest first, and the vehicle's newest calibration jobs with their status."""
    rows = vehicle_calibration.list_versions(session, principal, vehicle_id)
    jobs = session.execute(
        select(VehicleCalibrationJob, Job)
        .join(Job, Job.id == VehicleCalibrationJob.job_id)
        .where(VehicleCalibrationJob.vehicle_id == vehicle_id)
        .order_by(Job.id.desc())
        .limit(10)
    ).all()
    return VehicleCalibrationList(
        items=[VehicleCalibrationRead(**vehicle_calibration.summary(r)) for r in rows],
        total=len(rows),
        jobs=[
            CalibrationJobRead(
                job_id=j.id,
                status=j.status,
                error=j.error,
                reason=s.reason,
                rescore=s.rescore,
                calibration_id=s.calibration_id,
                created_at=s.created_at,
            )
            for s, j in jobs
        ],
    )
