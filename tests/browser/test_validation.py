"""The PEMS validation pages in real Chromium: the thesis's figures (12–14) are drawn with their units, the
numbers are the API's, a refused alignment shows its reason, a PEMS export uploaded from the trip page's form
(multipart, with the session's CSRF header) opens its validation, and the trip page tells the data-quality grade
with its reasons; nothing comes from another host and the CSP is never violated.

The vehicle's trips are synthetic urban drives (app/engine/synth/traffic.py) uploaded and scored through the
services; their PEMS exports are made from the stored traces with app/engine/synth/pems.py (clock offset 37 s,
exhaust delay 2 s, the PEMS sees 3 % more fuel, 12 % noise per sample). ``ECOLEAF_SCREENSHOT_DIR=docs/img`` writes
docs/img/validation.png (the vehicle's validation page at 1280×800).
"""

from __future__ import annotations

import functools
import io
from datetime import UTC, datetime, timedelta

import numpy as np
import pandas as pd
import pytest

from app.engine.synth.pems import make_pems_record
from app.engine.synth.traffic import make_trip
from tests.browser.conftest import needs_chromium
from tests.browser.test_dashboard import DESKTOP, MANAGER, Browser, _shots, figure_spec
from tests.signin import give_password

pytestmark = [pytest.mark.browser, pytest.mark.slow, needs_chromium]

LAG_S, DELAY_S, BIAS = 37.0, 2.0, 0.03
FUEL_NOISE = 0.12  # the analysers' relative noise per 1-s sample: short slots err more (fig. 13)
SEEDS = (3, 11, 5, 8)  # three validated trips, the fourth gets a wrong trip's export (refused)
TRIP_S = 1200.0
AXES = """(id) => { const l = document.getElementById(id).layout;
  return Object.keys(l).filter(k => /^[xy]axis\\d*$/.test(k)).map(k => l[k].title.text); }"""
DRAWN = """(id) => { const el = document.getElementById(id);
  return [el.classList.contains('is-drawn'), el.querySelectorAll('.main-svg').length,
          el.data.map(t => t.name)]; }"""


def _csv(trace: pd.DataFrame) -> bytes:
    buffer = io.StringIO()
    trace.to_csv(buffer, index_label="t_s", float_format="%.6g")
    return buffer.getvalue().encode()


@functools.cache
def _urban_csv(seed: int) -> bytes:
    """A seeded urban trip's CSV bytes, made once for the run (the 2 tests x 2 databases upload the same)."""
    trace, _ = make_trip("urban", TRIP_S, rng=np.random.default_rng(seed))
    return _csv(trace)


def _pems_csv(record: pd.DataFrame) -> bytes:
    lines = ["Time;GPS speed;CO2;CO", "s;km/h;g/s;mg/s"]
    lines += [
        f"{t:.1f};{r.gps_speed_mps * 3.6:.4f};{r.co2_gps:.6f};{r.co_gps * 1000:.5f}"
        for t, r in record.iterrows()
    ]
    return ("\n".join(lines) + "\n").encode()


@pytest.fixture
def van(tenant, session_factory, settings) -> dict:
    """The diesel van's trips, scored; three validated, one refused; one more trip's export kept for the form."""
    from app.blobstore import BlobStore
    from app.db import unit_of_work
    from app.jobs import load_handlers
    from app.jobs.runner import queued_job_ids, run_job
    from app.models import Driver, Trip, Vehicle
    from app.services import pems, trips

    storage = trips.Storage(BlobStore(settings.blob_dir), settings.trace_dir)
    start = datetime(2026, 11, 30, 8, 0, tzinfo=UTC)
    with unit_of_work(session_factory) as session:
        vehicle = session.get(Vehicle, tenant.vehicle_id)
        vehicle.name = "Multipla 1.9 JTD"
        driver = session.get(Driver, tenant.driver_id)
        ids = []
        for k, seed in enumerate(SEEDS + (21,)):
            result = trips.accept_upload(
                session,
                storage,
                vehicle=vehicle,
                data=_urban_csv(seed),
                filename=f"urban-{k + 1}.csv",
                driver=driver,
                started_at=start + timedelta(days=k, hours=k % 3),
            )
            session.flush()
            ids.append(result.trip.id)
    load_handlers()
    for job_id in queued_job_ids(session_factory):
        assert run_job(session_factory, job_id, settings) == "done"
    exports = [
        _pems_csv(
            make_pems_record(
                pd.read_parquet(settings.trace_dir / f"{t}.parquet"),
                lag_s=LAG_S,
                delay_s=DELAY_S,
                bias=BIAS,
                fuel_noise=FUEL_NOISE,
                rng=np.random.default_rng(k),
            )
        )
        for k, t in enumerate(ids)
    ]
    with unit_of_work(session_factory) as session:
        validated = []
        for trip_id, export in zip(ids[:3], exports[:3], strict=True):
            trip = session.get(Trip, trip_id)
            up = pems.accept_pems(session, storage, trip=trip, data=export, filename=f"pems-{trip_id}.csv")
            assert up.validation.results["refused"] is None
            validated.append(up.validation.id)
        wrong = pems.accept_pems(
            session, storage, trip=session.get(Trip, ids[3]), data=exports[0], filename="pems-wrong.csv"
        )
        assert wrong.validation.results["refused"]
        refused = wrong.validation.id
    give_password(session_factory, MANAGER)
    return {
        "trips": ids,
        "validated": validated,
        "refused": refused,
        "form_trip": ids[4],
        "form_export": exports[4],
    }


