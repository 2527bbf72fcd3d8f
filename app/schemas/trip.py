"""Trip request and response models."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import AliasPath, BaseModel, ConfigDict, Field

TripStatus = Literal["queued", "processing", "scored", "failed", "rejected"]
FuelSource = Literal["obd_rate", "injection", "maf", "speed_density", "none"]
GradeSource = Literal["logged", "altitude", "none"]


class SegmentRead(BaseModel):
    """A stretch of continuous recording: a pause of the logger (a parked car, ignition off, a lost link)
    ends one; nothing is integrated, interpolated or scored across a pause."""

    t_start_s: float = Field(description="First sample of the segment, in trip time [s].")
    t_end_s: float = Field(description="Last sample of the segment, in trip time [s].")
    distance_km: float | None = Field(
        description="Distance within the segment, integral of speed [km]; null without a speed signal."
    )
    fuel_l: float | None = Field(
        description="Fuel used within the segment, integral of the fuel rate [l]; null without a fuel signal."
    )


SEGMENTS_DESCRIPTION = (
    "Stretches of continuous recording, in time order (one unless the logger paused for longer than "
    "max(5 s, 2.5 sampling intervals)); distance_km and fuel_l are their sums, and no scored minute spans "
    "a pause. Empty for trips stored before segments were recorded."
)


class TripCreated(BaseModel):
    """Answer to an accepted upload (202 new, 200 when the same bytes or key were already accepted)."""

    model_config = ConfigDict(from_attributes=True)

    id: int = Field(description="Trip id; GET /api/v1/trips/{id} follows its progress.")
    status: TripStatus = Field(description="queued right after upload; processing, scored or failed later.")
    segments: list[SegmentRead] = Field(description=SEGMENTS_DESCRIPTION)


class SignalStats(BaseModel):
    n: int = Field(description="Number of source samples of the signal.")
    rate_hz: float = Field(description="Median source sampling rate [Hz].")
    min: float = Field(description="Smallest source value, in the canonical column's unit.")
    max: float = Field(description="Largest source value, in the canonical column's unit.")


QualityGrade = Literal["A", "B", "C", "D"]


class QualityFinding(BaseModel):
    grade: Literal["B", "C", "D"] = Field(description="The grade this finding caps the trip at.")
    check: str = Field(
        description="Which check found it: missing, fuel_source, coverage, rate, stuck, quantised, fuel, "
        "fuel_counter, speed_vs_gps, clock."
    )
    signal: str | None = Field(description="The canonical signal concerned, if one.")
    text: str = Field(description="The finding in plain words, with its figures.")


class SignalQualityRead(BaseModel):
    n: int = Field(description="Values of the signal inside the recording segments.")
    coverage: float = Field(description="Share of the recorded rows where the signal has a value [-].")
    gaps: int = Field(description="Runs without a value inside a segment (a pause between segments is none).")
    longest_gap_s: float = Field(description="Longest of those runs [s].")
    rate_hz: float | None = Field(description="Source sample rate [Hz], as the upload measured it.")
    min: float | None = Field(description="Smallest value, in the canonical column's unit.")
    max: float | None = Field(description="Largest value, in the canonical column's unit.")
    stuck_s: float | None = Field(
        description="Longest stretch in which the value does not change while the car moves and its state "
        "does [s]; null where not examined."
    )
    stuck_share: float | None = Field(description="Share of the moving time in stuck stretches ≥ 60 s [-].")
    resolution: float | None = Field(description="Quantisation step found on the held values, if any.")
    levels: float | None = Field(description="Values the signal can take over its range at that step.")


class UnscoredMinuteQuality(BaseModel):
    index: int = Field(description="Minute number from the trip start.")
    t_start_s: float = Field(description="Start of the minute [s].")
    t_end_s: float = Field(description="End of the minute [s].")
    reason: str | None = Field(description="The scoring's reason for leaving it unscored.")
    issues: list[str] = Field(description="Data problems found inside the minute, in plain words.")


class TripQualityRead(BaseModel):
    """The data-quality report of a trip (app.engine.quality), made when the trip is scored."""

    grade: QualityGrade = Field(
        description="A: no finding; B: a minor caveat; C: usable in part; D: not usable for fuel (the "
        "lowest cap of the findings)."
    )
    reasons: list[str] = Field(description="Why not A, most severe first: '<grade>: <finding in words>'.")
    findings: list[QualityFinding] = Field(description="The findings behind the reasons, most severe first.")
    signals: dict[str, SignalQualityRead] = Field(description="Figures per canonical signal.")
    checks: dict[str, dict] = Field(
        description="Figures of each check (fuel, speed_vs_gps, clock, segments), with `status` ok, fault or "
        "unchecked."
    )
    unscored: list[UnscoredMinuteQuality] = Field(
        description="The unscored minutes and the data problems in each."
    )
    unchecked: list[str] = Field(
        description="Checks that could not run (no GPS, no counter, too short) and why."
    )
    warnings: list[str] = Field(description="Warnings of the assessment.")


class _TripFields(BaseModel):
    """What a trip says of itself, in the list and alone (:class:`TripListItem`, :class:`TripRead`)."""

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
    distance_km: float | None = Field(
        description="Distance, integral of speed [km]: the sum over the recording segments."
    )
    fuel_l: float | None = Field(
        description="Fuel used, integral of the fuel rate [l]; null without a fuel signal."
    )
    segments: list[SegmentRead] = Field(description=SEGMENTS_DESCRIPTION)
    fuel_source: FuelSource | None = Field(
        description="Where fuel_l comes from: obd_rate (a fuel-rate signal, OBD PID 0x5E), injection (fuel "
        "metering per injection), maf (mass air flow of a petrol engine), speed_density (estimated from "
        "manifold pressure, RPM and displacement), none; null for trips stored before it was recorded."
    )
    grade_source: GradeSource | None = Field(
        default=None,
        description="Where the road grade both the driver's replay and the eco-driver drive on comes from: logged "
        "(a grade column, or a DBC signal such as a GNSS/IMU logger's pitch), altitude (the slope of a GNSS "
        "altitude over ±200 m of distance), none (driven as flat); null for trips stored before it was recorded.",
    )
    signals: dict[str, SignalStats] = Field(description="Canonical signals found, with source statistics.")
    problems: list[str] = Field(
        description="Repairs and gaps the reader reported (the file was still accepted)."
    )
    error: str | None = Field(description="Why scoring failed, when status is failed.")
    quality_grade: QualityGrade | None = Field(
        description="Data-quality grade A–D of the trace, made when the trip is scored (quality.grade); null "
        "before scoring, when the trace could not be graded, or for a trip scored before grades were stored "
        "and not backfilled."
    )
    live: bool = Field(
        description="A streamed trip still receiving samples: its minutes are scored as they close (live, with "
        "the causal filter) and replaced by the whole-trip score once it closes (idle timeout, engine off, or "
        "the feeder's end). False for uploads and closed streams."
    )
    samples_received: int = Field(
        description="Distinct stream samples stored for this trip (a resend counts once); 0 for uploads."
    )
    feeder_id: str | None = Field(
        description="The feeder a streamed trip comes from (its header's feeder, or traccar:<uniqueId>, "
        "osmand:<id>); null for uploads."
    )
    feeder_session: int | None = Field(description="The feeder's recording (session) of a streamed trip.")
    last_sample_at: datetime | None = Field(
        description="When the server stored the trip's last new sample (UTC, to 5 s: written again once it "
        "is 5 s old, or 5 % of the idle timeout when that is shorter); a live trip closes after "
        "ECOLEAF_STREAM_IDLE_TIMEOUT_S without one."
    )
    created_at: datetime = Field(description="When the upload was accepted (UTC).")
    updated_at: datetime = Field(description="Last status change (UTC).")


class TripRead(_TripFields):
    """One trip, whole: with its data-quality report."""

    quality: TripQualityRead | None = Field(
        description="The data-quality report behind quality_grade: reasons, findings, per-signal figures, "
        "checks, unscored minutes."
    )


class TripListItem(_TripFields):
    """A trip in a list: the quality report's reasons instead of the whole report (``GET /api/v1/trips/{id}``
    has it: about 3 KB a trip, most of a page's size and of its serialisation)."""

    quality_reasons: list[str] = Field(
        default_factory=list,
        validation_alias=AliasPath("quality", "reasons"),
        description="Why quality_grade is not A, most severe first (quality.reasons of GET /api/v1/trips/{id}); "
        "empty for an A or a trip not graded.",
    )


