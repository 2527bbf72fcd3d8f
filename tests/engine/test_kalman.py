"""Kalman filter / RTS smoother of car-following kinematics, on synthetic truth and on OpenACC."""


import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose

from app.engine.kalman import (
    DEFAULT_NOISE,
    KalmanNoise,
    filter_kinematics,
    innovation_loglik,
    smooth_kinematics,
    tune_noise,
)
from tests.shared_data import SHARED_DATA

OPENACC = SHARED_DATA / "openacc-zalazone/dynamic_part8.csv"
DT = 0.1
SD = {"gap": 0.5, "rel": 0.3, "speed": 0.2, "acc": 0.15}


def _truth(n=3000, seed=0):
    t = np.arange(n) * DT
    a_l = 0.6 * np.sin(t / 7.0) + 0.3 * np.sin(t / 3.1 + 0.5)
    a_f = 0.5 * np.sin(t / 6.0 + 1.0) + 0.25 * np.sin(t / 2.3)
    v_l = 20.0 + np.cumsum(a_l) * DT
    v_f = 19.0 + np.cumsum(a_f) * DT
    gap = np.empty(n)
    gap[0] = 30.0
    # exact integral of the piecewise-linear speeds
    gap[1:] = 30.0 + np.cumsum(0.5 * ((v_l - v_f)[1:] + (v_l - v_f)[:-1]) * DT)
    rng = np.random.default_rng(seed)
    meas = {
        "gap_m": gap + rng.normal(0, SD["gap"], n),
        "rel_speed_mps": (v_l - v_f) + rng.normal(0, SD["rel"], n),
        "speed_mps": v_f + rng.normal(0, SD["speed"], n),
        "acc_mps2": a_f + rng.normal(0, SD["acc"], n),
    }
    truth = {"gap_m": gap, "v_f_mps": v_f, "a_f_mps2": a_f, "v_l_mps": v_l, "a_l_mps2": a_l}
    return t, truth, meas


NOISE = KalmanNoise(jerk_psd_follower=0.02, jerk_psd_leader=0.02, sd_gap_m=SD["gap"],
                    sd_rel_speed_mps=SD["rel"], sd_speed_mps=SD["speed"], sd_acc_mps2=SD["acc"])


def _rmse(a, b):
    return float(np.sqrt(np.nanmean((np.asarray(a) - b) ** 2)))


def test_smoothed_error_well_below_raw_noise():
    t, truth, meas = _truth()
    k = smooth_kinematics(t, **meas, noise=NOISE)
    assert _rmse(k.gap_m, truth["gap_m"]) < 0.3 * SD["gap"]
    assert _rmse(k.v_f_mps, truth["v_f_mps"]) < 0.3 * SD["speed"]
    assert _rmse(k.v_l_mps - k.v_f_mps, truth["v_l_mps"] - truth["v_f_mps"]) < 0.3 * SD["rel"]
    assert _rmse(k.a_f_mps2, truth["a_f_mps2"]) < 0.5 * SD["acc"]
    # the leader's acceleration is never measured, yet it is recovered from gap and relative speed
    assert _rmse(k.a_l_mps2, truth["a_l_mps2"]) < 0.15
    # the posterior SD is honest: the actual speed error is within a factor of 2 of it
    ratio = _rmse(k.v_f_mps, truth["v_f_mps"]) / float(np.mean(k.v_f_sd_mps))
    assert 0.5 < ratio < 2.0
    assert k.smoothed and not k.gap_m.flags.writeable


def test_smoother_beats_filter():
    t, truth, meas = _truth()
    f = filter_kinematics(t, **meas, noise=NOISE)
    s = smooth_kinematics(t, **meas, noise=NOISE)
    assert _rmse(s.gap_m, truth["gap_m"]) < _rmse(f.gap_m, truth["gap_m"])
    assert _rmse(s.a_f_mps2, truth["a_f_mps2"]) < _rmse(f.a_f_mps2, truth["a_f_mps2"])
    assert f.loglik == s.loglik == innovation_loglik(t, **meas, noise=NOISE)


