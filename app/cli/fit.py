"""``ecoleaf fit-model DATA --formula "..."``: fit a linear mixed fuel model (thesis eqs. 40–47) from a table.

DATA is a CSV or Parquet table holding the formula's columns and the group column. Any other file that
``app.ingest.read_trace`` understands (an upload format, including a CSV trace without those columns) is turned
into the thesis's 1 Hz fuel-model dataset first with ``app.engine.signals.build_fuel_dataset`` (vehicle profile from ``--vehicle``; the whole file is one
driver, so a grouped model needs a table). ``--model 42`` picks a thesis spec instead of ``--formula``.
Prints a table laid out like the thesis's Tables 3/5/10, or ``--json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import pandas as pd

from app.cli.common import print_json
from app.engine.lmm import MODELS, fit_lmm, format_table, parse_formula, parse_variance

TABLE_SUFFIXES = {".csv": pd.read_csv, ".parquet": pd.read_parquet, ".pq": pd.read_parquet}


def _load(path: Path, columns: tuple[str, ...], group: str, vehicle: str | None) -> pd.DataFrame:
    """The table itself if it holds the formula's columns, else the fuel dataset built from it as a trace."""
    reader = TABLE_SUFFIXES.get(path.suffix.lower())
    if reader is not None:
        data = reader(path)
        if all(c in data.columns for c in (*columns, group)):
            data[group] = data[group].astype(str)
            return data
        if path.suffix.lower() != ".csv":
            return data  # fit_lmm names the missing columns
    from app.engine.signals import build_fuel_dataset
    from app.engine.vehicle import DEFAULT_PROFILE, load_profile
    from app.ingest import IngestError, read_trace

    try:
        trace = read_trace(path)
    except IngestError as exc:
        if reader is not None:
            return data  # a table that is not a trace either: fit_lmm names the missing columns
        raise ValueError(
            f"{path.name} is neither a table with the formula's columns nor a trace: {exc}"
        ) from exc
    profile = load_profile(vehicle or DEFAULT_PROFILE)
    ds = build_fuel_dataset(
        trace.data,
        cylinders=int(profile.cylinders),
        fuel_density_g_per_l=float(profile.fuel_density_g_per_l),
        driver=path.stem,
    )
    return ds.data


def run(args: argparse.Namespace) -> int:
    if args.model is not None:
        spec = MODELS[args.model]
        formula_text = spec.formula
        variance = spec.variance if args.variance is None else parse_variance(args.variance)
        label = f"({args.model})"
    elif args.formula is not None:
        formula_text, variance, label = args.formula, None, ""
        try:
            variance = parse_variance(args.variance)
        except ValueError as exc:
            print(f"ecoleaf fit-model: {exc}", file=sys.stderr)
            return 2
    else:
        print("ecoleaf fit-model: give --formula or --model", file=sys.stderr)
        return 2
    try:
        formula = parse_formula(formula_text)
        if args.group is not None:
            formula = formula.with_group(args.group)
        data = _load(Path(args.data), formula.columns, formula.group, args.vehicle)
        t0 = time.perf_counter()
        fit = fit_lmm(data, formula, method=args.method, variance=variance)
        seconds = time.perf_counter() - t0
    except FileNotFoundError as exc:
        print(f"ecoleaf fit-model: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # bad formula, missing columns, bad data (IngestError is a ValueError too)
        print(f"ecoleaf fit-model: {exc}", file=sys.stderr)
        return 2
    if args.json:
        out = fit.to_dict()
        out["seconds"] = seconds
        print_json(out)
    else:
        print(format_table(fit, label))
        print(f"fitted in {seconds:.3f} s")
    return 0 if fit.converged else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("fit-model", help="fit a linear mixed fuel model (nlme-style table or JSON)")
    p.add_argument("data", help="CSV/Parquet table with the formula's columns, or any trace upload format")
    p.add_argument("--formula", help='e.g. "FM ~ 1 + v2 + acc + GasPedal + (1 + acc + GasPedal || driver)"')
    p.add_argument("--model", choices=sorted(MODELS), help="a thesis model spec instead of --formula")
    p.add_argument("--group", help="grouping column (overrides the formula's)")
    p.add_argument("--method", choices=["REML", "ML"], default="REML")
    p.add_argument("--variance", help="'power' (varPower of the fitted values) or 'power:COLUMN'")
    p.add_argument("--vehicle", help="vehicle profile for trace files (default: the diesel MPV)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.set_defaults(func=run)
