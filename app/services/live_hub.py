"""Fan-out of live events to the Server-Sent Events clients of one API process.

Every process keeps one :class:`LiveHub`; each SSE client is a :class:`Subscription` (an asyncio queue on the
request's event loop and the :class:`~app.services.live_events.Scope` it may see). The hub learns of new events
in one of two ways, whatever process or worker wrote them:

- ``database`` (default): one thread polls ``live_events`` for ids above its cursor every ``live_poll_s`` while
  the process has subscribers — one query per process and interval, however many clients;
- ``redis``: one thread subscribes to ``ecoleaf:live:*`` and delivers each published event at once; the table is
  still polled every :data:`SAFETY_POLL_S` (and at ``live_poll_s`` while Redis cannot be reached), so an event
  whose publication failed arrives anyway, a little later.

An event is delivered once per subscription (ids already delivered are skipped). A subscriber that does not
keep up (its queue full) is ended; its client reconnects with ``Last-Event-ID`` and reads what it missed from the
table. The hub's threads start with the first subscription.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.services.live_events import CHANNEL_PREFIX, Scope, events_after, latest_event_id

log = logging.getLogger(__name__)

SAFETY_POLL_S = 2.0
QUEUE_SIZE = 1000
#: what a full subscription receives instead of more events: its stream ends (the client reconnects)
OVERFLOW = {"kind": "overflow"}


@dataclass(eq=False)
class Subscription:
    scope: Scope
    loop: asyncio.AbstractEventLoop
    queue: asyncio.Queue = field(default_factory=lambda: asyncio.Queue(QUEUE_SIZE))
    overflowed: bool = False

    def put(self, message: dict[str, Any]) -> None:
        """Called on the subscription's loop."""
        if self.overflowed:
            return
        if self.queue.qsize() >= QUEUE_SIZE - 1:
            self.overflowed = True
            self.queue.put_nowait(OVERFLOW)
            return
        self.queue.put_nowait(message)


class LiveHub:
    """Per-process fan-out of live events (module docstring)."""

    def __init__(self, factory: sessionmaker[Session], settings: Settings) -> None:
        self.factory = factory
        self.backend = settings.live_backend
        self.redis_url = settings.redis_url
        self.poll_s = settings.live_poll_s
        self._subs: set[Subscription] = set()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._cursor: int | None = None
        self._recent: deque[int] = deque(maxlen=20000)
        self._recent_set: set[int] = set()
        self._redis_ok = False

    # ------------------------------------------------------------------------------------------ subscribers
    def subscribe(self, scope: Scope, loop: asyncio.AbstractEventLoop) -> Subscription:
        """A new subscription delivering on ``loop``; every event committed after this returns reaches it (call
        it from a worker thread: it may read the newest event id). Starts the threads on the first call."""
        sub = Subscription(scope, loop)
        with self._lock:
            if self._cursor is None:
                with self.factory() as session:
                    self._cursor = latest_event_id(session)
            self._subs.add(sub)
            if not self._threads:
                self._start()
        self._wake.set()
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            self._subs.discard(sub)

    @property
    def subscribers(self) -> int:
        with self._lock:
            return len(self._subs)

    def deliver(self, message: dict[str, Any]) -> None:
        """Hand ``message`` to every subscription whose scope admits it (once per event id)."""
        event_id = message.get("id")
        with self._lock:
            if event_id in self._recent_set:
                return
            if len(self._recent) == self._recent.maxlen:
                self._recent_set.discard(self._recent[0])
            self._recent.append(event_id)
            self._recent_set.add(event_id)
            targets = [s for s in self._subs if s.scope.admits(message)]
        for sub in targets:
            try:
                sub.loop.call_soon_threadsafe(sub.put, message)
            except RuntimeError:  # the subscriber's loop is closed: it is gone
                self.unsubscribe(sub)

    # ------------------------------------------------------------------------------------------ threads
    def _start(self) -> None:
        poller = threading.Thread(target=self._poll_loop, name="ecoleaf-live-poll", daemon=True)
        self._threads.append(poller)
        if self.backend == "redis":
            listener = threading.Thread(target=self._redis_loop, name="ecoleaf-live-redis", daemon=True)
            self._threads.append(listener)
        for thread in self._threads:
            thread.start()

    def _poll_once(self) -> None:
        with self._lock:
            cursor = self._cursor
        if cursor is None:
            return
        with self.factory() as session:
            messages = events_after(session, cursor)
        for message in messages:
            with self._lock:
                if self._cursor is not None:
                    self._cursor = max(self._cursor, message["id"])
            self.deliver(message)

    def _poll_loop(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                idle = not self._subs
                if idle:
                    self._cursor = (
                        None  # nobody to tell: start again from the newest event when someone comes
                    )
            if idle:
                self._wake.wait(1.0)
                self._wake.clear()
                continue
            try:
                self._poll_once()
            except Exception:
                log.exception("live hub: polling live_events failed")
            interval = SAFETY_POLL_S if self.backend == "redis" and self._redis_ok else self.poll_s
            self._stop.wait(interval)

    def _redis_loop(self) -> None:
        import redis

        backoff = 0.5
        while not self._stop.is_set():
            pubsub = None
            try:
                client = redis.Redis.from_url(self.redis_url, socket_connect_timeout=1.0, socket_timeout=5.0)
                pubsub = client.pubsub(ignore_subscribe_messages=True)
                pubsub.psubscribe(CHANNEL_PREFIX + "*")
                self._redis_ok = True
                backoff = 0.5
                while not self._stop.is_set():
                    item = pubsub.get_message(timeout=1.0)
                    if item is None or item.get("type") != "pmessage":
                        continue
                    try:
                        message = json.loads(item["data"])
                    except (TypeError, ValueError):
                        continue
                    self.deliver(message)
            except (redis.RedisError, OSError) as exc:
                if self._redis_ok:
                    log.warning(
                        "live hub: Redis unreachable (%s: %s); polling the database", type(exc).__name__, exc
                    )
                self._redis_ok = False
                self._stop.wait(backoff)
                backoff = min(backoff * 2, 10.0)
            finally:
                if pubsub is not None:
                    try:
                        pubsub.close()
                    except (redis.RedisError, OSError):
                        pass

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        for thread in self._threads:
            thread.join(timeout=5)
        self._threads.clear()
