"""``ecoleaf ingest FILE [--format F] [--dbc FILE] [--fuel petrol|diesel] [--displacement-l L] [--map T=S] [--json]``: read a
trace without a server (``--fuel``/``--displacement-l``: the vehicle, for a fuel rate from intake air when the file
has none; ``fuel_source`` says where the fuel figure comes from)."""

from __future__ import annotations

import argparse

from app.cli.common import load_trace, print_json
from app.ingest import FUELS, READERS


def run(args: argparse.Namespace) -> int:
    options = {}
    if args.follower is not None:
        options["follower"] = args.follower
    if args.grid_hz is not None:
        options["grid_hz"] = args.grid_hz
    if args.fuel is not None:
        options["fuel_type"] = args.fuel
    if args.displacement_l is not None:
        options["displacement_l"] = args.displacement_l
    if args.map:
        options["column_map"] = {source: target for target, source in args.map}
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
        "fuel_source": meta.fuel_source,
        "grade_source": meta.grade_source,
        "started_at": meta.started_at.isoformat() if meta.started_at else None,
        "sample_rate_hz": meta.sample_rate_hz,
        "rows": len(trace.data),
        "segments": [s.to_dict() for s in meta.segments],
        "problems": meta.problems,
        "unmapped": meta.extra.get("unmapped", []),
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
    if len(meta.segments) > 1:
        print(f"  {len(meta.segments)} recording segments:")
        for seg in meta.segments:
            km = "-" if seg.distance_km is None else f"{seg.distance_km:.3f} km"
            litres = "-" if seg.fuel_l is None else f"{seg.fuel_l:.4f} l"
            print(f"    {seg.t_start_s:10.1f} .. {seg.t_end_s:10.1f} s  {km}  {litres}")
    print(
        f"  fuel {meta.fuel_l:.4f} l ({meta.fuel_source})"
        if meta.fuel_l is not None
        else "  fuel: no fuel signal"
    )
    for name, s in meta.signals.items():
        print(f"  {name:<24} n={s['n']:<7} {s['rate_hz']:7.3f} Hz  [{s['min']:.6g}, {s['max']:.6g}]")
    for problem in meta.problems:
        print(f"  ! {problem}")
    for col in meta.extra.get("unmapped", []):
        print(
            f"  ? unmapped {col['column']!r} (looks like: {col['guess'] or 'no guess'}); --map TARGET=SOURCE reads it"
        )
    return 0


def _mapping(text: str) -> tuple[str, str]:
    """``TARGET=SOURCE`` (a canonical header with its unit = the file's header) as (target, source)."""
    target, sep, source = text.partition("=")
    if not sep or not target.strip() or not source:
        raise argparse.ArgumentTypeError(
            f"--map takes TARGET=SOURCE, e.g. speed_kmh='Vitesse (km/h)'; got {text!r}"
        )
    return target.strip(), source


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
    p.add_argument(
        "--fuel",
        choices=sorted(FUELS),
        help="the vehicle's fuel: petrol derives a fuel rate from MAF or manifold pressure when the file has none",
    )
    p.add_argument(
        "--displacement-l",
        type=float,
        help="engine displacement [l] (fuel from manifold pressure: speed density)",
    )
    p.add_argument(
        "--map",
        action="append",
        type=_mapping,
        metavar="TARGET=SOURCE",
        help="read the file's column SOURCE as the canonical header TARGET (e.g. speed_kmh='Vitesse (km/h)'); repeatable",
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)
