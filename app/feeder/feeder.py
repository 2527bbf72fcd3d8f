"""The feeder: a source's samples into the spool, the spool's batches to the server.

Three threads: the source (a replayed log or a live bus, :mod:`app.feeder.sources`) commits samples to the
spool; the sender takes the oldest queued samples of one session, at most ``max_batch``, when a full batch
is waiting or ``batch_s`` has passed since the last batch, sends them (a POST, or a message of the WebSocket
with ``stream_transport`` ``ws`` / ``auto``: the same body, the same answers, the same verdicts) and deletes
what the server acknowledged; the caller's thread reports progress. Sending, by verdict (:mod:`app.feeder.client`):

- acknowledged: those sequence numbers are deleted; what the server did not acknowledge stays queued and is
  sent again (oldest first). A 2xx that acknowledges none of the batch counts as a failure;
- a failure (network, 408/425/429/5xx): the same samples are sent again after ``Retry-After`` when the
  answer has one (never sooner; up to 10 % later, so that many feeders do not come back together), else
  after an exponential backoff with jitter, ``uniform(d/2, d)`` with d = min(``max_backoff_s``,
  ``base_backoff_s`` · 2^(k−1)) for the k-th failure in a row; 401/403/404 wait the longest backoff (a token
  or a server may be replaced while the feeder keeps spooling);
- refused (any other 4xx: the server stores nothing of a refused batch): the batch is split in halves, each
  sent alone, until the refused samples are single; a single refused sample is moved to the spool's
  quarantine table with the answer's status and problem body, and a problem line says so. k bad samples in
  a batch of n cost about 2·k·log2(n) extra requests, and the good ones are still stored;
- 413: the batch size is halved (a single sample still too large is quarantined).

Progress: every ``progress_s`` a line on stderr for people (overwritten in place on a terminal), or with
``json_lines`` one JSON object per line on stdout: ``decoded`` (samples committed by this run), ``sent``
(samples POSTed, resends included), ``acked``, ``queued`` (in the spool now), ``quarantined``, ``lag_s``
(how long the oldest queued sample has waited, 0 when none), ``rate_sps`` (acknowledged samples per second
since the last line) and ``server`` (``ok`` or the last failure and when the next try is).
"""

from __future__ import annotations

import json
import os
import random
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from app.feeder.client import StreamClient
from app.feeder.decoding import FrameDecoder
from app.feeder.sources import SourceContext
from app.feeder.spool import Spool, SpoolLocked


def _software() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"ecoleaf {version('ecoleaf')}"
    except PackageNotFoundError:
        return "ecoleaf"


@dataclass
class FeedOptions:
    server: str
    token: str
    state_dir: Path
    batch_s: float = 1.0
    max_batch: int = 2000
    compress: bool = True
    http_timeout_s: float = 15.0
    base_backoff_s: float = 0.5
    max_backoff_s: float = 60.0
    progress_s: float | None = None  # default: 0.5 s on a terminal, 10 s otherwise
    drain_timeout_s: float | None = None  # a finished log: give up waiting for acknowledgements after this
    restart_log: bool = False
    #: ``http`` (a POST per batch), ``ws`` (one WebSocket, a message per batch) or ``auto`` (the WebSocket, POSTs
    #: to a server without it): :class:`app.feeder.client.StreamClient`; ``ECOLEAF_FEED_TRANSPORT`` sets the default
    stream_transport: str = field(default_factory=lambda: os.environ.get("ECOLEAF_FEED_TRANSPORT", "auto"))
    dbc: str | None = None
    dbc_map: dict[str, str] = field(default_factory=dict)


class Reporter:
    """Problem and progress lines: text on ``err`` for people, or JSON lines on ``out``."""

    def __init__(self, *, json_lines: bool = False, out: TextIO | None = None, err: TextIO | None = None):
        self.json_lines = json_lines
        self.out = out or sys.stdout
        self.err = err or sys.stderr
        self.tty = not json_lines and self.err.isatty()
        self._open_line = False
        self._lock = threading.Lock()

    def _emit(self, obj: dict) -> None:
        self.out.write(json.dumps(obj, separators=(",", ":")) + "\n")
        self.out.flush()

    def problem(self, text: str) -> None:
        with self._lock:
            if self.json_lines:
                self._emit({"event": "problem", "t": round(time.time(), 3), "message": text})
                return
            if self._open_line:
                self.err.write("\n")
                self._open_line = False
            self.err.write(f"feed: ! {text}\n")
            self.err.flush()

    def progress(self, status: dict, *, final: bool = False) -> None:
        with self._lock:
            if self.json_lines:
                self._emit({"event": "done" if final else "progress", **status})
                return
            line = (
                f"feed: decoded {status['decoded']} | sent {status['sent']} acked {status['acked']} "
                f"queued {status['queued']} quarantined {status['quarantined']} | lag {status['lag_s']:.1f} s | "
                f"{status['rate_sps']:.0f}/s | server {status['server']}"
            )
            if self.tty and not final:
                self.err.write("\r\x1b[2K" + line)
                self._open_line = True
            else:
                self.err.write(("\r\x1b[2K" if self._open_line else "") + line + "\n")
                self._open_line = False
            self.err.flush()


