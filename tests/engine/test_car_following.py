"""Human-like linear ACC: running-mode kernels, the tutor's no-collision guarantee, learning-mode recovery."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.engine import car_following as cf
from app.engine.car_following.objective import _objective, _Packing
from tests.samples import SAMPLES

DT = 0.1
LIM = cf.AccLimits()
LIM_ARR = LIM.as_array()


def _d0(s, v_l, v_f, lim=LIM):
    """The tutor's invariant D = L − F − s_min (module docstring)."""
    b_f = min(lim.b_safe_mps2, lim.b_lead_mps2)
    return s + v_l**2 / (2 * lim.b_lead_mps2) - v_f**2 / (2 * b_f) - lim.s_min_m


def _min_gap_between_samples(run: cf.FollowerRun, v_l: np.ndarray) -> float:
    """Minimum gap including the inside of each step: both cars move at constant acceleration within a step,
    and a follower that stops inside a step (speed 0 at its end) braked at v²/(2·dx) and then stood still."""
    a_l = np.diff(v_l) / DT
    tau = np.linspace(0.0, DT, 21)[None, :]
    v0 = run.speed_mps[:-1, None]
    dx = np.diff(run.x_m)[:, None]
    a_f = run.acc_mps2[:-1, None].copy()
    stops = (run.speed_mps[1:, None] == 0.0) & (v0 > 0.0) & (dx > 0.0)
    a_f[stops] = -(v0[stops] ** 2) / (2.0 * dx[stops])
    moving_for = np.where(stops, v0 / np.where(stops, -a_f, 1.0), DT)
    tf = np.minimum(tau, moving_for)
    x_f = v0 * tf + 0.5 * a_f * tf**2
    x_l = v_l[:-1, None] * tau + 0.5 * a_l[:, None] * tau**2
    gap = run.gap_m[:-1, None] + x_l - x_f
    return float(min(gap.min(), run.gap_m.min()))


# --- conversions ------------------------------------------------------------------------------------------


def test_physical_parameters_round_trip_through_beta():
    beta = cf.beta_from_physical(1.4, 2.5, gap_gain_per_s2=0.12, speed_gain_per_s=0.5, dt_s=DT)
    t_gap, s0 = cf.implied_equilibrium(beta)
    assert_allclose([t_gap, s0], [1.4, 2.5], rtol=1e-12)
    gains = cf.gains_from_beta(beta, DT)
    assert_allclose(gains, [-0.12 * 2.5, 0.5, -0.5 - 0.12 * 1.4, 0.12], rtol=1e-12)
    assert_allclose(cf.beta_from_gains(gains, DT), beta, rtol=1e-12)
    # β1 ≈ Δt and β2 ≈ −Δt: the informative part is O(Δt²)
    assert abs(beta[1] - DT) < 0.01 and abs(beta[2] + DT) < 0.01


def test_sampler_realises_the_desired_gap_change_in_one_step():
    beta = cf.beta_from_physical(1.5, 3.0)
    s, v_l, v_f = 40.0, 21.0, 20.0
    a = cf.acc_command(beta, LIM_ARR, s, v_l, v_f, 0.0, 1.2, DT)  # within the jerk band of a_prev
    desired = beta[0] + beta[1] * v_l + beta[2] * v_f + beta[3] * s
    # kinematics over one step with the leader at constant speed
    realised = DT * (v_l - v_f) - 0.5 * a * DT**2
    assert_allclose(realised, desired, rtol=1e-10)
    assert_allclose(a, 0.1 * (s - 3.0 - 1.5 * v_f) + 0.6 * (v_l - v_f), rtol=1e-10)


