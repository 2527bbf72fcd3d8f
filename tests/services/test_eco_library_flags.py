"""Eco-library service: a stored candidate whose law is not to be trusted (oscillating, unstable) is never
merged into the fleet's library, whatever its ratio (issue 10, point 5)."""

from __future__ import annotations

import pytest

from app.db import unit_of_work
from app.engine import car_following
from app.engine.eco_library import EcoEntry
from app.models import Trip
from app.services import eco_library as svc


def _entry(beta, ratio: float) -> EcoEntry:
    t, s0 = car_following.implied_equilibrium(beta)
    return EcoEntry(
        beta=tuple(beta),
        band=2,
        time_gap_s=t,
        standstill_gap_m=s0,
        source="driver:1",
        ratio=ratio,
        n_minutes=1,
    )


def test_untrusted_candidates_stay_out_of_the_library(session_factory, tenant) -> None:
    good = car_following.beta_from_physical(2.0, 3.0, 0.08, 0.45)
    oscillating = car_following.beta_from_physical(0.5, 3.0, 0.5, 0.0)  # T 0.5 s, s0 3 m: plausible; ζ = 0.18
    unstable = car_following.beta_from_gains([-0.3, -0.2, 0.05, 0.1])  # T 1.5 s, s0 3 m; k_v + k_s·T < 0
    with unit_of_work(session_factory) as session:
        trip = Trip(
            fleet_id=tenant.fleet_id,
            vehicle_id=tenant.vehicle_id,
            driver_id=tenant.driver_id,
            status="scored",
            source_format="csv",
            filename="t.csv",
            blob_sha256="f" * 64,
            size_bytes=1,
            duration_s=60.0,
        )
        session.add(trip)
        session.flush()
        svc.replace_trip_candidates(
            session,
            fleet_id=tenant.fleet_id,
            vehicle_class="diesel_mpv",
            trip_id=trip.id,
            candidates=[(0, _entry(good, 0.9)), (1, _entry(oscillating, 0.5)), (2, _entry(unstable, 0.4))],
        )
    with unit_of_work(session_factory) as session:
        lib = svc.load_eco_library(session, tenant.fleet_id, "diesel_mpv")
        assert len(lib.entries) == 1
        assert lib.entries[0].n_minutes == 1 and lib.entries[0].ratio == pytest.approx(0.9)
        assert lib.entries[0].time_gap_s == pytest.approx(2.0)
