"""Learning mode of the human-like linear ACC: closed-loop trajectory fit per window (thesis §4.1).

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

The gains γ are those of the sampler, ``a* = γ0 + γ1·v_L + γ2·v_F + γ3·s`` (``law``).

Actuator lag (issue 10). The thesis's point mass takes the command at once; ``actuator_lag_s`` = τ puts a
first-order lag between them, ``a_k = e^(−Δt/τ)·a_(k−1) + (1 − e^(−Δt/τ))·a*_k``, carried through the forward
sensitivities. :func:`actuator_lag_profile` fits a window at each τ of :data:`LAG_GRID_S` and asks the profile
likelihood whether a lag belongs (ΔBIC). On the OpenACC platoon it does in 13 of 14 minutes (tests): 0.2–1.0 s
for follower 5, mostly the grid's 2 s for follower 3, a misfit of the law rather than an actuator, so scoring
keeps τ = 0 and the lag is a research option (``ecoleaf calibrate-acc --actuator-lag``).

Trust. A fitted window carries ``flag`` (None = trusted; refused = not fitted at all): the first of

1. ``not identified: the optimiser did not converge``;
2. the law's own verdict (``law.law_flag``): ``not physical`` (T ≤ 0 or s0 < 0), ``unstable law`` (a pole of the
   step-Δt law on or outside the unit circle), ``oscillating law`` (damping ratio ζ < 0.3);
3. ``not identified`` when the time-gap prior decides T: with J the weighted Jacobian of all residual rows at
   the solution (priors included), the linearised posterior covariance of the optimiser vector is (JᵀJ)⁻¹ and
   ``var(T) = ∇Tᵀ(JᵀJ)⁻¹∇T``; in a linear Gaussian fit the estimate is the precision-weighted mean of data and
   prior, and the prior's weight is ``w_T = var(T)/σ_T²``. ``w_T > MAX_PRIOR_WEIGHT = 0.5`` means the prior
   weighs more than the data (typically k_s → 0: a driver who does not react to the gap in that minute);
4. ``implausible`` when T lies outside [0.3, 4] s or s0 above 20 m (no human nor commercial ACC follows at
   0.1 s; ranges as the eco library's).

The posterior standard deviations of T and s0 and their correlation are kept (``time_gap_sd_s``,
``standstill_sd_m``, ``gap_correlation``). They use the nominal residual scales σ_s, σ_v as if the residuals
were independent; trajectory residuals are autocorrelated, so they understate the uncertainty (a lower bound).
At almost constant speed T and s0 are correlated close to −1 (the window fixes s0 + T·v̄, the weak s0 prior
splits it, and T is then known to about σ_s0/v̄); this is the rule on motorway platoons, so it is not a flag:
T stays informative, and a warning says when the stand-still gap was decided by its prior (weight > 0.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.optimize import leastsq

from app.engine.car_following.follower import _leader_kinematics, lag_keep, leader_position_from_gap
from app.engine.car_following.law import (
    STAGE_NAMES,
    STAGE_SAMPLER,
    AccLimits,
    LawStability,
    _as_vector4,
    _check_dt,
    beta_from_gains,
    beta_from_physical,
    gains_from_beta,
    implied_equilibrium,
    law_flag,
    law_stability,
)
from app.engine.car_following.objective import _objective, _Packing

_DEFAULT_LIMITS = AccLimits()


def _human_beta(dt_s: float) -> np.ndarray:
    return beta_from_physical(1.5, 3.0, gap_gain_per_s2=0.1, speed_gain_per_s=0.6, dt_s=dt_s)


DEFAULT_HUMAN_BETA = _human_beta(0.1)
"""Start value: a comfortable human driver at 10 Hz (T = 1.5 s, s0 = 3 m, k_s = 0.1 1/s², k_v = 0.6 1/s)."""

MAX_PRIOR_WEIGHT = 0.5
"""A prior whose weight var_post/σ_prior² in the estimate exceeds this decides it more than the data [-]."""

# the plausible ranges used for warnings
_PLAUSIBLE_TIME_GAP_S = (0.3, 4.0)
_PLAUSIBLE_STANDSTILL_M = (0.0, 20.0)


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
    flag: str | None = None
    stability: LawStability | None = None
    time_gap_sd_s: float = float("nan")
    standstill_sd_m: float = float("nan")
    gap_correlation: float = float("nan")
    actuator_lag_s: float = 0.0
    data_cost: float = float("nan")
    n_residuals: int = 0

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
            "flag": self.flag,
            "stability": None if self.stability is None else self.stability.to_dict(),
            "time_gap_sd_s": num(self.time_gap_sd_s),
            "standstill_sd_m": num(self.standstill_sd_m),
            "gap_correlation": num(self.gap_correlation),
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


class _Identification(NamedTuple):
    """Linearised posterior of (T, s0) at the solution (module docstring, "Trust")."""

    time_gap_sd_s: float
    standstill_sd_m: float
    correlation: float
    time_gap_prior_weight: float
    standstill_prior_weight: float


def _identification(
    jac: np.ndarray, gains: np.ndarray, packing: _Packing, priors: np.ndarray
) -> _Identification:
    """Posterior covariance (JᵀJ)⁻¹ of the optimiser vector (J = all residual rows, priors included), carried to
    (T, s0) by their gradients, and each prior's weight var_post/σ_prior² (NaN without that prior)."""
    g0, g1, g2, g3 = (float(g) for g in gains)
    time_gap, standstill = -(g1 + g2) / g3, -g0 / g3
    d_time = np.array([0.0, -1.0 / g3, -1.0 / g3, -time_gap / g3])  # ∂T/∂γ
    d_stand = np.array([-1.0 / g3, 0.0, 0.0, -standstill / g3])  # ∂s0/∂γ
    dgamma_dx = packing.scale.copy()
    if packing.log3:
        dgamma_dx[-1] = g3
    grads = np.vstack([d_time[packing.index], d_stand[packing.index]]) * dgamma_dx
    cov = np.linalg.pinv(jac.T @ jac) if jac.shape[1] else np.zeros((0, 0))
    c2 = grads @ cov @ grads.T
    sd_t, sd_s = math.sqrt(max(c2[0, 0], 0.0)), math.sqrt(max(c2[1, 1], 0.0))
    corr = float(c2[0, 1] / (sd_t * sd_s)) if sd_t > 0.0 and sd_s > 0.0 else float("nan")
    w_s = c2[1, 1] / priors[2] ** 2 if priors[0] else float("nan")
    w_t = c2[0, 0] / priors[5] ** 2 if priors[3] else float("nan")
    return _Identification(sd_t, sd_s, corr, float(w_t), float(w_s))


