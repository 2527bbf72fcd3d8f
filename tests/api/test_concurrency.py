"""Two simultaneous uploads of the same bytes make one trip, never a duplicate or an error."""

from __future__ import annotations

import threading

from sqlalchemy import func, select

from app.blobstore import BlobStore
from app.db import unit_of_work
from app.models import Job, Trip, Vehicle
from app.services import trips
from tests.api.helpers import canonical_csv


def test_concurrent_identical_uploads(session_factory, settings, tenant) -> None:
    storage = trips.Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    data = canonical_csv(seed=99)
    barrier = threading.Barrier(2)
    results: list[tuple[int, bool]] = []
    errors: list[Exception] = []

    def upload() -> None:
        try:
            with unit_of_work(session_factory) as session:
                vehicle = session.get(Vehicle, tenant.vehicle_id)
                barrier.wait()
                result = trips.accept_upload(session, storage, vehicle=vehicle, data=data, filename="t.csv")
                results.append((result.trip.id, result.created))
        except Exception as exc:  # noqa: BLE001 - collected and asserted on in the test thread
            errors.append(exc)

    threads = [threading.Thread(target=upload) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert errors == []
    assert len(results) == 2 and results[0][0] == results[1][0]
    assert sorted(created for _, created in results) == [False, True]
    with session_factory() as session:
        assert session.scalar(select(func.count()).select_from(Trip)) == 1
        assert session.scalar(select(func.count()).select_from(Job)) == 1
    assert len(storage.blobs.files()) == 1
