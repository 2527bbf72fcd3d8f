"""The feeder's side of the stream protocol (docs/api.md "Streaming"): one batch, one request, one verdict.

``POST {server}/api/v1/stream`` with ``Authorization: Bearer <vehicle token>`` and
``Content-Type: application/x-ndjson`` (gzip-compressed with ``Content-Encoding: gzip`` unless turned
off). The body is the session header line, then one sample per line. Or, by default (``ws="auto"``), the same
body as one message of a WebSocket to ``{server}/api/v1/stream/ws`` (docs/api.md "Streaming over a WebSocket":
binary when gzip-compressed, else text), kept open from batch to batch and answered by one text message, the
acknowledgement or the problem a POST would have got; a server whose handshake says it has no such endpoint
(400, 404, 405, 426, 501, or no HTTP at all) is sent POSTs instead, and the WebSocket tried again after
:data:`WS_RETRY_S`. One batch is in flight at a time; a socket whose answer did not come is closed, never read
again, so an answer always belongs to the batch just sent. The answer is classified as:

=============  ==============================================  ==========================================
verdict        answers                                         the feeder
=============  ==============================================  ==========================================
``acked``      2xx ``{"acked": [[first, last], ...]}``         deletes those samples from the spool
``retry``      408, 425, 429, 5xx, a network error, a 2xx       waits (``Retry-After`` when given, else
               that acknowledges nothing or does not parse      exponential backoff with jitter), resends
``refused``    400, 409, 415, 422 and any other 4xx not named  splits the batch to find the refused
               here                                            samples and quarantines them
``too_large``  413                                             halves its batch size
``auth``       401, 403                                        keeps spooling, retries at the longest
                                                               backoff (the token may be replaced)
``missing``    404                                             as ``auth``: a server without the endpoint
=============  ==============================================  ==========================================
"""

from __future__ import annotations

import contextlib
import gzip
import json
import math
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from email.utils import parsedate_to_datetime

import httpx

STREAM_PATH = "/api/v1/stream"
WS_PATH = "/api/v1/stream/ws"
RETRY_STATUSES = frozenset({408, 425, 429, 500, 502, 503, 504})
#: a WebSocket handshake answered with one of these: the server has no WebSocket endpoint (or a proxy in between
#: does not pass it): POST instead
NO_WEBSOCKET_STATUSES = frozenset({400, 404, 405, 426, 501})
#: how long the client POSTs before it tries the WebSocket again [s]
WS_RETRY_S = 300.0


@dataclass(frozen=True)
class Verdict:
    kind: str  # acked | retry | refused | too_large | auth | missing
    status: int | None = None
    acked: list[tuple[int, int]] = field(default_factory=list)
    retry_after_s: float | None = None
    problem: dict | None = None
    detail: str = ""


def parse_retry_after(value: str | None, now: datetime | None = None) -> float | None:
    """``Retry-After`` as seconds from now: delta-seconds or an HTTP date (RFC 9110 §10.2.3); None when absent
    or unreadable."""
    if value is None:
        return None
    value = value.strip()
    try:
        seconds = float(value)
    except ValueError:
        try:
            when = parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        if when.tzinfo is None:
            when = when.replace(tzinfo=UTC)
        seconds = (when - (now or datetime.now(UTC))).total_seconds()
    if not math.isfinite(seconds):
        return None
    return max(0.0, seconds)


def parse_acked(body: object) -> list[tuple[int, int]]:
    """``{"acked": [[first, last], ...]}`` as a list of inclusive ranges; ValueError for any other shape."""
    if not isinstance(body, dict) or not isinstance(body.get("acked"), list):
        raise ValueError('the answer is not {"acked": [[first, last], ...]}')
    out = []
    for item in body["acked"]:
        if (
            not isinstance(item, list | tuple)
            or len(item) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in item)
            or item[0] > item[1]
        ):
            raise ValueError(f"acknowledged range {item!r} is not [first, last] with first <= last")
        out.append((int(item[0]), int(item[1])))
    return out


