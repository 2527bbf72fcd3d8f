"""Read API for the dashboard: trip summaries, the fleet overview and driver profiles.

Trips scored through the real pipeline are checked against independent sums over their stored minute rows (and
the SQL path of the overview against the per-trip Python path of the summary); hand-built trips with known minutes
check the ranking, shares, day mix, ISO weeks, ACC statistics and the effects in words against hand-computed
values.
"""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
import pytest

from app.db import unit_of_work
from app.engine import lmm
from app.engine.fuel_models import LinearFuelModel
from app.engine.lmm.stats import stat_columns
from app.engine.synth.traffic import make_trip, write_canonical_csv
from app.models import AccCalibration, DriverEffects, DriverStats, Trip
from app.services import fuel_models as fuel_model_service
from app.services import reports, tenancy
from app.services.reports import CO2_KG_PER_L
from tests.api.report_helpers import M, add_trip, minute_rows, upload, upload_and_score

DIESEL, PETROL = CO2_KG_PER_L["diesel"], CO2_KG_PER_L["petrol"]
A_REASON, B_REASON = "accelerated harder than needed", "kept a short gap and braked often"


@pytest.fixture(scope="module")
def highway_csv(tmp_path_factory) -> bytes:
    trace, _ = make_trip("highway", 600.0, rng=np.random.default_rng(3))
    return write_canonical_csv(trace, tmp_path_factory.mktemp("hw") / "hw.csv").read_bytes()


@pytest.fixture(scope="module")
def rural_csv(tmp_path_factory) -> bytes:
    trace, _ = make_trip("rural", 300.0, profile="petrol_compact", rng=np.random.default_rng(5))
    return write_canonical_csv(trace, tmp_path_factory.mktemp("ru") / "ru.csv").read_bytes()


def _expected(rows, factor: float) -> dict:
    """The summary recomputed independently from stored minute rows."""
    scored = [r for r in rows if r.leaf != "unscored"]
    fuel = sum(r.observed_l for r in scored)
    eco = sum(r.eco_l for r in scored)
    km = sum(r.explanation["distance_m"] for r in scored) / 1000.0
    saved = sum(max(r.observed_l - r.eco_l, 0.0) for r in scored)
    reasons: dict[str, list] = {}
    for r in scored:
        for reason in r.explanation["reasons"]:
            acc = reasons.setdefault(reason["message"], [0.0, 0])
            acc[0] += reason["litres"]
            acc[1] += 1
    return {
        "counts": {
            leaf: sum(r.leaf == leaf for r in rows) for leaf in ("green", "yellow", "red", "unscored")
        },
        "fuel_l": fuel,
        "eco_l": eco,
        "distance_km": km,
        "l_per_100km": 100.0 * fuel / km,
        "co2_kg": factor * fuel,
        "saved_l": saved,
        "saved_l_per_100km": 100.0 * saved / km,
        "saved_co2_kg": factor * saved,
        "reasons": reasons,
    }


def _assert_summary(body: dict, want: dict) -> None:
    for leaf, n in want["counts"].items():
        assert body[leaf] == n, leaf
    scored = sum(want["counts"][leaf] for leaf in ("green", "yellow", "red"))
    assert body["green_share"] == pytest.approx(want["counts"]["green"] / scored, rel=1e-12)
    for key in ("fuel_l", "eco_l", "distance_km", "l_per_100km", "co2_kg", "saved_l", "saved_l_per_100km"):
        assert body[key] == pytest.approx(want[key], rel=1e-12), key
    assert body["ratio"] == pytest.approx(want["fuel_l"] / want["eco_l"], rel=1e-12)
    got = {r["message"]: (r["litres"], r["minutes"]) for r in body["reasons"]}
    assert set(got) == set(want["reasons"])
    for message, (litres, n) in want["reasons"].items():
        assert got[message][0] == pytest.approx(litres, rel=1e-12, abs=1e-15) and got[message][1] == n
    litres = [r["litres"] for r in body["reasons"]]
    assert litres == sorted(litres, reverse=True)


