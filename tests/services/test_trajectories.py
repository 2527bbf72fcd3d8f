"""The eco-driver's trajectory the scoring job stores beside the trace: written and replaced when a trip is
scored, read for the plots, removed with the trip, and an orphan for gc-blobs once its trip is gone (never
while the trip exists)."""

from __future__ import annotations

import io
import logging
import os
import time

import numpy as np
import pandas as pd
import pytest

from app.blobstore import BlobStore
from app.db import unit_of_work
from app.engine.pipeline import score_trip
from app.engine.synth.traffic import make_trip, write_canonical_csv
from app.errors import CorruptFile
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
    stored = pd.read_parquet(storage.eco_path(trip_id))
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


def test_a_damaged_eco_trajectory_is_reported_not_plotted(session_factory, storage, tenant, trip_csv, caplog):
    trip_id = _scored(session_factory, storage, tenant, trip_csv)
    path = storage.eco_path(trip_id)
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= (
        0x55  # one byte of a data page: snappy still decodes, only the page's CRC-32 differs
    )
    path.write_bytes(bytes(data))
    with session_factory() as session:  # a bin width of its own: computed from the files, not the stored view
        view = trajectories.load_trip_trajectory(session, storage, session.get(Trip, trip_id), step_s=1.0)
    assert view.eco is None and "damaged" in view.eco_note and "re-score" in view.eco_note
    assert np.nanmax(view.observed["speed_mps"]) > 5.0  # the observed signals are still there
    assert any("damaged" in r.getMessage() and r.levelname == "ERROR" for r in caplog.records)
    with unit_of_work(session_factory) as session:  # re-scoring rebuilds it
        score_stored_trip(session, storage, trip_id)
    with session_factory() as session:
        view = trajectories.load_trip_trajectory(session, storage, session.get(Trip, trip_id))
    assert view.eco is not None and view.eco_note is None


def test_the_eco_trajectory_goes_with_its_trip_and_only_then(session_factory, storage, tenant, trip_csv):
    trip_id = _scored(session_factory, storage, tenant, trip_csv)
    eco = storage.eco_path(trip_id)
    old = time.time() - 2 * HOUR_S
    own = storage.trip_files(trip_id)
    for path in own:
        os.utime(path, (old, old))
    strays = [storage.trace_dir / f"9999.{kind}parquet" for kind in ("eco.", "view.")]  # of a trip now gone
    foreign = (
        storage.trace_dir / "9999.eco.view.parquet"
    )  # not named as the store names its files: left alone
    for stray in (*strays, foreign):
        stray.write_bytes(b"x")
        os.utime(stray, (old, old))
    with session_factory() as session:
        found = trips.find_orphan_files(session, storage, HOUR_S)
    assert [(f.path, f.kind) for f in found.files] == [
        (s, "trace") for s in strays
    ]  # the trip's own are kept

    admin = Principal(kind="user", fleet_id=tenant.fleet_id, token_id=None, role="admin")
    with unit_of_work(session_factory) as session:
        trips.delete_trip(session, storage, admin, trip_id)
    assert eco in own and not any(path.exists() for path in own)


def _groupby_mean(t_s: np.ndarray, columns: dict, step_s: float, n_bins: int) -> dict:
    """The bins as pandas computes them: the mean of each bin's samples (NaN skipped), NaN for an empty bin."""
    frame = pd.DataFrame(columns).assign(_bin=np.floor(t_s / step_s))
    frame = frame[(frame["_bin"] >= 0) & (frame["_bin"] < n_bins)]
    means = frame.groupby("_bin").mean().reindex(np.arange(n_bins, dtype=float))
    return {name: means[name].to_numpy(dtype=float) for name in columns}


