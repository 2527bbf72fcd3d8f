"""Redis away while Celery is the job backend (and Redis carries the live events): nothing accepted is lost.

The test runs its own ``redis-server`` on a free port of 127.0.0.1, the API in a child process
(``ECOLEAF_JOB_BACKEND=celery``, ``ECOLEAF_LIVE_BACKEND=redis``) and, once Redis is back, a real Celery worker
(``ecoleaf worker``) in another. With Redis stopped an upload is still answered 202 at once and its job waits in
the database; ``/readyz`` says ``degraded`` (200) with Redis unreachable; a stream batch is acknowledged and its
live event reaches an SSE client through the database. Redis started again, the API publishes the held job by
itself and the worker scores the trip.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time

import httpx
import pytest
from sqlalchemy import select

from app.models import Job, MinuteScore, Trip
from tests.api.helpers import canonical_csv
from tests.conftest import skip_unless_ci
from tests.live_server import ServerProcess, SseReader, free_port
from tests.samples import ROOT

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]


class RedisServer:
    """``redis-server`` as a child process on ``port`` (no persistence), stopped and started again at will."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.url = f"redis://127.0.0.1:{port}/0"
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        cmd = [
            "redis-server",
            "--bind",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--save",
            "",
            "--appendonly",
            "no",
        ]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 10
        while self.queued() is None:
            assert self.proc.poll() is None and time.monotonic() < deadline, "redis-server did not start"
            time.sleep(0.05)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)

    def queued(self) -> int | None:
        """Messages waiting in Celery's default queue (None while the server does not answer)."""
        import redis

        try:
            with redis.Redis(port=self.port, socket_connect_timeout=0.5, socket_timeout=0.5) as client:
                return client.llen("celery")
        except redis.RedisError:
            return None


@pytest.fixture
def redis_server():
    if shutil.which("redis-server") is None:
        skip_unless_ci("redis-server is not installed")
    server = RedisServer(free_port())
    server.start()
    yield server
    server.stop()


def _wait(predicate, timeout_s: float, what: str) -> float:
    """Poll ``predicate`` every 50 ms until true; the seconds it took (fails after ``timeout_s``)."""
    began = time.monotonic()
    while not predicate():
        assert time.monotonic() - began < timeout_s, f"{what} did not happen within {timeout_s} s"
        time.sleep(0.05)
    return time.monotonic() - began


def _stream_batch() -> str:
    t0 = time.time() - 10
    lines = [json.dumps({"feeder": "redis-down", "session": 1})] + [
        json.dumps({"seq": k, "t": t0 + 0.1 * k, "speed_mps": 9.0, "rpm": 1300.0}) for k in range(1, 6)
    ]
    return "\n".join(lines)