class TripList(BaseModel):
    items: list[TripListItem] = Field(
        description="One page of trips, newest first; each trip's data-quality report is in GET "
        "/api/v1/trips/{id} (here its grade and reasons)."
    )
    total: int = Field(description="Number of trips matching the filters.")


Leaf = Literal["green", "yellow", "red", "unscored"]


class MinuteRead(BaseModel):
    """One minute of a scored trip: the driver against the eco-driver in the same traffic."""

    model_config = ConfigDict(from_attributes=True)

    minute_index: int = Field(description="Minute number from the trip start (0 = first minute).")
    t_start_s: float = Field(description="Start of the minute in trip time [s].")
    observed_l: float | None = Field(description="Fuel the driver used in the minute, from OBD [l].")
    eco_l: float | None = Field(description="Fuel the simulated eco-driver used over the same distance [l].")
    ratio: float | None = Field(description="observed_l / eco_l [-]; the leaf is read from it.")
    model_ratio: float | None = Field(
        description="Fuel model's prediction for the observed driving over its prediction for the eco-driver "
        "[-]: free of OBD sensor bias, available even without a fuel signal."
    )
    leaf: Leaf = Field(description="green < 1.1 ≤ yellow ≤ 1.5 < red (configurable); unscored with a reason.")
    reason: str | None = Field(description="Why the minute is unscored, in plain words.")
    fuel_source: FuelSource | None = Field(
        description="Where observed_l comes from: the trip's fuel_source when the minute has fuel samples, "
        "else none; null for minutes scored before it was recorded."
    )
    provisional: bool = Field(
        False,
        description="Scored with a calibration from too little data: the trip's own (the vehicle has no "
        "calibration yet) or a provisional version of the vehicle's.",
    )
    calibration_version: int | None = Field(
        None, description="The vehicle calibration version the minute was scored with (null: none stored)."
    )
    explanation: dict = Field(
        description="Plain-words reasons with the litres each cost (`reasons`: [{message, litres}]), the eco "
        "parameters used (`eco_entry`), distances [m], mean speed [km/h], smallest simulated gap [m]."
    )


