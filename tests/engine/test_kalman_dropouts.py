"""Leader changes across a radar dropout: the gap after it is tested against the gap before it (kalman.py
module docstring), with the relative speed integrated over the dropout and an allowance for the stretches
where it is not measured."""

from __future__ import annotations

import numpy as np
import pytest

from app.engine import kalman
from app.engine.kalman import filter_kinematics, smooth_kinematics
from app.engine.synth import traffic
from tests.engine.test_kalman import NOISE, _cut_in_truth

DT = 0.1


def _changes(run, t, meas, **kw) -> list[int]:
    return np.flatnonzero(run(t, **meas, noise=NOISE, **kw).leader_change).tolist()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cut_in_during_a_dropout_is_found_at_the_first_gap_after_it(seed):
    """B cuts in at sample 300 (a 14 m jump) while the radar has no target for 1 s (samples 295-304)."""
    t, truth, meas = _cut_in_truth(seed)
    for key in ("gap_m", "rel_speed_mps"):
        meas[key][295:305] = np.nan
    for run in (smooth_kinematics, filter_kinematics):
        assert _changes(run, t, meas) == [305, 600], run.__name__
    # the smoother keeps each leader apart: right after the dropout the leader speed is B's, not a blend
    k = smooth_kinematics(t, **meas, noise=NOISE)
    after = slice(305, 325)
    assert np.max(np.abs(k.v_l_mps[after] - truth["v_l_mps"][after])) < 0.5
    bridged = smooth_kinematics(t, **meas, noise=NOISE, cut_in_gap_m=None)  # what the test prevents
    assert np.max(np.abs(bridged.v_l_mps[after] - truth["v_l_mps"][after])) > 1.0


def test_a_dropout_longer_than_the_hold_is_a_new_segment_not_a_change():
    t, _, meas = _cut_in_truth(0)
    for key in ("gap_m", "rel_speed_mps"):
        meas[key][290:315] = np.nan  # 2.5 s > leader_hold_s = 2 s
    k = smooth_kinematics(t, **meas, noise=NOISE)
    assert np.flatnonzero(k.leader_change).tolist() == [600]
    assert np.isnan(k.gap_m[290:315]).all() and np.isfinite(k.gap_m[315:]).all()


def _braking_leader(n: int = 300):
    """One leader, 20 m ahead; from t = 10 s it brakes so the relative speed falls at 3 m/s² for 1.8 s."""
    t = np.arange(n) * DT
    a_rel = np.where((t >= 10.0) & (t < 11.8), -3.0, 0.0)
    rel = np.cumsum(a_rel) * DT
    gap = 20.0 + np.concatenate([[0.0], np.cumsum(0.5 * (rel[1:] + rel[:-1]) * DT)])
    rng = np.random.default_rng(5)
    meas = {
        "gap_m": gap + rng.normal(0, 0.15, n),
        "rel_speed_mps": rel + rng.normal(0, 0.05, n),
        "speed_mps": np.full(n, 20.0) + rng.normal(0, 0.1, n),
    }
    return t, gap, meas


def test_same_leader_braking_through_a_dropout_is_not_a_change():
    t, gap, meas = _braking_leader()
    assert gap[100] - gap[118] > 4.5  # the gap closes by 4.9 m while the radar sees nothing
    lost = {k: v.copy() for k, v in meas.items()}
    for key in ("gap_m", "rel_speed_mps"):
        lost[key][101:118] = np.nan  # gap and relative speed lost for 1.7 s: the allowance covers it
    assert _changes(smooth_kinematics, t, lost) == []
    only_gap = {k: v.copy() for k, v in meas.items()}
    only_gap["gap_m"][101:118] = np.nan  # relative speed still measured: its integral explains the gap
    assert _changes(smooth_kinematics, t, only_gap) == []
    # ... and with the relative speed measured, a 4 m jump (a car slipping in close) is found
    only_gap["gap_m"][118:] -= 4.0
    assert _changes(smooth_kinematics, t, only_gap) == [118]


def test_the_allowance_grows_with_the_unmeasured_stretch():
    """The test at one sample, by hand: r = z_k − z_j − ∫rel, threshold max(floor, 5σ) + 4·(Στ_end²/2 + Στ_in²/8)."""
    t = np.arange(12) * DT
    z = np.full((12, 4), np.nan)
    z[0, :2] = (20.0, 1.0)  # gap, rel at t = 0
    z[4, 1] = 1.0  # rel measured once inside the dropout, at t = 0.4
    z[11, 0] = 20.0 + 1.1 + 3.0  # t = 1.1, no rel: 1.1 m from the held relative speed, 3 m unexplained
    sd_gap, sd_rel = 0.3, 0.2
    # rel stretches: 0 -> 0.4 s bridged between two measurements (0.4²/8), 0.4 -> 1.1 s held to the end (0.7²/2)
    bound = 0.4**2 / 8 + 0.7**2 / 2
    sigma = np.sqrt(2 * sd_gap**2 + 1.1**2 * sd_rel**2 / 2)  # n_rel = 2
    threshold = max(2.5, 5 * sigma) + 4.0 * bound  # 2.5 + 1.06 m
    assert 3.0 < threshold  # so the 3 m jump is within the allowance here ...
    got = kalman._leader_changes(t, z, sd_gap, sd_rel, 2.5, 2.0)
    assert not got.any()
    z[11, 0] += threshold - 3.0 + 0.01  # ... and just past it, a change
    assert np.flatnonzero(kalman._leader_changes(t, z, sd_gap, sd_rel, 2.5, 2.0)).tolist() == [11]
    assert not kalman._leader_changes(t, z, sd_gap, sd_rel, 2.5, 1.0).any()  # 1.1 s > hold: no test


@pytest.mark.parametrize("road", traffic.ROADS)
def test_no_false_changes_with_frequent_dropouts(road):
    """Genuine following with 30 dropouts of 0.2-1.8 s per ten minutes (half of them losing the relative
    speed too): zero detections (measured: zero over 3 seeds on every road)."""
    for seed in (1, 2):
        df, _ = traffic.make_trip(road, 600.0, rng=np.random.default_rng(seed))
        t = df.index.to_numpy(float)
        gap = df["leader_gap_m"].to_numpy().copy()
        rel = df["leader_rel_speed_mps"].to_numpy().copy()
        rng = np.random.default_rng(100 + seed)
        for start in rng.integers(50, t.size - 50, 30):
            length = int(rng.integers(2, 19))
            gap[start : start + length] = np.nan
            if rng.random() < 0.5:
                rel[start : start + length] = np.nan
        k = smooth_kinematics(
            t,
            gap_m=gap,
            rel_speed_mps=rel,
            speed_mps=df["speed_mps"].to_numpy(),
            acc_mps2=df["acc_mps2"].to_numpy(),
        )
        assert not k.leader_change.any(), (road, seed, np.flatnonzero(k.leader_change))
