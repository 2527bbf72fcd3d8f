"""PEMS validations: a trip's OBD fuel against a PEMS export of the same drive (thesis §3.2, figs. 12–14).

:func:`accept_pems` reads the export with :func:`app.ingest.pems.read_pems` *before* anything is stored (a bad
file leaves no row and no blob), validates it against the trip's stored canonical trace with
:func:`app.engine.pems.validate_pems` inside the request (about 16 ms per hour of trace: no job needed), stores
the export's bytes in the content-addressed blob store and one ``pems_validations`` row: ``results`` (the
engine's summary plus every slot's litres and error, so the vehicle's verdict can be pooled later), the fuel of
the carbon balance (``fuel_type``) and the trip's verdict in words (``verdict``). A refused alignment (the
speed profiles do not match) is a stored validation with its reason, not an error.

The same bytes for the same trip with the same fuel and density give back the validation they already are.
:func:`vehicle_pems` pools a vehicle's trips with :func:`app.engine.pems.pems_verdict`: per trip the newest
validation that was not refused (a newer upload of a trip replaces the older one in the pool).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from functools import lru_cache
from typing import Any

import numpy as np
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.db import after_commit, after_rollback
from app.engine.pems import (
    FUELS,
    FuelCarbon,
    PemsAlignment,
    PemsVerdict,
    RpmBand,
    SlotErrors,
    pems_verdict,
    validate_pems,
)
from app.engine.pems import PemsValidation as EngineValidation
from app.engine.vehicle import load_profile
from app.errors import Conflict, NotFound, UnprocessableContent
from app.ingest import IngestError
from app.models import PemsValidation, Trip, Vehicle
from app.serialize import json_safe
from app.services.auth import Principal
from app.services.trips import (
    Storage,
    blob_referenced,
    get_trip,
    reader_refusal,
    upload_options,
    visible_trips,
)

#: Fuels of the carbon balance (eq. 35) a validation may name.
FUEL_CHOICES: tuple[str, ...] = tuple(sorted(FUELS))
#: File formats a PEMS export may be forced to.
PEMS_FORMATS: tuple[str, ...] = ("csv", "parquet", "ndjson")


@dataclass(frozen=True)
class PemsUpload:
    """The validation a PEMS upload maps to and whether this request created it."""

    validation: PemsValidation
    created: bool


@dataclass(frozen=True)
class PooledTrip:
    """One trip in a vehicle's pooled verdict: its newest accepted validation."""

    trip: Trip
    validation: PemsValidation


@dataclass(frozen=True)
class RefusedTrip:
    """A trip whose every validation was refused: the newest one, with its reason."""

    trip: Trip
    validation: PemsValidation


@dataclass(frozen=True)
class VehiclePems:
    """A vehicle's PEMS verdict pooled over its trips (:func:`app.engine.pems.pems_verdict`)."""

    vehicle: Vehicle
    verdict: PemsVerdict
    trips: tuple[PooledTrip, ...]
    refused: tuple[RefusedTrip, ...]

    @property
    def obd_l(self) -> float:
        """Σ C(T)^OBD over the pooled trips [l]."""
        return float(sum(p.validation.results["obd_l"] for p in self.trips))

    @property
    def pems_l(self) -> float:
        """Σ C(T)^PEMS over the pooled trips [l]."""
        return float(sum(p.validation.results["pems_l"] for p in self.trips))

    @property
    def fc_diff(self) -> float | None:
        """Eq. 36 over all the pooled trips' common time [-] (None without one)."""
        return abs(self.obd_l - self.pems_l) / self.pems_l if self.pems_l > 0 else None


def default_fuel(vehicle: Vehicle) -> str | None:
    """The carbon-balance fuel of the vehicle's profile (``diesel``, ``petrol``), None for an unknown one."""
    return _profile_fuel(vehicle.profile)


@lru_cache(maxsize=64)
def _profile_fuel(profile: str) -> str | None:  # loading the profile's file costs a millisecond a trip page
    try:
        fuel = load_profile(profile).fuel
    except (ValueError, KeyError, FileNotFoundError):
        return None
    return fuel if fuel in FUELS else None


