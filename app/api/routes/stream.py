"""``POST /api/v1/stream`` and the WebSocket ``/api/v1/stream/ws``: a feeder's batches of numbered samples, stored
durably and once (docs/api.md "Streaming")."""

from __future__ import annotations

import asyncio
import json
import logging
import queue
import threading
import time
from collections import defaultdict

from fastapi import APIRouter, FastAPI, Request, WebSocket
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app.api.deps import bearer_token, get_principal, principal_from_token, rate_limited
from app.api.errors import DATABASE_RETRY_AFTER_S, database_unavailable, problem_response
from app.api.uploads import inflate_gzip
from app.db import psycopg_conninfo, unit_of_work
from app.errors import (
    AppError,
    Forbidden,
    PayloadTooLarge,
    ServiceUnavailable,
    TooManyRequests,
    Unauthorized,
    UnprocessableContent,
)
from app.metrics import STREAM_SAMPLES
from app.schemas.common import PROBLEM_RESPONSES, Problem
from app.schemas.stream import StreamAck
from app.services import stream
from app.services.auth import Principal
from app.services.live import warm_up_in_background
from app.services.live_events import publisher_for
from app.services.security import TOKEN_PREFIX, hash_token

log = logging.getLogger(__name__)
_ENCODE = json.JSONEncoder(separators=(",", ":")).encode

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


def vehicle_principal(request: Request, session: Session, authenticate=get_principal) -> Principal:
    """The caller in ``session``'s transaction: a vehicle token, else 401 / 403. ``authenticate(request, session,
    form_csrf_token)`` is get_principal or the Traccar bridge's."""
    principal = authenticate(request, session, None)
    if not principal.is_vehicle:
        raise Forbidden("Only a vehicle token may stream samples: they are that vehicle's.")
    return principal


def authenticate_vehicle(request: Request, authenticate=get_principal) -> Principal:
    """:func:`vehicle_principal` in a transaction of its own (committed: a token's last use)."""
    with unit_of_work(request.app.state.session_factory) as session:
        return vehicle_principal(request, session, authenticate)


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


def _store_in(
    session: Session, request: Request, principal: Principal, batch: stream.Batch, **options
) -> stream.StoreResult:
    settings = request.app.state.settings
    return stream.store_batch(
        session,
        principal.vehicle_id,
        principal.fleet_id,
        batch,
        policy=stream.StreamPolicy.from_settings(settings),
        dispatch=request.app.state.executor.submit,
        publish=publisher_for(settings),
        **options,
    )


def _stored(result: stream.StoreResult) -> stream.StoreResult:
    """After the commit: a process's first live trip warms the live scorer up."""
    if result.opened:
        warm_up_in_background()
    return result


def store(request: Request, principal: Principal, batch: stream.Batch, **options) -> stream.StoreResult:
    """Store ``batch`` of the principal's vehicle in a transaction of its own, committed before this returns."""
    with unit_of_work(request.app.state.session_factory) as session:
        result = _store_in(session, request, principal, batch, **options)
    return _stored(result)


def authenticate_and_store(request: Request, body: bytes, authenticate=get_principal) -> stream.StoreResult:
    """The whole request in one transaction, committed before this returns: the caller authenticated
    (:func:`vehicle_principal`), ``body`` parsed (:func:`app.services.stream.parse_batch`) and stored."""
    with unit_of_work(request.app.state.session_factory) as session:
        principal = vehicle_principal(request, session, authenticate)
        result = _store_in(session, request, principal, stream.parse_batch(body))
    return _stored(result)