def _num(x: float, digits: int) -> str:
    return f"{x:,.{digits}f}"


def _pct(x: float, digits: int) -> str:
    return f"{100 * x:.{digits}f} %"


def test_the_validation_pages_draw_the_thesis_figures_with_the_apis_numbers(
    van, tenant, live_server, tmp_path
):
    from playwright.sync_api import sync_playwright

    shots = _shots(tmp_path)
    with sync_playwright() as p:
        b = Browser(p, live_server, DESKTOP)
        try:
            b.sign_in(MANAGER)
            page = b.page
            b.open(f"/vehicles/{tenant.vehicle_id}/validation")
            pooled = b.api(f"/api/v1/vehicles/{tenant.vehicle_id}/pems")
            drawn = {i: page.evaluate(DRAWN, i) for i in ("pems-litres", "pems-ecmf", "pems-rpm")}
            axes = {i: page.evaluate(AXES, i) for i in ("pems-litres", "pems-ecmf", "pems-rpm")}
            bars = page.evaluate(
                "() => document.getElementById('pems-litres').data.map(t => Array.from(t.y))"
            )
            verdict_text = page.locator("#vehicle-verdict").inner_text()
            fc_diff = page.locator("#pooled-fc-diff").inner_text()
            rows = page.locator("#pooled-trips tbody tr").evaluate_all(
                "rows => rows.map(r => [Number(r.dataset.tripId),"
                " r.querySelector('[data-col=obd-l]').textContent, r.querySelector('[data-col=pems-l]').textContent])"
            )
            refused_text = page.locator("#refused-trips").inner_text()
            b.shoot(shots, "validation")

            one = van["validated"][0]
            b.open(f"/pems/{one}")
            api = b.api(f"/api/v1/pems/{one}")
            one_lag = page.locator("#v-lag").inner_text()
            one_corr = page.locator("#v-correlation").inner_text()
            one_ecmf = [(t["name"], list(t["x"])) for t in figure_spec(page, "pems-ecmf")["data"]]
            one_ecmf_drawn = page.evaluate(DRAWN, "pems-ecmf")
            one_drawn = page.evaluate(DRAWN, "pems-rpm")

            b.open(f"/pems/{van['refused']}", figures=False)
            refused_api = b.api(f"/api/v1/pems/{van['refused']}")
            refused_reason = page.locator("#v-refused").inner_text()
            refused_figures = page.locator("[data-figure]").count()
        finally:
            b.close()
    b.assert_clean()

    # the vehicle: three figures drawn by plotly, each axis with its unit
    for element_id, (is_drawn, svgs, _) in drawn.items():
        assert is_drawn and svgs >= 1, element_id
    for element_id, titles in axes.items():
        assert titles and all("[" in t and "]" in t for t in titles), (element_id, titles)
    assert drawn["pems-litres"][2] == ["OBD fuel", "PEMS fuel (carbon balance)", "FC_diff (eq. 36)"]
    assert drawn["pems-rpm"][2] == ["error 0–4 %", "error 4–8 %", "error 8–12 %", "error ≥ 12 %"]
    # fig. 12's bars are the API's litres per trip; the table and the key figures too
    assert [t["trip_id"] for t in pooled["trips"]] == van["trips"][:3]
    assert bars[0] == pytest.approx([t["obd_l"] for t in pooled["trips"]], rel=1e-12)
    assert bars[1] == pytest.approx([t["pems_l"] for t in pooled["trips"]], rel=1e-12)
    assert bars[2] == pytest.approx([100 * t["fc_diff"] for t in pooled["trips"]], rel=1e-12)
    assert rows == [[t["trip_id"], _num(t["obd_l"], 3), _num(t["pems_l"], 3)] for t in pooled["trips"]]
    assert fc_diff == _pct(pooled["fc_diff"], 2)
    assert pooled["verdict"]["message"] in verdict_text and pooled["verdict"]["n_trips"] == 3
    # the known bias is recovered over the pooled trips: OBD reads about 3 % under the PEMS
    assert pooled["pems_l"] / pooled["obd_l"] - 1 == pytest.approx(BIAS, abs=0.01)
    assert [r["trip_id"] for r in pooled["refused"]] == [van["trips"][3]]
    assert pooled["refused"][0]["refused"] in refused_text

    # one validation: the API's lag and correlation, one ECMF per slot length of the API's errors
    assert abs(api["lag_s"] - LAG_S) <= 1.0
    assert one_lag == f"{_num(api['lag_s'], 2)} s" and one_corr == _num(api["correlation"], 3)
    assert [name for name, _ in one_ecmf] == [
        f"{s['slot_s']:g} s (n = {s['n']})"
        if s["slot_s"] < 60
        else f"{s['slot_s'] / 60:g} min (n = {s['n']})"
        for s in api["slots"]
    ]
    for (_, x), s in zip(one_ecmf, api["slots"], strict=True):
        assert x[1:] == pytest.approx(sorted(100 * e for e in s["errors"]), rel=1e-12)
    assert one_drawn[0] is True and one_ecmf_drawn[0] is True
    assert one_ecmf_drawn[2] == [name for name, _ in one_ecmf]  # what plotly drew is what the server sent

    # refused: its reason, no figure
    assert refused_reason == refused_api["refused"] and refused_figures == 0