def _trust_flag(converged: bool, mesg: str, stability: LawStability, ident: _Identification) -> str | None:
    """Why a fitted window is not to be trusted, in words, or None (module docstring, "Trust")."""
    if not converged:
        return f"not identified: the optimiser did not converge ({mesg})"
    law = law_flag(stability)
    if law is not None:
        return law
    if ident.time_gap_prior_weight > MAX_PRIOR_WEIGHT:
        return (
            f"not identified: the time-gap prior weighs {ident.time_gap_prior_weight:.2f} > "
            f"{MAX_PRIOR_WEIGHT:g} of the estimate (the driver hardly reacts to the gap: "
            f"k_s = {stability.gap_gain_per_s2:.4f} 1/s²)"
        )
    t_lo, t_hi = _PLAUSIBLE_TIME_GAP_S
    if not (t_lo <= stability.time_gap_s <= t_hi):
        return f"implausible: implied time gap {stability.time_gap_s:.2f} s outside [{t_lo:g}, {t_hi:g}] s"
    s_lo, s_hi = _PLAUSIBLE_STANDSTILL_M
    if not (stability.standstill_gap_m <= s_hi):
        return (
            f"implausible: implied stand-still gap {stability.standstill_gap_m:.2f} m outside "
            f"[{s_lo:g}, {s_hi:g}] m"
        )
    return None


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
    actuator_lag_s: float = 0.0,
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
    actuator_lag_s : first-order lag τ [s] between the law's command and the replayed car's acceleration (0:
        none, as the thesis); :func:`actuator_lag_profile` asks the likelihood whether one belongs.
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
        actuator_lag_s=actuator_lag_s,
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
    actuator_lag_s: float = 0.0
    lag_keep: float = 0.0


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
    actuator_lag_s: float = 0.0,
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
        actuator_lag_s=float(actuator_lag_s),
        lag_keep=lag_keep(actuator_lag_s, dt_s),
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
            setup.lag_keep,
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
    jac(x_opt)
    gains = packing.unpack(x_opt)
    identification = _identification(jac_buf, gains, packing, priors)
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
    if identification.standstill_prior_weight > MAX_PRIOR_WEIGHT:
        notes.append(
            f"stand-still gap decided by its prior (weight {identification.standstill_prior_weight:.2f}): "
            "the window fixes s0 + T·v, the prior splits it"
        )
    stability = law_stability(beta, dt_s)
    flag = _trust_flag(converged, mesg, stability, identification)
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
        flag=flag,
        stability=stability,
        time_gap_sd_s=identification.time_gap_sd_s,
        standstill_sd_m=identification.standstill_sd_m,
        gap_correlation=identification.correlation,
        actuator_lag_s=setup.actuator_lag_s,
        data_cost=float(np.sum(res_buf[:m] ** 2)),
        n_residuals=m,
    )


LAG_GRID_S = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0, 1.5, 2.0)
"""Actuator lags τ [s] :func:`actuator_lag_profile` tries (a commercial ACC's actuation: a few tenths of a second)."""


