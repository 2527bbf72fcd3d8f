"""Retiring eco-library entries: not loaded into the engine library, and kept retired when the trip is re-scored."""

from __future__ import annotations

from sqlalchemy import select

from app.db import unit_of_work
from app.engine import car_following
from app.engine.eco_library import EcoEntry, eco_beta_for
from app.models import EcoLibraryEntry, Trip
from app.services import eco_library as svc
from app.services.auth import Principal


def _entry(source: str, band: int, ratio: float) -> EcoEntry:
    beta = eco_beta_for(2.4, 2.0, k_gap_per_s2=0.08, k_speed_per_s=0.45)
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


def test_retired_minutes_stay_retired_across_rescoring(session_factory, tenant) -> None:
    admin = Principal(kind="user", fleet_id=tenant.fleet_id, token_id=None, role="admin")
    candidates = [(i, _entry("driver:1", 2, 0.8 + 0.01 * i)) for i in range(4)]
    with unit_of_work(session_factory) as session:
        trip = Trip(
            fleet_id=tenant.fleet_id,
            vehicle_id=tenant.vehicle_id,
            status="scored",
            source_format="csv",
            filename="t.csv",
            blob_sha256="e" * 64,
            size_bytes=1,
            duration_s=240.0,
        )
        session.add(trip)
        session.flush()
        stored = svc.replace_trip_candidates(
            session,
            fleet_id=tenant.fleet_id,
            vehicle_class="diesel_mpv",
            trip_id=trip.id,
            candidates=candidates,
        )
        assert stored == len(candidates)
        rows = session.scalars(select(EcoLibraryEntry).order_by(EcoLibraryEntry.source_minute)).all()
        trip_id = trip.id
        assert svc.load_eco_library(session, tenant.fleet_id, "diesel_mpv").entries[0].n_minutes == 4
        svc.set_retired(session, admin, rows[1].id, True)
        library = svc.load_eco_library(session, tenant.fleet_id, "diesel_mpv")
        assert [e.n_minutes for e in library.entries] == [3]
        assert library.entries[0].ratio == (0.80 + 0.82 + 0.83) / 3
    with unit_of_work(session_factory) as session:
        when = session.get(EcoLibraryEntry, rows[1].id).retired_at
        # scoring the trip again replaces its rows (new ids): minute 1 keeps its retirement
        svc.replace_trip_candidates(
            session,
            fleet_id=tenant.fleet_id,
            vehicle_class="diesel_mpv",
            trip_id=trip_id,
            candidates=candidates,
        )
    with session_factory() as session:
        stored = session.scalars(select(EcoLibraryEntry).order_by(EcoLibraryEntry.source_minute)).all()
        assert [e.source_minute for e in stored] == [0, 1, 2, 3]
        assert [e.retired_at for e in stored] == [None, when, None, None]
        assert [
            e.n_minutes for e in svc.load_eco_library(session, tenant.fleet_id, "diesel_mpv").entries
        ] == [3]
