"""Live trips end to end through the real app: a trip opens on its first samples, each minute is scored as it
closes, the idle timeout closes it, and its whole-trip score replaces the live minutes — equal to an upload of
the same samples. Also: batches of one vehicle from two "API processes" at once make one trip, each sample once."""

from __future__ import annotations

import json
import threading
import time
from datetime import timedelta

import numpy as np
import pytest
from sqlalchemy import func, select

from app.db import make_engine, make_session_factory, unit_of_work
from app.engine import calibration as cal
from app.main import create_app
from app.models import Job, LiveEvent, MinuteScore, StreamSample, Trip, VehicleCalibrationVersion, utcnow
from app.serialize import json_safe
from app.services import stream
from app.services.live import close_idle_trips, score_live_minutes_job
from tests.conftest import TestClient

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def synthetic():
    """Three minutes and a bit of synthetic urban car following at 10 Hz (speed, RPM, pedal, fuel, radar, IMU)."""
    from app.engine.synth.traffic import make_trip

    trace, _ = make_trip("urban", 190.0, rng=np.random.default_rng(7))
    return trace


def sample_lines(trace, t0: float) -> list[dict]:
    out = []
    for k, (t_s, row) in enumerate(trace.iterrows(), start=1):
        values = {c: float(v) for c, v in row.items() if np.isfinite(v)}
        out.append({"seq": k, "t": t0 + float(t_s), **values})
    return out


def stream_in_batches(client, token_headers, lines, header, per_batch: int = 10) -> None:
    for i in range(0, len(lines), per_batch):
        data = "\n".join([json.dumps(header), *(json.dumps(s) for s in lines[i : i + per_batch])])
        r = client.post("/api/v1/stream", content=data, headers=token_headers)
        assert r.status_code == 200, r.text


@pytest.fixture
def live_settings(settings):
    return settings.model_copy(update={"jobs_inline": True, "live_sweep_s": 0.0})


def minute_rows(session_factory, trip_id: int) -> list[tuple]:
    with session_factory() as session:
        rows = session.scalars(
            select(MinuteScore).where(MinuteScore.trip_id == trip_id).order_by(MinuteScore.minute_index)
        ).all()
        return [
            (r.minute_index, r.t_start_s, r.leaf, r.reason, r.observed_l, r.eco_l, r.ratio, r.model_ratio)
            for r in rows
        ], [r.explanation for r in rows]


def test_a_live_trip_is_scored_minute_by_minute_closed_on_idle_and_rescored_like_an_upload(
    live_settings, tenant, other_tenant, session_factory, synthetic
):
    header = {"feeder": "cab-1", "session": 1}
    t0 = time.time() - 200.0  # recent: every minute is scored live
    lines = sample_lines(synthetic, t0)
    headers = {**tenant.auth("vehicle"), "Content-Type": "application/x-ndjson"}
    with TestClient(create_app(live_settings)) as client:
        stream_in_batches(client, headers, lines, header)
        with session_factory() as session:
            [trip] = session.scalars(select(Trip)).all()
            assert trip.live and trip.status == "processing" and trip.samples_received == len(lines)
            events = session.scalars(select(LiveEvent).order_by(LiveEvent.id)).all()
        live_rows, live_explanations = minute_rows(session_factory, trip.id)
        assert [r[0] for r in live_rows] == [0, 1, 2]  # minute 3 (10 s long) is still open
        assert all(e["live"] is True and "time_gap_s" in e["acc"] for e in live_explanations)
        assert {r[2] for r in live_rows} <= {"green", "yellow", "red"}
        assert [(e.kind, e.data.get("state", e.data.get("minute_index"))) for e in events] == [
            ("trip", "opened"),
            ("minute", 0),
            ("minute", 1),
            ("minute", 2),
        ]
        minute0 = events[1].data
        assert (
            minute0["t_end_unix_s"] == pytest.approx(t0 + 60.0, abs=1e-3)
            and minute0["leaf"] == live_rows[0][2]
        )
        got = client.get(f"/api/v1/trips/{trip.id}", headers=tenant.auth("viewer")).json()
        assert (got["live"], got["samples_received"], got["status"]) == (True, len(lines), "processing")

        # the sweeper of any API process: nothing is idle yet, then the timeout has passed
        dispatch = client.app.state.executor.submit
        assert close_idle_trips(session_factory, live_settings, dispatch) == []
        later = utcnow() + timedelta(seconds=live_settings.stream_idle_timeout_s + 1)
        assert close_idle_trips(session_factory, live_settings, dispatch, now=later) == [trip.id]

        whole, explanations = minute_rows(session_factory, trip.id)
        with session_factory() as session:
            trip = session.get(Trip, trip.id)
            kinds = [
                e.data.get("state")
                for e in session.scalars(
                    select(LiveEvent).where(LiveEvent.kind == "trip").order_by(LiveEvent.id)
                )
            ]
        assert (trip.live, trip.status, trip.error) == (False, "scored", None)
        assert kinds == ["opened", "closed", "scored"]
        assert [r[0] for r in whole] == [0, 1, 2, 3]
        assert not any(e.get("live") for e in explanations)  # the live rows are replaced
        blob = live_settings.blob_dir / trip.blob_sha256[:2] / trip.blob_sha256[2:]
        assert blob.read_bytes()[:1] == b"{" and trip.size_bytes == blob.stat().st_size
        assert (live_settings.trace_dir / f"{trip.id}.parquet").exists()

        # the same samples uploaded as a file, for a vehicle of the same profile in another fleet
        up = client.post(
            "/api/v1/trips?filename=same.ndjson",
            content=blob.read_bytes(),
            headers=other_tenant.auth("vehicle"),
        )
        assert up.status_code == 202, up.text
        uploaded, _ = minute_rows(session_factory, up.json()["id"])
        other = client.get(f"/api/v1/trips/{up.json()['id']}", headers=other_tenant.auth("viewer")).json()
    assert uploaded == whole  # one process computes both: equal, not only close
    assert (other["duration_s"], other["distance_km"], other["segments"]) == (
        trip.duration_s,
        trip.distance_km,
        trip.segments,
    )
    assert other["started_at"] == trip.started_at.isoformat().replace("+00:00", "Z")


