"""Point-mass follower in closed loop against a leader: the kinematic model of learning mode (thesis §4.1).

Each step applies the ACC command (sampler → profiler → tutor, ``law``) as an exact constant-acceleration step
with a stop at v = 0::

    v' = v + a·Δt,   x' = x + v·Δt + a·Δt²/2          (if v + a·Δt ≥ 0; else the follower stops at x + v²/(2|a|))

and, for learning mode, carries the forward sensitivities ∂s/∂γ and ∂v_F/∂γ of the gap and the speed with
respect to the gains γ through the loop. The leader's position is the trapezoidal integral of its speed or,
to replay a measurement, the follower's odometry plus the measured gap (:func:`leader_position_from_gap`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from app.engine.car_following.law import STAGE_NAMES, AccLimits, _acc_core, _check_dt, gains_from_beta


@njit(cache=True)
def _point_mass_step(x_m, v_mps, a_mps2, dt_s):
    """Exact constant-acceleration step with a stop at v = 0: (x', v', applied mean acceleration, stopped)."""
    v_new = v_mps + a_mps2 * dt_s
    if v_new >= 0.0:
        return x_m + v_mps * dt_s + 0.5 * a_mps2 * dt_s * dt_s, v_new, a_mps2, False
    if v_mps <= 0.0:
        return x_m, 0.0, 0.0, True
    return x_m - v_mps * v_mps / (2.0 * a_mps2), 0.0, -v_mps / dt_s, True


@njit(cache=True)
def _simulate(
    gains, lim, x_l, v_l, a_l, v_f0, a_f0, dt_s, lag_keep, free, x_out, v_out, a_out, stage_out, jac_s, jac_v
):
    """Closed loop against a given leader; fills the outputs and, for the `free` gain indices, the
    sensitivities ∂gap/∂γ and ∂v_F/∂γ (forward sensitivity equations, exact for the piecewise-smooth loop).

    ``lag_keep`` = exp(−Δt/τ) of a first-order actuator lag τ (0: none): the applied acceleration follows the
    command as a_k = keep·a_{k−1} + (1 − keep)·a*_k (zero-order hold), its sensitivities likewise."""
    n = x_l.shape[0]
    nf = free.shape[0]
    sx = np.zeros(nf)
    sv = np.zeros(nf)
    sa = np.zeros(nf)
    da = np.zeros(nf)
    x = 0.0
    v = v_f0
    a_prev = a_f0
    x_out[0] = x
    v_out[0] = v
    for j in range(nf):
        jac_s[0, j] = 0.0
        jac_v[0, j] = 0.0
    for k in range(n - 1):
        s = x_l[k] - x
        a, stage, da_ds, da_dv, da_dap, lin = _acc_core(gains, lim, s, v_l[k], v, a_l[k], a_prev, dt_s)
        for j in range(nf):
            direct = 0.0
            if lin > 0.0:
                idx = free[j]
                if idx == 0:
                    direct = 1.0
                elif idx == 1:
                    direct = v_l[k]
                elif idx == 2:
                    direct = v
                else:
                    direct = s
            da[j] = direct - da_ds * sx[j] + da_dv * sv[j] + da_dap * sa[j]
        if lag_keep > 0.0:  # the actuator: a first-order lag behind the command
            a = lag_keep * a_prev + (1.0 - lag_keep) * a
            for j in range(nf):
                da[j] = lag_keep * sa[j] + (1.0 - lag_keep) * da[j]
        x_new, v_new, a_app, stopped = _point_mass_step(x, v, a, dt_s)
        if not stopped:
            for j in range(nf):
                sx[j] = sx[j] + dt_s * sv[j] + 0.5 * dt_s * dt_s * da[j]
                sv[j] = sv[j] + dt_s * da[j]
                sa[j] = da[j]
        elif v > 0.0:
            for j in range(nf):
                sx[j] = sx[j] - v / a * sv[j] + v * v / (2.0 * a * a) * da[j]
                sa[j] = -sv[j] / dt_s
                sv[j] = 0.0
        else:
            for j in range(nf):
                sv[j] = 0.0
                sa[j] = 0.0
        a_out[k] = a_app
        stage_out[k] = stage
        x = x_new
        v = v_new
        a_prev = a_app
        x_out[k + 1] = x
        v_out[k + 1] = v
        for j in range(nf):
            jac_s[k + 1, j] = -sx[j]
            jac_v[k + 1, j] = sv[j]
    a_out[n - 1] = a_prev
    stage_out[n - 1] = stage_out[n - 2] if n > 1 else 0


def lag_keep(actuator_lag_s: float, dt_s: float) -> float:
    """exp(−Δt/τ) of an actuator lag τ [s] at step Δt [s] (0 for τ = 0: no lag); ValueError unless τ ≥ 0."""
    tau = float(actuator_lag_s)
    if not (math.isfinite(tau) and tau >= 0.0):
        raise ValueError(f"actuator_lag_s must be finite and >= 0, got {actuator_lag_s!r}")
    return math.exp(-dt_s / tau) if tau > 0.0 else 0.0


@dataclass(frozen=True)
class FollowerRun:
    """Trajectory of the point-mass follower (position 0 at the start, leader position in the same frame).

    t_s [s], x_m [m], gap_m [m], speed_mps [m/s], acc_mps2 [m/s²] (applied over the step that starts at the
    sample), stage (which block set the command, ``STAGE_NAMES``), min_gap_m [m], collided (gap ≤ 0 at a
    sample), stage_share (share of steps per block, by name).
    """

    t_s: np.ndarray
    x_m: np.ndarray
    gap_m: np.ndarray
    speed_mps: np.ndarray
    acc_mps2: np.ndarray
    stage: np.ndarray
    min_gap_m: float
    collided: bool
    stage_share: dict = field(default_factory=dict)


def leader_position_from_gap(gap_m, v_f_mps, dt_s: float = 0.1) -> np.ndarray:
    """Leader rear position [m] in the follower's frame: the follower's odometry (trapezoidal integral of its
    speed, 0 at the first sample) plus the measured gap; a replay against it reproduces the observed gap
    exactly when it reproduces the observed speed.

    Parameters
    ----------
    gap_m : bumper-to-bumper gap [m].
    v_f_mps : follower speed [m/s].
    dt_s : sample step [s].
    """
    dt_s = _check_dt(dt_s)
    gap = np.asarray(gap_m, dtype=float)
    v_f = np.asarray(v_f_mps, dtype=float)
    if gap.ndim != 1 or gap.shape != v_f.shape:
        raise ValueError(f"gap_m and v_f_mps must be 1-D and of equal shape, got {gap.shape} and {v_f.shape}")
    x_l = gap.copy()
    x_l[1:] += np.cumsum(0.5 * (v_f[1:] + v_f[:-1]) * dt_s)
    return x_l


def _leader_kinematics(v_l: np.ndarray, x_l: np.ndarray | None, gap0_m: float | None, dt_s: float):
    n = v_l.size
    if x_l is None:
        if gap0_m is None or not np.isfinite(gap0_m):
            raise ValueError(f"gap0_m must be a finite number when x_l_m is not given, got {gap0_m!r}")
        x_l = np.empty(n)
        x_l[0] = gap0_m
        x_l[1:] = gap0_m + np.cumsum(0.5 * (v_l[1:] + v_l[:-1]) * dt_s)
    a_l = np.zeros(n)
    a_l[1:] = np.diff(v_l) / dt_s
    return x_l, a_l


def simulate_follower(
    beta,
    limits: AccLimits,
    t_s,
    v_l_mps,
    *,
    v_f0_mps: float,
    gap0_m: float | None = None,
    x_l_m=None,
    a_f0_mps2: float = 0.0,
    dt_s: float = 0.1,
    actuator_lag_s: float = 0.0,
) -> FollowerRun:
    """Run the point-mass follower in closed loop against a leader (the kinematic model of learning mode).

    Parameters
    ----------
    beta : (β0 [m], β1 [s], β2 [s], β3 [-]) at step dt_s.
    limits : profiler and tutor limits.
    t_s : sample times [s], uniform at dt_s.
    v_l_mps : leader speed at the samples [m/s].
    v_f0_mps : follower speed at t_s[0] [m/s].
    gap0_m : initial gap [m]; the leader position is then the trapezoidal integral of v_l_mps.
    x_l_m : leader rear position [m] in the follower's frame (follower front at 0 at t_s[0]); overrides
        gap0_m.
    a_f0_mps2 : follower acceleration before t_s[0] [m/s²] (jerk limit of the first step).
    dt_s : step [s].
    actuator_lag_s : time constant τ of a first-order lag between the command and the applied acceleration
        [s] (0: none, the point mass takes the command at once).
    """
    dt_s = _check_dt(dt_s)
    t = np.asarray(t_s, dtype=float)
    v_l = np.asarray(v_l_mps, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"t_s must be a 1-D array of at least 2 samples, got shape {t.shape}")
    if v_l.shape != t.shape or not np.all(np.isfinite(v_l)) or np.any(v_l < 0.0):
        raise ValueError("v_l_mps must be finite, >= 0 and shaped like t_s")
    if not np.allclose(np.diff(t), dt_s, rtol=0.0, atol=1e-6 + 1e-3 * dt_s):
        raise ValueError(f"t_s must be uniform at dt_s={dt_s}")
    if not (np.isfinite(v_f0_mps) and v_f0_mps >= 0.0):
        raise ValueError(f"v_f0_mps must be finite and >= 0, got {v_f0_mps!r}")
    if x_l_m is not None:
        x_l_m = np.asarray(x_l_m, dtype=float)
        if x_l_m.shape != t.shape or not np.all(np.isfinite(x_l_m)):
            raise ValueError("x_l_m must be finite and shaped like t_s")
    x_l, a_l = _leader_kinematics(v_l, x_l_m, gap0_m, dt_s)
    gains = gains_from_beta(beta, dt_s)
    n = t.size
    x = np.empty(n)
    v = np.empty(n)
    a = np.empty(n)
    stage = np.empty(n, dtype=np.int64)
    free = np.empty(0, dtype=np.int64)
    dummy = np.empty((n, 0))
    _simulate(
        gains,
        limits.as_array(),
        x_l,
        v_l,
        a_l,
        float(v_f0_mps),
        float(a_f0_mps2),
        dt_s,
        lag_keep(actuator_lag_s, dt_s),
        free,
        x,
        v,
        a,
        stage,
        dummy,
        dummy,
    )
    gap = x_l - x
    counts = np.bincount(stage[:-1], minlength=len(STAGE_NAMES))
    share = {name: float(c) / max(n - 1, 1) for name, c in zip(STAGE_NAMES, counts)}
    return FollowerRun(
        t_s=t,
        x_m=x,
        gap_m=gap,
        speed_mps=v,
        acc_mps2=a,
        stage=stage,
        min_gap_m=float(gap.min()),
        collided=bool(gap.min() <= 0.0),
        stage_share=share,
    )
