"""Car-following (ACC) calibrations per trip window and the per-fleet eco library they feed."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, Float, ForeignKey, Index, String, Text, text
from sqlalchemy.orm import Mapped, mapped_column

from app.models.base import Base, CreatedMixin, UtcDateTime


class AccCalibration(CreatedMixin, Base):
    __tablename__ = "acc_calibrations"

    id: Mapped[int] = mapped_column(primary_key=True)
    trip_id: Mapped[int] = mapped_column(ForeignKey("trips.id", ondelete="CASCADE"), index=True)
    minute_index: Mapped[int | None]
    window_start_s: Mapped[float] = mapped_column(Float)
    window_s: Mapped[float] = mapped_column(Float)
    beta: Mapped[list[float] | None] = mapped_column(JSON)
    time_gap_s: Mapped[float | None] = mapped_column(Float)
    standstill_gap_m: Mapped[float | None] = mapped_column(Float)
    rmse_m: Mapped[float | None] = mapped_column(Float)
    refused: Mapped[str | None] = mapped_column(Text)
    #: fitted but not trusted (not physical, unstable, oscillating, not identified, implausible), the reason in
    #: words; kept for the researcher, left out of the driver's summary and the eco library. None = trusted
    flag: Mapped[str | None] = mapped_column(Text)


class EcoLibraryEntry(CreatedMixin, Base):
    __tablename__ = "eco_library_entries"
    __table_args__ = (
        Index("ix_eco_library_entries_lookup", "fleet_id", "vehicle_class", "speed_band"),
        # the rows in use, with what a scoring job's check of its kept library reads (migration 0012)
        Index(
            "ix_eco_library_entries_in_use",
            "fleet_id",
            "vehicle_class",
            "id",
            "source_trip_id",
            "retired_at",  # NULL in every row, but the statements name it: SQLite covers only what it holds
            sqlite_where=text("retired_at IS NULL"),
            postgresql_where=text("retired_at IS NULL"),
        ),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    fleet_id: Mapped[int] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"))
    vehicle_class: Mapped[str] = mapped_column(String(100))
    speed_band: Mapped[str] = mapped_column(String(40))
    beta: Mapped[list[float]] = mapped_column(JSON)
    source_trip_id: Mapped[int | None] = mapped_column(ForeignKey("trips.id", ondelete="SET NULL"))
    source_minute: Mapped[int | None]
    ratio: Mapped[float] = mapped_column(Float)
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    #: a retired entry keeps its provenance but is no longer chosen; None = in use
    retired_at: Mapped[datetime | None] = mapped_column(UtcDateTime())
