"""Job runner and executors with test-registered handlers: success, failure, no handler, restart."""

from __future__ import annotations

import threading
import time

import pytest
from sqlalchemy import func, select

from app.db import unit_of_work
from app.jobs import JOB_HANDLERS, InlineExecutor, LocalExecutor, enqueue, reconcile, run_job
from app.jobs.registry import REREAD_TRIP, SCORE_TRIP
from app.jobs.runner import enqueue_scoring, requeue_expired
from app.models import SCORING_KINDS, Job, Trip
from tests.conftest import add_bare_trip


@pytest.fixture
def handlers():
    saved = dict(JOB_HANDLERS)
    JOB_HANDLERS.clear()
    yield JOB_HANDLERS
    JOB_HANDLERS.clear()
    JOB_HANDLERS.update(saved)


@pytest.fixture
def trip_id(session_factory) -> int:
    with unit_of_work(session_factory) as session:
        trip = add_bare_trip(session)
        return trip.id


def _queue(session_factory, kind: str, trip_id: int) -> int:
    with unit_of_work(session_factory) as session:
        return enqueue(session, kind, trip_id).id


def _state(session_factory, job_id: int) -> tuple[str, int, str | None, str]:
    with session_factory() as session:
        job = session.get(Job, job_id)
        trip = session.get(Trip, job.trip_id)
        return job.status, job.attempts, job.error, trip.status


def _mark_scored(session, trip_id: int, settings) -> None:
    session.get(Trip, trip_id).status = "scored"
    session.flush()


def test_success(session_factory, trip_id, handlers) -> None:
    handlers["score_trip"] = _mark_scored
    job_id = _queue(session_factory, "score_trip", trip_id)
    assert run_job(session_factory, job_id) == "done"
    assert _state(session_factory, job_id) == ("done", 1, None, "scored")
    assert run_job(session_factory, job_id) == "done"  # a finished job is not run again
    assert _state(session_factory, job_id)[1] == 1


def test_failure_is_recorded_and_rolled_back(session_factory, trip_id, handlers) -> None:
    def broken(session, tid: int, settings) -> None:
        session.get(Trip, tid).filename = "changed.csv"
        session.flush()
        raise RuntimeError("fuel model missing")

    handlers["score_trip"] = broken
    job_id = _queue(session_factory, "score_trip", trip_id)
    assert run_job(session_factory, job_id) == "failed"
    status, attempts, error, trip_status = _state(session_factory, job_id)
    assert (status, attempts, trip_status) == ("failed", 1, "failed")
    assert error == "RuntimeError: fuel model missing"
    with session_factory() as session:
        trip = session.get(Trip, trip_id)
        assert trip.filename == "t.csv"  # the handler's own changes were rolled back
        assert trip.error == "RuntimeError: fuel model missing"


def test_kind_without_handler_stays_queued(session_factory, trip_id, handlers, caplog) -> None:
    job_id = _queue(session_factory, "score_trip", trip_id)
    with caplog.at_level("WARNING", logger="app.jobs.runner"):
        assert run_job(session_factory, job_id) == "queued"
    assert _state(session_factory, job_id) == ("queued", 0, None, "queued")
    assert "no handler registered" in caplog.text and "score_trip" in caplog.text


def test_a_job_not_queued_is_not_claimed_and_says_why(session_factory, trip_id, handlers) -> None:
    calls: list[int] = []
    handlers["score_trip"] = lambda session, tid, settings: calls.append(tid)
    assert run_job(session_factory, 987654) == "missing"
    job_id = _queue(session_factory, "score_trip", trip_id)
    with unit_of_work(session_factory) as session:  # another worker holds it
        session.get(Job, job_id).status = "running"
    assert run_job(session_factory, job_id) == "running"
    assert calls == [] and _state(session_factory, job_id) == ("running", 0, None, "queued")
    with unit_of_work(session_factory) as session:
        session.get(Job, job_id).status = "queued"
    assert run_job(session_factory, job_id) == "done"
    assert calls == [trip_id] and _state(session_factory, job_id) == ("done", 1, None, "processing")


