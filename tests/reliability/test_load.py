"""A bounded load on the production layout: two uvicorn API processes behind one port and two ``ecoleaf worker``
processes (tests/load_client.py), on PostgreSQL, for ``LOAD_S`` seconds of mixed traffic — trip uploads with
Idempotency-Keys (a quarter of them sent twice), stream batches of a few vehicles with sequence numbers, and
the dashboard's reads (overview and trips list through the API, the trip and fleet pages signed in). It prints
throughput and p50/p95/p99 per kind, then proves that nothing acknowledged was lost: every 2xx upload is one
trip with the uploaded bytes (SHA-256 of the stored blob) and is scored within ``SCORE_WAIT_S``, a repeated key
answers with the same trip, every acknowledged stream sample is stored exactly once with its time, and no
answer was a 5xx or a dropped connection. Latency is printed, not asserted: the machine is shared."""

from __future__ import annotations

import gzip
import itertools
import json
import os
import queue
import random
import threading
import time
from datetime import UTC, datetime, timedelta
from functools import partial

import httpx
import pytest
from sqlalchemy import func, select

from app.db import unit_of_work
from app.models import Fleet, StreamSample, Trip
from app.services import tenancy
from tests.load_client import Recorder, csv_bytes, production_stack, sha256, synthetic_trace, wait_scored
from tests.signin import BROWSER_ACCEPT, give_password, sign_in

pytestmark = [
    pytest.mark.slow,
    pytest.mark.timeout(240),
    pytest.mark.parametrize(
        "migrated_url", [pytest.param("postgresql", marks=pytest.mark.postgres)], indirect=True
    ),
]

LOAD_S = 35.0
SCORE_WAIT_S = 60.0
UPLOADS = 16  # 2–4 minute windows of three synthetic trips (urban, rural, highway), over 3/4 of the load
STREAM_VEHICLES = 3  # each sends 10 samples at 10 Hz every second, the last batch with "end": true
READERS = 2
READ_PAUSE_S = 0.1  # between two reads of one reader


def _stream_fleet(session_factory, fleet_id: int) -> list[tuple[int, str]]:
    with unit_of_work(session_factory) as session:
        fleet = session.get(Fleet, fleet_id)
        out = []
        for i in range(STREAM_VEHICLES):
            vehicle = tenancy.create_vehicle(session, fleet, f"streamer {i}", profile="diesel_mpv")
            out.append((vehicle.id, tenancy.create_token(session, vehicle=vehicle).plaintext))
        return out


