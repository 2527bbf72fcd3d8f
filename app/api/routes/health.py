"""Liveness, readiness and metrics.

- ``GET /healthz``: the process answers and its database does (``SELECT 1``).
- ``GET /readyz``: ready for traffic: the database answers, its schema is at the migrations' head, and the blob
  and trace folders are writable (a file is created, fsynced and removed in each) with room for one largest
  upload (``max_upload_bytes``) on their filesystem. 503 problem+json ``not-ready`` with each check's result
  otherwise, so a load balancer keeps traffic away. When the settings use Redis (Celery jobs, live events, the
  rate limit) it is pinged too (0.5 s timeout); Redis away is ``"status": "degraded"`` with 200, not 503:
  uploads are still accepted and their jobs wait in the database until Redis is back.
- ``GET /metrics``: Prometheus text exposition (app/observability.py). Like the health checks it needs no token
  unless ``metrics_token`` is set (then ``Authorization: Bearer <it>``, else 401): serve it on an internal network
  (docs/operations.md).
"""

from __future__ import annotations

import hmac
import os
import shutil
import uuid
from functools import cache

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from app.api.deps import SessionDep, SettingsDep
from app.errors import AppError, Unauthorized
from app.observability import render_metrics

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: str = Field(description='"ok" when the database answers.')


class Ready(BaseModel):
    status: str = Field(
        description='"ready" when every check passes; "degraded" when only Redis is unreachable.'
    )
    checks: dict[str, str] = Field(
        description='Each check ("database", "migrations", "blobs", "traces", and "redis" when the settings '
        'use it): "ok" or why not.'
    )


@router.get("/healthz", response_model=Health, summary="Health check")
def healthz(session: SessionDep) -> Health:
    session.execute(text("SELECT 1"))
    return Health(status="ok")


@cache
def _migration_heads() -> frozenset[str]:
    from alembic.script import ScriptDirectory

    from app.db import alembic_config

    return frozenset(ScriptDirectory.from_config(alembic_config("sqlite://")).get_heads())


def _store(folder, min_free_bytes: int) -> str:
    """Check of a store: "ok" when ``folder`` is writable with ``min_free_bytes`` free on its filesystem."""
    writable = _writable(folder)
    if writable != "ok":
        return writable
    free = shutil.disk_usage(folder).free
    if free < min_free_bytes:
        return f"low on space: {free} bytes free, less than one largest upload ({min_free_bytes} bytes)"
    return "ok"


def _uses_redis(settings) -> bool:
    return (
        (settings.job_backend == "celery" and not settings.jobs_inline)
        or settings.live_backend == "redis"
        or settings.rate_limit_backend == "redis"
    )


def _redis(url: str) -> str:
    """Check of Redis: "ok" when the server at ``url`` answers a PING within 0.5 s, else why not."""
    import redis

    from app.services.live_events import redis_client

    try:
        redis_client(url).ping()
        return "ok"
    except (redis.RedisError, OSError) as exc:
        return f"unreachable: {type(exc).__name__}"


def _writable(folder) -> str:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".tmp-ready-{uuid.uuid4().hex}"
        with open(probe, "wb") as fh:
            fh.write(b"ready")
            fh.flush()
            os.fsync(fh.fileno())
        probe.unlink()
        return "ok"
    except OSError as exc:
        return f"not writable: {exc.strerror or exc}"


@router.get(
    "/readyz",
    response_model=Ready,
    summary="Readiness check",
    responses={503: {"description": "A check failed (problem+json with `checks`)."}},
)
def readyz(request: Request, settings: SettingsDep) -> Response:
    checks: dict[str, str] = {}
    try:
        with request.app.state.session_factory() as session:
            session.execute(text("SELECT 1"))
            checks["database"] = "ok"
            try:
                current = set(session.scalars(text("SELECT version_num FROM alembic_version")))
            except SQLAlchemyError:  # no alembic_version table: never migrated
                session.rollback()
                current = set()
            heads = set(_migration_heads())
            checks["migrations"] = (
                "ok" if current == heads else f"at {sorted(current) or 'nothing'}, head is {sorted(heads)}"
            )
    except SQLAlchemyError as exc:  # the database does not answer
        checks["database"] = f"unreachable: {type(exc).__name__}"
        checks["migrations"] = "unknown"
    checks["blobs"] = _store(settings.blob_dir, settings.max_upload_bytes)
    checks["traces"] = _store(settings.trace_dir, settings.max_upload_bytes)
    if _uses_redis(settings):
        checks["redis"] = _redis(settings.redis_url)
    failing = ", ".join(f"{k}: {v}" for k, v in checks.items() if v != "ok" and k != "redis")
    if not failing:
        status = "ready" if checks.get("redis", "ok") == "ok" else "degraded"
        return JSONResponse(Ready(status=status, checks=checks).model_dump())
    problem = AppError(f"Not ready: {failing}.", status=503, code="not-ready", checks=checks)
    return JSONResponse(problem.to_problem("/readyz"), status_code=503, media_type="application/problem+json")


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
def metrics(request: Request) -> Response:
    expected = request.app.state.settings.metrics_token
    if expected:  # compared in constant time; the scraper's token is never logged
        given = request.headers.get("authorization", "")
        scheme, _, token = given.partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(token.strip().encode(), expected.encode()):
            raise Unauthorized(
                "GET /metrics needs the metrics token (Authorization: Bearer, ECOLEAF_METRICS_TOKEN)."
            )
    return Response(
        render_metrics(request.app.state.session_factory),
        media_type="text/plain; version=0.0.4; charset=utf-8",
    )
