"""Human-like linear ACC: running mode (sampler, profiler, tutor) and learning mode (thesis ch. IV §4.1).

Model (Bifulco, Pariota et al. 2011; thesis §4.1, "Driver" and "Simulated Driver" blocks). The follower's
desired change of gap over the next step is linear in leader speed, own speed and gap::

    Δs*(t+Δt) = β0 + β1·v_L(t) + β2·v_F(t) + β3·s(t)                              (β0 [m], β1, β2 [s], β3 [-])

§4.1 describes the model, the sampler/profiler/tutor blocks and the learning phase in words only (it has no
numbered equations); the equations here follow Bifulco et al. (2011) and DESIGN.md "car_following.py".

Equilibrium (Δs* = 0, v_L = v_F = v) gives ``s = s0 + T·v`` with the stand-still gap ``s0 = −β0/β3`` [m] and
the time gap ``T = −(β1+β2)/β3`` [s]. β belongs to the step Δt it was identified at (0.1 s at 10 Hz).

Running mode, one call of :func:`acc_command` per control step:

* sampler — the acceleration that realises Δs* over one step if the leader keeps its speed::

      a* = 2·(Δt·(v_L − v_F) − Δs*)/Δt²

  Equivalently ``a* = γ0 + γ1·v_L + γ2·v_F + γ3·s`` with the *gains* ``γ = −(2/Δt²)·β + (0, 2/Δt, −2/Δt, 0)``;
  a driver with gap gain k_s [1/s²], speed gain k_v [1/s], time gap T and stand-still gap s0 has
  ``γ = (−k_s·s0, k_v, −k_v − k_s·T, k_s)`` — :func:`beta_from_physical`. The gains are O(0.1–1) while β1 ≈ Δt
  and β2 ≈ −Δt, so every fit works on γ (:class:`_Packing`); β is what is reported and stored.
* profiler — comfort limits ``a_min ≤ a ≤ a_max`` and the jerk limit ``|a − a_prev| ≤ j_max·Δt``, so the
  applied profile is continuous and piecewise linear.
* tutor — overrides the profile (down to the emergency braking ``−b_safe``, jerk ignored) to stay safe:
  time-to-collision floor: when closing with ``s/(v_F − v_L) < TTC_min``, brake at least at
  ``min(a_L, 0) − (v_F − v_L)²/(2(s − s_min))``; and a Gipps (1981)-type safe speed: the speed ``w`` at the
  end of the step must let the follower stop behind a leader that brakes now at its physical limit b_L::

      (v_F + w)·Δt/2 + w·τ + w²/(2b̃) ≤ s + v_L²/(2b_L) − s_min,      b̃ = min(b_safe, b_L),

  i.e. ``w_safe = b̃·(−c + sqrt(c² + 2(S − v_F·Δt/2)/b̃))`` with ``c = Δt/2 + τ`` and ``S`` the right-hand
  side, and ``a ≤ (w_safe − v_F)/Δt``.

Safety guarantee (point-mass follower, exact constant-acceleration steps with a stop at v = 0, as in
:func:`simulate_follower`). Let ``L = x_L + v_L²/(2b_L)`` be the leader's stopping point and
``F = x_F + v_F²/(2b̃)`` the follower's. If the leader's deceleration never exceeds b_L, L never decreases
(dL/dt = v_L(1 + a_L/b_L) ≥ 0). Within a step of constant acceleration a ≥ −b_safe, F is monotone, and braking
at −b_safe does not increase it; the tutor only allows steps whose end state satisfies F + w·τ ≤ L(start) −
s_min, and otherwise brakes at −b_safe. Hence if ``D = L − F − s_min ≥ 0`` holds once, it holds at every
instant after. With b̃ ≤ b_L, D ≥ 0 gives ``s ≥ s_min`` whenever the follower is not slower than the leader,
so the gap can never shrink below s_min (it can only shrink while v_F > v_L): **no collision, and s ≥ s_min,
for any leader that brakes no harder than b_L, from any initial state with D ≥ 0.** An initial state with D <
0 (e.g. a cut-in closer than physics allows) gets full braking at b_safe, which is the best any controller can
do. The TTC floor and the comfort profile only ever lower the command further, so they do not weaken the
guarantee. A measured leader whose noisy speed shows decelerations beyond b_L is outside the guarantee; the
tests replay the OpenACC leaders directly.

Free flow (no leader): :func:`cruise_command` = ``(v_set − v_F)/τ_cruise`` through the same profiler.

Learning mode (thesis §4.1: "finding the regression parameters that minimize the distance between the observed
vehicle kinematics and the kinematics reproduced by the model", one minute = 600 samples at 10 Hz):
:func:`calibrate_window` runs the closed loop (sampler → profiler → tutor → point mass) from the window's
first observed state against the observed leader (leader position = follower odometry + gap) and least-squares
the simulated gap and speed against the observed ones::

    min_γ  Σ_k ((s_sim,k − s_k)/σ_s)² + ((v_sim,k − v_F,k)/σ_v)² + ((s0(γ) − s̄0)/σ_s0)² + ((T(γ) − T̄)/σ_T)²

over the samples k = r, 2r, ... (r = ``residual_stride``, default 5: the replay runs at 10 Hz and is compared
at 2 Hz), with Levenberg–Marquardt (MINPACK lmder through scipy ``leastsq``) and an exact Jacobian from forward
sensitivity equations carried through the loop. The gap gain is optimised as log k_s (a fitted driver always
closes an opening gap, so T is defined). The two weak priors (s0 ≈ 3 ± 2 m, T ≈ 1.5 ± 1 s) only decide what
the data cannot: at an almost constant speed ``s ≈ s0 + T·v`` is one equation in two unknowns. Only genuine
car-following samples are used (leader present and closer than a bound, own speed above a bound, contiguous),
and windows without excitation (relative speed or speed hardly varying) are refused with the reason. One-step
least squares on Δs alone is ill-conditioned at 10 Hz (Δs is almost exactly Δt·(v_L − v_F), DESIGN.md); its
well-conditioned acceleration form — regress the observed acceleration on (1, v_L, v_F, s) in γ — gives a
start value and the recursive live estimator :class:`RecursiveAccEstimator`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numba import njit
from scipy.optimize import leastsq

__all__ = [
    "DEFAULT_HUMAN_BETA",
    "L_A_MAX",
    "L_A_MIN",
    "L_B_LEAD",
    "L_B_SAFE",
    "L_CRUISE_TAU",
    "L_JERK_MAX",
    "L_REACTION",
    "L_S_MIN",
    "L_TTC_MIN",
    "STAGE_ACC_LIMIT",
    "STAGE_EMERGENCY",
    "STAGE_JERK_LIMIT",
    "STAGE_NAMES",
    "STAGE_SAFE_SPEED",
    "STAGE_SAMPLER",
    "STAGE_TTC",
    "AccCalibration",
    "AccLimits",
    "FollowerRun",
    "RecursiveAccEstimator",
    "acc_command",
    "beta_from_gains",
    "beta_from_physical",
    "calibrate_trace",
    "calibrate_window",
    "cruise_command",
    "gains_from_beta",
    "implied_equilibrium",
    "leader_position_from_gap",
    "simulate_follower",
]

# Layout of ``AccLimits.as_array()`` (numba-passable float64 vector).
L_A_MIN = 0
L_A_MAX = 1
L_JERK_MAX = 2
L_S_MIN = 3
L_TTC_MIN = 4
L_B_SAFE = 5
L_REACTION = 6
L_B_LEAD = 7
L_CRUISE_TAU = 8
_N_LIMITS = 9

# Which stage set the final command (returned per step by the simulator).
STAGE_SAMPLER = 0
STAGE_ACC_LIMIT = 1
STAGE_JERK_LIMIT = 2
STAGE_TTC = 3
STAGE_SAFE_SPEED = 4
STAGE_EMERGENCY = 5
STAGE_NAMES = ("sampler", "acceleration limit", "jerk limit", "TTC floor", "safe speed", "emergency braking")


@dataclass(frozen=True)
class AccLimits:
    """Profiler and tutor limits; the defaults are a comfortable human driver on a dry road.

    Parameters
    ----------
    a_min_mps2 : comfortable deceleration limit of the profile [m/s²], negative.
    a_max_mps2 : comfortable acceleration limit of the profile [m/s²], positive.
    jerk_max_mps3 : jerk limit of the profile [m/s³].
    s_min_m : gap the tutor keeps to a leader that stops [m].
    ttc_min_s : time-to-collision floor [s].
    b_safe_mps2 : the follower's emergency braking, used only by the tutor [m/s²], positive.
    reaction_s : extra reaction margin of the safe speed, beyond the control step [s].
    b_lead_mps2 : the hardest braking assumed of any leader [m/s²], positive; the no-collision guarantee holds
        for every leader that never brakes harder.
    cruise_tau_s : time constant of the free-flow speed controller [s].
    """

    a_min_mps2: float = -3.5
    a_max_mps2: float = 2.5
    jerk_max_mps3: float = 5.0
    s_min_m: float = 1.0
    ttc_min_s: float = 1.5
    b_safe_mps2: float = 8.0
    reaction_s: float = 0.3
    b_lead_mps2: float = 8.0
    cruise_tau_s: float = 4.0

    def __post_init__(self) -> None:
        checks = (
            ("a_min_mps2", self.a_min_mps2 < 0.0, "< 0"),
            ("a_max_mps2", self.a_max_mps2 > 0.0, "> 0"),
            ("jerk_max_mps3", self.jerk_max_mps3 > 0.0, "> 0"),
            ("s_min_m", self.s_min_m >= 0.0, ">= 0"),
            ("ttc_min_s", self.ttc_min_s >= 0.0, ">= 0"),
            ("b_safe_mps2", self.b_safe_mps2 >= -self.a_min_mps2, ">= -a_min_mps2"),
            ("reaction_s", self.reaction_s >= 0.0, ">= 0"),
            ("b_lead_mps2", self.b_lead_mps2 > 0.0, "> 0"),
            ("cruise_tau_s", self.cruise_tau_s > 0.0, "> 0"),
        )
        for name, ok, rule in checks:
            value = getattr(self, name)
            if not (np.isfinite(value) and ok):
                raise ValueError(f"{name} must be finite and {rule}, got {value!r}")

    def as_array(self) -> np.ndarray:
        """The limits as the float64 vector the numba kernels take (indices ``L_*``)."""
        out = np.empty(_N_LIMITS)
        out[L_A_MIN] = self.a_min_mps2
        out[L_A_MAX] = self.a_max_mps2
        out[L_JERK_MAX] = self.jerk_max_mps3
        out[L_S_MIN] = self.s_min_m
        out[L_TTC_MIN] = self.ttc_min_s
        out[L_B_SAFE] = self.b_safe_mps2
        out[L_REACTION] = self.reaction_s
        out[L_B_LEAD] = self.b_lead_mps2
        out[L_CRUISE_TAU] = self.cruise_tau_s
        return out


# ------------------------------------------------------------------------------------------------------------
# parameter conversions


def _check_dt(dt_s: float) -> float:
    dt_s = float(dt_s)
    if not (np.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be finite and > 0, got {dt_s!r}")
    return dt_s


def _as_vector4(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (4,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 4 finite numbers, got {value!r}")
    return arr


def gains_from_beta(beta, dt_s: float = 0.1) -> np.ndarray:
    """Gains γ of ``a* = γ0 + γ1·v_L + γ2·v_F + γ3·s`` from β.

    Parameters
    ----------
    beta : (β0 [m], β1 [s], β2 [s], β3 [-]).
    dt_s : model step [s].

    Returns
    -------
    (γ0 [m/s²], γ1 [1/s], γ2 [1/s], γ3 [1/s²]).
    """
    return _gains_of(_as_vector4("beta", beta), _check_dt(dt_s))


def beta_from_gains(gains, dt_s: float = 0.1) -> np.ndarray:
    """Inverse of :func:`gains_from_beta`.

    Parameters
    ----------
    gains : (γ0 [m/s²], γ1 [1/s], γ2 [1/s], γ3 [1/s²]).
    dt_s : model step [s].
    """
    dt_s = _check_dt(dt_s)
    gains = _as_vector4("gains", gains)
    return -0.5 * dt_s**2 * (gains - np.array([0.0, 2.0 / dt_s, -2.0 / dt_s, 0.0]))


def beta_from_physical(
    time_gap_s: float,
    standstill_gap_m: float,
    gap_gain_per_s2: float = 0.1,
    speed_gain_per_s: float = 0.6,
    dt_s: float = 0.1,
) -> np.ndarray:
    """β of the driver ``a* = k_s·(s − s0 − T·v_F) + k_v·(v_L − v_F)``.

    Parameters
    ----------
    time_gap_s : T [s].
    standstill_gap_m : s0 [m].
    gap_gain_per_s2 : k_s [1/s²], > 0.
    speed_gain_per_s : k_v [1/s], >= 0.
    dt_s : model step [s].
    """
    for name, value in (
        ("time_gap_s", time_gap_s),
        ("standstill_gap_m", standstill_gap_m),
        ("speed_gain_per_s", speed_gain_per_s),
    ):
        if not (np.isfinite(value) and value >= 0.0):
            raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    if not (np.isfinite(gap_gain_per_s2) and gap_gain_per_s2 > 0.0):
        raise ValueError(f"gap_gain_per_s2 must be finite and > 0, got {gap_gain_per_s2!r}")
    k_s, k_v = float(gap_gain_per_s2), float(speed_gain_per_s)
    gains = np.array([-k_s * standstill_gap_m, k_v, -k_v - k_s * time_gap_s, k_s])
    return beta_from_gains(gains, dt_s)


def implied_equilibrium(beta) -> tuple[float, float]:
    """(time gap T = −(β1+β2)/β3 [s], stand-still gap s0 = −β0/β3 [m]); NaN when β3 = 0.

    Parameters
    ----------
    beta : (β0 [m], β1 [s], β2 [s], β3 [-]).
    """
    beta = _as_vector4("beta", beta)
    if beta[3] == 0.0:
        return float("nan"), float("nan")
    return float(-(beta[1] + beta[2]) / beta[3]), float(-beta[0] / beta[3])


# ------------------------------------------------------------------------------------------------------------
# running mode kernels


@njit(cache=True)
def _acc_core(gains, lim, s_m, v_l_mps, v_f_mps, a_l_mps2, a_prev_mps2, dt_s):
    """Sampler → profiler → tutor on the gains γ.

    Returns (a [m/s²], stage, ∂a/∂s, ∂a/∂v_F, ∂a/∂a_prev, sampler_active) where sampler_active = 1.0 when the
    command is the sampler's (∂a/∂γ = (1, v_L, v_F, s)), else 0.0 (∂a/∂γ = 0).
    """
    # sampler
    a = gains[0] + gains[1] * v_l_mps + gains[2] * v_f_mps + gains[3] * s_m
    stage = 0
    da_ds = gains[3]
    da_dv = gains[2]
    da_dap = 0.0
    lin = 1.0
    # profiler: comfort acceleration limits, then jerk
    if a < lim[L_A_MIN]:
        a = lim[L_A_MIN]
        stage = 1
        da_ds = 0.0
        da_dv = 0.0
        lin = 0.0
    elif a > lim[L_A_MAX]:
        a = lim[L_A_MAX]
        stage = 1
        da_ds = 0.0
        da_dv = 0.0
        lin = 0.0
    dj = lim[L_JERK_MAX] * dt_s
    if a > a_prev_mps2 + dj:
        a = a_prev_mps2 + dj
        stage = 2
        da_ds = 0.0
        da_dv = 0.0
        da_dap = 1.0
        lin = 0.0
    elif a < a_prev_mps2 - dj:
        a = a_prev_mps2 - dj
        stage = 2
        da_ds = 0.0
        da_dv = 0.0
        da_dap = 1.0
        lin = 0.0
    # tutor: time-to-collision floor
    s_min = lim[L_S_MIN]
    b_safe = lim[L_B_SAFE]
    closing = v_f_mps - v_l_mps
    if closing > 0.0 and s_m < lim[L_TTC_MIN] * closing:
        room = s_m - s_min
        if room > 1e-6:
            a_ttc = min(a_l_mps2, 0.0) - closing * closing / (2.0 * room)
            if a_ttc < a:
                a = a_ttc
                stage = 3
                da_ds = closing * closing / (2.0 * room * room)
                da_dv = -closing / room
                da_dap = 0.0
                lin = 0.0
        elif -b_safe < a:
            a = -b_safe
            stage = 5
            da_ds = 0.0
            da_dv = 0.0
            da_dap = 0.0
            lin = 0.0
    # tutor: Gipps-type safe speed against a leader braking at b_lead from now
    b_lead = lim[L_B_LEAD]
    b_f = min(b_safe, b_lead)
    c = 0.5 * dt_s + lim[L_REACTION]
    room = s_m + v_l_mps * v_l_mps / (2.0 * b_lead) - s_min
    rad = c * c + 2.0 * (room - 0.5 * v_f_mps * dt_s) / b_f
    if rad >= c * c:
        root = np.sqrt(rad)
        w = b_f * (root - c)
        a_safe = (w - v_f_mps) / dt_s
        if a_safe < a:
            a = a_safe
            stage = 4
            da_ds = 1.0 / (dt_s * root)
            da_dv = (-0.5 * dt_s / root - 1.0) / dt_s
            da_dap = 0.0
            lin = 0.0
    elif room > 1e-9 and v_f_mps > 0.0:
        # the follower can only stop within this step: brake so that it stops within `room`
        a_safe = -v_f_mps * v_f_mps / (2.0 * room)
        if a_safe < a:
            a = a_safe
            stage = 4
            da_ds = v_f_mps * v_f_mps / (2.0 * room * room)
            da_dv = -v_f_mps / room
            da_dap = 0.0
            lin = 0.0
    elif -b_safe < a:
        a = -b_safe
        stage = 5
        da_ds = 0.0
        da_dv = 0.0
        da_dap = 0.0
        lin = 0.0
    if a < -b_safe:
        a = -b_safe
        stage = 5
        da_ds = 0.0
        da_dv = 0.0
        da_dap = 0.0
        lin = 0.0
    return a, stage, da_ds, da_dv, da_dap, lin


@njit(cache=True)
def _gains_of(beta, dt_s):
    """γ = −(2/Δt²)·β + (0, 2/Δt, −2/Δt, 0) (module docstring); also behind :func:`gains_from_beta`."""
    g = np.empty(4)
    k = -2.0 / (dt_s * dt_s)
    g[0] = k * beta[0]
    g[1] = k * beta[1] + 2.0 / dt_s
    g[2] = k * beta[2] - 2.0 / dt_s
    g[3] = k * beta[3]
    return g


@njit(cache=True)
def acc_command(beta, limits_arr, s_m, v_l_mps, v_f_mps, a_l_mps2, a_prev_mps2, dt_s):
    """Commanded acceleration [m/s²] of the human-like ACC for one control step.

    Parameters
    ----------
    beta : (β0 [m], β1 [s], β2 [s], β3 [-]) identified at step dt_s.
    limits_arr : ``AccLimits.as_array()``.
    s_m : bumper-to-bumper gap to the leader [m].
    v_l_mps : leader speed [m/s].
    v_f_mps : own speed [m/s].
    a_l_mps2 : leader acceleration [m/s²] (used by the TTC floor).
    a_prev_mps2 : acceleration applied in the previous step [m/s²] (jerk limit).
    dt_s : control step [s].
    """
    gains = _gains_of(beta, dt_s)
    return _acc_core(gains, limits_arr, s_m, v_l_mps, v_f_mps, a_l_mps2, a_prev_mps2, dt_s)[0]


@njit(cache=True)
def cruise_command(v_set_mps, limits_arr, v_f_mps, a_prev_mps2, dt_s):
    """Free-flow command [m/s²]: ``(v_set − v_F)/τ_cruise`` through the comfort and jerk limits.

    Parameters
    ----------
    v_set_mps : target speed [m/s].
    limits_arr : ``AccLimits.as_array()``.
    v_f_mps : own speed [m/s].
    a_prev_mps2 : acceleration applied in the previous step [m/s²].
    dt_s : control step [s].
    """
    a = (v_set_mps - v_f_mps) / limits_arr[L_CRUISE_TAU]
    a = min(max(a, limits_arr[L_A_MIN]), limits_arr[L_A_MAX])
    dj = limits_arr[L_JERK_MAX] * dt_s
    return min(max(a, a_prev_mps2 - dj), a_prev_mps2 + dj)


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
    gains, lim, x_l, v_l, a_l, v_f0, a_f0, dt_s, free, x_out, v_out, a_out, stage_out, jac_s, jac_v
):
    """Closed loop against a given leader; fills the outputs and, for the `free` gain indices, the
    sensitivities ∂gap/∂γ and ∂v_F/∂γ (forward sensitivity equations, exact for the piecewise-smooth loop)."""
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


@njit(cache=True)
def _unpack(x, fixed, free, scale, log3):
    """Full gain vector γ from the optimiser vector (see :class:`_Packing`)."""
    gains = fixed.copy()
    nf = free.shape[0]
    for j in range(nf):
        y = x[j]
        if log3 and j == nf - 1:
            y = np.exp(min(y, 50.0))
        gains[free[j]] = y * scale[j]
    return gains


@njit(cache=True)
def _objective(
    x,
    fixed,
    free,
    scale,
    log3,
    lim,
    x_l,
    v_l,
    a_l,
    v_f0,
    a_f0,
    dt_s,
    gap,
    v_f,
    w_s,
    w_v,
    priors,
    stride,
    x_sim,
    v_sim,
    a_sim,
    stage,
    jac_s,
    jac_v,
    res_out,
    jac_out,
):
    """Learning-mode residuals and their Jacobian with respect to the optimiser vector x.

    Rows 0..m−1: w_s·(s_sim − s) and rows m..2m−1: w_v·(v_sim − v_F) at the samples stride, 2·stride, ...
    (m = (n−1)//stride); then one row per active prior, ``priors = (on, mean, sd) for s0, then for T``.
    """
    gains = _unpack(x, fixed, free, scale, log3)
    _simulate(gains, lim, x_l, v_l, a_l, v_f0, a_f0, dt_s, free, x_sim, v_sim, a_sim, stage, jac_s, jac_v)
    n = x_l.shape[0]
    m = (n - 1) // stride
    nf = free.shape[0]
    chain = np.empty(nf)
    for j in range(nf):
        chain[j] = gains[3] if (log3 and j == nf - 1) else scale[j]
    for i in range(m):
        k = (i + 1) * stride
        res_out[i] = w_s * (x_l[k] - x_sim[k] - gap[k])
        res_out[m + i] = w_v * (v_sim[k] - v_f[k])
        for j in range(nf):
            jac_out[i, j] = w_s * jac_s[k, j] * chain[j]
            jac_out[m + i, j] = w_v * jac_v[k, j] * chain[j]
    k_s = gains[3] if abs(gains[3]) > 1e-12 else 1e-12
    row = 2 * m
    grad = np.empty(4)
    for p in range(2):
        if priors[3 * p] == 0.0:
            continue
        if p == 0:  # s0 = −γ0/γ3
            value = -gains[0] / k_s
            grad[0] = -1.0 / k_s
            grad[1] = 0.0
            grad[2] = 0.0
            grad[3] = gains[0] / (k_s * k_s)
        else:  # T = −(γ1+γ2)/γ3
            value = -(gains[1] + gains[2]) / k_s
            grad[0] = 0.0
            grad[1] = -1.0 / k_s
            grad[2] = -1.0 / k_s
            grad[3] = (gains[1] + gains[2]) / (k_s * k_s)
        sd = priors[3 * p + 2]
        res_out[row] = (value - priors[3 * p + 1]) / sd
        for j in range(nf):
            jac_out[row, j] = grad[free[j]] * chain[j] / sd
        row += 1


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


# ------------------------------------------------------------------------------------------------------------
# learning mode

_DEFAULT_LIMITS = AccLimits()


def _human_beta(dt_s: float) -> np.ndarray:
    return beta_from_physical(1.5, 3.0, gap_gain_per_s2=0.1, speed_gain_per_s=0.6, dt_s=dt_s)


DEFAULT_HUMAN_BETA = _human_beta(0.1)
"""Start value: a comfortable human driver at 10 Hz (T = 1.5 s, s0 = 3 m, k_s = 0.1 1/s², k_v = 0.6 1/s)."""

# typical magnitudes of the gains γ (optimiser scaling) and the plausible ranges used for warnings
_GAIN_SCALE = np.array([0.3, 0.5, 0.5, 0.1])
_PLAUSIBLE_TIME_GAP_S = (0.3, 4.0)
_PLAUSIBLE_STANDSTILL_M = (0.0, 20.0)


class _Packing:
    """Converts between the optimiser vector and the full gain vector γ.

    Free gains are scaled by their typical magnitude (``_GAIN_SCALE``); the gap gain γ3 = k_s, when free, is
    optimised as log(γ3/scale) so a fitted driver always closes a gap that opens (k_s > 0, a stable
    equilibrium and a defined time gap). Fixed gains keep their start value.
    """

    def __init__(self, free, fixed_gains: np.ndarray):
        mask = np.asarray(free, dtype=bool)
        if mask.shape != (4,) or not mask.any():
            raise ValueError(f"free must be 4 booleans with at least one True, got {free!r}")
        self.mask = mask
        self.index = np.flatnonzero(mask).astype(np.int64)
        self.fixed = np.array(fixed_gains, dtype=float)
        self.scale = _GAIN_SCALE[mask]
        self.log3 = bool(mask[3])
        if self.log3 and not self.fixed[3] > 0.0:
            raise ValueError(f"the start gap gain γ3 must be > 0 when β3 is free, got {self.fixed[3]!r}")

    def pack(self, gains: np.ndarray) -> np.ndarray:
        x = np.asarray(gains, dtype=float)[self.mask] / self.scale
        if self.log3:
            x[-1] = math.log(x[-1])
        return x

    def unpack(self, x: np.ndarray) -> np.ndarray:
        return _unpack(np.asarray(x, dtype=float), self.fixed, self.index, self.scale, self.log3)


@dataclass(frozen=True)
class AccCalibration:
    """Learning-mode result for one window.

    beta (β0 [m], β1 [s], β2 [s], β3 [-]) at step dt_s and gains γ (see module docstring); time_gap_s [s] and
    standstill_gap_m [m] are the implied equilibrium; rmse_gap_m [m] and rmse_speed_mps [m/s] compare the
    closed-loop replay with the observation; n = samples used; refused = reason when the window was not fitted
    (then the numbers are NaN); limited_share = share of replay steps where the profiler limits or the tutor
    set the command; converged, message, nit (Jacobian evaluations) from the optimiser; warnings in plain
    words.
    """

    t_start_s: float
    t_end_s: float
    beta: np.ndarray
    gains: np.ndarray
    time_gap_s: float
    standstill_gap_m: float
    rmse_gap_m: float
    rmse_speed_mps: float
    n: int
    refused: str | None
    converged: bool
    message: str
    nit: int
    warnings: tuple[str, ...] = ()
    dt_s: float = 0.1
    limited_share: float = float("nan")

    def to_dict(self) -> dict:
        """JSON-ready view (NaN → None)."""

        def num(x: float) -> float | None:
            return None if not math.isfinite(x) else float(x)

        return {
            "t_start_s": num(self.t_start_s),
            "t_end_s": num(self.t_end_s),
            "beta": None if self.refused else [float(b) for b in self.beta],
            "time_gap_s": num(self.time_gap_s),
            "standstill_gap_m": num(self.standstill_gap_m),
            "rmse_m": num(self.rmse_gap_m),
            "rmse_speed_mps": num(self.rmse_speed_mps),
            "n": int(self.n),
            "refused": self.refused,
            "converged": bool(self.converged),
            "message": self.message,
            "nit": int(self.nit),
            "warnings": list(self.warnings),
        }


def _refused(t0: float, t1: float, n: int, reason: str, dt_s: float) -> AccCalibration:
    nan4 = np.full(4, np.nan)
    return AccCalibration(
        t_start_s=t0,
        t_end_s=t1,
        beta=nan4,
        gains=nan4.copy(),
        time_gap_s=float("nan"),
        standstill_gap_m=float("nan"),
        rmse_gap_m=float("nan"),
        rmse_speed_mps=float("nan"),
        n=n,
        refused=reason,
        converged=False,
        message="refused: " + reason,
        nit=0,
        dt_s=dt_s,
    )


def _longest_run(ok: np.ndarray) -> tuple[int, int]:
    """[start, stop) of the longest run of True."""
    if not ok.any():
        return 0, 0
    edges = np.diff(np.concatenate(([0], ok.astype(np.int8), [0])))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)
    k = int(np.argmax(stops - starts))
    return int(starts[k]), int(stops[k])


def _acceleration_form_ls(gap, v_l, v_f, dt_s, packing: _Packing) -> np.ndarray | None:
    """One-step least squares in acceleration form: (v_F[k+1] − v_F[k])/Δt = γ·(1, v_L, v_F, s)[k]."""
    a_obs = np.diff(v_f) / dt_s
    phi = np.empty((gap.size - 1, 4))
    phi[:, 0] = 1.0
    phi[:, 1] = v_l[:-1]
    phi[:, 2] = v_f[:-1]
    phi[:, 3] = gap[:-1]
    y = a_obs - phi[:, ~packing.mask] @ packing.fixed[~packing.mask]
    cols = phi[:, packing.mask] / packing.scale
    gram = cols.T @ cols
    sv = np.linalg.svd(gram, compute_uv=False)
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = sv[0] / sv[-1]  # the 2-norm condition number, as np.linalg.cond (0/0 → NaN → rejected)
    if not cond <= 1e12:
        return None
    gains = packing.fixed.copy()
    gains[packing.mask] = np.linalg.solve(gram, cols.T @ y) / packing.scale
    return gains


def _plausible(gains: np.ndarray) -> bool:
    if not (gains[3] > 0.0):
        return False
    t_gap = -(gains[1] + gains[2]) / gains[3]
    s0 = -gains[0] / gains[3]
    return (
        _PLAUSIBLE_TIME_GAP_S[0] <= t_gap <= _PLAUSIBLE_TIME_GAP_S[1]
        and _PLAUSIBLE_STANDSTILL_M[0] <= s0 <= _PLAUSIBLE_STANDSTILL_M[1]
    )


def calibrate_window(
    t_s,
    gap_m,
    v_l_mps,
    v_f_mps,
    *,
    dt_s: float = 0.1,
    limits: AccLimits | None = None,
    free=(True, True, True, True),
    beta_start=None,
    beta_warm=None,
    max_gap_m: float = 120.0,
    min_speed_mps: float = 2.0,
    min_valid_s: float = 30.0,
    min_rel_speed_std_mps: float = 0.15,
    min_speed_std_mps: float = 0.1,
    sigma_gap_m: float = 1.0,
    sigma_speed_mps: float = 0.5,
    standstill_prior_m: tuple[float, float] | None = (3.0, 2.0),
    time_gap_prior_s: tuple[float, float] | None = (1.5, 1.0),
    residual_stride: int = 5,
    ftol: float = 1e-3,
    xtol: float = 1e-3,
    max_nfev: int = 100,
) -> AccCalibration:
    """Learning mode on one window: fit β so the closed-loop replay reproduces the observed gap and speed.

    The longest contiguous run of genuine car-following samples (all finite, 0 < gap < max_gap_m,
    v_F > min_speed_mps, uniform time step) is used; the follower starts at its first observed state and is
    driven by the model against the observed leader (leader position = follower odometry + gap, so the
    observed gap is reproduced exactly by a perfect model). Residuals ``(s_sim − s)/σ_s`` and
    ``(v_sim − v_F)/σ_v`` are minimised by Levenberg–Marquardt on the gains with forward-sensitivity Jacobians
    (plus a weak prior on the stand-still gap, see ``standstill_prior_m``); the start is the better of the
    acceleration-form one-step least squares (when physically plausible) and ``beta_start``.

    Parameters
    ----------
    t_s : sample times [s].
    gap_m : bumper-to-bumper gap to the leader [m] (NaN where no leader).
    v_l_mps : leader speed [m/s].
    v_f_mps : own speed [m/s].
    dt_s : sample step and model step [s].
    limits : profiler/tutor limits of the replay (default ``AccLimits()``).
    free : which of β0..β3 are fitted; the others stay at ``beta_start``.
    beta_start : start (and fixed) β [m, s, s, -]; default the driver of ``DEFAULT_HUMAN_BETA`` at dt_s; it must
        imply a positive gap gain k_s when β3 is free.
    beta_warm : optional further start candidate β [m, s, s, -] (e.g. the previous window's fit).
    max_gap_m : gap above which the leader does not count as followed [m].
    min_speed_mps : own speed below which samples are not used [m/s].
    min_valid_s : minimum contiguous car-following duration [s].
    min_rel_speed_std_mps : minimum standard deviation of v_L − v_F [m/s].
    min_speed_std_mps : minimum standard deviation of v_F [m/s].
    sigma_gap_m : gap residual scale [m].
    sigma_speed_mps : speed residual scale [m/s].
    standstill_prior_m : (mean [m], standard deviation [m]) of a weak Gaussian prior on the stand-still gap,
        added as one pseudo-residual; with ``time_gap_prior_s`` it decides the split between s0 and T only
        when the window's speed hardly varies (then s ≈ s0 + T·v is one equation in two unknowns) or the
        driver hardly reacts to the gap (k_s → 0 leaves T undefined); None to drop it.
    time_gap_prior_s : (mean [s], standard deviation [s]) of the weak prior on the time gap; None to drop it.
    residual_stride : compare gap and speed every this many samples (the replay itself runs at every sample);
        the replayed trajectories are smooth, so 2 Hz residuals carry almost all of the information at a fifth
        of the optimiser's cost [-].
    ftol, xtol : relative tolerances of the optimiser on the cost and on the (scaled) parameters [-].
    max_nfev : optimiser budget [-].
    """
    setup = _fit_setup(
        dt_s=dt_s,
        limits=limits,
        free=free,
        beta_start=beta_start,
        max_gap_m=max_gap_m,
        min_speed_mps=min_speed_mps,
        min_valid_s=min_valid_s,
        min_rel_speed_std_mps=min_rel_speed_std_mps,
        min_speed_std_mps=min_speed_std_mps,
        sigma_gap_m=sigma_gap_m,
        sigma_speed_mps=sigma_speed_mps,
        standstill_prior_m=standstill_prior_m,
        time_gap_prior_s=time_gap_prior_s,
        residual_stride=residual_stride,
        ftol=ftol,
        xtol=xtol,
        max_nfev=max_nfev,
    )
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"t_s must be 1-D, got shape {t.shape}")
    arrs = []
    for name, value in (("gap_m", gap_m), ("v_l_mps", v_l_mps), ("v_f_mps", v_f_mps)):
        arr = np.asarray(value, dtype=float)
        if arr.shape != t.shape:
            raise ValueError(f"{name} must be shaped like t_s {t.shape}, got {arr.shape}")
        arrs.append(arr)
    return _calibrate_clean(setup, t, *arrs, beta_warm)


class _FitSetup(NamedTuple):
    """The validated options of :func:`calibrate_window`, shared by all windows fitted with them."""

    dt_s: float
    lim: np.ndarray
    packing: _Packing
    max_gap_m: float
    min_speed_mps: float
    min_valid_s: float
    min_rel_speed_std_mps: float
    min_speed_std_mps: float
    w_s: float
    w_v: float
    priors: np.ndarray
    residual_stride: int
    ftol: float
    xtol: float
    max_nfev: int


def _fit_setup(
    *,
    dt_s: float = 0.1,
    limits: AccLimits | None = None,
    free=(True, True, True, True),
    beta_start=None,
    max_gap_m: float = 120.0,
    min_speed_mps: float = 2.0,
    min_valid_s: float = 30.0,
    min_rel_speed_std_mps: float = 0.15,
    min_speed_std_mps: float = 0.1,
    sigma_gap_m: float = 1.0,
    sigma_speed_mps: float = 0.5,
    standstill_prior_m: tuple[float, float] | None = (3.0, 2.0),
    time_gap_prior_s: tuple[float, float] | None = (1.5, 1.0),
    residual_stride: int = 5,
    ftol: float = 1e-3,
    xtol: float = 1e-3,
    max_nfev: int = 100,
) -> _FitSetup:
    """Check the options of :func:`calibrate_window` (same names, units and defaults) once."""
    dt_s = _check_dt(dt_s)
    for name, value in (
        ("max_gap_m", max_gap_m),
        ("min_valid_s", min_valid_s),
        ("sigma_gap_m", sigma_gap_m),
        ("sigma_speed_mps", sigma_speed_mps),
        ("ftol", ftol),
        ("xtol", xtol),
    ):
        if not (np.isfinite(value) and value > 0.0):
            raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    for name, value in (
        ("min_speed_mps", min_speed_mps),
        ("min_rel_speed_std_mps", min_rel_speed_std_mps),
        ("min_speed_std_mps", min_speed_std_mps),
    ):
        if not (np.isfinite(value) and value >= 0.0):
            raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    if int(max_nfev) < 1:
        raise ValueError(f"max_nfev must be >= 1, got {max_nfev!r}")
    limits = _DEFAULT_LIMITS if limits is None else limits
    start = _human_beta(dt_s) if beta_start is None else _as_vector4("beta_start", beta_start)
    priors = np.zeros(6)
    for p, (name, prior) in enumerate(
        (("standstill_prior_m", standstill_prior_m), ("time_gap_prior_s", time_gap_prior_s))
    ):
        if prior is not None:
            mean, sd = (float(v) for v in prior)
            if not (np.isfinite(mean) and np.isfinite(sd) and sd > 0.0):
                raise ValueError(f"{name} must be (finite mean, sd > 0), got {prior!r}")
            priors[3 * p : 3 * p + 3] = (1.0, mean, sd)
    return _FitSetup(
        dt_s=dt_s,
        lim=limits.as_array(),
        packing=_Packing(free, gains_from_beta(start, dt_s)),
        max_gap_m=max_gap_m,
        min_speed_mps=min_speed_mps,
        min_valid_s=min_valid_s,
        min_rel_speed_std_mps=min_rel_speed_std_mps,
        min_speed_std_mps=min_speed_std_mps,
        w_s=1.0 / sigma_gap_m,
        w_v=1.0 / sigma_speed_mps,
        priors=priors,
        residual_stride=residual_stride,
        ftol=ftol,
        xtol=xtol,
        max_nfev=max_nfev,
    )


def _calibrate_clean(
    setup: _FitSetup, t: np.ndarray, gap: np.ndarray, v_l: np.ndarray, v_f: np.ndarray, beta_warm=None
) -> AccCalibration:
    """:func:`calibrate_window` on float 1-D arrays of equal shape with options checked by :func:`_fit_setup`."""
    dt_s, max_gap_m, min_speed_mps = setup.dt_s, setup.max_gap_m, setup.min_speed_mps
    min_valid_s = setup.min_valid_s
    min_rel_speed_std_mps, min_speed_std_mps = setup.min_rel_speed_std_mps, setup.min_speed_std_mps
    residual_stride = setup.residual_stride
    if t.size == 0:
        return _refused(float("nan"), float("nan"), 0, "empty window", dt_s)
    t0, t1 = float(t[0]), float(t[-1])
    n_all = t.size

    with np.errstate(invalid="ignore"):
        ok = (
            np.isfinite(t)
            & np.isfinite(gap)
            & np.isfinite(v_l)
            & np.isfinite(v_f)
            & (gap > 0.0)
            & (gap < max_gap_m)
            & (v_f > min_speed_mps)
            & (v_l >= 0.0)
        )
    # a time step other than dt_s breaks contiguity
    step_ok = np.abs(np.diff(t) - dt_s) <= 1e-6 + 1e-3 * dt_s
    ok_pairs = np.zeros(t.size, dtype=bool)
    ok_pairs[:-1] = ok[:-1] & ok[1:] & step_ok
    i0, i1 = _longest_run(ok_pairs)
    i1 = i1 + 1 if i1 > i0 else i0  # pairs [i0, i1) cover samples [i0, i1]
    n = i1 - i0
    need = math.ceil(min_valid_s / dt_s - 1e-9)
    if n < need:
        return _refused(
            t0,
            t1,
            n,
            f"too few contiguous car-following samples: {n} ({n * dt_s:.1f} s) < "
            f"{need} ({min_valid_s:g} s; leader within {max_gap_m:g} m, own speed > {min_speed_mps:g} m/s)",
            dt_s,
        )
    t, gap, v_l, v_f = t[i0:i1], gap[i0:i1], v_l[i0:i1], v_f[i0:i1]
    rel_std = float(np.std(v_l - v_f))
    speed_std = float(np.std(v_f))
    if rel_std < min_rel_speed_std_mps:
        return _refused(
            t0,
            t1,
            n,
            f"too little excitation: std of relative speed {rel_std:.3f} m/s < {min_rel_speed_std_mps:g} m/s",
            dt_s,
        )
    if speed_std < min_speed_std_mps:
        return _refused(
            t0,
            t1,
            n,
            f"too little excitation: std of own speed {speed_std:.3f} m/s < {min_speed_std_mps:g} m/s",
            dt_s,
        )

    packing, lim = setup.packing, setup.lim
    x_l, a_l = _leader_kinematics(v_l, leader_position_from_gap(gap, v_f, dt_s), None, dt_s)
    a_f0 = float((v_f[1] - v_f[0]) / dt_s)
    x_sim = np.empty(n)
    v_sim = np.empty(n)
    a_sim = np.empty(n)
    stage = np.empty(n, dtype=np.int64)
    nf = packing.index.size
    jac_s = np.empty((n, nf))
    jac_v = np.empty((n, nf))
    v_f0 = float(v_f[0])
    last_x = np.full(nf, np.nan)
    stride = int(residual_stride)
    if stride < 1 or stride > (n - 1) // 4:
        raise ValueError(
            f"residual_stride must be an integer in [1, {(n - 1) // 4}], got {residual_stride!r}"
        )
    # the same total weight against the priors
    w_s, w_v = setup.w_s * math.sqrt(stride), setup.w_v * math.sqrt(stride)
    m = 2 * ((n - 1) // stride)
    priors = setup.priors
    n_rows = m + int(priors[0] + priors[3])
    res_buf = np.zeros(n_rows)
    jac_buf = np.zeros((n_rows, nf), order="F")  # MINPACK's layout: no copy per iteration
    fixed, index, scale, log3 = packing.fixed, packing.index, packing.scale, packing.log3

    def run(x: np.ndarray) -> np.ndarray:
        _objective(
            x,
            fixed,
            index,
            scale,
            log3,
            lim,
            x_l,
            v_l,
            a_l,
            v_f0,
            a_f0,
            dt_s,
            gap,
            v_f,
            w_s,
            w_v,
            priors,
            stride,
            x_sim,
            v_sim,
            a_sim,
            stage,
            jac_s,
            jac_v,
            res_buf,
            jac_buf,
        )
        last_x[:] = x
        return res_buf.copy()

    def fun(x: np.ndarray) -> np.ndarray:
        # MINPACK asks again for points it has just had (x0 after the start-value comparison, the
        # solution after a rejected trial step): the replay is deterministic, so reuse it
        if last_x.tobytes() == x.tobytes():
            return res_buf.copy()
        return run(x)

    def jac(x: np.ndarray) -> np.ndarray:
        if last_x.tobytes() != x.tobytes():
            run(x)
        return jac_buf.copy(order="F")

    candidates = [packing.pack(packing.fixed)]
    ls_gains = _acceleration_form_ls(gap, v_l, v_f, dt_s, packing)
    if ls_gains is not None and _plausible(ls_gains):
        candidates.append(packing.pack(ls_gains))
    if beta_warm is not None:
        warm = packing.fixed.copy()
        warm[packing.mask] = gains_from_beta(beta_warm, dt_s)[packing.mask]
        if _plausible(warm):
            candidates.append(packing.pack(warm))
    costs = [float(np.sum(run(c) ** 2)) for c in candidates]
    x0 = candidates[int(np.argmin(costs))]

    # MINPACK lmder directly: the same call, arguments and defaults as least_squares(method="lm", x_scale="jac",
    # gtol=1e-8) makes (identical iterates), without its per-evaluation wrappers
    x_opt, _, info, mesg, ier = leastsq(
        fun,
        x0,
        Dfun=jac,
        full_output=True,
        ftol=setup.ftol,
        xtol=setup.xtol,
        gtol=1e-8,
        maxfev=setup.max_nfev,
    )
    converged = ier in (1, 2, 3, 4)
    mesg = " ".join(str(mesg).split())  # MINPACK's message on one line
    fun(x_opt)
    gains = packing.unpack(x_opt)
    beta = beta_from_gains(gains, dt_s)
    time_gap, standstill = implied_equilibrium(beta)
    rmse_gap = float(np.sqrt(np.mean((x_l - x_sim - gap) ** 2)))
    rmse_speed = float(np.sqrt(np.mean((v_sim - v_f) ** 2)))
    limited = float(np.mean(stage[:-1] != STAGE_SAMPLER))
    notes = []
    if not converged:
        notes.append(f"optimiser did not converge: {mesg}")
    if not (_PLAUSIBLE_TIME_GAP_S[0] <= time_gap <= _PLAUSIBLE_TIME_GAP_S[1]):
        notes.append(f"implied time gap {time_gap:.2f} s outside the plausible {_PLAUSIBLE_TIME_GAP_S} s")
    if not (_PLAUSIBLE_STANDSTILL_M[0] <= standstill <= _PLAUSIBLE_STANDSTILL_M[1]):
        notes.append(
            f"implied stand-still gap {standstill:.2f} m outside the plausible {_PLAUSIBLE_STANDSTILL_M} m"
        )
    if limited > 0.2:
        counts = np.bincount(stage[:-1], minlength=len(STAGE_NAMES))[1:]
        top = STAGE_NAMES[1 + int(np.argmax(counts))]
        notes.append(
            f"profiler limits or tutor set the replay's command in {100 * limited:.0f}% of steps "
            f"(mostly {top})"
        )
    if n < n_all:
        notes.append(f"used the longest contiguous car-following stretch: {n} of {n_all} samples")
    return AccCalibration(
        t_start_s=t0,
        t_end_s=t1,
        beta=beta,
        gains=gains,
        time_gap_s=time_gap,
        standstill_gap_m=standstill,
        rmse_gap_m=rmse_gap,
        rmse_speed_mps=rmse_speed,
        n=n,
        refused=None,
        converged=converged,
        message=mesg,
        nit=int(info.get("njev", 0)),
        warnings=tuple(notes),
        dt_s=dt_s,
        limited_share=limited,
    )


def calibrate_trace(
    t_s,
    gap_m,
    v_l_mps,
    v_f_mps,
    *,
    window_s: float = 60.0,
    step_s: float | None = None,
    dt_s: float | None = None,
    **options,
) -> list[AccCalibration]:
    """Learning mode over a whole trace: :func:`calibrate_window` on windows [t0 + k·step, t0 + k·step +
    window).

    Parameters
    ----------
    t_s : sample times [s], increasing.
    gap_m : gap to the leader [m] (NaN without leader).
    v_l_mps : leader speed [m/s].
    v_f_mps : own speed [m/s].
    window_s : window length [s] (thesis: one minute = 600 samples at 10 Hz).
    step_s : window step [s]; default = window_s (one calibration per minute).
    dt_s : sample step [s]; default the median step of t_s.
    options : passed to :func:`calibrate_window`; each window also tries the previous converged window's β as
        a start.
    """
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"t_s must be a 1-D array of at least 2 samples, got shape {t.shape}")
    if not np.all(np.diff(t) > 0.0):
        raise ValueError("t_s must be strictly increasing")
    if not (np.isfinite(window_s) and window_s > 0.0):
        raise ValueError(f"window_s must be finite and > 0, got {window_s!r}")
    step_s = window_s if step_s is None else step_s
    if not (np.isfinite(step_s) and step_s > 0.0):
        raise ValueError(f"step_s must be finite and > 0, got {step_s!r}")
    dt_s = float(np.median(np.diff(t))) if dt_s is None else _check_dt(dt_s)
    gap = np.asarray(gap_m, dtype=float)
    v_l = np.asarray(v_l_mps, dtype=float)
    v_f = np.asarray(v_f_mps, dtype=float)
    for name, arr in (("gap_m", gap), ("v_l_mps", v_l), ("v_f_mps", v_f)):
        if arr.shape != t.shape:
            raise ValueError(f"{name} must be shaped like t_s {t.shape}, got {arr.shape}")
    out: list[AccCalibration] = []
    warm = None
    half = 0.5 * dt_s
    n_windows = math.floor((t[-1] - t[0] + half) / step_s) + 1
    for k in range(n_windows):
        start = t[0] + k * step_s
        lo = int(np.searchsorted(t, start - half))
        hi = int(np.searchsorted(t, start + window_s - half))
        if hi - lo < 1:
            continue
        cal = calibrate_window(
            t[lo:hi], gap[lo:hi], v_l[lo:hi], v_f[lo:hi], dt_s=dt_s, beta_warm=warm, **options
        )
        if cal.refused is None and cal.converged:
            warm = cal.beta
        out.append(cal)
    return out


class RecursiveAccEstimator:
    """Live (sample-by-sample) estimate of β: recursive least squares with exponential forgetting.

    The regression is the acceleration form of the one-step model,
    ``(v_F(t+Δt) − v_F(t))/Δt = γ·(1, v_L, v_F, s)(t)``, i.e. one-step least squares on a kinematically
    consistent Δs (double-differencing the radar gap instead is hopeless at 10 Hz). It costs O(1) per sample
    and is the live estimate of learning mode (for a display, or as a start value: its batch form over the
    window is one of :func:`calibrate_window`'s start candidates). Limitation: it is an equation-error
    (open-loop) estimator — it ignores the profiler and tutor (samples where they acted bias it), is biased by
    noise in the regressors and by the noise of differentiated speed, and its time gap wanders when the
    traffic does not excite the driver. The closed-loop window fit :func:`calibrate_window` is the estimate to
    store.

    Parameters
    ----------
    dt_s : sample step [s].
    forgetting : forgetting factor λ per sample (0 < λ ≤ 1; 0.998 ≈ a 50 s memory at 10 Hz) [-].
    beta_prior : prior β [m, s, s, -] at dt_s; default the driver of ``DEFAULT_HUMAN_BETA`` at dt_s.
    prior_weight : precision of the prior on the scaled gains (one sample at 20 m/s carries ~200) [-]; it only
        matters along directions the traffic does not excite.
    max_gap_m, min_speed_mps : samples outside (leader within max_gap_m [m], v_F > min_speed_mps [m/s]) are
        skipped and break the chain.
    """

    def __init__(
        self,
        dt_s: float = 0.1,
        *,
        forgetting: float = 0.998,
        beta_prior=None,
        prior_weight: float = 0.1,
        max_gap_m: float = 120.0,
        min_speed_mps: float = 2.0,
    ):
        self.dt_s = _check_dt(dt_s)
        if not (0.0 < forgetting <= 1.0):
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting!r}")
        if not (np.isfinite(prior_weight) and prior_weight > 0.0):
            raise ValueError(f"prior_weight must be finite and > 0, got {prior_weight!r}")
        prior = _human_beta(self.dt_s) if beta_prior is None else _as_vector4("beta_prior", beta_prior)
        self.forgetting = float(forgetting)
        self.max_gap_m = float(max_gap_m)
        self.min_speed_mps = float(min_speed_mps)
        self._theta = gains_from_beta(prior, self.dt_s) / _GAIN_SCALE  # scaled gains
        self._p = np.eye(4) / prior_weight
        self._last: tuple[float, float, float] | None = None
        self.n = 0

    def update(self, gap_m: float, v_l_mps: float, v_f_mps: float) -> None:
        """Feed the next sample (gap [m], leader speed [m/s], own speed [m/s]), one every dt_s."""
        usable = (
            math.isfinite(gap_m)
            and math.isfinite(v_l_mps)
            and math.isfinite(v_f_mps)
            and 0.0 < gap_m < self.max_gap_m
            and v_f_mps > self.min_speed_mps
        )
        if not usable:
            self._last = None
            return
        if self._last is not None:
            s0, vl0, vf0 = self._last
            phi = np.array([1.0, vl0, vf0, s0]) * _GAIN_SCALE
            y = (v_f_mps - vf0) / self.dt_s
            p_phi = self._p @ phi
            k = p_phi / (self.forgetting + phi @ p_phi)
            self._theta = self._theta + k * (y - phi @ self._theta)
            self._p = (self._p - np.outer(k, p_phi)) / self.forgetting
            self.n += 1
        self._last = (float(gap_m), float(v_l_mps), float(v_f_mps))

    def update_many(self, gap_m, v_l_mps, v_f_mps) -> None:
        """Feed consecutive samples (arrays of gap [m], leader speed [m/s], own speed [m/s])."""
        for s, vl, vf in zip(
            np.asarray(gap_m, float), np.asarray(v_l_mps, float), np.asarray(v_f_mps, float)
        ):
            self.update(float(s), float(vl), float(vf))

    @property
    def gains(self) -> np.ndarray:
        """Current gains γ (see module docstring)."""
        return self._theta * _GAIN_SCALE

    @property
    def beta(self) -> np.ndarray:
        """Current β [m, s, s, -]."""
        return beta_from_gains(self.gains, self.dt_s)

    @property
    def time_gap_s(self) -> float:
        """Implied time gap [s]."""
        return implied_equilibrium(self.beta)[0]

    @property
    def standstill_gap_m(self) -> float:
        """Implied stand-still gap [m]."""
        return implied_equilibrium(self.beta)[1]
