"""Canonical tables: CSV, Parquet and NDJSON whose headers carry their units.

Headers are mapped through :mod:`app.ingest.units` (``speed_kmh`` -> ``speed_mps`` * 1/3.6,
``fuel_rate_lph`` -> ``fuel_rate_lps`` * 1/3600, ``Vehicle Speed [km.h-1]``, ``Slope [%]``...). Time comes
from the first time column: a relative time with a unit (``t_s``, ``time_ms``, ``Time [s]``), epoch seconds
or milliseconds (``unix_s``, ``epoch_ms``; gives ``started_at``), or ISO 8601 stamps (``timestamp``,
``datetime``; gives ``started_at``). A time column without a unit is refused, never guessed.

Option ``column_map`` (``{"Vitesse (km/h)": "speed_kmh", "Temps (s)": "t_s"}``: a source header -> a
canonical header with its unit) renames those columns before the header mapping, and they come first; a
target that names no canonical column is a ValueError. Per signal, never per trip (:mod:`app.ingest.degrade`):
a column with an unknown or wrong-dimension unit or a cell that is not a number is left out and named in the
problems with its line; only a bad time or an unusable speed rejects the file. Columns that name no known
quantity are ignored and listed in the problems and in ``extra["unmapped"]`` (``{"column", "guess"}``: the
quantity its unit or words suggest, for a person to map).

The files are read with pyarrow into a pyarrow Table (a CSV exactly as ``pandas.read_csv(engine="pyarrow")``
reads it, a Parquet file as ``pandas.read_parquet``); a numeric column becomes a numpy array without pandas,
and only the other columns that map onto a signal (text to parse, time stamps, booleans) go through pandas.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from datetime import UTC, datetime

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.json as pa_json
import pyarrow.parquet as pa_parquet

from app.ingest.degrade import LeftOut, parse_numbers
from app.ingest.errors import IngestError, bad_content
from app.ingest.trace import RawSignals, Signal
from app.ingest.units import (
    FLAG_COLUMNS,
    UnitError,
    check_target,
    column_table,
    guess_quantity,
    map_column,
    time_header,
)

_FLAG_WORDS = {"true": 1.0, "false": 0.0, "on": 1.0, "off": 0.0, "yes": 1.0, "no": 0.0, "1": 1.0, "0": 0.0}
#: Cells a CSV reader takes for missing values: pandas.read_csv's defaults (``keep_default_na``).
_CSV_NULLS = (
    "", "#N/A", "#N/A N/A", "#NA", "-1.#IND", "-1.#QNAN", "-NaN", "-nan", "1.#IND", "1.#QNAN", "<NA>", "N/A",
    "NA", "NULL", "NaN", "None", "n/a", "nan", "null",
)  # fmt: skip


def _cells(table: pa.Table, i: int) -> np.ndarray | pd.Series:
    """Column ``i`` of ``table``: float64 [its own unit] when it holds numbers (missing ones NaN; no copy of a
    float column without them), else the pandas Series pandas would read (text to parse or to report with its
    line, time stamps, booleans): the only columns that go through pandas."""
    column = table.column(i)
    if pa.types.is_integer(column.type) or pa.types.is_floating(column.type):
        return column.to_numpy().astype(np.float64, copy=False)
    return table.select([i]).to_pandas().iloc[:, 0]


def _flags(
    series: np.ndarray | pd.Series, column: str, locate, first_line: int
) -> tuple[np.ndarray, IngestError | None]:
    """0/1 values of an on/off column (its :func:`_cells`), and the error of its first cell that is not one."""
    if isinstance(series, np.ndarray):
        values = series
    elif pd.api.types.is_bool_dtype(series.dtype) or pd.api.types.is_numeric_dtype(series.dtype):
        values = series.to_numpy(np.float64, na_value=np.nan)
    else:
        text = series.astype("string").str.strip().str.lower()
        values = text.map(_FLAG_WORDS).to_numpy(np.float64, na_value=np.nan)
        bad = np.isnan(values) & text.notna().to_numpy() & (text != "").to_numpy(dtype=bool, na_value=False)
        if bad.any():
            i = int(np.argmax(bad))
            detail = f"column {column!r} holds {series.iloc[i]!r}, not an on/off value"
            return values, bad_content("bad-flag", detail, location=locate(first_line + i))
    odd = np.isfinite(values) & (values != 0.0) & (values != 1.0)
    if odd.any():
        i = int(np.argmax(odd))
        detail = f"column {column!r} holds {values[i]!r}; flags are 0/1"
        return values, bad_content("bad-flag", detail, location=locate(first_line + i))
    return values, None


def _headers(names: list[str], column_map: Mapping[str, str] | None) -> list[tuple[int, str, str]]:
    """(position, source header, header to map) of each column: the mapped columns first, then the others in
    file order."""
    if column_map is None:
        return [(i, c, c) for i, c in enumerate(names)]
    if not isinstance(column_map, Mapping):
        raise ValueError(f"options['column_map'] must map source headers to targets, got {column_map!r}")
    for source, target in column_map.items():
        try:
            check_target(target)
        except ValueError as exc:
            raise ValueError(f"options['column_map'][{source!r}]: {exc}") from exc
    mapped = [(i, c, column_map[c]) for i, c in enumerate(names) if c in column_map]
    return mapped + [(i, c, c) for i, c in enumerate(names) if c not in column_map]


def _time(col: np.ndarray | pd.Series, tname: str, header: str, locate, first_line: int):
    """Relative times [s], and the start as a datetime when the column is absolute."""
    kind = time_header(header)
    if kind.problem:
        raise bad_content("unknown-unit", kind.problem, location=f"column {tname!r}")
    if kind.kind == "iso":
        if isinstance(col, np.ndarray) or pd.api.types.is_numeric_dtype(col.dtype):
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
        notes = []
        if stamps.dt.tz is None:
            stamps = stamps.dt.tz_localize("UTC")
            notes.append(f"time stamps in {tname!r} carry no time zone; read as UTC")
        else:
            stamps = stamps.dt.tz_convert("UTC")
        ns = stamps.to_numpy("datetime64[ns]").astype("int64")
        nat = stamps.isna().to_numpy()
        t = np.where(nat, np.nan, (ns - ns[~nat][0] if (~nat).any() else ns) / 1e9)
        started_at = stamps[~nat].iloc[0].to_pydatetime() if (~nat).any() else None
        return t, started_at, notes
    values, bad = parse_numbers(col)
    if bad is not None:
        raise bad_content(
            "bad-time",
            f"time column {tname!r} holds {col.iloc[bad]!r}, not a number",
            location=locate(first_line + bad),
        )
    t = values * kind.scale
    started_at = None
    if kind.kind == "epoch" and np.isfinite(t).any():
        started_at = datetime.fromtimestamp(float(t[np.isfinite(t)][0]), tz=UTC)
    return t, started_at, []


def from_table(
    table: pa.Table,
    source_format: str,
    locate,
    first_line: int,
    column_map: Mapping[str, str] | None = None,
    header_location: str = "header",
) -> RawSignals:
    """Map a wide table (one row per instant) onto canonical signals sharing its clock.

    ``table`` is a pyarrow Table whose pandas metadata (if any) lists no index; numeric columns are taken as
    numpy, the others through pandas (:func:`_cells`). ``first_line`` is the source line (or row) number of
    the table's first row and ``header_location`` where its header is, for error locations; ``column_map``
    renames source headers before the mapping (module docstring).
    """
    if table.num_rows == 0:
        raise bad_content("empty", "the table has a header but no rows", location=locate(first_line))
    headers = _headers(table.column_names, column_map)
    time_col = next(((i, s, h) for i, s, h in headers if time_header(h) is not None), None)
    if time_col is None:
        raise bad_content(
            "no-time",
            "no time column; name one t_s, time_s, time_ms, 'Time [s]', unix_s, epoch_ms or timestamp (ISO 8601)",
            location="header",
        )
    tpos, tname, theader = time_col
    t, started_at, problems = _time(_cells(table, tpos), tname, theader, locate, first_line)
    rows = np.arange(t.size, dtype=np.int64) + first_line

    signals: dict[str, Signal] = {}
    left = LeftOut()
    ignored: list[str] = []
    unmapped: list[dict[str, str | None]] = []
    for position, source, header in headers:
        if source == tname or time_header(header) is not None:
            continue
        shown = source if source == header else f"{source} (mapped to {header})"
        try:
            conv = map_column(header)
        except UnitError as exc:
            exc.location = f"{header_location}, column {source!r}"
            left.add(exc.column, exc)
            unmapped.append({"column": source, "guess": column_table()[exc.column]["quantity"]})
            continue
        if conv is None:
            ignored.append(source)
            unmapped.append({"column": source, "guess": guess_quantity(source)})
            continue
        if conv.column in signals:
            problems.append(f"column {shown!r} is a second source of {conv.column}; the first one is used")
            continue
        cells = _cells(table, position)
        if conv.column in FLAG_COLUMNS:
            values, error = _flags(cells, source, locate, first_line)
        else:
            values, bad = parse_numbers(cells)
            error = None
            if bad is not None:
                detail = f"column {source!r} ({conv.column}) holds {cells.iloc[bad]!r}, not a number"
                error = bad_content("bad-number", detail, location=locate(first_line + bad))
        if error is not None:
            left.add(conv.column, error)
            continue
        if conv.note:
            problems.append(f"column {shown!r}: {conv.note}")
        signals[conv.column] = Signal(t, conv.apply(values), rows)
    left.check_speed(signals)
    problems += left.problems
    if ignored:
        problems.append(f"columns ignored (no known quantity): {', '.join(ignored)}")
    return RawSignals(
        source_format=source_format,
        signals=signals,
        locate=locate,
        shared_clock=True,
        started_at=started_at,
        problems=problems,
        extra={"unmapped": unmapped},
    )


def _parse_error(fmt: str, name: str, reason: Exception | str) -> IngestError:
    return bad_content(f"bad-{fmt}", f"{name} does not parse as {fmt.upper()}: {reason}", location=name)


def _csv_names(header: list[str]) -> list[str]:
    """The column names pandas.read_csv gives ``header``: an empty one is ``Unnamed: <position>``, a repeated
    one gets ``.1``, ``.2``... (skipping a name the header already has; the named columns first)."""
    names = [name or f"Unnamed: {i}" for i, name in enumerate(header)]
    if len(set(names)) == len(names):
        return names
    unnamed = [i for i, name in enumerate(header) if not name]
    counts: dict[str, int] = {}
    for i in [i for i in range(len(names)) if header[i]] + unnamed:
        col = old = names[i]
        count = counts.get(col, 0)
        while count > 0:
            counts[old] = count + 1
            col = f"{old}.{count}"
            count = count + 1 if col in names else counts.get(col, 0)
        names[i] = col
        counts[col] = 1
    return names


def read_csv(data: bytes, name: str, options: dict) -> RawSignals:
    """A delimited table (``,`` or ``;``, whichever the header has more of), parsed as pandas.read_csv with
    ``engine="pyarrow"`` parses it: the same pyarrow parser and options, missing cells and column names."""
    head = data[:4096].decode("utf-8", errors="replace").lstrip("\ufeff").split("\n", 1)[0]
    sep = ";" if head.count(";") > head.count(",") else ","
    try:
        table = pa_csv.read_csv(
            pa.BufferReader(data),
            parse_options=pa_csv.ParseOptions(delimiter=sep),
            convert_options=pa_csv.ConvertOptions(null_values=_CSV_NULLS, strings_can_be_null=True),
        )
        names = _csv_names(table.column_names)
    except Exception as exc:  # pyarrow raises ArrowInvalid and friends
        reason = "No columns to parse from file" if "Empty CSV file" in str(exc) else exc  # as pandas says it
        raise _parse_error("csv", name, reason) from exc
    # a column with no value at all is NaN, as pandas reads it
    columns = [pa.nulls(len(c), pa.float64()) if pa.types.is_null(c.type) else c for c in table.columns]
    return from_table(
        pa.table(columns, names=names),
        "csv",
        lambda r: f"{name} line {r}",
        2,
        options.get("column_map"),
        f"{name} line 1",
    )


def _without_index(table: pa.Table) -> pa.Table:
    """``table`` with the columns ``pandas.read_parquet(...).reset_index(drop=index.name is None)`` has: the
    index a ``DataFrame.to_parquet`` wrote (a trace keeps t_s as its index) comes first when it is one level
    with a name, and is dropped otherwise; the pandas metadata then lists no index.

    Pandas metadata that pandas cannot read (a damaged file) raises, as in pandas.read_parquet.
    """
    meta = table.schema.pandas_metadata
    if not meta or not meta["index_columns"]:
        return table
    table.schema.empty_table().to_pandas()  # raises on metadata pandas.read_parquet would refuse
    labels = {c.get("field_name", c["name"]): c["name"] for c in meta["columns"]}
    stored = [level for level in meta["index_columns"] if isinstance(level, str)]
    levels = []  # (label, values) of each index level the file holds, as pyarrow rebuilds them
    for level in meta["index_columns"]:
        if isinstance(level, str):
            if level in table.column_names:
                levels.append((labels[level], table.column(level)))
        elif len(rows := range(level["start"], level["stop"], level["step"])) == table.num_rows:
            levels.append((level["name"], pa.array(np.asarray(rows, dtype=np.int64))))
    keep = [i for i, c in enumerate(table.column_names) if c not in stored]
    names = [table.column_names[i] for i in keep]
    columns = [table.column(i) for i in keep]
    if len(levels) == 1 and levels[0][0] is not None:
        names.insert(0, str(levels[0][0]))
        columns.insert(0, levels[0][1])
    metadata = {**table.schema.metadata, b"pandas": json.dumps({**meta, "index_columns": []}).encode()}
    return pa.table(columns, names=names, metadata=metadata)


def read_parquet(data: bytes, name: str, options: dict) -> RawSignals:
    try:
        table = _without_index(pa_parquet.read_table(pa.BufferReader(data)))
        names = table.column_names  # decoded here: a name that is not UTF-8 is a parse error
    except Exception as exc:  # pyarrow raises ArrowInvalid and friends
        raise _parse_error("parquet", name, exc) from exc
    return from_table(
        table.rename_columns(names),
        "parquet",
        lambda r: f"{name} row {r}",
        1,
        options.get("column_map"),
        f"{name} schema",
    )


def read_ndjson(data: bytes, name: str, options: dict) -> RawSignals:
    try:
        table = pa_json.read_json(pa.BufferReader(data))
        names = table.column_names  # decoded here: a key that is not UTF-8 is a parse error
    except Exception as exc:  # pyarrow raises ArrowInvalid and friends
        raise _parse_error("ndjson", name, exc) from exc
    return from_table(
        table.rename_columns(names),
        "ndjson",
        lambda r: f"{name} line {r}",
        1,
        options.get("column_map"),
        f"{name} keys",
    )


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
