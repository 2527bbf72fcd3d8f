"""The PEMS validation pages and the data-quality parts of the trip and vehicles pages, through the real app (no
browser): the numbers on the pages are the API's, a refused alignment is shown with its reason, a driver cannot
open a validation, a viewer reads it, a manager gets the upload form, and the grade comes with its reasons.

Test data: trips uploaded as a vehicle would (synthetic urban drives, app/engine/synth/traffic.py) and PEMS
exports made from their *stored* traces with app/engine/synth/pems.py: a known clock offset (37 s), exhaust
delay (2 s) and fuel bias (the PEMS sees 3 % more fuel). The export of one trip uploaded for another is the
wrong trip: its alignment is refused.
"""

from __future__ import annotations

import io
import json
import re
from dataclasses import dataclass, field
from html.parser import HTMLParser

import numpy as np
import pandas as pd
import pytest

from app.engine.synth.pems import make_pems_record
from app.engine.synth.traffic import make_trip
from tests.signin import BROWSER_ACCEPT, give_password, sign_in

HTML = {"Accept": BROWSER_ACCEPT}
LAG_S, DELAY_S, BIAS = 37.0, 2.0, 0.03


# --- a small DOM: the pages' elements by id, their text ----------------------------------------------------
VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "wbr"}


@dataclass
class Node:
    tag: str
    attrs: dict[str, str]
    children: list = field(default_factory=list)

    def text(self) -> str:
        parts = [c if isinstance(c, str) else c.text() for c in self.children]
        return re.sub(r"\s+", " ", "".join(parts)).strip()

    def walk(self):
        yield self
        for c in self.children:
            if isinstance(c, Node):
                yield from c.walk()

    def find(self, tag: str | None = None, **attrs) -> list[Node]:
        """Descendants (and self) of ``tag`` with these attribute values (``data_field`` is ``data-field``)."""
        return [
            n
            for n in self.walk()
            if (tag is None or n.tag == tag)
            and all(n.attrs.get(k.replace("_", "-")) == v for k, v in attrs.items())
        ]

    def one(self, element_id: str) -> Node:
        found = self.find(id=element_id)
        assert len(found) == 1, (element_id, len(found))
        return found[0]


class _Builder(HTMLParser):
    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.root = Node("#root", {})
        self.stack = [self.root]

    def handle_starttag(self, tag, attrs):
        node = Node(tag, {k: v or "" for k, v in attrs})
        self.stack[-1].children.append(node)
        if tag not in VOID:
            self.stack.append(node)

    def handle_endtag(self, tag):
        for i in range(len(self.stack) - 1, 0, -1):
            if self.stack[i].tag == tag:
                del self.stack[i:]
                return

    def handle_data(self, data):
        self.stack[-1].children.append(data)


def dom(html: str) -> Node:
    builder = _Builder()
    builder.feed(html)
    return builder.root


def figure(page: Node, element_id: str) -> dict:
    return json.loads(page.one(f"{element_id}-data").text())


# --- the formats of the pages (app/frontend/dashboard.py) -------------------------------------------------
def num(x, digits: int) -> str:
    return "–" if x is None else f"{x:,.{digits}f}"


def pct(x, digits: int = 0) -> str:
    return "–" if x is None else f"{100 * x:.{digits}f} %"


def signed_pct(x) -> str:
    return f"{100 * x:+.2f} %"


# --- the fleet ------------------------------------------------------------------------------------------------
def _trip_csv(seed: int, duration_s: float, drop: tuple[str, ...] = ()) -> bytes:
    trace, _ = make_trip("urban", duration_s, rng=np.random.default_rng(seed))
    buffer = io.StringIO()
    trace.drop(columns=list(drop)).to_csv(buffer, index_label="t_s", float_format="%.6g")
    return buffer.getvalue().encode()


def _pems_csv(record: pd.DataFrame) -> bytes:
    """A PEMS export as such tools write it: names on line 1, units on line 2, ';'-separated."""
    lines = ["Time;GPS speed;CO2;CO", "s;km/h;g/s;mg/s"]
    lines += [
        f"{t:.1f};{r.gps_speed_mps * 3.6:.4f};{r.co2_gps:.6f};{r.co_gps * 1000:.5f}"
        for t, r in record.iterrows()
    ]
    return ("\n".join(lines) + "\n").encode()


