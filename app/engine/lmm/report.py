"""The full report of a mixed fuel model fitted on calibration drivers and validated on control drivers
(thesis §3.3: Tables 3–13, Figs. 18–21).

:func:`fuel_model_report` runs the thesis's workflow on the rows of a fuel-model dataset grouped by driver; every
statistic comes from the engine's own functions (:func:`~app.engine.lmm.validate.validate`,
:func:`~app.engine.lmm.fit.fit_lmm`, :func:`~app.engine.lmm.results.lrt`, ``LmmFit.icc``,
:func:`~app.engine.lmm.results.validation_metrics`):

1. **Split, fit, validate** (``validate``, Tables 12–13): drivers are split at random (seeded ``rng``) into a
   calibration group (``calibration_fraction`` of them, at least 2, at least 1 left over) and a control group
   (:func:`~app.engine.lmm.results.split_groups`: labels sorted, then ``rng.permutation``); the model is fitted
   on the calibration rows by the requested method; ERR_inst, RMSE, MAPE (eqs. 48–50) and ERR_aggr (eq. 51,
   per driver; C = Σ x·rate, the aggregated litres with the ``rate_column``) are computed on both groups —
   calibration rows with their drivers' BLUPs, control rows with the population prediction X β̂.
2. **Fixed effects** (Tables 3/5/10): estimate, SE, t = β̂/SE, p = 2·P(T_df > |t|) and the 95 % interval
   β̂ ± t_{0.975, df}·SE, with nlme's denominator degrees of freedom for one grouping level
   (``nlme:::getFixDF``): with N rows and G drivers, a term that varies within some driver is estimated in the
   residual stratum, df = N − G − (number of such terms); a term constant within every driver in the driver
   stratum, df = G − (number of such terms) − 1; the intercept gets the larger of the two.
3. **Likelihood-ratio tests** (Tables 7, 9): the model refitted by ML on the calibration rows against every
   model of :func:`nested_models` (also by ML, same rows): L.Ratio = 2(ℓ_big − ℓ_small) ~ χ²(df_big − df_small).
4. **ICC** of the null model ``y ~ 1 + (1 | group)`` by REML on the calibration rows: σ_b² / (σ_b² + σ²), the
   between-driver share (DESIGN.md errata: the thesis divides the residual variance instead).
5. **Diagnostics** for plots (Figs. 18–21): a histogram of the marginal residuals y − X β̂ (eq. 45), a seeded
   sample of at most ``max_points`` (conditional fitted value X β̂ + Z b̂, conditional residual, eq. 44) pairs,
   and the ECMF of ERR_inst and ERR_aggr of each group.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats as sps

from app.engine.lmm.fit import fit_lmm
from app.engine.lmm.formula import INTERCEPT, MODELS, Formula, VarPower, parse_formula, parse_variance
from app.engine.lmm.results import LmmFit, LrtResult, ValidationMetrics, lrt
from app.engine.lmm.validate import ValidationReport, validate

__all__ = [
    "Comparison",
    "FitReport",
    "NestedModel",
    "denominator_df",
    "ecmf",
    "fixed_effects_table",
    "fuel_model_report",
    "nested_models",
]

#: Relative tolerance of "constant within a driver" (nlme's ``const``: sqrt of the machine epsilon).
CONSTANT_TOL = math.sqrt(np.finfo(float).eps)
#: The thesis's named models tried as nested comparisons (46 = 42 with varPower of the fitted values).
THESIS_MODELS = ("40", "41", "42", "43", "46")
BOUNDARY_NOTE = (
    "tests a random-effect variance on the boundary of its range (SD = 0): the χ² p-value is conservative "
    "(about twice the exact mixture's)"
)


@dataclass(frozen=True)
class NestedModel:
    """A model compared with the requested one: its formula and variance function, and which side it is on.

    ``bigger``: True when it contains the requested model (the requested one is the small model of the test).
    """

    label: str
    formula: Formula
    variance: VarPower | None
    bigger: bool
    note: str = ""


@dataclass(frozen=True)
class Comparison:
    """One likelihood-ratio test (thesis Table 7): both models, their ML fits and the test, or why there is none.

    ``small`` / ``big``: (label, formula, variance function) of each side; ``small_fit`` / ``big_fit``: the ML
    fits (None where a fit failed); ``test``: ``lrt(small_fit, big_fit)``; ``error``: why not, in words.
    """

    label: str
    small: tuple[str, Formula, VarPower | None]
    big: tuple[str, Formula, VarPower | None]
    small_fit: LmmFit | None
    big_fit: LmmFit | None
    test: LrtResult | None
    note: str = ""
    error: str | None = None


@dataclass(frozen=True)
class FitReport:
    """Everything :func:`fuel_model_report` computed (module docstring).

    ``validation``: the split, the fit by the requested method on the calibration rows and both groups' metrics;
    ``calibration`` / ``control``: those groups' rows; ``fixed_df``: denominator df per fixed term [-];
    ``ml_fit``: the requested model by ML (the LRTs' base; the same object as ``validation.fit`` for ML);
    ``comparisons``: the LRTs; ``null_fit`` / ``null_error``: the ICC model or why it failed;
    ``diagnostics``: JSON-ready arrays for plots.
    """

    validation: ValidationReport
    calibration: pd.DataFrame
    control: pd.DataFrame
    calibration_fraction: float
    fixed_df: dict[str, int]
    ml_fit: LmmFit | None
    ml_error: str | None
    comparisons: tuple[Comparison, ...]
    null_fit: LmmFit | None
    null_error: str | None
    diagnostics: dict

    @property
    def fit(self) -> LmmFit:
        """The fitted model (requested method, calibration rows)."""
        return self.validation.fit

    def to_dict(self) -> dict:
        """JSON-ready report (NaN where a value is undefined; groups by their labels)."""
        v = self.validation
        return {
            "split": {
                "calibration_fraction": self.calibration_fraction,
                "calibration": {"groups": list(v.calibration_groups), "n_rows": len(self.calibration)},
                "control": {"groups": list(v.control_groups), "n_rows": len(self.control)},
            },
            "fit": _fit_table(v.fit, self.fixed_df),
            "lrt": [_comparison_dict(c) for c in self.comparisons],
            "icc": _icc_dict(self.null_fit, self.null_error),
            "validation": {
                "calibration": _metrics_dict(v.calibration),
                "control": _metrics_dict(v.control),
            },
            "diagnostics": self.diagnostics,
        }


def denominator_df(data: pd.DataFrame, formula: Formula) -> dict[str, int]:
    """nlme's denominator degrees of freedom of each fixed term for one grouping level (module docstring, 2.).

    Parameters
    ----------
    data : the rows the model is fitted to (formula columns and the group column)
    formula : the model
    """
    n, groups = len(data), data[formula.group].astype(str)
    g = int(groups.nunique())
    inner: dict[str, bool] = {}
    for term in formula.fixed:
        if term == INTERCEPT:
            continue
        x = data[term].to_numpy(dtype=np.float64)
        first = pd.Series(x).groupby(groups.to_numpy()).transform("first").to_numpy()
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.where(first == 0.0, np.abs(x), np.abs(x / first - 1.0))
        inner[term] = bool(np.any(rel >= CONSTANT_TOL))
    residual = n - g - sum(inner.values())
    between = g - sum(not v for v in inner.values())
    if INTERCEPT in formula.fixed:
        between -= 1
    else:
        residual += 1  # nlme adds one to the inner strata when there is no intercept
    out = {t: residual if v else between for t, v in inner.items()}
    if INTERCEPT in formula.fixed:
        out = {INTERCEPT: max(residual, between), **out}
    return {t: out[t] for t in formula.fixed}


def fixed_effects_table(fit: LmmFit, df: dict[str, int], level: float = 0.95) -> list[dict]:
    """Rows of the fixed-effects table: term, symbol β_j, estimate, SE, df, t, p, CI at ``level`` (Wald, t_df).

    Parameters
    ----------
    fit : a fitted model
    df : denominator degrees of freedom per fixed term (:func:`denominator_df`)
    level : confidence level of the interval [-]
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    rows = []
    for j, term in enumerate(fit.fixed_terms):
        est, se, d = fit.fixed_effects[term], fit.fixed_effects_se[term], int(df[term])
        ok = d > 0 and math.isfinite(se) and se > 0
        t = est / se if ok else math.nan
        p = float(2.0 * sps.t.sf(abs(t), d)) if ok else math.nan
        half = float(sps.t.ppf(0.5 + level / 2.0, d)) * se if ok else math.nan
        rows.append(
            {
                "term": term,
                "symbol": f"β{j}",
                "estimate": est,
                "se": se,
                "df": d,
                "t": t,
                "p": p,
                "ci_low": est - half,
                "ci_high": est + half,
                "standardized_beta": fit.standardized_betas.get(term) if term != INTERCEPT else None,
            }
        )
    return rows


def _fit_table(fit: LmmFit, df: dict[str, int]) -> dict:
    """The fit as the thesis's Tables 3/5/10 (+ Tables 4/6 standardised betas, 8/11 the matrix D)."""
    random_rows = []
    for j, term in enumerate(fit.random_terms):
        lo, hi = fit.random_sd_ci.get(term, (math.nan, math.nan))
        sd = fit.random_sd[term]
        random_rows.append(
            {
                "term": term,
                "symbol": f"√d{j + 1}{j + 1}",
                "sd": sd,
                "ci_low": lo,
                "ci_high": hi,
                "variance": sd**2,
            }
        )
    delta = None
    if fit.delta is not None:
        lo, hi = fit.delta_ci if fit.delta_ci is not None else (math.nan, math.nan)
        delta = {"estimate": fit.delta, "ci_low": lo, "ci_high": hi}
    return {
        "formula": str(fit.formula.text),
        "method": fit.method,
        "variance": None if fit.variance is None else str(fit.variance),
        "response": fit.response,
        "group": fit.group,
        "n_obs": fit.n_obs,
        "n_groups": fit.n_groups,
        "loglik": fit.loglik,
        "aic": fit.aic,
        "bic": fit.bic,
        "df": fit.df,
        "fixed_effects": fixed_effects_table(fit, df),
        "random_effects": random_rows,
        "random_cov": np.asarray(fit.random_cov, dtype=float).tolist(),
        "random_cor": np.asarray(fit.random_cor, dtype=float).tolist(),
        "sigma": {"estimate": fit.sigma, "ci_low": fit.sigma_ci[0], "ci_high": fit.sigma_ci[1]},
        "sigma2": fit.sigma**2,
        "delta": delta,
        "converged": fit.converged,
        "message": fit.message,
        "nit": fit.nit,
        "warnings": list(fit.warnings),
        "seconds": fit.seconds,
    }


def _variance_text(variance: VarPower | None) -> str | None:
    return None if variance is None else str(variance)


def _side(label: str, formula: Formula, variance: VarPower | None, fit: LmmFit | None) -> dict:
    return {
        "label": label,
        "formula": str(formula.text),
        "variance": _variance_text(variance),
        "df": None if fit is None else fit.df,
        "aic": math.nan if fit is None else fit.aic,
        "bic": math.nan if fit is None else fit.bic,
        "loglik": math.nan if fit is None else fit.loglik,
        "converged": None if fit is None else fit.converged,
    }


def _comparison_dict(c: Comparison) -> dict:
    t = c.test
    return {
        "label": c.label,
        "small": _side(*c.small, c.small_fit),
        "big": _side(*c.big, c.big_fit),
        "l_ratio": math.nan if t is None else t.l_ratio,
        "df_diff": None if t is None else t.df[1] - t.df[0],
        "p_value": math.nan if t is None else t.p_value,
        "note": c.note,
        "error": c.error,
    }


def _icc_dict(fit: LmmFit | None, error: str | None) -> dict:
    if fit is None:
        return {"formula": None, "method": "REML", "error": error}
    return {
        "formula": str(fit.formula.text),
        "method": fit.method,
        "intercept_sd": fit.random_sd[INTERCEPT],
        "sigma": fit.sigma,
        "icc": fit.icc,
        "n_obs": fit.n_obs,
        "n_groups": fit.n_groups,
        "error": None,
    }


def _share_below(values: np.ndarray, limit: float) -> float:
    v = values[np.isfinite(values)]
    return float(np.mean(v < limit)) if v.size else math.nan


def _metrics_dict(m: ValidationMetrics) -> dict:
    err = np.asarray(m.err_inst, dtype=float)
    aggr = np.array(list(m.err_aggr.values()), dtype=float)
    q = np.quantile(err, [0.5, 0.8, 0.9]) if err.size else np.full(3, math.nan)
    return {
        "n_rows": m.n_obs,
        "n_groups": len(m.err_aggr),
        "rmse": m.rmse,
        "mape": m.mape,
        "rmse_aggr": m.rmse_aggr,
        "mape_aggr": m.mape_aggr,
        "n_zero": m.n_zero,
        "err_inst_p50": float(q[0]),
        "err_inst_p80": float(q[1]),
        "err_inst_p90": float(q[2]),
        "share_err_inst_below_30pct": _share_below(err, 0.30),
        "share_err_aggr_below_8pct": _share_below(aggr, 0.08),
        "err_aggr": [{"group": g, "err_aggr": v} for g, v in m.err_aggr.items()],
    }


def ecmf(values: Sequence[float] | np.ndarray, max_points: int = 201) -> dict:
    """Empirical cumulative mass function F(x) = share of values ≤ x, at most ``max_points`` steps.

    ``x`` are sorted finite values at evenly spaced ranks (all of them when there are few), ``p`` = rank / n,
    so every (x, p) pair lies exactly on the ECMF; ``n`` counts the finite values.
    """
    if max_points < 2:
        raise ValueError(f"max_points must be >= 2, got {max_points!r}")
    v = np.sort(np.asarray(values, dtype=float)[np.isfinite(np.asarray(values, dtype=float))])
    n = v.size
    if n == 0:
        return {"x": [], "p": [], "n": 0}
    idx = (
        np.arange(n)
        if n <= max_points
        else np.unique(np.round(np.linspace(0, n - 1, max_points)).astype(int))
    )
    # ties: the ECMF at x is the share of values ≤ x, i.e. the last rank of that value
    last = np.searchsorted(v, v[idx], side="right")
    return {"x": v[idx].tolist(), "p": (last / n).tolist(), "n": int(n)}


def _histogram(values: np.ndarray, max_bins: int = 60) -> dict:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"edges": [], "counts": [], "n": 0}
    bins = int(min(max_bins, max(10, math.ceil(math.sqrt(v.size)))))
    counts, edges = np.histogram(v, bins=bins)
    return {"edges": edges.tolist(), "counts": counts.astype(int).tolist(), "n": int(v.size)}


