"""The vehicle's own fuel model: candidate formulas fitted from additive statistics, chosen by likelihood.

Statistics: per driver, ``lmm.GroupStats`` over ``u = [1, FEATURES..., q]`` (``features``), summed over the
vehicle's trips. A candidate with regressors X is fitted from the sub-blocks of the pooled cross-products::

    β̂ = (XᵀX)⁻¹Xᵀq,   RSS = qᵀq − 2β̂ᵀXᵀq + β̂ᵀXᵀXβ̂,   ℓ = −n/2 (log(2π RSS/n) + 1)
    AIC = −2ℓ + 2(p + 1),   BIC = −2ℓ + (p + 1) log n

(ML; one more parameter for σ). A formula in the power terms P, P2 is a linear map T_φ of the statistics'
columns (``features``: P = φ·Pm + Pd, P2 = φ²·Pm2 + 2φ·PmPd + Pd2), so XᵀX = T_φᵀ(UᵀU)T_φ. Its mass factor φ
maximises the profile likelihood ℓ(φ) = max_β ℓ(β, φ) over ``MASS_FACTOR_RANGE`` (a log-spaced grid, then a
bounded Brent search between the best point's neighbours) and counts as one more parameter; φ is kept when the
BIC with it is the lower and it is not at a bound of the range (else φ = 1, the reference mass), and the LRT
of φ against φ = 1 (χ², 1 df) is reported with each fit, with φ's 95 % profile-likelihood interval
(``mass_factor_interval``; for independent rows: the 1 s rows are autocorrelated, so it is optimistic).
``rescaled`` re-expresses a model on a car whose forces are all a factor of its own (same predictions), which
``dynamics.road_load`` uses to put the fuel model on the simulated car's mass and drag. When the vehicle's
idle fuel rate is measured (``dynamics``: ≥ 50 standstill samples), the power formulas' intercept α0 is held
at it (research note §3.1; not counted as a parameter): on a drive of one regime (the Volvo's 26 min at 75–100
km/h, 2 % standstill) a free α0 trades against the ∝ v and ∝ v³ power and extrapolates to 1.0 l/h at idle
against the 0.66 l/h measured.

The fleet's model 42 with its published coefficients (thesis Table 5) is scored on the same statistics (RSS
at fixed β, 1 parameter) and every candidate is reported against it and against model 42 refitted on the
vehicle. Nested pairs get a likelihood-ratio test (χ², ``features.NESTED``).

Choice rule (``choose``): among the candidates the vehicle's signals allow and the simulated car can feed
(``features.SIMULATED_SIGNALS``: speed only, no pedal or rpm), whose power/acceleration slopes are positive and whose convex
coefficient (P⁺² or acc⁺²) is not negative (a negative one would make harsh driving cheaper than gentle),
the lowest BIC. With several drivers the chosen formula is refitted as an LMM with a random intercept per
driver (``lmm.fit_from_stats``, ML, at the chosen φ; around the held α0 when there is one): the fixed effects
are the vehicle's, the drivers' offsets random. The ``CalibratedFuelModel`` carries φ in its constants
(``PowerParams.with_mass_factor``), so its P⁺ is the car's own.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd
from scipy import optimize
from scipy import stats as sps

from app.engine import lmm
from app.engine.calibration.features import (
    CANDIDATE_BY_NAME,
    CANDIDATES,
    FEATURES,
    NESTED,
    POWER_TERMS,
    RESPONSE,
    SIMULATED_SIGNALS,
    Candidate,
    PowerParams,
    design,
    features_10hz,
    loglik_ml,
)
from app.engine.lmm.stats import stat_columns

__all__ = [
    "MASS_FACTOR_RANGE",
    "STAT_COLUMNS",
    "CalibratedFuelModel",
    "CandidateFit",
    "choose",
    "column_map",
    "fit_candidates",
    "mass_factor_at_bound",
    "mass_factor_interval",
    "rescaled",
    "transformed",
]

STAT_COLUMNS: tuple[str, ...] = ("(Intercept)", *FEATURES, RESPONSE)
FLEET_M42 = (("kN", 6.80), ("kN_v2", 0.77), ("kN_acc", 12.95), ("kN_pedal", 0.23))
_CONVEX = ("P2", "kN_acc2")
_SLOPES = ("P", "kN_acc")
_I = "(Intercept)"
MASS_FACTOR_RANGE = (0.4, 2.5)
"""Bounds of the fitted mass factor φ [-] against the reference profile (research note §2.1 masses)."""
_GRID_POINTS = 25
_CHI2_95_1DF = float(sps.chi2.ppf(0.95, 1))


@dataclass(frozen=True)
class CalibratedFuelModel:
    """A vehicle's fuel model on the fuel-rate scale (the ``FuelModel`` protocol with ``response="fc_lps"``).

    ``predict(frame, b)`` reads ``pipeline``'s design frame (``speed_kmh``, ``acc``, ``GasPedal``, ``RPM``)
    and returns the fuel rate [l/s]; ``b`` (ordered as ``random_terms``) is the driver's random intercept
    [ml/s]. ``beta`` [ml/s per regressor unit] ordered as ``terms``; ``sigma`` [ml/s] residual SD;
    ``random_sd`` [ml/s] of the drivers' intercepts (0 with one driver).
    """

    name: str
    terms: tuple[str, ...]
    beta: tuple[float, ...]
    power: PowerParams
    sigma: float = math.nan
    random_sd: float = 0.0
    random_terms: tuple[str, ...] = ("(Intercept)",)
    response: str = "fc_lps"

    @property
    def formula(self) -> str:
        return CANDIDATE_BY_NAME[self.name].formula if self.name in CANDIDATE_BY_NAME else self.name

    @property
    def fixed_effects(self) -> dict[str, float]:
        return dict(zip(self.terms, self.beta, strict=True))

    def rate_mlps(
        self, speed_mps, acc_mps2, pedal_pct=None, rpm=None, b0_mlps: float = 0.0, grade_rad=None
    ) -> np.ndarray:
        """Predicted fuel rate [ml/s] of a driving trace (not clipped), on a road of ``grade_rad`` [rad] (flat
        when omitted), as its statistics were taken (``features_10hz`` with the trace's grade)."""
        f = features_10hz(self.power, speed_mps, acc_mps2, pedal_pct, rpm, grade_rad)
        return design(f, self.terms) @ np.asarray(self.beta, dtype=float) + b0_mlps

    def predict(self, data: pd.DataFrame, random_effects: np.ndarray | None = None) -> np.ndarray:
        """Fuel rate [l/s] (clipped at 0) of a design frame."""
        b0 = 0.0
        if random_effects is not None and len(self.random_terms):
            b0 = float(np.asarray(random_effects, dtype=float).reshape(-1)[0])
        rpm = data["RPM"].to_numpy(dtype=float) if "RPM" in data.columns else None
        grade = data["grade_rad"].to_numpy(dtype=float) if "grade_rad" in data.columns else None
        q = self.rate_mlps(
            data["speed_kmh"].to_numpy(dtype=float) / 3.6,
            data["acc"].to_numpy(dtype=float),
            data["GasPedal"].to_numpy(dtype=float),
            rpm,
            b0,
            grade,
        )
        return np.maximum(q, 0.0) / 1000.0

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "formula": self.formula,
            "terms": list(self.terms),
            "beta": [float(x) for x in self.beta],
            "power": self.power.to_dict(),
            "sigma": float(self.sigma),
            "random_sd": float(self.random_sd),
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> CalibratedFuelModel:
        return cls(
            name=str(d["name"]),
            terms=tuple(d["terms"]),
            beta=tuple(float(x) for x in d["beta"]),
            power=PowerParams.from_dict(d["power"]),
            sigma=float(d.get("sigma", math.nan)),
            random_sd=float(d.get("random_sd", 0.0)),
        )


@dataclass(frozen=True)
class CandidateFit:
    """One candidate fitted by ML on the vehicle's pooled statistics.

    mass_factor [-]: φ of the power terms (1: the reference's; the fitted one when BIC prefers it and it is
    inside ``MASS_FACTOR_RANGE``); mass_factor_fitted: the profile-likelihood maximum (None without power
    terms); mass_factor_p_value: its LRT against φ = 1 (None without power terms);
    intercept_held_mlps [ml/s]: α0 held at the measured idle fuel (None: α0 fitted or absent).
    """

    candidate: Candidate
    beta: tuple[float, ...]
    sigma: float
    loglik: float
    df: int
    aic: float
    bic: float
    n: int
    eligible: bool
    why_not: str | None
    mass_factor: float = 1.0
    mass_factor_fitted: float | None = None
    mass_factor_p_value: float | None = None
    intercept_held_mlps: float | None = None
    mass_factor_ci: tuple[float, float] | None = None

    def to_dict(self) -> dict:
        return {
            "name": self.candidate.name,
            "formula": self.candidate.formula,
            "description": self.candidate.description,
            "fixed_effects": dict(zip(self.candidate.terms, (float(b) for b in self.beta), strict=True)),
            "sigma_mlps": self.sigma,
            "loglik": self.loglik,
            "df": self.df,
            "aic": self.aic,
            "bic": self.bic,
            "n": self.n,
            "eligible": self.eligible,
            "why_not": self.why_not,
            "mass_factor": self.mass_factor,
            "mass_factor_fitted": self.mass_factor_fitted,
            "mass_factor_p_value": self.mass_factor_p_value,
            "intercept_held_mlps": self.intercept_held_mlps,
            "mass_factor_ci": None if self.mass_factor_ci is None else list(self.mass_factor_ci),
        }


def pooled(stats: Mapping[str, lmm.GroupStats]) -> tuple[np.ndarray, int]:
    """Σ over drivers of the cross-products (k, k) and rows."""
    cp = sum((s.crossprod for s in stats.values()), np.zeros((len(STAT_COLUMNS),) * 2))
    return cp, int(sum(s.n for s in stats.values()))


def column_map(names: tuple[str, ...], mass_factor: float) -> np.ndarray:
    """T (len(STAT_COLUMNS), len(names)): the columns ``names`` (regressors, ``"(Intercept)"``, the response)
    as combinations of the statistics' columns at the mass factor φ (module docstring)."""
    f = float(mass_factor)
    weights = {"P": (("Pm", f), ("Pd", 1.0)), "P2": (("Pm2", f * f), ("PmPd", 2.0 * f), ("Pd2", 1.0))}
    t = np.zeros((len(STAT_COLUMNS), len(names)))
    for j, name in enumerate(names):
        for col, w in weights.get(name, ((name, 1.0),)):
            t[STAT_COLUMNS.index(col), j] = w
    return t


def transformed(cp: np.ndarray, names: tuple[str, ...], mass_factor: float = 1.0) -> np.ndarray:
    """Cross-products of the columns ``names`` at the mass factor φ: TᵀCT (``column_map``)."""
    t = column_map(names, mass_factor)
    return t.T @ cp @ t


def _ls(
    cp: np.ndarray, terms: tuple[str, ...], mass_factor: float, intercept: float | None = None
) -> tuple[np.ndarray, float]:
    """(β̂, RSS) of the terms at φ from the pooled cross-products; with ``intercept`` [ml/s] the
    ``"(Intercept)"`` coefficient is held at that value (the others fitted to q − intercept)."""
    fixed = intercept is not None and _I in terms
    free = tuple(t for t in terms if not (fixed and t == _I))
    t = column_map((*free, RESPONSE), mass_factor)
    if fixed:
        t[STAT_COLUMNS.index(_I), -1] = -float(intercept)
    c = t.T @ cp @ t
    xtx, xty = c[:-1, :-1], c[:-1, -1]
    scale = np.sqrt(np.maximum(np.diag(xtx), 1e-300))
    beta = np.linalg.lstsq(xtx / np.outer(scale, scale), xty / scale, rcond=None)[0] / scale
    rss = float(c[-1, -1] - 2.0 * beta @ xty + beta @ xtx @ beta)
    if fixed:
        beta = np.insert(beta, terms.index(_I), float(intercept))
    return beta, max(rss, 1e-12)


def mass_factor_at_bound(mass_factor: float) -> bool:
    """Whether φ lies within 1 % of a bound of ``MASS_FACTOR_RANGE``: the likelihood's maximum is outside the
    plausible range, φ stands for something else than the mass (the CAN capture's 7.5 min folds: 0.40 and
    2.50, replayed at −17 % and −37 % against −1 % and −34 % at φ = 1), so it is not used."""
    lo, hi = MASS_FACTOR_RANGE
    return not lo * 1.01 < mass_factor < hi / 1.01


def _mass_factor(cp: np.ndarray, terms: tuple[str, ...], intercept: float | None) -> float:
    """φ̂ maximising the profile likelihood (minimising RSS) over ``MASS_FACTOR_RANGE``: the best point of a
    log-spaced grid, refined by a bounded Brent search between its neighbours."""
    grid = np.linspace(*np.log(MASS_FACTOR_RANGE), _GRID_POINTS)
    rss = np.array([_ls(cp, terms, math.exp(x), intercept)[1] for x in grid])
    k = int(np.argmin(rss))
    res = optimize.minimize_scalar(
        lambda x: _ls(cp, terms, math.exp(x), intercept)[1],
        bounds=(grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]),
        method="bounded",
        options={"xatol": 1e-4},
    )
    return math.exp(float(res.x) if res.fun <= rss[k] else float(grid[k]))