@dataclass(frozen=True)
class Data:
    good: list[int]  # validation ids of two trips of the diesel van
    refused: int  # a wrong trip's export
    trips: list[int]  # the validated trips
    refused_trip: int


def _upload(client, tenant, data: bytes, who: str = "vehicle") -> int:
    r = client.post("/api/v1/trips", files={"file": ("trip.csv", data)}, headers=tenant.auth(who))
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _post_pems(client, tenant, trip_id: int, data: bytes, who: str = "manager"):
    return client.post(
        f"/api/v1/trips/{trip_id}/pems", files={"file": ("pems.csv", data)}, headers=tenant.auth(who)
    )


@pytest.fixture
def validations(client, tenant, settings, session_factory) -> Data:
    trips = [_upload(client, tenant, _trip_csv(seed, 900.0)) for seed in (3, 11, 5)]
    traces = [pd.read_parquet(settings.trace_dir / f"{t}.parquet") for t in trips]
    exports = [
        _pems_csv(
            make_pems_record(trace, lag_s=LAG_S, delay_s=DELAY_S, bias=BIAS, rng=np.random.default_rng(k))
        )
        for k, trace in enumerate(traces)
    ]
    good = []
    for trip, export in zip(trips[:2], exports[:2], strict=True):
        r = _post_pems(client, tenant, trip, export)
        assert r.status_code == 201, r.text
        good.append(r.json()["id"])
    wrong = _post_pems(client, tenant, trips[2], exports[0])  # trip 1's export for trip 3
    assert wrong.status_code == 201 and wrong.json()["refused"], wrong.text
    for who in ("manager", "viewer", "driver"):
        give_password(session_factory, f"{who}@alpha-fleet.test")
    return Data(good, wrong.json()["id"], trips[:2], trips[2])


def _as(client, who: str):
    assert sign_in(client, f"{who}@alpha-fleet.test").status_code == 303
    return client


def _api(client, path: str) -> dict:
    r = client.get(path, headers={"Accept": "application/json"})
    assert r.status_code == 200, r.text
    return r.json()


