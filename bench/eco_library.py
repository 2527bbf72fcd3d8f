"""Benchmark: a scoring job's eco library, kept per database engine, against loading it whole every time.

A fleet's library grows with every scored trip (each minute that beat the eco-driver is a row). The peer is
what every scoring job did before: read all of the fleet's rows in use and merge them
(``EcoLibrary.with_candidates``): the same function on an engine that has nothing kept yet. ecoleaf's :func:`app.services.eco_library.load_eco_library` keeps the merged
library and reads only the rows added since (one aggregate query tells unchanged, grown or changed). Measured
on SQLite with ``--trips`` trips of ``--per-trip`` candidate rows each: the whole load, and the kept library
after one more trip's rows (what the next job finds), as a ratio.

Run: ``.venv/bin/python bench/eco_library.py [--trips 100 1000] [--per-trip 20] [--repeat 5]``
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sqlalchemy import select

from app.db import make_engine, make_session_factory, migrate, unit_of_work
from app.engine import car_following
from app.engine.eco_library import EcoEntry, EcoLibrary, eco_beta_for
from app.models import Trip
from app.services import eco_library as svc
from app.services import tenancy


def _entry(k: int) -> EcoEntry:
    beta = eco_beta_for(1.5 + 0.01 * (k % 50), 2.0, k_gap_per_s2=0.08, k_speed_per_s=0.45)
    t_gap, s0 = car_following.implied_equilibrium(beta)
    return EcoEntry(tuple(beta), k % 4, t_gap, s0, f"driver:{k % 7}", 0.8 + 0.001 * (k % 100), 1)


def _add_trip(session, fleet_id: int, vehicle_id: int, n: int, per_trip: int) -> None:
    trip = Trip(fleet_id=fleet_id, vehicle_id=vehicle_id, status="scored", source_format="csv",
                filename=f"{n}.csv", blob_sha256=f"{n:064d}", size_bytes=1, duration_s=3600.0)  # fmt: skip
    session.add(trip)
    session.flush()
    svc.replace_trip_candidates(
        session,
        fleet_id=fleet_id,
        vehicle_class="diesel_mpv",
        trip_id=trip.id,
        candidates=[(m, _entry(n * per_trip + m)) for m in range(per_trip)],
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trips", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--per-trip", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    for trips in args.trips:
        work = Path(tempfile.mkdtemp(prefix="ecoleaf-bench-eco-library-"))
        url = f"sqlite:///{work / 'bench.db'}"
        migrate(url)
        factory = make_session_factory(make_engine(url))
        with unit_of_work(factory) as session:
            fleet = tenancy.create_fleet(session, "Bench")
            car = tenancy.create_vehicle(session, fleet, "van", profile="diesel_mpv")
            fleet_id, vehicle_id = fleet.id, car.id
            for n in range(trips):
                _add_trip(session, fleet_id, vehicle_id, n, args.per_trip)

        def load(session_factory, fleet_id=fleet_id, exclude=None) -> EcoLibrary:
            with session_factory() as session:
                return svc.load_eco_library(session, fleet_id, "diesel_mpv", exclude_trip_id=exclude)

        load(factory)  # the library kept for this process's engine, as after the previous job
        t_whole, t_kept = [], []
        for r in range(args.repeat):
            with unit_of_work(factory) as session:  # the trip scored since: its rows are new
                _add_trip(session, fleet_id, vehicle_id, trips + r, args.per_trip)
            fresh = make_session_factory(
                make_engine(url)
            )  # the peer: an engine with nothing kept, a whole load
            with fresh() as session:
                session.connection()  # connected outside the timing, as the kept one is
            t0 = time.process_time()
            got = load(factory)
            t1 = time.process_time()
            want = load(fresh)
            t2 = time.process_time()
            fresh.kw["bind"].dispose()
            t_kept.append(t1 - t0)
            t_whole.append(t2 - t1)
            assert [(e.source, e.band, e.n_minutes) for e in got.entries] == [
                (e.source, e.band, e.n_minutes) for e in want.entries
            ]
        rows = (trips + args.repeat) * args.per_trip
        w, k = min(t_whole), min(t_kept)
        print(f"{trips} trips ({rows} rows): whole load (peer) {1000 * w:.1f} ms CPU, kept + one trip's "
              f"{args.per_trip} new rows {1000 * k:.2f} ms CPU; ratio {k / w:.3f}")  # fmt: skip
        # a re-score: the library without the trip's own rows, then its rows replaced (the next job's load)
        t_whole, t_kept = [], []
        for r in range(args.repeat):
            with factory() as session:
                trip_id = session.scalar(select(Trip.id).where(Trip.filename == f"{r}.csv"))
            fresh = make_session_factory(make_engine(url))
            with fresh() as session:
                session.connection()
            t0 = time.process_time()
            load(factory, exclude=trip_id)
            with unit_of_work(factory) as session:  # the re-score's new rows for the trip
                svc.replace_trip_candidates(session, fleet_id=fleet_id, vehicle_class="diesel_mpv", trip_id=trip_id,
                                            candidates=[(m, _entry(m + 7)) for m in range(args.per_trip)])  # fmt: skip
            t1 = time.process_time()
            load(factory)
            t2 = time.process_time()
            load(fresh, exclude=trip_id)  # the peer: nothing kept
            t3 = time.process_time()
            fresh.kw["bind"].dispose()
            t_kept.append((t1 - t0) + (t2 - t1))
            t_whole.append(t3 - t2)
        w, k = min(t_whole), min(t_kept)
        print(f"{trips} trips: a re-score's library (without its own rows) and the next job's after its rows were "
              f"replaced: kept {1000 * k:.2f} ms CPU (the replacement's own statements included), whole load (peer) "
              f"{1000 * w:.1f} ms; ratio {k / w:.3f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
