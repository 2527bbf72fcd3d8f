"""``GET /drivers/{id}``: one driver's page (a driver's own home page; made to be read on a phone).

Shows, over the trips of the date range (and vehicle) of the filter form, what ``GET /api/v1/drivers/{id}/profile``
gives: the totals, the leaf trend per ISO week (stacked minutes per leaf, green share as a line), the driver's
fuel-model random effects in words, the calibrated ACC time gap and stand-still gap per trip over time, and
their trips (with the cars whose own calibration scored them, ``vehicle_calibration.calibrations_used``: not
the fleet's model the random effects come from); and a leaf calendar: each day of the range that has trips, with
the leaf of its fuel ratio (the day's Σ observed / Σ eco litres read with the minutes' thresholds,
``app.engine.eco_driver.leaf_for``) from ``GET /api/v1/fleet/overview?driver_id=``'s ``days``. A driver user may
open only their own page: another driver's id is 404, as in the API.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from datetime import date, timedelta

from fastapi import APIRouter, Request
from fastapi.responses import Response

from app.api.deps import RowId, SessionDep
from app.frontend import figures
from app.frontend.dashboard import FilterForm, choices, render_page
from app.frontend.formatting import period_leaf
from app.frontend.shell import PageLogin
from app.services import reports, tenancy, vehicle_calibration

router = APIRouter(include_in_schema=False)


@dataclass(frozen=True)
class CalendarDay:
    day: date
    in_range: bool
    leaf: str | None
    totals: reports.Totals | None


def calendar_weeks(days) -> list[list[CalendarDay]]:
    """The ISO weeks (Monday first) from the first to the last day of ``days`` (the overview's DayLeaves)."""
    if not days:
        return []
    by_day = {d.day: d.totals for d in days}
    first, last = min(by_day), max(by_day)
    start = first - timedelta(days=first.weekday())
    weeks, day = [], start
    while day <= last:
        week = []
        for _ in range(7):
            totals = by_day.get(day)
            week.append(
                CalendarDay(day, first <= day <= last, period_leaf(totals) if totals else None, totals)
            )
            day += timedelta(days=1)
        weeks.append(week)
    return weeks


@router.get("/drivers/{driver_id}")
def driver_page(driver_id: RowId, request: Request, login: PageLogin, session: SessionDep) -> Response:
    principal = login.principal
    driver = tenancy.get_driver(session, principal, driver_id)  # NotFound for another driver, as in the API
    form = replace(FilterForm.from_request(request, driver=False), driver_id=None)
    where = form.trip_filter()
    profile = reports.driver_profile(session, principal, driver, where, limit=100)
    overview = reports.fleet_overview(session, principal, replace(where, driver_id=driver.id))
    weeks = profile.weeks
    trend = None
    if weeks:
        labels = [w for w, _, _ in weeks]
        one_year = len({w[:4] for w in labels}) == 1
        trend = figures.leaf_bars(
            "week-trend",
            labels,
            {leaf: [getattr(t, leaf) for _, _, t in weeks] for leaf in figures.LEAVES},
            x_title=f"ISO week of {labels[0][:4]} [week number]" if one_year else "ISO week [yyyy-Www]",
            tick_text=[w[5:] for w in labels] if one_year else None,
            share=[t.green_share for _, _, t in weeks],
            height_px=300,
            label="Minutes per leaf in each ISO week, stacked, with the green share as a line.",
        )
    gaps = None
    if profile.acc_trips:
        gaps = figures.acc_gaps(
            "acc-gaps",
            profile.acc_trips,
            label="The driver's ACC time gap and stand-still gap per trip: median and quartiles.",
        )
    options = choices(session, principal)
    # the cars whose own calibration scored this driver's listed trips (not the fleet's model shown above it)
    calibrated = [
        (options.vehicles.get(vid, f"vehicle {vid}"), version, provisional)
        for vid, version, provisional in vehicle_calibration.calibrations_used(
            session, [t.trip_id for t in profile.trips]
        )
    ]
    return render_page(
        request,
        "driver.html",
        login,
        title=driver.name,
        driver=driver,
        form=form,
        choices=options,
        profile=profile,
        calendar=calendar_weeks(overview.days),
        trend=trend,
        gaps=gaps,
        vehicles=options.vehicles,
        calibrated=calibrated,
    )
