"""Trust of the ACC windows (issue 10, point 5): the stability analysis of the fitted law, the flags of
windows that are not physical, unstable, oscillating or not identified, the distribution-free interval of a
driver's median, and what they give on the real OpenACC run."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import binom

from app.engine import car_following as cf
from app.engine.eco_library import EcoEntry, EcoLibrary
from app.engine.synth.traffic import make_trip
from tests.engine.test_car_following import OPENACC, _openacc_follower, _synthetic_leader

DT = 0.1
LIM = cf.AccLimits()


def _linear_response(k_s, k_v, time_gap_s, v_l, dt_s=DT, gap_error0_m=0.0):
    """The sampler's linear law without profiler nor tutor, stepped exactly as ``law`` says (one constant
    acceleration per step, the leader's too): follower speeds and the gap error δs = s − (s0 + T·v_L) behind
    leaders of speeds ``v_l`` (n samples, or n × m for m leaders at once)."""
    v_l = np.asarray(v_l, dtype=float)
    v = np.empty_like(v_l)
    err = np.empty_like(v_l)
    v[0] = v_l[0]
    gap = gap_error0_m + time_gap_s * v_l[0]  # s0 = 0: it does not enter the dynamics
    err[0] = gap_error0_m
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(v_l.shape[0] - 1):
            a = k_s * (gap - time_gap_s * v[k]) + k_v * (v_l[k] - v[k])
            a_l = (v_l[k + 1] - v_l[k]) / dt_s
            gap = gap + (v_l[k] - v[k]) * dt_s + 0.5 * (a_l - a) * dt_s**2
            v[k + 1] = v[k] + a * dt_s
            err[k + 1] = gap - time_gap_s * v_l[k + 1]
    return v, err


# --- (c) the criteria against simulated physics ---------------------------------------------------------


def test_stability_numbers_of_a_known_law():
    st = cf.law_stability(cf.beta_from_physical(1.5, 3.0, 0.1, 0.6))
    assert st.gap_gain_per_s2 == pytest.approx(0.1) and st.speed_gain_per_s == pytest.approx(0.6)
    assert st.damping_per_s == pytest.approx(0.75)
    assert st.damping_ratio == pytest.approx(0.75 / (2 * np.sqrt(0.1)))
    assert sorted(p.real for p in st.poles_per_s) == pytest.approx(sorted(np.roots([1, 0.75, 0.1]).real))
    assert st.string_margin == pytest.approx(0.1 * 1.5**2 + 2 * 0.6 * 1.5 - 2)
    assert st.stable and st.string_stable and not st.oscillating
    assert cf.law_flag(st) is None
    with pytest.raises(ValueError, match="beta"):
        cf.law_stability([1.0, 0.1, np.nan, 0.0])
    with pytest.raises(ValueError, match="dt_s"):
        cf.law_stability(cf.DEFAULT_HUMAN_BETA, dt_s=0.0)


@pytest.mark.parametrize(
    ("k_s", "k_v", "time_gap_s"),
    [
        (0.1, 0.6, 1.5),
        (0.5, 0.05, 0.4),
        (1.0, 0.05, 0.1),
        (0.02, 0.0, 1.2),
        (0.3, 0.02, -0.05),
        (4.0, 19.0, 0.5),
    ],
)
def test_discrete_poles_decide_whether_the_gap_error_dies_out(k_s, k_v, time_gap_s):
    """A gap error released behind a leader at constant speed decays iff ``stable`` (the discrete poles), at
    the rate of the step matrix's spectral radius; (0.3, 0.02, −0.05) is stable in continuous time (k_v + k_s·T
    > 0) but not as the sampler runs it (k_v + k_s·T < k_s·Δt/2)."""
    beta = cf.beta_from_gains([0.0, k_v, -k_v - k_s * time_gap_s, k_s])
    st = cf.law_stability(beta)
    _, err = _linear_response(k_s, k_v, time_gap_s, np.full(2000, 20.0), gap_error0_m=5.0)
    early, late = np.abs(err[800:1000]).max(), np.abs(err[1800:2000]).max()
    if st.stable:
        assert late < 5.0 * 0.5
    else:
        assert not late < 5.0  # grows (or overflows to inf)
    if np.isfinite(late) and late > 1e-250:
        radius = max(abs(p) for p in st.poles_discrete)
        assert (late / early) ** (1 / 1000) == pytest.approx(radius, rel=2e-3)


@pytest.mark.parametrize("zeta", [0.1, 0.2, 0.26, 0.34, 0.5, 1.0])
def test_oscillating_laws_overshoot_the_equilibrium(zeta):
    """ζ < 0.3 ⟺ a gap error released from rest swings through the equilibrium by more than 37 %: the
    simulated overshoot of the 10 Hz law is the continuous formula's (to the discretisation, ~1 %)."""
    k_s, time_gap_s = 0.05, 1.2
    k_v = 2 * zeta * np.sqrt(k_s) - k_s * time_gap_s
    beta = cf.beta_from_gains([0.0, k_v, -k_v - k_s * time_gap_s, k_s])
    st = cf.law_stability(beta)
    assert st.damping_ratio == pytest.approx(zeta)
    _, err = _linear_response(k_s, k_v, time_gap_s, np.full(6000, 20.0), gap_error0_m=4.0)
    overshoot = max(-err.min(), 0.0) / 4.0
    expected = np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2)) if zeta < 1 else 0.0
    assert overshoot == pytest.approx(expected, abs=0.015)
    assert st.oscillating == (overshoot > np.exp(-np.pi * 0.3 / np.sqrt(1 - 0.3**2)))  # 37.2 %
    assert (cf.law_flag(st) or "").startswith("oscillating law") == st.oscillating


