"""PEMS exports: the exhaust record of a portable emission measurement system, for ``app.engine.pems``.

A PEMS export is a table (CSV, Parquet or NDJSON, gzip allowed) with one row per instant at 1 Hz or faster:
a time column, the GPS speed, and CO₂ (CO and HC when measured) either as mass rates or as concentrations
with the exhaust flow. Headers are read by the one unit table (:mod:`app.ingest.units`, ``profiles/``):
``CO2 [g/s]`` → ``co2_gps``, ``CO [mg/s]`` → ``co_gps``, ``THC [g/s]`` → ``hc_gps``; ``CO2 [%]`` or
``CO2 [%vol]`` → ``co2_ppm`` (× 10⁴), ``CO [ppm]`` → ``co_ppm``, ``THC [ppmC]`` → ``hc_ppm``; ``Exhaust flow
[kg/h]`` → ``exhaust_mass_flow_gps``, ``Exhaust flow [m3/min]`` or ``[ft3/min]`` → ``exhaust_flow_m3_per_s``;
``GPS speed [km/h]`` → ``gps_speed_mps``. Many PEMS tools (AVL M.O.V.E, Horiba OBS, Sensors SEMTECH post-
processors) write the units on a second header line: when every cell of the first row under the header is a
word rather than a number, it is taken as the units row and merged (``CO2`` + ``g/s`` → ``CO2 [g/s]``).
``options["column_map"]`` maps other headers (:mod:`app.ingest.tabular`).

A concentration without a mass rate is converted with :func:`app.engine.pems.emission_rate_gps` (wet
concentrations; the exhaust mass flow, else the volume flow at ``options["exhaust_flow_reference_k"]``,
default 273.15 K; ``options["exhaust_density_kg_m3"]``, default 1.293). The result is a canonical
:class:`~app.ingest.trace.Trace` on the PEMS's own clock with ``co2_gps`` (and ``co_gps``, ``hc_gps``) and the
speed; ``meta.extra["pems"]`` says where each mass rate came from. Refused (422): no CO₂, a concentration
without an exhaust flow, no speed (the alignment needs it), a record slower than 1 Hz.
"""

from __future__ import annotations

import csv
import io
import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from app.engine.pems import EXHAUST_DENSITY_KG_M3, emission_rate_gps
from app.ingest.errors import bad_content
from app.ingest.registry import DEFAULT_MAX_BYTES, inflate_upload, read_trace
from app.ingest.trace import Trace
from app.ingest.units import UnitSyntaxError, parse_unit

__all__ = ["GASES", "read_pems"]

#: The exhaust species read: (mass-rate column, concentration column, engine gas name).
GASES: tuple[tuple[str, str, str], ...] = (
    ("co2_gps", "co2_ppm", "co2"),
    ("co_gps", "co_ppm", "co"),
    ("hc_gps", "hc_ppm", "hc"),
)
#: Slowest PEMS accepted: one sample per second (5 % tolerance on the median step) [s].
MAX_STEP_S = 1.05
#: Problems of a trip trace that say nothing about an exhaust record (``app.ingest.trace`` words).
_TRIP_ONLY = ("no engine speed (rpm)", "no accelerator pedal position", "no fuel signal", "no leader vehicle")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _merge_units_row(data: bytes) -> bytes:
    """A CSV whose second line holds the units, with them moved into the header (``name [unit]``)."""
    text = data.decode("utf-8", errors="strict").lstrip("\ufeff")
    lines = text.splitlines()
    if len(lines) < 3:
        return data
    sep = ";" if lines[0].count(";") > lines[0].count(",") else ","
    header, units = next(csv.reader([lines[0]], delimiter=sep)), next(csv.reader([lines[1]], delimiter=sep))
    cells = ["" if u.strip() in ("-", "—", "[]", "()") else u.strip() for u in units]
    if len(cells) != len(header) or not any(cells) or any(_is_number(c) for c in cells if c):
        return data
    for cell in cells:
        if cell:
            try:
                parse_unit(cell.strip("[]()"))
            except UnitSyntaxError:
                return data  # words that are not units: a row of text, not a units row
    merged = [
        f"{h.strip()} [{u.strip('[]()')}]" if u else h.strip() for h, u in zip(header, cells, strict=True)
    ]
    out = io.StringIO()
    csv.writer(out, delimiter=sep, lineterminator="\n").writerow(merged)
    return (out.getvalue() + "\n".join(lines[2:]) + "\n").encode("utf-8")


