"""Fuel-consumption models: the thesis's default mixed model and the classic baselines (thesis ch. II, §3.3).

Every model follows the ``FuelModel`` protocol of the engine contracts: ``response`` (the predicted
column), ``random_terms`` (``()`` for the baselines) and ``predict(data, random_effects=None)``; the
baselines also have ``fit(data) -> fitted copy`` (a new frozen object, never mutated in place).
Column names are the fuel-dataset names of :mod:`app.engine.signals`: ``FM`` [mg/injection], ``v2``
[(m/s)²/100], ``acc`` [m/s²], ``GasPedal`` [%], ``RPM`` [1/min], ``speed_kmh``, ``fc_lps`` [l/s].

Thesis default (model 42, Tables 5 and 8), :func:`thesis_default_model`::

    FM [mg/inj] = 6.80 + 0.77·v2 + 12.95·acc + 0.23·GasPedal + b0 + b1·acc + b2·GasPedal
    v2 = speed_mps²/100,   D = diag(1.46, 88.50, 0.004),   σ = 3.505 mg

Model 46 (Tables 10 and 11), :func:`thesis_heteroscedastic_model`: β = (6.98, 0.72, 13.07, 0.24),
D = diag(1.38, 86.62, 0.005), sd(ε) = 0.58·|μ|^0.63 mg.

VT-Micro (eq. 1; Ahn 1998, Ahn et al. 2002), :class:`VTMicro`::

    ln F = Σ_{i=0..3} Σ_{j=0..3} L_ij v^i a^j   (a ≥ 0),   M_ij for a < 0
    v [km/h], a [km/h/s], F [l/s] (:func:`vt_micro_fuel_mlps` gives ml/s)

The thesis prints the sums from 1; the published model starts at 0 (16 terms per regime, including the
constant). :meth:`VTMicro.published` loads the published light-duty composite matrices of Ahn et al.
(2002) from ``data/vt_micro_ahn2002.json``; ``fit`` re-estimates both matrices by least squares on ln F.

CMEM (eqs. 2–5; Barth et al. 2000), :class:`CMEM`, with the DESIGN.md erratum for eq. 4b::

    FR [g/s] = (K·N·V + P/η)/43.2 · (1 + b1 (N − N0)²),   K = K0 (1 + C (N − N0)),   N0 = 30 √(3.0/V)
    P [kW] = max(P_tract/ε + P_acc, 0),   P_tract [kW] = (A v + B v² + C_t v³ + M (a + g sin θ) v)/1000
    N engine speed [rev/s], V displacement [l], v [m/s], a [m/s²], M [kg]

The thesis writes v in mph and a in mph/s with 0.447 conversions; SI is used here, with A, B, C_t in
N, N·s/m, N·s²/m². Negative power (braking) is clipped to 0: the engine then burns friction fuel only.
FR is converted to l/s with the fuel density. ``fit`` estimates K0 and η by linear least squares of
``43.2·FR/(1 + b1 (N − N0)²) = K0·(1 + C (N − N0)) N V + (1/η)·P`` (the other constants are given).

VT-CPFM-1 (eqs. 6–8; Rakha et al. 2011), :class:`VTCPFM1`::

    F = α0 + α1 P + α2 P²  (P ≥ 0),   F = α0  (P < 0)
    P [kW] = (R + 1.04 m a) / (3600 η_d) · v,   v [km/h], a [m/s²], R [N]
    R = ρ/25.92 · C_d C_h A_f v² + m g C_r0/1000 (C_r1 v + C_r2) + m g G

(25.92 = 3.6²; the thesis prints 25.91). α are fitted by least squares on the driver's data.

Lee et al. (eqs. 9–11), :class:`LeePolynomial`: ``FUEL_RPM = a x² + b x + c``, ``FUEL_TPS = d y + e``,
``FUEL_Poly22 = p00 + p10 x + p01 y + p20 x² + p11 x y + p02 y²`` with x = RPM, y = GasPedal (throttle),
fitted by least squares.

:func:`rank_models` fits each model on calibration drivers and reports RMSE and MAPE on control drivers.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol

import numpy as np
import pandas as pd

__all__ = [
    "CMEM",
    "VTCPFM1",
    "FitInfo",
    "FuelModel",
    "LeePolynomial",
    "LinearFuelModel",
    "VTMicro",
    "rank_models",
    "thesis_default_model",
    "thesis_heteroscedastic_model",
    "vt_micro_fuel_mlps",
]

G_MPS2 = 9.81


class FuelModel(Protocol):
    """What every fuel model offers (engine contracts)."""

    response: str
    random_terms: tuple[str, ...]

    def predict(self, data: pd.DataFrame, random_effects: np.ndarray | None = None) -> np.ndarray: ...


def _term_column(data: pd.DataFrame, term: str) -> np.ndarray:
    if term == "(Intercept)":
        return np.ones(len(data))
    if term not in data.columns:
        raise ValueError(f"data lacks column {term!r} needed by the model; has {list(data.columns)}")
    column = data[term]
    if column.dtype == np.float64:  # already numeric (design_frame): to_numeric would return it unchanged
        return column.to_numpy()
    return pd.to_numeric(column, errors="coerce").to_numpy(dtype=float, na_value=np.nan)


def _matrix(data: pd.DataFrame, terms: tuple[str, ...]) -> np.ndarray:
    if not isinstance(data, pd.DataFrame):
        raise ValueError(f"data must be a pandas DataFrame, got {type(data).__name__}")
    return np.column_stack([_term_column(data, t) for t in terms]) if terms else np.zeros((len(data), 0))


@dataclass(frozen=True)
class LinearFuelModel:
    """A fitted linear (mixed) fuel model ``y = X β + Z b`` with named terms.

    Attributes
    ----------
    response : str
        Predicted column (``"FM"`` [mg/injection]).
    fixed_terms : tuple of str
        Fixed-effect columns, ``"(Intercept)"`` for the constant.
    beta : tuple of float
        Fixed effects, ordered as ``fixed_terms``.
    random_terms : tuple of str
        Random-effect columns.
    random_cov : tuple of tuple of float
        Covariance D of the random effects (absolute, in squared response units per squared regressor).
    sigma : float
        Residual SD [response units]; with ``variance_power`` δ the SD of a row is ``σ·|μ|^δ``.
    variance_power : float or None
        δ of nlme's ``varPower(~fitted(.))`` (model 46), None for homoscedastic residuals.
    label : str
        Human-readable name.
    """

    response: str
    fixed_terms: tuple[str, ...]
    beta: tuple[float, ...]
    random_terms: tuple[str, ...] = ()
    random_cov: tuple[tuple[float, ...], ...] = ()
    sigma: float = float("nan")
    variance_power: float | None = None
    label: str = ""

    def __post_init__(self) -> None:
        if len(self.beta) != len(self.fixed_terms):
            raise ValueError(f"beta has {len(self.beta)} values for {len(self.fixed_terms)} fixed_terms")
        q = len(self.random_terms)
        if self.random_cov and (len(self.random_cov) != q or any(len(r) != q for r in self.random_cov)):
            raise ValueError(f"random_cov must be {q}x{q} like random_terms")

    @property
    def fixed_effects(self) -> dict[str, float]:
        """Fixed effects by term name."""
        return dict(zip(self.fixed_terms, self.beta))

    def residual_sd(self, fitted) -> np.ndarray:
        """SD of the residual at each fitted value μ: σ, or σ·|μ|^δ with a variance power [response units]."""
        mu = np.asarray(fitted, dtype=float)
        if self.variance_power is None:
            return np.full(mu.shape, self.sigma)
        return self.sigma * np.abs(mu) ** self.variance_power

    def predict(self, data: pd.DataFrame, random_effects: np.ndarray | None = None) -> np.ndarray:
        """``X β`` (+ ``Z b`` when ``random_effects`` b, ordered as ``random_terms``, is given) [response units]."""
        y = _matrix(data, self.fixed_terms) @ np.asarray(self.beta, dtype=float)
        if random_effects is not None:
            b = np.asarray(random_effects, dtype=float)
            if b.shape != (len(self.random_terms),):
                raise ValueError(
                    f"random_effects must have shape ({len(self.random_terms)},) "
                    f"ordered as {self.random_terms}, got {b.shape}"
                )
            y = y + _matrix(data, self.random_terms) @ b
        return y


def thesis_default_model() -> LinearFuelModel:
    """Model (42) of the thesis with Table 5's fixed effects and Table 8's diagonal D.

    Units: FM [mg/injection]; ``v2`` = speed_mps²/100 [(m/s)²/100]; ``acc`` [m/s²]; ``GasPedal`` [%].
    Random terms ``("(Intercept)", "acc", "GasPedal")`` with D = diag(1.46, 88.50, 0.004); σ = 3.505 mg.
    """
    return LinearFuelModel(
        response="FM",
        fixed_terms=("(Intercept)", "v2", "acc", "GasPedal"),
        beta=(6.80, 0.77, 12.95, 0.23),
        random_terms=("(Intercept)", "acc", "GasPedal"),
        random_cov=((1.46, 0.0, 0.0), (0.0, 88.50, 0.0), (0.0, 0.0, 0.004)),
        sigma=3.505,
        label="thesis model (42), Tables 5 and 8",
    )


def thesis_heteroscedastic_model() -> LinearFuelModel:
    """Model (46) of the thesis: Table 10's fixed effects, Table 11's diagonal D, varPower of the fitted values.

    FM = 6.98 + 0.72·v2 + 13.07·acc + 0.24·GasPedal (+ b), D = diag(1.38, 86.62, 0.005),
    sd(ε) = 0.58·|μ|^0.63 mg. Units as :func:`thesis_default_model`. Table 11's d22 = 86.62 gives an SD of
    9.31 where Table 10 prints 9.36 (87.6); D is taken from Table 11, as Table 8 is for model 42.
    """
    return LinearFuelModel(
        response="FM",
        fixed_terms=("(Intercept)", "v2", "acc", "GasPedal"),
        beta=(6.98, 0.72, 13.07, 0.24),
        random_terms=("(Intercept)", "acc", "GasPedal"),
        random_cov=((1.38, 0.0, 0.0), (0.0, 86.62, 0.0), (0.0, 0.0, 0.005)),
        sigma=0.58,
        variance_power=0.63,
        label="thesis model (46), Tables 10 and 11",
    )


# ---------------------------------------------------------------- baselines: shared pieces

_DATA = Path(__file__).resolve().parent / "data"


def _response(data: pd.DataFrame, name: str, model: str) -> np.ndarray:
    if not isinstance(data, pd.DataFrame):
        raise ValueError(f"data must be a pandas DataFrame, got {type(data).__name__}")
    if name not in data.columns:
        raise ValueError(f"{model}.fit: data lacks the response column {name!r}; has {list(data.columns)}")
    return _term_column(data, name)


def _lstsq(x: np.ndarray, y: np.ndarray, model: str) -> tuple[np.ndarray, int, tuple[str, ...]]:
    """Least squares on finite rows, columns scaled to unit RMS for conditioning."""
    ok = np.isfinite(y) & np.all(np.isfinite(x), axis=1)
    p = x.shape[1]
    if ok.sum() < p:
        raise ValueError(f"{model}.fit: needs at least {p} complete rows, got {int(ok.sum())}")
    xs, ys = x[ok], y[ok]
    scale = np.sqrt(np.mean(xs**2, axis=0))
    scale[scale == 0.0] = 1.0
    coef, _, rank, _ = np.linalg.lstsq(xs / scale, ys, rcond=None)
    warns = (
        () if rank == p else (f"design matrix has rank {rank} < {p}: some coefficients are not identified",)
    )
    return coef / scale, int(ok.sum()), warns


@dataclass(frozen=True)
class FitInfo:
    """How a baseline was fitted: rows used, residual RMSE [response units] and the solver's status."""

    n: int
    rmse: float
    converged: bool
    message: str
    nit: int = 1
    warnings: tuple[str, ...] = ()


