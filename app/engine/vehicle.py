"""Longitudinal vehicle dynamics: body, driven wheels, Pacejka tyre, engine, clutch, gearbox, ABS, controller.

Implements the "vehicle dynamics" block of the thesis's simulated driver (§4.1, figs. 25-30): the desired
acceleration of the ACC becomes throttle and brake, and the powertrain decides what the car can really do.
It runs at 1000 Hz (thesis §4.2: "an execution frequency of 1000 Hz ... because of differential
equations' resolution problems") and reports at the 10 Hz control rate the "Applied" vector (position,
speed, acceleration), "RPM" and "Throttle" — the independent variables of the fuel model (eqs. 34, 46).

Notation (SI; ``_kg _m _mps _radps _nm _n _w`` in names)::

    body        m_eq dv/dt = F_x - F_bu - ½ ρ C_d A v² - m g C_r cos θ - m g sin θ
                m_eq = m + J_u / r²            (undriven axle rolls without slip, inertia J_u)
    driven axle (J_d + J_refl) dω/dt = T_in - T_bd - r F_x
                T_in = η_g i T_e (T_e ≥ 0) or i T_e / η_g (T_e < 0),  i = i_g i_f,
                J_refl = J_e i² while the clutch is locked
    tyre        F_x = D sin(C atan(B κ - E (B κ - atan B κ))),  D = μ F_z,d   (Pacejka magic formula)
                κ = (ω r - v) / max(|v|, v_eps)
                F_z,d = m g cos θ f_d -/+ m (a + g sin θ) h / L  (static split + load transfer, - for
                front drive; a of the last control step; h = cg_height_m = 0 switches transfer off)
    engine      T_e(n, u) = T_ct(n) + u_eff (T_fl(n) - T_ct(n)),  u_eff = u clip((n_max - n)/band, 0, 1)
    clutch      locked: n_e = n_ws = ω i 30/π;  slipping: n_e = n_idle + u (n_launch - n_idle) ≥ n_ws,
                transmitted torque max(T_e(n_e, u), 0) (quasi-static engine speed: the idle governor
                holds n_e, engine inertia acts only when locked); locks once n_ws ≥ n_e, opens when
                n_ws < 0.9 n_idle
    gearbox     up when n_ws > n_up(u), down when n_ws < n_dn(u) (linear in u between the 0 % and
                100 % lines; n_dn < step · n_up is checked so there is no hunting), only after the
                minimum time in gear; decided once per control step, a downshift may skip gears,
                shifts are instantaneous (no torque gap)
    brakes      T_b = b T_b,max; the driven axle's share f_b,d is modulated by ABS
                u_abs = clip(1 + K_p e + ∫K_i e, 0, 1), e = κ + κ_target, active once κ < -threshold;
                the undriven axle's force T_b (1 - f_b,d)/r is capped at the tyre force at the target
                slip (an idealised ABS on that axle); ABS is off below abs_min_speed_mps (as real units)
    traction    the same PI law (same gains and target) trims the throttle (u_eff · u_tcs) once
                κ > threshold under drive (the thesis's ABS block also uses "two proportional-integral
                controllers")
    controller  F = M_eff a* + F_aero + F_roll + F_grade + m_eq (K_p (a* - a) + K_i ∫(a* - a) dt) at 10 Hz,
                M_eff = m_eq + (J_d + J_refl)/r²; F ≥ F(u = 0) -> throttle, else brake;
                conditional-integration anti-windup; brake hold at standstill.

Numerics: a linearly implicit Euler step of 1 ms. The stiff mode is the tyre slip (rate
r² C_κ/(J v_eps), ~10⁴ s⁻¹ at crawl speed, clutch open), so the tyre force is linearised in the slip velocity
s = ω r - v: F_eff = F(κ) + k Δs, k = max(dF/dκ, 0)/max(|v|, v_eps), and Δv, Δω are solved in closed
form — unconditionally stable for the slip mode, first-order accurate, and well defined at v = 0 (v_eps
keeps κ finite: at standstill κ = ω r / v_eps is a slip velocity in units of v_eps). Speeds are clamped
at zero (no reverse). Energy is booked with midpoint speeds, so the discrete balance closes to rounding:
∫T_shaft ω = Δ(½ m_eq v² + ½ J_d ω²) + ∫(F_aero + F_roll + F_grade) v + ∫(T_bd ω + F_bu v)
+ ∫F_x (ω r - v) + standstill clamp, where T_shaft = T_in - J_refl dω/dt reaches the wheels.
The magic formula and its slope come from a table of quintic Hermite cells built from the closed form per
profile (2e-12 of D at most, see ``magic_formula_table``): two ``atan`` and a ``sin`` per 1 ms step were half
of the kernel's time, a table lookup and two Horner polynomials are a fifth of that.

The kernel is numba ``@njit(cache=True)``: ``step_control`` (controller, then round(dt_control/dt)
substeps) and ``advance`` (open-loop pedals) act in place on the state vector of ``init_state``;
``simulate`` and ``simulate_pedals`` are the numpy-facing wrappers.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np
from numba import njit

__all__ = [
    "N_STATE",
    "PROFILES",
    "VehicleProfile",
    "VehicleRun",
    "advance",
    "init_state",
    "kinetic_energy_j",
    "load_profile",
    "magic_formula",
    "simulate",
    "simulate_pedals",
    "step_control",
]

DATA_DIR = Path(__file__).resolve().parent / "data" / "vehicles"
PROFILES: tuple[str, ...] = tuple(sorted(p.stem for p in DATA_DIR.glob("*.json")))
DEFAULT_PROFILE = "diesel_mpv"
G_MPS2 = 9.80665
_MAP_STEP_RPM = 25.0

# ---- state vector indices -------------------------------------------------------------------------------
S_X_M = 0  # position [m]
S_V_MPS = 1  # body speed [m/s]
S_A_MPS2 = 2  # applied acceleration, mean over the last control step [m/s²]
S_RPM = 3  # engine speed [1/min]
S_THROTTLE_PCT = 4  # throttle command [%]
S_BRAKE_PCT = 5  # brake command [%]
S_GEAR = 6  # engaged gear, 1..n (0 = neutral, automatic shifting off)
S_OMEGA_RADPS = 7  # driven-wheel angular speed [rad/s]
S_T_ENGINE_NM = 8  # engine crankshaft torque [N m]
S_SLIP = 9  # driven-axle longitudinal slip κ [-]
S_P_ENGINE_W = 10  # engine crankshaft power [W]
S_T_IN_GEAR_S = 11  # time since the last gear change [s]
S_CLUTCH_LOCKED = 12  # 1 locked, 0 slipping/open
S_CTRL_INT_MPS2 = 13  # controller integral term [m/s²]
S_ABS_ACTIVE = 14  # 1 while ABS modulates the driven-axle brake
S_ABS_INT = 15  # ABS integral term [-]
S_T_S = 16  # simulated time [s]
S_F_X_N = 17  # driven-axle tyre force [N]
S_E_DRIVE_J = 18  # ∫ T_shaft ω dt, work reaching the driven wheels [J]
S_E_AERO_J = 19  # ∫ F_aero v dt [J]
S_E_ROLL_J = 20  # ∫ F_roll v dt [J]
S_E_GRADE_J = 21  # ∫ F_grade v dt [J]
S_E_BRAKE_J = 22  # ∫ (T_bd ω + F_bu v) dt [J]
S_E_SLIP_J = 23  # ∫ F_x (ω r - v) dt [J]
S_E_CLAMP_J = 24  # kinetic energy removed by the v ≥ 0, ω ≥ 0 standstill constraint [J]
S_E_ENGINE_J = 25  # ∫ T_e ω_e dt, crankshaft work (negative when motoring) [J]
S_N_SHIFTS = 26  # number of gear changes
S_TCS_ACTIVE = 27  # 1 while traction control trims the engine torque
S_TCS_INT = 28  # traction-control integral term [-]
N_STATE = 29

# ---- scalar parameter indices (params[0]) ---------------------------------------------------------------
P_MASS_KG = 0
P_M_EQ_KG = 1
P_CDA_M2 = 2
P_RHO_KGPM3 = 3
P_CR = 4
P_R_M = 5
P_J_DRIVEN_KGM2 = 6
P_J_ENGINE_KGM2 = 7
P_FINAL_DRIVE = 8
P_N_GEARS = 9
P_IDLE_RPM = 10
P_MAX_RPM = 11
P_REV_BAND_RPM = 12
P_LAUNCH_RPM = 13
P_MAP_RPM0 = 14
P_MAP_DRPM = 15
P_UP0_RPM = 16
P_UP1_RPM = 17
P_DN0_RPM = 18
P_DN1_RPM = 19
P_T_MIN_GEAR_S = 20
P_MU = 21
P_PAC_B = 22
P_PAC_C = 23
P_PAC_E = 24
P_FRONT_FRAC = 25
P_CG_H_M = 26
P_WHEELBASE_M = 27
P_DRIVEN_FRONT = 28
P_V_EPS_MPS = 29
P_BRAKE_T_MAX_NM = 30
P_BRAKE_DRIVEN_FRAC = 31
P_ABS_TARGET = 32
P_ABS_THRESHOLD = 33
P_ABS_KP = 34
P_ABS_KI = 35
P_ABS_V_MIN_MPS = 36
P_CTRL_KP = 37
P_CTRL_KI = 38
P_HOLD_BRAKE = 39
P_MF_AT_TARGET = 40
P_MF_X_PEAK = 41  # |B κ| of the force peak: the tyre slope is positive below it [-]
N_PARAMS = 42

# ---- tabulated magic formula (params[5]) ------------------------------------------------------------------
# Per cell of width _MF_STEP on x = B κ in [-_MF_X_MAX, _MF_X_MAX]: the six coefficients of the quintic
# Hermite interpolant of g(x) = sin(C atan(x - E (x - atan x))) in u = (x - x_i)/_MF_STEP, matching g, g'
# and g'' at both nodes. Max error on g (in units of D): 4e-13 for the shipped profiles (C 1.6, E 0.4),
# below 2e-12 for C ≤ 1.9, E ≤ 1; on g' 1e-10 (tests/engine/test_vehicle.py). |x| beyond the table
# (|κ| > 2.9 at B = 14, a spinning or locked wheel at crawl speed) falls back to the closed form.
_MF_X_MAX = 40.0
_MF_STEP = 1.0 / 64.0


@njit(cache=True)
def magic_formula(kappa: float, b: float, c: float, e: float) -> float:
    """Normalised Pacejka force F_x / D at slip ``kappa`` [-] for shape factors B, C, E [-]."""
    x = b * kappa
    return math.sin(c * math.atan(x - e * (x - math.atan(x))))


def _magic_formula_derivatives(
    x: np.ndarray, c: float, e: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """g, g', g'' of g(x) = sin(C atan(φ)), φ = x - E (x - atan x), in closed form (x = B κ)."""
    phi = x - e * (x - np.arctan(x))
    d1 = 1.0 - e + e / (1.0 + x * x)
    d2 = -2.0 * e * x / (1.0 + x * x) ** 2
    theta = np.arctan(phi)
    q = 1.0 + phi * phi
    t1 = d1 / q
    t2 = d2 / q - 2.0 * phi * d1 * d1 / (q * q)
    s, co = np.sin(c * theta), np.cos(c * theta)
    return s, c * co * t1, -c * c * s * t1 * t1 + c * co * t2