def test_a_closed_trip_whose_scoring_fails_keeps_its_samples_blob_and_trace_for_a_re_score(
    live_settings, tenant, session_factory, synthetic, monkeypatch
):
    """The whole-trip scoring runs in a savepoint after the samples became the trip's blob and trace: its
    failure fails the trip, and the files stay (they were deleted with the savepoint's rollback, leaving a
    failed trip that named a blob no longer stored)."""
    from app.services import live

    def broken(session, storage, trip_id, *args, **kwargs):
        session.execute(select(Trip).where(Trip.id == trip_id)).scalar_one().status = "scored"
        raise RuntimeError("the engine broke")

    lines = sample_lines(synthetic.iloc[:700], time.time() - 100.0)
    headers = {**tenant.auth("vehicle"), "Content-Type": "application/x-ndjson"}
    with TestClient(create_app(live_settings)) as client:
        stream_in_batches(client, headers, lines, {"feeder": "cab-2", "session": 1}, per_batch=100)
        monkeypatch.setattr(live, "score_stored_trip", broken)
        later = utcnow() + timedelta(seconds=live_settings.stream_idle_timeout_s + 1)
        [trip_id] = close_idle_trips(
            session_factory, live_settings, client.app.state.executor.submit, now=later
        )
        with session_factory() as session:
            trip = session.get(Trip, trip_id)
            assert (trip.live, trip.status) == (False, "failed") and "the engine broke" in trip.error
            blob = live_settings.blob_dir / trip.blob_sha256[:2] / trip.blob_sha256[2:]
            assert blob.exists() and trip.size_bytes == blob.stat().st_size
            assert (live_settings.trace_dir / f"{trip.id}.parquet").exists()
            assert session.scalar(select(func.count()).where(StreamSample.trip_id == trip_id)) == len(lines)
        monkeypatch.undo()
        from app.blobstore import BlobStore
        from app.services.scoring import score_stored_trip
        from app.services.trips import Storage

        storage = Storage(blobs=BlobStore(live_settings.blob_dir), trace_dir=live_settings.trace_dir)
        with unit_of_work(session_factory) as session:
            score_stored_trip(session, storage, trip_id)
        with session_factory() as session:
            assert session.get(Trip, trip_id).status == "scored"
            assert session.scalar(select(func.count()).where(MinuteScore.trip_id == trip_id)) == 2


def test_minutes_older_than_the_live_horizon_wait_for_the_whole_trip(
    live_settings, tenant, session_factory, synthetic
):
    old = time.time() - 3600.0  # a replayed log, or a spool drained an hour late
    headers = {**tenant.auth("vehicle"), "Content-Type": "application/x-ndjson"}
    with TestClient(create_app(live_settings)) as client:
        stream_in_batches(
            client, headers, sample_lines(synthetic, old), {"feeder": "f", "session": 1}, per_batch=400
        )
    with session_factory() as session:
        [trip] = session.scalars(select(Trip)).all()
        assert session.scalar(select(func.count()).select_from(MinuteScore)) == 0
        assert (
            session.scalar(select(func.count()).select_from(Job).where(Job.kind == "score_live_minutes")) == 0
        )
    with unit_of_work(session_factory) as session:  # the job itself refuses them too
        score_live_minutes_job(session, trip.id, live_settings)
    with session_factory() as session:
        assert session.scalar(select(func.count()).select_from(MinuteScore)) == 0


