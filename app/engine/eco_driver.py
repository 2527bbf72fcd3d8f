"""The simulated eco-driver and the per-minute comparison block (thesis §4.1–4.2, Figs. 22–24, 34–35).

For each minute m of a trip on the uniform control grid t_k = t_0 + k·Δt (Δt = 0.1 s):

1. *Initial state* = the observed follower at the minute's first sample: position x_F, speed v_F,
   acceleration a_F (``vehicle.init_state``; the gearbox picks the gear for that speed).
2. *Leader* = the observed leader: v_L = v_F + Δv (radar relative speed), x_L = x_F + s (radar gap), with
   x_F = ∫ v_F dt. The simulated gap is s_sim = x_L − x_sim.
3. *Closed loop* at each 10 Hz step k (one numba kernel, :func:`_closed_loop`): the eco ACC command
   ``car_following.acc_command`` (sampler → profiler → tutor) while a leader is seen, else
   ``car_following.cruise_command`` towards the free-flow eco cruise speed v_set (the observed speed
   smoothed over ``cruise_window_s`` and capped at ``cruise_cap_mps``: the speed the traffic allowed);
   then ``vehicle.step_control`` integrates the powertrain at 1 ms for one control step. A leader that
   (re)appears at or behind the simulated car is not followed until it is ahead of it.
4. *Fuel*: the simulated speed, acceleration, RPM and throttle (= the fuel model's GasPedal) form the
   design frame (``signals.design_frame``); FM [mg/injection] = fuel_model.predict(X, b) with b holding
   only the driver's random intercept (the offset of this car and driver; DESIGN.md), clipped at 0
   (over-run fuel cut-off: the linear model goes negative under hard deceleration); the fuel rate is
   eq. 34, q = cylinders·RPM·FM / (2·1000·60·ρ_fuel) [l/s], and litres are Σ_k q_k·Δt over the minute,
   scaled by d_obs/d_eco so that both cars are compared over the same distance (an eco car that opens a
   longer gap ends the minute some metres behind and would otherwise be credited for driving less).
5. *Observed fuel*: the OBD fuel rate (PID 0x5E or FM through eq. 34) integrated the same way;
   *predicted observed fuel*: the same fuel model and b on the observed speed/acceleration/pedal/RPM
   (a trace without pedal or RPM gets them from :func:`replay_observed`, the vehicle model driven along
   the observed speed, so model_ratio exists even without any engine signal).
6. ratio = observed / eco; model_ratio = predicted(observed) / eco (free of OBD sensor bias).
   Leaf (thesis §4.2): ratio < 1.1 green, 1.1 ≤ ratio ≤ 1.5 yellow, ratio > 1.5 red. A minute with
   ratio < 1.0 makes the driver's calibrated ACC parameters of that minute an eco-library candidate.
7. *Vehicle check*: the eco car is the vehicle profile, the observed car is real. Up to six minutes spread
   over the trip are replayed through the profile (:func:`replay_observed`) and the fuel model is applied to
   both the observed engine signals and the replay's; when the totals differ by more than
   ``vehicle_tolerance`` (10 %) the profile is not this car (e.g. another gearbox or engine) and the eco
   litres are scaled by k = Σ predicted(observed signals) / Σ predicted(replay), with a warning. Within the
   tolerance nothing is changed (the replay of the same car agrees to a few per cent).
8. *Unscored* minutes (reason given): too few valid samples, sensor gaps, mean speed below 10 km/h
   (stop-and-go), no fuel signal (the simulation and model_ratio are still produced then).

Explanation (``explain_minute``)
--------------------------------
From the two trajectories of the minute, four measured features, each turned into an estimated fuel
contribution [l] (per-mass energies E [J/kg] → litres by m·E/(η·LHV), η = 0.30 tank-to-wheel, LHV per
litre from ``fuel_lhv_j_per_l``):

- positive-acceleration energy E⁺ = Σ max(a, 0)·v·Δt, observed minus eco;
- braking energy E⁻ = Σ max(−a, 0)·v·Δt, observed minus eco, attributed to the gap when the observed mean
  gap is shorter than ``short_gap_share`` of the eco mean gap ("kept a short gap and braked often"); the
  rest of the excess E⁺ is "accelerated harder than needed (after the car ahead sped up)";
- speed excess: the extra aerodynamic and rolling energy Σ (c_a·(v_o³ − v_r³) + g·C_r·(v_o − v_r))·Δt
  over the traffic's speed v_r = max(v_eco, v_leader) (v_eco in free flow), counted when the observed
  speed stayed above it on average ("cruised above the speed the traffic allowed");
- idling / stop-and-go: extra time below ``idle_speed_mps`` times the model's idle fuel rate.

The eco energies and idle time are scaled to the observed distance like the eco litres (below). The
minute's fuel difference (observed − eco) is split across the features in proportion to these
contributions; features below 10 % of the difference are dropped; when none is positive the difference
lies in engine speed and pedal at equal kinematics (gear choice, kick-down), said so in one message.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import pandas as pd
from numba import njit

from app.engine import car_following, signals, vehicle
from app.engine.eco_library import (
    DEFAULT_ECO_LIBRARY,
    ECO_LIMITS,
    EcoEntry,
    EcoLibrary,
)

__all__ = [
    "LEAVES",
    "EcoTrajectory",
    "FuelModel",
    "MinuteScore",
    "ScoreConfig",
    "SimRun",
    "TripKinematics",
    "TripScore",
    "explain_minute",
    "intercept_only",
    "leaf_for",
    "observed_gear",
    "predict_fuel_rate_lps",
    "replay_observed",
    "score_minutes",
    "simulate_closed_loop",
]

LEAVES = ("green", "yellow", "red", "unscored")

MSG_ACC_LEADER = "accelerated harder than needed after the car ahead sped up"
MSG_ACC_FREE = "accelerated harder than needed"
MSG_BRAKE = "kept a short gap and braked often"
MSG_SPEED = "cruised above the speed the traffic allowed"
MSG_IDLE = "idled / stop-and-go"
MSG_ECO = "drove as economically as the eco-driver in this traffic"
MSG_OTHER = "used more fuel than the eco-driver in the same traffic (engine speed and pedal)"

REASON_FEW = "too few valid samples"
REASON_GAPS = "sensor gaps"
REASON_SLOW = "stop-and-go below 10 km/h"
REASON_NO_FUEL = "no fuel signal"

_G_MPS2 = 9.80665
_RHO_AIR_KG_M3 = 1.2
_ETA_TANK_TO_WHEEL = 0.30


class FuelModel(Protocol):
    """What the eco-driver needs from a fuel model (contracts.md)."""

    response: str
    random_terms: tuple[str, ...]

    def predict(self, data: pd.DataFrame, random_effects: np.ndarray | None = None) -> np.ndarray: ...


@dataclass(frozen=True)
class ScoreConfig:
    """Thresholds and settings of the per-minute comparison.

    Attributes
    ----------
    minute_s : float
        Length of a scored slot [s] (the thesis's one minute).
    dt_s : float
        Control / sample step of the closed loop [s] (10 Hz).
    vehicle_dt_s : float
        Integration step of the vehicle model [s] (1 ms).
    green_below, red_above : float
        Leaf thresholds on the ratio [-]: < green_below green, > red_above red, else yellow.
    candidate_below : float
        A minute with ratio below this makes an eco-library candidate [-].
    min_mean_speed_kmh : float
        Minutes with a lower mean observed speed are unscored as stop-and-go [km/h].
    min_valid_fraction : float
        Share of a full minute's samples that must be valid [-].
    max_sample_gap_s : float
        A grid sample further than this from a measured sample is invalid (sensor gap) [s].
    max_leader_gap_m : float
        Radar gaps above this are treated as "no leader" (free flow) [m].
    cruise_window_s : float
        Smoothing window of the observed speed that sets the free-flow eco cruise speed [s].
    cruise_cap_mps : float
        Upper bound of the eco cruise speed [m/s] (130 km/h: the speed limit when none is known).
    limits : car_following.AccLimits or None
        Profiler/tutor limits of the eco ACC (default ``eco_library.ECO_LIMITS``; None → ``AccLimits()``).
    idle_speed_mps : float
        Below this speed a sample counts as idling / stop-and-go for the explanation [m/s].
    short_gap_share : float
        The observed mean gap is "short" below this share of the eco mean gap [-].
    calibrate : bool
        Calibrate the driver's ACC per minute (needed for library candidates).
    vehicle_check_minutes : int
        Minutes (spread over the trip) replayed to check the vehicle profile against the car (0: no check).
    vehicle_tolerance : float
        The eco litres are rescaled when the profile's replay needs more than this relative difference of
        predicted fuel than the observed engine signals [-].
    """

    minute_s: float = 60.0
    dt_s: float = 0.1
    vehicle_dt_s: float = 0.001
    green_below: float = 1.1
    red_above: float = 1.5
    candidate_below: float = 1.0
    min_mean_speed_kmh: float = 10.0
    min_valid_fraction: float = 0.8
    max_sample_gap_s: float = 1.0
    max_leader_gap_m: float = 150.0
    cruise_window_s: float = 10.0
    cruise_cap_mps: float = 130.0 / 3.6
    limits: car_following.AccLimits | None = ECO_LIMITS
    idle_speed_mps: float = 0.5
    short_gap_share: float = 0.85
    calibrate: bool = True
    vehicle_check_minutes: int = 6
    vehicle_tolerance: float = 0.10

    def __post_init__(self) -> None:
        for name in (
            "minute_s",
            "dt_s",
            "vehicle_dt_s",
            "green_below",
            "red_above",
            "max_sample_gap_s",
            "max_leader_gap_m",
            "cruise_window_s",
            "cruise_cap_mps",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if self.red_above < self.green_below:
            raise ValueError(f"red_above ({self.red_above!r}) must be >= green_below ({self.green_below!r})")
        if not 0.0 < self.min_valid_fraction <= 1.0:
            raise ValueError(f"min_valid_fraction must be in (0, 1], got {self.min_valid_fraction!r}")
        if self.minute_s < 10 * self.dt_s:
            raise ValueError(f"minute_s must hold at least 10 control steps, got {self.minute_s!r}")
        n_sub = self.dt_s / self.vehicle_dt_s
        if abs(n_sub - round(n_sub)) > 1e-6:
            raise ValueError(f"dt_s/vehicle_dt_s must be an integer, got {self.dt_s!r}/{self.vehicle_dt_s!r}")

    def limits_array(self) -> np.ndarray:
        """The eco ACC limits as the float64 array the kernels take."""
        limits = self.limits if self.limits is not None else car_following.AccLimits()
        return np.ascontiguousarray(limits.as_array(), dtype=np.float64)


DEFAULT_CONFIG = ScoreConfig()
"""The default comparison settings (thesis thresholds)."""


def leaf_for(ratio: float, config: ScoreConfig = DEFAULT_CONFIG) -> str:
    """Leaf colour of a ratio [-]: ``green`` < 1.1 ≤ ``yellow`` ≤ 1.5 < ``red`` (configurable)."""
    if not math.isfinite(ratio):
        raise ValueError(f"ratio must be finite, got {ratio!r}")
    if ratio < config.green_below:
        return "green"
    if ratio > config.red_above:
        return "red"
    return "yellow"


@dataclass(frozen=True)
class TripKinematics:
    """A preprocessed trip on the uniform control grid (what ``pipeline.score_trip`` builds).

    All arrays have the length of ``t_s``; NaN marks a missing value.

    Attributes
    ----------
    t_s : time [s], uniform step ``dt_s``.
    speed_mps, acc_mps2, x_m : follower speed [m/s], acceleration [m/s²], position ∫v dt [m].
    gap_m, v_leader_mps, a_leader_mps2 : radar gap [m], leader speed [m/s] and acceleration [m/s²]
        (NaN when no leader).
    gas_pedal_pct, rpm : observed pedal [%] and engine speed [1/min] (NaN when absent).
    fuel_rate_lps : observed fuel rate [l/s] (NaN when absent).
    grade_rad : road grade [rad] (0 when unknown).
    valid : bool, the sample is backed by a measurement within ``max_sample_gap_s``.
    """

    t_s: np.ndarray
    speed_mps: np.ndarray
    acc_mps2: np.ndarray
    x_m: np.ndarray
    gap_m: np.ndarray
    v_leader_mps: np.ndarray
    a_leader_mps2: np.ndarray
    gas_pedal_pct: np.ndarray
    rpm: np.ndarray
    fuel_rate_lps: np.ndarray
    grade_rad: np.ndarray
    valid: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.t_s)
        for name in (
            "speed_mps",
            "acc_mps2",
            "x_m",
            "gap_m",
            "v_leader_mps",
            "a_leader_mps2",
            "gas_pedal_pct",
            "rpm",
            "fuel_rate_lps",
            "grade_rad",
            "valid",
        ):
            arr = getattr(self, name)
            if np.shape(arr) != (n,):
                raise ValueError(f"{name} must have shape ({n},) like t_s, got {np.shape(arr)}")


@dataclass(frozen=True)
class SimRun:
    """Closed-loop simulation output, one row per control step (state at the start of the step).

    Attributes: x_m [m], speed_mps [m/s], acc_mps2 [m/s²], rpm [1/min], throttle_pct [%], brake_pct [%],
    gear [-], gap_m [m] (NaN without leader), a_cmd_mps2 [m/s²] (the ACC command of the step).
    """

    x_m: np.ndarray
    speed_mps: np.ndarray
    acc_mps2: np.ndarray
    rpm: np.ndarray
    throttle_pct: np.ndarray
    brake_pct: np.ndarray
    gear: np.ndarray
    gap_m: np.ndarray
    a_cmd_mps2: np.ndarray


def _steps(values, n: int) -> np.ndarray:
    """``values`` as a contiguous float64 array of shape (n,) (a scalar or length-1 input is broadcast)."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != (n,):
        arr = np.broadcast_to(arr, (n,))
    return np.ascontiguousarray(arr)


def _zero_nan(values, n: int | None = None) -> np.ndarray:
    """``np.nan_to_num`` of ``values`` (NaN → 0, ±inf → ± the largest float) as a contiguous float64 array,
    broadcast to (n,) when ``n`` is given; an all-finite input is returned without the conversion's copies."""
    arr = np.asarray(values, dtype=np.float64) if n is None else _steps(values, n)
    if np.isfinite(arr).all():
        return np.ascontiguousarray(arr)
    return np.nan_to_num(arr)


def _zero_nan_scalar(value: float) -> float:
    """``float(np.nan_to_num(value))`` for one number."""
    return value if math.isfinite(value) else float(np.nan_to_num(value))


def _sim_run(out: np.ndarray) -> SimRun:
    """The rows of a kernel's (n, 9) output as a SimRun (one transposed copy, one contiguous row per signal)."""
    cols = np.ascontiguousarray(out.T)
    return SimRun(*cols)


@njit(cache=True)
def _closed_loop(state, vparams, beta, limits, x_l, v_l, a_l, leader, v_set, grade, dt_control_s, dt_s, out):
    """Eco ACC → vehicle closed loop over len(x_l) control steps; writes rows of ``out`` (see SimRun).

    A leader that (re)appears at or behind the simulated car (the observed car was further back, e.g. a
    cut-in between the two) is not ahead of the eco car: it is ignored (free-flow cruise, gap NaN) until it
    is ahead. Once followed, a leader stays followed (and its gap recorded) until the radar loses it.
    """
    a_prev = state[vehicle.S_A_MPS2]
    tracked = False
    for k in range(x_l.shape[0]):
        x = state[vehicle.S_X_M]
        v = state[vehicle.S_V_MPS]
        out[k, 0] = x
        out[k, 1] = v
        out[k, 2] = state[vehicle.S_A_MPS2]
        out[k, 3] = state[vehicle.S_RPM]
        out[k, 4] = state[vehicle.S_THROTTLE_PCT]
        out[k, 5] = state[vehicle.S_BRAKE_PCT]
        out[k, 6] = state[vehicle.S_GEAR]
        s = x_l[k] - x
        if leader[k] and not tracked:
            tracked = s > 0.0
        elif not leader[k]:
            tracked = False
        if tracked:
            out[k, 7] = s
            a_cmd = car_following.acc_command(beta, limits, s, v_l[k], v, a_l[k], a_prev, dt_control_s)
        else:
            out[k, 7] = np.nan
            a_cmd = car_following.cruise_command(v_set[k], limits, v, a_prev, dt_control_s)
        out[k, 8] = a_cmd
        vehicle.step_control(state, vparams, a_cmd, grade[k], dt_control_s, dt_s, False)
        a_prev = a_cmd


def simulate_closed_loop(
    profile,
    beta,
    x_leader_m,
    v_leader_mps,
    a_leader_mps2,
    v_set_mps,
    *,
    x0_m: float,
    v0_mps: float,
    a0_mps2: float = 0.0,
    grade_rad=None,
    limits_arr=None,
    dt_control_s: float = 0.1,
    dt_s: float = 0.001,
    params=None,
    rpm0_rpm: float = math.nan,
    throttle0_pct: float = math.nan,
) -> SimRun:
    """Drive the vehicle model with the linear ACC behind a given leader (the one closed loop).

    Parameters
    ----------
    profile : vehicle.VehicleProfile
        The simulated car.
    beta : array_like
        (4,) ACC parameters β [m, s, s, -].
    x_leader_m, v_leader_mps, a_leader_mps2 : array_like
        Leader position [m], speed [m/s] and acceleration [m/s²] per control step; NaN position = no leader.
    v_set_mps : array_like
        Free-flow cruise speed per control step [m/s] (used where there is no leader).
    x0_m, v0_mps, a0_mps2 : float
        Initial position [m], speed [m/s] and acceleration [m/s²] of the simulated car.
    grade_rad : array_like, optional
        Road grade per step [rad] (0 when omitted).
    limits_arr : numpy.ndarray, optional
        ``AccLimits.as_array()`` (default limits when omitted).
    dt_control_s, dt_s : float
        Control step [s] and vehicle integration step [s].
    params : tuple, optional
        ``profile.kernel_params()`` when already computed.
    rpm0_rpm : float, optional
        Observed engine speed at the start [1/min]: selects the gear whose engine speed at ``v0_mps`` is
        nearest (otherwise the gearbox's own choice for that speed).
    throttle0_pct : float, optional
        Observed pedal at the start [%] (the throttle before the first control step).

    Returns
    -------
    SimRun
    """
    x_l = np.ascontiguousarray(x_leader_m, dtype=np.float64)
    n = x_l.shape[0]
    v_lead = _steps(v_leader_mps, n)
    a_lead = _steps(a_leader_mps2, n)
    grade = np.zeros(n) if grade_rad is None else _zero_nan(grade_rad, n)
    b = np.ascontiguousarray(beta, dtype=np.float64)
    if b.shape != (4,):
        raise ValueError(f"beta must have 4 elements, got shape {b.shape}")
    if not (math.isfinite(v0_mps) and v0_mps >= 0.0):
        raise ValueError(f"v0_mps must be finite and >= 0, got {v0_mps!r}")
    if not math.isfinite(x0_m):
        raise ValueError(f"x0_m must be finite, got {x0_m!r}")
    leader = np.isfinite(x_l) & np.isfinite(v_lead)
    v_l = np.where(leader, v_lead, 0.0)
    a_l = np.where(leader & np.isfinite(a_lead), a_lead, 0.0)
    x_l = np.where(leader, x_l, 0.0)
    v_set = _zero_nan(v_set_mps, n)
    if params is None:
        params = profile.kernel_params()
    limits = car_following.AccLimits().as_array() if limits_arr is None else limits_arr
    limits = np.ascontiguousarray(limits, dtype=np.float64)
    state = vehicle.init_state(params, float(v0_mps), float(a0_mps2) if math.isfinite(a0_mps2) else 0.0)
    state[vehicle.S_X_M] = x0_m
    gear = observed_gear(profile, v0_mps, rpm0_rpm)
    if gear:
        n_ws = (
            v0_mps
            / profile.wheel_radius_m
            * profile.gear_ratios[gear - 1]
            * profile.final_drive
            * 30
            / math.pi
        )
        state[vehicle.S_GEAR] = gear
        state[vehicle.S_RPM] = n_ws
        state[vehicle.S_CLUTCH_LOCKED] = 1.0
    if math.isfinite(throttle0_pct):
        state[vehicle.S_THROTTLE_PCT] = min(max(throttle0_pct, 0.0), 100.0)
    out = np.empty((n, 9))
    _closed_loop(state, params, b, limits, x_l, v_l, a_l, leader, v_set, grade, dt_control_s, dt_s, out)
    return _sim_run(out)


@njit(cache=True)
def _replay_loop(state, vparams, v_ref, a_ref, grade, k_track, dt_control_s, dt_s, out):
    """Drive the vehicle along a speed trace: a* = a_ref + k_track·(v_ref − v); rows of ``out`` as SimRun."""
    for k in range(v_ref.shape[0]):
        v = state[vehicle.S_V_MPS]
        out[k, 0] = state[vehicle.S_X_M]
        out[k, 1] = v
        out[k, 2] = state[vehicle.S_A_MPS2]
        out[k, 3] = state[vehicle.S_RPM]
        out[k, 4] = state[vehicle.S_THROTTLE_PCT]
        out[k, 5] = state[vehicle.S_BRAKE_PCT]
        out[k, 6] = state[vehicle.S_GEAR]
        out[k, 7] = np.nan
        a_cmd = a_ref[k] + k_track * (v_ref[k] - v)
        out[k, 8] = a_cmd
        vehicle.step_control(state, vparams, a_cmd, grade[k], dt_control_s, dt_s, False)


def replay_observed(
    profile,
    speed_mps,
    acc_mps2,
    *,
    grade_rad=None,
    k_track_per_s: float = 1.0,
    dt_control_s: float = 0.1,
    dt_s: float = 0.001,
    params=None,
) -> SimRun:
    """The pedal and engine speed the vehicle model needs to drive an observed speed trace.

    Used for the model's prediction of the observed driving when the trace has no pedal or RPM (e.g. a
    platoon data set): the controller follows a* = a_obs + k_track·(v_obs − v).

    Parameters
    ----------
    profile : vehicle.VehicleProfile
    speed_mps, acc_mps2 : array_like
        Observed speed [m/s] and acceleration [m/s²] per control step (NaN acceleration → 0).
    grade_rad : array_like, optional
        Road grade [rad].
    k_track_per_s : float
        Speed-tracking gain [1/s].
    dt_control_s, dt_s : float
        Control step [s] and vehicle integration step [s].
    params : tuple, optional
        ``profile.kernel_params()``.
    """
    v_ref = np.array(speed_mps, dtype=np.float64)
    n = v_ref.shape[0]
    ok = np.isfinite(v_ref)
    if not ok.any():
        raise ValueError("speed_mps must hold at least one finite value")
    v_ref = np.ascontiguousarray(np.interp(np.arange(n), np.flatnonzero(ok), v_ref[ok]))
    a_ref = _zero_nan(acc_mps2, n)
    grade = np.zeros(n) if grade_rad is None else _zero_nan(grade_rad, n)
    if params is None:
        params = profile.kernel_params()
    state = vehicle.init_state(params, float(max(v_ref[0], 0.0)), float(a_ref[0]))
    out = np.empty((n, 9))
    _replay_loop(state, params, v_ref, a_ref, grade, float(k_track_per_s), dt_control_s, dt_s, out)
    return _sim_run(out)


def observed_gear(profile, speed_mps: float, rpm_rpm: float) -> int:
    """The gear (1..n) whose engine speed at ``speed_mps`` [m/s] is nearest the observed ``rpm_rpm`` [1/min].

    0 when the engine speed is unknown, the car is slower than 2 m/s, or no gear puts the engine within
    15 % of the observed speed at or above idle (clutch slipping, neutral).
    """
    if not (math.isfinite(rpm_rpm) and math.isfinite(speed_mps)) or speed_mps < 2.0 or rpm_rpm <= 0.0:
        return 0
    w = speed_mps / profile.wheel_radius_m * profile.final_drive * 30.0 / math.pi
    n_gear = np.array([w * g for g in profile.gear_ratios])
    best = int(np.argmin(np.abs(n_gear - rpm_rpm)))
    if abs(n_gear[best] - rpm_rpm) > 0.15 * rpm_rpm or n_gear[best] < profile.idle_rpm:
        return 0
    return best + 1


def intercept_only(fuel_model: FuelModel, random_effects) -> np.ndarray | None:
    """The random-effects vector with only the ``(Intercept)`` term kept (None when the model has none)."""
    terms = tuple(getattr(fuel_model, "random_terms", ()))
    if not terms:
        return None
    b = np.zeros(len(terms))
    if random_effects is None:
        return b
    full = np.asarray(random_effects, dtype=float)
    if full.shape != (len(terms),):
        raise ValueError(
            f"random_effects must have shape ({len(terms)},) like random_terms, got {full.shape}"
        )
    if "(Intercept)" in terms:
        i = terms.index("(Intercept)")
        b[i] = full[i]
    return b


def predict_fuel_rate_lps(
    fuel_model: FuelModel,
    speed_mps,
    acc_mps2,
    gas_pedal_pct,
    rpm_rpm,
    random_effects,
    *,
    cylinders: int,
    fuel_density_g_per_l: float,
) -> np.ndarray:
    """Fuel rate [l/s] the model predicts for a driving trace (FM clipped at 0, then eq. 34).

    Parameters
    ----------
    fuel_model : FuelModel
        Predicts ``FM`` [mg/injection] from the design frame.
    speed_mps, acc_mps2, gas_pedal_pct, rpm_rpm : array_like
        Speed [m/s], acceleration [m/s²], pedal/throttle [%], engine speed [1/min].
    random_effects : numpy.ndarray or None
        b ordered as ``fuel_model.random_terms``.
    cylinders : int
        Number of cylinders [-].
    fuel_density_g_per_l : float
        Fuel density [g/l].
    """
    response = getattr(fuel_model, "response", "FM")
    if response != "FM":
        raise ValueError(f"fuel_model.response must be 'FM' [mg/injection], got {response!r}")
    frame = signals.design_frame(speed_mps, acc_mps2, gas_pedal_pct, rpm_rpm)
    fm = np.asarray(fuel_model.predict(frame, random_effects), dtype=float)
    fm = np.maximum(fm, 0.0)
    return np.asarray(
        signals.fuel_rate_lps_from_fm(fm, np.asarray(rpm_rpm, dtype=float), cylinders, fuel_density_g_per_l),
        dtype=float,
    )


def explain_minute(
    dt_s: float,
    obs_speed_mps,
    obs_acc_mps2,
    obs_gap_m,
    eco_speed_mps,
    eco_acc_mps2,
    eco_gap_m,
    excess_l: float,
    *,
    eco_l: float,
    mass_kg: float,
    cd_a_m2: float,
    cr: float,
    idle_fuel_lps: float,
    fuel_lhv_j_per_l: float = 35.9e6,
    idle_speed_mps: float = 0.5,
    short_gap_share: float = 0.85,
    min_share: float = 0.10,
    leader_speed_mps=None,
    distance_scale: float = 1.0,
) -> tuple[tuple[str, float], ...]:
    """Plain-words reasons for a minute's extra fuel, each with the litres it cost (module docstring).

    Parameters
    ----------
    dt_s : float
        Sample step [s].
    obs_speed_mps, obs_acc_mps2, obs_gap_m : array_like
        Observed speed [m/s], acceleration [m/s²] and gap [m] (NaN without leader).
    eco_speed_mps, eco_acc_mps2, eco_gap_m : array_like
        The eco-driver's, same length.
    excess_l : float
        Observed minus eco litres of the minute [l].
    eco_l : float
        Eco litres of the minute [l] (a difference within 2 % of it counts as "like the eco-driver").
    mass_kg, cd_a_m2, cr : float
        Vehicle mass [kg], drag area C_d·A [m²], rolling-resistance coefficient [-].
    idle_fuel_lps : float
        Fuel rate at idle [l/s].
    fuel_lhv_j_per_l : float
        Lower heating value of the fuel per litre [J/l].
    idle_speed_mps : float
        Below this speed a sample is idling [m/s].
    short_gap_share : float
        The observed gap is short below this share of the eco gap [-].
    min_share : float
        Reasons with a smaller share of the difference are dropped [-].
    leader_speed_mps : array_like, optional
        Leader speed [m/s] (NaN without leader): the traffic's speed is max(eco, leader) where known.
    distance_scale : float
        Observed over eco distance of the minute [-]: the eco energies and idle time are scaled by it, as
        the eco litres are (same distance).

    Returns
    -------
    tuple of (message, litres)
        Sorted by litres, largest first; ``(MSG_ECO, excess_l)`` when the minute was as good as eco.
    """
    if not math.isfinite(excess_l) or excess_l <= max(0.02 * eco_l, 1e-6):
        return ((MSG_ECO, float(excess_l) if math.isfinite(excess_l) else 0.0),)
    vo = _zero_nan(obs_speed_mps)
    ao = _zero_nan(obs_acc_mps2)
    go = np.asarray(obs_gap_m, dtype=float)
    ve = _zero_nan(eco_speed_mps)
    ae = _zero_nan(eco_acc_mps2)
    ge = np.asarray(eco_gap_m, dtype=float)
    j_to_l = mass_kg / (_ETA_TANK_TO_WHEEL * fuel_lhv_j_per_l)
    f = float(distance_scale)
    e_pos = float(np.sum(np.maximum(ao, 0) * vo) - f * np.sum(np.maximum(ae, 0) * ve)) * dt_s
    e_neg = float(np.sum(np.maximum(-ao, 0) * vo) - f * np.sum(np.maximum(-ae, 0) * ve)) * dt_s
    w_dyn = max(e_pos, 0.0)
    both = np.isfinite(go) & np.isfinite(ge)
    has_leader = bool(both.mean() > 0.5) if both.size else False
    short_gap = has_leader and float(np.mean(go[both])) < short_gap_share * float(np.mean(ge[both]))
    w_brake = min(max(e_neg, 0.0), w_dyn) if short_gap else 0.0
    w_acc = w_dyn - w_brake
    c_aero = 0.5 * _RHO_AIR_KG_M3 * cd_a_m2 / mass_kg
    vl = (
        np.asarray(leader_speed_mps, dtype=float)
        if leader_speed_mps is not None
        else np.full(vo.shape, np.nan)
    )
    v_ref = np.where(np.isfinite(vl), np.maximum(ve, vl), ve)
    speed_energy = float(np.sum(c_aero * (vo**3 - v_ref**3) + _G_MPS2 * cr * (vo - v_ref))) * dt_s
    w_speed = max(speed_energy, 0.0) if float(np.mean(vo - v_ref)) > 0.0 else 0.0
    idle_s = float(np.sum(vo < idle_speed_mps) - f * np.sum(ve < idle_speed_mps)) * dt_s
    contributions = {
        MSG_ACC_LEADER if has_leader else MSG_ACC_FREE: w_acc * j_to_l,
        MSG_BRAKE: w_brake * j_to_l,
        MSG_SPEED: w_speed * j_to_l,
        MSG_IDLE: max(idle_s, 0.0) * idle_fuel_lps,
    }
    total = sum(contributions.values())
    if total <= 0.0:
        return ((MSG_OTHER, float(excess_l)),)
    shares = {k: excess_l * c / total for k, c in contributions.items() if c / total >= min_share}
    norm = sum(shares.values())
    shares = {k: excess_l * v / norm for k, v in shares.items()}
    return tuple(sorted(((k, float(v)) for k, v in shares.items()), key=lambda kv: -kv[1]))


@dataclass(frozen=True)
class MinuteScore:
    """The comparison of one minute (thesis §4.2 comparison block).

    Attributes
    ----------
    index : int
        Minute number from the trip start.
    t_start_s, t_end_s : float
        Time span [s] (end exclusive).
    observed_l, eco_l, predicted_observed_l : float
        Observed (OBD), eco-driver and model-predicted-observed fuel over the minute [l] (NaN if unknown).
    ratio, model_ratio : float
        observed/eco and predicted_observed/eco [-] (NaN if unknown).
    leaf : str
        ``green``, ``yellow``, ``red`` or ``unscored``.
    reason : str or None
        Why a minute is unscored.
    explanation : tuple of (str, float)
        Plain-words reasons with the litres each cost [l].
    eco_entry : EcoEntry or None
        The eco parameters used.
    calibration : AccCalibration or None
        The driver's ACC calibration of the minute.
    candidate : EcoEntry or None
        The eco-library candidate made from this minute (ratio < 1.0).
    distance_m, eco_distance_m : float
        Distance driven by the observed and the simulated car [m].
    mean_speed_kmh : float
        Mean observed speed [km/h].
    min_eco_gap_m : float
        Smallest simulated gap to the leader [m] (NaN without leader): > 0 means no collision.
    """

    index: int
    t_start_s: float
    t_end_s: float
    observed_l: float
    eco_l: float
    predicted_observed_l: float
    ratio: float
    model_ratio: float
    leaf: str
    reason: str | None
    explanation: tuple[tuple[str, float], ...]
    eco_entry: EcoEntry | None
    calibration: Any
    candidate: EcoEntry | None
    distance_m: float = math.nan
    eco_distance_m: float = math.nan
    mean_speed_kmh: float = math.nan
    min_eco_gap_m: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly summary (NaN → None)."""

        def num(x: float) -> float | None:
            return None if x is None or not math.isfinite(x) else float(x)

        return {
            "index": self.index,
            "t_start_s": self.t_start_s,
            "t_end_s": self.t_end_s,
            "observed_l": num(self.observed_l),
            "eco_l": num(self.eco_l),
            "predicted_observed_l": num(self.predicted_observed_l),
            "ratio": num(self.ratio),
            "model_ratio": num(self.model_ratio),
            "leaf": self.leaf,
            "reason": self.reason,
            "explanation": [{"message": m, "litres": num(v)} for m, v in self.explanation],
            "eco_entry": None if self.eco_entry is None else self.eco_entry.to_dict(),
            "candidate": None if self.candidate is None else self.candidate.to_dict(),
            "distance_m": num(self.distance_m),
            "eco_distance_m": num(self.eco_distance_m),
            "mean_speed_kmh": num(self.mean_speed_kmh),
            "min_eco_gap_m": num(self.min_eco_gap_m),
        }


@dataclass(frozen=True)
class EcoTrajectory:
    """The eco-driver's simulated signals on the trip grid (NaN where no minute was simulated)."""

    t_s: np.ndarray
    x_m: np.ndarray
    speed_mps: np.ndarray
    acc_mps2: np.ndarray
    rpm: np.ndarray
    throttle_pct: np.ndarray
    gear: np.ndarray
    gap_m: np.ndarray
    fuel_rate_lps: np.ndarray


@dataclass(frozen=True)
class TripScore:
    """Scores of every minute of a trip.

    Attributes
    ----------
    minutes : tuple of MinuteScore
    totals : dict
        ``observed_l`` and ``eco_l`` over the scored minutes [l], ``distance_km`` of the trip [km], and
        counts ``green``, ``yellow``, ``red``, ``unscored``.
    warnings : tuple of str
    eco : EcoTrajectory
        The simulated eco-driver.
    candidates : tuple of EcoEntry
        Eco-library candidates of the trip.
    random_effects : numpy.ndarray or None
        The driver's random effects used (full vector, ordered as the model's random_terms).
    driver_stats : object or None
        The driver's accumulated fuel-model statistics after this trip (``lmm.GroupStats``), if any.
    calibrations : tuple
        The driver's ACC calibration per minute (``car_following.AccCalibration`` or None).
    vehicle_factor : float
        Scale applied to the eco litres because the vehicle profile did not match the car (1.0: none).
    """

    minutes: tuple[MinuteScore, ...]
    totals: dict[str, float]
    warnings: tuple[str, ...]
    eco: EcoTrajectory
    candidates: tuple[EcoEntry, ...] = ()
    random_effects: np.ndarray | None = None
    driver_stats: Any = None
    calibrations: tuple[Any, ...] = field(default=())
    vehicle_factor: float = 1.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly summary: ``minutes`` and ``totals`` (the CLI's output)."""
        return {
            "minutes": [m.to_dict() for m in self.minutes],
            "totals": dict(self.totals),
            "warnings": list(self.warnings),
        }


def _cruise_speed(speed_mps: np.ndarray, window_n: int, cap_mps: float) -> np.ndarray:
    """Observed speed smoothed by a centred moving average of ``window_n`` samples, capped at ``cap_mps``."""
    v = pd.Series(speed_mps).interpolate(limit_direction="both").to_numpy(dtype=float)
    v = np.nan_to_num(v)
    smooth = pd.Series(v).rolling(max(window_n, 1), center=True, min_periods=1).mean().to_numpy()
    return np.minimum(smooth, cap_mps)


def _litres(rate_lps: np.ndarray, dt_s: float, min_fraction: float) -> float:
    """Σ q·Δt over a minute [l], the missing samples filled with the mean of the others; NaN below
    ``min_fraction`` valid samples."""
    ok = np.isfinite(rate_lps)
    if ok.mean() < min_fraction:
        return math.nan
    return float(np.sum(rate_lps[ok]) * dt_s * rate_lps.size / ok.sum())


def _first_finite(values: np.ndarray) -> float:
    ok = np.isfinite(values)
    k = int(np.argmax(ok)) if ok.size else 0
    return float(values[k]) if ok.size and ok[k] else math.nan


def _vehicle_factor(kin, profile, params, fuel_model, b, sim_idx, pred_obs, config) -> float:
    """Σ predicted fuel on the observed engine signals / Σ predicted fuel of the profile replaying the same
    speed, over up to ``config.vehicle_check_minutes`` simulated minutes with pedal and RPM (NaN if none)."""
    usable = [
        idx
        for idx in sim_idx
        if np.isfinite(kin.gas_pedal_pct[idx]).all()
        and np.isfinite(kin.rpm[idx]).all()
        and np.isfinite(pred_obs[idx]).all()
    ]
    if not usable or config.vehicle_check_minutes < 1:
        return math.nan
    pick = np.unique(np.linspace(0, len(usable) - 1, min(config.vehicle_check_minutes, len(usable))).round())
    rows, throttle, rpm = [], [], []
    for i in pick.astype(int):
        idx = usable[i]
        rep = replay_observed(
            profile,
            kin.speed_mps[idx],
            kin.acc_mps2[idx],
            grade_rad=kin.grade_rad[idx],
            dt_control_s=config.dt_s,
            dt_s=config.vehicle_dt_s,
            params=params,
        )
        rows.append(idx)
        throttle.append(rep.throttle_pct)
        rpm.append(rep.rpm)
    idx = np.concatenate(rows)
    q = predict_fuel_rate_lps(  # one model call for all replayed minutes (its cost is mostly per call)
        fuel_model,
        kin.speed_mps[idx],
        np.nan_to_num(kin.acc_mps2[idx]),
        np.concatenate(throttle),
        np.concatenate(rpm),
        b,
        cylinders=int(profile.cylinders),
        fuel_density_g_per_l=float(profile.fuel_density_g_per_l),
    )
    num = float(np.sum(pred_obs[idx]))
    den = float(np.sum(q))
    return num / den if den > 0.0 else math.nan


def _minute_slices(n: int, per_minute: int) -> list[slice]:
    return [slice(i, min(i + per_minute, n)) for i in range(0, n, per_minute)]


def score_minutes(
    kin: TripKinematics,
    profile,
    fuel_model: FuelModel,
    *,
    random_effects=None,
    eco_library: EcoLibrary | None = None,
    calibrations=None,
    source: str = "driver",
    config: ScoreConfig = DEFAULT_CONFIG,
) -> TripScore:
    """Simulate the eco-driver minute by minute and compare its fuel with the observed (module docstring).

    Parameters
    ----------
    kin : TripKinematics
        Preprocessed trip on a uniform grid of step ``config.dt_s``.
    profile : vehicle.VehicleProfile
        The car (simulated and observed).
    fuel_model : FuelModel
        Fuel model predicting FM [mg/injection].
    random_effects : array_like, optional
        The driver's random effects ordered as ``fuel_model.random_terms`` (only the intercept is used).
    eco_library : EcoLibrary, optional
        Eco parameters (``DEFAULT_ECO_LIBRARY`` when omitted).
    calibrations : sequence of AccCalibration or None, optional
        The driver's ACC calibration per minute (for library candidates).
    source : str
        Label of the driver in library candidates.
    config : ScoreConfig
    """
    library = DEFAULT_ECO_LIBRARY if eco_library is None else eco_library
    n = len(kin.t_s)
    if n < 2:
        raise ValueError(f"kin must hold at least 2 samples, got {n}")
    dt = config.dt_s
    steps = np.diff(kin.t_s)
    if np.max(np.abs(steps - dt)) > 1e-6:
        raise ValueError(f"kin.t_s must be a uniform grid of step {dt} s")
    per_minute = round(config.minute_s / dt)
    slots = _minute_slices(n, per_minute)
    if calibrations is not None and len(calibrations) != len(slots):
        raise ValueError(
            f"calibrations must have one entry per minute ({len(slots)}), got {len(calibrations)}"
        )
    params = profile.kernel_params()
    limits = config.limits_array()
    b_eco = intercept_only(fuel_model, random_effects)
    cyl, rho = int(profile.cylinders), float(profile.fuel_density_g_per_l)
    cd_a = float(profile.cd) * float(profile.frontal_area_m2)
    sub_dt = config.vehicle_dt_s

    leader_ok = (
        np.isfinite(kin.gap_m) & np.isfinite(kin.v_leader_mps) & (kin.gap_m <= config.max_leader_gap_m)
    )
    x_leader = np.where(leader_ok, kin.x_m + kin.gap_m, np.nan)
    v_set = _cruise_speed(kin.speed_mps, round(config.cruise_window_s / dt), config.cruise_cap_mps)

    eco_cols = {
        k: np.full(n, np.nan)
        for k in ("x_m", "speed_mps", "acc_mps2", "rpm", "throttle_pct", "gear", "gap_m", "fuel_rate_lps")
    }
    idle_fuel_lps = float(
        predict_fuel_rate_lps(
            fuel_model,
            [0.0],
            [0.0],
            [0.0],
            [float(profile.idle_rpm)],
            b_eco,
            cylinders=cyl,
            fuel_density_g_per_l=rho,
        )[0]
    )

    # per-minute counts for the whole trip at once; a minute's mean speed is its nanmean (the same sum of the
    # NaN-zeroed samples over the count of finite ones)
    speed_ok = np.isfinite(kin.speed_mps)
    speed_zeroed = np.where(speed_ok, kin.speed_mps, 0.0)
    starts = np.array([sl.start for sl in slots], dtype=np.int64)
    n_finite = np.add.reduceat(speed_ok.astype(np.int64), starts)
    n_valid = np.add.reduceat((kin.valid & speed_ok).astype(np.int64), starts)
    plans: list[dict[str, Any]] = []
    sim_idx: list[np.ndarray] = []
    for m, sl in enumerate(slots):
        t0 = float(kin.t_s[sl.start])
        t1 = t0 + config.minute_s
        seg_n = sl.stop - sl.start
        plan: dict[str, Any] = {"index": m, "sl": sl, "t0": t0, "t1": t1, "reason": None, "entry": None}
        mean_v = float(np.sum(speed_zeroed[sl]) / n_finite[m]) if n_finite[m] else math.nan
        plan["mean_speed_kmh"] = mean_v * 3.6
        if int(n_valid[m]) < config.min_valid_fraction * per_minute:
            plan["reason"] = REASON_GAPS if seg_n >= config.min_valid_fraction * per_minute else REASON_FEW
        elif not mean_v * 3.6 >= config.min_mean_speed_kmh:
            plan["reason"] = REASON_SLOW
        plans.append(plan)
        if plan["reason"] is not None:
            continue
        lead = leader_ok[sl]
        regime_mps = float(np.mean(kin.v_leader_mps[sl][lead])) if lead.any() else mean_v
        entry = library.select(max(regime_mps, 0.0) * 3.6)
        plan["entry"] = entry
        first = sl.start
        run = simulate_closed_loop(
            profile,
            entry.beta_array(),
            x_leader[sl],
            kin.v_leader_mps[sl],
            kin.a_leader_mps2[sl],
            v_set[sl],
            x0_m=float(kin.x_m[first]),
            v0_mps=max(_first_finite(kin.speed_mps[sl]), 0.0),
            a0_mps2=_zero_nan_scalar(_first_finite(kin.acc_mps2[sl])),
            grade_rad=kin.grade_rad[sl],
            limits_arr=limits,
            dt_control_s=dt,
            dt_s=sub_dt,
            params=params,
            rpm0_rpm=float(kin.rpm[first]),
            throttle0_pct=float(kin.gas_pedal_pct[first]),
        )
        eco_cols["x_m"][sl] = run.x_m
        eco_cols["speed_mps"][sl] = run.speed_mps
        eco_cols["acc_mps2"][sl] = run.acc_mps2
        eco_cols["rpm"][sl] = run.rpm
        eco_cols["throttle_pct"][sl] = run.throttle_pct
        eco_cols["gear"][sl] = run.gear
        eco_cols["gap_m"][sl] = run.gap_m
        sim_idx.append(np.arange(sl.start, sl.stop))

    # The model's prediction of the observed driving, for the whole trip in one call; a simulated minute
    # without pedal or RPM gets them by replaying the observed speed through the vehicle model.
    obs_pedal = kin.gas_pedal_pct.copy()
    obs_rpm = kin.rpm.copy()
    replayed = 0
    for idx in sim_idx:
        gaps = ~(np.isfinite(obs_pedal[idx]) & np.isfinite(obs_rpm[idx]))
        if gaps.any():
            rep = replay_observed(
                profile,
                kin.speed_mps[idx],
                kin.acc_mps2[idx],
                grade_rad=kin.grade_rad[idx],
                dt_control_s=dt,
                dt_s=sub_dt,
                params=params,
            )
            obs_pedal[idx] = np.where(gaps, rep.throttle_pct, obs_pedal[idx])
            obs_rpm[idx] = np.where(gaps, rep.rpm, obs_rpm[idx])
            replayed += 1
    pred_obs = np.full(n, np.nan)
    have = np.isfinite(obs_pedal) & np.isfinite(obs_rpm) & np.isfinite(kin.speed_mps)
    if have.any():
        idx = np.flatnonzero(have)
        pred_obs[idx] = predict_fuel_rate_lps(
            fuel_model,
            kin.speed_mps[idx],
            np.nan_to_num(kin.acc_mps2[idx]),
            obs_pedal[idx],
            obs_rpm[idx],
            b_eco,
            cylinders=cyl,
            fuel_density_g_per_l=rho,
        )

    if sim_idx:
        idx = np.concatenate(sim_idx)
        eco_cols["fuel_rate_lps"][idx] = predict_fuel_rate_lps(
            fuel_model,
            eco_cols["speed_mps"][idx],
            eco_cols["acc_mps2"][idx],
            eco_cols["throttle_pct"][idx],
            eco_cols["rpm"][idx],
            b_eco,
            cylinders=cyl,
            fuel_density_g_per_l=rho,
        )

    factor = _vehicle_factor(kin, profile, params, fuel_model, b_eco, sim_idx, pred_obs, config)
    warnings: list[str] = []
    if math.isfinite(factor) and abs(factor - 1.0) > config.vehicle_tolerance:
        eco_cols["fuel_rate_lps"] *= factor
        warnings.append(
            f"vehicle profile {getattr(profile, 'name', '')!r} does not match this car: driving the observed "
            f"speed, the profile needs {1 / factor:.2f}x the predicted fuel of the observed engine signals; "
            f"eco litres scaled by {factor:.3f}"
        )
    else:
        factor = 1.0
    minutes: list[MinuteScore] = []
    candidates: list[EcoEntry] = []
    if replayed:
        warnings.append(
            f"{replayed} minute(s) without pedal/RPM: reconstructed by replaying the observed speed "
            "through the vehicle model (model_ratio only)"
        )
    counts = {"green": 0, "yellow": 0, "red": 0, "unscored": 0}
    tot_obs = tot_eco = 0.0
    for plan in plans:
        sl = plan["sl"]
        calib = None if calibrations is None else calibrations[plan["index"]]
        dist = (
            float(kin.x_m[sl.stop - 1] - kin.x_m[sl.start])
            + _zero_nan_scalar(float(kin.speed_mps[sl.stop - 1])) * dt
        )
        common = {
            "index": plan["index"],
            "t_start_s": plan["t0"],
            "t_end_s": plan["t1"],
            "calibration": calib,
            "distance_m": dist,
            "mean_speed_kmh": plan["mean_speed_kmh"],
        }
        if plan["reason"] is not None:
            counts["unscored"] += 1
            minutes.append(
                MinuteScore(
                    observed_l=math.nan,
                    eco_l=math.nan,
                    predicted_observed_l=math.nan,
                    ratio=math.nan,
                    model_ratio=math.nan,
                    leaf="unscored",
                    reason=plan["reason"],
                    explanation=(),
                    eco_entry=None,
                    candidate=None,
                    **common,
                )
            )
            continue
        eco_dist = (
            float(eco_cols["x_m"][sl.stop - 1] - eco_cols["x_m"][sl.start])
            + float(eco_cols["speed_mps"][sl.stop - 1]) * dt
        )
        eco_q = eco_cols["fuel_rate_lps"][sl]
        eco_l = float(np.sum(eco_q) * dt)
        scale = dist / eco_dist if eco_dist > 1.0 and dist > 1.0 else 1.0
        eco_l *= scale
        observed_l = _litres(kin.fuel_rate_lps[sl], dt, config.min_valid_fraction)
        pred_l = _litres(pred_obs[sl], dt, config.min_valid_fraction)
        ratio = observed_l / eco_l if math.isfinite(observed_l) and eco_l > 0 else math.nan
        model_ratio = pred_l / eco_l if math.isfinite(pred_l) and eco_l > 0 else math.nan
        gaps = eco_cols["gap_m"][sl]
        min_gap = float(np.nanmin(gaps)) if np.isfinite(gaps).any() else math.nan
        if math.isfinite(min_gap) and min_gap <= 0.0:
            warnings.append(f"minute {plan['index']}: simulated gap reached {min_gap:.2f} m")
        if math.isfinite(ratio):
            leaf, reason = leaf_for(ratio, config), None
            counts[leaf] += 1
            tot_obs += observed_l
            tot_eco += eco_l
        else:
            leaf, reason = "unscored", REASON_NO_FUEL
            counts["unscored"] += 1
        excess = (observed_l if math.isfinite(observed_l) else pred_l) - eco_l
        explanation = (
            explain_minute(
                dt,
                kin.speed_mps[sl],
                kin.acc_mps2[sl],
                np.where(leader_ok[sl], kin.gap_m[sl], np.nan),
                eco_cols["speed_mps"][sl],
                eco_cols["acc_mps2"][sl],
                gaps,
                excess,
                eco_l=eco_l,
                mass_kg=float(profile.mass_kg),
                cd_a_m2=cd_a,
                cr=float(profile.cr),
                idle_fuel_lps=idle_fuel_lps,
                idle_speed_mps=config.idle_speed_mps,
                short_gap_share=config.short_gap_share,
                leader_speed_mps=np.where(leader_ok[sl], kin.v_leader_mps[sl], np.nan),
                distance_scale=scale,
            )
            if math.isfinite(excess)
            else ()
        )
        candidate = None
        if (
            leaf != "unscored"
            and ratio < config.candidate_below
            and calib is not None
            and getattr(calib, "refused", None) is None
            and getattr(calib, "converged", False)
            and calib.time_gap_s > 0
        ):
            candidate = EcoEntry(
                beta=tuple(np.asarray(calib.beta, dtype=float)),
                band=plan["entry"].band,
                time_gap_s=float(calib.time_gap_s),
                standstill_gap_m=max(float(calib.standstill_gap_m), 0.0),
                source=source,
                ratio=ratio,
                n_minutes=1,
            )
            candidates.append(candidate)
        minutes.append(
            MinuteScore(
                observed_l=observed_l,
                eco_l=eco_l,
                predicted_observed_l=pred_l,
                ratio=ratio,
                model_ratio=model_ratio,
                leaf=leaf,
                reason=reason,
                explanation=explanation,
                eco_entry=plan["entry"],
                candidate=candidate,
                eco_distance_m=eco_dist,
                min_eco_gap_m=min_gap,
                **common,
            )
        )
    dist_km = float(np.nanmax(kin.x_m) - np.nanmin(kin.x_m)) / 1000.0 if np.isfinite(kin.x_m).any() else 0.0
    totals: dict[str, float] = {"observed_l": tot_obs, "eco_l": tot_eco, "distance_km": dist_km, **counts}
    eco = EcoTrajectory(t_s=np.asarray(kin.t_s, dtype=float).copy(), **eco_cols)
    return TripScore(
        minutes=tuple(minutes),
        totals=totals,
        warnings=tuple(warnings),
        eco=eco,
        candidates=tuple(candidates),
        random_effects=None if random_effects is None else np.asarray(random_effects, dtype=float),
        calibrations=tuple(calibrations or ()),
        vehicle_factor=factor,
    )
