"""Request dependencies as ``Annotated`` aliases: settings, session (one transaction per request),
the authenticated principal, role guards, the job dispatcher, and path loaders (``TripDep``,
``VehicleDep``, ``DriverDep``) that return the visible row or raise NotFound.

Authentication (:func:`get_principal`, behind ``CurrentPrincipal``) takes one of two credentials and gives
the same :class:`Principal` for both, so no route cares which was used:

- ``Authorization: Bearer ecl_...`` (an API token) wins when present; it needs no CSRF token;
- else the ``ecoleaf_session`` cookie of a browser session (:func:`get_session_login`). A cookie request
  with an unsafe method (POST, PUT, PATCH, DELETE) must carry the session's CSRF token in the
  ``X-CSRF-Token`` header or, for an HTML form (``application/x-www-form-urlencoded``), in the form field
  ``csrf_token``; otherwise 403 ``csrf-failed``. A multipart body (an upload) is never read for it: send
  the header.

Failed authentications are rate-limited per client address, and each credential per token or session.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Path, Request
from sqlalchemy.orm import Session

from app.blobstore import BlobStore
from app.config import Settings
from app.errors import Forbidden, TooManyRequests, Unauthorized
from app.jobs.executor import Executor
from app.models import Driver, Trip, Vehicle
from app.services import sessions, tenancy, trips
from app.services.auth import Principal, authenticate_token
from app.services.security import same_secret
from app.services.sessions import BrowserLogin, SessionPolicy
from app.services.trips import Storage

#: The browser session cookie (set by ``POST /login``, app/frontend/login.py).
SESSION_COOKIE = "ecoleaf_session"
#: Where a cookie-authenticated unsafe request carries its session's CSRF token.
CSRF_HEADER = "X-CSRF-Token"
CSRF_FIELD = "csrf_token"
UNSAFE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
#: An HTML form's body is read for its ``csrf_token`` field only up to this size [bytes].
FORM_CSRF_MAX_BYTES = 64 * 1024


def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]


def get_session(request: Request) -> Iterator[Session]:
    """One request = one transaction: commit when the handler returns, roll back on error."""
    session = request.app.state.session_factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


# scope="function": the commit happens before the response is sent, so a 202 means committed.
SessionDep = Annotated[Session, Depends(get_session, scope="function")]


def rate_limited(request: Request, key: object, what: str) -> None:
    wait_s = request.app.state.rate_limiter.check(key)
    if wait_s is not None:
        raise TooManyRequests(f"Too many {what}; slow down.", headers={"Retry-After": str(int(wait_s))})


def client_address(request: Request) -> str:
    """The client's address as the server sees it (the proxy's, unless uvicorn runs with --proxy-headers)."""
    return request.client.host if request.client else "unknown"


def _failed_attempt(request: Request) -> None:
    """Count a failed authentication against the client's address: 429 once over the limit."""
    rate_limited(
        request, ("failed-auth", client_address(request)), "failed authentication attempts from this address"
    )


def bearer_token(request: Request) -> str | None:
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None


async def read_form_csrf_token(request: Request) -> str | None:
    """The ``csrf_token`` field of an HTML form sent with a session cookie, else None.

    The body is read only for an unsafe cookie request without a bearer token or ``X-CSRF-Token`` header,
    and only when it is a small ``application/x-www-form-urlencoded`` form (Starlette keeps the parsed
    form, so the route's own ``Form`` fields still see it). Multipart bodies are never read here: an
    upload streams through its own bounded reader after authentication.
    """
    if (
        request.method not in UNSAFE_METHODS
        or not request.cookies.get(SESSION_COOKIE)
        or CSRF_HEADER in request.headers
        or bearer_token(request) is not None
    ):
        return None
    media_type = request.headers.get("content-type", "").partition(";")[0].strip().lower()
    length = request.headers.get("content-length", "")
    if media_type != "application/x-www-form-urlencoded" or not length.isdigit():
        return None
    if int(length) > FORM_CSRF_MAX_BYTES:
        return None
    value = (await request.form()).get(CSRF_FIELD)
    return value if isinstance(value, str) else None


FormCsrfToken = Annotated[str | None, Depends(read_form_csrf_token)]


