"""Processes SIGKILLed at the worst moments lose nothing: an upload's server (while the body streams in, and once
the trip is committed but its answer is unread), the worker scoring a trip, and ``ecoleaf migrate`` on PostgreSQL.

What is killed is a real child process forked from the test process: the API (``serve()`` of tests/live_server.py,
uvicorn with the app), the worker (the ``LocalExecutor`` that ``ecoleaf worker`` runs) and the migration
(``migrate()``, what ``ecoleaf migrate`` runs). The child has the app imported already, so it serves within a
second, where a fresh interpreter (``ServerProcess``, ``ecoleaf migrate``) took 25-90 s to start on the shared
machine under load. What comes back after a kill runs in the test process (``serve()``, a ``LocalExecutor``,
``migrate()``).
"""

from __future__ import annotations

import hashlib
import os
import signal
import socket
import threading
import time
import warnings
from collections.abc import Callable
from datetime import timedelta

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, inspect, select, text, update

from app.config import Settings
from app.db import make_engine, make_session_factory, migrate, unit_of_work
from app.engine.synth.traffic import make_trip, write_canonical_csv
from app.jobs import JOB_HANDLERS, LocalExecutor, run_job
from app.jobs.runner import requeue_expired
from app.main import create_app
from app.models import Job, MinuteScore, Trip, Vehicle, utcnow
from app.services.scoring import score_stored_trip
from app.services.trips import accept_upload, find_orphan_files
from tests.api.helpers import canonical_csv
from tests.api.report_helpers import storage_of
from tests.conftest import add_bare_trip
from tests.live_server import free_port, serve

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

#: the backend does not change what a kill of the API or the worker does to the files and rows: SQLite, which
#: needs no server (the migration's kill is PostgreSQL's own test)
ON_SQLITE = pytest.mark.parametrize("migrated_url", ["sqlite"], indirect=True)

#: the upload: a 10 Hz canonical CSV of 150 000 rows (4.2 h of driving) [bytes: ~2.9 MB]
UPLOAD_ROWS = 150_000


def _fork(run: Callable[[], None]) -> int:
    """Run ``run()`` in a child forked from this process, which then waits until it is killed; the child's pid."""
    # Python >= 3.12 warns of a fork with any OS thread (BLAS pools): the child only serves, never joins them
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        pid = os.fork()
    if pid == 0:
        try:
            run()
            threading.Event().wait()
        finally:
            os._exit(1)  # never back into pytest
    return pid


def _sigkill(pid: int) -> None:
    """SIGKILL child ``pid`` (if still there) and reap it."""
    try:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    except (ProcessLookupError, ChildProcessError):  # killed and reaped before
        pass