# --- tests ----------------------------------------------------------------------------------------------------
def test_a_validation_page_shows_the_apis_numbers_and_figures(client, tenant, validations):
    _as(client, "viewer")
    vid = validations.good[0]
    api = _api(client, f"/api/v1/pems/{vid}")
    r = client.get(f"/pems/{vid}", headers=HTML)
    assert r.status_code == 200, r.text[:400]
    assert "<script>" not in r.text  # no inline script
    page = dom(r.text)

    # the truth is recovered (the API's figures), and the page shows those very figures
    assert abs(api["lag_s"] - LAG_S) <= 1.0 and abs(api["pems_l"] / api["obd_l"] - (1 + BIAS)) < 0.01
    assert page.one("v-lag").text() == f"{num(api['lag_s'], 2)} s"
    assert page.one("v-correlation").text() == num(api["correlation"], 3)
    assert page.one("v-fuel-lag").text() == f"{num(api['fuel_lag_s'], 2)} s"
    assert page.one("v-fuel-correlation").text() == num(api["fuel_correlation"], 3)
    assert page.one("v-obd-l").text() == f"{num(api['obd_l'], 3)} l"
    assert page.one("v-pems-l").text() == f"{num(api['pems_l'], 3)} l"
    assert page.one("v-fc-diff").text() == pct(api["fc_diff"], 2)
    assert signed_pct(api["bias"]) in page.one("v-bias").text()
    assert signed_pct(api["bias"]).startswith("-")  # the PEMS sees more fuel: the OBD reads low
    fuel = page.one("v-fuel").text()
    assert fuel.startswith(api["fuel_type"]) and f"{api['fuel_density_g_per_l']:.1f} g/l" in fuel
    assert page.one("v-verdict").text() == f"For this trip, {api['verdict']['message']}."
    assert page.one("v-status").text() == "● compared"

    # the slot table: one row per slot length, the API's counts and quantiles
    rows = page.one("v-slots").find(tag="tr")[1:]
    assert [row.attrs["data-slot-s"] for row in rows] == [f"{s['slot_s']:g}" for s in api["slots"]]
    for row, s in zip(rows, api["slots"], strict=True):
        cell = {c.attrs.get("data-col"): c.text() for c in row.children if isinstance(c, Node)}
        assert cell["n"] == str(s["n"])
        assert cell["median-err"] == pct(s["median_err"], 2)
        assert cell["p90-err"] == pct(s["p90_err"], 2)
        assert cell["below-8"] == pct(s["share_below"]["0.08"], 0)

    # fig. 12 per 3-min slot: the API's slot litres; fig. 13: one ECMF per slot length from the API's errors
    three = next(s for s in api["slots"] if s["slot_s"] == api["rpm_slot_s"])
    litres = figure(page, "pems-litres")
    assert [t["name"] for t in litres["data"]] == [
        "OBD fuel",
        "PEMS fuel (carbon balance)",
        "FC_diff (eq. 36)",
    ]
    assert litres["data"][0]["y"] == pytest.approx(three["obd_l"], rel=1e-12)
    assert litres["data"][1]["y"] == pytest.approx(three["pems_l"], rel=1e-12)
    assert litres["data"][2]["y"] == pytest.approx([100 * e for e in three["errors"]], rel=1e-12)
    ecmf = figure(page, "pems-ecmf")
    assert len(ecmf["data"]) == len(api["slots"])
    for trace, s in zip(ecmf["data"], api["slots"], strict=True):
        x = _values(trace["x"])
        y = _values(trace["y"])
        assert x[1:] == pytest.approx(sorted(100 * e for e in s["errors"]), rel=1e-12)
        assert y[-1] == pytest.approx(100.0) and np.all(np.diff(y) >= 0)  # a cumulative mass function
        # its median is the API's: the first error where the ECMF reaches 50 %
        assert x[int(np.argmax(np.asarray(y) >= 50.0 - 1e-9))] == pytest.approx(100 * s["median_err"])
    rpm = figure(page, "pems-rpm")
    assert [t["name"] for t in rpm["data"]] == ["error 0–4 %", "error 4–8 %", "error 8–12 %", "error ≥ 12 %"]
    for k, trace in enumerate(rpm["data"]):
        want = [None if b["pmf"][k] is None else 100 * b["pmf"][k] for b in api["rpm_bands"]]
        assert [None if v is None else pytest.approx(v) for v in trace["y"]] == want
    for fig in (litres, ecmf, rpm):  # every axis says its unit
        titles = [v["title"]["text"] for k, v in fig["layout"].items() if re.fullmatch(r"[xy]axis\d*", k)]
        assert titles and all(re.search(r"\[.+\]", t) for t in titles), titles


def _values(v):
    """A plotly array: a list, or a typed array {dtype, bdata}."""
    if isinstance(v, dict):
        import base64

        return list(np.frombuffer(base64.b64decode(v["bdata"]), dtype=v["dtype"]))
    return list(v)


