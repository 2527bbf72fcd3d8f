"""Fuel models as versions through the HTTP API: a fit is a job (202), the report reads back what the engine
computes, activation leaves exactly one active version (and can queue re-scoring), with the fleet's tenancy and
roles."""

from __future__ import annotations

import pytest
from sqlalchemy import select, update

from app.blobstore import BlobStore
from app.engine import lmm
from app.jobs import run_job
from app.models import FuelModelVersion, Job, Trip
from app.services.trips import Storage
from tests.services.fleet_trips import T0, fuel_rows, synthetic_trips, upload_fleet

URL = "/api/v1/fuel-models"


@pytest.fixture(scope="module")
def trips_csv(tmp_path_factory) -> list[bytes]:
    return synthetic_trips(tmp_path_factory.mktemp("fleet"), 6, seed=13)


@pytest.fixture
def fleet(session_factory, settings, tenant, trips_csv):
    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    return upload_fleet(session_factory, storage, tenant, trips_csv)


def _post(client, tenant, body: dict, who: str = "manager"):
    return client.post(URL, json=body, headers=tenant.auth(who))


def _fit(client, session_factory, settings, tenant, body: dict) -> dict:
    r = _post(client, tenant, body)
    assert r.status_code == 202, r.text
    assert run_job(session_factory, r.json()["job_id"], settings) == "done"
    return r.json()


def test_a_fit_is_a_job_and_its_report_reads_back(client, session_factory, settings, tenant, fleet) -> None:
    # trips 0..4 by their start dates (trip i starts T0 + i days), thesis model 42 by REML
    body = {"from": T0.isoformat(), "to": T0.replace(day=T0.day + 5).isoformat(), "seed": 2}
    r = _post(client, tenant, body)
    assert r.status_code == 202, r.text
    created = r.json()
    assert created["version"] == 1 and created["status"] == "queued"
    assert r.headers["location"] == f"{URL}/{created['id']}"
    with session_factory() as session:
        job = session.get(Job, created["job_id"])
        assert (job.kind, job.status, job.trip_id) == ("fit_fuel_model", "queued", None)
    pending = client.get(f"{URL}/{created['id']}", headers=tenant.auth("viewer")).json()
    assert pending["status"] == "queued" and not pending["fitted"] and pending["report"] is None
    assert pending["request"]["trip_ids"] == list(fleet.trip_ids[:5])
    assert pending["request"]["from"] == T0.isoformat() and pending["request"]["model"] == "42"
    assert pending["formula"] == lmm.MODELS["42"].formula and pending["method"] == "REML"

    assert run_job(session_factory, created["job_id"], settings) == "done"
    listed = client.get(URL, headers=tenant.auth("viewer")).json()
    assert listed["total"] == 1
    item = listed["items"][0]
    assert (item["status"], item["fitted"], item["active"], item["activated_at"]) == (
        "done",
        True,
        False,
        None,
    )
    assert (item["n_drivers"], item["n_trips"], item["error"]) == (5, 5, None)

    detail = client.get(f"{URL}/{created['id']}", headers=tenant.auth("viewer")).json()
    report = detail["report"]
    rows = fuel_rows(fleet)
    rows = rows.loc[rows["trip_id"].isin(fleet.trip_ids[:5])]
    assert item["n_rows"] == len(rows) == report["data"]["n_rows"]
    cal = report["split"]["calibration"]["driver_ids"]
    assert len(cal) == 2 and set(cal).isdisjoint(report["split"]["control"]["driver_ids"])  # round(0.5·5) = 2
    fit = lmm.fit_lmm(rows.loc[rows["driver"].isin([f"driver:{d}" for d in cal])], lmm.MODELS["42"].formula)
    got = {e["term"]: e["estimate"] for e in report["fit"]["fixed_effects"]}
    assert got == pytest.approx(fit.fixed_effects, rel=1e-8)
    assert [e["symbol"] for e in report["fit"]["fixed_effects"]] == ["β0", "β1", "β2", "β3"]
    assert [e["symbol"] for e in report["fit"]["random_effects"]] == ["√d11", "√d22", "√d33"]
    assert report["fit"]["sigma"]["estimate"] == pytest.approx(fit.sigma, rel=1e-8)
    labels = [t["label"] for t in report["lrt"]]
    assert "model 43 vs model 42" in labels and "random intercept only vs model 42" in labels
    assert 0.0 <= report["icc"]["icc"] <= 1.0
    control = report["validation"]["control"]
    assert control["n_drivers"] == 3 and len(control["err_aggr"]) == 3
    assert report["diagnostics"]["residuals_vs_fitted"]["n_total"] == report["split"]["calibration"]["n_rows"]
    # the API shows exactly what the version stores
    with session_factory() as session:
        stored = session.get(FuelModelVersion, created["id"])
        assert stored.report["fit"]["fixed_effects"] == report["fit"]["fixed_effects"]
        assert stored.params["fixed_effects"] == pytest.approx(got, rel=1e-12)


