"""Read models of the dashboard's reports: trip summary, fleet overview, driver profile.

The figures are over the scored minutes (green, yellow, red); see :mod:`app.services.reports` for the
definitions.
"""

from __future__ import annotations

from datetime import date, datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from app.schemas.tenancy import DriverRead
from app.schemas.trip import TripStatus


class Totals(BaseModel):
    """Leaf counts and litres over the scored minutes of one or more trips."""

    trips: int = Field(description="Number of trips counted (any status; only scored ones have minutes).")
    green: int = Field(description="Green minutes (observed/eco < 1.1).")
    yellow: int = Field(description="Yellow minutes (1.1 ≤ observed/eco ≤ 1.5).")
    red: int = Field(description="Red minutes (observed/eco > 1.5).")
    unscored: int = Field(description="Minutes the comparison does not apply to (with a reason per minute).")
    green_share: float | None = Field(
        description="green / (green + yellow + red) [-]; null without a scored minute."
    )
    fuel_l: float = Field(description="Fuel the driver used over the scored minutes, Σ observed_l [l].")
    eco_l: float = Field(description="Fuel the eco-driver used over the same minutes, Σ eco_l [l].")
    ratio: float | None = Field(description="fuel_l / eco_l [-]; null when eco_l is 0.")
    saved_l: float = Field(
        description="Litres the eco-driver would have saved: Σ over the scored minutes of max(observed_l − "
        "eco_l, 0) [l] (a minute that beat the eco-driver counts 0, not a negative saving)."
    )
    distance_km: float = Field(description="Distance driven in the scored minutes [km].")
    l_per_100km: float | None = Field(
        description="Consumption 100 · fuel_l / distance_km [l/100 km]; null without distance."
    )
    saved_l_per_100km: float | None = Field(
        description="Savings potential 100 · saved_l / distance_km [l/100 km]; null without distance."
    )
    co2_kg: float | None = Field(
        description="CO₂ of fuel_l, with the factor of each vehicle's fuel type (diesel 2.64, petrol 2.31 kg/l) "
        "[kg]; null when no vehicle's fuel type is known."
    )
    saved_co2_kg: float | None = Field(description="CO₂ of saved_l, same factors [kg].")


class ReasonLitres(BaseModel):
    message: str = Field(description="The plain-words reason, as in the minutes' explanations.")
    litres: float = Field(
        description="Litres the reason cost, summed over the scored minutes giving it [l] (for the 'drove as "
        "economically as the eco-driver' reason: the small remaining difference, possibly negative)."
    )
    minutes: int = Field(description="Number of scored minutes giving this reason.")


class TripSummary(Totals):
    """A trip's totals over its scored minutes, the CO₂ factor used and the reasons with their litres."""

    trip_id: int = Field(description="Trip id.")
    status: TripStatus = Field(description="Trip status; the figures are zero until it is scored.")
    vehicle_id: int = Field(description="Vehicle that recorded the trip.")
    driver_id: int | None = Field(description="Driver of the trip, when known.")
    started_at: datetime | None = Field(description="Trip start (UTC).")
    fuel_type: str | None = Field(
        description="Fuel of the vehicle's profile (diesel, petrol); null if unknown."
    )
    co2_kg_per_l: float | None = Field(description="CO₂ factor used for co2_kg [kg/l].")
    reasons: list[ReasonLitres] = Field(
        description="The minutes' explanation reasons summed by message, most litres first."
    )


class DriverRank(Totals):
    rank: int = Field(
        description="1 = highest green share (ties: lower savings potential per 100 km, then id)."
    )
    driver_id: int = Field(description="Driver id.")
    name: str = Field(description="Driver name.")


class VehicleTotals(Totals):
    vehicle_id: int = Field(description="Vehicle id.")
    name: str = Field(description="Vehicle name.")
    profile: str = Field(description="Vehicle-dynamics profile (gives the fuel type).")
    fuel_type: str | None = Field(description="Fuel of the profile (diesel, petrol); null if unknown.")


class DayLeaves(Totals):
    day: date = Field(description="UTC day of the trips' starts.")


class OverviewFilters(BaseModel):
    date_from: datetime | None = Field(alias="from", description="Start of the range (inclusive), as given.")
    date_to: datetime | None = Field(alias="to", description="End of the range (exclusive), as given.")
    vehicle_id: int | None = Field(description="Only this vehicle's trips, as given.")
    driver_id: int | None = Field(description="Only this driver's trips, as given.")

    model_config = ConfigDict(validate_by_name=True, serialize_by_alias=True)