class StreamClient:
    """Sends batches to ``server`` with a vehicle ``token``: over a WebSocket (``ws="ws"``), by POST
    (``ws="http"``), or over a WebSocket falling back to POSTs (``ws="auto"``, module docstring)."""

    def __init__(
        self,
        server: str,
        token: str,
        *,
        compress: bool = True,
        timeout_s: float = 15.0,
        transport: httpx.BaseTransport | None = None,
        ws: str = "auto",
    ):
        if not server.startswith(("http://", "https://")):
            raise ValueError(f"server = {server!r} is not an http:// or https:// URL")
        if ws not in ("auto", "ws", "http"):
            raise ValueError(f"ws = {ws!r} is not auto, ws or http")
        base = server.rstrip("/")
        self.url = base + STREAM_PATH
        self.ws_url = "ws" + base.removeprefix("http") + WS_PATH  # http -> ws, https -> wss
        self.compress = compress
        self.timeout_s = timeout_s
        # a test's in-process httpx transport has no sockets for a WebSocket: POSTs
        self.ws_mode = "http" if transport is not None and ws == "auto" else ws
        self._ws = None
        self._ws_off_until = 0.0  # monotonic time before which "auto" POSTs
        self._headers = {"Authorization": f"Bearer {token}", "User-Agent": "ecoleaf-feeder"}
        self._http = httpx.Client(
            headers=self._headers,
            timeout=httpx.Timeout(timeout_s, connect=min(5.0, timeout_s)),
            transport=transport,
        )

    @property
    def over_websocket(self) -> bool:
        """Whether the next batch goes over the WebSocket."""
        return self.ws_mode == "ws" or (self.ws_mode == "auto" and time.monotonic() >= self._ws_off_until)

    def close(self) -> None:
        self._close_ws()
        self._http.close()

    def _close_ws(self) -> None:
        if self._ws is not None:
            ws, self._ws = self._ws, None
            with contextlib.suppress(Exception):  # a socket that is already gone
                ws.close()

    def post(self, header: dict, lines: list[str]) -> Verdict:
        """Send one batch (the session ``header`` and the samples' NDJSON ``lines``): the server's verdict."""
        body = ("\n".join([json.dumps(header, separators=(",", ":")), *lines]) + "\n").encode()
        if self.compress:
            body = gzip.compress(body, compresslevel=5)
        if self.over_websocket:
            verdict = self._send_ws(body)
            if verdict is not None:
                return verdict
        return self._post_http(body)

    def _post_http(self, body: bytes) -> Verdict:
        headers = {"Content-Type": "application/x-ndjson"}
        if self.compress:
            headers["Content-Encoding"] = "gzip"
        try:
            resp = self._http.post(self.url, content=body, headers=headers)
        except httpx.HTTPError as exc:
            return Verdict("retry", detail=f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__)
        return classify(resp)

    def _send_ws(self, body: bytes) -> Verdict | None:
        """The verdict of ``body`` sent over the WebSocket (opened first if need be); None: POST it instead
        (``auto`` and a server without the WebSocket endpoint)."""
        from websockets.exceptions import InvalidHandshake, InvalidStatus, WebSocketException

        if self._ws is None:
            try:
                self._ws = self._connect()
            except InvalidStatus as exc:
                resp = exc.response
                status = resp.status_code
                if status in NO_WEBSOCKET_STATUSES and self.ws_mode == "auto":
                    self._ws_off_until = time.monotonic() + WS_RETRY_S
                    return None
                try:
                    problem = json.loads(resp.body or b"")
                except ValueError:
                    problem = None
                return classify_status(
                    status, problem, parse_retry_after(resp.headers.get("Retry-After")), resp.reason_phrase
                )
            except InvalidHandshake as exc:  # an answer that is not an HTTP upgrade at all
                if self.ws_mode == "auto":
                    self._ws_off_until = time.monotonic() + WS_RETRY_S
                    return None
                return Verdict("retry", detail=f"WebSocket handshake failed: {type(exc).__name__}: {exc}")
            except (OSError, TimeoutError, WebSocketException) as exc:
                return Verdict(
                    "retry", detail=f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                )
        try:
            self._ws.send(body if self.compress else body.decode())
            answer = self._ws.recv(timeout=self.timeout_s)
        except (OSError, TimeoutError, WebSocketException) as exc:
            self._close_ws()  # a late answer must never be taken for the next batch's
            return Verdict("retry", detail=f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__)
        return self._classify_message(answer)

    def _connect(self):
        from websockets.sync.client import connect

        ws = connect(
            self.ws_url,
            additional_headers={"Authorization": self._headers["Authorization"]},
            user_agent_header=self._headers["User-Agent"],
            compression=None,  # the batch is gzip already
            open_timeout=self.timeout_s,
            close_timeout=1.0,
        )
        # entered as the context websockets >= 17.1 wants (else every use warns that direct use is deprecated);
        # _close_ws closes it
        return ws.__enter__()

    def _classify_message(self, answer: str | bytes) -> Verdict:
        """An answer message: the acknowledgement, or a problem (its ``status``; ``retry_after_s`` as a POST's
        ``Retry-After``). After a 401 the server closes the socket: the next batch opens a new one."""
        try:
            body = json.loads(answer)
        except (ValueError, UnicodeDecodeError):
            body = None
        if isinstance(body, dict) and "acked" in body:
            return classify_status(200, body, None, "OK")
        if isinstance(body, dict) and isinstance(body.get("status"), int):
            status = body["status"]
            if status == 401:
                self._close_ws()
            retry = body.get("retry_after_s")
            retry_after = float(retry) if isinstance(retry, int | float) and math.isfinite(retry) else None
            return classify_status(status, body, None if retry_after is None else max(0.0, retry_after), "")
        self._close_ws()
        return Verdict("retry", 200, detail="unreadable WebSocket answer")