class StreamWriter:
    """Group commit (PostgreSQL): the batches that reach one API process while a transaction is running are stored
    together in the next one, by one thread on one psycopg connection of its own
    (:func:`app.services.stream.store_group`: a handful of statements and one commit for the whole group, no
    SQLAlchemy, no thread hand-off per batch). Each batch is answered once that transaction committed, so an
    acknowledged sample is still a committed one (a first batch opens its trip there too); a batch that is not the
    common case (the end of a session, a resend, an engine off, a bad body or token...) or any database error is
    left to the per-batch path (:func:`authenticate_and_store`), which answers exactly as before.

    The thread and its connection start with the first batch and end after :data:`IDLE_S` without one.
    """

    #: most batches in one transaction, and most bytes of their bodies
    MAX_GROUP = 200
    MAX_GROUP_BYTES = 4 << 20
    IDLE_S = 2.0
    #: how long a group waits for more batches after its first [s]: a statement and a commit cost the same for
    #: one batch as for a hundred, so at a thousand batches a second a few ms more per group save CPU per batch
    LINGER_S = 0.005

    def __init__(
        self, conninfo: str, policy: stream.StreamPolicy, rate_limiter, dispatch, publish=None
    ) -> None:
        self.conninfo = conninfo
        self.policy = policy
        self.rate_limiter = rate_limiter
        self.dispatch = dispatch
        self.publish = publish
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self.stored = 0  # batches committed by the group commit (tests, diagnostics)
        self.authenticated = 0  # handshakes whose vehicle token it found

    async def store(self, token: str, body: bytes) -> stream.StoreResult | Exception | None:
        """The batch ``body`` of the bearer ``token``: its result once committed, the problem to answer (429),
        or None: take the per-batch path."""
        return await self._submit(token, body)

    async def authenticate(self, token: str) -> Principal | None:
        """The vehicle of the bearer ``token`` (a WebSocket's handshake; its last use committed), or None: unknown,
        revoked, not a vehicle's or no database at hand — the caller's own authentication answers."""
        return await self._submit(token, None)

    async def _submit(self, token: str, body: bytes | None):
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        with self._lock:
            self._queue.put((token, body, loop, future))
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="ecoleaf-stream-writer", daemon=True)
                self._thread.start()
        return await future

    def _run(self) -> None:
        conn = None
        try:
            while True:
                try:
                    work = [self._queue.get(timeout=self.IDLE_S)]
                except queue.Empty:
                    with self._lock:
                        if self._queue.empty():
                            self._thread = None
                            return
                    continue
                size = len(work[0][1] or b"")
                deadline = time.monotonic() + self.LINGER_S
                while len(work) < self.MAX_GROUP and size < self.MAX_GROUP_BYTES:
                    try:
                        work.append(self._queue.get(timeout=max(0.0, deadline - time.monotonic())))
                    except queue.Empty:
                        break
                    size += len(work[-1][1] or b"")
                try:
                    outcomes, conn = self._store(work, conn)
                except Exception:  # a bug here must not strand the batches: the per-batch path takes them
                    log.exception("the stream's group commit failed")
                    outcomes = [stream.FALLBACK] * len(work)
                settle: dict[asyncio.AbstractEventLoop, list] = defaultdict(list)
                for (_token, _body, loop, future), outcome in zip(work, outcomes, strict=True):
                    settle[loop].append((future, outcome))
                for loop, answers in settle.items():
                    try:
                        loop.call_soon_threadsafe(_settle, answers)
                    except RuntimeError:  # that event loop has closed: nobody waits for these answers
                        pass
        finally:
            with self._lock:
                if self._thread is threading.current_thread():
                    self._thread = None  # the next batch starts another
            if conn is not None:
                conn.close()

    def _store(self, work: list, conn):
        """(The outcome of each batch or handshake of ``work``, the connection to use next)."""
        outcomes: list = [stream.FALLBACK] * len(work)
        items: list[stream.GroupItem] = []
        index: list[int] = []
        handshakes: list[int] = []
        for n, (token, body, _loop, _future) in enumerate(work):
            if not token.startswith(TOKEN_PREFIX):
                continue
            if body is None:
                handshakes.append(n)
                continue
            try:
                batch = stream.parse_batch(body)
            except Exception:  # noqa: BLE001 - the per-batch path authenticates first, then refuses the body
                batch = None
            if batch is not None:
                items.append(stream.GroupItem(hash_token(token), batch))
                index.append(n)
        if not items and not handshakes:
            return outcomes, conn

        def admit(_k: int, token_id: int) -> Exception | None:
            wait_s = self.rate_limiter.check(("token", token_id))
            if wait_s is None:
                return None
            return TooManyRequests(
                "Too many requests for this token; slow down.", headers={"Retry-After": str(int(wait_s))}
            )

        try:
            if conn is None or conn.closed:
                import psycopg

                conn = psycopg.connect(self.conninfo)
            if handshakes:
                tokens = stream.vehicle_tokens(conn, [hash_token(work[n][0]) for n in handshakes])
                for n, token in zip(handshakes, tokens, strict=True):
                    if token is not None:
                        token_id, vehicle_id, fleet_id = token
                        outcomes[n] = Principal(
                            kind="vehicle", fleet_id=fleet_id, token_id=token_id, vehicle_id=vehicle_id
                        )
                        self.authenticated += 1
            results = stream.store_group(
                conn, items, policy=self.policy, admit=admit, dispatch=self.dispatch, publish=self.publish
            )
        except Exception as exc:  # noqa: BLE001 - the per-batch path stores (or refuses) these batches as ever
            log.warning(
                "group commit failed (%s: %s); the batches take the per-batch path", type(exc).__name__, exc
            )
            if conn is not None:
                conn.close()
            return [stream.FALLBACK] * len(work), None
        for n, result in zip(index, results, strict=True):
            outcomes[n] = result
            self.stored += isinstance(result, stream.StoreResult)
        return outcomes, conn


