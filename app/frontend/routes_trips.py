"""``GET /trips`` (the trip list) and ``GET /trips/{id}`` (one trip, minute by minute).

The list is ``GET /api/v1/trips`` with the filter form and paging, each trip with its summary's leaves and
figures (``GET /api/v1/trips/{id}/summary``). A trip's page shows the trip (``GET /api/v1/trips/{id}``: status,
format, fuel source, recording segments, the reader's and the scoring's problems, data quality), its summary,
a strip of its minutes' leaves (``GET /api/v1/trips/{id}/minutes``) where a click (or ``#minute-N`` in the
address) selects a minute and shows its numbers and its reasons in words with their litres, linked plots on one
time axis of speed, the car ahead's speed, gap, pedal, RPM and fuel rate with the eco-driver's simulated ones
overlaid, and the GPS track when the trace has one, coloured by leaf (``GET /api/v1/trips/{id}/trajectory``).
Unscored minutes are in the strip with their reason, and a minute the scoring marks provisional says so.
Its data quality (``quality``) is the grade with its meaning and reasons in words, the checks that could not run,
the unscored minutes' data problems, and per-signal figures (collapsed). Admins, managers and viewers see the
trip's PEMS validations (links to ``/pems/{id}``, app/frontend/routes_validation.py); admins and managers upload a
PEMS export from the page (static/pems-upload.js posts it to ``POST /api/v1/trips/{id}/pems``).
"""

from __future__ import annotations

import json
import math

from fastapi import APIRouter, Request
from fastapi.responses import RedirectResponse, Response
from sqlalchemy import select

from app.api.deps import ExecutorDep, RowId, SessionDep, StorageDep
from app.errors import Conflict, CorruptFile, Forbidden, NotFound
from app.frontend import figures
from app.frontend.dashboard import FilterForm, choices, render_page
from app.frontend.quality_view import trip_quality
from app.frontend.shell import MANAGERS, PageLogin
from app.models import Driver, Vehicle
from app.services import pems, reports, reread, trajectories, trips

router = APIRouter(include_in_schema=False)

PAGE_SIZE = 25


@router.get("/trips")
def trips_page(request: Request, login: PageLogin, session: SessionDep) -> Response:
    principal = login.principal
    form = FilterForm.from_request(request)
    where = form.trip_filter()
    raw_page = request.query_params.get("page", "1")
    page = int(raw_page) if raw_page.isdigit() and int(raw_page) >= 1 else 1
    rows, total = trips.list_trips(
        session,
        principal,
        vehicle_id=where.vehicle_id,
        driver_id=where.driver_id,
        date_from=where.date_from,
        date_to=where.date_to,
        limit=PAGE_SIZE,
        offset=(page - 1) * PAGE_SIZE,
    )
    options = choices(session, principal)
    factors = {v.id: reports.co2_factor(v.profile) for v in session.scalars(select(Vehicle).where(
        Vehicle.id.in_({trip.vehicle_id for trip in rows})))}  # fmt: skip
    return render_page(
        request,
        "trips.html",
        login,
        title="Trips" if not principal.has_role("driver") else "My trips",
        form=form,
        choices=options,
        trips=[(trip, reports.stored_trip_totals(trip, factors.get(trip.vehicle_id))) for trip in rows],
        total=total,
        page=page,
        pages=max(1, math.ceil(total / PAGE_SIZE)),
    )


class _Row(dict):
    """A dict whose keys are also its attributes (its ``__dict__`` is itself), for the template's ``m.key``:
    Jinja tries the attribute before ``[key]``, and the AttributeError of a plain dict, once per cell of the
    minutes, was a third of the trip page's rendering. A missing key is an AttributeError still (undefined); a key
    named like a dict method would hide it (none of the minutes' keys is)."""

    def __init__(self, values: dict) -> None:
        super().__init__(values)
        self.__dict__ = self


def _row(value):
    return _Row(value) if isinstance(value, dict) else value


def minute_view(minute) -> dict:
    """What the page and its script need of a minute row (the API's MinuteRead fields)."""
    explanation = minute.explanation or {}
    t_end = explanation.get("t_end_s")
    observed, eco = minute.observed_l, minute.eco_l
    return _Row(
        {
            "index": minute.minute_index,
            "t_start_s": minute.t_start_s,
            "t_end_s": t_end if t_end is not None else minute.t_start_s + 60.0,
            "leaf": minute.leaf,
            "ratio": minute.ratio,
            "model_ratio": minute.model_ratio,
            "observed_l": observed,
            "eco_l": eco,
            "saved_l": None if observed is None or eco is None else max(observed - eco, 0.0),
            "reason": minute.reason,
            "fuel_source": minute.fuel_source,
            "reasons": [_row(r) for r in explanation.get("reasons") or ()],
            "distance_m": explanation.get("distance_m"),
            "eco_distance_m": explanation.get("eco_distance_m"),
            "mean_speed_kmh": explanation.get("mean_speed_kmh"),
            "min_eco_gap_m": explanation.get("min_eco_gap_m"),
            "eco_entry": _row(explanation.get("eco_entry")),
            "provisional": bool(explanation.get("provisional")),
        }
    )