def classify(resp: httpx.Response) -> Verdict:
    """The verdict of one answer (table in the module docstring)."""
    try:
        body = resp.json()
    except (ValueError, UnicodeDecodeError):
        body = None
    return classify_status(
        resp.status_code, body, parse_retry_after(resp.headers.get("Retry-After")), resp.reason_phrase
    )


def classify_status(status: int, body: object, retry_after: float | None, reason: str) -> Verdict:
    """The verdict of an answer with ``status``, its parsed JSON ``body`` (None when it was none) and its
    ``Retry-After`` [s] (table in the module docstring)."""
    problem = body if isinstance(body, dict) and status >= 400 else None
    detail = (problem or {}).get("detail") or (problem or {}).get("title") or reason
    if 200 <= status < 300:
        try:
            acked = parse_acked(body)
        except ValueError as exc:
            return Verdict(
                "retry", status, retry_after_s=retry_after, detail=f"unreadable acknowledgement: {exc}"
            )
        return Verdict("acked", status, acked=acked, retry_after_s=retry_after)
    if status in RETRY_STATUSES or status >= 500:
        return Verdict(
            "retry", status, retry_after_s=retry_after, problem=problem, detail=f"{status} {detail}"
        )
    if status in (401, 403):
        return Verdict(
            "auth", status, retry_after_s=retry_after, problem=problem, detail=f"{status} {detail}"
        )
    if status == 404:
        return Verdict("missing", status, retry_after_s=retry_after, problem=problem, detail=f"404 {detail}")
    if status == 413:
        return Verdict("too_large", status, problem=problem, detail=f"413 {detail}")
    if 400 <= status < 500:
        return Verdict("refused", status, problem=problem, detail=f"{status} {detail}")
    return Verdict("retry", status, retry_after_s=retry_after, detail=f"unexpected status {status}")