def test_trip_summary_equals_sums_over_the_stored_minutes(
    client, session_factory, settings, tenant, other_tenant, highway_csv, rural_csv
) -> None:
    diesel_trip = upload_and_score(
        client, session_factory, settings, tenant, "hw.csv", highway_csv, driver_id=tenant.driver_id
    )
    petrol_trip = upload_and_score(
        client,
        session_factory,
        settings,
        tenant,
        "ru.csv",
        rural_csv,
        who="other_vehicle",
        driver_id=tenant.other_driver_id,
    )
    bodies = {}
    for trip_id, factor, fuel in ((diesel_trip, DIESEL, "diesel"), (petrol_trip, PETROL, "petrol")):
        rows = minute_rows(session_factory, trip_id)
        want = _expected(rows, factor)
        assert sum(want["counts"][k] for k in ("green", "yellow", "red")) >= 3 and want["reasons"]
        r = client.get(f"/api/v1/trips/{trip_id}/summary", headers=tenant.auth("viewer"))
        assert r.status_code == 200, r.text
        body = r.json()
        assert (body["trip_id"], body["status"], body["fuel_type"], body["co2_kg_per_l"]) == (
            trip_id,
            "scored",
            fuel,
            factor,
        )
        _assert_summary(body, want)
        bodies[trip_id] = body
        # the trips page's totals come from the sums stored on the trip row: the same as from its minutes
        with session_factory() as session:
            trip = session.get(Trip, trip_id)
            stored, summed = (
                reports.stored_trip_totals(trip, factor),
                reports.trip_report(session, trip).totals,
            )
        for key in ("green", "yellow", "red", "unscored"):
            assert getattr(stored, key) == getattr(summed, key) == want["counts"][key], key
        for key in ("fuel_l", "eco_l", "saved_l", "distance_km", "co2_kg", "saved_co2_kg", "ratio"):
            assert getattr(stored, key) == pytest.approx(getattr(summed, key), rel=1e-9), key
    assert bodies[diesel_trip]["saved_l"] > 0

    # the SQL path (one GROUP BY over minute_scores) gives the same totals as the per-trip summaries
    overview = client.get("/api/v1/fleet/overview", headers=tenant.auth("manager")).json()
    keys = ("fuel_l", "eco_l", "saved_l", "distance_km", "co2_kg", "saved_co2_kg")
    for key in keys:
        assert overview["totals"][key] == pytest.approx(sum(b[key] for b in bodies.values()), rel=1e-9), key
    for leaf in ("green", "yellow", "red", "unscored"):
        assert overview["totals"][leaf] == sum(b[leaf] for b in bodies.values())
    by_vehicle = {v["vehicle_id"]: v for v in overview["vehicles"]}
    assert by_vehicle[tenant.other_vehicle_id]["fuel_type"] == "petrol"
    assert by_vehicle[tenant.other_vehicle_id]["co2_kg"] == pytest.approx(
        bodies[petrol_trip]["co2_kg"], rel=1e-9
    )
    by_driver = {d["driver_id"]: d for d in overview["drivers"]}
    assert by_driver[tenant.driver_id]["l_per_100km"] == pytest.approx(
        bodies[diesel_trip]["l_per_100km"], rel=1e-9
    )

    # tenancy: the driver reads their own trip, not the other driver's; another fleet gets 404 for both
    assert (
        client.get(f"/api/v1/trips/{diesel_trip}/summary", headers=tenant.auth("driver")).status_code == 200
    )
    for who, trip_id in (("driver", petrol_trip), ("vehicle", petrol_trip)):
        assert client.get(f"/api/v1/trips/{trip_id}/summary", headers=tenant.auth(who)).status_code == 404
    for trip_id in (diesel_trip, petrol_trip):
        r = client.get(f"/api/v1/trips/{trip_id}/summary", headers=other_tenant.auth("admin"))
        assert r.status_code == 404 and r.json()["code"] == "not-found"


def test_summary_of_an_unscored_trip_is_zero(client, tenant, highway_csv) -> None:
    trip_id = upload(client, tenant, "hw.csv", highway_csv)
    body = client.get(f"/api/v1/trips/{trip_id}/summary", headers=tenant.auth("admin")).json()
    assert body["status"] == "queued"
    assert (body["green"], body["unscored"], body["fuel_l"], body["saved_l"]) == (0, 0, 0.0, 0.0)
    assert body["green_share"] is None and body["l_per_100km"] is None and body["reasons"] == []


