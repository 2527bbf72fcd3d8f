"""The fuel-model page through the real app (no browser): its tables hold the numbers of ``GET
/api/v1/fuel-models/{id}`` (every number cell carries the API's value beside its rounded text), its figures the
report's stored diagnostics; without a fitted model it says so and shows the thesis default scoring uses; managers
fit and activate through forms that need the session's CSRF token; viewers read only; drivers get 403."""

from __future__ import annotations

import base64
import json
import re
from html.parser import HTMLParser

import numpy as np
import pytest

from app.blobstore import BlobStore
from app.engine import fuel_models as engine_fuel_models
from app.frontend.routes_fuel_models import p_value, share, sig
from app.jobs import run_job
from app.models import FuelModelVersion, Job
from app.services.trips import Storage
from tests.services.fleet_trips import T0, synthetic_trips, upload_fleet
from tests.signin import BROWSER_ACCEPT, give_password, session_csrf, sign_in

HTML = {"Accept": BROWSER_ACCEPT}
API = "/api/v1/fuel-models"


class Cells(HTMLParser):
    """Every ``td``/``th`` with ``data-col``: its table's id, its row's key (data-term, data-metric,
    data-driver-id), its tbody's data-label, the JSON of its data-value and its text."""

    def __init__(self, html: str) -> None:
        super().__init__()
        self.cells: list[dict] = []
        self._table = self._row = self._body = None
        self._open: dict | None = None
        self.feed(html)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self._table = a.get("id")
        elif tag == "tbody":
            self._body = a.get("data-label")
        elif tag == "tr":
            self._row = a.get("data-term") or a.get("data-metric") or a.get("data-driver-id")
        elif tag in ("td", "th") and "data-col" in a:
            self._open = {
                "table": self._table,
                "row": self._row,
                "test": self._body,
                "col": a["data-col"],
                "value": json.loads(a["data-value"]),
                "text": "",
            }

    def handle_data(self, data):
        if self._open is not None:
            self._open["text"] += data

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._open is not None:
            self._open["text"] = self._open["text"].strip()
            self.cells.append(self._open)
            self._open = None

    def of(self, table: str) -> dict[tuple, dict]:
        return {(c["test"], c["row"], c["col"]): c for c in self.cells if c["table"] == table}


def _decoded(value):
    """plotly's JSON with its typed arrays (``{"dtype", "bdata"}``, base64) as lists."""
    if isinstance(value, dict):
        if set(value) >= {"dtype", "bdata"}:
            return np.frombuffer(base64.b64decode(value["bdata"]), dtype=value["dtype"]).tolist()
        return {k: _decoded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_decoded(v) for v in value]
    return value


def _figure(html: str, element_id: str) -> dict:
    """The figure the page embeds for ``element_id`` (its JSON data block), decoded."""
    found = re.search(
        rf'<script type="application/json" id="{element_id}-data">(.*?)</script>', html, re.DOTALL
    )
    assert found, element_id
    return _decoded(json.loads(found.group(1)))


@pytest.fixture(scope="module")
def trips_csv(tmp_path_factory) -> list[bytes]:
    return synthetic_trips(tmp_path_factory.mktemp("fleet"), 6, seed=13)


@pytest.fixture
def fleet(session_factory, settings, tenant, trips_csv):
    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    out = upload_fleet(session_factory, storage, tenant, trips_csv)
    for who in ("manager", "viewer", "driver"):
        give_password(session_factory, f"{who}@alpha-fleet.test")
    return out


def _fit(client, session_factory, settings, tenant, body: dict) -> int:
    r = client.post(API, json=body, headers=tenant.auth("manager"))
    assert r.status_code == 202, r.text
    assert run_job(session_factory, r.json()["job_id"], settings) == "done"
    return r.json()["id"]


def _sign_in(client, who: str) -> str:
    assert sign_in(client, f"{who}@alpha-fleet.test").status_code == 303
    return session_csrf(client)


