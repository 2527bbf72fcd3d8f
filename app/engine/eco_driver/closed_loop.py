"""The eco-driver's closed loop and the replay of the observed driving (thesis §4.1, Figs. 22–23).

``simulate_closed_loop`` drives the vehicle model (``vehicle.step_control``, 1 ms) with the linear eco ACC
(``car_following.acc_command``, or ``cruise_command`` in free flow) behind the observed leader: one numba
kernel, ``_closed_loop``, over the control steps. ``replay_observed`` drives the same vehicle model along an
observed speed trace (the pedal and engine speed a trace without them would have had); ``observed_gear``
picks the gear matching an observed engine speed. Both return a ``SimRun``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from app.engine import car_following, vehicle

__all__ = ["SimRun", "observed_gear", "replay_observed", "simulate_closed_loop"]


@dataclass(frozen=True)
class SimRun:
    """Closed-loop simulation output, one row per control step (state at the start of the step).

    Attributes: x_m [m], speed_mps [m/s], acc_mps2 [m/s²], rpm [1/min], throttle_pct [%], brake_pct [%],
    gear [-], gap_m [m] (NaN without leader), a_cmd_mps2 [m/s²] (the ACC command of the step), grade_rad
    [rad] (the road grade the step was driven on).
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
    grade_rad: np.ndarray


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
    """The rows of a kernel's (n, 10) output as a SimRun (one transposed copy, one contiguous row per signal)."""
    cols = np.ascontiguousarray(out.T)
    return SimRun(*cols)


@njit(cache=True)
def _grade_at(road_x, road_grade, x, j):
    """The road grade at position ``x`` from the profile (``road_x`` non-decreasing, ``road_grade``), linear
    between its points and its end values beyond them, and the index to start the next lookup from (a car
    only moves forward, so the search goes on from the last point passed)."""
    n = road_x.shape[0]
    if x <= road_x[0]:
        return road_grade[0], 0
    while j < n - 1 and road_x[j + 1] < x:
        j += 1
    if j >= n - 1:
        return road_grade[n - 1], n - 1
    span = road_x[j + 1] - road_x[j]
    w = (x - road_x[j]) / span if span > 0.0 else 1.0
    return road_grade[j] + w * (road_grade[j + 1] - road_grade[j]), j


@njit(cache=True)
def _closed_loop(
    state, vparams, beta, limits, x_l, v_l, a_l, leader, v_set, grade, road_x, dt_control_s, dt_s, out
):
    """Eco ACC → vehicle closed loop over len(x_l) control steps; writes rows of ``out`` (see SimRun).

    The road grade is ``grade[k]`` per step when ``road_x`` is empty; else ``grade`` is a road profile over
    the positions ``road_x`` and each step drives the grade at the simulated car's own position.

    A leader that (re)appears at or behind the simulated car (the observed car was further back, e.g. a
    cut-in between the two) is not ahead of the eco car: it is ignored (free-flow cruise, gap NaN) until it
    is ahead. Once followed, a leader stays followed (and its gap recorded) until the radar loses it.
    """
    a_prev = state[vehicle.S_A_MPS2]
    tracked = False
    by_position = road_x.shape[0] > 0
    j = 0
    for k in range(x_l.shape[0]):
        x = state[vehicle.S_X_M]
        if by_position:
            theta, j = _grade_at(road_x, grade, x, j)
        else:
            theta = grade[k]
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
        out[k, 9] = theta
        vehicle.step_control(state, vparams, a_cmd, theta, dt_control_s, dt_s, False)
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
    road_x_m=None,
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
        Road grade [rad] (0 when omitted): per control step, or, with ``road_x_m``, at those positions.
    road_x_m : array_like, optional
        Positions [m] (non-decreasing, the frame of ``x0_m`` and ``x_leader_m``) where ``grade_rad`` was
        measured, e.g. the observed car's: the simulated car then drives the grade at its own position (linear
        between the points, the end values beyond them) rather than the grade of the time step.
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
    if road_x_m is None:
        grade = np.zeros(n) if grade_rad is None else _zero_nan(grade_rad, n)
        road_x = np.empty(0)
    else:
        road_x = np.ascontiguousarray(road_x_m, dtype=np.float64)
        if grade_rad is None or np.shape(grade_rad) != road_x.shape or road_x.size == 0:
            raise ValueError("road_x_m needs grade_rad of the same (non-empty) shape")
        if not np.isfinite(road_x).all() or np.any(np.diff(road_x) < 0.0):
            raise ValueError("road_x_m must be finite and non-decreasing")
        grade = _zero_nan(grade_rad)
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
    out = np.empty((n, 10))
    _closed_loop(
        state, params, b, limits, x_l, v_l, a_l, leader, v_set, grade, road_x, dt_control_s, dt_s, out
    )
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
        out[k, 9] = grade[k]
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
    out = np.empty((n, 10))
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
