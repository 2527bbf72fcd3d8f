"""Results of a linear mixed-model fit and what is computed from them (thesis eqs. 33, 40, 44–45, 48–51, Table 7).

* ``LmmFit.predict``: X·β (+ Z·b for a given random-effects vector b), the fuel-model contract;
* marginal residuals y − Xβ̂ (eq. 45) and conditional residuals y − Xβ̂ − Zb̂ (eq. 44);
* ICC of the null model (eq. 40 follow-up, DESIGN.md errata): σ_b² / (σ_b² + σ²), the between-driver share;
* ``blup``: b̂ = (Δ⁻¹ + ZᵀWZ)⁻¹ ZᵀW(y − Xβ̂) for one driver from the population fit and its accumulated statistics;
* ``lrt``: likelihood-ratio test of nested ML fits, L.Ratio = 2(ℓ_big − ℓ_small) ~ χ²(df_big − df_small).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy import stats as sps

from app.engine.lmm.formula import INTERCEPT, Formula, VarPower
from app.engine.lmm.params import LmmParams
from app.engine.lmm.stats import GroupStats, design, stat_columns


@dataclass(frozen=True)
class LmmFit:
    """A fitted linear mixed model (frozen; nothing mutates it).

    Units: fixed effects in response units per regressor unit (FM [mg/injection] for the thesis models); random
    SDs likewise; ``sigma`` in response units; ``delta`` [-]; ``seconds`` [s] of the fit.
    ``random_sd_ci``/``sigma_ci``/``delta_ci`` are nlme ``intervals()``-style 95 % intervals from the approximate
    Hessian of the (RE)ML criterion in (log SDs, log σ, δ). ``theta`` is the optimiser vector (see params.py).
    ``history`` lists (δ, logLik) after each covariate update of ``varPower(~fitted(.))``.
    """

    formula: Formula
    method: str
    variance: VarPower | None
    response: str
    fixed_terms: tuple[str, ...]
    random_terms: tuple[str, ...]
    group: str
    fixed_effects: dict[str, float]
    fixed_effects_se: dict[str, float]
    cov_fixed: np.ndarray
    random_cov: np.ndarray
    random_cor: np.ndarray
    random_sd: dict[str, float]
    random_sd_ci: dict[str, tuple[float, float]]
    sigma: float
    sigma_ci: tuple[float, float]
    delta: float | None
    delta_ci: tuple[float, float] | None
    loglik: float
    aic: float
    bic: float
    df: int
    n_obs: int
    n_groups: int
    groups: tuple[str, ...]
    blups: dict[str, np.ndarray]
    residuals_marginal: np.ndarray | None
    residuals_conditional: np.ndarray | None
    fitted: np.ndarray | None
    standardized_betas: dict[str, float]
    theta: np.ndarray
    converged: bool
    message: str
    nit: int
    warnings: tuple[str, ...] = field(default_factory=tuple)
    seconds: float = 0.0
    history: tuple[tuple[float, float], ...] = ()

    @property
    def beta(self) -> np.ndarray:
        """Fixed effects as an array ordered as ``fixed_terms``."""
        return np.array([self.fixed_effects[t] for t in self.fixed_terms])

    @property
    def icc(self) -> float:
        """Between-group share of the variance of a random-intercept-only model: σ_b² / (σ_b² + σ²)."""
        if self.random_terms != (INTERCEPT,):
            raise ValueError(
                f"ICC is defined for the null model (1 | {self.group}); random terms are {self.random_terms}"
            )
        vb = self.random_sd[INTERCEPT] ** 2
        return vb / (vb + self.sigma**2)

    def predict(self, data: pd.DataFrame, random_effects: np.ndarray | None = None) -> np.ndarray:
        """X·β, plus Z·b when ``random_effects`` b is given ((q,) for every row, or (n, q) row by row).

        Parameters
        ----------
        data : table with the fixed- and random-term columns (their units)
        random_effects : b ordered as ``random_terms`` [response units per regressor unit]
        """
        out = design(data, self.fixed_terms) @ self.beta
        if random_effects is not None:
            b = np.asarray(random_effects, dtype=np.float64)
            q = len(self.random_terms)
            if b.shape not in ((q,), (len(data), q)):
                raise ValueError(
                    f"random_effects must have shape ({q},) or ({len(data)}, {q}), got {b.shape}"
                )
            Z = design(data, self.random_terms)
            out = out + (Z @ b if b.ndim == 1 else np.einsum("ij,ij->i", Z, b))
        return out

    def predict_groups(self, data: pd.DataFrame) -> np.ndarray:
        """X·β + Z·b̂_group with each row's BLUP (zero for groups the fit has not seen)."""
        labels = data[self.group].astype(str).to_numpy()
        q = len(self.random_terms)
        b = np.zeros((len(data), q))
        for g, v in self.blups.items():
            b[labels == g] = v
        return self.predict(data, b)

    def to_dict(self) -> dict:
        """JSON-ready summary (the CLI's ``--json`` keys and more)."""
        return {
            "formula": str(self.formula),
            "method": self.method,
            "variance": None if self.variance is None else str(self.variance),
            "fixed_effects": dict(self.fixed_effects),
            "fixed_effects_se": dict(self.fixed_effects_se),
            "random_sd": dict(self.random_sd),
            "random_sd_ci": {k: list(v) for k, v in self.random_sd_ci.items()},
            "random_cor": self.random_cor.tolist(),
            "sigma": self.sigma,
            "sigma_ci": list(self.sigma_ci),
            "delta": self.delta,
            "delta_ci": None if self.delta_ci is None else list(self.delta_ci),
            "loglik": self.loglik,
            "aic": self.aic,
            "bic": self.bic,
            "df": self.df,
            "n_obs": self.n_obs,
            "n_groups": self.n_groups,
            "standardized_betas": dict(self.standardized_betas),
            "converged": self.converged,
            "message": self.message,
            "nit": self.nit,
            "warnings": list(self.warnings),
            "seconds": self.seconds,
        }