def get_session_login(request: Request, session: Session, form_csrf_token: str | None) -> BrowserLogin | None:
    """The signed-in person behind the session cookie; None without a cookie or for a dead one (counted
    as a failed authentication). An unsafe request must carry the session's CSRF token, else 403
    ``csrf-failed``. Used by :func:`get_principal` and by the pages' dependency (app/frontend/shell.py)."""
    cookie = request.cookies.get(SESSION_COOKIE)
    if not cookie:
        return None
    policy = SessionPolicy.from_settings(request.app.state.settings)
    login = sessions.authenticate_session(session, cookie, policy)
    if login is None:
        _failed_attempt(request)
        return None
    if request.method in UNSAFE_METHODS:
        supplied = request.headers.get(CSRF_HEADER, form_csrf_token)
        if not same_secret(supplied, login.csrf_token):
            raise Forbidden(
                f"A signed-in browser request that changes something needs the session's CSRF token "
                f"(header {CSRF_HEADER} or form field {CSRF_FIELD}).",
                code="csrf-failed",
            )
    return login


def get_principal(request: Request, session: SessionDep, form_csrf_token: FormCsrfToken) -> Principal:
    """The caller: the bearer token's owner, else the signed-in person of the session cookie.

    Failed attempts are rate-limited per client address; each token or session is rate-limited itself.
    """
    token = bearer_token(request)
    if token is not None:
        principal = authenticate_token(session, token)
        if principal is None:
            _failed_attempt(request)
            raise Unauthorized("The bearer token is unknown or revoked.")
    elif request.cookies.get(SESSION_COOKIE):
        login = get_session_login(request, session, form_csrf_token)
        if login is None:
            raise Unauthorized("The session has ended (signed out or expired); sign in again.")
        principal = login.principal
    else:
        _failed_attempt(request)
        raise Unauthorized("A bearer token or a signed-in session is required.")
    kind, _ = principal.credential
    rate_limited(request, principal.credential, f"requests for this {kind}")
    return principal


CurrentPrincipal = Annotated[Principal, Depends(get_principal)]


def principal_from_token(request: Request, session: Session, token: str | None) -> Principal:
    """The owner of the bearer token, else of ``token`` handed over another way (the Traccar bridge's ``?token=``
    for clients that can send only a URL, app/api/routes/traccar.py); no cookie. The failed-attempt and
    per-token limits are get_principal's."""
    token = bearer_token(request) or token
    principal = authenticate_token(session, token) if token else None
    if principal is None:
        _failed_attempt(request)
        raise Unauthorized("A valid vehicle token is required (Authorization: Bearer, or ?token=).")
    rate_limited(request, principal.credential, "requests for this token")
    return principal


def require_roles(*roles: str):
    """A dependency admitting only users with one of ``roles`` (vehicles never)."""

    def check(principal: CurrentPrincipal) -> Principal:
        if not principal.has_role(*roles):
            raise Forbidden(f"This action needs one of the roles: {', '.join(roles)}.")
        return principal

    return check


AdminPrincipal = Annotated[Principal, Depends(require_roles("admin"))]
ManagerPrincipal = Annotated[Principal, Depends(require_roles("admin", "manager"))]


def get_storage(settings: SettingsDep) -> Storage:
    return Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)


StorageDep = Annotated[Storage, Depends(get_storage)]


#: The largest row id (PostgreSQL ``integer``). An id outside 1..MAX_ROW_ID in a path or a query names no object and is refused
#: (422 validation-error) before it reaches the database, which would fail on it (issue 14, schemathesis).
MAX_ROW_ID = 2**31 - 1
#: A path parameter naming a row by its id.
RowId = Annotated[int, Path(ge=1, le=MAX_ROW_ID)]


def get_executor(request: Request) -> Executor:
    return request.app.state.executor


ExecutorDep = Annotated[Executor, Depends(get_executor)]


def load_trip(trip_id: RowId, session: SessionDep, principal: CurrentPrincipal) -> Trip:
    """Path loader: the trip the caller may see, else 404 (also for another fleet's id)."""
    return trips.get_trip(session, principal, trip_id)


def load_vehicle(vehicle_id: RowId, session: SessionDep, principal: CurrentPrincipal) -> Vehicle:
    return tenancy.get_vehicle(session, principal, vehicle_id)


def load_driver(driver_id: RowId, session: SessionDep, principal: CurrentPrincipal) -> Driver:
    return tenancy.get_driver(session, principal, driver_id)


TripDep = Annotated[Trip, Depends(load_trip)]
VehicleDep = Annotated[Vehicle, Depends(load_vehicle)]
DriverDep = Annotated[Driver, Depends(load_driver)]
