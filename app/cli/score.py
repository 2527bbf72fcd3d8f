"""``ecoleaf score DATA [--vehicle PROFILE] [--fuel petrol|diesel] [--displacement-l L] [--fuel-model FILE] [--format F]
[--dbc FILE] [--vehicle-calibration FILE | --self-calibrate] [--json]``: offline scoring.

DATA is any format ``app.ingest`` reads. ``--fuel-model`` is the JSON of a fitted model as printed by
``ecoleaf fit-model --json`` (``formula``, ``fixed_effects``, ``random_sd`` and optionally ``random_cor``
and ``sigma``); without it the thesis default model (42) is used. ``--fuel`` and ``--displacement-l`` (default:
the vehicle profile's) let a file without a fuel rate get one from its intake air (petrol: MAF or manifold
pressure). ``--dbc`` decodes a CAN log's manufacturer or logger signals (a GNSS altitude or pitch gives the road
grade both drivers drive on, ``app.ingest.grade``). The JSON output has ``fuel_source`` (where the observed fuel
comes from), ``grade_source`` (where the road grade comes from: ``logged``, ``altitude``, ``none``), ``minutes``
[{index, t_start_s, observed_l, eco_l, ratio, leaf, reason, fuel_source}], ``totals`` {observed_l, eco_l,
distance_km, segments, green, yellow, red, unscored} and ``segments`` [{t_start_s, t_end_s, distance_km, fuel_l}]
(the stretches of continuous recording ingest found; minutes restart at each, and ``distance_km`` is their sum).
``--vehicle-calibration FILE`` (``ecoleaf calibrate-vehicle --out``) scores with the vehicle's own calibration,
``--self-calibrate`` with one fitted on this trip (provisional; opt-in so the default output stays as it was):
minutes then also have ``model_ratio``, ``provisional`` and ``calibration_version``, totals ``replay_error_pct``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from app.cli.common import load_trace, print_json
from app.engine import fuel_models, vehicle
from app.engine.pipeline import score_trip
from app.ingest import FUELS, READERS

MINUTE_KEYS = ("index", "t_start_s", "observed_l", "eco_l", "ratio", "leaf", "reason", "fuel_source")
CALIBRATED_KEYS = ("model_ratio", "provisional", "calibration_version")


def _calibration(args: argparse.Namespace, trace, segments):
    """The vehicle calibration to score with: ``--vehicle-calibration FILE``, or with ``--self-calibrate``
    the trip's own (provisional), else None (the profile and fuel model as given)."""
    if args.vehicle_calibration:
        from app.engine.calibration import VehicleCalibration

        try:
            body = json.loads(Path(args.vehicle_calibration).read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"--vehicle-calibration {args.vehicle_calibration}: not JSON ({exc})") from exc
        return VehicleCalibration.from_dict(body)
    if args.self_calibrate:
        from app.engine.calibration import calibrate_vehicle

        return calibrate_vehicle(
            [trace.data], segments=[segments], fuel_sources=[trace.meta.fuel_source], fuel_type=args.fuel
        )
    return None


def load_fuel_model(path: str | Path) -> fuel_models.LinearFuelModel:
    """A fuel model from the JSON of ``ecoleaf fit-model --json`` (fixed effects, random SDs/correlations).

    Raises ValueError naming what is missing or malformed.
    """
    try:
        body = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"--fuel-model {path}: not JSON ({exc})") from exc
    if (
        not isinstance(body, dict)
        or not isinstance(body.get("fixed_effects"), dict)
        or not body["fixed_effects"]
    ):
        raise ValueError(f"--fuel-model {path}: needs a non-empty 'fixed_effects' object {{term: value}}")
    formula = str(body.get("formula", "FM ~"))
    response = formula.split("~", 1)[0].strip() or "FM"
    fixed = {str(k): float(v) for k, v in body["fixed_effects"].items()}
    random_sd = {str(k): float(v) for k, v in (body.get("random_sd") or {}).items()}
    terms = tuple(random_sd)
    sd = np.array([random_sd[t] for t in terms])
    cor = np.asarray(body.get("random_cor") or np.eye(len(terms)), dtype=float)
    if cor.shape != (len(terms), len(terms)):
        cor = np.eye(len(terms))
    cov = (sd[:, None] * sd[None, :] * cor) if terms else np.zeros((0, 0))
    sigma = body.get("sigma")
    return fuel_models.LinearFuelModel(
        response=response,
        fixed_terms=tuple(fixed),
        beta=tuple(fixed.values()),
        random_terms=terms,
        random_cov=tuple(tuple(float(x) for x in row) for row in cov),
        sigma=float(sigma) if sigma is not None else float("nan"),
        label=f"from {Path(path).name}",
    )


