"""Benchmark: what the scoring service adds to the pure engine for one stored trip.

Figures (one line each), on a seeded synthetic highway trip with a leader (default 10 minutes):
(a) ``pipeline.score_trip`` on the in-memory trace (the peer: the engine alone);
(b) ``services.scoring.score_stored_trip`` on SQLite (read the stored Parquet, load the fleet's model, the
    driver's statistics and the eco library, run the same engine call, recompute the trip's fuel-model
    statistics, write minute scores, calibrations, statistics, effects and candidates, commit), as a ratio
    to (a);
(c) the same with a fitted fleet LMM (the engine then also builds the fuel dataset for the driver's BLUP);
(d) a re-score of the same trip (replacing its rows), as a ratio to (a).

Run: ``.venv/bin/python bench/scoring_service.py [--minutes 10] [--repeat 3]``
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.blobstore import BlobStore
from app.db import make_engine, make_session_factory, migrate, unit_of_work
from app.engine import lmm, pipeline
from app.engine.synth.panel import THESIS_42, make_panel
from app.engine.synth.traffic import make_trip, write_canonical_csv
from app.ingest import read_trace
from app.services import fuel_models, tenancy
from app.services.scoring import score_stored_trip
from app.services.trips import Storage, accept_upload


def best_of(repeat: int, fn) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="ecoleaf-bench-scoring-"))
    trace, _ = make_trip("highway", 60.0 * args.minutes, rng=np.random.default_rng(3))
    data = write_canonical_csv(trace, work / "trip.csv").read_bytes()
    parsed = read_trace(data, "trip.csv").data
    url = f"sqlite:///{work / 'bench.db'}"
    migrate(url)
    factory = make_session_factory(make_engine(url))
    storage = Storage(blobs=BlobStore(work / "blobs"), trace_dir=work / "traces")
    with unit_of_work(factory) as session:
        fleet = tenancy.create_fleet(session, "Bench")
        car = tenancy.create_vehicle(session, fleet, "van", profile="diesel_mpv")
        driver = tenancy.create_driver(session, fleet, "Ann")
        trip_id = accept_upload(
            session, storage, vehicle=car, data=data, filename="trip.csv", driver=driver
        ).trip.id
        fleet_id = fleet.id

    def service() -> None:
        with unit_of_work(factory) as session:
            score_stored_trip(session, storage, trip_id)

    pipeline.score_trip(parsed, "diesel_mpv")  # warm the numba caches
    service()
    engine_s = best_of(args.repeat, lambda: pipeline.score_trip(parsed, "diesel_mpv"))
    service_s = best_of(args.repeat, service)
    label = f"{args.minutes:g}-minute trip"
    print(f"(a) engine pipeline.score_trip, {label}: {engine_s:.3f} s (peer)")
    print(
        f"(b) service score_stored_trip (SQLite, built-in model): {service_s:.3f} s, "
        f"ratio {service_s / engine_s:.2f} to (a)"
    )
    panel, _ = make_panel(8, 150, rng=np.random.default_rng(8), **THESIS_42)
    fit = lmm.fit_lmm(panel, lmm.MODELS["42"].formula, intervals=False)
    with unit_of_work(factory) as session:
        fuel_models.store_fuel_model(session, fleet_id, fit)
    service()
    engine_lmm_s = best_of(
        args.repeat, lambda: pipeline.score_trip(parsed, "diesel_mpv", fit, None, driver="d")
    )
    lmm_s = best_of(args.repeat, service)
    print(
        f"(c) with a fitted fleet LMM: engine {engine_lmm_s:.3f} s, service {lmm_s:.3f} s, "
        f"ratio {lmm_s / engine_lmm_s:.2f}"
    )
    rescore_s = best_of(1, service)
    print(
        f"(d) one more re-score (replacing the rows): {rescore_s:.3f} s, ratio {rescore_s / engine_lmm_s:.2f} "
        "to the engine with the same model"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
