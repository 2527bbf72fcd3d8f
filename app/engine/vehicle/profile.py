"""Vehicle profiles: one JSON file of app/engine/data/vehicles each, validated and packed for the kernel.

``VehicleProfile`` (``from_dict``/``to_dict``, checks naming the bad field, ``kernel_params``: the scalars
``P_*``, gear ratios and efficiencies, full-load and closed-throttle torque on a uniform 25 rpm grid, the
magic-formula table), ``load_profile`` by name, ``PROFILES`` (the shipped names), ``DEFAULT_PROFILE``.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.engine.vehicle.layout import (
    N_PARAMS,
    P_ABS_KI,
    P_ABS_KP,
    P_ABS_TARGET,
    P_ABS_THRESHOLD,
    P_ABS_V_MIN_MPS,
    P_BRAKE_DRIVEN_FRAC,
    P_BRAKE_T_MAX_NM,
    P_CDA_M2,
    P_CG_H_M,
    P_CR,
    P_CTRL_KI,
    P_CTRL_KP,
    P_DN0_RPM,
    P_DN1_RPM,
    P_DRIVEN_FRONT,
    P_FINAL_DRIVE,
    P_FRONT_FRAC,
    P_HOLD_BRAKE,
    P_IDLE_RPM,
    P_J_DRIVEN_KGM2,
    P_J_ENGINE_KGM2,
    P_LAUNCH_RPM,
    P_M_EQ_KG,
    P_MAP_DRPM,
    P_MAP_RPM0,
    P_MASS_KG,
    P_MAX_RPM,
    P_MF_AT_TARGET,
    P_MF_X_PEAK,
    P_MU,
    P_N_GEARS,
    P_PAC_B,
    P_PAC_C,
    P_PAC_E,
    P_R_M,
    P_REV_BAND_RPM,
    P_RHO_KGPM3,
    P_T_MIN_GEAR_S,
    P_UP0_RPM,
    P_UP1_RPM,
    P_V_EPS_MPS,
    P_WHEELBASE_M,
)
from app.engine.vehicle.tyre import (
    magic_formula,
    magic_formula_peak,
    magic_formula_table,
)

DATA_DIR = Path(__file__).resolve().parents[1] / "data" / "vehicles"
PROFILES: tuple[str, ...] = tuple(sorted(p.stem for p in DATA_DIR.glob("*.json")))
DEFAULT_PROFILE = "diesel_mpv"
_MAP_STEP_RPM = 25.0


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


@functools.cache
def load_profile(name: str = DEFAULT_PROFILE) -> VehicleProfile:
    """Load a vehicle profile by name (one of ``PROFILES``) from app/engine/data/vehicles, once per process: the
    files are package data and a profile is frozen, and building one (its torque-map grids, the tyre table) took
    1.2–1.7 ms of every upload and scoring job. Variants are made with ``dataclasses.replace``."""
    if name not in PROFILES:
        raise ValueError(f"name must be one of {PROFILES}, got {name!r}")
    with open(DATA_DIR / f"{name}.json", encoding="utf-8") as fh:
        return VehicleProfile.from_dict(json.load(fh))
