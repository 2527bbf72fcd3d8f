"""The dashboard in real Chromium on a demo-like fleet: every page shows the API's numbers, a trip's minute tells
its reasons, an upload is read and scored, the fleet's ranking exports as XLSX, a driver sees only their own
pages; nothing is requested from anywhere but the server, and the Content-Security-Policy is never violated.

The fleet is seeded through the services (the demo's synthetic drivers of three styles on both vehicles, a real
Car Scanner drive) and scored by the job runner before the server starts. Screenshots go to the test's temporary
folder; ``ECOLEAF_SCREENSHOT_DIR=docs/img`` writes the documentation's (each page at 1280×800, the driver's page
also at 390×844).
"""

from __future__ import annotations

import base64
import functools
import io
import json
import os
import re
from dataclasses import dataclass
from datetime import UTC, datetime, time, timedelta
from pathlib import Path

import numpy as np
import pytest

from app.config import Settings
from app.services.demo import DEMO_ROSTER
from tests.browser.conftest import csp_violations, launch, needs_chromium, only_local
from tests.signin import PASSWORD, give_password

pytestmark = [pytest.mark.browser, pytest.mark.slow, needs_chromium]

MANAGER = "manager@alpha-fleet.test"
DRIVER_USER = "driver@alpha-fleet.test"  # drives as the tenant's first driver
DESKTOP = {"width": 1280, "height": 800}
PHONE = {"width": 390, "height": 844}
NO_SIDEWAYS_SCROLL = "() => document.documentElement.scrollWidth - document.documentElement.clientWidth"
FIGURES_READY = "() => document.documentElement.dataset.figuresReady === 'true'"
FETCH_JSON = """async (path) => {
  const r = await fetch(path, {headers: {Accept: "application/json"}});
  return [r.status, await r.json()];
}"""
REAL_LOG = Path(__file__).resolve().parents[2] / "data/samples/carscanner-volvo-v40/2019-03-22 07-20-09.csv"

SCREENSHOTS = os.environ.get("ECOLEAF_SCREENSHOT_DIR")
#: the demo's drivers (name, style level, vehicle index: 0 the diesel MPV, 1 the petrol compact), a normal one first
#: (the driver user's: a phone screenshot with more than one leaf); seven of them with two 5-minute trips each,
#: or, for the documentation's screenshots, all thirteen with four 8-minute trips
ROSTER = tuple(
    sorted(
        ((d.name, d.level, d.vehicle_index) for d in DEMO_ROSTER),
        key=lambda d: (d[0] != "Elena Marino", d[0] != "Anna Rossi"),
    )
)
if not SCREENSHOTS:
    ROSTER = tuple(
        d
        for d in ROSTER
        if d[0]
        in (
            "Elena Marino",
            "Anna Rossi",
            "Marco Bianchi",
            "Luca Romano",
            "Davide Greco",
            "Giulia Esposito",
            "Simone Conti",
        )
    )
TRIPS_PER_DRIVER, TRIP_S = (4, 480.0) if SCREENSHOTS else (2, 300.0)
ROADS = ("highway", "rural", "urban")


@pytest.fixture
def settings(settings: Settings) -> Settings:
    """As tests/conftest.py's, with one job thread: the live server scores what the browser uploads."""
    return settings.model_copy(update={"workers": 1})


@dataclass(frozen=True)
class Fleet:
    driver_ids: list[int]
    vehicle_ids: list[int]
    trips_by_driver: dict[int, list[int]]
    real_trip_id: int


def _csv(trace) -> bytes:
    buffer = io.StringIO()
    trace.to_csv(buffer, index_label="t_s", float_format="%.9g")
    return buffer.getvalue().encode()


@functools.cache
def _synthetic_csv(road: str, seed: int, level: float, profile: str) -> bytes:
    """A roster driver's synthetic trip as CSV bytes, made once for the run: the traces are seeded, so every
    test's fleet uploads the very bytes it would have made itself (the 4 tests x 2 databases share them)."""
    from app.services.demo import _synthetic_trace

    return _csv(_synthetic_trace(road, seed, level, profile=profile, duration_s=TRIP_S))


