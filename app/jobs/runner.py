"""Running one job: claim it, call its handler in a transaction, record the outcome.

State lives in the ``jobs`` table: queued → running → done | failed. Claiming is a conditional UPDATE
(``status='queued'``), so two workers never run the same job. A job is idempotent by contract (the
handler replaces the trip's results in its one transaction), so re-running an interrupted job is safe.

A running job holds a lease: while its handler runs, the worker renews the job's ``updated_at`` every third of
``job_lease_s``. A running job whose lease has not been renewed for ``job_lease_s`` belonged to a worker that died
(SIGKILL, OOM, a lost host): :func:`requeue_expired` puts it back in the queue, at every worker's start-up and on
every idle poll of the local executor, while the jobs of live workers are left alone; after ``job_max_attempts``
such interruptions the job (and its trip) is failed instead. A worker that outlived its
lease (stalled past it, its job taken again) cannot finish: its final UPDATE is fenced on the attempt it claimed,
so its work is rolled back (``lease-lost``) and only the new attempt's results are written.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta
from typing import Self

from sqlalchemy import select, text, update
from sqlalchemy.exc import IntegrityError, SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings, get_settings
from app.db import after_commit, unit_of_work
from app.jobs.registry import JOB_HANDLERS, JOB_ID_KINDS
from app.models import SCORING_KINDS, Job, Trip, utcnow

log = logging.getLogger(__name__)

Dispatch = Callable[[int], None]


JOBS_CHANNEL = "ecoleaf_jobs"
"""The PostgreSQL channel a queued job is announced on: ``NOTIFY`` in the transaction that queues it, delivered
when it commits (never for a rolled-back job); a separate ``ecoleaf worker`` LISTENs and starts it at once
(:class:`app.jobs.executor.LocalExecutor`) instead of at its next poll."""
NOTIFY_JOBS = text(f"NOTIFY {JOBS_CHANNEL}")


def enqueue(session: Session, kind: str, trip_id: int | None, dispatch: Dispatch | None = None) -> Job:
    """Add a queued job in the caller's transaction; ``dispatch(job_id)`` is called once it commits (on
    PostgreSQL it is also announced on :data:`JOBS_CHANNEL` then)."""
    job = Job(kind=kind, trip_id=trip_id, status="queued", attempts=0)
    session.add(job)
    session.flush()
    if session.get_bind().dialect.name == "postgresql":
        session.execute(NOTIFY_JOBS)  # one per channel and transaction: PostgreSQL folds repeats
    if dispatch is not None:
        job_id = job.id
        after_commit(session, lambda: dispatch(job_id))
    return job


def enqueue_scoring(
    session: Session, kind: str, trip_id: int, dispatch: Dispatch | None = None
) -> Job | None:
    """:func:`enqueue` a job of one of :data:`app.models.SCORING_KINDS` for ``trip_id``, or None when the trip
    already has one queued: then nothing is added (that one scores the trip with what is current when it runs).

    A trip has at most one such job queued (the partial unique index ``ix_jobs_one_scoring_per_trip``): of two
    requests that queue one at the same moment, the second's insert fails (on PostgreSQL it waits for the first's
    commit), and that is answered here as "already queued", so a check for a busy trip followed by this call
    cannot queue two scorings of one trip. A scoring that is *running* does not count: the one queued here scores
    the trip again after it (``score_stored_trip`` takes the trip's row lock), with what changed meanwhile.
    """
    if kind not in SCORING_KINDS:
        raise ValueError(f"enqueue_scoring: {kind!r} is not a scoring kind {SCORING_KINDS}")
    try:
        with session.begin_nested():
            return enqueue(session, kind, trip_id, dispatch)
    except IntegrityError:
        queued = select(Job.id).where(
            Job.trip_id == trip_id, Job.kind.in_(SCORING_KINDS), Job.status == "queued"
        )
        if session.scalar(queued.limit(1)) is None:
            raise  # not the index (a trip deleted meanwhile: its foreign key)
        return None


@dataclass(frozen=True)
class _Claimed:
    """The attempt a worker claimed: the job's kind, trip and attempt number."""

    kind: str
    trip_id: int | None
    attempt: int


def _claim(factory: sessionmaker[Session], job_id: int) -> _Claimed | None:
    """Claim job ``job_id`` if it is queued and its kind has a handler (one conditional UPDATE ... RETURNING),
    its trip ``processing``; None when it is not claimable (missing, not queued, no handler)."""
    with unit_of_work(factory) as session:
        now = utcnow()
        claimed = session.execute(
            update(Job)
            .where(Job.id == job_id, Job.status == "queued", Job.kind.in_(list(JOB_HANDLERS)))
            .values(status="running", attempts=Job.attempts + 1, started_at=now, updated_at=now, error=None)
            .returning(Job.kind, Job.trip_id, Job.attempts)
        ).one_or_none()
        if claimed is None:
            return None
        job = _Claimed(*claimed)
        if job.trip_id is not None:
            session.execute(
                update(Trip)
                .where(Trip.id == job.trip_id, Trip.status == "queued")
                .values(status="processing")
            )
        return job


def _unclaimed(factory: sessionmaker[Session], job_id: int) -> str:
    """Why job ``job_id`` was not claimed: ``missing``, its status, or ``queued`` (no handler for its kind),
    else ``claimed-elsewhere`` (another worker took it meanwhile)."""
    with factory() as session:
        job = session.get(Job, job_id)
        if job is None:
            log.warning("job %s does not exist", job_id)
            return "missing"
        if job.status != "queued":
            return job.status
        if job.kind not in JOB_HANDLERS:
            log.warning(
                "job %s of kind %r stays queued: no handler registered for that kind", job_id, job.kind
            )
            return "queued"
    return "claimed-elsewhere"


class LeaseLost(Exception):
    """The job was taken again while this worker ran it (its lease had expired): this attempt's work is void."""


class _Lease:
    """Renews the lease of attempt ``attempt`` of job ``job_id`` every ``lease_s / 3`` [s] in a thread."""

    def __init__(self, factory: sessionmaker[Session], job_id: int, attempt: int, lease_s: float) -> None:
        self.factory, self.job_id, self.attempt, self.lease_s = factory, job_id, attempt, lease_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._renew, name=f"ecoleaf-lease-{job_id}", daemon=True)

    def _renew(self) -> None:
        while not self._stop.wait(self.lease_s / 3):
            try:
                with unit_of_work(self.factory) as session:
                    session.execute(
                        _attempt(update(Job), self.job_id, self.attempt).values(updated_at=utcnow())
                    )
            except SQLAlchemyError as exc:  # the database away: the next renewal tries again
                log.warning("job %s: renewing its lease failed: %s", self.job_id, type(exc).__name__)

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *_exc) -> None:
        self._stop.set()
        self._thread.join()


