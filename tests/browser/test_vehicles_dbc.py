"""The vehicles page's DBC form in real Chromium: a manager picks a DBC file, it is saved through the API (read as
text in the browser, the session's CSRF header), the card says which columns later CAN uploads give; a file the
uploads could not use is refused in the page with the API's problem; "Read its trips again" leads to the
vehicle's trips. Nothing comes from another host and the CSP is never violated."""

from __future__ import annotations

import pytest

from tests.browser.conftest import needs_chromium
from tests.browser.stored import scored_trip
from tests.browser.test_dashboard import DESKTOP, MANAGER, Browser
from tests.samples import SAMPLES
from tests.signin import give_password

pytestmark = [pytest.mark.browser, pytest.mark.slow, needs_chromium]

CANEDGE_DBC = (SAMPLES / "obd-can-capture" / "canedge_gnss_imu.dbc").read_bytes()
FURLONG_DBC = b'VERSION ""\n\nBS_:\n\nBU_: X\n\nBO_ 100 Radar: 8 X\n SG_ radar_gap : 0|16@1+ (0.01,0) [0|600] "furlong" X\n'


def test_a_manager_saves_a_dbc_and_has_the_trips_read_again_on_the_vehicles_page(
    tenant, session_factory, live_server
) -> None:
    from playwright.sync_api import sync_playwright

    give_password(session_factory, MANAGER)
    with sync_playwright() as p:
        b = Browser(p, live_server, DESKTOP)
        try:
            b.sign_in(MANAGER)
            page = b.page
            b.open("/vehicles", figures=False)
            card = page.locator(f'[data-vehicle-id="{tenant.vehicle_id}"]')
            before = card.locator('[data-field="dbc"]').inner_text()
            card.locator('input[type="file"]').set_input_files(
                files=[{"name": "canedge_gnss_imu.dbc", "mimeType": "text/plain", "buffer": CANEDGE_DBC}]
            )
            card.get_by_role("button", name="Save a DBC").click()
            card.locator(".dbc-result:not(.is-refused)", has_text="Saved").wait_for(timeout=30_000)
            said = card.locator(".dbc-result").inner_text()
            shown = card.locator('[data-field="dbc"]').inner_text()
            saved = b.api(f"/api/v1/vehicles/{tenant.vehicle_id}/dbc")

            card.locator('input[type="file"]').set_input_files(
                files=[{"name": "radar.dbc", "mimeType": "text/plain", "buffer": FURLONG_DBC}]
            )
            card.get_by_role("button", name="Save a DBC").click()
            card.locator(".dbc-result.is-refused").wait_for(timeout=30_000)
            refusal = card.locator(".dbc-result").inner_text()
            kept = b.api(f"/api/v1/vehicles/{tenant.vehicle_id}/dbc")

            with page.expect_navigation(url=f"{live_server}/trips?vehicle_id={tenant.vehicle_id}"):
                card.get_by_role("button", name="Read its trips again").click()
            landed = page.url
        finally:
            b.close()
    b.assert_clean()
    columns = sorted({m["column"] for m in saved["mapped"]})
    assert before == "OBD-II only (no DBC)"
    assert saved["filename"] == "canedge_gnss_imu.dbc" and columns == [
        "altitude_m", "gps_speed_mps", "grade_rad", "lat_deg", "lon_deg"
    ]  # fmt: skip
    assert shown == "DBC canedge_gnss_imu.dbc: " + ", ".join(columns)
    assert said.startswith("● Saved: later CAN uploads give altitude_m, gps_speed_mps, grade_rad")
    assert refusal.startswith("■ Refused (422, bad-dbc-unit)") and "furlong" in refusal, refusal
    assert "Where: dbc.Radar.radar_gap" in refusal
    assert kept == saved  # nothing of the refused file was stored
    assert landed == f"{live_server}/trips?vehicle_id={tenant.vehicle_id}"


def test_the_trip_pages_read_again_says_what_it_did_once(
    tenant, session_factory, settings, live_server
) -> None:
    """The trip page's "Read again" (a form, then the page with ``?reread=queued``) says it queued the re-read;
    said.js then takes the parameter out of the address, so a reload does not say it again; a second click,
    while the first is still queued, says the trip is busy."""
    from playwright.sync_api import sync_playwright

    from tests.api.helpers import canonical_csv

    trip_id = scored_trip(session_factory, settings, tenant, canonical_csv(900, seed=9))
    give_password(session_factory, MANAGER)
    with sync_playwright() as p:
        b = Browser(p, live_server, DESKTOP)
        try:
            b.sign_in(MANAGER)
            page = b.page
            b.open(f"/trips/{trip_id}", figures=False)
            before = page.locator("#reread-said").count()
            with page.expect_navigation(url=f"{live_server}/trips/{trip_id}?reread=queued"):
                page.get_by_role("button", name="Read again").click()
            said = page.locator("#reread-said").inner_text()
            address, after_reload = b.said_once("reread", "#reread-said")
            with page.expect_navigation(url=f"{live_server}/trips/{trip_id}?reread=trip-busy"):
                page.get_by_role("button", name="Read again").click()
            busy = page.locator("#reread-said").inner_text()
        finally:
            b.close()
    b.assert_clean()
    assert before == 0
    assert said.startswith("Queued: the trip is read again"), said
    assert address == f"{live_server}/trips/{trip_id}" and after_reload == 0
    assert busy.startswith("Not queued: a job of this trip is queued or running"), busy
