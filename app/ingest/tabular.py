"""Canonical tables: CSV, Parquet and NDJSON whose headers carry their units.

Headers are mapped through :mod:`app.ingest.units` (``speed_kmh`` -> ``speed_mps`` * 1/3.6,
``fuel_rate_lph`` -> ``fuel_rate_lps`` * 1/3600, ``speed [km/h]``...). Time comes from the first
time column: a relative time with a unit (``t_s``, ``time_s``, ``time_ms``), epoch seconds or
milliseconds (``unix_s``, ``epoch_ms``; gives ``started_at``), or ISO 8601 stamps (``timestamp``,
``datetime``; gives ``started_at``). A time column without a unit is refused, never guessed.
Columns that name no known quantity are ignored and listed in the problems.
"""

from __future__ import annotations

import io
from datetime import UTC, datetime

import numpy as np
import pandas as pd

from app.ingest.errors import IngestError, bad_content
from app.ingest.trace import RawSignals, Signal
from app.ingest.units import FLAG_COLUMNS, map_column, normalise_name, unit_table

_RELATIVE_TIME_BASES = ("t", "time", "elapsed", "elapsed_time", "seconds_since_start")
_EPOCH_TIME = {
    "unix_s": 1.0,
    "epoch_s": 1.0,
    "unix_ms": 1e-3,
    "epoch_ms": 1e-3,
    "timestamp_s": 1.0,
    "timestamp_ms": 1e-3,
}
_ISO_TIME = ("timestamp", "datetime", "date_time", "time_utc", "timestamp_utc", "iso_time", "utc")
_FLAG_WORDS = {"true": 1.0, "false": 0.0, "on": 1.0, "off": 0.0, "yes": 1.0, "no": 0.0, "1": 1.0, "0": 0.0}


def _time_kind(column: str) -> tuple[str, float] | None:
    """('relative'|'epoch'|'iso', scale) when ``column`` is a time column."""
    norm = normalise_name(column)
    if norm in _EPOCH_TIME:
        return "epoch", _EPOCH_TIME[norm]
    if norm in _ISO_TIME:
        return "iso", 1.0
    units = unit_table()["time"]
    for base in _RELATIVE_TIME_BASES:
        if norm == base:
            return "relative-no-unit", 0.0
        if norm.startswith(base + "_") and norm[len(base) + 1 :] in units:
            return "relative", units[norm[len(base) + 1 :]][0]
    return None


def _numbers(series: pd.Series, column: str, locate, first_line: int) -> np.ndarray:
    if pd.api.types.is_bool_dtype(series.dtype):
        return series.to_numpy(np.float64, na_value=np.nan)
    if pd.api.types.is_numeric_dtype(series.dtype):
        return series.to_numpy(np.float64, na_value=np.nan)
    text = series.astype("string").str.strip()
    values = pd.to_numeric(text, errors="coerce").to_numpy(np.float64, na_value=np.nan)
    bad = np.isnan(values) & text.notna().to_numpy() & (text != "").to_numpy(dtype=bool, na_value=False)
    bad &= ~text.str.lower().isin(["nan", "na", "null", "none"]).to_numpy(dtype=bool, na_value=False)
    if bad.any():
        i = int(np.argmax(bad))
        raise bad_content(
            "bad-number",
            f"column {column!r} holds {text.iloc[i]!r}, not a number",
            location=locate(first_line + i),
        )
    return values


def _flags(series: pd.Series, column: str, locate, first_line: int) -> np.ndarray:
    if pd.api.types.is_bool_dtype(series.dtype) or pd.api.types.is_numeric_dtype(series.dtype):
        values = series.to_numpy(np.float64, na_value=np.nan)
    else:
        text = series.astype("string").str.strip().str.lower()
        values = text.map(_FLAG_WORDS).to_numpy(np.float64, na_value=np.nan)
        bad = np.isnan(values) & text.notna().to_numpy() & (text != "").to_numpy(dtype=bool, na_value=False)
        if bad.any():
            i = int(np.argmax(bad))
            raise bad_content(
                "bad-flag",
                f"column {column!r} holds {series.iloc[i]!r}, not an on/off value",
                location=locate(first_line + i),
            )
    odd = np.isfinite(values) & (values != 0.0) & (values != 1.0)
    if odd.any():
        i = int(np.argmax(odd))
        raise bad_content(
            "bad-flag",
            f"column {column!r} holds {values[i]!r}; flags are 0/1",
            location=locate(first_line + i),
        )
    return values


