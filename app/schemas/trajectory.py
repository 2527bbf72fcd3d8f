"""A trip's signals over time (observed and eco-driver) and the fleet's worst minutes."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field

from app.schemas.trip import Leaf

Series = list[float | None]


class TrajectoryRead(BaseModel):
    """The trip's observed signals and the eco-driver's simulated ones on one clock: bins of `step_s` seconds
    from the trip start, each the mean of its samples (null for an empty bin, e.g. a recording pause)."""

    trip_id: int = Field(description="The trip.")
    step_s: float = Field(description="Bin width [s].")
    t_s: list[float] = Field(description="Start of each bin in trip time [s].")
    observed: dict[str, Series] = Field(
        description="The driver's signals present in the trace, one value per bin, SI units in the names: "
        "speed_mps, leader_speed_mps (own speed + the radar's relative speed), gap_m, gas_pedal_pct, "
        "throttle_pct, rpm, fuel_rate_lps (from fuel metering per injection when the trace has no fuel rate), "
        "lat_deg, lon_deg. Signals the trace lacks are left out."
    )
    eco: dict[str, Series] | None = Field(
        description="The eco-driver's simulated signals per bin (same leader, same car): x_m, speed_mps, "
        "acc_mps2, rpm, throttle_pct, gear, gap_m, fuel_rate_lps; null where no minute was simulated. Null "
        "when the trip is not scored yet or was scored before the trajectory was stored (see eco_note)."
    )
    eco_note: str | None = Field(description="Why eco is null, in words.")


class WorstMinuteReason(BaseModel):
    message: str = Field(description="The reason in plain words.")
    litres: float | None = Field(description="Litres it cost in the minute [l].")


class WorstMinuteRead(BaseModel):
    trip_id: int = Field(description="The minute's trip.")
    minute_index: int = Field(description="Minute number from the trip start (0 = first).")
    t_start_s: float = Field(description="Start of the minute in trip time [s].")
    trip_started_at: datetime | None = Field(description="The trip's start (UTC), when known.")
    driver_id: int | None = Field(description="The trip's driver.")
    driver_name: str | None = Field(description="The driver's name.")
    vehicle_id: int = Field(description="The trip's vehicle.")
    vehicle_name: str = Field(description="The vehicle's name.")
    leaf: Leaf = Field(
        description="The minute's leaf (green, yellow or red: only scored minutes are listed)."
    )
    ratio: float | None = Field(description="observed_l / eco_l [-].")
    observed_l: float = Field(description="Fuel the driver used in the minute [l].")
    eco_l: float = Field(description="Fuel the eco-driver used in the same traffic [l].")
    excess_l: float = Field(description="observed_l − eco_l: what the eco-driver would have saved [l].")
    mean_speed_kmh: float | None = Field(description="Mean speed in the minute [km/h].")
    reasons: list[WorstMinuteReason] = Field(description="Why, in plain words, with the litres each cost.")


class WorstMinutesRead(BaseModel):
    window_from: datetime | None = Field(
        description="Start of the window looked at: `days` before the newest matching trip's start (or `from`, "
        "if later); null when no trip matches."
    )
    window_to: datetime | None = Field(description="The newest matching trip's start (the window's end).")
    items: list[WorstMinuteRead] = Field(description="The minutes, most litres above the eco-driver first.")