class FleetOverview(BaseModel):
    """The fleet in a date range: totals, drivers ranked by green share, leaf mix per day, vehicles."""

    filters: OverviewFilters = Field(description="The filters applied.")
    totals: Totals = Field(description="Totals over every visible trip matching the filters.")
    drivers: list[DriverRank] = Field(
        description="Drivers with trips in the range, ranked by green share (drivers without a scored minute "
        "last); trips without a driver count only in totals, days and vehicles."
    )
    days: list[DayLeaves] = Field(description="Leaf mix and totals per UTC day of the trip starts, in order.")
    vehicles: list[VehicleTotals] = Field(
        description="Vehicles with trips in the range and their totals, by id."
    )


class EffectTermRead(BaseModel):
    term: str = Field(description="Random-effect term: (Intercept), acc, GasPedal, v2 ...")
    value: float = Field(description="The driver's random effect b (BLUP) [unit].")
    unit: str = Field(description="Unit of value and fixed_effect, e.g. mg/injection, mg/injection per m/s².")
    fixed_effect: float | None = Field(description="The population's fixed effect β of the same term [unit].")
    population_sd: float | None = Field(description="SD of this random effect across drivers [unit].")
    z: float | None = Field(description="value / population_sd [-]: how unusual the driver is.")
    relative: float | None = Field(
        description="The effect relative to the fleet [-]: b0 / the population's predicted FM at the driver's "
        "own speeds, accelerations and pedal for the intercept, b_j / β_j for a slope."
    )
    meaning: str = Field(
        description="The effect in words, e.g. 'uses 8 % more fuel than the fleet at the same speed and "
        "acceleration'."
    )


class DriverEffectsRead(BaseModel):
    fuel_model_id: int = Field(description="Fuel-model version row the effects belong to.")
    fuel_model_version: int = Field(description="Version number (0 = the built-in thesis default model 42).")
    formula: str = Field(description="The model's formula in the thesis notation.")
    builtin: bool = Field(
        description="True for the built-in thesis default (population model, zero effects)."
    )
    method: str | None = Field(description="How the effects were obtained: blup or population.")
    n_obs: int | None = Field(description="Fuel-model rows of the driver behind the effects.")
    last_trip_id: int | None = Field(description="Trip whose scoring stored these effects.")
    updated_at: datetime | None = Field(description="When they were stored (UTC).")
    reference_fm: float | None = Field(
        description="The population model's mean prediction over the driver's own data [response unit, "
        "mg/injection for FM]: what the intercept's relative difference is read against."
    )
    terms: list[EffectTermRead] = Field(description="One item per random-effect term.")


class GapStatsRead(BaseModel):
    windows: int = Field(
        description="Accepted calibration windows (refused and flagged windows are excluded)."
    )
    median: float | None = Field(description="Median over the accepted windows [unit of the parameter].")
    q25: float | None = Field(description="First quartile [unit of the parameter].")
    q75: float | None = Field(description="Third quartile [unit of the parameter].")
    ci_low: float | None = Field(
        description="Lower end of the 95 % distribution-free confidence interval of the median: an order "
        "statistic x₍ⱼ₎ with j from the Binomial(n, ½) tails [unit of the parameter]; null below 6 windows.",
    )
    ci_high: float | None = Field(
        description="Upper end of that interval, x₍ₙ₊₁₋ⱼ₎ [unit of the parameter]; null below 6 windows.",
    )
    ci_coverage: float | None = Field(
        description="Exact coverage probability of that interval (≥ 0.95) [-]; null without it."
    )


class AccFlagReason(BaseModel):
    reason: str = Field(
        description="Kind of flag: not physical (T ≤ 0 or s0 < 0), unstable law, oscillating law (damping ratio "
        "ζ < 0.3), not identified (the time-gap prior outweighs the data, or no convergence), implausible "
        "(T outside [0.3, 4] s or s0 above 20 m)."
    )
    windows: int = Field(description="Flagged windows of that kind.")
    example: str = Field(description="The latest such window's reason in words, with its figures.")


class AccTrip(BaseModel):
    trip_id: int = Field(description="Trip id.")
    started_at: datetime | None = Field(description="Trip start (UTC).")
    time_gap_s: GapStatsRead = Field(description="Implied equilibrium time gap T = −(β1+β2)/β3 [s].")
    standstill_gap_m: GapStatsRead = Field(description="Implied stand-still gap s0 = −β0/β3 [m].")


