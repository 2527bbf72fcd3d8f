"""``ecoleaf ingest FILE [--format F] [--dbc FILE] [--json]``: read a trace without a server."""

from __future__ import annotations

import argparse
import json
import math
import sys

from app.ingest import READERS, IngestError, read_trace


def _clean(value):
    """JSON-safe: NaN/inf become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def run(args: argparse.Namespace) -> int:
    options = {}
    if args.follower is not None:
        options["follower"] = args.follower
    if args.grid_hz is not None:
        options["grid_hz"] = args.grid_hz
    try:
        trace = read_trace(args.file, format=args.format, dbc=args.dbc, options=options)
    except IngestError as exc:
        print(json.dumps(exc.to_problem(), indent=2), file=sys.stdout if args.json else sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as exc:  # no such file, or a bad option value
        print(f"ecoleaf ingest: {exc}", file=sys.stderr)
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
        print(json.dumps(_clean(body), indent=2))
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
