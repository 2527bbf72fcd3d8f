"""Request ids, structured access logs and Prometheus metrics (issue 14, operations).

- :class:`RequestContextMiddleware` (pure ASGI): every request gets an id, the client's ``X-Request-ID`` when it is
  a sane token (1-128 of ``A-Z a-z 0-9 . _ : -``), else a new one; it is answered in ``X-Request-ID``, put on every
  log record of the request as ``record.request_id`` (:func:`request_id`), and the request ends with one JSON line
  on the ``ecoleaf.access`` logger: ``{"event": "request", "request_id", "method", "path", "status",
  "duration_ms"}``. The path is logged without its query string (the Traccar bridge's ``?token=``), and no header.
  It also counts uploads (``POST /api/v1/trips``) accepted and rejected by the problem's ``code``, and the samples
  the stream acknowledges.
- :class:`JsonFormatter`: a log formatter writing each record as one JSON object (with ``request_id``), for
  ``uvicorn --log-config``; :class:`RedactTokens`, a filter for ``uvicorn.access``, whose lines carry the query.
- ``GET /metrics`` (app/api/routes/health.py) renders :func:`render_metrics`: this process's counters and
  histograms (uploads, stream samples, job run time by kind, i.e. the scoring time) and, read from the database
  at scrape time, the jobs by kind and status and the stream's lag (seconds since the newest sample of each live
  trip, the largest).
"""

from __future__ import annotations

import contextvars
import json
import logging
import re
import time
import uuid

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import GaugeMetricFamily
from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.metrics import STREAM_SAMPLES, UPLOADS, exposition_registry

REQUEST_ID_HEADER = "X-Request-ID"
_SANE_ID = re.compile(r"[A-Za-z0-9._:-]{1,128}")
_request_id: contextvars.ContextVar[str | None] = contextvars.ContextVar("ecoleaf_request_id", default=None)
access_log = logging.getLogger("ecoleaf.access")


def request_id() -> str | None:
    """The id of the request being handled in this context, else None."""
    return _request_id.get()


_base_factory = logging.getLogRecordFactory()


def _record_factory(*args, **kwargs) -> logging.LogRecord:
    record = _base_factory(*args, **kwargs)
    record.request_id = _request_id.get()
    return record


logging.setLogRecordFactory(_record_factory)


class JsonFormatter(logging.Formatter):
    """One JSON object per record: time, level, logger, message, request_id (and the exception, if any)."""

    def format(self, record: logging.LogRecord) -> str:
        body = {
            "time": self.formatTime(record),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
            "request_id": getattr(record, "request_id", None),
        }
        if record.exc_info:
            body["exception"] = self.formatException(record.exc_info)
        return json.dumps(body)


_TOKEN_IN_QUERY = re.compile(r"(token=)[^&\s\"]+", re.IGNORECASE)


class RedactTokens(logging.Filter):
    """Replace ``token=...`` in a record's arguments and message (uvicorn's access line has the query)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(
                _TOKEN_IN_QUERY.sub(r"\1[redacted]", a) if isinstance(a, str) else a for a in record.args
            )
        if isinstance(record.msg, str):
            record.msg = _TOKEN_IN_QUERY.sub(r"\1[redacted]", record.msg)
        return True


def install_log_redaction() -> None:
    logger = logging.getLogger("uvicorn.access")
    if not any(isinstance(f, RedactTokens) for f in logger.filters):
        logger.addFilter(RedactTokens())


class RequestContextMiddleware:
    """Request id in and out, one access line per request, the upload and stream counters, and a
    ``Server-Timing: app;dur=<ms>`` header: the time from the request's arrival to its response's start."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        supplied = next((v.decode("latin-1") for k, v in scope["headers"] if k == b"x-request-id"), "")
        rid = supplied if _SANE_ID.fullmatch(supplied) else uuid.uuid4().hex
        token = _request_id.set(rid)
        method, path = scope["method"], scope["path"]
        watch = method == "POST" and path in ("/api/v1/trips", "/api/v1/stream")
        state = {"status": 500, "body": bytearray()}
        started = time.perf_counter()

        async def send_wrapped(message: Message) -> None:
            if message["type"] == "http.response.start":
                state["status"] = message["status"]
                headers = MutableHeaders(scope=message)
                headers[REQUEST_ID_HEADER] = rid
                # the server's own share of the latency a client sees (the time until the response starts)
                headers.append("Server-Timing", f"app;dur={1000 * (time.perf_counter() - started):.1f}")
            elif message["type"] == "http.response.body" and watch and len(state["body"]) < 65536:
                state["body"] += message.get("body", b"")
            await send(message)

        try:
            await self.app(scope, receive, send_wrapped)
        finally:
            status = state["status"]
            if watch:
                _count(path, status, bytes(state["body"]))
            access_log.info(
                json.dumps(
                    {
                        "event": "request",
                        "request_id": rid,
                        "method": method,
                        "path": path,
                        "status": status,
                        "duration_ms": round(1000 * (time.perf_counter() - started), 1),
                    }
                )
            )
            _request_id.reset(token)


def _count(path: str, status: int, body: bytes) -> None:
    try:
        parsed = json.loads(body) if body else {}
    except ValueError:
        parsed = {}
    if path == "/api/v1/trips":
        if 200 <= status < 300:
            UPLOADS.labels("accepted", "ok").inc()
        else:
            reason = parsed.get("code") if isinstance(parsed, dict) else None
            UPLOADS.labels("rejected", str(reason or status)).inc()
    elif 200 <= status < 300 and isinstance(parsed, dict):
        STREAM_SAMPLES.inc(sum(int(last) - int(first) + 1 for first, last in parsed.get("acked") or ()))


class _DatabaseCollector:
    """Jobs by kind and status, and the stream's lag, read when /metrics is scraped."""

    def __init__(self, session_factory) -> None:
        self.session_factory = session_factory

    def collect(self):
        from sqlalchemy import func, select

        from app.models import Job, Trip, utcnow

        jobs = GaugeMetricFamily(
            "ecoleaf_jobs", "Jobs in the database by kind and status.", labels=["kind", "status"]
        )
        lag = GaugeMetricFamily(
            "ecoleaf_stream_lag_seconds",
            "Seconds since the newest sample of the live trip that waits longest.",
        )
        live = GaugeMetricFamily("ecoleaf_live_trips", "Trips being streamed now.")
        with self.session_factory() as session:
            for kind, status, n in session.execute(
                select(Job.kind, Job.status, func.count()).group_by(Job.kind, Job.status)
            ):
                jobs.add_metric([kind, status], n)
            count, oldest = session.execute(
                select(func.count(), func.min(Trip.last_sample_at)).where(Trip.live.is_(True))
            ).one()
        live.add_metric([], count)
        lag.add_metric([], max(0.0, (utcnow() - oldest).total_seconds()) if oldest is not None else 0.0)
        yield jobs
        yield live
        yield lag


def render_metrics(session_factory) -> bytes:
    """The text exposition of this process's metrics (of all processes in multiprocess mode) and the database's."""
    database = CollectorRegistry(auto_describe=False)
    database.register(_DatabaseCollector(session_factory))
    return generate_latest(exposition_registry()) + generate_latest(database)