# --- hand-built fleet ----------------------------------------------------------------------------------


def _day(d: int, hour: int = 8) -> datetime:
    return datetime(2026, 3, d, hour, 0, tzinfo=UTC)


@pytest.fixture
def fleet(session_factory, tenant) -> dict:
    """Trips with known minutes: A (Ann, diesel van) 3 green/1 red; B (Bob) 3 green/1 yellow over two trips,
    one in the petrol car; C 2 yellow; D only unscored; one trip without driver; one trip of A before the range."""
    with unit_of_work(session_factory) as session:
        fleet_row = tenancy.get_fleet(session, _principal(tenant))
        c = tenancy.create_driver(session, fleet_row, "Cleo").id
        d = tenancy.create_driver(session, fleet_row, "Dan").id
    van, car = tenant.vehicle_id, tenant.other_vehicle_id
    a, b = tenant.driver_id, tenant.other_driver_id
    trips = {
        "a1": add_trip(
            session_factory,
            tenant,
            vehicle_id=van,
            driver_id=a,
            started_at=_day(2),
            minutes=[
                M("green", 0.10, 0.095, reasons=((A_REASON, 0.005),)),
                M("green", 0.10, 0.10),
                M("green", 0.09, 0.095),
                M("red", 0.20, 0.12, reasons=((A_REASON, 0.05), (B_REASON, 0.03))),
                M("unscored", distance_m=500.0),
            ],
        ),
        "b1": add_trip(
            session_factory,
            tenant,
            vehicle_id=car,
            driver_id=b,
            started_at=_day(2, 17),
            minutes=[M("green", 0.08, 0.08), M("yellow", 0.10, 0.08, reasons=((B_REASON, 0.02),))],
        ),
        "b2": add_trip(
            session_factory,
            tenant,
            vehicle_id=van,
            driver_id=b,
            started_at=_day(3),
            minutes=[M("green", 0.07, 0.07), M("green", 0.07, 0.07)],
        ),
        "c1": add_trip(
            session_factory,
            tenant,
            vehicle_id=van,
            driver_id=c,
            started_at=_day(3, 12),
            minutes=[M("yellow", 0.10, 0.085), M("yellow", 0.10, 0.085)],
        ),
        "d1": add_trip(
            session_factory, tenant, vehicle_id=van, driver_id=d, started_at=_day(4), minutes=[M("unscored")]
        ),
        "nobody": add_trip(
            session_factory,
            tenant,
            vehicle_id=van,
            driver_id=None,
            started_at=_day(4, 9),
            minutes=[M("green", 0.05, 0.05)],
        ),
        "a_before": add_trip(
            session_factory,
            tenant,
            vehicle_id=van,
            driver_id=a,
            started_at=datetime(2026, 2, 27, 8, tzinfo=UTC),
            minutes=[M("red", 0.3, 0.1)] * 5,
        ),
    }
    return {"trips": trips, "a": a, "b": b, "c": c, "d": d, "van": van, "car": car}


def _principal(tenant):
    from app.services.auth import Principal

    return Principal(kind="user", fleet_id=tenant.fleet_id, token_id=None, role="admin")


RANGE = {"from": "2026-03-01T00:00:00Z", "to": "2026-03-05T00:00:00+00:00"}