def _fuel_and_density(vehicle: Vehicle, fuel: str | None, density_g_per_l: float | None) -> FuelCarbon:
    name = fuel or default_fuel(vehicle)
    if name is None:
        raise UnprocessableContent(
            f"The profile of vehicle {vehicle.id} ({vehicle.profile}) names no fuel the carbon balance knows: "
            f"give fuel, one of {', '.join(FUEL_CHOICES)}.",
            code="validation-error",
            field="fuel",
        )
    if name not in FUELS:
        raise UnprocessableContent(
            f"fuel must be one of {', '.join(FUEL_CHOICES)}.", code="validation-error", field="fuel"
        )
    found = FUELS[name]
    if density_g_per_l is None:
        return found
    if not (math.isfinite(density_g_per_l) and 500.0 <= density_g_per_l <= 1100.0):
        raise UnprocessableContent(
            "density must be a fuel density in g/l between 500 and 1100 (diesel about 825-845, petrol 720-775).",
            code="validation-error",
            field="density",
        )
    return FuelCarbon(
        found.name, found.carbon_mass_fraction, float(density_g_per_l), found.source + "; density given"
    )


def _lock_trip(session: Session, trip: Trip) -> None:
    """Serialise PEMS uploads of one trip: a no-op UPDATE of its row (PostgreSQL: a row lock; SQLite: the
    database write lock) held to the commit, so two uploads of the same bytes cannot both insert."""
    session.execute(
        update(Trip)
        .where(Trip.id == trip.id)
        .values(updated_at=Trip.updated_at)
        .execution_options(synchronize_session=False)
    )


def _existing(session: Session, trip: Trip, sha256: str, fuel: FuelCarbon) -> PemsValidation | None:
    rows = session.scalars(
        select(PemsValidation)
        .where(
            PemsValidation.trip_id == trip.id,
            PemsValidation.pems_sha256 == sha256,
            PemsValidation.fuel_type == fuel.name,
        )
        .order_by(PemsValidation.id)
    ).all()
    return next((r for r in rows if r.results.get("fuel_density_g_per_l") == fuel.density_g_per_l), None)


def _read(data: bytes, filename: str, source_format: str | None, max_bytes: int | None):
    from app.ingest.pems import read_pems

    if source_format is not None and source_format not in PEMS_FORMATS:
        raise UnprocessableContent(
            f"format must be one of {', '.join(PEMS_FORMATS)}.", code="validation-error", field="format"
        )
    options: dict[str, object] = {} if max_bytes is None else {"max_bytes": max_bytes}
    try:
        return read_pems(data, filename, source_format, options=options)
    except IngestError as exc:
        raise reader_refusal(exc, filename) from exc


def _centre_s(trip_started: datetime | None, pems_started: datetime | None) -> float:
    """Expected lag [s] from the two records' wall-clock starts (0 when one is unknown)."""
    if trip_started is None or pems_started is None or pems_started.tzinfo is None:
        return 0.0
    return (pems_started - trip_started).total_seconds()


def _results(result: EngineValidation, centre_s: float, pems_meta, size_bytes: int) -> dict[str, Any]:
    """The JSON stored in ``pems_validations.results``: the engine's summary, the alignment's search, every
    slot's litres and error (fig. 13, and the vehicle's pooling), and where the PEMS figures came from."""
    a = result.alignment
    return json_safe(
        {
            **result.to_dict(),
            "overlap_s": a.overlap_s,
            "search_s": list(a.search_s),
            "centre_s": centre_s,
            "slots": [
                {
                    **s.to_dict(),
                    "t_start_s": s.t_start_s,
                    "obd_l": s.obd_l,
                    "pems_l": s.pems_l,
                    "errors": s.errors,
                    "median_rpm": s.median_rpm,
                }
                for s in result.slots
            ],
            "pems": {
                "size_bytes": size_bytes,
                "started_at": pems_meta.started_at.isoformat() if pems_meta.started_at else None,
                "duration_s": pems_meta.duration_s,
                "sample_step_s": pems_meta.extra.get("pems", {}).get("sample_step_s"),
                "mass_rates": pems_meta.extra.get("pems", {}).get("mass_rates", {}),
                "problems": list(pems_meta.problems),
            },
        }
    )