def test_local_pool_freezes_the_collector_once_after_its_first_job(
    session_factory, settings, trip_id, handlers, monkeypatch
) -> None:
    """What the first job loads (the engine's kernels, lazily imported modules) joins the start-up's objects in
    the collector's permanent generation (settings ``gc_freeze``): once per executor, after that job."""
    import app.jobs.executor as executor_module

    freezes: list[str] = []
    seen: list[int] = []
    monkeypatch.setattr(executor_module, "freeze_start_up_objects", lambda: freezes.append("freeze"))
    handlers["probe"] = lambda session, tid, s: (
        seen.append(len(freezes)),
        _mark_scored(session, tid, s),
    )
    for gc_freeze, expected in ((True, ["freeze"]), (False, [])):
        freezes.clear()
        seen.clear()
        jobs = [
            _queue(session_factory, "probe", trip_id) for _ in range(3)
        ]  # three jobs of one trip: not scorings
        executor = LocalExecutor(
            session_factory,
            workers=1,
            poll_s=0.05,
            settings=settings.model_copy(update={"gc_freeze": gc_freeze}),
        )
        executor.start()
        try:
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and any(_state(session_factory, j)[0] != "done" for j in jobs):
                time.sleep(0.05)
        finally:
            executor.shutdown()
        assert [_state(session_factory, j)[0] for j in jobs] == ["done"] * 3
        assert freezes == expected
        assert seen == [
            0,
            len(expected),
            len(expected),
        ]  # the first job ran before the freeze, the others after


def test_interrupted_job_reruns_on_restart(session_factory, trip_id, handlers) -> None:
    job_id = _queue(session_factory, "score_trip", trip_id)
    with unit_of_work(session_factory) as session:  # a worker died while running it
        job = session.get(Job, job_id)
        job.status, job.attempts = "running", 1
    assert reconcile(session_factory) == [job_id]
    assert _state(session_factory, job_id)[0] == "queued"
    handlers["score_trip"] = _mark_scored
    InlineExecutor(session_factory).start()  # start-up reconciliation runs it
    assert _state(session_factory, job_id) == ("done", 2, None, "scored")


def test_a_job_whose_worker_dies_every_time_fails_after_max_attempts(
    session_factory, trip_id, handlers
) -> None:
    job_id = _queue(session_factory, "score_trip", trip_id)
    handlers["score_trip"] = _mark_scored
    for attempt in (1, 2):  # its worker died twice: re-queued each time
        with unit_of_work(session_factory) as session:
            job = session.get(Job, job_id)
            job.status, job.attempts = "running", attempt
        assert requeue_expired(session_factory, 0.0, max_attempts=3) == 1
        assert _state(session_factory, job_id)[:2] == ("queued", attempt)
    with unit_of_work(session_factory) as session:  # and a third time: no fourth attempt
        job = session.get(Job, job_id)
        job.status, job.attempts = "running", 3
    assert requeue_expired(session_factory, 0.0, max_attempts=3) == 0
    status, attempts, error, trip_status = _state(session_factory, job_id)
    assert (status, attempts, trip_status) == ("failed", 3, "failed")
    assert error.startswith("WorkerLost:") and "3 attempts" in error
    assert run_job(session_factory, job_id) == "failed"  # never picked up again
    with session_factory() as session:
        assert session.get(Trip, trip_id).error == error


def test_dispatch_after_commit_only(session_factory, trip_id, handlers) -> None:
    dispatched: list[int] = []
    with pytest.raises(RuntimeError), unit_of_work(session_factory) as session:
        enqueue(session, "score_trip", trip_id, dispatched.append)
        raise RuntimeError("request failed")
    assert dispatched == []
    with session_factory() as session:
        assert session.scalars(select(Job)).all() == []
    with unit_of_work(session_factory) as session:
        job_id = enqueue(session, "score_trip", trip_id, dispatched.append).id
        assert dispatched == []
    assert dispatched == [job_id]


def test_local_pool_runs_dispatched_and_polled_jobs(session_factory, trip_id, handlers) -> None:
    handlers["probe"] = _mark_scored  # two jobs of one trip: not scorings (one at a time)
    queued_before = _queue(session_factory, "probe", trip_id)  # picked up by start-up reconciliation
    executor = LocalExecutor(session_factory, workers=2, poll_s=0.05)
    executor.start()
    try:
        polled = _queue(session_factory, "probe", trip_id)  # nobody dispatches it: the poll finds it
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            if all(_state(session_factory, j)[0] == "done" for j in (queued_before, polled)):
                break
            time.sleep(0.05)
    finally:
        executor.shutdown()
    assert [_state(session_factory, j)[:2] for j in (queued_before, polled)] == [("done", 1), ("done", 1)]


