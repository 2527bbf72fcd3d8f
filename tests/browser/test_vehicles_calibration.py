"""The vehicles page's calibration in real Chromium: a manager has a vehicle calibrated from its scored trips with
one button; the card says so (once: said.js takes ``?calibrating=`` out of the address), and once the job has run
it shows the version the API serves, the held-out replay per trip and the parameters with their source. No inline
script, nothing from another host, no CSP violation."""

from __future__ import annotations

import numpy as np
import pytest

from tests.browser.conftest import needs_chromium
from tests.browser.stored import run_queued, scored_trip
from tests.browser.test_dashboard import DESKTOP, MANAGER, Browser
from tests.signin import give_password

pytestmark = [pytest.mark.browser, pytest.mark.slow, needs_chromium]


def test_a_manager_calibrates_a_vehicle_from_its_card(
    tenant, session_factory, settings, live_server, tmp_path
) -> None:
    from playwright.sync_api import sync_playwright

    from app.engine.synth import traffic
    from app.models import Vehicle

    drive, _ = traffic.make_trip("rural", 240.0, rng=np.random.default_rng(41))
    data = traffic.write_canonical_csv(drive, tmp_path / "drive.csv").read_bytes()
    trip_id = scored_trip(session_factory, settings, tenant, data)
    give_password(session_factory, MANAGER)
    vid = tenant.vehicle_id
    with session_factory() as session:
        name = session.get(Vehicle, vid).name
    with sync_playwright() as p:
        b = Browser(p, live_server, DESKTOP)
        try:
            b.sign_in(MANAGER)
            page = b.page
            b.open("/vehicles", figures=False)
            card = page.locator(f"#vehicle-{vid}")
            before = card.locator('[data-field="calibration"]').inner_text()
            with page.expect_navigation(url=f"{live_server}/vehicles?calibrating={vid}#vehicle-{vid}"):
                card.get_by_role("button", name="Calibrate from its trips").click()
            said = card.locator('[data-said-param="calibrating"]').inner_text()
            address, after_reload = b.said_once("calibrating", '[data-said-param="calibrating"]')
            waiting = card.locator('[data-field="calibration"]').inner_text()
            # the live server of these tests runs no jobs: the queued calibration, then the re-scoring, run here
            run_queued(session_factory, settings)
            run_queued(session_factory, settings)  # the re-scoring the calibration queued
            page.reload()
            page.wait_for_load_state()
            status = card.locator(".status-chip").inner_text()
            replay = card.locator('[data-field="calibration-replay"]').inner_text()
            card.locator("details summary").click()
            parameters = card.locator("details tbody tr").all_inner_texts()
            api = b.api(f"/api/v1/vehicles/{vid}")["calibration"]
            minutes = b.api(f"/api/v1/trips/{trip_id}/minutes")["items"]
            again = card.get_by_role("button", name="Calibrate again").count()
        finally:
            b.close()
    b.assert_clean()
    assert before.startswith("none: scored with its profile diesel_mpv"), before
    assert said == (
        f"{name} is being calibrated from its scored trips; its trips will be scored again with the new version."
    )
    assert address == f"{live_server}/vehicles#vehicle-{vid}" and after_reload == 0
    assert "being calibrated from its scored trips" in waiting
    # the API's version, its minutes re-scored with it
    assert status.lower() == api["status"] == "provisional" and api["version"] == 1
    (only,) = api["replay_error"].get("per_trip_pct") or [
        {"trip_id": None, "trip_pct": api["replay_error"]["trip_pct"]}
    ]
    assert f"{only['trip_pct']:+.1f} %" in replay, (replay, api["replay_error"])
    idle = api["dynamics"]["idle_rpm"]
    assert f"idle speed\t{idle['value']:,.0f} rpm\t{idle['source']}" in parameters, parameters
    assert minutes and {m["calibration_version"] for m in minutes} == {1}
    assert again == 1