def accept_pems(
    session: Session,
    storage: Storage,
    *,
    trip: Trip,
    data: bytes,
    filename: str,
    fuel: str | None = None,
    density_g_per_l: float | None = None,
    source_format: str | None = None,
    max_bytes: int | None = None,
) -> PemsUpload:
    """Validate trip ``trip``'s OBD fuel against the PEMS export ``data`` and store the validation (module
    docstring); returns the validation the same bytes, fuel and density already are when there is one."""
    from app.services.scoring import ScoringError, read_stored_trace

    vehicle = session.get(Vehicle, trip.vehicle_id)
    carbon = _fuel_and_density(vehicle, fuel, density_g_per_l)
    sha256 = hashlib.sha256(data).hexdigest()
    _lock_trip(session, trip)
    existing = _existing(session, trip, sha256, carbon)
    if existing is not None:
        return PemsUpload(existing, created=False)

    pems = _read(data, filename, source_format, max_bytes)
    try:
        obd = read_stored_trace(storage, trip, lambda: upload_options(session, vehicle))
    except ScoringError as exc:
        raise Conflict(str(exc), code="trace-missing") from exc
    if "fuel_rate_lps" not in obd.columns:
        raise Conflict(
            f"Trip {trip.id} has no fuel rate to validate (fuel source: {trip.fuel_source or 'none'}).",
            code="no-fuel-rate",
        )
    centre = _centre_s(trip.started_at, pems.meta.started_at)
    try:
        result = validate_pems(obd, pems.data, fuel=carbon, centre_s=centre)
    except ValueError as exc:
        raise UnprocessableContent(
            f"The PEMS record cannot be compared with trip {trip.id}: {exc}",
            code="pems-unusable",
            filename=filename,
        ) from exc
    row = PemsValidation(
        trip_id=trip.id,
        results=_results(result, centre, pems.meta, len(data)),
        pems_sha256=sha256,
        pems_filename=filename[:255],
        fuel_type=carbon.name,
        verdict=result.message if result.verdict is None else result.verdict.message,
    )
    session.add(row)
    session.flush()
    _, new_blob = storage.blobs.put(data)
    if new_blob:
        after_rollback(session, lambda: storage.blobs.delete(sha256))
    return PemsUpload(row, created=True)


def list_validations(session: Session, trip: Trip) -> Sequence[PemsValidation]:
    """The validations of a trip the caller may see (load it with :func:`app.services.trips.get_trip`),
    newest first."""
    return session.scalars(
        select(PemsValidation).where(PemsValidation.trip_id == trip.id).order_by(PemsValidation.id.desc())
    ).all()


def get_validation(session: Session, principal: Principal, validation_id: int) -> tuple[PemsValidation, Trip]:
    """The validation and its trip if ``principal`` may see the trip, else NotFound (as for a missing id)."""
    row = session.get(PemsValidation, validation_id)
    try:
        if row is None:
            raise NotFound("")
        return row, get_trip(session, principal, row.trip_id)
    except NotFound:
        raise NotFound(f"PEMS validation {validation_id} not found.") from None


def delete_validation(session: Session, storage: Storage, principal: Principal, validation_id: int) -> None:
    """Remove a validation; its PEMS blob goes too unless another validation or a trip has the same bytes."""
    row, _ = get_validation(session, principal, validation_id)
    sha256 = row.pems_sha256
    session.delete(row)
    session.flush()
    if sha256 is not None and not blob_referenced(session, sha256):
        after_commit(session, lambda: storage.blobs.delete(sha256))


def _nan(x: Any) -> float:
    return math.nan if x is None else float(x)


def _array(values: Sequence[Any] | None) -> np.ndarray:
    return np.array([_nan(v) for v in values or ()], dtype=float)


