"""Eco library, eco-driver closed loop and per-minute comparison (issue 4 item 4)."""

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.engine import car_following, fuel_models, vehicle
from app.engine import eco_driver as ed
from app.engine import eco_library as el
from app.engine.synth import traffic

PROFILE = vehicle.load_profile("diesel_mpv")
MODEL = fuel_models.thesis_default_model()


# ---------------------------------------------------------------------------------------------- eco library


def test_default_entries_are_long_gap_gentle_and_string_stable():
    for band, (t_gap, s0, k_s, k_v) in enumerate(el.DEFAULT_ECO_GAINS):
        entry = el.DEFAULT_ECO_LIBRARY.defaults[band]
        assert entry.band == band and entry.source == "default" and not entry.learned
        assert 1.8 <= entry.time_gap_s <= 2.2
        # β reproduces the equilibrium it was built from (independent formula: T = −(β1+β2)/β3, s0 = −β0/β3)
        b = np.array(entry.beta)
        assert_allclose([-(b[1] + b[2]) / b[3], -b[0] / b[3]], [t_gap, s0], rtol=1e-9)
        # the sampler's gains are the controller's: a* = 2(Δt(vL−vF) − Δs*)/Δt²
        dt = el.ECO_DT_S
        g = car_following.gains_from_beta(b, dt)
        assert_allclose(g, [-k_s * s0, k_v, -k_v - k_s * t_gap, k_s], rtol=1e-9, atol=1e-12)
        assert 2 * k_v * t_gap + k_s * t_gap**2 >= 2.0  # string stable ...
        w = np.linspace(1e-3, 10.0, 20001)  # ... checked on the transfer function leader speed → own speed
        s = 1j * w
        assert np.all(np.abs((k_v * s + k_s) / (s**2 + (k_v + k_s * t_gap) * s + k_s)) <= 1.0 + 1e-12)
        assert (k_v + k_s * t_gap) / (2 * math.sqrt(k_s)) >= 1.0  # no overshoot


def test_band_edges():
    assert [el.band_of(v) for v in (0.0, 29.9, 30.0, 59.99, 60.0, 89.9, 90.0, 250.0)] == [
        0,
        0,
        1,
        1,
        2,
        2,
        3,
        3,
    ]
    with pytest.raises(ValueError, match="speed_kmh"):
        el.band_of(-1.0)
    with pytest.raises(ValueError, match="band"):
        el.band_limits_kmh(4)


def _learned(band, ratio, n, t_gap, source="d1"):
    beta = el.eco_beta_for(t_gap, 2.5, k_gap_per_s2=0.1, k_speed_per_s=0.5)
    return el.EcoEntry(
        beta=tuple(beta),
        band=band,
        time_gap_s=t_gap,
        standstill_gap_m=2.5,
        source=source,
        ratio=ratio,
        n_minutes=n,
    )


def test_selection_rule_band_support_ratio_ties_neighbours_default():
    lib = el.EcoLibrary(
        entries=(
            _learned(2, 0.90, 5, 1.6, "a"),
            _learned(2, 0.85, 2, 1.4, "b"),  # better ratio but too little support
            _learned(2, 0.90, 4, 2.1, "c"),  # ties with "a" → longer time gap wins
            _learned(0, 0.95, 9, 1.7, "d"),
        ),
        min_support=3,
    )
    assert lib.select(75.0).source == "c"
    assert lib.select(100.0).source == "c"  # band 3 empty → neighbour band 2
    assert lib.select(40.0).source == "c"  # band 1 empty → neighbours 0 and 2: best ratio is c (0.90)
    assert lib.select(10.0).source == "d"
    lonely = el.EcoLibrary(entries=(_learned(0, 0.9, 5, 1.7),))
    assert lonely.select(100.0) is lonely.defaults[3]  # no learned entry within one band → default