@pytest.mark.parametrize("seed", range(5))
def test_binning_is_the_groupby_mean_of_pandas(seed):
    rng = np.random.default_rng(seed)
    n, step_s, n_bins = 5000, 2.0, 400
    t_s = rng.uniform(
        -20.0, 2.0 * n_bins + 20.0, n
    )  # unordered, some before the first and after the last bin
    t_s[rng.random(n) < 0.01] = np.nan  # a sample without a time is in no bin
    t_s[(t_s > 100.0) & (t_s < 160.0)] = 90.0  # bins 50 to 79 empty: a pause
    columns = {
        "complete": rng.normal(30.0, 10.0, n),
        "gappy": np.where(rng.random(n) < 0.3, np.nan, rng.normal(size=n)),
        "mostly_missing": np.where(rng.random(n) < 0.97, np.nan, rng.normal(size=n)),
        "never": np.full(n, np.nan),
        "ints": rng.integers(0, 5000, n).astype(float),
        "infinite": np.where(rng.random(n) < 0.002, np.inf, rng.normal(size=n)),
    }
    got = trajectories._binned(t_s, columns, step_s, n_bins)
    expected = _groupby_mean(t_s, columns, step_s, n_bins)
    assert list(got) == list(columns)
    for name in columns:
        assert got[name].shape == (n_bins,)
        np.testing.assert_allclose(
            got[name], expected[name], rtol=1e-12, atol=0, equal_nan=True, err_msg=name
        )
    assert np.isnan(got["complete"][50:80]).all() and np.isnan(got["never"]).all()
    assert trajectories._binned(t_s, {}, step_s, n_bins) == {}


def test_the_plots_decode_only_their_columns_of_a_checked_trace(session_factory, storage, tenant, trip_csv):
    trip_id = _scored(session_factory, storage, tenant, trip_csv)
    with session_factory() as session:
        trip = session.get(Trip, trip_id)
        whole = storage.read_trace(trip)
        some = storage.read_trace(
            trip, ["speed_mps", "no_such_signal", "rpm"]
        )  # one the trace lacks: left out
        assert list(some.columns) == ["speed_mps", "rpm"]
        pd.testing.assert_frame_equal(some, whole[["speed_mps", "rpm"]])
        assert storage.read_trace(trip, []).index.equals(whole.index)

        full = trajectories.load_trip_trajectory(session, storage, trip)
        plotted = trajectories.load_trip_trajectory(session, storage, trip, eco_columns=("speed_mps", "rpm"))
        assert list(full.eco) == list(trajectories.ECO_COLUMNS) and list(plotted.eco) == ["speed_mps", "rpm"]
        for name in plotted.eco:
            np.testing.assert_array_equal(plotted.eco[name], full.eco[name])
        eco = pd.read_parquet(storage.eco_path(trip_id))  # through pandas, independently of the page
        expected = _groupby_mean(
            eco.index.to_numpy(dtype=float),
            {c: eco[c].to_numpy(dtype=float) for c in trajectories.ECO_COLUMNS},
            full.step_s,
            full.t_s.size,
        )
        for name in trajectories.ECO_COLUMNS:
            np.testing.assert_allclose(
                full.eco[name], expected[name], rtol=1e-12, equal_nan=True, err_msg=name
            )
        observed = trajectories.observed_signals(whole, "diesel_mpv")
        expected = _groupby_mean(whole.index.to_numpy(dtype=float), observed, full.step_s, full.t_s.size)
        assert list(full.observed) == list(expected)
        for name in expected:
            np.testing.assert_allclose(full.observed[name], expected[name], rtol=1e-12, equal_nan=True)

        path = storage.trace_path(trip_id)  # the whole file is still checked against its SHA-256
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))
        with pytest.raises(CorruptFile):
            storage.read_trace(trip, ["speed_mps"])
        with pytest.raises(CorruptFile):  # a bin width of its own reads the trace
            trajectories.load_trip_trajectory(session, storage, trip, step_s=full.step_s)

        path.unlink()  # no trace any more: the raw upload is read again, with the vehicle's options
        again = trajectories.load_trip_trajectory(session, storage, trip, step_s=full.step_s)
        assert list(again.observed) == list(full.observed)
        for name in full.observed:
            np.testing.assert_allclose(again.observed[name], full.observed[name], rtol=1e-6, equal_nan=True)


