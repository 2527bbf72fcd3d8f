"""PEMS validation response models: one trip's OBD fuel against its PEMS record, and a vehicle's pooled verdict."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field


class PemsSlotRead(BaseModel):
    """Eq. 36 per time slot of one length (fig. 13); the arrays hold one value per slot kept."""

    slot_s: float = Field(description="Slot length [s] (30 s, 1, 2, 3, 5 and 10 min).")
    n: int = Field(
        description="Number of slots kept (at least 90 % of the slot covered by both instruments)."
    )
    median_err: float | None = Field(
        description="Median slot error |OBD − PEMS| / PEMS [-] (0.04 = 4 %); null without slots."
    )
    p90_err: float | None = Field(description="90th percentile of the slot errors [-]; null without slots.")
    share_below: dict[str, float | None] = Field(
        description='Share of slots with an error at most 4 % and 8 % [-] (keys "0.04", "0.08"): the ECMF there.'
    )
    t_start_s: list[float] = Field(description="Start of each slot, in trip time [s].")
    obd_l: list[float] = Field(description="OBD fuel of each slot [l] (eq. 37 over the slot).")
    pems_l: list[float] = Field(description="PEMS fuel of each slot [l] (eq. 38 over the slot).")
    errors: list[float] = Field(description="Error of each slot [-]; its ECMF is fig. 13.")
    median_rpm: list[float | None] = Field(
        description="Median OBD engine speed of each slot [rpm]; null without an RPM signal."
    )


class PemsRpmBandRead(BaseModel):
    """Fig. 14: the slots (of ``rpm_slot_s``) whose median engine speed lies in one band."""

    rpm_low: float = Field(description="Lower edge of the band [rpm] (inclusive).")
    rpm_high: float | None = Field(
        description="Upper edge of the band [rpm] (exclusive); null: no upper edge."
    )
    n: int = Field(description="Number of slots in the band.")
    pmf: list[float | None] = Field(
        description="Share of the band's slots in each error class of error_edges [-]; null for an empty band."
    )
    error_edges: list[float | None] = Field(
        description="Edges of the error classes [-] (0, 0.04, 0.08, 0.12, null = no upper edge)."
    )
    median_err: float | None = Field(description="Median error of the band's slots [-]; null when empty.")


class PemsVerdictRead(BaseModel):
    """From which slot length on the OBD fuel agrees with the PEMS."""

    slot_s: float | None = Field(
        description="Shortest slot length [s] from which the error quantile stays at or below the threshold "
        "(for it and every longer length); null: at no judged length (or nothing judged)."
    )
    threshold: float = Field(description="Error bound [-] (0.08: 8 %).")
    quantile: float = Field(description="Share of slots that must respect it [-] (0.9).")
    quantiles: dict[str, float | None] = Field(
        description="Slot length [s] → the quantile of its errors [-]; null: fewer than 3 slots, not judged."
    )
    n_slots: dict[str, int] = Field(description="Slot length [s] → number of slots pooled.")
    n_trips: int = Field(description="Number of validated trips pooled.")
    message: str = Field(description="The verdict in words.")


class PemsSourceRead(BaseModel):
    """The PEMS export the validation read."""

    filename: str | None = Field(description="File name as uploaded.")
    sha256: str | None = Field(description="SHA-256 of the stored export (after transport decompression).")
    size_bytes: int | None = Field(description="Size of the stored export [bytes].")
    started_at: datetime | None = Field(description="Start of the PEMS record (UTC), when the file gives it.")
    duration_s: float | None = Field(description="Length of the PEMS record [s].")
    sample_step_s: float | None = Field(description="Median sample step of the PEMS record [s].")
    mass_rates: dict[str, str] = Field(
        description="Where each exhaust mass rate (co2_gps, co_gps, hc_gps) came from: the export's own mass "
        "rate, or a concentration times the exhaust flow."
    )
    problems: list[str] = Field(description="Repairs the reader made (re-ordered rows, columns left out).")


class PemsValidationRead(BaseModel):
    """One trip's OBD fuel against its PEMS record (eqs. 35–38, figs. 12–14); refused: the reason, no figures."""

    id: int = Field(description="Validation id; GET /api/v1/pems/{id}.")
    trip_id: int = Field(description="The validated trip.")
    vehicle_id: int = Field(description="The trip's vehicle.")
    created_at: datetime = Field(description="When the validation was stored (UTC).")
    fuel_type: str = Field(
        description="Fuel of the carbon balance (eq. 35): diesel, diesel_b7, petrol, petrol_e0."
    )
    carbon_mass_fraction: float | None = Field(description="The fuel's carbon mass fraction w_c [-].")
    fuel_density_g_per_l: float | None = Field(description="The fuel's density used in eq. 35 [g/l].")
    refused: str | None = Field(
        description="Why the records were not compared (e.g. the speed profiles do not match: the PEMS record "
        "is probably not of this trip); null for a validation."
    )
    message: str = Field(description="The result in words.")
    verdict: PemsVerdictRead | None = Field(description="This trip's own verdict; null when refused.")
    lag_s: float | None = Field(
        description="Clock offset from the speed profiles, t_obd = t_pems + lag_s [s]; the best lag even when "
        "refused for a poor correlation."
    )
    correlation: float | None = Field(description="Correlation of the two speed profiles at lag_s [-].")
    fuel_lag_s: float | None = Field(
        description="Exhaust delay of the PEMS carbon rate behind the OBD fuel rate after the speed alignment [s]."
    )
    fuel_correlation: float | None = Field(
        description="Correlation of the OBD fuel rate and the PEMS fuel rate at fuel_lag_s [-]."
    )
    overlap_s: float | None = Field(description="Time both speed records cover at lag_s [s].")
    centre_s: float = Field(
        description="Centre of the lags searched [s]: the PEMS start minus the trip start when both are known, else 0."
    )
    search_s: list[float | None] = Field(description="Lowest and highest lag searched [s].")
    obd_l: float | None = Field(description="C(T)^OBD: OBD fuel over the common time [l] (eq. 37).")
    pems_l: float | None = Field(
        description="C(T)^PEMS: fuel from the exhaust by the carbon balance over the common time [l] (eqs. 35, 38)."
    )
    fc_diff: float | None = Field(description="FC_diff = |obd_l − pems_l| / pems_l [-] (eq. 36).")
    bias: float | None = Field(
        description="obd_l / pems_l − 1 [-]: the sign eq. 36 drops (negative: OBD low)."
    )
    common_s: float | None = Field(description="Time both instruments cover with a value [s].")
    slots: list[PemsSlotRead] = Field(
        description="Slot errors per slot length (fig. 13); empty when refused."
    )
    rpm_slot_s: float | None = Field(description="Slot length of the RPM bands [s] (3 min).")
    rpm_bands: list[PemsRpmBandRead] = Field(
        description="Error by median engine speed (fig. 14); empty when refused or without RPM."
    )
    warnings: list[str] = Field(
        description="Caveats: an ambiguous alignment, no exhaust delay found, no RPM."
    )
    pems: PemsSourceRead = Field(description="The PEMS export read.")


