"""``GET /fleet``: the fleet manager's page.

Shows, over the trips the filter form selects (dates, vehicle, driver): the savings potential in litres and CO₂
and the other totals (``GET /api/v1/fleet/overview``'s ``totals``), the drivers ranked by green share with
their l/100 km and savings potential per 100 km (its ``drivers``), the leaf mix per day as stacked bars (its
``days``), and the week's worst minutes with their reasons (``GET /api/v1/fleet/worst-minutes``), each a link to
its driver and to the minute on its trip page; the ranking exports as XLSX or CSV through the API's export. A
driver is sent to their own page (the fleet is the managers').
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import RedirectResponse, Response

from app.api.deps import SessionDep
from app.frontend import figures
from app.frontend.dashboard import FilterForm, choices, render_page
from app.frontend.shell import STAFF, PageLogin, home_path
from app.services import minute_reports, reports

router = APIRouter(include_in_schema=False)

#: the worst minutes listed of one trip (GET /api/v1/fleet/worst-minutes?per_trip=2)
WORST_PER_TRIP = 2
#: the ranking shows this many drivers at each end (the best and those to coach) unless ``?ranking=all``; the
#: exports have every driver. A 1,000-driver table was 900 KiB of HTML and 0.13 s of rendering.
RANKING_ENDS = 50


def leaf_mix_figure(element_id: str, days, *, label: str) -> figures.Figure | None:
    """Stacked minutes per leaf for each day of ``days`` (the overview's ``DayLeaves``)."""
    if not days:
        return None
    labels = [d.day.isoformat() for d in days]
    counts = {leaf: [getattr(d.totals, leaf) for d in days] for leaf in figures.LEAVES}
    return figures.leaf_bars(
        element_id, labels, counts, x_title="Day [UTC]", dates=True, height_px=440, label=label
    )


@router.get("/fleet")
def fleet_page(request: Request, login: PageLogin, session: SessionDep) -> Response:
    principal = login.principal
    if not principal.has_role(*STAFF):
        return RedirectResponse(home_path(principal), status_code=303)
    form = FilterForm.from_request(request)
    where = form.trip_filter()
    overview = reports.fleet_overview(session, principal, where)
    worst = minute_reports.worst_minutes(session, principal, where, limit=10, days=7, per_trip=WORST_PER_TRIP)
    mix = leaf_mix_figure(
        "leaf-mix",
        overview.days,
        label="Minutes per leaf (green, yellow, red, unscored) for each day, stacked.",
    )
    drivers = overview.drivers
    hidden = 0
    if request.query_params.get("ranking") != "all" and len(drivers) > 2 * RANKING_ENDS:
        hidden = len(drivers) - 2 * RANKING_ENDS
        drivers = drivers[:RANKING_ENDS] + drivers[-RANKING_ENDS:]
    return render_page(
        request,
        "fleet.html",
        login,
        title="Fleet",
        form=form,
        choices=choices(session, principal),
        overview=overview,
        ranking=drivers,
        ranking_hidden=hidden,
        ranking_all_url=str(request.url.include_query_params(ranking="all")),
        worst=worst,
        leaf_mix=mix,
        export_query=form.api_query(),
    )
