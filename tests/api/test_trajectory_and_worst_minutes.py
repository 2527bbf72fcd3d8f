"""GET /api/v1/trips/{id}/trajectory (the observed signals beside the eco-driver's) and
GET /api/v1/fleet/worst-minutes (the last week's minutes with the most litres above the eco-driver)."""

from __future__ import annotations

import io
from datetime import UTC, datetime, timedelta

import numpy as np
import pandas as pd
import pytest

from app.engine.synth.traffic import make_trip
from tests.api.report_helpers import M, add_trip, storage_of, upload_and_score

DAY = datetime(2026, 3, 2, 8, 0, tzinfo=UTC)


def _csv(trace: pd.DataFrame) -> bytes:
    buffer = io.StringIO()
    trace.to_csv(buffer, index_label="t_s", float_format="%.9g")
    return buffer.getvalue().encode()


@pytest.fixture
def scored_trip(client, session_factory, settings, tenant) -> int:
    trace, _ = make_trip("urban", 150.0, rng=np.random.default_rng(3))
    return upload_and_score(
        client, session_factory, settings, tenant, "urban.csv", _csv(trace), driver_id=tenant.driver_id
    )


def test_trajectory_bins_the_trace_and_the_stored_eco_driver(client, settings, tenant, scored_trip):
    r = client.get(f"/api/v1/trips/{scored_trip}/trajectory", headers=tenant.auth("manager"))
    assert r.status_code == 200, r.text
    body = r.json()
    trace = pd.read_parquet(storage_of(settings).trace_path(scored_trip))
    eco = pd.read_parquet(storage_of(settings).eco_path(scored_trip))
    assert body["step_s"] == 1.0 and body["t_s"][:3] == [0.0, 1.0, 2.0]
    assert len(body["t_s"]) == int(trace.index[-1]) + 1
    assert set(body["observed"]) == {
        "speed_mps",
        "leader_speed_mps",
        "gap_m",
        "gas_pedal_pct",
        "rpm",
        "fuel_rate_lps",
    }
    second = trace[(trace.index >= 10.0) & (trace.index < 11.0)]  # bin 10 is the mean of [10 s, 11 s)
    assert body["observed"]["speed_mps"][10] == pytest.approx(second["speed_mps"].mean(), rel=1e-12)
    leader = second["speed_mps"] + second["leader_rel_speed_mps"]
    assert body["observed"]["leader_speed_mps"][10] == pytest.approx(leader.mean(), rel=1e-12)
    assert set(body["eco"]) == {
        "x_m",
        "speed_mps",
        "acc_mps2",
        "rpm",
        "throttle_pct",
        "gear",
        "gap_m",
        "fuel_rate_lps",
    }
    eco_second = eco[(eco.index >= 10.0) & (eco.index < 11.0)]
    assert body["eco"]["speed_mps"][10] == pytest.approx(eco_second["speed_mps"].mean(), rel=1e-6)
    assert body["eco_note"] is None
    coarse = client.get(
        f"/api/v1/trips/{scored_trip}/trajectory?step_s=10", headers=tenant.auth("driver")
    ).json()
    assert coarse["step_s"] == 10.0 and len(coarse["t_s"]) == int(trace.index[-1] // 10) + 1


def test_trajectory_of_a_queued_trip_says_why_there_is_no_eco_driver(client, tenant):
    from tests.api.helpers import canonical_csv
    from tests.api.report_helpers import upload

    trip_id = upload(client, tenant, "queued.csv", canonical_csv(120))  # the test app runs no jobs
    body = client.get(f"/api/v1/trips/{trip_id}/trajectory", headers=tenant.auth("viewer")).json()
    assert body["eco"] is None and "queued" in body["eco_note"]
    assert len(body["observed"]["speed_mps"]) == len(body["t_s"])


def test_trajectory_follows_the_trip_visibility_rules(client, tenant, other_tenant, scored_trip):
    assert (
        client.get(f"/api/v1/trips/{scored_trip}/trajectory", headers=other_tenant.auth("admin")).status_code
        == 404
    )
    other_driver = client.get(
        f"/api/v1/drivers/{tenant.other_driver_id}/profile", headers=tenant.auth("driver")
    )
    assert other_driver.status_code == 404
    assert (
        client.get(f"/api/v1/trips/{scored_trip}/trajectory", headers=tenant.auth("driver")).status_code
        == 200
    )
    assert (
        client.get(
            f"/api/v1/trips/{scored_trip}/trajectory?step_s=0", headers=tenant.auth("admin")
        ).status_code
        == 422
    )


def test_worst_minutes_rank_the_last_week_by_litres_above_the_eco_driver(client, session_factory, tenant):
    old = add_trip(  # more than a week before the newest trip: outside the window
        session_factory,
        tenant,
        vehicle_id=tenant.vehicle_id,
        driver_id=tenant.driver_id,
        started_at=DAY - timedelta(days=9),
        minutes=[M("red", 2.0, 1.0)],
    )
    first = add_trip(
        session_factory,
        tenant,
        vehicle_id=tenant.vehicle_id,
        driver_id=tenant.driver_id,
        started_at=DAY,
        minutes=[
            M("yellow", 0.30, 0.25, reasons=(("kept a short gap", 0.05),)),
            M("green", 0.10, 0.11),
            M("red", 0.50, 0.20),
            M("unscored"),
        ],
    )
    second = add_trip(
        session_factory,
        tenant,
        vehicle_id=tenant.other_vehicle_id,
        driver_id=tenant.other_driver_id,
        started_at=DAY + timedelta(days=3),
        minutes=[M("yellow", 0.40, 0.30), M("red", 0.35, 0.20)],
    )
    r = client.get("/api/v1/fleet/worst-minutes", headers=tenant.auth("manager"))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["window_to"] == "2026-03-05T08:00:00Z" and body["window_from"] == "2026-02-26T08:00:00Z"
    assert [(m["trip_id"], m["minute_index"]) for m in body["items"]] == [
        (first, 2),
        (second, 1),
        (second, 0),
        (first, 0),  # the green minute beat the eco-driver: never listed
    ]
    top = body["items"][0]
    assert (
        top["excess_l"] == pytest.approx(0.30) and top["leaf"] == "red" and top["ratio"] == pytest.approx(2.5)
    )
    assert body["items"][3]["reasons"] == [{"message": "kept a short gap", "litres": 0.05}]
    assert body["items"][1]["driver_id"] == tenant.other_driver_id and body["items"][1]["vehicle_name"]
    assert old not in {m["trip_id"] for m in body["items"]}

    one_each = client.get("/api/v1/fleet/worst-minutes?per_trip=1", headers=tenant.auth("manager")).json()
    assert [(m["trip_id"], m["minute_index"]) for m in one_each["items"]] == [(first, 2), (second, 1)]
    month = client.get("/api/v1/fleet/worst-minutes?days=30&limit=2", headers=tenant.auth("manager")).json()
    assert [(m["trip_id"], m["minute_index"]) for m in month["items"]] == [(old, 0), (first, 2)]
    # a driver sees only their own minutes; a vehicle filter narrows like every report
    mine = client.get("/api/v1/fleet/worst-minutes", headers=tenant.auth("driver")).json()
    assert {m["trip_id"] for m in mine["items"]} == {first}
    assert mine["window_to"] == "2026-03-02T08:00:00Z"  # the newest trip the driver can see
    van = client.get(
        f"/api/v1/fleet/worst-minutes?vehicle_id={tenant.other_vehicle_id}", headers=tenant.auth("viewer")
    ).json()
    assert {m["trip_id"] for m in van["items"]} == {second}


def test_worst_minutes_of_an_empty_range(client, tenant, other_tenant, session_factory):
    add_trip(
        session_factory,
        tenant,
        vehicle_id=tenant.vehicle_id,
        driver_id=None,
        started_at=DAY,
        minutes=[M("red", 1.0, 0.5)],
    )
    body = client.get("/api/v1/fleet/worst-minutes", headers=other_tenant.auth("admin")).json()
    assert body == {"window_from": None, "window_to": None, "items": []}
    assert (
        client.get("/api/v1/fleet/worst-minutes?from=2026-03-01", headers=tenant.auth("admin")).status_code
        == 422
    )


@pytest.mark.parametrize(("limit", "per_trip"), [(10, None), (10, 1), (5, 2), (3, None)])
def test_worst_minutes_equal_ranking_every_minute_of_the_window(
    client, session_factory, tenant, limit, per_trip
):
    """Only the trips with the largest stored worst minute are read (module docstring of
    app/services/minute_reports.py): the answer must be that of ranking every minute, ties included."""
    rng = np.random.default_rng(11)
    every = []  # (excess, ratio, trip id, minute index) of every listed candidate minute in the window
    leaves = np.array(["green", "yellow", "red", "unscored"])
    for k in range(24):
        started = DAY + timedelta(days=float(rng.uniform(-9, 0)))  # some trips fall outside the 7 days
        minutes = []
        for _ in range(int(rng.integers(1, 8))):
            leaf = str(rng.choice(leaves, p=[0.3, 0.35, 0.25, 0.1]))
            if leaf == "unscored":
                minutes.append(M("unscored"))
                continue
            eco = float(rng.choice([0.10, 0.20, 0.25]))  # few distinct values: ties in excess and ratio
            minutes.append(M(leaf, round(eco + float(rng.choice([-0.05, 0.0, 0.05, 0.10, 0.15])), 2), eco))
        trip = add_trip(
            session_factory,
            tenant,
            vehicle_id=tenant.vehicle_id if k % 2 else tenant.other_vehicle_id,
            driver_id=tenant.driver_id,
            started_at=started,
            minutes=minutes,
        )
        every.append((started, trip, minutes))
    newest = max(s for s, _, _ in every)
    window = newest - timedelta(days=7)
    ranked = sorted(
        (
            (-(m.observed_l - m.eco_l), -(m.observed_l / m.eco_l), trip, i)
            for started, trip, minutes in every
            if started >= window
            for i, m in enumerate(minutes)
            if m.leaf != "unscored" and m.observed_l - m.eco_l > 1e-12
        )
    )
    expected, per = [], {}
    for _, _, trip, i in ranked:
        if per_trip is not None and per.get(trip, 0) >= per_trip:
            continue
        per[trip] = per.get(trip, 0) + 1
        expected.append((trip, i))
    query = f"?limit={limit}" + (f"&per_trip={per_trip}" if per_trip else "")
    body = client.get(f"/api/v1/fleet/worst-minutes{query}", headers=tenant.auth("manager")).json()
    assert [(m["trip_id"], m["minute_index"]) for m in body["items"]] == expected[:limit]


@pytest.mark.parametrize(
    "migrated_url", [pytest.param("postgresql", marks=pytest.mark.postgres)], indirect=True
)
def test_the_worst_minutes_ranking_runs_once_whatever_join_order_the_planner_takes(session_factory, tenant):
    """The per-trip ranking (a window function) is the only FROM of its statement, so no join order can make it
    the inner side of a nested loop scanned again for each minute: here PostgreSQL is made to join in the
    written order, by nested loops without materialising (what stale statistics made it choose in a CI run,
    where the fleet page then took 778 s), and every WindowAgg node of the statements still runs once."""
    import json

    from sqlalchemy import event, text

    from app.services.auth import Principal
    from app.services.minute_reports import worst_minutes
    from app.services.reports import TripFilter

    for k in range(30):  # 30 trips of 40 minutes, each with a different worst minute
        add_trip(
            session_factory,
            tenant,
            vehicle_id=tenant.vehicle_id,
            driver_id=tenant.driver_id,
            started_at=DAY + timedelta(hours=k),
            minutes=[M("yellow", 0.12 + 0.001 * ((k * 7 + i) % 40), 0.1) for i in range(40)],
        )
    forced = ("join_collapse_limit = 1", "from_collapse_limit = 1", "enable_hashjoin = off",
              "enable_mergejoin = off", "enable_material = off")  # fmt: skip
    engine = session_factory.kw["bind"]
    statements: list[tuple[str, object]] = []

    def capture(conn, cursor, statement, parameters, context, executemany):
        if "row_number()" in statement.lower():
            statements.append((statement, parameters))

    event.listen(engine, "before_cursor_execute", capture)
    try:
        with session_factory() as session:
            for setting in forced:
                session.execute(text(f"SET LOCAL {setting}"))
            principal = Principal(kind="user", fleet_id=tenant.fleet_id, token_id=None, role="manager")
            found = worst_minutes(session, principal, TripFilter(), limit=10, per_trip=2)
            cursor = session.connection().connection.dbapi_connection.cursor()
            plans = []
            for statement, parameters in statements:
                cursor.execute("EXPLAIN (ANALYZE, FORMAT JSON) " + statement, parameters)
                plans.append(cursor.fetchone()[0][0]["Plan"])
    finally:
        event.remove(engine, "before_cursor_execute", capture)

    def windows(node):
        here = [node["Actual Loops"]] if node["Node Type"] == "WindowAgg" else []
        return here + [loops for child in node.get("Plans", ()) for loops in windows(child)]

    assert len(found.minutes) == 10 and len(plans) == 1
    assert windows(plans[0]) == [1], json.dumps(plans[0])[:2000]