def _payloads() -> list[tuple[int, str, bytes]]:
    """(n, Idempotency-Key, bytes) of each upload: distinct windows of three seeded synthetic trips."""
    trips = [synthetic_trace(road, 500 + k, 480.0) for k, road in enumerate(("urban", "rural", "highway"))]
    return [(n, f"load-{n}", csv_bytes(trips[n % 3], 20.0 * (n // 3), 120.0 + 60.0 * (n % 3)))
            for n in range(UPLOADS)]  # fmt: skip


class Uploads:
    """The uploaders' shared work and what the server acknowledged: {key: (trip_id, sha256, size)}."""

    def __init__(self, payloads: list[tuple[int, str, bytes]]) -> None:
        self.todo: queue.Queue = queue.Queue()
        for item in payloads:
            self.todo.put(item)
        self.acked: dict[str, tuple[int, str, int]] = {}
        self.repeats: list[tuple[int, int, int]] = []  # (first trip id, repeat's status, repeat's trip id)


def _upload(client, recorder, kind, token, key, data, driver_id, started_at):
    return recorder.timed(
        kind,
        lambda: client.post(
            "/api/v1/trips",
            files={"file": (f"{key}.csv", data)},
            data={"driver_id": str(driver_id), "started_at": started_at.isoformat()},
            headers={"Authorization": f"Bearer {token}", "Idempotency-Key": key},
        ),
    )


def _samples(text: str) -> dict[str, float]:
    """The Prometheus text format's samples by name with labels (as written), their values."""
    return {
        name: float(value)
        for name, _, value in (line.rpartition(" ") for line in text.splitlines() if not line.startswith("#"))
        if name
    }


def _uploader(url, recorder, uploads, tokens, driver_ids, pace_s):
    with httpx.Client(base_url=url, timeout=60) as client:
        while True:  # every payload, however slow the server: the join in the test bounds the time
            try:
                n, key, data = uploads.todo.get_nowait()
            except queue.Empty:
                return
            started_at = datetime(2026, 12, 1, 6, tzinfo=UTC) + timedelta(hours=3 * n)
            token, driver_id = tokens[n % len(tokens)], driver_ids[n % len(driver_ids)]
            while True:  # a transport error or 5xx: send the same key again, as a client should
                r = _upload(client, recorder, "upload", token, key, data, driver_id, started_at)
                if r is not None and r.status_code < 500:
                    break
                time.sleep(0.5)
            assert r.status_code in (200, 202), r.text
            uploads.acked[key] = (r.json()["id"], sha256(data), len(data))
            if n % 4 == 0:
                again = _upload(client, recorder, "upload-repeat", token, key, data, driver_id, started_at)
                if again is not None:
                    uploads.repeats.append((r.json()["id"], again.status_code, again.json().get("id")))
            time.sleep(pace_s)


class Streamer:
    """One vehicle's feeder: numbered samples, 1 s batches, resent until acknowledged; ``sent`` {seq: t}."""

    def __init__(self, index: int, token: str) -> None:
        self.auth = {"Authorization": f"Bearer {token}", "Content-Type": "application/x-ndjson",
                     "Content-Encoding": "gzip"}  # fmt: skip
        self.feeder = f"load-{index}"
        self.rng = random.Random(index)
        self.seq = 0
        self.sent: dict[int, float] = {}
        self.acked: set[int] = set()

    def body(self, end: bool) -> bytes:
        lines = [json.dumps({"feeder": self.feeder, "session": 1, "end": end})]
        now = time.time()
        for k in range(10):
            self.seq += 1
            t = round(now - 0.9 + 0.1 * k, 3)
            speed = 12.0 + 3.0 * self.rng.random()
            lines.append(json.dumps({"seq": self.seq, "t": t, "speed_mps": round(speed, 3),
                                     "rpm": round(1400 + 40 * speed), "gas_pedal_pct": 20.0,
                                     "fuel_rate_lps": 0.0009}))  # fmt: skip
            self.sent[self.seq] = t
        return gzip.compress(("\n".join(lines) + "\n").encode())

    def run(self, url: str, recorder: Recorder, stop_at: float) -> None:
        with httpx.Client(base_url=url, timeout=30) as client:
            next_at = time.monotonic()
            while True:
                end = next_at + 1.0 >= stop_at
                post = partial(client.post, "/api/v1/stream", content=self.body(end), headers=self.auth)
                while True:
                    r = recorder.timed("stream", post)
                    if r is not None and r.status_code == 200:
                        for first, last in r.json()["acked"]:
                            self.acked.update(range(first, last + 1))
                        break
                    assert r is None or r.status_code >= 500, r.text  # a 4xx would be a bug of this test
                    time.sleep(0.5)
                if end:
                    return
                next_at += 1.0
                time.sleep(max(0.0, next_at - time.monotonic()))


def _reader(url, recorder, token, email, uploads, stop_at, seed):
    api = {"Authorization": f"Bearer {token}"}
    page = {"Accept": BROWSER_ACCEPT}
    rng = random.Random(seed)
    with httpx.Client(base_url=url, timeout=60) as client:
        assert sign_in(client, email).status_code == 303
        for kind in itertools.cycle(("overview", "trips-list", "trip-page", "fleet-page")):
            if time.monotonic() >= stop_at:
                return
            if kind == "overview":
                recorder.timed(kind, lambda: client.get("/api/v1/fleet/overview", headers=api))
            elif kind == "trips-list":
                recorder.timed(kind, lambda: client.get("/api/v1/trips", params={"limit": 50}, headers=api))
            elif kind == "trip-page" and uploads.acked:
                trip_id = rng.choice(list(uploads.acked.values()))[0]
                r = recorder.timed(kind, partial(client.get, f"/trips/{trip_id}", headers=page))
                assert r is None or r.status_code >= 500 or r.status_code == 200, r.status_code
            elif kind == "fleet-page":
                r = recorder.timed(kind, lambda: client.get("/fleet", headers=page))
                assert r is None or r.status_code >= 500 or r.status_code == 200, r.status_code
            time.sleep(READ_PAUSE_S)


def test_mixed_load_on_two_api_processes_loses_nothing(database_url, session_factory, tenant, tmp_path):
    manager = "manager@alpha-fleet.test"
    give_password(session_factory, manager)
    streamers = [
        Streamer(i, token) for i, (_, token) in enumerate(_stream_fleet(session_factory, tenant.fleet_id))
    ]
    made: list = []
    making = threading.Thread(target=lambda: made.extend(_payloads()))  # while the servers start
    making.start()
    recorder = Recorder()
    vehicle_tokens = [tenant.tokens["vehicle"], tenant.tokens["other_vehicle"]]
    drivers = [tenant.driver_id, tenant.other_driver_id]
    data_dir = tmp_path / "var"
    # prometheus_client's multiprocess mode: /metrics answers the sums over every process, whichever answers
    shared_metrics = {"PROMETHEUS_MULTIPROC_DIR": str(tmp_path / "metrics")}
    (tmp_path / "metrics").mkdir()

    with production_stack(
        database_url, data_dir, processes=2, job_processes=2, job_threads=1, environ=shared_metrics
    ) as stack:
        making.join()
        # the workers run below the API's priority (ECOLEAF_WORKER_NICE, default 10): requests go first
        own, deadline = os.getpriority(os.PRIO_PROCESS, 0), time.monotonic() + 60
        expected = [own] + [min(own + 10, 19)] * 2
        niceness = [os.getpriority(os.PRIO_PROCESS, pid) for pid in stack.pids]
        while niceness != expected and time.monotonic() < deadline:  # a worker sets it after its imports
            time.sleep(0.2)
            niceness = [os.getpriority(os.PRIO_PROCESS, pid) for pid in stack.pids]
        assert niceness == expected
        uploads = Uploads(made)
        load_before, cpu_before = os.getloadavg(), stack.cpu_seconds()
        began = time.monotonic()
        stop_at = began + LOAD_S
        threads = [threading.Thread(target=s.run, args=(stack.url, recorder, stop_at)) for s in streamers]
        pace = 0.75 * LOAD_S * 2 / UPLOADS
        threads += [threading.Thread(target=_uploader, args=(stack.url, recorder, uploads, vehicle_tokens, drivers,
                                                             pace)) for _ in range(2)]  # fmt: skip
        threads += [threading.Thread(target=_reader, args=(stack.url, recorder, tenant.tokens["manager"], manager,
                                                           uploads, stop_at, i)) for i in range(READERS)]  # fmt: skip
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(LOAD_S + 60)
        elapsed = time.monotonic() - began
        assert not any(t.is_alive() for t in threads), "a load thread did not finish"
        with httpx.Client(base_url=stack.url, timeout=60) as client:
            trip_ids = {trip_id for trip_id, _, _ in uploads.acked.values()}
            statuses = wait_scored(client, tenant.auth("manager"), trip_ids, SCORE_WAIT_S)
            scored_after = time.monotonic() - began
            trips = {
                t: client.get(f"/api/v1/trips/{t}", headers=tenant.auth("manager")).json() for t in trip_ids
            }
            minutes = {t: client.get(f"/api/v1/trips/{t}/minutes", headers=tenant.auth("manager")).json()
                       for t in trip_ids}  # fmt: skip
        cpu = stack.cpu_seconds() - cpu_before
        # each worker's --metrics-port: the CPU of the jobs it ran, and of the engine's calls inside them
        engine_cpu = stack.worker_counter("ecoleaf_engine_cpu_seconds_total")
        job_cpu = stack.worker_counter('ecoleaf_job_cpu_seconds_total{kind="score_trip"}')
        # the API's /metrics, whichever of its two processes answers, has every upload and all the workers' CPU
        accepted = sum(
            1 for kind, status, _ in recorder.calls if kind.startswith("upload") and status in (200, 202)
        )
        scrapes = [_samples(httpx.get(f"{stack.url}/metrics", timeout=30).text) for _ in range(6)]
        # a job may still end between the reads (a streamed trip closed by its idle timeout after the load): the
        # API's figure lies between the workers' own before and after its scrapes
        engine_after = stack.worker_counter("ecoleaf_engine_cpu_seconds_total")
        job_after = stack.worker_counter('ecoleaf_job_cpu_seconds_total{kind="score_trip"}')
    for sample in scrapes:
        assert sample['ecoleaf_uploads_total{outcome="accepted",reason="ok"}'] == accepted
        for name, before, after in (
            ("ecoleaf_engine_cpu_seconds_total", engine_cpu, engine_after),
            ('ecoleaf_job_cpu_seconds_total{kind="score_trip"}', job_cpu, job_after),
        ):
            assert before * (1 - 1e-6) <= sample[name] <= after * (1 + 1e-6), (
                name,
                before,
                sample[name],
                after,
            )
    load_after = os.getloadavg()
    assert 0 < engine_cpu < job_cpu < cpu, (engine_cpu, job_cpu, cpu)

    print(f"\nload: {LOAD_S:g} s on 2 API processes + 2 ecoleaf worker processes, PostgreSQL; load average "
          f"{load_before[0]:.1f} before, {load_after[0]:.1f} after; server CPU {cpu:.0f} s (scoring jobs {job_cpu:.0f} s, "
          f"the engine's calls in them {engine_cpu:.0f} s)")  # fmt: skip
    for figures in recorder.figures(elapsed):
        print(figures.line())
    total = sum(recorder.statuses().values())
    print(f"all: {total} requests, {total / elapsed:.1f}/s; {len(uploads.acked)} uploads acknowledged, all scored "
          f"{scored_after:.0f} s after the start; stream samples acknowledged "
          f"{sum(len(s.acked) for s in streamers)}")  # fmt: skip

    codes = recorder.statuses()
    assert not {c: n for c, n in codes.items() if c >= 500 or c == 0}, codes
    # every acknowledged upload is one trip with the bytes sent, scored
    assert len(uploads.acked) == UPLOADS, "the uploads did not all get through within the load"
    assert {t: s for t, s in statuses.items() if s != "scored"} == {} and len(statuses) == UPLOADS
    blobs = data_dir / "blobs"
    for key, (trip_id, digest, size) in uploads.acked.items():
        trip = trips[trip_id]
        assert (trip["blob_sha256"], trip["size_bytes"], trip["idempotency_key"]) == (digest, size, key)
        assert sha256((blobs / digest[:2] / digest[2:]).read_bytes()) == digest
        assert minutes[trip_id]["items"] and minutes[trip_id]["totals"]["observed_l"] > 0
    assert len(trip_ids) == UPLOADS  # no two keys made one trip
    assert uploads.repeats and all(s == 200 and again == first for first, s, again in uploads.repeats)
    with session_factory() as session:
        uploaded = session.scalar(
            select(func.count()).select_from(Trip).where(Trip.source_format != "stream")
        )
        assert uploaded == UPLOADS  # the repeated keys made no second trip
        for streamer in streamers:
            rows = session.execute(
                select(StreamSample.seq, StreamSample.unix_s).where(StreamSample.feeder_id == streamer.feeder)
            ).all()
            stored = dict(rows)
            assert len(rows) == len(stored), f"{streamer.feeder}: a sample stored twice"
            assert streamer.acked and streamer.acked <= set(stored), (
                f"{streamer.feeder}: acknowledged, not stored"
            )
            assert set(stored) <= set(streamer.sent)
            assert all(stored[seq] == pytest.approx(streamer.sent[seq], abs=1e-3) for seq in streamer.acked)