def magic_formula_table(c: float, e: float) -> np.ndarray:
    """Flat (n_cells × 6) quintic Hermite coefficients of g(x) on the grid of ``_MF_STEP`` (see above)."""
    h = _MF_STEP
    n = round(2.0 * _MF_X_MAX / h)
    g, g1, g2 = _magic_formula_derivatives(-_MF_X_MAX + h * np.arange(n + 1), c, e)
    p0, dp = g[:-1], np.diff(g)
    d0, d1 = h * g1[:-1], h * g1[1:]
    s0, s1 = h * h * g2[:-1], h * h * g2[1:]
    coef = np.stack(
        [
            p0,
            d0,
            0.5 * s0,
            10.0 * dp - 6.0 * d0 - 4.0 * d1 - 1.5 * s0 + 0.5 * s1,
            -15.0 * dp + 8.0 * d0 + 7.0 * d1 + 1.5 * s0 - s1,
            6.0 * dp - 3.0 * d0 - 3.0 * d1 - 0.5 * s0 + 0.5 * s1,
        ],
        axis=1,
    )
    return np.ascontiguousarray(coef.ravel())


def magic_formula_peak(c: float, e: float) -> float:
    """x = B κ > 0 where C atan(φ(x)) reaches π/2 (the force peak); inf when C ≤ 1 (no peak). Needs E ≤ 1."""
    if c <= 1.0:
        return math.inf
    target = math.tan(0.5 * math.pi / c)
    lo, hi = 0.0, 1.0
    while hi - e * (hi - math.atan(hi)) < target:  # φ increases with x for E ≤ 1
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid - e * (mid - math.atan(mid)) < target:
            lo = mid
        else:
            hi = mid
    return hi