@pytest.fixture
def fleet(tenant, session_factory, settings) -> Fleet:
    """The demo-like fleet (module docstring), every trip scored; request it before ``live_server``."""
    from app.blobstore import BlobStore
    from app.db import unit_of_work
    from app.jobs import load_handlers
    from app.jobs.runner import queued_job_ids, run_job
    from app.models import Driver, Vehicle
    from app.models import Fleet as FleetRow
    from app.services import tenancy, trips

    storage = trips.Storage(BlobStore(settings.blob_dir), settings.trace_dir)
    midnight = datetime.combine(datetime.now(UTC).date(), time(0, 0), tzinfo=UTC)
    with unit_of_work(session_factory) as session:
        vehicles = [session.get(Vehicle, tenant.vehicle_id), session.get(Vehicle, tenant.other_vehicle_id)]
        vehicles[0].name, vehicles[1].name = "Multipla 1.9 JTD", "Compact 1.4"
        drivers = [session.get(Driver, tenant.driver_id), session.get(Driver, tenant.other_driver_id)]
        fleet_row = session.get(FleetRow, tenant.fleet_id)
        drivers += [tenancy.create_driver(session, fleet_row, name) for name, *_ in ROSTER[2:]]
        trips_by_driver: dict[int, list[int]] = {}
        for k, ((name, level, vi), driver) in enumerate(zip(ROSTER, drivers, strict=True)):
            driver.name = name
            for j in range(TRIPS_PER_DRIVER):
                road = ROADS[(k + j) % len(ROADS)]
                days_before = 7 * (TRIPS_PER_DRIVER - 1 - j) + (k + 3 * j) % 7
                result = trips.accept_upload(
                    session,
                    storage,
                    vehicle=vehicles[vi],
                    data=_synthetic_csv(road, 500 + 10 * k + j, level, vehicles[vi].profile),
                    filename=f"{name.split()[0].lower()}-{j + 1}-{road}.csv",
                    driver=driver,
                    started_at=midnight - timedelta(days=days_before, hours=-7 - k % 11),
                )
                session.flush()
                trips_by_driver.setdefault(driver.id, []).append(result.trip.id)
        real = trips.accept_upload(
            session,
            storage,
            vehicle=vehicles[0],
            data=REAL_LOG.read_bytes(),
            filename=REAL_LOG.name,
            driver=drivers[3],
            started_at=midnight - timedelta(days=1, hours=-8),
        )
        driver_ids = [d.id for d in drivers]
        vehicle_ids = [v.id for v in vehicles]
        real_id = real.trip.id
    load_handlers()
    for job_id in queued_job_ids(session_factory):
        assert run_job(session_factory, job_id, settings) == "done"
    give_password(session_factory, MANAGER)
    give_password(session_factory, DRIVER_USER)
    return Fleet(driver_ids, vehicle_ids, trips_by_driver, real_id)


def _shots(tmp_path: Path) -> Path:
    configured = os.environ.get("ECOLEAF_SCREENSHOT_DIR")
    folder = Path(configured) if configured else tmp_path
    folder.mkdir(parents=True, exist_ok=True)
    return folder


