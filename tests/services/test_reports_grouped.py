"""``reports.grouped_totals`` on both databases (PostgreSQL groups in the server, SQLite in numpy) against sums
recomputed here from the stored trip rows: trips without a driver, a trip dated by its upload time, a trip not
scored yet (no litres), a vehicle of unknown fuel (no CO₂), the filters, every combination of keys."""

from __future__ import annotations

import math
import random
from datetime import UTC, date, datetime, timedelta

import pytest
from sqlalchemy import select

from app.db import unit_of_work
from app.models import Trip, Vehicle
from app.services import reports
from app.services.auth import Principal
from tests.api.report_helpers import M, add_trip

T0 = datetime(2026, 3, 2, 6, 0, tzinfo=UTC)
LEAVES = ("green", "yellow", "red", "unscored")


@pytest.fixture
def trips(session_factory, tenant) -> dict:
    """20 seeded hand-built trips over 5 days on three vehicles (diesel, petrol, a profile of unknown fuel),
    the tenant's two drivers and none; one without a start (dated by its upload time); one queued (no totals)."""
    with unit_of_work(session_factory) as session:
        odd = Vehicle(fleet_id=tenant.fleet_id, name="odd", profile="no_such_profile", vehicle_class="x")
        session.add(odd)
        session.flush()
        odd_id = odd.id
    vehicles = (tenant.vehicle_id, tenant.other_vehicle_id, odd_id)
    drivers = (tenant.driver_id, tenant.other_driver_id, None)
    rnd = random.Random(11)
    for i in range(20):
        minutes = [
            M(leaf) if leaf == "unscored" else M(leaf, 0.05 + 0.05 * rnd.random(), 0.05 + 0.02 * rnd.random())
            for leaf in rnd.choices(LEAVES, k=rnd.randint(1, 6))
        ]
        started = T0 + timedelta(days=i % 5, hours=rnd.randint(0, 12))
        add_trip(
            session_factory,
            tenant,
            vehicle_id=vehicles[i % 3],
            driver_id=drivers[(i // 3) % 3],
            started_at=None if i == 7 else started,
            minutes=minutes,
        )
    with unit_of_work(session_factory) as session:
        session.add(
            Trip(
                fleet_id=tenant.fleet_id,
                vehicle_id=tenant.vehicle_id,
                driver_id=tenant.driver_id,
                status="queued",
                source_format="csv",
                filename="queued.csv",
                blob_sha256="f" * 64,
                size_bytes=1,
                duration_s=60.0,
                started_at=T0 + timedelta(days=1),
            )
        )
    return {"odd": odd_id}


def _expected(session, fleet_id: int, where: reports.TripFilter, key: str) -> dict:
    """{key: (trips, leaf counts, litre sums, CO₂ sums or None)} from the trip rows, in Python."""
    factors = {v.id: reports.co2_factor(v.profile) for v in session.scalars(select(Vehicle))}
    groups: dict = {}
    for t in session.scalars(select(Trip).where(Trip.fleet_id == fleet_id)):
        when = t.started_at or t.created_at
        if (where.date_from and when < where.date_from) or (where.date_to and when >= where.date_to):
            continue
        if where.vehicle_id is not None and t.vehicle_id != where.vehicle_id:
            continue
        k = {"driver": t.driver_id, "vehicle": t.vehicle_id, "day": when.astimezone(UTC).date()}[key]
        if k is None:
            continue
        g = groups.setdefault(k, {"trips": 0, "counts": [0] * 4, "litres": [[] for _ in range(4)], "co2": []})
        g["trips"] += 1
        for i, leaf in enumerate(LEAVES):
            g["counts"][i] += getattr(t, f"minutes_{leaf}")
        litres = (t.scored_fuel_l, t.scored_eco_l, t.saved_l, t.scored_distance_km)
        for i, value in enumerate(litres):
            g["litres"][i].append(value or 0.0)
        factor = factors[t.vehicle_id]
        if factor is not None:
            g["co2"].append((factor * (t.scored_fuel_l or 0.0), factor * (t.saved_l or 0.0)))
    return groups


KEY_SETS = (("driver", "vehicle", "day"), ("day",), ("vehicle", "driver"), ("driver",), ("day", "vehicle"))


def test_grouped_totals_equal_the_sums_of_the_trip_rows(session_factory, tenant, trips) -> None:
    principal = Principal(kind="user", fleet_id=tenant.fleet_id, token_id=None, role="manager")
    filters = [
        reports.TripFilter(),
        reports.TripFilter(T0 + timedelta(days=1), T0 + timedelta(days=4)),
        reports.TripFilter(vehicle_id=trips["odd"]),
    ]
    for where, by in ((w, b) for w in filters for b in KEY_SETS):
        with session_factory() as session:
            got = reports.grouped_totals(session, principal, where, *by)
            assert list(got) == list(by)
            for key in by:
                want = _expected(session, tenant.fleet_id, where, key)
                assert list(got[key]) == sorted(want), (key, where)  # ascending keys, no driverless group
                for k, t in got[key].items():
                    w = want[k]
                    assert (t.trips, t.green, t.yellow, t.red, t.unscored) == (w["trips"], *w["counts"])
                    sums = (t.fuel_l, t.eco_l, t.saved_l, t.distance_km)
                    for value, parts in zip(sums, w["litres"], strict=True):
                        assert value == pytest.approx(math.fsum(parts), rel=1e-12, abs=1e-15)
                    if w["co2"]:
                        assert t.co2_kg == pytest.approx(math.fsum(c for c, _ in w["co2"]), rel=1e-12)
                        assert t.saved_co2_kg == pytest.approx(math.fsum(s for _, s in w["co2"]), rel=1e-12)
                    else:
                        assert t.co2_kg is None and t.saved_co2_kg is None
    with session_factory() as session:
        everything = reports.grouped_totals(session, principal, reports.TripFilter(), "day", "vehicle")
        uploaded = session.scalar(select(Trip.created_at).where(Trip.started_at.is_(None)))
    assert all(isinstance(d, date) for d in everything["day"])
    assert uploaded.astimezone(UTC).date() in everything["day"]  # the trip without a start: its upload day
    assert everything["vehicle"][trips["odd"]].co2_kg is None
    assert sum(t.trips for t in everything["vehicle"].values()) == 21  # the queued trip counts, with zeros