@dataclass(frozen=True)
class VehicleProfile:
    """Vehicle data (one JSON file in app/engine/data/vehicles). Lists are tuples; see the JSON for units."""

    name: str
    description: str
    fuel: str
    cylinders: int
    displacement_l: float
    fuel_density_g_per_l: float
    rated_power_kw: float
    mass_kg: float
    cd: float
    frontal_area_m2: float
    cr: float
    air_density_kgpm3: float
    wheel_radius_m: float
    wheel_inertia_kgm2: float
    engine_inertia_kgm2: float
    gear_ratios: tuple[float, ...]
    gear_efficiency: tuple[float, ...]
    final_drive: float
    map_rpm: tuple[float, ...]
    full_load_torque_nm: tuple[float, ...]
    closed_throttle_torque_nm: tuple[float, ...]
    idle_rpm: float
    max_rpm: float
    rev_limit_band_rpm: float
    launch_rpm: float
    upshift_rpm: tuple[float, float]
    downshift_rpm: tuple[float, float]
    min_time_in_gear_s: float
    driven_axle: str
    static_front_fraction: float
    cg_height_m: float
    wheelbase_m: float
    tyre_mu: float
    pacejka_b: float
    pacejka_c: float
    pacejka_e: float
    slip_v_eps_mps: float
    brake_torque_max_nm: float
    brake_front_fraction: float
    abs_slip_target: float
    abs_slip_threshold: float
    abs_kp: float
    abs_ki: float
    abs_min_speed_mps: float
    controller_kp: float
    controller_ki: float
    hold_brake_pct: float
    reference_0_100_kmh_s: float
    reference_source: str
    _params: tuple = field(default=(), init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for f in self.__dataclass_fields__:
            v = getattr(self, f)
            if isinstance(v, list):
                object.__setattr__(self, f, tuple(float(x) for x in v))
        self._validate()
        object.__setattr__(self, "_params", self._build_params())

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> VehicleProfile:
        """Build and validate a profile from its JSON mapping (raises ValueError naming a bad field)."""
        names = [f for f in cls.__dataclass_fields__ if not f.startswith("_")]
        missing = [n for n in names if n not in data]
        if missing:
            raise ValueError(f"vehicle profile is missing fields {missing}")
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ValueError(f"vehicle profile has unknown fields {unknown}")
        return cls(**{n: data[n] for n in names})

    def to_dict(self) -> dict[str, object]:
        """The profile as its JSON mapping (lists for the tuples); ``from_dict(p.to_dict()) == p``."""
        out: dict[str, object] = {}
        for f in self.__dataclass_fields__:
            if not f.startswith("_"):
                v = getattr(self, f)
                out[f] = list(v) if isinstance(v, tuple) else v
        return out

    def _validate(self) -> None:
        positive = (
            "mass_kg",
            "cd",
            "frontal_area_m2",
            "cr",
            "air_density_kgpm3",
            "wheel_radius_m",
            "wheel_inertia_kgm2",
            "engine_inertia_kgm2",
            "final_drive",
            "idle_rpm",
            "max_rpm",
            "rev_limit_band_rpm",
            "min_time_in_gear_s",
            "wheelbase_m",
            "tyre_mu",
            "pacejka_b",
            "pacejka_c",
            "slip_v_eps_mps",
            "brake_torque_max_nm",
            "abs_slip_target",
            "abs_slip_threshold",
            "displacement_l",
            "fuel_density_g_per_l",
            "cylinders",
        )
        for n in positive:
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"{n} must be positive and finite, got {v!r}")
        if not (isinstance(self.cg_height_m, (int, float)) and 0 <= self.cg_height_m < self.wheelbase_m):
            raise ValueError(
                f"cg_height_m must be in [0, wheelbase_m) (0: no load transfer), got {self.cg_height_m!r}"
            )
        if not isinstance(self.cylinders, int):
            raise TypeError(f"cylinders must be an int, got {self.cylinders!r}")
        if not self.gear_ratios or any(r <= 0 for r in self.gear_ratios):
            raise ValueError(f"gear_ratios must be positive, got {self.gear_ratios!r}")
        if any(a <= b for a, b in zip(self.gear_ratios, self.gear_ratios[1:])):
            raise ValueError(f"gear_ratios must decrease strictly, got {self.gear_ratios!r}")
        if len(self.gear_efficiency) != len(self.gear_ratios) or any(
            not 0 < e <= 1 for e in self.gear_efficiency
        ):
            raise ValueError(
                f"gear_efficiency needs one value in (0, 1] per gear, got {self.gear_efficiency!r}"
            )
        m = np.asarray(self.map_rpm)
        if m.size < 2 or np.any(np.diff(m) <= 0):
            raise ValueError(f"map_rpm must increase strictly, got {self.map_rpm!r}")
        for n in ("full_load_torque_nm", "closed_throttle_torque_nm"):
            if len(getattr(self, n)) != m.size:
                raise ValueError(f"{n} must have one value per map_rpm point ({m.size})")
        if np.any(np.asarray(self.full_load_torque_nm) <= np.asarray(self.closed_throttle_torque_nm)):
            raise ValueError("full_load_torque_nm must exceed closed_throttle_torque_nm at every rpm")
        if not m[0] <= self.idle_rpm < self.launch_rpm < self.max_rpm <= m[-1]:
            raise ValueError(
                f"need map_rpm[0] <= idle_rpm < launch_rpm < max_rpm <= map_rpm[-1], got "
                f"{m[0]}, {self.idle_rpm}, {self.launch_rpm}, {self.max_rpm}, {m[-1]}"
            )
        ratios = np.asarray(self.gear_ratios)
        step = float(np.min(ratios[1:] / ratios[:-1])) if ratios.size > 1 else 1.0
        for k in (0, 1):
            up, dn = self.upshift_rpm[k], self.downshift_rpm[k]
            if not (self.idle_rpm <= dn < up * step and up < self.max_rpm):
                raise ValueError(
                    f"shift lines at {100 * k}% throttle must satisfy idle_rpm <= downshift < "
                    f"upshift*{step:.3f} and upshift < max_rpm, got up={up}, down={dn}"
                )
        if not (isinstance(self.pacejka_e, (int, float)) and -np.inf < self.pacejka_e <= 1.0):
            raise ValueError(
                f"pacejka_e must be finite and <= 1 (Pacejka's curvature limit), got {self.pacejka_e!r}"
            )
        if self.driven_axle not in ("front", "rear"):
            raise ValueError(f"driven_axle must be 'front' or 'rear', got {self.driven_axle!r}")
        for n in ("static_front_fraction", "brake_front_fraction"):
            if not 0 < getattr(self, n) < 1:
                raise ValueError(f"{n} must be in (0, 1), got {getattr(self, n)!r}")
        if not self.abs_slip_target < self.abs_slip_threshold < 1:
            raise ValueError("need abs_slip_target < abs_slip_threshold < 1")

    def _build_params(self) -> tuple:
        p = np.zeros(N_PARAMS)
        r = self.wheel_radius_m
        front = self.driven_axle == "front"
        p[P_MASS_KG] = self.mass_kg
        p[P_M_EQ_KG] = self.mass_kg + 2.0 * self.wheel_inertia_kgm2 / r**2  # undriven axle: two wheels
        p[P_CDA_M2] = self.cd * self.frontal_area_m2
        p[P_RHO_KGPM3] = self.air_density_kgpm3
        p[P_CR] = self.cr
        p[P_R_M] = r
        p[P_J_DRIVEN_KGM2] = 2.0 * self.wheel_inertia_kgm2
        p[P_J_ENGINE_KGM2] = self.engine_inertia_kgm2
        p[P_FINAL_DRIVE] = self.final_drive
        p[P_N_GEARS] = len(self.gear_ratios)
        p[P_IDLE_RPM] = self.idle_rpm
        p[P_MAX_RPM] = self.max_rpm
        p[P_REV_BAND_RPM] = self.rev_limit_band_rpm
        p[P_LAUNCH_RPM] = self.launch_rpm
        p[P_MAP_RPM0] = self.map_rpm[0]
        p[P_MAP_DRPM] = _MAP_STEP_RPM
        p[P_UP0_RPM], p[P_UP1_RPM] = self.upshift_rpm
        p[P_DN0_RPM], p[P_DN1_RPM] = self.downshift_rpm
        p[P_T_MIN_GEAR_S] = self.min_time_in_gear_s
        p[P_MU] = self.tyre_mu
        p[P_PAC_B] = self.pacejka_b
        p[P_PAC_C] = self.pacejka_c
        p[P_PAC_E] = self.pacejka_e
        p[P_FRONT_FRAC] = self.static_front_fraction
        p[P_CG_H_M] = self.cg_height_m
        p[P_WHEELBASE_M] = self.wheelbase_m
        p[P_DRIVEN_FRONT] = 1.0 if front else 0.0
        p[P_V_EPS_MPS] = self.slip_v_eps_mps
        p[P_BRAKE_T_MAX_NM] = self.brake_torque_max_nm
        p[P_BRAKE_DRIVEN_FRAC] = self.brake_front_fraction if front else 1.0 - self.brake_front_fraction
        p[P_ABS_TARGET] = self.abs_slip_target
        p[P_ABS_THRESHOLD] = self.abs_slip_threshold
        p[P_ABS_KP] = self.abs_kp
        p[P_ABS_KI] = self.abs_ki
        p[P_ABS_V_MIN_MPS] = self.abs_min_speed_mps
        p[P_CTRL_KP] = self.controller_kp
        p[P_CTRL_KI] = self.controller_ki
        p[P_HOLD_BRAKE] = self.hold_brake_pct / 100.0
        p[P_MF_AT_TARGET] = magic_formula(
            self.abs_slip_target, self.pacejka_b, self.pacejka_c, self.pacejka_e
        )
        p[P_MF_X_PEAK] = magic_formula_peak(self.pacejka_c, self.pacejka_e)
        n_grid = round((self.map_rpm[-1] - self.map_rpm[0]) / _MAP_STEP_RPM) + 1
        grid = self.map_rpm[0] + _MAP_STEP_RPM * np.arange(n_grid)
        t_full = np.interp(grid, self.map_rpm, self.full_load_torque_nm)
        t_closed = np.interp(grid, self.map_rpm, self.closed_throttle_torque_nm)
        mf = magic_formula_table(self.pacejka_c, self.pacejka_e)
        arrays = (p, np.asarray(self.gear_ratios), np.asarray(self.gear_efficiency), t_full, t_closed, mf)
        return tuple(np.ascontiguousarray(a, dtype=np.float64) for a in arrays)

    def kernel_params(self) -> tuple[np.ndarray, ...]:
        """Numba-passable parameters: (scalars P_*, gear ratios, gear efficiencies, T_fl grid, T_ct grid,
        magic-formula table).

        The torque maps are resampled to a uniform 25 rpm grid (linear interpolation of the JSON points); the
        tyre's magic formula is tabulated as quintic Hermite cells (``magic_formula_table``).
        """
        return self._params