def test_profiler_clips_acceleration_and_jerk():
    beta = cf.beta_from_physical(1.5, 3.0)
    # far behind: sampler wants 0.1*(100-3-30)+0 = 6.7 m/s² > a_max, and jerk allows only +0.5 from 0
    assert_allclose(cf.acc_command(beta, LIM_ARR, 100.0, 20.0, 20.0, 0.0, 0.0, DT), 0.5, rtol=1e-12)
    assert_allclose(
        cf.acc_command(beta, LIM_ARR, 100.0, 20.0, 20.0, 0.0, 2.3, DT), LIM.a_max_mps2, rtol=1e-12
    )
    assert_allclose(cf.cruise_command(30.0, LIM_ARR, 20.0, 0.0, DT), 0.5, rtol=1e-12)
    assert_allclose(cf.cruise_command(21.0, LIM_ARR, 20.0, 0.0, DT), 0.25, rtol=1e-12)
    assert_allclose(cf.cruise_command(0.0, LIM_ARR, 20.0, -3.4, DT), LIM.a_min_mps2, rtol=1e-12)


def test_safe_speed_binds_with_the_gipps_equality():
    beta = cf.beta_from_physical(0.3, 1.0, gap_gain_per_s2=0.3)  # a reckless driver
    s, v_l, v_f = 28.1, 25.0, 30.0  # D >= 0, but the reaction margin asks for about -5 m/s²
    a = cf.acc_command(beta, LIM_ARR, s, v_l, v_f, 0.0, 0.0, DT)
    w = v_f + a * DT
    b_f = min(LIM.b_safe_mps2, LIM.b_lead_mps2)
    room = s + v_l**2 / (2 * LIM.b_lead_mps2) - LIM.s_min_m
    assert w > 0
    assert_allclose((v_f + w) * DT / 2 + w * LIM.reaction_s + w**2 / (2 * b_f), room, rtol=1e-10)
    assert -LIM.b_safe_mps2 < a < LIM.a_min_mps2


def test_limits_validate_and_pack():
    arr = LIM.as_array()
    assert arr[cf.L_A_MIN] == LIM.a_min_mps2 and arr[cf.L_B_LEAD] == LIM.b_lead_mps2
    with pytest.raises(ValueError, match="a_min_mps2"):
        cf.AccLimits(a_min_mps2=1.0)
    with pytest.raises(ValueError, match="b_safe_mps2"):
        cf.AccLimits(b_safe_mps2=2.0)
    with pytest.raises(ValueError, match="beta"):
        cf.gains_from_beta([1.0, 2.0])


# --- tutor: no collision on adversarial leaders -----------------------------------------------------------


def _leader_from_acc(v0: float, acc: np.ndarray) -> np.ndarray:
    v = np.empty(acc.size + 1)
    v[0] = v0
    for k, a in enumerate(acc):
        v[k + 1] = max(0.0, v[k] + a * DT)
    return v


def _assert_safe(beta, v_l, gap0, v_f0, lim=LIM):
    t = np.arange(v_l.size) * DT
    run = cf.simulate_follower(beta, lim, t, v_l, v_f0_mps=v_f0, gap0_m=gap0, dt_s=DT)
    assert np.all(run.speed_mps >= 0.0)
    assert not run.collided
    if _d0(gap0, v_l[0], v_f0, lim) >= 0.0:
        assert _min_gap_between_samples(run, v_l) >= lim.s_min_m - 1e-9
    return run


AGGRESSIVE = cf.beta_from_physical(0.4, 1.0, gap_gain_per_s2=0.25, speed_gain_per_s=0.9)
HUMAN = cf.beta_from_physical(1.5, 3.0)


@pytest.mark.parametrize("beta", [HUMAN, AGGRESSIVE], ids=["human", "aggressive"])
def test_emergency_stop_of_the_leader(beta):
    acc = np.r_[np.zeros(50), np.full(50, -LIM.b_lead_mps2), np.zeros(200)]
    v_l = _leader_from_acc(30.0, acc)
    run = _assert_safe(beta, v_l, gap0=30.0 * 0.8 + 2.0, v_f0=30.0)
    assert run.speed_mps[-1] < 0.05  # stopped (at most creeping towards its stand-still gap)