def blup(fit: LmmFit, stats: GroupStats) -> np.ndarray:
    """BLUP b̂ of one driver from the population fit and the driver's accumulated statistics (eq. 33).

    b̂ = (Δ⁻¹ + ZᵀWZ)⁻¹ ZᵀW(y − Xβ̂) computed as L(I + LᵀAL)⁻¹Lᵀ(Zᵀy − ZᵀXβ̂) (valid for a singular Δ).
    For a ``varPower`` fit the statistics must have been accumulated with that fit's weights.

    Parameters
    ----------
    fit : population fit
    stats : the driver's :class:`GroupStats` over the fit's formula columns
    """
    cols = stat_columns(fit.formula)
    if tuple(stats.columns) != cols:
        raise ValueError(f"stats columns {stats.columns} do not match the fit's {cols}")
    pos = {c: i for i, c in enumerate(cols)}
    zi = [pos[t] for t in fit.random_terms]
    xi = [pos[t] for t in fit.fixed_terms]
    cp = stats.crossprod
    A = cp[np.ix_(zi, zi)]
    ztr = cp[zi, -1] - cp[np.ix_(zi, xi)] @ fit.beta
    L = LmmParams(len(zi), fit.formula.diagonal).cholesky(fit.theta)
    M = np.eye(len(zi)) + L.T @ A @ L
    return L @ np.linalg.solve(M, L.T @ ztr)


@dataclass(frozen=True)
class LrtResult:
    """Likelihood-ratio test table of two nested ML fits (thesis Table 7), rows (small, big)."""

    df: tuple[int, int]
    aic: tuple[float, float]
    bic: tuple[float, float]
    loglik: tuple[float, float]
    l_ratio: float
    p_value: float