class PemsValidationList(BaseModel):
    items: list[PemsValidationRead] = Field(description="The trip's validations, newest first.")
    total: int = Field(description="Number of validations of the trip.")


class PemsTripTotals(BaseModel):
    """One trip in the vehicle's verdict (fig. 12: OBD against PEMS litres per trip)."""

    trip_id: int = Field(description="The trip.")
    validation_id: int = Field(description="Its validation pooled: the newest one that was not refused.")
    started_at: datetime | None = Field(description="Trip start (UTC).")
    obd_l: float = Field(description="OBD fuel over the common time [l].")
    pems_l: float = Field(description="PEMS fuel over the common time [l].")
    fc_diff: float | None = Field(description="Eq. 36 of the trip [-].")
    bias: float | None = Field(description="obd_l / pems_l − 1 [-].")
    common_s: float = Field(description="Common time of the two records [s].")


class PemsRefusedTrip(BaseModel):
    """A trip of the vehicle whose every validation was refused (left out of the verdict)."""

    trip_id: int = Field(description="The trip.")
    validation_id: int = Field(description="Its newest refused validation.")
    refused: str = Field(description="Why it was refused.")


class VehiclePemsRead(BaseModel):
    """A vehicle's OBD fuel against the PEMS, pooled over its validated trips."""

    vehicle_id: int = Field(description="The vehicle.")
    verdict: PemsVerdictRead = Field(
        description="The slot errors of all its trips pooled per slot length (app.engine.pems.pems_verdict)."
    )
    trips: list[PemsTripTotals] = Field(description="The trips pooled, by trip id.")
    refused: list[PemsRefusedTrip] = Field(description="Trips left out: every validation refused.")
    obd_l: float = Field(description="Σ obd_l over the trips pooled [l].")
    pems_l: float = Field(description="Σ pems_l over the trips pooled [l].")
    fc_diff: float | None = Field(
        description="|Σ obd_l − Σ pems_l| / Σ pems_l over the trips pooled [-]; null without a trip."
    )
