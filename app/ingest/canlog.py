"""CAN bus logs: candump ``.log``, Vector ``.asc`` / ``.blf``, PCAN ``.trc``, python-can ``.csv``.

Every format becomes the same frame arrays (time, identifier, 29-bit flag, eight data bytes, DLC)
and goes through the one OBD-II decoder (:mod:`app.ingest.obd`) and, when a DBC file is given,
through cantools for manufacturer signals (``options["dbc"]`` a DBC file's path, or ``options["dbc_text"]`` its
content, as the service stores a vehicle's DBC; ``options["dbc_map"]`` maps a signal onto a canonical column by
name). candump text is parsed vectorised with pyarrow (one
regular-expression check, one split per line, hex decoding in bulk); the binary and vendor formats
are read with python-can's own readers. Time stamps of at least 1e9 s are taken as Unix time and
give ``started_at``.
"""

from __future__ import annotations

import io
import re
import struct
import zlib
from datetime import UTC, datetime
from functools import lru_cache
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv

from app.ingest import obd
from app.ingest.errors import bad_content
from app.ingest.trace import RawSignals, Signal
from app.ingest.units import Conversion, column_table, convert_unit, map_column

EPOCH_MIN_S = 1e9
_CANDUMP_LINE = r"^\s*\(\d+(\.\d+)?\)\s+\S+\s+[0-9A-Fa-f]{3,8}#"
_CANDUMP_STRICT = r"^\(\d+(\.\d+)?\) \S+ [0-9A-Fa-f]{3,8}#"
CAN_ERR_FLAG = 0x20000000


class Frames:
    """Frame arrays of one log: ``t_s`` [s], ``arb_id``, ``is_extended``, ``data`` (n, 8) uint8, ``dlc``."""

    def __init__(
        self, t_s, arb_id, is_extended, data, dlc, frame_numbers, n_total: int, skipped: dict[str, int]
    ):
        self.t_s = t_s
        self.arb_id = arb_id
        self.is_extended = is_extended
        self.data = data
        self.dlc = dlc
        self.frame_numbers = frame_numbers
        self.n_total = n_total
        self.skipped = skipped