def read_pems(
    data: bytes | str | os.PathLike,
    filename: str | None = None,
    format: str | None = None,
    *,
    options: dict | None = None,
) -> Trace:
    """Read a PEMS export into a canonical trace with exhaust mass rates (module docstring).

    Parameters
    ----------
    data : file content (bytes), a path, or CSV text.
    filename : name for format detection and messages.
    format : ``csv``, ``parquet`` or ``ndjson`` (default: detected).
    options : ``column_map``, ``jitter_s``, ``max_bytes`` (:func:`app.ingest.read_trace`), and
        ``exhaust_density_kg_m3`` [kg/m³], ``exhaust_flow_reference_k`` [K] for concentrations.

    Raises
    ------
    IngestError
        415/413/422 as :func:`app.ingest.read_trace`, and 422 ``no-co2``, ``no-exhaust-flow``, ``pems-too-slow``.
    """
    opts = dict(options or {})
    density = float(opts.pop("exhaust_density_kg_m3", EXHAUST_DENSITY_KG_M3))
    reference_k = float(opts.pop("exhaust_flow_reference_k", 273.15))
    opts.pop("grid_hz", None)  # the record keeps its own clock
    if isinstance(data, (bytes, bytearray, memoryview)):
        raw = bytes(data)
    elif isinstance(data, str) and "\n" in data:
        raw = data.encode("utf-8")
    elif isinstance(data, (str, os.PathLike)):
        raw = Path(data).read_bytes()
        filename = filename or Path(data).name
    else:
        raise ValueError(f"data must be bytes, str or os.PathLike, got {type(data).__name__}")
    raw = inflate_upload(raw, int(opts.get("max_bytes", DEFAULT_MAX_BYTES)), filename)
    inner = filename[:-3] if filename and filename.lower().endswith(".gz") else filename
    fmt = format
    if fmt is None:
        head = raw[:4]
        fmt = "parquet" if head == b"PAR1" else "ndjson" if raw.lstrip()[:1] == b"{" else "csv"
    if fmt == "csv":
        try:
            raw = _merge_units_row(raw)
        except UnicodeDecodeError as exc:
            raise bad_content(
                "bad-encoding", f"{filename or 'the PEMS export'} is not UTF-8 text: {exc}"
            ) from exc
    trace = read_trace(raw, inner, format=fmt, options=opts)
    df = trace.data.copy()
    shown = filename or "the PEMS export"
    notes: dict[str, str] = {}
    flow_col = next((c for c in ("exhaust_mass_flow_gps", "exhaust_flow_m3_per_s") if c in df.columns), None)
    for mass, conc, gas in GASES:
        if mass in df.columns:
            notes[mass] = "mass rate in the export"
            df = df.drop(columns=[conc], errors="ignore")
            continue
        if conc not in df.columns:
            continue
        if flow_col is None:
            raise bad_content(
                "no-exhaust-flow",
                f"{shown} gives {gas.upper()} as a concentration ({conc}) but no exhaust flow: add the exhaust mass "
                "flow (e.g. 'Exhaust flow [kg/h]') or volume flow ('Exhaust flow [m3/min]') to get g/s",
            )
        flow = df[flow_col].to_numpy(dtype=float)
        if flow_col == "exhaust_mass_flow_gps":
            df[mass] = emission_rate_gps(
                df[conc].to_numpy(dtype=float), gas, exhaust_mass_flow_gps=flow, exhaust_density_kg_m3=density
            )
            notes[mass] = f"{conc} × exhaust mass flow (exhaust density {density:g} kg/m³)"
        else:
            df[mass] = emission_rate_gps(
                df[conc].to_numpy(dtype=float), gas, exhaust_flow_m3_per_s=flow, flow_reference_k=reference_k
            )
            notes[mass] = f"{conc} × exhaust volume flow at {reference_k:g} K"
        df = df.drop(columns=[conc])
    if "co2_gps" not in df.columns:
        raise bad_content(
            "no-co2",
            f"{shown} has no CO2 column (a mass rate such as 'CO2 [g/s]' or a concentration such as 'CO2 [%]' with "
            f"the exhaust flow); it has {', '.join(map(str, trace.data.columns))}",
        )
    if "gps_speed_mps" not in df.columns and "speed_mps" not in df.columns:
        raise bad_content("no-speed", f"{shown} has no GPS speed: the record cannot be aligned with a trip")
    steps = np.diff(df.index.to_numpy(dtype=float))
    step = float(np.median(steps)) if steps.size else np.inf
    if step > MAX_STEP_S:
        raise bad_content(
            "pems-too-slow",
            f"{shown} has one sample every {step:.3g} s; a PEMS record for the comparison needs 1 Hz or faster",
        )
    if (
        "gps_speed_mps" in df.columns
        and "speed_mps" in df.columns
        and trace.data["speed_mps"].equals(trace.data["gps_speed_mps"])
    ):
        df = df.drop(columns=["speed_mps"])  # canonicalise's copy of the GPS speed, not a second sensor
    problems = [p for p in trace.meta.problems if not p.startswith(_TRIP_ONLY)]
    problems = [p for p in problems if "speed_mps taken from gps_speed_mps" not in p]
    extra = {**trace.meta.extra, "pems": {"mass_rates": notes, "sample_step_s": step}}
    meta = replace(trace.meta, missing=[], problems=problems, extra=extra, fuel_l=None, fuel_source="none")
    return Trace(data=df, meta=meta)
