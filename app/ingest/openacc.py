"""JRC OpenACC platoon CSV (Makridis et al., Transp. Res. C 125 (2021) 103047).

Five metadata lines (``Date``, ``Vehicle_order``, ``Number_of_vehicles``, ``ACC``,
``Distance_setting``), a header, then 10 Hz rows: ``Time`` [s], per position i ``Speed{i}`` [m/s],
``E{i}``, ``N{i}`` [m], ``Lon{i}``, ``Lat{i}`` [deg], ``Alt{i}`` [m], and ``IVS{i}`` [m], the
bumper-to-bumper gap between vehicle i and the one behind it.

Option ``follower=i`` (2..n, default 2) makes vehicle i the ego car:
``speed_mps = Speed{i}``, ``leader_gap_m = IVS{i-1}``,
``leader_rel_speed_mps = Speed{i-1} - Speed{i}``, ``lat_deg``/``lon_deg`` of i; ``t_s = Time - Time[0]``.
"""

from __future__ import annotations

import io

import numpy as np
import pandas as pd

from app.ingest.errors import bad_content
from app.ingest.trace import RawSignals, Signal

METADATA_LINES = 5
HEADER_LINE = METADATA_LINES + 1


def sniff(head: str) -> bool:
    lines = head.splitlines()
    return len(lines) >= 2 and lines[0].startswith("Date,") and lines[1].startswith("Vehicle_order,")


def _metadata(text: str) -> dict[str, list[str]]:
    meta = {}
    for line in text.splitlines()[:METADATA_LINES]:
        key, *values = line.rstrip().split(",")
        meta[key] = [v for v in values if v != ""]
    return meta


def read(data: bytes, name: str, options: dict) -> RawSignals:
    head = data[:4096].decode("utf-8", errors="replace")
    if not sniff(head):
        raise bad_content(
            "bad-header",
            "an OpenACC file starts with 'Date,' and 'Vehicle_order,' metadata lines",
            location=f"{name} line 1",
        )
    meta = _metadata(head)
    try:
        table = pd.read_csv(io.BytesIO(data), skiprows=METADATA_LINES, engine="pyarrow")
    except Exception as exc:  # pyarrow raises several types for malformed CSV
        raise bad_content(
            "bad-csv", f"the OpenACC table does not parse: {exc}", location=f"{name} line {HEADER_LINE}"
        ) from exc
    n_vehicles = sum(1 for c in table.columns if str(c).startswith("Speed"))
    follower = options.get("follower", 2)
    if not isinstance(follower, int) or isinstance(follower, bool) or not 2 <= follower <= n_vehicles:
        raise ValueError(f"options['follower'] must be an integer position 2..{n_vehicles}, got {follower!r}")
    lead = follower - 1
    needed = ["Time", f"Speed{follower}", f"Speed{lead}", f"IVS{lead}"]
    absent = [c for c in needed if c not in table.columns]
    if absent:
        raise bad_content(
            "missing-column", f"OpenACC columns {absent} not found", location=f"{name} line {HEADER_LINE}"
        )

    def col(c: str) -> np.ndarray:
        return pd.to_numeric(table[c], errors="coerce").to_numpy(np.float64, na_value=np.nan)

    t = col("Time")
    v_f = col(f"Speed{follower}")
    values = {
        "speed_mps": v_f,
        "leader_gap_m": col(f"IVS{lead}"),
        "leader_rel_speed_mps": col(f"Speed{lead}") - v_f,
    }
    if f"Lat{follower}" in table.columns and f"Lon{follower}" in table.columns:
        values["lat_deg"] = col(f"Lat{follower}")
        values["lon_deg"] = col(f"Lon{follower}")
    rows = np.arange(t.size) + HEADER_LINE + 1
    order = meta.get("Vehicle_order", [])
    extra = {
        "follower": follower,
        "leader": lead,
        "n_vehicles": n_vehicles,
        "vehicle": order[follower - 1] if len(order) >= follower else None,
        "leader_vehicle": order[lead - 1] if len(order) >= lead else None,
        "acc": meta.get("ACC", [None])[0],
        "distance_setting": meta.get("Distance_setting", [None])[0],
        "date": "-".join(meta.get("Date", [])) or None,
    }
    return RawSignals(
        source_format="openacc",
        signals={k: Signal(t, v, rows) for k, v in values.items()},
        locate=lambda r: f"{name} line {r}",
        shared_clock=True,
        extra=extra,
    )
