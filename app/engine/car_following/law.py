"""Running mode of the human-like linear ACC: limits, parameter conversions and the numba kernels (§4.1).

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

Stability of the fitted law (:func:`law_stability`, :func:`law_flag`). Without the profiler and tutor the
sampler is the linear law ``a = k_s·(s − s0 − T·v_F) + k_v·(v_L − v_F)`` with ``k_s = γ3``, ``k_v = γ1`` and
``k_v + k_s·T = −γ2``. Around the equilibrium ``s_e = s0 + T·v_L`` of a leader at constant speed, with
``δs = s − s_e`` and ``δv = v_F − v_L``: ``δṡ = −δv``, ``δv̇ = a = k_s·δs − c·δv`` with ``c = k_v + k_s·T``
[1/s], hence ``δv̈ + c·δv̇ + k_s·δv = 0``:

* continuous-time poles: the roots of ``λ² + c·λ + k_s``, in the left half plane ⟺ ``k_s > 0`` and ``c > 0``;
  natural frequency ``ω_n = √k_s`` [rad/s] and damping ratio ``ζ = c/(2√k_s)`` [-].
* the law as the sampler runs it (one constant acceleration per step Δt, exact point-mass step)::

      (δs, δv)' = A·(δs, δv),   A = [[1 − k_s·Δt²/2, −Δt + c·Δt²/2], [k_s·Δt, 1 − c·Δt]]
      tr A = 2 − c·Δt − k_s·Δt²/2,   det A = 1 − c·Δt + k_s·Δt²/2

  both eigenvalues inside the unit circle ⟺ (Jury) ``|det A| < 1``, ``1 + det A − tr A = k_s·Δt² > 0`` and
  ``1 + det A + tr A = 4 − 2c·Δt > 0``; ``det A < 1`` ⟺ ``c > k_s·Δt/2`` and ``det A > −1`` follows from the
  other two, so stable ⟺ ``k_s > 0`` and ``k_s·Δt/2 < c < 2/Δt``. This is what ``stable``
  means; it implies the continuous criterion (c > k_s·Δt/2 > 0) and tends to it as Δt → 0.
* oscillation: from a gap error with zero relative speed, ``δs(t)`` of the underdamped law swings through the
  equilibrium and overshoots it by ``exp(−π·ζ/√(1 − ζ²))`` of the initial error (the classic second-order
  overshoot: ``δs`` obeys the same ``δs̈ + c·δṡ + k_s·δs = 0`` with ``δṡ(0) = 0``). A law with
  ``ζ < ZETA_OSCILLATING = 0.3`` overshoots by more than 37 % and its oscillation decays by less than a factor
  7 per period, i.e. a follower who visibly pumps through two or more swings per disturbance. No human (nor
  commercial ACC) follows like that on purpose; a window fit that lands there has traded the gap gain against
  the speed gain on a window that does not tell them apart. The threshold is lenient on purpose (a critically
  damped ζ = 1 and a well damped ζ = 0.7 are both kept): only clearly oscillating fits are flagged. ζ is the
  continuous law's; the 10 Hz law overshoots slightly more (about +1–2 points at ω_n ≈ 0.2–0.45 rad/s).
* string stability: the leader-to-follower speed transfer function is
  ``G(s) = (k_v·s + k_s)/(s² + c·s + k_s)``. ``|G(jω)|² ≤ 1`` ⟺ ``k_s² + k_v²ω² ≤ (k_s − ω²)² + c²ω²`` ⟺
  ``ω²·(ω² + c² − k_v² − 2k_s) ≥ 0`` for all ω ⟺ ``c² − k_v² − 2k_s = k_s·(k_s·T² + 2k_v·T − 2) ≥ 0``, so with
  k_s > 0: **string stable ⟺ k_s·T² + 2·k_v·T − 2 ≥ 0** (``string_margin``). It is reported, not a reason
  to distrust a window: string instability is a property of the driver (OpenACC found most commercial ACCs
  string unstable, and so are many humans), not a failure of the fit, and excluding it would bias the
  driver's summary towards long gaps.
* physical: an equilibrium needs ``T > 0`` (a follower that would sit closer the faster it goes is no
  car-follower) and ``s0 ≥ 0`` (a negative gap at a standstill is a collision).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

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
# stability of the linear law (module docstring)

ZETA_OSCILLATING = 0.3
"""Damping ratio below which a law is "oscillating" (> 37 % overshoot, see the module docstring) [-]."""


@dataclass(frozen=True)
class LawStability:
    """Stability of the linear law behind β at its step Δt (module docstring, "Stability of the fitted law").

    gap_gain_per_s2 : k_s = γ3 [1/s²]; speed_gain_per_s : k_v = γ1 [1/s]; damping_per_s : c = k_v + k_s·T
    = −γ2 [1/s]; time_gap_s : T [s]; standstill_gap_m : s0 [m]; poles_per_s : the continuous-time poles, roots
    of λ² + c·λ + k_s [1/s]; poles_discrete : the eigenvalues of the one-step matrix A at dt_s [-];
    stable : both discrete poles inside the unit circle; damping_ratio : ζ = c/(2√k_s) [-] (NaN when
    k_s ≤ 0); oscillating : ζ < ``ZETA_OSCILLATING``; string_margin : k_s·T² + 2·k_v·T − 2 [-];
    string_stable : string_margin ≥ 0 (and stable).
    """

    gap_gain_per_s2: float
    speed_gain_per_s: float
    damping_per_s: float
    time_gap_s: float
    standstill_gap_m: float
    poles_per_s: tuple[complex, complex]
    poles_discrete: tuple[complex, complex]
    stable: bool
    damping_ratio: float
    oscillating: bool
    string_margin: float
    string_stable: bool
    dt_s: float

    def to_dict(self) -> dict:
        """JSON-ready view (poles as [re, im] pairs, NaN → None)."""

        def num(x: float) -> float | None:
            return float(x) if np.isfinite(x) else None

        return {
            "gap_gain_per_s2": num(self.gap_gain_per_s2),
            "speed_gain_per_s": num(self.speed_gain_per_s),
            "damping_per_s": num(self.damping_per_s),
            "poles_per_s": [[num(p.real), num(p.imag)] for p in self.poles_per_s],
            "poles_discrete": [[num(p.real), num(p.imag)] for p in self.poles_discrete],
            "stable": self.stable,
            "damping_ratio": num(self.damping_ratio),
            "oscillating": self.oscillating,
            "string_margin": num(self.string_margin),
            "string_stable": self.string_stable,
        }


def _quadratic_roots(b: float, c: float) -> tuple[complex, complex]:
    """The two roots of x² + b·x + c: a conjugate pair (positive imaginary part first) when b² < 4c, else the
    larger real root first (the smaller from the product c = x₁·x₂ when that avoids cancelling, b² ≫ 4c)."""
    disc = b * b - 4.0 * c
    if disc < 0.0:
        re, im = -0.5 * b, 0.5 * math.sqrt(-disc)
        return complex(re, im), complex(re, -im)
    # the root of the larger magnitude, without cancelling
    big = -0.5 * (b + math.copysign(math.sqrt(disc), b))
    small = c / big if big != 0.0 else 0.0
    return (complex(big), complex(small)) if big >= small else (complex(small), complex(big))


def law_stability(beta, dt_s: float = 0.1) -> LawStability:
    """Poles, damping ratio and string stability of the linear law of β at step dt_s (module docstring).

    Parameters
    ----------
    beta : (β0 [m], β1 [s], β2 [s], β3 [-]) identified at step dt_s.
    dt_s : model step [s].
    """
    dt_s = _check_dt(dt_s)
    gains = _gains_of(_as_vector4("beta", beta), dt_s)
    k_s, k_v, c = float(gains[3]), float(gains[1]), float(-gains[2])
    time_gap, standstill = implied_equilibrium(beta)
    # the roots of λ² + c·λ + k_s and the eigenvalues of A (z² − tr A·z + det A), closed form: numpy's roots and
    # eigvals took 0.2 ms a call, and the scoring asks for every calibrated window of a trip
    poles = _quadratic_roots(c, k_s)
    trace = 2.0 - c * dt_s - 0.5 * k_s * dt_s**2
    det = 1.0 - c * dt_s + 0.5 * k_s * dt_s**2
    poles_z = _quadratic_roots(-trace, det)
    stable = max(abs(poles_z[0]), abs(poles_z[1])) < 1.0
    zeta = c / (2.0 * math.sqrt(k_s)) if k_s > 0.0 else float("nan")
    margin = k_s * time_gap**2 + 2.0 * k_v * time_gap - 2.0 if k_s != 0.0 else float("nan")
    return LawStability(
        gap_gain_per_s2=k_s,
        speed_gain_per_s=k_v,
        damping_per_s=c,
        time_gap_s=time_gap,
        standstill_gap_m=standstill,
        poles_per_s=poles,
        poles_discrete=poles_z,
        stable=stable,
        damping_ratio=zeta,
        oscillating=bool(stable and zeta < ZETA_OSCILLATING),
        string_margin=margin,
        string_stable=bool(stable and margin >= 0.0),
        dt_s=dt_s,
    )


def law_flag(stability: LawStability) -> str | None:
    """Why the law is not to be trusted as a driver's car-following, in words, or None.

    In order: not physical (T ≤ 0 or s0 < 0), unstable (a discrete pole on or outside the unit circle),
    oscillating (ζ < ``ZETA_OSCILLATING``). String instability is not a flag (module docstring).
    """
    st = stability
    if not (st.time_gap_s > 0.0):
        return f"not physical: implied time gap {st.time_gap_s:.2f} s ≤ 0"
    if not (st.standstill_gap_m >= 0.0):
        return f"not physical: implied stand-still gap {st.standstill_gap_m:.2f} m < 0"
    if not st.stable:
        radius = max(abs(p) for p in st.poles_discrete)
        return (
            f"unstable law: a pole of the step-{st.dt_s:g} s law at |z| = {radius:.3f} ≥ 1 "
            f"(k_s = {st.gap_gain_per_s2:.3f} 1/s², k_v + k_s·T = {st.damping_per_s:.3f} 1/s)"
        )
    if st.oscillating:
        return f"oscillating law: damping ratio {st.damping_ratio:.2f} < {ZETA_OSCILLATING:g}"
    return None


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