@router.get("/trips/{trip_id}")
def trip_page(
    trip_id: RowId, request: Request, login: PageLogin, session: SessionDep, storage: StorageDep
) -> Response:
    principal = login.principal
    trip = trips.get_trip(session, principal, trip_id)  # NotFound for a trip the caller may not see
    # held for the whole request: the session's identity map keeps only referenced rows, and the report and the
    # trajectory look the vehicle up again (a query each when nothing holds it)
    vehicle = session.get(Vehicle, trip.vehicle_id)
    minutes = trips.list_minutes(session, trip)
    report = reports.trip_report(session, trip, minutes)
    views = [minute_view(m) for m in minutes]
    trajectory, trajectory_note = None, None
    try:
        trajectory = trajectories.load_trip_trajectory(
            session, storage, trip, eco_columns=figures.TRIP_ECO_COLUMNS
        )
    except (NotFound, CorruptFile) as exc:  # no trace, or a corrupt one: the page says so instead of plots
        trajectory_note = exc.detail
    signals = track = None
    # scored with a vehicle calibration (a version of the vehicle's, or the trip's own, provisional): the eco car
    # burns by its speed alone (vehicle_calibration.calibrations_used asks the same of the minutes)
    calibrated = any(m.calibration_version is not None or m.provisional for m in minutes)
    if trajectory is not None:
        signals = figures.trip_signals(
            "trip-signals",
            trajectory,
            label="Speed, speed of the car ahead, gap, pedal, engine speed and fuel rate over the trip, the "
            "driver's beside the eco-driver's.",
            eco_engine=not calibrated,
        )
        track = figures.gps_track(
            "gps-track", trajectory, minutes, label="The trip's GPS track, coloured by each minute's leaf."
        )
    driver = session.get(Driver, trip.driver_id) if trip.driver_id is not None else None
    strip = [{k: v[k] for k in ("index", "t_start_s", "t_end_s", "leaf")} for v in views]
    staff = principal.has_role("admin", "manager", "viewer")  # who may read PEMS validations (their pages)
    can_upload = principal.has_role(*MANAGERS)  # the form, with the profile's fuel preselected
    return render_page(
        request,
        "trip.html",
        login,
        title=f"Trip {trip.id}",
        trip=trip,
        report=report,
        minutes=views,
        minutes_json=json.dumps(strip).replace("<", "\\u003c"),
        trajectory=trajectory,
        trajectory_note=trajectory_note,
        signals=signals,
        eco_engine_hidden=calibrated and trajectory is not None and bool(trajectory.eco),
        track=track,
        vehicle=vehicle,
        driver=driver,
        quality=trip_quality(trip.quality_grade, trip.quality),
        validations=pems.list_validations(session, trip) if staff else [],
        show_pems=staff,
        can_upload_pems=can_upload,
        pems_fuels=pems.FUEL_CHOICES,
        pems_default_fuel=pems.default_fuel(vehicle) if vehicle and can_upload else None,
        can_reread=can_upload and not trip.live,
        reread_said=REREAD_WORDS.get(request.query_params.get("reread", "")),
    )


#: What the trip page says after its "Read again" form (``?reread=``): (alert class, words).
REREAD_WORDS = {
    "queued": (
        "alert-ok",
        "Queued: the trip is read again with its vehicle's current settings, then scored.",
    ),
    "trip-busy": (
        "alert-error",
        "Not queued: a job of this trip is queued or running; try again when it is done.",
    ),
    "trip-live": ("alert-error", "Not queued: the trip is still streaming; it is read once it is closed."),
}


@router.post("/trips/{trip_id}/reread")
def reread_trip(trip_id: RowId, login: PageLogin, session: SessionDep, executor: ExecutorDep) -> Response:
    """The trip page's "Read again" (admins and managers): ``POST /api/v1/trips/{id}/reread``, then the trip page
    saying whether it was queued."""
    if not login.principal.has_role(*MANAGERS):
        raise Forbidden("Only admins and managers have trips read again.")
    try:
        trip, _ = reread.request_trip_reread(session, login.principal, trip_id, dispatch=executor.submit)
    except Conflict as exc:
        return RedirectResponse(f"/trips/{trip_id}?reread={exc.code}", status_code=303)
    return RedirectResponse(f"/trips/{trip.id}?reread=queued", status_code=303)
