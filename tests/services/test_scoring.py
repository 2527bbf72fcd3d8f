"""Scoring service without HTTP: stored statistics feed the next trip's BLUP, the raw blob is a fallback for
a lost Parquet trace, and unscoreable trips raise ScoringError in plain words."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from sqlalchemy import select, update

from app.blobstore import BlobStore
from app.db import unit_of_work
from app.engine import lmm, signals, vehicle
from app.engine.synth.panel import THESIS_42, make_panel
from app.engine.synth.traffic import make_trip, write_canonical_csv
from app.ingest import read_trace
from app.models import Driver, DriverEffects, DriverStats, FuelModelVersion, Job, MinuteScore, Trip, Vehicle
from app.services import fuel_models as fuel_model_service
from app.services.scoring import ScoringError, enqueue_rescoring, score_stored_trip
from app.services.trips import Storage, accept_upload

F42 = lmm.MODELS["42"].formula


@pytest.fixture(scope="module")
def trips_csv(tmp_path_factory) -> list[bytes]:
    out = []
    for seed in (11, 12):
        trace, _ = make_trip("rural", 180.0, rng=np.random.default_rng(seed))
        out.append(write_canonical_csv(trace, tmp_path_factory.mktemp("t") / f"t{seed}.csv").read_bytes())
    return out


@pytest.fixture(scope="module")
def fit():
    panel, _ = make_panel(8, 120, rng=np.random.default_rng(31), **THESIS_42)
    return lmm.fit_lmm(panel, F42, intervals=False)


@pytest.fixture
def storage(settings) -> Storage:
    return Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)


def _upload(session_factory, storage, tenant, data: bytes, name: str, *, driver: bool = True) -> int:
    with unit_of_work(session_factory) as session:
        car = session.get(Vehicle, tenant.vehicle_id)
        who = session.get(Driver, tenant.driver_id) if driver else None
        return accept_upload(session, storage, vehicle=car, data=data, filename=name, driver=who).trip.id


def _stats(data: bytes):
    profile = vehicle.load_profile("diesel_mpv")
    ds = signals.build_fuel_dataset(
        read_trace(data, "t.csv").data,
        cylinders=profile.cylinders,
        fuel_density_g_per_l=profile.fuel_density_g_per_l,
        driver="x",
    )
    return lmm.group_stats(ds.data, F42)["x"]


def test_stored_statistics_feed_the_next_trips_blup(session_factory, storage, tenant, trips_csv, fit) -> None:
    with unit_of_work(session_factory) as session:
        model_id = fuel_model_service.store_fuel_model(session, tenant.fleet_id, fit).id
    ids = [_upload(session_factory, storage, tenant, d, f"t{i}.csv") for i, d in enumerate(trips_csv)]
    results = []
    for trip_id in ids:
        with unit_of_work(session_factory) as session:
            results.append(score_stored_trip(session, storage, trip_id))
    s1, s2 = (_stats(d) for d in trips_csv)
    # trip 1 alone, then trip 2 on top of trip 1's stored statistics (eq. 33 from accumulated statistics)
    assert_allclose(results[0].random_effects, lmm.blup(fit, s1), rtol=1e-9, atol=1e-12)
    assert_allclose(results[1].random_effects, lmm.blup(fit, s1 + s2), rtol=1e-9, atol=1e-12)
    with session_factory() as session:
        row = session.scalars(select(DriverStats)).one()
        assert row.fuel_model_id == model_id and row.n == s1.n + s2.n
        assert_allclose(lmm.GroupStats.from_dict(row.stats).crossprod, (s1 + s2).crossprod, rtol=1e-10)
        eff = session.scalars(select(DriverEffects)).one()
        assert_allclose(eff.effects["values"], lmm.blup(fit, s1 + s2), rtol=1e-9)
        assert eff.effects["last_trip_id"] == ids[1] and eff.effects["n_obs"] == s1.n + s2.n
    # re-scoring trip 1 now sees trip 2's statistics but not its own twice
    with unit_of_work(session_factory) as session:
        again = score_stored_trip(session, storage, ids[0])
    assert_allclose(again.random_effects, lmm.blup(fit, s1 + s2), rtol=1e-9, atol=1e-12)
    with session_factory() as session:
        assert session.scalars(select(DriverStats)).one().n == s1.n + s2.n


def test_lost_parquet_is_rebuilt_from_the_raw_upload(session_factory, storage, tenant, trips_csv) -> None:
    trip_id = _upload(session_factory, storage, tenant, trips_csv[0], "t.csv", driver=False)
    with unit_of_work(session_factory) as session:
        first = score_stored_trip(session, storage, trip_id)
    storage.trace_path(trip_id).unlink()
    with unit_of_work(session_factory) as session:
        second = score_stored_trip(session, storage, trip_id)
    assert [m.leaf for m in second.minutes] == [m.leaf for m in first.minutes]
    assert_allclose([m.observed_l for m in second.minutes], [m.observed_l for m in first.minutes], rtol=1e-12)
    with session_factory() as session:
        assert session.get(Trip, trip_id).status == "scored"
        assert len(session.scalars(select(MinuteScore)).all()) == len(first.minutes)
        assert session.scalars(select(DriverStats)).all() == []  # no driver: nothing to accumulate
    with session_factory() as session:
        storage.blobs.delete(session.get(Trip, trip_id).blob_sha256)
    with unit_of_work(session_factory) as session, pytest.raises(ScoringError, match="no longer stored"):
        score_stored_trip(session, storage, trip_id)


def test_unscoreable_trips_raise_plain_words(session_factory, storage, tenant, trips_csv) -> None:
    with unit_of_work(session_factory) as session, pytest.raises(ScoringError, match="does not exist"):
        score_stored_trip(session, storage, 987654)
    trip_id = _upload(session_factory, storage, tenant, trips_csv[1], "t.csv")
    with unit_of_work(session_factory) as session:
        session.add(
            FuelModelVersion(
                fleet_id=tenant.fleet_id,
                version=1,
                formula=F42,
                method="REML",
                params={"kind": "lmm", "theta": [0.0]},
                active=True,
            )
        )
    with unit_of_work(session_factory) as session, pytest.raises(ScoringError, match="active fuel model"):
        score_stored_trip(session, storage, trip_id)


def test_enqueue_rescoring_skips_trips_already_queued(session_factory, storage, tenant, trips_csv) -> None:
    ids = [_upload(session_factory, storage, tenant, d, f"r{i}.csv") for i, d in enumerate(trips_csv)]
    with unit_of_work(session_factory) as session:  # both uploads still have their queued job
        assert enqueue_rescoring(session, tenant.fleet_id) == []
    with unit_of_work(session_factory) as session:  # trip 0 is scored and its job done; trip 1 still queued
        score_stored_trip(session, storage, ids[0])
        session.execute(update(Job).where(Job.trip_id == ids[0]).values(status="done"))
    dispatched: list[int] = []
    with unit_of_work(session_factory) as session:
        new = enqueue_rescoring(session, tenant.fleet_id, dispatch=dispatched.append)
        assert len(new) == 1 and dispatched == []  # dispatched only once the caller commits
    assert dispatched == new
    with unit_of_work(session_factory) as session:
        assert enqueue_rescoring(session, tenant.fleet_id) == []  # trip 0 has its queued job now
        assert enqueue_rescoring(session, tenant.fleet_id + 1000) == []
    with session_factory() as session:
        job = session.get(Job, new[0])
        assert (job.trip_id, job.kind, job.status) == (ids[0], "score_trip", "queued")


def test_a_rescoring_request_reaches_a_trip_being_scored_but_not_a_live_or_busy_one(
    session_factory, storage, tenant, trips_csv
) -> None:
    """A fuel model activated while a trip's scoring runs (that job read the model before it changed): the trip
    gets one more scoring, queued behind the running one. Left out: a trip with a scoring queued (it reads the
    new model when it runs), a live trip, a trip with another kind of job running (a live trip's finish)."""
    # four trips: the two drives, and each again with a blank line more (other bytes, the same trace)
    csvs = [trips_csv[0], trips_csv[1], trips_csv[0] + b"\n", trips_csv[1] + b"\n"]
    ids = [_upload(session_factory, storage, tenant, data, f"b{i}.csv") for i, data in enumerate(csvs)]
    assert len(set(ids)) == 4
    with unit_of_work(session_factory) as session:
        session.execute(update(Job).where(Job.trip_id.in_(ids[:3])).values(status="done"))
        running = session.scalars(select(Job).where(Job.trip_id == ids[0])).one()
        running.status = "running"  # ids[0]: being scored
        session.get(Trip, ids[0]).status = "processing"
        session.get(Trip, ids[1]).status, session.get(Trip, ids[1]).live = "processing", True  # streaming
        session.get(Trip, ids[2]).status = "processing"
        session.add(Job(kind="finish_live_trip", trip_id=ids[2], status="running"))  # closing
        # ids[3]: its upload's scoring still queued
    with unit_of_work(session_factory) as session:
        new = enqueue_rescoring(session, tenant.fleet_id)
    with session_factory() as session:
        queued = session.execute(
            select(Job.trip_id, Job.kind).where(Job.status == "queued").order_by(Job.trip_id)
        ).all()
        assert [tuple(q) for q in queued] == [(ids[0], "score_trip"), (ids[3], "score_trip")]
        assert session.get(Job, new[0]).trip_id == ids[0] and len(new) == 1
    with unit_of_work(session_factory) as session:
        assert enqueue_rescoring(session, tenant.fleet_id) == []  # ids[0] has its successor queued now


def test_the_fuel_dataset_is_built_once_per_scoring(
    session_factory, storage, tenant, trips_csv, fit, monkeypatch
) -> None:
    # with a fitted LMM both the driver's statistics and the engine's BLUP read the trip's fuel-model dataset:
    # the job builds it once and hands it to the engine, and both results are those of that one dataset
    with unit_of_work(session_factory) as session:
        fuel_model_service.store_fuel_model(session, tenant.fleet_id, fit)
    trip_id = _upload(session_factory, storage, tenant, trips_csv[0], "t.csv")
    built = []
    original = signals.build_fuel_dataset
    monkeypatch.setattr(signals, "build_fuel_dataset", lambda *a, **k: built.append(1) or original(*a, **k))
    with unit_of_work(session_factory) as session:
        result = score_stored_trip(session, storage, trip_id)
    assert len(built) == 1
    s1 = _stats(trips_csv[0])
    assert_allclose(result.random_effects, lmm.blup(fit, s1), rtol=1e-9, atol=1e-12)
    with session_factory() as session:
        row = session.scalars(select(DriverStats)).one()
        assert row.n == s1.n
        assert_allclose(lmm.GroupStats.from_dict(row.stats).crossprod, s1.crossprod, rtol=1e-10)
        eff = session.scalars(select(DriverEffects)).one()
        assert_allclose(eff.effects["values"], lmm.blup(fit, s1), rtol=1e-9)
        assert eff.effects["n_obs"] == s1.n


@pytest.mark.parametrize(
    "migrated_url", [pytest.param("postgresql", marks=pytest.mark.postgres)], indirect=True
)  # PostgreSQL's row lock; SQLite runs one writer at a time (a deployment on it runs one worker)
def test_two_scorings_of_one_trip_at_once_store_its_minutes_once(
    session_factory, settings, tenant, monkeypatch
) -> None:
    """A re-read and a re-score of one trip queued in the same moment, run by two workers: the second waits for the
    first's commit (the trip's row lock) instead of inserting its minutes beside the first's and failing the trip
    on their unique key. Both reach the minutes' insert together unless one waits (a barrier there, 5 s)."""
    import threading

    from app.services import scoring
    from tests.api.helpers import canonical_csv

    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    with unit_of_work(session_factory) as session:
        car = session.get(Vehicle, tenant.vehicle_id)
        trip_id = accept_upload(
            session, storage, vehicle=car, data=canonical_csv(1300), filename="t.csv"
        ).trip.id
    with unit_of_work(
        session_factory
    ) as session:  # once alone: the kernels and caches warm, minutes to replace
        score_stored_trip(session, storage, trip_id)
    barrier, real = threading.Barrier(2, timeout=5.0), scoring._minute_values

    def meet(*args, **kwargs):
        try:
            barrier.wait()
        except threading.BrokenBarrierError:  # the other one waits for this one's lock: go on alone
            pass
        return real(*args, **kwargs)

    monkeypatch.setattr(scoring, "_minute_values", meet)
    errors: list[Exception] = []

    def score() -> None:
        try:
            with unit_of_work(session_factory) as session:
                score_stored_trip(session, storage, trip_id)
        except Exception as exc:  # noqa: BLE001 - asserted on below
            errors.append(exc)

    threads = [threading.Thread(target=score) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    assert errors == []
    with session_factory() as session:
        indexes = session.scalars(
            select(MinuteScore.minute_index).where(MinuteScore.trip_id == trip_id)
        ).all()
        assert sorted(indexes) == [0, 1, 2] and session.get(Trip, trip_id).status == "scored"
