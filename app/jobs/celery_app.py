"""Celery application for scale-out workers; imported only when ECOLEAF_JOB_BACKEND=celery.

Run workers with ``ecoleaf worker`` (or ``celery -A app.jobs.celery_app worker``). The task wraps the
same :func:`app.jobs.runner.run_job` as the local pool; job state stays in the database.
"""

from __future__ import annotations

from functools import lru_cache

from celery import Celery
from sqlalchemy.orm import Session, sessionmaker

from app.config import get_settings
from app.db import make_engine, make_session_factory
from app.jobs.registry import load_handlers
from app.jobs.runner import run_job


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


@lru_cache(maxsize=1)
def _factory() -> sessionmaker[Session]:
    load_handlers()
    return make_session_factory(make_engine(get_settings().sqlalchemy_url))


@celery_app.task(name="ecoleaf.run_job")
def run_job_task(job_id: int) -> str:
    """Run job ``job_id`` in this worker process; returns its final status."""
    return run_job(_factory(), job_id, get_settings())