def test_the_vehicle_page_pools_the_apis_verdict(client, tenant, validations):
    _as(client, "viewer")
    api = _api(client, f"/api/v1/vehicles/{tenant.vehicle_id}/pems")
    r = client.get(f"/vehicles/{tenant.vehicle_id}/validation", headers=HTML)
    assert r.status_code == 200, r.text[:400]
    page = dom(r.text)
    assert page.one("pooled-obd-l").text() == f"{num(api['obd_l'], 3)} l"
    assert page.one("pooled-pems-l").text() == f"{num(api['pems_l'], 3)} l"
    assert page.one("pooled-fc-diff").text() == pct(api["fc_diff"], 2)
    verdict = api["verdict"]
    assert verdict["n_trips"] == 2
    assert page.one("vehicle-verdict").text() == f"Over 2 trips, {verdict['message']}."
    rows = page.one("vehicle-slots").find(tag="tr")[1:]
    assert [row.attrs["data-slot-s"] for row in rows] == list(verdict["quantiles"])
    for row in rows:
        key = row.attrs["data-slot-s"]
        cell = {c.attrs.get("data-col"): c.text() for c in row.children if isinstance(c, Node)}
        assert cell["n"] == str(verdict["n_slots"][key])
        assert cell["quantile"] == pct(verdict["quantiles"][key], 2)

    trips = page.one("pooled-trips").find(tag="tr")[1:]
    assert [int(t.attrs["data-trip-id"]) for t in trips] == [t["trip_id"] for t in api["trips"]]
    assert sorted(t["trip_id"] for t in api["trips"]) == sorted(validations.trips)
    for row, t in zip(trips, api["trips"], strict=True):
        cell = {c.attrs.get("data-col"): c.text() for c in row.children if isinstance(c, Node)}
        assert int(row.attrs["data-validation-id"]) == t["validation_id"]
        assert cell["obd-l"] == num(t["obd_l"], 3) and cell["pems-l"] == num(t["pems_l"], 3)
        assert cell["fc-diff"] == pct(t["fc_diff"], 2) and cell["bias"] == signed_pct(t["bias"])
        assert f'href="/pems/{t["validation_id"]}"' in r.text

    litres = figure(page, "pems-litres")  # fig. 12: one pair of bars per trip
    assert litres["data"][0]["x"] == [f"trip {t['trip_id']}" for t in api["trips"]]
    assert litres["data"][0]["y"] == pytest.approx([t["obd_l"] for t in api["trips"]], rel=1e-12)
    assert litres["data"][1]["y"] == pytest.approx([t["pems_l"] for t in api["trips"]], rel=1e-12)
    ecmf = figure(page, "pems-ecmf")  # fig. 13 pooled: as many slots per length as the verdict pooled
    assert [t["name"] for t in ecmf["data"]] == [
        f"{_slot(float(k))} (n = {n})" for k, n in verdict["n_slots"].items() if n
    ]
    rpm = figure(page, "pems-rpm")  # fig. 14 pooled: the band counts of both trips
    ones = [_api(client, f"/api/v1/pems/{v}") for v in validations.good]
    n_by_band = [sum(o["rpm_bands"][k]["n"] for o in ones) for k in range(len(ones[0]["rpm_bands"]))]
    assert [int(x.rsplit("n = ", 1)[1]) for x in rpm["data"][0]["x"]] == n_by_band
    assert sum(n_by_band) == verdict["n_slots"]["180"]


def _slot(slot_s: float) -> str:
    return f"{slot_s:g} s" if slot_s < 60 else f"{slot_s / 60:g} min"


def test_a_refused_alignment_is_shown_with_its_reason(client, tenant, validations):
    _as(client, "manager")
    api = _api(client, f"/api/v1/pems/{validations.refused}")
    assert "probably not of this trip" in api["refused"] or "edge" in api["refused"]
    r = client.get(f"/pems/{validations.refused}", headers=HTML)
    page = dom(r.text)
    assert r.status_code == 200
    assert page.one("v-status").text() == "■ refused"
    assert page.one("v-refused").text() == api["refused"]
    assert page.one("v-correlation").text() == num(api["correlation"], 3)
    assert 'data-figure="' not in r.text  # nothing compared, nothing plotted
    # the vehicle page lists it apart, with its reason, outside the verdict
    vehicle = dom(client.get(f"/vehicles/{tenant.vehicle_id}/validation", headers=HTML).text)
    [item] = vehicle.one("refused-trips").find(tag="li")
    assert int(item.attrs["data-trip-id"]) == validations.refused_trip
    assert api["refused"] in item.text()
    # and the trip page links it, refused
    trip = dom(client.get(f"/trips/{validations.refused_trip}", headers=HTML).text)
    [link] = trip.one("trip-validations").find(tag="li")
    assert int(link.attrs["data-validation-id"]) == validations.refused
    assert "■ refused" in link.text() and api["refused"] in link.text()


