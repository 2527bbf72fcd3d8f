"""The Traccar bridge through the real app: a drive forwarded by Traccar (JSON position forwarding, then the
``ignitionOff`` event) and one sent with the OsmAnd protocol each become a scored trip; a retried forward is stored
once; only vehicle tokens, from the header or ``?token=``. Fixtures: tests/data/traccar (make_fixtures.py)."""

from __future__ import annotations

import json
from datetime import timedelta

import pytest
from sqlalchemy import func, select

from app.main import create_app
from app.models import StreamSample, Trip, utcnow
from app.services import traccar
from app.services.live import close_idle_trips
from tests.conftest import TestClient
from tests.samples import ROOT

pytestmark = pytest.mark.timeout(180)

FIXTURES = ROOT / "tests" / "data" / "traccar"


@pytest.fixture
def inline_client(settings):
    with TestClient(create_app(settings.model_copy(update={"jobs_inline": True, "live_sweep_s": 0.0}))) as c:
        yield c


def forwards() -> list[dict]:
    return [json.loads(line) for line in (FIXTURES / "forward.jsonl").read_text().splitlines()]


def osmand_queries() -> list[str]:
    return (FIXTURES / "osmand.txt").read_text().splitlines()


def test_traccar_position_forwarding_gives_a_scored_trip(inline_client, tenant, session_factory):
    headers = {**tenant.auth("vehicle"), "Content-Type": "application/json"}
    items = forwards()
    for item in items[:-1]:
        r = inline_client.post("/api/v1/traccar", content=json.dumps(item), headers=headers)
        assert r.status_code == 200, r.text
    again = inline_client.post("/api/v1/traccar", content=json.dumps(items[10]), headers=headers)  # a retry
    assert again.status_code == 200 and again.json()["acked"]
    with session_factory() as session:
        [trip] = session.scalars(select(Trip)).all()
        assert trip.live and trip.samples_received == len(items) - 1
        assert trip.feeder_id == "traccar:865468051234567"
    r = inline_client.post("/api/v1/traccar", content=json.dumps(items[-1]), headers=headers)  # ignitionOff
    assert r.status_code == 200
    got = inline_client.get(f"/api/v1/trips/{trip.id}", headers=tenant.auth("manager")).json()
    minutes = inline_client.get(f"/api/v1/trips/{trip.id}/minutes", headers=tenant.auth("manager")).json()
    assert (got["live"], got["status"], got["error"]) == (False, "scored", None)
    assert got["samples_received"] == len(items)
    assert {
        "speed_mps",
        "gps_speed_mps",
        "rpm",
        "throttle_pct",
        "fuel_rate_lps",
        "lat_deg",
        "odometer_km",
        "altitude_m",
    } <= set(got["signals"])
    # the fixture's drive is level (altitude 31 m throughout): its grade, from the altitude, is 0
    assert got["grade_source"] == "altitude"
    assert (
        got["signals"]["grade_rad"]["min"]
        == got["signals"]["grade_rad"]["max"]
        == pytest.approx(0, abs=1e-12)
    )
    assert got["fuel_source"] == "obd_rate"
    assert got["duration_s"] == pytest.approx(215.0, abs=1.0)
    first = items[0]["position"]
    assert got["signals"]["speed_mps"]["max"] > 0 and got["started_at"].startswith(first["deviceTime"][:19])
    leaves = [m["leaf"] for m in minutes["items"]]
    assert len(leaves) == 4 and leaves.count("unscored") <= 1, minutes["items"]


def test_the_osmand_protocol_gives_a_scored_trip(inline_client, tenant, session_factory, settings):
    token = tenant.tokens["vehicle"]
    queries = osmand_queries()
    for query in queries[:100]:
        r = inline_client.get(f"/api/v1/traccar/osmand?{query}&token={token}")
        assert r.status_code == 200, r.text
    for query in queries[100:]:  # Traccar Client also posts the same parameters as a form
        r = inline_client.post(
            "/api/v1/traccar/osmand",
            content=query,
            headers={**tenant.auth("vehicle"), "Content-Type": "application/x-www-form-urlencoded"},
        )
        assert r.status_code == 200, r.text
    with session_factory() as session:
        [trip] = session.scalars(select(Trip)).all()
        assert trip.live and trip.feeder_id == "osmand:48241179" and trip.samples_received == len(queries)
    later = utcnow() + timedelta(seconds=settings.stream_idle_timeout_s + 1)
    assert close_idle_trips(
        session_factory, settings, inline_client.app.state.executor.submit, now=later
    ) == [trip.id]
    got = inline_client.get(f"/api/v1/trips/{trip.id}", headers=tenant.auth("manager")).json()
    assert (got["status"], got["error"]) == ("scored", None)
    assert "no vehicle speed; speed_mps taken from gps_speed_mps" in got["problems"]
    minutes = inline_client.get(f"/api/v1/trips/{trip.id}/minutes", headers=tenant.auth("manager")).json()
    assert len(minutes["items"]) == 4
    assert all(m["model_ratio"] is not None for m in minutes["items"][:3])  # no fuel signal: model_ratio only


