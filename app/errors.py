"""The error family every layer raises: ``AppError(detail, status=, code=)`` and its named subclasses.

An error carries its HTTP status, a stable machine-readable ``code`` and plain-words ``detail``; services and
the CLI raise them without knowing about HTTP frameworks, and ``app.api.errors`` renders them as problem+json
(RFC 9457). ``to_problem`` gives the body: ``{"type", "title", "status", "detail", "code", "instance", ...}``.
"""

from __future__ import annotations

from http import HTTPStatus
from typing import Any

PROBLEM_TYPE_PREFIX = "urn:ecoleaf:problem:"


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


class ServiceUnavailable(AppError):
    status, code = 503, "service-unavailable"


class CorruptFile(AppError):
    """A stored file (raw blob or canonical trace) whose bytes no longer match the SHA-256 recorded for them."""

    status, code = 500, "corrupt-file"


class InsufficientStorage(AppError):
    """The filesystem under the data folder is full: nothing of the request was kept, retry once space is freed."""

    status, code = 507, "insufficient-storage"
