"""Liveness, readiness and metrics.

- ``GET /healthz``: the process answers and its database does (``SELECT 1``).
- ``GET /readyz``: ready for traffic: the database answers, its schema is at the migrations' head, and the blob
  and trace folders are writable (a file is created, fsynced and removed in each). 503 problem+json
  ``not-ready`` with each check's result otherwise, so a load balancer keeps traffic away.
- ``GET /metrics``: Prometheus text exposition (app/observability.py). Like the health checks it needs no token:
  serve it on an internal network only (docs/operations.md).
"""

from __future__ import annotations

import os
import uuid
from functools import cache

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from app.api.deps import SessionDep, SettingsDep
from app.errors import AppError
from app.observability import render_metrics

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: str = Field(description='"ok" when the database answers.')


class Ready(BaseModel):
    status: str = Field(description='"ready" when every check passes.')
    checks: dict[str, str] = Field(
        description='Each check ("database", "migrations", "blobs", "traces"): "ok" or why not.'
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
    checks["blobs"] = _writable(settings.blob_dir)
    checks["traces"] = _writable(settings.trace_dir)
    if all(v == "ok" for v in checks.values()):
        return JSONResponse(Ready(status="ready", checks=checks).model_dump())
    failing = ", ".join(f"{k}: {v}" for k, v in checks.items() if v != "ok")
    problem = AppError(f"Not ready: {failing}.", status=503, code="not-ready", checks=checks)
    return JSONResponse(problem.to_problem("/readyz"), status_code=503, media_type="application/problem+json")


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
def metrics(request: Request) -> Response:
    return Response(
        render_metrics(request.app.state.session_factory),
        media_type="text/plain; version=0.0.4; charset=utf-8",
    )
