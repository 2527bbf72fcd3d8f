"""ecoleaf calibrate-vehicle and ecoleaf score --vehicle-calibration / --self-calibrate."""

import json

from app.cli import main
from tests.samples import SAMPLES

LONG = str(SAMPLES / "carscanner-volvo-v40/2019-03-06 07-14-35.csv")
SHORT = str(SAMPLES / "carscanner-volvo-v40/2019-03-22 07-20-09.csv")


def test_calibrate_vehicle_json_and_score_with_it(tmp_path, capsys):
    out = tmp_path / "volvo.json"
    assert main(["calibrate-vehicle", LONG, SHORT, "--fuel", "diesel", "--out", str(out), "--json"]) == 0
    body = json.loads(capsys.readouterr().out)
    assert body["status"] == "provisional" and body["fuel_type"] == "diesel"
    assert body["signals"] == ["pedal", "rpm", "speed"]
    fm = body["fuel_model"]
    assert fm["formula"].startswith("q ~") and fm["fixed_effects"] and fm["aic_vs_m42"] is not None
    assert {c["name"] for c in fm["candidates"]} >= {"m42", "power", "power_linear"}
    assert body["dynamics"]["fuel_type"]["source"] == "given"
    assert all({"value", "source"} <= set(v) for v in body["dynamics"].values())
    assert body["dynamics"]["gear_ratios"]["source"] == "fitted"
    rep = body["replay_error"]
    assert {"trip_pct", "minute_median_abs_pct"} <= set(rep) and len(rep["per_trip_pct"]) == 2
    assert body["n_minutes"] > 25

    assert main(["score", SHORT, "--vehicle-calibration", str(out), "--json"]) == 0
    scored = json.loads(capsys.readouterr().out)
    assert all({"model_ratio", "provisional", "calibration_version"} <= set(m) for m in scored["minutes"])
    assert all(m["provisional"] for m in scored["minutes"])
    assert "replay_error_pct" in scored["totals"]


def test_score_self_calibrate_is_opt_in(capsys):
    assert main(["score", SHORT, "--json"]) == 0
    plain = json.loads(capsys.readouterr().out)
    assert "replay_error_pct" not in plain["totals"]
    assert main(["score", SHORT, "--self-calibrate", "--json"]) == 0
    own = json.loads(capsys.readouterr().out)
    assert all(m["provisional"] for m in own["minutes"])
    assert own["totals"]["provisional"] is True


def test_bad_calibration_file_is_refused(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert main(["score", SHORT, "--vehicle-calibration", str(bad)]) == 2
    assert "vehicle calibration lacks" in capsys.readouterr().err


def test_a_can_logs_gnss_grade_through_dbc_meets_the_replay_target(tmp_path, capsys):
    """The issue's replay target through the commands a user runs: the CAN capture's two drives (petrol, fuel by
    speed density), each replayed by a calibration of the other, with the logger's GNSS/IMU frames decoded by
    ``--dbc`` (the road grade) and without (flat). Measured −1.4 / +1.2 % per trip and 3.3 % per minute with the
    DBC; −8.1 / +9.2 % and 17.0 % without."""
    captures = sorted(str(p) for p in (SAMPLES / "obd-can-capture").glob("*.log"))
    dbc = str(SAMPLES / "obd-can-capture" / "canedge_gnss_imu.dbc")
    base = ["calibrate-vehicle", *captures, "--fuel", "petrol", "--displacement-l", "1.4", "--json"]
    assert main([*base, "--dbc", dbc, "--out", str(tmp_path / "can.json")]) == 0
    graded = json.loads(capsys.readouterr().out)
    assert graded["signals"] == ["grade", "pedal", "rpm", "speed"]
    assert all(abs(e) < 5.0 for e in graded["replay_error"]["per_trip_pct"]), graded["replay_error"]
    assert graded["replay_error"]["minute_median_abs_pct"] < 10.0
    assert main(base) == 0
    flat = json.loads(capsys.readouterr().out)
    assert "grade" not in flat["signals"]
    assert max(abs(e) for e in flat["replay_error"]["per_trip_pct"]) > 5.0, flat["replay_error"]

    # scoring a drive with that calibration and the same DBC: the eco-driver drives the same hills
    assert main(["score", captures[1], "--fuel", "petrol", "--displacement-l", "1.4", "--dbc", dbc,
                 "--vehicle-calibration", str(tmp_path / "can.json"), "--json"]) == 0  # fmt: skip
    scored = json.loads(capsys.readouterr().out)
    assert scored["grade_source"] == "logged"
    assert abs(scored["totals"]["replay_error_pct"]) < 5.0, scored["totals"]