def test_a_pems_export_uploaded_on_the_trip_page_opens_its_validation(van, live_server, tmp_path):
    from playwright.sync_api import sync_playwright

    trip_id = van["form_trip"]
    with sync_playwright() as p:
        b = Browser(p, live_server, DESKTOP)
        try:
            b.sign_in(MANAGER)
            page = b.page
            b.open(f"/trips/{trip_id}")
            grade = page.locator("#quality-summary").inner_text()
            reasons = (
                page.locator("#quality-reasons li").all_inner_texts()
                if page.locator("#quality-reasons").count()
                else []
            )
            signals_open = page.locator("#quality-signals").evaluate("d => d.open")
            trip = b.api(f"/api/v1/trips/{trip_id}")
            page.set_input_files(
                "#pems-file",
                files=[{"name": "pems-form.csv", "mimeType": "text/csv", "buffer": van["form_export"]}],
            )
            with page.expect_navigation(url=f"{live_server}/pems/*", timeout=60_000):
                page.get_by_role("button", name="Validate").click()
            page.wait_for_function("() => document.documentElement.dataset.figuresReady === 'true'")
            validation_id = int(page.url.rsplit("/", 1)[1])
            api = b.api(f"/api/v1/pems/{validation_id}")
            shown = [page.locator(s).inner_text() for s in ("#v-obd-l", "#v-pems-l", "#v-fc-diff")]
            b.collect()
            b.open(f"/trips/{trip_id}")
            listed = page.locator("#trip-validations li").evaluate_all(
                "items => items.map(li => Number(li.dataset.validationId))"
            )
            # a bad file: the problem+json detail in the page, no navigation
            page.set_input_files(
                "#pems-file", files=[{"name": "bad.csv", "mimeType": "text/csv", "buffer": b"t;v\n1;2\n"}]
            )
            page.get_by_role("button", name="Validate").click()
            page.locator("#pems-result.is-refused").wait_for(timeout=30_000)
            refusal = page.locator("#pems-result").inner_text()
            still = page.url
        finally:
            b.close()
    b.assert_clean()
    assert api["trip_id"] == trip_id and api["refused"] is None and api["pems"]["filename"] == "pems-form.csv"
    assert abs(api["lag_s"] - LAG_S) <= 1.0
    assert shown == [f"{_num(api['obd_l'], 3)} l", f"{_num(api['pems_l'], 3)} l", _pct(api["fc_diff"], 2)]
    assert listed == [validation_id]
    assert refusal.startswith("■ Refused (422") and still == f"{live_server}/trips/{trip_id}"
    # the grade with its meaning and the API's reasons; per-signal figures collapsed
    assert grade.startswith(trip["quality_grade"]) and f"Grade {trip['quality_grade']}:" in grade
    assert reasons == trip["quality"]["reasons"]
    assert signals_open is False