def test_a_worker_logs_a_database_outage_once_not_at_every_poll(
    session_factory, trip_id, handlers, monkeypatch, caplog
) -> None:
    """Polling every 20 ms through a 0.6 s outage: one warning with its traceback, one "still failing" line
    per REPEAT_S (here 0.25 s), one when it works again; then the queued job runs."""
    import logging

    from sqlalchemy.exc import OperationalError

    from app.jobs import executor as executor_module

    handlers["score_trip"] = _mark_scored
    real = executor_module.queued_job_ids
    away_until = time.monotonic() + 0.6

    def queued(factory, limit):
        if time.monotonic() < away_until:
            raise OperationalError("SELECT 1", {}, Exception("connection refused"))
        return real(factory, limit=limit)

    monkeypatch.setattr(executor_module, "queued_job_ids", queued)
    monkeypatch.setattr(executor_module._Outage, "REPEAT_S", 0.25)
    caplog.set_level(logging.WARNING, logger=executor_module.log.name)
    executor = LocalExecutor(session_factory, workers=2, poll_s=0.02)
    executor.start()
    try:
        job = _queue(session_factory, "score_trip", trip_id)  # not dispatched: only a poll finds it
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and _state(session_factory, job)[0] != "done":
            time.sleep(0.05)
    finally:
        executor.shutdown()
    assert _state(session_factory, job)[:2] == ("done", 1)
    lines = [r for r in caplog.records if "polling for queued jobs" in r.getMessage()]
    first, *still, back = lines
    assert "failed (OperationalError)" in first.getMessage() and first.exc_info is not None
    assert 1 <= len(still) <= 3 and all("still failing after" in r.getMessage() for r in still), lines
    assert "works again after" in back.getMessage()


def test_worker_takes_the_next_queued_job_at_once_not_after_its_poll_interval(
    session_factory, trip_id, handlers
) -> None:
    """A separate ``ecoleaf worker`` gets no dispatched ids: jobs queued by the API processes are found by its
    polls only. After each job it asks for the next at once; waiting ``poll_s`` (here 60 s) between queued jobs
    made a 2 s poll the throughput limit of a busy worker."""
    more: list[int] = []

    def first_then_queue_more(session, subject: int, settings) -> None:
        if not more:  # while the first job runs, "another process" queues three more (not dispatched here)
            more.extend(_queue(session_factory, "probe", trip_id) for _ in range(3))
        _mark_scored(session, subject, settings)

    handlers["probe"] = first_then_queue_more  # four jobs of one trip: not scorings (one at a time)
    first = _queue(session_factory, "probe", trip_id)  # taken by the start-up reconciliation
    executor = LocalExecutor(session_factory, workers=1, poll_s=60.0)
    began = time.monotonic()
    executor.start()
    try:
        deadline = began + 20
        while time.monotonic() < deadline:
            if more and all(_state(session_factory, j)[0] == "done" for j in (first, *more)):
                break
            time.sleep(0.05)
        elapsed = time.monotonic() - began
    finally:
        executor.shutdown()
    assert [_state(session_factory, j)[:2] for j in (first, *more)] == [("done", 1)] * 4
    assert elapsed < 20  # one 60 s poll interval between any two of them would exceed it


def test_a_listening_worker_starts_a_job_another_process_queues_at_once(
    session_factory, trip_id, handlers, database_url
) -> None:
    """``ecoleaf worker`` on PostgreSQL LISTENs on the jobs channel: a job committed elsewhere (not dispatched to
    it) starts within a second, not at its next poll (here 60 s); a job whose transaction rolls back is never
    announced. On SQLite ``listen`` is ignored (the poll only)."""
    ran: list[float] = []

    def record(session, subject: int, settings) -> None:
        ran.append(time.monotonic())
        _mark_scored(session, subject, settings)

    handlers["score_trip"] = record
    executor = LocalExecutor(session_factory, workers=1, poll_s=60.0, listen=True)
    if not database_url.startswith("postgresql"):
        assert not executor.listen
        return
    executor.start()
    try:
        assert executor.listening.wait(10)
        time.sleep(
            0.2
        )  # the start-up poll (nothing queued) is over: only a notification wakes the thread now
        with pytest.raises(RuntimeError), unit_of_work(session_factory) as session:
            enqueue(session, "score_trip", trip_id)
            raise RuntimeError("rolled back: no job, no notification")
        queued = time.monotonic()
        job_id = _queue(session_factory, "score_trip", trip_id)
        deadline = queued + 10
        while not ran and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        executor.shutdown()
    assert ran and ran[0] - queued < 1.0, ran  # a poll would have come 60 s later
    assert _state(session_factory, job_id)[:2] == ("done", 1)
    with session_factory() as session:
        assert session.scalar(select(func.count()).select_from(Job)) == 1  # the rolled-back one never existed


def test_upload_runs_registered_handler_inline(settings, tenant, handlers) -> None:
    """End to end: an upload with an inline executor runs the registered score_trip handler."""
    from fastapi.testclient import TestClient

    from app.main import create_app
    from tests.api.helpers import canonical_csv

    seen: list[int] = []
    data_dirs: list = []

    def handler(session, tid: int, handler_settings) -> None:
        seen.append(tid)
        data_dirs.append(handler_settings.data_dir)
        _mark_scored(session, tid, handler_settings)

    handlers["score_trip"] = handler
    with TestClient(create_app(settings.model_copy(update={"jobs_inline": True}))) as client:
        r = client.post(
            "/api/v1/trips", files={"file": ("t.csv", canonical_csv())}, headers=tenant.auth("vehicle")
        )
        assert r.status_code == 202
        trip = client.get(r.headers["location"], headers=tenant.auth("vehicle")).json()
    assert seen == [r.json()["id"]]
    assert data_dirs == [settings.data_dir]  # the app's settings, not the process environment's
    assert trip["status"] == "scored"


