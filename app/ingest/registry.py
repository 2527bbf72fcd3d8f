"""Format registry, detection and the one entry point :func:`read_trace`."""

from __future__ import annotations

import gzip
import os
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


def _inflate(data: bytes, max_bytes: int, filename: str | None) -> bytes:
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
        ``{"max_gap_s": 5.0}``, ``{"max_bytes": ...}``; the vehicle for a fuel rate derived from intake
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
    raw_bytes = _inflate(raw_bytes, max_bytes, filename)
    if not raw_bytes or raw_bytes.isspace():  # no copy of the file, unlike strip()
        raise IngestError(422, "empty-file", f"{filename or 'the upload'} is empty", filename=filename)
    fmt = format or detect_format(raw_bytes, filename_inner)
    if fmt not in READERS:
        raise IngestError(
            415,
            "unknown-format",
            f"format {fmt!r} is not supported; supported: {', '.join(sorted(READERS))}",
            filename=filename,
        )
    shown = filename or "upload"
    try:
        raw = READERS[fmt].read(raw_bytes, shown, opts)
        return canonicalise(raw, filename=filename, options=opts)
    except IngestError as exc:
        if exc.filename is None:
            exc.filename = filename
        raise
    except (UnicodeDecodeError, gzip.BadGzipFile) as exc:
        raise IngestError(
            422, "bad-encoding", f"{shown} is not readable as {fmt}: {exc}", filename=filename
        ) from exc
