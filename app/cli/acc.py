"""``ecoleaf calibrate-acc DATA [--window-s 60] [--step-s S] [--format F] [--follower N] [--actuator-lag] [--json]``.

Learning mode of the human-like ACC (app.engine.car_following) over a trace any ingest reader understands: one
calibration per window (default one minute), with the implied time gap and stand-still gap, the replay's gap
RMSE, and the reason when a window is refused (not fitted) or flagged (fitted, not trusted: not physical,
unstable, oscillating, not identified, implausible); the summary's medians are over the accepted windows.
With ``--actuator-lag`` each window is also fitted with a first-order actuator lag at each of
``LAG_GRID_S`` and the likelihood says whether one belongs (``car_following.actuator_lag_profile``: the lag of
least cost, the likelihood ratio against none, ΔBIC).
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from app.cli.common import load_trace, print_json
from app.engine.car_following import AccCalibration, LagProfile, actuator_lag_trace, calibrate_trace
from app.ingest import READERS

REQUIRED = ("speed_mps", "leader_gap_m", "leader_rel_speed_mps")


def _median(values: list[float]) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.median(finite)) if finite else None


def summarise(cals: list[AccCalibration]) -> dict:
    """The ``summary`` block: medians over the accepted windows (neither refused nor flagged)."""
    fitted = [c for c in cals if c.refused is None]
    accepted = [c for c in fitted if c.flag is None]
    return {
        "median_time_gap_s": _median([c.time_gap_s for c in accepted]),
        "median_standstill_gap_m": _median([c.standstill_gap_m for c in accepted]),
        "median_rmse_m": _median([c.rmse_gap_m for c in accepted]),
        "n_windows": len(cals),
        "n_refused": len(cals) - len(fitted),
        "n_flagged": len(fitted) - len(accepted),
    }


def run(args: argparse.Namespace) -> int:
    options = {"follower": args.follower} if args.follower is not None else None
    trace = load_trace("calibrate-acc", args.data, json_output=args.json, format=args.format, options=options)
    if trace is None:
        return 2
    data = trace.data
    missing = [c for c in REQUIRED if c not in data.columns]
    if missing:
        print(
            f"ecoleaf calibrate-acc: {args.data} has no {', '.join(missing)}: ACC calibration needs the gap "
            "and relative speed of a leader",
            file=sys.stderr,
        )
        return 2
    t_s = data.index.to_numpy(dtype=float)
    v_f = data["speed_mps"].to_numpy(dtype=float)
    gap = data["leader_gap_m"].to_numpy(dtype=float)
    v_l = v_f + data["leader_rel_speed_mps"].to_numpy(dtype=float)
    try:
        cals = calibrate_trace(t_s, gap, v_l, v_f, window_s=args.window_s, step_s=args.step_s)
    except ValueError as exc:
        print(f"ecoleaf calibrate-acc: {exc}", file=sys.stderr)
        return 2
    summary = summarise(cals)
    lags: list[LagProfile | None] = [None] * len(cals)
    if args.actuator_lag:
        lags = actuator_lag_trace(t_s, gap, v_l, v_f, window_s=args.window_s, step_s=args.step_s)
        summary["actuator_lag"] = summarise_lags(lags)
    if args.json:
        windows = []
        for c, lag in zip(cals, lags, strict=True):
            row = c.to_dict()
            windows.append(
                {
                    "t_start_s": row["t_start_s"],
                    "beta": row["beta"],
                    "time_gap_s": row["time_gap_s"],
                    "standstill_gap_m": row["standstill_gap_m"],
                    "rmse_m": row["rmse_m"],
                    "refused": row["refused"],
                    "flag": row["flag"],
                    "rmse_speed_mps": row["rmse_speed_mps"],
                    "n": row["n"],
                    "converged": row["converged"],
                    "warnings": row["warnings"],
                    **({} if lag is None else {"actuator_lag": _lag_dict(lag)}),
                }
            )
        print_json({"windows": windows, "summary": summary})
        return 0
    print(f"{'t_start_s':>9}  {'time_gap_s':>10}  {'standstill_m':>12}  {'rmse_m':>7}  {'n':>5}  note")
    for c, lag in zip(cals, lags, strict=True):
        if c.refused is not None:
            print(f"{c.t_start_s:9.1f}  {'-':>10}  {'-':>12}  {'-':>7}  {c.n:5d}  refused: {c.refused}")
        else:
            lag_note = []
            if lag is not None and math.isfinite(lag.delta_bic):
                verdict = "belongs" if lag.belongs else "not needed"
                lag_note.append(
                    f"actuator lag {lag.best.actuator_lag_s:g} s (ΔBIC {lag.delta_bic:.0f}: {verdict}; "
                    f"time gap with it {lag.best.time_gap_s:.2f} s)"
                )
            note = "; ".join(([f"flagged: {c.flag}"] if c.flag else []) + list(c.warnings) + lag_note)
            print(
                f"{c.t_start_s:9.1f}  {c.time_gap_s:10.2f}  {c.standstill_gap_m:12.2f}  {c.rmse_gap_m:7.2f}  "
                f"{c.n:5d}  {note}"
            )

    def fmt(value: float | None, unit: str) -> str:
        return "n/a" if value is None else f"{value:.2f} {unit}"

    print(
        f"median time gap {fmt(summary['median_time_gap_s'], 's')}, median stand-still gap "
        f"{fmt(summary['median_standstill_gap_m'], 'm')}, "
        f"median gap RMSE {fmt(summary['median_rmse_m'], 'm')}; "
        f"{summary['n_windows']} windows, {summary['n_refused']} refused, {summary['n_flagged']} flagged"
    )
    if args.actuator_lag:
        lag = summary["actuator_lag"]
        print(
            f"actuator lag: belongs (ΔBIC < 0) in {lag['n_belongs']} of {lag['n_fitted']} fitted windows, median "
            f"lag {fmt(lag['median_lag_s'], 's')} where it does"
        )
    return 0


def _lag_dict(p: LagProfile) -> dict:
    def num(x: float) -> float | None:
        return float(x) if math.isfinite(x) else None

    return {
        "lag_s": p.best.actuator_lag_s,
        "time_gap_s": num(p.best.time_gap_s),
        "standstill_gap_m": num(p.best.standstill_gap_m),
        "rmse_m": num(p.best.rmse_gap_m),
        "l_ratio": num(p.l_ratio),
        "p_value": num(p.p_value),
        "delta_bic": num(p.delta_bic),
        "belongs": p.belongs,
    }


def summarise_lags(lags: list[LagProfile]) -> dict:
    """The summary of the windows' actuator-lag profiles: how many were fitted at no lag, in how many a lag
    belongs, and the median lag of those."""
    fitted = [p for p in lags if math.isfinite(p.delta_bic)]
    belongs = [p for p in fitted if p.belongs]
    return {
        "lags_s": list(lags[0].lags_s) if lags else [],
        "n_fitted": len(fitted),
        "n_belongs": len(belongs),
        "median_lag_s": _median([p.best.actuator_lag_s for p in belongs]),
    }


def _positive(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate-acc", help="calibrate the human-like ACC per window of a car-following trace"
    )
    p.add_argument(
        "data", help="trace file in any format `ecoleaf ingest` reads (needs gap and relative speed)"
    )
    p.add_argument("--window-s", type=_positive, default=60.0, help="window length [s] (default 60)")
    p.add_argument("--step-s", type=_positive, default=None, help="window step [s] (default = window)")
    p.add_argument("--format", choices=sorted(READERS), help="skip format detection")
    p.add_argument("--follower", type=int, help="OpenACC: position of the follower (2..n)")
    p.add_argument(
        "--actuator-lag",
        action="store_true",
        help="also fit each window with a first-order actuator lag (a grid of lags) and say by likelihood "
        "whether one belongs",
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)
