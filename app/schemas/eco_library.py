"""Eco-library read models: learned eco ACC parameters with their provenance."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field


class EcoLibraryEntryRead(BaseModel):
    """One minute that beat the eco-driver, whose calibrated ACC parameters the eco-driver may use."""

    id: int = Field(description="Entry id.")
    vehicle_class: str = Field(description="Vehicle class whose trips choose from this entry.")
    speed_band: str = Field(
        description="Traffic regime: speed band of the minute [km/h], 0-30, 30-60, 60-90, 90+."
    )
    beta: list[float] = Field(
        description="ACC parameters β0 [m], β1 [s], β2 [s], β3 [-] of Δs* = β0 + β1·v_L + β2·v_F + β3·s."
    )
    time_gap_s: float | None = Field(description="Implied equilibrium time gap −(β1+β2)/β3 [s].")
    standstill_gap_m: float | None = Field(description="Implied stand-still gap −β0/β3 [m].")
    ratio: float = Field(
        description="The minute's observed/eco fuel ratio [-] (< 1: it beat the eco-driver)."
    )
    source: str | None = Field(description="Who it was learned from, as the engine labels it (driver:ID).")
    source_trip_id: int | None = Field(description="Trip of the minute; null once that trip was deleted.")
    source_minute: int | None = Field(description="Minute index in that trip.")
    driver_id: int | None = Field(description="Driver of the source trip, when known.")
    trip_started_at: datetime | None = Field(description="Start of the source trip (UTC).")
    minute_t_start_s: float | None = Field(description="Start of the minute in trip time [s].")
    created_at: datetime = Field(description="When the entry was learned (UTC).")
    retired: bool = Field(description="True when retired: kept for provenance but never chosen when scoring.")
    retired_at: datetime | None = Field(description="When it was retired (UTC); null while in use.")
    usable: bool = Field(
        description="Whether scoring may choose it: not retired, and within the library's rules (a time gap from "
        "0.8 s, the shortest an ACC may keep, to 5 s; a stand-still gap of 0-25 m; a trusted law)."
    )
    unusable_because: str | None = Field(
        description="Why scoring never chooses it although it is not retired, in words; null otherwise."
    )


class EcoLibraryList(BaseModel):
    items: list[EcoLibraryEntryRead] = Field(
        description="One page of entries by vehicle class, speed band, ratio (best first) and id."
    )
    total: int = Field(description="Number of entries matching the filters.")
