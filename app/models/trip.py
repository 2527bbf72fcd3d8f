"""Trips (one uploaded trace each) and their per-minute scores."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    Float,
    ForeignKey,
    Index,
    String,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import Mapped, mapped_column

from app.models.base import Base, CreatedMixin, TimestampMixin, UtcDateTime

TRIP_STATUSES = ("queued", "processing", "scored", "failed", "rejected")
LEAVES = ("green", "yellow", "red", "unscored")


class Trip(TimestampMixin, Base):
    __tablename__ = "trips"
    __table_args__ = (
        CheckConstraint("status IN ('queued', 'processing', 'scored', 'failed', 'rejected')", name="status"),
        UniqueConstraint("vehicle_id", "idempotency_key"),
        UniqueConstraint("vehicle_id", "blob_sha256"),
        # the fleet reads from the index alone (the overview's totals, the worst minutes' trips): migration 0011
        Index(
            "ix_trips_fleet_id_started_at_totals",
            "fleet_id",
            "started_at",
            "created_at",
            "driver_id",
            "vehicle_id",
            "minutes_green",
            "minutes_yellow",
            "minutes_red",
            "minutes_unscored",
            "scored_fuel_l",
            "scored_eco_l",
            "saved_l",
            "scored_distance_km",
            "max_excess_l",
            "id",
        ),
        Index(
            "ix_trips_fleet_id_max_excess_l",
            "fleet_id",
            "max_excess_l",
            "started_at",
            "created_at",
            "driver_id",
            "vehicle_id",
            "id",
        ),
        Index("ix_trips_vehicle_id_feeder_id_feeder_session", "vehicle_id", "feeder_id", "feeder_session"),
        Index("ix_trips_live_last_sample_at", "live", "last_sample_at"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    fleet_id: Mapped[int] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"))
    vehicle_id: Mapped[int] = mapped_column(ForeignKey("vehicles.id", ondelete="CASCADE"), index=True)
    driver_id: Mapped[int | None] = mapped_column(ForeignKey("drivers.id", ondelete="SET NULL"), index=True)
    status: Mapped[str] = mapped_column(String(16), default="queued")
    source_format: Mapped[str] = mapped_column(String(40))
    filename: Mapped[str] = mapped_column(String(255))
    blob_sha256: Mapped[str] = mapped_column(String(64), index=True)
    #: SHA-256 of the stored canonical trace ``traces/<id>.parquet``, written with it and checked when it is read;
    #: None: not written yet (a live trip) or written before migration 0009 (then not checked)
    trace_sha256: Mapped[str | None] = mapped_column(String(64))
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    idempotency_key: Mapped[str | None] = mapped_column(String(255))
    started_at: Mapped[datetime | None] = mapped_column(UtcDateTime())
    duration_s: Mapped[float] = mapped_column(Float)
    distance_km: Mapped[float | None] = mapped_column(Float)
    fuel_l: Mapped[float | None] = mapped_column(Float)
    signals: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    problems: Mapped[list[str]] = mapped_column(JSON, default=list)
    #: stretches of continuous recording: [{t_start_s, t_end_s, distance_km, fuel_l}] (ingest.trace.Segment)
    segments: Mapped[list[dict[str, Any]]] = mapped_column(JSON, default=list, server_default=text("'[]'"))
    #: where the fuel figure comes from: obd_rate | injection | maf | speed_density | none (ingest.FUEL_SOURCES)
    fuel_source: Mapped[str | None] = mapped_column(String(20))
    #: where the road grade comes from: logged | altitude | none (ingest.grade.GRADE_SOURCES); None: stored before
    #: migration 0013
    grade_source: Mapped[str | None] = mapped_column(String(20))
    error: Mapped[str | None] = mapped_column(Text)
    # totals of the scored minutes, written with them by the scoring job (fleet reads aggregate these rows)
    minutes_green: Mapped[int] = mapped_column(default=0, server_default="0")
    minutes_yellow: Mapped[int] = mapped_column(default=0, server_default="0")
    minutes_red: Mapped[int] = mapped_column(default=0, server_default="0")
    minutes_unscored: Mapped[int] = mapped_column(default=0, server_default="0")
    scored_fuel_l: Mapped[float | None] = mapped_column(Float)  # Σ observed litres of the scored minutes
    scored_eco_l: Mapped[float | None] = mapped_column(Float)  # Σ eco-driver litres of the scored minutes
    saved_l: Mapped[float | None] = mapped_column(Float)  # Σ max(observed - eco, 0) over the scored minutes
    scored_distance_km: Mapped[float | None] = mapped_column(Float)  # distance of the scored minutes
    # the most litres one scored minute used above the eco-driver (None: no such minute); the worst-minutes list
    # reads the trips with the largest first (app/services/minute_reports.py)
    max_excess_l: Mapped[float | None] = mapped_column(Float)
    #: data-quality grade A-D and its reasons and per-signal figures (app.engine.quality)
    quality_grade: Mapped[str | None] = mapped_column(String(1))
    quality: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    # a streamed trip (app/services/stream.py): the feeder and recording it comes from, whether it is still live
    # (samples arriving, minutes scored as they close), the distinct samples stored, and what the live rules read
    live: Mapped[bool] = mapped_column(Boolean, default=False, server_default=text("false"))
    feeder_id: Mapped[str | None] = mapped_column(String(64))
    feeder_session: Mapped[int | None] = mapped_column(BigInteger)
    samples_received: Mapped[int] = mapped_column(BigInteger, default=0, server_default="0")
    #: server time of the last new sample (the idle timeout)
    last_sample_at: Mapped[datetime | None] = mapped_column(UtcDateTime())
    #: the latest sample time stamp, and the start of the trailing run of rpm 0 at standstill [Unix s]
    last_sample_unix_s: Mapped[float | None] = mapped_column(Float)
    engine_off_since_unix_s: Mapped[float | None] = mapped_column(Float)


class MinuteScore(CreatedMixin, Base):
    __tablename__ = "minute_scores"
    __table_args__ = (
        UniqueConstraint("trip_id", "minute_index"),
        CheckConstraint("leaf IN ('green', 'yellow', 'red', 'unscored')", name="leaf"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    trip_id: Mapped[int] = mapped_column(ForeignKey("trips.id", ondelete="CASCADE"))
    minute_index: Mapped[int]
    t_start_s: Mapped[float] = mapped_column(Float)
    observed_l: Mapped[float | None] = mapped_column(Float)
    eco_l: Mapped[float | None] = mapped_column(Float)
    model_ratio: Mapped[float | None] = mapped_column(Float)
    ratio: Mapped[float | None] = mapped_column(Float)
    leaf: Mapped[str] = mapped_column(String(16))
    reason: Mapped[str | None] = mapped_column(Text)
    explanation: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    fuel_source: Mapped[str | None] = mapped_column(String(20))
    #: the vehicle calibration version it was scored with (vehicle_calibrations.version); None: none stored
    calibration_version: Mapped[int | None]
    #: scored with a calibration from too little data (the trip's own, or a provisional vehicle version)
    provisional: Mapped[bool] = mapped_column(Boolean, default=False, server_default=text("false"))
