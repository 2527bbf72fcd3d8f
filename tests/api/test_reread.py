"""Reading stored trips again (app/services/reread.py): a DBC saved after a vehicle's first CAN logs reaches them
on request; a file the new settings cannot read keeps its trip as it was; roles, tenancy and busy trips."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from app.main import create_app
from app.models import Job, MinuteScore, Trip
from tests.api.helpers import canonical_csv
from tests.conftest import TestClient
from tests.samples import SAMPLES

CAPTURE = min((SAMPLES / "obd-can-capture").glob("*.log"))
CANEDGE_DBC = (SAMPLES / "obd-can-capture" / "canedge_gnss_imu.dbc").read_text()

pytestmark = pytest.mark.timeout(300)


@pytest.fixture
def client(settings):
    with TestClient(create_app(settings.model_copy(update={"jobs_inline": True}))) as c:
        yield c


def _minutes(session_factory, trip_id: int) -> list[tuple]:
    with session_factory() as session:
        rows = session.scalars(
            select(MinuteScore).where(MinuteScore.trip_id == trip_id).order_by(MinuteScore.minute_index)
        )
        return [(r.minute_index, r.leaf, r.observed_l, r.eco_l) for r in rows]


def test_a_dbc_saved_after_the_first_can_logs_reaches_them_when_the_vehicle_is_read_again(
    client, tenant, other_tenant, session_factory
) -> None:
    car = tenant.other_vehicle_id  # petrol_compact: the capture's fuel comes from speed density
    data = CAPTURE.read_bytes()
    up = client.post(
        "/api/v1/trips", files={"file": ("drive.log", data)}, headers=tenant.auth("other_vehicle")
    )
    assert up.status_code == 202, up.text
    trip_id = up.json()["id"]
    before = client.get(f"/api/v1/trips/{trip_id}", headers=tenant.auth("manager")).json()
    assert (before["status"], before["grade_source"]) == ("scored", "none")
    flat = _minutes(session_factory, trip_id)
    with session_factory() as session:
        old_trace = session.get(Trip, trip_id).trace_sha256

    body = {"filename": "canedge_gnss_imu.dbc", "dbc": CANEDGE_DBC, "dbc_map": {}}
    saved = client.put(f"/api/v1/vehicles/{car}/dbc", json=body, headers=tenant.auth("manager"))
    assert saved.status_code == 201, saved.text
    # uploading the same bytes again is the same trip, as it was: that is why a re-read is a call of its own
    again = client.post(
        "/api/v1/trips", files={"file": ("drive.log", data)}, headers=tenant.auth("other_vehicle")
    )
    assert again.status_code == 200 and again.json()["id"] == trip_id
    assert (
        client.get(f"/api/v1/trips/{trip_id}", headers=tenant.auth("manager")).json()["grade_source"]
        == "none"
    )

    for who, status in (("viewer", 403), ("driver", 403), ("vehicle", 403)):
        r = client.post(f"/api/v1/vehicles/{car}/reread", headers=tenant.auth(who))
        assert r.status_code == status, (who, r.text)
    hidden = client.post(f"/api/v1/vehicles/{car}/reread", headers=other_tenant.auth("manager"))
    assert hidden.status_code == 404 and hidden.headers["content-type"] == "application/problem+json"
    assert (
        client.post(f"/api/v1/trips/{trip_id}/reread", headers=other_tenant.auth("admin")).status_code == 404
    )

    r = client.post(f"/api/v1/vehicles/{car}/reread", headers=tenant.auth("manager"))
    assert r.status_code == 202, r.text
    accepted = r.json()
    assert (accepted["vehicle_id"], accepted["trip_ids"], accepted["skipped"]) == (car, [trip_id], 0)
    after = client.get(f"/api/v1/trips/{trip_id}", headers=tenant.auth("manager")).json()
    assert (after["status"], after["grade_source"]) == ("scored", "logged")  # the logger's pitch, now decoded
    assert {"grade_rad", "altitude_m", "gps_speed_mps"} <= set(after["signals"]) - set(before["signals"])
    assert after["signals"]["grade_rad"]["max"] > 0.03  # the capture climbs up to 3.7°
    assert after["duration_s"] == before["duration_s"] and after["fuel_l"] == pytest.approx(before["fuel_l"])
    assert any(p.startswith("reread: read again") for p in after["problems"])
    hilly = _minutes(session_factory, trip_id)
    with session_factory() as session:
        trip = session.get(Trip, trip_id)
        assert trip.trace_sha256 != old_trace  # the stored trace is the new reading, and only it
        assert session.scalar(select(Job.status).where(Job.id == accepted["job_ids"][0])) == "done"
    assert [m[0] for m in hilly] == [m[0] for m in flat]
    assert [m[2] for m in hilly] == pytest.approx([m[2] for m in flat])  # the same fuel was burnt ...
    moved = [abs(h[3] / f[3] - 1.0) for h, f in zip(hilly, flat, strict=True) if f[3] and h[3]]
    assert max(moved) > 0.02  # ... but the eco car now drives the hills: its fuel moves by minute

    one = client.post(f"/api/v1/trips/{trip_id}/reread", headers=tenant.auth("admin"))
    assert one.status_code == 202 and one.json()["trip_ids"] == [trip_id]
    twice = client.get(f"/api/v1/trips/{trip_id}", headers=tenant.auth("manager")).json()
    assert sum(p.startswith("reread: ") for p in twice["problems"]) == 1  # one note, the newest
    rescored = _minutes(session_factory, trip_id)  # the same bytes and settings: the same minutes
    assert [m[:2] for m in rescored] == [m[:2] for m in hilly]
    assert [m[3] for m in rescored] == pytest.approx([m[3] for m in hilly], rel=1e-9)


def test_a_trip_the_new_settings_cannot_read_keeps_its_trace_and_says_why(
    client, tenant, session_factory
) -> None:
    up = client.post(
        "/api/v1/trips?filename=drive.csv", content=canonical_csv(900), headers=tenant.auth("vehicle")
    )
    assert up.status_code == 202, up.text
    trip_id = up.json()["id"]
    before = client.get(f"/api/v1/trips/{trip_id}", headers=tenant.auth("manager")).json()
    minutes = _minutes(session_factory, trip_id)
    assert before["status"] == "scored" and minutes
    # a wrong mapping: the logger's speed column taken for a fuel rate
    m = client.put(
        "/api/v1/column-mappings",
        json={"source_name": "speed_kmh", "target": "fuel_rate_lph"},
        headers=tenant.auth("manager"),
    )
    assert m.status_code in (200, 201), m.text

    r = client.post(f"/api/v1/trips/{trip_id}/reread", headers=tenant.auth("manager"))
    assert r.status_code == 202, r.text
    after = client.get(f"/api/v1/trips/{trip_id}", headers=tenant.auth("manager")).json()
    [note] = [p for p in after["problems"] if p.startswith("reread: ")]
    assert "could not be read with the vehicle's current settings" in note and "speed" in note, note
    assert {k: v for k, v in after.items() if k not in ("problems", "updated_at")} == {
        k: v for k, v in before.items() if k not in ("problems", "updated_at")
    }  # the trip is as it was: status, signals, totals
    assert _minutes(session_factory, trip_id) == minutes
    with session_factory() as session:
        assert session.scalar(select(Job.status).where(Job.kind == "reread_trip")) == "done"  # not failed


def test_a_streaming_or_busy_trip_is_not_read_again(client, tenant, session_factory) -> None:
    ids = []
    for seed in (1, 2, 3):
        r = client.post(
            f"/api/v1/trips?filename=t{seed}.csv",
            content=canonical_csv(700, seed=seed),
            headers=tenant.auth("vehicle"),
        )
        assert r.status_code == 202, r.text
        ids.append(r.json()["id"])
    with session_factory() as session:
        session.get(Trip, ids[0]).live = True
        session.add(Job(kind="score_trip", trip_id=ids[1], status="running"))
        session.commit()
    live = client.post(f"/api/v1/trips/{ids[0]}/reread", headers=tenant.auth("manager"))
    busy = client.post(f"/api/v1/trips/{ids[1]}/reread", headers=tenant.auth("manager"))
    assert (live.status_code, live.json()["code"]) == (409, "trip-live")
    assert (busy.status_code, busy.json()["code"]) == (409, "trip-busy")
    r = client.post(f"/api/v1/vehicles/{tenant.vehicle_id}/reread", headers=tenant.auth("manager"))
    assert r.status_code == 202 and (r.json()["trip_ids"], r.json()["skipped"]) == ([ids[2]], 2)


def test_a_trip_queued_between_the_busy_check_and_the_enqueue_is_still_busy(
    client, tenant, session_factory, monkeypatch
) -> None:
    """The race the busy check alone left open: another request queues a scoring of the trip after this one
    found it idle. The trip call answers 409 ``trip-busy`` and the vehicle call skips the trip; neither queues a
    second scoring (the one-scoring-per-trip index)."""
    from app.services import reread

    r = client.post(
        "/api/v1/trips?filename=t.csv", content=canonical_csv(700, seed=4), headers=tenant.auth("vehicle")
    )
    assert r.status_code == 202, r.text
    trip_id = r.json()["id"]
    with session_factory() as session:
        session.add(Job(kind="score_trip", trip_id=trip_id, status="queued"))
        session.commit()
    monkeypatch.setattr(reread, "_busy", lambda session, trip_ids: set())  # the check saw it idle
    busy = client.post(f"/api/v1/trips/{trip_id}/reread", headers=tenant.auth("manager"))
    assert (busy.status_code, busy.json()["code"]) == (409, "trip-busy"), busy.text
    r = client.post(f"/api/v1/vehicles/{tenant.vehicle_id}/reread", headers=tenant.auth("manager"))
    assert r.status_code == 202 and (r.json()["trip_ids"], r.json()["skipped"]) == ([], 1), r.text
    with session_factory() as session:
        jobs = session.execute(
            select(Job.kind, Job.status).where(Job.trip_id == trip_id).order_by(Job.id)
        ).all()
    assert [tuple(j) for j in jobs] == [("score_trip", "done"), ("score_trip", "queued")]


def test_a_corrupt_raw_upload_is_said_and_the_trip_kept(client, tenant, settings, session_factory) -> None:
    up = client.post(
        "/api/v1/trips?filename=drive.csv", content=canonical_csv(800), headers=tenant.auth("vehicle")
    )
    assert up.status_code == 202, up.text
    trip_id = up.json()["id"]
    before = client.get(f"/api/v1/trips/{trip_id}", headers=tenant.auth("manager")).json()
    blob = settings.blob_dir / before["blob_sha256"][:2] / before["blob_sha256"][2:]
    data = bytearray(blob.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit flipped
    blob.chmod(0o644)
    blob.write_bytes(bytes(data))
    r = client.post(f"/api/v1/trips/{trip_id}/reread", headers=tenant.auth("manager"))
    assert r.status_code == 202, r.text
    after = client.get(f"/api/v1/trips/{trip_id}", headers=tenant.auth("manager")).json()
    [note] = [p for p in after["problems"] if p.startswith("reread: ")]
    assert "corrupt" in note and before["blob_sha256"] in note and "keeps the trace" in note, note
    assert (after["status"], after["error"], after["signals"]) == ("scored", None, before["signals"])


def test_the_trip_page_reads_a_trip_again_and_says_so(client, tenant, session_factory) -> None:
    import re

    from tests.signin import BROWSER_ACCEPT, give_password, sign_in

    up = client.post(
        "/api/v1/trips?filename=d.csv", content=canonical_csv(700), headers=tenant.auth("vehicle")
    )
    trip_id = up.json()["id"]
    give_password(session_factory, "viewer@alpha-fleet.test")
    give_password(session_factory, "manager@alpha-fleet.test")
    assert sign_in(client, "viewer@alpha-fleet.test").status_code == 303
    assert f'action="/trips/{trip_id}/reread"' not in client.get(f"/trips/{trip_id}").text  # not a viewer's
    client.cookies.clear()
    assert sign_in(client, "manager@alpha-fleet.test").status_code == 303
    page = client.get(f"/trips/{trip_id}", headers={"Accept": BROWSER_ACCEPT}).text
    assert f'action="/trips/{trip_id}/reread"' in page and 'id="reread-said"' not in page
    token = re.search(r'name="csrf_token" value="([^"]+)"', page).group(1)
    assert (
        client.post(f"/trips/{trip_id}/reread", data={}, follow_redirects=False).status_code == 403
    )  # no CSRF
    r = client.post(f"/trips/{trip_id}/reread", data={"csrf_token": token}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == f"/trips/{trip_id}?reread=queued"
    said = client.get(r.headers["location"], headers={"Accept": BROWSER_ACCEPT}).text
    assert 'id="reread-said" data-said-param="reread">Queued: the trip is read again' in said
    with session_factory() as session:  # run inline here: nothing waits, so block it with a running job
        session.add(Job(kind="score_trip", trip_id=trip_id, status="running"))
        session.commit()
    busy = client.post(f"/trips/{trip_id}/reread", data={"csrf_token": token}, follow_redirects=False)
    assert busy.headers["location"] == f"/trips/{trip_id}?reread=trip-busy"
    assert "Not queued: a job of this trip is queued or running" in client.get(busy.headers["location"]).text