class Browser:
    """One signed-in Chromium page with the guards every test applies: requests outside the server are refused
    and recorded, CSP violations and script errors are collected (all must stay empty)."""

    def __init__(self, playwright, base: str, viewport: dict) -> None:
        self.base = base
        self.browser = launch(playwright)
        self.context = self.browser.new_context(viewport=viewport, accept_downloads=True)
        self.page = self.context.new_page()
        self.foreign: list[str] = []
        self.errors: list[str] = []
        self.violations: list[str] = []
        only_local(self.page, base, self.foreign)
        self.console = csp_violations(self.page)
        self.page.on("pageerror", lambda error: self.errors.append(str(error)))

    def sign_in(self, email: str) -> None:
        self.page.goto(f"{self.base}/login")
        self.page.get_by_label("E-mail").fill(email)
        self.page.get_by_label("Password").fill(PASSWORD)
        self.page.get_by_role("button", name="Sign in").click()
        self.page.wait_for_load_state()

    def open(self, path: str, *, figures: bool = True):
        self.collect()
        response = self.page.goto(f"{self.base}{path}")
        if figures:
            self.page.wait_for_function(FIGURES_READY, timeout=30_000)
        return response

    def api(self, path: str):
        status, body = self.page.evaluate(FETCH_JSON, path)
        assert status == 200, (path, body)
        return body

    def said_once(self, param: str, selector: str) -> tuple[str, int]:
        """After a form's redirect to a page with ``?param=…`` (its outcome in words, ``selector``): wait until
        said.js has taken the parameter out of the address, then reload; returns that address and how many
        ``selector`` elements the reloaded page has (0: the outcome is not said again)."""
        self.page.wait_for_function(f"!window.location.search.includes('{param}=')")
        address = self.page.url
        self.page.reload()
        self.page.wait_for_load_state()
        return address, self.page.locator(selector).count()

    def collect(self) -> None:
        """Keep this document's CSP violation events (they live in the page's window)."""
        self.violations += self.page.evaluate("window.__cspViolations || []")

    def shoot(self, folder: Path, name: str) -> None:
        self.page.screenshot(path=str(folder / f"{name}.png"), full_page=True)

    def close(self) -> None:
        self.collect()
        self.browser.close()

    def assert_clean(self) -> None:
        assert self.foreign == [], self.foreign
        assert self.console == [] and self.violations == [], (self.console, self.violations)
        assert self.errors == [], self.errors


def _decoded(value):
    """plotly's JSON with its typed arrays (``{"dtype", "bdata"}``, base64) as numpy arrays."""
    if isinstance(value, dict):
        if set(value) >= {"dtype", "bdata"}:
            return np.frombuffer(base64.b64decode(value["bdata"]), dtype=value["dtype"])
        return {k: _decoded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_decoded(v) for v in value]
    return value


def figure_spec(page, element_id: str) -> dict | None:
    """The figure the server sent for ``element_id`` (its JSON block), decoded; None when there is none."""
    block = page.locator(f"#{element_id}-data")
    return _decoded(json.loads(block.text_content())) if block.count() else None


def pct(share: float | None) -> str:
    return "–" if share is None else f"{100.0 * share:.0f} %"


def fixed(value: float | None, digits: int) -> str:
    return "–" if value is None else f"{value:,.{digits}f}"


def cells(page, selector: str) -> list[str]:
    return [t.strip() for t in page.locator(selector).all_inner_texts()]


