"""The dashboard's pages through the real app (no browser): each role sees what the API lets it see, forms need
the CSRF token, a page's error is a page with the API's status, and the numbers are the API's."""

from __future__ import annotations

import re
from datetime import UTC, datetime, timedelta

import pytest

from tests.api.report_helpers import M, add_trip
from tests.signin import BROWSER_ACCEPT, give_password, session_csrf, sign_in

HTML = {"Accept": BROWSER_ACCEPT}
DAY = datetime(2026, 3, 2, 8, 0, tzinfo=UTC)


@pytest.fixture
def small_fleet(session_factory, tenant) -> dict[str, int]:
    """Two drivers' hand-made trips (no trace behind them) and a learned eco-library entry."""
    from app.db import unit_of_work
    from app.models import EcoLibraryEntry

    mine = add_trip(
        session_factory,
        tenant,
        vehicle_id=tenant.vehicle_id,
        driver_id=tenant.driver_id,
        started_at=DAY,
        minutes=[
            M("green", 0.10, 0.11),
            M("red", 0.50, 0.20, reasons=(("braked late", 0.2),)),
            M("unscored"),
        ],
    )
    other = add_trip(
        session_factory,
        tenant,
        vehicle_id=tenant.other_vehicle_id,
        driver_id=tenant.other_driver_id,
        started_at=DAY + timedelta(days=1),
        minutes=[M("yellow", 0.40, 0.30)],
    )
    with unit_of_work(session_factory) as session:
        entry = EcoLibraryEntry(
            fleet_id=tenant.fleet_id,
            vehicle_class="diesel_mpv",
            speed_band="30-60",
            beta=[0.1, 0.1, -0.1, -0.01],
            params={"time_gap_s": 2.0, "standstill_gap_m": 3.0, "source": f"driver:{tenant.driver_id}"},
            ratio=0.91,
            source_trip_id=mine,
            source_minute=0,
        )
        session.add(entry)
        session.flush()
        entry_id = entry.id
    for who in ("manager", "viewer", "driver"):
        give_password(session_factory, f"{who}@alpha-fleet.test")
    return {"mine": mine, "other": other, "entry": entry_id}


def _signed_in(client, who: str):
    assert sign_in(client, f"{who}@alpha-fleet.test").status_code == 303
    return client


def test_a_manager_opens_every_page(client, tenant, small_fleet):
    _signed_in(client, "manager")
    for path in (
        "/fleet",
        f"/drivers/{tenant.driver_id}",
        "/trips",
        f"/trips/{small_fleet['mine']}",
        "/eco-library",
        "/uploads",
        "/vehicles",
        "/fleet?from=2026-03-01&to=2026-03-02&vehicle_id=x",
    ):
        r = client.get(path, headers=HTML)
        assert r.status_code == 200, (path, r.text[:500])
        assert "script-src" not in r.text and "<script>" not in r.text  # no inline script, ever
    fleet = client.get("/fleet?from=2026-03-01&to=2026-03-02&vehicle_id=x", headers=HTML).text
    assert "&#39;x&#39; is not an id: the vehicle_id filter was ignored." in fleet
    # the filter's exclusive end is the day after "to": the API's overview over the same range
    overview = client.get(
        "/api/v1/fleet/overview?from=2026-03-01T00:00:00Z&to=2026-03-03T00:00:00Z", headers=HTML
    ).json()
    assert overview["totals"]["trips"] == 1
    assert "1 trip, 2 km scored" in fleet
    assert (
        'href="/api/v1/exports/drivers.xlsx?from=2026-03-01T00%3A00%3A00Z&amp;to=2026-03-03T00%3A00%3A00Z"'
        in fleet
    )
    trip = client.get(f"/trips/{small_fleet['mine']}", headers=HTML).text
    assert "The trace of trip" in trip  # hand-made minutes, no trace: the plots say why they are missing
    assert 'id="minute-1"' in trip and "braked late" in trip and "Not compared: sensor gaps." in trip


def test_the_eco_library_forms_retire_and_restore_for_managers_only(client, tenant, small_fleet):
    entry = small_fleet["entry"]
    _signed_in(client, "manager")
    page = client.get("/eco-library", headers=HTML).text
    assert f'action="/eco-library/{entry}/retire"' in page
    csrf = session_csrf(client)
    refused = client.post(f"/eco-library/{entry}/retire", data={"return_to": "/eco-library"}, headers=HTML)
    assert refused.status_code == 403 and refused.json()["code"] == "csrf-failed"
    done = client.post(
        f"/eco-library/{entry}/retire",
        data={"csrf_token": csrf, "return_to": "https://evil.example/"},
        headers=HTML,
        follow_redirects=False,
    )
    assert done.status_code == 303 and done.headers["location"] == "/eco-library"  # never off the site
    assert client.get("/api/v1/eco-library?retired=true", headers=HTML).json()["total"] == 1
    back = client.post(
        f"/eco-library/{entry}/restore",
        data={"csrf_token": csrf, "return_to": "/eco-library?state=retired"},
        follow_redirects=False,
    )
    assert back.headers["location"] == "/eco-library?state=retired"
    assert client.get("/api/v1/eco-library?retired=true", headers=HTML).json()["total"] == 0
    client.post("/logout", data={"csrf_token": csrf})

    _signed_in(client, "viewer")
    page = client.get("/eco-library", headers=HTML).text
    assert "/retire" not in page and f'data-entry-id="{entry}"' in page
    csrf = session_csrf(client)
    forbidden = client.post(f"/eco-library/{entry}/retire", data={"csrf_token": csrf}, headers=HTML)
    assert forbidden.status_code == 403
    uploads = client.get("/uploads", headers=HTML)
    assert (
        uploads.status_code == 403
        and 'data-code="forbidden"' in uploads.text
        and "<title>Forbidden" in uploads.text
    )


def test_a_driver_gets_the_apis_answers_on_other_drivers_pages(client, tenant, small_fleet):
    _signed_in(client, "driver")
    assert (
        client.get("/", headers=HTML, follow_redirects=False).headers["location"]
        == f"/drivers/{tenant.driver_id}"
    )
    assert client.get("/fleet", headers=HTML, follow_redirects=False).headers["location"] == (
        f"/drivers/{tenant.driver_id}"
    )
    assert client.get(f"/drivers/{tenant.driver_id}", headers=HTML).status_code == 200
    for path in (f"/drivers/{tenant.other_driver_id}", f"/trips/{small_fleet['other']}"):
        page = client.get(path, headers=HTML)
        api = client.get("/api/v1" + path + ("/profile" if "drivers" in path else ""), headers=HTML)
        assert page.status_code == api.status_code == 404
        assert 'data-code="not-found"' in page.text and "Go to your start page" in page.text
    trips = client.get("/trips", headers=HTML).text
    assert re.findall(r'data-trip-id="(\d+)"', trips) == [str(small_fleet["mine"])]
    library = client.get("/eco-library", headers=HTML).text  # entries learned on the driver's own trips only
    assert f'data-entry-id="{small_fleet["entry"]}"' in library
    assert client.get("/uploads", headers=HTML).status_code == 403
