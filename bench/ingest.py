"""Ingest benchmark: the canonical CSV path and the CAN (candump) path against their bare peers.

Synthesises a one-hour 10 Hz trace (36,000 rows) as a canonical CSV and as an OBD-II candump log
(request + single-frame response for rpm, speed, pedal and fuel rate every 100 ms, coolant and
manifold pressure every second, plus unrelated bus traffic), then times, best of ``--repeat`` runs:

* CSV: ``read_trace`` (parse + validate + canonicalise) vs bare ``pandas.read_csv(engine="pyarrow")``;
  target: at most 1.5x the bare time.
* CAN: ``read_trace`` (read + OBD decode + 10 Hz time grid) vs a bare python-can loop
  ``for msg in can.LogReader(path): pass``; target: at least 0.7x the bare frames/s.
* Grade: the CSV with a GNSS-like altitude column (the road grade derived from it, ``app.ingest.grade``) vs the
  same CSV with a logged grade column instead; target: at most 1.1x (the derivation adds < 10 % to a read).

Timings are the best of interleaved runs (CSV: 3 x ``--repeat``, CAN: ``--repeat``), so a load
spike from other processes on the machine hits both sides alike.

Run: ``.venv/bin/python bench/ingest.py [--repeat 3]``
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import can
import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.ingest import read_trace

N_ROWS = 36_000
DT_S = 0.1
CSV_TARGET = 1.5
CAN_TARGET = 0.7
GRADE_TARGET = 1.1


def synth_drive(rng: np.random.Generator) -> pd.DataFrame:
    """A plausible hour of driving at 10 Hz: speed from a smoothed random acceleration."""
    t = DT_S * np.arange(N_ROWS)
    acc = np.convolve(rng.normal(0, 0.6, N_ROWS), np.ones(50) / 50, mode="same")
    speed = np.clip(np.cumsum(acc) * DT_S + 15.0, 0.0, 36.0)
    acc = np.gradient(speed, DT_S)
    rpm = np.clip(800 + 70 * speed + 150 * np.maximum(acc, 0), 750, 4500)
    pedal = np.clip(10 + 60 * np.maximum(acc, 0) + 0.5 * speed, 0, 100)
    fuel_lph = np.clip(0.6 + 0.25 * speed + 8 * np.maximum(acc, 0), 0, 40)
    return pd.DataFrame(
        {
            "t_s": np.round(t, 3),
            "speed_kmh": np.round(speed * 3.6, 2),
            "rpm": np.round(rpm, 1),
            "gas_pedal_pct": np.round(pedal, 2),
            "fuel_rate_lph": np.round(fuel_lph, 3),
            "acc_mps2": np.round(acc, 4),
            "leader_gap_m": np.round(20 + 10 * np.sin(t / 60), 2),
            "leader_rel_speed_mps": np.round(np.cos(t / 60), 3),
            "coolant_c": np.round(80 + 10 * (1 - np.exp(-t / 600)), 1),
            "lat_deg": 45.0 + np.cumsum(speed) * DT_S / 111_000,
            "lon_deg": np.full(N_ROWS, 7.5),
            "brake_on": (acc < -0.5).astype(int),
        }
    )


def write_candump(df: pd.DataFrame, path: Path) -> int:
    """OBD request/response frames for the drive, in candump -L text; returns the frame count."""
    t0 = 1_700_000_000.0
    lines = []
    speed = np.round(df["speed_kmh"].to_numpy()).astype(int)
    rpm4 = np.round(df["rpm"].to_numpy() * 4).astype(int)
    pedal = np.round(df["gas_pedal_pct"].to_numpy() * 255 / 100).astype(int)
    fuel20 = np.round(df["fuel_rate_lph"].to_numpy() * 20).astype(int)
    coolant = np.round(df["coolant_c"].to_numpy() + 40).astype(int)
    for k in range(N_ROWS):
        t = t0 + k * DT_S
        fast = [
            ("0C", f"0441 0C{rpm4[k] >> 8:02X}{rpm4[k] & 0xFF:02X}"),
            ("0D", f"0341 0D{speed[k]:02X}"),
            ("49", f"0341 49{pedal[k]:02X}"),
            ("5E", f"0441 5E{fuel20[k] >> 8:02X}{fuel20[k] & 0xFF:02X}"),
        ]
        if k % 10 == 0:
            fast += [("05", f"0341 05{coolant[k]:02X}"), ("0B", "0341 0B65")]
        for j, (pid, resp) in enumerate(fast):
            ts = t + 0.012 * j
            lines.append(f"({ts:.6f}) can0 7DF#0201{pid}0000000000")
            body = resp.replace(" ", "")
            lines.append(f"({ts + 0.004:.6f}) can0 7E8#{body.ljust(16, '0')}")
        lines.append(f"({t + 0.09:.6f}) can0 3A1#{k & 0xFFFF:04X}11223344AABB")
    path.write_text("\n".join(lines) + "\n")
    return len(lines)


def best_of_interleaved(fns, repeat: int) -> list[float]:
    """Best wall time of each function, runs interleaved so machine load hits all alike."""
    best = [float("inf")] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(20261213)
    df = synth_drive(rng)
    with tempfile.TemporaryDirectory() as tmp:
        csv_path = Path(tmp) / "hour.csv"
        df.to_csv(csv_path, index=False)
        log_path = Path(tmp) / "hour.log"
        n_frames = write_candump(df, log_path)

        # warm both paths once (imports, caches) before timing
        read_trace(csv_path)
        pd.read_csv(csv_path, engine="pyarrow")
        trace = read_trace(log_path)
        assert len(trace.data) == N_ROWS, len(trace.data)

        bare_csv, ours_csv = best_of_interleaved(
            [lambda: pd.read_csv(csv_path, engine="pyarrow"), lambda: read_trace(csv_path)], 3 * args.repeat
        )

        def bare_can():
            for _msg in can.LogReader(str(log_path)):
                pass

        bare_can_s, ours_can_s = best_of_interleaved([bare_can, lambda: read_trace(log_path)], args.repeat)

        # a hilly road (±20 m over 2 km) as a 0.1 m altitude, and as the grade a logger would give instead
        s_m = np.cumsum(df["speed_kmh"].to_numpy() / 3.6) * DT_S
        alt_path, grade_path = Path(tmp) / "altitude.csv", Path(tmp) / "grade.csv"
        df.assign(altitude_m=np.round(100 + 20 * np.sin(2 * np.pi * s_m / 2000), 1)).to_csv(
            alt_path, index=False
        )
        grade_pct = 100 * 20 * 2 * np.pi / 2000 * np.cos(2 * np.pi * s_m / 2000)
        df.assign(slope_pct=np.round(grade_pct, 3)).to_csv(grade_path, index=False)
        assert read_trace(alt_path).meta.grade_source == "altitude"
        assert read_trace(grade_path).meta.grade_source == "logged"
        logged_s, derived_s = best_of_interleaved(
            [lambda: read_trace(grade_path), lambda: read_trace(alt_path)], 3 * args.repeat
        )

    csv_ratio = ours_csv / bare_csv
    can_ratio = (n_frames / ours_can_s) / (n_frames / bare_can_s)
    print(f"csv rows: {N_ROWS}, columns: {df.shape[1]}, file {csv_path.name}")
    print(f"csv bare pandas.read_csv(pyarrow): {bare_csv * 1e3:8.1f} ms  {N_ROWS / bare_csv:12,.0f} rows/s")
    print(
        f"csv read_trace (parse+validate+canonicalise): {ours_csv * 1e3:8.1f} ms  {N_ROWS / ours_csv:12,.0f} rows/s"
    )
    print(
        f"csv time ratio ours/bare: {csv_ratio:.2f}x (target <= {CSV_TARGET}x) {'MET' if csv_ratio <= CSV_TARGET else 'MISSED'}"
    )
    print(f"can frames: {n_frames}")
    print(
        f"can bare python-can LogReader loop: {bare_can_s * 1e3:8.1f} ms  {n_frames / bare_can_s:12,.0f} frames/s"
    )
    print(
        f"can read_trace (read+decode+grid): {ours_can_s * 1e3:8.1f} ms  {n_frames / ours_can_s:12,.0f} frames/s"
    )
    print(
        f"can throughput ratio ours/bare: {can_ratio:.2f}x (target >= {CAN_TARGET}x) {'MET' if can_ratio >= CAN_TARGET else 'MISSED'}"
    )
    grade_ratio = derived_s / logged_s
    print(f"grade logged (slope_pct column): {logged_s * 1e3:8.1f} ms")
    print(f"grade derived from altitude_m:   {derived_s * 1e3:8.1f} ms")
    print(
        f"grade time ratio derived/logged: {grade_ratio:.2f}x (target <= {GRADE_TARGET}x) "
        f"{'MET' if grade_ratio <= GRADE_TARGET else 'MISSED'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
