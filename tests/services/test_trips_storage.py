"""What an upload stores, made the cheap way: the canonical trace's Parquet bytes are pandas' ``to_parquet`` bytes, the
blob store takes the digest the upload already has, and a vehicle's reader options come from its profile once."""

from __future__ import annotations

import hashlib
import io
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from app.blobstore import BlobStore
from app.ingest import read_trace
from app.models import Vehicle
from app.services import trips
from tests.samples import SAMPLES


def _frame() -> pd.DataFrame:
    rng = np.random.default_rng(7)
    n = 5000
    speed = rng.uniform(0, 30, n)
    speed[[3, 400, 4999]] = np.nan
    return pd.DataFrame(
        {
            "speed_mps": speed,
            "rpm": rng.uniform(700, 3000, n),
            "brake": rng.integers(0, 2, n).astype(bool),  # a complete flag column is bool
            "acc_active": np.where(np.arange(n) % 9 == 0, np.nan, 1.0),  # a flag with gaps stays float
        },
        index=pd.Index(np.round(np.arange(n) * 0.1, 6), name="t_s"),
    )


@pytest.mark.parametrize(
    "frame",
    [
        _frame(),
        read_trace(
            b"t_s,speed_kmh,rpm,brake\n0,10,800,0\n0.1,11,810,1\n0.2,,820,0\n0.3,13,830,1\n", "t.csv"
        ).data,
    ],
)
def test_parquet_bytes_are_the_bytes_pandas_writes(frame) -> None:
    buffer = io.BytesIO()
    frame.to_parquet(buffer, **trips.PARQUET_OPTIONS)
    data = trips.parquet_bytes(frame)
    assert data == buffer.getvalue()
    back = pd.read_parquet(io.BytesIO(data))
    pd.testing.assert_frame_equal(back, frame)
    assert list(back.dtypes.astype(str)) == list(frame.dtypes.astype(str))


@pytest.mark.parametrize(
    "frame",
    [
        _frame(),
        read_trace(SAMPLES / "carscanner-volvo-v40/2019-03-22 07-20-09.csv").data,
        read_trace(
            SAMPLES / "openacc-zalazone/dynamic_part8.csv", format="openacc", options={"follower": 3}
        ).data,
    ],
    ids=["synthetic", "car-scanner", "openacc"],
)
@pytest.mark.parametrize("columns", [None, ["rpm", "speed_mps", "no_such_column"]])
def test_a_stored_trace_reads_back_as_pandas_reads_the_file(frame, columns, tmp_path) -> None:
    storage = trips.Storage(blobs=BlobStore(tmp_path / "blobs"), trace_dir=tmp_path / "traces")
    storage.trace_dir.mkdir(parents=True)
    trip = SimpleNamespace(id=7, trace_sha256=storage.write_trace(7, frame))
    got = storage.read_trace(trip, columns=columns)
    present = None if columns is None else [c for c in columns if c in frame.columns]
    pd.testing.assert_frame_equal(got, pd.read_parquet(storage.trace_path(7), columns=present))


def test_put_with_the_callers_digest_stores_at_that_address(tmp_path) -> None:
    store = BlobStore(tmp_path / "blobs")
    data = b"t_s,speed_kmh\n0,1\n0.1,2\n"
    sha = hashlib.sha256(data).hexdigest()
    assert store.put(data, sha) == (sha, True)
    assert store.put(data, sha) == (sha, False)
    assert store.put(data) == (sha, False)  # without it, hashed: the same address
    assert store.read(sha) == data
    assert [p.relative_to(tmp_path).as_posix() for p in store.files()] == [f"blobs/{sha[:2]}/{sha[2:]}"]


def test_vehicle_options_are_a_fresh_dict_of_the_profile_every_time() -> None:
    van = Vehicle(name="v", profile="diesel_mpv")
    first = trips.vehicle_ingest_options(van)
    assert first["fuel_type"] == "diesel" and first["displacement_l"] > 0
    first["fuel_type"] = "petrol"  # a caller's change does not reach the next upload
    first["column_map"] = {"a": "speed_kmh"}
    again = trips.vehicle_ingest_options(van)
    assert again["fuel_type"] == "diesel" and "column_map" not in again
    assert trips.vehicle_ingest_options(Vehicle(name="x", profile="petrol_compact"))["fuel_type"] == "petrol"
    assert trips.vehicle_ingest_options(Vehicle(name="x", profile="tractor")) == {}
