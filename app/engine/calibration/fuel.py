"""The vehicle's own fuel model: candidate formulas fitted from additive statistics, chosen by likelihood.

Statistics: per driver, ``lmm.GroupStats`` over ``u = [1, FEATURES..., q]`` (``features``), summed over the
vehicle's trips. A candidate with regressors X is fitted from the sub-blocks of the pooled cross-products::

    β̂ = (XᵀX)⁻¹Xᵀq,   RSS = qᵀq − 2β̂ᵀXᵀq + β̂ᵀXᵀXβ̂,   ℓ = −n/2 (log(2π RSS/n) + 1)
    AIC = −2ℓ + 2(p + 1),   BIC = −2ℓ + (p + 1) log n

(ML; one more parameter for σ). The fleet's model 42 with its published coefficients (thesis Table 5) is
scored on the same statistics (RSS at fixed β, 1 parameter) and every candidate is reported against it and
against model 42 refitted on the vehicle. Nested pairs get a likelihood-ratio test (χ², ``features.NESTED``).

Choice rule (``choose``): among the candidates the vehicle's signals allow and the simulated car can feed
(``features.SIMULATED_SIGNALS``: speed only, no pedal or rpm), whose power/acceleration slopes are positive and whose convex
coefficient (P⁺² or acc⁺²) is not negative (a negative one would make harsh driving cheaper than gentle),
the lowest BIC. With several drivers the chosen formula is refitted as an LMM with a random intercept per
driver (``lmm.fit_from_stats``, ML): the fixed effects are the vehicle's, the drivers' offsets random.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats as sps

from app.engine import lmm
from app.engine.calibration.features import (
    CANDIDATE_BY_NAME,
    CANDIDATES,
    FEATURES,
    NESTED,
    RESPONSE,
    SIMULATED_SIGNALS,
    Candidate,
    PowerParams,
    design,
    features_10hz,
    loglik_ml,
)
from app.engine.lmm.stats import stat_columns

__all__ = ["STAT_COLUMNS", "CalibratedFuelModel", "CandidateFit", "choose", "fit_candidates"]

STAT_COLUMNS: tuple[str, ...] = ("(Intercept)", *FEATURES, RESPONSE)
FLEET_M42 = (("kN", 6.80), ("kN_v2", 0.77), ("kN_acc", 12.95), ("kN_pedal", 0.23))
_CONVEX = ("P2", "kN_acc2")
_SLOPES = ("P", "kN_acc")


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

    def rate_mlps(self, speed_mps, acc_mps2, pedal_pct=None, rpm=None, b0_mlps: float = 0.0) -> np.ndarray:
        """Predicted fuel rate [ml/s] of a driving trace (not clipped)."""
        f = features_10hz(self.power, speed_mps, acc_mps2, pedal_pct, rpm)
        return design(f, self.terms) @ np.asarray(self.beta, dtype=float) + b0_mlps

    def predict(self, data: pd.DataFrame, random_effects: np.ndarray | None = None) -> np.ndarray:
        """Fuel rate [l/s] (clipped at 0) of a design frame."""
        b0 = 0.0
        if random_effects is not None and len(self.random_terms):
            b0 = float(np.asarray(random_effects, dtype=float).reshape(-1)[0])
        rpm = data["RPM"].to_numpy(dtype=float) if "RPM" in data.columns else None
        q = self.rate_mlps(
            data["speed_kmh"].to_numpy(dtype=float) / 3.6,
            data["acc"].to_numpy(dtype=float),
            data["GasPedal"].to_numpy(dtype=float),
            rpm,
            b0,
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
    """One candidate fitted by ML on the vehicle's pooled statistics."""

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
        }


def pooled(stats: Mapping[str, lmm.GroupStats]) -> tuple[np.ndarray, int]:
    """Σ over drivers of the cross-products (k, k) and rows."""
    cp = sum((s.crossprod for s in stats.values()), np.zeros((len(STAT_COLUMNS),) * 2))
    return cp, int(sum(s.n for s in stats.values()))


def _rss(cp: np.ndarray, idx: np.ndarray, beta: np.ndarray) -> float:
    xtx = cp[np.ix_(idx, idx)]
    xty = cp[idx, -1]
    return float(cp[-1, -1] - 2.0 * beta @ xty + beta @ xtx @ beta)


