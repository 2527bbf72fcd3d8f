"""The in-cab view ``/live/{vehicle_id}`` in real Chromium on a 390 px phone: the latest leaf large, with its symbol
and word, swapped in place as live events arrive (EventSource, no inline script), readable at arm's length; another
fleet's vehicle is a 404 page.

``ECOLEAF_SCREENSHOT_DIR=docs/img`` writes docs/img/live-phone.png."""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path

import httpx
import pytest

from app.db import unit_of_work
from app.models import Trip
from app.services.live_events import add_event
from tests.browser.conftest import csp_violations, launch, needs_chromium, only_local
from tests.signin import PASSWORD, give_password

pytestmark = [pytest.mark.browser, needs_chromium, pytest.mark.timeout(180)]

MANAGER = "manager@alpha-fleet.test"
NO_SIDEWAYS_SCROLL = "() => document.documentElement.scrollWidth - document.documentElement.clientWidth"


def _open_trip(base: str, tenant) -> int:
    t0 = time.time() - 30
    lines = [json.dumps({"feeder": "cab", "session": 1})] + [
        json.dumps({"seq": k, "t": t0 + 0.1 * k, "speed_mps": 11.0, "rpm": 1600.0}) for k in range(1, 11)
    ]
    r = httpx.post(
        f"{base}/api/v1/stream", content="\n".join(lines), headers=tenant.auth("vehicle"), timeout=30
    )
    assert r.status_code == 200, r.text
    trips = httpx.get(f"{base}/api/v1/trips", headers=tenant.auth("admin"), timeout=30).json()
    return trips["items"][0]["id"]


def _event(session_factory, trip_id: int, kind: str, data: dict) -> None:
    with unit_of_work(session_factory) as session:
        add_event(session, session.get(Trip, trip_id), kind, data)


def _minute(index: int, leaf: str, ratio: float | None, reason: str | None, message: str) -> dict:
    end = time.time()
    return {
        "minute_index": index,
        "leaf": leaf,
        "ratio": ratio,
        "reason": reason,
        "reasons": [{"message": message, "litres": 0.01}],
        "t_end": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(end)),
        "t_end_unix_s": end,
    }


def test_the_in_cab_view_shows_the_latest_leaf_large_and_follows_the_stream(
    live_server, tenant, other_tenant, session_factory, tmp_path
):
    from playwright.sync_api import expect, sync_playwright

    give_password(session_factory, MANAGER)
    trip_id = _open_trip(live_server, tenant)
    shots = Path(os.environ.get("ECOLEAF_SCREENSHOT_DIR") or tmp_path)
    shots.mkdir(parents=True, exist_ok=True)
    foreign: list[str] = []
    with sync_playwright() as p:
        browser = launch(p)
        try:
            page = browser.new_page(
                viewport={"width": 390, "height": 844}, device_scale_factor=2, is_mobile=True
            )
            only_local(page, live_server, foreign)
            violations = csp_violations(page)
            page.goto(f"{live_server}/login?next=/live/{tenant.vehicle_id}")
            page.get_by_label("E-mail").fill(MANAGER)
            page.get_by_label("Password").fill(PASSWORD)
            page.get_by_role("button", name="Sign in").click()
            page.wait_for_url(f"{live_server}/live/{tenant.vehicle_id}")
            page.wait_for_function(
                "() => document.getElementById('live-status').textContent === 'Live'", timeout=15_000
            )
            waiting = page.locator("#live-figures").inner_text()
            first_leaf = page.locator("#live-leaf .badge").inner_text()

            _event(
                session_factory,
                trip_id,
                "minute",
                _minute(0, "red", 1.62, None, "kept a short gap and braked often"),
            )
            expect(page.locator("#live-leaf .badge")).to_have_class(re.compile("badge-red"), timeout=5_000)
            red = {
                "leaf": page.locator("#live-leaf .badge").inner_text(),
                "figures": page.locator("#live-figures").inner_text(),
                "reason": page.locator("#live-reason").inner_text(),
                "font_px": float(page.locator("#live-leaf .badge").evaluate("e => parseFloat(getComputedStyle(e).fontSize)")),
                "box": page.locator("#live-leaf .badge").bounding_box(),
                "overflow": page.evaluate(NO_SIDEWAYS_SCROLL),
            }  # fmt: skip
            page.screenshot(path=str(shots / "live-phone.png"))

            sent = time.monotonic()
            _event(
                session_factory,
                trip_id,
                "minute",
                _minute(1, "green", 0.97, None, "drove like the eco-driver"),
            )
            expect(page.locator("#live-leaf .badge")).to_have_class(re.compile("badge-green"), timeout=5_000)
            green_after_s = time.monotonic() - sent
            green = page.locator("#live-leaf .badge").inner_text()
            _event(session_factory, trip_id, "trip", {"state": "closed", "reason": "engine off"})
            expect(page.locator("#live-trip")).to_contain_text("Trip ended", timeout=5_000)
            trip_line = page.locator("#live-trip").inner_text()

            page.reload()  # the page itself renders the latest state
            reloaded = page.locator("#live-leaf .badge").inner_text()
            reloaded_trip = page.locator("#live-trip").inner_text()
            foreign_page = page.goto(f"{live_server}/live/{other_tenant.vehicle_id}")
            foreign_status = foreign_page.status
            events = page.evaluate("window.__cspViolations")
        finally:
            browser.close()
    assert foreign == [] and violations == [] and events == []
    assert waiting == "waiting for the first minute" and first_leaf.split() == ["○", "unscored"]
    assert red["leaf"].split() == ["■", "red"]  # a symbol and a word, never the colour alone
    assert red["figures"] == "1.62× the eco-driver's fuel"
    assert red["reason"] == "kept a short gap and braked often"
    assert red["font_px"] >= 48 and red["box"]["height"] >= 60  # readable at arm's length
    assert red["box"]["x"] >= 0 and red["box"]["x"] + red["box"]["width"] <= 390 and red["overflow"] == 0
    assert green.split() == ["●", "green"] and green_after_s < 3.0
    assert trip_line == "Trip ended: scoring the whole trip"
    assert reloaded.split() == ["●", "green"] and reloaded_trip == trip_line
    assert foreign_status == 404
    assert (shots / "live-phone.png").stat().st_size > 10_000
