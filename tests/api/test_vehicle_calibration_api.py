"""The vehicle calibration API: POST /api/v1/vehicles/{id}/calibration (202 + job, rescore in one call),
GET /api/v1/vehicles/{id} (the active version's summary) and /calibrations (versions and jobs); tenancy and
roles; problem+json errors."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import select

from app.blobstore import BlobStore
from app.db import unit_of_work
from app.engine.synth import traffic
from app.jobs.registry import SCORE_TRIP
from app.jobs.runner import run_job
from app.models import Driver, Job, MinuteScore, Vehicle, VehicleCalibrationVersion
from app.services.scoring import score_stored_trip
from app.services.trips import Storage, accept_upload
from tests.signin import BROWSER_ACCEPT, give_password, session_csrf, sign_in

PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def trips_csv(tmp_path_factory) -> list[bytes]:
    out = tmp_path_factory.mktemp("api-cal")
    data = []
    for road, seed in (("rural", 41), ("urban", 42)):
        df, _ = traffic.make_trip(road, 240.0, rng=np.random.default_rng(seed))
        data.append(traffic.write_canonical_csv(df, out / f"{road}.csv").read_bytes())
    return data


@pytest.fixture
def settings(settings):
    """The automatic parts are opt-in (app/config.py): a calibration queued after 30 new minutes, and a vehicle
    without one scored with the trip's own."""
    return settings.model_copy(
        update={"calibration_min_new_minutes": 30.0, "calibration_self_calibrate": True}
    )


@pytest.fixture
def scored_trips(session_factory, settings, tenant, trips_csv) -> list[int]:
    """Two scored trips of the tenant's van (no calibration job queued: 8 minutes < 30)."""
    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    ids = []
    for i, data in enumerate(trips_csv):
        with unit_of_work(session_factory) as session:
            car = session.get(Vehicle, tenant.vehicle_id)
            who = session.get(Driver, tenant.driver_id)
            ids.append(
                accept_upload(
                    session, storage, vehicle=car, data=data, filename=f"t{i}.csv", driver=who
                ).trip.id
            )
        with unit_of_work(session_factory) as session:
            score_stored_trip(session, storage, ids[-1], settings=settings)
    return ids


def _problem(resp, status: int, code: str) -> dict:
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"].startswith(PROBLEM)
    body = resp.json()
    assert body["status"] == status and body["code"] == code and body["detail"]
    return body


def test_calibrate_read_and_rescore_in_one_call(
    client, session_factory, settings, tenant, scored_trips
) -> None:
    vid = tenant.vehicle_id
    body = client.get(f"/api/v1/vehicles/{vid}", headers=tenant.auth("viewer")).json()
    assert body["calibration"] is None and body["profile"] == "diesel_mpv"

    resp = client.post(f"/api/v1/vehicles/{vid}/calibration?rescore=true", headers=tenant.auth("manager"))
    assert resp.status_code == 202, resp.text
    accepted = resp.json()
    assert accepted == {"vehicle_id": vid, "job_id": accepted["job_id"], "status": "queued", "rescore": True}
    assert resp.headers["location"] == f"/api/v1/vehicles/{vid}/calibrations"
    listed = client.get(f"/api/v1/vehicles/{vid}/calibrations", headers=tenant.auth("viewer")).json()
    assert listed["total"] == 0 and listed["jobs"][0]["status"] == "queued"
    assert run_job(session_factory, accepted["job_id"], settings) == "done"

    with session_factory() as session:
        row = session.scalars(select(VehicleCalibrationVersion)).one()
        doc = row.document
    summary = client.get(f"/api/v1/vehicles/{vid}", headers=tenant.auth("viewer")).json()["calibration"]
    # the API's numbers are the stored version's
    assert summary["version"] == 1 and summary["active"] is True
    assert summary["status"] == row.status == "provisional"  # 8 minutes < 60
    assert summary["fuel_type"] == "diesel"
    assert summary["signals"] == sorted(doc["stats"]["signals"]) and "speed" in summary["signals"]
    assert summary["fuel_model"]["name"] == doc["fuel_model"]["name"]
    assert summary["fuel_model"]["formula"] and summary["fuel_model"]["fixed_effects"]
    assert summary["fuel_model"]["aic_vs_m42"] == pytest.approx(doc["candidates"]["delta_aic_vs_reference"])
    assert summary["n_minutes"] == pytest.approx(doc["n_minutes"]) and 6.0 < summary["n_minutes"] <= 8.0
    assert summary["replay_error"]["trip_pct"] == pytest.approx(row.replay_error["trip_pct"])
    assert summary["dynamics"]["fuel_type"]["value"] == "diesel"
    assert all("source" in p for p in summary["dynamics"].values())
    assert sorted(summary["trip_ids"]) == sorted(scored_trips)

    listed = client.get(f"/api/v1/vehicles/{vid}/calibrations", headers=tenant.auth("viewer")).json()
    assert listed["total"] == 1 and listed["items"][0] == summary
    assert listed["jobs"][0]["status"] == "done" and listed["jobs"][0]["calibration_id"] == row.id

    # rescore=true: the job queued the vehicle's trips; once run, their minutes carry version 1
    with session_factory() as session:
        rescore = session.scalars(select(Job).where(Job.kind == SCORE_TRIP, Job.status == "queued")).all()
        assert {j.trip_id for j in rescore} == set(scored_trips)
        rescore_ids = [j.id for j in rescore]
    for j in rescore_ids:
        assert run_job(session_factory, j, settings) == "done"
    minutes = client.get(f"/api/v1/trips/{scored_trips[0]}/minutes", headers=tenant.auth("viewer")).json()
    assert minutes["items"] and all(
        m["calibration_version"] == 1 and m["provisional"] is True for m in minutes["items"]
    )
    assert all("model_ratio" in m for m in minutes["items"])
    with session_factory() as session:
        stored = session.scalars(select(MinuteScore).where(MinuteScore.trip_id == scored_trips[0])).all()
        assert {m.calibration_version for m in stored} == {1}


