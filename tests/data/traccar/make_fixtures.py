"""Writes the Traccar fixtures of tests/api/test_traccar.py (run once: ``python tests/data/traccar/make_fixtures.py``).

They are not captured from a running Traccar server (none is available here): they are built in the exact shape
Traccar sends, from its source (``org.traccar.forward.PositionData`` = {position, device} serialised by Jackson,
``EventData`` = {event, position, device}; the ``Position`` and ``Device`` model fields, units as Traccar stores
them: speed in knots, obdSpeed km/h, fuelConsumption l/h, odometer m) and from its OsmAnd decoder (query
parameters id, timestamp in seconds, lat, lon, speed in knots, bearing, altitude, accuracy, batt). The drive is
the engine's synthetic urban trip (seed 11) resampled to one position per second, moving north from Naples.

- ``forward.jsonl``: one position forward per line (one request each), the last line the ``ignitionOff`` event;
- ``osmand.txt``: one OsmAnd query string per line, without the token.
"""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime, timedelta
from pathlib import Path
from urllib.parse import urlencode

import numpy as np

HERE = Path(__file__).resolve().parent
START = datetime(2026, 3, 6, 7, 14, 35, tzinfo=UTC)
LAT0, LON0 = 40.8518, 14.2681
KNOT = 1852.0 / 3600.0
UNIQUE_ID = "865468051234567"


def stamp(t: datetime) -> str:
    return t.strftime("%Y-%m-%dT%H:%M:%S.") + f"{t.microsecond // 1000:03d}+00:00"


def main() -> None:
    from app.engine.synth.traffic import make_trip

    trace, _ = make_trip("urban", 215.0, rng=np.random.default_rng(11))
    second = trace[np.isclose(trace.index % 1.0, 0.0)]
    device = {
        "id": 7, "attributes": {}, "groupId": 0, "calendarId": 0, "name": "Van 7", "uniqueId": UNIQUE_ID,
        "status": "online", "lastUpdate": None, "positionId": 0, "phone": None, "model": "FMC003",
        "contact": None, "category": "van", "disabled": False, "expirationTime": None,
    }  # fmt: skip
    forward, osmand = [], []
    north_m = 0.0
    odometer_m = 48_211_000.0
    for k, (t_s, row) in enumerate(second.iterrows()):
        when = START + timedelta(seconds=float(t_s))
        speed = float(row["speed_mps"])
        north_m += speed
        odometer_m += speed
        lat = round(LAT0 + north_m / 111_320.0, 6)
        fuel_lph = float(row["fuel_rate_lps"]) * 3600.0
        attributes = {
            "priority": 0, "sat": 11, "event": 0, "ignition": True, "motion": speed > 0.3, "rssi": 4,
            "power": 13.9, "battery": 4.1, "io69": 1,
            "obdSpeed": round(speed * 3.6, 1), "rpm": round(float(row["rpm"])), "throttle": round(float(row["gas_pedal_pct"]), 1),
            "fuelConsumption": round(fuel_lph, 3), "engineLoad": round(20 + float(row["gas_pedal_pct"]) * 0.6, 1),
            "coolantTemp": 86, "fuel": 41.5, "obdOdometer": round(odometer_m), "driverUniqueId": "04A1B2C3",
            "distance": round(speed, 2), "totalDistance": round(odometer_m - 48_211_000.0, 2),
        }  # fmt: skip
        position = {
            "id": 5012340 + k, "attributes": attributes, "deviceId": 7, "protocol": "teltonika",
            "serverTime": stamp(when + timedelta(milliseconds=410)), "deviceTime": stamp(when), "fixTime": stamp(when),
            "outdated": False, "valid": True, "latitude": lat, "longitude": LON0, "altitude": 31.0,
            "speed": round(speed / KNOT, 3), "course": 0.0, "address": None, "accuracy": 0.0, "network": None,
            "geofenceIds": None,
        }  # fmt: skip
        forward.append({"position": position, "device": device})
        osmand.append(
            urlencode(
                {
                    "id": "48241179",
                    "timestamp": int(when.timestamp()),
                    "lat": lat,
                    "lon": LON0,
                    "speed": round(speed / KNOT, 3),
                    "bearing": 0.0,
                    "altitude": 31.0,
                    "accuracy": 4.0,
                    "batt": 87.0,
                }
            )
        )
    last = forward[-1]["position"]
    off = {**last, "attributes": {**last["attributes"], "ignition": False, "motion": False, "obdSpeed": 0.0,
                                   "rpm": 0}, "speed": 0.0}  # fmt: skip
    event_time = datetime.fromisoformat(last["deviceTime"]) + timedelta(seconds=1)
    off.update(
        id=last["id"] + 1,
        deviceTime=stamp(event_time),
        fixTime=stamp(event_time),
        serverTime=stamp(event_time),
    )
    event = {"id": 90211, "attributes": {}, "deviceId": 7, "type": "ignitionOff", "eventTime": stamp(event_time),
             "positionId": off["id"], "geofenceId": 0, "maintenanceId": 0}  # fmt: skip
    forward.append({"event": event, "position": off, "device": device})
    (HERE / "forward.jsonl").write_text("".join(json.dumps(f, separators=(",", ":")) + "\n" for f in forward))
    (HERE / "osmand.txt").write_text("".join(q + "\n" for q in osmand))
    assert math.isclose(len(forward), len(second) + 1)


if __name__ == "__main__":
    main()
