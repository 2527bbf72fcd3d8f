"""The one problem+json (RFC 9457) renderer for every failure the API reports.

The error family lives in ``app.errors`` (services raise it); this module maps it, FastAPI's request-validation
errors and Starlette's HTTP exceptions onto one body shape: ``{"type", "title", "status", "detail", "code",
"instance", ...extensions}``. Request values are never echoed back (they may hold tokens or passwords).

A lost database (refused or dropped connections, an exhausted pool) is no bug of the request: it is answered 503
``database-unavailable`` with ``Retry-After``. The request's transaction was rolled back (or, when the connection
died during its COMMIT, perhaps committed), so a client retries it as it was (the same Idempotency-Key, the same
stream sequence numbers) and ends with it stored exactly once.
"""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DBAPIError, InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.errors import AppError, ServiceUnavailable

PROBLEM_MEDIA_TYPE = "application/problem+json"

log = logging.getLogger(__name__)

#: A client told that the database is unavailable retries after this long [s].
DATABASE_RETRY_AFTER_S = 5


def database_unavailable(exc: Exception) -> bool:
    """Whether ``exc`` says the database cannot be reached (not that the request was wrong)."""
    return isinstance(exc, (OperationalError, InterfaceError, PoolTimeoutError)) or (
        isinstance(exc, DBAPIError) and exc.connection_invalidated
    )


def problem_response(problem: dict[str, Any], headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(
        problem, status_code=problem["status"], media_type=PROBLEM_MEDIA_TYPE, headers=headers
    )


async def _handle(request: Request, exc: Exception) -> JSONResponse:
    instance = request.url.path
    if isinstance(exc, AppError):
        return problem_response(exc.to_problem(instance), exc.headers)
    if isinstance(exc, RequestValidationError):
        errors = [
            {
                "loc": [str(part) for part in err.get("loc", ())],
                "msg": err.get("msg", ""),
                "type": err.get("type", ""),
            }
            for err in exc.errors()
        ]
        where = "; ".join(f"{'.'.join(e['loc'])}: {e['msg']}" for e in errors)
        error = AppError(
            f"The request is malformed: {where}", status=422, code="validation-error", errors=errors
        )
        return problem_response(error.to_problem(instance))
    if isinstance(exc, StarletteHTTPException):
        detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).phrase
        code = HTTPStatus(exc.status_code).phrase.lower().replace(" ", "-")
        error = AppError(detail, status=exc.status_code, code=code)
        return problem_response(error.to_problem(instance), dict(exc.headers or {}))
    if database_unavailable(exc):
        log.warning("database unavailable on %s %s: %s", request.method, instance, type(exc).__name__)
        error = ServiceUnavailable(
            "The database is unavailable. Retry this request later as it was (the same Idempotency-Key, the "
            "same sequence numbers): what it changed was rolled back, or is found again by those keys.",
            code="database-unavailable",
            headers={"Retry-After": str(DATABASE_RETRY_AFTER_S)},
        )
        return problem_response(error.to_problem(instance), error.headers)
    log.exception("unhandled error on %s %s", request.method, instance, exc_info=exc)
    error = AppError("The server failed to handle this request.", status=500, code="internal-error")
    return problem_response(error.to_problem(instance))


def install_error_handlers(app: FastAPI) -> None:
    """Route every error class to the one problem+json handler. The database's errors have their own entry, so
    a 503 for a lost database is an answer like any other (a handler for ``Exception`` alone answers, then lets
    the server log the exception as a crash)."""
    handled = (
        AppError,
        RequestValidationError,
        StarletteHTTPException,
        DBAPIError,
        PoolTimeoutError,
        Exception,
    )
    for exc_class in handled:
        app.add_exception_handler(exc_class, _handle)