def _jobs_of(session_factory, trip_id: int) -> list[tuple[str, str]]:
    with session_factory() as session:
        rows = session.execute(select(Job.kind, Job.status).where(Job.trip_id == trip_id).order_by(Job.id))
        return [tuple(r) for r in rows]


def test_a_trip_has_one_scoring_queued_at_a_time(session_factory, trip_id, handlers) -> None:
    """``enqueue_scoring`` adds a scoring job only when the trip has none queued (the partial unique index): a
    second one, of either kind, is None and adds nothing; a job of another kind is not counted. While one runs,
    one more may be queued (it scores the trip again after it); an interrupted one whose trip has one queued is
    superseded instead of queued again."""
    assert set(SCORING_KINDS) == {SCORE_TRIP, REREAD_TRIP}
    with unit_of_work(session_factory) as session:
        first = enqueue_scoring(session, SCORE_TRIP, trip_id)
        assert first is not None
        assert enqueue_scoring(session, SCORE_TRIP, trip_id) is None
        assert enqueue_scoring(session, REREAD_TRIP, trip_id) is None
        enqueue(session, "score_live_minutes", trip_id)  # not a scoring of the whole trip
        first_id = first.id
    assert _jobs_of(session_factory, trip_id) == [("score_trip", "queued"), ("score_live_minutes", "queued")]
    with pytest.raises(ValueError, match="not a scoring kind"), unit_of_work(session_factory) as session:
        enqueue_scoring(session, "score_live_minutes", trip_id)

    with unit_of_work(session_factory) as session:  # the first runs: one more may wait behind it, not two
        session.get(Job, first_id).status = "running"
    with unit_of_work(session_factory) as session:
        successor = enqueue_scoring(session, REREAD_TRIP, trip_id)
        assert successor is not None and enqueue_scoring(session, SCORE_TRIP, trip_id) is None
        successor_id = successor.id
    # the first's worker dies: with the successor queued it is superseded, not queued a second time
    assert requeue_expired(session_factory, lease_s=0) == 0
    with session_factory() as session:
        job = session.get(Job, first_id)
        assert job.status == "done" and job.error.startswith("WorkerLost, superseded"), job.error
    handlers["reread_trip"] = _mark_scored
    assert run_job(session_factory, successor_id) == "done"
    with unit_of_work(session_factory) as session:
        again = enqueue_scoring(session, SCORE_TRIP, trip_id)
        assert again is not None
        session.flush()
        again.status = "running"
    # alone, an interrupted scoring goes back to the queue as before
    assert requeue_expired(session_factory, lease_s=0) == 1
    assert [st for k, st in _jobs_of(session_factory, trip_id) if k == "score_trip"] == ["done", "queued"]


def test_a_scoring_for_a_trip_that_is_gone_is_its_foreign_keys_error_not_already_queued(
    session_factory,
) -> None:
    from sqlalchemy.exc import IntegrityError

    with pytest.raises(IntegrityError, match="(?i)foreign key"), unit_of_work(session_factory) as session:
        enqueue_scoring(session, SCORE_TRIP, 987_654)


@pytest.mark.parametrize(
    "migrated_url", [pytest.param("postgresql", marks=pytest.mark.postgres)], indirect=True
)
def test_two_requests_at_once_queue_one_scoring(session_factory, trip_id) -> None:
    """Two transactions queue a scoring of one trip at the same moment (both have checked that it had none):
    on PostgreSQL the second's insert waits for the first's commit, then finds the index taken and adds
    nothing."""
    first = session_factory()
    assert enqueue_scoring(first, REREAD_TRIP, trip_id) is not None  # not committed yet
    second: list = []
    worker = threading.Thread(
        target=lambda: second.append(_enqueue_and_commit(session_factory, trip_id)), daemon=True
    )
    worker.start()
    worker.join(0.5)
    assert worker.is_alive()  # waiting on the first transaction's index entry
    first.commit()
    first.close()
    worker.join(10)
    assert second == [None]
    assert _jobs_of(session_factory, trip_id) == [("reread_trip", "queued")]


def _enqueue_and_commit(session_factory, trip_id: int):
    with unit_of_work(session_factory) as session:
        job = enqueue_scoring(session, SCORE_TRIP, trip_id)
        return None if job is None else job.id