def _settle(answers: list) -> None:
    for future, outcome in answers:
        if not future.done():  # not cancelled (the client left)
            future.set_result(outcome)


_writers_lock = threading.Lock()


def stream_writer(app: FastAPI) -> StreamWriter | None:
    """The app's :class:`StreamWriter` (PostgreSQL; None on SQLite or with ``app.state.stream_group_commit``
    False)."""
    writer = getattr(app.state, "stream_writer", None)
    if writer is not None or not getattr(app.state, "stream_group_commit", True):
        return writer
    with _writers_lock:
        writer = getattr(app.state, "stream_writer", None)
        if writer is None:
            engine = app.state.session_factory.kw["bind"]
            if engine.dialect.name != "postgresql":
                app.state.stream_group_commit = False
                return None
            writer = StreamWriter(
                psycopg_conninfo(engine.url),
                stream.StreamPolicy.from_settings(app.state.settings),
                app.state.rate_limiter,
                app.state.executor.submit,
                publisher_for(app.state.settings),
            )
            app.state.stream_writer = writer
    return writer


async def store_body(request: Request, body: bytes, authenticate=get_principal) -> stream.StoreResult:
    """A batch's ``body`` stored and committed: by the group commit when it can (:class:`StreamWriter`), else by
    :func:`authenticate_and_store` in a worker thread (``authenticate`` as there)."""
    writer = stream_writer(request.app)
    token = bearer_token(request)
    if writer is not None and token is not None:
        outcome = await writer.store(token, body)
        if isinstance(outcome, Exception):
            raise outcome
        if outcome is not None:
            return _stored(outcome)
    return await run_in_threadpool(authenticate_and_store, request, body, authenticate)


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

    The body is read first (bounded: 413), then stored by :func:`store_body`: on PostgreSQL with the other
    batches arriving meanwhile in one transaction (:class:`StreamWriter`), else — and for whatever is not the
    common case — by one worker thread that authenticates the caller, parses and stores the batch in one
    transaction with one connection; either commits before the answer, and a thousand feeders whose bodies are
    on their way hold no connection.
    """
    body = await read_stream_body(request, request.app.state.settings.stream_max_batch_bytes)
    result = await store_body(request, body)
    return StreamAck(acked=[(a, b) for a, b in result.acked])


WS_PATH = "/api/v1/stream/ws"


def _bearer_only(request, session: Session, _csrf) -> Principal:
    """A WebSocket's credential: the bearer token of its handshake (no cookie: vehicles only)."""
    return principal_from_token(request, session, None)