def _criteria(rss: float, n: int, df: int) -> tuple[float, float, float]:
    ll = loglik_ml(rss, n)
    return ll, -2.0 * ll + 2.0 * df, -2.0 * ll + df * math.log(max(n, 1))


def _fit_one(cand: Candidate, cp: np.ndarray, n: int, signals: frozenset[str]) -> CandidateFit:
    idx = np.array([STAT_COLUMNS.index(t) for t in cand.terms])
    xtx = cp[np.ix_(idx, idx)]
    scale = np.sqrt(np.maximum(np.diag(xtx), 1e-300))
    beta = np.linalg.lstsq(xtx / np.outer(scale, scale), cp[idx, -1] / scale, rcond=None)[0] / scale
    rss = max(_rss(cp, idx, beta), 1e-12)
    df = len(idx) + 1
    ll, aic, bic = _criteria(rss, n, df)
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
        cand, tuple(float(b) for b in beta), math.sqrt(rss / n), ll, df, aic, bic, n, why is None, why
    )


def fit_candidates(stats: Mapping[str, lmm.GroupStats], signals: frozenset[str]) -> dict:
    """Every candidate the signals allow, fitted; the fleet's model 42 scored; LRTs of the nested pairs.

    Returns a dict: ``fits`` {name: CandidateFit}, ``fleet_m42`` (loglik, aic, bic at the thesis β) or None,
    ``lrt`` [{small, big, l_ratio, df, p_value}].
    """
    cp, n = pooled(stats)
    if n < 10:
        raise ValueError(f"stats must hold at least 10 rows of fuel data, got {n}")
    fits = {c.name: _fit_one(c, cp, n, signals) for c in CANDIDATES if c.signals <= signals}
    fleet = None
    if {"rpm", "pedal"} <= signals:
        idx = np.array([STAT_COLUMNS.index(t) for t, _ in FLEET_M42])
        beta = np.array([b for _, b in FLEET_M42])
        ll, aic, bic = _criteria(max(_rss(cp, idx, beta), 1e-12), n, 1)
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
            tests.append(
                {"small": small, "big": big, "l_ratio": lr, "df": d, "p_value": float(sps.chi2.sf(lr, d))}
            )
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
    """The chosen formula as a ``CalibratedFuelModel``; with ≥ 2 drivers refitted as an LMM with a random
    intercept per driver (ML), with the drivers' BLUPs [ml/s]."""
    cand = chosen.candidate
    warnings: list[str] = []
    if len(stats) < 2:
        model = CalibratedFuelModel(cand.name, cand.terms, chosen.beta, power, chosen.sigma)
        return model, {d: 0.0 for d in stats}, warnings
    fixed = " + ".join("1" if t == "(Intercept)" else t for t in cand.terms)
    if "(Intercept)" not in cand.terms:
        fixed = "0 + " + fixed
    formula = lmm.parse_formula(f"{RESPONSE} ~ {fixed} + (1 | driver)")
    cols = stat_columns(formula)
    idx = np.array([STAT_COLUMNS.index(c) for c in cols])
    sub = {d: lmm.GroupStats(cols, s.crossprod[np.ix_(idx, idx)], s.n, s.sum_log_w) for d, s in stats.items()}
    try:
        fit = lmm.fit_from_stats(sub, formula, "ML", intervals=False)
    except (ValueError, np.linalg.LinAlgError) as exc:
        warnings.append(f"driver LMM not fitted ({exc}); pooled fixed effects, no driver offsets")
        model = CalibratedFuelModel(cand.name, cand.terms, chosen.beta, power, chosen.sigma)
        return model, {d: 0.0 for d in stats}, warnings
    beta = tuple(float(fit.fixed_effects[t]) for t in cand.terms)
    sd = float(fit.random_sd.get("(Intercept)", 0.0))
    model = CalibratedFuelModel(cand.name, cand.terms, beta, power, float(fit.sigma), sd)
    effects = {d: float(lmm.blup(fit, sub[d])[0]) for d in sub}
    return model, effects, warnings
