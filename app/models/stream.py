"""Streamed samples (docs/api.md "Streaming") and the outbox of live events (leaves pushed to dashboards).

``stream_samples`` holds every sample a feeder (or the Traccar bridge) sent, once: its primary key is
(vehicle, feeder, seq), so a resend is found and acknowledged again instead of being stored twice. ``trip_id`` is
the live trip the sample was assigned to when it arrived (NULL for samples of an engine that was off with no trip
open). ``live_events`` is written in the same transaction as what it announces (a live minute's leaf, a trip
opened, closed or scored), so an event exists exactly when its change committed; SSE clients read it by id.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, BigInteger, Float, ForeignKey, Index, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from app.models.base import Base, UtcDateTime, utcnow

#: what a live event announces
LIVE_EVENT_KINDS = ("minute", "trip")


class StreamSample(Base):
    __tablename__ = "stream_samples"
    __table_args__ = (Index("ix_stream_samples_trip_id_unix_s", "trip_id", "unix_s"),)

    vehicle_id: Mapped[int] = mapped_column(ForeignKey("vehicles.id", ondelete="CASCADE"), primary_key=True)
    #: the header's ``feeder`` (a UUID the feeder keeps; ``default`` without a header; ``traccar:<uniqueId>``)
    feeder_id: Mapped[str] = mapped_column(String(64), primary_key=True)
    seq: Mapped[int] = mapped_column(BigInteger, primary_key=True)
    #: the header's ``session`` (one recording of the feeder)
    session: Mapped[int] = mapped_column(BigInteger)
    #: when the sample was measured, Unix time [s]
    unix_s: Mapped[float] = mapped_column(Float)
    #: the sample's canonical columns in their SI units ({"speed_mps": 13.9, "rpm": 1726.0}); unknown ones left out
    data: Mapped[dict[str, float]] = mapped_column(JSON)
    trip_id: Mapped[int | None] = mapped_column(ForeignKey("trips.id", ondelete="CASCADE"))


class LiveEvent(Base):
    __tablename__ = "live_events"
    __table_args__ = (Index("ix_live_events_fleet_id_id", "fleet_id", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    fleet_id: Mapped[int] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"))
    vehicle_id: Mapped[int] = mapped_column(ForeignKey("vehicles.id", ondelete="CASCADE"))
    trip_id: Mapped[int] = mapped_column(ForeignKey("trips.id", ondelete="CASCADE"), index=True)
    #: the trip's driver when the event was written (a driver user sees only the events of their trips)
    driver_id: Mapped[int | None] = mapped_column(Integer)
    kind: Mapped[str] = mapped_column(String(16))
    data: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime(), default=utcnow, index=True)
