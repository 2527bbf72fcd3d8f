"""``ecoleaf ingest FILE [--format F] [--dbc FILE] [--json]``: read a trace without a server."""

from __future__ import annotations

import argparse

from app.cli.common import load_trace, print_json
from app.ingest import READERS


def run(args: argparse.Namespace) -> int:
    options = {}
    if args.follower is not None:
        options["follower"] = args.follower
    if args.grid_hz is not None:
        options["grid_hz"] = args.grid_hz
    trace = load_trace(
        "ingest", args.file, json_output=args.json, format=args.format, dbc=args.dbc, options=options
    )
    if trace is None:
        return 2
    meta = trace.meta
    body = {
        "format": meta.source_format,
        "signals": meta.signals,
        "missing": meta.missing,
        "duration_s": meta.duration_s,
        "distance_km": meta.distance_km,
        "fuel_l": meta.fuel_l,
        "started_at": meta.started_at.isoformat() if meta.started_at else None,
        "sample_rate_hz": meta.sample_rate_hz,
        "rows": len(trace.data),
        "problems": meta.problems,
    }
    if args.json:
        print_json(body)
        return 0
    print(
        f"{args.file}: {meta.source_format}, {len(trace.data)} rows at {meta.sample_rate_hz:.3g} Hz, "
        f"{meta.duration_s:.1f} s"
    )
    if meta.distance_km is not None:
        print(f"  distance {meta.distance_km:.3f} km")
    print(f"  fuel {meta.fuel_l:.4f} l" if meta.fuel_l is not None else "  fuel: no fuel signal")
    for name, s in meta.signals.items():
        print(f"  {name:<24} n={s['n']:<7} {s['rate_hz']:7.3f} Hz  [{s['min']:.6g}, {s['max']:.6g}]")
    for problem in meta.problems:
        print(f"  ! {problem}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("ingest", help="read a trace file and describe it (no server needed)")
    p.add_argument(
        "file",
        help="trace file: CSV, Parquet, NDJSON, candump/ASC/BLF/TRC/python-can CSV, Car Scanner, OpenACC",
    )
    p.add_argument("--format", choices=sorted(READERS), help="skip format detection")
    p.add_argument("--dbc", help="DBC file for manufacturer CAN signals")
    p.add_argument("--follower", type=int, help="OpenACC: position of the ego vehicle (2..n)")
    p.add_argument("--grid-hz", type=float, help="resample onto a regular grid [Hz]")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)