@pytest.mark.parametrize(
    ("k_s", "k_v", "time_gap_s"),
    [(0.1, 0.6, 1.5), (0.1, 0.4, 1.2), (0.3, 0.2, 0.8), (0.05, 0.8, 2.0), (0.2, 0.3, 1.0), (0.08, 0.5, 1.8)],
)
def test_string_unstable_laws_amplify_a_leader_sinusoid(k_s, k_v, time_gap_s):
    """k_s·T² + 2k_v·T − 2 < 0 ⟺ some leader frequency reaches the follower amplified: the steady-state speed
    amplitude behind a sinusoidal leader, maximised over frequencies, exceeds the leader's."""
    beta = cf.beta_from_gains([0.0, k_v, -k_v - k_s * time_gap_s, k_s])
    st = cf.law_stability(beta)
    assert st.stable
    t = np.arange(6000) * DT
    omegas = np.geomspace(0.05, 2.0, 24)
    v, _ = _linear_response(k_s, k_v, time_gap_s, 20.0 + 0.5 * np.sin(np.outer(t, omegas)))
    tail = v[-2500:] - 20.0  # two periods of the slowest leader, after the transient
    peak = float(((tail.max(axis=0) - tail.min(axis=0)) / 2 / 0.5).max())
    assert st.string_stable == (peak <= 1.0 + 2e-3), (st.string_margin, peak)


# --- (b) flags with the right reason --------------------------------------------------------------------


def test_flags_of_constructed_laws():
    negative_t = cf.beta_from_gains([0.05, 0.6, -0.6 + 0.1 * 0.02, 0.1])  # T = −0.02 s
    assert cf.law_flag(cf.law_stability(negative_t)) == "not physical: implied time gap -0.02 s ≤ 0"
    negative_s0 = cf.beta_from_gains([0.1, 0.6, -0.6 - 0.1 * 1.5, 0.1])  # s0 = −1 m
    assert cf.law_flag(cf.law_stability(negative_s0)) == "not physical: implied stand-still gap -1.00 m < 0"
    unstable = cf.beta_from_gains([-0.3, -0.2, 0.05, 0.1])  # T = 1.5 s, s0 = 3 m, k_v + k_s·T = −0.05 1/s
    assert cf.law_flag(cf.law_stability(unstable)).startswith("unstable law: a pole of the step-0.1 s law")
    too_fast = cf.beta_from_physical(1.0, 2.0, 2.0, 25.0)  # k_v + k_s·T = 27 > 2/Δt: unstable at 10 Hz only
    st = cf.law_stability(too_fast)
    assert all(p.real < 0 for p in st.poles_per_s) and not st.stable
    assert cf.law_flag(st).startswith("unstable law")
    oscillating = cf.beta_from_physical(0.5, 3.0, 0.5, 0.0)  # ζ = 0.25/(2√0.5) = 0.18
    assert cf.law_flag(cf.law_stability(oscillating)) == "oscillating law: damping ratio 0.18 < 0.3"
    string_unstable = cf.beta_from_physical(1.0, 3.0, 0.2, 0.3)  # margin 0.2 + 0.6 − 2 < 0: reported only
    st = cf.law_stability(string_unstable)
    assert not st.string_stable and cf.law_flag(st) is None