def test_overview_ranks_drivers_and_mixes_days(client, tenant, fleet) -> None:
    r = client.get("/api/v1/fleet/overview", params=RANGE, headers=tenant.auth("manager"))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["filters"]["from"].startswith("2026-03-01T00:00:00")
    # A and B tie on green share 3/4; B saves less per 100 km (0.02 l over 4 km vs 0.085 l over 4 km) → first
    ranking = [(d["rank"], d["driver_id"], d["green_share"]) for d in body["drivers"]]
    assert ranking == [
        (1, fleet["b"], 0.75),
        (2, fleet["a"], 0.75),
        (3, fleet["c"], 0.0),
        (4, fleet["d"], None),
    ]
    b, a, c, d = body["drivers"]
    assert a["name"] == "Alpha Fleet Ann" and c["name"] == "Cleo"
    assert (a["trips"], a["green"], a["red"], a["unscored"]) == (1, 3, 1, 1)
    assert a["fuel_l"] == pytest.approx(0.49) and a["eco_l"] == pytest.approx(0.41)
    assert a["saved_l"] == pytest.approx(0.005 + 0.08)
    assert a["distance_km"] == pytest.approx(4.0)  # the unscored minute's 500 m are left out
    assert a["l_per_100km"] == pytest.approx(12.25)
    assert a["saved_l_per_100km"] == pytest.approx(2.125)
    assert a["co2_kg"] == pytest.approx(DIESEL * 0.49)
    assert (b["trips"], b["green"], b["yellow"]) == (2, 3, 1)
    assert b["l_per_100km"] == pytest.approx(8.0) and b["saved_l_per_100km"] == pytest.approx(0.5)
    assert b["co2_kg"] == pytest.approx(PETROL * 0.18 + DIESEL * 0.14)
    assert c["saved_l"] == pytest.approx(0.03)
    assert (d["green_share"], d["l_per_100km"], d["unscored"]) == (None, None, 1)

    days = {x["day"]: x for x in body["days"]}
    assert list(days) == ["2026-03-02", "2026-03-03", "2026-03-04"]
    assert [(days[k]["green"], days[k]["yellow"], days[k]["red"], days[k]["unscored"]) for k in days] == [
        (4, 1, 1, 1),
        (2, 2, 0, 0),
        (1, 0, 0, 1),
    ]
    assert days["2026-03-02"]["green_share"] == pytest.approx(4 / 6)
    totals = body["totals"]
    assert (totals["trips"], totals["green"], totals["yellow"], totals["red"], totals["unscored"]) == (
        6,
        7,
        3,
        1,
        2,
    )
    assert totals["fuel_l"] == pytest.approx(0.49 + 0.32 + 0.20 + 0.05)
    vehicles = {v["vehicle_id"]: v for v in body["vehicles"]}
    assert vehicles[fleet["car"]]["trips"] == 1 and vehicles[fleet["car"]]["fuel_type"] == "petrol"
    assert vehicles[fleet["car"]]["co2_kg"] == pytest.approx(PETROL * 0.18)
    assert vehicles[fleet["van"]]["trips"] == 5

    # filters: vehicle, driver, an exclusive end given with another UTC offset
    car_only = client.get(
        "/api/v1/fleet/overview", params={**RANGE, "vehicle_id": fleet["car"]}, headers=tenant.auth("viewer")
    ).json()
    assert [d["driver_id"] for d in car_only["drivers"]] == [fleet["b"]] and car_only["totals"]["trips"] == 1
    bob = client.get(
        "/api/v1/fleet/overview", params={**RANGE, "driver_id": fleet["b"]}, headers=tenant.auth("viewer")
    ).json()
    assert bob["totals"]["green"] == 3 and [d["driver_id"] for d in bob["drivers"]] == [fleet["b"]]
    early = client.get(
        "/api/v1/fleet/overview",
        params={"from": "2026-03-01T00:00:00Z", "to": "2026-03-04T01:00:00+01:00"},
        headers=tenant.auth("viewer"),
    ).json()
    assert [x["day"] for x in early["days"]] == ["2026-03-02", "2026-03-03"]
    everything = client.get("/api/v1/fleet/overview", headers=tenant.auth("viewer")).json()
    assert everything["totals"]["trips"] == 7  # A's earlier trip (5 red minutes) drops A's share to 3/9
    assert [(d["driver_id"], d["green_share"]) for d in everything["drivers"]] == [
        (fleet["b"], 0.75),
        (fleet["a"], pytest.approx(3 / 9)),
        (fleet["c"], 0.0),
        (fleet["d"], None),
    ]
    naive = client.get(
        "/api/v1/fleet/overview", params={"from": "2026-03-01T00:00:00"}, headers=tenant.auth("viewer")
    )
    assert naive.status_code == 422 and naive.json()["code"] == "validation-error"


