"""Synthetic car-following traces (issue 4 item 5)."""

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose

from app.engine import car_following, fuel_models, signals, vehicle
from app.engine import eco_library as el
from app.engine.synth import traffic

DT = 0.1


@pytest.mark.parametrize(
    "road, v_range_kmh, a_max, b_max",
    [
        ("highway", (50, 130), 1.0, 1.5),
        ("rural", (30, 90), 1.2, 2.0),
        ("urban", (0, 50), 1.5, 2.0),
        ("congested", (10, 80), 2.0, 3.0),
    ],
)
def test_leader_profiles_are_realistic(road, v_range_kmh, a_max, b_max):
    t, v, a = traffic.leader_profile(road, 900.0, rng=np.random.default_rng(1))
    assert len(t) == 9000 and np.all(np.diff(t) > 0)
    assert np.all(v >= 0)
    assert v.max() * 3.6 <= v_range_kmh[1] + 1e-9
    assert np.all(a <= a_max + 1e-12) and np.all(a >= -b_max - 1e-12)
    assert np.all(np.abs(np.diff(a)) <= 3.0 * DT + 1e-12)  # jerk-limited
    assert_allclose(np.diff(v)[v[1:] > 0], a[:-1][v[1:] > 0] * DT, atol=1e-12)  # speed integrates acc
    if road == "urban":
        stopped = v < 0.01
        assert stopped.mean() > 0.05  # it stops at lights
        assert np.count_nonzero(np.diff(stopped.astype(int)) == 1) >= 3
    else:
        assert np.percentile(v * 3.6, 90) >= v_range_kmh[0]


def test_leader_profile_is_seeded():
    a = traffic.leader_profile("rural", 300.0, rng=np.random.default_rng(7))[1]
    b = traffic.leader_profile("rural", 300.0, rng=np.random.default_rng(7))[1]
    c = traffic.leader_profile("rural", 300.0, rng=np.random.default_rng(8))[1]
    assert_allclose(a, b)
    assert not np.allclose(a, c)
    with pytest.raises(ValueError, match="road"):
        traffic.leader_profile("moon", 10.0, rng=np.random.default_rng(0))


@pytest.fixture(scope="module")
def trip():
    beta = el.eco_beta_for(1.4, 2.5, k_gap_per_s2=0.15, k_speed_per_s=0.6)
    return traffic.make_trip("highway", 300.0, beta=beta, rng=np.random.default_rng(3))


def test_trace_has_canonical_columns_and_quantisation(trip):
    df, truth = trip
    assert df.index.name == "t_s"
    assert_allclose(np.diff(df.index.to_numpy()), DT)
    assert set(df.columns) == {
        "speed_mps",
        "acc_mps2",
        "rpm",
        "gas_pedal_pct",
        "fuel_mg_per_injection",
        "fuel_rate_lps",
        "leader_gap_m",
        "leader_rel_speed_mps",
    }
    kmh = df["speed_mps"].to_numpy() * 3.6
    assert_allclose(kmh, np.round(kmh), atol=1e-9)  # OBD speed is integer km/h
    assert_allclose(df["rpm"], np.round(df["rpm"]))
    assert_allclose(df["leader_gap_m"] * 10, np.round(df["leader_gap_m"] * 10), atol=1e-9)
    # noise is zero-mean and of the stated size
    assert abs(np.mean(df["speed_mps"] - truth.speed_mps)) < 0.05
    assert 0.08 < np.std(df["speed_mps"] - truth.speed_mps) < 0.16
    assert 0.1 < np.std(df["leader_gap_m"] - truth.gap_m) < 0.2
    assert_allclose(np.std(df["acc_mps2"] - truth.acc_mps2), 0.05, rtol=0.15)


def test_follower_obeys_its_acc_and_the_fuel_model(trip):
    df, truth = trip
    # leader position = follower position + gap, exactly; no collision
    assert_allclose(truth.leader_x_m - truth.x_m, truth.gap_m)
    assert truth.min_gap_m > 0
    # near steady state the gap sits at the equilibrium s0 + T·v of the generating β
    steady = (np.abs(truth.acc_mps2) < 0.02) & (np.abs(truth.leader_speed_mps - truth.speed_mps) < 0.1)
    assert steady.mean() > 0.2
    assert_allclose(truth.gap_m[steady], 2.5 + 1.4 * truth.speed_mps[steady], rtol=0.05)
    # FM is the thesis model on the follower's simulated signals; fuel rate is eq. 34 of the noisy FM
    model = fuel_models.thesis_default_model()
    fm = model.predict(signals.design_frame(truth.speed_mps, truth.acc_mps2, truth.throttle_pct, truth.rpm))
    assert_allclose(truth.fm_mg, np.maximum(fm, 0.0))
    prof = vehicle.load_profile("diesel_mpv")
    q = signals.fuel_rate_lps_from_fm(
        df["fuel_mg_per_injection"].to_numpy(), truth.rpm, prof.cylinders, prof.fuel_density_g_per_l
    )
    assert_allclose(df["fuel_rate_lps"], q)
    assert_allclose(df["fuel_rate_lps"].sum() * DT, truth.fuel_l, rtol=0.01)
    # physically plausible consumption for a diesel MPV on the motorway: 5–10 l/100 km
    l_per_100km = truth.fuel_l / (truth.x_m[-1] / 1e5)
    assert 5.0 < l_per_100km < 10.0


@pytest.mark.parametrize(
    "road, atol_s, max_rmse_m",
    [
        # a smooth rural minute is the linear law's home ground: measured T = 1.386 s, gap replay RMSE 0.012 m
        ("rural", 0.05, 0.05),
        # stop-and-go: the vehicle model's launch and stand-still phases are not the point-mass linear law the
        # calibration fits, measured T = 1.235 s and RMSE 0.77 m; a looser, stated bound
        ("congested", 0.2, 1.0),
    ],
)
def test_calibration_recovers_the_generating_time_gap(road, atol_s, max_rmse_m):
    beta = el.eco_beta_for(1.4, 2.5, k_gap_per_s2=0.15, k_speed_per_s=0.6)
    _, truth = traffic.make_trip(road, 60.0, beta=beta, rng=np.random.default_rng(4), noise=False)
    cal = car_following.calibrate_window(
        truth.t_s, truth.gap_m, truth.leader_speed_mps, truth.speed_mps, dt_s=DT
    )
    assert cal.refused is None and cal.converged
    assert_allclose(cal.time_gap_s, 1.4, atol=atol_s)
    assert cal.rmse_gap_m < max_rmse_m


def test_driver_random_effects_change_the_fuel():
    b = np.array([0.5, 10.0, 0.05])
    kw = {"road": "rural", "duration_s": 120.0, "rng": None, "noise": False}
    _, base = traffic.make_trip(**kw)
    _, heavy = traffic.make_trip(random_effects=b, **kw)
    assert_allclose(heavy.speed_mps, base.speed_mps)  # the same driving ...
    assert heavy.fuel_l > 1.05 * base.fuel_l  # ... costs more for this driver


def test_canonical_csv_round_trip(tmp_path, trip):
    df, _ = trip
    path = traffic.write_canonical_csv(df, tmp_path / "trip.csv")
    back = pd.read_csv(path, index_col="t_s")
    assert list(back.columns) == list(df.columns)
    assert_allclose(back.to_numpy(), df.to_numpy(), rtol=1e-5, atol=1e-6)
