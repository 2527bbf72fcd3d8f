"""Per-vehicle calibrations (immutable versions, one active per vehicle), their trips' additive statistics and
the calibration jobs' subjects (app/services/vehicle_calibration.py)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    Float,
    ForeignKey,
    Index,
    String,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import Mapped, mapped_column

from app.models.base import Base, CreatedMixin, TimestampMixin

CALIBRATION_STATUSES = ("calibrated", "provisional")


class VehicleCalibrationVersion(CreatedMixin, Base):
    """One calibration of a vehicle (``app.engine.calibration.VehicleCalibration.to_dict()`` in ``document``).

    ``version`` counts per vehicle from 1; ``active`` marks the one scoring uses (at most one per vehicle: a
    partial unique index). Never changed after it is written, except ``active``.
    """

    __tablename__ = "vehicle_calibrations"
    __table_args__ = (
        UniqueConstraint("vehicle_id", "version"),
        CheckConstraint("status IN ('calibrated', 'provisional')", name="status"),
        CheckConstraint("fuel_type IN ('diesel', 'petrol')", name="fuel_type"),
        Index(
            "ix_vehicle_calibrations_one_active",
            "vehicle_id",
            unique=True,
            sqlite_where=text("active"),
            postgresql_where=text("active"),
        ),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    vehicle_id: Mapped[int] = mapped_column(ForeignKey("vehicles.id", ondelete="CASCADE"))
    version: Mapped[int]
    status: Mapped[str] = mapped_column(String(16))
    fuel_type: Mapped[str] = mapped_column(String(16))
    active: Mapped[bool] = mapped_column(Boolean, default=False)
    #: the engine's own label of the statistics ("<n_trips>-<hash>")
    engine_version: Mapped[str] = mapped_column(String(40))
    #: the basis the trips' statistics were computed on (base profile + regressor constants, a hash)
    basis: Mapped[str] = mapped_column(String(32))
    document: Mapped[dict[str, Any]] = mapped_column(JSON)
    trip_ids: Mapped[list[int]] = mapped_column(JSON, default=list)
    replay_error: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    n_minutes: Mapped[float] = mapped_column(Float)
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"))


class VehicleTripCalibrationStats(TimestampMixin, Base):
    """One trip's additive calibration statistics (``VehicleStats.to_dict()``) on one basis."""

    __tablename__ = "vehicle_trip_calibration_stats"
    __table_args__ = (UniqueConstraint("vehicle_id", "trip_id", "basis"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    vehicle_id: Mapped[int] = mapped_column(ForeignKey("vehicles.id", ondelete="CASCADE"))
    trip_id: Mapped[int] = mapped_column(ForeignKey("trips.id", ondelete="CASCADE"), index=True)
    basis: Mapped[str] = mapped_column(String(32))
    #: None when the trip gave no usable rows (its reason in ``error``): not tried again on this basis
    stats: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    n_rows: Mapped[int] = mapped_column(default=0)
    error: Mapped[str | None] = mapped_column(String(500))


class VehicleCalibrationJob(CreatedMixin, Base):
    """What a ``calibrate_vehicle`` job calibrates: the vehicle, whether to re-score after, why it was queued."""

    __tablename__ = "vehicle_calibration_jobs"

    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    vehicle_id: Mapped[int] = mapped_column(ForeignKey("vehicles.id", ondelete="CASCADE"), index=True)
    rescore: Mapped[bool] = mapped_column(Boolean, default=False)
    #: "request" (the API) or "trip:<id>" (enough new data after that trip was scored)
    reason: Mapped[str] = mapped_column(String(40))
    calibration_id: Mapped[int | None] = mapped_column(
        ForeignKey("vehicle_calibrations.id", ondelete="SET NULL")
    )