def _window_of(beta, seed):
    rng = np.random.default_rng(seed)
    v_l = _synthetic_leader(600, rng)
    t = np.arange(600) * DT
    t_gap, s0 = cf.implied_equilibrium(beta)
    run = cf.simulate_follower(
        beta, LIM, t, v_l, v_f0_mps=v_l[0], gap0_m=max(s0 + t_gap * v_l[0], 8.0), dt_s=DT
    )
    return t, run.gap_m + rng.normal(0, 0.1, 600), v_l, run.speed_mps + rng.normal(0, 0.03, 600)


def test_fits_of_data_from_an_untrusted_law_are_flagged():
    """Data made by an oscillating driver, and by one who hardly reacts to the gap, fit to flagged windows;
    the comfortable driver's to a trusted one."""
    osc = cf.calibrate_window(*_window_of(cf.beta_from_physical(0.5, 3.0, 0.5, 0.0), seed=3))  # ζ = 0.18
    assert osc.refused is None and osc.converged
    assert osc.stability.damping_ratio == pytest.approx(0.5 * 0.5 / (2 * np.sqrt(0.5)), abs=0.05)
    assert osc.flag is not None and osc.flag.startswith("oscillating law")
    lazy = cf.calibrate_window(*_window_of(cf.beta_from_physical(1.5, 3.0, 0.0005, 0.5), seed=4))
    assert lazy.refused is None and lazy.flag is not None and lazy.flag.startswith("not identified: ")
    good = cf.calibrate_window(*_window_of(cf.beta_from_physical(1.4, 3.0, 0.15, 0.5), seed=5))
    assert good.flag is None and good.stability.stable
    assert good.time_gap_sd_s < 0.2 and good.to_dict()["flag"] is None
    assert good.to_dict()["stability"]["damping_ratio"] == pytest.approx(good.stability.damping_ratio)


# --- (a) synthetic trips of app/engine/synth: known β, accepted windows -------------------------------------


def test_synthetic_trip_windows_are_accepted_and_recover_the_truth():
    beta = cf.beta_from_physical(1.6, 3.0, 0.12, 0.5)
    trace, truth = make_trip("rural", 240.0, beta=beta, rng=np.random.default_rng(7), limits=LIM)
    v_f = trace["speed_mps"].to_numpy()
    cals = cf.calibrate_trace(
        trace.index.to_numpy(),
        trace["leader_gap_m"].to_numpy(),
        v_f + trace["leader_rel_speed_mps"].to_numpy(),
        v_f,
    )
    fitted = [c for c in cals if c.refused is None]
    assert len(fitted) >= 3
    assert all(c.flag is None for c in fitted), [c.flag for c in fitted]
    spread = cf.parameter_spread([c.time_gap_s for c in fitted])
    assert spread.median == pytest.approx(truth.time_gap_s, abs=0.15)


# --- the distribution-free interval ----------------------------------------------------------------------