def test_speeds_integrate_to_gaps():
    t, _, meas = _truth()
    k = smooth_kinematics(t, **meas, noise=NOISE)
    rel = k.v_l_mps - k.v_f_mps
    for start in range(0, 2400, 300):
        stop = start + 600  # 60 s windows
        integral = np.trapezoid(rel[start:stop + 1], t[start:stop + 1])
        assert abs((k.gap_m[stop] - k.gap_m[start]) - integral) < 0.15
    # the raw relative speed does not: its integral drifts from the raw gap difference by metres
    raw = meas["rel_speed_mps"]
    drift = abs(np.trapezoid(raw[:2401], t[:2401]) - (meas["gap_m"][2400] - meas["gap_m"][0]))
    assert drift > 0.3


def test_causal_filter_uses_no_future_data():
    t, _, meas = _truth(n=1500)
    base = filter_kinematics(t, **meas, noise=NOISE, leader_hold_s=0.0)
    perturbed = {k: v.copy() for k, v in meas.items()}
    for v in perturbed.values():
        v[800:] += 5.0
    pert = filter_kinematics(t, **perturbed, noise=NOISE, leader_hold_s=0.0)
    for name in ("gap_m", "v_f_mps", "a_f_mps2", "v_l_mps", "a_l_mps2", "gap_sd_m"):
        assert np.array_equal(getattr(base, name)[:800], getattr(pert, name)[:800]), name
    assert not np.allclose(base.gap_m[800:], pert.gap_m[800:])
    # the smoother, by contrast, does look ahead
    s0 = smooth_kinematics(t, **meas, noise=NOISE)
    s1 = smooth_kinematics(t, **perturbed, noise=NOISE)
    assert not np.allclose(s0.gap_m[790:800], s1.gap_m[790:800])


def test_nan_gaps_bridged_and_long_losses_masked():
    t, truth, meas = _truth()
    rng = np.random.default_rng(3)
    meas = {k: v.copy() for k, v in meas.items()}
    drop = rng.random(t.size) < 0.3
    meas["gap_m"][drop] = np.nan
    meas["rel_speed_mps"][drop] = np.nan
    meas["speed_mps"][rng.random(t.size) < 0.2] = np.nan
    meas["gap_m"][1000:1010] = meas["rel_speed_mps"][1000:1010] = np.nan        # 1 s: bridged
    meas["gap_m"][2000:2150] = meas["rel_speed_mps"][2000:2150] = np.nan        # 15 s: leader lost
    k = smooth_kinematics(t, **meas, noise=NOISE, leader_hold_s=2.0)
    assert np.isfinite(k.gap_m[1000:1010]).all()
    assert np.isnan(k.gap_m[2001:2149]).all() and np.isnan(k.v_l_mps[2001:2149]).all()
    assert np.isfinite(k.v_f_mps).all() and np.isfinite(k.a_f_mps2).all()
    ok = np.isfinite(k.gap_m)
    assert _rmse(k.gap_m[ok], truth["gap_m"][ok]) < 0.35 * SD["gap"]
    assert _rmse(k.v_f_mps, truth["v_f_mps"]) < 0.35 * SD["speed"]


def test_follower_only():
    t, truth, meas = _truth()
    k = smooth_kinematics(t, speed_mps=meas["speed_mps"], noise=NOISE)
    assert np.isnan(k.gap_m).all() and np.isnan(k.a_l_mps2).all()
    assert _rmse(k.v_f_mps, truth["v_f_mps"]) < 0.3 * SD["speed"]
    assert _rmse(k.a_f_mps2, truth["a_f_mps2"]) < 0.15
    # masking the leader decouples it exactly: the follower estimate is the same as with a leader whose
    # measurements are all missing
    k2 = smooth_kinematics(t, gap_m=np.full(t.size, np.nan), speed_mps=meas["speed_mps"], noise=NOISE)
    assert_allclose(k2.v_f_mps, k.v_f_mps, rtol=0, atol=1e-12)


def test_tune_noise_recovers_measurement_noise():
    t, _, meas = _truth(n=3000, seed=7)
    res = tune_noise(t, **meas, initial=DEFAULT_NOISE)
    assert res.converged, res.message
    assert_allclose(res.noise.sd_gap_m, SD["gap"], rtol=0.1)
    assert_allclose(res.noise.sd_rel_speed_mps, SD["rel"], rtol=0.1)
    assert_allclose(res.noise.sd_speed_mps, SD["speed"], rtol=0.1)
    assert_allclose(res.noise.sd_acc_mps2, SD["acc"], rtol=0.1)
    assert res.loglik >= innovation_loglik(t, **meas, noise=NOISE) - 1e-6


