"""Celery application for scale-out workers; imported only when ECOLEAF_JOB_BACKEND=celery.

Run workers with ``ecoleaf worker`` (or ``celery -A app.jobs.celery_app worker``). The task wraps the
same :func:`app.jobs.runner.run_job` as the local pool; job state stays in the database.
"""

from __future__ import annotations

from functools import lru_cache

from celery import Celery
from celery.signals import worker_init
from sqlalchemy.orm import Session, sessionmaker

from app.config import get_settings
from app.db import make_engine, make_session_factory
from app.jobs.registry import load_handlers
from app.jobs.runner import run_job
from app.jobs.sweep import beat_schedule, enqueue_sweep_if_due


def make_celery(broker_url: str) -> Celery:
    """The Celery app: Redis broker, no result backend (job state and errors live in the jobs table)."""
    app = Celery("ecoleaf", broker=broker_url)
    app.conf.update(
        task_ignore_result=True,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_serializer="json",
        accept_content=["json"],
        broker_connection_retry_on_startup=True,
    )
    return app


celery_app = make_celery(get_settings().redis_url)
celery_app.conf.beat_schedule = beat_schedule(get_settings())


@lru_cache(maxsize=1)
def _factory() -> sessionmaker[Session]:
    load_handlers()
    return make_session_factory(make_engine(get_settings().sqlalchemy_url))


@worker_init.connect
def _load_handlers_at_start(**_kwargs) -> None:
    """Import the job handlers, and with them the engine, when a worker starts (before its pool forks), so its
    first job does not wait for those imports; time them (the jobs' metrics, as ``ecoleaf worker``'s local pool
    does) and, with settings ``gc_freeze``, move what was loaded out of the garbage collector's reach (as the API
    and the local worker do after start-up: the forked children share it, and no full collection scans it)."""
    from app.config import freeze_start_up_objects
    from app.metrics import instrument_jobs

    load_handlers()
    instrument_jobs()
    if get_settings().gc_freeze:
        freeze_start_up_objects()


@celery_app.task(name="ecoleaf.run_job")
def run_job_task(job_id: int) -> str:
    """Run job ``job_id`` in this worker process; returns its final status."""
    return run_job(_factory(), job_id, get_settings())


@celery_app.task(name="ecoleaf.schedule_gc_blobs")
def schedule_gc_blobs_task() -> int | None:
    """Queue the orphan-blob sweep if it is due (app/jobs/sweep.py) and send it to a worker; returns its job id."""
    return enqueue_sweep_if_due(_factory(), get_settings(), run_job_task.delay)