def mass_factor_interval(
    cp: np.ndarray, terms: tuple[str, ...], intercept: float | None, mass_factor: float, n: int
) -> tuple[float, float]:
    """95 % profile-likelihood interval of φ: {φ : 2(ℓ(φ̂) − ℓ(φ)) ≤ χ²₁(0.95)}, i.e. RSS(φ) ≤ RSS(φ̂)·
    exp(3.84/n), within ``MASS_FACTOR_RANGE`` (a bound of the range when the interval reaches it)."""
    x_hat = math.log(mass_factor)
    limit = _ls(cp, terms, mass_factor, intercept)[1] * math.exp(_CHI2_95_1DF / max(n, 1))

    def excess(x: float) -> float:
        return _ls(cp, terms, math.exp(x), intercept)[1] - limit

    lo, hi = (
        float(b) if excess(b) <= 0.0 else optimize.brentq(excess, x_hat, b, xtol=1e-3)
        for b in np.log(MASS_FACTOR_RANGE)
    )
    return math.exp(lo), math.exp(hi)


def rescaled(model: CalibratedFuelModel, scale: float) -> CalibratedFuelModel:
    """The same predictions on the constants of a car whose every road-load force is ``scale`` [-] times the
    model's (mass, m_eq and C_dA): P⁺ scales by it, so the P slope is divided by it and the P⁺² slope by its
    square; the other terms do not move."""
    k = float(scale)
    if not (math.isfinite(k) and k > 0.0):
        raise ValueError(f"scale must be finite and > 0, got {scale!r}")
    power = replace(
        model.power,
        mass_kg=model.power.mass_kg * k,
        m_eq_kg=model.power.m_eq_kg * k,
        cd_a_m2=model.power.cd_a_m2 * k,
    )
    div = {"P": k, "P2": k * k}
    beta = tuple(b / div.get(t, 1.0) for t, b in zip(model.terms, model.beta, strict=True))
    return replace(model, beta=beta, power=power)


