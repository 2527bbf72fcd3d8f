"""``GET /vehicles``: the fleet's vehicles.

Each vehicle as ``GET /api/v1/vehicles`` lists it (name, vehicle-dynamics profile, the class whose eco library
it shares), its fuel type and CO₂ factor and its totals over the filter form's dates (``GET
/api/v1/fleet/overview``'s ``vehicles``), and the data quality of its trips (``GET
/api/v1/vehicles/{id}/quality``: trips per grade A–D with their share of the vehicle's trips, and the most common
findings). Admins, managers and viewers also see each vehicle's PEMS verdict (``GET /api/v1/vehicles/{id}/pems``)
with a link to its validation page ``/vehicles/{id}/validation`` (app/frontend/routes_validation.py), and
everyone what its CAN uploads are decoded with (``GET /api/v1/vehicles/{id}/dbc``: the DBC's name and the columns
it gives, else OBD-II only), and its calibration from its own logs (``GET /api/v1/vehicles/{id}``'s ``calibration``,
app/frontend/calibration_view.py: status, fuel formula against model 42, held-out replay per trip, parameters with
their source; or that it is scored with its profile). Admins and managers save a DBC file per vehicle from its card
(static/dbc-upload.js: ``PUT /api/v1/vehicles/{id}/dbc``, keeping the vehicle's ``dbc_map``) and get a "Read its
trips again" button (``POST /vehicles/{id}/reread``, as ``POST /api/v1/vehicles/{id}/reread``), which leads to the
vehicle's trips, and a "Calibrate from its trips" button (``POST /vehicles/{id}/calibration``, as ``POST
/api/v1/vehicles/{id}/calibration?rescore=true``), which comes back to the card saying so.
"""

from __future__ import annotations

from dataclasses import replace

from fastapi import APIRouter, Request
from fastapi.responses import RedirectResponse, Response

from app.api.deps import ExecutorDep, RowId, SessionDep
from app.errors import Forbidden
from app.frontend import figures
from app.frontend.calibration_view import calibration_view
from app.frontend.dashboard import FilterForm, choices, render_page
from app.frontend.quality_view import GRADE_WORDS, grade_shares
from app.frontend.shell import MANAGERS, PageLogin
from app.services import pems, quality, reports, reread, tenancy, vehicle_calibration, vehicle_dbc

router = APIRouter(include_in_schema=False)


@router.get("/vehicles")
def vehicles_page(request: Request, login: PageLogin, session: SessionDep) -> Response:
    principal = login.principal
    form = replace(FilterForm.from_request(request, driver=False), vehicle_id=None)
    where = form.trip_filter()
    vehicles, _ = tenancy.list_vehicles(session, principal, limit=500, offset=0)
    overview = reports.fleet_overview(session, principal, where)
    totals = {v.vehicle_id: v for v in overview.vehicles}
    rows = [
        (
            vehicle,
            reports.fuel_type(vehicle.profile),
            reports.co2_factor(vehicle.profile),
            totals.get(vehicle.id),
            quality.vehicle_quality(session, principal, vehicle, where, top=3),
        )
        for vehicle in vehicles
    ]
    staff = principal.has_role("admin", "manager", "viewer")
    states = vehicle_calibration.calibration_states(session, [v.id for v in vehicles])
    calibrating = request.query_params.get("calibrating", "")
    return render_page(
        request,
        "vehicles.html",
        login,
        title="Vehicles",
        form=form,
        choices=choices(session, principal),
        rows=rows,
        shares={row[0].id: grade_shares(row[4]) for row in rows},
        grade_words=GRADE_WORDS,
        slot_words=figures.slot_words,
        pems_by_vehicle={v.id: pems.vehicle_pems(session, principal, v) for v in vehicles} if staff else {},
        dbcs=vehicle_dbc.decoded_columns(session, [v.id for v in vehicles]),
        calibrations={vid: (calibration_view(active), job) for vid, (active, job) in states.items()},
        calibrating=int(calibrating) if calibrating.isdecimal() else None,
        can_manage=principal.has_role(*MANAGERS),
    )


@router.post("/vehicles/{vehicle_id}/calibration")
def calibrate_vehicle(
    vehicle_id: RowId, login: PageLogin, session: SessionDep, executor: ExecutorDep
) -> Response:
    """Queue the vehicle's calibration from its scored trips, its trips re-scored with the new version; then the
    vehicles page, which says so on the vehicle's card."""
    if not login.principal.has_role(*MANAGERS):
        raise Forbidden("Only admins and managers recalibrate a vehicle.")
    car, _ = vehicle_calibration.request_calibration(
        session, login.principal, vehicle_id, rescore=True, dispatch=executor.submit
    )
    return RedirectResponse(f"/vehicles?calibrating={car.id}#vehicle-{car.id}", status_code=303)


@router.post("/vehicles/{vehicle_id}/reread")
def reread_vehicle(
    vehicle_id: RowId, login: PageLogin, session: SessionDep, executor: ExecutorDep
) -> Response:
    """Queue the vehicle's trips to be read again with its current DBC and mappings; then its trips' list, where
    their status shows the work going on."""
    if not login.principal.has_role(*MANAGERS):
        raise Forbidden("Only admins and managers have a vehicle's trips read again.")
    car, *_ = reread.request_vehicle_reread(session, login.principal, vehicle_id, dispatch=executor.submit)
    return RedirectResponse(f"/trips?vehicle_id={car.id}", status_code=303)