def test_redis_down_loses_no_upload_and_the_job_runs_once_redis_is_back(
    redis_server, settings, session_factory, tenant, database_url
) -> None:
    if not database_url.startswith("sqlite"):
        pytest.skip("one database backend is enough for the broker round trip")
    api = ServerProcess(
        database_url,
        settings.data_dir,
        free_port(),
        job_backend="celery",
        live_backend="redis",
        redis_url=redis_server.url,
    )
    worker = None
    metrics_port, metrics_dir = free_port(), settings.data_dir.parent / "metrics"
    metrics_dir.mkdir()
    worker_argv = ["worker", "--threads", "1", "--metrics-port", str(metrics_port)]
    try:
        api.start()
        # a real Celery worker (`ecoleaf worker`), started with Redis up: it rides out the outage; its
        # --metrics-port serves its prefork child's job counters (prometheus_client's multiprocess mode)
        worker = subprocess.Popen(
            [sys.executable, "-c", f"import sys; from app.cli import main; sys.exit(main({worker_argv!r}))"],
            cwd=ROOT,
            env={**api.env, "PROMETHEUS_MULTIPROC_DIR": str(metrics_dir)},
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        # before the outage: a refused upload loads the readers, an SSE client is connected
        refused = httpx.post(
            f"{api.url}/api/v1/trips",
            files={"file": ("bad.csv", b"t_s,speed_kmh\n0,-5\n1,-5\n")},
            headers=tenant.auth("vehicle"),
            timeout=30,
        )
        assert refused.status_code == 422
        reader = SseReader(f"{api.url}/api/v1/fleet/live", tenant.auth("manager"))
        try:
            assert reader.status == 200
            redis_server.stop()
            outage_began = time.monotonic()

            ready = httpx.get(f"{api.url}/readyz", timeout=10)
            assert ready.status_code == 200
            assert ready.json() == {
                "status": "degraded",
                "checks": {
                    "database": "ok",
                    "migrations": "ok",
                    "blobs": "ok",
                    "traces": "ok",
                    "redis": "unreachable: ConnectionError",
                },
            }

            # the upload is accepted at once, its job in the database only
            began = time.monotonic()
            r = httpx.post(
                f"{api.url}/api/v1/trips",
                files={"file": ("trip.csv", canonical_csv(600, seed=6462))},
                headers=tenant.auth("vehicle"),
                timeout=30,
            )
            upload_s = time.monotonic() - began
            assert r.status_code == 202, r.text
            assert upload_s < 5.0, f"the upload waited {upload_s:.2f} s for Redis"
            trip_id = r.json()["id"]
            with session_factory() as session:
                (job,) = session.scalars(select(Job).where(Job.trip_id == trip_id)).all()
                assert (job.status, job.attempts) == ("queued", 0)
                job_id = job.id

            # live fan-out: a stream batch is acknowledged and its event reaches the client through the database
            r = httpx.post(
                f"{api.url}/api/v1/stream", content=_stream_batch(), headers=tenant.auth("vehicle")
            )
            assert r.status_code == 200 and r.json()["acked"] == [[1, 5]], r.text
            assert reader.wait(lambda events: any(e[2] == "trip" for e in events), 10), reader.events
        finally:
            reader.close()
        with session_factory() as session:
            assert session.get(Job, job_id).status == "queued"  # still held: nothing ran it meanwhile

        # Redis back: the API publishes the held job by itself and the worker scores the trip
        redis_server.start()
        restarted, restarted_unix_s = time.monotonic(), time.time()
        outage_s = restarted - outage_began

        def scored() -> bool:
            with session_factory() as session:
                return session.get(Trip, trip_id).status in ("scored", "failed")

        _wait(scored, 90, "scoring by the Celery worker")
        scored_s = time.monotonic() - restarted
        with session_factory() as session:
            trip, job = session.get(Trip, trip_id), session.get(Job, job_id)
            claimed_s = job.started_at.timestamp() - restarted_unix_s
            assert (trip.status, trip.error, job.status, job.attempts) == ("scored", None, "done", 1)
            assert (
                session.scalars(select(MinuteScore).where(MinuteScore.trip_id == trip_id)).first() is not None
            )
        assert httpx.get(f"{api.url}/readyz", timeout=10).json()["status"] == "ready"
        metrics = httpx.get(f"http://127.0.0.1:{metrics_port}/", timeout=10).text
        assert 'ecoleaf_job_seconds_count{kind="score_trip",status="done"} 1.0' in metrics.splitlines(), (
            metrics
        )
        engine_cpu = [
            line for line in metrics.splitlines() if line.startswith("ecoleaf_engine_cpu_seconds_total ")
        ]
        assert len(engine_cpu) == 1 and float(engine_cpu[0].split()[1]) > 0.0, engine_cpu
        print(
            f"Redis away {outage_s:.1f} s; upload meanwhile {upload_s:.2f} s; after Redis came back: claimed by "
            f"the worker in {claimed_s:.1f} s, scored in {scored_s:.1f} s"
        )
    finally:
        if worker is not None:
            worker.terminate()
            try:
                worker.wait(20)
            except subprocess.TimeoutExpired:
                worker.kill()
                worker.wait(10)
        api.stop()