def _criteria(rss: float, n: int, df: int) -> tuple[float, float, float]:
    ll = loglik_ml(rss, n)
    return ll, -2.0 * ll + 2.0 * df, -2.0 * ll + df * math.log(max(n, 1))


def _fit_one(
    cand: Candidate, cp: np.ndarray, n: int, signals: frozenset[str], idle_fuel_mlps: float | None
) -> CandidateFit:
    powered = any(t in POWER_TERMS for t in cand.terms)
    intercept = idle_fuel_mlps if powered else None
    held = int(intercept is not None and _I in cand.terms)
    beta, rss = _ls(cp, cand.terms, 1.0, intercept)
    df = len(cand.terms) + 1 - held
    ll, aic, bic = _criteria(rss, n, df)
    phi, f, p_phi, ci = 1.0, None, None, None
    if powered:
        f = _mass_factor(cp, cand.terms, intercept)
        ci = mass_factor_interval(cp, cand.terms, intercept, f, n)
        beta_f, rss_f = _ls(cp, cand.terms, f, intercept)
        ll_f, aic_f, bic_f = _criteria(rss_f, n, df + 1)
        p_phi = float(sps.chi2.sf(max(2.0 * (ll_f - ll), 0.0), 1))
        if bic_f < bic and not mass_factor_at_bound(f):
            phi, beta, rss, df, ll, aic, bic = f, beta_f, rss_f, df + 1, ll_f, aic_f, bic_f
    coef = dict(zip(cand.terms, beta, strict=True))
    why = None
    if not cand.signals <= signals:
        why = f"needs {sorted(cand.signals - signals)}"
    elif not cand.signals <= SIMULATED_SIGNALS:
        why = "needs the driver's pedal or gear choice (rpm), which the simulated car does not reproduce"
    elif any(coef.get(t, 1.0) <= 0.0 for t in _SLOPES if t in coef):
        why = "non-positive power/acceleration slope"
    elif any(coef.get(t, 0.0) < 0.0 for t in _CONVEX):
        why = "negative convex term (harsh driving would save fuel)"
    return CandidateFit(
        cand,
        tuple(float(b) for b in beta),
        math.sqrt(rss / n),
        ll,
        df,
        aic,
        bic,
        n,
        why is None,
        why,
        phi,
        f,
        p_phi,
        None if intercept is None or not held else float(intercept),
        ci,
    )