def test_with_candidates_merges_by_source_and_band_and_filters():
    lib = el.DEFAULT_ECO_LIBRARY
    c1 = _learned(1, 0.9, 1, 1.5)
    c2 = _learned(1, 0.8, 1, 2.5)
    out = lib.with_candidates(
        [
            c1,
            c2,
            _learned(1, 1.0, 1, 1.5, "x"),  # ratio not < 1
            _learned(1, 0.5, 1, 8.0, "y"),  # implausible time gap
            _learned(1, 0.5, 1, 0.7, "z"),  # a time gap no ACC may keep (below ISO 15622's 0.8 s)
            dataclasses.replace(c1, source="default"),
        ]
    )  # not learned
    assert lib.entries == ()  # immutable: the original is unchanged
    assert len(out.entries) == 1
    e = out.entries[0]
    assert e.n_minutes == 2 and e.source == "d1" and e.band == 1
    assert_allclose(e.ratio, 0.85)
    assert_allclose(e.beta, (np.array(c1.beta) + np.array(c2.beta)) / 2)
    assert_allclose(e.time_gap_s, car_following.implied_equilibrium(e.beta)[0])
    again = out.with_candidates([_learned(1, 0.7, 1, 2.0)])
    assert again.entries[0].n_minutes == 3
    assert again.select(45.0).source == "d1"  # now supported (3 minutes)
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.min_support = 1


def test_without_candidates_takes_merged_minutes_out_again():
    a = [_learned(1, 0.9, 1, 1.5), _learned(1, 0.8, 1, 2.5), _learned(2, 0.7, 2, 2.0)]
    b = [
        _learned(1, 0.6, 1, 2.0),
        _learned(2, 0.95, 2, 1.2),
        _learned(1, 1.0, 1, 1.5, "x"),
    ]  # the last: refused
    both = el.DEFAULT_ECO_LIBRARY.with_candidates(a + b)
    back = both.without_candidates(b)
    want = el.DEFAULT_ECO_LIBRARY.with_candidates(a)
    assert [(e.source, e.band, e.n_minutes) for e in back.entries] == [
        (e.source, e.band, e.n_minutes) for e in want.entries
    ]
    for got, exp in zip(back.entries, want.entries, strict=True):
        assert_allclose(got.beta, exp.beta, rtol=1e-12)
        assert_allclose((got.ratio, got.time_gap_s), (exp.ratio, exp.time_gap_s), rtol=1e-12)
    assert both.without_candidates(a + b).entries == ()  # every minute out: no entry left
    assert want.without_candidates(b[-1:]) == want  # a refused candidate was never in


def test_library_round_trip_and_validation():
    lib = el.DEFAULT_ECO_LIBRARY.with_candidates([_learned(3, 0.9, 4, 2.0)])
    back = el.EcoLibrary.from_dict(lib.to_dict())
    assert back == lib
    with pytest.raises(ValueError, match="beta\\[3\\]"):
        el.EcoEntry(beta=(0.0, 0.1, -0.1, 0.001), band=0, time_gap_s=1.0, standstill_gap_m=2.0)
    with pytest.raises(ValueError, match="time_gap_s"):
        el.eco_beta_for(0.0, 2.0, k_gap_per_s2=0.1, k_speed_per_s=0.5)


# ---------------------------------------------------------------------------------------------- small pieces


@pytest.mark.parametrize(
    "ratio, leaf", [(0.5, "green"), (1.0999, "green"), (1.1, "yellow"), (1.5, "yellow"), (1.5001, "red")]
)
def test_leaf_thresholds(ratio, leaf):
    assert ed.leaf_for(ratio) == leaf


def test_leaf_thresholds_configurable():
    cfg = ed.ScoreConfig(green_below=1.05, red_above=1.2)
    assert [ed.leaf_for(r, cfg) for r in (1.04, 1.1, 1.25)] == ["green", "yellow", "red"]
    with pytest.raises(ValueError, match="red_above"):
        ed.ScoreConfig(green_below=1.5, red_above=1.1)


