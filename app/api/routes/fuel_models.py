"""Fuel models as versions: ask for a fleet fit (a job), list the versions, read a report, activate one.

Admins and managers fit and activate; viewers read too. Driver users and vehicle tokens get 403: a report holds
every driver's data and prediction errors (the driver's own effects are in the driver profile).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Response, status

from app.api.deps import ExecutorDep, ManagerPrincipal, RowId, SessionDep, require_roles
from app.schemas.common import PROBLEM_RESPONSES, Problem
from app.schemas.fuel_model import (
    FitRequestRead,
    FuelModelActivated,
    FuelModelDetail,
    FuelModelFitAccepted,
    FuelModelFitCreate,
    FuelModelList,
    FuelModelRead,
    FuelModelReport,
)
from app.services import fuel_model_fits
from app.services.auth import Principal
from app.services.fuel_model_fits import FitRequest, VersionView

router = APIRouter(prefix="/api/v1/fuel-models", tags=["fuel models"])

ReaderPrincipal = Annotated[Principal, Depends(require_roles("admin", "manager", "viewer"))]

READ_RESPONSES = {
    **PROBLEM_RESPONSES,
    403: {
        "model": Problem,
        "description": "Driver users and vehicle tokens do not see the fleet's fuel models.",
    },
}
WRITE_RESPONSES = {
    **PROBLEM_RESPONSES,
    403: {"model": Problem, "description": "Only admins and managers fit and activate fuel models."},
}


def _read(view: VersionView) -> dict:
    row = view.row
    return {
        "id": row.id,
        "version": row.version,
        "formula": row.formula,
        "method": row.method,
        "variance": view.variance,
        "builtin": view.builtin,
        "fitted": view.fitted,
        "status": view.status,
        "job_id": None if view.job is None else view.job.id,
        "error": view.error,
        "created_at": row.created_at,
        "active": row.active,
        "activated_at": row.activated_at,
        "n_drivers": view.n_drivers,
        "n_rows": view.n_rows,
        "n_trips": view.n_trips,
    }


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=FuelModelFitAccepted,
    responses={
        **WRITE_RESPONSES,
        400: {"model": Problem, "description": "No trip of the fleet matches (`no-trips`)."},
        422: {
            "model": Problem,
            "description": "A formula, model or variance function that cannot be fitted.",
        },
    },
    summary="Fit a fleet fuel model",
)
def create_fit(
    body: FuelModelFitCreate,
    session: SessionDep,
    principal: ManagerPrincipal,
    executor: ExecutorDep,
    response: Response,
) -> FuelModelFitAccepted:
    """Queue a fit of a linear mixed fuel model on the chosen trips' stored traces: drivers are split into a
    calibration group (fitted) and a control group (validated); the new version holds the full report once its
    job is done. Nothing is activated: see POST /api/v1/fuel-models/{id}/activate."""
    request = FitRequest(
        trip_ids=None if body.trip_ids is None else tuple(body.trip_ids),
        date_from=body.date_from,
        date_to=body.date_to,
        vehicle_ids=None if body.vehicle_ids is None else tuple(body.vehicle_ids),
        model=body.model,
        formula=body.formula,
        method=body.method,
        variance=body.variance,
        calibration_share=body.calibration_share,
        seed=body.seed,
    )
    row, job = fuel_model_fits.request_fit(session, principal, request, dispatch=executor.submit)
    response.headers["Location"] = f"/api/v1/fuel-models/{row.id}"
    return FuelModelFitAccepted(id=row.id, version=row.version, status=job.status, job_id=job.id)


@router.get(
    "", response_model=FuelModelList, responses=READ_RESPONSES, summary="List the fleet's fuel models"
)
def list_versions(session: SessionDep, principal: ReaderPrincipal) -> FuelModelList:
    """Every version of the fleet, newest first, with the status of its fit job and whether it is active."""
    items = [FuelModelRead(**_read(v)) for v in fuel_model_fits.list_versions(session, principal)]
    return FuelModelList(items=items, total=len(items))


@router.get(
    "/{version_id}", response_model=FuelModelDetail, responses=READ_RESPONSES, summary="A fuel model's report"
)
def get_version(version_id: RowId, session: SessionDep, principal: ReaderPrincipal) -> FuelModelDetail:
    """The version, its request and, once fitted, the full report: the thesis's Tables 3–13 and the plots' data."""
    view = fuel_model_fits.get_version(session, principal, version_id)
    request, report = view.request, view.report
    return FuelModelDetail(
        **_read(view),
        request=None if request is None else FitRequestRead.model_validate(request),
        report=None if report is None else FuelModelReport.model_validate(report),
    )


@router.post(
    "/{version_id}/activate",
    response_model=FuelModelActivated,
    responses={
        **WRITE_RESPONSES,
        409: {"model": Problem, "description": "The version has no fitted model (`not-fitted`)."},
    },
    summary="Make a fuel model the active one",
)
def activate_version(
    version_id: RowId,
    session: SessionDep,
    principal: ManagerPrincipal,
    executor: ExecutorDep,
    rescore: Annotated[
        bool, Query(description="Also queue every scored or failed trip of the fleet for re-scoring with it.")
    ] = False,
) -> FuelModelActivated:
    """Make the version the fleet's one active fuel model: trips scored from now on use it (and its drivers'
    random effects). With rescore=true the fleet's trips are queued for re-scoring."""
    view, jobs = fuel_model_fits.activate_version(
        session, principal, version_id, rescore=rescore, dispatch=executor.submit
    )
    return FuelModelActivated(**_read(view), rescore_jobs=len(jobs))