def test_roles_drivers_cannot_open_viewers_read_managers_upload(client, tenant, other_tenant, validations):
    vid, trip = validations.good[0], validations.trips[0]
    _as(client, "driver")
    assert client.get(f"/pems/{vid}", headers=HTML).status_code == 403
    assert client.get(f"/vehicles/{tenant.vehicle_id}/validation", headers=HTML).status_code == 403
    client.post("/logout", data={"csrf_token": _csrf(client)}, headers=HTML)

    _as(client, "viewer")
    assert client.get(f"/pems/{vid}", headers=HTML).status_code == 200
    viewer_trip = client.get(f"/trips/{trip}", headers=HTML).text
    assert (
        f'href="/pems/{vid}"' in viewer_trip
        and f'href="/vehicles/{tenant.vehicle_id}/validation"' in viewer_trip
    )
    assert (
        'id="pems-form"' not in viewer_trip and "pems-upload.js" not in viewer_trip
    )  # viewers do not upload
    vehicles = client.get("/vehicles", headers=HTML).text
    assert f'href="/vehicles/{tenant.vehicle_id}/validation"' in vehicles
    # another fleet's vehicle or validation: 404, as in the API
    assert client.get(f"/vehicles/{other_tenant.vehicle_id}/validation", headers=HTML).status_code == 404
    assert client.get("/pems/999999", headers=HTML).status_code == 404
    client.post("/logout", data={"csrf_token": _csrf(client)}, headers=HTML)

    _as(client, "manager")
    page = dom(client.get(f"/trips/{trip}", headers=HTML).text)
    form = page.one("pems-form")
    assert form.attrs["action"] == f"/api/v1/trips/{trip}/pems"
    assert form.attrs["enctype"] == "multipart/form-data"
    fuels = [o.attrs["value"] for o in page.one("pems-fuel").find(tag="option")]
    assert "diesel" in fuels and "petrol" in fuels
    assert [o.attrs["value"] for o in page.one("pems-fuel").find(tag="option") if "selected" in o.attrs] == [
        "diesel"
    ]  # the van's profile is a diesel
    # the form's script posts with the session's CSRF header, as the API requires for a cookie upload
    refused = client.post(f"/api/v1/trips/{trip}/pems", files={"file": ("p.csv", b"x")}, headers=HTML)
    assert refused.status_code == 403 and refused.json()["code"] == "csrf-failed"


def _csrf(client) -> str:
    found = re.search(r'<meta name="csrf-token" content="([^"]+)">', client.get("/login", headers=HTML).text)
    return found.group(1)


def test_the_trip_page_gives_the_grade_with_its_reasons(client, tenant, settings, session_factory):
    from app.jobs import load_handlers
    from app.jobs.runner import queued_job_ids, run_job

    trip = _upload(client, tenant, _trip_csv(7, 300.0, drop=("rpm",)))  # no RPM: at best grade B
    load_handlers()
    for job_id in queued_job_ids(session_factory):
        assert run_job(session_factory, job_id, settings) == "done"
    give_password(session_factory, "viewer@alpha-fleet.test")
    _as(client, "viewer")
    api = _api(client, f"/api/v1/trips/{trip}")
    quality = api["quality"]
    assert api["quality_grade"] in ("B", "C", "D") and quality["reasons"]
    page = dom(client.get(f"/trips/{trip}", headers=HTML).text)
    summary = page.one("quality-summary").text()
    assert summary.startswith(api["quality_grade"]) and f"Grade {api['quality_grade']}:" in summary
    assert [li.text() for li in page.one("quality-reasons").find(tag="li")] == quality["reasons"]
    assert any("rpm" in r.lower() or "RPM" in r for r in quality["reasons"])
    details = page.one("quality-signals")
    assert details.tag == "details" and "open" not in details.attrs  # collapsed
    rows = {r.attrs["data-signal"]: r for r in details.find(tag="tr") if "data-signal" in r.attrs}
    assert set(rows) == set(quality["signals"]) and "rpm" not in rows
    for name, figures in quality["signals"].items():
        [coverage] = [c for c in rows[name].children if isinstance(c, Node) and c.attrs.get("data-col")]
        assert coverage.text() == pct(figures["coverage"], 1)
    assert "speed_mps [m/s]" in rows["speed_mps"].text()
    # a fuel rate's min, max and resolution in l/h (in l/s a car's largest fuel rate reads 0.00)
    fuel = quality["signals"]["fuel_rate_lps"]
    assert "fuel_rate_lps [l/h]" in rows["fuel_rate_lps"].text() and fuel["max"] < 0.01
    assert (
        num(fuel["max"] * 3600.0, 2) in rows["fuel_rate_lps"].text()
        and num(fuel["max"] * 3600.0, 2) != "0.00"
    )

    # the vehicles page: the share of trips per grade, from the API's counts
    summary = _api(client, f"/api/v1/vehicles/{tenant.vehicle_id}/quality")
    vehicles = dom(client.get("/vehicles", headers=HTML).text)
    [card] = [c for c in vehicles.find(tag="li") if c.attrs.get("data-vehicle-id") == str(tenant.vehicle_id)]
    [cell] = card.find(data_field="quality")
    for grade, n in summary["grades"].items():
        if n:
            assert f"{grade} {n} trip{'' if n == 1 else 's'} ({pct(n / summary['trips'])})" in cell.text()
    assert summary["trips"] == 1