def load_profile(name: str = DEFAULT_PROFILE) -> VehicleProfile:
    """Load a vehicle profile by name (one of ``PROFILES``) from app/engine/data/vehicles."""
    if name not in PROFILES:
        raise ValueError(f"name must be one of {PROFILES}, got {name!r}")
    with open(DATA_DIR / f"{name}.json", encoding="utf-8") as fh:
        return VehicleProfile.from_dict(json.load(fh))


# ---- kernel ------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def _map(table: np.ndarray, rpm0: float, drpm: float, rpm: float) -> float:
    f = (rpm - rpm0) / drpm
    n_last = table.shape[0] - 1
    if f <= 0.0:
        return table[0]
    if f >= n_last:
        return table[n_last]
    i = int(f)
    w = f - i
    return table[i] + w * (table[i + 1] - table[i])


@njit(cache=True, inline="always")
def _engine_torque(params, rpm: float, throttle: float) -> float:
    """Engine torque [N m] at ``rpm`` [1/min] and throttle [0..1] with the rev limiter (one grid lookup)."""
    p = params[0]
    t_fl_grid = params[3]
    t_ct_grid = params[4]
    cut = (p[P_MAX_RPM] - rpm) * (1.0 / p[P_REV_BAND_RPM])
    u = throttle * min(max(cut, 0.0), 1.0)
    f = (rpm - p[P_MAP_RPM0]) * (1.0 / p[P_MAP_DRPM])
    n_last = t_fl_grid.shape[0] - 1
    if f <= 0.0:
        return t_ct_grid[0] + u * (t_fl_grid[0] - t_ct_grid[0])
    if f >= n_last:
        return t_ct_grid[n_last] + u * (t_fl_grid[n_last] - t_ct_grid[n_last])
    i = int(f)
    w = f - i
    t_ct = t_ct_grid[i] + w * (t_ct_grid[i + 1] - t_ct_grid[i])
    t_fl = t_fl_grid[i] + w * (t_fl_grid[i + 1] - t_fl_grid[i])
    return t_ct + u * (t_fl - t_ct)


@njit(cache=True, inline="always")
def _overall_ratio(params, gear: int) -> float:
    if gear < 1:
        return 0.0
    return params[1][gear - 1] * params[0][P_FINAL_DRIVE]


@njit(cache=True)
def _gearbox(state: np.ndarray, params, throttle: float) -> None:
    """Automatic shift decision (called once per control step) with hysteresis and minimum time in gear."""
    p = params[0]
    gear = int(state[S_GEAR])
    if gear < 1 or state[S_T_IN_GEAR_S] < p[P_T_MIN_GEAR_S]:
        return
    n_gears = int(p[P_N_GEARS])
    rad_to_rpm = 30.0 / math.pi
    n_ws = state[S_OMEGA_RADPS] * _overall_ratio(params, gear) * rad_to_rpm
    n_up = p[P_UP0_RPM] + throttle * (p[P_UP1_RPM] - p[P_UP0_RPM])
    n_dn = p[P_DN0_RPM] + throttle * (p[P_DN1_RPM] - p[P_DN0_RPM])
    target = gear
    if n_ws > n_up and gear < n_gears:
        target = gear + 1
    elif n_ws < n_dn and gear > 1:
        target = 1
        for g in range(gear - 1, 0, -1):
            if state[S_OMEGA_RADPS] * _overall_ratio(params, g) * rad_to_rpm >= n_dn:
                target = g
                break
    if target != gear:
        state[S_GEAR] = target
        state[S_T_IN_GEAR_S] = 0.0
        state[S_N_SHIFTS] += 1.0


