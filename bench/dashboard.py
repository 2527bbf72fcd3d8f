"""Benchmark: the dashboard's reads on a synthetic fleet, through the app and the service, against plain SQL.

The fleet (default 1,000 drivers × 30 days, one trip a day of 60 minutes: 30,000 trips and 1.8 M minute rows,
200 vehicles, half diesel, half petrol) is inserted directly (``sqlite3`` executemany, PostgreSQL ``COPY``) into
a database built by the migrations; no scoring runs. Each minute row has an explanation JSON of the size scoring
writes (~600 bytes); each trip row carries its totals (``app.services.trip_totals.minute_totals`` of its
minutes, as the scoring job stores them) and the signals and data-quality report of a real trip (the Car Scanner
drive in data/samples, ~3 KB of JSON), so the trip rows are as wide as real ones.

Targets (server side, best of ``--repeat``; each line also gives the least CPU time of this process, which load
does not inflate — with PostgreSQL it leaves out the server's share): ``GET /api/v1/fleet/overview`` over the 30 days < 300 ms, and
``GET /api/v1/trips/{id}/summary`` of a one-hour trip < 200 ms. Lines, per backend:

(a) the peer: the overview's statement as plain SQL (the matching trips' stored totals read once into a
    materialized CTE, grouped per driver, per vehicle and per UTC day, CO₂ by each vehicle's fuel) through the
    bare DB-API driver (on SQLite with the app's connection settings: memory map, temporary b-trees in memory);
    for reference, the same figures as three ``GROUP BY`` statements;
(a2) the service's statement on SQLite through the bare driver: the trips' keys and totals, ungrouped; on
    PostgreSQL also (a3) the service's statement there (``reports.grouped_totals_statement``: ``GROUPING SETS``
    in the server), through the bare driver;
(b) ``services.reports.fleet_overview`` (SQLAlchemy, its statement, the ranking);
(c) ``GET /api/v1/fleet/overview`` through the app (TestClient: authentication, the service, the JSON);
(c2) ``GET /fleet``, the fleet page signed in (the overview, the week's worst minutes, the filter form, HTML);
(d) for reference, once: the per-trip sums over ``minute_scores`` (leaf counts, litres, saved, the JSON
    distance), what the overview ran before the totals were stored;
(e) a one-hour trip's summary: the peer ``SELECT`` of its 60 minute rows, ``services.reports.trip_report``,
    and ``GET /api/v1/trips/{id}/summary``;
(f) ``GET /trips/{id}``, the trip page of a one-hour trip scored by the service.

Run: ``.venv/bin/python bench/dashboard.py [--drivers 1000] [--days 30] [--minutes-per-day 60] [--repeat 5]
[--postgres URL] [--db PATH]``. PostgreSQL runs when ``--postgres`` or ``ECOLEAF_TEST_POSTGRES_URL`` names a
server (``postgresql+psycopg://...``); the fleet goes into its own schema (``bench_dashboard_<sizes>``), kept
and reused like the SQLite file (``--db``, default under /tmp), so a second run skips the build.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import sqlite3
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sqlalchemy import func, select
from sqlalchemy.engine import make_url

from app.config import Settings
from app.db import SQLITE_MMAP_BYTES, make_engine, make_session_factory, migrate, unit_of_work
from app.engine.synth.traffic import make_trip, write_canonical_csv
from app.models import MinuteScore, Trip, Vehicle
from app.services import reports, tenancy
from app.services.auth import Principal
from app.services.security import hash_password
from app.services.trip_totals import minute_totals

START = datetime(2026, 11, 1, tzinfo=UTC)
STAMP = "%Y-%m-%d %H:%M:%S.%f"
OVERVIEW_TARGET_S, SUMMARY_TARGET_S = 0.300, 0.200
PROFILES = {"diesel_mpv": 2.64, "petrol_compact": 2.31}
LAYOUT = (
    "chrono2"  # rows in upload order (fleet_rows); part of the kept database's name, so a change rebuilds it
)
SAMPLE = ROOT / "data" / "samples" / "carscanner-volvo-v40" / "2019-03-06 07-14-35.csv"


CPU_S: dict[str, float] = {}
"""Least CPU time of this process [s] over the runs of each timed function (by name): on a loaded machine the
wall time includes waiting for a core; with SQLite (and the app in a TestClient thread) all the work is here,
with PostgreSQL the server's share is not."""


