"""One error hierarchy and one problem+json (RFC 9457) renderer for every failure the API reports.

``AppError(status, code, detail)`` carries its HTTP status; subclasses name the common ones. The single
handler also renders FastAPI's request-validation errors and Starlette's HTTP exceptions, so every error
body has the same shape: ``{"type", "title", "status", "detail", "code", "instance", ...extensions}``.
Request values are never echoed back (they may hold tokens or passwords).
"""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

PROBLEM_MEDIA_TYPE = "application/problem+json"
PROBLEM_TYPE_PREFIX = "urn:ecoleaf:problem:"

log = logging.getLogger(__name__)


class AppError(Exception):
    """An error with its HTTP status, a stable machine-readable ``code`` and plain-words ``detail``.

    ``extra`` adds problem extension members (e.g. ``location``, ``filename``); never put secrets in it.
    """

    status: int = 400
    code: str = "bad-request"

    def __init__(
        self,
        detail: str,
        *,
        status: int | None = None,
        code: str | None = None,
        headers: dict[str, str] | None = None,
        **extra: Any,
    ) -> None:
        super().__init__(detail)
        self.detail = detail
        if status is not None:
            self.status = status
        if code is not None:
            self.code = code
        self.headers = headers or {}
        self.extra = extra

    def to_problem(self, instance: str | None = None) -> dict[str, Any]:
        body: dict[str, Any] = {
            "type": PROBLEM_TYPE_PREFIX + self.code,
            "title": HTTPStatus(self.status).phrase,
            "status": self.status,
            "detail": self.detail,
            "code": self.code,
        }
        if instance is not None:
            body["instance"] = instance
        body.update({k: v for k, v in self.extra.items() if v is not None})
        return body


class BadRequest(AppError):
    status, code = 400, "bad-request"


class Unauthorized(AppError):
    status, code = 401, "unauthorized"

    def __init__(self, detail: str = "A valid bearer token is required.", **kw: Any) -> None:
        kw.setdefault("headers", {"WWW-Authenticate": "Bearer"})
        super().__init__(detail, **kw)


class Forbidden(AppError):
    status, code = 403, "forbidden"


class NotFound(AppError):
    status, code = 404, "not-found"


class Conflict(AppError):
    status, code = 409, "conflict"


class PayloadTooLarge(AppError):
    status, code = 413, "payload-too-large"


class UnsupportedMediaType(AppError):
    status, code = 415, "unsupported-format"


class UnprocessableContent(AppError):
    status, code = 422, "invalid-content"


class TooManyRequests(AppError):
    status, code = 429, "rate-limited"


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
    log.exception("unhandled error on %s %s", request.method, instance, exc_info=exc)
    error = AppError("The server failed to handle this request.", status=500, code="internal-error")
    return problem_response(error.to_problem(instance))


def install_error_handlers(app: FastAPI) -> None:
    """Route every error class to the one problem+json handler."""
    for exc_class in (AppError, RequestValidationError, StarletteHTTPException, Exception):
        app.add_exception_handler(exc_class, _handle)