def test_overview_is_scoped_to_the_caller(client, tenant, other_tenant, fleet) -> None:
    mine = client.get("/api/v1/fleet/overview", params=RANGE, headers=tenant.auth("driver")).json()
    assert [d["driver_id"] for d in mine["drivers"]] == [tenant.driver_id]
    assert mine["totals"]["trips"] == 1 and mine["totals"]["green"] == 3
    van = client.get("/api/v1/fleet/overview", params=RANGE, headers=tenant.auth("other_vehicle")).json()
    assert van["totals"]["trips"] == 1 and [v["vehicle_id"] for v in van["vehicles"]] == [
        tenant.other_vehicle_id
    ]
    stranger = client.get("/api/v1/fleet/overview", params=RANGE, headers=other_tenant.auth("admin")).json()
    assert stranger["totals"]["trips"] == 0 and stranger["drivers"] == [] and stranger["days"] == []
    probing = client.get(
        "/api/v1/fleet/overview", params={"vehicle_id": tenant.vehicle_id}, headers=other_tenant.auth("admin")
    ).json()
    assert probing["totals"]["trips"] == 0 and probing["vehicles"] == []


def _effects_model(session_factory, tenant) -> int:
    """A stored linear fleet model with the thesis's model-42 fixed effects, made active."""
    model = LinearFuelModel(
        response="FM",
        fixed_terms=("(Intercept)", "v2", "acc", "GasPedal"),
        beta=(6.80, 0.77, 12.95, 0.23),
        random_terms=("(Intercept)", "acc", "GasPedal"),
        random_cov=((1.44, 0.0, 0.0), (0.0, 88.36, 0.0), (0.0, 0.0, 0.0025)),
        sigma=3.5,
        label="test",
    )
    with unit_of_work(session_factory) as session:
        return fuel_model_service.store_fuel_model(session, tenant.fleet_id, model).id


def test_driver_profile_reads_the_effects_in_words(client, session_factory, tenant, other_tenant) -> None:
    model_id = _effects_model(session_factory, tenant)
    with session_factory() as session:
        formula = session.get(fuel_model_service.FuelModelVersion, model_id).formula
    columns = stat_columns(lmm.parse_formula(formula))
    # 100 rows with mean v2 2.0, acc 0.1, GasPedal 20 %: the population predicts 6.8 + 1.54 + 1.295 + 4.6 mg
    means = {"(Intercept)": 1.0, "v2": 2.0, "acc": 0.1, "GasPedal": 20.0, "FM": 15.0}
    crossprod = np.zeros((len(columns), len(columns)))
    crossprod[0, :] = [100.0 * means[c] for c in columns]
    crossprod[:, 0] = crossprod[0, :]
    with unit_of_work(session_factory) as session:
        session.add(
            DriverStats(
                driver_id=tenant.driver_id,
                fuel_model_id=model_id,
                stats={"columns": list(columns), "crossprod": crossprod.tolist(), "n": 100, "sum_log_w": 0.0},
                n=100,
            )
        )
        session.add(
            DriverEffects(
                driver_id=tenant.driver_id,
                fuel_model_id=model_id,
                effects={
                    "terms": ["(Intercept)", "acc", "GasPedal"],
                    "values": [0.5694, 1.3, -0.023],
                    "method": "blup",
                    "n_obs": 100,
                    "last_trip_id": None,
                },
            )
        )
    r = client.get(f"/api/v1/drivers/{tenant.driver_id}/profile", headers=tenant.auth("manager"))
    assert r.status_code == 200, r.text
    effects = r.json()["effects"]
    assert (effects["fuel_model_id"], effects["builtin"], effects["method"]) == (model_id, False, "blup")
    assert effects["reference_fm"] == pytest.approx(14.235)
    terms = {t["term"]: t for t in effects["terms"]}
    b0, acc, pedal = terms["(Intercept)"], terms["acc"], terms["GasPedal"]
    assert b0["relative"] == pytest.approx(0.5694 / 14.235) and b0["unit"] == "mg/injection"
    assert b0["meaning"] == "uses 4 % more fuel than the fleet at the same speed and acceleration"
    assert b0["population_sd"] == pytest.approx(1.2) and b0["z"] == pytest.approx(0.5694 / 1.2)
    assert acc["fixed_effect"] == 12.95 and acc["relative"] == pytest.approx(1.3 / 12.95)
    assert (
        acc["meaning"]
        == "per m/s² of acceleration uses 10 % more fuel than the fleet (14.25 vs 12.95 mg/injection)"
    )
    assert acc["unit"] == "mg/injection per m/s²"
    assert pedal["relative"] == pytest.approx(-0.1)
    assert pedal["meaning"].startswith("per % of accelerator pedal uses 10 % less fuel than the fleet")
    assert (
        client.get(f"/api/v1/drivers/{tenant.driver_id}/profile", headers=tenant.auth("driver")).status_code
        == 200
    )
    for who, driver_id in (("driver", tenant.other_driver_id), ("admin-other", tenant.driver_id)):
        headers = other_tenant.auth("admin") if who == "admin-other" else tenant.auth(who)
        r = client.get(f"/api/v1/drivers/{driver_id}/profile", headers=headers)
        assert r.status_code == 404 and r.json()["code"] == "not-found"


