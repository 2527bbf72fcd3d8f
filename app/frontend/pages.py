"""Routes of the browser pages and their static assets; :func:`install` adds them to the app.

``GET /`` is where everyone starts: a signed-in person is sent (303) to their home page (``/fleet``, or a
driver's own ``/drivers/{id}``); any other browser (``Accept: text/html``) gets the landing page, which says
what ecoleaf is and links to the sign-in page and the API documentation; any other client is redirected
(307) to ``/docs``. The page shell (templates, navigation, the page dependencies) is app/frontend/shell.py;
signing in and out is app/frontend/login.py.
"""

from __future__ import annotations

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import RedirectResponse, Response
from fastapi.staticfiles import StaticFiles

from app.api.deps import SessionDep
from app.frontend import (
    live,
    login,
    page_errors,
    plotly_assets,
    routes_drivers,
    routes_fleet,
    routes_fuel_models,
    routes_library,
    routes_trips,
    routes_uploads,
    routes_validation,
    routes_vehicles,
)
from app.frontend.shell import (
    HERE,
    STATIC,
    LoginRequired,
    home_path,
    peek_login,
    redirect_to_login,
    render,
    wants_html,
)

router = APIRouter(include_in_schema=False)

#: Every router of the browser pages, in the order they are included.
ROUTERS = (
    router,
    login.router,
    plotly_assets.router,
    routes_fleet.router,
    routes_drivers.router,
    routes_trips.router,
    routes_fuel_models.router,
    routes_library.router,
    routes_uploads.router,
    routes_vehicles.router,
    routes_validation.router,
    live.router,
)


@router.get("/")
def root(request: Request, session: SessionDep) -> Response:
    if not wants_html(request):
        return RedirectResponse("/docs", status_code=307)
    signed_in = peek_login(request, session)
    if signed_in is not None:
        return RedirectResponse(home_path(signed_in.principal), status_code=303)
    return render(request, "landing.html")


def install(app: FastAPI) -> None:
    """Mount the static assets, the page routes, and the redirect of pages to /login."""
    app.mount(STATIC, StaticFiles(directory=HERE / "static"), name="ecoleaf-static")
    app.add_exception_handler(LoginRequired, redirect_to_login)
    page_errors.install(app)  # after the API's error handlers (app/main.py): pages get HTML error pages
    for page_router in ROUTERS:
        app.include_router(page_router)