def lrt(fit_small: LmmFit, fit_big: LmmFit) -> LrtResult:
    """Likelihood-ratio test of nested ML fits: L.Ratio = 2(ℓ_big − ℓ_small), p from χ²(df_big − df_small)."""
    for name, f in (("fit_small", fit_small), ("fit_big", fit_big)):
        if f.method != "ML":
            raise ValueError(
                f"{name} must be fitted by ML for a likelihood-ratio test of fixed effects, "
                f"got method={f.method!r}"
            )
    if fit_small.n_obs != fit_big.n_obs:
        raise ValueError(f"fits use different data: n_obs {fit_small.n_obs} vs {fit_big.n_obs}")
    if fit_small.df >= fit_big.df:
        raise ValueError(f"fit_small must have fewer parameters: df {fit_small.df} vs {fit_big.df}")
    lr = 2.0 * (fit_big.loglik - fit_small.loglik)
    p = float(sps.chi2.sf(max(lr, 0.0), fit_big.df - fit_small.df))
    return LrtResult(
        (fit_small.df, fit_big.df),
        (fit_small.aic, fit_big.aic),
        (fit_small.bic, fit_big.bic),
        (fit_small.loglik, fit_big.loglik),
        lr,
        p,
    )


@dataclass(frozen=True)
class ValidationMetrics:
    """Thesis eqs. 48–51 on one set of drivers.

    err_inst: |x − x̂|/|x| per row with x ≠ 0 [-]; rmse [response units]; mape [-]; err_aggr: per-group
    |C − Ĉ|/|C| with C the group's aggregate (Σ x·rate) [-]; rmse_aggr [aggregate units]; mape_aggr [-];
    n_zero: rows left out of ERR_inst/MAPE because x = 0.
    """

    err_inst: np.ndarray
    rmse: float
    mape: float
    err_aggr: dict[str, float]
    rmse_aggr: float
    mape_aggr: float
    n_obs: int
    n_zero: int


def validation_metrics(
    observed: np.ndarray, predicted: np.ndarray, groups: np.ndarray, rate: np.ndarray | None = None
) -> ValidationMetrics:
    """ERR_inst (48), RMSE (49), MAPE (50) per row and ERR_aggr (51) per group.

    Parameters
    ----------
    observed, predicted : response per row [response units, e.g. mg/injection]
    groups : group label per row (a driving session / driver)
    rate : factor turning the response into the aggregated quantity per row (e.g. eq. 34's l/s per mg with
        rpm); default 1, i.e. C = Σ FM
    """
    x = np.asarray(observed, dtype=np.float64)
    xh = np.asarray(predicted, dtype=np.float64)
    g = np.asarray(groups).astype(str)
    if x.shape != xh.shape or x.shape != g.shape or x.ndim != 1:
        raise ValueError(
            f"observed, predicted and groups must be 1-D of one length, got {x.shape}, {xh.shape}, {g.shape}"
        )
    if len(x) == 0:
        raise ValueError("observed is empty")
    r = np.ones_like(x) if rate is None else np.asarray(rate, dtype=np.float64)
    if r.shape != x.shape:
        raise ValueError(f"rate must have shape {x.shape}, got {r.shape}")
    nz = x != 0
    err = np.abs((x[nz] - xh[nz]) / x[nz])
    codes, labels = pd.factorize(g, sort=True)
    c = np.bincount(codes, weights=x * r, minlength=len(labels))
    ch = np.bincount(codes, weights=xh * r, minlength=len(labels))
    with np.errstate(divide="ignore", invalid="ignore"):
        ea = np.abs((c - ch) / c)
    return ValidationMetrics(
        err_inst=err,
        rmse=float(np.sqrt(np.mean((x - xh) ** 2))),
        mape=float(err.mean()) if err.size else math.nan,
        err_aggr={str(k): float(v) for k, v in zip(labels, ea)},
        rmse_aggr=float(np.sqrt(np.mean((c - ch) ** 2))),
        mape_aggr=float(np.nanmean(ea)) if np.any(np.isfinite(ea)) else math.nan,
        n_obs=len(x),
        n_zero=int((~nz).sum()),
    )