def fit_candidates(
    stats: Mapping[str, lmm.GroupStats], signals: frozenset[str], idle_fuel_mlps: float | None = None
) -> dict:
    """Every candidate the signals allow, fitted; the fleet's model 42 scored; LRTs of the nested pairs.

    ``idle_fuel_mlps`` [ml/s]: the vehicle's measured idle fuel rate (``dynamics``), which holds the power
    formulas' intercept α0 (research note §3.1: α0 from standstill, the slopes from the moving samples);
    None: α0 fitted.

    Returns a dict: ``fits`` {name: CandidateFit}, ``fleet_m42`` (loglik, aic, bic at the thesis β) or None,
    ``lrt`` [{small, big, l_ratio, df, p_value}] (p_value None when the pair is not nested as fitted: the
    smaller kept a fitted φ the bigger did not).
    """
    cp, n = pooled(stats)
    if n < 10:
        raise ValueError(f"stats must hold at least 10 rows of fuel data, got {n}")
    fits = {c.name: _fit_one(c, cp, n, signals, idle_fuel_mlps) for c in CANDIDATES if c.signals <= signals}
    fleet = None
    if {"rpm", "pedal"} <= signals:
        c = transformed(cp, (*(t for t, _ in FLEET_M42), RESPONSE))
        beta = np.array([b for _, b in FLEET_M42])
        rss = float(c[-1, -1] - 2.0 * beta @ c[:-1, -1] + beta @ c[:-1, :-1] @ beta)
        ll, aic, bic = _criteria(max(rss, 1e-12), n, 1)
        fleet = {
            "formula": "FM ~ 1 + v2 + acc + GasPedal (thesis Table 5)",
            "loglik": ll,
            "aic": aic,
            "bic": bic,
        }
    tests = []
    for small, big in NESTED:
        if small in fits and big in fits:
            a, b = fits[small], fits[big]
            lr = max(2.0 * (b.loglik - a.loglik), 0.0)
            d = b.df - a.df
            # nested as fitted only when the bigger one has more parameters (one may have kept φ = 1)
            p = float(sps.chi2.sf(lr, d)) if d > 0 else None
            tests.append({"small": small, "big": big, "l_ratio": lr, "df": d, "p_value": p})
    return {"fits": fits, "fleet_m42": fleet, "lrt": tests}


