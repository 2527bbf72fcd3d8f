"""Application assembly: settings, database, job executor (in the lifespan), routers, error handler."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from starlette.types import ASGIApp, Receive, Scope, Send

from app.api import openapi
from app.api.errors import install_error_handlers
from app.api.ratelimit import make_rate_limiter
from app.api.routes import (
    column_mappings,
    docs,
    exports,
    fleets,
    fuel_models,
    health,
    library,
    live,
    pems,
    reports,
    stream,
    traccar,
    trajectories,
    trips,
    vehicle_calibrations,
    vehicle_dbc,
)
from app.api.security_headers import SecurityHeadersMiddleware
from app.config import Settings, freeze_start_up_objects, get_settings
from app.db import make_engine, make_session_factory
from app.frontend import pages
from app.jobs import load_handlers, make_executor
from app.metrics import instrument_jobs
from app.observability import RequestContextMiddleware, install_log_redaction
from app.services.live import LiveSweeper
from app.services.live_hub import LiveHub

REFREEZE_AFTER = (50, 100, 200, 400, 800, 1600)
"""With settings ``gc_freeze``: after this many HTTP requests of the process, freeze again (``gc.collect()``, then
``gc.freeze()``) what serving them loaded: templates compiled on first use, statement and plotly caches, modules a
route imports lazily. Left in the collector's oldest generation (≈ 70,000 objects after a few hundred dashboard
requests), they made every full collection a 16–24 ms pause of the process; frozen, 1–4 ms (/tmp measurement
of issue 14, BENCHMARKS.md ninth session). Doubling, so that pages first served later are caught too; each freeze
is one full collection of what is not frozen yet (the first ≈ 20 ms, the later ones a few), after its request's
response. What an in-flight request holds at a freeze and drops later as cyclic garbage is never collected:
bounded by the six freezes."""


class RefreezeAfterWarmUp:
    """Counts the process's HTTP requests and freezes at the counts of :data:`REFREEZE_AFTER` (module docstring
    of that constant), when the app's settings have ``gc_freeze``."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        self.served = 0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        await self.app(scope, receive, send)
        if scope["type"] != "http":
            return
        self.served += 1
        if self.served in REFREEZE_AFTER:
            settings = getattr(scope["app"].state, "settings", None)  # set by the lifespan
            if settings is not None and settings.gc_freeze:
                freeze_start_up_objects()


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the ASGI app; nothing touches the database until the lifespan starts."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        resolved = settings or get_settings()
        engine = make_engine(resolved.sqlalchemy_url)
        app.state.settings = resolved
        app.state.session_factory = make_session_factory(engine)
        app.state.rate_limiter = make_rate_limiter(resolved)
        app.state.login_rate_limiter = make_rate_limiter(resolved, resolved.login_attempts_per_minute)
        load_handlers()
        instrument_jobs()  # the job run time histogram of /metrics
        app.state.executor = make_executor(resolved, app.state.session_factory)
        app.state.executor.start()
        app.state.live_hub = LiveHub(app.state.session_factory, resolved)
        app.state.live_sweeper = LiveSweeper(app.state.session_factory, resolved, app.state.executor.submit)
        app.state.live_sweeper.start()
        if resolved.gc_freeze:
            freeze_start_up_objects()
        try:
            yield
        finally:
            app.state.live_sweeper.shutdown()
            app.state.live_hub.close()
            app.state.executor.shutdown()
            app.state.rate_limiter.close()
            app.state.login_rate_limiter.close()
            engine.dispose()

    app = FastAPI(
        title="ecoleaf",
        version="0.1.0",
        summary="Per-minute fuel leaves for fleet drivers against a simulated eco-driver.",
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
    )
    install_error_handlers(app)
    openapi.install(app)  # errors documented as problem+json
    app.add_middleware(SecurityHeadersMiddleware)
    app.add_middleware(RequestContextMiddleware)  # X-Request-ID, access log, upload counters
    app.add_middleware(RefreezeAfterWarmUp)  # outermost: its freeze is after the response and the access line
    install_log_redaction()
    for module in (health, fleets, trips, pems, column_mappings, reports, trajectories, library, exports):
        app.include_router(module.router)
    app.include_router(fuel_models.router)
    app.include_router(vehicle_calibrations.router)  # a vehicle's calibration versions and jobs
    app.include_router(vehicle_dbc.router)  # a vehicle's DBC for its CAN uploads
    for module in (stream, live, traccar):  # streaming, live leaves (SSE), the Traccar bridge
        app.include_router(module.router)
    docs.install(app)
    pages.install(app)
    return app