def test_tenancy_roles_and_errors(client, tenant, other_tenant, scored_trips) -> None:
    vid = tenant.vehicle_id
    # fleet B neither reads nor recalibrates fleet A's vehicle: 404, as for an id that does not exist
    for method, path in (
        ("get", f"/api/v1/vehicles/{vid}/calibrations"),
        ("post", f"/api/v1/vehicles/{vid}/calibration"),
        ("get", f"/api/v1/vehicles/{vid}"),
    ):
        _problem(getattr(client, method)(path, headers=other_tenant.auth("admin")), 404, "not-found")
    _problem(
        client.post("/api/v1/vehicles/999999/calibration", headers=tenant.auth("admin")), 404, "not-found"
    )
    # viewers, drivers and vehicle tokens read but do not recalibrate
    for who in ("viewer", "driver", "vehicle"):
        _problem(
            client.post(f"/api/v1/vehicles/{vid}/calibration", headers=tenant.auth(who)), 403, "forbidden"
        )
    # a vehicle token sees its own vehicle's versions, not another vehicle's
    assert (
        client.get(f"/api/v1/vehicles/{vid}/calibrations", headers=tenant.auth("vehicle")).status_code == 200
    )
    other = tenant.other_vehicle_id
    _problem(
        client.get(f"/api/v1/vehicles/{other}/calibrations", headers=tenant.auth("vehicle")), 404, "not-found"
    )
    # a vehicle without a scored trip: 409 no-trips, no job stored
    body = _problem(
        client.post(f"/api/v1/vehicles/{other}/calibration", headers=tenant.auth("admin")), 409, "no-trips"
    )
    assert body["vehicle_id"] == other
    assert (
        client.get(f"/api/v1/vehicles/{other}/calibrations", headers=tenant.auth("admin")).json()["jobs"]
        == []
    )
    _problem(
        client.post(f"/api/v1/vehicles/{vid}/calibration?rescore=maybe", headers=tenant.auth("admin")),
        422,
        "validation-error",
    )


HTML = {"Accept": BROWSER_ACCEPT}


def _signed_in(client, session_factory, who: str) -> None:
    """``client`` signed in to the dashboard as the tenant's ``who`` (viewer, manager, ...), a password given."""
    client.cookies.clear()
    give_password(session_factory, f"{who}@alpha-fleet.test")
    assert sign_in(client, f"{who}@alpha-fleet.test").status_code == 303


def _card(page: str, vehicle_id: int) -> str:
    """The vehicles page's card of one vehicle (its ``<li>``)."""
    start = page.index(f'id="vehicle-{vehicle_id}"')
    return page[start : page.index("</li>", start)]


