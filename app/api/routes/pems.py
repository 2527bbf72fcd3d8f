"""PEMS validations: upload a PEMS export for a trip, read a trip's validations and a vehicle's pooled verdict."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from app.api.deps import (
    AdminPrincipal,
    CurrentPrincipal,
    ManagerPrincipal,
    RowId,
    SessionDep,
    SettingsDep,
    StorageDep,
    TripDep,
    VehicleDep,
)
from app.api.uploads import UploadDep
from app.errors import UnprocessableContent
from app.models import PemsValidation, Trip
from app.schemas.common import PROBLEM_RESPONSES, Problem
from app.schemas.pems import (
    PemsRefusedTrip,
    PemsTripTotals,
    PemsValidationList,
    PemsValidationRead,
    PemsVerdictRead,
    VehiclePemsRead,
)
from app.serialize import json_safe
from app.services import pems

router = APIRouter(prefix="/api/v1", tags=["pems"])


PEMS_BODY = {
    "requestBody": {
        "required": True,
        "description": (
            "The PEMS export (CSV, Parquet or NDJSON: time, GPS speed, CO2 — CO, HC when measured — as g/s or as "
            "concentrations with the exhaust flow), either as multipart/form-data (field `file`, plus optional "
            "form fields `fuel`, `density`, `format`) or as the raw request body with `?filename=` (and the same "
            "optional fields as query parameters). Content-Encoding gzip, .gz files and single-file .zip archives "
            "are inflated within the size limits."
        ),
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {"type": "string", "format": "binary", "description": "The PEMS export."},
                        "fuel": {
                            "type": "string",
                            "enum": list(pems.FUEL_CHOICES),
                            "description": "Fuel of the carbon balance (default: the vehicle profile's fuel).",
                        },
                        "density": {
                            "type": "number",
                            "description": "Fuel density [g/l] (default the fuel's: diesel 824.2, petrol 745).",
                        },
                        "format": {
                            "type": "string",
                            "enum": list(pems.PEMS_FORMATS),
                            "description": "File format instead of detecting it.",
                        },
                    },
                }
            },
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}

PEMS_UPLOAD_RESPONSES = {
    **PROBLEM_RESPONSES,
    200: {
        "model": PemsValidationRead,
        "description": "The same bytes with the same fuel and density were already validated for this trip.",
    },
    403: {"model": Problem, "description": "Only admin and manager users upload PEMS exports."},
    409: {
        "model": Problem,
        "description": "The trip has no fuel rate to validate (no-fuel-rate), or its trace is gone.",
    },
    413: {"model": Problem, "description": "Upload, or its decompressed content, exceeds the size limits."},
    415: {"model": Problem, "description": "Unknown file format."},
    422: {
        "model": Problem,
        "description": "An unreadable PEMS export (no CO2, no speed, slower than 1 Hz, a bad line: names the "
        "location), or a bad fuel, density or format.",
    },
}


def _density(fields: dict[str, str]) -> float | None:
    raw = fields.get("density")
    if raw is None or raw == "":
        return None
    try:
        return float(raw)
    except ValueError:
        raise UnprocessableContent(
            "density must be a number [g/l].", code="validation-error", field="density"
        ) from None


def _read(row: PemsValidation, trip: Trip) -> PemsValidationRead:
    r = row.results
    source = r.get("pems") or {}
    return PemsValidationRead(
        id=row.id,
        trip_id=row.trip_id,
        vehicle_id=trip.vehicle_id,
        created_at=row.created_at,
        fuel_type=row.fuel_type or r.get("fuel", ""),
        carbon_mass_fraction=r.get("carbon_mass_fraction"),
        fuel_density_g_per_l=r.get("fuel_density_g_per_l"),
        refused=r.get("refused"),
        message=r.get("message", ""),
        verdict=r.get("verdict"),
        lag_s=r.get("lag_s"),
        correlation=r.get("correlation"),
        fuel_lag_s=r.get("fuel_lag_s"),
        fuel_correlation=r.get("fuel_correlation"),
        overlap_s=r.get("overlap_s"),
        centre_s=r.get("centre_s", 0.0),
        search_s=r.get("search_s", []),
        obd_l=r.get("obd_l"),
        pems_l=r.get("pems_l"),
        fc_diff=r.get("fc_diff"),
        bias=r.get("bias"),
        common_s=r.get("common_s"),
        slots=r.get("slots", []),
        rpm_slot_s=r.get("rpm_slot_s"),
        rpm_bands=r.get("rpm_bands", []),
        warnings=r.get("warnings", []),
        pems={
            "filename": row.pems_filename,
            "sha256": row.pems_sha256,
            "size_bytes": source.get("size_bytes"),
            "started_at": source.get("started_at"),
            "duration_s": source.get("duration_s"),
            "sample_step_s": source.get("sample_step_s"),
            "mass_rates": source.get("mass_rates", {}),
            "problems": source.get("problems", []),
        },
    )


@router.post(
    "/trips/{trip_id}/pems",
    status_code=status.HTTP_201_CREATED,
    response_model=PemsValidationRead,
    responses=PEMS_UPLOAD_RESPONSES,
    openapi_extra=PEMS_BODY,
    summary="Validate a trip's OBD fuel against a PEMS export (admin, manager)",
)
def upload_pems(
    principal: ManagerPrincipal,  # first: role and trip are checked before any of the body is read
    trip: TripDep,
    body: UploadDep,
    response: Response,
    session: SessionDep,
    storage: StorageDep,
    settings: SettingsDep,
) -> PemsValidationRead:
    """Read, store and validate the export against the trip's trace; 201 with the validation (a refused
    alignment too, with its reason), 200 when these bytes, fuel and density were validated before."""
    fields = body.fields
    result = pems.accept_pems(
        session,
        storage,
        trip=trip,
        data=body.data,
        filename=body.parse_name,
        fuel=fields.get("fuel") or None,
        density_g_per_l=_density(fields),
        source_format=fields.get("format") or None,
        max_bytes=settings.max_inflated_bytes,
    )
    response.headers["Location"] = f"{router.prefix}/pems/{result.validation.id}"
    if not result.created:
        response.status_code = status.HTTP_200_OK
    return _read(result.validation, trip)


@router.get(
    "/trips/{trip_id}/pems",
    response_model=PemsValidationList,
    responses=PROBLEM_RESPONSES,
    summary="A trip's PEMS validations",
)
def list_trip_pems(trip: TripDep, session: SessionDep) -> PemsValidationList:
    """Every validation of the trip, newest first."""
    rows = pems.list_validations(session, trip)
    return PemsValidationList(items=[_read(r, trip) for r in rows], total=len(rows))


@router.get(
    "/pems/{validation_id}",
    response_model=PemsValidationRead,
    responses=PROBLEM_RESPONSES,
    summary="One PEMS validation",
)
def get_pems(validation_id: RowId, session: SessionDep, principal: CurrentPrincipal) -> PemsValidationRead:
    """One validation of a trip the caller may see."""
    row, trip = pems.get_validation(session, principal, validation_id)
    return _read(row, trip)


@router.delete(
    "/pems/{validation_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses={
        **PROBLEM_RESPONSES,
        403: {"model": Problem, "description": "Only admins delete validations."},
    },
    summary="Delete a PEMS validation (admin)",
)
def delete_pems(
    validation_id: RowId, session: SessionDep, principal: AdminPrincipal, storage: StorageDep
) -> Response:
    """Remove the validation; its PEMS export's blob goes too unless another validation or a trip has it."""
    pems.delete_validation(session, storage, principal, validation_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get(
    "/vehicles/{vehicle_id}/pems",
    response_model=VehiclePemsRead,
    responses=PROBLEM_RESPONSES,
    summary="A vehicle's PEMS verdict pooled over its trips",
)
def vehicle_pems(vehicle: VehicleDep, session: SessionDep, principal: CurrentPrincipal) -> VehiclePemsRead:
    """The slot errors of the vehicle's validated trips pooled (per trip its newest validation not refused),
    the verdict, and OBD against PEMS litres per trip (fig. 12)."""
    found = pems.vehicle_pems(session, principal, vehicle)
    return VehiclePemsRead(
        vehicle_id=vehicle.id,
        verdict=PemsVerdictRead.model_validate(json_safe(found.verdict.to_dict())),
        trips=[
            PemsTripTotals(
                trip_id=p.trip.id,
                validation_id=p.validation.id,
                started_at=p.trip.started_at,
                obd_l=p.validation.results["obd_l"],
                pems_l=p.validation.results["pems_l"],
                fc_diff=p.validation.results.get("fc_diff"),
                bias=p.validation.results.get("bias"),
                common_s=p.validation.results["common_s"],
            )
            for p in found.trips
        ],
        refused=[
            PemsRefusedTrip(
                trip_id=r.trip.id, validation_id=r.validation.id, refused=r.validation.results["refused"]
            )
            for r in found.refused
        ],
        obd_l=found.obd_l,
        pems_l=found.pems_l,
        fc_diff=found.fc_diff,
    )
