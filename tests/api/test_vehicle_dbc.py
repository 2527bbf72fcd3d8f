"""A vehicle's DBC: saved by admins and managers, checked when saved, applied to the vehicle's later CAN uploads
(the CANedge capture's GNSS altitude and pitch become the trip's road grade), scoped to the fleet."""

from __future__ import annotations

import re

from tests.samples import SAMPLES
from tests.signin import BROWSER_ACCEPT, give_password, sign_in

CAPTURES = sorted((SAMPLES / "obd-can-capture").glob("*.log"))
CANEDGE_DBC = (SAMPLES / "obd-can-capture" / "canedge_gnss_imu.dbc").read_text()
TINY_DBC = (
    'VERSION ""\n\nBS_:\n\nBU_: X\n\nBO_ 100 Radar: 8 X\n SG_ {name} : 0|16@1+ (0.01,0) [0|600] "{unit}" X\n'
)

#: one frame more than a DBC may define (app.ingest.canlog.MAX_DBC_MESSAGES): refused before cantools parses it
#: (≈ 1 ms per frame, kept in memory), 140 KB
MANY_FRAMES = 'VERSION ""\n\nBS_:\n\nBU_: X\n\n' + "".join(
    f'BO_ {2147483648 + i} F{i}: 8 X\n SG_ S{i} : 0|16@1+ (0.01,0) [0|600] "m" X\n\n' for i in range(4097)
)


def _put(client, tenant, dbc: str, who: str = "manager", dbc_map=None, filename: str = "car.dbc"):
    body = {"filename": filename, "dbc": dbc, "dbc_map": dbc_map or {}}
    return client.put(f"/api/v1/vehicles/{tenant.vehicle_id}/dbc", json=body, headers=tenant.auth(who))


def _first_lines(path, n: int) -> bytes:
    """Another file of the same car (uploads are idempotent on their content): the capture's first ``n`` lines."""
    return b"".join(path.read_bytes().splitlines(keepends=True)[:n])


def _upload(client, tenant, name: str, data: bytes) -> dict:
    r = client.post("/api/v1/trips", files={"file": (name, data)}, headers=tenant.auth("vehicle"))
    assert r.status_code == 202, r.text
    return client.get(f"/api/v1/trips/{r.json()['id']}", headers=tenant.auth("manager")).json()


def test_a_saved_dbc_decodes_the_vehicles_can_uploads_until_it_is_deleted(client, tenant) -> None:
    without = _upload(client, tenant, "before.log", CAPTURES[0].read_bytes())
    assert "grade_rad" not in without["signals"] and "altitude_m" not in without["signals"]
    assert without["grade_source"] == "none"

    r = _put(client, tenant, CANEDGE_DBC, filename="canedge_gnss_imu.dbc")
    assert r.status_code == 201, r.text
    saved = r.json()
    assert (
        saved["filename"] == "canedge_gnss_imu.dbc" and saved["messages"] == 7 and len(saved["sha256"]) == 64
    )
    assert {(m["frame_id"], m["signal"], m["column"]) for m in saved["mapped"]} == {
        (3, "lat", "lat_deg"),
        (3, "lon", "lon_deg"),
        (4, "altitude", "altitude_m"),
        (5, "road_grade", "grade_rad"),
        (7, "gps_speed", "gps_speed_mps"),
    }
    assert (
        client.get(f"/api/v1/vehicles/{tenant.vehicle_id}/dbc", headers=tenant.auth("viewer")).json() == saved
    )

    trip = _upload(client, tenant, "after.log", CAPTURES[1].read_bytes())
    assert {"grade_rad", "altitude_m", "gps_speed_mps", "lat_deg"} <= set(trip["signals"])
    assert trip["signals"]["altitude_m"]["n"] > 500 and 80.0 < trip["signals"]["altitude_m"]["min"] < 100.0
    assert trip["signals"]["grade_rad"]["max"] > 0.03  # the pitch: the capture climbs up to 3.7°
    assert trip["grade_source"] == "logged"  # the pitch is a logged grade: the altitude is not needed

    # replaced (200) with a map for an IMU axis; the earlier trips keep what they were read with
    again = _put(client, tenant, CANEDGE_DBC, who="admin", dbc_map={"AccelerationY": "acc_mps2"})
    assert again.status_code == 200 and again.json()["dbc_map"] == {"AccelerationY": "acc_mps2"}
    assert (9, "AccelerationY", "acc_mps2") in {
        (m["frame_id"], m["signal"], m["column"]) for m in again.json()["mapped"]
    }

    gone = client.delete(f"/api/v1/vehicles/{tenant.vehicle_id}/dbc", headers=tenant.auth("manager"))
    assert gone.status_code == 204
    missing = client.get(f"/api/v1/vehicles/{tenant.vehicle_id}/dbc", headers=tenant.auth("manager"))
    assert missing.status_code == 404 and missing.json()["code"] == "no-dbc"
    assert (
        "grade_rad"
        not in _upload(client, tenant, "deleted.log", _first_lines(CAPTURES[1], 40_000))["signals"]
    )
    first = client.get(f"/api/v1/trips/{trip['id']}", headers=tenant.auth("manager")).json()
    assert "grade_rad" in first["signals"]