def _forked_server(settings) -> tuple[int, str]:
    """``serve(settings)`` in a forked child, answering /healthz; returns (pid, base URL)."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"

    pid = _fork(serve(settings, port).__enter__)  # the child starts the server and never leaves the block
    deadline = time.monotonic() + 60
    while True:
        assert os.waitpid(pid, os.WNOHANG) == (0, 0), "the forked server died at start"
        try:
            if httpx.get(f"{url}/healthz", timeout=1.0).status_code == 200:
                return pid, url
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, "the forked server did not answer within 60 s"
        time.sleep(0.05)


def _raw_upload(url: str, token: str, key: str, body: bytes, send_bytes: int) -> socket.socket:
    """Open a connection and send a raw-body upload's head and the first ``send_bytes`` of ``body``; the socket is
    returned with the rest unsent and the answer unread (the caller closes it)."""
    host, port = url.removeprefix("http://").split(":")
    head = (
        f"POST /api/v1/trips?filename=long.csv HTTP/1.1\r\nHost: {host}:{port}\r\n"
        f"Authorization: Bearer {token}\r\nIdempotency-Key: {key}\r\nContent-Type: text/csv\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    ).encode()
    sock = socket.create_connection((host, int(port)), timeout=30)
    sock.sendall(head + body[:send_bytes])
    return sock


def _trip_of_key(session_factory, key: str) -> Trip | None:
    with session_factory() as session:
        return session.scalars(select(Trip).where(Trip.idempotency_key == key)).first()


def _files(folder) -> list[str]:
    """Every file under ``folder`` (temporary ones included), relative, sorted."""
    return (
        sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
        if folder.exists()
        else []
    )


@ON_SQLITE
def test_an_upload_killed_mid_body_or_unanswered_is_stored_once_on_retry(settings, session_factory, tenant):
    data_dir = settings.data_dir
    bodies = {
        key: canonical_csv(UPLOAD_ROWS, seed=seed) for seed, key in enumerate(("mid-body", "unanswered"))
    }
    assert all(len(b) > 2_500_000 for b in bodies.values())
    token = tenant.tokens["vehicle"]
    t0 = time.monotonic()
    servers = []
    try:
        servers += [_forked_server(settings), _forked_server(settings)]  # one per case: each dies
        started_s = time.monotonic() - t0
        # 1. SIGKILL while the body streams in: half of it sent
        (pid, url), body = servers[0], bodies["mid-body"]
        sock = _raw_upload(url, token, "mid-body", body, len(body) // 2)
        time.sleep(0.5)
        _sigkill(pid)
        sock.close()
        assert _trip_of_key(session_factory, "mid-body") is None
        assert _files(data_dir / "blobs") == [] and _files(data_dir / "traces") == []  # no partial file
        # 2. SIGKILL once the trip is committed, its 202 not read by the client
        (pid, url), body = servers[1], bodies["unanswered"]
        sock = _raw_upload(url, token, "unanswered", body, len(body))
        deadline = time.monotonic() + 120
        while (committed := _trip_of_key(session_factory, "unanswered")) is None:
            assert time.monotonic() < deadline, "the full upload was not committed within 120 s"
            time.sleep(0.005)
        _sigkill(pid)
        sock.close()
    finally:
        for pid, _ in servers:
            _sigkill(pid)

    with serve(settings) as url:  # the restarted server; the client retries each with its key
        answers = {
            key: httpx.post(
                f"{url}/api/v1/trips",
                params={"filename": "long.csv"},
                content=body,
                headers={**tenant.auth("vehicle"), "Idempotency-Key": key, "Content-Type": "text/csv"},
                timeout=120,
            )
            for key, body in bodies.items()
        }
    assert answers["mid-body"].status_code == 202, answers["mid-body"].text  # never stored: created now
    assert answers["unanswered"].status_code == 200, answers["unanswered"].text  # stored: the same trip
    assert answers["unanswered"].json()["id"] == committed.id
    storage = storage_of(settings)
    with session_factory() as session:
        trips = session.scalars(select(Trip).order_by(Trip.id)).all()
        jobs = session.scalars(select(Job.trip_id).order_by(Job.trip_id)).all()
        orphans = find_orphan_files(session, storage, older_than_s=0)
    assert sorted(t.idempotency_key for t in trips) == sorted(bodies)  # exactly one trip per upload
    assert jobs == [t.id for t in trips]  # and one scoring job each
    for trip in trips:
        sent = bodies[trip.idempotency_key]
        assert trip.blob_sha256 == hashlib.sha256(sent).hexdigest() and trip.size_bytes == len(sent)
        assert hashlib.sha256(storage.blobs.read(trip.blob_sha256)).hexdigest() == trip.blob_sha256
        assert storage.trace_path(trip.id).is_file()
    assert orphans.files == ()  # no blob, trace or temporary file without its trip
    print(f"two servers started in {started_s:.1f} s; {len(bodies['mid-body']) / 1e6:.1f} MB per upload")


def _scoring_trip(settings, session_factory, tenant, tmp_path) -> tuple[int, int]:
    """A 10-minute rural trip of the tenant's van, accepted through the service (its score job queued);
    returns (trip id, job id)."""
    trace, _ = make_trip("rural", 600.0, rng=np.random.default_rng(3))
    data = write_canonical_csv(trace, tmp_path / "rural.csv").read_bytes()
    with unit_of_work(session_factory) as session:
        vehicle = session.get(Vehicle, tenant.vehicle_id)
        trip = accept_upload(
            session, storage_of(settings), vehicle=vehicle, data=data, filename="rural.csv"
        ).trip
    with session_factory() as session:
        return trip.id, session.scalars(select(Job.id).where(Job.trip_id == trip.id)).one()


def _job(session_factory, job_id: int) -> Job:
    with session_factory() as session:
        return session.get(Job, job_id)


def _minutes(session_factory, trip_id: int) -> list[tuple]:
    with session_factory() as session:
        rows = session.scalars(
            select(MinuteScore).where(MinuteScore.trip_id == trip_id).order_by(MinuteScore.minute_index)
        )
        return [(m.minute_index, m.leaf, m.observed_l, m.eco_l) for m in rows]


@ON_SQLITE
def test_a_worker_killed_while_scoring_is_taken_over_after_its_lease_and_written_once(
    settings, session_factory, tenant, tmp_path
):
    lease_s = 2.0
    trip_id, job_id = _scoring_trip(settings, session_factory, tenant, tmp_path)
    worker_settings = Settings(**{**settings.model_dump(), "job_lease_s": lease_s, "workers": 1})

    def work() -> None:  # what `ecoleaf worker --threads 1` runs, on its own engine
        factory = make_session_factory(make_engine(worker_settings.sqlalchemy_url))
        LocalExecutor(factory, 1, poll_s=0.5, settings=worker_settings).start()

    worker = _fork(work)
    try:
        deadline = time.monotonic() + 120
        while _job(session_factory, job_id).status != "running":
            assert os.waitpid(worker, os.WNOHANG) == (0, 0), "the worker died"
            assert time.monotonic() < deadline, "the worker did not claim the job within 120 s"
            time.sleep(0.005)
        _sigkill(worker)  # mid-scoring: the handler's transaction is open
        killed_at = time.monotonic()
    finally:
        _sigkill(worker)
    job = _job(session_factory, job_id)
    assert (job.status, job.attempts) == ("running", 1) and _minutes(session_factory, trip_id) == []

    executor = LocalExecutor(session_factory, 1, poll_s=0.5, settings=worker_settings)
    executor.start()  # the new worker: it re-queues the job once the dead one's lease has expired
    try:
        deadline = time.monotonic() + 120
        while (job := _job(session_factory, job_id)).status in ("queued", "running") or job.attempts < 2:
            assert time.monotonic() < deadline, f"job still {job.status} (attempt {job.attempts}) after 120 s"
            time.sleep(0.05)
        rerun_s = time.monotonic() - killed_at
    finally:
        executor.shutdown()
    assert (job.status, job.attempts, job.error) == ("done", 2, None)
    minutes = _minutes(session_factory, trip_id)
    with session_factory() as session:  # a clean run of the same trip, rolled back: the reference
        assert session.get(Trip, trip_id).status == "scored"
        clean = score_stored_trip(session, storage_of(settings), trip_id)
        session.rollback()
    assert [m[0] for m in minutes] == list(range(len(clean.minutes))) == list(range(10))  # each minute once
    assert [(m[1], m[2], m[3]) for m in minutes] == [(m.leaf, m.observed_l, m.eco_l) for m in clean.minutes]
    print(
        f"killed mid-scoring; re-run done {rerun_s:.1f} s after the kill (lease {lease_s} s), 10 minutes once"
    )


@ON_SQLITE
def test_a_live_workers_lease_is_renewed_and_kept_a_dead_ones_expires(session_factory, settings) -> None:
    """The lease without processes: renewed while the handler runs (no other worker may take the job), expired
    once its renewals stop, and a worker that lost it cannot write its results."""
    with unit_of_work(session_factory) as session:
        trip = add_bare_trip(session)
        job = Job(kind="lease_probe", trip_id=trip.id, status="queued", attempts=0)
        session.add(job)
    fast = Settings(**{**settings.model_dump(), "job_lease_s": 0.3})
    seen: dict[str, object] = {}

    def slow_handler(session, trip_id, _settings) -> None:  # runs 4 leases long
        first = _job(session_factory, job.id).updated_at
        time.sleep(1.2)
        seen["renewed"] = _job(session_factory, job.id).updated_at > first
        seen["taken"] = requeue_expired(session_factory, 0.3)
        session.execute(update(Trip).where(Trip.id == trip_id).values(status="scored"))

    def stolen_handler(session, trip_id, _settings) -> None:  # meanwhile the job is taken again
        with unit_of_work(session_factory) as other:
            other.execute(update(Job).where(Job.id == job.id).values(attempts=Job.attempts + 1))
        session.execute(update(Trip).where(Trip.id == trip_id).values(status="scored"))

    saved = dict(JOB_HANDLERS)
    try:
        JOB_HANDLERS["lease_probe"] = slow_handler
        assert run_job(session_factory, job.id, fast) == "done"
        assert seen == {"renewed": True, "taken": 0}
        with unit_of_work(session_factory) as session:  # a dead worker's job: renewals stopped 0.3 s ago
            session.execute(
                update(Job)
                .where(Job.id == job.id)
                .values(status="running", updated_at=utcnow() - timedelta(seconds=0.31))
            )
            session.execute(update(Trip).where(Trip.id == trip.id).values(status="queued"))
        assert requeue_expired(session_factory, 60.0) == 0  # within a longer lease it stays its worker's
        assert requeue_expired(session_factory, 0.3) == 1 and _job(session_factory, job.id).status == "queued"
        JOB_HANDLERS["lease_probe"] = stolen_handler
        assert run_job(session_factory, job.id, fast) == "lease-lost"
    finally:
        JOB_HANDLERS.clear()
        JOB_HANDLERS.update(saved)
    with session_factory() as session:
        assert session.get(Trip, trip.id).status == "processing"  # the lost attempt's "scored" rolled back
        assert (session.get(Job, job.id).status, session.get(Job, job.id).attempts) == ("running", 3)


def _schema(url: str) -> dict:
    """Tables with their columns (name, type, nullable, default), indexes, unique constraints and foreign keys."""
    engine = create_engine(url)
    try:
        insp = inspect(engine)
        return {
            table: {
                "columns": [(c["name"], str(c["type"]), c["nullable"], c.get("default")) for c in insp.get_columns(table)],
                "indexes": sorted((i["name"], tuple(i["column_names"]), bool(i["unique"])) for i in insp.get_indexes(table)),
                "unique": sorted((u["name"], tuple(u["column_names"])) for u in insp.get_unique_constraints(table)),
                "foreign_keys": sorted((tuple(f["constrained_columns"]), f["referred_table"]) for f in insp.get_foreign_keys(table)),
            }
            for table in sorted(insp.get_table_names())
        }  # fmt: skip
    finally:
        engine.dispose()


MIGRATE_APP = "ecoleaf-migrate-under-test"
#: the kill comes once the migration's open transaction holds this many new or altered relations (tables, indexes,
#: sequences; a whole migration makes about 110, and their TOAST tables) [-]
KILL_AFTER_RELATIONS = 60


@pytest.mark.postgres
def test_a_migration_killed_midway_on_postgresql_leaves_nothing_and_runs_again(
    postgres_schema_factory, tmp_path
):
    url, clean_url = postgres_schema_factory(), postgres_schema_factory()
    migrate(clean_url)
    tagged = url + f"&application_name={MIGRATE_APP}"
    created = (
        "SELECT count(*) FROM pg_locks l JOIN pg_stat_activity a ON a.pid = l.pid WHERE a.application_name = "
        f"'{MIGRATE_APP}' AND l.locktype = 'relation' AND l.mode = 'AccessExclusiveLock'"
    )
    alive = f"SELECT count(*) FROM pg_stat_activity WHERE application_name = '{MIGRATE_APP}'"
    child = _fork(lambda: migrate(tagged))  # what `ecoleaf migrate` runs
    probe = make_engine(url).execution_options(isolation_level="AUTOCOMMIT")  # fresh statistics each query
    try:
        deadline = time.monotonic() + 120
        with probe.connect() as conn:
            while (relations := conn.execute(text(created)).scalar_one()) < KILL_AFTER_RELATIONS:
                assert os.waitpid(child, os.WNOHANG) == (0, 0), "the migration's process died"
                assert time.monotonic() < deadline, "the migration did not get going within 120 s"
                time.sleep(0.005)
            _sigkill(child)
            while conn.execute(text(alive)).scalar_one():  # the server notices the client is gone
                assert time.monotonic() < deadline + 30, "the killed migration's session stayed open"
                time.sleep(0.05)
    finally:
        _sigkill(child)
        probe.dispose()
    assert _schema(url) == {}  # one transaction for every revision: rolled back whole, no alembic_version
    migrate(url)  # again
    assert _schema(url) == _schema(clean_url) and len(_schema(url)) > 10
    settings = Settings(_env_file=None, data_dir=tmp_path / "var", database_url=url, workers=0)
    with TestClient(create_app(settings)) as client:
        ready = client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["checks"]["migrations"] == "ok", ready.text
    print(f"killed with {relations} relations created in the migration's transaction; nothing was left")