def test_the_vehicles_page_shows_the_calibration_and_its_button_recalibrates(
    client, session_factory, settings, tenant, scored_trips
) -> None:
    vid = tenant.vehicle_id
    _signed_in(client, session_factory, "manager")
    card = _card(client.get("/vehicles", headers=HTML).text, vid)
    assert "none: scored with its profile <code>diesel_mpv</code>" in card
    assert f'action="/vehicles/{vid}/calibration"' in card and "Calibrate from its trips" in card

    # the form needs the session's CSRF token; with it, one calibration job with rescore, and back to the card
    refused = client.post(f"/vehicles/{vid}/calibration", headers=HTML)
    assert refused.status_code == 403 and refused.json()["code"] == "csrf-failed"
    done = client.post(
        f"/vehicles/{vid}/calibration",
        data={"csrf_token": session_csrf(client)},
        headers=HTML,
        follow_redirects=False,
    )
    assert (
        done.status_code == 303 and done.headers["location"] == f"/vehicles?calibrating={vid}#vehicle-{vid}"
    )
    listed = client.get(f"/api/v1/vehicles/{vid}/calibrations", headers=tenant.auth("viewer")).json()
    [job] = listed["jobs"]
    assert job["status"] == "queued" and job["rescore"] is True and job["reason"] == "request"
    waiting = _card(client.get(done.headers["location"], headers=HTML).text, vid)
    assert (
        "is being calibrated from its scored trips" in waiting and 'data-said-param="calibrating"' in waiting
    )
    assert "being calibrated from its scored trips&hellip;" in waiting  # no version yet, one being made

    assert run_job(session_factory, job["job_id"], settings) == "done"
    summary = client.get(f"/api/v1/vehicles/{vid}", headers=tenant.auth("viewer")).json()["calibration"]
    card = _card(client.get("/vehicles", headers=HTML).text, vid)
    # the API's version, in words: status, minutes against the 60 a calibrated version needs, trips, profile
    assert "provisional</span> version 1" in card
    assert f"{summary['n_minutes']:.0f} min from 2 trips (60 make a calibrated version" in card
    assert summary["n_trips"] == 2
    assert (
        f"<code>{summary['fuel_model']['name']}</code>: <code>{summary['fuel_model']['formula']}</code>"
        in card
    )
    m42 = summary["fuel_model"]["aic_vs_fleet_m42"]
    assert f"AIC {abs(m42):.0f} {'below' if m42 < 0 else 'above'} the thesis's model 42" in card
    # the held-out replay per trip, each against the ±5 % target, linked to the trip
    per_trip = summary["replay_error"]["per_trip_pct"]
    assert {r["trip_id"] for r in per_trip} == set(scored_trips)
    for r in per_trip:
        mark = "✓" if abs(r["trip_pct"]) <= 5.0 else "✕"
        assert (
            f'{mark}</span> <a href="/trips/{r["trip_id"]}">trip {r["trip_id"]}</a> {r["trip_pct"]:+.1f} %'
            in card
        )
    idle = summary["dynamics"]["idle_rpm"]
    assert (
        f'<td>idle speed</td><td title="{idle["note"]}">{idle["value"]:,.0f} rpm</td><td>{idle["source"]}</td>'
        in card
    )
    assert "Calibrate again" in card

    # a viewer reads the calibration but gets no button
    _signed_in(client, session_factory, "viewer")
    card = _card(client.get("/vehicles", headers=HTML).text, vid)
    assert "provisional</span> version 1" in card and "/calibration" not in card
    refused = client.post(
        f"/vehicles/{vid}/calibration", data={"csrf_token": session_csrf(client)}, headers=HTML
    )
    assert refused.status_code == 403


def test_a_calibration_that_fails_says_why_on_the_vehicles_card(
    client, session_factory, settings, tenant
) -> None:
    """A car whose trips carry no fuel signal cannot be calibrated: the job fails in words and the card says so
    (the API's job error), instead of looking as if nothing had been asked."""
    from tests.api.helpers import canonical_csv

    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    vid = tenant.other_vehicle_id
    with unit_of_work(session_factory) as session:
        car = session.get(Vehicle, vid)
        trip_id = accept_upload(
            session, storage, vehicle=car, data=canonical_csv(300, seed=3), filename="nofuel.csv"
        ).trip.id
    with unit_of_work(session_factory) as session:
        score_stored_trip(session, storage, trip_id, settings=settings)
    _signed_in(client, session_factory, "manager")
    done = client.post(
        f"/vehicles/{vid}/calibration",
        data={"csrf_token": session_csrf(client)},
        headers=HTML,
        follow_redirects=False,
    )
    assert done.status_code == 303
    [job] = client.get(f"/api/v1/vehicles/{vid}/calibrations", headers=tenant.auth("viewer")).json()["jobs"]
    assert run_job(session_factory, job["job_id"], settings) == "failed"
    [job] = client.get(f"/api/v1/vehicles/{vid}/calibrations", headers=tenant.auth("viewer")).json()["jobs"]
    card = _card(client.get("/vehicles", headers=HTML).text, vid)
    assert job["status"] == "failed" and job["error"].startswith("CalibrationError: None of the 1 newest")
    assert "none: scored with its profile <code>petrol_compact</code>" in card
    reason = job["error"].removeprefix("CalibrationError: ")
    assert 'data-field="calibration-failed"' in card and "failed: " + reason.replace("(", "(") in card
    # the other vehicle's card says nothing of it
    assert "calibration-failed" not in _card(client.get("/vehicles", headers=HTML).text, tenant.vehicle_id)