def best_of(repeat: int, fn: Callable[[], object]) -> float:
    """Least wall time [s] of ``repeat`` calls of ``fn``; its least CPU time goes to :data:`CPU_S`."""
    times, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    CPU_S[fn.__name__] = min(cpu)
    return min(times)


def cpu(name: str) -> str:
    return f"CPU {CPU_S[name] * 1000:.0f} ms"


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} ({os.cpu_count()} CPUs)"


def real_trip_json() -> tuple[str, str, str]:
    """(signals, segments, quality) JSON of the real Car Scanner drive, as an upload and scoring store them."""
    from app.engine.quality import assess_quality
    from app.ingest import read_trace
    from app.serialize import json_safe

    trace = read_trace(SAMPLE)
    meta = trace.meta
    minutes = [
        {"index": k, "t_start_s": 60.0 * k, "t_end_s": 60.0 * (k + 1), "leaf": "unscored", "reason": "stop"}
        for k in range(9, 60, 10)
    ]
    quality = assess_quality(
        trace.data,
        fuel_source=meta.fuel_source,
        source_rate_hz={k: v["rate_hz"] for k, v in meta.signals.items()},
        segments=[(s.t_start_s, s.t_end_s) for s in meta.segments],
        minutes=minutes,
    )
    return (
        json.dumps(json_safe(meta.signals)),
        json.dumps([s.to_dict() for s in meta.segments]),
        json.dumps(json_safe(quality.to_dict())),
    )


def _explanation(k: int, observed_l: float, eco_l: float, distance_m: float) -> str:
    return json.dumps(
        {
            "reasons": [
                {"message": "accelerated harder than needed", "litres": max(observed_l - eco_l, 0.0)}
            ],
            "t_end_s": 60.0 * (k + 1),
            "predicted_observed_l": observed_l,
            "distance_m": distance_m,
            "eco_distance_m": 800.0,
            "mean_speed_kmh": 48.0,
            "min_eco_gap_m": 12.5,
            "eco_entry": {
                "beta": [0.0108, 0.0993, -0.0991, -0.0004],
                "band": 1,
                "band_kmh": [30.0, 60.0],
                "time_gap_s": 1.9,
                "standstill_gap_m": 3.0,
                "source": "default",
                "ratio": None,
                "n_minutes": 0,
            },
            "candidate": False,
            "fuel_model": {"id": 1, "version": 0, "method": "thesis-default"},
        }
    )


TRIP_COLUMNS = (
    "id, fleet_id, vehicle_id, driver_id, status, source_format, filename, blob_sha256, size_bytes, started_at, "
    "duration_s, distance_km, fuel_l, signals, problems, segments, fuel_source, created_at, updated_at, "
    "minutes_green, minutes_yellow, minutes_red, minutes_unscored, scored_fuel_l, scored_eco_l, saved_l, "
    "scored_distance_km, max_excess_l, quality_grade, quality"
)
MINUTE_COLUMNS = (
    "trip_id, minute_index, t_start_s, observed_l, eco_l, model_ratio, ratio, leaf, reason, explanation, "
    "fuel_source, created_at"
)