def test_every_page_shows_the_apis_numbers(fleet, live_server, tmp_path):
    from playwright.sync_api import sync_playwright

    shots = _shots(tmp_path)
    with sync_playwright() as p:
        b = Browser(p, live_server, DESKTOP)
        try:
            b.sign_in(MANAGER)
            assert b.page.url == f"{live_server}/fleet"  # `/` after sign-in: the fleet
            page = b.page
            b.open("/fleet")
            overview = b.api("/api/v1/fleet/overview")
            worst = b.api("/api/v1/fleet/worst-minutes?per_trip=2")
            ranking = [
                (
                    r.locator("td").nth(1).inner_text(),
                    r.locator('[data-col="green-share"]').inner_text(),
                    r.locator('[data-col="l-per-100km"]').inner_text(),
                    r.locator('[data-col="saved-per-100km"]').inner_text(),
                )
                for r in page.locator("#ranking tbody tr").all()
            ]
            # the ranking's seven columns fit its panel, on this desktop and on a narrower window (where it had
            # to be scrolled sideways beside the leaf mix: it goes above it there)
            inner_overflow = "t => t.parentElement.scrollWidth - t.parentElement.clientWidth"
            assert page.locator("#ranking").evaluate(inner_overflow) <= 0
            page.set_viewport_size({"width": 1000, "height": 800})
            assert page.locator("#ranking").evaluate(inner_overflow) <= 0
            page.set_viewport_size(DESKTOP)
            kpi_saved = page.locator("#kpi-saved-l").inner_text()
            kpi_co2 = page.locator("#kpi-saved-co2").inner_text()
            worst_links = page.locator("#worst-minutes .worst-link").evaluate_all(
                "links => links.map(a => a.getAttribute('href'))"
            )
            mix = page.evaluate(
                "() => { const el = document.getElementById('leaf-mix');"
                " return [el.data.map(t => t.name), el.layout.xaxis.title.text, el.layout.yaxis.title.text,"
                " el.data[0].marker.color]; }"
            )
            b.shoot(shots, "fleet")
            # figure JSON is data in a <script type=application/json> block: nothing in it may end the block
            blocks = re.findall(
                r'<script type="application/json" id="([^"]+)">(.*?)</script>', page.content(), re.DOTALL
            )

            driver_id = overview["drivers"][0]["driver_id"]
            b.open(f"/drivers/{driver_id}")
            profile = b.api(f"/api/v1/drivers/{driver_id}/profile")
            days = b.api(f"/api/v1/fleet/overview?driver_id={driver_id}")["days"]
            driver_green = page.locator("#kpi-green-share").inner_text()
            driver_trips = page.locator("#driver-trips .trip-card").evaluate_all(
                "items => items.map(li => Number(li.dataset.tripId))"
            )
            calendar_days = page.locator("#calendar td[data-day]").evaluate_all(
                "tds => tds.map(td => td.dataset.day)"
            )
            effects = page.locator("#effects").inner_text()
            gaps_axes = page.evaluate(
                "() => { const l = document.getElementById('acc-gaps').layout;"
                " return [l.yaxis.title.text, l.yaxis2.title.text, l.xaxis2.title.text]; }"
            )
            b.shoot(shots, "driver")

            b.open("/trips")
            trip_list = b.api("/api/v1/trips?limit=25")
            listed = page.locator("#trips tbody tr").evaluate_all(
                "rows => rows.map(r => Number(r.dataset.tripId))"
            )
            b.shoot(shots, "trips")

            trip_id = worst["items"][0]["trip_id"]
            minute = worst["items"][0]["minute_index"]
            b.open(f"/trips/{trip_id}")
            minutes = b.api(f"/api/v1/trips/{trip_id}/minutes")["items"]
            trajectory = b.api(f"/api/v1/trips/{trip_id}/trajectory")
            strip = page.locator("#minute-strip .minute-cell").evaluate_all(
                "cells => cells.map(a => [Number(a.dataset.minute), a.className])"
            )
            hidden_before = page.locator(f"#minute-{minute}").is_visible()
            page.locator(f'.minute-cell[data-minute="{minute}"]').click()
            page.wait_for_function(f"() => location.hash === '#minute-{minute}'")
            detail = page.locator(f"#minute-{minute}")
            shown = detail.is_visible()
            reasons = cells(page, f"#minute-{minute} .reasons li")
            observed_text = detail.locator('[data-field="observed_l"]').inner_text()
            signals = figure_spec(page, "trip-signals")
            shapes = page.evaluate(
                "() => (document.getElementById('trip-signals').layout.shapes || []).map(s => [s.x0, s.x1])"
            )
            track = figure_spec(page, "gps-track")
            b.shoot(shots, "trip")

            b.open(f"/trips/{fleet.real_trip_id}#minute-1")
            real_detail_visible = page.locator("#minute-1").is_visible()
            real_fuel_source = page.locator("#fuel-source").inner_text()
            real_track = page.locator("#gps-track").count()

            b.open("/eco-library", figures=False)
            library = b.api("/api/v1/eco-library")
            rows = page.locator("#library tbody tr").evaluate_all(
                "rows => rows.map(r => Number(r.dataset.entryId))"
            )
            first = rows[0]
            b.shoot(shots, "eco-library")
            page.locator(f'#library tr[data-entry-id="{first}"] button').click()
            page.wait_for_load_state()
            retired_text = page.locator(f'#library tr[data-entry-id="{first}"]').inner_text()
            retired = [e for e in b.api("/api/v1/eco-library?retired=true")["items"]]
            page.locator(f'#library tr[data-entry-id="{first}"] button').click()
            page.wait_for_load_state()
            restored = b.api("/api/v1/eco-library?retired=true")["items"]

            b.open("/vehicles", figures=False)
            vehicle_cards = {
                int(card.get_attribute("data-vehicle-id")): (
                    card.locator('[data-field="fuel-type"]').inner_text(),
                    card.locator('[data-field="l-per-100km"]').inner_text(),
                    card.locator('[data-field="quality"]').inner_text(),
                )
                for card in page.locator("#vehicles .vehicle-card").all()
            }
            qualities = {v: b.api(f"/api/v1/vehicles/{v}/quality") for v in fleet.vehicle_ids}
            b.shoot(shots, "vehicles")
            overflow = page.evaluate(NO_SIDEWAYS_SCROLL)
        finally:
            b.close()
    b.assert_clean()

    # the fleet: the overview's ranking, totals and days, and the worst minutes (two per trip at most)
    assert ranking == [
        (d["name"], pct(d["green_share"]), fixed(d["l_per_100km"], 2), fixed(d["saved_l_per_100km"], 2))
        for d in overview["drivers"]
    ]
    assert len(ranking) == len(ROSTER)
    assert kpi_saved == f"{overview['totals']['saved_l']:.1f} l"
    assert kpi_co2 == f"{overview['totals']['saved_co2_kg']:.1f} kg"
    assert worst_links == [f"/trips/{m['trip_id']}#minute-{m['minute_index']}" for m in worst["items"]]
    assert 0 < len(worst_links) <= 10
    assert [name for name, _ in blocks] == ["leaf-mix-data"] and json.loads(blocks[0][1])["data"]
    assert mix == [["● green", "▲ yellow", "■ red", "○ unscored"], "Day [UTC]", "Minutes [min]", "#2e7d32"]

    # a driver: the profile's totals, trips, effects in words; the calendar has the overview's days
    assert driver_green == pct(profile["totals"]["green_share"])
    assert driver_trips == [t["trip_id"] for t in profile["trips"]]
    assert calendar_days == [d["day"] for d in days]
    for term in profile["effects"]["terms"]:
        assert term["meaning"][1:] in effects
    assert gaps_axes == ["Time gap [s]", "Stand-still gap [m]", "Trip start [UTC]"]

    # the trip list is the API's, in its order
    assert listed == [t["id"] for t in trip_list["items"]]

    # a trip: one cell per minute with its leaf; a click shows the minute's numbers and reasons
    assert [(i, c.split()[-1]) for i, c in strip] == [
        (m["minute_index"], f"leaf-{m['leaf']}") for m in minutes
    ]
    assert hidden_before is False and shown is True
    api_minute = next(m for m in minutes if m["minute_index"] == minute)
    assert observed_text == f"{api_minute['observed_l']:.4f} l"
    assert reasons and [r.rsplit(" ", 2)[0] for r in reasons] == [
        r["message"] for r in api_minute["explanation"]["reasons"]
    ]
    assert [t.get("name") for t in signals["data"][:3]] == ["driver", "eco-driver", "car ahead"]
    speed = [np.nan if v is None else v * 3.6 for v in trajectory["observed"]["speed_mps"]]
    # km/h with 2 decimals (app/frontend/figures.py, _TRIP_DECIMALS) on the trajectory's clock (x0 + i·dx)
    assert signals["data"][0]["y"] == pytest.approx(speed, abs=0.005 + 1e-9, nan_ok=True)
    eco_speed = [np.nan if v is None else v * 3.6 for v in trajectory["eco"]["speed_mps"]]
    assert signals["data"][1]["y"] == pytest.approx(eco_speed, abs=0.005 + 1e-9, nan_ok=True)
    clock = signals["data"][0]["x0"] + signals["data"][0]["dx"] * np.arange(len(speed))
    assert clock == pytest.approx(np.asarray(trajectory["t_s"]) / 60.0, abs=1e-9)
    layout = signals["layout"]
    titled = [layout[k]["title"]["text"] for k in sorted(layout) if re.fullmatch(r"yaxis\d*", k)]
    assert titled[:2] == ["Speed [km/h]", "Gap ahead [m]"]
    assert all(re.search(r"\[.+\]", t) for t in titled)
    assert layout[f"xaxis{len(titled)}"]["title"]["text"] == "Trip time [min]"
    start, end = api_minute["t_start_s"] / 60, api_minute["explanation"]["t_end_s"] / 60
    assert shapes == [[pytest.approx(start), pytest.approx(end)]]  # the selected minute, on the plots
    symbols = {t.get("name"): (t["marker"]["symbol"], t["marker"]["color"]) for t in track["data"][1:]}
    assert symbols.get("▲ yellow", ("triangle-up", "#b58900")) == ("triangle-up", "#b58900")
    assert symbols.get("● green", ("circle", "#2e7d32")) == ("circle", "#2e7d32")
    assert {"start", "end"} <= set(symbols)

    # the real Car Scanner drive: its fuel source in words, no GPS, a minute opened from the address
    assert real_detail_visible is True and real_fuel_source.startswith("the car's fuel-rate signal")
    assert real_track == 0

    # the eco library: the API's entries; retire and restore through the page's forms
    assert rows == [e["id"] for e in library["items"]][: len(rows)] and rows
    assert "retired" in retired_text.lower() and [e["id"] for e in retired] == [first]
    assert restored == []

    # vehicles: fuel type, consumption and data quality as the API gives them
    by_vehicle = {v["vehicle_id"]: v for v in overview["vehicles"]}
    for vid in fleet.vehicle_ids:
        fuel, consumption, quality = vehicle_cards[vid]
        assert fuel.startswith(by_vehicle[vid]["fuel_type"])
        assert consumption == f"{by_vehicle[vid]['l_per_100km']:.2f} l/100 km"
        graded = {g: n for g, n in qualities[vid]["grades"].items() if n}
        for grade, n in graded.items():
            assert f"{grade} {n} trip" in quality
    assert overflow == 0