def _naive_collides(beta, v_l, gap0, v_f0):
    """Sampler and profiler only, no tutor (plain Python reference)."""
    g = cf.gains_from_beta(beta, DT)
    x_l = gap0 + np.r_[0.0, np.cumsum(0.5 * (v_l[1:] + v_l[:-1]) * DT)]
    x, v, a_prev = 0.0, v_f0, 0.0
    for k in range(v_l.size - 1):
        a = g[0] + g[1] * v_l[k] + g[2] * v + g[3] * (x_l[k] - x)
        a = min(
            max(a, LIM.a_min_mps2, a_prev - LIM.jerk_max_mps3 * DT),
            LIM.a_max_mps2,
            a_prev + LIM.jerk_max_mps3 * DT,
        )
        v_new = max(0.0, v + a * DT)
        x += 0.5 * (v + v_new) * DT
        a_prev, v = (v_new - v) / DT, v_new
        if x_l[k + 1] - x <= 0.0:
            return True
    return False


def test_tutor_is_what_prevents_the_collision():
    acc = np.r_[np.zeros(50), np.full(50, -LIM.b_lead_mps2), np.zeros(200)]
    v_l = _leader_from_acc(30.0, acc)
    assert _naive_collides(AGGRESSIVE, v_l, 14.0, 30.0)
    run = _assert_safe(AGGRESSIVE, v_l, 14.0, 30.0)
    assert run.stage_share["safe speed"] + run.stage_share["emergency braking"] > 0.0


@pytest.mark.parametrize("beta", [HUMAN, AGGRESSIVE], ids=["human", "aggressive"])
def test_cut_in_with_a_short_gap_then_hard_braking(beta):
    # a car cuts in 20 m ahead, 5 m/s slower, and then brakes at the physical limit: D(0) >= 0
    acc = np.r_[np.zeros(10), np.full(30, -LIM.b_lead_mps2), np.zeros(100)]
    v_l = _leader_from_acc(20.0, acc)
    assert _d0(20.0, 20.0, 25.0) >= 0.0
    _assert_safe(beta, v_l, 20.0, 25.0)


def test_cut_in_closer_than_the_invariant_still_avoids_the_collision():
    v_l = np.full(200, 15.0)
    assert _d0(8.0, 15.0, 25.0) < 0.0
    run = _assert_safe(HUMAN, v_l, 8.0, 25.0)
    assert run.acc_mps2[0] == -LIM.b_safe_mps2
    assert run.min_gap_m > 0.0


@pytest.mark.parametrize("period_s", [10.0, 30.0])
def test_oscillating_leader(period_s):
    t = np.arange(1200) * DT
    # stop-and-go oscillation, clipped at 0, decelerating at up to 2π·12/period (≤ b_lead for period ≥ 9.5 s)
    v_l = np.clip(12.0 + 12.0 * np.sin(2 * np.pi * t / period_s), 0.0, None)
    assert np.max(-np.diff(v_l) / DT) <= LIM.b_lead_mps2  # the leader respects the physical limit
    for beta in (HUMAN, AGGRESSIVE):
        _assert_safe(beta, v_l, 20.0, 12.0)


def test_random_leaders_never_lead_to_a_collision():
    rng = np.random.default_rng(20261213)
    lim_variants = [
        LIM,
        cf.AccLimits(reaction_s=0.0, s_min_m=0.5, ttc_min_s=0.0),
        cf.AccLimits(b_safe_mps2=6.0, b_lead_mps2=9.0, jerk_max_mps3=2.0),
    ]
    for case in range(60):
        lim = lim_variants[case % len(lim_variants)]
        n_seg = 30
        seg_acc = rng.uniform(-lim.b_lead_mps2, 3.0, n_seg) * (rng.random(n_seg) < 0.7)
        seg_len = rng.integers(3, 40, n_seg)
        acc = np.repeat(seg_acc, seg_len)
        v_l = _leader_from_acc(rng.uniform(0.0, 35.0), acc)
        v_f0 = rng.uniform(0.0, 35.0)
        # an initial state the invariant admits (D >= 0), sometimes right at its edge
        b_f = min(lim.b_safe_mps2, lim.b_lead_mps2)
        s_edge = lim.s_min_m + v_f0**2 / (2 * b_f) - v_l[0] ** 2 / (2 * lim.b_lead_mps2)
        gap0 = max(s_edge, lim.s_min_m) + rng.choice([0.0, rng.uniform(0.0, 40.0)])
        beta = cf.beta_from_physical(
            rng.uniform(0.3, 2.5),
            rng.uniform(0.5, 5.0),
            gap_gain_per_s2=rng.uniform(0.02, 0.4),
            speed_gain_per_s=rng.uniform(0.0, 1.2),
        )
        _assert_safe(beta, v_l, gap0, v_f0, lim)