def fleet_rows(drivers: int, days: int, minutes: int) -> Iterator[tuple[list[tuple], list[tuple]]]:
    """(trip rows, minute rows) per day, seeded; each trip's totals are those of its minutes.

    Rows go in as uploads fill the tables: day by day, each day's trips in the order they started (a trip's row
    and its minutes are written when it is uploaded and scored), so a fleet's trips lie in the table in about
    the order of their start, as in a real database (the start index then reads them nearly in table order)."""
    signals, segments, quality = real_trip_json()
    n_vehicles = max(drivers // 5, 1)
    rnd = random.Random(1)
    trip_id = 0
    for day in range(days):
        trips, rows = [], []
        starts = sorted(
            (START + timedelta(days=day, hours=6, minutes=rnd.randint(0, 600)), driver)
            for driver in range(1, drivers + 1)
        )
        for begin, driver in starts:
            trip_id += 1
            started = begin.strftime(STAMP)
            now = (begin + timedelta(minutes=minutes)).strftime(STAMP)  # uploaded when it ended
            mine = []
            for k in range(minutes):
                observed, eco = 0.05 + 0.04 * rnd.random(), 0.05 + 0.01 * rnd.random()
                distance_m = 600.0 + 600.0 * rnd.random()
                ratio = observed / eco
                leaf = (
                    "unscored"
                    if k % 10 == 9
                    else "green"
                    if ratio < 1.1
                    else "red"
                    if ratio > 1.5
                    else "yellow"
                )
                scored = leaf != "unscored"
                explanation = _explanation(k, observed, eco, distance_m)
                mine.append(
                    SimpleNamespace(
                        leaf=leaf,
                        observed_l=observed if scored else None,
                        eco_l=eco if scored else None,
                        explanation={"distance_m": distance_m},
                    )
                )
                rows.append(
                    (
                        trip_id,
                        k,
                        60.0 * k,
                        observed if scored else None,
                        eco if scored else None,
                        ratio if scored else None,
                        ratio if scored else None,
                        leaf,
                        None if scored else "stop-and-go below 10 km/h",
                        explanation,
                        "obd_rate",
                        now,
                    )
                )
            t = minute_totals(mine)
            trips.append(
                (
                    trip_id,
                    1,
                    (driver % n_vehicles) + 1,
                    driver,
                    "scored",
                    "carscanner",
                    "drive.csv",
                    f"{trip_id:064x}",
                    2_163_186,
                    started,
                    60.0 * minutes,
                    t.distance_km,
                    t.fuel_l,
                    signals,
                    "[]",
                    segments,
                    "obd_rate",
                    now,
                    now,
                    t.green,
                    t.yellow,
                    t.red,
                    t.unscored,
                    t.fuel_l,
                    t.eco_l,
                    t.saved_l,
                    t.distance_km,
                    t.max_excess_l,
                    "A",
                    quality,
                )
            )
        yield trips, rows


def _fleet_head(drivers: int) -> tuple[list[tuple], list[tuple]]:
    now = START.strftime(STAMP)
    n_vehicles = max(drivers // 5, 1)
    vehicles = [
        (i, f"van {i}", p, p, now)
        for i in range(1, n_vehicles + 1)
        for p in ["diesel_mpv" if i % 2 else "petrol_compact"]
    ]
    people = [(i, f"driver {i}", now) for i in range(1, drivers + 1)]
    return vehicles, people


def build_sqlite(path: Path, drivers: int, days: int, minutes: int) -> None:
    migrate(f"sqlite:///{path}")
    con = sqlite3.connect(path)
    con.execute("PRAGMA synchronous=OFF")
    now = START.strftime(STAMP)
    vehicles, people = _fleet_head(drivers)
    con.execute("INSERT INTO fleets (id, name, created_at) VALUES (1, 'Bench', ?)", (now,))
    con.executemany(
        "INSERT INTO vehicles (id, fleet_id, name, profile, vehicle_class, created_at) VALUES (?, 1, ?, ?, ?, ?)",
        vehicles,
    )
    con.executemany("INSERT INTO drivers (id, fleet_id, name, created_at) VALUES (?, 1, ?, ?)", people)
    marks = ", ".join("?" * 30)
    for trips, rows in fleet_rows(drivers, days, minutes):
        con.executemany(f"INSERT INTO trips ({TRIP_COLUMNS}) VALUES ({marks})", trips)
        con.executemany(
            f"INSERT INTO minute_scores ({MINUTE_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", rows
        )
        con.commit()
    con.execute("ANALYZE")
    con.commit()
    con.close()


def sqlite_peer(path: Path) -> sqlite3.Connection:
    """A bare connection with the app's read settings (``app.db``: the memory map, temporary b-trees in memory)."""
    con = sqlite3.connect(path)
    con.execute(f"PRAGMA mmap_size={SQLITE_MMAP_BYTES}")
    con.execute("PRAGMA temp_store=MEMORY")
    return con


def _libpq(url: str) -> str:
    return make_url(url).set(drivername="postgresql").render_as_string(hide_password=False)


def postgres_schema_url(url: str, schema: str) -> str:
    return make_url(url).update_query_dict({"options": f"-csearch_path={schema}"}).render_as_string(False)


def build_postgres(url: str, schema: str, drivers: int, days: int, minutes: int) -> None:
    import psycopg

    with psycopg.connect(_libpq(url), autocommit=True) as con:
        con.execute(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE')
        con.execute(f'CREATE SCHEMA "{schema}"')
    schema_url = postgres_schema_url(url, schema)
    migrate(schema_url)
    vehicles, people = _fleet_head(drivers)
    now = START.strftime(STAMP)
    with psycopg.connect(_libpq(schema_url)) as con:
        con.execute("SET TIME ZONE 'UTC'")  # the rows' time stamps are UTC without an offset
        con.execute("INSERT INTO fleets (id, name, created_at) VALUES (1, 'Bench', %s)", (now,))
        with con.cursor() as cur:
            cur.executemany(
                "INSERT INTO vehicles (id, fleet_id, name, profile, vehicle_class, created_at) "
                "VALUES (%s, 1, %s, %s, %s, %s)",
                vehicles,
            )
            cur.executemany(
                "INSERT INTO drivers (id, fleet_id, name, created_at) VALUES (%s, 1, %s, %s)", people
            )
            for trips, rows in fleet_rows(drivers, days, minutes):
                with cur.copy(f"COPY trips ({TRIP_COLUMNS}) FROM STDIN") as copy:
                    for row in trips:
                        copy.write_row(row)
                with cur.copy(f"COPY minute_scores ({MINUTE_COLUMNS}) FROM STDIN") as copy:
                    for row in rows:
                        copy.write_row(row)
        for table in ("fleets", "vehicles", "drivers", "trips", "minute_scores"):
            con.execute(
                f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), (SELECT max(id) FROM {table}))"
            )
        con.execute("CREATE TABLE bench_built (sizes text)")
        con.execute("INSERT INTO bench_built VALUES (%s)", (f"{drivers}x{days}x{minutes}_{LAYOUT}",))
        con.commit()
    with psycopg.connect(_libpq(schema_url), autocommit=True) as con:
        con.execute("VACUUM ANALYZE")


def postgres_built(url: str, schema: str, sizes: str) -> bool:
    import psycopg

    with psycopg.connect(_libpq(postgres_schema_url(url, schema))) as con:
        try:
            return con.execute("SELECT sizes FROM bench_built").fetchone()[0] == sizes
        except psycopg.Error:
            return False


# --- the plain SQL peers ----------------------------------------------------------------------------------

_FACTOR = "CASE v.profile " + " ".join(f"WHEN '{p}' THEN {f}" for p, f in PROFILES.items()) + " END"
_DAY = {
    "sqlite": "substr(coalesce(t.started_at, t.created_at), 1, 10)",
    "postgresql": "CAST(CAST(coalesce(t.started_at, t.created_at) AT TIME ZONE 'UTC' AS DATE) AS VARCHAR)",
}
_WHEN = "coalesce(t.started_at, t.created_at)"
_SUMS = (
    "count(*), sum(minutes_green), sum(minutes_yellow), sum(minutes_red), sum(minutes_unscored), "
    "sum(scored_fuel_l), sum(scored_eco_l), sum(saved_l), sum(scored_distance_km), sum(co2_kg), sum(saved_co2_kg)"
)


def _where(dialect: str) -> str:
    p = "?" if dialect == "sqlite" else "%s"
    return (
        f"t.fleet_id = 1 AND ((t.started_at >= {p} AND t.started_at < {p}) "
        f"OR (t.started_at IS NULL AND t.created_at >= {p} AND t.created_at < {p}))"
    )


def overview_sql(dialect: str) -> str:
    """The overview's figures in plain SQL, as the service computes them: the matching trips' stored totals
    read once, grouped per driver, per vehicle and per UTC day (``UNION ALL``)."""
    scope = (
        f"WITH scope AS MATERIALIZED (SELECT t.driver_id, t.vehicle_id, {_DAY[dialect]} AS day, "
        "t.minutes_green, t.minutes_yellow, t.minutes_red, t.minutes_unscored, t.scored_fuel_l, t.scored_eco_l, "
        f"t.saved_l, t.scored_distance_km, {_FACTOR} * coalesce(t.scored_fuel_l, 0) AS co2_kg, "
        f"{_FACTOR} * coalesce(t.saved_l, 0) AS saved_co2_kg "
        f"FROM trips t LEFT JOIN vehicles v ON v.id = t.vehicle_id WHERE {_where(dialect)}) "
    )
    return scope + " UNION ALL ".join(
        [
            f"SELECT 'driver', CAST(driver_id AS VARCHAR), {_SUMS} FROM scope WHERE driver_id IS NOT NULL GROUP BY 2",
            f"SELECT 'vehicle', CAST(vehicle_id AS VARCHAR), {_SUMS} FROM scope GROUP BY vehicle_id",
            f"SELECT 'day', day, {_SUMS} FROM scope GROUP BY day",
        ]
    )


def narrow_select_sql(dialect: str) -> str:
    """The statement the service runs: the matching trips' keys and stored totals, no grouping (it groups the
    rows itself; SQLite's GROUP BY sorts)."""
    return (
        f"SELECT t.driver_id, t.vehicle_id, {_DAY[dialect]}, t.minutes_green, t.minutes_yellow, t.minutes_red, "
        "t.minutes_unscored, t.scored_fuel_l, t.scored_eco_l, t.saved_l, t.scored_distance_km "
        f"FROM trips t WHERE {_where(dialect)}"
    )


def three_statements_sql(dialect: str) -> list[str]:
    """The same figures as three ``GROUP BY`` statements, each reading the trips again (for reference)."""
    sums = (
        "count(*), sum(t.minutes_green), sum(t.minutes_yellow), sum(t.minutes_red), sum(t.minutes_unscored), "
        "sum(t.scored_fuel_l), sum(t.scored_eco_l), sum(t.saved_l), sum(t.scored_distance_km), "
        f"sum(coalesce(t.scored_fuel_l, 0) * {_FACTOR}), sum(coalesce(t.saved_l, 0) * {_FACTOR})"
    )
    head = f"FROM trips t LEFT JOIN vehicles v ON v.id = t.vehicle_id WHERE {_where(dialect)}"
    return [
        f"SELECT t.driver_id, {sums} {head} AND t.driver_id IS NOT NULL GROUP BY t.driver_id",
        f"SELECT t.vehicle_id, {sums} {head} GROUP BY t.vehicle_id",
        f"SELECT {_DAY[dialect]}, {sums} {head} GROUP BY 1",
    ]


def minutes_scan_sql(dialect: str) -> str:
    """What the overview ran before the trip totals: per-trip sums over minute_scores."""
    p = "?" if dialect == "sqlite" else "%s"
    distance = (
        "json_extract(m.explanation, '$.distance_m')"
        if dialect == "sqlite"
        else "CAST(m.explanation ->> 'distance_m' AS FLOAT)"
    )
    scored = "m.leaf IN ('green', 'yellow', 'red')"
    return (
        "SELECT t.id, sum(CASE WHEN m.leaf = 'green' THEN 1 ELSE 0 END), "
        "sum(CASE WHEN m.leaf = 'yellow' THEN 1 ELSE 0 END), sum(CASE WHEN m.leaf = 'red' THEN 1 ELSE 0 END), "
        "sum(CASE WHEN m.leaf = 'unscored' THEN 1 ELSE 0 END), "
        f"sum(CASE WHEN {scored} THEN m.observed_l END), sum(CASE WHEN {scored} THEN m.eco_l END), "
        f"sum(CASE WHEN {scored} AND m.observed_l > m.eco_l THEN m.observed_l - m.eco_l ELSE 0 END), "
        f"sum(CASE WHEN {scored} THEN {distance} END) "
        "FROM trips t LEFT JOIN minute_scores m ON m.trip_id = t.id "
        f"WHERE t.fleet_id = 1 AND {_WHEN} >= {p} AND {_WHEN} < {p} GROUP BY t.id"
    )


def summary_sql(dialect: str) -> str:
    p = "?" if dialect == "sqlite" else "%s"
    return (
        "SELECT minute_index, leaf, observed_l, eco_l, explanation FROM minute_scores "
        f"WHERE trip_id = {p} ORDER BY minute_index"
    )


# --- one backend --------------------------------------------------------------------------------------------


def run_backend(name: str, url: str, dbapi_connect: Callable[[], object], args, bounds, label: str) -> bool:
    dialect = "sqlite" if url.startswith("sqlite") else "postgresql"
    print(f"== {name}: {label}; {load()}", flush=True)
    date_from, date_to = START, START + timedelta(days=args.days)
    con = dbapi_connect()
    cur = con.cursor()
    statement, both = overview_sql(dialect), bounds + bounds

    def peer() -> list:
        cur.execute(statement, both)
        return cur.fetchall()

    peer_rows = peer()  # warm the caches
    peer_s = best_of(args.repeat, peer)
    print(
        f"(a) plain SQL, the overview's one statement (peer): {peer_s * 1000:.1f} ms ({cpu('peer')})",
        flush=True,
    )
    three = three_statements_sql(dialect)

    def separately() -> None:
        for sql in three:
            cur.execute(sql, both)
            cur.fetchall()

    three_s = best_of(args.repeat, separately)
    print(
        f"    for reference: the same figures as 3 GROUP BY statements {three_s * 1000:.1f} ms "
        f"({three_s / peer_s:.2f}x)",
        flush=True,
    )
    narrow = narrow_select_sql(dialect)

    def narrow_peer() -> None:
        cur.execute(narrow, both)
        cur.fetchall()

    narrow_s = best_of(args.repeat, narrow_peer)
    own = "the service's own statement" if dialect == "sqlite" else "the service's statement on SQLite"
    print(
        f"(a2) plain SQL, {own} (the trips' totals, ungrouped): {narrow_s * 1000:.1f} ms "
        f"({cpu('narrow_peer')})",
        flush=True,
    )

    engine = make_engine(url)
    factory = make_session_factory(engine)
    principal = Principal(kind="user", fleet_id=1, token_id=None, role="manager")
    where = reports.TripFilter(date_from, date_to)
    result = {}
    if dialect == "postgresql":  # the service groups in the server: its statement through the bare driver
        with factory() as session:
            factors = {vid: f for vid, (_, _, f) in reports.vehicle_names(session, 1).items()}
        compiled = reports.grouped_totals_statement(principal, where, reports.GROUP_KEYS, factors).compile(
            dialect=engine.dialect
        )
        grouped_sql, grouped_params = str(compiled), compiled.params

        def grouped_peer() -> None:
            cur.execute(grouped_sql, grouped_params)
            out_rows["grouped"] = cur.fetchall()

        out_rows: dict = {}
        grouped_peer()
        narrow_s = best_of(args.repeat, grouped_peer)
        print(
            f"(a3) the service's own statement (GROUPING SETS, {len(out_rows['grouped'])} rows), bare driver: "
            f"{narrow_s * 1000:.1f} ms ({narrow_s / peer_s:.2f}x the peer; {cpu('grouped_peer')})",
            flush=True,
        )

    def service() -> None:
        with factory() as session:
            result["overview"] = reports.fleet_overview(session, principal, where)

    service_s = best_of(args.repeat, service)
    overview = result["overview"]
    n_trips = args.drivers * args.days
    assert len(overview.drivers) == args.drivers and overview.totals.trips == n_trips
    peer_days = [r for r in peer_rows if r[0] == "day"]
    assert len(peer_rows) == len(overview.drivers) + len(overview.vehicles) + len(overview.days)
    assert overview.totals.green == sum(int(r[3]) for r in peer_days)  # the peer's figures
    assert abs(overview.totals.fuel_l - sum(float(r[7]) for r in peer_days)) < 1e-9 * overview.totals.fuel_l
    print(
        f"(b) services.reports.fleet_overview: {service_s * 1000:.1f} ms ({service_s / peer_s:.2f}x the peer, "
        f"{service_s / narrow_s:.2f}x its own statement; "
        f"{cpu('service')}); "
        f"{len(overview.drivers)} drivers, {len(overview.days)} days, {len(overview.vehicles)} vehicles",
        flush=True,
    )

    password = "bench dashboard password"
    with unit_of_work(factory) as session:
        fleet = tenancy.get_fleet(session, principal)
        email = f"bench-{time.time_ns()}@bench.test"
        user = tenancy.create_user(session, fleet, email, "manager", password=None)
        user.password_hash = hash_password(password)
        token = tenancy.create_token(session, user=user).plaintext
        car = session.get(Vehicle, 1)
        vehicle_token = tenancy.create_token(session, vehicle=car).plaintext
    with factory() as session:
        trip_id = session.scalar(
            reports.trip_totals_query(principal, where).with_only_columns(Trip.id).limit(1)
        )
    engine.dispose()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*httpx2.*")
        from fastapi.testclient import TestClient

    from app.main import create_app

    var = tempfile.TemporaryDirectory(prefix="ecoleaf-bench-dashboard-var-")
    settings = Settings(
        _env_file=None,
        data_dir=Path(var.name),
        database_url=url,
        jobs_inline=True,
        rate_limit_per_minute=0,
        login_attempts_per_minute=0,
    )
    params = {"from": date_from.isoformat(), "to": date_to.isoformat()}
    headers = {"Authorization": f"Bearer {token}"}
    out: dict = {}
    with var, TestClient(create_app(settings)) as client:

        def api() -> None:
            r = client.get("/api/v1/fleet/overview", params=params, headers=headers)
            assert r.status_code == 200, r.text
            out["bytes"] = len(r.content)

        api()
        api_s = best_of(args.repeat, api)

        def summary_api() -> None:
            r = client.get(f"/api/v1/trips/{trip_id}/summary", headers=headers)
            assert r.status_code == 200, r.text
            out["summary"] = r.json()

        summary_api()
        summary_api_s = best_of(args.repeat, summary_api)

        # the pages, signed in through the login form as a browser is
        form = client.get("/login", headers={"Accept": "text/html"})
        csrf = re.search(r'name="csrf_token" value="([^"]+)"', form.text).group(1)
        signed = client.post(
            "/login",
            data={"email": email, "password": password, "csrf_token": csrf},
            headers={"Accept": "text/html"},
            follow_redirects=False,
        )
        assert signed.status_code == 303, signed.text

        def fleet_page() -> None:
            r = client.get("/fleet", params=params, headers={"Accept": "text/html"})
            assert r.status_code == 200 and "Drivers by green share" in r.text, r.text[:500]
            out["fleet_bytes"] = len(r.content)

        fleet_page()
        fleet_page_s = best_of(args.repeat, fleet_page)

        # a one-hour trip scored by the service (its trace and the eco-driver's trajectory stored, as the
        # trip page reads them); its upload time is today, outside the fleet's 30 days
        hour, _ = make_trip("highway", 3600.0, rng=np.random.default_rng(5))
        with tempfile.TemporaryDirectory() as tmp:
            data = write_canonical_csv(hour, Path(tmp) / "hour.csv").read_bytes()
        up = client.post(
            "/api/v1/trips",
            files={"file": ("hour.csv", data, "text/csv")},
            data={"driver_id": "1"},
            headers={"Authorization": f"Bearer {vehicle_token}"},
        )
        assert up.status_code in (200, 202), up.text  # 200: the same bytes as a previous run: its trip
        hour_id = up.json()["id"]
        scored = client.get(f"/api/v1/trips/{hour_id}", headers=headers).json()
        assert scored["status"] == "scored", scored

        def trip_page() -> None:
            r = client.get(f"/trips/{hour_id}", headers={"Accept": "text/html"})
            assert r.status_code == 200 and "Minute by minute" in r.text, r.text[:500]
            out["trip_bytes"] = len(r.content)

        trip_page()
        trip_page_s = best_of(args.repeat, trip_page)
        with factory() as session:
            hour_minutes = session.scalar(
                select(func.count()).select_from(MinuteScore).where(MinuteScore.trip_id == hour_id)
            )
    ok_overview = api_s < OVERVIEW_TARGET_S
    print(
        f"(c) GET /api/v1/fleet/overview: {api_s * 1000:.1f} ms ({api_s / peer_s:.2f}x the peer, "
        f"{api_s / narrow_s:.2f}x the service's statement; {cpu('api')}), "
        f"{out['bytes'] / 1024:.0f} KiB JSON; target < {OVERVIEW_TARGET_S * 1000:.0f} ms: "
        f"{'met' if ok_overview else f'MISSED by {(api_s - OVERVIEW_TARGET_S) * 1000:.0f} ms'}",
        flush=True,
    )

    ok_fleet_page = fleet_page_s < OVERVIEW_TARGET_S
    print(
        f"(c2) GET /fleet (the page, server-side): {fleet_page_s * 1000:.1f} ms ({fleet_page_s / peer_s:.2f}x the "
        f"peer, {fleet_page_s / narrow_s:.2f}x the service's statement; {cpu('fleet_page')}), "
        f"{out['fleet_bytes'] / 1024:.0f} KiB HTML; target < {OVERVIEW_TARGET_S * 1000:.0f} ms: "
        f"{'met' if ok_fleet_page else f'MISSED by {(fleet_page_s - OVERVIEW_TARGET_S) * 1000:.0f} ms'}",
        flush=True,
    )

    scan = minutes_scan_sql(dialect)  # the old statement filtered on coalesce(started_at, created_at)
    t0 = time.perf_counter()
    cur.execute(scan, bounds)
    n_scanned = len(cur.fetchall())
    scan_s = time.perf_counter() - t0
    print(
        f"(d) reference, once: per-trip sums over minute_scores ({n_scanned:,} trips, before stored totals): "
        f"{scan_s * 1000:.0f} ms ({scan_s / peer_s:.0f}x the peer)",
        flush=True,
    )

    summary_stmt = summary_sql(dialect)

    def summary_peer() -> None:
        cur.execute(summary_stmt, (trip_id,))
        out["minute_rows"] = cur.fetchall()

    summary_peer()
    summary_peer_s = best_of(args.repeat, summary_peer)
    engine = make_engine(url)
    factory = make_session_factory(engine)

    def summary_service() -> None:
        with factory() as session:
            out["report"] = reports.trip_report(session, session.get(Trip, trip_id))

    summary_service_s = best_of(args.repeat, summary_service)
    engine.dispose()
    assert len(out["minute_rows"]) == args.minutes_per_day and out["summary"]["trips"] == 1
    ok_summary = summary_api_s < SUMMARY_TARGET_S
    print(
        f"(e) one-hour trip summary ({len(out['minute_rows'])} minute rows): plain SELECT (peer) "
        f"{summary_peer_s * 1000:.2f} ms; services.reports.trip_report {summary_service_s * 1000:.2f} ms "
        f"({summary_service_s / summary_peer_s:.1f}x); GET /api/v1/trips/{{id}}/summary "
        f"{summary_api_s * 1000:.2f} ms ({summary_api_s / summary_peer_s:.1f}x); target < "
        f"{SUMMARY_TARGET_S * 1000:.0f} ms: "
        f"{'met' if ok_summary else f'MISSED by {(summary_api_s - SUMMARY_TARGET_S) * 1000:.0f} ms'}",
        flush=True,
    )

    def trip_page_peer() -> None:
        cur.execute(summary_stmt, (hour_id,))
        out["hour_rows"] = cur.fetchall()

    trip_page_peer()
    trip_page_peer_s = best_of(args.repeat, trip_page_peer)
    assert len(out["hour_rows"]) == hour_minutes >= 59
    ok_trip_page = trip_page_s < SUMMARY_TARGET_S
    print(
        f"(f) GET /trips/{{id}} (the page) of a one-hour trip scored by the service ({hour_minutes} minutes, "
        f"the trace and the eco-driver's trajectory plotted): {trip_page_s * 1000:.1f} ms "
        f"({cpu('trip_page')}), {out['trip_bytes'] / 1024:.0f} KiB HTML; its minute rows alone (peer) "
        f"{trip_page_peer_s * 1000:.2f} ms ({trip_page_s / trip_page_peer_s:.0f}x); target < "
        f"{SUMMARY_TARGET_S * 1000:.0f} ms: "
        f"{'met' if ok_trip_page else f'MISSED by {(trip_page_s - SUMMARY_TARGET_S) * 1000:.0f} ms'}",
        flush=True,
    )
    cur.close()
    con.close()
    print(f"   {load()}", flush=True)
    return ok_overview and ok_fleet_page and ok_summary and ok_trip_page


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drivers", type=int, default=1000)
    parser.add_argument("--days", type=int, default=30)
    parser.add_argument("--minutes-per-day", type=int, default=60)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--db", type=Path, default=None, help="SQLite file to build or reuse")
    parser.add_argument("--postgres", default=os.environ.get("ECOLEAF_TEST_POSTGRES_URL"), help="server URL")
    args = parser.parse_args()
    sizes = f"{args.drivers}x{args.days}x{args.minutes_per_day}_{LAYOUT}"
    n_minutes = args.drivers * args.days * args.minutes_per_day
    label = (
        f"{args.drivers} drivers x {args.days} days x {args.minutes_per_day} min "
        f"({args.drivers * args.days:,} trips, {n_minutes:,} minute rows)"
    )
    when = (START.strftime(STAMP), (START + timedelta(days=args.days)).strftime(STAMP))

    path = args.db or Path(tempfile.gettempdir()) / "ecoleaf-bench-dashboard" / f"fleet-{sizes}.db"
    path.parent.mkdir(parents=True, exist_ok=True)
    marker = path.with_suffix(".sizes")
    if not (path.exists() and marker.exists() and marker.read_text() == sizes):
        path.unlink(missing_ok=True)
        marker.unlink(missing_ok=True)
        t0 = time.perf_counter()
        build_sqlite(path, args.drivers, args.days, args.minutes_per_day)
        marker.write_text(sizes)
        print(f"built {path} in {time.perf_counter() - t0:.0f} s", flush=True)
    else:
        migrate(f"sqlite:///{path}")  # a database kept from an earlier run gets the later migrations
    ok = run_backend("SQLite", f"sqlite:///{path}", lambda: sqlite_peer(path), args, when, label)

    if args.postgres:
        import psycopg

        schema = f"bench_dashboard_{sizes}"
        if not postgres_built(args.postgres, schema, sizes):
            t0 = time.perf_counter()
            build_postgres(args.postgres, schema, args.drivers, args.days, args.minutes_per_day)
            print(f"built PostgreSQL schema {schema} in {time.perf_counter() - t0:.0f} s", flush=True)
        url = postgres_schema_url(args.postgres, schema)
        migrate(url)
        bounds = (START, START + timedelta(days=args.days))
        ok &= run_backend("PostgreSQL", url, lambda: psycopg.connect(_libpq(url)), args, bounds, label)
    else:
        print("PostgreSQL skipped: give --postgres URL or set ECOLEAF_TEST_POSTGRES_URL")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
