"""CAN logs beyond the OBD PIDs: the CANedge logger's own GNSS/IMU frames through a DBC, and PIDs that do not
decode left out while the trip is read.

The DBC (data/samples/obd-can-capture/canedge_gnss_imu.dbc) follows the layout CSS Electronics publishes for
the CANedge GNSS/IMU frames; the tests check it against the captures' own physics (the GNSS clock against the
log's time stamps, GNSS speed against OBD speed, GNSS track length against the OBD distance, the IMU's gravity)
and against a frame packed here by hand.
"""

from __future__ import annotations

import math
import re
from functools import cache

import can
import numpy as np
import pytest

from app.ingest import read_trace
from app.ingest.grade import grade_from_altitude
from tests.samples import SAMPLES

CAPTURES = sorted((SAMPLES / "obd-can-capture").glob("*.log"))
DBC = SAMPLES / "obd-can-capture" / "canedge_gnss_imu.dbc"
LINE = re.compile(r"^\((?P<t>[\d.]+)\) (?P<ifc>\S+) (?P<id>[0-9A-F]+)#(?P<data>[0-9A-F]*)")


@cache
def _with_dbc(path):
    return read_trace(path, dbc=DBC)


def _frames(path, frame_id: str) -> list[tuple[float, bytes]]:
    out = []
    for line in path.read_text().splitlines():
        m = LINE.match(line)
        if m is not None and m["id"] == frame_id:
            out.append((float(m["t"]), bytes.fromhex(m["data"])))
    return out


def _bits(data: bytes, start: int, length: int) -> int:
    """Little-endian (Intel) unsigned field of ``length`` bits from bit ``start``."""
    return (int.from_bytes(data, "little") >> start) & ((1 << length) - 1)


@pytest.mark.parametrize("path", CAPTURES, ids=lambda p: p.name[-12:])
def test_gnss_speed_and_position_decode_and_agree_with_the_obd_signals(path):
    trace = _with_dbc(path)
    meta = trace.meta
    speed_frames = _frames(path, "007")
    assert meta.signals["gps_speed_mps"]["n"] == len(speed_frames) > 500  # 1 Hz over 10 minutes
    by_hand = [0.001 * _bits(b, 1, 20) for _, b in speed_frames]
    assert meta.signals["gps_speed_mps"]["max"] == pytest.approx(max(by_hand), abs=1e-9)
    # the layout is right if the logger's GNSS speed is the car's speed: OBD speedometers read about 1 % high
    both = trace.data[["speed_mps", "gps_speed_mps"]].dropna()
    diff = both["speed_mps"] - both["gps_speed_mps"]
    assert 0.0 < diff.mean() < 0.3 and diff.std() < 0.3
    # ... and if the GNSS track is as long as the OBD distance (haversine on a 6371 km sphere)
    pos = trace.data[["lat_deg", "lon_deg"]].dropna().to_numpy()[::10]  # 1 Hz
    lat, lon = np.radians(pos[:, 0]), np.radians(pos[:, 1])
    a = np.sin(np.diff(lat) / 2) ** 2 + np.cos(lat[1:]) * np.cos(lat[:-1]) * np.sin(np.diff(lon) / 2) ** 2
    track_km = float(np.sum(2 * 6371.0 * np.arcsin(np.sqrt(a))))
    assert track_km == pytest.approx(meta.distance_km, rel=0.03)
    assert 55.9 < meta.signals["lat_deg"]["min"] < meta.signals["lat_deg"]["max"] < 56.2  # Aarhus, Denmark
    assert "acc_mps2" not in trace.data.columns  # the IMU is in the logger's axes: not mapped by default


def test_gnss_time_matches_the_log_clock():
    # GnssTime: Epoch (bits 8..47, ms since 2020-01-01 00:00 UTC + 1577840400 s); the logger's RTC (the log's
    # time stamps) runs 4.33-4.44 s ahead of GNSS time over this capture: a wrong layout gives no such constant
    frames = _frames(CAPTURES[0], "002")
    offsets = np.array([0.001 * _bits(b, 8, 40) + 1577840400 - t for t, b in frames])
    assert offsets.mean() == pytest.approx(-4.36, abs=0.05) and np.ptp(offsets) < 0.15
    assert all(_bits(b, 0, 1) == 1 for _, b in frames)  # TimeValid


def test_imu_axes_decode_to_one_gravity():
    # mapped onto acc_mps2 only when asked (dbc_map): the mean acceleration vector of a car driving about is
    # gravity, 9.81 m/s²; the logger lies with its X axis up (mean +9.64 m/s², Z +0.80, Y -0.22)
    means = []
    for axis in "XYZ":
        trace = read_trace(CAPTURES[0], dbc=DBC, options={"dbc_map": {f"Acceleration{axis}": "acc_mps2"}})
        means.append(float(np.median(trace.data["acc_mps2"].dropna())))
    assert math.hypot(*means) == pytest.approx(9.81, rel=0.03)
    assert means[0] > 9.3 and abs(means[1]) < 1.0 and abs(means[2]) < 1.5


