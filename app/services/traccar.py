"""Traccar's forwarded positions and events, and the OsmAnd protocol, as stream samples (docs/traccar.md).

Both become a :class:`~app.services.stream.Batch` of one sample and go through the same path as a feeder's batch
(:func:`app.services.stream.store_batch`): stored once, live trips, live minutes. Traccar has no sequence numbers,
so a sample's ``seq`` is its time stamp in milliseconds (a retried forward has the same time, so it is stored once;
a second position of a device with the same millisecond but other values is acknowledged and not stored). The
feeder is ``traccar:<device uniqueId>`` for forwarded positions and ``osmand:<id>`` for OsmAnd requests, the
session 0 (trips are cut by the idle timeout, the engine-off rule, or ignition off).

Attribute → canonical column (Traccar's units, from its ``Position`` model):

==========================  ==========================  ==============================================
Traccar                     canonical                   conversion
==========================  ==========================  ==============================================
``latitude``, ``longitude`` ``lat_deg``, ``lon_deg``    degrees; only for a valid fix (``valid``, not
                                                        ``outdated``, not 0/0)
``speed``                   ``gps_speed_mps``           knots × 0.514444 (valid fix only)
``altitude``                ``altitude_m``              metres (valid fix only; 0 is Traccar's "none": left
                                                        out): the road grade (``app.ingest.grade``)
``attributes.obdSpeed``     ``speed_mps``               km/h ÷ 3.6 (Traccar ≥ 5; older releases documented
                                                        knots: ``obd_speed_unit=knots``)
``attributes.rpm``          ``rpm``                     1/min
``attributes.throttle``     ``throttle_pct``            %
``attributes.engineLoad``   ``engine_load_pct``         %
``attributes.coolantTemp``  ``coolant_c``               °C
``attributes.fuelConsumption`` ``fuel_rate_lps``        l/h ÷ 3600
``attributes.fuel``         ``fuel_level_l``            litres (Traccar's preferred unit; some devices
                                                        report %: check yours)
``attributes.power``        ``battery_v``               V (the tracker's external supply)
``attributes.obdOdometer``, ``odometer``  ``odometer_km``  m ÷ 1000 (obdOdometer first)
``attributes.ignition``     (ends the live trip when false)
event ``ignitionOff``       (ends the live trip)
==========================  ==========================  ==============================================

Not mapped: ``fuelUsed`` (a litre counter; ecoleaf has no counter column, use ``fuelConsumption``),
``driverUniqueId`` (ecoleaf's drivers carry no such identifier), ``course``, ``accuracy`` and the rest.
The sample's time is ``deviceTime``, else ``fixTime``, else ``serverTime`` (OsmAnd: ``timestamp``, seconds or
milliseconds since 1970 or ISO 8601, else the time of the request).
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Mapping
from datetime import UTC, datetime
from typing import Any

from app.errors import UnprocessableContent
from app.services.stream import MAX_FEEDER_CHARS, Batch, StreamHeader, StreamSampleIn

KNOT_MPS = 1852.0 / 3600.0
OBD_SPEED_UNITS = {"kmh": 1.0 / 3.6, "knots": KNOT_MPS}

#: attribute → (canonical column, factor to its SI unit)
ATTRIBUTES: dict[str, tuple[str, float]] = {
    "rpm": ("rpm", 1.0),
    "throttle": ("throttle_pct", 1.0),
    "engineLoad": ("engine_load_pct", 1.0),
    "coolantTemp": ("coolant_c", 1.0),
    "fuelConsumption": ("fuel_rate_lps", 1.0 / 3600.0),
    "fuel": ("fuel_level_l", 1.0),
    "power": ("battery_v", 1.0),
    "odometer": ("odometer_km", 1.0 / 1000.0),
    "obdOdometer": ("odometer_km", 1.0 / 1000.0),
}
#: the OsmAnd parameters Traccar reads itself (everything else becomes an attribute)
OSMAND_FIELDS = frozenset(
    {"id", "deviceid", "valid", "timestamp", "lat", "lon", "location", "speed", "bearing", "heading", "altitude",
     "accuracy", "hdop", "batt", "cell", "wifi", "driverUniqueId", "token", "obd_speed_unit"}
)  # fmt: skip


def _number(value: Any) -> float | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            return None
    if isinstance(value, int | float) and math.isfinite(value):
        return float(value)
    return None


def _flag(value: Any) -> bool | None:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.lower() in ("true", "1", "false", "0"):
        return value.lower() in ("true", "1")
    if isinstance(value, int | float):
        return bool(value)
    return None


def _time_s(value: Any) -> float | None:
    """Unix time [s] of a Traccar/OsmAnd time: ISO 8601 (UTC when no offset), or seconds/ms since 1970."""
    if value is None or isinstance(value, bool):
        return None
    if isinstance(value, int | float) or (isinstance(value, str) and value.strip().lstrip("-").isdigit()):
        number = float(value)
        if not math.isfinite(number):
            return None
        return number / 1000.0 if number >= 2**31 else number
    if isinstance(value, str):
        try:
            when = datetime.fromisoformat(value.strip())
        except ValueError:
            return None
        if when.tzinfo is None:
            when = when.replace(tzinfo=UTC)
        return when.timestamp()
    return None


def feeder_name(prefix: str, unique_id: str) -> str:
    """``<prefix>:<unique id>``, the id hashed when it would not fit the feeder column."""
    name = f"{prefix}:{unique_id}"
    if len(name) <= MAX_FEEDER_CHARS:
        return name
    return f"{prefix}:sha1:{hashlib.sha1(unique_id.encode()).hexdigest()}"


def attribute_values(attributes: Mapping[str, Any], obd_speed_unit: str = "kmh") -> dict[str, float]:
    """The canonical columns of a position's attributes (module docstring)."""
    values: dict[str, float] = {}
    speed = _number(attributes.get("obdSpeed"))
    if speed is not None:
        values["speed_mps"] = speed * OBD_SPEED_UNITS[obd_speed_unit]
    for key in ("obdOdometer", *ATTRIBUTES):  # obdOdometer before odometer: the first kept
        number = _number(attributes.get(key))
        column, factor = ATTRIBUTES[key]
        if number is not None and column not in values:
            values[column] = number * factor
    return values


