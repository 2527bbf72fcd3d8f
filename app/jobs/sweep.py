"""The orphan-blob sweep on a schedule (issue 14): a ``gc_blobs`` job every ``gc_blobs_interval_s``.

Whatever runs jobs asks :func:`enqueue_sweep_if_due` every :func:`check_every_s`: the local executor's idle loop,
and Celery beat's ``ecoleaf.schedule_gc_blobs`` task (:mod:`app.jobs.celery_app`). It queues a ``gc_blobs`` job
when no sweep is queued or running and the newest one was queued at least the interval ago. The check and the
insert hold a database lock (PostgreSQL: a transaction-level advisory lock; SQLite: the write lock, taken first),
so processes asking at once queue one job, and the job's claim (app/jobs/runner.py) runs it once: one sweep at a
time across processes. Its handler (app/services/blob_sweep.py) removes what ``ecoleaf gc-blobs --delete`` would,
the files older than ``gc_blobs_grace_s``, so an upload in flight is never swept.
"""

from __future__ import annotations

from datetime import timedelta

from sqlalchemy import func, select, text, update
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import unit_of_work
from app.jobs.registry import GC_BLOBS
from app.jobs.runner import Dispatch, enqueue
from app.models import Job, utcnow

#: how often a scheduler asks whether a sweep is due, at most [s]
CHECK_S = 60.0
#: key of the PostgreSQL advisory lock that the scheduling holds ("eclg")
ADVISORY_LOCK_KEY = 0x65636C67


def check_every_s(settings: Settings) -> float:
    """How often a scheduler asks :func:`enqueue_sweep_if_due` [s]; 0 when the sweep is off."""
    return min(settings.gc_blobs_interval_s, CHECK_S)


def beat_schedule(settings: Settings) -> dict:
    """Celery beat's schedule (app/jobs/celery_app.py): ask whether the orphan-blob sweep is due every
    :func:`check_every_s` (none when it is off). Each ``ecoleaf worker`` runs its own beat; the sweep's lock
    queues one job however many ask. Here, not beside the Celery app, so that reading it imports no Celery."""
    every_s = check_every_s(settings)
    return {"gc-blobs": {"task": "ecoleaf.schedule_gc_blobs", "schedule": every_s}} if every_s > 0 else {}


def _lock(session: Session) -> None:
    if session.get_bind().dialect.name == "postgresql":
        session.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": ADVISORY_LOCK_KEY})
    else:  # SQLite: a write that changes nothing takes the database's write lock until the commit
        session.execute(update(Job).where(Job.id == -1).values(status="queued"))


def enqueue_sweep_if_due(
    factory: sessionmaker[Session], settings: Settings, dispatch: Dispatch | None = None
) -> int | None:
    """Queue a ``gc_blobs`` job if one is due (none queued or running, the last queued an interval ago or never);
    returns its id, else None (also when ``gc_blobs_interval_s`` is 0)."""
    if settings.gc_blobs_interval_s <= 0:
        return None
    with unit_of_work(factory) as session:
        _lock(session)
        busy = session.scalar(
            select(func.count())
            .select_from(Job)
            .where(Job.kind == GC_BLOBS, Job.status.in_(("queued", "running")))
        )
        last = session.scalar(select(func.max(Job.created_at)).where(Job.kind == GC_BLOBS))
        if busy or (last is not None and utcnow() - last < timedelta(seconds=settings.gc_blobs_interval_s)):
            return None
        return enqueue(session, GC_BLOBS, None, dispatch).id