def test_the_trip_pages_view_is_the_trajectory_computed_from_the_files(
    session_factory, storage, tenant, trip_csv
):
    trip_id = _scored(session_factory, storage, tenant, trip_csv)
    path = storage.view_path(trip_id)
    assert path.name == f"{trip_id}.view.parquet" and path.exists()
    with session_factory() as session:
        trip = session.get(Trip, trip_id)
        stored = trajectories.load_trip_trajectory(session, storage, trip)
        step_s = trajectories.auto_step_s(float(storage.read_trace(trip).index[-1]))
        computed = trajectories.load_trip_trajectory(session, storage, trip, step_s=step_s)
        assert stored.step_s == computed.step_s == step_s and stored.eco_note is computed.eco_note is None
        np.testing.assert_array_equal(stored.t_s, computed.t_s)
        assert list(stored.observed) == list(computed.observed) and list(stored.eco) == list(computed.eco)
        for name in computed.observed:  # binned in the job from the trace in memory: the same numbers
            np.testing.assert_allclose(
                stored.observed[name], computed.observed[name], rtol=1e-12, equal_nan=True
            )
        for name in computed.eco:  # and from the eco-driver's arrays as rounded into the stored float32 file
            np.testing.assert_allclose(stored.eco[name], computed.eco[name], rtol=1e-12, equal_nan=True)
        some = trajectories.load_trip_trajectory(session, storage, trip, eco_columns=("rpm",))
        assert list(some.eco) == ["rpm"]
        np.testing.assert_array_equal(some.eco["rpm"], stored.eco["rpm"])

        storage.trace_path(
            trip_id
        ).unlink()  # the page no longer needs the trace (nor the raw upload's parse)
        storage.blobs.delete(trip.blob_sha256)
        assert (
            trajectories.load_trip_trajectory(session, storage, trip).observed.keys()
            == stored.observed.keys()
        )
        with pytest.raises(trips.NotFound):  # any other bin width does
            trajectories.load_trip_trajectory(session, storage, trip, step_s=2.0)

        trip.trace_sha256 = "0" * 64  # a view binned from another trace is not used
        with pytest.raises(trips.NotFound):
            trajectories.load_trip_trajectory(session, storage, trip)


def test_a_damaged_view_is_not_used(session_factory, storage, tenant, trip_csv, caplog):
    caplog.set_level(logging.ERROR, logger=trajectories.log.name)  # an earlier test may have raised it
    trip_id = _scored(session_factory, storage, tenant, trip_csv)
    path = storage.view_path(trip_id)
    good = path.read_bytes()
    for damage in (lambda b: b[: len(b) // 2], lambda b: b[:200] + bytes([b[200] ^ 0x55]) + b[201:]):
        path.write_bytes(damage(good))  # cut short (no footer), or one byte of the first data page changed
        caplog.clear()
        with session_factory() as session:
            trip = session.get(Trip, trip_id)
            got = trajectories.load_trip_trajectory(session, storage, trip)
            path.write_bytes(good)
            expected = trajectories.load_trip_trajectory(session, storage, trip)
        assert any("view is damaged" in r.getMessage() and r.levelname == "ERROR" for r in caplog.records)
        for name in expected.observed:  # computed from the files instead
            np.testing.assert_allclose(
                got.observed[name], expected.observed[name], rtol=1e-12, equal_nan=True
            )


def test_eco_trajectory_file_is_the_frame_pandas_writes():
    # the file is built from the arrays without a DataFrame: the same bytes as the frame through parquet_bytes,
    # so every reader (pandas, the plot's pyarrow reader) sees the float32 columns indexed by t_s
    trace, _ = make_trip("urban", 90.0, rng=np.random.default_rng(8))
    eco = score_trip(trace, "diesel_mpv").eco
    assert np.isnan(eco.gap_m).any() and np.isfinite(eco.speed_mps).any()
    frame = pd.DataFrame(
        {name: np.asarray(getattr(eco, name), dtype=np.float32) for name in trajectories.ECO_COLUMNS},
        index=pd.Index(np.asarray(eco.t_s, dtype=float), name="t_s"),
    )
    data = trajectories.eco_trajectory_bytes(eco)
    assert data == trips.parquet_bytes(frame)
    pd.testing.assert_frame_equal(pd.read_parquet(io.BytesIO(data)), frame)