@njit(cache=True, inline="always")
def _tyre(mf: np.ndarray, x: float, c: float, e: float, x_peak: float) -> tuple:
    """(g(x), g'(x) on the rising branch |x| < x_peak else 0) of the normalised magic formula at x = B κ.

    Inside the table one quintic Hermite cell (module header: ``magic_formula_table``), beyond it the closed
    form; the slope feeds the linearly implicit slip step, which needs it only where it is positive.
    """
    if abs(x) < _MF_X_MAX:
        t = (x + _MF_X_MAX) * (1.0 / _MF_STEP)
        i = min(int(t), mf.shape[0] // 6 - 1)  # x just below _MF_X_MAX may round to the table's end
        u = t - i
        j = 6 * i
        c1, c2, c3, c4, c5 = mf[j + 1], mf[j + 2], mf[j + 3], mf[j + 4], mf[j + 5]
        g = mf[j] + u * (c1 + u * (c2 + u * (c3 + u * (c4 + u * c5))))
        if abs(x) >= x_peak:
            return g, 0.0
        return g, (c1 + u * (2.0 * c2 + u * (3.0 * c3 + u * (4.0 * c4 + u * 5.0 * c5)))) * (1.0 / _MF_STEP)
    phi = x - e * (x - math.atan(x))
    c_at = c * math.atan(phi)
    if abs(x) >= x_peak:
        return math.sin(c_at), 0.0
    return math.sin(c_at), c * math.cos(c_at) / (1.0 + phi * phi) * (1.0 - e + e / (1.0 + x * x))


@njit(cache=True, inline="always")
def _slip_pi(active, on, integ, engage, err, kp, ki, dt):
    """One step of the slip controller shared by ABS and traction control (module docstring).

    Returns (on, integral, u): the factor u in [0, 1] on the brake (ABS) or throttle (TCS) command. Inactive
    (no brake / no throttle) resets it; it engages when ``engage`` and releases once the integral has wound
    back to 0 with the slip error ``err`` positive (conditional-integration anti-windup).
    """
    if not active:
        return False, 0.0, 1.0
    if not on and engage:
        on = True
        integ = 0.0
    u = 1.0
    if on:
        u_raw = 1.0 + kp * err + integ
        if (u_raw > 0.0 or err > 0.0) and (u_raw < 1.0 or err < 0.0):
            integ = min(max(integ + ki * err * dt, -1.0), 0.0)
        u = min(max(1.0 + kp * err + integ, 0.0), 1.0)
        if integ >= 0.0 and err > 0.0:
            on = False
    return on, integ, u


@njit(cache=True, fastmath=True)
def _substeps(
    state: np.ndarray,
    params,
    throttle: float,
    brake: float,
    grade_rad: float,
    n_sub: int,
    dt: float,
    energy: bool,
) -> None:
    """Integrate ``n_sub`` steps of ``dt`` [s] with fixed pedals (throttle, brake in [0, 1]).

    ``energy`` books the work integrals ``S_E_*`` (off, they stay as they are; the trajectory is the same
    to rounding, fastmath may contract the two loop bodies differently; about a seventh of the step).
    """
    p = params[0]
    m = p[P_MASS_KG]
    m_eq = p[P_M_EQ_KG]
    r = p[P_R_M]
    j_d = p[P_J_DRIVEN_KGM2]
    bb = p[P_PAC_B]
    cc = p[P_PAC_C]
    ee = p[P_PAC_E]
    x_peak = p[P_MF_X_PEAK]
    mf = params[5]
    v_eps = p[P_V_EPS_MPS]
    idle = p[P_IDLE_RPM]
    target = p[P_ABS_TARGET]
    threshold = p[P_ABS_THRESHOLD]
    kp_slip = p[P_ABS_KP]
    ki_slip = p[P_ABS_KI]
    rad_to_rpm = 30.0 / math.pi
    dt_rpm_to_rad = dt * math.pi / 30.0
    cos_t = math.cos(grade_rad)
    f_grade = m * G_MPS2 * math.sin(grade_rad)
    f_roll0 = m * G_MPS2 * p[P_CR] * cos_t
    half_rho_cda = 0.5 * p[P_RHO_KGPM3] * p[P_CDA_M2]
    gear = int(state[S_GEAR])
    i_tot = _overall_ratio(params, gear)
    eta = params[2][gear - 1] if gear >= 1 else 1.0
    j_refl_locked = p[P_J_ENGINE_KGM2] * i_tot * i_tot
    n_launch = idle + throttle * (p[P_LAUNCH_RPM] - idle)
    sign_front = 1.0 if p[P_DRIVEN_FRONT] > 0.5 else -1.0
    # static share of the driven axle and load transfer (a from the last control step, grade)
    f_d = p[P_FRONT_FRAC] if sign_front > 0 else 1.0 - p[P_FRONT_FRAC]
    transfer = m * (state[S_A_MPS2] + G_MPS2 * math.sin(grade_rad)) * p[P_CG_H_M] / p[P_WHEELBASE_M]
    fz_total = m * G_MPS2 * cos_t
    fz_d = fz_total * f_d - sign_front * transfer
    fz_d = min(max(fz_d, 0.05 * fz_total), 0.95 * fz_total)
    d_max = p[P_MU] * fz_d
    fu_cap = p[P_MU] * (fz_total - fz_d) * p[P_MF_AT_TARGET]
    t_brake = brake * p[P_BRAKE_T_MAX_NM]
    t_bd_cmd = t_brake * p[P_BRAKE_DRIVEN_FRAC]
    f_bu_cmd = min(t_brake * (1.0 - p[P_BRAKE_DRIVEN_FRAC]) / r, fu_cap)
    v = state[S_V_MPS]
    w = state[S_OMEGA_RADPS]
    x_m = state[S_X_M]
    v_start = v
    locked = state[S_CLUTCH_LOCKED] > 0.5
    abs_on = state[S_ABS_ACTIVE] > 0.5
    abs_int = state[S_ABS_INT]
    tcs_on = state[S_TCS_ACTIVE] > 0.5
    tcs_int = state[S_TCS_INT]
    inv_m_eq = 1.0 / m_eq
    inv_j_open = 1.0 / j_d
    inv_j_lock = 1.0 / (j_d + j_refl_locked)
    e_drive = 0.0
    e_aero = 0.0
    e_roll = 0.0
    e_grade = 0.0
    e_brake = 0.0
    e_slip = 0.0
    e_clamp = 0.0
    e_engine = 0.0
    kappa = 0.0
    f_eff = 0.0
    t_e = 0.0
    n_e = idle
    for _ in range(n_sub):
        # tyre: magic formula and its slope
        inv_d = 1.0 / max(abs(v), v_eps)
        kappa = (w * r - v) * inv_d
        g, g1 = _tyre(mf, bb * kappa, cc, ee, x_peak)
        f_x = d_max * g
        k = d_max * g1 * bb * inv_d
        # ABS on the driven axle: PI on slip toward -target once |κ| exceeded the threshold
        abs_on, abs_int, u_abs = _slip_pi(
            brake > 0.0 and v > p[P_ABS_V_MIN_MPS],
            abs_on,
            abs_int,
            kappa < -threshold,
            kappa + target,
            kp_slip,
            ki_slip,
            dt,
        )
        # traction control: the same PI law trims the throttle toward +target
        tcs_on, tcs_int, u_tcs = _slip_pi(
            throttle > 0.0 and gear >= 1,
            tcs_on,
            tcs_int,
            kappa > threshold,
            target - kappa,
            kp_slip,
            ki_slip,
            dt,
        )
        # clutch and engine
        n_ws = w * i_tot * rad_to_rpm
        if gear < 1 or abs_on:
            locked = False
        elif locked:
            if n_ws < 0.9 * idle:
                locked = False
        elif n_ws >= n_launch:
            locked = True
        if gear < 1:
            n_e = idle
            t_e = 0.0
            t_in = 0.0
            j_refl = 0.0
            inv_j = inv_j_open
        elif locked:
            n_e = n_ws
            t_e = _engine_torque(params, n_e, throttle * u_tcs)
            t_in = i_tot * (t_e * eta if t_e >= 0.0 else t_e / eta)
            j_refl = j_refl_locked
            inv_j = inv_j_lock
        else:
            n_e = n_launch
            t_e = max(_engine_torque(params, n_e, throttle * u_tcs), 0.0)
            t_in = i_tot * t_e * eta
            j_refl = 0.0
            inv_j = inv_j_open
        t_bd = t_bd_cmd * u_abs if w > 0.0 else 0.0
        f_bu = f_bu_cmd if v > 0.0 else 0.0
        f_aero = half_rho_cda * v * abs(v)
        f_roll = f_roll0 if v > 0.0 else 0.0
        f_res = f_aero + f_roll + f_grade
        t_net = t_in - t_bd
        # linearly implicit step in the slip velocity s = w r - v
        s_num = dt * (r * inv_j * (t_net - r * f_x) - inv_m_eq * (f_x - f_bu - f_res))
        ds = s_num / (1.0 + k * dt * (r * r * inv_j + inv_m_eq))
        f_eff = f_x + k * ds
        dv = dt * inv_m_eq * (f_eff - f_bu - f_res)
        dw_dt = inv_j * (t_net - r * f_eff)
        dw = dt * dw_dt
        t_shaft = t_in - j_refl * dw_dt
        v_mid = v + 0.5 * dv
        w_mid = w + 0.5 * dw
        if energy:
            e_drive += t_shaft * w_mid * dt
            e_aero += f_aero * v_mid * dt
            e_roll += f_roll * v_mid * dt
            e_grade += f_grade * v_mid * dt
            e_brake += (t_bd * w_mid + f_bu * v_mid) * dt
            e_slip += f_eff * (w_mid * r - v_mid) * dt
            e_engine += t_e * n_e * dt_rpm_to_rad
        x_m += max(v_mid, 0.0) * dt  # a stopping step ends at v = 0: no backward travel
        v += dv
        w += dw
        if v < 0.0:
            e_clamp += 0.5 * m_eq * v * v if energy else 0.0
            v = 0.0
        if w < 0.0:
            e_clamp += 0.5 * j_d * w * w if energy else 0.0
            w = 0.0
    state[S_X_M] = x_m
    state[S_V_MPS] = v
    state[S_OMEGA_RADPS] = w
    state[S_A_MPS2] = (v - v_start) / (n_sub * dt)
    state[S_RPM] = n_e
    state[S_T_ENGINE_NM] = t_e
    state[S_P_ENGINE_W] = t_e * n_e / rad_to_rpm
    state[S_SLIP] = kappa
    state[S_F_X_N] = f_eff
    state[S_CLUTCH_LOCKED] = 1.0 if locked else 0.0
    state[S_ABS_ACTIVE] = 1.0 if abs_on else 0.0
    state[S_ABS_INT] = abs_int
    state[S_TCS_ACTIVE] = 1.0 if tcs_on else 0.0
    state[S_TCS_INT] = tcs_int
    state[S_THROTTLE_PCT] = 100.0 * throttle
    state[S_BRAKE_PCT] = 100.0 * brake
    state[S_T_S] += n_sub * dt
    state[S_T_IN_GEAR_S] += n_sub * dt
    state[S_E_DRIVE_J] += e_drive
    state[S_E_AERO_J] += e_aero
    state[S_E_ROLL_J] += e_roll
    state[S_E_GRADE_J] += e_grade
    state[S_E_BRAKE_J] += e_brake
    state[S_E_SLIP_J] += e_slip
    state[S_E_CLAMP_J] += e_clamp
    state[S_E_ENGINE_J] += e_engine


@njit(cache=True)
def advance(
    state: np.ndarray,
    params,
    throttle_pct: float,
    brake_pct: float,
    grade_rad: float,
    n_sub: int,
    dt_s: float,
    energy: bool = True,
) -> None:
    """Open-loop pedals: gearbox decision, then ``n_sub`` steps of ``dt_s`` [s] at throttle/brake [%].

    ``energy``: book the work integrals ``S_E_*`` (see ``step_control``).
    """
    throttle = min(max(throttle_pct / 100.0, 0.0), 1.0)
    brake = min(max(brake_pct / 100.0, 0.0), 1.0)
    _gearbox(state, params, throttle)
    _substeps(state, params, throttle, brake, grade_rad, n_sub, dt_s, energy)


@njit(cache=True)
def _pedals_for_force(state: np.ndarray, params, f_cmd: float) -> tuple:
    """Throttle and brake [0..1] giving ground force ``f_cmd`` [N] in the current gear and clutch state."""
    p = params[0]
    r = p[P_R_M]
    gear = int(state[S_GEAR])
    throttle = 0.0
    f_zero = 0.0  # ground force at closed throttle
    if gear >= 1:
        i_tot = _overall_ratio(params, gear)
        eta = params[2][gear - 1]
        if state[S_CLUTCH_LOCKED] > 0.5:
            rpm = state[S_OMEGA_RADPS] * i_tot * 30.0 / math.pi  # engine speed in the (possibly new) gear
            t_ct = _map(params[4], p[P_MAP_RPM0], p[P_MAP_DRPM], rpm)
            t_fl = _map(params[3], p[P_MAP_RPM0], p[P_MAP_DRPM], rpm)
            f_zero = i_tot * t_ct / eta / r
            if f_cmd > f_zero:
                throttle = (f_cmd * r / (i_tot * eta) - t_ct) / (t_fl - t_ct)
        elif f_cmd > 0.0:
            t_req = f_cmd * r / (i_tot * eta)
            for _ in range(3):  # the launch speed rises with throttle: fixed-point on u
                rpm = p[P_IDLE_RPM] + min(max(throttle, 0.0), 1.0) * (p[P_LAUNCH_RPM] - p[P_IDLE_RPM])
                t_ct = _map(params[4], p[P_MAP_RPM0], p[P_MAP_DRPM], rpm)
                t_fl = _map(params[3], p[P_MAP_RPM0], p[P_MAP_DRPM], rpm)
                throttle = (t_req - t_ct) / (t_fl - t_ct)
    throttle = min(max(throttle, 0.0), 1.0)
    brake = 0.0
    if f_cmd < f_zero:
        brake = min((f_zero - f_cmd) * r / p[P_BRAKE_T_MAX_NM], 1.0)
    return throttle, brake


@njit(cache=True)
def step_control(
    state: np.ndarray,
    params,
    a_desired_mps2: float,
    grade_rad: float,
    dt_control_s: float,
    dt_s: float,
    energy: bool = True,
) -> None:
    """Advance ``state`` in place by one control step of ``dt_control_s`` [s].

    The gearbox decides first (on the previous throttle), then the PI acceleration controller with
    feed-forward turns ``a_desired_mps2`` [m/s²] into throttle and brake for the whole control step, then
    round(dt_control_s / dt_s) substeps of ``dt_s`` [s] run on road grade ``grade_rad`` [rad].
    ``energy=False`` skips the work integrals ``S_E_*`` (for callers that read none of them, such as the
    eco-driver's closed loop); the trajectory is the same to rounding either way.
    """
    if not (math.isfinite(a_desired_mps2) and math.isfinite(grade_rad)):
        raise ValueError("step_control: a_desired_mps2 and grade_rad must be finite")
    p = params[0]
    n_sub = max(round(dt_control_s / dt_s), 1)
    _gearbox(state, params, state[S_THROTTLE_PCT] / 100.0)
    v = state[S_V_MPS]
    if v < 0.1 and a_desired_mps2 <= 0.0:
        state[S_CTRL_INT_MPS2] = 0.0
        _substeps(state, params, 0.0, p[P_HOLD_BRAKE], grade_rad, n_sub, dt_s, energy)
        return
    r = p[P_R_M]
    m = p[P_MASS_KG]
    m_eq = p[P_M_EQ_KG]
    gear = int(state[S_GEAR])
    j = p[P_J_DRIVEN_KGM2]
    if gear >= 1 and state[S_CLUTCH_LOCKED] > 0.5:
        i_tot = _overall_ratio(params, gear)
        j += p[P_J_ENGINE_KGM2] * i_tot * i_tot
    m_eff = m_eq + j / (r * r)
    f_res = 0.5 * p[P_RHO_KGPM3] * p[P_CDA_M2] * v * v + m * G_MPS2 * math.sin(grade_rad)
    if v > 0.0 or a_desired_mps2 > 0.0:
        f_res += m * G_MPS2 * p[P_CR] * math.cos(grade_rad)
    err = a_desired_mps2 - state[S_A_MPS2]
    integ = state[S_CTRL_INT_MPS2]
    f_cmd = m_eff * a_desired_mps2 + f_res + m_eq * (p[P_CTRL_KP] * err + integ)
    throttle, brake = _pedals_for_force(state, params, f_cmd)
    saturated_hi = throttle >= 1.0 and err > 0.0
    saturated_lo = brake >= 1.0 and err < 0.0
    if not (saturated_hi or saturated_lo):
        integ += p[P_CTRL_KI] * err * dt_control_s
        state[S_CTRL_INT_MPS2] = min(max(integ, -3.0), 3.0)
    _substeps(state, params, throttle, brake, grade_rad, n_sub, dt_s, energy)


@njit(cache=True)
def init_state(params, v0_mps: float, a0_mps2: float = 0.0) -> np.ndarray:
    """State vector at speed ``v0_mps`` [m/s] (no wheel slip) and acceleration ``a0_mps2`` [m/s²].

    The gear is the highest whose engine speed lies at least a quarter of the way from the downshift to
    the upshift line at 30 % throttle (gear 1 near standstill); the clutch is locked when that engine speed
    is at or above idle.
    """
    p = params[0]
    state = np.zeros(N_STATE)
    v0 = max(v0_mps, 0.0)
    w = v0 / p[P_R_M]
    state[S_V_MPS] = v0
    state[S_A_MPS2] = a0_mps2
    state[S_OMEGA_RADPS] = w
    u = 0.3
    n_up = p[P_UP0_RPM] + u * (p[P_UP1_RPM] - p[P_UP0_RPM])
    n_dn = p[P_DN0_RPM] + u * (p[P_DN1_RPM] - p[P_DN0_RPM])
    n_min = n_dn + 0.25 * (n_up - n_dn)
    gear = 1
    for g in range(int(p[P_N_GEARS]), 0, -1):
        if w * _overall_ratio(params, g) * 30.0 / math.pi >= n_min:
            gear = g
            break
    state[S_GEAR] = gear
    n_ws = w * _overall_ratio(params, gear) * 30.0 / math.pi
    locked = n_ws >= p[P_IDLE_RPM]
    state[S_CLUTCH_LOCKED] = 1.0 if locked else 0.0
    state[S_RPM] = n_ws if locked else p[P_IDLE_RPM]
    state[S_T_IN_GEAR_S] = p[P_T_MIN_GEAR_S]
    return state


def kinetic_energy_j(params: tuple[np.ndarray, ...], state: np.ndarray) -> float:
    """Kinetic energy ½ m_eq v² + ½ J_d ω² [J] of ``state`` (engine inertia is behind T_shaft)."""
    p = params[0]
    return 0.5 * p[P_M_EQ_KG] * state[S_V_MPS] ** 2 + 0.5 * p[P_J_DRIVEN_KGM2] * state[S_OMEGA_RADPS] ** 2


# ---- numpy-facing wrappers --------------------------------------------------------------------------------
_REC = (
    S_X_M,
    S_V_MPS,
    S_A_MPS2,
    S_RPM,
    S_THROTTLE_PCT,
    S_BRAKE_PCT,
    S_GEAR,
    S_T_ENGINE_NM,
    S_SLIP,
    S_P_ENGINE_W,
    S_OMEGA_RADPS,
)
_REC_IDX = np.array(_REC, dtype=np.int64)


@njit(cache=True)
def _run(state, params, a_or_throttle, brake, grade, dt_control_s, dt_s, closed_loop, rec_idx, out):
    n_sub = max(round(dt_control_s / dt_s), 1)
    for c in range(rec_idx.shape[0]):
        out[0, c] = state[rec_idx[c]]
    for k in range(a_or_throttle.shape[0]):
        if closed_loop:
            step_control(state, params, a_or_throttle[k], grade[k], dt_control_s, dt_s)
        else:
            advance(state, params, a_or_throttle[k], brake[k], grade[k], n_sub, dt_s)
        for c in range(rec_idx.shape[0]):
            out[k + 1, c] = state[rec_idx[c]]


@dataclass(frozen=True)
class VehicleRun:
    """One simulated run sampled at the control rate; sample k is the state after k control steps.

    Arrays have n + 1 samples for n commands (sample 0 is the initial state): ``t_s`` [s], ``x_m`` [m],
    ``speed_mps`` [m/s], ``acc_mps2`` (mean over the preceding control step) [m/s²], ``rpm`` [1/min],
    ``throttle_pct`` and ``brake_pct`` (the command applied during the preceding step) [%], ``gear``,
    ``engine_torque_nm`` [N m], ``wheel_slip`` [-], ``engine_power_w`` [W], ``wheel_speed_radps`` [rad/s].
    ``energy_j`` holds the cumulative energy terms of the balance [J] (keys: drive, aero, rolling, grade,
    brake, tyre_slip, standstill, engine, kinetic_start, kinetic_end) and ``n_gear_changes`` the shift count.
    """

    t_s: np.ndarray
    x_m: np.ndarray
    speed_mps: np.ndarray
    acc_mps2: np.ndarray
    rpm: np.ndarray
    throttle_pct: np.ndarray
    brake_pct: np.ndarray
    gear: np.ndarray
    engine_torque_nm: np.ndarray
    wheel_slip: np.ndarray
    engine_power_w: np.ndarray
    wheel_speed_radps: np.ndarray
    energy_j: Mapping[str, float]
    n_gear_changes: int


def _as_series(name: str, value, n: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return np.ascontiguousarray(arr)


def _check_steps(dt_control_s: float, dt_s: float) -> None:
    if not (np.isfinite(dt_s) and 0 < dt_s <= 0.01):
        raise ValueError(f"dt_s must be in (0, 0.01] s, got {dt_s!r}")
    if not (np.isfinite(dt_control_s) and dt_control_s >= dt_s):
        raise ValueError(f"dt_control_s must be >= dt_s, got {dt_control_s!r}")
    ratio = dt_control_s / dt_s
    if abs(ratio - round(ratio)) > 1e-6:
        raise ValueError(f"dt_control_s must be a whole multiple of dt_s, got {dt_control_s!r} / {dt_s!r}")


def _execute(profile, commands, brake, v0_mps, a0_mps2, grade_rad, dt_control_s, dt_s, closed_loop, neutral):
    if not isinstance(profile, VehicleProfile):
        raise TypeError(f"profile must be a VehicleProfile, got {type(profile).__name__}")
    if not (np.isfinite(v0_mps) and v0_mps >= 0):
        raise ValueError(f"v0_mps must be finite and >= 0, got {v0_mps!r}")
    _check_steps(dt_control_s, dt_s)
    params = profile.kernel_params()
    n = commands.shape[0]
    grade = _as_series("grade_rad", grade_rad, n)
    if np.any(np.abs(grade) > 0.35):
        raise ValueError("grade_rad must be within ±0.35 rad")
    state = init_state(params, float(v0_mps), float(a0_mps2))
    if neutral:
        state[S_GEAR] = 0.0
        state[S_CLUTCH_LOCKED] = 0.0
    ke0 = kinetic_energy_j(params, state)
    out = np.empty((n + 1, len(_REC)))
    _run(state, params, commands, brake, grade, float(dt_control_s), float(dt_s), closed_loop, _REC_IDX, out)
    energy = {
        "drive": state[S_E_DRIVE_J],
        "aero": state[S_E_AERO_J],
        "rolling": state[S_E_ROLL_J],
        "grade": state[S_E_GRADE_J],
        "brake": state[S_E_BRAKE_J],
        "tyre_slip": state[S_E_SLIP_J],
        "standstill": state[S_E_CLAMP_J],
        "engine": state[S_E_ENGINE_J],
        "kinetic_start": ke0,
        "kinetic_end": kinetic_energy_j(params, state),
    }
    cols = {
        name: out[:, c].copy()
        for c, name in enumerate(
            (
                "x_m",
                "speed_mps",
                "acc_mps2",
                "rpm",
                "throttle_pct",
                "brake_pct",
                "gear",
                "engine_torque_nm",
                "wheel_slip",
                "engine_power_w",
                "wheel_speed_radps",
            )
        )
    }
    cols["gear"] = cols["gear"].astype(np.int64)
    return VehicleRun(
        t_s=dt_control_s * np.arange(n + 1),
        energy_j=MappingProxyType({k: float(v) for k, v in energy.items()}),
        n_gear_changes=int(state[S_N_SHIFTS]),
        **cols,
    )


def simulate(
    profile: VehicleProfile,
    a_desired_mps2: np.ndarray,
    v0_mps: float,
    *,
    a0_mps2: float = 0.0,
    dt_control_s: float = 0.1,
    dt_s: float = 0.001,
    grade_rad: float | np.ndarray = 0.0,
) -> VehicleRun:
    """Open-loop run of the controlled vehicle for a desired-acceleration series.

    Parameters
    ----------
    profile : the vehicle.
    a_desired_mps2 : desired acceleration, one value per control step [m/s²].
    v0_mps : initial speed [m/s]; a0_mps2 : initial acceleration [m/s²].
    dt_control_s : control period [s] (a whole multiple of dt_s); dt_s : integration step [s].
    grade_rad : road grade [rad], scalar or one value per control step (positive uphill).
    """
    a = np.ascontiguousarray(np.asarray(a_desired_mps2, dtype=np.float64))
    if a.ndim != 1 or not np.all(np.isfinite(a)):
        raise ValueError("a_desired_mps2 must be a finite 1-d array")
    return _execute(
        profile, a, np.zeros(a.shape[0]), v0_mps, a0_mps2, grade_rad, dt_control_s, dt_s, True, False
    )


def simulate_pedals(
    profile: VehicleProfile,
    throttle_pct: np.ndarray,
    brake_pct: np.ndarray | float,
    v0_mps: float,
    *,
    neutral: bool = False,
    dt_control_s: float = 0.1,
    dt_s: float = 0.001,
    grade_rad: float | np.ndarray = 0.0,
) -> VehicleRun:
    """Run with given pedals (no speed controller): throttle and brake [%] per control step.

    ``neutral=True`` disengages the driveline for the whole run (coast-down); otherwise the automatic
    gearbox shifts as usual. Other parameters as in ``simulate``.
    """
    thr = np.ascontiguousarray(np.asarray(throttle_pct, dtype=np.float64))
    if thr.ndim != 1 or not np.all(np.isfinite(thr)) or np.any((thr < 0) | (thr > 100)):
        raise ValueError("throttle_pct must be a 1-d array of values in [0, 100]")
    brk = _as_series("brake_pct", brake_pct, thr.shape[0])
    if np.any((brk < 0) | (brk > 100)):
        raise ValueError("brake_pct must be in [0, 100]")
    return _execute(profile, thr, brk, v0_mps, 0.0, grade_rad, dt_control_s, dt_s, False, neutral)