def test_driver_profile_without_effects_says_why(client, tenant) -> None:
    body = client.get(
        f"/api/v1/drivers/{tenant.other_driver_id}/profile", headers=tenant.auth("viewer")
    ).json()
    assert body["effects"] is None and "no trip of this fleet" in body["effects_note"]
    assert (
        body["trips"] == []
        and body["weeks"] == []
        and body["acc"]["trips"] == []
        and body["acc"]["weeks"] == []
        and (body["acc"]["refused_windows"], body["acc"]["flagged_windows"], body["acc"]["accepted_windows"])
        == (0, 0, 0)
        and body["acc"]["flag_reasons"] == []
    )
    assert body["acc"]["time_gap_s"] == {
        "windows": 0,
        "median": None,
        "q25": None,
        "q75": None,
        "ci_low": None,
        "ci_high": None,
        "ci_coverage": None,
    }


def test_driver_profile_weeks_acc_and_trips(client, session_factory, tenant) -> None:
    a, van = tenant.driver_id, tenant.vehicle_id
    # ISO weeks across the year's end: 2026-12-28 and 2027-01-03 are 2026-W53, 2027-01-04 is 2027-W01
    t1 = add_trip(
        session_factory,
        tenant,
        vehicle_id=van,
        driver_id=a,
        started_at=datetime(2026, 12, 28, 7, tzinfo=UTC),
        minutes=[M("green", 0.1, 0.1), M("red", 0.2, 0.1)],
    )
    t2 = add_trip(
        session_factory,
        tenant,
        vehicle_id=van,
        driver_id=a,
        started_at=datetime(2027, 1, 3, 22, tzinfo=UTC),
        minutes=[M("green", 0.1, 0.1), M("unscored")],
    )
    t3 = add_trip(
        session_factory,
        tenant,
        vehicle_id=van,
        driver_id=a,
        started_at=datetime(2027, 1, 4, 7, tzinfo=UTC),
        minutes=[M("yellow", 0.12, 0.1)] * 3,
    )
    other = add_trip(
        session_factory,
        tenant,
        vehicle_id=van,
        driver_id=tenant.other_driver_id,
        started_at=datetime(2027, 1, 4, 8, tzinfo=UTC),
        minutes=[M("green", 0.1, 0.1)],
    )
    windows = {
        # None: a refused window; a third item: the window's flag (fitted, not trusted: kept out of the stats)
        t1: [
            (1.2, 2.0),
            (1.4, 3.0),
            (1.6, 4.0),
            None,
            (-0.02, 30.0, "not physical: implied time gap -0.02 s ≤ 0"),
        ],
        t2: [(2.0, 5.0)],
        t3: [(1.0, 1.0), (3.0, 2.0), None, (0.9, 2.0, "oscillating law: damping ratio 0.12 < 0.3")],
        other: [(9.0, 9.0)],
    }
    with unit_of_work(session_factory) as session:
        for trip_id, items in windows.items():
            for i, item in enumerate(items):
                session.add(
                    AccCalibration(
                        trip_id=trip_id,
                        minute_index=i,
                        window_start_s=60.0 * i,
                        window_s=60.0,
                        beta=None if item is None else [1.0, 0.1, -0.1, -0.01],
                        time_gap_s=None if item is None else item[0],
                        standstill_gap_m=None if item is None else item[1],
                        refused="too little excitation" if item is None else None,
                        flag=item[2] if item is not None and len(item) == 3 else None,
                    )
                )
    r = client.get(f"/api/v1/drivers/{a}/profile", headers=tenant.auth("driver"))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["driver"]["id"] == a and body["trips_total"] == 3
    weeks = [
        (w["week"], w["week_start"], w["trips"], w["green"], w["yellow"], w["red"], w["unscored"])
        for w in body["weeks"]
    ]
    assert weeks == [("2026-W53", "2026-12-28", 2, 2, 0, 1, 1), ("2027-W01", "2027-01-04", 1, 0, 3, 0, 0)]
    assert body["weeks"][0]["green_share"] == pytest.approx(2 / 3)
    acc = body["acc"]
    assert acc["refused_windows"] == 2
    per_trip = {t["trip_id"]: t for t in acc["trips"]}
    assert list(per_trip) == [t1, t2, t3]
    assert per_trip[t1]["time_gap_s"] == {
        "windows": 3,
        "median": 1.4,  # the flagged T = −0.02 s window does not move it
        "q25": pytest.approx(1.3),
        "q75": pytest.approx(1.5),
        "ci_low": None,  # 3 windows: no 95 % order-statistics interval
        "ci_high": None,
        "ci_coverage": None,
    }
    # over all accepted windows: T = 1.0, 1.2, 1.4, 1.6, 2.0, 3.0 → median 1.5, 95 % CI [x₍₁₎, x₍₆₎]
    assert (acc["accepted_windows"], acc["flagged_windows"]) == (6, 2)
    assert acc["time_gap_s"]["median"] == pytest.approx(1.5)
    assert (acc["time_gap_s"]["ci_low"], acc["time_gap_s"]["ci_high"]) == (1.0, 3.0)
    assert acc["time_gap_s"]["ci_coverage"] == pytest.approx(1 - 2 / 64)
    assert acc["standstill_gap_m"]["median"] == pytest.approx(
        2.5
    )  # of 1, 2, 2, 3, 4, 5: not the flagged 30 m
    assert {r["reason"]: r["windows"] for r in acc["flag_reasons"]} == {
        "not physical": 1,
        "oscillating law": 1,
    }
    assert next(r for r in acc["flag_reasons"] if r["reason"] == "not physical")["example"].endswith(
        "-0.02 s ≤ 0"
    )
    assert per_trip[t1]["standstill_gap_m"]["median"] == 3.0
    assert per_trip[t3]["time_gap_s"]["median"] == 2.0
    per_week = {w["week"]: w for w in acc["weeks"]}
    assert per_week["2026-W53"]["time_gap_s"]["windows"] == 4
    assert per_week["2026-W53"]["time_gap_s"]["median"] == pytest.approx(1.5)  # of 1.2, 1.4, 1.6, 2.0
    assert per_week["2027-W01"]["standstill_gap_m"]["median"] == pytest.approx(1.5)
    assert [t["trip_id"] for t in body["trips"]] == [t3, t2, t1]
    assert body["trips"][2]["l_per_100km"] == pytest.approx(100 * 0.3 / 2.0)
    assert body["totals"]["trips"] == 3 and body["totals"]["yellow"] == 3
    # the date range and the page size
    window = client.get(
        f"/api/v1/drivers/{a}/profile",
        params={"from": "2027-01-01T00:00:00Z", "limit": 1},
        headers=tenant.auth("manager"),
    ).json()
    assert window["trips_total"] == 2 and [t["trip_id"] for t in window["trips"]] == [t3]
    assert [w["week"] for w in window["weeks"]] == ["2026-W53", "2027-W01"]
    assert window["acc"]["refused_windows"] == 1