def _info(n: int, resid: np.ndarray, warns: tuple[str, ...]) -> FitInfo:
    rmse = float(np.sqrt(np.nanmean(resid**2)))
    ok = not warns
    return FitInfo(
        n=n, rmse=rmse, converged=ok, message="least squares solved" if ok else warns[0], warnings=warns
    )


def _require_fitted(model, coef) -> None:
    if coef is None:
        raise ValueError(f"{type(model).__name__} is not fitted: call fit(data) first or give coefficients")


def _no_random(model, random_effects) -> None:
    if random_effects is not None and np.size(random_effects) != 0:
        raise ValueError(
            f"{type(model).__name__} has no random terms, got random_effects of size "
            f"{np.size(random_effects)}"
        )


# ---------------------------------------------------------------- VT-Micro (eq. 1)


def _vt_micro_design(speed_kmh: np.ndarray, acc_kmhps: np.ndarray) -> np.ndarray:
    """16 monomials v^i a^j, column 4·i + j."""
    return np.column_stack([speed_kmh**i * acc_kmhps**j for i in range(4) for j in range(4)])


def vt_micro_fuel_mlps(speed_kmh, acc_kmhps, l_coef, m_coef) -> np.ndarray:
    """VT-Micro fuel rate, eq. 1, in millilitres per second.

    Parameters
    ----------
    speed_kmh : array_like
        Speed [km/h].
    acc_kmhps : array_like
        Acceleration [km/h/s] (1 m/s² = 3.6 km/h/s).
    l_coef, m_coef : array_like
        4×4 coefficient matrices for a ≥ 0 and a < 0, indexed [power of speed, power of acceleration],
        for ln of the fuel rate in l/s.

    Returns
    -------
    numpy.ndarray
        Fuel rate [ml/s].
    """
    v = np.asarray(speed_kmh, dtype=float)
    a = np.asarray(acc_kmhps, dtype=float)
    lm = np.asarray(l_coef, dtype=float).reshape(16)
    mm = np.asarray(m_coef, dtype=float).reshape(16)
    x = _vt_micro_design(np.ravel(v), np.ravel(a))
    ln_f = np.where(np.ravel(a) >= 0.0, x @ lm, x @ mm)
    return (1000.0 * np.exp(ln_f)).reshape(np.broadcast(v, a).shape)


