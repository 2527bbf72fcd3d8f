"""``ecoleaf fuel-dataset FILE``: build the thesis's 1 Hz fuel-model dataset from a trace (no server needed).

Prints how many rows each refinement rule removed and where FM, IntakeAir and acceleration came from;
``--out`` writes the dataset (CSV or Parquet by extension) for ``ecoleaf fit-model``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from app.cli.common import load_trace, print_json
from app.engine.signals import RULE_ORDER, FilterRules, build_fuel_dataset
from app.engine.vehicle import DEFAULT_PROFILE, PROFILES, load_profile
from app.ingest import READERS


def run(args: argparse.Namespace) -> int:
    trace = load_trace("fuel-dataset", args.file, json_output=args.json, format=args.format)
    if trace is None:
        return 2
    profile = load_profile(args.vehicle)
    cylinders = args.cylinders if args.cylinders is not None else int(profile.cylinders)
    density = args.fuel_density if args.fuel_density is not None else float(profile.fuel_density_g_per_l)
    try:
        rules = FilterRules(fm_min_mg=args.fm_min, fc_max_l_per_km=args.fc_max, speed_min_kmh=args.speed_min)
        ds = build_fuel_dataset(
            trace.data, cylinders=cylinders, fuel_density_g_per_l=density, driver=args.driver, rules=rules
        )
    except ValueError as exc:
        print(f"ecoleaf fuel-dataset: {exc}", file=sys.stderr)
        return 2
    if args.out:
        out = Path(args.out)
        if out.suffix == ".parquet":
            ds.data.to_parquet(out, index=False)
        else:
            ds.data.to_csv(out, index=False)
    body = {
        "file": str(args.file),
        "cylinders": cylinders,
        "fuel_density_g_per_l": density,
        "n_in": ds.n_in,
        "n_out": ds.n_out,
        "removed": ds.removed,
        "sources": ds.sources,
        "warnings": list(ds.warnings),
        "mean_fm_mg": float(ds.data["FM"].mean()) if ds.n_out else None,
        "out": args.out,
    }
    if args.json:
        print_json(body)
        return 0
    print(f"{args.file}: {ds.n_in} s on the 1 Hz grid, {ds.n_out} rows kept")
    for rule in RULE_ORDER:
        print(f"  removed by {rule:<10} {ds.removed[rule]:>7}")
    for name, source in ds.sources.items():
        print(f"  {name:<10} from {source}")
    for warning in ds.warnings:
        print(f"  ! {warning}")
    if args.out:
        print(f"  written to {args.out}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fuel-dataset", help="build the 1 Hz fuel-model dataset of a trace (thesis §3.3)"
    )
    p.add_argument("file", help="trace file in any format the ingest layer reads")
    p.add_argument("--format", choices=sorted(READERS), help="skip format detection")
    p.add_argument(
        "--vehicle",
        default=DEFAULT_PROFILE,
        choices=PROFILES,
        help="vehicle profile giving cylinders and fuel density",
    )
    p.add_argument("--cylinders", type=int, help="override the profile's number of cylinders")
    p.add_argument("--fuel-density", type=float, help="override the profile's fuel density [g/l]")
    p.add_argument("--driver", default="driver", help="group label written to the driver column")
    defaults = FilterRules()
    p.add_argument("--fm-min", type=float, default=defaults.fm_min_mg, help="FM threshold [mg]")
    p.add_argument("--fc-max", type=float, default=defaults.fc_max_l_per_km, help="FC_km threshold [l/km]")
    p.add_argument("--speed-min", type=float, default=defaults.speed_min_kmh, help="speed threshold [km/h]")
    p.add_argument("--out", help="write the dataset to this CSV or .parquet file")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)
