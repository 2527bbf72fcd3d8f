"""Vehicle calibration read models: a version's summary, the list of versions and jobs, a request's answer."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from app.schemas.tenancy import VehicleRead


class CalibrationFuelModelRead(BaseModel):
    name: str | None = Field(description="The chosen candidate formula's name (e.g. m42, power_convex).")
    formula: str | None = Field(description="Its formula on the fuel-rate scale [ml/s].")
    fixed_effects: dict[str, float] = Field(description="The vehicle's own fixed effects, by term.")
    aic: float | None = Field(description="AIC of the chosen formula on the vehicle's data.")
    bic: float | None = Field(description="BIC of the chosen formula (the choice rule: lowest BIC).")
    aic_vs_m42: float | None = Field(
        description="AIC of the chosen formula minus that of model 42 (or its reduction without the signals "
        "the vehicle does not log) on the same data: negative = better than model 42."
    )
    m42_reference: str | None = Field(description="Which model-42 formula that reference is.")
    aic_vs_fleet_m42: float | None = Field(
        description="Against the fleet's model 42 with its own fixed effects."
    )


class VehicleCalibrationRead(BaseModel):
    """One calibration version of a vehicle (the keys of `ecoleaf calibrate-vehicle --json`)."""

    id: int = Field(description="Row id of the version.")
    version: int = Field(description="Version number within the vehicle (1, 2, …).")
    active: bool = Field(description="Whether scoring uses this version (at most one per vehicle).")
    created_at: datetime = Field(description="When it was computed (UTC).")
    status: Literal["calibrated", "provisional"] = Field(
        description="calibrated from 60 usable minutes of fuel data, else provisional (its minutes are marked so)."
    )
    fuel_type: Literal["diesel", "petrol"] = Field(
        description="The vehicle's fuel, with its source in dynamics."
    )
    base_profile: str | None = Field(description="The shipped profile the calibration started from.")
    engine_version: str = Field(description='The engine\'s label of the statistics ("<trips>-<hash>").')
    signals: list[str] = Field(description="Signals every used trip logged: speed, rpm, pedal.")
    fuel_model: CalibrationFuelModelRead = Field(description="The fuel model chosen on those signals.")
    dynamics: dict[str, dict[str, Any]] = Field(
        description="Each longitudinal parameter: {value, source (fitted | profile default | given | not "
        "identified), unit, note}."
    )
    replay_error: dict[str, Any] | None = Field(
        description="Held-out replay: the calibrated car along the observed speed against the observed fuel; "
        "trip_pct [%] (signed), minute_median_abs_pct [%], method, per trip or per block."
    )
    n_minutes: float = Field(description="Usable 1 s fuel rows of the used trips / 60 [min].")
    n_trips: int = Field(description="Trips whose statistics it sums.")
    trip_ids: list[int] = Field(description="Those trips.")
    job_id: int | None = Field(description="The calibrate_vehicle job that made it.")
    warnings: list[str] = Field(description="What the calibration could not identify, in words.")


class CalibrationJobRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    job_id: int = Field(description="The calibrate_vehicle job.")
    status: str = Field(description="queued, running, done or failed.")
    error: str | None = Field(description="Why it failed, in words.")
    reason: str = Field(description='"request" (the API) or "trip:<id>" (queued after that trip was scored).')
    rescore: bool = Field(description="Whether the vehicle's trips are re-scored with the new version.")
    calibration_id: int | None = Field(description="The version it made, once done.")
    created_at: datetime = Field(description="When it was queued (UTC).")


class VehicleCalibrationList(BaseModel):
    items: list[VehicleCalibrationRead] = Field(description="The vehicle's versions, newest first.")
    total: int = Field(description="Number of versions.")
    jobs: list[CalibrationJobRead] = Field(description="The vehicle's newest calibration jobs (at most 10).")


class VehicleDetail(VehicleRead):
    """A vehicle with its active calibration."""

    calibration: VehicleCalibrationRead | None = Field(
        description="The active calibration (null: none yet; trips are then scored with their own, provisional)."
    )


class CalibrationAccepted(BaseModel):
    """A queued calibration (follow it at GET /api/v1/vehicles/{id}/calibrations)."""

    vehicle_id: int = Field(description="The vehicle.")
    job_id: int = Field(description="The calibrate_vehicle job.")
    status: str = Field(description="Status of the job: queued right after the request.")
    rescore: bool = Field(
        description="Whether the vehicle's trips are re-scored with the new version when done."
    )
