"""Fleet fuel-model fits as jobs, and the fleet's fuel-model versions: list, report, activate (thesis §3.3).

**Asking for a fit** (:func:`request_fit`, ``POST /api/v1/fuel-models``): the trips are chosen by id, or by a
date range (on the trip's start, else its upload time; ``from`` inclusive, ``to`` exclusive) and vehicles, or
all of the fleet's; the formula is a thesis model (default 42) or one in the thesis notation over the columns of
the fuel-model dataset, grouped by ``driver``. The chosen trip ids are frozen into the request. One transaction
adds a ``fit_fuel_model`` job and the fleet's next version row: ``params = {"kind": "pending"}``,
``report = {"job_id", "request"}``. Nothing is fitted inside the request.

**The job** (:func:`fit_fuel_model_job`, registered ``by_job_id``: it finds its version by ``report.job_id``):

1. each chosen trip with a driver becomes fuel-model rows by the one dataset builder of the scoring service
   (:func:`app.services.scoring.trip_fuel_dataset` on the stored trace read by
   :func:`~app.services.scoring.read_stored_trace`, with its vehicle's profile), grouped by ``driver:<id>``,
   with ``litres_per_fm`` = litres of a 1 s row per mg/injection (eq. 34 at the row's RPM); trips that give no
   rows (no driver, no trace, no fuel signal, all rows filtered out, a formula column missing) are listed with
   the reason and left out;
2. the split (:data:`SPLIT_RULE`): drivers sorted by label, permuted by ``numpy.random.default_rng(seed)``, the
   first ``round(calibration_share · n)`` (at least 2, at most n − 1) calibrate, the rest are the control group —
   every row of a driver is in one group; fewer than :data:`MIN_DRIVERS` drivers fail the job;
3. :func:`app.engine.lmm.report.fuel_model_report`: the fit on the calibration rows (the requested method and
   variance function), the fixed-effects table with t, p and 95 % CI, random-effect SDs, σ and δ with CI,
   logLik/AIC/BIC/df, LRTs against the nested models (ML), standardised betas, ICC of the null model, RMSE,
   MAPE, ERR_inst and ERR_aggr (litres) per group, and the diagnostics' arrays;
4. the version gets ``params`` (:func:`app.services.fuel_models.fuel_model_params` of the fit: what scoring
   needs) and the full ``report``; from then on the row is never changed again, except ``active`` and
   ``activated_at``. A failed fit raises :class:`FitError` in plain words: the runner records it on the job and
   rolls the handler's transaction back, so the version stays without a model and cannot be activated.

**Activation** (:func:`activate_version`): one UPDATE sets ``active`` on every version of the fleet to
``id = this one`` (so concurrent activations leave exactly one active); ``activated_at`` records when the
version last became active. Optionally the fleet's scored and failed trips are queued for re-scoring
(:func:`app.services.scoring.enqueue_rescoring`); they are scored with the active model when their job runs.
The built-in row (version 0, the thesis default) can be activated too: scoring goes back to the default.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

import numpy as np
import pandas as pd
from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.blobstore import BlobStore
from app.config import Settings
from app.engine import lmm, signals, vehicle
from app.engine.lmm.fit import METHODS
from app.engine.lmm.report import fuel_model_report
from app.errors import BadRequest, Conflict, NotFound, UnprocessableContent
from app.jobs.registry import register_handler
from app.jobs.runner import Dispatch, enqueue
from app.models import FuelModelVersion, Job, Trip, Vehicle, utcnow
from app.serialize import json_safe
from app.services import fuel_models as fuel_model_service
from app.services.auth import Principal
from app.services.scoring import (
    ScoringError,
    driver_label,
    enqueue_rescoring,
    read_stored_trace,
    trip_fuel_dataset,
)
from app.services.trips import Storage, upload_options

FIT_FUEL_MODEL = "fit_fuel_model"
PENDING = "pending"
DEFAULT_MODEL = "42"
MIN_DRIVERS = 4
GROUP = "driver"
RATE_COLUMN = "litres_per_fm"
#: columns of the fuel-model dataset a formula may use (app.engine.signals.build_fuel_dataset)
FORMULA_COLUMNS = tuple(c for c in signals.DATASET_COLUMNS if c not in ("t_s", GROUP))
SPLIT_RULE = (
    "Drivers (those of the chosen trips with fuel-model rows) are sorted by label and permuted with "
    "numpy.random.default_rng(seed); the first round(calibration_share × n) of them (at least 2, at most n − 1) "
    "are the calibration group, on which the model is fitted, the others the control group, on which it is "
    "validated with the population prediction (no BLUP). All rows of a driver are in one group; the same "
    "trips, seed and share give the same split."
)


class FitError(ValueError):
    """A fit that cannot be made; the message says why in plain words (the job's error)."""


@dataclass(frozen=True)
class FitRequest:
    """What to fit: trips (ids, or filters), the model, the method, the split.

    ``model``: a thesis model key (``lmm.MODELS``) or None with ``formula``; both None: model 42.
    ``variance``: ``"power"``, ``"power:COLUMN"``, ``"none"`` or None (the thesis model's own; none for a formula).
    """

    trip_ids: tuple[int, ...] | None = None
    date_from: datetime | None = None
    date_to: datetime | None = None
    vehicle_ids: tuple[int, ...] | None = None
    model: str | None = None
    formula: str | None = None
    method: str = "REML"
    variance: str | None = None
    calibration_share: float = 0.5
    seed: int = 0


@dataclass(frozen=True)
class ResolvedModel:
    """The model a request names: its formula text, variance function and thesis label (if any)."""

    formula: lmm.Formula
    variance: lmm.VarPower | None
    model: str | None


def _invalid(detail: str, field: str) -> UnprocessableContent:
    return UnprocessableContent(detail, code="invalid-model", field=field)


def resolve_model(request: FitRequest) -> ResolvedModel:
    """The formula and variance function of ``request``, checked against the fuel-model dataset's columns.

    Raises UnprocessableContent (``invalid-model``, with ``field``) naming what is wrong.
    """
    if request.model is not None and request.formula is not None:
        raise _invalid("Give a thesis model or a formula, not both.", "model")
    if request.method not in METHODS:
        raise _invalid(f"method must be one of {', '.join(METHODS)}.", "method")
    model = request.model if request.formula is None else None
    if model is None and request.formula is None:
        model = DEFAULT_MODEL
    if model is not None:
        if model not in lmm.MODELS:
            raise _invalid(f"model must be one of {', '.join(sorted(lmm.MODELS))}.", "model")
        text, variance = lmm.MODELS[model].formula, lmm.MODELS[model].variance
    else:
        text, variance = request.formula, None
    try:
        formula = lmm.parse_formula(text)
    except ValueError as exc:
        raise _invalid(f"The formula cannot be read: {exc}", "formula") from exc
    if request.variance is not None:
        try:
            variance = lmm.parse_variance(request.variance)
        except ValueError as exc:
            raise _invalid(str(exc), "variance") from exc
    if formula.group != GROUP:
        raise _invalid(
            f"The random part must be grouped by {GROUP} (| {GROUP}), not by {formula.group}.", "formula"
        )
    known = ", ".join(FORMULA_COLUMNS)
    unknown = [c for c in formula.columns if c not in FORMULA_COLUMNS]
    if unknown:
        raise _invalid(
            f"The fuel-model dataset has no column {', '.join(unknown)}; it has {known}.", "formula"
        )
    if variance is not None and variance.covariate is not None and variance.covariate not in FORMULA_COLUMNS:
        raise _invalid(
            f"The fuel-model dataset has no column {variance.covariate}; it has {known}.", "variance"
        )
    return ResolvedModel(formula, variance, model)


def _variance_spec(variance: lmm.VarPower | None) -> str | None:
    if variance is None:
        return None
    return "power" if variance.covariate is None else f"power:{variance.covariate}"


def _batches(ids: Sequence[int], size: int = 500) -> list[list[int]]:
    """``ids`` in slices small enough for one IN (…) list on every backend."""
    return [list(ids[i : i + size]) for i in range(0, len(ids), size)]


def select_trips(session: Session, fleet_id: int, request: FitRequest) -> list[int]:
    """The ids of the fleet's trips the request chooses (ascending). Another fleet's trip id answers NotFound."""
    filters = (request.date_from, request.date_to, request.vehicle_ids)
    if request.trip_ids is not None:
        if any(f is not None for f in filters):
            raise UnprocessableContent(
                "Choose trips by trip_ids or by the filters (from, to, vehicle_ids), not both.",
                code="validation-error",
                field="trip_ids",
            )
        wanted = sorted(set(request.trip_ids))
        found = {
            t
            for batch in _batches(wanted)
            for t in session.scalars(select(Trip.id).where(Trip.fleet_id == fleet_id, Trip.id.in_(batch)))
        }
        missing = [t for t in wanted if t not in found]
        if missing:
            raise NotFound(f"Trip {missing[0]} not found.")
        ids = wanted
    else:
        query = select(Trip.id).where(Trip.fleet_id == fleet_id)
        if request.vehicle_ids is not None:
            query = query.where(Trip.vehicle_id.in_(list(request.vehicle_ids)))
        when = func.coalesce(Trip.started_at, Trip.created_at)
        if request.date_from is not None:
            query = query.where(when >= request.date_from)
        if request.date_to is not None:
            query = query.where(when < request.date_to)
        ids = list(session.scalars(query.order_by(Trip.id)))
    if not ids:
        raise BadRequest(
            "No trip of the fleet matches; choose other trips or a wider range.", code="no-trips"
        )
    return ids


def _next_version(session: Session, fleet_id: int) -> int:
    current = session.scalar(
        select(func.max(FuelModelVersion.version)).where(FuelModelVersion.fleet_id == fleet_id)
    )
    return (current or 0) + 1


def request_fit(
    session: Session, principal: Principal, request: FitRequest, *, dispatch: Dispatch | None = None
) -> tuple[FuelModelVersion, Job]:
    """Queue a fit of the fleet's chosen trips (module docstring); returns the new version row and its job.

    ``dispatch(job_id)`` (an executor's ``submit``) runs once the caller commits.
    """
    resolved = resolve_model(request)
    if not 0.0 < request.calibration_share < 1.0:
        raise _invalid("calibration_share must be between 0 and 1 (exclusive).", "calibration_share")
    trip_ids = select_trips(session, principal.fleet_id, request)
    job = enqueue(session, FIT_FUEL_MODEL, None, dispatch)
    stored_request = json_safe(
        {
            "trip_ids": trip_ids,
            "from": None if request.date_from is None else request.date_from.isoformat(),
            "to": None if request.date_to is None else request.date_to.isoformat(),
            "vehicle_ids": None if request.vehicle_ids is None else sorted(set(request.vehicle_ids)),
            "model": resolved.model,
            "formula": str(resolved.formula.text),
            "method": request.method,
            "variance": _variance_spec(resolved.variance),
            "calibration_share": float(request.calibration_share),
            "seed": int(request.seed),
        }
    )
    for _attempt in range(5):
        row = FuelModelVersion(
            fleet_id=principal.fleet_id,
            version=_next_version(session, principal.fleet_id),
            formula=str(resolved.formula.text),
            method=request.method,
            params={"kind": PENDING, "variance_spec": _variance_spec(resolved.variance)},
            active=False,
            report={"job_id": job.id, "request": stored_request},
        )
        try:
            with session.begin_nested():
                session.add(row)
                session.flush()
            return row, job
        except IntegrityError:
            continue  # another request took this version number: take the next one
    raise Conflict("Too many fuel-model versions are being created at once; try again.", code="busy")


# --- the job ---------------------------------------------------------------------------------------------


@dataclass
class _Dataset:
    frames: list[pd.DataFrame] = field(default_factory=list)
    used: list[int] = field(default_factory=list)
    skipped: list[dict[str, Any]] = field(default_factory=list)
    removed: dict[str, int] = field(default_factory=lambda: {r: 0 for r in signals.RULE_ORDER})
    rows_in: int = 0


def fleet_fuel_dataset(
    session: Session, storage: Storage, fleet_id: int, trip_ids: Sequence[int], needed: Sequence[str]
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """The fuel-model rows of the fleet's trips ``trip_ids`` (one group per driver) and where they came from.

    Returns (rows with the dataset columns, ``driver``, ``trip_id`` and ``litres_per_fm`` [l per mg/injection
    of a 1 s row]; provenance ``{trips_used, trips_skipped: [{trip_id, reason}], rows_in, rows_removed, n_rows,
    n_drivers}``). ``needed``: the columns the model reads (a trip without one of them is left out).
    """
    out = _Dataset()
    trips = {
        t.id: t
        for batch in _batches(sorted(set(trip_ids)))
        for t in session.scalars(select(Trip).where(Trip.fleet_id == fleet_id, Trip.id.in_(batch)))
    }
    cars: dict[int, tuple[Vehicle, Any, dict[str, object]] | str] = {}
    for trip_id in sorted(set(trip_ids)):
        trip = trips.get(trip_id)
        reason = None
        if trip is None:
            reason = "the trip was deleted after the fit was asked for"
        elif trip.driver_id is None:
            reason = "the trip has no driver, and the model's random effects are per driver"
        if reason is None:
            if trip.vehicle_id not in cars:
                car = session.get(Vehicle, trip.vehicle_id)
                try:
                    cars[trip.vehicle_id] = (
                        car,
                        vehicle.load_profile(car.profile),
                        upload_options(session, car),
                    )
                except (ValueError, KeyError, FileNotFoundError) as exc:
                    cars[trip.vehicle_id] = f"its vehicle has the unknown profile {car.profile!r} ({exc})"
            entry = cars[trip.vehicle_id]
            reason = entry if isinstance(entry, str) else _add_trip(out, storage, trip, *entry, needed)
        if reason is not None:
            out.skipped.append({"trip_id": trip_id, "reason": reason})
    data = pd.concat(out.frames, ignore_index=True) if out.frames else pd.DataFrame(columns=[GROUP])
    provenance = {
        "trips_used": out.used,
        "trips_skipped": out.skipped,
        "rows_in": out.rows_in,
        "rows_removed": out.removed,
        "n_rows": len(data),
        "n_drivers": int(data[GROUP].nunique()) if len(data) else 0,
    }
    return data, provenance


def _add_trip(out: _Dataset, storage: Storage, trip: Trip, car, profile, options, needed) -> str | None:
    """Add one trip's rows to ``out``; returns why it gives none, or None."""
    try:
        trace_df = read_stored_trace(storage, trip, options)
    except ScoringError as exc:
        return str(exc)
    try:
        ds = trip_fuel_dataset(trace_df, profile, driver_label(trip))
    except ValueError as exc:
        return f"no fuel-model dataset: {exc}"
    if ds.n_out == 0:
        removed = ", ".join(f"{k} {v}" for k, v in ds.removed.items() if v)
        return f"no fuel-model rows left after the filter rules (of {ds.n_in} seconds: {removed or 'none'})"
    missing = [c for c in needed if c not in ds.data.columns]
    if missing:
        return f"its data has no {', '.join(missing)} (no signal to derive it from)"
    rpm = ds.data["RPM"].to_numpy(dtype=float)
    litres_per_fm = signals.fuel_rate_lps_from_fm(
        np.ones_like(rpm), rpm, int(profile.cylinders), float(profile.fuel_density_g_per_l)
    )  # [l/s per mg/injection] × the 1 s row
    out.frames.append(ds.data.assign(trip_id=trip.id, **{RATE_COLUMN: litres_per_fm}))
    out.used.append(trip.id)
    out.rows_in += ds.n_in
    for rule, n in ds.removed.items():
        out.removed[rule] = out.removed.get(rule, 0) + int(n)
    return None


def _driver_id(label: str) -> int:
    return int(str(label).split(":", 1)[1])


def _driver_ids(labels: Sequence[str]) -> list[int]:
    return sorted(_driver_id(g) for g in labels)


def _report_json(result, request: dict[str, Any]) -> dict[str, Any]:
    """The engine's report with groups as driver ids and the split's rule, seed and share."""
    d = result.to_dict()
    split = d["split"]
    d["split"] = {
        "rule": SPLIT_RULE,
        "seed": int(request["seed"]),
        "calibration_share": float(request["calibration_share"]),
        **{
            side: {"driver_ids": _driver_ids(split[side]["groups"]), "n_rows": split[side]["n_rows"]}
            for side in ("calibration", "control")
        },
    }
    for side in ("calibration", "control"):
        metrics = d["validation"][side]
        metrics["n_drivers"] = metrics.pop("n_groups")
        metrics["err_aggr"] = sorted(
            ({"driver_id": _driver_id(r["group"]), "err_aggr": r["err_aggr"]} for r in metrics["err_aggr"]),
            key=lambda r: r["driver_id"],
        )
    return d


def _label(request: dict[str, Any]) -> str:
    """The requested model's name in the LRT tables: "model 42" for a thesis model as specified."""
    model = request.get("model")
    if model in lmm.MODELS and request.get("variance") == _variance_spec(lmm.MODELS[model].variance):
        return f"model {model}"
    return "requested model"


def run_fit(session: Session, storage: Storage, job_id: int) -> FuelModelVersion:
    """Fit the version of job ``job_id`` and store its params and report (module docstring); idempotent."""
    version = session.scalars(
        select(FuelModelVersion).where(FuelModelVersion.report["job_id"].as_integer() == job_id)
    ).first()
    if version is None:
        raise FitError(f"No fuel-model version belongs to job {job_id}.")
    if (version.params or {}).get("kind") != PENDING:
        return version  # fitted by an earlier run of this job
    t0 = time.perf_counter()
    request = dict(version.report["request"])
    formula = lmm.parse_formula(version.formula)
    variance = lmm.parse_variance(request.get("variance"))
    needed = list(formula.columns) + ([variance.covariate] if variance and variance.covariate else [])
    data, provenance = fleet_fuel_dataset(session, storage, version.fleet_id, request["trip_ids"], needed)
    n_drivers = provenance["n_drivers"]
    if n_drivers < MIN_DRIVERS:
        skipped = len(provenance["trips_skipped"])
        raise FitError(
            f"The chosen trips give fuel-model data for {n_drivers} driver(s) "
            f"({len(provenance['trips_used'])} trip(s) used, {skipped} without usable data); fitting on some "
            f"drivers and validating on others needs at least {MIN_DRIVERS}. Choose trips of more drivers."
        )
    try:
        result = fuel_model_report(
            data,
            formula,
            rng=np.random.default_rng(int(request["seed"])),
            method=version.method,
            variance=variance,
            calibration_fraction=float(request["calibration_share"]),
            rate_column=RATE_COLUMN,
            label=_label(request),
        )
    except ValueError as exc:
        raise FitError(f"The model could not be fitted to the calibration drivers' data: {exc}") from exc
    report = {
        "job_id": job_id,
        "request": request,
        "data": provenance,
        **_report_json(result, request),
        "seconds": time.perf_counter() - t0,
    }
    version.params = fuel_model_service.fuel_model_params(result.fit)
    version.report = json_safe(report)
    session.flush()
    return version


@register_handler(FIT_FUEL_MODEL, by_job_id=True)
def fit_fuel_model_job(session: Session, job_id: int, settings: Settings) -> None:
    """Job handler of ``fit_fuel_model``: fit the job's version with the storage of ``settings``."""
    run_fit(session, Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir), job_id)


# --- versions --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VersionView:
    """A stored version with its fit job (None for the built-in row and versions stored without a job)."""

    row: FuelModelVersion
    job: Job | None

    @property
    def builtin(self) -> bool:
        return self.row.method == fuel_model_service.BUILTIN_METHOD

    @property
    def fitted(self) -> bool:
        """Whether the version holds a model scoring can use."""
        return (self.row.params or {}).get("kind") != PENDING

    @property
    def status(self) -> str | None:
        return None if self.job is None else self.job.status

    @property
    def error(self) -> str | None:
        return None if self.job is None else self.job.error

    @property
    def request(self) -> dict[str, Any] | None:
        return (self.row.report or {}).get("request")

    @property
    def report(self) -> dict[str, Any] | None:
        """The full report once fitted (the stored JSON without its job id and request), else None."""
        report = self.row.report or {}
        if "fit" not in report:
            return None
        return {k: v for k, v in report.items() if k not in ("job_id", "request")}

    @property
    def variance(self) -> str | None:
        params = self.row.params or {}
        if "variance_spec" in params:
            return params["variance_spec"]
        return None if params.get("variance_power") is None else "power"

    @property
    def n_drivers(self) -> int | None:
        data = (self.row.report or {}).get("data")
        if data is not None:
            return data.get("n_drivers")
        return (self.row.params or {}).get("n_groups")

    @property
    def n_rows(self) -> int | None:
        data = (self.row.report or {}).get("data")
        if data is not None:
            return data.get("n_rows")
        return (self.row.params or {}).get("n_obs")

    @property
    def n_trips(self) -> int | None:
        data = (self.row.report or {}).get("data")
        return None if data is None else len(data.get("trips_used") or ())


def _job_id(row: FuelModelVersion) -> int | None:
    value = (row.report or {}).get("job_id")
    return None if value is None else int(value)


def _views(session: Session, rows: Sequence[FuelModelVersion]) -> list[VersionView]:
    ids = [j for j in (_job_id(r) for r in rows) if j is not None]
    jobs = {j.id: j for j in session.scalars(select(Job).where(Job.id.in_(ids)))} if ids else {}
    return [VersionView(r, jobs.get(_job_id(r))) for r in rows]


def list_versions(session: Session, principal: Principal) -> list[VersionView]:
    """The fleet's versions, newest first (the built-in row, version 0, once the fleet scored a trip)."""
    rows = session.scalars(
        select(FuelModelVersion)
        .where(FuelModelVersion.fleet_id == principal.fleet_id)
        .order_by(FuelModelVersion.version.desc())
    ).all()
    return _views(session, rows)


def get_version(session: Session, principal: Principal, version_id: int) -> VersionView:
    """The fleet's version ``version_id``, else NotFound (also for another fleet's id)."""
    row = session.scalars(
        select(FuelModelVersion).where(
            FuelModelVersion.id == version_id, FuelModelVersion.fleet_id == principal.fleet_id
        )
    ).first()
    if row is None:
        raise NotFound(f"Fuel model {version_id} not found.")
    return _views(session, [row])[0]


def activate_version(
    session: Session,
    principal: Principal,
    version_id: int,
    *,
    rescore: bool = False,
    dispatch: Dispatch | None = None,
) -> tuple[VersionView, list[int]]:
    """Make the version the fleet's one active model (module docstring); returns it and the re-scoring job ids.

    Raises NotFound (another fleet's or no such id) or Conflict ``not-fitted`` (its fit is queued, running or
    failed).
    """
    view = get_version(session, principal, version_id)
    row = view.row
    if not view.fitted:
        state = {"queued": "is still queued", "running": "is still running"}.get(
            view.status or "", f"failed: {view.error}" if view.status == "failed" else "has not run"
        )
        raise Conflict(
            f"Fuel model version {row.version} has no fitted model to activate: its fit job {state}.",
            code="not-fitted",
        )
    was_active = row.active
    session.execute(
        update(FuelModelVersion)
        .where(FuelModelVersion.fleet_id == principal.fleet_id)
        .values(active=FuelModelVersion.id == row.id)
        .execution_options(synchronize_session=False)
    )
    if not was_active:
        session.execute(
            update(FuelModelVersion)
            .where(FuelModelVersion.id == row.id)
            .values(activated_at=utcnow())
            .execution_options(synchronize_session=False)
        )
    session.flush()
    session.refresh(row)
    jobs = enqueue_rescoring(session, principal.fleet_id, dispatch=dispatch) if rescore else []
    return VersionView(row, view.job), jobs
