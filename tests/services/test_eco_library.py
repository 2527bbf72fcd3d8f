"""Eco-library service: stored candidate rows become the engine library of a fleet and vehicle class."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from sqlalchemy import select

from app.db import unit_of_work
from app.engine import car_following
from app.engine.eco_library import DEFAULT_ECO_LIBRARY, EcoEntry, eco_beta_for
from app.models import EcoLibraryEntry, Trip, utcnow
from app.services import eco_library as svc


def _entry(time_gap_s: float, band: int, ratio: float, source: str = "driver:1") -> EcoEntry:
    beta = eco_beta_for(time_gap_s, 2.0, k_gap_per_s2=0.08, k_speed_per_s=0.45)
    t, s0 = car_following.implied_equilibrium(beta)
    return EcoEntry(
        beta=tuple(beta),
        band=band,
        time_gap_s=t,
        standstill_gap_m=s0,
        source=source,
        ratio=ratio,
        n_minutes=1,
    )


def _trip(session, tenant, sha: str) -> int:
    trip = Trip(
        fleet_id=tenant.fleet_id,
        vehicle_id=tenant.vehicle_id,
        driver_id=tenant.driver_id,
        status="scored",
        source_format="csv",
        filename="t.csv",
        blob_sha256=sha,
        size_bytes=1,
        duration_s=60.0,
    )
    session.add(trip)
    session.flush()
    return trip.id


def test_band_labels() -> None:
    assert [svc.band_label(b) for b in range(4)] == ["0-30", "30-60", "60-90", "90+"]
    with pytest.raises(ValueError, match="band"):
        svc.band_label(4)


def test_candidates_become_the_fleet_library_and_replace_per_trip(
    session_factory, tenant, other_tenant
) -> None:
    with unit_of_work(session_factory) as session:
        t1, t2, t3 = (_trip(session, tenant, c * 64) for c in "abc")
        # trip 1: three minutes of one driver in the 60-90 km/h band (enough support), trip 2: one more
        svc.replace_trip_candidates(
            session,
            fleet_id=tenant.fleet_id,
            vehicle_class="diesel_mpv",
            trip_id=t1,
            candidates=[(0, _entry(2.4, 2, 0.90)), (1, _entry(2.6, 2, 0.80)), (2, _entry(2.5, 2, 0.85))],
        )
        svc.replace_trip_candidates(
            session,
            fleet_id=tenant.fleet_id,
            vehicle_class="diesel_mpv",
            trip_id=t2,
            candidates=[(4, _entry(2.3, 2, 0.95))],
        )
        # another vehicle class does not leak in
        svc.replace_trip_candidates(
            session,
            fleet_id=tenant.fleet_id,
            vehicle_class="petrol_compact",
            trip_id=t3,
            candidates=[(0, _entry(3.0, 2, 0.5))],
        )
    with unit_of_work(session_factory) as session:
        rows = session.scalars(select(EcoLibraryEntry).order_by(EcoLibraryEntry.id)).all()
        assert [(r.source_trip_id, r.source_minute, r.speed_band) for r in rows] == [
            (t1, 0, "60-90"),
            (t1, 1, "60-90"),
            (t1, 2, "60-90"),
            (t2, 4, "60-90"),
            (t3, 0, "60-90"),
        ]
        lib = svc.load_eco_library(session, tenant.fleet_id, "diesel_mpv")
        assert len(lib.entries) == 1
        merged = lib.entries[0]
        assert merged.n_minutes == 4 and merged.source == "driver:1"
        assert merged.ratio == pytest.approx((0.90 + 0.80 + 0.85 + 0.95) / 4, rel=1e-12)
        betas = np.array([_entry(t, 2, 0.9).beta for t in (2.4, 2.6, 2.5, 2.3)])
        assert_allclose(merged.beta, betas.mean(axis=0), rtol=1e-12)
        # supported (>= 3 minutes): selected for its band and the neighbours, defaults elsewhere
        assert lib.select(75.0) == merged and lib.select(45.0) == merged
        assert lib.select(15.0) == DEFAULT_ECO_LIBRARY.select(15.0)
        # leaving trip 1 out (it is being re-scored): one minute of support, the default is used
        without = svc.load_eco_library(session, tenant.fleet_id, "diesel_mpv", exclude_trip_id=t1)
        assert without.entries[0].n_minutes == 1
        assert without.select(75.0) == DEFAULT_ECO_LIBRARY.select(75.0)
        assert svc.load_eco_library(session, other_tenant.fleet_id, "diesel_mpv").entries == ()
        petrol = svc.load_eco_library(session, tenant.fleet_id, "petrol_compact").entries
        assert [e.time_gap_s for e in petrol] == [pytest.approx(3.0)]
        # re-scoring trip 1 with fewer candidates replaces its rows
        svc.replace_trip_candidates(
            session,
            fleet_id=tenant.fleet_id,
            vehicle_class="diesel_mpv",
            trip_id=t1,
            candidates=[(3, _entry(2.0, 1, 0.7)), (5, _entry(2.0, 1, math.nan))],
        )
    with session_factory() as session:
        rows = session.scalars(select(EcoLibraryEntry).order_by(EcoLibraryEntry.id)).all()
        assert sorted((r.source_trip_id, r.source_minute) for r in rows) == [(t1, 3), (t2, 4), (t3, 0)]
        entry = svc.entry_of_row(next(r for r in rows if r.source_trip_id == t1))
        assert entry == _entry(2.0, 1, 0.7)


def _key(entry: EcoEntry) -> tuple[str, int]:
    return entry.source, entry.band


def test_the_kept_library_equals_a_whole_load_as_rows_arrive_retire_and_are_replaced(
    session_factory, tenant, monkeypatch
) -> None:
    """load_eco_library keeps each library and reads only the rows that came since, taking out those that went;
    whatever happened to the rows, it answers what a whole load of them answers."""
    whole_loads = []
    rows = svc._rows

    def counted(session, *where):
        out = rows(session, *where)
        whole_loads.append(len(where) == 3)  # the rows in use, with no id bound
        return out

    monkeypatch.setattr(svc, "_rows", counted)

    def whole(session) -> tuple:
        fresh = svc.EcoLibrary(fleet=str(tenant.fleet_id), vehicle_class="diesel_mpv")
        in_use = session.scalars(
            select(EcoLibraryEntry).where(EcoLibraryEntry.retired_at.is_(None)).order_by(EcoLibraryEntry.id)
        )
        return fresh.with_candidates(svc.entry_of_row(r) for r in in_use).entries

    def check(session) -> None:  # the same entries (their order only breaks exact ties in select)
        got = sorted(svc.load_eco_library(session, tenant.fleet_id, "diesel_mpv").entries, key=_key)
        want = sorted(whole(session), key=_key)
        assert [(e.source, e.band, e.n_minutes) for e in got] == [
            (e.source, e.band, e.n_minutes) for e in want
        ]
        for g, w in zip(got, want, strict=True):
            assert_allclose(g.beta, w.beta, rtol=1e-12)
            assert g.ratio == pytest.approx(w.ratio, rel=1e-12)

    def add(session, trip_id: int, minutes: range, source: str, band: int = 2) -> None:
        entries = [(m, _entry(2.0 + 0.1 * m, band, 0.7 + 0.02 * m, source)) for m in minutes]
        svc.replace_trip_candidates(
            session, fleet_id=tenant.fleet_id, vehicle_class="diesel_mpv", trip_id=trip_id, candidates=entries
        )

    with unit_of_work(session_factory) as session:
        t1, t2, t3 = (_trip(session, tenant, c * 64) for c in "def")
        add(session, t1, range(3), "driver:1")
    with unit_of_work(session_factory) as session:
        check(session)
        assert whole_loads == [True]
        check(session)  # unchanged: the kept library, no rows read
        assert whole_loads == [True]
        add(session, t2, range(4), "driver:2", band=3)
        add(session, t3, range(2), "driver:1")
        check(session)  # grown: only the new rows read, merged into the kept entries
        assert whole_loads == [True, False]
        entry = session.scalars(select(EcoLibraryEntry).where(EcoLibraryEntry.source_trip_id == t2)).first()
        entry.retired_at = utcnow()
        session.flush()
        check(session)  # a retirement: the row taken out of the kept library
        entry.retired_at = None
        session.flush()
        check(session)  # restored: merged in again
        add(session, t1, range(1), "driver:1")  # trip 1 re-scored with fewer candidates: rows gone and new
        check(session)
        assert sum(whole_loads) == 1  # the first load only
        # a re-score of trip 2 is scored without its own rows, as a whole load of the others gives it
        fresh = svc.EcoLibrary(fleet=str(tenant.fleet_id), vehicle_class="diesel_mpv")
        others = session.scalars(
            select(EcoLibraryEntry)
            .where(EcoLibraryEntry.retired_at.is_(None), EcoLibraryEntry.source_trip_id != t2)
            .order_by(EcoLibraryEntry.id)
        )
        want = fresh.with_candidates(svc.entry_of_row(r) for r in others).entries
        got = svc.load_eco_library(session, tenant.fleet_id, "diesel_mpv", exclude_trip_id=t2).entries
        assert sorted((e.source, e.band, e.n_minutes) for e in got) == sorted(
            (e.source, e.band, e.n_minutes) for e in want
        )
        by_key = {(e.source, e.band): e for e in want}
        for g in got:
            assert_allclose(g.beta, by_key[(g.source, g.band)].beta, rtol=1e-12)
        assert sum(whole_loads) == 1


def test_a_jobs_check_of_its_kept_library_reads_an_index_only(session_factory, tenant) -> None:
    """The aggregate (and the ids in use) a scoring job reads to bring its kept library up to date come from
    ``ix_eco_library_entries_in_use`` alone (migration 0012): SQLite's covering index, PostgreSQL's index-only
    scan; not every row of the fleet's library."""
    from sqlalchemy import event, text

    with unit_of_work(session_factory) as session:
        trips = [_trip(session, tenant, f"{k:064x}") for k in range(3)]
        for k, trip_id in enumerate(trips):
            svc.replace_trip_candidates(
                session,
                fleet_id=tenant.fleet_id,
                vehicle_class="diesel_mpv",
                trip_id=trip_id,
                candidates=[(m, _entry(1.5 + 0.1 * m, m % 4, 0.8)) for m in range(4 * k, 4 * k + 4)],
            )
    statements = []
    engine = session_factory.kw["bind"]

    def seen(conn, cursor, statement, parameters, context, executemany):
        if "eco_library_entries" in statement and "beta" not in statement:  # not the rows' own read
            statements.append((statement, parameters))

    with session_factory() as session:
        svc.load_eco_library(session, tenant.fleet_id, "diesel_mpv")  # kept from here on
    with unit_of_work(session_factory) as session:  # one trip's rows replaced: the ids in use are read too
        svc.replace_trip_candidates(
            session,
            fleet_id=tenant.fleet_id,
            vehicle_class="diesel_mpv",
            trip_id=trips[0],
            candidates=[(0, _entry(2.5, 1, 0.7))],
        )
    event.listen(engine, "before_cursor_execute", seen)
    try:
        with session_factory() as session:
            svc.load_eco_library(session, tenant.fleet_id, "diesel_mpv", exclude_trip_id=trips[1])
    finally:
        event.remove(engine, "before_cursor_execute", seen)
    assert len(statements) >= 3, statements  # the aggregate, the ids in use, the re-scored trip's own ids
    with engine.connect() as conn:
        raw = conn.connection.driver_connection
        for statement, parameters in statements:
            if engine.dialect.name == "sqlite":
                plan = " ".join(
                    str(row[-1]) for row in raw.execute(f"EXPLAIN QUERY PLAN {statement}", parameters)
                )
                assert "USING COVERING INDEX ix_eco_library_entries_in_use" in plan, (statement, plan)
            else:  # a test's few rows are read faster without any index: as a large table's would be
                conn.execute(text("SET enable_seqscan = off"))
                plan = " ".join(row[0] for row in raw.execute(f"EXPLAIN {statement}", parameters))
                assert "Index Only Scan using ix_eco_library_entries_in_use" in plan, (statement, plan)