def _hex_matrix(hex_strings: pa.Array) -> tuple[np.ndarray, np.ndarray]:
    """(n, 8) uint8 bytes and DLC from hex payload strings (first 8 bytes, zero padded)."""
    dlc = (pc.utf8_length(hex_strings).to_numpy(zero_copy_only=False) // 2).astype(np.int64)
    padded = pc.utf8_slice_codeunits(pc.utf8_rpad(hex_strings, width=16, padding="0"), 0, 16)
    if len(padded) == 0:
        return np.zeros((0, 8), np.uint8), dlc
    padded = padded.cast(pa.large_string())
    # every entry is now exactly 16 characters: the string buffer is their concatenation
    offsets = np.frombuffer(padded.buffers()[1], dtype=np.int64)[
        padded.offset : padded.offset + len(padded) + 1
    ]
    text = padded.buffers()[2].to_pybytes()[offsets[0] : offsets[-1]]
    data = np.frombuffer(bytes.fromhex(text.decode("ascii")), dtype=np.uint8).reshape(-1, 8)
    return data, np.minimum(dlc, 64)


def sniff_candump(data: bytes) -> bool:
    head = data[:2048].decode("utf-8", errors="replace").lstrip().splitlines()
    return bool(head) and re.match(_CANDUMP_LINE, head[0]) is not None


def frames_from_candump(data: bytes, name: str, wanted_ids: frozenset[int]) -> Frames:
    """Parse candump ``-L`` text vectorised, keeping OBD response frames and ``wanted_ids``."""
    try:
        table = pacsv.read_csv(
            io.BytesIO(data),
            read_options=pacsv.ReadOptions(column_names=["line"], block_size=1 << 24),
            parse_options=pacsv.ParseOptions(
                delimiter="\x1f", quote_char=False, escape_char=False, ignore_empty_lines=False
            ),
            convert_options=pacsv.ConvertOptions(
                column_types={"line": pa.string()}, strings_can_be_null=False
            ),
        )
    except pa.ArrowException as exc:  # empty input, bytes that are not UTF-8 text
        raise bad_content("bad-candump", f"{name} is not candump text: {exc}", location=name) from exc
    lines = table["line"].combine_chunks()
    stripped = pc.ascii_trim_whitespace(lines)
    nonempty = pc.not_equal(stripped, "")
    strict = pc.match_substring_regex(stripped, _CANDUMP_STRICT)  # single spaces: the fast split works
    odd = pc.and_(nonempty, pc.invert(strict)).to_numpy(zero_copy_only=False)
    if odd.any():
        bad = odd & ~pc.match_substring_regex(stripped, _CANDUMP_LINE).to_numpy(zero_copy_only=False)
        if bad.any():
            i = int(np.argmax(bad))
            raise bad_content(
                "bad-candump",
                f"line is not a candump frame '(time) interface ID#DATA': {lines[i].as_py()[:80]!r}",
                location=f"{name} line {i + 1}",
            )
    keep_lines = np.flatnonzero(nonempty.to_numpy(zero_copy_only=False))
    kept = stripped.take(pa.array(keep_lines))
    if odd.any():
        parts = pc.split_pattern_regex(kept, r"\s+", max_splits=3)
    else:
        parts = pc.split_pattern(kept, " ", max_splits=3)
    ts_text = pc.list_element(parts, 0)
    frame = pc.list_element(parts, 2)
    t_all = pc.cast(pc.utf8_slice_codeunits(ts_text, 1, -1), pa.float64()).to_numpy(zero_copy_only=False)
    id_data = pc.split_pattern(frame, "#", max_splits=1)
    id_text = pc.list_element(id_data, 0)
    payload = pc.list_element(id_data, 1)
    uniq = pc.unique(id_text)
    uniq_int = np.array([int(s, 16) for s in uniq.to_pylist()], dtype=np.int64)
    uniq_ext = np.array([len(s) == 8 for s in uniq.to_pylist()], dtype=bool)
    code = pc.index_in(id_text, value_set=uniq).to_numpy(zero_copy_only=False)
    arb_all = uniq_int[code]
    ext_all = uniq_ext[code]
    error = (arb_all & CAN_ERR_FLAG).astype(bool) & ext_all
    remote = pc.starts_with(payload, "R").to_numpy(zero_copy_only=False)
    fd = pc.starts_with(payload, "#").to_numpy(zero_copy_only=False)
    wanted = obd.response_mask(arb_all, ext_all)
    if wanted_ids:
        wanted |= np.isin(arb_all, np.fromiter(wanted_ids, dtype=np.int64))
    take = wanted & ~error & ~remote
    idx = np.flatnonzero(take)
    pay = payload.take(pa.array(idx))
    fd_take = fd[idx]
    if fd_take.any():  # CAN FD: "ID##<flags><data>"; drop the separator and the flags nibble
        pay = pc.if_else(pa.array(fd_take), pc.utf8_slice_codeunits(pay, 2), pay)
    try:
        data_u8, dlc = _hex_matrix(pay)
    except (ValueError, UnicodeDecodeError) as exc:
        raise bad_content("bad-candump", f"a frame's data is not hexadecimal: {exc}", location=name) from exc
    skipped = {
        k: int(v) for k, v in {"error frames": error.sum(), "remote frames": remote.sum()}.items() if v
    }
    return Frames(
        t_all[idx],
        arb_all[idx],
        ext_all[idx].astype(bool),
        data_u8,
        dlc,
        (keep_lines[idx] + 1).astype(np.int64),
        n_total=int(keep_lines.size),
        skipped=skipped,
    )


def frames_from_messages(messages) -> Frames:
    """Collect python-can messages (any reader) into frame arrays."""
    t, ids, ext, payloads, dlcs, numbers = [], [], [], [], [], []
    skipped = {"error frames": 0, "remote frames": 0}
    n = 0
    for n, msg in enumerate(messages, start=1):
        if msg.is_error_frame:
            skipped["error frames"] += 1
            continue
        if msg.is_remote_frame:
            skipped["remote frames"] += 1
            continue
        t.append(msg.timestamp)
        ids.append(msg.arbitration_id)
        ext.append(msg.is_extended_id)
        payloads.append(bytes(msg.data[:8]).ljust(8, b"\0"))
        dlcs.append(len(msg.data))
        numbers.append(n)
    data = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(-1, 8)
    return Frames(
        np.asarray(t, np.float64),
        np.asarray(ids, np.int64),
        np.asarray(ext, bool),
        data,
        np.asarray(dlcs, np.int64),
        np.asarray(numbers, np.int64),
        n_total=n,
        skipped={k: v for k, v in skipped.items() if v},
    )


def load_dbc(options: dict):
    """The cantools database of ``options["dbc"]`` (a path) or ``options["dbc_text"]`` (DBC text), else None.

    A DBC that does not load is a 422 ``bad-dbc`` naming the file and cantools' reason.
    """
    path, text = options.get("dbc"), options.get("dbc_text")
    if path is not None and text is not None:
        raise ValueError("options['dbc'] (a path) and options['dbc_text'] (its content) exclude each other")
    if text is not None:
        return parse_dbc_text(text)
    if path is None:
        return None
    try:
        text = Path(path).read_text(encoding="cp1252")  # cantools' own encoding of a .dbc file
    except (OSError, UnicodeDecodeError) as exc:
        raise bad_content("bad-dbc", f"DBC does not load: {exc}", location=str(path)) from exc
    return _parse_dbc(text, str(path))


#: Most frames (``BO_``) and signals (``SG_``) a DBC may define. cantools parses about a millisecond per frame, in
#: the request or job that meets the file, and keeps what it parsed in memory: 4 Mi characters of 20,000 small frames
#: took 22 s and 425 MB. An 11-bit bus has 2048 identifiers; the largest OEM and J1939 files define a few thousand.
MAX_DBC_MESSAGES, MAX_DBC_SIGNALS = 4096, 65536
_DBC_MESSAGE = re.compile(r"^[ \t]*BO_[ \t]", re.MULTILINE)
_DBC_SIGNAL = re.compile(r"^[ \t]*SG_[ \t]", re.MULTILINE)


def _parse_dbc(text: str, location: str):
    """A DBC's text as a cantools database; 422 ``bad-dbc`` at ``location`` when it defines more than
    ``MAX_DBC_MESSAGES`` frames or ``MAX_DBC_SIGNALS`` signals (counted before cantools runs) or does not parse."""
    import cantools

    messages, signals = len(_DBC_MESSAGE.findall(text)), len(_DBC_SIGNAL.findall(text))
    if messages > MAX_DBC_MESSAGES or signals > MAX_DBC_SIGNALS:
        raise bad_content(
            "bad-dbc",
            f"This DBC defines {messages} frames and {signals} signals; at most {MAX_DBC_MESSAGES} frames and "
            f"{MAX_DBC_SIGNALS} signals are read (keep the frames of this vehicle's bus)",
            location=location,
        )
    try:
        return cantools.database.load_string(text, database_format="dbc", strict=False)
    except Exception as exc:  # cantools raises parser-specific errors
        raise bad_content("bad-dbc", f"DBC does not load: {exc}", location=location) from exc


@lru_cache(maxsize=8)
def parse_dbc_text(text: str):
    """:func:`_parse_dbc` of a DBC's content, kept for the next upload of the same vehicle (a large OEM file takes
    a noticeable part of a second to parse)."""
    return _parse_dbc(text, "dbc")


def dbc_conversion(signal, mapping: dict[str, str]) -> Conversion | None:
    unit = (signal.unit or "").strip()
    target = mapping.get(signal.name)
    if target is not None:
        if target not in column_table():
            raise ValueError(f"options['dbc_map'][{signal.name!r}] = {target!r} is not a canonical column")
        return convert_unit(target, unit, location=f"DBC signal {signal.name}")
    if unit:
        return map_column(f"{signal.name} [{unit}]")
    return map_column(signal.name)


def _dbc_samples(db, frames: Frames, mapping: dict[str, str]) -> tuple[dict[str, tuple], list[str]]:
    out: dict[str, tuple[list, list, list]] = {}
    from cantools.database.errors import DecodeError

    problems: list[str] = []
    convs: dict[tuple[int, str], Conversion] = {}
    for message in db.messages:
        for sig in message.signals:
            conv = dbc_conversion(sig, mapping)
            if conv is not None:
                convs[(message.frame_id, sig.name)] = conv
    # only messages with a signal that maps onto the trace are decoded (a 100 Hz IMU whose device axes map
    # onto no canonical column costs nothing)
    ids = {frame_id for frame_id, _ in convs}
    if not ids:
        return {}, []
    sel = np.flatnonzero(np.isin(frames.arb_id, np.fromiter(ids, dtype=np.int64)))
    failed = 0
    for k in sel:
        frame_id = int(frames.arb_id[k])
        try:
            decoded = db.decode_message(
                frame_id, bytes(frames.data[k, : frames.dlc[k]]), decode_choices=False
            )
        except (DecodeError, ValueError, KeyError, IndexError):  # short or inconsistent payloads
            failed += 1
            continue
        for sig_name, value in decoded.items():
            conv = convs.get((frame_id, sig_name))
            if conv is None:
                continue
            ts, vs, ns = out.setdefault(conv.column, ([], [], []))
            ts.append(frames.t_s[k])
            vs.append(float(value) * conv.scale + conv.offset)
            ns.append(frames.frame_numbers[k])
    if failed:
        problems.append(f"{failed} frames with a DBC identifier did not decode")
    return {c: (np.asarray(t), np.asarray(v), np.asarray(n)) for c, (t, v, n) in out.items()}, problems


def to_signals(frames: Frames, source_format: str, name: str, options: dict) -> RawSignals:
    """OBD (and DBC) decoding of frame arrays into raw canonical signals."""
    db = load_dbc(options)
    decoded = obd.decode(
        frames.t_s, frames.arb_id, frames.is_extended, frames.data, frames.dlc, frames.frame_numbers
    )
    samples = dict(decoded.samples)
    problems: list[str] = []
    if db is not None:
        dbc_samples, dbc_problems = _dbc_samples(db, frames, dict(options.get("dbc_map") or {}))
        problems += dbc_problems
        for column, s in dbc_samples.items():
            if column in samples:
                problems.append(f"{column} is both an OBD PID and a DBC signal; the OBD PID is used")
            else:
                samples[column] = s
    if not samples:
        raise bad_content(
            "no-obd-responses",
            f"{name}: none of its {frames.n_total} frames is an OBD-II service 01 response "
            "(0x7E8-0x7EF or 0x18DAF1xx, ISO-TP single frame, 0x41)"
            + (" or a mapped DBC signal" if db else ""),
            location=f"{name} ({frames.n_total} frames)",
        )
    other = frames.n_total - sum(frames.skipped.values()) - decoded.n_response_frames
    skipped = {**frames.skipped, "other traffic (not an OBD response identifier)": other, **decoded.skipped}
    skipped = {k: v for k, v in skipped.items() if v > 0}
    if skipped:
        problems.append("frames skipped: " + ", ".join(f"{v} {k}" for k, v in skipped.items()))
    for p, rejection in sorted(decoded.rejected.items()):
        problems.append(
            f"PID 0x{p:02X} ({rejection.column}) left out: {rejection.reason} "
            f"(first: {name} frame {rejection.frame}); the trip is read without it"
        )
    if decoded.unknown_pids:
        problems.append(
            "service 01 PIDs not decoded: "
            + ", ".join(f"0x{p:02X} ({c})" for p, c in sorted(decoded.unknown_pids.items()))
        )
    t_first = min(float(s[0][0]) for s in samples.values() if len(s[0]))
    started_at = datetime.fromtimestamp(t_first, tz=UTC) if t_first >= EPOCH_MIN_S else None
    return RawSignals(
        source_format=source_format,
        signals={
            c: Signal(np.asarray(t, np.float64), np.asarray(v, np.float64), np.asarray(n, np.int64))
            for c, (t, v, n) in samples.items()
        },
        locate=lambda r: f"{name} frame {r}",
        started_at=started_at,
        problems=problems,
        extra={
            "frames": frames.n_total,
            "obd_responses": decoded.n_obd,
            "ecus": decoded.ecus,
            "skipped_frames": skipped,
        },
    )


def _dbc_ids(options: dict) -> frozenset[int]:
    db = load_dbc(options)
    return frozenset(m.frame_id for m in db.messages) if db is not None else frozenset()


def read_candump(data: bytes, name: str, options: dict) -> RawSignals:
    return to_signals(frames_from_candump(data, name, _dbc_ids(options)), "candump", name, options)


def _python_can(reader_factory, source_format: str):
    def read(data: bytes, name: str, options: dict) -> RawSignals:
        try:
            frames = frames_from_messages(reader_factory(data))
        except (
            ValueError,
            IndexError,
            KeyError,
            UnicodeDecodeError,
            struct.error,
            zlib.error,
            EOFError,
        ) as exc:
            # python-can's readers fail on broken files with these (BLF: struct/zlib errors on truncation)
            raise bad_content(
                f"bad-{source_format}", f"{name} does not parse as {source_format}: {exc}", location=name
            ) from exc
        return to_signals(frames, source_format, name, options)

    read.__doc__ = f"Read a {source_format} CAN log with python-can and decode its OBD-II responses."
    return read


def _text(data: bytes) -> io.StringIO:
    return io.StringIO(data.decode("utf-8", errors="strict"))


def _asc(data: bytes):
    import can

    return can.ASCReader(_text(data))


def _blf(data: bytes):
    import can

    return can.BLFReader(io.BytesIO(data))


def _trc(data: bytes):
    import can

    return can.TRCReader(_text(data))


def _can_csv(data: bytes):
    import can

    return can.CSVReader(_text(data))


read_asc = _python_can(_asc, "asc")
read_blf = _python_can(_blf, "blf")
read_trc = _python_can(_trc, "trc")
read_can_csv = _python_can(_can_csv, "can-csv")


def sniff_blf(data: bytes) -> bool:
    return data[:4] == b"LOGG"


def sniff_can_csv(data: bytes) -> bool:
    return (
        data[:64]
        .decode("utf-8", errors="replace")
        .lstrip("\ufeff")
        .startswith("timestamp,arbitration_id,extended")
    )


def sniff_asc(data: bytes) -> bool:
    head = data[:512].decode("utf-8", errors="replace").lower()
    return head.startswith("date ") and "base " in head


def sniff_trc(data: bytes) -> bool:
    return data[:64].decode("utf-8", errors="replace").lstrip().startswith(";$FILEVERSION")
