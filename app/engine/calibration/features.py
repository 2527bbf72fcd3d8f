"""Per-second regressors of a vehicle's fuel rate and the candidate formulas built from them.

The response is the observed fuel rate ``q`` [ml/s] averaged over one second (ten 0.1 s grid samples of
``pipeline.preprocess``); every regressor is the mean over the same second of a 0.1 s quantity, so a formula
linear in its regressors holds for the averages as it does for the samples. Regressors (``FEATURES``):

=========  ======================================================  ====================================
name       0.1 s quantity                                          unit
=========  ======================================================  ====================================
kN         k·N, k = cylinders/(120·ρ_fuel)  (eq. 34 per mg/inj)     ml/s per mg/injection
kN_v2      k·N·v²/100                                              (model 42's ``v2`` on the q scale)
kN_acc     k·N·a                                                   (model 42's ``acc``)
kN_pedal   k·N·pedal                                               (model 42's ``GasPedal``)
kN_acc2    k·N·max(a, 0)²                                          (convex acceleration term)
Pm         M·(m_eq a + m g C_r cos θ + m g sin θ)·v/η / 1000       kW (the mass-proportional power)
Pd         M·½ρC_dA v³/η / 1000                                    kW (the aerodynamic power)
Pm2, PmPd, Pd2   Pm², Pm·Pd, Pd²                                   kW²
D          1 where the power is negative and v > 5 m/s (overrun)   –
N          N / 1000                                                1000/min
=========  ======================================================  ====================================

with M = 1 where the reference tractive power is positive. Model 42, ``FM = β0 + β1 v2 + β2 acc +
β3 GasPedal`` [mg/injection], is on the fuel-rate scale ``q = β0 kN + β1 kN_v2 + β2 kN_acc + β3 kN_pedal``
with the same β (eq. 34), and every candidate shares one response: their likelihoods compare (LRT when
nested, AIC/BIC otherwise). The power regressors use the reference road load of the calibration
(``PowerParams``, fixed when a vehicle's calibration starts) so that the statistics of its trips stay
additive.

The power of the thesis's VT-CPFM-1 (eqs. 6–8), P⁺ = max(0, (m_eq a + ½ρC_dA v² + m g C_r cos θ +
m g sin θ) v)/η, is not a statistic itself but, for a car whose mass-proportional forces are a factor φ of
the reference's (``mass_factor``: φ·m_eq, φ·m, the same C_dA),

    P = φ·Pm + Pd,    P2 = P² = φ²·Pm2 + 2φ·PmPd + Pd2

(on the reference's positive-power samples), so a formula in P and P2 is fitted from the statistics for any
φ, and φ itself by maximum likelihood (``fuel``): fuel identifies the car's mass relative to its drag, the
shape of its power demand (research note §2.4), while the scale F/(η·LHV) goes into the slopes. With the
reference mass, a car of another mass gets P⁺ in the wrong mix of inertia and drag, which no slope corrects:
a 0.7× and a 1.3× car replayed at +11 % and −8 %, P⁺² over-estimated ×2 to make up for it.

Candidates (``CANDIDATES``; a candidate is offered when the vehicle logs the signals it needs):

- ``m42`` (the fleet's formula refitted on the vehicle), ``m42_convex`` (+ kN_acc2);
- ``m42_no_pedal``, ``m42_no_pedal_convex`` (the formula without the missing pedal term);
- ``power_linear`` (1 + D + P), ``power`` (VT-CPFM-1: 1 + D + P + P2),
  ``power_rpm_linear`` (1 + D + P + N), ``power_rpm`` (1 + D + P + P2 + N).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

__all__ = [
    "CANDIDATES",
    "FEATURES",
    "PEDAL_SIGNAL",
    "POWER_TERMS",
    "SIMULATED_SIGNALS",
    "Candidate",
    "PowerParams",
    "features_10hz",
]

G_MPS2 = 9.81
FEATURES: tuple[str, ...] = (
    "kN",
    "kN_v2",
    "kN_acc",
    "kN_pedal",
    "kN_acc2",
    "Pm",
    "Pd",
    "Pm2",
    "PmPd",
    "Pd2",
    "D",
    "N",
)
# the power terms of the candidate formulas, made of the statistics for a mass factor φ (module docstring)
POWER_TERMS = ("P", "P2")
RESPONSE = "q_mlps"
PEDAL_SIGNAL = "pedal"
# Signals the vehicle model reproduces when it drives: speed and acceleration. Its throttle is the
# controller's, not the driver's pedal (research note §3.4, last point: a pedal regressor fed with the
# simulated throttle double-counts), and its engine speed follows the profile's automatic shift schedule, not
# the driver's shifting (CAN capture: an rpm term replayed the calibration trip itself at +46 %). Formulas with
# pedal or rpm are fitted and compared, but only speed formulas drive the eco car. Flat shift lines at the
# driver's own in-gear rpm quantiles (90 % up, 10 % down) brought that replay to −0.6 % (the simulated rpm from
# +42..47 % to within 0.5 % median on the real logs) but, flat in throttle, lost harsh accelerations (a synthetic
# harsh trip replayed at −20 %): the lines' load dependence needs the pedal-to-throttle map (issue 10).
SIMULATED_SIGNALS = frozenset({"speed"})
_OVERRUN_MIN_MPS = 5.0


@dataclass(frozen=True)
class Candidate:
    """A candidate formula: its regressors (``"(Intercept)"`` for the constant) and the signals it needs."""

    name: str
    terms: tuple[str, ...]
    signals: frozenset[str]
    description: str

    @property
    def formula(self) -> str:
        """The formula as written in reports (fuel rate q [ml/s])."""
        body = " + ".join("1" if t == "(Intercept)" else t for t in self.terms)
        return f"q ~ {body}" if "(Intercept)" in self.terms else f"q ~ 0 + {body}"


_I = "(Intercept)"
CANDIDATES: tuple[Candidate, ...] = (
    Candidate(
        "m42",
        ("kN", "kN_v2", "kN_acc", "kN_pedal"),
        frozenset({"speed", "rpm", "pedal"}),
        "model 42 refitted on the vehicle (eq. 34 scale)",
    ),
    Candidate(
        "m42_convex",
        ("kN", "kN_v2", "kN_acc", "kN_pedal", "kN_acc2"),
        frozenset({"speed", "rpm", "pedal"}),
        "model 42 + acc⁺² (convex)",
    ),
    Candidate(
        "m42_no_pedal",
        ("kN", "kN_v2", "kN_acc"),
        frozenset({"speed", "rpm"}),
        "model 42 without the pedal term",
    ),
    Candidate(
        "m42_no_pedal_convex",
        ("kN", "kN_v2", "kN_acc", "kN_acc2"),
        frozenset({"speed", "rpm"}),
        "model 42 without pedal + acc⁺² (convex)",
    ),
    Candidate("power_linear", (_I, "D", "P"), frozenset({"speed"}), "α0 + α_D·overrun + α1 P⁺"),
    Candidate(
        "power",
        (_I, "D", "P", "P2"),
        frozenset({"speed"}),
        "VT-CPFM-1: α0 + α_D·overrun + α1 P⁺ + α2 P⁺² (convex)",
    ),
    Candidate(
        "power_rpm_linear",
        (_I, "D", "P", "N"),
        frozenset({"speed", "rpm"}),
        "α0 + α_D·overrun + α1 P⁺ + α_N N",
    ),
    Candidate(
        "power_rpm",
        (_I, "D", "P", "P2", "N"),
        frozenset({"speed", "rpm"}),
        "α0 + α_D·overrun + α1 P⁺ + α2 P⁺² + α_N N (convex)",
    ),
)
CANDIDATE_BY_NAME = {c.name: c for c in CANDIDATES}
# (small, big) pairs nested by one or more terms: tested by a likelihood ratio
NESTED: tuple[tuple[str, str], ...] = (
    ("m42", "m42_convex"),
    ("m42_no_pedal", "m42_no_pedal_convex"),
    ("m42_no_pedal", "m42"),
    ("power_linear", "power"),
    ("power_rpm_linear", "power_rpm"),
    ("power", "power_rpm"),
)


@dataclass(frozen=True)
class PowerParams:
    """Reference constants of the regressors: road load of P⁺ and the eq. 34 factor of kN.

    mass_kg [kg], m_eq_kg [kg] (mass + rotating inertia), cd_a_m2 [m²], cr [-], rho_air_kgpm3 [kg/m³],
    efficiency [-] (drivetrain η), cylinders [-], fuel_density_g_per_l [g/l].
    """

    mass_kg: float
    m_eq_kg: float
    cd_a_m2: float
    cr: float
    rho_air_kgpm3: float
    efficiency: float
    cylinders: int
    fuel_density_g_per_l: float

    @classmethod
    def from_profile(cls, profile) -> PowerParams:
        """The constants of a ``vehicle.VehicleProfile`` (η = mean gear efficiency)."""
        r = float(profile.wheel_radius_m)
        return cls(
            mass_kg=float(profile.mass_kg),
            m_eq_kg=float(profile.mass_kg) + 4.0 * float(profile.wheel_inertia_kgm2) / r**2,
            cd_a_m2=float(profile.cd) * float(profile.frontal_area_m2),
            cr=float(profile.cr),
            rho_air_kgpm3=float(profile.air_density_kgpm3),
            efficiency=float(np.mean(profile.gear_efficiency)),
            cylinders=int(profile.cylinders),
            fuel_density_g_per_l=float(profile.fuel_density_g_per_l),
        )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d) -> PowerParams:
        return cls(**{k: (int(d[k]) if k == "cylinders" else float(d[k])) for k in cls.__dataclass_fields__})

    def wheel_power_parts_w(self, speed_mps, acc_mps2, grade_rad=None) -> tuple[np.ndarray, np.ndarray]:
        """Tractive power at the wheels [W] in two parts (their sum negative: braking): mass-proportional
        (m_eq a + m g C_r cos θ + m g sin θ)·v and aerodynamic ½ρC_dA v³."""
        v = np.asarray(speed_mps, dtype=float)
        a = np.asarray(acc_mps2, dtype=float)
        th = 0.0 if grade_rad is None else np.asarray(grade_rad, dtype=float)
        mass = (self.m_eq_kg * a + self.mass_kg * G_MPS2 * (self.cr * np.cos(th) + np.sin(th))) * v
        return mass, 0.5 * self.rho_air_kgpm3 * self.cd_a_m2 * v**3

    def with_mass_factor(self, mass_factor: float) -> PowerParams:
        """The constants of a car whose mass-proportional forces are ``mass_factor`` [-] times these (φ·m_eq,
        φ·m, the same C_dA)."""
        f = float(mass_factor)
        if not (math.isfinite(f) and f > 0.0):
            raise ValueError(f"mass_factor must be finite and > 0, got {mass_factor!r}")
        return replace(self, mass_kg=self.mass_kg * f, m_eq_kg=self.m_eq_kg * f)

    @property
    def k_mlps_per_mg_rpm(self) -> float:
        """Eq. 34 per ml/s: q [ml/s] = k·N·FM, k = cylinders/(120·ρ_fuel)."""
        return self.cylinders / (120.0 * self.fuel_density_g_per_l)


def features_10hz(params: PowerParams, speed_mps, acc_mps2, pedal_pct=None, rpm=None, grade_rad=None):
    """Every regressor of ``FEATURES`` and the power terms ``P``, ``P2`` (at the params' own mass) per
    sample as a dict of arrays (NaN where a signal is missing)."""
    v = np.asarray(speed_mps, dtype=float)
    a = np.nan_to_num(np.asarray(acc_mps2, dtype=float))
    n = v.shape[0]
    nan = np.full(n, np.nan)
    pw_mass, pw_drag = params.wheel_power_parts_w(v, a, grade_rad)
    pw = pw_mass + pw_drag
    scale = (pw > 0.0) / params.efficiency / 1000.0
    pm_kw, pd_kw = pw_mass * scale, pw_drag * scale
    p_kw = pm_kw + pd_kw
    rpm_arr = nan if rpm is None else np.asarray(rpm, dtype=float)
    kn = params.k_mlps_per_mg_rpm * rpm_arr
    ped = nan if pedal_pct is None else np.asarray(pedal_pct, dtype=float)
    return {
        "kN": kn,
        "kN_v2": kn * v**2 / 100.0,
        "kN_acc": kn * a,
        "kN_pedal": kn * ped,
        "kN_acc2": kn * np.maximum(a, 0.0) ** 2,
        "Pm": pm_kw,
        "Pd": pd_kw,
        "Pm2": pm_kw**2,
        "PmPd": pm_kw * pd_kw,
        "Pd2": pd_kw**2,
        "P": p_kw,
        "P2": p_kw**2,
        "D": ((pw < 0.0) & (v > _OVERRUN_MIN_MPS)).astype(float),
        "N": rpm_arr / 1000.0,
    }


def design(features: dict, terms: tuple[str, ...]) -> np.ndarray:
    """(n, len(terms)) design matrix of ``features`` (``"(Intercept)"`` → ones)."""
    n = len(next(iter(features.values())))
    return np.column_stack([np.ones(n) if t == _I else features[t] for t in terms])


def loglik_ml(rss: float, n: int) -> float:
    """Gaussian log-likelihood at the ML σ² = RSS/n."""
    if n <= 0 or not rss > 0:
        return math.nan
    return -0.5 * n * (math.log(2.0 * math.pi * rss / n) + 1.0)