def test_the_fleet_ranking_exports_as_xlsx_from_the_page(fleet, live_server, tmp_path):
    from openpyxl import load_workbook
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = Browser(p, live_server, DESKTOP)
        try:
            b.sign_in(MANAGER)
            vehicle = fleet.vehicle_ids[1]
            b.open(f"/fleet?vehicle_id={vehicle}")
            overview = b.api(f"/api/v1/fleet/overview?vehicle_id={vehicle}")
            with b.page.expect_download() as info:
                b.page.get_by_role("link", name="drivers XLSX").click()
            download = info.value
            path = tmp_path / download.suggested_filename
            download.save_as(path)
        finally:
            b.close()
    b.assert_clean()
    book = load_workbook(path, read_only=True)  # read-only keeps the file open until close()
    header, *rows = [list(r) for r in book.active.iter_rows(values_only=True)]
    book.close()
    assert download.suggested_filename == "ecoleaf-drivers.xlsx"
    assert header[:4] == ["rank", "driver_id", "driver", "trips"]
    assert [(r[0], r[1], r[2]) for r in rows] == [
        (d["rank"], d["driver_id"], d["name"]) for d in overview["drivers"]
    ]
    share = header.index("green_share [-]")
    assert [r[share] for r in rows] == pytest.approx([d["green_share"] for d in overview["drivers"]])
    assert {d["driver_id"] for d in overview["drivers"]} < set(
        fleet.driver_ids
    )  # only the petrol car's drivers


