"""The page shell every dashboard page uses: templates, the signed-in person, navigation and rendering.

A page is a route with ``PageLogin`` (or ``PagePrincipal``) and a template extending ``base.html``::

    router = APIRouter(include_in_schema=False)

    @router.get("/trips")
    def trips_page(request: Request, login: PageLogin, session: SessionDep) -> HTMLResponse:
        rows, total = trips.list_trips(session, login.principal, ...)   # the same service as the API
        return render(request, "trips.html", login, title="Trips", trips=rows, total=total)

    {# templates/trips.html #}
    {% extends "base.html" %}
    {% from "macros.html" import leaf %}
    {% block content %}<h1>Trips</h1> ... {{ leaf(minute.leaf, minute.ratio) }} ... {% endblock %}

- ``PageLogin`` is the signed-in person (:class:`~app.services.sessions.BrowserLogin`: principal, e-mail,
  CSRF token) behind the session cookie. Without a live session a browser is redirected (303) to
  ``/login?next=<path>``, and any other client gets the API's 401 problem+json. ``PagePrincipal`` is its
  Principal: tenancy and the driver role's limits apply as in the API (a driver asking for another driver
  gets the services' NotFound).
- :func:`render` gives every template ``static`` (the assets' URL), ``app_title``, ``version``, ``login``,
  ``nav`` (the role's :class:`NavItem` list, the current one ``active``), ``csrf_token`` and whatever the page
  passes (``title`` names the page in the header and the browser tab); every template has the filters of
  app/frontend/formatting.py (``num``, ``pct``, ``when``, ``clock``, ``period_leaf``).
- A form that posts carries ``<input type="hidden" name="csrf_token" value="{{ csrf_token }}">``; a script
  sends the header ``X-CSRF-Token`` with the content of ``<meta name="csrf-token">`` (see app/api/deps.py).
- Include the page's router in :func:`app.frontend.pages.install`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Annotated
from urllib.parse import urlencode, urlsplit

from fastapi import Depends, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from fastapi.templating import Jinja2Templates
from sqlalchemy.orm import Session

from app.api.deps import SESSION_COOKIE, FormCsrfToken, SessionDep, get_session_login
from app.config import Settings
from app.errors import Unauthorized
from app.frontend.formatting import FILTERS
from app.services import sessions
from app.services.auth import Principal
from app.services.sessions import BrowserLogin, SessionPolicy

HERE = Path(__file__).resolve().parent
STATIC = "/static/ecoleaf"

STAFF = ("admin", "manager", "viewer")
#: The roles that change things from the pages (retire entries, fit models, upload, save a DBC, read trips again).
MANAGERS = ("admin", "manager")
#: The navigation: (label, path, roles that see it). ``{driver_id}`` is the signed-in driver's own record.
#: A driver sees only their own pages; uploading is for the roles the API lets upload.
NAVIGATION: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("Fleet", "/fleet", STAFF),
    ("My driving", "/drivers/{driver_id}", ("driver",)),
    ("Trips", "/trips", STAFF),
    ("My trips", "/trips", ("driver",)),
    ("Fuel models", "/fuel-models", STAFF),
    ("Eco library", "/eco-library", STAFF),
    ("Uploads", "/uploads", MANAGERS),
    ("Vehicles", "/vehicles", STAFF),
)


@dataclass(frozen=True)
class NavItem:
    label: str
    href: str
    active: bool


@cache
def templates() -> Jinja2Templates:
    """The dashboard's templates, with the formatting filters (app/frontend/formatting.py)."""
    found = Jinja2Templates(directory=HERE / "templates")
    found.env.filters.update(FILTERS)
    return found


def wants_html(request: Request) -> bool:
    """True when the client lists text/html among what it accepts (browsers do; curl and API clients don't)."""
    accept = request.headers.get("accept", "")
    return any(part.split(";")[0].strip() == "text/html" for part in accept.split(","))


def home_path(principal: Principal) -> str:
    """Where a signed-in person starts: a driver on their own driver page, everyone else on the fleet."""
    if principal.has_role("driver"):
        return f"/drivers/{principal.driver_id}"
    return "/fleet"


