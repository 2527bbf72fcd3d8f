"""The Celery task wraps the same runner: eager mode always, a real worker on Redis when reachable."""

from __future__ import annotations

import os
import time

import pytest

from app.config import get_settings
from app.db import unit_of_work
from app.jobs import JOB_HANDLERS, CeleryExecutor, enqueue, load_handlers
from app.models import Job, Trip
from tests.conftest import add_bare_trip, skip_unless_ci

REDIS_ENV = "ECOLEAF_TEST_REDIS_URL"


@pytest.fixture
def celery_module(database_url, monkeypatch):
    """app.jobs.celery_app bound to the test database (and, when set, the test Redis broker)."""
    monkeypatch.setenv("ECOLEAF_DATABASE_URL", database_url)
    monkeypatch.setenv("ECOLEAF_GC_FREEZE", "false")  # a worker started here must not freeze the test process
    if os.environ.get(REDIS_ENV):
        monkeypatch.setenv(
            "ECOLEAF_REDIS_URL", os.environ[REDIS_ENV]
        )  # read when the module is first imported
    get_settings.cache_clear()
    from app.jobs import celery_app as module

    module._factory.cache_clear()
    load_handlers()  # import the real handlers now, so the task's own load_handlers() cannot replace the test's
    saved = dict(JOB_HANDLERS)
    JOB_HANDLERS.clear()
    yield module
    JOB_HANDLERS.clear()
    JOB_HANDLERS.update(saved)
    if module._factory.cache_info().currsize:
        module._factory().kw["bind"].dispose()  # close the task's pooled connections
    module._factory.cache_clear()
    get_settings.cache_clear()


def _queued_job(session_factory) -> int:
    with unit_of_work(session_factory) as session:
        trip = add_bare_trip(session)
        return enqueue(session, "score_trip", trip.id).id


def _score(session, trip_id: int, settings) -> None:
    session.get(Trip, trip_id).status = "scored"
    session.flush()


def _job(session_factory, job_id: int) -> tuple[str, int, str]:
    with session_factory() as session:
        job = session.get(Job, job_id)
        return job.status, job.attempts, session.get(Trip, job.trip_id).status


def test_celery_executor_eager(celery_module, session_factory) -> None:
    JOB_HANDLERS["score_trip"] = _score
    job_id = _queued_job(session_factory)
    celery_module.celery_app.conf.task_always_eager = True
    try:
        CeleryExecutor(session_factory).submit(job_id)
    finally:
        celery_module.celery_app.conf.task_always_eager = False
    assert _job(session_factory, job_id) == ("done", 1, "scored")


def test_celery_worker_start_times_the_jobs_and_freezes_the_collector(celery_module, monkeypatch) -> None:
    # worker_init, before the pool forks: the handlers imported and timed (the jobs' metrics), and with
    # gc_freeze the loaded objects frozen, as the API's start-up and the local worker do
    import app.config

    frozen: list[int] = []
    monkeypatch.setattr(app.config, "freeze_start_up_objects", lambda: frozen.append(1))
    JOB_HANDLERS["score_trip"] = _score
    for gc_freeze, expected in (("false", []), ("true", [1])):
        monkeypatch.setenv("ECOLEAF_GC_FREEZE", gc_freeze)
        get_settings.cache_clear()
        celery_module._load_handlers_at_start()
        assert frozen == expected
    handler = JOB_HANDLERS["score_trip"]
    assert handler is not _score and getattr(handler, "_ecoleaf_timed", False)
    celery_module._load_handlers_at_start()  # once per handler
    assert JOB_HANDLERS["score_trip"] is handler


@pytest.mark.slow
def test_celery_worker_on_redis(celery_module, session_factory, database_url) -> None:
    url = os.environ.get(REDIS_ENV)
    if not url:
        skip_unless_ci(f"{REDIS_ENV} unset: no Redis server for a real Celery worker")
    import redis
    from celery.contrib.testing.worker import start_worker

    try:
        redis.Redis.from_url(url, socket_connect_timeout=2).ping()
    except redis.RedisError:
        skip_unless_ci(f"{REDIS_ENV} unreachable")
    if not database_url.startswith("sqlite"):
        pytest.skip("one database backend is enough for the broker round trip")
    JOB_HANDLERS["score_trip"] = _score
    app = celery_module.celery_app
    if app.conf.broker_url != url:
        skip_unless_ci("app.jobs.celery_app was imported before the test broker was configured")
    job_id = _queued_job(session_factory)
    with start_worker(app, pool="solo", perform_ping_check=False, shutdown_timeout=20):
        CeleryExecutor(session_factory).submit(job_id)
        deadline = time.monotonic() + 60
        while _job(session_factory, job_id)[0] != "done" and time.monotonic() < deadline:
            time.sleep(0.1)
    assert _job(session_factory, job_id) == ("done", 1, "scored")