def _matrix_tuple(m) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(c) for c in row) for row in m)


@dataclass(frozen=True)
class VTMicro:
    """VT-Micro dual-regime model (eq. 1); predicts ``fc_lps`` [l/s] from ``speed_kmh`` and ``acc`` [m/s²].

    ``l_coef``/``m_coef`` are 4×4 tuples indexed [power of speed, power of acceleration] (v [km/h],
    a [km/h/s], ln F [l/s]). Use :meth:`published` for Ahn et al. (2002) or :meth:`fit` on data.

    A cubic polynomial in an exponent explodes outside the data it was fitted on (one noisy IMU sample at
    5 m/s² = 18 km/h/s gives fuel rates of 10³⁰ l/s), so inputs are clipped to ``speed_range_kmh`` and
    ``acc_range_kmhps``: the calibration data's range after :meth:`fit`; for :meth:`published` an
    assumed envelope of 0–120 km/h and ±5 km/h/s (no range ships with the matrices).
    """

    l_coef: tuple[tuple[float, ...], ...] | None = None
    m_coef: tuple[tuple[float, ...], ...] | None = None
    speed_range_kmh: tuple[float, float] = (0.0, 120.0)
    acc_range_kmhps: tuple[float, float] = (-5.0, 5.0)
    response: str = "fc_lps"
    random_terms: tuple[str, ...] = ()
    source: str = ""
    info: FitInfo | None = None

    @classmethod
    def published(cls) -> VTMicro:
        """The light-duty composite coefficients of Ahn et al. (2002)."""
        table = json.loads((_DATA / "vt_micro_ahn2002.json").read_text())
        return cls(l_coef=_matrix_tuple(table["L"]), m_coef=_matrix_tuple(table["M"]), source=table["source"])

    @property
    def is_fitted(self) -> bool:
        """True when the coefficient matrices are set (published or fitted)."""
        return self.l_coef is not None

    @staticmethod
    def _inputs(data: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
        return _term_column(data, "speed_kmh"), _term_column(data, "acc") * 3.6

    def predict(self, data: pd.DataFrame, random_effects: np.ndarray | None = None) -> np.ndarray:
        """Fuel rate [l/s]."""
        _require_fitted(self, self.l_coef)
        _no_random(self, random_effects)
        v, a = self._inputs(data)
        v = np.clip(v, *self.speed_range_kmh)
        a = np.clip(a, *self.acc_range_kmhps)
        return vt_micro_fuel_mlps(v, a, self.l_coef, self.m_coef) / 1000.0

    def fit(self, data: pd.DataFrame) -> VTMicro:
        """Least squares of ln(response) on the 16 monomials, separately for a ≥ 0 and a < 0."""
        y = _response(data, self.response, "VTMicro")
        v, a = self._inputs(data)
        with np.errstate(divide="ignore", invalid="ignore"):
            ln_y = np.where(y > 0.0, np.log(np.where(y > 0.0, y, 1.0)), np.nan)
        x = _vt_micro_design(v, a)
        coefs, n_total, warns = [], 0, ()
        for mask in (a >= 0.0, a < 0.0):
            c, n, w = _lstsq(x[mask], ln_y[mask], "VTMicro")
            coefs.append(_matrix_tuple(c.reshape(4, 4)))
            n_total += n
            warns += w
        used = np.isfinite(ln_y) & np.isfinite(v) & np.isfinite(a)
        fitted = replace(
            self,
            l_coef=coefs[0],
            m_coef=coefs[1],
            source="least squares",
            info=None,
            speed_range_kmh=(float(v[used].min()), float(v[used].max())),
            acc_range_kmhps=(float(a[used].min()), float(a[used].max())),
        )
        resid = fitted.predict(data) - y
        return replace(fitted, info=_info(n_total, resid, warns))


# ---------------------------------------------------------------- VT-CPFM-1 (eqs. 6–8)


@dataclass(frozen=True)
class VTCPFM1:
    """VT-CPFM-1 (eqs. 6–8): fuel rate quadratic in the power demand; predicts ``fc_lps`` [l/s].

    Parameters
    ----------
    mass_kg : float
        Vehicle mass [kg].
    cd : float
        Drag coefficient [-].
    frontal_area_m2 : float
        Frontal area [m²].
    ch : float
        Altitude correction factor [-] (1 − 0.085·altitude_km).
    cr0, cr1, cr2 : float
        Rolling resistance constants [-], [h/km], [-] (Rakha et al.: 1.75, 0.0328, 4.575).
    eta_d : float
        Driveline efficiency [-].
    air_density_kg_per_m3 : float
        Air density [kg/m³].
    alpha : tuple of float, optional
        (α0 [l/s], α1 [l/s/kW], α2 [l/s/kW²]); set by :meth:`fit`.

    Inputs are ``speed_kmh``, ``acc`` [m/s²] and, if present, ``grade`` [-] (rise over run).
    """

    mass_kg: float = 1500.0
    cd: float = 0.32
    frontal_area_m2: float = 2.3
    ch: float = 1.0
    cr0: float = 1.75
    cr1: float = 0.0328
    cr2: float = 4.575
    eta_d: float = 0.92
    air_density_kg_per_m3: float = 1.2256
    alpha: tuple[float, float, float] | None = None
    response: str = "fc_lps"
    random_terms: tuple[str, ...] = ()
    info: FitInfo | None = None

    def __post_init__(self) -> None:
        for name in ("mass_kg", "cd", "frontal_area_m2", "ch", "eta_d", "air_density_kg_per_m3"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0.0:
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")

    @classmethod
    def from_profile(cls, profile) -> VTCPFM1:
        """Constants from a vehicle profile (``mass_kg``, ``cd``, ``frontal_area_m2``, ``cr``,
        ``air_density_kgpm3``, as :class:`app.engine.vehicle.VehicleProfile`); its constant rolling
        coefficient C_r becomes c_r0 = 1000·C_r, c_r1 = 0, c_r2 = 1 in eq. 8."""
        return cls(
            mass_kg=float(profile.mass_kg),
            cd=float(profile.cd),
            frontal_area_m2=float(profile.frontal_area_m2),
            cr0=1000.0 * float(profile.cr),
            cr1=0.0,
            cr2=1.0,
            air_density_kg_per_m3=float(profile.air_density_kgpm3),
        )

    @property
    def is_fitted(self) -> bool:
        """True when α is set."""
        return self.alpha is not None

    def power_kw(self, data: pd.DataFrame) -> np.ndarray:
        """Power demand P(t) of eq. 7 [kW]."""
        v = _term_column(data, "speed_kmh")
        a = _term_column(data, "acc")
        grade = _term_column(data, "grade") if "grade" in data.columns else np.zeros(len(data))
        resistance_n = (
            self.air_density_kg_per_m3 / 25.92 * self.cd * self.ch * self.frontal_area_m2 * v**2
            + self.mass_kg * G_MPS2 * self.cr0 / 1000.0 * (self.cr1 * v + self.cr2)
            + self.mass_kg * G_MPS2 * grade
        )
        return (resistance_n + 1.04 * self.mass_kg * a) / (3600.0 * self.eta_d) * v

    def _design(self, data: pd.DataFrame) -> np.ndarray:
        p = np.maximum(self.power_kw(data), 0.0)
        return np.column_stack([np.ones(len(data)), p, p**2])

    def predict(self, data: pd.DataFrame, random_effects: np.ndarray | None = None) -> np.ndarray:
        """Fuel rate [l/s]: α0 + α1 P + α2 P² for P ≥ 0, α0 for P < 0."""
        _require_fitted(self, self.alpha)
        _no_random(self, random_effects)
        return self._design(data) @ np.asarray(self.alpha)

    def fit(self, data: pd.DataFrame) -> VTCPFM1:
        """α by least squares on the driver's data."""
        y = _response(data, self.response, "VTCPFM1")
        coef, n, warns = _lstsq(self._design(data), y, "VTCPFM1")
        fitted = replace(self, alpha=tuple(float(c) for c in coef))
        return replace(fitted, info=_info(n, fitted.predict(data) - y, warns))


# ---------------------------------------------------------------- CMEM (eqs. 2–5)


@dataclass(frozen=True)
class CMEM:
    """CMEM fuel rate (eqs. 2–5, eq. 4b as in DESIGN.md's erratum); predicts ``fc_lps`` [l/s].

    Parameters
    ----------
    displacement_l : float
        Engine displacement V [l].
    mass_kg : float
        Vehicle mass with rotating-inertia correction M [kg].
    road_a_n, road_b_nspm, road_c_ns2pm2 : float
        Road-load coefficients A [N], B [N·s/m], C_t [N·s²/m²].
    k0_kj_per_rev_l : float
        Engine friction factor K0 [kJ/(rev·l)].
    eta : float
        Indicated efficiency η [-] (≈ 0.45 for diesel).
    drivetrain_eff : float
        Drivetrain efficiency ε [-].
    accessory_kw : float
        Accessory power P_acc [kW].
    c_friction : float
        C of eq. 3 [s/rev] (≈ 0.00125).
    b1 : float
        b1 of eq. 2 [s²/rev²] (≈ 1e-4).
    fuel_density_g_per_l : float
        For the conversion of FR [g/s] to [l/s].

    Inputs are ``RPM`` [1/min], ``speed_kmh``, ``acc`` [m/s²] and, if present, ``grade_rad`` [rad].
    """

    displacement_l: float = 1.9
    mass_kg: float = 1500.0
    road_a_n: float = 150.0
    road_b_nspm: float = 2.0
    road_c_ns2pm2: float = 0.45
    k0_kj_per_rev_l: float = 0.2
    eta: float = 0.45
    drivetrain_eff: float = 0.9
    accessory_kw: float = 0.0
    c_friction: float = 0.00125
    b1: float = 1e-4
    fuel_density_g_per_l: float = 825.0
    response: str = "fc_lps"
    random_terms: tuple[str, ...] = ()
    info: FitInfo | None = None

    def __post_init__(self) -> None:
        for name in ("displacement_l", "mass_kg", "eta", "drivetrain_eff", "fuel_density_g_per_l"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0.0:
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")

    @classmethod
    def from_profile(cls, profile) -> CMEM:
        """Constants from a vehicle profile (as :class:`app.engine.vehicle.VehicleProfile`): road load
        A = m g C_r, B = 0, C_t = ½ ρ C_d A_f; displacement and fuel density; K0 and η stay a priori."""
        return cls(
            displacement_l=float(profile.displacement_l),
            mass_kg=float(profile.mass_kg),
            road_a_n=float(profile.mass_kg) * G_MPS2 * float(profile.cr),
            road_b_nspm=0.0,
            road_c_ns2pm2=0.5
            * float(profile.air_density_kgpm3)
            * float(profile.cd)
            * float(profile.frontal_area_m2),
            fuel_density_g_per_l=float(profile.fuel_density_g_per_l),
        )

    @property
    def is_fitted(self) -> bool:
        """True for a model returned by :meth:`fit` (the constructor's K0 and η are a-priori values)."""
        return self.info is not None

    @property
    def idle_rev_per_s(self) -> float:
        """N0 of eq. 5 [rev/s]."""
        return 30.0 * np.sqrt(3.0 / self.displacement_l)

    def tractive_power_kw(self, data: pd.DataFrame) -> np.ndarray:
        """P_tract of eq. 4b [kW]."""
        v = _term_column(data, "speed_kmh") / 3.6
        a = _term_column(data, "acc")
        theta = _term_column(data, "grade_rad") if "grade_rad" in data.columns else np.zeros(len(data))
        force = (
            self.road_a_n
            + self.road_b_nspm * v
            + self.road_c_ns2pm2 * v**2
            + self.mass_kg * (a + G_MPS2 * np.sin(theta))
        )
        return force * v / 1000.0

    def _terms(self, data: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(friction regressor N V (1 + C (N − N0)) [rev·l/s], engine power P [kW], speed factor [-])."""
        n = _term_column(data, "RPM") / 60.0
        dn = n - self.idle_rev_per_s
        friction = n * self.displacement_l * (1.0 + self.c_friction * dn)
        power = np.maximum(self.tractive_power_kw(data) / self.drivetrain_eff + self.accessory_kw, 0.0)
        return friction, power, 1.0 + self.b1 * dn**2

    def predict(self, data: pd.DataFrame, random_effects: np.ndarray | None = None) -> np.ndarray:
        """Fuel rate [l/s] (eq. 2 divided by the fuel density)."""
        _no_random(self, random_effects)
        friction, power, factor = self._terms(data)
        fr_gps = (self.k0_kj_per_rev_l * friction + power / self.eta) / 43.2 * factor
        return fr_gps / self.fuel_density_g_per_l

    def fit(self, data: pd.DataFrame) -> CMEM:
        """K0 and η by linear least squares (see the module docstring)."""
        y = _response(data, self.response, "CMEM")
        friction, power, factor = self._terms(data)
        target = y * self.fuel_density_g_per_l * 43.2 / factor
        coef, n, warns = _lstsq(np.column_stack([friction, power]), target, "CMEM")
        if coef[1] <= 0.0:
            raise ValueError(
                f"CMEM.fit: the fitted 1/eta is not positive ({coef[1]!r}); the data do not "
                "show fuel rising with power"
            )
        fitted = replace(self, k0_kj_per_rev_l=float(coef[0]), eta=float(1.0 / coef[1]))
        return replace(fitted, info=_info(n, fitted.predict(data) - y, warns))


# ---------------------------------------------------------------- Lee et al. (eqs. 9–11)

_LEE_TERMS = {
    "rpm": ("1", "x", "x2"),
    "tps": ("1", "y"),
    "poly22": ("1", "x", "y", "x2", "xy", "y2"),
}


@dataclass(frozen=True)
class LeePolynomial:
    """Lee et al. (2011) regressions (eqs. 9–11) of fuel on RPM (x) and throttle/pedal (y).

    ``kind`` is ``"rpm"`` (c + b x + a x²), ``"tps"`` (e + d y) or ``"poly22"``
    (p00 + p10 x + p01 y + p20 x² + p11 x y + p02 y²). ``coef`` follows the order of
    :attr:`terms`. ``response`` defaults to ``"FM"`` [mg/injection] (any fuel column works).
    """

    kind: str = "poly22"
    coef: tuple[float, ...] | None = None
    response: str = "FM"
    random_terms: tuple[str, ...] = ()
    rpm_column: str = "RPM"
    throttle_column: str = "GasPedal"
    info: FitInfo | None = None

    def __post_init__(self) -> None:
        if self.kind not in _LEE_TERMS:
            raise ValueError(f"kind must be one of {sorted(_LEE_TERMS)}, got {self.kind!r}")
        if self.coef is not None and len(self.coef) != len(self.terms):
            raise ValueError(f"coef must have {len(self.terms)} values for kind {self.kind!r}")

    @property
    def is_fitted(self) -> bool:
        """True when the coefficients are set."""
        return self.coef is not None

    @property
    def terms(self) -> tuple[str, ...]:
        """Names of the regressors, in the order of ``coef``."""
        return _LEE_TERMS[self.kind]

    def _design(self, data: pd.DataFrame) -> np.ndarray:
        n = len(data)
        x = _term_column(data, self.rpm_column) if self.kind != "tps" else np.zeros(n)
        y = _term_column(data, self.throttle_column) if self.kind != "rpm" else np.zeros(n)
        cols = {"1": np.ones(n), "x": x, "y": y, "x2": x * x, "xy": x * y, "y2": y * y}
        return np.column_stack([cols[t] for t in self.terms])

    def predict(self, data: pd.DataFrame, random_effects: np.ndarray | None = None) -> np.ndarray:
        """Predicted response [response units]."""
        _require_fitted(self, self.coef)
        _no_random(self, random_effects)
        return self._design(data) @ np.asarray(self.coef)

    def fit(self, data: pd.DataFrame) -> LeePolynomial:
        """Ordinary least squares."""
        y = _response(data, self.response, "LeePolynomial")
        coef, n, warns = _lstsq(self._design(data), y, "LeePolynomial")
        fitted = replace(self, coef=tuple(float(c) for c in coef))
        return replace(fitted, info=_info(n, fitted.predict(data) - y, warns))


# ---------------------------------------------------------------- ranking


def rank_models(
    models,
    calibration: pd.DataFrame,
    control: pd.DataFrame,
    *,
    cylinders: int = 4,
    fuel_density_g_per_l: float = 825.0,
) -> pd.DataFrame:
    """Fit each model on the calibration drivers and score it on the control drivers (thesis eqs. 49–51).

    Parameters
    ----------
    models : dict[str, model] or sequence of models
        Models with ``predict``. A baseline that is not fitted yet (``is_fitted`` False: no
        coefficients, or a CMEM with a-priori constants) is fitted on ``calibration`` first; fitted
        models (:meth:`VTMicro.published`, an ``LmmFit``, :func:`thesis_default_model`) are scored as given.
    calibration, control : pandas.DataFrame
        Fuel datasets (:func:`app.engine.signals.build_fuel_dataset`), with ``FM`` [mg], ``fc_lps`` [l/s]
        and ``RPM`` [1/min] besides each model's inputs.
    cylinders : int
        For converting FM predictions to fuel rate with eq. 34 [-].
    fuel_density_g_per_l : float
        Likewise [g/l].

    Returns
    -------
    pandas.DataFrame
        One row per model, best first by ``mape_fuel_pct``: ``model``, ``response``, ``n_control``,
        ``rmse`` and ``mape_pct`` on the model's own response, ``rmse_fuel_lps`` and ``mape_fuel_pct`` on
        the fuel rate [l/s] (comparable across models), ``err_aggr_pct`` (eq. 51: |C − Ĉ|/C of each
        control driver's total fuel, averaged over drivers; the whole set when there is no ``driver``
        column), ``fit_warnings``. Percentages are 100× the thesis's fractions (Table 12).
    """
    from app.engine.signals import fuel_rate_lps_from_fm

    items = models.items() if isinstance(models, dict) else ((type(m).__name__, m) for m in models)
    if not isinstance(control, pd.DataFrame) or len(control) == 0:
        raise ValueError("control must be a non-empty DataFrame")
    fuel = _term_column(control, "fc_lps")
    groups = (
        control["driver"].astype(str).to_numpy() if "driver" in control.columns else np.zeros(len(control))
    )
    rows = []
    for name, model in items:
        warns: tuple[str, ...] = ()
        if hasattr(model, "fit") and not getattr(model, "is_fitted", False):
            model = model.fit(calibration)
        info = getattr(model, "info", None)
        warns = info.warnings if info is not None else ()
        pred = np.asarray(model.predict(control), dtype=float)
        y = _term_column(control, model.response)
        if model.response == "FM":
            pred_fuel = fuel_rate_lps_from_fm(
                pred, _term_column(control, "RPM"), cylinders, fuel_density_g_per_l
            )
        elif model.response == "fc_lps":
            pred_fuel = pred
        else:
            pred_fuel = np.full(len(control), np.nan)
        rows.append(
            {
                "model": str(name),
                "response": model.response,
                "n_control": len(control),
                "rmse": _rmse(pred, y),
                "mape_pct": _mape(pred, y),
                "rmse_fuel_lps": _rmse(pred_fuel, fuel),
                "mape_fuel_pct": _mape(pred_fuel, fuel),
                "err_aggr_pct": _err_aggr_pct(pred_fuel, fuel, groups),
                "fit_warnings": "; ".join(warns),
            }
        )
    table = pd.DataFrame(rows)
    return table.sort_values("mape_fuel_pct", kind="stable", na_position="last").reset_index(drop=True)


def _err_aggr_pct(pred: np.ndarray, obs: np.ndarray, groups: np.ndarray) -> float:
    ok = np.isfinite(pred) & np.isfinite(obs)
    errors = []
    for g in np.unique(groups[ok]):
        sel = ok & (groups == g)
        total = obs[sel].sum()
        if total > 0.0:
            errors.append(abs(total - pred[sel].sum()) / total)
    return float(100.0 * np.mean(errors)) if errors else float("nan")


def _rmse(pred: np.ndarray, obs: np.ndarray) -> float:
    ok = np.isfinite(pred) & np.isfinite(obs)
    return float(np.sqrt(np.mean((pred[ok] - obs[ok]) ** 2))) if ok.any() else float("nan")


def _mape(pred: np.ndarray, obs: np.ndarray) -> float:
    ok = np.isfinite(pred) & np.isfinite(obs) & (obs != 0.0)
    return float(100.0 * np.mean(np.abs((pred[ok] - obs[ok]) / obs[ok]))) if ok.any() else float("nan")