def test_two_api_processes_storing_one_vehicles_batches_at_once_make_one_trip_and_store_each_sample_once(
    settings, tenant, session_factory
):
    """Two engines (two processes' pools) send overlapping batches of the same feeder and session concurrently:
    the trip's (and, to open it, the vehicle's) row lock and the primary key make one live trip and store every
    sample once."""
    t0 = time.time() - 60.0
    lines = [
        stream.StreamSampleIn(k, t0 + 0.1 * k, {"speed_mps": 10.0, "rpm": 1400.0}, k) for k in range(1, 401)
    ]
    header = stream.StreamHeader(feeder="f", session=1)
    engines = [make_engine(settings.sqlalchemy_url) for _ in range(2)]
    factories = [make_session_factory(e) for e in engines]
    errors: list[BaseException] = []

    def send(factory, offset: int) -> None:
        try:
            for i in range(offset, 400, 20):  # batches of 40 that overlap the other process's by half
                with unit_of_work(factory) as session:
                    batch = stream.Batch(header, lines[i : i + 40])
                    stream.store_batch(session, tenant.vehicle_id, tenant.fleet_id, batch)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=send, args=(f, k * 10)) for k, f in enumerate(factories)]
    try:
        for th in threads:
            th.start()
        for th in threads:
            th.join(120)
    finally:
        for e in engines:
            e.dispose()
    assert errors == []
    with session_factory() as session:
        trips = session.scalars(select(Trip)).all()
        seqs = session.scalars(select(StreamSample.seq).order_by(StreamSample.seq)).all()
    assert len(trips) == 1 and trips[0].live
    assert seqs == list(range(1, 401)) and trips[0].samples_received == 400


def test_a_calibrated_vehicles_live_minutes_use_its_calibration_as_the_whole_trip_scoring_does(
    live_settings, tenant, other_tenant, session_factory, synthetic
):
    """Two vans of the same profile stream the same samples; one has an active calibration (version 1, made from
    those samples by the engine). Its live minutes carry version 1 and are scored with it: each one's eco fuel is
    within 5 % of the calibrated whole-trip score of the same minute, and nearer it than the uncalibrated live
    minute is (the live minutes of the plain van are further from it: another car and fuel model)."""
    label = f"vehicle:{tenant.vehicle_id}"
    c = cal.calibrate_vehicle([synthetic], drivers=[label], fuel_sources=["obd_rate"])
    with unit_of_work(session_factory) as session:
        session.add(
            VehicleCalibrationVersion(
                vehicle_id=tenant.vehicle_id,
                version=1,
                status=c.status,
                fuel_type=c.fuel_type,
                active=True,
                engine_version=c.version,
                basis="test",
                document=json_safe(c.to_dict()),
                n_minutes=float(c.n_minutes),
            )
        )
    t0 = time.time() - 200.0
    lines = sample_lines(synthetic, t0)
    live, whole = {}, {}
    with TestClient(create_app(live_settings)) as client:
        for who in (tenant, other_tenant):
            headers = {**who.auth("vehicle"), "Content-Type": "application/x-ndjson"}
            stream_in_batches(client, headers, lines, {"feeder": "cab", "session": 1}, per_batch=50)
            with session_factory() as session:
                trip_id = session.scalar(select(Trip.id).where(Trip.vehicle_id == who.vehicle_id))
            live[who.vehicle_id] = _minutes(session_factory, trip_id)
        later = utcnow() + timedelta(seconds=live_settings.stream_idle_timeout_s + 1)
        close_idle_trips(session_factory, live_settings, client.app.state.executor.submit, now=later)
        for vehicle_id, minutes in live.items():
            whole[vehicle_id] = _minutes(session_factory, minutes[0].trip_id)
    calibrated, plain = live[tenant.vehicle_id], live[other_tenant.vehicle_id]
    assert [m.minute_index for m in calibrated] == [m.minute_index for m in plain] == [0, 1, 2]
    assert all(m.explanation["live"] and m.explanation["calibration"]["version"] == 1 for m in calibrated)
    assert {(m.calibration_version, m.provisional) for m in calibrated} == {(1, c.provisional)}
    assert {(m.calibration_version, m.provisional) for m in plain} == {(None, False)}
    assert [m.calibration_version for m in whole[tenant.vehicle_id]][:3] == [1, 1, 1]
    for k in range(3):  # both live minutes on the filter; the calibrated one lands on its whole-trip figure
        target = whole[tenant.vehicle_id][k].eco_l
        assert calibrated[k].eco_l == pytest.approx(target, rel=0.05)
        assert abs(calibrated[k].eco_l / plain[k].eco_l - 1.0) > 0.01
        assert abs(calibrated[k].eco_l - target) < abs(plain[k].eco_l - target)


def _minutes(session_factory, trip_id: int) -> list[MinuteScore]:
    with session_factory() as session:
        return list(
            session.scalars(
                select(MinuteScore).where(MinuteScore.trip_id == trip_id).order_by(MinuteScore.minute_index)
            )
        )