@dataclass(frozen=True)
class LagProfile:
    """Whether a first-order actuator lag belongs in a window's learning-mode fit (:func:`actuator_lag_profile`).

    lags_s : the lags tried [s]; costs : the data part of the objective at each (NaN where not fitted);
    no_lag, best : the fits at τ = 0 and at the lag of least cost; l_ratio : the likelihood-ratio statistic of
    τ̂ against τ = 0; p_value : its tail probability (τ = 0 lies on the boundary: ½·χ²₁); delta_bic : BIC(τ̂) −
    BIC(0), one parameter more; belongs : delta_bic < 0.
    """

    lags_s: tuple[float, ...]
    costs: tuple[float, ...]
    no_lag: AccCalibration
    best: AccCalibration
    l_ratio: float
    p_value: float
    delta_bic: float
    belongs: bool


def actuator_lag_profile(t_s, gap_m, v_l_mps, v_f_mps, *, lags_s=LAG_GRID_S, **options) -> LagProfile:
    """The learning-mode fit of one window (:func:`calibrate_window`, ``options``) at each actuator lag of
    ``lags_s`` (0 among them), and the likelihood's verdict on the lag.

    The replay residuals (gap and speed at the residual stride, m rows, the priors left out) are taken as
    Gaussian with one free scale, so ``ℓ(τ) = −m/2·(log(2π·cost(τ)/m) + 1)`` maximised over β at each τ is the
    profile likelihood of τ: ``l_ratio = m·log(cost(0)/cost(τ̂))``, ``ΔBIC = −l_ratio + log m``. The residuals of
    a trajectory are autocorrelated even at 2 Hz, so the test is optimistic (it says "belongs" too readily);
    the lag's estimate itself is not affected.
    """
    lags = tuple(float(x) for x in lags_s)
    if 0.0 not in lags:
        raise ValueError(f"lags_s must include 0 (no lag), got {lags_s!r}")
    fits = [calibrate_window(t_s, gap_m, v_l_mps, v_f_mps, actuator_lag_s=lag, **options) for lag in lags]
    costs = tuple(
        f.data_cost if f.refused is None and f.converged and f.n_residuals > 0 else math.nan for f in fits
    )
    no_lag = fits[lags.index(0.0)]
    if not math.isfinite(costs[lags.index(0.0)]):
        return LagProfile(lags, costs, no_lag, no_lag, math.nan, math.nan, math.nan, False)
    k = int(np.nanargmin(costs))
    best, m = fits[k], no_lag.n_residuals
    l_ratio = max(m * math.log(costs[lags.index(0.0)] / costs[k]), 0.0)
    p_value = 0.5 * float(_chi2_1_sf(l_ratio)) if l_ratio > 0.0 else 1.0
    delta_bic = -l_ratio + math.log(m)
    return LagProfile(lags, costs, no_lag, best, l_ratio, p_value, delta_bic, bool(delta_bic < 0.0))


def _chi2_1_sf(x: float) -> float:
    """Tail probability of χ² with one degree of freedom."""
    return math.erfc(math.sqrt(max(x, 0.0) / 2.0))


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
    t, gap, v_l, v_f, step_s, dt_s = _trace_windows(t_s, gap_m, v_l_mps, v_f_mps, window_s, step_s, dt_s)
    out: list[AccCalibration] = []
    warm = None
    for sl in _windows(t, window_s, step_s, dt_s):
        cal = calibrate_window(t[sl], gap[sl], v_l[sl], v_f[sl], dt_s=dt_s, beta_warm=warm, **options)
        if cal.refused is None and cal.converged:
            warm = cal.beta
        out.append(cal)
    return out


def _trace_windows(t_s, gap_m, v_l_mps, v_f_mps, window_s, step_s, dt_s):
    """The checked arrays and steps of a trace split into windows (:func:`calibrate_trace`'s rules):
    (t, gap, v_l, v_f, step_s, dt_s)."""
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
    return t, gap, v_l, v_f, step_s, dt_s


def _windows(t: np.ndarray, window_s: float, step_s: float, dt_s: float):
    """The slices of ``t`` in the windows [t0 + k·step, t0 + k·step + window) that hold a sample."""
    half = 0.5 * dt_s
    n_windows = math.floor((t[-1] - t[0] + half) / step_s) + 1
    for k in range(n_windows):
        start = t[0] + k * step_s
        lo = int(np.searchsorted(t, start - half))
        hi = int(np.searchsorted(t, start + window_s - half))
        if hi > lo:
            yield slice(lo, hi)


def actuator_lag_trace(t_s, gap_m, v_l_mps, v_f_mps, *, window_s: float = 60.0, step_s: float | None = None,
                       dt_s: float | None = None, **options) -> list[LagProfile]:  # fmt: skip
    """:func:`actuator_lag_profile` of each window of :func:`calibrate_trace` (same windows and options)."""
    t, gap, v_l, v_f, step_s, dt_s = _trace_windows(t_s, gap_m, v_l_mps, v_f_mps, window_s, step_s, dt_s)
    return [
        actuator_lag_profile(t[sl], gap[sl], v_l[sl], v_f[sl], dt_s=dt_s, **options)
        for sl in _windows(t, window_s, step_s, dt_s)
    ]