def test_a_dbc_the_uploads_could_not_use_is_refused_and_nothing_is_saved(client, tenant) -> None:
    assert _put(client, tenant, TINY_DBC.format(name="radar_gap", unit="m")).status_code == 201
    for dbc, dbc_map, code, words, location in (
        ("this is not a DBC\nBO_ x", {}, "bad-dbc", "DBC does not load", "dbc"),
        (TINY_DBC.format(name="radar_gap", unit="furlong"), {}, "bad-dbc-unit", "furlong", "dbc.Radar.radar_gap"),
        (TINY_DBC.format(name="Dist", unit="m"), {"Range": "leader_gap_m"}, "bad-dbc-map", "'Range'", "dbc_map.Range"),
        (TINY_DBC.format(name="Dist", unit="m"), {"Dist": "gap_metres"}, "bad-dbc-map", "'gap_metres'", "dbc_map.Dist"),
        (MANY_FRAMES, {}, "bad-dbc", "defines 4097 frames and 4097 signals; at most 4096 frames", "dbc"),
    ):  # fmt: skip
        r = _put(client, tenant, dbc, dbc_map=dbc_map)
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
        body = r.json()
        assert body["code"] == code and words in body["detail"] and body["location"] == location, body
    kept = client.get(f"/api/v1/vehicles/{tenant.vehicle_id}/dbc", headers=tenant.auth("manager")).json()
    assert [(m["signal"], m["column"]) for m in kept["mapped"]] == [("radar_gap", "leader_gap_m")]
    # a signal whose name maps nothing is fine: the answer shows it maps nothing until a dbc_map names it
    mapped = _put(client, tenant, TINY_DBC.format(name="Dist", unit="m"), dbc_map={"Dist": "leader_gap_m"})
    assert mapped.status_code == 200 and mapped.json()["mapped"][0]["column"] == "leader_gap_m"


def test_only_admins_and_managers_save_and_other_fleets_see_nothing(client, tenant, other_tenant) -> None:
    for who in ("viewer", "driver", "vehicle"):
        r = _put(client, tenant, CANEDGE_DBC, who=who)
        assert r.status_code == 403 and r.json()["code"] == "forbidden", who
    assert _put(client, tenant, CANEDGE_DBC).status_code == 201
    url = f"/api/v1/vehicles/{tenant.vehicle_id}/dbc"
    for method in ("GET", "DELETE"):
        r = client.request(method, url, headers=other_tenant.auth("admin"))
        assert r.status_code == 404 and r.json()["code"] == "not-found", (method, r.text)
    r = client.put(url, json={"filename": "x.dbc", "dbc": CANEDGE_DBC}, headers=other_tenant.auth("admin"))
    assert r.status_code == 404
    assert client.get(url, headers=tenant.auth("driver")).status_code == 200


def test_the_vehicles_page_says_what_each_cars_can_uploads_are_decoded_with(client, tenant, session_factory):
    give_password(session_factory, "viewer@alpha-fleet.test")
    assert sign_in(client, "viewer@alpha-fleet.test").status_code == 303
    assert _put(client, tenant, CANEDGE_DBC, filename="canedge_gnss_imu.dbc").status_code == 201
    page = client.get("/vehicles", headers={"Accept": BROWSER_ACCEPT}).text
    cards = dict(re.findall(r'data-vehicle-id="(\d+)".*?data-field="dbc">(.*?)</dd>', page, flags=re.DOTALL))
    assert cards[str(tenant.vehicle_id)].strip() == (
        "DBC <code>canedge_gnss_imu.dbc</code>: altitude_m, gps_speed_mps, grade_rad, lat_deg, lon_deg"
    )
    assert cards[str(tenant.other_vehicle_id)].strip() == "OBD-II only (no DBC)"
    trip = _upload(client, tenant, "graded.log", CAPTURES[1].read_bytes())
    page = client.get(f"/trips/{trip['id']}", headers={"Accept": BROWSER_ACCEPT}).text
    assert '<dd id="grade-source">logged with the trip</dd>' in page


def test_a_manager_has_a_vehicles_trips_read_again_from_its_page(client, tenant, session_factory) -> None:
    from sqlalchemy import select, update

    from app.models import Job

    trip = _upload(client, tenant, "first.log", _first_lines(CAPTURES[0], 30_000))
    with session_factory() as session:  # its scoring job has run (no worker here): the trip is not busy
        session.execute(update(Job).where(Job.trip_id == trip["id"]).values(status="done"))
        session.commit()
    assert _put(client, tenant, CANEDGE_DBC).status_code == 201
    give_password(session_factory, "viewer@alpha-fleet.test")
    give_password(session_factory, "manager@alpha-fleet.test")
    assert sign_in(client, "viewer@alpha-fleet.test").status_code == 303
    assert (
        f'action="/vehicles/{tenant.vehicle_id}/reread"' not in client.get("/vehicles").text
    )  # not a viewer's
    client.cookies.clear()
    assert sign_in(client, "manager@alpha-fleet.test").status_code == 303
    page = client.get("/vehicles", headers={"Accept": BROWSER_ACCEPT}).text
    assert f'action="/vehicles/{tenant.vehicle_id}/reread"' in page
    token = re.search(r'name="csrf_token" value="([^"]+)"', page).group(1)
    refused = client.post(f"/vehicles/{tenant.vehicle_id}/reread", data={}, follow_redirects=False)
    assert refused.status_code == 403  # no CSRF token
    r = client.post(
        f"/vehicles/{tenant.vehicle_id}/reread", data={"csrf_token": token}, follow_redirects=False
    )
    assert r.status_code == 303 and r.headers["location"] == f"/trips?vehicle_id={tenant.vehicle_id}"
    with session_factory() as session:
        kinds = session.scalars(select(Job.kind).where(Job.trip_id == trip["id"]).order_by(Job.id)).all()
    assert kinds == ["score_trip", "reread_trip"]  # the upload's, then the re-read (run by a worker)
