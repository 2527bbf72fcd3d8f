"""score_trip end to end: preprocessing, driver effects, calibration, eco simulation, leaves (issue 4)."""

import dataclasses
import itertools
import math

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose

from app.engine import car_following, fuel_models, lmm, signals, vehicle
from app.engine import eco_library as el
from app.engine.eco_driver import REASON_SLOW, ScoreConfig
from app.engine.pipeline import preprocess, score_trip
from app.engine.synth import panel, traffic
from app.ingest import read_trace
from tests.samples import SAMPLES

OPENACC = SAMPLES / "openacc-zalazone/dynamic_part8.csv"
PROFILE = vehicle.load_profile("diesel_mpv")
HARSH_BETA = el.eco_beta_for(0.7, 2.0, k_gap_per_s2=0.8, k_speed_per_s=0.1)
HARSH_LIMITS = car_following.AccLimits(a_min_mps2=-6.0, a_max_mps2=3.5, jerk_max_mps3=15.0)


def _single(entry):
    return el.EcoLibrary(defaults=tuple(dataclasses.replace(entry, band=i) for i in range(4)))


@pytest.mark.parametrize("road, band, seed", [("highway", 3, 1), ("rural", 2, 2), ("congested", 1, 3)])
def test_follower_driving_exactly_eco_scores_one_green(road, band, seed):
    entry = el.DEFAULT_ECO_LIBRARY.defaults[band]
    df, truth = traffic.make_trip(road, 240.0, beta=entry.beta_array(), rng=np.random.default_rng(seed))
    res = score_trip(df, PROFILE, None, eco_library=_single(entry))
    assert len(res.minutes) == 4
    # Sensor noise moves the restart state a little; an automatic-gearbox decision right at a shift line can
    # then go the other way for a few seconds (seen: a kickdown to 1st at 20 km/h, +4 % in that minute).
    for m in res.minutes:
        assert m.leaf == "green", (m.index, m.ratio)
        assert_allclose(m.ratio, 1.0, atol=0.05)
        assert m.min_eco_gap_m > 0
        assert_allclose(m.eco_distance_m, m.distance_m, rtol=0.02)
    assert res.totals["green"] == 4
    assert_allclose(res.totals["observed_l"], truth.fuel_l, rtol=0.02)
    assert_allclose(res.totals["eco_l"], truth.fuel_l, rtol=0.03)
    assert_allclose(res.totals["distance_km"], truth.x_m[-1] / 1000, rtol=0.01)


def test_harsh_follower_scores_worse_and_explains_why():
    """Short gap, stiff gains in stop-and-go waves: every minute costs more than the eco-driver's."""
    entry = el.DEFAULT_ECO_LIBRARY.defaults[1]
    df_h, _ = traffic.make_trip(
        "congested", 300.0, beta=HARSH_BETA, limits=HARSH_LIMITS, rng=np.random.default_rng(2)
    )
    df_e, _ = traffic.make_trip("congested", 300.0, beta=entry.beta_array(), rng=np.random.default_rng(2))
    harsh = score_trip(df_h, PROFILE, None, eco_library=_single(entry))
    eco = score_trip(df_e, PROFILE, None, eco_library=_single(entry))
    r_h = np.array([m.ratio for m in harsh.minutes])
    r_e = np.array([m.ratio for m in eco.minutes])
    assert np.all(r_h > 1.02) and np.all(np.abs(r_e - 1) < 0.03)
    assert r_h.mean() > r_e.mean() + 0.04
    for m in harsh.minutes:
        assert m.explanation and all(litres > 0 for _, litres in m.explanation)
        assert_allclose(sum(l for _, l in m.explanation), m.observed_l - m.eco_l, rtol=1e-9)


def test_harsh_fuel_hungry_driver_scores_yellow_or_red():
    """The same harsh following by a driver whose own fuel effects (acc and pedal slopes) are high.

    The eco-driver keeps only the driver's random intercept (DESIGN.md), so these slopes count against him.
    """
    b = np.array([0.5, 15.0, 0.1])  # +0.4, +1.6, +1.4 SD of the thesis's Table 8
    for road in ("congested", "urban"):
        df, _ = traffic.make_trip(
            road, 300.0, beta=HARSH_BETA, limits=HARSH_LIMITS, random_effects=b, rng=np.random.default_rng(2)
        )
        res = score_trip(df, PROFILE, None, random_effects=b)
        leaves = [m.leaf for m in res.minutes]
        assert all(leaf in ("yellow", "red") for leaf in leaves), leaves
        assert res.totals["green"] == 0