def test_median_interval_covers_at_its_stated_rate():
    """Order-statistics interval: its exact binomial coverage, checked by simulation on a skewed law (the
    interval of one sample picks the order statistics j and n + 1 − j; 20 000 samples are then checked)."""
    rng = np.random.default_rng(0)
    for n in (6, 11, 30):
        sample = np.sort(rng.lognormal(0.3, 0.6, n))
        spread = cf.parameter_spread(sample)
        assert spread.coverage >= 0.95 and spread.ci_low <= spread.median <= spread.ci_high
        j = int(np.flatnonzero(sample == spread.ci_low)[0])
        assert spread.ci_high == sample[n - 1 - j]
        draws = np.sort(rng.lognormal(0.3, 0.6, (20000, n)), axis=1)
        hits = (draws[:, j] <= np.exp(0.3)) & (np.exp(0.3) <= draws[:, n - 1 - j])
        assert hits.mean() == pytest.approx(spread.coverage, abs=0.006)
    five = cf.parameter_spread([1.0, 2.0, 3.0, np.nan, 4.0, 5.0])
    assert five.n == 5 and five.median == 3.0 and five.ci_low is None  # 2·½⁵ > 5 %: no 95 % interval
    six = cf.parameter_spread([6.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    assert (six.ci_low, six.ci_high) == (1.0, 6.0) and six.coverage == pytest.approx(
        1 - 2 * binom.pmf(0, 6, 0.5)
    )
    assert cf.parameter_spread([]).median is None
    with pytest.raises(ValueError, match="level"):
        cf.parameter_spread([1.0], level=1.0)


# --- (d, engine side) the eco library refuses untrusted laws --------------------------------------------


def test_library_refuses_candidates_whose_law_is_not_trusted():
    def entry(beta):
        t_gap, s0 = cf.implied_equilibrium(beta)
        return EcoEntry(
            beta=tuple(beta),
            band=1,
            time_gap_s=t_gap,
            standstill_gap_m=s0,
            source="d1",
            ratio=0.9,
            n_minutes=1,
        )

    good = cf.beta_from_physical(1.8, 3.0, 0.1, 0.5)
    oscillating = cf.beta_from_physical(0.5, 3.0, 0.5, 0.0)  # T = 0.5 s (plausible), ζ = 0.18
    unstable = cf.beta_from_gains([-0.3, -0.2, 0.05, 0.1])  # T = 1.5 s, s0 = 3 m: plausible, unstable
    lib = EcoLibrary(fleet="f", vehicle_class="c").with_candidates([entry(oscillating), entry(unstable)])
    assert lib.entries == ()
    lib = lib.with_candidates([entry(good), entry(oscillating)])
    assert len(lib.entries) == 1 and lib.entries[0].time_gap_s == pytest.approx(1.8)


# --- (e) the real OpenACC run -----------------------------------------------------------------------------


def test_openacc_flags_and_per_follower_median_with_interval():
    """JRC OpenACC ZalaZone part 8 (commercial ACCs, one gap setting, a platoon at about 10 m/s): report the
    flagged share and each follower's median T with its interval; assert what is robust."""
    assert OPENACC.exists()
    n_fitted = n_flagged = 0
    pooled = []
    for follower in (2, 3, 4, 5):
        t, gap, v_l, v_f = _openacc_follower(follower)
        fitted = [c for c in cf.calibrate_trace(t, gap, v_l, v_f) if c.refused is None]
        accepted = [c for c in fitted if c.flag is None]
        n_fitted += len(fitted)
        n_flagged += len(fitted) - len(accepted)
        assert all(c.time_gap_s > 0.0 and c.standstill_gap_m >= 0.0 for c in accepted)
        assert all(c.stability.stable and not c.stability.oscillating for c in accepted)
        assert all(0.3 <= c.time_gap_s <= 4.0 for c in accepted)  # no 0.01 s, no 6 s
        times = [c.time_gap_s for c in accepted]
        pooled += times
        spread, at90 = cf.parameter_spread(times), cf.parameter_spread(times, level=0.9)
        string_stable = sum(c.stability.string_stable for c in accepted)
        print(
            f"follower {follower}: {len(accepted)} of {len(fitted)} fitted windows accepted "
            f"({string_stable} string stable); median T {spread.median:.2f} s, 95 % interval "
            f"{spread.ci_low} – {spread.ci_high}, 90 % interval {at90.ci_low} – {at90.ci_high}, quartiles "
            f"{spread.q25:.2f}–{spread.q75:.2f} s; flags: {[c.flag.split(':')[0] for c in fitted if c.flag]}"
        )
        if spread.n >= 3:
            assert 1.0 <= spread.median <= 2.0
    overall = cf.parameter_spread(pooled)
    print(
        f"flagged {n_flagged} of {n_fitted} fitted windows ({100 * n_flagged / n_fitted:.0f} %); all followers: "
        f"median T {overall.median:.2f} s, 95 % interval {overall.ci_low:.2f}–{overall.ci_high:.2f} s "
        f"(coverage {overall.coverage:.3f}), n = {overall.n}"
    )
    assert 0 < n_flagged < n_fitted
    assert 1.0 <= overall.ci_low <= overall.median <= overall.ci_high <= 2.0