def test_activation_leaves_one_active_version_and_can_queue_rescoring(
    client, session_factory, settings, tenant, fleet
) -> None:
    first = _fit(client, session_factory, settings, tenant, {"seed": 1})
    second = _fit(client, session_factory, settings, tenant, {"seed": 2, "method": "ML"})
    pending = _post(client, tenant, {"trip_ids": list(fleet.trip_ids)}).json()

    r = client.post(f"{URL}/{pending['id']}/activate", headers=tenant.auth("manager"))
    assert r.status_code == 409 and r.json()["code"] == "not-fitted" and "queued" in r.json()["detail"]
    assert client.post(f"{URL}/{first['id']}/activate", headers=tenant.auth("viewer")).status_code == 403

    r = client.post(f"{URL}/{first['id']}/activate", headers=tenant.auth("manager"))
    assert r.status_code == 200, r.text
    assert r.json()["active"] and r.json()["activated_at"] and r.json()["rescore_jobs"] == 0
    first_at = r.json()["activated_at"]
    again = client.post(f"{URL}/{first['id']}/activate", headers=tenant.auth("admin")).json()
    assert again["activated_at"] == first_at  # already active: unchanged

    # two trips scored (their upload jobs done): activating with rescore=true queues exactly them
    rescored = list(fleet.trip_ids[:2])
    with session_factory() as session, session.begin():
        session.execute(update(Trip).where(Trip.id.in_(rescored)).values(status="scored"))
        session.execute(update(Job).where(Job.trip_id.in_(rescored)).values(status="done"))
    r = client.post(f"{URL}/{second['id']}/activate?rescore=true", headers=tenant.auth("manager"))
    assert r.status_code == 200 and r.json()["rescore_jobs"] == 2
    items = {i["id"]: i for i in client.get(URL, headers=tenant.auth("manager")).json()["items"]}
    assert [i for i in items if items[i]["active"]] == [second["id"]]
    assert items[first["id"]]["activated_at"] == first_at
    with session_factory() as session:
        queued = session.scalars(
            select(Job.trip_id).where(
                Job.kind == "score_trip", Job.status == "queued", Job.trip_id.in_(rescored)
            )
        ).all()
        assert sorted(queued) == rescored
        active = session.scalars(
            select(FuelModelVersion.id).where(
                FuelModelVersion.fleet_id == tenant.fleet_id, FuelModelVersion.active.is_(True)
            )
        ).all()
        assert active == [second["id"]]


def test_a_failed_fit_says_why_and_cannot_be_activated(
    client, session_factory, settings, tenant, fleet
) -> None:
    r = _post(client, tenant, {"trip_ids": list(fleet.trip_ids[:3])})
    assert run_job(session_factory, r.json()["job_id"], settings) == "failed"
    detail = client.get(f"{URL}/{r.json()['id']}", headers=tenant.auth("manager")).json()
    assert detail["status"] == "failed" and not detail["fitted"] and detail["report"] is None
    assert "fuel-model data for 3 driver(s)" in detail["error"] and "at least 4" in detail["error"]
    r = client.post(f"{URL}/{detail['id']}/activate", headers=tenant.auth("manager"))
    assert r.status_code == 409 and "failed" in r.json()["detail"]
    assert not any(i["active"] for i in client.get(URL, headers=tenant.auth("manager")).json()["items"])


def test_roles_and_tenancy(client, session_factory, settings, tenant, other_tenant, fleet) -> None:
    created = _fit(client, session_factory, settings, tenant, {})
    one = f"{URL}/{created['id']}"
    for who in ("viewer", "driver", "vehicle"):
        assert _post(client, tenant, {}, who).status_code == 403, who
    for who in ("driver", "vehicle"):  # a report holds every driver's data: not for drivers or vehicles
        assert client.get(URL, headers=tenant.auth(who)).status_code == 403, who
        assert client.get(one, headers=tenant.auth(who)).status_code == 403, who
    assert client.get(one, headers=tenant.auth("viewer")).status_code == 200
    # another fleet: the version is 404, its list is empty, the trips are 404
    assert client.get(one, headers=other_tenant.auth("manager")).status_code == 404
    assert client.post(f"{one}/activate", headers=other_tenant.auth("manager")).status_code == 404
    assert client.get(URL, headers=other_tenant.auth("admin")).json() == {"items": [], "total": 0}
    r = _post(client, other_tenant, {"trip_ids": [fleet.trip_ids[0]]})
    assert r.status_code == 404 and r.json()["detail"] == f"Trip {fleet.trip_ids[0]} not found."
    r = _post(client, other_tenant, {})
    assert r.status_code == 400 and r.json()["code"] == "no-trips"
    with session_factory() as session:
        assert (
            session.scalars(
                select(FuelModelVersion).where(FuelModelVersion.fleet_id == other_tenant.fleet_id)
            ).all()
            == []
        )


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"formula": "FM ~ 1 + v2 + (1 | Id)"}, "formula"),
        ({"formula": "FM ~ 1 + speed + (1 | driver)"}, "formula"),
        ({"formula": "FM ~ v2"}, "formula"),
        ({"model": "42", "formula": "FM ~ 1 + (1 | driver)"}, "model"),
        ({"variance": "exp"}, "variance"),
        ({"variance": "power:Altitude"}, "variance"),
    ],
)
def test_a_model_that_cannot_be_fitted_is_refused(client, tenant, fleet, body, field) -> None:
    r = _post(client, tenant, body)
    assert r.status_code == 422 and r.json()["code"] == "invalid-model" and r.json()["field"] == field


@pytest.mark.parametrize(
    "body",
    [
        {"from": "2026-03-01T00:00:00"},  # no UTC offset
        {"calibration_share": 1.0},
        {"method": "OLS"},
        {"model": "44"},
        {"trip_ids": []},
        {"unknown": 1},
    ],
)
def test_a_malformed_request_is_422(client, tenant, fleet, body) -> None:
    r = _post(client, tenant, body)
    assert r.status_code == 422 and r.json()["code"] == "validation-error"


def test_trip_ids_and_filters_are_not_mixed(client, tenant, fleet) -> None:
    r = _post(client, tenant, {"trip_ids": [fleet.trip_ids[0]], "vehicle_ids": [fleet.vehicle_id]})
    assert r.status_code == 422 and r.json()["field"] == "trip_ids"