def test_stop_and_go_minute_is_unscored_with_reason():
    untouched, _ = traffic.make_trip("rural", 180.0, rng=np.random.default_rng(4))
    df = untouched.copy()
    t = df.index.to_numpy()
    slow = t < 60.0
    df.loc[slow, "speed_mps"] = (
        np.round(np.abs(np.sin(t[slow] / 5.0)) * 12.0) / 3.6
    )  # crawling, mean < 10 km/h
    res = score_trip(df, PROFILE, None)
    assert res.minutes[0].leaf == "unscored" and res.minutes[0].reason == REASON_SLOW
    assert math.isnan(res.minutes[0].ratio)
    # only that minute is unscored (was: "not both others unscored", "at least one unscored"): the rural
    # minutes after it are scored, and the last one, a minute away from the edit, exactly as without it
    assert [m.reason for m in res.minutes[1:]] == [None, None] and res.totals["unscored"] == 1
    assert res.minutes[2].ratio == pytest.approx(
        score_trip(untouched, PROFILE, None).minutes[2].ratio, rel=1e-9
    )


def test_candidates_only_for_minutes_below_one():
    """A frugal follower (long gap, soft gains) scored against a harsh eco entry beats it: candidates."""
    frugal = el.eco_beta_for(2.6, 3.0, k_gap_per_s2=0.05, k_speed_per_s=0.4)
    df, _ = traffic.make_trip("congested", 240.0, beta=frugal, rng=np.random.default_rng(6))
    poor_eco = el.EcoEntry(beta=tuple(HARSH_BETA), band=0, time_gap_s=0.7, standstill_gap_m=2.0)
    res = score_trip(
        df,
        PROFILE,
        None,
        eco_library=_single(poor_eco),
        driver="frugal",
        config=ScoreConfig(limits=HARSH_LIMITS),
    )
    below = [m for m in res.minutes if m.leaf != "unscored" and m.ratio < 1.0]
    assert below
    for m in res.minutes:
        assert (m.candidate is not None) == (
            m in below
            and m.calibration is not None
            and m.calibration.refused is None
            and m.calibration.converged
            and m.calibration.flag is None  # a flagged (untrusted) window makes no candidate
        )
    assert res.candidates
    for c in res.candidates:
        assert c.source == "frugal" and c.ratio < 1.0
        assert 1.8 < c.time_gap_s < 3.5  # the frugal follower's own (calibrated) time gap
    lib = el.DEFAULT_ECO_LIBRARY.with_candidates(res.candidates)
    assert sum(e.n_minutes for e in lib.entries) == len(res.candidates)


def test_fm_only_trace_gets_fuel_from_eq34_and_sensor_gaps_are_invalid():
    df, _ = traffic.make_trip("rural", 120.0, rng=np.random.default_rng(8))
    fm_only = df.drop(columns=["fuel_rate_lps"])
    gap = (df.index > 30.0) & (df.index < 45.0)
    fm_only = fm_only.loc[~gap]
    kin, warnings = preprocess(fm_only, PROFILE)
    assert "observed fuel from fuel metering via eq. 34" in warnings
    inside = (kin.t_s > 31.5) & (kin.t_s < 43.5)
    assert not kin.valid[inside].any() and kin.valid[~((kin.t_s > 30) & (kin.t_s < 45))].all()
    keep = kin.valid & (kin.t_s > 50)
    expected = signals.fuel_rate_lps_from_fm(
        df["fuel_mg_per_injection"].to_numpy(),
        df["rpm"].to_numpy(),
        PROFILE.cylinders,
        PROFILE.fuel_density_g_per_l,
    )
    assert_allclose(
        kin.fuel_rate_lps[keep], np.interp(kin.t_s[keep], df.index.to_numpy(), expected), rtol=1e-9
    )
    # speeds integrate to the trip distance; the smoothed acceleration is the derivative of the smoothed speed
    assert_allclose(np.gradient(kin.speed_mps[keep]), kin.acc_mps2[keep] * 0.1, atol=0.03)


