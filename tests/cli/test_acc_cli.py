"""`ecoleaf calibrate-acc` on the OpenACC platoon file and on a synthetic canonical CSV with known truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from app.cli import main
from app.engine import car_following as cf
from tests.samples import SAMPLES

OPENACC = SAMPLES / "openacc-zalazone/dynamic_part8.csv"


def test_calibrate_acc_json_on_openacc(capsys):
    assert main(["calibrate-acc", str(OPENACC), "--format", "openacc", "--follower", "5", "--json"]) == 0
    body = json.loads(capsys.readouterr().out)
    windows, summary = body["windows"], body["summary"]
    assert [w["t_start_s"] for w in windows] == pytest.approx([0, 60, 120, 180, 240, 300, 360, 420])
    assert summary["n_windows"] == 8 and summary["n_refused"] == 1
    assert windows[-1]["refused"].startswith("too few contiguous") and windows[-1]["beta"] is None
    fitted = [w for w in windows if w["refused"] is None]
    assert all(len(w["beta"]) == 4 for w in fitted)
    # the summary is the median of the accepted (not flagged) windows it lists
    accepted = [w for w in fitted if w["flag"] is None]
    assert summary["n_flagged"] == len(fitted) - len(accepted) and accepted
    assert summary["median_time_gap_s"] == pytest.approx(np.median([w["time_gap_s"] for w in accepted]))
    assert summary["median_rmse_m"] == pytest.approx(np.median([w["rmse_m"] for w in accepted]))
    assert 1.0 <= summary["median_time_gap_s"] <= 2.5 and summary["median_rmse_m"] < 3.0
    for w in fitted:  # β and the reported equilibrium agree
        t_gap, s0 = cf.implied_equilibrium(w["beta"])
        assert t_gap == pytest.approx(w["time_gap_s"]) and s0 == pytest.approx(w["standstill_gap_m"])


def test_calibrate_acc_actuator_lag_json_on_openacc(capsys):
    # the OpenACC follower 5 (a commercial ACC): the likelihood wants a lag in 6 of its 7 fitted minutes,
    # 0.2-1.0 s (median 0.25 s), and none in the minute whose fit is not physical anyway
    argv = [
        "calibrate-acc",
        str(OPENACC),
        "--format",
        "openacc",
        "--follower",
        "5",
        "--actuator-lag",
        "--json",
    ]
    assert main(argv) == 0
    body = json.loads(capsys.readouterr().out)
    windows, lag = body["windows"], body["summary"]["actuator_lag"]
    assert lag["lags_s"][0] == 0.0 and lag["n_fitted"] == 7 and lag["n_belongs"] >= 5
    assert 0.1 <= lag["median_lag_s"] <= 1.0
    for w in windows[:-1]:
        a = w["actuator_lag"]
        assert a["belongs"] == (a["delta_bic"] < 0) and a["lag_s"] in lag["lags_s"]
        assert (a["lag_s"] > 0) == (a["l_ratio"] > 0)  # no lag: the ratio against no lag is 0
    assert "actuator_lag" in windows[-1] and windows[-1]["actuator_lag"]["delta_bic"] is None  # refused


def _synthetic_csv(path: Path) -> None:
    rng = np.random.default_rng(4)
    n = 1800
    t = np.arange(n) * 0.1
    v_l = 17.0 + 2.5 * np.sin(2 * np.pi * t / 27.0) + 1.0 * np.sin(2 * np.pi * t / 8.5)
    beta = cf.beta_from_physical(1.3, 3.5, 0.15, 0.5)
    run = cf.simulate_follower(beta, cf.AccLimits(), t, v_l, v_f0_mps=17.0, gap0_m=26.0)
    frame = pd.DataFrame(
        {
            "t_s": t,
            "speed_mps": run.speed_mps + rng.normal(0, 0.03, n),
            "leader_gap_m": run.gap_m + rng.normal(0, 0.1, n),
            "leader_rel_speed_mps": v_l - run.speed_mps,
        }
    )
    frame.to_csv(path, index=False)


def test_calibrate_acc_recovers_truth_from_a_canonical_csv(tmp_path, capsys):
    path = tmp_path / "follow.csv"
    _synthetic_csv(path)
    assert main(["calibrate-acc", str(path), "--json", "--window-s", "60"]) == 0
    summary = json.loads(capsys.readouterr().out)["summary"]
    assert summary["n_windows"] == 3 and summary["n_refused"] == 0
    assert summary["median_time_gap_s"] == pytest.approx(1.3, abs=0.1)
    assert summary["median_standstill_gap_m"] == pytest.approx(3.5, abs=0.8)
    # the plain table names every window and the summary line
    assert main(["calibrate-acc", str(path), "--window-s", "30"]) == 0
    out = capsys.readouterr().out
    assert "time_gap_s" in out and "6 windows, 0 refused" in out


def test_calibrate_acc_rejects_a_trace_without_leader(tmp_path, capsys):
    path = tmp_path / "solo.csv"
    pd.DataFrame({"t_s": np.arange(100) * 0.1, "speed_mps": np.full(100, 10.0)}).to_csv(path, index=False)
    assert main(["calibrate-acc", str(path)]) == 2
    assert "leader_gap_m" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # a usage error (2) naming the option, not any exit (--help is 0)
        main(["calibrate-acc", str(path), "--window-s", "-5"])
    assert exc.value.code == 2
    assert "argument --window-s: must be a positive number, got '-5'" in capsys.readouterr().err