def test_without_a_fitted_model_the_page_says_so_and_shows_the_thesis_default(client, tenant, fleet):
    csrf = _sign_in(client, "manager")
    r = client.get("/fuel-models", headers=HTML)
    assert r.status_code == 200, r.text[:500]
    page = r.text
    assert "No fitted fuel model is active for this fleet yet." in page
    assert "thesis model (42), Tables 5 and 8" in page
    default = engine_fuel_models.thesis_default_model()
    cells = Cells(page)
    fixed = cells.of("default-fixed")
    assert [fixed[(None, t, "estimate")]["value"] for t in default.fixed_terms] == list(default.beta)
    assert fixed[(None, "v2", "estimate")]["text"] == "0.7700"
    random = cells.of("default-random")
    sds = [random[(None, t, "sd")]["value"] for t in default.random_terms]
    assert sds == pytest.approx([1.46**0.5, 88.50**0.5, 0.004**0.5], rel=1e-12)
    assert random[(None, "sigma", "sd")]["value"] == pytest.approx(3.505)
    assert client.get(API, headers=HTML).json()["total"] == 0  # the API has no version either
    # the fit form is there, with this session's CSRF token; nothing to activate
    assert 'action="/fuel-models"' in page
    form = page[page.index('id="fit-form"') :]
    assert f'name="csrf_token" value="{csrf}"' in form[: form.index("</form>")]
    assert "/activate" not in page
    select = form[form.index('id="fit-trips"') : form.index("</select>")]
    trips_offered = re.findall(r'<option value="(\d+)"', select)
    assert sorted(int(t) for t in trips_offered) == sorted(fleet.trip_ids)