def _calibrate_and_rescore(client, session_factory, settings, tenant) -> None:
    """The tenant van calibrated through the API with ``rescore=true``, the calibration and its re-scoring run."""
    job = client.post(
        f"/api/v1/vehicles/{tenant.vehicle_id}/calibration?rescore=true", headers=tenant.auth("manager")
    ).json()
    assert run_job(session_factory, job["job_id"], settings) == "done"
    with session_factory() as session:
        queued = session.scalars(select(Job.id).where(Job.kind == SCORE_TRIP, Job.status == "queued")).all()
    for j in queued:
        assert run_job(session_factory, j, settings) == "done"


def _eco_rows(page: str) -> set[str]:
    """The rows (y-axis titles) of the trip page's signal plot in which the eco-driver is drawn."""
    import json
    import re

    spec = json.loads(
        re.search(
            r'<script type="application/json" id="trip-signals-data">(.*?)</script>', page, re.DOTALL
        ).group(1)
    )
    layout = spec["layout"]
    titles = {k.replace("yaxis", "y"): v["title"]["text"] for k, v in layout.items() if k.startswith("yaxis")}
    return {titles[t["yaxis"]] for t in spec["data"] if t["name"] == "eco-driver"}


def test_the_trip_page_leaves_out_the_eco_cars_engine_once_a_calibration_scored_it(
    client, session_factory, settings, tenant, scored_trips
) -> None:
    _signed_in(client, session_factory, "viewer")
    trip_id = scored_trips[0]
    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    with unit_of_work(session_factory) as session:  # as a vehicle without a calibration is scored by default
        score_stored_trip(session, storage, trip_id, settings=settings, self_calibrate=False)
    before = client.get(f"/trips/{trip_id}", headers=HTML).text
    # the profile's car: its throttle is model 42's GasPedal and its engine speed the fuel's, drawn beside the driver's
    assert _eco_rows(before) == {
        "Speed [km/h]",
        "Pedal [%]",
        "RPM [1/min]",
        "Fuel rate [l/h]",
        "Gap ahead [m]",
    }
    assert 'data-field="eco-engine-hidden"' not in before

    _calibrate_and_rescore(client, session_factory, settings, tenant)
    after = client.get(f"/trips/{trip_id}", headers=HTML).text
    # the calibrated car burns by its speed alone: its throttle and gears are not the driver's to compare with
    assert _eco_rows(after) == {"Speed [km/h]", "Fuel rate [l/h]", "Gap ahead [m]"}
    assert 'data-field="eco-engine-hidden"' in after


def test_the_driver_page_says_which_cars_calibration_scored_the_trips(
    client, session_factory, settings, tenant, scored_trips
) -> None:
    _signed_in(client, session_factory, "viewer")
    with session_factory() as session:
        van = session.get(Vehicle, tenant.vehicle_id).name
    note = 'data-field="scored-with-calibration"'
    page = client.get(f"/drivers/{tenant.driver_id}", headers=HTML).text
    # scored_trips calibrated themselves (the settings' self_calibrate): each trip's own, provisional
    assert note in page and f"{van} (each trip's own calibration, provisional)" in page
    _calibrate_and_rescore(client, session_factory, settings, tenant)
    page = client.get(f"/drivers/{tenant.driver_id}", headers=HTML).text
    assert f"{van} (version 1, provisional)." in page and "each trip's own" not in page
    # the other driver has no trip: no such note
    assert note not in client.get(f"/drivers/{tenant.other_driver_id}", headers=HTML).text
