"""Trips: upload a trace, follow its status, list, delete."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Header, Query, Response, status

from app.api.deps import (
    MAX_ROW_ID,
    AdminPrincipal,
    CurrentPrincipal,
    ExecutorDep,
    ManagerPrincipal,
    RowId,
    SessionDep,
    SettingsDep,
    StorageDep,
    TripDep,
)
from app.api.filters import DriverIdQuery, VehicleIdQuery
from app.api.uploads import UploadDep
from app.errors import Forbidden, UnprocessableContent
from app.schemas.common import PROBLEM_RESPONSES, Problem
from app.schemas.trip import (
    MinuteList,
    MinuteRead,
    RereadAccepted,
    TripCreated,
    TripList,
    TripListItem,
    TripRead,
    TripTotals,
)
from app.services import reread, tenancy, trips
from app.services.auth import Principal

router = APIRouter(prefix="/api/v1/trips", tags=["trips"])

UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "description": (
            "The trace file, either as multipart/form-data (field `file`, plus optional form fields "
            "`driver_id`, `started_at`, `vehicle_id`, `format`) or as the raw request body with "
            "`?filename=` (and the same optional fields as query parameters). Content-Encoding gzip, "
            ".gz files and single-file .zip archives are inflated within the size limits."
        ),
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {"type": "string", "format": "binary", "description": "The log file."},
                        "driver_id": {
                            "type": "integer",
                            "minimum": 1,
                            "maximum": MAX_ROW_ID,
                            "description": "Driver of the trip (same fleet).",
                        },
                        "started_at": {
                            "type": "string",
                            "format": "date-time",
                            "description": "Trip start with a UTC offset; overrides the file's own.",
                        },
                        "vehicle_id": {
                            "type": "integer",
                            "minimum": 1,
                            "maximum": MAX_ROW_ID,
                            "description": "Vehicle, for admin/manager tokens (implied by a vehicle token).",
                        },
                        "format": {"type": "string", "description": "Reader to use instead of detecting it."},
                    },
                }
            },
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}

UPLOAD_RESPONSES = {
    **PROBLEM_RESPONSES,
    200: {
        "model": TripCreated,
        "description": "The same bytes or Idempotency-Key were already accepted: same trip.",
    },
    403: {"model": Problem, "description": "This token may not upload (viewers, drivers)."},
    409: {"model": Problem, "description": "Idempotency-Key reused for different bytes."},
    413: {"model": Problem, "description": "Upload, or its decompressed content, exceeds the size limits."},
    415: {"model": Problem, "description": "Unknown file format."},
    422: {
        "model": Problem,
        "description": "Unparseable or physically impossible content; names file, line/frame, rule.",
    },
    507: {
        "model": Problem,
        "description": "No space left for the upload's bytes or trace (`store`); nothing kept, retry later.",
    },
}


def _int_field(fields: dict[str, str], name: str) -> int | None:
    raw = fields.get(name)
    if raw is None or raw == "":
        return None
    try:
        value = int(raw)
    except ValueError:
        value = 0
    if not 1 <= value <= MAX_ROW_ID:
        raise UnprocessableContent(f"{name} must be an integer id.", code="validation-error", field=name)
    return value


def _started_at(fields: dict[str, str]) -> datetime | None:
    raw = fields.get("started_at")
    if not raw:
        return None
    try:
        value = datetime.fromisoformat(raw)
    except ValueError:
        raise UnprocessableContent(
            "started_at must be an ISO 8601 date-time.", code="validation-error", field="started_at"
        ) from None
    if value.tzinfo is None:
        raise UnprocessableContent(
            "started_at needs a UTC offset (e.g. 2026-03-06T07:14:35Z).",
            code="validation-error",
            field="started_at",
        )
    return value


def _upload_vehicle(session, principal: Principal, vehicle_id: int | None):
    if principal.is_vehicle:
        if vehicle_id is not None and vehicle_id != principal.vehicle_id:
            raise UnprocessableContent(
                "A vehicle token uploads only for its own vehicle.", code="wrong-vehicle", field="vehicle_id"
            )
        return tenancy.get_vehicle(session, principal, principal.vehicle_id)
    if not principal.has_role("admin", "manager"):
        raise Forbidden("Only vehicle tokens and admin or manager users may upload trips.")
    if vehicle_id is None:
        raise UnprocessableContent(
            "A user token must name the vehicle (vehicle_id).", code="validation-error", field="vehicle_id"
        )
    return tenancy.get_vehicle(session, principal, vehicle_id)


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=TripCreated,
    responses=UPLOAD_RESPONSES,
    openapi_extra=UPLOAD_BODY,
    summary="Upload a trip trace",
)
def upload_trip(
    principal: CurrentPrincipal,  # first: an unknown caller is refused before any of the body is read
    body: UploadDep,
    response: Response,
    session: SessionDep,
    storage: StorageDep,
    executor: ExecutorDep,
    settings: SettingsDep,
    idempotency_key: Annotated[
        str | None, Header(max_length=255, description="Retry-safe key: the same key returns the same trip.")
    ] = None,
) -> TripCreated:
    """Parse and store a trace; 202 with the new trip once the bytes are durable and the row committed."""
    fields = body.fields
    vehicle = _upload_vehicle(session, principal, _int_field(fields, "vehicle_id"))
    driver_id = _int_field(fields, "driver_id")
    driver = tenancy.get_driver(session, principal, driver_id) if driver_id is not None else None
    result = trips.accept_upload(
        session,
        storage,
        vehicle=vehicle,
        data=body.data,
        filename=body.parse_name,
        driver=driver,
        started_at=_started_at(fields),
        idempotency_key=idempotency_key,
        source_format=fields.get("format") or None,
        dispatch=executor.submit,
        max_bytes=settings.max_inflated_bytes,
    )
    response.headers["Location"] = f"{router.prefix}/{result.trip.id}"
    if not result.created:
        response.status_code = status.HTTP_200_OK
    return TripCreated.model_validate(result.trip)


@router.get("", response_model=TripList, responses=PROBLEM_RESPONSES, summary="List trips")
def list_trips(
    session: SessionDep,
    principal: CurrentPrincipal,
    vehicle_id: VehicleIdQuery = None,
    driver_id: DriverIdQuery = None,
    date_from: Annotated[
        datetime | None, Query(alias="from", description="Trips starting at or after this time (ISO 8601).")
    ] = None,
    date_to: Annotated[
        datetime | None, Query(alias="to", description="Trips starting before this time.")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=500, description="Page size.")] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_ROW_ID, description="Items to skip.")] = 0,
) -> TripList:
    """Trips visible to the caller, newest first: the fleet's for users, a driver's own, a vehicle's own."""
    for name, value in (("from", date_from), ("to", date_to)):
        if value is not None and value.tzinfo is None:
            raise UnprocessableContent(f"{name} needs a UTC offset.", code="validation-error", field=name)
    rows, total = trips.list_trips(
        session,
        principal,
        vehicle_id=vehicle_id,
        driver_id=driver_id,
        date_from=date_from,
        date_to=date_to,
        limit=limit,
        offset=offset,
    )
    return TripList(items=[TripListItem.model_validate(r) for r in rows], total=total)