def _fix_values(
    valid: bool,
    lat: float | None,
    lon: float | None,
    speed_knots: float | None,
    altitude_m: float | None = None,
) -> dict[str, float]:
    if not valid:
        return {}
    values: dict[str, float] = {}
    if lat is not None and lon is not None and not (lat == 0.0 and lon == 0.0):
        values["lat_deg"], values["lon_deg"] = lat, lon
    if speed_knots is not None:
        values["gps_speed_mps"] = max(speed_knots, 0.0) * KNOT_MPS
    if altitude_m is not None and altitude_m != 0.0:  # Traccar's Position defaults it to 0: unknown
        values["altitude_m"] = altitude_m
    return values


def _batch(feeder: str, t: float, values: dict[str, float], end: bool) -> Batch:
    samples = [StreamSampleIn(seq=round(t * 1000.0), t=t, values=values, line=1)] if values else []
    return Batch(StreamHeader(feeder=feeder, session=0, end=end), samples)


def _check_unit(obd_speed_unit: str) -> str:
    if obd_speed_unit not in OBD_SPEED_UNITS:
        raise UnprocessableContent(
            f"obd_speed_unit must be one of {', '.join(OBD_SPEED_UNITS)}.", code="validation-error"
        )
    return obd_speed_unit


def forwarded_batch(body: Any, obd_speed_unit: str = "kmh") -> Batch:
    """A Traccar JSON forward (position forwarding ``{"position", "device"}`` or event forwarding ``{"event",
    "position"?, "device"}``) as a batch of at most one sample."""
    _check_unit(obd_speed_unit)
    if not isinstance(body, dict) or not isinstance(body.get("device"), dict):
        raise UnprocessableContent(
            'A Traccar forward is a JSON object with "device" and "position" (or "event").',
            code="bad-forward",
        )
    unique_id = body["device"].get("uniqueId")
    if not isinstance(unique_id, str | int) or not str(unique_id):
        raise UnprocessableContent("device.uniqueId is missing.", code="bad-forward")
    event = body.get("event") if isinstance(body.get("event"), dict) else {}
    position = body.get("position") if isinstance(body.get("position"), dict) else {}
    attributes = position.get("attributes") if isinstance(position.get("attributes"), dict) else {}
    end = event.get("type") == "ignitionOff" or _flag(attributes.get("ignition")) is False
    t = next(
        (
            x
            for x in (_time_s(position.get(k)) for k in ("deviceTime", "fixTime", "serverTime"))
            if x is not None
        ),
        None,
    )
    if not position and not event:
        raise UnprocessableContent('A Traccar forward needs "position" or "event".', code="bad-forward")
    feeder = feeder_name("traccar", str(unique_id))
    if t is None:
        return _batch(feeder, 0.0, {}, end)
    valid = _flag(position.get("valid")) is not False and not _flag(position.get("outdated"))
    values = _fix_values(
        valid,
        _number(position.get("latitude")),
        _number(position.get("longitude")),
        _number(position.get("speed")),
        _number(position.get("altitude")),
    )
    values.update(attribute_values(attributes, obd_speed_unit))
    return _batch(feeder, t, values, end)


