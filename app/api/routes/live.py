"""Live leaves as Server-Sent Events: ``GET /api/v1/vehicles/{id}/live`` and ``GET /api/v1/fleet/live``.

A stream starts with ``retry: 3000``, then, without ``Last-Event-ID``, the current state (the latest event of
each kind of every vehicle in scope), with it the events after that id, then each new event as it commits
(:mod:`app.services.live_hub`). Every event is ``id: <n>``, ``event: minute|trip`` and one ``data:`` line of
JSON. A comment line every 15 s keeps proxies from closing an idle stream; a stream ends after
:data:`STREAM_LIFETIME_S` and EventSource reconnects with ``Last-Event-ID``, which also re-checks the credential.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Header, Request
from fastapi.responses import StreamingResponse
from starlette.concurrency import run_in_threadpool

from app.api.deps import CurrentPrincipal, VehicleDep
from app.schemas.common import PROBLEM_RESPONSES
from app.services import live_events
from app.services.live_events import Scope
from app.services.live_hub import OVERFLOW, LiveHub

router = APIRouter(prefix="/api/v1", tags=["live"])

#: a stream ends after this long; the client reconnects (and is authenticated again) [s]
STREAM_LIFETIME_S = 300.0
KEEPALIVE_S = 15.0
RETRY_MS = 3000

SSE_RESPONSES = {
    **PROBLEM_RESPONSES,
    200: {
        "description": "text/event-stream: `minute` events (a live minute's leaf) and `trip` events (a live trip "
        "opened, closed, scored or failed); docs/api.md, Live leaves.",
        "content": {"text/event-stream": {"schema": {"type": "string"}}},
    },
}


def format_event(message: dict) -> str:
    return f"id: {message['id']}\nevent: {message['kind']}\ndata: {json.dumps(message, separators=(',', ':'))}\n\n"


def _first_messages(request: Request, scope: Scope, last_event_id: int | None) -> list[dict]:
    with request.app.state.session_factory() as session:
        if last_event_id is not None:
            return live_events.events_after(session, last_event_id, scope, limit=1000)
        return live_events.current_state(session, scope)


async def _events(request: Request, scope: Scope, last_event_id: int | None) -> AsyncIterator[str]:
    hub: LiveHub = request.app.state.live_hub
    sub = await run_in_threadpool(hub.subscribe, scope, asyncio.get_running_loop())
    try:
        seen: set[int] = set()
        state: dict[tuple[int, str], int] = {}  # (vehicle, kind) → the id the first messages showed
        yield f"retry: {RETRY_MS}\n\n"
        for message in await run_in_threadpool(_first_messages, request, scope, last_event_id):
            seen.add(message["id"])
            key = (message["vehicle_id"], message["kind"])
            state[key] = max(state.get(key, 0), message["id"])
            yield format_event(message)
        ends = time.monotonic() + STREAM_LIFETIME_S
        while (left := ends - time.monotonic()) > 0:
            try:
                message = await asyncio.wait_for(sub.queue.get(), timeout=min(KEEPALIVE_S, left))
            except TimeoutError:
                yield ": keep-alive\n\n"
                continue
            if message is OVERFLOW:
                return
            if (
                message["id"] in seen
                or (last_event_id is not None and message["id"] <= last_event_id)
                or message["id"]
                < state.get((message["vehicle_id"], message["kind"]), 0)  # older than the state
            ):
                continue
            seen.add(message["id"])
            yield format_event(message)
    finally:
        hub.unsubscribe(sub)


def _stream(request: Request, scope: Scope, last_event_id: str | None) -> StreamingResponse:
    after = int(last_event_id) if last_event_id and last_event_id.strip().isdigit() else None
    return StreamingResponse(
        _events(request, scope, after),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


LastEventId = Annotated[
    str | None, Header(description="The id of the last event received: the stream resumes after it.")
]


@router.get(
    "/vehicles/{vehicle_id}/live",
    response_class=StreamingResponse,
    responses=SSE_RESPONSES,
    summary="A vehicle's live leaves (Server-Sent Events)",
)
def vehicle_live(
    request: Request, vehicle: VehicleDep, principal: CurrentPrincipal, last_event_id: LastEventId = None
) -> StreamingResponse:
    """The vehicle's live minutes and trip changes as they happen (another fleet's vehicle: 404)."""
    return _stream(request, Scope.of(principal, vehicle.id), last_event_id)


@router.get(
    "/fleet/live",
    response_class=StreamingResponse,
    responses=SSE_RESPONSES,
    summary="The fleet's live leaves (Server-Sent Events)",
)
def fleet_live(
    request: Request, principal: CurrentPrincipal, last_event_id: LastEventId = None
) -> StreamingResponse:
    """Every vehicle's live minutes and trip changes in the caller's fleet (a driver: their own trips; a vehicle
    token: its own vehicle)."""
    return _stream(request, Scope.of(principal), last_event_id)