# --- learning mode ------------------------------------------------------------------------------------------


def _synthetic_leader(n: int, rng: np.random.Generator, v0: float = 18.0) -> np.ndarray:
    """Smooth leader: two sinusoids plus acceleration ramps to random speed steps, within comfort limits."""
    t = np.arange(n) * DT
    base = v0 + 2.5 * np.sin(2 * np.pi * t / rng.uniform(20.0, 35.0) + rng.uniform(0, 6.3))
    base += 1.2 * np.sin(2 * np.pi * t / rng.uniform(7.0, 11.0) + rng.uniform(0, 6.3))
    target = np.repeat(rng.uniform(-4.0, 4.0, n // 150 + 1), 150)[:n]
    steps = np.empty(n)
    steps[0] = target[0]
    for k in range(1, n):  # ramp towards each step at 1 m/s²
        steps[k] = steps[k - 1] + np.clip(target[k] - steps[k - 1], -DT, DT)
    return np.clip(base + steps, 1.0, None)


def _synthetic_follower(beta, n=600, seed=0, noise=True):
    rng = np.random.default_rng(seed)
    v_l = _synthetic_leader(n, rng)
    t = np.arange(n) * DT
    t_gap, s0 = cf.implied_equilibrium(beta)
    run = cf.simulate_follower(beta, LIM, t, v_l, v_f0_mps=v_l[0], gap0_m=s0 + t_gap * v_l[0] + 3.0, dt_s=DT)
    gap, v_f, v_l_obs = run.gap_m, run.speed_mps, v_l
    if noise:
        gap = gap + rng.normal(0.0, 0.2, n)
        v_f = v_f + rng.normal(0.0, 0.05, n)
        v_l_obs = v_l + rng.normal(0.0, 0.05, n)
    return t, gap, v_l_obs, v_f, run


DRIVERS = [
    (1.2, 4.0, 0.15, 0.4),
    (1.0, 2.0, 0.2, 0.8),
    (2.0, 5.0, 0.08, 0.3),
]


@pytest.mark.parametrize(
    ("free", "stride", "lag"),
    [
        ((True, True, True, True), 1, 0.0),
        ((False, True, True, True), 3, 0.0),
        ((True, True, True, False), 5, 0.0),
        ((True, True, True, True), 1, math.exp(-DT / 0.5)),  # through a 0.5 s actuator lag
    ],
)
def test_learning_jacobian_matches_finite_differences(free, stride, lag):
    """The forward-sensitivity Jacobian of the learning objective (replay residuals, log k_s, priors)."""
    beta = cf.beta_from_physical(1.2, 4.0, 0.15, 0.4)
    t, gap, v_l, v_f, run = _synthetic_follower(beta, n=300, seed=3, noise=False)
    assert run.stage_share["sampler"] == 1.0  # smooth loop: the sensitivities are exact
    x_l = gap + run.x_m
    a_l = np.r_[0.0, np.diff(v_l) / DT]
    n = t.size
    packing = _Packing(free, cf.gains_from_beta(cf.DEFAULT_HUMAN_BETA, DT))
    nf = packing.index.size
    priors = np.array([1.0, 3.0, 2.0, 1.0, 1.5, 1.0])

    rows = 2 * ((n - 1) // stride) + 2

    def objective(x):
        bufs = [
            np.empty(n),
            np.empty(n),
            np.empty(n),
            np.empty(n, dtype=np.int64),
            np.empty((n, nf)),
            np.empty((n, nf)),
            np.empty(rows),
            np.empty((rows, nf), order="F"),  # the layout calibrate_window hands MINPACK
        ]
        _objective(
            x,
            packing.fixed,
            packing.index,
            packing.scale,
            packing.log3,
            LIM_ARR,
            x_l,
            v_l,
            a_l,
            v_f[0],
            0.0,
            DT,
            lag,
            gap + 0.5,
            v_f,
            1.0,
            2.0,
            priors,
            stride,
            *bufs,
        )
        return bufs[6], bufs[7]

    x0 = packing.pack(cf.gains_from_beta(beta, DT) * np.array([1.1, 0.9, 1.05, 1.2]))
    _, jac = objective(x0)
    numeric = np.empty_like(jac)
    for j in range(nf):
        h = 1e-6
        up, down = x0.copy(), x0.copy()
        up[j] += h
        down[j] -= h
        numeric[:, j] = (objective(up)[0] - objective(down)[0]) / (2 * h)
    assert_allclose(jac, numeric, rtol=1e-5, atol=1e-6 * np.abs(numeric).max())
    assert np.all(np.abs(jac[-2:]).max(axis=1) > 0.0)  # the prior rows depend on the parameters


@pytest.mark.parametrize("truth", DRIVERS, ids=lambda d: f"T{d[0]}_s{d[1]}")
def test_calibration_recovers_the_generating_driver(truth):
    beta = cf.beta_from_physical(*truth)
    t, gap, v_l, v_f, _ = _synthetic_follower(beta, seed=int(10 * truth[0]))
    cal = cf.calibrate_window(t, gap, v_l, v_f)
    assert cal.refused is None and cal.converged, cal.message
    assert cal.n == 600
    assert abs(cal.time_gap_s - truth[0]) < 0.1
    assert abs(cal.standstill_gap_m - truth[1]) < 0.8
    assert_allclose(cal.gains[3], truth[2], rtol=0.15)  # k_s
    assert_allclose(cal.gains[1], truth[3], rtol=0.15)  # k_v
    assert_allclose(cal.beta, beta, rtol=0.0, atol=1e-4)  # β itself is O(Δt) with an O(Δt²) informative part
    assert cal.rmse_gap_m < 0.3 and cal.rmse_speed_mps < 0.1
    assert cal.warnings == ()


def test_calibration_with_a_fixed_beta0():
    truth = DRIVERS[0]
    beta = cf.beta_from_physical(*truth)
    t, gap, v_l, v_f, _ = _synthetic_follower(beta, seed=5)
    cal = cf.calibrate_window(
        t,
        gap,
        v_l,
        v_f,
        free=(False, True, True, True),
        beta_start=beta,
        standstill_prior_m=None,
        time_gap_prior_s=None,
    )
    assert cal.beta[0] == beta[0]
    assert abs(cal.time_gap_s - truth[0]) < 0.1
    with pytest.raises(ValueError, match="free"):
        cf.calibrate_window(t, gap, v_l, v_f, free=(False, False, False, False))


def test_calibrate_trace_windows_and_recovery():
    truth = DRIVERS[1]
    beta = cf.beta_from_physical(*truth)
    t, gap, v_l, v_f, _ = _synthetic_follower(beta, n=3000, seed=11)
    cals = cf.calibrate_trace(t, gap, v_l, v_f, window_s=60.0)
    assert [c.t_start_s for c in cals] == pytest.approx([0.0, 60.0, 120.0, 180.0, 240.0])
    assert all(c.n == 600 and c.refused is None for c in cals)
    assert np.median([c.time_gap_s for c in cals]) == pytest.approx(truth[0], abs=0.1)
    half = cf.calibrate_trace(t, gap, v_l, v_f, window_s=60.0, step_s=30.0)
    assert len(half) == 10 and half[1].t_start_s == pytest.approx(30.0)
    d = cals[0].to_dict()
    assert d["refused"] is None and len(d["beta"]) == 4 and d["rmse_m"] == pytest.approx(cals[0].rmse_gap_m)


def test_constant_speed_window_is_refused_with_a_reason():
    t = np.arange(600) * DT
    rng = np.random.default_rng(2)
    v = np.full(600, 20.0) + rng.normal(0, 0.02, 600)
    cal = cf.calibrate_window(t, 32.0 + rng.normal(0, 0.1, 600), np.full(600, 20.0), v)
    assert (
        cal.refused is not None and "too little excitation" in cal.refused and "relative speed" in cal.refused
    )
    assert np.isnan(cal.time_gap_s) and not cal.converged
    assert cal.to_dict()["beta"] is None


def test_windows_without_car_following_are_refused():
    beta = cf.beta_from_physical(*DRIVERS[0])
    t, gap, v_l, v_f, _ = _synthetic_follower(beta, seed=1)
    no_leader = np.where(np.arange(600) % 200 < 150, np.nan, gap)  # the leader is seen 5 s out of 20
    cal = cf.calibrate_window(t, no_leader, v_l, v_f)
    assert cal.refused is not None and "contiguous car-following" in cal.refused
    far = cf.calibrate_window(t, gap + 200.0, v_l, v_f)
    assert "contiguous car-following" in far.refused
    slow = cf.calibrate_window(t, gap, v_l * 0.05, v_f * 0.05)
    assert "contiguous car-following" in slow.refused
    # a leader lost for 6 s: the longest stretch (34 s) is used and says so
    gapped = gap.copy()
    gapped[200:260] = np.nan
    part = cf.calibrate_window(t, gapped, v_l, v_f)
    assert part.refused is None and part.n == 340 and any("longest contiguous" in w for w in part.warnings)
    with pytest.raises(ValueError, match="gap_m"):
        cf.calibrate_window(t, gap[:10], v_l, v_f)


def test_recursive_estimator_converges_and_tracks_a_new_driver():
    first = cf.beta_from_physical(1.2, 4.0, 0.15, 0.4)
    second = cf.beta_from_physical(2.0, 2.5, 0.1, 0.6)
    _, gap1, v_l1, v_f1, run1 = _synthetic_follower(first, n=3000, seed=21, noise=False)
    assert run1.stage_share["sampler"] > 0.99
    est = cf.RecursiveAccEstimator(forgetting=1.0, prior_weight=1e-6)
    est.update_many(gap1, v_l1, v_f1)
    assert est.n == 2999
    assert_allclose(est.gains, cf.gains_from_beta(first), rtol=0.02)
    assert est.time_gap_s == pytest.approx(1.2, abs=0.02)
    # forgetting: after a change of driver the estimate moves to the new one
    _, gap2, v_l2, v_f2, _ = _synthetic_follower(second, n=3000, seed=22, noise=False)
    live = cf.RecursiveAccEstimator(forgetting=0.995)
    live.update_many(gap1, v_l1, v_f1)
    live.update_many([np.nan], [np.nan], [np.nan])  # leader lost: the chain breaks, nothing is learnt
    n_before = live.n
    live.update_many(gap2, v_l2, v_f2)
    assert live.n == n_before + 2999
    assert live.time_gap_s == pytest.approx(2.0, abs=0.15)
    assert live.standstill_gap_m == pytest.approx(2.5, abs=1.0)


# --- real data: JRC OpenACC ZalaZone platoon (ACC "medium" distance setting) ------------------------------

OPENACC = SAMPLES / "openacc-zalazone/dynamic_part8.csv"


def _openacc_follower(i: int):
    from app.ingest import read_trace

    d = read_trace(OPENACC, format="openacc", options={"follower": i}).data
    v_f = d["speed_mps"].to_numpy()
    return d.index.to_numpy(), d["leader_gap_m"].to_numpy(), v_f + d["leader_rel_speed_mps"].to_numpy(), v_f


@pytest.mark.parametrize("follower", [2, 3, 4, 5])
def test_openacc_followers_calibrate_to_plausible_acc_settings(follower):
    t, gap, v_l, v_f = _openacc_follower(follower)
    cals = cf.calibrate_trace(t, gap, v_l, v_f)
    fitted = [c for c in cals if c.refused is None]
    assert len(fitted) >= 4 and len(cals) == 8  # 445 s: seven full minutes and a 24.8 s tail (refused)
    assert cals[-1].refused is not None and "contiguous" in cals[-1].refused
    median_t = float(np.median([c.time_gap_s for c in fitted]))
    median_rmse = float(np.median([c.rmse_gap_m for c in fitted]))
    print(
        f"follower {follower}: median time gap {median_t:.2f} s, "
        f"median window replay gap RMSE {median_rmse:.2f} m"
    )
    assert 1.0 <= median_t <= 2.5
    assert median_rmse < 3.0
    # the tutor never lets the simulated car collide on these inputs, whatever window's β drives it
    finite = np.isfinite(gap) & np.isfinite(v_l) & np.isfinite(v_f)
    stop = int(np.argmin(finite)) if not finite.all() else t.size
    g, vl, vf = gap[:stop], v_l[:stop], v_f[:stop]
    x_l = cf.leader_position_from_gap(g, vf, DT)
    assert_allclose(x_l[1:] - x_l[:-1], g[1:] - g[:-1] + 0.5 * (vf[1:] + vf[:-1]) * DT, rtol=1e-9, atol=1e-9)
    for beta in [c.beta for c in fitted] + [AGGRESSIVE]:
        run = cf.simulate_follower(beta, LIM, t[:stop], vl, v_f0_mps=vf[0], x_l_m=x_l)
        assert not run.collided and run.min_gap_m > LIM.s_min_m


def test_calibration_at_5_hz_recovers_the_driver():
    dt = 0.2
    truth = DRIVERS[0]
    beta = cf.beta_from_physical(*truth, dt_s=dt)
    t = np.arange(300) * dt
    v_l = 18.0 + 2.5 * np.sin(2 * np.pi * t / 23.0) + 1.2 * np.sin(2 * np.pi * t / 8.0)
    run = cf.simulate_follower(beta, LIM, t, v_l, v_f0_mps=18.0, gap0_m=30.0, dt_s=dt)
    cal = cf.calibrate_window(t, run.gap_m, v_l, run.speed_mps, dt_s=dt)
    assert cal.refused is None and cal.n == 300 and cal.dt_s == dt
    assert cal.time_gap_s == pytest.approx(truth[0], abs=0.05)
    assert cal.standstill_gap_m == pytest.approx(truth[1], abs=0.5)
    est = cf.RecursiveAccEstimator(dt_s=dt, forgetting=1.0, prior_weight=1e-6)
    est.update_many(run.gap_m, v_l, run.speed_mps)
    assert est.time_gap_s == pytest.approx(truth[0], abs=0.1)


def test_acc_command_loop_reproduces_the_simulator():
    """A caller stepping acc_command itself (as the eco-driver does) gets the simulator's trajectory."""
    acc = np.r_[np.zeros(100), np.full(40, -6.0), np.zeros(100), np.full(60, 1.5), np.zeros(300)]
    v_l = _leader_from_acc(25.0, acc)
    t = np.arange(v_l.size) * DT
    run = cf.simulate_follower(AGGRESSIVE, LIM, t, v_l, v_f0_mps=25.0, gap0_m=15.0)
    x_l = run.gap_m + run.x_m
    x, v, a_prev = 0.0, 25.0, 0.0
    for k in range(v_l.size - 1):
        a_l = (v_l[k] - v_l[k - 1]) / DT if k else 0.0
        a = cf.acc_command(AGGRESSIVE, LIM_ARR, x_l[k] - x, v_l[k], v, a_l, a_prev, DT)
        assert a == pytest.approx(run.acc_mps2[k], abs=1e-9) or run.speed_mps[k + 1] == 0.0
        if v + a * DT < 0.0:
            x, a_prev, v = x + (v * v / (-2.0 * a) if v > 0.0 else 0.0), -v / DT, 0.0
        else:
            x, a_prev, v = x + v * DT + 0.5 * a * DT * DT, a, v + a * DT
        assert x == pytest.approx(run.x_m[k + 1], abs=1e-9)
    assert set(np.unique(run.stage)) > {cf.STAGE_SAMPLER}  # the tutor or the limits acted somewhere


# ------------------------------------------------------------------------- a first-order actuator lag


def _lagged_follower(beta, tau_s: float, seed: int, n: int = 600):
    rng = np.random.default_rng(seed)
    v_l = _synthetic_leader(n, rng)
    t = np.arange(n) * DT
    t_gap, s0 = cf.implied_equilibrium(beta)
    gap0 = s0 + t_gap * v_l[0] + 3.0
    run = cf.simulate_follower(beta, LIM, t, v_l, v_f0_mps=v_l[0], gap0_m=gap0, dt_s=DT, actuator_lag_s=tau_s)
    noisy = [
        run.gap_m + rng.normal(0, 0.2, n),
        v_l + rng.normal(0, 0.05, n),
        run.speed_mps + rng.normal(0, 0.05, n),
    ]
    return t, *noisy


@pytest.mark.parametrize("tau_s", [0.0, 0.3, 0.6])
def test_the_lag_profile_recovers_a_known_actuator_lag_and_finds_none_where_there_is_none(tau_s):
    truth = (1.2, 4.0, 0.15, 0.4)
    for seed in (1, 2):
        p = cf.actuator_lag_profile(*_lagged_follower(cf.beta_from_physical(*truth), tau_s, seed))
        assert p.best.actuator_lag_s == tau_s, (seed, p.costs)
        assert p.belongs == (tau_s > 0.0), (seed, p.delta_bic)
        if tau_s > 0.0:  # measured: likelihood ratios 174-671, ΔBIC −168 to −666
            assert p.l_ratio > 50.0 and p.p_value < 1e-10
        else:
            assert p.l_ratio == 0.0 and p.p_value == 1.0
        assert abs(p.best.time_gap_s - truth[0]) < 0.1 and abs(p.best.standstill_gap_m - truth[1]) < 0.8


def test_on_openacc_the_likelihood_wants_an_actuator_lag_in_most_minutes():
    """Issue 10's question on the OpenACC platoon (followers 3 and 5): should the learning mode have a first-order
    actuator lag? The profile likelihood says yes in 13 of 14 fitted minutes (ΔBIC −3 to −449). Follower 5's
    lags are 0.2-1.0 s; follower 3's mostly the grid's largest, 2 s, with a better replay (gap RMSE 0.1-0.2 m
    against 0.3 m): a lag that long is the law's misfit, not an actuator, which is why the lag stays a research
    option (``calibrate-acc --actuator-lag``) and is not the scoring's default."""
    verdicts = {}
    for follower in (3, 5):
        t, gap, v_l, v_f = _openacc_follower(follower)
        fitted = [p for p in cf.actuator_lag_trace(t, gap, v_l, v_f) if np.isfinite(p.delta_bic)]
        verdicts[follower] = [(p.belongs, p.best.actuator_lag_s) for p in fitted]
        if follower == 3:  # the replay's gap: median RMSE 0.32 m without a lag, 0.20 m with it
            without, with_lag = (
                np.median([getattr(p, f).rmse_gap_m for p in fitted]) for f in ("no_lag", "best")
            )
            assert with_lag < 0.8 * without, (with_lag, without)
    share = np.mean([b for v in verdicts.values() for b, _ in v])
    assert share >= 0.8, verdicts
    assert 0.1 <= np.median([lag for b, lag in verdicts[5] if b]) <= 1.0, verdicts
    assert np.median([lag for b, lag in verdicts[3] if b]) >= 1.5, verdicts