class TripTotals(BaseModel):
    observed_l: float = Field(description="Observed fuel over the scored minutes [l].")
    eco_l: float = Field(description="Eco-driver fuel over the scored minutes [l].")
    ratio: float | None = Field(description="observed_l / eco_l over the scored minutes [-].")
    green: int = Field(description="Number of green minutes.")
    yellow: int = Field(description="Number of yellow minutes.")
    red: int = Field(description="Number of red minutes.")
    unscored: int = Field(description="Number of minutes the model does not apply to.")


class MinuteList(BaseModel):
    items: list[MinuteRead] = Field(
        description="The trip's minutes in time order (empty until it is scored)."
    )
    totals: TripTotals = Field(description="Sums and leaf counts over the minutes.")


class RereadAccepted(BaseModel):
    """Trips queued to be read again from their raw uploads with the vehicle's current settings (its DBC, the
    fleet's column mappings, its profile's fuel type), then scored; follow each at GET /api/v1/trips/{id}."""

    vehicle_id: int = Field(description="The vehicle of the trips.")
    trip_ids: list[int] = Field(description="The trips queued, oldest first.")
    job_ids: list[int] = Field(description="Their reread_trip jobs, in the same order.")
    skipped: int = Field(
        description="The vehicle's trips not queued: still streaming, or with a job queued or running."
    )
