"""The Traccar bridge: Traccar's JSON position/event forwarding and the OsmAnd HTTP protocol into the stream path.

``POST /api/v1/traccar`` takes what Traccar's ``forward.url`` / ``event.forward.url`` send (``forward.type`` json);
``GET|POST /api/v1/traccar/osmand`` takes OsmAnd requests (query or form parameters, or Traccar Client's JSON).
Both need a vehicle token: ``Authorization: Bearer ecl_...`` (Traccar's ``forward.header``), or ``?token=ecl_...``
for clients that can only be given a URL. Mapping and units: :mod:`app.services.traccar`, docs/traccar.md. Like
``POST /api/v1/stream`` (whose steps these reuse), each database step has a connection of its own.
"""

from __future__ import annotations

import json
from typing import Annotated
from urllib.parse import parse_qsl

from fastapi import APIRouter, Query, Request
from starlette.concurrency import run_in_threadpool

from app.api.deps import principal_from_token
from app.api.routes.stream import authenticate_vehicle, read_stream_body, store
from app.errors import UnprocessableContent
from app.schemas.common import PROBLEM_RESPONSES, Problem
from app.schemas.stream import StreamAck
from app.services import stream, traccar
from app.services.auth import Principal

router = APIRouter(prefix="/api/v1/traccar", tags=["traccar"])

RESPONSES = {
    **PROBLEM_RESPONSES,
    403: {"model": Problem, "description": "Not a vehicle token."},
    422: {"model": Problem, "description": "Not a Traccar forward / OsmAnd request; nothing stored."},
}

TokenQuery = Annotated[
    str | None,
    Query(description="The vehicle token, for clients that cannot send an Authorization header."),
]


async def _authenticate(request: Request, token: str | None) -> Principal:
    """A vehicle token from the Authorization header, else from ``?token=``; 401 / 403 otherwise."""
    return await run_in_threadpool(
        authenticate_vehicle, request, lambda r, session, _: principal_from_token(r, session, token)
    )


async def _store(request: Request, principal: Principal, batch: stream.Batch) -> StreamAck:
    result = await run_in_threadpool(store, request, principal, batch, conflicts="keep-first")
    return StreamAck(acked=[(a, b) for a, b in result.acked])


def _json(body: bytes):
    try:
        return json.loads(body)
    except ValueError as exc:
        raise UnprocessableContent(f"The body is not JSON: {exc}.", code="bad-json") from exc


@router.post("", response_model=StreamAck, responses=RESPONSES, summary="Traccar position or event forward")
async def traccar_forward(
    request: Request,
    token: TokenQuery = None,
    obd_speed_unit: Annotated[
        str, Query(description="Unit of attributes.obdSpeed: kmh (Traccar 5 and later) or knots (older).")
    ] = "kmh",
) -> StreamAck:
    """One forwarded position (or event with its position) of the token's vehicle, stored as a stream sample."""
    principal = await _authenticate(request, token)
    body = await read_stream_body(request, request.app.state.settings.stream_max_batch_bytes)
    return await _store(request, principal, traccar.forwarded_batch(_json(body), obd_speed_unit))


async def _osmand(request: Request, token: str | None) -> StreamAck:
    principal = await _authenticate(request, token)
    body = await read_stream_body(request, request.app.state.settings.stream_max_batch_bytes)
    params = dict(request.query_params)
    media_type = request.headers.get("content-type", "").partition(";")[0].strip().lower()
    if media_type == "application/json" and body.strip():
        batch = traccar.osmand_json_batch(_json(body))
    else:
        if not ({"id", "deviceid"} & set(params)) and body.strip():
            try:
                params = {**dict(parse_qsl(body.decode("ascii"), keep_blank_values=True)), **params}
            except UnicodeDecodeError as exc:
                raise UnprocessableContent("The form body is not ASCII.", code="bad-osmand") from exc
        batch = traccar.osmand_batch(params)
    return await _store(request, principal, batch)


OSMAND_DOC = (
    "One OsmAnd location (``?id=…&lat=…&lon=…&timestamp=…&speed=<knots>``, the same as a form body, or Traccar "
    "Client's JSON) of the token's vehicle, stored as a stream sample."
)


@router.get(
    "/osmand",
    response_model=StreamAck,
    responses=RESPONSES,
    summary="OsmAnd protocol (query)",
    description=OSMAND_DOC,
)
async def osmand_get(request: Request, token: TokenQuery = None) -> StreamAck:
    return await _osmand(request, token)


@router.post(
    "/osmand",
    response_model=StreamAck,
    responses=RESPONSES,
    summary="OsmAnd protocol (form or JSON)",
    description=OSMAND_DOC,
)
async def osmand_post(request: Request, token: TokenQuery = None) -> StreamAck:
    return await _osmand(request, token)