def _ws_body(message: dict, limit: int) -> bytes:
    """A WebSocket message's batch: a binary message is gzip NDJSON, a text one NDJSON; ``limit`` [bytes] as
    for a POST (413)."""
    data = message.get("bytes")
    raw = data if data is not None else (message.get("text") or "").encode()
    if len(raw) > limit:
        raise PayloadTooLarge(f"The batch exceeds the limit of {limit} bytes.", limit_bytes=limit)
    return inflate_gzip(raw, limit) if data is not None else raw


def _ws_error(exc: Exception, what: str) -> AppError:
    """``exc`` as the refusal a WebSocket answers: itself, or 503 ``database-unavailable`` (with Retry-After)
    for the database away (logged as an HTTP route's); anything else is raised again."""
    if database_unavailable(exc):
        log.warning("database unavailable on %s %s: %s", what, WS_PATH, type(exc).__name__)
        return ServiceUnavailable(
            "The database is unavailable; send this batch again later as it was.",
            code="database-unavailable",
            headers={"Retry-After": str(DATABASE_RETRY_AFTER_S)},
        )
    if not isinstance(exc, AppError):
        raise exc
    return exc


def _ws_problem(exc: Exception) -> dict:
    """The problem body a message gets instead of an acknowledgement, with ``retry_after_s`` [s] where a POST's
    answer would carry ``Retry-After`` (an unexpected error is raised again)."""
    exc = _ws_error(exc, "a message of")
    problem = exc.to_problem(WS_PATH)
    if "Retry-After" in exc.headers:
        problem["retry_after_s"] = int(exc.headers["Retry-After"])
    return problem


@router.websocket("/stream/ws", name="stream_websocket")
async def stream_websocket(websocket: WebSocket) -> None:
    """The stream over one WebSocket (docs/api.md "Streaming over a WebSocket"): each message is a batch, the
    body of a ``POST /api/v1/stream`` (binary: gzip), answered in order by one text message, its
    acknowledgement ``{"acked": [[first, last], ...]}`` or a problem (``status``, ``code``, ``detail``...).

    The handshake needs a vehicle token (``Authorization: Bearer``), else it is refused with the problem's
    status (401 / 403 / 429; 503 with Retry-After while the database is away). Every message is stored as a POST is — the token checked again, the batch parsed
    and stored in one transaction committed before its answer — so a revoked token is refused at its next
    message (401, then the socket is closed with 1008), and a refused batch (409, 413, 422) or an unavailable
    database (503) leaves the socket open for the next one. No per-request routing, middleware or response
    object, and on PostgreSQL the group commit (:func:`store_body`): the cost of a batch is little more than
    parsing it. On PostgreSQL the handshake's token is looked up by the group commit's thread too
    (:meth:`StreamWriter.authenticate`: a fleet reconnecting at once costs a statement per group, not a
    transaction and a pooled connection per vehicle); anything but a valid vehicle token is then authenticated
    as before, which gives the refusal.
    """
    writer, token = stream_writer(websocket.app), bearer_token(websocket)
    try:
        principal = await writer.authenticate(token) if writer is not None and token is not None else None
        if principal is None:  # anything but a valid vehicle token (401, 403) or no group commit (SQLite)
            await run_in_threadpool(authenticate_vehicle, websocket, _bearer_only)
        else:  # as principal_from_token
            rate_limited(websocket, principal.credential, "requests for this token")
    except Exception as exc:  # noqa: BLE001 - refused with its problem (503 for the database away); others raise
        error = _ws_error(exc, "the handshake of")
        await websocket.send_denial_response(problem_response(error.to_problem(WS_PATH), error.headers))
        return
    await websocket.accept()
    limit = websocket.app.state.settings.stream_max_batch_bytes
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return
        try:
            body = _ws_body(message, limit)
            result = await store_body(websocket, body, _bearer_only)
            answer = {"acked": result.acked}
            STREAM_SAMPLES.inc(sum(last - first + 1 for first, last in result.acked))
        except Exception as exc:  # noqa: BLE001 - a refusal is the answer; _ws_problem raises anything else
            answer = _ws_problem(exc)
        await websocket.send_text(_ENCODE(answer))
        if answer.get("status") == Unauthorized.status:
            await websocket.close(code=1008)  # policy violation: the token is no longer valid
            return