class Feeder:
    """Feeds one source to one server through the spool of ``options.state_dir``."""

    def __init__(
        self, options: FeedOptions, source, reporter: Reporter | None = None, *, rng=None, transport=None
    ):
        self.options = options
        self.source = source
        self.reporter = reporter or Reporter()
        self.rng = rng or random.Random()
        self.transport = transport
        self.decoded = self.sent = self.acked = self.quarantined = 0
        self.server_state = "not contacted yet"
        self.source_error: str | None = None
        self._stop = threading.Event()
        self._source_stop = threading.Event()
        self._source_done = threading.Event()
        self._new = threading.Event()
        self._max_sent = 0
        self.spool: Spool | None = None
        self.session = None

    # ------------------------------------------------------------------------------------------ control
    def stop(self) -> None:
        """Stop reading and sending (what is queued stays in the spool for the next run)."""
        self._source_stop.set()
        self._stop.set()
        self._new.set()

    def run(self) -> int:
        """Feed until the source ends and the spool is empty (a log), or until :meth:`stop` (a live bus).

        Returns 0 when done or stopped, 1 when the source failed, 2 when the state folder is in use, 3 when
        ``drain_timeout_s`` passed with samples still queued.
        """
        opts = self.options
        try:
            self.spool = Spool(opts.state_dir)
        except SpoolLocked as exc:
            self.reporter.problem(str(exc))
            return 2
        try:
            return self._run()
        finally:
            self.spool.close()

    def _run(self) -> int:
        opts, spool = self.options, self.spool
        key = self.source.source_key
        if opts.restart_log and key is not None:
            spool.forget_source(key)
        self.session = spool.open_session({"source": self.source.description, "software": _software()}, key)
        decoder = FrameDecoder(opts.dbc, opts.dbc_map or None, on_problem=self.reporter.problem)
        ctx = SourceContext(self._source_stop, decoder, self._emit, self.reporter.problem, self._meta)
        source_thread = threading.Thread(
            target=self._run_source, args=(ctx,), name="feeder-source", daemon=True
        )
        sender = threading.Thread(target=self._send_loop, name="feeder-sender", daemon=True)
        self._t0 = self._t_rate = time.monotonic()
        self._acked_rate = 0
        source_thread.start()
        sender.start()
        interval = opts.progress_s or (0.5 if self.reporter.tty else 10.0)
        deadline = None
        code = 0
        while sender.is_alive():
            sender.join(interval)
            if not sender.is_alive():
                break
            self.reporter.progress(self.status())
            if self._source_done.is_set() and opts.drain_timeout_s is not None:
                deadline = deadline or time.monotonic() + opts.drain_timeout_s
                if time.monotonic() > deadline:
                    self.reporter.problem(
                        f"{self.spool.stats()['queued']} samples still unacknowledged after "
                        f"{opts.drain_timeout_s:g} s; they stay in the spool for the next run"
                    )
                    code = 3
                    self.stop()
        self._source_stop.set()
        source_thread.join(10.0)
        self.reporter.progress(self.status(), final=True)
        if self.source_error is not None:
            return 1
        return code

    # ------------------------------------------------------------------------------------------ source side
    def _run_source(self, ctx: SourceContext) -> None:
        try:
            self.source.run(ctx, self.session.state)
        except Exception as exc:  # noqa: BLE001 - any reader or driver error: said, then the queue is sent
            self.source_error = f"{type(exc).__name__}: {exc}"
            self.reporter.problem(f"{self.source.description} stopped: {self.source_error}")
        finally:
            self._source_done.set()
            self._new.set()

    def _emit(self, samples, state) -> None:
        if not samples and state is None:
            return
        self.spool.append(self.session.id, samples, state)
        self.decoded += len(samples)
        if samples:
            self._new.set()

    def _meta(self, **fields) -> None:
        self.spool.update_header(self.session.id, **fields)

    # ------------------------------------------------------------------------------------------ sender
    def status(self) -> dict:
        st = self.spool.stats()
        now = time.monotonic()
        rate = (self.acked - self._acked_rate) / max(1e-9, now - self._t_rate)
        self._acked_rate, self._t_rate = self.acked, now
        oldest = st["oldest_queued_at"]
        return {
            "decoded": self.decoded,
            "sent": self.sent,
            "acked": self.acked,
            "queued": st["queued"],
            "quarantined": st["quarantined"],
            "lag_s": 0.0 if oldest is None else max(0.0, time.time() - oldest),
            "rate_sps": rate,
            "server": self.server_state,
        }

    def _backoff_s(self, failures: int) -> float:
        d = min(self.options.max_backoff_s, self.options.base_backoff_s * 2.0 ** (failures - 1))
        return self.rng.uniform(d / 2, d)

    def _send_loop(self) -> None:
        opts, spool = self.options, self.spool
        client = StreamClient(
            opts.server,
            opts.token,
            compress=opts.compress,
            timeout_s=opts.http_timeout_s,
            transport=self.transport,
            ws=opts.stream_transport,
        )
        suspects: list[tuple[int, int]] = []  # seq ranges of refused batches, being split
        max_batch = opts.max_batch
        failures = 0
        last_send = 0.0
        told = None
        try:
            while not self._stop.is_set():
                span = None
                if suspects:
                    span = suspects.pop()
                    batch = spool.next_batch(max_batch, *span)
                    if batch is None:
                        continue
                    if batch.last < span[1]:
                        suspects.append((batch.last + 1, span[1]))
                        span = (span[0], batch.last)
                else:
                    queued = spool.queued_at_least(max_batch)
                    done = self._source_done.is_set()
                    if queued == 0:
                        if done:
                            return
                        self._new.wait(0.5)
                        self._new.clear()
                        continue
                    wait = opts.batch_s - (time.monotonic() - last_send)
                    if queued < max_batch and not done and wait > 0:
                        self._new.wait(min(wait, 0.05))
                        self._new.clear()
                        continue
                    batch = spool.next_batch(max_batch)
                    if batch is None:
                        continue
                last_send = time.monotonic()
                self.sent += len(batch.seqs)
                self._max_sent = max(self._max_sent, batch.last)
                verdict = client.post(batch.header, batch.lines)
                if verdict.kind == "acked":
                    self.acked += spool.ack(verdict.acked, upto=self._max_sent)
                    if any(a <= batch.last and b >= batch.first for a, b in verdict.acked):
                        failures, told = 0, None
                        self.server_state = "ok"
                        continue
                    verdict_text = (
                        f"{verdict.status}, but none of samples {batch.first}..{batch.last} acknowledged"
                    )
                elif verdict.kind in ("refused", "too_large"):
                    if len(batch.seqs) == 1:
                        problem = verdict.problem or {"status": verdict.status, "detail": verdict.detail}
                        self.quarantined += spool.quarantine(batch.seqs, verdict.status, problem)
                        self.reporter.problem(
                            f"sample {batch.first} refused ({verdict.detail}); quarantined in {spool.path}"
                        )
                    elif verdict.kind == "too_large":
                        max_batch = max(1, len(batch.seqs) // 2)
                        self.reporter.problem(
                            f"batch of {len(batch.seqs)} samples too large; now {max_batch}"
                        )
                        if span is not None:
                            suspects.append(span)
                    else:
                        mid = batch.seqs[len(batch.seqs) // 2]
                        suspects += [(mid, batch.last), (batch.first, mid - 1)]
                    continue
                else:
                    verdict_text = verdict.detail
                if span is not None:
                    suspects.append(span)
                failures += 1
                if verdict.retry_after_s is not None:
                    delay = verdict.retry_after_s * self.rng.uniform(1.0, 1.1)
                elif verdict.kind in ("auth", "missing"):
                    delay = opts.max_backoff_s
                else:
                    delay = self._backoff_s(failures)
                self.server_state = f"{verdict_text}; next try in {delay:.1f} s"
                if told != verdict.kind:
                    told = verdict.kind
                    self.reporter.problem(f"{opts.server}: {verdict_text}; retrying with backoff")
                self._stop.wait(delay)
        finally:
            client.close()
