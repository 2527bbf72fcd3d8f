"""``POST /api/v1/stream``: a feeder's batch of numbered samples, stored durably and once (docs/api.md "Streaming")."""

from __future__ import annotations

from fastapi import APIRouter, Request
from starlette.concurrency import run_in_threadpool

from app.api.deps import get_principal
from app.api.uploads import inflate_gzip
from app.db import unit_of_work
from app.errors import Forbidden, PayloadTooLarge, UnprocessableContent
from app.schemas.common import PROBLEM_RESPONSES, Problem
from app.schemas.stream import StreamAck
from app.services import stream
from app.services.auth import Principal
from app.services.live import warm_up_in_background
from app.services.live_events import publisher_for

router = APIRouter(prefix="/api/v1", tags=["streaming"])

STREAM_BODY = {
    "requestBody": {
        "required": True,
        "description": (
            "UTF-8 NDJSON (Content-Type application/x-ndjson; Content-Encoding gzip accepted): an optional header "
            'line {"feeder", "session", "end", "driver_id", ...} and samples {"seq", "t", <canonical column>: '
            "number, ...}. See docs/api.md, Streaming."
        ),
        "content": {"application/x-ndjson": {"schema": {"type": "string"}}},
    }
}

STREAM_RESPONSES = {
    **PROBLEM_RESPONSES,
    403: {"model": Problem, "description": "Not a vehicle token."},
    409: {
        "model": Problem,
        "description": "seq-conflict: a sequence number already stored with other content.",
    },
    413: {
        "model": Problem,
        "description": "The batch is over ECOLEAF_STREAM_MAX_BATCH_BYTES (on the wire or inflated).",
    },
    422: {"model": Problem, "description": "A bad batch (location names the line); nothing of it is stored."},
}


def authenticate_vehicle(request: Request, authenticate=get_principal) -> Principal:
    """The caller, in a transaction of its own (committed: a token's last use, a session's expiry): a vehicle
    token, else 401 / 403. ``authenticate(request, session, form_csrf_token)`` is get_principal or the Traccar
    bridge's."""
    with unit_of_work(request.app.state.session_factory) as session:
        principal = authenticate(request, session, None)
    if not principal.is_vehicle:
        raise Forbidden("Only a vehicle token may stream samples: they are that vehicle's.")
    return principal


async def read_stream_body(request: Request, limit: int) -> bytes:
    """The body, read with ``limit`` [bytes] on the wire and once inflated (413 beyond)."""
    too_large = PayloadTooLarge(f"The batch exceeds the limit of {limit} bytes.", limit_bytes=limit)
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > limit:
        raise too_large
    data = bytearray()
    async for chunk in request.stream():
        data += chunk
        if len(data) > limit:
            raise too_large
    encoding = (request.headers.get("content-encoding") or "identity").strip().lower()
    if encoding in ("gzip", "x-gzip"):
        return inflate_gzip(bytes(data), limit)
    if encoding != "identity":
        raise UnprocessableContent(
            f"Content-Encoding {encoding!r} is not supported (use gzip).", code="bad-compression"
        )
    return bytes(data)


def store(request: Request, principal: Principal, batch: stream.Batch, **options) -> stream.StoreResult:
    """Store ``batch`` of the principal's vehicle in a transaction of its own, committed before this returns."""
    settings = request.app.state.settings
    with unit_of_work(request.app.state.session_factory) as session:
        result = stream.store_batch(
            session,
            principal.vehicle_id,
            principal.fleet_id,
            batch,
            policy=stream.StreamPolicy.from_settings(settings),
            dispatch=request.app.state.executor.submit,
            publish=publisher_for(settings),
            **options,
        )
    if result.opened:
        warm_up_in_background()
    return result


@router.post(
    "/stream",
    response_model=StreamAck,
    responses=STREAM_RESPONSES,
    openapi_extra=STREAM_BODY,
    summary="Stream a batch of samples",
)
async def post_stream(request: Request) -> StreamAck:
    """Store the batch's new samples durably (committed before this answer) and acknowledge every sequence
    number of the batch that is stored; a resend is acknowledged again without being stored twice.

    Each step that needs the database runs in a worker thread with a connection of its own, returned before the
    next step (authentication, then — after the body is read — parsing and storing), so a thousand feeders
    waiting for threads never hold the connections those threads need.
    """
    principal = await run_in_threadpool(authenticate_vehicle, request)  # before any of the body is read
    body = await read_stream_body(request, request.app.state.settings.stream_max_batch_bytes)
    batch = await run_in_threadpool(stream.parse_batch, body)
    result = await run_in_threadpool(store, request, principal, batch)
    return StreamAck(acked=[(a, b) for a, b in result.acked])
