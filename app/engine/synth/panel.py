"""Seeded thesis-like fuel-model panels with the truth returned alongside (thesis §3.1–3.3).

The generator draws, for each of ``n_groups`` drivers, ``n_per_group`` 1 Hz samples of the thesis regressors and a
fuel-metering response from the linear mixed model (thesis eqs. 19–21, model 42 / 46)::

    FM_it = β0 + β1·v2_it + β2·acc_it + β3·GasPedal_it + b_i0 + b_i1·acc_it + b_i2·GasPedal_it + ε_it
    b_i ~ N(0, diag(random_sd²)),   ε_it ~ N(0, σ²·λ_it²)

with λ_it = 1 (homoscedastic, model 42) or λ_it = |μ_it|^δ, μ_it the conditional mean X_itβ + Z_it b_i (nlme's
``varPower()`` of the within-driver fitted values, model 46, eq. 47), or λ_it = |x_it|^δ of a covariate column
(nlme's ``varPower(form = ~x)``).

Regressors follow the thesis's ranges: speed 10–130 km/h (an AR(1) path around a driver-specific cruising speed),
acceleration within ±3 m/s² (AR(1), mostly within ±1), gas pedal 0–100 % correlated with speed and acceleration,
``v2 = (speed_kmh / 3.6)² / 100`` [(m/s)²/100] and ``IntakeAir`` [mg/cycle] driven by the pedal.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

FIXED_TERMS = ("(Intercept)", "v2", "acc", "GasPedal")
RANDOM_TERMS = ("(Intercept)", "acc", "GasPedal")

#: Thesis Table 5 (model 42): fixed effects and random-effect SDs, σ.
THESIS_42 = {
    "beta": {"(Intercept)": 6.80, "v2": 0.77, "acc": 12.95, "GasPedal": 0.23},
    "random_sd": {"(Intercept)": 1.21, "acc": 9.41, "GasPedal": 0.07},
    "sigma": 3.505,
}
#: Thesis Table 10 (model 46): as above with varPower(fitted) residuals, δ = 0.63.
THESIS_46 = {
    "beta": {"(Intercept)": 6.98, "v2": 0.72, "acc": 13.07, "GasPedal": 0.24},
    "random_sd": {"(Intercept)": 1.17, "acc": 9.36, "GasPedal": 0.07},
    "sigma": 0.58,
    "delta": 0.63,
}


@dataclass(frozen=True)
class PanelTruth:
    """The parameters that generated a panel.

    beta: fixed effects by term name [FM units per regressor unit]; random_sd: random-effect SDs by term;
    sigma: residual scale [mg/injection]; delta: varPower exponent [-] or None; variance_covariate: column the
    variance depends on (``None`` = fitted values); random_effects: the drawn b_i by driver, ordered as
    ``random_terms``.
    """

    beta: dict[str, float]
    random_sd: dict[str, float]
    sigma: float
    delta: float | None
    variance_covariate: str | None
    random_terms: tuple[str, ...] = RANDOM_TERMS
    random_effects: dict[str, np.ndarray] = field(default_factory=dict)


def _ar1(rng: np.random.Generator, n_groups: int, n: int, phi: float, sd: float) -> np.ndarray:
    """Stationary AR(1) paths, one row per group [units of ``sd``]."""
    eps = rng.standard_normal((n_groups, n)) * sd * np.sqrt(1.0 - phi**2)
    out = np.empty((n_groups, n))
    out[:, 0] = rng.standard_normal(n_groups) * sd
    for t in range(1, n):
        out[:, t] = phi * out[:, t - 1] + eps[:, t]
    return out


def _terms(mapping: Mapping[str, float], names: tuple[str, ...], arg: str) -> np.ndarray:
    missing = [k for k in names if k not in mapping]
    extra = [k for k in mapping if k not in names]
    if missing or extra:
        raise ValueError(f"{arg} must have exactly the keys {names}, got {tuple(mapping)}")
    return np.array([float(mapping[k]) for k in names])


def make_panel(
    n_groups: int = 50,
    n_per_group: int = 1717,
    *,
    beta: Mapping[str, float],
    random_sd: Mapping[str, float],
    sigma: float,
    delta: float | None = None,
    variance_covariate: str | None = None,
    rng: np.random.Generator,
) -> tuple[pd.DataFrame, PanelTruth]:
    """Draw a thesis-like driver panel.

    Parameters
    ----------
    n_groups : number of drivers [-]
    n_per_group : samples per driver [-] (1 Hz rows)
    beta : fixed effects for ``("(Intercept)", "v2", "acc", "GasPedal")`` [mg/injection per regressor unit]
    random_sd : random-effect SDs for ``("(Intercept)", "acc", "GasPedal")`` [mg/injection per regressor unit]
    sigma : residual scale σ [mg/injection] (with ``delta``: the scale multiplying |v|^δ)
    delta : varPower exponent δ [-]; ``None`` for homoscedastic residuals
    variance_covariate : column the variance depends on (e.g. ``"speed_kmh"``); ``None`` = conditional fitted values
    rng : random generator (the only source of randomness)

    Returns
    -------
    (data, truth) : DataFrame with columns driver, speed_kmh [km/h], v2 [(m/s)²/100], acc [m/s²], GasPedal [%],
        IntakeAir [mg/cycle], FM [mg/injection]; and the :class:`PanelTruth`.
    """
    if int(n_groups) != n_groups or n_groups < 1:
        raise ValueError(f"n_groups must be a positive integer, got {n_groups!r}")
    if int(n_per_group) != n_per_group or n_per_group < 2:
        raise ValueError(f"n_per_group must be an integer >= 2, got {n_per_group!r}")
    if not np.isfinite(sigma) or sigma <= 0:
        raise ValueError(f"sigma must be positive, got {sigma!r}")
    if delta is not None and not np.isfinite(delta):
        raise ValueError(f"delta must be finite or None, got {delta!r}")
    if variance_covariate is not None and delta is None:
        raise ValueError(f"variance_covariate={variance_covariate!r} needs delta")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy Generator, got {type(rng).__name__}")
    b = _terms(beta, FIXED_TERMS, "beta")
    sd = _terms(random_sd, RANDOM_TERMS, "random_sd")
    if np.any(sd < 0):
        raise ValueError(f"random_sd must be >= 0, got {dict(random_sd)}")
    g, n = int(n_groups), int(n_per_group)

    cruise_kmh = rng.uniform(40.0, 90.0, size=(g, 1))
    speed_kmh = np.clip(cruise_kmh + _ar1(rng, g, n, 0.995, 25.0), 10.0, 130.0)
    acc = np.clip(_ar1(rng, g, n, 0.7, 0.45), -3.0, 3.0)
    pedal = np.clip(
        8.0 + 0.25 * speed_kmh + 9.0 * acc + _ar1(rng, g, n, 0.8, 6.0) + rng.uniform(-3, 3, (g, 1)),
        0.0,
        100.0,
    )
    v2 = (speed_kmh / 3.6) ** 2 / 100.0
    intake = 150.0 + 6.0 * pedal + 0.5 * speed_kmh + rng.standard_normal((g, n)) * 15.0

    re = rng.standard_normal((g, 3)) * sd
    mu = b[0] + b[1] * v2 + b[2] * acc + b[3] * pedal
    mu = mu + re[:, [0]] + re[:, [1]] * acc + re[:, [2]] * pedal
    if delta is None:
        scale = np.full((g, n), float(sigma))
    else:
        cov = {"speed_kmh": speed_kmh, "v2": v2, "acc": acc, "GasPedal": pedal, "IntakeAir": intake}
        if variance_covariate is None:
            base = mu
        elif variance_covariate in cov:
            base = cov[variance_covariate]
        else:
            raise ValueError(
                f"variance_covariate must be None or one of {tuple(cov)}, got {variance_covariate!r}"
            )
        scale = float(sigma) * np.abs(base) ** float(delta)
    fm = mu + rng.standard_normal((g, n)) * scale

    width = len(str(g))
    names = np.array([f"d{i + 1:0{width}d}" for i in range(g)])
    data = pd.DataFrame(
        {
            "driver": np.repeat(names, n),
            "speed_kmh": speed_kmh.ravel(),
            "v2": v2.ravel(),
            "acc": acc.ravel(),
            "GasPedal": pedal.ravel(),
            "IntakeAir": intake.ravel(),
            "FM": fm.ravel(),
        }
    )
    truth = PanelTruth(
        beta=dict(zip(FIXED_TERMS, b.tolist())),
        random_sd=dict(zip(RANDOM_TERMS, sd.tolist())),
        sigma=float(sigma),
        delta=None if delta is None else float(delta),
        variance_covariate=variance_covariate,
        random_effects={str(k): re[i].copy() for i, k in enumerate(names)},
    )
    return data, truth


def panel_checksum(data: pd.DataFrame) -> str:
    """SHA-256 of the numeric columns (float64, C order) and driver labels — detects a changed RNG stream."""
    h = hashlib.sha256()
    num = [c for c in data.columns if c != "driver"]
    h.update(",".join(num).encode())
    h.update(np.ascontiguousarray(data[num].to_numpy(dtype=np.float64)).tobytes())
    h.update("\n".join(data["driver"].astype(str).tolist()).encode())
    return h.hexdigest()