def from_table(table: pd.DataFrame, source_format: str, locate, first_line: int) -> RawSignals:
    """Map a wide table (one row per instant) onto canonical signals sharing its clock.

    ``first_line`` is the source line (or row) number of the table's first row, for error locations.
    """
    if table.shape[0] == 0:
        raise bad_content("empty", "the table has a header but no rows", location=locate(first_line))
    problems: list[str] = []
    time_col = None
    for c in table.columns:
        kind = _time_kind(str(c))
        if kind is not None:
            time_col = (str(c), *kind)
            break
    if time_col is None:
        raise bad_content(
            "no-time",
            "no time column; name one t_s, time_s, time_ms, unix_s, epoch_ms or timestamp (ISO 8601)",
            location="header",
        )
    tname, tkind, tscale = time_col
    started_at = None
    if tkind == "relative-no-unit":
        raise bad_content(
            "unknown-unit",
            f"time column {tname!r} has no unit; use e.g. {tname}_s or {tname}_ms",
            location=f"column {tname!r}",
        )
    if tkind == "iso":
        col = table[tname]
        if pd.api.types.is_numeric_dtype(col.dtype):
            raise bad_content(
                "unknown-unit",
                f"time column {tname!r} is numeric: say whether it is unix_s or unix_ms",
                location=f"column {tname!r}",
            )
        try:
            stamps = pd.to_datetime(col, utc=False, format="ISO8601")
        except (ValueError, TypeError) as exc:
            raise bad_content(
                "bad-time", f"time column {tname!r} is not ISO 8601: {exc}", location=f"column {tname!r}"
            ) from exc
        if stamps.dt.tz is None:
            stamps = stamps.dt.tz_localize("UTC")
            problems.append(f"time stamps in {tname!r} carry no time zone; read as UTC")
        else:
            stamps = stamps.dt.tz_convert("UTC")
        ns = stamps.to_numpy("datetime64[ns]").astype("int64")
        nat = stamps.isna().to_numpy()
        t = np.where(nat, np.nan, (ns - ns[~nat][0] if (~nat).any() else ns) / 1e9)
        if (~nat).any():
            started_at = stamps[~nat].iloc[0].to_pydatetime()
    else:
        t = _numbers(table[tname], tname, locate, first_line) * tscale
        if tkind == "epoch" and np.isfinite(t).any():
            t0 = float(t[np.isfinite(t)][0])
            started_at = datetime.fromtimestamp(t0, tz=UTC)
    rows = np.arange(t.size, dtype=np.int64) + first_line

    signals: dict[str, Signal] = {}
    ignored = []
    for c in table.columns:
        c = str(c)
        if c == tname or _time_kind(c) is not None:
            continue
        conv = map_column(c)
        if conv is None:
            ignored.append(c)
            continue
        if conv.column in signals:
            problems.append(f"column {c!r} is a second source of {conv.column}; the first one is used")
            continue
        if conv.column in FLAG_COLUMNS:
            values = _flags(table[c], c, locate, first_line)
        else:
            values = _numbers(table[c], c, locate, first_line)
            if not conv.identity:
                values = values * conv.scale + conv.offset
        signals[conv.column] = Signal(t, values, rows)
    if ignored:
        problems.append(f"columns ignored (no known quantity): {', '.join(ignored)}")
    return RawSignals(
        source_format=source_format,
        signals=signals,
        locate=locate,
        shared_clock=True,
        started_at=started_at,
        problems=problems,
    )


def _parse_error(fmt: str, name: str, exc: Exception) -> IngestError:
    return bad_content(f"bad-{fmt}", f"{name} does not parse as {fmt.upper()}: {exc}", location=name)


def read_csv(data: bytes, name: str, options: dict) -> RawSignals:
    head = data[:4096].decode("utf-8", errors="replace").lstrip("\ufeff").split("\n", 1)[0]
    sep = ";" if head.count(";") > head.count(",") else ","
    try:
        table = pd.read_csv(io.BytesIO(data), sep=sep, engine="pyarrow")
    except Exception as exc:  # pyarrow raises ArrowInvalid and friends
        raise _parse_error("csv", name, exc) from exc
    return from_table(table, "csv", lambda r: f"{name} line {r}", first_line=2)


def read_parquet(data: bytes, name: str, options: dict) -> RawSignals:
    try:
        table = pd.read_parquet(io.BytesIO(data))
    except Exception as exc:  # pyarrow raises ArrowInvalid and friends
        raise _parse_error("parquet", name, exc) from exc
    # a trace saved with DataFrame.to_parquet keeps t_s as its index: bring it back as a column
    table = table.reset_index(drop=table.index.name is None)
    return from_table(table, "parquet", lambda r: f"{name} row {r}", first_line=1)


def read_ndjson(data: bytes, name: str, options: dict) -> RawSignals:
    import pyarrow.json as pj

    try:
        table = pj.read_json(io.BytesIO(data)).to_pandas()
    except Exception as exc:  # pyarrow raises ArrowInvalid and friends
        raise _parse_error("ndjson", name, exc) from exc
    return from_table(table, "ndjson", lambda r: f"{name} line {r}", first_line=1)


def sniff_parquet(data: bytes) -> bool:
    return data[:4] == b"PAR1"


def sniff_ndjson(data: bytes) -> bool:
    return data.lstrip()[:1] == b"{"


def sniff_csv(data: bytes) -> bool:
    """Text whose first line looks like a delimited header."""
    head = data[:4096]
    if b"\0" in head:
        return False
    first = head.decode("utf-8", errors="replace").lstrip("\ufeff").split("\n", 1)[0]
    return "\ufffd" not in first and ("," in first or ";" in first)
