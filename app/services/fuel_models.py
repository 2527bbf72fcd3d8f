"""Fuel-model use cases: the fleet's active model, stored fitted versions, and drivers' accumulated statistics.

Stored params (``fuel_models.params``, JSON) come in two kinds:

- ``"kind": "lmm"`` — an ``app.engine.lmm.LmmFit`` as written by :func:`fuel_model_params`: its ``to_dict()``
  plus what a BLUP needs (``theta``, ``fixed_terms``, ``random_terms``, ``group``, ``random_cov``, ...).
  :func:`fuel_model_from_params` rebuilds an ``LmmFit`` whose ``predict`` and ``lmm.blup`` equal the
  original's, so ``pipeline.score_trip`` estimates each driver's random effects from their statistics.
  A JSON written by ``ecoleaf fit-model --json`` (fixed effects, random SDs/correlations and σ, no θ) is
  accepted too: θ is rebuilt from the relative covariance Δ = D/σ² (``LmmParams.from_delta``).
- ``"kind": "linear"`` — an ``app.engine.fuel_models.LinearFuelModel`` (fixed effects, D, σ): scored with
  zero random effects (the population model), like the thesis default.

A fleet without an active fitted model is scored with ``fuel_models.thesis_default_model()`` (model 42,
Tables 5 and 8). That use is recorded as the fleet's *built-in* row, version 0, method ``thesis-default``,
never active, so driver statistics and effects computed while it was in use have a model row to belong
to (and a first fleet fit of model 42 can reduce them).

Driver statistics are kept per driver and fuel model in two tables, both holding a serialised
``GroupStats.to_dict()`` (``GroupStats.from_dict(row.stats)`` reads them):

- ``driver_trip_stats``: one row per scored trip, that trip's own share (UNIQUE driver, model, trip);
- ``driver_stats``: the driver's total, the sum of those rows (its size does not grow with the trips).

Scoring a trip upserts its row and updates the total as total − old share + new share, under a lock of
the total's row (PostgreSQL ``FOR UPDATE``; SQLite: a no-op UPDATE takes the write lock first), so
re-scoring replaces a share instead of adding it twice and concurrent trips of one driver both count.
The total is recomputed from the rows only when that is not possible (the formula's columns changed,
the total is unreadable, or its n is not the rows' Σ n). ``driver_stats_excluding`` is the total minus
one trip's row. Deleting a trip takes its shares out of the totals (:func:`remove_trip_stats`, called by
``app.services.trips.delete_trip``); n is clamped at 0 and an emptied total is reset to zeros.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.engine import fuel_models as engine_fuel_models
from app.engine import lmm
from app.engine.lmm.formula import INTERCEPT
from app.engine.lmm.params import LmmParams
from app.engine.lmm.stats import stat_columns
from app.models import DriverStats, DriverTripStats, FuelModelVersion
from app.serialize import json_safe

BUILTIN_VERSION = 0
BUILTIN_METHOD = "thesis-default"
BUILTIN_FORMULA = lmm.MODELS["42"].formula
"""The formula of the thesis default model (42); its statistics are what a first fleet fit would use."""


def _num(x: Any) -> float:
    return math.nan if x is None else float(x)


def _variance_spec(variance: lmm.VarPower | None) -> str | None:
    if variance is None:
        return None
    return "power" if variance.covariate is None else f"power:{variance.covariate}"


def fuel_model_params(model: Any) -> dict[str, Any]:
    """JSON-ready params of an ``LmmFit`` or a ``LinearFuelModel`` (the inverse of :func:`fuel_model_from_params`).

    Parameters
    ----------
    model : lmm.LmmFit or fuel_models.LinearFuelModel
    """
    if isinstance(model, lmm.LmmFit):
        out = dict(model.to_dict())
        out.update(
            kind="lmm",
            variance_spec=_variance_spec(model.variance),
            response=model.response,
            fixed_terms=list(model.fixed_terms),
            random_terms=list(model.random_terms),
            group=model.group,
            theta=np.asarray(model.theta, dtype=float).tolist(),
            random_cov=np.asarray(model.random_cov, dtype=float).tolist(),
            cov_fixed=np.asarray(model.cov_fixed, dtype=float).tolist(),
            groups=list(model.groups),
            blups={g: np.asarray(b, dtype=float).tolist() for g, b in model.blups.items()},
            history=[list(h) for h in model.history],
        )
        return json_safe(out)
    if isinstance(model, engine_fuel_models.LinearFuelModel):
        return json_safe(
            {
                "kind": "linear",
                "response": model.response,
                "fixed_terms": list(model.fixed_terms),
                "fixed_effects": dict(zip(model.fixed_terms, model.beta)),
                "random_terms": list(model.random_terms),
                "random_cov": [list(r) for r in model.random_cov],
                "sigma": model.sigma,
                "variance_power": model.variance_power,
                "label": model.label,
            }
        )
    raise ValueError(
        f"model must be an lmm.LmmFit or a fuel_models.LinearFuelModel, got {type(model).__name__}"
    )


def _random_cov(params: Mapping[str, Any], terms: tuple[str, ...]) -> np.ndarray:
    q = len(terms)
    if params.get("random_cov") is not None:
        cov = np.array([[_num(x) for x in row] for row in params["random_cov"]], dtype=float).reshape(q, q)
        return cov
    sd_map = params.get("random_sd") or {}
    sd = np.array([_num(sd_map.get(t)) for t in terms], dtype=float)
    cor = params.get("random_cor")
    cor_m = np.eye(q) if cor is None else np.array([[_num(x) for x in row] for row in cor], dtype=float)
    if cor_m.shape != (q, q) or not np.all(np.isfinite(cor_m)):
        cor_m = np.eye(q)
    return sd[:, None] * sd[None, :] * cor_m


def _linear_from_params(formula: lmm.Formula | None, params: Mapping[str, Any], label: str):
    fixed = params.get("fixed_effects")
    if not isinstance(fixed, Mapping) or not fixed:
        raise ValueError("fuel model params need a non-empty 'fixed_effects' object {term: value}")
    terms = tuple(params.get("fixed_terms") or fixed)
    random_terms = tuple(params.get("random_terms") or (params.get("random_sd") or {}))
    cov = _random_cov(params, random_terms) if random_terms else np.zeros((0, 0))
    response = str(params.get("response") or (formula.response if formula is not None else "FM"))
    vp = params.get("variance_power")
    return engine_fuel_models.LinearFuelModel(
        response=response,
        fixed_terms=terms,
        beta=tuple(float(fixed[t]) for t in terms),
        random_terms=random_terms,
        random_cov=tuple(tuple(float(x) for x in row) for row in np.nan_to_num(cov)),
        sigma=_num(params.get("sigma")),
        variance_power=None if vp is None else float(vp),
        label=str(params.get("label") or label),
    )


def _pairs(d: Mapping[str, Any] | None) -> dict[str, tuple[float, float]]:
    return {str(k): (_num(v[0]), _num(v[1])) for k, v in (d or {}).items() if v is not None}


def fuel_model_from_params(formula: str, params: Mapping[str, Any], *, label: str = "stored model") -> Any:
    """An engine fuel model from stored params (module docstring).

    Returns an ``lmm.LmmFit`` (the driver's BLUP is then estimated by ``pipeline.score_trip``) when the params
    give θ, or random SDs with σ > 0; else a ``fuel_models.LinearFuelModel`` (population model).

    Parameters
    ----------
    formula : str
        The model's formula in the thesis notation, e.g. ``"FM ~ 1 + v2 + acc + GasPedal + (1 + acc || driver)"``.
    params : mapping
        Stored params (:func:`fuel_model_params`, or the JSON of ``ecoleaf fit-model --json``).
    label : str
        Name used for a linear model without one.
    """
    if not isinstance(params, Mapping):
        raise TypeError(f"params must be a mapping, got {type(params).__name__}")
    kind = params.get("kind")
    text = str(params.get("formula") or formula or "")
    if kind == "linear":
        parsed = lmm.parse_formula(text) if "|" in text else None
        return _linear_from_params(parsed, params, label)
    try:
        parsed = lmm.parse_formula(text)
    except ValueError:
        if kind == "lmm":
            raise
        return _linear_from_params(None, params, label)
    fixed = params.get("fixed_effects")
    if not isinstance(fixed, Mapping) or not fixed:
        raise ValueError("fuel model params need a non-empty 'fixed_effects' object {term: value}")
    fixed_terms = tuple(params.get("fixed_terms") or parsed.fixed)
    random_terms = tuple(params.get("random_terms") or parsed.random)
    missing = [t for t in fixed_terms if t not in fixed]
    if missing:
        raise ValueError(f"fixed_effects lacks the term(s) {missing} of formula {text!r}")
    if random_terms != parsed.random:
        raise ValueError(f"random_terms {random_terms} do not match formula {text!r} ({parsed.random})")
    if not random_terms:
        return _linear_from_params(parsed, params, label)
    sigma = _num(params.get("sigma"))
    cov = _random_cov(params, random_terms)
    layout = LmmParams(len(random_terms), parsed.diagonal)
    if params.get("theta") is not None:
        theta = np.array([_num(x) for x in params["theta"]], dtype=float)
    elif math.isfinite(sigma) and sigma > 0 and np.all(np.isfinite(cov)):
        theta = layout.from_delta(cov / sigma**2)
    else:
        return _linear_from_params(parsed, params, label)
    if theta.shape != (layout.n_theta,) or not np.all(np.isfinite(theta)):
        raise ValueError(
            f"theta must hold {layout.n_theta} finite numbers for {text!r}, got {params.get('theta')!r}"
        )
    q, p = len(random_terms), len(fixed_terms)
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        cor = cov / (sd[:, None] * sd[None, :])
    cor = np.where(np.isfinite(cor), cor, np.eye(q))
    cov_fixed = params.get("cov_fixed")
    cov_fixed_m = (
        np.array([[_num(x) for x in row] for row in cov_fixed], dtype=float)
        if cov_fixed is not None
        else np.full((p, p), np.nan)
    )
    delta_ci = params.get("delta_ci")
    return lmm.LmmFit(
        formula=parsed,
        method=str(params.get("method") or "REML"),
        variance=lmm.parse_variance(params.get("variance_spec")),
        response=str(params.get("response") or parsed.response),
        fixed_terms=fixed_terms,
        random_terms=random_terms,
        group=str(params.get("group") or parsed.group),
        fixed_effects={t: float(fixed[t]) for t in fixed_terms},
        fixed_effects_se={str(k): _num(v) for k, v in (params.get("fixed_effects_se") or {}).items()},
        cov_fixed=cov_fixed_m,
        random_cov=cov,
        random_cor=cor,
        random_sd=dict(zip(random_terms, (float(s) for s in sd))),
        random_sd_ci=_pairs(params.get("random_sd_ci")),
        sigma=sigma,
        sigma_ci=tuple(_num(x) for x in (params.get("sigma_ci") or (None, None))),
        delta=None if params.get("delta") is None else float(params["delta"]),
        delta_ci=None if delta_ci is None else (_num(delta_ci[0]), _num(delta_ci[1])),
        loglik=_num(params.get("loglik")),
        aic=_num(params.get("aic")),
        bic=_num(params.get("bic")),
        df=int(params.get("df") or 0),
        n_obs=int(params.get("n_obs") or 0),
        n_groups=int(params.get("n_groups") or 0),
        groups=tuple(params.get("groups") or ()),
        blups={
            str(g): np.array([_num(x) for x in b], dtype=float)
            for g, b in (params.get("blups") or {}).items()
        },
        residuals_marginal=None,
        residuals_conditional=None,
        fitted=None,
        standardized_betas={str(k): _num(v) for k, v in (params.get("standardized_betas") or {}).items()},
        theta=theta,
        converged=bool(params.get("converged", True)),
        message=str(params.get("message") or "rebuilt from stored params"),
        nit=int(params.get("nit") or 0),
        warnings=tuple(params.get("warnings") or ()),
        seconds=_num(params.get("seconds")) if params.get("seconds") is not None else 0.0,
        history=tuple((float(a), float(b)) for a, b in (params.get("history") or ())),
    )


@dataclass(frozen=True)
class ActiveFuelModel:
    """The model a fleet's trips are scored with: its row, the engine model, and whether it is the built-in."""

    row: FuelModelVersion
    model: Any
    builtin: bool

    @property
    def formula(self) -> str:
        """Formula whose sufficient statistics are kept for drivers under this model."""
        return self.row.formula


def builtin_fuel_model(session: Session, fleet_id: int) -> FuelModelVersion:
    """The fleet's built-in row (version 0, the thesis default model 42), created on first use."""
    query = select(FuelModelVersion).where(
        FuelModelVersion.fleet_id == fleet_id, FuelModelVersion.version == BUILTIN_VERSION
    )
    row = session.scalars(query).first()
    if row is not None:
        return row
    row = FuelModelVersion(
        fleet_id=fleet_id,
        version=BUILTIN_VERSION,
        formula=BUILTIN_FORMULA,
        method=BUILTIN_METHOD,
        params=fuel_model_params(engine_fuel_models.thesis_default_model()),
        active=False,
    )
    try:
        with session.begin_nested():
            session.add(row)
            session.flush()
    except IntegrityError:
        # another worker created it first
        row = session.scalars(query).first()
        if row is None:
            raise
    return row


def active_fuel_model(session: Session, fleet_id: int) -> ActiveFuelModel:
    """The fleet's active fitted model, else the built-in thesis default (recorded as the fleet's version 0)."""
    row = session.scalars(
        select(FuelModelVersion)
        .where(FuelModelVersion.fleet_id == fleet_id, FuelModelVersion.active.is_(True))
        .order_by(FuelModelVersion.version.desc())
    ).first()
    if row is None or row.method == BUILTIN_METHOD:
        row = row or builtin_fuel_model(session, fleet_id)
        return ActiveFuelModel(row=row, model=engine_fuel_models.thesis_default_model(), builtin=True)
    model = fuel_model_from_params(row.formula, row.params or {}, label=f"fleet model v{row.version}")
    return ActiveFuelModel(row=row, model=model, builtin=False)


def linear_formula(model: engine_fuel_models.LinearFuelModel, group: str = "driver") -> str:
    """The thesis-notation formula of a linear model's terms, e.g. ``FM ~ 1 + v2 + (1 + acc || driver)``."""

    def side(terms: tuple[str, ...]) -> str:
        return " + ".join("1" if t == INTERCEPT else t for t in terms)

    fixed = side(model.fixed_terms) if INTERCEPT in model.fixed_terms else "0 + " + side(model.fixed_terms)
    if not model.random_terms:
        return f"{model.response} ~ {fixed}"
    return f"{model.response} ~ {fixed} + ({side(model.random_terms)} || {group})"


def store_fuel_model(
    session: Session, fleet_id: int, model: Any, *, activate: bool = True, method: str | None = None
) -> FuelModelVersion:
    """Store ``model`` (an ``LmmFit`` or ``LinearFuelModel``) as the fleet's next immutable version.

    With ``activate`` the new version becomes the only active one of the fleet.
    """
    params = fuel_model_params(model)
    if isinstance(model, lmm.LmmFit):
        formula, default_method = str(model.formula.text), model.method
    else:
        formula, default_method = linear_formula(model), "fixed"
    version = (
        session.scalar(
            select(func.max(FuelModelVersion.version)).where(FuelModelVersion.fleet_id == fleet_id)
        )
        or 0
    ) + 1
    if activate:
        session.execute(
            update(FuelModelVersion)
            .where(FuelModelVersion.fleet_id == fleet_id, FuelModelVersion.active.is_(True))
            .values(active=False)
        )
    row = FuelModelVersion(
        fleet_id=fleet_id,
        version=version,
        formula=formula,
        method=method or default_method,
        params=params,
        active=activate,
    )
    session.add(row)
    session.flush()
    return row


# --- drivers' accumulated statistics ----------------------------------------------------------------------


def _stats_of(d: Mapping[str, Any], columns: tuple[str, ...]) -> lmm.GroupStats:
    return lmm.GroupStats(
        columns, np.asarray(d["crossprod"], dtype=float), int(d["n"]), float(d.get("sum_log_w", 0.0))
    )


def _zero_stats(columns: tuple[str, ...]) -> lmm.GroupStats:
    k = len(columns)
    return lmm.GroupStats(columns, np.zeros((k, k)), 0)


def _stored_stats(d: Mapping[str, Any] | None, columns: tuple[str, ...]) -> lmm.GroupStats | None:
    """A stored serialised GroupStats if it is over ``columns`` and readable, else None."""
    if not d or not columns or tuple(d.get("columns") or ()) != columns:
        return None
    try:
        return _stats_of(d, columns)
    except (KeyError, TypeError, ValueError):
        return None


def _minus(total: lmm.GroupStats, share: lmm.GroupStats) -> lmm.GroupStats:
    """``total`` without ``share``; n clamped at 0, and zeros once nothing is left (no floating residue)."""
    n = total.n - share.n
    if n <= 0:
        return _zero_stats(total.columns)
    return lmm.GroupStats(
        total.columns, total.crossprod - share.crossprod, n, total.sum_log_w - share.sum_log_w
    )


def _stats_row(
    session: Session, driver_id: int, fuel_model_id: int, *, lock: bool = False
) -> DriverStats | None:
    query = select(DriverStats).where(
        DriverStats.driver_id == driver_id, DriverStats.fuel_model_id == fuel_model_id
    )
    if lock:
        # FOR UPDATE (PostgreSQL) serialises concurrent trips of one driver; populate_existing refreshes a row
        # this session read before, so the share is added to the latest committed total
        query = query.with_for_update().execution_options(populate_existing=True)
    return session.scalars(query).first()


def _share_row(
    session: Session, driver_id: int, fuel_model_id: int, trip_id: int, *, fresh: bool = False
) -> DriverTripStats | None:
    query = select(DriverTripStats).where(
        DriverTripStats.driver_id == driver_id,
        DriverTripStats.fuel_model_id == fuel_model_id,
        DriverTripStats.trip_id == trip_id,
    )
    if fresh:
        query = query.execution_options(populate_existing=True)
    return session.scalars(query).first()


def _shares_n(session: Session, driver_id: int, fuel_model_id: int) -> int:
    """Σ n over the driver's trip shares under the model (a consistency check of the stored total's n)."""
    return int(
        session.scalar(
            select(func.coalesce(func.sum(DriverTripStats.n), 0)).where(
                DriverTripStats.driver_id == driver_id, DriverTripStats.fuel_model_id == fuel_model_id
            )
        )
    )


def _recomputed_total(
    session: Session, driver_id: int, fuel_model_id: int, columns: tuple[str, ...]
) -> lmm.GroupStats:
    """The sum of all trip shares over ``columns`` (trip-id order); shares over other columns are deleted.

    ``columns`` empty (not known from the total or a new share): the columns of the latest trip's share.
    """
    rows = session.scalars(
        select(DriverTripStats)
        .where(DriverTripStats.driver_id == driver_id, DriverTripStats.fuel_model_id == fuel_model_id)
        .order_by(DriverTripStats.trip_id)
        .execution_options(populate_existing=True)
    ).all()
    if not columns and rows:
        columns = tuple((rows[-1].stats or {}).get("columns") or ())
    total = _zero_stats(columns)
    for r in rows:
        share = _stored_stats(r.stats, columns)
        if share is None:
            # a share over other columns (the formula changed under the same model row): restart without it
            session.delete(r)
        else:
            total = total + share
    session.flush()
    return total


def stats_of_total(row: DriverStats | None, formula: str) -> lmm.GroupStats | None:
    """The statistics a driver's total row holds over ``formula``'s columns (as :func:`save_driver_trip_stats`
    returns it); None without a row, over other columns, or with nothing in it (n = 0)."""
    if row is None:
        return None
    total = _stored_stats(row.stats, stat_columns(lmm.parse_formula(formula)))
    return total if total is not None and total.n > 0 else None


def driver_stats_excluding(
    session: Session, driver_id: int, fuel_model_id: int, formula: str, exclude_trip_id: int | None = None
) -> lmm.GroupStats | None:
    """The driver's accumulated statistics under a model, without the share of trip ``exclude_trip_id``.

    The stored total minus that trip's row (two rows read, however many trips the driver has). Returns
    None when the driver has no statistics (or none over the formula's columns) besides that trip.
    """
    row = _stats_row(session, driver_id, fuel_model_id)
    total = stats_of_total(row, formula)
    if total is None:
        return None
    columns = total.columns
    if exclude_trip_id is not None:
        share_row = _share_row(session, driver_id, fuel_model_id, exclude_trip_id)
        share = None if share_row is None else _stored_stats(share_row.stats, columns)
        if share is not None:
            total = _minus(total, share)
    return total if total.n > 0 else None


def save_driver_trip_stats(
    session: Session, driver_id: int, fuel_model_id: int, trip_id: int, trip_stats: lmm.GroupStats | None
) -> DriverStats | None:
    """Set trip ``trip_id``'s share of the driver's statistics (None removes it) and refresh the total.

    The share is an upsert of its ``driver_trip_stats`` row; the total becomes total − old share + new
    share. It is recomputed from all rows instead when it cannot be updated so: the columns changed (shares
    over other columns are then dropped), the stored total is unreadable, or its n differs from the rows'
    (a share went missing, e.g. a trip row deleted without :func:`remove_trip_stats`).
    """
    if session.get_bind().dialect.name == "sqlite":
        # SQLite has no FOR UPDATE: a no-op UPDATE takes the database write lock before the total is read,
        # so two workers scoring trips of one driver cannot both add to the same old total
        session.execute(
            update(DriverStats)
            .where(DriverStats.driver_id == driver_id, DriverStats.fuel_model_id == fuel_model_id)
            .values(n=DriverStats.n)
            .execution_options(synchronize_session=False)
        )
    row = _stats_row(session, driver_id, fuel_model_id, lock=True)
    # the total's row lock also guards the driver's share rows: every writer of them takes it first
    share_row = _share_row(session, driver_id, fuel_model_id, trip_id, fresh=True)
    if row is None:
        if trip_stats is None:
            if share_row is not None:
                session.delete(share_row)
                session.flush()
            return None
        row = DriverStats(driver_id=driver_id, fuel_model_id=fuel_model_id, stats={}, n=0)
        try:
            with session.begin_nested():
                session.add(row)
                session.flush()
        except IntegrityError:
            # another worker created it first; wait for its lock, then read its shares again
            row = _stats_row(session, driver_id, fuel_model_id, lock=True)
            if row is None:
                raise
            share_row = _share_row(session, driver_id, fuel_model_id, trip_id, fresh=True)
    columns = trip_stats.columns if trip_stats is not None else tuple((row.stats or {}).get("columns") or ())
    total = _stored_stats(row.stats, columns)
    old = None if share_row is None else _stored_stats(share_row.stats, columns)
    incremental = (
        total is not None
        and (share_row is None or old is not None)
        and total.n == _shares_n(session, driver_id, fuel_model_id)
    )
    if trip_stats is None:
        if share_row is not None:
            session.delete(share_row)
    else:
        share = json_safe(trip_stats.to_dict())
        if share_row is None:
            session.add(
                DriverTripStats(
                    driver_id=driver_id,
                    fuel_model_id=fuel_model_id,
                    trip_id=trip_id,
                    stats=share,
                    n=int(trip_stats.n),
                )
            )
        else:
            share_row.stats, share_row.n = share, int(trip_stats.n)
    session.flush()
    if incremental:
        if old is not None:
            total = _minus(total, old)
        if trip_stats is not None:
            total = total + trip_stats
    else:
        total = _recomputed_total(session, driver_id, fuel_model_id, columns)
    row.stats = json_safe(total.to_dict())
    row.n = int(total.n)
    session.flush()
    return row


def remove_trip_stats(session: Session, trip_id: int) -> int:
    """Take trip ``trip_id``'s shares out of its drivers' totals (call before deleting the trip row).

    Returns the number of shares removed (one per driver and fuel model the trip was scored under).
    """
    keys = session.execute(
        select(DriverTripStats.driver_id, DriverTripStats.fuel_model_id)
        .where(DriverTripStats.trip_id == trip_id)
        .order_by(DriverTripStats.driver_id, DriverTripStats.fuel_model_id)
    ).all()
    for driver_id, fuel_model_id in keys:
        save_driver_trip_stats(session, driver_id, fuel_model_id, trip_id, None)
    return len(keys)


def random_effects_record(
    model: Any, effects: np.ndarray | None, stats: lmm.GroupStats | None, trip_id: int
) -> dict[str, Any]:
    """What ``driver_effects.effects`` stores: terms, values, how they were obtained, rows behind them."""
    terms = list(getattr(model, "random_terms", ()))
    is_lmm = isinstance(model, lmm.LmmFit)
    values = None if effects is None else [float(x) for x in np.asarray(effects, dtype=float)]
    intercept = None
    if values is not None and INTERCEPT in terms:
        intercept = values[terms.index(INTERCEPT)]
    note = None
    if is_lmm and model.variance is not None:
        note = (
            "varPower fit: the BLUP uses unweighted statistics of the driver's data (an approximation; "
            "exact only for homoscedastic fits)"
        )
    return json_safe(
        {
            "note": note,
            "terms": terms,
            "values": values,
            "intercept": intercept,
            "method": "blup" if is_lmm and stats is not None else "population (zero random effects)",
            "n_obs": None if stats is None else int(stats.n),
            "last_trip_id": trip_id,
        }
    )