def _attempt(query, job_id: int, attempt: int):
    """``query`` (an UPDATE of jobs) cut to job ``job_id`` while attempt ``attempt`` still holds it."""
    return query.where(Job.id == job_id, Job.status == "running", Job.attempts == attempt)


def run_job(factory: sessionmaker[Session], job_id: int, settings: Settings | None = None) -> str:
    """Run job ``job_id`` if it is queued and its kind has a handler; returns the job's status after
    (``lease-lost`` when the job was taken again meanwhile: nothing of this run is kept).

    The handler gets ``settings`` (storage folders, the lease and the like); None means this process's
    :func:`app.config.get_settings`.
    """
    settings = settings if settings is not None else get_settings()
    job = _claim(factory, job_id)  # the common case in one statement; why not, only when it was not claimed
    if job is None:
        return _unclaimed(factory, job_id)
    handler = JOB_HANDLERS[job.kind]
    attempt = job.attempt
    try:
        with _Lease(factory, job_id, attempt, settings.job_lease_s), unit_of_work(factory) as session:
            subject = job_id if job.kind in JOB_ID_KINDS else job.trip_id
            handler(session, subject, settings)
            finished = _attempt(update(Job), job_id, attempt).values(
                status="done", finished_at=utcnow(), error=None
            )
            if session.execute(finished).rowcount != 1:
                raise LeaseLost
    except LeaseLost:
        log.warning(
            "job %s lost its lease while running (taken again): attempt %d rolled back", job_id, attempt
        )
        return "lease-lost"
    except Exception as exc:
        message = f"{type(exc).__name__}: {exc}"[:2000]
        log.exception("job %s (%s) failed", job_id, job.kind)
        with unit_of_work(factory) as session:
            failed = _attempt(update(Job), job_id, attempt).values(
                status="failed", finished_at=utcnow(), error=message
            )
            if session.execute(failed).rowcount != 1:
                return "lease-lost"
            if job.trip_id is not None:
                session.execute(
                    update(Trip).where(Trip.id == job.trip_id).values(status="failed", error=message)
                )
        return "failed"
    return "done"