def osmand_batch(params: Mapping[str, str], now_s: float | None = None) -> Batch:
    """An OsmAnd request's parameters (query or form: ``id``, ``timestamp``, ``lat``, ``lon``, ``speed`` in knots,
    ``valid``, and any attribute such as ``obdSpeed`` or ``rpm``) as a batch of at most one sample."""
    unique_id = params.get("id") or params.get("deviceid")
    if not unique_id:
        raise UnprocessableContent("An OsmAnd request needs id (or deviceid).", code="bad-osmand")
    unit = _check_unit(params.get("obd_speed_unit", "kmh"))
    t = _time_s(params.get("timestamp")) if params.get("timestamp") else (now_s or time.time())
    if t is None:
        raise UnprocessableContent("timestamp is not a time.", code="bad-osmand")
    lat, lon = _number(params.get("lat")), _number(params.get("lon"))
    if "location" in params:
        parts = params["location"].split(",")
        if len(parts) == 2:
            lat, lon = _number(parts[0]), _number(parts[1])
    valid = _flag(params.get("valid")) is not False
    values = _fix_values(valid, lat, lon, _number(params.get("speed")), _number(params.get("altitude")))
    attributes = {k: v for k, v in params.items() if k not in OSMAND_FIELDS}
    values.update(attribute_values(attributes, unit))
    end = _flag(attributes.get("ignition")) is False
    return _batch(feeder_name("osmand", unique_id), t, values, end)


def osmand_json_batch(body: Any) -> Batch:
    """Traccar Client's JSON form of OsmAnd (``{"location": {"timestamp", "coords": {..., "speed" m/s}},
    "device_id"}``) as a batch of at most one sample."""
    if not isinstance(body, dict) or not isinstance(body.get("location"), dict) or not body.get("device_id"):
        raise UnprocessableContent(
            'An OsmAnd JSON body is {"location": {...}, "device_id": ...}.', code="bad-osmand"
        )
    location = body["location"]
    coords = location.get("coords") if isinstance(location.get("coords"), dict) else {}
    t = _time_s(location.get("timestamp"))
    if t is None:
        raise UnprocessableContent("location.timestamp is not a time.", code="bad-osmand")
    speed = _number(coords.get("speed"))
    values = _fix_values(
        True,
        _number(coords.get("latitude")),
        _number(coords.get("longitude")),
        None if speed is None or speed < 0 else speed / KNOT_MPS,  # m/s here; negative: unknown
        _number(coords.get("altitude")),
    )
    extras = location.get("extras") if isinstance(location.get("extras"), dict) else {}
    values.update(attribute_values(extras))
    return _batch(feeder_name("osmand", str(body["device_id"])), t, values, False)
