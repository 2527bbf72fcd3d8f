"""Car Scanner (phone OBD app) long-format export.

``"SECONDS";"PID";"VALUE";"UNITS"``: one row per reading, SECONDS since the app started, each
PID polled on its own clock. PID names map to canonical columns through ``profiles/carscanner.json``;
each row's UNITS is converted through the unit table (``km/h``, ``l/h``, ``m_sec2``...), an unknown
unit is refused. PIDs outside the profile (the app's own computed values like ``Fuel used``) are
counted and reported, not used.
"""

from __future__ import annotations

import io
import json
from functools import cache
from importlib import resources

import numpy as np
import pandas as pd

from app.ingest.errors import bad_content
from app.ingest.trace import RawSignals, Signal
from app.ingest.units import convert_unit

HEADER = '"SECONDS";"PID";"VALUE";"UNITS"'


@cache
def pid_profile() -> dict[str, str]:
    text = resources.files("app.ingest").joinpath("profiles", "carscanner.json").read_text(encoding="utf-8")
    return {k: v for k, v in json.loads(text).items() if not k.startswith("_")}


def sniff(data: bytes) -> bool:
    head = data[:64].decode("utf-8", errors="replace").lstrip("\ufeff")
    return head.startswith((HEADER, "SECONDS;PID;VALUE;UNITS"))


def read(data: bytes, name: str, options: dict) -> RawSignals:
    if not sniff(data):
        raise bad_content(
            "bad-header", f"a Car Scanner export starts with {HEADER}", location=f"{name} line 1"
        )
    try:
        table = pd.read_csv(
            io.BytesIO(data),
            sep=";",
            engine="pyarrow",
            dtype={"PID": "string", "UNITS": "string", "VALUE": "string"},
        )
    except Exception as exc:  # pyarrow raises ArrowInvalid and friends
        raise bad_content(
            "bad-csv", f"{name} does not parse as a Car Scanner export: {exc}", location=name
        ) from exc

    def locate(row: int) -> str:
        return f"{name} line {row}"

    if table.empty:
        raise bad_content("empty", "the export has a header but no readings", location=locate(2))
    seconds = pd.to_numeric(table["SECONDS"], errors="coerce").to_numpy(np.float64, na_value=np.nan)
    values = pd.to_numeric(table["VALUE"].str.strip(), errors="coerce").to_numpy(np.float64, na_value=np.nan)
    pid = table["PID"].fillna("")
    units = table["UNITS"].fillna("")
    lines = np.arange(len(table), dtype=np.int64) + 2
    profile = pid_profile()
    signals: dict[str, Signal] = {}
    problems: list[str] = []
    pid_codes, pid_names = pd.factorize(pid)
    unused = []
    for code, pid_name in enumerate(pid_names):
        column = profile.get(pid_name)
        in_pid = pid_codes == code
        if column is None:
            unused.append(pid_name)
            continue
        if column in signals:
            problems.append(f"PID {pid_name!r} is a second source of {column}; the first one is used")
            continue
        v = np.full(int(in_pid.sum()), np.nan)
        idx = np.flatnonzero(in_pid)
        pid_units = units.iloc[idx]
        for unit in pd.unique(pid_units):
            of_unit = (pid_units == unit).to_numpy()
            conv = convert_unit(column, unit, location=locate(int(lines[idx[np.argmax(of_unit)]])))
            v[of_unit] = values[idx[of_unit]] * conv.scale + conv.offset
        signals[column] = Signal(seconds[idx], v, lines[idx])
    if unused:
        problems.append(f"{len(unused)} PIDs not used (no canonical signal): {', '.join(sorted(unused))}")
    return RawSignals(source_format="carscanner", signals=signals, locate=locate, problems=problems)