def test_lmm_fit_gives_driver_blup_and_accumulates_stats():
    data, _ = panel.make_panel(
        12,
        300,
        beta=panel.THESIS_42["beta"],
        random_sd=panel.THESIS_42["random_sd"],
        sigma=panel.THESIS_42["sigma"],
        rng=np.random.default_rng(0),
    )
    formula = "FM ~ 1 + v2 + acc + GasPedal + (1 + acc + GasPedal || driver)"
    fit = lmm.fit_lmm(data, formula)
    b_true = np.array([2.0, 0.0, 0.0])
    df, _ = traffic.make_trip("rural", 180.0, random_effects=b_true, rng=np.random.default_rng(9))
    res1 = score_trip(df, PROFILE, fit, driver="anna")
    assert res1.driver_stats is not None and res1.driver_stats.n > 50
    ds = signals.build_fuel_dataset(
        df, cylinders=PROFILE.cylinders, fuel_density_g_per_l=PROFILE.fuel_density_g_per_l, driver="anna"
    )
    expected = lmm.blup(fit, lmm.group_stats(ds.data, fit.formula)["anna"])
    assert_allclose(res1.random_effects, expected)
    assert res1.random_effects[0] > 0.5  # the driver's higher intercept is seen
    # ... and, as known truth, its size: the trip's rows put the driver's offset Z̄·b at the generating +2.0 mg
    # (shrunk by ~n·D/(n·D + σ²) ≈ 0.95; measured 1.94 here, 1.81-1.94 over four seeds). Intercept and pedal
    # slope share it (b ≈ [0.95, -2.2, 0.037] at a mean pedal of ~25 %), so b0 alone is not the check.
    z_mean = np.array([1.0, ds.data["acc"].mean(), ds.data["GasPedal"].mean()])
    assert abs(z_mean @ res1.random_effects - 2.0) < 0.3
    res2 = score_trip(df, PROFILE, fit, driver_stats=res1.driver_stats, driver="anna")
    assert res2.driver_stats.n == 2 * res1.driver_stats.n
    # only the intercept enters the fuel predictions
    b0 = np.array([res1.random_effects[0], 0.0, 0.0])
    same = score_trip(df, PROFILE, fit, random_effects=b0)
    assert_allclose([m.eco_l for m in same.minutes], [m.eco_l for m in res1.minutes], rtol=1e-12)
    # a non-LMM model: zero effects, statistics passed through
    plain = score_trip(df, PROFILE, fuel_models.thesis_default_model(), driver_stats=res1.driver_stats)
    assert_allclose(plain.random_effects, 0.0) and plain.driver_stats is res1.driver_stats
    # the caller's dataset of the trip (the scoring job builds it for the driver's statistics anyway) is the
    # one the BLUP comes from: the same one gives the same result, another trip's gives that trip's BLUP
    given = score_trip(df, PROFILE, fit, driver="anna", fuel_dataset=ds)
    assert_allclose(given.random_effects, res1.random_effects, rtol=1e-12, atol=1e-12)
    assert given.driver_stats.n == res1.driver_stats.n
    assert_allclose(given.driver_stats.crossprod, res1.driver_stats.crossprod, rtol=1e-12)
    other_df, _ = traffic.make_trip("urban", 180.0, rng=np.random.default_rng(10))
    other = signals.build_fuel_dataset(
        other_df,
        cylinders=PROFILE.cylinders,
        fuel_density_g_per_l=PROFILE.fuel_density_g_per_l,
        driver="anna",
    )
    swapped = score_trip(df, PROFILE, fit, driver="anna", fuel_dataset=other)
    other_stats = lmm.group_stats(other.data, fit.formula)["anna"]
    assert swapped.driver_stats.n == other_stats.n != res1.driver_stats.n
    assert_allclose(swapped.random_effects, lmm.blup(fit, other_stats), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("follower", [2, 3, 4, 5])
def test_openacc_followers_never_collide(follower):
    trace = read_trace(OPENACC, format="openacc", options={"follower": follower})
    res = score_trip(trace.data, PROFILE, None)
    simulated = [m for m in res.minutes if m.reason != "too few valid samples"]
    assert len(simulated) >= 6
    for m in simulated:
        assert m.leaf == "unscored" and m.reason == "no fuel signal"  # OpenACC has no fuel signal
        assert m.eco_l > 0
        assert m.min_eco_gap_m > 0.5, (follower, m.index, m.min_eco_gap_m)
        assert 0.8 < m.model_ratio < 1.5  # from the vehicle-model replay of the observed speed
    gap = res.eco.gap_m[np.isfinite(res.eco.gap_m)]
    assert gap.size > 3000 and gap.min() > 0.5
    assert not any("simulated gap" in w for w in res.warnings)
    assert not any("leader change" in w for w in res.warnings)  # the platoon keeps its order (test_kalman)
    assert len(res.calibrations) == len(res.minutes)  # one learning-mode window per minute
    assert any(c is not None and c.refused is None for c in res.calibrations)


def test_model_ratio_without_pedal_and_rpm_comes_from_the_replay():
    """Dropping pedal and RPM: the replay of the observed speed gives nearly the same model prediction."""
    df, _ = traffic.make_trip("rural", 180.0, rng=np.random.default_rng(12))
    full = score_trip(df, PROFILE, None)
    bare = score_trip(
        df.drop(columns=["gas_pedal_pct", "rpm", "fuel_mg_per_injection", "fuel_rate_lps"]), PROFILE, None
    )
    assert any("replaying the observed speed" in w for w in bare.warnings)
    for a, b in zip(full.minutes, bare.minutes, strict=True):
        assert b.leaf == "unscored" and b.reason == "no fuel signal"
        assert_allclose(b.predicted_observed_l, a.predicted_observed_l, rtol=0.05)
        assert_allclose(b.model_ratio, a.model_ratio, rtol=0.05)


def test_vehicle_profile_mismatch_is_detected_and_corrected():
    """A petrol compact scored with the diesel MPV profile: the replay check rescales the eco litres."""
    entry = el.DEFAULT_ECO_LIBRARY.defaults[2]
    df, _ = traffic.make_trip(
        "rural", 240.0, beta=entry.beta_array(), profile="petrol_compact", rng=np.random.default_rng(3)
    )
    right = score_trip(df, "petrol_compact", None, eco_library=_single(entry))
    assert right.vehicle_factor == 1.0 and not any("does not match" in w for w in right.warnings)
    wrong = score_trip(df, "diesel_mpv", None, eco_library=_single(entry))
    raw = score_trip(
        df, "diesel_mpv", None, eco_library=_single(entry), config=ScoreConfig(vehicle_check_minutes=0)
    )
    assert any("does not match this car" in w for w in wrong.warnings)
    assert wrong.vehicle_factor > 1.2
    r_right = np.array([m.ratio for m in right.minutes])
    r_wrong = np.array([m.ratio for m in wrong.minutes])
    r_raw = np.array([m.ratio for m in raw.minutes])
    assert_allclose(r_right, 1.0, atol=0.03)
    assert abs(r_wrong.mean() - 1.0) < 0.1 < abs(r_raw.mean() - 1.0)
    assert_allclose(r_raw / r_wrong, wrong.vehicle_factor, rtol=1e-9)


def test_free_flow_minutes_use_the_eco_cruise_and_the_band_of_own_speed():
    df, truth = traffic.make_trip("rural", 240.0, rng=np.random.default_rng(5))
    res = score_trip(df.drop(columns=["leader_gap_m", "leader_rel_speed_mps"]), PROFILE, None)
    assert np.isnan(res.eco.gap_m).all()
    assert all(c is None for c in res.calibrations)  # nothing to calibrate without a leader
    for m in res.minutes:
        assert m.leaf in ("green", "yellow", "red")
        assert 0.9 < m.ratio < 1.3  # the cruise rides the traffic's smoothed speed: a little smoother
        assert m.eco_entry is el.DEFAULT_ECO_LIBRARY.defaults[el.band_of(m.mean_speed_kmh)]
        assert_allclose(m.eco_distance_m, m.distance_m, rtol=0.05)
    assert np.nanmean(np.abs(res.eco.speed_mps - truth.speed_mps)) < 1.0


@pytest.mark.parametrize("road", ["urban", "rural", "highway"])
def test_without_a_radar_the_eco_cruise_tells_the_styles_apart_and_beats_every_driver_but_the_eco_one(road):
    """Most real logs have no radar (the Car Scanner and CAN captures here): every minute is free flow, and the
    eco-driver cruises at the driver's own speed smoothed over 10 s with its eco limits. Ten-minute trips of the
    demo's styles (0 = the eco-driver's own ACC and limits, 0.35 ordinary, 0.6, 1 harsh, fuel random slopes
    growing with the level), radar columns dropped: the trip ratio grows with the style, and an eco-driver that
    burns more than the driver is the exception it must be (the thesis keeps such minutes as library entries):
    none of the non-eco drivers' minutes is below 1. The eco style itself is the eco-driver: its ratio is 1 up to
    the smoothing. Measured (seed 3) urban 1.125 / 1.366 / 1.513 / 1.749, rural 1.038 / 1.110 / 1.189 / 1.302,
    highway 1.006 / 1.088 / 1.147 / 1.243; the non-eco minutes' smallest ratio 1.04 (highway, 0.35)."""
    from app.services.demo import style_options

    trip_ratios = []
    for level in (0.0, 0.35, 0.6, 1.0):
        df, _ = traffic.make_trip(road, 600.0, rng=np.random.default_rng(3), **style_options(level))
        res = score_trip(df.drop(columns=["leader_gap_m", "leader_rel_speed_mps"]), PROFILE, None)
        scored = [m for m in res.minutes if m.leaf != "unscored"]
        assert len(scored) == 10 and np.isnan(res.eco.gap_m).all()
        trip_ratios.append(sum(m.observed_l for m in scored) / sum(m.eco_l for m in scored))
        if level > 0.0:
            assert min(m.ratio for m in scored) > 1.0, (level, [round(m.ratio, 3) for m in scored])
    assert 0.97 < trip_ratios[0] < 1.15, trip_ratios
    assert all(a < b for a, b in itertools.pairwise(trip_ratios)), trip_ratios
    assert trip_ratios[-1] > 1.2, trip_ratios


def test_input_validation():
    df, _ = traffic.make_trip("rural", 30.0, rng=np.random.default_rng(1))
    with pytest.raises(ValueError, match="speed_mps"):
        score_trip(df.drop(columns=["speed_mps"]), PROFILE, None)
    with pytest.raises(ValueError, match="t_s"):
        score_trip(df.iloc[::-1], PROFILE, None)
    with pytest.raises(ValueError, match="trace_df"):
        score_trip(df.to_numpy(), PROFILE, None)


def _cut_in_trip():
    """A rural eco follower (known β); car B cuts in 15 m ahead of it at t = 105 s (sample 1050, moving
    0.1 m/s faster than A) and leaves at t = 150 s (sample 1500): radar gap jumps of −15.2 m and +10.6 m."""
    df, truth = traffic.make_trip("rural", 180.0, rng=np.random.default_rng(21))
    t = df.index.to_numpy()
    on_b = (t >= 105.0) & (t < 150.0)
    cut = df.copy()
    cut.loc[on_b, "leader_gap_m"] = df.loc[on_b, "leader_gap_m"] - 15.0 + 0.1 * (t[on_b] - 105.0)
    cut.loc[on_b, "leader_rel_speed_mps"] = df.loc[on_b, "leader_rel_speed_mps"] + 0.1
    true_gap = np.where(on_b, truth.gap_m - 15.0 + 0.1 * (t - 105.0), truth.gap_m)
    return df, cut, truth, true_gap


def test_cut_in_splits_the_leader_and_the_minute_calibration():
    df, cut, truth, true_gap = _cut_in_trip()
    gap_obs = cut["leader_gap_m"].to_numpy()
    assert gap_obs[1050] - gap_obs[1049] < -15.0 and gap_obs[1500] - gap_obs[1499] > 10.0
    kin, warnings = preprocess(cut, PROFILE)
    msg = "2 leader change(s) (cut-in or cut-out: the radar gap jumped); the leader is taken as a new one from there"
    assert msg in warnings
    for name in ("gap_m", "v_leader_mps", "a_leader_mps2"):
        values = getattr(kin, name)
        assert np.flatnonzero(np.isnan(values)).tolist() == [1050, 1500], name
    # each side of a change is on its own leader: no ramp between the gap levels
    sides = [1040, 1049, 1051, 1060, 1490, 1499, 1501, 1510]
    assert_allclose(kin.gap_m[sides], true_gap[sides], atol=0.3)
    base_kin, base_warnings = preprocess(df, PROFILE)
    assert not any("leader change" in w for w in base_warnings) and np.isfinite(base_kin.gap_m).all()

    res = score_trip(cut, PROFILE, None)
    base = score_trip(df, PROFILE, None)
    assert msg in res.warnings
    assert [m.leaf for m in res.minutes] == ["green"] * 3
    # minute 1 (samples 600-1199): the longest contiguous stretch is leader A's, samples 600-1049
    cal, cal_base = res.calibrations[1], base.calibrations[1]
    assert cal.refused is None and cal.converged and cal_base.n == 600
    assert cal.n == 450 and cal.warnings[0] == (
        "used the longest contiguous car-following stretch: 450 of 600 samples"
    )
    assert all(w.startswith("stand-still gap decided by its prior") for w in cal.warnings[1:])
    assert_allclose(cal.time_gap_s, truth.time_gap_s, rtol=0.05)  # A's side: the follower's true time gap
    # the eco car follows B from the sample after the cut-in (B is ahead of it): its gap drops by B's jump,
    # then opens to its own equilibrium s0 + T·v behind B; after the cut-out it follows A again
    eco_gap = np.asarray(res.eco.gap_m)
    assert np.flatnonzero(np.isnan(eco_gap[1000:1600])).tolist() == [50, 500]
    assert_allclose(eco_gap[1051] - eco_gap[1049], kin.gap_m[1051] - kin.gap_m[1049], atol=0.5)
    assert res.minutes[1].min_eco_gap_m < 20.0 < base.minutes[1].min_eco_gap_m
    equilibrium = truth.standstill_gap_m + truth.time_gap_s * np.asarray(res.eco.speed_mps)
    assert abs(eco_gap[1490] - equilibrium[1490]) < 2.0
    assert_allclose(eco_gap[1501] - eco_gap[1499], kin.gap_m[1501] - kin.gap_m[1499], atol=0.5)


def test_cut_in_of_a_radar_sampled_off_the_grid_is_one_clean_step():
    """The cut-in trip with every sample's time jittered by up to ±0.04 s (a CAN logger's timestamps): plain
    interpolation would put a grid point between the two leaders; preprocess puts the jump between grid
    points, so each side stays on its own leader and each change is one detection."""
    _, cut, truth, _ = _cut_in_trip()
    rng = np.random.default_rng(5)
    t_raw = cut.index.to_numpy() + rng.uniform(-0.04, 0.04, len(cut))
    jittered = cut.set_axis(pd.Index(t_raw, name="t_s"), axis=0)
    kin, warnings = preprocess(jittered, PROFILE)
    grid = np.asarray(kin.t_s)
    gap_a = np.interp(grid, truth.t_s, truth.gap_m)
    gap_b = np.where((grid > 104.8) & (grid < 150.2), gap_a - 15.0 + 0.1 * (grid - 105.0), np.inf)

    def off_both_leaders(gap):
        return np.minimum(np.abs(gap - gap_a), np.abs(gap - gap_b))

    # the scenario exercises the blend: plain interpolation leaves grid points metres from both leaders
    blended = np.interp(grid, t_raw, cut["leader_gap_m"].to_numpy())
    assert off_both_leaders(blended).max() > 2.5
    msg = "2 leader change(s) (cut-in or cut-out: the radar gap jumped); the leader is taken as a new one from there"
    assert msg in warnings
    changes = np.flatnonzero(np.isnan(kin.gap_m))
    assert changes.size == 2 and abs(changes[0] - 1050) <= 1 and abs(changes[1] - 1500) <= 1
    # every smoothed gap sample is on one leader's level
    assert np.nanmax(off_both_leaders(np.asarray(kin.gap_m))) < 0.5