def test_an_upload_from_the_page_is_read_and_scored(fleet, live_server, tmp_path):
    from playwright.sync_api import sync_playwright

    from app.services.demo import _synthetic_trace

    good = _csv(_synthetic_trace("rural", 77, 0.5, profile="diesel_mpv", duration_s=180.0))
    bad = b"t_s,speed_mps\n0,10\n1,-4\n2,11\n"  # a negative speed: refused, with its line
    with sync_playwright() as p:
        b = Browser(p, live_server, DESKTOP)
        try:
            b.sign_in(MANAGER)
            b.open("/uploads", figures=False)
            page = b.page
            page.select_option("#u-vehicle", str(fleet.vehicle_ids[0]))
            page.select_option("#u-driver", str(fleet.driver_ids[2]))
            drop = page.evaluate_handle(
                """(text) => { const dt = new DataTransfer();
                dt.items.add(new File([text], "dropped-rural.csv", {type: "text/csv"})); return dt; }""",
                good.decode(),
            )
            page.dispatch_event("#dropzone", "drop", {"dataTransfer": drop})
            scored = page.locator('.upload-result[data-filename="dropped-rural.csv"][data-status="scored"]')
            scored.wait_for(timeout=120_000)
            # uploads.js marks the result scored, then fetches the summary and appends the leaves to the verdict
            scored.locator(".upload-verdict", has_text="Leaves:").wait_for(timeout=30_000)
            verdict = scored.locator(".upload-verdict").inner_text()
            steps = scored.locator(".upload-steps li.is-done").all_inner_texts()
            trip_href = scored.locator(".upload-verdict a").get_attribute("href")
            trip_id = int(trip_href.rsplit("/", 1)[1])
            summary = b.api(f"/api/v1/trips/{trip_id}/summary")
            trip = b.api(f"/api/v1/trips/{trip_id}")
            page.set_input_files(
                "#u-file", files=[{"name": "bad.csv", "mimeType": "text/csv", "buffer": bad}]
            )
            refused = page.locator('.upload-result[data-filename="bad.csv"][data-status="refused"]')
            refused.wait_for(timeout=30_000)
            refused_text = refused.inner_text()
            csrf = page.locator('meta[name="csrf-token"]').get_attribute("content")
            problem = page.evaluate(
                """async ([csrf, text, vehicle]) => { const body = new FormData();
                body.append("file", new File([text], "bad.csv")); body.append("vehicle_id", vehicle);
                const r = await fetch("/api/v1/trips", {method: "POST", body, headers: {"X-CSRF-Token": csrf}});
                return [r.status, await r.json()]; }""",
                [csrf, bad.decode(), str(fleet.vehicle_ids[0])],
            )
            b.shoot(_shots(tmp_path), "uploads")
        finally:
            b.close()
    b.assert_clean()
    assert steps == ["read", "queued", "processing", "scored"]
    assert trip["status"] == "scored" and trip["driver_id"] == fleet.driver_ids[2]
    assert trip["filename"] == "dropped-rural.csv"
    assert (
        f"Leaves: {summary['green']} green, {summary['yellow']} yellow, {summary['red']} red, "
        f"{summary['unscored']} unscored." in verdict
    )
    status, body = problem
    assert status == 422
    assert f"Refused (422, {body['code']}): {body['detail']}" in refused_text
    assert f"Where: {body['location']}" in refused_text


