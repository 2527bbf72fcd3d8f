"""Tenancy: no object of another fleet is reachable by id guessing; drivers and vehicles see their own."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

from fastapi.testclient import TestClient

from app.db import unit_of_work
from app.main import create_app
from app.services import tenancy
from tests.api.helpers import canonical_csv, counts


def _upload(
    client,
    tenant,
    seed: int,
    *,
    who: str = "vehicle",
    driver_id: int | None = None,
    started: str | None = None,
):
    data = {}
    if driver_id is not None:
        data["driver_id"] = str(driver_id)
    if started is not None:
        data["started_at"] = started
    r = client.post(
        "/api/v1/trips",
        files={"file": ("t.csv", canonical_csv(seed=seed))},
        data=data,
        headers=tenant.auth(who),
    )
    assert r.status_code == 202, r.text
    return r.json()["id"]


def test_other_fleets_objects_answer_404(client, tenant, other_tenant) -> None:
    foreign_trip = _upload(client, other_tenant, 1)
    own_trip = _upload(client, tenant, 2)
    missing = 10_000
    for who in ("admin", "manager", "viewer", "vehicle"):
        headers = tenant.auth(who)
        for path in (
            f"/api/v1/trips/{foreign_trip}",
            f"/api/v1/vehicles/{other_tenant.vehicle_id}",
            f"/api/v1/drivers/{other_tenant.driver_id}",
        ):
            r = client.get(path, headers=headers)
            assert r.status_code == 404, (who, path)
            assert r.json()["code"] == "not-found"
            assert "Beta" not in r.text
        # a foreign id and a never-used id get the same answer
        foreign = client.get(f"/api/v1/trips/{foreign_trip}", headers=headers).json()
        never = client.get(f"/api/v1/trips/{missing}", headers=headers).json()
        assert foreign["detail"].replace(str(foreign_trip), "N") == never["detail"].replace(str(missing), "N")
    listed = client.get("/api/v1/trips", headers=tenant.auth("admin")).json()
    assert [t["id"] for t in listed["items"]] == [own_trip] and listed["total"] == 1
    assert client.get(
        f"/api/v1/trips?vehicle_id={other_tenant.vehicle_id}", headers=tenant.auth("admin")
    ).json() == {
        "items": [],
        "total": 0,
    }
    assert client.delete(f"/api/v1/trips/{foreign_trip}", headers=tenant.auth("admin")).status_code == 404
    assert client.get(f"/api/v1/trips/{foreign_trip}", headers=other_tenant.auth("admin")).status_code == 200
    vehicles = client.get("/api/v1/vehicles", headers=tenant.auth("viewer")).json()
    assert sorted(v["id"] for v in vehicles["items"]) == sorted([tenant.vehicle_id, tenant.other_vehicle_id])
    drivers = client.get("/api/v1/drivers", headers=tenant.auth("viewer")).json()
    assert sorted(d["id"] for d in drivers["items"]) == sorted([tenant.driver_id, tenant.other_driver_id])


def test_driver_sees_only_own_trips(client, tenant) -> None:
    mine = _upload(client, tenant, 3, driver_id=tenant.driver_id)
    theirs = _upload(client, tenant, 4, driver_id=tenant.other_driver_id)
    nobody = _upload(client, tenant, 5)
    headers = tenant.auth("driver")
    listed = client.get("/api/v1/trips", headers=headers).json()
    assert [t["id"] for t in listed["items"]] == [mine]
    assert client.get(f"/api/v1/trips/{mine}", headers=headers).status_code == 200
    for trip_id in (theirs, nobody):
        assert client.get(f"/api/v1/trips/{trip_id}", headers=headers).status_code == 404
    assert client.get(f"/api/v1/drivers/{tenant.other_driver_id}", headers=headers).status_code == 404
    assert [d["id"] for d in client.get("/api/v1/drivers", headers=headers).json()["items"]] == [
        tenant.driver_id
    ]
    upload = client.post("/api/v1/trips", files={"file": ("t.csv", canonical_csv(seed=6))}, headers=headers)
    assert upload.status_code == 403


def test_vehicle_token_sees_only_its_vehicle(client, tenant) -> None:
    own = _upload(client, tenant, 7)
    other = _upload(client, tenant, 8, who="other_vehicle")
    headers = tenant.auth("vehicle")
    assert [t["id"] for t in client.get("/api/v1/trips", headers=headers).json()["items"]] == [own]
    assert client.get(f"/api/v1/trips/{other}", headers=headers).status_code == 404
    assert [v["id"] for v in client.get("/api/v1/vehicles", headers=headers).json()["items"]] == [
        tenant.vehicle_id
    ]
    assert client.get(f"/api/v1/vehicles/{tenant.other_vehicle_id}", headers=headers).status_code == 404


def test_list_filters_and_pagination(client, tenant) -> None:
    base = datetime(2026, 3, 1, 8, 0, tzinfo=UTC)
    ids = [
        _upload(
            client,
            tenant,
            10 + i,
            driver_id=tenant.driver_id if i % 2 else None,
            started=(base + timedelta(days=i)).isoformat(),
        )
        for i in range(5)
    ]
    headers = tenant.auth("manager")
    page = client.get("/api/v1/trips?limit=2&offset=1", headers=headers).json()
    assert page["total"] == 5 and [t["id"] for t in page["items"]] == [ids[3], ids[2]]
    by_driver = client.get(f"/api/v1/trips?driver_id={tenant.driver_id}", headers=headers).json()
    assert [t["id"] for t in by_driver["items"]] == [ids[3], ids[1]]
    window = client.get(
        "/api/v1/trips",
        params={"from": "2026-03-02T00:00:00Z", "to": "2026-03-04T00:00:00Z"},
        headers=headers,
    ).json()
    assert [t["id"] for t in window["items"]] == [ids[2], ids[1]]
    by_vehicle = client.get(f"/api/v1/trips?vehicle_id={tenant.other_vehicle_id}", headers=headers).json()
    assert by_vehicle["total"] == 0
    naive = client.get("/api/v1/trips", params={"from": "2026-03-02T00:00:00"}, headers=headers)
    assert naive.status_code == 422


def test_delete_is_admin_only_and_keeps_shared_blobs(client, tenant, settings, session_factory) -> None:
    data = canonical_csv(seed=20)
    a = client.post("/api/v1/trips", files={"file": ("a.csv", data)}, headers=tenant.auth("vehicle")).json()[
        "id"
    ]
    b = client.post(
        "/api/v1/trips", files={"file": ("a.csv", data)}, headers=tenant.auth("other_vehicle")
    ).json()["id"]
    for who in ("manager", "viewer", "driver", "vehicle"):
        r = client.delete(f"/api/v1/trips/{a}", headers=tenant.auth(who))
        assert r.status_code == 403, who
    assert counts(session_factory, settings.data_dir) == {"trips": 2, "jobs": 2, "blobs": 1, "traces": 2}
    assert client.delete(f"/api/v1/trips/{a}", headers=tenant.auth("admin")).status_code == 204
    assert counts(session_factory, settings.data_dir) == {"trips": 1, "jobs": 1, "blobs": 1, "traces": 1}
    assert client.get(f"/api/v1/trips/{a}", headers=tenant.auth("admin")).status_code == 404
    assert client.delete(f"/api/v1/trips/{b}", headers=tenant.auth("admin")).status_code == 204
    assert counts(session_factory, settings.data_dir) == {"trips": 0, "jobs": 0, "blobs": 0, "traces": 0}


def test_authentication(client, tenant, session_factory) -> None:
    r = client.get("/api/v1/trips")
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert r.json()["code"] == "unauthorized"
    bogus = "ecl_" + "x" * 43
    r = client.get("/api/v1/trips", headers={"Authorization": f"Bearer {bogus}"})
    assert r.status_code == 401 and bogus not in r.text
    me = client.get("/api/v1/me", headers=tenant.auth("driver")).json()
    assert me["kind"] == "user" and me["role"] == "driver" and me["driver_id"] == tenant.driver_id
    assert me["fleet"]["name"] == "Alpha Fleet"
    me = client.get("/api/v1/me", headers=tenant.auth("vehicle")).json()
    assert me["kind"] == "vehicle" and me["vehicle_id"] == tenant.vehicle_id and me["role"] is None
    with unit_of_work(session_factory) as session:
        user = tenancy.user_by_email(session, "viewer@alpha-fleet.test")
        assert tenancy.revoke_tokens(session, user=user) == 1
    r = client.get("/api/v1/trips", headers=tenant.auth("viewer"))
    assert r.status_code == 401 and tenant.tokens["viewer"] not in r.text


def test_rate_limit(settings, tenant) -> None:
    limited = settings.model_copy(update={"rate_limit_per_minute": 3})
    with TestClient(create_app(limited)) as client:
        statuses = [client.get("/api/v1/me", headers=tenant.auth("viewer")).status_code for _ in range(4)]
        assert statuses == [200, 200, 200, 429]
        r = client.get("/api/v1/me", headers=tenant.auth("viewer"))
        assert r.json()["code"] == "rate-limited" and 1 <= int(r.headers["retry-after"]) <= 60
        assert client.get("/api/v1/me", headers=tenant.auth("admin")).status_code == 200  # per token
        bogus = {"Authorization": "Bearer ecl_guess"}
        statuses = [client.get("/api/v1/me", headers=bogus).status_code for _ in range(4)]
        assert statuses == [401, 401, 401, 429]  # guessing tokens is limited per client address
        assert client.get("/api/v1/me", headers=tenant.auth("manager")).status_code == 200


def test_openapi_describes_every_schema_field(client) -> None:
    spec = client.get("/openapi.json").json()
    undocumented = [
        f"{name}.{prop}"
        for name, schema in spec["components"]["schemas"].items()
        if name not in ("HTTPValidationError", "ValidationError")
        for prop, definition in schema.get("properties", {}).items()
        if not definition.get("description")
    ]
    assert undocumented == []
    assert "multipart/form-data" in spec["paths"]["/api/v1/trips"]["post"]["requestBody"]["content"]
    assert client.get("/docs").status_code == 200
