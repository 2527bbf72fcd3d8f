"""Trip request and response models."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

TripStatus = Literal["queued", "processing", "scored", "failed", "rejected"]


class TripCreated(BaseModel):
    """Answer to an accepted upload (202 new, 200 when the same bytes or key were already accepted)."""

    id: int = Field(description="Trip id; GET /api/v1/trips/{id} follows its progress.")
    status: TripStatus = Field(description="queued right after upload; processing, scored or failed later.")


class SignalStats(BaseModel):
    n: int = Field(description="Number of source samples of the signal.")
    rate_hz: float = Field(description="Median source sampling rate [Hz].")
    min: float = Field(description="Smallest source value, in the canonical column's unit.")
    max: float = Field(description="Largest source value, in the canonical column's unit.")


class TripRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int = Field(description="Trip id.")
    fleet_id: int = Field(description="Owning fleet.")
    vehicle_id: int = Field(description="Vehicle that recorded the trip.")
    driver_id: int | None = Field(description="Driver of the trip, when known.")
    status: TripStatus = Field(description="queued → processing → scored | failed.")
    source_format: str = Field(description="Format the reader recognised, e.g. carscanner, candump, csv.")
    filename: str = Field(description="File name as uploaded.")
    blob_sha256: str = Field(description="SHA-256 of the stored raw bytes (after transport decompression).")
    size_bytes: int = Field(description="Size of the stored raw bytes [bytes].")
    idempotency_key: str | None = Field(description="The Idempotency-Key header of the upload, if any.")
    started_at: datetime | None = Field(description="Trip start (UTC), from the upload field or the file.")
    duration_s: float = Field(description="Duration of the canonical trace [s].")
    distance_km: float | None = Field(description="Distance, integral of speed [km].")
    fuel_l: float | None = Field(
        description="Fuel used, integral of the fuel rate [l]; null without a fuel signal."
    )
    signals: dict[str, SignalStats] = Field(description="Canonical signals found, with source statistics.")
    problems: list[str] = Field(
        description="Repairs and gaps the reader reported (the file was still accepted)."
    )
    error: str | None = Field(description="Why scoring failed, when status is failed.")
    created_at: datetime = Field(description="When the upload was accepted (UTC).")
    updated_at: datetime = Field(description="Last status change (UTC).")


class TripList(BaseModel):
    items: list[TripRead] = Field(description="One page of trips, newest first.")
    total: int = Field(description="Number of trips matching the filters.")
