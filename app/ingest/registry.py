"""Format registry, detection and the one entry point :func:`read_trace`."""

from __future__ import annotations

import codecs
import gzip
import os
import re
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from app.ingest import canlog, carscanner, openacc, tabular
from app.ingest.errors import IngestError
from app.ingest.trace import RawSignals, Trace, canonicalise

#: Largest decoded file accepted [bytes] unless ``options["max_bytes"]`` says otherwise.
DEFAULT_MAX_BYTES = 256 * 1024 * 1024

Reader = Callable[[bytes, str, dict], RawSignals]


@dataclass(frozen=True)
class ReaderSpec:
    """A reader and how to recognise its files: by content (``sniff``) or by file extension."""

    read: Reader
    extensions: tuple[str, ...]
    sniff: Callable[[bytes], bool] | None = None

    def __call__(self, data: bytes, name: str, options: dict) -> RawSignals:
        return self.read(data, name, options)


def _text_head(data: bytes) -> str:
    return data[:4096].decode("utf-8", errors="replace").lstrip("\ufeff")


#: Registry, in sniffing order: specific signatures first, the generic text formats last.
READERS: dict[str, ReaderSpec] = {
    "parquet": ReaderSpec(tabular.read_parquet, (".parquet", ".pq"), tabular.sniff_parquet),
    "blf": ReaderSpec(canlog.read_blf, (".blf",), canlog.sniff_blf),
    "carscanner": ReaderSpec(carscanner.read, (), carscanner.sniff),
    "openacc": ReaderSpec(openacc.read, (), lambda d: openacc.sniff(_text_head(d))),
    "can-csv": ReaderSpec(canlog.read_can_csv, (), canlog.sniff_can_csv),
    "candump": ReaderSpec(canlog.read_candump, (".log",), canlog.sniff_candump),
    "asc": ReaderSpec(canlog.read_asc, (".asc",), canlog.sniff_asc),
    "trc": ReaderSpec(canlog.read_trc, (".trc",), canlog.sniff_trc),
    "ndjson": ReaderSpec(tabular.read_ndjson, (".ndjson", ".jsonl", ".json"), tabular.sniff_ndjson),
    "csv": ReaderSpec(tabular.read_csv, (".csv", ".txt"), tabular.sniff_csv),
}


def detect_format(data: bytes, filename: str | None) -> str:
    """Name of the reader for ``data``: a distinctive content signature first (Car Scanner header,
    OpenACC metadata, python-can CSV header, candump line shape, ASC/TRC/BLF/Parquet headers), then
    the file extension, then plain text tables."""
    generic = {"ndjson", "csv"}
    for fmt, spec in READERS.items():
        if fmt not in generic and spec.sniff is not None and spec.sniff(data):
            return fmt
    suffix = Path(filename).suffix.lower() if filename else ""
    for fmt, spec in READERS.items():
        if suffix and suffix in spec.extensions:
            return fmt
    for fmt in ("ndjson", "csv"):
        if not suffix and READERS[fmt].sniff(data):
            return fmt
    raise IngestError(
        415,
        "unknown-format",
        f"cannot tell the format of {filename or 'the upload'}; supported: {', '.join(sorted(READERS))}",
        filename=filename,
    )


def inflate_upload(data: bytes, max_bytes: int, filename: str | None) -> bytes:
    if len(data) > max_bytes:
        raise IngestError(
            413, "too-large", f"file is {len(data)} bytes; the limit is {max_bytes}", filename=filename
        )
    if data[:2] != b"\x1f\x8b":
        return data
    out = zlib.decompressobj(wbits=31)
    try:
        body = out.decompress(data, max_bytes + 1)
    except zlib.error as exc:
        raise IngestError(422, "bad-gzip", f"gzip stream is corrupt: {exc}", filename=filename) from exc
    if len(body) > max_bytes or out.unconsumed_tail:
        raise IngestError(
            413, "too-large", f"file inflates past the limit of {max_bytes} bytes", filename=filename
        )
    return body


#: Text table formats whose files may come in a legacy 8-bit encoding (read as cp1252, else Latin-1).
TEXT_TABLES = frozenset({"csv", "ndjson"})
_UTF16_BOMS = (codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)


def _utf16_as_utf8(data: bytes, filename: str | None) -> bytes:
    """A UTF-16 file with its byte-order mark (what Excel's "Unicode text" writes) as UTF-8; others unchanged."""
    if not data.startswith(_UTF16_BOMS):
        return data
    try:
        return data.decode("utf-16").encode("utf-8")
    except UnicodeDecodeError as exc:
        raise IngestError(
            422,
            "bad-encoding",
            f"{filename or 'the upload'} starts as UTF-16 but is not: {exc}",
            filename=filename,
        ) from exc


def _is_utf8(data: bytes) -> bool:
    """Whether ``data`` is valid UTF-8, checked in 1 MiB pieces (no copy of the whole file); plain ASCII, the
    common case, at once (``bytes.isascii``: 0.2 ms for 3.8 MB, not 0.4 ms)."""
    if data.isascii():
        return True
    decoder = codecs.getincrementaldecoder("utf-8")()
    try:
        for start in range(0, len(data), 1 << 20):
            decoder.decode(data[start : start + (1 << 20)])
        decoder.decode(b"", final=True)
    except UnicodeDecodeError:
        return False
    return True


def _legacy_as_utf8(data: bytes) -> bytes:
    """A text table that is not UTF-8 read as a Windows PC writes it (cp1252, a superset of Latin-1 in
    the printable range: ``°C`` is byte 0xB0), else as Latin-1, which decodes any byte."""
    if _is_utf8(data):
        return data
    try:
        return data.decode("cp1252").encode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1").encode("utf-8")