def requeue_expired(factory: sessionmaker[Session], lease_s: float, max_attempts: int | None = None) -> int:
    """Running jobs whose lease was last renewed more than ``lease_s`` [s] ago (their worker died) go back to
    queued; ``lease_s=0`` takes every running job (one process alone at its start-up). Returns how many.

    A job that has already been started ``max_attempts`` times (default ``job_max_attempts``) is failed instead,
    with its trip: a job whose every attempt takes its worker down (out of memory, a crash in native code)
    would otherwise be re-queued, and kill a worker, forever. An interrupted scoring of a trip that has another
    scoring queued (:func:`enqueue_scoring`) is finished as ``done``, superseded: the queued one scores the trip.
    """
    limit = max_attempts if max_attempts is not None else get_settings().job_max_attempts
    with unit_of_work(factory) as session:
        now = utcnow()
        expired = (Job.status == "running", Job.updated_at <= now - timedelta(seconds=lease_s))
        # one statement when no lease expired (every idle poll of every worker asks)
        found = session.execute(select(Job.id, Job.trip_id, Job.attempts).where(*expired)).all()
        poisoned = [row for row in found if row.attempts >= limit]
        for job_id, trip_id, attempts in poisoned:
            message = (
                f"WorkerLost: the worker running this job stopped (killed, out of memory or crashed) on each of "
                f"its {attempts} attempts (job_max_attempts {limit}); not retried"
            )
            failed = update(Job).where(Job.id == job_id, *expired, Job.attempts == attempts)
            if session.execute(failed.values(status="failed", finished_at=now, error=message)).rowcount:
                if trip_id is not None:
                    session.execute(
                        update(Trip).where(Trip.id == trip_id).values(status="failed", error=message)
                    )
                log.error("job %s failed: %s", job_id, message)
        if len(poisoned) == len(found):
            return 0
        queued_scoring = select(Job.trip_id).where(
            Job.status == "queued", Job.kind.in_(SCORING_KINDS), Job.trip_id.is_not(None)
        )
        session.execute(  # a trip has one scoring queued at most (ix_jobs_one_scoring_per_trip)
            update(Job)
            .where(
                *expired, Job.attempts < limit, Job.kind.in_(SCORING_KINDS), Job.trip_id.in_(queued_scoring)
            )
            .values(
                status="done",
                finished_at=now,
                updated_at=now,
                error="WorkerLost, superseded: the trip has another scoring queued, which scores it",
            )
            .execution_options(synchronize_session=False)
        )
        requeued = session.execute(
            update(Job).where(*expired, Job.attempts < limit).values(status="queued", updated_at=now)
        ).rowcount
    if requeued:
        log.warning("re-queued %d interrupted job(s) (lease of %g s expired)", requeued, lease_s)
    return requeued


def reconcile(
    factory: sessionmaker[Session], lease_s: float = 0.0, max_attempts: int | None = None
) -> list[int]:
    """At start-up: interrupted jobs (running, lease older than ``lease_s`` [s], see :func:`requeue_expired`) go
    back to queued; returns all queued job ids, oldest first."""
    requeue_expired(factory, lease_s, max_attempts)
    with factory() as session:
        return list(session.scalars(select(Job.id).where(Job.status == "queued").order_by(Job.id)))


def queued_job_ids(factory: sessionmaker[Session], limit: int = 100) -> list[int]:
    """Queued jobs whose kind has a handler, oldest first (what a polling worker picks up)."""
    with factory() as session:
        query = select(Job.id).where(Job.status == "queued", Job.kind.in_(list(JOB_HANDLERS)))
        return list(session.scalars(query.order_by(Job.id).limit(limit)))