def test_the_report_is_the_apis_json_and_activation_goes_through_the_form(
    client, session_factory, settings, tenant, fleet
):
    version_id = _fit(client, session_factory, settings, tenant, {"seed": 2})
    csrf = _sign_in(client, "manager")
    before = client.get(f"/fuel-models/{version_id}", headers=HTML).text
    assert f'action="/fuel-models/{version_id}/activate"' in before
    assert "Not the active version" not in before  # nothing is active: the default is
    refused = client.post(f"/fuel-models/{version_id}/activate", data={"rescore": "1"}, headers=HTML)
    assert refused.status_code == 403 and refused.json()["code"] == "csrf-failed"
    done = client.post(
        f"/fuel-models/{version_id}/activate",
        data={"csrf_token": csrf, "rescore": "1"},
        headers=HTML,
        follow_redirects=False,
    )
    assert done.status_code == 303
    with session_factory() as session:
        rescoring = session.query(Job).filter(Job.kind == "score_trip").count()
        assert session.get(FuelModelVersion, version_id).active
    assert (
        done.headers["location"] == f"/fuel-models/{version_id}?activated={rescoring - len(fleet.trip_ids)}"
    )

    detail = client.get(f"{API}/{version_id}", headers=HTML).json()
    report = detail["report"]
    assert detail["active"] is True
    r = client.get("/fuel-models", headers=HTML)
    assert r.status_code == 200
    page = r.text
    i = page.find("No fitted fuel model")
    assert i < 0, page[i - 300 : i + 300]
    cells = Cells(page)
    fit = report["fit"]

    fixed = cells.of("fixed-effects")
    assert len(fixed) == 8 * len(fit["fixed_effects"])
    for row in fit["fixed_effects"]:
        for col in ("estimate", "se", "df", "t", "p", "ci_low", "ci_high", "standardized_beta"):
            cell = fixed[(None, row["term"], col)]
            expected = row[col]
            assert cell["value"] == (None if expected is None else pytest.approx(expected, rel=1e-12)), col
        assert fixed[(None, row["term"], "estimate")]["text"] == sig(row["estimate"])
        assert fixed[(None, row["term"], "p")]["text"] == p_value(row["p"])

    random = cells.of("random-effects")
    for row in fit["random_effects"]:
        assert random[(None, row["term"], "sd")]["value"] == pytest.approx(row["sd"], rel=1e-12)
        assert random[(None, row["term"], "ci")]["value"] == pytest.approx(
            [row["ci_low"], row["ci_high"]], rel=1e-12
        )
        assert random[(None, row["term"], "variance")]["value"] == pytest.approx(row["variance"], rel=1e-12)

    criteria = cells.of("fit-criteria")
    assert criteria[(None, "sigma", "estimate")]["value"] == pytest.approx(
        fit["sigma"]["estimate"], rel=1e-12
    )
    assert criteria[(None, "sigma", "ci")]["value"] == pytest.approx(
        [fit["sigma"]["ci_low"], fit["sigma"]["ci_high"]], rel=1e-12
    )
    for key in ("loglik", "aic", "bic", "df"):
        assert criteria[(None, key, "estimate")]["value"] == pytest.approx(fit[key], rel=1e-12), key
    assert criteria[(None, "aic", "estimate")]["text"] == f"{fit['aic']:,.2f}"
    assert criteria[(None, "delta", "estimate")]["value"] is None and fit["delta"] is None  # model 42
    assert criteria[(None, "icc", "estimate")]["value"] == pytest.approx(report["icc"]["icc"], rel=1e-12)

    lrt = cells.of("lrt")
    assert {k[0] for k in lrt} == {t["label"] for t in report["lrt"]}
    assert "model 43 vs model 42" in {k[0] for k in lrt}
    for test in report["lrt"]:
        for col in ("l_ratio", "df_diff", "p_value"):
            assert lrt[(test["label"], None, col)]["value"] == pytest.approx(test[col], rel=1e-12), col
    by_test = [c for c in cells.cells if c["table"] == "lrt" and c["col"] == "aic"]
    expected = [side["aic"] for t in report["lrt"] for side in (t["small"], t["big"])]
    assert [c["value"] for c in by_test] == pytest.approx(expected, rel=1e-12)

    validation = [c for c in cells.cells if c["table"] == "validation"]
    metrics = {(c["row"], i % 2): c for i, c in enumerate(validation)}
    for i, group in enumerate(("calibration", "control")):
        g = report["validation"][group]
        for key in (
            "n_drivers",
            "n_rows",
            "rmse",
            "mape",
            "rmse_aggr",
            "mape_aggr",
            "share_err_aggr_below_8pct",
        ):
            assert metrics[(key, i)]["value"] == pytest.approx(g[key], rel=1e-12), (group, key)
        assert metrics[("mape", i)]["text"] == share(g["mape"])
    err_aggr = cells.of("err-aggr")
    listed = report["validation"]["calibration"]["err_aggr"] + report["validation"]["control"]["err_aggr"]
    assert {int(k[1]): c["value"] for k, c in err_aggr.items()} == {
        r["driver_id"]: pytest.approx(r["err_aggr"], rel=1e-12) for r in listed
    }
    assert len(listed) == 6

    # the figures are the stored diagnostics, axes with units
    d = report["diagnostics"]
    hist = _figure(page, "residual-histogram")
    assert hist["data"][0]["y"] == d["residual_histogram"]["counts"]
    assert hist["layout"]["xaxis"]["title"]["text"] == "Marginal residual y − Xβ̂ [mg/injection]"
    scatter = _figure(page, "residuals-fitted")
    assert scatter["data"][0]["x"] == pytest.approx(d["residuals_vs_fitted"]["fitted"], rel=1e-12)
    assert scatter["data"][0]["y"] == pytest.approx(d["residuals_vs_fitted"]["residual"], rel=1e-12)
    for element, key in (("ecmf-err-inst", "err_inst"), ("ecmf-err-aggr", "err_aggr")):
        spec = _figure(page, element)
        assert [t["name"].split(" (")[0] for t in spec["data"]] == ["calibration drivers", "control drivers"]
        assert [t["line"]["dash"] for t in spec["data"]] == ["solid", "dash"]  # never colour alone
        for trace, group in zip(spec["data"], ("calibration", "control"), strict=True):
            assert trace["x"][1:] == pytest.approx([100 * x for x in d["ecmf"][key][group]["x"]], rel=1e-12)
            assert trace["y"][1:] == pytest.approx([100 * p for p in d["ecmf"][key][group]["p"]], rel=1e-12)
    for spec in (hist, scatter, _figure(page, "ecmf-err-inst"), _figure(page, "ecmf-err-aggr")):
        for axis in ("xaxis", "yaxis"):
            assert re.search(r"\[.+\]$", spec["layout"][axis]["title"]["text"]), spec["layout"][axis]
    assert "<script>" not in page  # no inline script