@pytest.mark.parametrize("path", CAPTURES, ids=lambda p: p.name[-12:])
def test_gnss_altitude_and_pitch_give_one_road_grade(path):
    """GnssAltitude (0x4: bits 1..18 in 0.1 m from -6000 m) and GnssAttitude (0x5: pitch bits 22..33 in 0.1° from
    -90°), both 1 Hz. The pitch is mapped onto grade_rad (the logged grade wins); the grade ecoleaf derives from
    the altitude alone (app.ingest.grade) must describe the same road, and the pitch must climb what the altitude
    climbs: independent sensors of the logger (barometer-free GNSS height, the IMU fusion's attitude)."""
    trace = _with_dbc(path)
    meta = trace.meta
    altitude = [0.1 * _bits(b, 1, 18) - 6000.0 for _, b in _frames(path, "004")]
    pitch = [0.1 * _bits(b, 22, 12) - 90.0 for _, b in _frames(path, "005")]
    assert meta.signals["altitude_m"]["n"] == len(altitude) > 500
    assert meta.signals["altitude_m"]["max"] == pytest.approx(max(altitude), abs=1e-9)
    assert 80.0 < min(altitude) < max(altitude) < 150.0  # Aarhus: the coast up to its hills
    assert meta.grade_source == "logged"
    assert math.degrees(meta.signals["grade_rad"]["max"]) == pytest.approx(max(pitch), abs=1e-9)
    data = trace.data
    n = len(data)
    t = np.asarray(data.index, dtype=float)
    derived = grade_from_altitude(
        t, data["speed_mps"].to_numpy(), data["altitude_m"].to_numpy(), [(0, n - 1)]
    )
    logged = data["grade_rad"].to_numpy()
    both = np.isfinite(derived) & np.isfinite(logged)
    assert both.mean() > 0.95
    # measured: correlation 0.83 and 0.85, RMS difference 0.009 and 0.013 rad (about 1 % of grade)
    assert np.corrcoef(derived[both], logged[both])[0, 1] > 0.7
    assert np.sqrt(np.mean((derived[both] - logged[both]) ** 2)) < 0.016
    # the climb the pitch integrates, ∫ v·sin θ dt, against the altitude's own change, 60-second steps
    v = np.nan_to_num(data["speed_mps"].to_numpy())
    dt = np.diff(t, prepend=t[0])
    climb = np.cumsum(v * np.sin(np.nan_to_num(logged)) * dt)
    h = data["altitude_m"].interpolate(limit_direction="both").to_numpy()
    step = np.flatnonzero(np.diff(np.floor(t / 60.0)))
    assert np.corrcoef(np.diff(climb[step]), np.diff(h[step]))[0, 1] > 0.9  # measured 0.99 and 0.96


def test_dbc_decodes_a_frame_packed_by_hand(tmp_path):
    # GnssSpeed: SpeedValid bit 0, Speed bits 1..20 in mm/s, SpeedAccuracy bits 21..39; 12.345 m/s, valid
    raw = (1 << 0) | (12345 << 1) | (250 << 21)
    path = tmp_path / "gnss.log"
    writer = can.CanutilsLogWriter(path, channel="can2")
    for k in range(10):
        t = 1.7e9 + 0.1 * k
        writer.on_message_received(
            can.Message(timestamp=t, arbitration_id=0x7, is_extended_id=False, data=raw.to_bytes(5, "little"))
        )
        writer.on_message_received(
            can.Message(
                timestamp=t + 0.01, arbitration_id=0x7E8, is_extended_id=False, data=[3, 0x41, 0x0D, 44]
            )
        )
    writer.stop()
    meta = read_trace(path, dbc=DBC).meta
    assert (
        meta.signals["gps_speed_mps"]["min"] == meta.signals["gps_speed_mps"]["max"] == pytest.approx(12.345)
    )
    assert meta.signals["gps_speed_mps"]["n"] == 10


# --- a PID that does not decode is left out, the trip is read ----------------------------------------------


def test_malformed_pid_is_left_out_and_the_trip_accepted(tmp_path):
    path = tmp_path / "odd.log"
    lines = []
    for k in range(20):
        t = 100.0 + 0.5 * k
        lines += [
            f"({t:.3f}) can0 7E8#03410D{40 + k:02X}00000000",  # speed 40.. km/h
            f"({t + 0.01:.3f}) can0 7E8#04410C1AF8000000",  # 1726 rpm
            f"({t + 0.02:.3f}) can0 7E8#0441100BB8000000",  # MAF 30 g/s
            # lambda: frame 64 claims one data byte only (PCI 3), all others are lambda 1
            f"({t + 0.03:.3f}) can0 7E8#{'0341448000000000' if k == 15 else '0441448000000000'}",
        ]
    path.write_text("\n".join(lines) + "\n")
    trace = read_trace(path, options={"fuel_type": "petrol"})
    meta = trace.meta
    assert "lambda_cmd" not in trace.data.columns
    assert (
        "PID 0x44 (lambda_cmd) left out: 1 of 20 responses are shorter than its 2 data byte(s) "
        "(first: odd.log frame 64); the trip is read without it"
    ) in meta.problems
    assert meta.signals["speed_mps"]["n"] == 20 and meta.signals["rpm"]["n"] == 20
    # the fuel is still derived, with lambda 1 and the trace saying so
    assert meta.fuel_source == "maf"
    assert meta.signals["fuel_rate_lps"]["max"] == pytest.approx(30 / 14.7 / 745, rel=1e-12)
    assert (
        "no commanded equivalence ratio (lambda_cmd, PID 0x44): λ = 1 assumed (stoichiometric)"
        in meta.problems
    )


def test_impossible_pid_value_is_left_out_with_its_frame(tmp_path):
    path = tmp_path / "zero.log"
    path.write_text(
        "(1.0) can0 7E8#03410D2000000000\n"
        "(1.1) can0 7E8#0441440000000000\n"  # lambda 0: impossible
        "(1.5) can0 7E8#03410D2100000000\n"
        "(1.6) can0 7E8#0441448000000000\n"
    )
    meta = read_trace(path).meta
    assert (
        "PID 0x44 (lambda_cmd) left out: 1 of 2 responses decode to an impossible lambda_cmd (first 0; possible "
        "0.5..2) (first: zero.log frame 2); the trip is read without it"
    ) in meta.problems
    assert "lambda_cmd" not in meta.signals and meta.signals["speed_mps"]["n"] == 2