def test_intercept_only_keeps_the_driver_offset():
    assert_allclose(ed.intercept_only(MODEL, [0.7, 5.0, 0.1]), [0.7, 0.0, 0.0])
    assert_allclose(ed.intercept_only(MODEL, None), [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="random_effects"):
        ed.intercept_only(MODEL, [1.0])


def test_observed_gear_from_rpm():
    v = 20.0
    for g, ratio in enumerate(PROFILE.gear_ratios, start=1):
        rpm = v / PROFILE.wheel_radius_m * ratio * PROFILE.final_drive * 30 / math.pi
        if rpm >= PROFILE.idle_rpm:
            assert ed.observed_gear(PROFILE, v, rpm * 1.05) == g
    assert ed.observed_gear(PROFILE, 1.0, 1500.0) == 0
    assert ed.observed_gear(PROFILE, 20.0, math.nan) == 0


def test_predicted_fuel_rate_is_eq34_of_the_clipped_model():
    v, a, p, rpm = (
        np.array([20.0, 20.0]),
        np.array([0.5, -3.0]),
        np.array([30.0, 0.0]),
        np.array([2000.0, 1800.0]),
    )
    q = ed.predict_fuel_rate_lps(MODEL, v, a, p, rpm, None, cylinders=4, fuel_density_g_per_l=835.0)
    fm = 6.80 + 0.77 * v**2 / 100 + 12.95 * a + 0.23 * p
    fm = np.maximum(fm, 0.0)
    assert_allclose(q, 4 * rpm * fm / (2 * 1000 * 60 * 835.0))
    assert q[1] == 0.0  # fuel cut-off under hard braking


# ---------------------------------------------------------------------------------------------- explanations

DT = 0.1
N = 600
EXPL = {"mass_kg": 1500.0, "cd_a_m2": 0.75, "cr": 0.012, "idle_fuel_lps": 2.2e-4}


def _profile(n, v0, changes):
    """Speed [m/s] and acceleration [m/s²] from piecewise-constant accelerations [(start_s, stop_s, a)]."""
    a = np.zeros(n)
    for t0, t1, acc in changes:
        a[int(t0 / DT) : int(t1 / DT)] = acc
    v = v0 + np.concatenate([[0.0], np.cumsum(a[:-1]) * DT])
    return v, a


def test_explain_harder_acceleration_after_leader():
    v_e, a_e = _profile(N, 15.0, [(10, 30, 0.5)])
    v_o, a_o = _profile(N, 15.0, [(10, 15, 2.0), (15, 20, -1.0), (20, 30, 0.5)])
    gap = np.full(N, 30.0)
    out = ed.explain_minute(DT, v_o, a_o, gap, v_e, a_e, gap, 0.02, eco_l=0.1, **EXPL)
    assert out[0][0] == ed.MSG_ACC_LEADER
    assert_allclose(sum(l for _, l in out), 0.02)
    free = ed.explain_minute(
        DT, v_o, a_o, np.full(N, np.nan), v_e, a_e, np.full(N, np.nan), 0.02, eco_l=0.1, **EXPL
    )
    assert free[0][0] == ed.MSG_ACC_FREE


def test_explain_short_gap_and_braking():
    v_e, a_e = np.full(N, 20.0), np.zeros(N)
    changes = [(t, t + 2, 1.5) for t in range(5, 55, 10)] + [(t + 2, t + 4, -1.5) for t in range(5, 55, 10)]
    v_o, a_o = _profile(N, 20.0, changes)
    out = ed.explain_minute(
        DT, v_o, a_o, np.full(N, 12.0), v_e, a_e, np.full(N, 40.0), 0.03, eco_l=0.1, **EXPL
    )
    assert out[0][0] == ed.MSG_BRAKE
    assert_allclose(sum(l for _, l in out), 0.03)


def test_explain_cruising_above_traffic_speed():
    v_e, a_e = np.full(N, 25.0), np.zeros(N)
    v_o, a_o = np.full(N, 32.0), np.zeros(N)
    out = ed.explain_minute(
        DT, v_o, a_o, np.full(N, np.nan), v_e, a_e, np.full(N, np.nan), 0.05, eco_l=0.1, **EXPL
    )
    assert out == ((ed.MSG_SPEED, pytest.approx(0.05)),)
    # following a leader at the observed speed is not "above the traffic", even if the eco car lags behind
    out = ed.explain_minute(
        DT,
        v_o,
        a_o,
        np.full(N, 40.0),
        v_e,
        a_e,
        np.full(N, 60.0),
        0.05,
        eco_l=0.1,
        leader_speed_mps=np.full(N, 32.0),
        **EXPL,
    )
    assert ed.MSG_SPEED not in [m for m, _ in out]


def test_explain_idling_and_stop_and_go():
    v_e, a_e = np.full(N, 6.0), np.zeros(N)
    v_o, a_o = np.where(np.arange(N) < 300, 0.0, 12.0), np.zeros(N)
    out = ed.explain_minute(
        DT, v_o, a_o, np.full(N, np.nan), v_e, a_e, np.full(N, np.nan), 0.01, eco_l=0.05, **EXPL
    )
    # the whole extra 0.01 l goes to the one reason (was: only the first message's name was checked)
    assert out == ((ed.MSG_IDLE, pytest.approx(0.01)),)


def test_explain_as_good_as_eco():
    v = np.full(N, 20.0)
    out = ed.explain_minute(DT, v, v * 0, v * 0 + 30, v, v * 0, v * 0 + 30, -0.004, eco_l=0.1, **EXPL)
    assert out == ((ed.MSG_ECO, -0.004),)


def test_explain_same_kinematics_but_more_fuel_points_at_the_engine():
    v, a = _profile(N, 15.0, [(10, 20, 0.8), (30, 40, -0.8)])
    gap = np.full(N, 30.0)
    out = ed.explain_minute(DT, v, a, gap, v, a, gap, 0.01, eco_l=0.1, **EXPL)
    assert out == ((ed.MSG_OTHER, 0.01),)


# ---------------------------------------------------------------------------------------------- closed loop


def _kin_from_truth(tr, *, fuel=True, leader=True, speed=None):
    n = len(tr.t_s)
    v = tr.speed_mps if speed is None else speed
    nan = np.full(n, np.nan)
    q = tr.fuel_rate_lps if fuel else nan
    return ed.TripKinematics(
        t_s=tr.t_s,
        speed_mps=v,
        acc_mps2=tr.acc_mps2,
        x_m=tr.x_m,
        gap_m=tr.gap_m if leader else nan,
        v_leader_mps=tr.leader_speed_mps if leader else nan,
        a_leader_mps2=np.gradient(tr.leader_speed_mps, DT) if leader else nan,
        gas_pedal_pct=tr.throttle_pct,
        rpm=tr.rpm,
        fuel_rate_lps=q,
        grade_rad=np.zeros(n),
        valid=np.ones(n, dtype=bool),
    )


def _single_entry_library(entry):
    return el.EcoLibrary(defaults=tuple(dataclasses.replace(entry, band=i) for i in range(4)))


@pytest.fixture(scope="module")
def eco_trip():
    entry = el.DEFAULT_ECO_LIBRARY.defaults[2]
    _, tr = traffic.make_trip(
        "rural", 240.0, beta=entry.beta_array(), rng=np.random.default_rng(11), noise=False
    )
    return entry, tr


def test_exact_eco_follower_scores_one(eco_trip):
    entry, tr = eco_trip
    res = ed.score_minutes(_kin_from_truth(tr), PROFILE, MODEL, eco_library=_single_entry_library(entry))
    assert len(res.minutes) == 4
    for m in res.minutes:
        assert m.leaf == "green" and m.reason is None
        assert_allclose(m.ratio, 1.0, atol=0.01)
        assert_allclose(m.model_ratio, 1.0, atol=0.01)
        assert m.eco_entry.beta == entry.beta
        assert m.min_eco_gap_m > 0
    # the simulated car retraces the generating one
    assert_allclose(res.eco.speed_mps, tr.speed_mps, atol=0.05)
    assert res.totals["green"] == 4 and res.totals["unscored"] == 0
    assert_allclose(res.totals["observed_l"], tr.fuel_l, rtol=1e-9)
    assert res.candidates == ()  # no calibrations given → no candidates


def test_unscored_reasons_and_model_ratio_without_fuel(eco_trip):
    entry, tr = eco_trip
    n = len(tr.t_s)
    kin = _kin_from_truth(tr, fuel=False)
    res = ed.score_minutes(kin, PROFILE, MODEL, eco_library=_single_entry_library(entry))
    for m in res.minutes:
        assert m.leaf == "unscored" and m.reason == ed.REASON_NO_FUEL
        assert math.isnan(m.ratio) and math.isnan(m.observed_l)
        assert_allclose(m.model_ratio, 1.0, atol=0.01)
    slow = np.where(np.arange(n) < 600, 2.0, tr.speed_mps)  # first minute at 7.2 km/h
    valid = np.ones(n, dtype=bool)
    valid[700:1000] = False  # 30 s sensor gap in minute 1
    kin = dataclasses.replace(_kin_from_truth(tr, speed=slow), valid=valid)
    res = ed.score_minutes(kin, PROFILE, MODEL, eco_library=_single_entry_library(entry))
    assert [m.reason for m in res.minutes[:2]] == [ed.REASON_SLOW, ed.REASON_GAPS]
    assert [m.leaf for m in res.minutes[2:]] == ["green", "green"]
    assert res.totals["unscored"] == 2
    short = dataclasses.replace(
        _kin_from_truth(tr),
        **{
            f.name: getattr(_kin_from_truth(tr), f.name)[:2100] for f in dataclasses.fields(ed.TripKinematics)
        },
    )
    res = ed.score_minutes(short, PROFILE, MODEL, eco_library=_single_entry_library(entry))
    assert res.minutes[-1].reason == ed.REASON_FEW  # 30 s left over


def test_minute_starting_with_a_short_dropout_is_still_scored(eco_trip):
    entry, tr = eco_trip
    speed = tr.speed_mps.copy()
    speed[1200:1215] = np.nan  # 1.5 s without speed at the start of minute 2
    valid = np.isfinite(speed)
    kin = dataclasses.replace(_kin_from_truth(tr, speed=speed), valid=valid)
    res = ed.score_minutes(kin, PROFILE, MODEL, eco_library=_single_entry_library(entry))
    m = res.minutes[2]
    assert m.leaf == "green" and m.reason is None
    assert_allclose(m.ratio, 1.0, atol=0.02)
    assert math.isfinite(m.model_ratio)


class _Calib:
    """An AccCalibration-like record (the fields score_minutes reads)."""

    def __init__(self, beta):
        self.beta = np.asarray(beta)
        self.time_gap_s, self.standstill_gap_m = car_following.implied_equilibrium(beta)
        self.refused = None
        self.converged = True


def test_candidates_only_below_one():
    # a follower more frugal than the eco entry (a longer gap, softer gains) against a harsher eco entry
    frugal = el.eco_beta_for(2.6, 3.0, k_gap_per_s2=0.05, k_speed_per_s=0.4)
    _, tr = traffic.make_trip("congested", 240.0, beta=frugal, rng=np.random.default_rng(5), noise=False)
    harsh = el.EcoEntry(
        beta=tuple(el.eco_beta_for(0.8, 2.0, k_gap_per_s2=0.8, k_speed_per_s=0.1)),
        band=0,
        time_gap_s=0.8,
        standstill_gap_m=2.0,
    )
    calibs = [_Calib(frugal)] * 4
    res = ed.score_minutes(
        _kin_from_truth(tr),
        PROFILE,
        MODEL,
        eco_library=_single_entry_library(harsh),
        calibrations=calibs,
        source="driver-7",
        config=ed.ScoreConfig(
            limits=car_following.AccLimits(a_min_mps2=-6, a_max_mps2=3.5, jerk_max_mps3=15)
        ),
    )
    scored = [m for m in res.minutes if m.leaf != "unscored"]
    assert scored
    for m in scored:
        if m.ratio < 1.0:
            assert m.candidate is not None and m.candidate.source == "driver-7"
            assert m.candidate.ratio == m.ratio and m.candidate.n_minutes == 1
            assert_allclose(m.candidate.beta, frugal)
        else:
            assert m.candidate is None
    assert any(m.ratio < 1.0 for m in scored)
    assert len(res.candidates) == sum(m.ratio < 1.0 for m in scored)


def _hill(x_m):
    """A 4 % hill between 600 and 1400 m (ramps of 100 m at both ends), flat elsewhere [rad]."""
    return 0.04 * np.clip(np.minimum(x_m - 600.0, 1400.0 - x_m) / 100.0, 0.0, 1.0)


def _cruise(n, v_mps, **road):
    return ed.simulate_closed_loop(
        PROFILE,
        el.DEFAULT_ECO_BETA,
        np.full(n, np.nan),  # no leader: free-flow cruise
        np.zeros(n),
        np.zeros(n),
        np.full(n, v_mps),
        x0_m=0.0,
        v0_mps=v_mps,
        limits_arr=el.ECO_LIMITS.as_array(),
        **road,
    )


def test_the_eco_car_drives_the_hill_where_it_is_not_where_the_driver_was_at_that_second():
    """The driver took the hill at 25 m/s; the eco car, cruising at 15 m/s, reaches it later and stays on it
    longer. Given the driver's positions, each step's grade is the road's at the eco car's own position."""
    n = 1500  # 150 s
    x_obs = 25.0 * np.arange(n) * DT
    grade_obs = _hill(x_obs)  # what the driver's log holds per step
    run = _cruise(n, 15.0, grade_rad=grade_obs, road_x_m=x_obs)
    assert_allclose(run.grade_rad, _hill(run.x_m), atol=1e-12)  # linear between points: exact on the ramps
    on_hill = run.x_m[run.grade_rad > 0.039]
    assert on_hill.min() > 697.0 and on_hill.max() < 1303.0  # 0.039 rad from 697.5 m to 1302.5 m
    climbing = (run.x_m > 750.0) & (run.x_m < 1250.0)
    assert climbing.sum() > 300  # ≈ 33 s on the plateau at 15 m/s (the driver: 20 s)
    assert_allclose(run.speed_mps[climbing], 15.0, atol=0.3)  # the cruise holds its speed up the hill ...
    flat = (run.x_m > 100.0) & (run.x_m < 500.0)
    assert run.throttle_pct[climbing].mean() > 1.5 * run.throttle_pct[flat].mean()  # ... on more throttle
    by_step = _cruise(n, 15.0, grade_rad=grade_obs)  # the grade of the time step, as before
    assert by_step.x_m[np.argmax(by_step.grade_rad > 0.0)] < 400.0  # a hill 200 m too early


def test_a_road_profile_with_a_stop_and_one_beyond_its_end():
    """The driver stood still on the hill (repeated positions), and the eco car drives past the last logged
    position: the grade holds its end value there."""
    x_obs = np.concatenate([np.linspace(0.0, 900.0, 361), np.full(50, 900.0), np.linspace(900.0, 1100.0, 81)])
    grade_obs = _hill(x_obs)
    run = _cruise(900, 15.0, grade_rad=grade_obs, road_x_m=x_obs)  # 1350 m
    inside = run.x_m <= 1100.0
    assert_allclose(run.grade_rad[inside], _hill(run.x_m[inside]), atol=1e-12)
    assert_allclose(run.grade_rad[~inside], grade_obs[-1]) and (~inside).sum() > 100


@pytest.mark.parametrize(
    ("x_m", "grade"),
    [
        (np.array([0.0, 10.0, 5.0]), np.zeros(3)),  # goes back
        (np.array([0.0, np.nan, 5.0]), np.zeros(3)),
        (np.array([0.0, 10.0]), np.zeros(3)),  # not the grade's shape
        (np.array([]), np.array([])),
    ],
)
def test_a_road_profile_must_be_finite_forward_and_match_its_grade(x_m, grade):
    with pytest.raises(ValueError, match="road_x_m"):
        _cruise(10, 15.0, grade_rad=grade, road_x_m=x_m)


# ---------------------------------------------------------------------------------------------- no collision


def _leader_run(v_l, a_l, gap0):
    x_l = gap0 + np.concatenate([[0.0], np.cumsum(0.5 * (v_l[1:] + v_l[:-1]) * DT)])
    return x_l


@pytest.mark.parametrize("entry", el.DEFAULT_ECO_LIBRARY.defaults)
def test_no_collision_when_leader_brakes_at_the_limit(entry):
    n = 300
    t = np.arange(n) * DT
    a_l = np.where((t >= 5) & (t < 5 + 30 / 8.0), -8.0, 0.0)
    v_l = np.maximum(30.0 + np.concatenate([[0.0], np.cumsum(a_l[:-1]) * DT]), 0.0)
    x_l = _leader_run(v_l, a_l, 15.0)  # half a second behind at 30 m/s: far shorter than the eco gap
    run = ed.simulate_closed_loop(
        PROFILE,
        entry.beta_array(),
        x_l,
        v_l,
        a_l,
        v_l,
        x0_m=0.0,
        v0_mps=30.0,
        limits_arr=el.ECO_LIMITS.as_array(),
    )
    assert np.nanmin(run.gap_m) > 0.0
    assert run.speed_mps[-1] < 0.1 and np.all(run.speed_mps >= 0)


def test_no_collision_on_cut_in_and_radar_dropouts():
    n = 600
    v_l = np.full(n, 20.0)
    x_l = np.full(n, np.nan)
    x_l[100:] = 30.0 * DT * 100 + 8.0 + np.arange(n - 100) * 20.0 * DT  # cut-in 8 m ahead, 10 m/s slower
    x_l[300:320] = np.nan  # radar dropout
    run = ed.simulate_closed_loop(
        PROFILE,
        el.DEFAULT_ECO_BETA,
        x_l,
        v_l,
        np.zeros(n),
        np.full(n, 30.0),
        x0_m=0.0,
        v0_mps=30.0,
        limits_arr=el.ECO_LIMITS.as_array(),
    )
    assert np.nanmin(run.gap_m) > 0.0
    assert np.isnan(run.gap_m[:100]).all() and np.isnan(run.gap_m[300:320]).all()


@pytest.mark.parametrize("v_cut_mps", [25.0, 35.0])
def test_leader_appearing_behind_the_eco_car_is_not_followed_until_ahead(v_cut_mps):
    """The observed car was further back: a car cutting in ahead of it appears behind the simulated car."""
    n = 600
    t = np.arange(n) * DT
    x_l = np.where(t >= 10.0, 30.0 * 10.0 - 5.0 + v_cut_mps * (t - 10.0), np.nan)  # 5 m behind at t = 10 s
    v_l = np.full(n, v_cut_mps)
    run = ed.simulate_closed_loop(
        PROFILE,
        el.DEFAULT_ECO_BETA,
        x_l,
        v_l,
        np.zeros(n),
        np.full(n, 30.0),
        x0_m=0.0,
        v0_mps=30.0,
        limits_arr=el.ECO_LIMITS.as_array(),
    )
    gap = x_l - run.x_m
    assert gap[100] < 0  # it really appeared behind
    followed = np.isfinite(run.gap_m)
    assert not followed[:100].any() and not followed[gap <= 0].any()
    assert_allclose(run.gap_m[followed], gap[followed])
    if v_cut_mps > 30.0:  # it overtakes the eco car, then is followed, without collision
        assert followed[-100:].all() and run.gap_m[followed].min() > 0
    else:  # it stays behind: the eco car cruises on
        assert not followed.any()
        assert_allclose(run.speed_mps[-50:], 30.0, atol=0.3)


@pytest.mark.parametrize("seed", range(6))
def test_no_collision_behind_a_random_erratic_leader(seed):
    rng = np.random.default_rng(seed)
    n = 1200
    a_l = np.repeat(rng.uniform(-8.0, 3.0, n // 20), 20)
    v_l = np.empty(n)
    v_l[0] = rng.uniform(5, 30)
    for k in range(n - 1):
        v_l[k + 1] = max(v_l[k] + a_l[k] * DT, 0.0)
        a_l[k] = (v_l[k + 1] - v_l[k]) / DT
    x_l = _leader_run(v_l, a_l, rng.uniform(5, 40))
    run = ed.simulate_closed_loop(
        PROFILE,
        el.DEFAULT_ECO_LIBRARY.defaults[rng.integers(4)].beta_array(),
        x_l,
        v_l,
        a_l,
        v_l,
        x0_m=0.0,
        v0_mps=float(v_l[0]),
        limits_arr=el.ECO_LIMITS.as_array(),
    )
    assert np.nanmin(run.gap_m) > 0.0
    assert np.all(run.speed_mps >= 0.0)