@router.get("/{trip_id}", response_model=TripRead, responses=PROBLEM_RESPONSES, summary="Get one trip")
def get_trip(trip: TripDep) -> TripRead:
    """One trip with its status, signals and reader problems."""
    return TripRead.model_validate(trip)


@router.get(
    "/{trip_id}/minutes",
    response_model=MinuteList,
    responses=PROBLEM_RESPONSES,
    summary="A trip's minute leaves",
)
def list_minutes(trip: TripDep, session: SessionDep) -> MinuteList:
    """Each minute's fuel against the eco-driver, its leaf and the plain-words reasons, with the trip totals."""
    summary = trips.trip_summary(session, trip.id)
    totals = TripTotals(
        observed_l=summary.observed_l,
        eco_l=summary.eco_l,
        ratio=summary.ratio,
        green=summary.green,
        yellow=summary.yellow,
        red=summary.red,
        unscored=summary.unscored,
    )
    return MinuteList(
        items=[MinuteRead.model_validate(r) for r in trips.list_minutes(session, trip)], totals=totals
    )


@router.post(
    "/{trip_id}/reread",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=RereadAccepted,
    responses={
        **PROBLEM_RESPONSES,
        403: {"model": Problem, "description": "Only admins and managers have trips read again."},
        409: {
            "model": Problem,
            "description": "The trip is still streaming (`trip-live`) or has a job queued or running (`trip-busy`).",
        },
    },
    summary="Read a trip again",
)
def reread_trip(
    trip_id: RowId, session: SessionDep, principal: ManagerPrincipal, executor: ExecutorDep
) -> RereadAccepted:
    """Queue a reread_trip job: the trip's raw upload is read again with what its vehicle's uploads are read
    with now (its DBC, the fleet's column mappings, its profile's fuel type) and scored again. If the file cannot
    be read with them, the trip keeps its trace and says why in `problems` (`reread: ...`)."""
    trip, job = reread.request_trip_reread(session, principal, trip_id, dispatch=executor.submit)
    return RereadAccepted(vehicle_id=trip.vehicle_id, trip_ids=[trip.id], job_ids=[job.id], skipped=0)


@router.delete(
    "/{trip_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses={**PROBLEM_RESPONSES, 403: {"model": Problem, "description": "Only admins delete trips."}},
    summary="Delete a trip (admin)",
)
def delete_trip(
    trip_id: RowId, session: SessionDep, principal: AdminPrincipal, storage: StorageDep
) -> Response:
    """Remove the trip and its results; the raw blob is kept only if another trip has the same bytes."""
    trips.delete_trip(session, storage, principal, trip_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