def _diagnostics(
    fit: LmmFit, validation: ValidationReport, rng: np.random.Generator, max_points: int
) -> dict:
    resid_m = np.asarray(fit.residuals_marginal, dtype=float)
    fitted = np.asarray(fit.fitted, dtype=float)
    resid_c = np.asarray(fit.residuals_conditional, dtype=float)
    n = fitted.size
    idx = np.arange(n) if n <= max_points else np.sort(rng.choice(n, size=max_points, replace=False))
    return {
        "residual_histogram": {"residuals": "marginal", **_histogram(resid_m)},
        "residuals_vs_fitted": {
            "residuals": "conditional",
            "fitted": fitted[idx].tolist(),
            "residual": resid_c[idx].tolist(),
            "n_total": int(n),
        },
        "ecmf": {
            "err_inst": {
                "calibration": ecmf(validation.calibration.err_inst),
                "control": ecmf(validation.control.err_inst),
            },
            "err_aggr": {
                "calibration": ecmf(list(validation.calibration.err_aggr.values())),
                "control": ecmf(list(validation.control.err_aggr.values())),
            },
        },
    }


def _rebuilt(response: str, fixed, random, group: str, diagonal: bool) -> Formula:
    """A parsed formula of these terms (text in the thesis notation)."""
    return parse_formula(str(Formula(response, tuple(fixed), tuple(random), group, diagonal, "")))


