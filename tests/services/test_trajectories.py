"""The eco-driver's trajectory the scoring job stores beside the trace: written and replaced when a trip is
scored, read for the plots, removed with the trip, and an orphan for gc-blobs once its trip is gone (never
while the trip exists)."""

from __future__ import annotations

import os
import time

import numpy as np
import pandas as pd
import pytest

from app.blobstore import BlobStore
from app.db import unit_of_work
from app.engine.pipeline import score_trip
from app.engine.synth.traffic import make_trip, write_canonical_csv
from app.models import Driver, Trip, Vehicle
from app.services import trajectories, trips
from app.services.auth import Principal
from app.services.scoring import score_stored_trip

HOUR_S = 3600.0


@pytest.fixture
def storage(settings) -> trips.Storage:
    return trips.Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)


@pytest.fixture(scope="module")
def trip_csv(tmp_path_factory) -> bytes:
    trace, _ = make_trip("rural", 150.0, rng=np.random.default_rng(5))
    return write_canonical_csv(trace, tmp_path_factory.mktemp("t") / "rural.csv").read_bytes()


def _scored(session_factory, storage, tenant, data: bytes) -> int:
    with unit_of_work(session_factory) as session:
        car = session.get(Vehicle, tenant.vehicle_id)
        driver = session.get(Driver, tenant.driver_id)
        trip_id = trips.accept_upload(
            session, storage, vehicle=car, data=data, filename="t.csv", driver=driver
        ).trip.id
    with unit_of_work(session_factory) as session:
        score_stored_trip(session, storage, trip_id)
    return trip_id


def test_scoring_stores_the_eco_trajectory_the_engine_simulated(session_factory, storage, tenant, trip_csv):
    trip_id = _scored(session_factory, storage, tenant, trip_csv)
    stored = trajectories.read_eco_trajectory(storage, trip_id)
    trace = pd.read_parquet(storage.trace_path(trip_id))
    expected = score_trip(trace, "diesel_mpv").eco  # the same trace, the default model: the same simulation
    assert storage.eco_path(trip_id).name == f"{trip_id}.eco.parquet"
    assert list(stored.columns) == list(trajectories.ECO_COLUMNS) and stored.index.name == "t_s"
    np.testing.assert_allclose(stored.index.to_numpy(), expected.t_s, rtol=0, atol=1e-9)
    for name in trajectories.ECO_COLUMNS:  # stored as float32
        np.testing.assert_allclose(stored[name].to_numpy(), getattr(expected, name), rtol=1e-6, atol=1e-3)
    with session_factory() as session:
        trip = session.get(Trip, trip_id)
        view = trajectories.load_trip_trajectory(session, storage, trip)
    assert view.eco is not None and view.eco_note is None
    assert np.nanmax(view.eco["speed_mps"]) > 5.0

    before = storage.eco_path(trip_id).stat().st_mtime_ns
    time.sleep(0.01)
    with unit_of_work(session_factory) as session:  # re-scoring replaces it
        score_stored_trip(session, storage, trip_id)
    assert storage.eco_path(trip_id).stat().st_mtime_ns > before


def test_the_eco_trajectory_goes_with_its_trip_and_only_then(session_factory, storage, tenant, trip_csv):
    trip_id = _scored(session_factory, storage, tenant, trip_csv)
    eco = storage.eco_path(trip_id)
    old = time.time() - 2 * HOUR_S
    for path in (eco, storage.trace_path(trip_id)):
        os.utime(path, (old, old))
    stray = storage.trace_dir / "9999.eco.parquet"  # the eco file of a trip that no longer exists
    stray.write_bytes(b"x")
    os.utime(stray, (old, old))
    with session_factory() as session:
        found = trips.find_orphan_files(session, storage, HOUR_S)
    assert [(f.path, f.kind) for f in found.files] == [(stray, "trace")]  # the scored trip's own are kept

    admin = Principal(kind="user", fleet_id=tenant.fleet_id, token_id=None, role="admin")
    with unit_of_work(session_factory) as session:
        trips.delete_trip(session, storage, admin, trip_id)
    assert not eco.exists() and not storage.trace_path(trip_id).exists()