class AccWeek(BaseModel):
    week: str = Field(description="ISO week of the trips' starts, e.g. 2026-W10.")
    time_gap_s: GapStatsRead = Field(description="Implied equilibrium time gap [s].")
    standstill_gap_m: GapStatsRead = Field(description="Implied stand-still gap [m].")


class AccProfile(BaseModel):
    trips: list[AccTrip] = Field(description="Per trip with accepted windows, oldest first.")
    weeks: list[AccWeek] = Field(description="Per ISO week, in order.")
    refused_windows: int = Field(
        description="Windows whose calibration was refused, not fitted (too little excitation or car-following)."
    )
    accepted_windows: int = Field(
        description="Fitted and trusted windows: the ones the statistics here are computed over."
    )
    flagged_windows: int = Field(
        description="Fitted but not trusted windows (see flag_reasons): stored with their values, left out of "
        "these statistics and of the eco library.",
    )
    flag_reasons: list[AccFlagReason] = Field(
        description="Flagged windows by kind of reason, most frequent first."
    )
    time_gap_s: GapStatsRead = Field(
        description="Time gap T over all accepted windows in the range: median with its 95 % confidence "
        "interval, and quartiles [s].",
    )
    standstill_gap_m: GapStatsRead = Field(
        description="Stand-still gap s0 over all accepted windows in the range [m]; at almost constant speed a "
        "window fixes s0 + T·v only and s0 leans on its prior (3 ± 2 m).",
    )


class WeekLeaves(Totals):
    week: str = Field(description="ISO week of the trips' starts (UTC), e.g. 2026-W10.")
    week_start: date = Field(description="Monday of that week.")


class DriverTrip(Totals):
    trip_id: int = Field(description="Trip id.")
    vehicle_id: int = Field(description="Vehicle of the trip.")
    status: TripStatus = Field(description="Trip status.")
    started_at: datetime | None = Field(description="Trip start (UTC; the upload time when unknown).")


class DriverProfile(BaseModel):
    """A driver against the population: random effects in words, ACC gaps over time, weekly leaves, trips."""

    driver: DriverRead = Field(description="The driver.")
    effects: DriverEffectsRead | None = Field(
        description="Random effects under the fleet's active fuel model; null with effects_note when none."
    )
    effects_note: str | None = Field(description="Why effects is null.")
    acc: AccProfile = Field(description="Car-following (ACC) parameters calibrated on the driver's trips.")
    weeks: list[WeekLeaves] = Field(description="Leaf trend and totals per ISO week, in order.")
    totals: Totals = Field(description="Totals over the driver's trips in the range.")
    trips: list[DriverTrip] = Field(description="The driver's trips in the range, newest first (one page).")
    trips_total: int = Field(description="Number of the driver's trips in the range.")


class QualityFindingCount(BaseModel):
    check: str = Field(
        description="The check that found it (missing, coverage, rate, stuck, quantised, fuel, ...)."
    )
    signal: str | None = Field(description="The canonical signal concerned, if one.")
    grade: Literal["B", "C", "D"] = Field(description="The most severe grade this finding capped a trip at.")
    trips: int = Field(description="Number of the vehicle's graded trips with this finding.")
    example: str = Field(description="The finding in words, as on the latest of those trips.")


class PeriodFilters(BaseModel):
    date_from: datetime | None = Field(alias="from", description="Start of the range (inclusive), as given.")
    date_to: datetime | None = Field(alias="to", description="End of the range (exclusive), as given.")

    model_config = ConfigDict(validate_by_name=True, serialize_by_alias=True)


class VehicleQuality(BaseModel):
    """The data quality of a vehicle's trips: how many got each grade, and what lowered them most often."""

    vehicle_id: int = Field(description="The vehicle.")
    name: str = Field(description="Its name.")
    filters: PeriodFilters = Field(description="The date range applied (on the trips' starts).")
    trips: int = Field(description="The vehicle's visible trips in the range (any status).")
    grades: dict[Literal["A", "B", "C", "D"], int] = Field(
        description="Trips per data-quality grade (all four keys, zeros included)."
    )
    ungraded: int = Field(
        description="Trips without a grade: not scored yet, failed, or scored before grades were stored and "
        "not backfilled."
    )
    findings: list[QualityFindingCount] = Field(
        description="The most common findings (at most 10), by the number of trips with them, then severity."
    )