#: Longest line of a CSV [bytes] (pyarrow's parse block) and most columns of its header.
MAX_CSV_LINE_BYTES = 1 << 20
MAX_CSV_COLUMNS = 4096


def _csv_shape_error(data: bytes, filename: str | None) -> IngestError | None:
    """A CSV's header that is too wide or too long to be a trip log's, found before parsing."""
    shown = filename or "upload"
    end = data.find(b"\n")
    end = end if end >= 0 else len(data)
    columns = max(data.count(b",", 0, end), data.count(b";", 0, end)) + 1  # (no copy of the line)
    if columns > MAX_CSV_COLUMNS:
        return IngestError(
            422,
            "too-many-columns",
            f"{shown}'s header has {columns} columns; a trip log has at most {MAX_CSV_COLUMNS}",
            location=f"{shown} line 1",
            filename=filename,
        )
    if end > MAX_CSV_LINE_BYTES:
        return _long_line(shown, 1, filename)
    return None


def _long_line(shown: str, line: int, filename: str | None) -> IngestError:
    return IngestError(
        422,
        "line-too-long",
        f"{shown} line {line} is longer than {MAX_CSV_LINE_BYTES} bytes: not a row of a trip log",
        location=f"{shown} line {line}",
        filename=filename,
    )


def _first_long_line(data: bytes) -> int | None:
    """The number of the first line longer than MAX_CSV_LINE_BYTES (only when the parser gave up on one)."""
    found = re.search(rb"[^\n]{%d}" % (MAX_CSV_LINE_BYTES + 1), data)
    return None if found is None else data.count(b"\n", 0, found.start()) + 1


def read_trace(
    data: bytes | str | os.PathLike,
    filename: str | None = None,
    format: str | None = None,
    *,
    dbc: str | os.PathLike | None = None,
    options: Mapping[str, object] | None = None,
) -> Trace:
    """Read any supported file into a canonical :class:`Trace`.

    Parameters
    ----------
    data : file content (bytes), or a path (``os.PathLike``, or a ``str`` without a newline; a
        ``str`` with newlines is taken as the text content itself). Gzip is inflated transparently.
    filename : name used for format detection and in error locations (default: the path's name).
    format : a key of ``READERS`` to skip detection.
    dbc : optional DBC file for manufacturer signals in CAN logs.
    options : reader and grid options, e.g. ``{"follower": 3}`` (OpenACC), ``{"grid_hz": 10}``,
        ``{"max_gap_s": 5.0}``, ``{"max_bytes": ...}``; text in UTF-16 with a byte-order mark, and CSV/NDJSON
        that is not UTF-8 (cp1252, else Latin-1) are read as UTF-8; the vehicle for a fuel rate derived from intake
        air when the file has none: ``{"fuel_type": "petrol", "displacement_l": 1.4}``, optionally
        ``volumetric_efficiency`` and ``fuel_density_g_per_l`` (:mod:`app.ingest.fuel`); for tables,
        ``{"column_map": {"Vitesse (km/h)": "speed_kmh"}}`` (a source header -> a canonical header with
        its unit; :mod:`app.ingest.tabular`).

    Raises
    ------
    IngestError
        415 unknown format, 413 too large, 422 bad content (with ``code`` and ``location``).
    """
    opts = dict(options or {})
    if dbc is not None:
        opts["dbc"] = os.fspath(dbc)
    if isinstance(data, (bytes, bytearray, memoryview)):
        raw_bytes = bytes(data)
    elif isinstance(data, str) and "\n" in data:
        raw_bytes = data.encode("utf-8")
    elif isinstance(data, (str, os.PathLike)):
        path = Path(data)
        raw_bytes = path.read_bytes()
        filename = filename or path.name
    else:
        raise ValueError(f"data must be bytes, str or os.PathLike, got {type(data).__name__}")
    max_bytes = int(opts.pop("max_bytes", DEFAULT_MAX_BYTES))
    if filename and filename.lower().endswith(".gz"):
        filename_inner = filename[:-3]
    else:
        filename_inner = filename
    raw_bytes = inflate_upload(raw_bytes, max_bytes, filename)
    if not raw_bytes or raw_bytes.isspace():  # no copy of the file, unlike strip()
        raise IngestError(422, "empty-file", f"{filename or 'the upload'} is empty", filename=filename)
    raw_bytes = _utf16_as_utf8(raw_bytes, filename)
    fmt = format or detect_format(raw_bytes, filename_inner)
    if fmt in TEXT_TABLES:
        raw_bytes = _legacy_as_utf8(raw_bytes)
    if fmt not in READERS:
        raise IngestError(
            415,
            "unknown-format",
            f"format {fmt!r} is not supported; supported: {', '.join(sorted(READERS))}",
            filename=filename,
        )
    shown = filename or "upload"
    if fmt == "csv" and (shape := _csv_shape_error(raw_bytes, filename)) is not None:
        raise shape
    try:
        raw = READERS[fmt].read(raw_bytes, shown, opts)
        return canonicalise(raw, filename=filename, options=opts)
    except IngestError as exc:
        if exc.filename is None:
            exc.filename = filename
        if fmt == "csv" and exc.code == "bad-csv" and (line := _first_long_line(raw_bytes)) is not None:
            raise _long_line(shown, line, filename) from exc
        raise
    except (UnicodeDecodeError, gzip.BadGzipFile) as exc:
        raise IngestError(
            422, "bad-encoding", f"{shown} is not readable as {fmt}: {exc}", filename=filename
        ) from exc
