"""Running one job: claim it, call its handler in a transaction, record the outcome.

State lives in the ``jobs`` table: queued → running → done | failed. Claiming is a conditional UPDATE
(``status='queued'``), so two workers never run the same job. A job is idempotent by contract (the
handler replaces the trip's results), so re-running an interrupted job is safe.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings, get_settings
from app.db import after_commit, unit_of_work
from app.jobs.registry import JOB_HANDLERS, JOB_ID_KINDS
from app.models import Job, Trip, utcnow

log = logging.getLogger(__name__)

Dispatch = Callable[[int], None]


def enqueue(session: Session, kind: str, trip_id: int | None, dispatch: Dispatch | None = None) -> Job:
    """Add a queued job in the caller's transaction; ``dispatch(job_id)`` is called once it commits."""
    job = Job(kind=kind, trip_id=trip_id, status="queued", attempts=0)
    session.add(job)
    session.flush()
    if dispatch is not None:
        job_id = job.id
        after_commit(session, lambda: dispatch(job_id))
    return job


def _claim(factory: sessionmaker[Session], job_id: int) -> Job | None:
    with unit_of_work(factory) as session:
        now = utcnow()
        claimed = session.execute(
            update(Job)
            .where(Job.id == job_id, Job.status == "queued")
            .values(status="running", attempts=Job.attempts + 1, started_at=now, updated_at=now, error=None)
        ).rowcount
        if claimed != 1:
            return None
        job = session.get(Job, job_id)
        if job is not None and job.trip_id is not None:
            session.execute(
                update(Trip)
                .where(Trip.id == job.trip_id, Trip.status == "queued")
                .values(status="processing")
            )
        return job


def run_job(factory: sessionmaker[Session], job_id: int, settings: Settings | None = None) -> str:
    """Run job ``job_id`` if it is queued and its kind has a handler; returns the job's status after.

    The handler gets ``settings`` (storage folders and the like); None means this process's
    :func:`app.config.get_settings`.
    """
    with factory() as session:
        job = session.get(Job, job_id)
        if job is None:
            log.warning("job %s does not exist", job_id)
            return "missing"
        if job.status != "queued":
            return job.status
        handler = JOB_HANDLERS.get(job.kind)
        if handler is None:
            log.warning(
                "job %s of kind %r stays queued: no handler registered for that kind", job_id, job.kind
            )
            return "queued"
    job = _claim(factory, job_id)
    if job is None:
        return "claimed-elsewhere"
    try:
        with unit_of_work(factory) as session:
            subject = job_id if job.kind in JOB_ID_KINDS else job.trip_id
            handler(session, subject, settings if settings is not None else get_settings())
            session.execute(
                update(Job).where(Job.id == job_id).values(status="done", finished_at=utcnow(), error=None)
            )
    except Exception as exc:
        message = f"{type(exc).__name__}: {exc}"[:2000]
        log.exception("job %s (%s) failed", job_id, job.kind)
        with unit_of_work(factory) as session:
            session.execute(
                update(Job)
                .where(Job.id == job_id)
                .values(status="failed", finished_at=utcnow(), error=message)
            )
            if job.trip_id is not None:
                session.execute(
                    update(Trip).where(Trip.id == job.trip_id).values(status="failed", error=message)
                )
        return "failed"
    return "done"


def reconcile(factory: sessionmaker[Session]) -> list[int]:
    """At start-up: interrupted (running) jobs go back to queued; returns all queued job ids, oldest first."""
    with unit_of_work(factory) as session:
        interrupted = session.execute(
            update(Job).where(Job.status == "running").values(status="queued", updated_at=utcnow())
        ).rowcount
        if interrupted:
            log.warning("re-queued %d interrupted job(s)", interrupted)
        return list(session.scalars(select(Job.id).where(Job.status == "queued").order_by(Job.id)))


def queued_job_ids(factory: sessionmaker[Session], limit: int = 100) -> list[int]:
    """Queued jobs whose kind has a handler, oldest first (what a polling worker picks up)."""
    with factory() as session:
        query = select(Job.id).where(Job.status == "queued", Job.kind.in_(list(JOB_HANDLERS)))
        return list(session.scalars(query.order_by(Job.id).limit(limit)))