@pytest.mark.skipif(not OPENACC.exists(), reason="shared OpenACC data not present")
def test_defaults_tuned_on_openacc():
    df = pd.read_csv(OPENACC, skiprows=5)
    t = df["Time"].to_numpy(float)
    gap = df["IVS1"].to_numpy(float)
    v_l, v_f = df["Speed1"].to_numpy(float), df["Speed2"].to_numpy(float)
    res = tune_noise(t, gap_m=gap, rel_speed_mps=v_l - v_f, speed_mps=v_f)
    assert res.converged, res.message
    # the defaults' jerk intensities are those of this platoon (ACC followers) within a factor of 3
    assert 1 / 3 < res.noise.jerk_psd_follower / DEFAULT_NOISE.jerk_psd_follower < 3
    assert 1 / 3 < res.noise.jerk_psd_leader / DEFAULT_NOISE.jerk_psd_leader < 3
    assert 0.5 < res.noise.sd_rel_speed_mps / DEFAULT_NOISE.sd_rel_speed_mps < 2
    k = smooth_kinematics(t, gap_m=gap, rel_speed_mps=v_l - v_f, speed_mps=v_f)
    assert _rmse(k.gap_m, gap) < 0.2 and _rmse(k.v_f_mps, v_f) < 0.1


@pytest.mark.skipif(not OPENACC.exists(), reason="shared OpenACC data not present")
def test_openacc_speeds_integrate_to_measured_gaps():
    df = pd.read_csv(OPENACC, skiprows=5)
    t = df["Time"].to_numpy(float)
    gap = df["IVS1"].to_numpy(float)
    v_l, v_f = df["Speed1"].to_numpy(float), df["Speed2"].to_numpy(float)
    k = smooth_kinematics(t, gap_m=gap, rel_speed_mps=v_l - v_f, speed_mps=v_f)
    raw_err, smooth_err = [], []
    for start in range(0, t.size - 600, 300):  # 60 s windows
        stop = start + 600
        seg = slice(start, stop + 1)
        raw_err.append(abs(gap[stop] - gap[start] - np.trapezoid((v_l - v_f)[seg], t[seg])))
        smooth_err.append(abs(k.gap_m[stop] - k.gap_m[start]
                              - np.trapezoid((k.v_l_mps - k.v_f_mps)[seg], t[seg])))
    # the measured GPS speeds drift from the measured gap by metres per minute; the smoothed ones do not,
    # while the smoothed gap stays within decimetres of the measured one
    assert max(raw_err) > 2.0
    assert max(smooth_err) < 0.01
    assert _rmse(k.gap_m, gap) < 0.15


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"t_s": np.array([0.0, 0.0, 0.1])}, "t_s"),
    ({"speed_mps": np.ones(2)}, "speed_mps"),
    ({"speed_mps": None}, "speed_mps or acc_mps2"),
    ({"leader_hold_s": -1.0}, "leader_hold_s"),
])
def test_bad_input(kwargs, match):
    args = {"t_s": np.arange(3) * 0.1, "speed_mps": np.ones(3)} | kwargs
    with pytest.raises(ValueError, match=match):
        smooth_kinematics(**args)
    with pytest.raises(ValueError, match="sd_gap_m"):
        KalmanNoise(sd_gap_m=0.0)


def test_irregular_phone_rate_sampling():
    # a phone OBD app: 2-5 Hz with jitter; the transition and process noise follow each step's own dt
    rng = np.random.default_rng(11)
    t = np.cumsum(rng.uniform(0.2, 0.5, 1200))
    a_f = 0.5 * np.sin(t / 6.0 + 1.0) + 0.25 * np.sin(t / 2.3)
    # speed as the exact integral of a_f
    v_f = 15.0 + (-6.0 * 0.5 * np.cos(t / 6.0 + 1.0) - 2.3 * 0.25 * np.cos(t / 2.3)) \
        - (-6.0 * 0.5 * np.cos(t[0] / 6.0 + 1.0) - 2.3 * 0.25 * np.cos(t[0] / 2.3))
    k = smooth_kinematics(t, speed_mps=v_f + rng.normal(0, SD["speed"], t.size), noise=NOISE)
    assert _rmse(k.v_f_mps, v_f) < 0.4 * SD["speed"]
    assert _rmse(k.a_f_mps2[20:-20], a_f[20:-20]) < 0.1
