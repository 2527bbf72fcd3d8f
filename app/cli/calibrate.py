"""``ecoleaf calibrate-vehicle DATA [DATA ...] [--fuel diesel|petrol] [--displacement-l L] [--dbc FILE] [--mass-kg KG]
[--out FILE] [--json]``.

Calibrates one vehicle from its own trips (``app.engine.calibration``): the fuel model on the signals it
logs (candidates chosen by BIC, reported against model 42), its longitudinal parameters (each with its
source), status ``calibrated``/``provisional``. ``replay_error`` is measured on data not used to fit:
with several files each trip is replayed by a calibration of the others (leave one trip out); with one
file, each of 4 time blocks by a calibration of the other three. ``--displacement-l`` lets a petrol log without a
fuel rate get one from its manifold pressure; ``--dbc`` decodes a CAN log's logger or manufacturer signals (a
GNSS altitude or pitch: the road grade, which the fit and the replay both use). ``--out`` writes the calibration
JSON that ``ecoleaf score --vehicle-calibration`` reads. The JSON output has ``status``, ``version``, ``fuel_type``,
``base_profile``, ``signals``, ``fuel_model`` {name, formula, fixed_effects, aic, bic, aic_vs_m42,
aic_vs_fleet_m42, candidates, lrt}, ``dynamics`` {parameter: {value, source, unit, note}},
``replay_error`` {trip_pct, minute_median_abs_pct, held_out}, ``n_minutes`` and ``warnings``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from app.cli.common import load_trace, print_json
from app.ingest import FUELS


def _held_out(traces, fuel_sources, options) -> dict:
    from app.engine import calibration as cal

    if len(traces) == 1:
        cv = cal.block_cross_validation(traces[0], blocks=4, **options)
        return {
            "method": "4 time blocks of the one trip, each replayed by a calibration of the other three",
            "trip_pct": cv["trip_pct"],
            "block_pct": [b["trip_pct"] for b in cv["blocks"]],
            "minute_median_abs_pct": cv["minute_median_abs_pct"],
        }
    errors, minutes, obs, pred = [], [], 0.0, 0.0
    for j in range(len(traces)):
        rest = [t for i, t in enumerate(traces) if i != j]
        src = [s for i, s in enumerate(fuel_sources) if i != j]
        c = cal.calibrate_vehicle(rest, fuel_sources=src, **options)
        r = cal.replay_error(c, traces[j])
        errors.append(r["trip_pct"])
        minutes += r["minutes_pct"]
        obs += r["observed_l"]
        pred += r["predicted_l"]
    return {
        "method": "each trip replayed by a calibration of the other trips",
        "trip_pct": 100.0 * (pred - obs) / obs if obs > 0 else math.nan,
        "per_trip_pct": errors,
        "minute_median_abs_pct": float(np.median(np.abs(minutes))) if minutes else math.nan,
    }


def summary(c, replay: dict | None) -> dict:
    """The report of a calibration (module docstring)."""
    fits = {f["name"]: f for f in c.candidates["fits"]}
    chosen = fits[c.candidates["chosen"]]
    return {
        "status": c.status,
        "version": c.version,
        "fuel_type": c.fuel_type,
        "base_profile": c.base_profile,
        "signals": sorted(c.stats.signals),
        "fuel_model": {
            "name": chosen["name"],
            "formula": chosen["formula"],
            "fixed_effects": chosen["fixed_effects"],
            "random_sd_mlps": c.fuel_model.random_sd,
            "aic": chosen["aic"],
            "bic": chosen["bic"],
            "aic_vs_m42": c.candidates["delta_aic_vs_reference"],
            "m42_reference": c.candidates["reference"],
            "aic_vs_fleet_m42": c.candidates["delta_aic_vs_fleet_m42"],
            "rule": c.candidates["rule"],
            "candidates": [
                {k: f[k] for k in ("name", "formula", "aic", "bic", "eligible", "why_not")}
                for f in c.candidates["fits"]
            ],
            "lrt": c.candidates["lrt"],
        },
        "dynamics": dict(c.dynamics),
        "replay_error": replay,
        "n_minutes": c.n_minutes,
        "warnings": list(c.warnings),
    }


def run(args: argparse.Namespace) -> int:
    from app.engine import calibration as cal

    options: dict[str, object] = {} if args.fuel is None else {"fuel_type": args.fuel}
    if args.displacement_l is not None:
        options["displacement_l"] = args.displacement_l
    traces, sources, segments = [], [], []
    for path in args.data:
        trace = load_trace("calibrate-vehicle", path, json_output=args.json, dbc=args.dbc, options=options)
        if trace is None:
            return 2
        traces.append(trace.data)
        sources.append(trace.meta.fuel_source)
        segments.append([(s.t_start_s, s.t_end_s) for s in trace.meta.segments] or None)
    cal_options = {"fuel_type": args.fuel, "mass_kg": args.mass_kg}
    try:
        c = cal.calibrate_vehicle(traces, segments=segments, fuel_sources=sources, **cal_options)
        replay = _held_out(traces, sources, cal_options)
    except ValueError as exc:
        print(f"ecoleaf calibrate-vehicle: {exc}", file=sys.stderr)
        return 2
    c = c.with_replay(replay)
    if args.out:
        Path(args.out).write_text(json.dumps(_json_ready(c.to_dict()), indent=1, allow_nan=False))
    body = summary(c, replay)
    if args.json:
        print_json(body)
        return 0
    fm = body["fuel_model"]
    print(
        f"vehicle calibration {c.version}: {c.status}, {c.n_minutes:.0f} minutes, {c.fuel_type}, from {c.base_profile}"
    )
    print(f"signals: {', '.join(body['signals'])}")
    print(f"fuel model {fm['name']}: {fm['formula']}  (AIC {fm['aic']:.1f}; vs model 42 {fm['aic_vs_m42']})")
    for k, v in body["dynamics"].items():
        print(f"  {k}: {v['value']} [{v['source']}]")
    print(
        f"replay error (held out): trip {replay['trip_pct']:+.2f} %, "
        f"per-minute median |error| {replay['minute_median_abs_pct']:.1f} %"
    )
    for w in c.warnings:
        print(f"warning: {w}")
    return 0


def _json_ready(value):
    from app.serialize import json_safe

    return json_safe(value)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate-vehicle",
        help="calibrate a vehicle (fuel model, gears, idle, road load) from its own trips",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("data", nargs="+", help="trace files of one vehicle (any format app.ingest reads)")
    p.add_argument(
        "--fuel", choices=sorted(FUELS), default=None, help="the vehicle's fuel (default: inferred)"
    )
    p.add_argument(
        "--displacement-l",
        dest="displacement_l",
        type=float,
        default=None,
        help="engine displacement [l]: a petrol log's fuel rate from its manifold pressure",
    )
    p.add_argument("--dbc", default=None, help="DBC file for a CAN log's manufacturer or logger signals")
    p.add_argument("--mass-kg", dest="mass_kg", type=float, default=None, help="known mass [kg]")
    p.add_argument("--out", default=None, help="write the calibration JSON here")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)