def split_groups(
    labels, *, calibration_fraction: float = 0.5, rng: np.random.Generator
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Seeded random split of drivers into calibration and control groups (the thesis halves its 100 drivers).

    Parameters
    ----------
    labels : group labels (duplicates ignored)
    calibration_fraction : share of groups used for calibration [-], in (0, 1)
    rng : random generator
    """
    if not 0.0 < calibration_fraction < 1.0:
        raise ValueError(f"calibration_fraction must be in (0, 1), got {calibration_fraction!r}")
    uniq = np.array(sorted({str(x) for x in labels}))
    if len(uniq) < 4:
        raise ValueError(f"need at least 4 groups to split, got {len(uniq)}")
    n_cal = min(max(2, round(calibration_fraction * len(uniq))), len(uniq) - 1)
    perm = rng.permutation(len(uniq))
    return tuple(sorted(uniq[perm[:n_cal]])), tuple(sorted(uniq[perm[n_cal:]]))


def _fmt(x: float, digits: int = 4) -> str:
    if x is None or not math.isfinite(x):
        return "NA"
    return f"{x:.{digits}g}" if abs(x) < 1e-3 or abs(x) >= 1e6 else f"{x:.{digits}f}".rstrip("0").rstrip(".")


def format_table(fit: LmmFit, label: str = "") -> str:
    """The fit laid out like the thesis's Tables 3/5/10 (estimate (SE) and SD (95 % CI))."""
    rows: list[tuple[str, str, str]] = [
        ("Parameter", "", fit.response),
        ("Model Label", "", label or "-"),
        ("AIC", "", _fmt(fit.aic, 1)),
        ("BIC", "", _fmt(fit.bic, 1)),
        ("logLik", "", _fmt(fit.loglik, 1)),
        ("Fixed effect", "", ""),
    ]
    for j, t in enumerate(fit.fixed_terms):
        rows.append(
            (
                "Intercept" if t == INTERCEPT else t,
                f"β{j}",
                f"{_fmt(fit.fixed_effects[t])} ({_fmt(fit.fixed_effects_se[t])})",
            )
        )
    rows.append((f"reStruct({fit.group})", "", ""))
    for j, t in enumerate(fit.random_terms):
        lo, hi = fit.random_sd_ci[t]
        rows.append(
            (f"SD(b_i{j}) {t}", f"√d{j + 1}{j + 1}", f"{_fmt(fit.random_sd[t])} ({_fmt(lo)}; {_fmt(hi)})")
        )
    if fit.delta is not None:
        lo, hi = fit.delta_ci if fit.delta_ci is not None else (math.nan, math.nan)
        what = "Fitted" if fit.variance is None or fit.variance.covariate is None else fit.variance.covariate
        rows.append(("Variance Function", "", ""))
        rows.append((f"Power({what}^δ)", "δ", f"{_fmt(fit.delta)} ({_fmt(lo)}; {_fmt(hi)})"))
    rows.append(("Scale", "σ", f"{_fmt(fit.sigma)} ({_fmt(fit.sigma_ci[0])}; {_fmt(fit.sigma_ci[1])})"))
    w0 = max(len(r[0]) for r in rows) + 2
    w1 = max(len(r[1]) for r in rows) + 2
    lines = [f"{a:<{w0}}{b:<{w1}}{c}" for a, b, c in rows]
    lines.append(
        f"n_obs {fit.n_obs}, groups {fit.n_groups}, method {fit.method}, converged {fit.converged}"
        + (f" ({fit.message})" if not fit.converged else "")
    )
    lines += [f"warning: {w}" for w in fit.warnings]
    return "\n".join(lines)