def test_only_a_vehicle_token_from_the_header_or_the_query_is_accepted(
    inline_client, tenant, session_factory
):
    item = json.dumps(forwards()[0])
    query = osmand_queries()[0]
    assert inline_client.post("/api/v1/traccar", content=item).status_code == 401
    assert inline_client.get(f"/api/v1/traccar/osmand?{query}&token=ecl_unknown").status_code == 401
    assert (
        inline_client.post("/api/v1/traccar", content=item, headers=tenant.auth("manager")).status_code == 403
    )
    admin = tenant.tokens["admin"]
    assert inline_client.get(f"/api/v1/traccar/osmand?{query}&token={admin}").status_code == 403
    bad = inline_client.post("/api/v1/traccar", content=b'{"nope": 1}', headers=tenant.auth("vehicle"))
    assert (bad.status_code, bad.json()["code"]) == (422, "bad-forward")
    no_id = inline_client.get(f"/api/v1/traccar/osmand?lat=1&lon=2&token={tenant.tokens['vehicle']}")
    assert (no_id.status_code, no_id.json()["code"]) == (422, "bad-osmand")
    with session_factory() as session:
        assert session.scalar(select(func.count()).select_from(StreamSample)) == 0


def test_traccar_attributes_map_onto_the_canonical_columns_in_si_units():
    body = {
        "device": {"uniqueId": "X1"},
        "position": {
            "deviceTime": "2026-03-06T07:14:35.000+00:00", "valid": True, "latitude": 40.5, "longitude": 14.25,
            "speed": 10.0, "altitude": 31.5, "attributes": {"obdSpeed": 36.0, "rpm": 1800, "throttle": 22.5, "fuelConsumption": 3.6,
            "engineLoad": 40, "coolantTemp": 88, "fuel": 41.5, "power": 13.8, "odometer": 1500.0,
            "obdOdometer": 1234.0, "fuelUsed": 12.0, "driverUniqueId": "A"},
        },
    }  # fmt: skip
    [sample] = traccar.forwarded_batch(body).samples
    assert sample.seq == 1772781275000 and sample.t == 1772781275.0
    assert sample.values == pytest.approx(
        {"lat_deg": 40.5, "lon_deg": 14.25, "gps_speed_mps": 10.0 * 1852 / 3600, "altitude_m": 31.5,
         "speed_mps": 10.0, "rpm": 1800.0,
         "throttle_pct": 22.5, "fuel_rate_lps": 0.001, "engine_load_pct": 40.0, "coolant_c": 88.0,
         "fuel_level_l": 41.5, "battery_v": 13.8, "odometer_km": 1.234}
    )  # fmt: skip
    knots = traccar.forwarded_batch(body, obd_speed_unit="knots").samples[0].values["speed_mps"]
    assert knots == pytest.approx(36.0 * 1852 / 3600)
    stale = {**body, "position": {**body["position"], "valid": False}}
    assert {"lat_deg", "altitude_m"}.isdisjoint(traccar.forwarded_batch(stale).samples[0].values)
    unknown = {**body, "position": {**body["position"], "altitude": 0.0}}  # Traccar's default: no altitude
    assert "altitude_m" not in traccar.forwarded_batch(unknown).samples[0].values
    [osm] = traccar.osmand_batch(
        {"id": "9", "timestamp": "1772781275123", "location": "40.5,14.25", "speed": "2"}
    ).samples
    assert (osm.t, osm.values["lat_deg"], osm.values["gps_speed_mps"]) == (
        1772781275.123,
        40.5,
        2 * 1852 / 3600,
    )
    iso = traccar.osmand_batch({"id": "9", "timestamp": "2026-03-06T07:14:35Z", "lat": "1", "lon": "2"})
    assert iso.samples[0].t == 1772781275.0 and iso.header.feeder == "osmand:9"
    off = traccar.osmand_batch(
        {"id": "9", "timestamp": "1772781275", "lat": "1", "lon": "2", "ignition": "false"}
    )
    assert off.header.end