def choose(report: dict) -> CandidateFit:
    """The eligible candidate with the lowest BIC (module docstring); ValueError when none is eligible."""
    eligible = [f for f in report["fits"].values() if f.eligible]
    if not eligible:
        why = {k: f.why_not for k, f in report["fits"].items()}
        raise ValueError(f"no candidate fuel formula is usable for this vehicle: {why}")
    return min(eligible, key=lambda f: f.bic)


def driver_model(
    chosen: CandidateFit, stats: Mapping[str, lmm.GroupStats], power: PowerParams
) -> tuple[CalibratedFuelModel, dict[str, float], list[str]]:
    """The chosen formula as a ``CalibratedFuelModel`` on the reference constants at its mass factor; with
    ≥ 2 drivers refitted as an LMM with a random intercept per driver (ML, at the same φ), with the drivers'
    BLUPs [ml/s]."""
    cand = chosen.candidate
    power = power.with_mass_factor(chosen.mass_factor)
    warnings: list[str] = []
    if len(stats) < 2:
        model = CalibratedFuelModel(cand.name, cand.terms, chosen.beta, power, chosen.sigma)
        return model, {d: 0.0 for d in stats}, warnings
    held = chosen.intercept_held_mlps
    free = tuple(t for t in cand.terms if not (held is not None and t == _I))
    fixed = " + ".join("1" if t == _I else t for t in free)
    if _I not in free:
        fixed = "0 + " + fixed
    formula = lmm.parse_formula(f"{RESPONSE} ~ {fixed} + (1 | driver)")
    cols = stat_columns(formula)
    t = column_map(cols, chosen.mass_factor)
    if held is not None:  # the response less the held α0: the drivers' offsets are around it
        t[STAT_COLUMNS.index(_I), -1] = -held
    sub = {d: lmm.GroupStats(cols, t.T @ s.crossprod @ t, s.n, s.sum_log_w) for d, s in stats.items()}
    try:
        fit = lmm.fit_from_stats(sub, formula, "ML", intervals=False)
    except (ValueError, np.linalg.LinAlgError) as exc:
        warnings.append(f"driver LMM not fitted ({exc}); pooled fixed effects, no driver offsets")
        model = CalibratedFuelModel(cand.name, cand.terms, chosen.beta, power, chosen.sigma)
        return model, {d: 0.0 for d in stats}, warnings
    beta = tuple(float(held) if t not in free else float(fit.fixed_effects[t]) for t in cand.terms)
    sd = float(fit.random_sd.get("(Intercept)", 0.0))
    model = CalibratedFuelModel(cand.name, cand.terms, beta, power, float(fit.sigma), sd)
    effects = {d: float(lmm.blup(fit, sub[d])[0]) for d in sub}
    return model, effects, warnings
