"""CAN frames, one at a time, into samples: OBD-II answers through :mod:`app.ingest.obd`, DBC signals through
cantools.

A *sample* is one instant and the canonical columns measured at it (docs/nomenclature.md): one OBD-II
answer (a single-PID answer gives one column, an answer to a request of several PIDs gives several), or
one frame of a DBC message with signals that map onto canonical columns (a radar frame: ``leader_gap_m``
and ``leader_rel_speed_mps``). Columns not measured at that instant are absent.

OBD-II answers come from the response identifiers of :func:`app.ingest.obd.response_mask` (0x7E8..0x7EF,
0x18DAF1xx), are reassembled by :class:`app.feeder.isotp.Reassembler` (single frames, and multi-frame
answers a live poller has asked for with flow control, or a log recorded) and decoded by
:func:`app.ingest.obd.decode_response`, the table the file readers use. When two ECUs answer one PID
(engine and gearbox both report speed), the first ECU heard for a column keeps it and the other's
values are counted and left out — the causal form of the file reader's "busiest ECU" rule.

DBC signals map onto canonical columns as in :mod:`app.ingest.canlog` (a signal's name and unit, or
``dbc_map``); only messages with a mapped signal are decoded.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from app.feeder.isotp import Reassembler
from app.ingest import obd


@dataclass(frozen=True)
class Sample:
    """One instant: ``t`` [s, Unix time] and canonical column -> value (SI units of the column's suffix)."""

    t: float
    values: dict[str, float]


@dataclass
class Decoded:
    """What one frame gave: ``samples``; ``payload`` a complete ISO-TP payload of an OBD-II response
    identifier (for a poller to pair with its request); ``first_frame`` True on the first frame of a
    multi-frame answer (a live poller sends flow control)."""

    samples: list[Sample] = field(default_factory=list)
    payload: bytes | None = None
    first_frame: bool = False


class FrameDecoder:
    """Frames -> samples. ``dbc``: path of a DBC file; ``dbc_map``: DBC signal name -> canonical column;
    ``on_problem(text)``: told the first occurrence of each kind of decoding problem."""

    def __init__(self, dbc: str | None = None, dbc_map: dict[str, str] | None = None, on_problem=None):
        from app.ingest.canlog import dbc_conversion, load_dbc

        self.on_problem = on_problem  # called with the first occurrence of each kind of decoding problem

        self.reassembler = Reassembler()
        self.counts: Counter[str] = Counter()
        self.problems: dict[str, str] = {}  # first occurrence of each kind of decoding problem
        self._owner: dict[str, int] = {}
        self._is_response: dict[tuple[int, bool], bool] = {}
        self._db = load_dbc({"dbc": dbc})
        self._convs: dict[int, dict[str, object]] = {}
        if self._db is not None:
            mapping = dict(dbc_map or {})
            for message in self._db.messages:
                for sig in message.signals:
                    conv = dbc_conversion(sig, mapping)
                    if conv is not None:
                        self._convs.setdefault(message.frame_id, {})[sig.name] = conv

    @property
    def dbc_columns(self) -> list[str]:
        return sorted({c.column for convs in self._convs.values() for c in convs.values()})

    def _response(self, arb_id: int, extended: bool) -> bool:
        key = (arb_id, extended)
        hit = self._is_response.get(key)
        if hit is None:
            hit = bool(obd.response_mask(np.array([arb_id]), np.array([extended]))[0])
            self._is_response[key] = hit
        return hit

    def feed(self, msg, t: float | None = None) -> Decoded:
        """Decode one python-can message; ``t`` [s] replaces its timestamp (a replayed log's own clock)."""
        out = Decoded()
        if msg.is_error_frame or msg.is_remote_frame:
            self.counts["error or remote frames"] += 1
            return out
        t = msg.timestamp if t is None else t
        arb_id = msg.arbitration_id
        if self._response(arb_id, msg.is_extended_id):
            kind, payload = self.reassembler.feed(arb_id, t, bytes(msg.data))
            out.first_frame = kind == "first"
            if payload is not None:
                out.payload = payload
                sample = self._obd_sample(arb_id, t, payload)
                if sample is not None:
                    out.samples.append(sample)
            return out
        convs = self._convs.get(arb_id)
        if convs is not None:
            sample = self._dbc_sample(arb_id, t, bytes(msg.data), convs)
            if sample is not None:
                out.samples.append(sample)
        return out

    def _problem(self, text: str) -> None:
        key = text.split(")", 1)[0] + ")" if text.startswith("PID") and ")" in text else text
        self.counts[f"decoding problem: {key}"] += 1
        if key not in self.problems:
            self.problems[key] = text
            if self.on_problem is not None:
                self.on_problem(text)

    def _obd_sample(self, sender: int, t: float, payload: bytes) -> Sample | None:
        if payload[0] == 0x7F:
            self.counts["negative responses"] += 1
            return None
        if payload[0] != 0x41 or len(payload) < 2:
            self.counts["other services"] += 1
            return None
        if payload[1] in obd.SUPPORT_PIDS:
            self.counts["support bitmaps"] += 1
            return None
        values, problems = obd.decode_response(payload)
        for text in problems:
            self._problem(text)
        kept: dict[str, float] = {}
        for column, value in values.items():
            owner = self._owner.setdefault(column, sender)
            if owner == sender:
                kept[column] = value
            else:
                self.counts[f"{column} from a second ECU (0x{sender:X}), left out"] += 1
        if not kept:
            return None
        self.counts["OBD samples"] += 1
        return Sample(t, kept)

    def _dbc_sample(self, frame_id: int, t: float, data: bytes, convs: dict) -> Sample | None:
        from cantools.database.errors import DecodeError

        try:
            decoded = self._db.decode_message(frame_id, data, decode_choices=False)
        except (DecodeError, ValueError, KeyError, IndexError):
            self.counts["DBC frames that did not decode"] += 1
            return None
        values = {}
        for name, conv in convs.items():
            raw = decoded.get(name)
            if isinstance(raw, int | float):
                value = float(raw) * conv.scale + conv.offset
                if math.isfinite(value):
                    values[conv.column] = value
        if not values:
            return None
        self.counts["DBC samples"] += 1
        return Sample(t, values)