def navigation(principal: Principal, current_path: str) -> list[NavItem]:
    """The navigation the principal's role sees, the entry of ``current_path`` marked active."""
    items = []
    for label, pattern, roles in NAVIGATION:
        if not principal.has_role(*roles):
            continue
        href = pattern.format(driver_id=principal.driver_id)
        active = current_path == href or current_path.startswith(href + "/")
        items.append(NavItem(label, href, active))
    return items


def safe_next(value: str | None) -> str | None:
    """``value`` when it is a path on this site to return to after signing in, else None (no open redirect:
    no scheme, no host, no ``//`` or backslash, not the sign-in pages themselves)."""
    if not value or len(value) > 2000 or not value.startswith("/") or value.startswith("//"):
        return None
    if "\\" in value or any(ord(c) < 0x20 or ord(c) == 0x7F for c in value):
        return None
    parts = urlsplit(value)
    if parts.scheme or parts.netloc or parts.path in ("/login", "/logout"):
        return None
    return value


def render(
    request: Request,
    template: str,
    login: BrowserLogin | None = None,
    *,
    status_code: int = 200,
    headers: dict[str, str] | None = None,
    **context: object,
) -> HTMLResponse:
    """Render ``template`` inside the shell (see the module docstring for what every template gets)."""
    shell = {
        "static": STATIC,
        "app_title": request.app.title,
        "version": request.app.version,
        "login": login,
        "nav": navigation(login.principal, request.url.path) if login else [],
        "csrf_token": login.csrf_token if login else None,
    }
    return templates().TemplateResponse(
        request, template, shell | context, status_code=status_code, headers=headers, media_type="text/html"
    )


def set_session_cookie(response: Response, value: str, settings: Settings) -> None:
    """The session cookie: HttpOnly, SameSite=Lax, Path=/, Secure outside development; no Max-Age (the
    server ends the session, see app/services/sessions.py)."""
    response.set_cookie(
        SESSION_COOKIE, value, path="/", httponly=True, samesite="lax", secure=settings.secure_cookies
    )


def clear_session_cookie(response: Response, settings: Settings) -> None:
    response.delete_cookie(
        SESSION_COOKIE, path="/", httponly=True, samesite="lax", secure=settings.secure_cookies
    )


def peek_login(request: Request, session: Session) -> BrowserLogin | None:
    """The signed-in person, for a page that also serves people who are not (``/``, ``/login``): a missing
    or dead cookie is simply None (not counted as a failed authentication). Only for safe methods."""
    cookie = request.cookies.get(SESSION_COOKIE)
    if not cookie:
        return None
    return sessions.authenticate_session(
        session, cookie, SessionPolicy.from_settings(request.app.state.settings)
    )


class LoginRequired(Exception):
    """Raised by :func:`get_page_login` for a browser without a live session; answered with a redirect."""

    def __init__(self, next_path: str) -> None:
        super().__init__(next_path)
        self.next_path = next_path


def login_url(next_path: str | None) -> str:
    return "/login?" + urlencode({"next": next_path}) if next_path else "/login"


async def redirect_to_login(request: Request, exc: LoginRequired) -> Response:
    """The handler of :class:`LoginRequired`: 303 to /login?next=..., dropping a dead session cookie."""
    response = RedirectResponse(login_url(safe_next(exc.next_path)), status_code=303)
    if SESSION_COOKIE in request.cookies:
        clear_session_cookie(response, request.app.state.settings)
    return response


def get_page_login(request: Request, session: SessionDep, form_csrf_token: FormCsrfToken) -> BrowserLogin:
    """The signed-in person of a page request (CSRF checked on unsafe methods, as in the API)."""
    login = get_session_login(request, session, form_csrf_token)
    if login is not None:
        return login
    if wants_html(request):
        target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
        raise LoginRequired(target)
    raise Unauthorized("This page needs a signed-in session.")


PageLogin = Annotated[BrowserLogin, Depends(get_page_login)]


def get_page_principal(login: PageLogin) -> Principal:
    return login.principal


PagePrincipal = Annotated[Principal, Depends(get_page_principal)]