def test_the_fit_form_starts_a_job_and_bad_input_stores_nothing(
    client, session_factory, settings, tenant, other_tenant, fleet
):
    csrf = _sign_in(client, "manager")
    refused = client.post("/fuel-models", data={"from": "2026-03-02"}, headers=HTML)
    assert refused.status_code == 403 and refused.json()["code"] == "csrf-failed"
    # trips 0..4 by their start dates: "to" is a calendar day, included
    r = client.post(
        "/fuel-models",
        data={
            "csrf_token": csrf,
            "choose": "range",
            "from": T0.date().isoformat(),
            "to": T0.replace(day=T0.day + 4).date().isoformat(),
            "model": "42",
            "method": "REML",
            "calibration_share": "0.5",
            "seed": "3",
        },
        headers=HTML,
        follow_redirects=False,
    )
    assert r.status_code == 303, r.text[:500]
    version_id = int(r.headers["location"].rsplit("/", 1)[1])
    detail = client.get(f"{API}/{version_id}", headers=HTML).json()
    assert detail["status"] == "queued" and detail["request"]["trip_ids"] == list(fleet.trip_ids[:5])
    assert detail["request"]["seed"] == 3 and detail["request"]["to"] == "2026-03-07T00:00:00+00:00"
    pending = client.get(r.headers["location"], headers=HTML).text
    assert '<meta http-equiv="refresh" content="5">' in pending and "The fit is queued" in pending
    assert f'action="/fuel-models/{version_id}/activate"' not in pending  # not fitted: nothing to activate
    assert run_job(session_factory, detail["job_id"], settings) == "done"
    fitted = client.get(r.headers["location"], headers=HTML).text
    assert "http-equiv" not in fitted and f'action="/fuel-models/{version_id}/activate"' in fitted
    assert 'id="fixed-effects"' in fitted

    chosen = client.post(
        "/fuel-models",
        data={"csrf_token": csrf, "choose": "trips", "trip_ids": [str(t) for t in fleet.trip_ids[1:]]},
        headers=HTML,
        follow_redirects=False,
    )
    assert chosen.status_code == 303
    chosen_id = int(chosen.headers["location"].rsplit("/", 1)[1])
    assert client.get(f"{API}/{chosen_id}", headers=HTML).json()["request"]["trip_ids"] == list(
        fleet.trip_ids[1:]
    )

    total = client.get(API, headers=HTML).json()["total"]
    for data, status, words in (
        ({"from": "2026-03-05", "to": "2026-03-01"}, 422, "The end date is before the start date"),
        ({"from": "March"}, 422, "&#39;March&#39; is not a date (YYYY-MM-DD): the from field."),
        ({"from": "2030-01-01"}, 400, "No trip of the fleet matches"),
        ({"choose": "trips"}, 422, "Choose at least one trip"),
        ({"choose": "trips", "trip_ids": ["999999"]}, 404, "Trip 999999 not found."),
        ({"calibration_share": "1.5"}, 422, "calibration_share must be between 0 and 1"),
    ):
        bad = client.post("/fuel-models", data={"csrf_token": csrf, **data}, headers=HTML)
        assert bad.status_code == status, (data, bad.text[:300])
        assert "The fit was not started: " + words in bad.text, data
        assert 'id="fit-form"' in bad.text  # the form again, with what was typed
    assert client.get(API, headers=HTML).json()["total"] == total  # nothing half-stored


def test_viewers_read_without_forms_drivers_get_403_other_fleets_404(
    client, session_factory, settings, tenant, other_tenant, fleet
):
    version_id = _fit(client, session_factory, settings, tenant, {"seed": 1})
    other_id = _fit_other(session_factory, other_tenant)
    csrf = _sign_in(client, "viewer")
    page = client.get(f"/fuel-models/{version_id}", headers=HTML)
    assert page.status_code == 200 and 'id="fixed-effects"' in page.text
    assert "<form" not in page.text.replace('<form class="logout-form"', "")  # only the shell's sign-out
    assert client.post(f"/fuel-models/{version_id}/activate", data={"csrf_token": csrf}).status_code == 403
    assert client.post("/fuel-models", data={"csrf_token": csrf}).status_code == 403
    assert client.get(f"/fuel-models/{other_id}", headers=HTML).status_code == 404
    assert client.get(f"{API}/{other_id}", headers=HTML).status_code == 404  # as the API
    client.post("/logout", data={"csrf_token": csrf})

    _sign_in(client, "driver")
    for path in ("/fuel-models", f"/fuel-models/{version_id}"):
        r = client.get(path, headers=HTML)
        assert r.status_code == 403 and 'data-code="forbidden"' in r.text, path
        assert "Fuel models" not in re.search(r'<nav class="site-nav".*?</nav>', r.text, re.DOTALL).group(0)
    assert client.get(API, headers=HTML).status_code == 403  # the API's answer too
    signed_out = client.__class__(client.app)
    r = signed_out.get("/fuel-models", headers=HTML, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/login?next=%2Ffuel-models"


def _fit_other(session_factory, other_tenant) -> int:
    """A version of the other fleet (its built-in row): an id this fleet's people must not see."""
    from app.db import unit_of_work
    from app.services.fuel_models import builtin_fuel_model

    with unit_of_work(session_factory) as session:
        return builtin_fuel_model(session, other_tenant.fleet_id).id
