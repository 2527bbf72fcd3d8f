"""OBD-II service 01 responses (SAE J1979) decoded from raw CAN frames, vectorised.

A response is accepted when it comes from an ECU response identifier — 11-bit 0x7E8..0x7EF or
29-bit 0x18DAF1xx (ISO 15765-4) — and is an ISO-TP single frame (first byte ``0x0N``, N = payload
length 1..7) whose payload starts with 0x41 (positive response to service 01), then the PID, then
the data bytes A, B, C, D. Multi-frame pieces (first frame 0x1N, consecutive 0x2N, flow control
0x3N), other services and other traffic are skipped and counted, never decoded.

Formulas (A..D the data bytes; J1979 / ISO 15031-5):

=====  ===========================  ==========================  ===============================
PID    quantity                     formula                     canonical column
=====  ===========================  ==========================  ===============================
0x04   calculated load              100 A / 255 %               engine_load_pct
0x05   coolant temperature          A - 40 degC                 coolant_c
0x0B   intake manifold pressure     A kPa                       map_kpa
0x0C   engine speed                 (256 A + B) / 4 rpm         rpm
0x0D   vehicle speed                A km/h                      speed_mps (/3.6)
0x0F   intake air temperature       A - 40 degC                 intake_air_temp_c
0x10   mass air flow                (256 A + B) / 100 g/s       maf_gps
0x11   throttle position            100 A / 255 %               throttle_pct
0x2C   commanded EGR                100 A / 255 %               egr_pct
0x2F   fuel tank level              100 A / 255 %               fuel_level_pct
0x33   barometric pressure          A kPa                       baro_kpa
0x42   control module voltage       (256 A + B) / 1000 V        battery_v
0x46   ambient air temperature      A - 40 degC                 air_temp_c
0x49   accelerator pedal D          100 A / 255 %               gas_pedal_pct
0x4A   accelerator pedal E          100 A / 255 %               gas_pedal_e_pct
0x5E   engine fuel rate             (256 A + B) / 20 l/h        fuel_rate_lps (/3600)
0x62   actual engine torque         A - 125 %                   torque_pct
0xA6   odometer                     (A<<24|B<<16|C<<8|D) / 10   odometer_km
=====  ===========================  ==========================  ===============================
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

#: pid -> (canonical column, number of data bytes, decoder of the (n, 4) float array of A..D)
PIDS: dict[int, tuple[str, int, Callable[[np.ndarray], np.ndarray]]] = {
    0x04: ("engine_load_pct", 1, lambda d: d[:, 0] * (100.0 / 255.0)),
    0x05: ("coolant_c", 1, lambda d: d[:, 0] - 40.0),
    0x0B: ("map_kpa", 1, lambda d: d[:, 0]),
    0x0C: ("rpm", 2, lambda d: (256.0 * d[:, 0] + d[:, 1]) / 4.0),
    0x0D: ("speed_mps", 1, lambda d: d[:, 0] / 3.6),
    0x0F: ("intake_air_temp_c", 1, lambda d: d[:, 0] - 40.0),
    0x10: ("maf_gps", 2, lambda d: (256.0 * d[:, 0] + d[:, 1]) / 100.0),
    0x11: ("throttle_pct", 1, lambda d: d[:, 0] * (100.0 / 255.0)),
    0x2C: ("egr_pct", 1, lambda d: d[:, 0] * (100.0 / 255.0)),
    0x2F: ("fuel_level_pct", 1, lambda d: d[:, 0] * (100.0 / 255.0)),
    0x33: ("baro_kpa", 1, lambda d: d[:, 0]),
    0x42: ("battery_v", 2, lambda d: (256.0 * d[:, 0] + d[:, 1]) / 1000.0),
    0x46: ("air_temp_c", 1, lambda d: d[:, 0] - 40.0),
    0x49: ("gas_pedal_pct", 1, lambda d: d[:, 0] * (100.0 / 255.0)),
    0x4A: ("gas_pedal_e_pct", 1, lambda d: d[:, 0] * (100.0 / 255.0)),
    0x5E: ("fuel_rate_lps", 2, lambda d: (256.0 * d[:, 0] + d[:, 1]) / 20.0 / 3600.0),
    0x62: ("torque_pct", 1, lambda d: d[:, 0] - 125.0),
    0xA6: (
        "odometer_km",
        4,
        lambda d: (d[:, 0] * 16777216.0 + d[:, 1] * 65536.0 + d[:, 2] * 256.0 + d[:, 3]) / 10.0,
    ),
}

CAN_EFF_FLAG = 0x80000000  # SocketCAN's extended-frame flag, cleared from identifiers


@dataclass
class ObdDecode:
    """Decoded samples per canonical column and what was skipped.

    ``samples[column] = (t_s, values, frame_numbers)``; counts are numbers of frames.
    """

    samples: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
    n_frames: int
    n_obd: int
    n_response_frames: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    unknown_pids: dict[int, int] = field(default_factory=dict)
    ecus: dict[str, int] = field(default_factory=dict)


def response_mask(arb_id: np.ndarray, is_extended: np.ndarray) -> np.ndarray:
    """Frames sent by an OBD ECU: 0x7E8..0x7EF (11-bit) or 0x18DAF1xx (29-bit)."""
    arb_id = arb_id.astype(np.int64)
    std = ~is_extended & (arb_id >= 0x7E8) & (arb_id <= 0x7EF)
    ext = is_extended & ((arb_id & 0x1FFFFF00) == 0x18DAF100)
    return std | ext


def decode(
    t_s: np.ndarray,
    arb_id: np.ndarray,
    is_extended: np.ndarray,
    data: np.ndarray,
    dlc: np.ndarray,
    frame_numbers: np.ndarray | None = None,
) -> ObdDecode:
    """Decode OBD-II service 01 single-frame responses.

    Parameters
    ----------
    t_s : frame times [s], shape (n,).
    arb_id : arbitration identifiers (without flag bits), shape (n,).
    is_extended : True for 29-bit identifiers, shape (n,).
    data : first eight data bytes, zero padded, uint8 shape (n, 8).
    dlc : data length [bytes], shape (n,).
    frame_numbers : source frame number per row (default 1..n), for error locations.
    """
    n = int(t_s.size)
    if frame_numbers is None:
        frame_numbers = np.arange(1, n + 1, dtype=np.int64)
    resp = response_mask(arb_id, is_extended)
    skipped: dict[str, int] = {}
    idx = np.flatnonzero(resp)
    d = data[idx]
    length = dlc[idx].astype(np.int64)
    pci = d[:, 0].astype(np.int64)
    pci_type = pci >> 4
    n_payload = pci & 0x0F
    single = (pci_type == 0) & (n_payload >= 1) & (n_payload <= 7) & (n_payload < length)
    skipped["ISO-TP multi-frame (first/consecutive/flow control)"] = int(np.isin(pci_type, (1, 2, 3)).sum())
    skipped["malformed ISO-TP frame"] = int((~single & ~np.isin(pci_type, (1, 2, 3))).sum())
    positive01 = single & (d[:, 1] == 0x41) & (n_payload >= 2)
    skipped["other OBD service or negative response"] = int((single & ~positive01).sum())
    pid = d[:, 2].astype(np.int64)
    samples: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    unknown: dict[int, int] = {}
    ecus: dict[str, int] = {}
    n_obd = 0
    short = 0
    for p in np.unique(pid[positive01]):
        p = int(p)
        sel = positive01 & (pid == p)
        spec = PIDS.get(p)
        if spec is None:
            unknown[p] = int(sel.sum())
            continue
        column, nbytes, formula = spec
        enough = sel & (n_payload >= 2 + nbytes)
        short += int((sel & ~enough).sum())
        rows = idx[enough]
        if rows.size == 0:
            continue
        # One ECU per PID: when several answer (engine and gearbox both report speed), keep the busiest
        # (ties: the lowest identifier, np.unique sorts them).
        ids = arb_id[rows]
        uniq, counts = np.unique(ids, return_counts=True)
        best = uniq[np.argmax(counts)]
        for u, c in zip(uniq, counts, strict=True):
            ecus[f"0x{int(u):X}"] = ecus.get(f"0x{int(u):X}", 0) + int(c)
        if uniq.size > 1:
            skipped[f"PID 0x{p:02X} from a second ECU"] = int(counts.sum() - counts.max())
            keep = ids == best
            rows, enough_rows = rows[keep], np.flatnonzero(enough)[keep]
        else:
            enough_rows = np.flatnonzero(enough)
        values = formula(d[enough_rows, 3:7].astype(np.float64))
        samples[column] = (t_s[rows], values, frame_numbers[rows])
        n_obd += rows.size
    if short:
        skipped["response shorter than its PID's data"] = short
    return ObdDecode(
        samples=samples,
        n_frames=n,
        n_obd=n_obd,
        n_response_frames=int(idx.size),
        skipped={k: v for k, v in skipped.items() if v},
        unknown_pids=unknown,
        ecus=ecus,
    )