def engine_validation(results: dict[str, Any]) -> EngineValidation:
    """A stored validation's ``results`` back as the engine's :class:`~app.engine.pems.PemsValidation` (what
    :func:`app.engine.pems.pems_verdict` pools: refusal and slot errors; the correlation curve is not kept)."""
    alignment = PemsAlignment(
        lag_s=_nan(results.get("lag_s")),
        correlation=_nan(results.get("correlation")),
        fuel_lag_s=_nan(results.get("fuel_lag_s")),
        fuel_correlation=_nan(results.get("fuel_correlation")),
        overlap_s=_nan(results.get("overlap_s")),
        search_s=tuple(_nan(s) for s in results.get("search_s") or (math.nan, math.nan)),
        lags_s=np.zeros(0),
        correlations=np.zeros(0),
        refused=results.get("refused"),
        message=results.get("message", ""),
    )
    slots = tuple(
        SlotErrors(
            slot_s=float(s["slot_s"]),
            t_start_s=_array(s.get("t_start_s")),
            obd_l=_array(s.get("obd_l")),
            pems_l=_array(s.get("pems_l")),
            errors=_array(s.get("errors")),
            median_rpm=_array(s.get("median_rpm")),
            median_err=_nan(s.get("median_err")),
            p90_err=_nan(s.get("p90_err")),
            share_below={float(k): _nan(v) for k, v in (s.get("share_below") or {}).items()},
        )
        for s in results.get("slots") or ()
    )
    bands = tuple(
        RpmBand(
            rpm_low=float(b["rpm_low"]),
            rpm_high=math.inf if b.get("rpm_high") is None else float(b["rpm_high"]),
            n=int(b["n"]),
            pmf=tuple(_nan(p) for p in b.get("pmf") or ()),
            error_edges=tuple(math.inf if e is None else float(e) for e in b.get("error_edges") or ()),
            median_err=_nan(b.get("median_err")),
        )
        for b in results.get("rpm_bands") or ()
    )
    verdict = results.get("verdict")
    return EngineValidation(
        alignment=alignment,
        fuel=FuelCarbon(
            str(results.get("fuel", "")),
            float(results.get("carbon_mass_fraction") or 1.0),
            float(results.get("fuel_density_g_per_l") or 1.0),
            "stored validation",
        ),
        obd_l=_nan(results.get("obd_l")),
        pems_l=_nan(results.get("pems_l")),
        fc_diff=_nan(results.get("fc_diff")),
        bias=_nan(results.get("bias")),
        common_s=_nan(results.get("common_s")),
        slots=slots,
        rpm_slot_s=_nan(results.get("rpm_slot_s")),
        rpm_bands=bands,
        verdict=None
        if verdict is None
        else PemsVerdict(
            slot_s=verdict.get("slot_s"),
            threshold=float(verdict["threshold"]),
            quantile=float(verdict["quantile"]),
            quantiles={float(k): _nan(v) for k, v in verdict.get("quantiles", {}).items()},
            n_slots={float(k): int(v) for k, v in verdict.get("n_slots", {}).items()},
            n_trips=int(verdict.get("n_trips", 1)),
            message=verdict.get("message", ""),
        ),
        refused=results.get("refused"),
        message=results.get("message", ""),
        warnings=tuple(results.get("warnings") or ()),
    )


def vehicle_pems(session: Session, principal: Principal, vehicle: Vehicle) -> VehiclePems:
    """The vehicle's verdict pooled over the validations of its trips the caller may see (module docstring)."""
    rows = session.execute(
        visible_trips(select(PemsValidation, Trip).join(Trip, Trip.id == PemsValidation.trip_id), principal)
        .where(Trip.vehicle_id == vehicle.id)
        .order_by(Trip.id, PemsValidation.id.desc())
    ).all()
    pooled: dict[int, PooledTrip] = {}
    refused: dict[int, RefusedTrip] = {}
    for validation, trip in rows:  # newest validation of each trip first
        if validation.results.get("refused") is None:
            pooled.setdefault(trip.id, PooledTrip(trip, validation))
        else:
            refused.setdefault(trip.id, RefusedTrip(trip, validation))
    used = tuple(pooled.values())
    verdict = pems_verdict([engine_validation(p.validation.results) for p in used])
    return VehiclePems(
        vehicle=vehicle,
        verdict=verdict,
        trips=used,
        refused=tuple(r for trip_id, r in refused.items() if trip_id not in pooled),
    )
