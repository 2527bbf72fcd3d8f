"""The outbox of live events: what a dashboard watching a vehicle or a fleet is told, as it happens.

An event is a ``live_events`` row written in the transaction of the change it announces (a live minute's leaf:
``minute``; a live trip opened, closed, scored or failed: ``trip``), so it exists exactly when that change
committed, and its id orders the events of the whole database. Every API process fans the new rows out to its
Server-Sent Events clients (:mod:`app.services.live_hub`): by polling the table, or — ``ECOLEAF_LIVE_BACKEND=redis``
— from Redis pub/sub, where :func:`add_event` publishes each event on ``ecoleaf:live:<fleet_id>`` once it
committed (the table still backs it: a client that reconnects, or a process that missed a message, reads the
rows it has not seen).

Who sees an event (:class:`Scope`): users of the fleet; a driver user only the events of their own trips; a
vehicle token only its own vehicle's.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta
from functools import lru_cache
from typing import Any

from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from app.config import Settings
from app.db import after_commit
from app.models import LiveEvent, Trip, utcnow
from app.serialize import json_safe
from app.services.auth import Principal

log = logging.getLogger(__name__)

CHANNEL_PREFIX = "ecoleaf:live:"

Publish = Callable[[dict[str, Any]], None]


def channel(fleet_id: int) -> str:
    """The Redis pub/sub channel of a fleet's events."""
    return f"{CHANNEL_PREFIX}{fleet_id}"


def live_message(
    event_id: int,
    kind: str,
    fleet_id: int,
    vehicle_id: int,
    trip_id: int,
    driver_id: int | None,
    created_at: datetime,
    data: dict[str, Any],
) -> dict[str, Any]:
    """An event as sent to clients: its id, kind, who and when, and its data."""
    return {
        "id": event_id,
        "kind": kind,
        "fleet_id": fleet_id,
        "vehicle_id": vehicle_id,
        "trip_id": trip_id,
        "driver_id": driver_id,
        "created_at": created_at.isoformat().replace("+00:00", "Z"),
        **data,
    }


def event_message(row: LiveEvent) -> dict[str, Any]:
    """The event row ``row`` as sent to clients (:func:`live_message`)."""
    return live_message(
        row.id, row.kind, row.fleet_id, row.vehicle_id, row.trip_id, row.driver_id, row.created_at, row.data
    )


def add_event(
    session: Session, trip: Trip, kind: str, data: dict[str, Any], publish: Publish | None = None
) -> LiveEvent:
    """Write an event about ``trip`` in the caller's transaction (flushed); ``publish(message)`` runs once it
    committed (Redis; None: the hubs poll the table)."""
    row = LiveEvent(
        fleet_id=trip.fleet_id,
        vehicle_id=trip.vehicle_id,
        trip_id=trip.id,
        driver_id=trip.driver_id,
        kind=kind,
        data=json_safe(data),
        created_at=utcnow(),
    )
    session.add(row)
    session.flush()
    if publish is not None:
        message = event_message(row)
        after_commit(session, lambda: publish(message))
    return row


@dataclass(frozen=True)
class Scope:
    """Which events a subscriber receives: a fleet's, optionally one vehicle's, and a principal's limits."""

    fleet_id: int
    vehicle_id: int | None = None
    driver_id: int | None = None  # a driver user: only the events of their trips

    @classmethod
    def of(cls, principal: Principal, vehicle_id: int | None = None) -> Scope:
        """The scope ``principal`` may watch (a vehicle token is held to its own vehicle)."""
        if principal.is_vehicle:
            vehicle_id = principal.vehicle_id
        driver_id = principal.driver_id if principal.has_role("driver") else None
        if principal.has_role("driver") and driver_id is None:
            driver_id = -1  # a driver user without a driver record sees nothing
        return cls(principal.fleet_id, vehicle_id, driver_id)

    def admits(self, message: dict[str, Any]) -> bool:
        if message.get("fleet_id") != self.fleet_id:
            return False
        if self.vehicle_id is not None and message.get("vehicle_id") != self.vehicle_id:
            return False
        return self.driver_id is None or message.get("driver_id") == self.driver_id

    def where(self, query):
        query = query.where(LiveEvent.fleet_id == self.fleet_id)
        if self.vehicle_id is not None:
            query = query.where(LiveEvent.vehicle_id == self.vehicle_id)
        if self.driver_id is not None:
            query = query.where(LiveEvent.driver_id == self.driver_id)
        return query


def events_after(session: Session, after_id: int, scope: Scope | None = None, limit: int = 500) -> list[dict]:
    """Events with an id above ``after_id`` (of ``scope``, or all), oldest first, as messages."""
    query = select(LiveEvent).where(LiveEvent.id > after_id)
    if scope is not None:
        query = scope.where(query)
    return [event_message(r) for r in session.scalars(query.order_by(LiveEvent.id).limit(limit))]


def latest_event_id(session: Session) -> int:
    return int(session.scalar(select(func.max(LiveEvent.id))) or 0)


def current_state(session: Session, scope: Scope) -> list[dict]:
    """What a new subscriber is shown first: the latest event of each kind (the last live leaf, the last trip
    change) of each vehicle in scope, oldest first."""
    latest = scope.where(select(func.max(LiveEvent.id)))
    ids = session.scalars(latest.group_by(LiveEvent.vehicle_id, LiveEvent.kind)).all()
    if not ids:
        return []
    rows = session.scalars(select(LiveEvent).where(LiveEvent.id.in_(ids)).order_by(LiveEvent.id)).all()
    return [event_message(r) for r in rows]


def prune_events(session: Session, older_than_s: float, now: datetime | None = None) -> int:
    """Delete events older than ``older_than_s`` [s]; returns how many."""
    if not (math.isfinite(older_than_s) and older_than_s > 0):
        raise ValueError(f"older_than_s must be a finite number > 0, got {older_than_s!r}")
    cutoff = (now or utcnow()) - timedelta(seconds=older_than_s)
    return session.execute(delete(LiveEvent).where(LiveEvent.created_at < cutoff)).rowcount or 0


@lru_cache(maxsize=4)
def redis_client(url: str):
    import redis
    from redis.backoff import NoBackoff
    from redis.retry import Retry

    return redis.Redis.from_url(
        url, socket_connect_timeout=0.5, socket_timeout=0.5, retry=Retry(NoBackoff(), 0)
    )


def redis_publisher(url: str) -> Publish:
    """Publish a message on its fleet's channel at the Redis server ``url``; an unreachable Redis is logged and
    skipped (the subscribers' hubs read the event from the table instead)."""

    def publish(message: dict[str, Any]) -> None:
        import redis

        try:
            redis_client(url).publish(channel(int(message["fleet_id"])), json.dumps(message))
        except (redis.RedisError, OSError) as exc:
            log.warning(
                "live event %s not published to Redis (%s: %s)", message["id"], type(exc).__name__, exc
            )

    return publish


def publisher_for(settings: Settings) -> Publish | None:
    """The publisher ``settings.live_backend`` asks for (None: the database is polled)."""
    return redis_publisher(settings.redis_url) if settings.live_backend == "redis" else None
