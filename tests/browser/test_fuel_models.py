"""The fuel-model page in real Chromium: a manager finds no fitted model (the thesis default in use), fits a
version through the page's form (the server's job thread runs it while the page reloads itself), reads its
report — the tables hold the API's numbers, the four diagnostics figures are drawn with units on their axes —
and activates it with re-scoring. Nothing is requested from anywhere but the server; no CSP violation, no script
error. ``ECOLEAF_SCREENSHOT_DIR=docs/img`` writes docs/img/fuel-models.png (1280×800 wide, the full page)."""

from __future__ import annotations

import pytest

from app.config import Settings
from app.frontend.routes_fuel_models import sig
from tests.browser.conftest import needs_chromium
from tests.browser.test_dashboard import DESKTOP, FIGURES_READY, MANAGER, Browser, _shots
from tests.signin import give_password

# the page is the same on both databases (tests/frontend/test_fuel_models_page.py runs on both): one browser run,
# on the embedded default, keeps the CI run inside its 30 minutes (a fit through the page takes 1.5-2 min)
pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    needs_chromium,
    pytest.mark.parametrize("migrated_url", ["sqlite"], indirect=True),
]

FIGURES = ("residual-histogram", "residuals-fitted", "ecmf-err-inst", "ecmf-err-aggr")
READ_FIGURE = """(id) => { const el = document.getElementById(id);
  return [el.classList.contains('is-drawn'), el.querySelectorAll('svg.main-svg').length, el.data.length,
          el.layout.xaxis.title.text, el.layout.yaxis.title.text]; }"""
NUMBER_CELLS = """(table) => Array.from(document.querySelectorAll('#' + table + ' td[data-col]')).map(td =>
  [td.closest('tr').dataset.term || td.closest('tr').dataset.metric || td.closest('tr').dataset.driverId || null,
   td.closest('tbody').dataset.label || null, td.dataset.col, JSON.parse(td.dataset.value), td.innerText.trim()])"""


@pytest.fixture
def settings(settings: Settings) -> Settings:
    """One job thread: the live server runs the fit the page asks for, and the re-scoring after activation."""
    return settings.model_copy(update={"workers": 1})


@pytest.fixture
def fit_fleet(tenant, session_factory, settings, tmp_path):
    """Eight drivers with known fuel random effects (thesis Table 5's SDs), one 4-minute rural trip each, on
    the tenant's van; the score jobs are left queued (a fit reads the stored traces)."""
    from app.blobstore import BlobStore
    from app.services.trips import Storage
    from tests.services.fleet_trips import synthetic_trips, upload_fleet

    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    (tmp_path / "trips").mkdir()
    data = synthetic_trips(tmp_path / "trips", 8, duration_s=240.0, seed=21)
    fleet = upload_fleet(session_factory, storage, tenant, data, prefix="fm")
    give_password(session_factory, MANAGER)
    return fleet


def _close(value, expected) -> bool:
    if expected is None or value is None:
        return value is expected
    return value == pytest.approx(expected, rel=1e-12)


def test_a_manager_fits_reads_and_activates_a_fuel_model(fit_fleet, live_server, tmp_path):
    from playwright.sync_api import sync_playwright

    shots = _shots(tmp_path)
    with sync_playwright() as p:
        b = Browser(p, live_server, DESKTOP)
        try:
            b.sign_in(MANAGER)
            page = b.page
            b.open("/fuel-models")
            no_model = page.locator("#no-model").inner_text()
            default_beta = [
                float(v)
                for v in page.locator("#default-fixed td[data-col=estimate]").evaluate_all(
                    "tds => tds.map(td => td.dataset.value)"
                )
            ]
            page.locator('#fit-form input[name="seed"]').fill("4")
            page.locator("#fit-form").get_by_role("button", name="Fit a new version").click()
            page.wait_for_url(f"{live_server}/fuel-models/*")
            version_id = int(page.url.rsplit("/", 1)[1])
            pending = page.locator("#fit-state").inner_text(timeout=10_000)
            # the page reloads itself (a <meta> refresh) until the server's job thread has fitted the version
            page.wait_for_selector("#fixed-effects", timeout=240_000)
            b.collect()
            page.wait_for_function(FIGURES_READY, timeout=30_000)
            detail = b.api(f"/api/v1/fuel-models/{version_id}")
            fixed = page.evaluate(NUMBER_CELLS, "fixed-effects")
            lrt = page.evaluate(NUMBER_CELLS, "lrt")
            validation = page.evaluate(NUMBER_CELLS, "validation")
            drawn = {f: page.evaluate(READ_FIGURE, f) for f in FIGURES}
            kpi_rmse = page.locator("#kpi-control-rmse").inner_text()

            page.locator(f'#versions tr[data-version-id="{version_id}"] button').click()
            page.wait_for_load_state()
            activated = page.locator("#activated").inner_text()
            # the words are shown once: said.js takes ?activated= out of the address, so a reload is silent
            activated_url, activated_after_reload = b.said_once("activated", "#activated")
            listed = b.api("/api/v1/fuel-models")
            b.open("/fuel-models")
            heading = page.locator("h1").inner_text()
            index_fixed = page.evaluate(NUMBER_CELLS, "fixed-effects")
            b.shoot(shots, "fuel-models")
        finally:
            b.close()
    b.assert_clean()

    assert "No fitted fuel model is active for this fleet yet." in no_model
    assert default_beta == [6.80, 0.77, 12.95, 0.23]  # thesis Table 5
    assert "The fit is queued" in pending or "The fit is running" in pending
    assert detail["status"] == "done" and detail["request"]["seed"] == 4
    report = detail["report"]
    assert report["data"]["n_drivers"] == 8

    # every number of the tables is the API's (data-value) and its rounding shows (text)
    rows = {r["term"]: r for r in report["fit"]["fixed_effects"]}
    assert {term for term, *_ in fixed} == set(rows) == {"(Intercept)", "v2", "acc", "GasPedal"}
    for term, _, col, value, text in fixed:
        assert _close(value, rows[term][col]), (term, col)
        assert text != "" and (text == "–") == (value is None)
    tests = {t["label"]: t for t in report["lrt"]}
    for _, label, col, value, _ in lrt:
        if col in ("l_ratio", "df_diff", "p_value"):
            assert _close(value, tests[label][col]), (label, col)
    assert {label for _, label, *_ in lrt} == set(tests)
    for i, (metric, _, col, value, _) in enumerate(validation):
        group = ("calibration", "control")[i % 2]
        assert _close(value, report["validation"][group][metric]), (group, metric)
    assert kpi_rmse == f"{sig(report['validation']['control']['rmse'], 3)} mg/injection"

    # the four diagnostics are drawn by plotly, each axis titled with its unit
    for element, (is_drawn, svgs, traces, x_title, y_title) in drawn.items():
        assert is_drawn and svgs >= 1 and traces >= 1, element
        assert x_title.endswith("]") and "[" in x_title and y_title.endswith("]"), (element, x_title, y_title)
    assert drawn["ecmf-err-inst"][2] == drawn["ecmf-err-aggr"][2] == 2  # calibration and control

    # activated with re-scoring: the API agrees, the fleet page shows this version's report
    assert f"Version {detail['version']} is now the active fuel model" in activated
    assert "queued for re-scoring" in activated
    assert activated_url == f"{live_server}/fuel-models/{version_id}" and activated_after_reload == 0
    active = [v for v in listed["items"] if v["active"]]
    assert [v["id"] for v in active] == [version_id]
    assert heading.startswith(f"Fuel model version {detail['version']}") and "active" in heading.lower()
    assert index_fixed == fixed