def _key(formula: Formula, variance: VarPower | None) -> tuple:
    diagonal = formula.diagonal or len(formula.random) == 1
    return (
        formula.response,
        frozenset(formula.fixed),
        frozenset(formula.random),
        diagonal,
        formula.group,
        _variance_text(variance),
    )


def _n_params(formula: Formula, variance: VarPower | None) -> int:
    q = len(formula.random)
    diagonal = formula.diagonal or q == 1
    return len(formula.fixed) + (q if diagonal else q * (q + 1) // 2) + (variance is not None)


def _nests(small: Formula, small_var: VarPower | None, big: Formula, big_var: VarPower | None) -> bool:
    """Whether ``small`` is ``big`` with some parameters fixed (terms dropped, Δ diagonal, δ = 0)."""
    if (small.response, small.group) != (big.response, big.group):
        return False
    if not (set(small.fixed) <= set(big.fixed) and set(small.random) <= set(big.random)):
        return False
    if len(small.random) > 1 and not small.diagonal and big.diagonal:
        return False
    if small_var is not None and small_var != big_var:
        return False
    return _n_params(small, small_var) < _n_params(big, big_var)


def nested_models(formula: Formula, variance: VarPower | None, columns: Sequence[str]) -> list[NestedModel]:
    """The models the requested one is compared with by likelihood-ratio tests, in this order:

    - the thesis's models 40, 41, 42, 43, 46 (``MODELS``, grouped like ``formula``) nested in it or containing it,
      when ``columns`` hold their variables (e.g. Table 7: 41 vs 42, Table 9: 43 vs 42);
    - each non-intercept fixed term dropped in turn ("without x", R's ``drop1``);
    - the random intercept only, when the model has random slopes (a variance-component test: see the note);
    - the model with ``varPower`` of the fitted values when it has no variance function (46 vs 42), or without
      its variance function when it has one.

    Duplicates (the same terms, Δ structure and variance function) are listed once, under the first label.

    Parameters
    ----------
    formula, variance : the requested model
    columns : the data's column names
    """
    out: list[NestedModel] = []
    seen = {_key(formula, variance)}
    cols = set(columns)

    def add(m: NestedModel) -> None:
        k = _key(m.formula, m.variance)
        if k not in seen and set(m.formula.columns) <= cols:
            seen.add(k)
            out.append(m)

    for name in THESIS_MODELS:
        spec = MODELS[name]
        f = parse_formula(spec.formula)
        if f.response != formula.response:
            continue
        f = f.with_group(formula.group)
        if _nests(f, spec.variance, formula, variance):
            add(NestedModel(f"model {name}", f, spec.variance, False, _note(f, formula)))
        elif _nests(formula, variance, f, spec.variance):
            add(NestedModel(f"model {name}", f, spec.variance, True, _note(formula, f)))
    for term in formula.fixed:
        if term == INTERCEPT or len(formula.fixed) < 2:
            continue
        fixed = [t for t in formula.fixed if t != term]
        f = _rebuilt(formula.response, fixed, formula.random, formula.group, formula.diagonal)
        add(NestedModel(f"without {term}", f, variance, False))
    if INTERCEPT in formula.random and len(formula.random) > 1:
        f = _rebuilt(formula.response, formula.fixed, (INTERCEPT,), formula.group, True)
        add(NestedModel("random intercept only", f, variance, False, BOUNDARY_NOTE))
    if variance is None:
        add(NestedModel("with varPower(fitted)", formula, VarPower(None), True))
    else:
        add(NestedModel(f"without {variance}", formula, None, False))
    return out


def _note(small: Formula, big: Formula) -> str:
    return BOUNDARY_NOTE if set(small.random) < set(big.random) else ""


def _ml_fit(data: pd.DataFrame, formula: Formula, variance: VarPower | None) -> LmmFit:
    return fit_lmm(data, formula, method="ML", variance=variance, intervals=False)


def _compare(
    requested: LmmFit | None, requested_side: tuple, model: NestedModel, data: pd.DataFrame
) -> Comparison:
    """The LRT of the requested model's ML fit against ``model`` refitted by ML on the same rows."""
    other_side = (model.label, model.formula, model.variance)
    small_side, big_side = (requested_side, other_side) if model.bigger else (other_side, requested_side)
    label = f"{small_side[0]} vs {big_side[0]}"

    def result(small=None, big=None, test=None, error=None) -> Comparison:
        return Comparison(label, small_side, big_side, small, big, test, model.note, error)

    if requested is None:
        return result(error="the requested model could not be fitted by ML")
    try:
        other = _ml_fit(data, model.formula, model.variance)
    except ValueError as exc:
        kept = (requested, None) if model.bigger else (None, requested)
        return result(*kept, error=f"{model.label} could not be fitted: {exc}")
    small, big = (requested, other) if model.bigger else (other, requested)
    try:
        return result(small, big, lrt(small, big))
    except ValueError as exc:
        return result(small, big, error=str(exc))


def fuel_model_report(
    data: pd.DataFrame,
    formula: Formula | str,
    *,
    rng: np.random.Generator,
    method: str = "REML",
    variance: VarPower | str | None = None,
    calibration_fraction: float = 0.5,
    rate_column: str | None = None,
    max_points: int = 2000,
    label: str = "requested model",
) -> FitReport:
    """Fit on a seeded calibration share of the drivers, validate on the rest, and compute the thesis's tables.

    Parameters
    ----------
    data : fuel-model dataset (formula columns, the group column, and ``rate_column`` if given)
    formula : model formula in the thesis notation
    rng : random generator: the driver split first, then the sample of residual points
    method : ``"REML"`` or ``"ML"`` for the reported fit (the LRTs always use ML)
    variance : None, ``"power"``, ``"power:COLUMN"`` or a :class:`VarPower`
    calibration_fraction : share of drivers in the calibration group [-]
    rate_column : column turning the response into the aggregated quantity per row (ERR_aggr), e.g. litres per
        (mg/injection) of a 1 s row [l per mg]; default the response itself
    max_points : most (fitted, residual) pairs kept for the scatter plot [-]
    label : the requested model's name in the LRT tables (e.g. "model 42")
    """
    f = formula if isinstance(formula, Formula) else parse_formula(formula)
    var = parse_variance(variance) if isinstance(variance, str) or variance is None else variance
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points!r}")
    report = validate(
        data,
        f,
        rng=rng,
        method=method,
        variance=var,
        calibration_fraction=calibration_fraction,
        rate_column=rate_column,
    )
    labels = data[f.group].astype(str)
    in_cal = labels.isin(report.calibration_groups).to_numpy()
    d_cal, d_ctl = data.loc[in_cal], data.loc[~in_cal]
    ml_fit, ml_error = None, None
    if report.fit.method == "ML":
        ml_fit = report.fit
    else:
        try:
            ml_fit = _ml_fit(d_cal, f, var)
        except ValueError as exc:
            ml_error = str(exc)
    requested = (label, f, var)
    comparisons = tuple(_compare(ml_fit, requested, m, d_cal) for m in nested_models(f, var, data.columns))
    null_fit, null_error = None, None
    try:
        null = parse_formula(f"{f.response} ~ 1 + (1 | {f.group})")
        null_fit = fit_lmm(d_cal, null, method="REML", intervals=False)
    except ValueError as exc:
        null_error = str(exc)
    return FitReport(
        validation=report,
        calibration=d_cal,
        control=d_ctl,
        calibration_fraction=float(calibration_fraction),
        fixed_df=denominator_df(d_cal, f),
        ml_fit=ml_fit,
        ml_error=ml_error,
        comparisons=comparisons,
        null_fit=null_fit,
        null_error=null_error,
        diagnostics=_diagnostics(report.fit, report, rng, max_points),
    )
