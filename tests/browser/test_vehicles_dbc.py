"""The vehicles page's DBC form in real Chromium: a manager picks a DBC file, it is saved through the API (read as
text in the browser, the session's CSRF header), the card says which columns later CAN uploads give; a file the
uploads could not use is refused in the page with the API's problem; "Read its trips again" leads to the
vehicle's trips. Nothing comes from another host and the CSP is never violated."""

from __future__ import annotations

import pytest

from tests.browser.conftest import needs_chromium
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