def test_a_driver_sees_only_their_own_pages(fleet, live_server, tmp_path):
    from playwright.sync_api import sync_playwright

    own, other = fleet.driver_ids[0], fleet.driver_ids[1]
    shots = _shots(tmp_path)
    with sync_playwright() as p:
        b = Browser(p, live_server, PHONE)
        try:
            b.sign_in(DRIVER_USER)
            page = b.page
            landed = page.url
            b.open(f"/drivers/{own}")
            nav = cells(page, ".site-nav a")
            overflow = page.evaluate(NO_SIDEWAYS_SCROLL)
            calendar_width = page.locator("#calendar").evaluate("t => t.getBoundingClientRect().right")
            b.shoot(shots, "driver-phone")
            other_page = b.open(f"/drivers/{other}", figures=False)
            other_text = page.locator("main").inner_text()
            others_trip = b.api("/api/v1/trips?limit=500")["items"]
            other_trip = page.goto(f"{live_server}/trips/{fleet.trips_by_driver[other][0]}")
            fleet_page = page.goto(f"{live_server}/fleet")
            fleet_url = page.url
            api_other = page.evaluate(FETCH_JSON, f"/api/v1/drivers/{other}/profile")
            own_trip = b.open(f"/trips/{fleet.trips_by_driver[own][0]}")
            own_overflow = page.evaluate(NO_SIDEWAYS_SCROLL)
        finally:
            b.close()
    b.assert_clean()
    assert landed == f"{live_server}/drivers/{own}"
    assert nav == ["My driving", "My trips"]
    assert overflow == 0 and own_overflow == 0 and calendar_width <= PHONE["width"]
    assert other_page.status == 404 and "404" in other_text
    assert api_other[0] == 404  # the same rule as the API
    assert {t["driver_id"] for t in others_trip} == {own}
    assert other_trip.status == 404
    assert fleet_page.status == 200 and fleet_url == f"{live_server}/drivers/{own}"
    assert own_trip.status == 200