def run(args: argparse.Namespace) -> int:
    try:
        profile = vehicle.load_profile(args.vehicle)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        print(f"ecoleaf score: --vehicle {args.vehicle!r}: {exc}", file=sys.stderr)
        return 2
    try:
        model = load_fuel_model(args.fuel_model) if args.fuel_model else fuel_models.thesis_default_model()
    except (OSError, ValueError) as exc:
        print(f"ecoleaf score: {exc}", file=sys.stderr)
        return 2
    options: dict[str, object] = {
        "fuel_type": args.fuel or profile.fuel,
        "displacement_l": args.displacement_l or float(profile.displacement_l),
    }
    if args.fuel is None or args.fuel == profile.fuel:
        options["fuel_density_g_per_l"] = float(profile.fuel_density_g_per_l)
    if args.follower is not None:
        options["follower"] = args.follower
    trace = load_trace(
        "score", args.data, json_output=args.json, format=args.format, dbc=args.dbc, options=options
    )
    if trace is None:
        return 2
    segments = [(s.t_start_s, s.t_end_s) for s in trace.meta.segments] or None
    try:
        calibration = _calibration(args, trace, segments)
        result = score_trip(
            trace.data,
            profile,
            model,
            fuel_source=trace.meta.fuel_source,
            segments=segments,
            calibration=calibration,
        )
    except (OSError, ValueError) as exc:
        print(f"ecoleaf score: {exc}", file=sys.stderr)
        return 2
    keys = MINUTE_KEYS if calibration is None else MINUTE_KEYS + CALIBRATED_KEYS
    minutes = [{k: m.to_dict()[k] for k in keys} for m in result.minutes]
    totals = dict(result.totals)
    if args.json:
        print_json(
            {
                "fuel_source": trace.meta.fuel_source,
                "grade_source": trace.meta.grade_source,
                "minutes": minutes,
                "totals": totals,
                "segments": [s.to_dict() for s in trace.meta.segments],
                "warnings": list(result.warnings),
            }
        )
        return 0
    print(
        f"{args.data}: {len(minutes)} minutes, {totals['distance_km']:.2f} km, vehicle {profile.name}, "
        f"fuel from {trace.meta.fuel_source}"
    )
    print(
        f"{'min':>4} {'t_start_s':>9} {'observed_l':>10} {'eco_l':>8} {'ratio':>6}  leaf      "
        "reason / explanation"
    )
    for m, full in zip(minutes, result.minutes, strict=True):

        def f(x, w, p):
            return f"{x:{w}.{p}f}" if x is not None else " " * (w - 1) + "-"

        why = m["reason"] or "; ".join(f"{msg} ({litres:+.3f} l)" for msg, litres in full.explanation)
        if m["reason"] and math.isfinite(full.model_ratio):
            why += f" (model ratio {full.model_ratio:.2f})"
        print(
            f"{m['index']:>4} {m['t_start_s']:9.1f} {f(m['observed_l'], 10, 4)} {f(m['eco_l'], 8, 4)} "
            f"{f(m['ratio'], 6, 2)}  {m['leaf']:<9} {why}"
        )
    print(
        f"total observed {totals['observed_l']:.3f} l, eco {totals['eco_l']:.3f} l; green {totals['green']}, "
        f"yellow {totals['yellow']}, red {totals['red']}, unscored {totals['unscored']}"
    )
    for w in result.warnings:
        print(f"warning: {w}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "score",
        help="score a trace minute by minute against the eco-driver",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("data", help="trace file (any format app.ingest reads)")
    p.add_argument(
        "--vehicle",
        default=vehicle.DEFAULT_PROFILE,
        choices=vehicle.PROFILES,
        help="vehicle profile (default %(default)s)",
    )
    p.add_argument(
        "--fuel",
        choices=sorted(FUELS),
        default=None,
        help="the vehicle's fuel (default the profile's): petrol derives a fuel rate from intake air when the "
        "file has none",
    )
    p.add_argument(
        "--displacement-l",
        type=float,
        default=None,
        help="engine displacement [l] for fuel from manifold pressure (default the profile's)",
    )
    p.add_argument(
        "--fuel-model",
        dest="fuel_model",
        default=None,
        help="JSON of a fitted fuel model (ecoleaf fit-model --json); default the thesis model (42)",
    )
    p.add_argument(
        "--vehicle-calibration",
        dest="vehicle_calibration",
        default=None,
        help="JSON of ecoleaf calibrate-vehicle --out: the eco car and both fuels are the calibrated vehicle's "
        "(minutes gain model_ratio, provisional, calibration_version; totals replay_error_pct)",
    )
    p.add_argument(
        "--self-calibrate",
        dest="self_calibrate",
        action="store_true",
        help="without --vehicle-calibration: calibrate the vehicle on this trip itself (minutes provisional)",
    )
    p.add_argument("--format", default=None, choices=sorted(READERS), help="skip format detection")
    p.add_argument("--dbc", default=None, help="DBC file for a CAN log's manufacturer or logger signals")
    p.add_argument("--follower", type=int, default=None, help="OpenACC: position of the follower (2..n)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)
