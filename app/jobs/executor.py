"""Executors: where queued jobs run.

- :class:`InlineExecutor` runs a job synchronously when it is dispatched (tests, scripts);
- :class:`LocalExecutor` is the embedded default: N daemon threads take dispatched job ids from an
  in-memory queue and, when idle, poll the database for queued jobs (so work queued by another process
  or before a restart is picked up) every ``poll_s`` and at once after each job they ran (a separate
  ``ecoleaf worker`` gets no dispatched ids: it would otherwise wait ``poll_s`` between queued jobs), after
  re-queueing the running jobs whose lease expired (their worker died,
  :func:`app.jobs.runner.requeue_expired`; at most every ``poll_s``) and queueing the orphan-blob sweep when it
  is due (:mod:`app.jobs.sweep`); after its first job it freezes the garbage collector's objects once more
  (settings ``gc_freeze``: what that job loaded joins the start-up's in the permanent generation). With
  ``listen`` (``ecoleaf worker`` on PostgreSQL) a thread LISTENs on :data:`app.jobs.runner.JOBS_CHANNEL` and
  wakes a job thread to poll as soon as another process commits a queued job (a live minute's scoring starts
  at once, not up to ``poll_s`` later); the poll stays the safety net (a notification lost with a dropped
  connection, leases that expired);
- :class:`CeleryExecutor` sends the job id to the Celery task of :mod:`app.jobs.celery_app`.

All of them call :func:`app.jobs.runner.run_job`, the one implementation of running a job, with the
settings they were made with (so a job runs against the same storage as the app that queued it; a Celery
worker uses its own process settings).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from typing import Protocol

from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings, freeze_start_up_objects, get_settings
from app.db import psycopg_conninfo
from app.jobs.runner import JOBS_CHANNEL, queued_job_ids, reconcile, requeue_expired, run_job
from app.jobs.sweep import check_every_s, enqueue_sweep_if_due

log = logging.getLogger(__name__)


class Executor(Protocol):
    def start(self) -> None: ...

    def submit(self, job_id: int) -> None: ...

    def shutdown(self) -> None: ...


class NullExecutor:
    """Dispatch does nothing: jobs stay queued for a separate ``ecoleaf worker`` process."""

    def start(self) -> None:
        return None

    def submit(self, job_id: int) -> None:
        return None

    def shutdown(self) -> None:
        return None


class InlineExecutor:
    """Run each job in the caller's thread, right after its row commits."""

    def __init__(self, factory: sessionmaker[Session], settings: Settings | None = None) -> None:
        self.factory = factory
        self.settings = settings

    def start(self) -> None:
        settings = self.settings or get_settings()
        for job_id in reconcile(self.factory, settings.job_lease_s, settings.job_max_attempts):
            run_job(self.factory, job_id, self.settings)

    def submit(self, job_id: int) -> None:
        run_job(self.factory, job_id, self.settings)

    def shutdown(self) -> None:
        return None


class _Outage:
    """The log of one thing that keeps failing while the database is away (a worker's poll, its LISTEN): the
    first failure a warning (with its traceback when ``trace``), then one a minute while it lasts instead of one
    every poll, and a line when it works again (a 10 s outage used to log 5 tracebacks per job thread)."""

    REPEAT_S = 60.0

    def __init__(self, what: str, *, trace: bool) -> None:
        self.what, self.trace = what, trace
        self._since: float | None = None  # monotonic time of the outage's first failure
        self._told = 0.0
        self._lock = threading.Lock()

    def failed(self, exc: BaseException, meanwhile: str) -> None:
        now = time.monotonic()
        with self._lock:
            first = self._since is None
            if first:
                self._since = now
            elif now - self._told < self.REPEAT_S:
                return
            self._told, since = now, self._since
        if first:
            log.warning("worker: %s failed (%s); %s", self.what, type(exc).__name__, meanwhile,
                        exc_info=exc if self.trace else None)  # fmt: skip
        else:
            log.warning(
                "worker: %s still failing after %.0f s (%s)", self.what, now - since, type(exc).__name__
            )

    def worked(self) -> None:
        with self._lock:
            since, self._since = self._since, None
        if since is not None:
            log.warning("worker: %s works again after %.0f s", self.what, time.monotonic() - since)


_WAKE = -1  # not a job id: put on the queue by shutdown() to wake the threads
_POLL = -2  # not a job id: a job was announced, poll the database now


class LocalExecutor:
    """A pool of worker threads in this process."""

    def __init__(
        self,
        factory: sessionmaker[Session],
        workers: int,
        *,
        poll_s: float = 2.0,
        settings: Settings | None = None,
        listen: bool = False,
    ) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.factory = factory
        self.settings = settings
        self.workers = workers
        self.poll_s = poll_s
        self.lease_s = (settings or get_settings()).job_lease_s
        self.max_attempts = (settings or get_settings()).job_max_attempts
        self.sweep_check_s = check_every_s(settings or get_settings())
        self._next_sweep_check = 0.0  # monotonic [s]
        self._queue: queue.Queue[int] = queue.Queue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._frozen_after_job = False
        engine = factory.kw.get("bind")
        self.listen = listen and engine is not None and engine.dialect.name == "postgresql"
        self.listening = threading.Event()  # set while the LISTEN connection is open (tests, diagnostics)
        self._poll_pending = threading.Event()
        self._poll_outage = _Outage("polling for queued jobs", trace=True)  # shared by the job threads
        self._listen_outage = _Outage("listening for queued jobs", trace=False)

    def start(self) -> None:
        for job_id in reconcile(self.factory, self.lease_s, self.max_attempts):
            self._queue.put(job_id)
        self._next_sweep_check = time.monotonic() + self.sweep_check_s  # not while starting up
        for i in range(self.workers):
            thread = threading.Thread(target=self._loop, name=f"ecoleaf-job-{i}", daemon=True)
            thread.start()
            self._threads.append(thread)
        if self.listen:
            thread = threading.Thread(target=self._listen, name="ecoleaf-job-listener", daemon=True)
            thread.start()
            self._threads.append(thread)

    def submit(self, job_id: int) -> None:
        self._queue.put(job_id)

    def _loop(self) -> None:
        asked_at = -math.inf  # monotonic time of this thread's last look for expired leases [s]
        just_ran = False  # a job just ended: ask the database for the next one at once, not after poll_s
        while not self._stop.is_set():
            try:
                job_id = self._queue.get(timeout=0 if just_ran else self.poll_s)
            except queue.Empty:
                job_id = _POLL
            if job_id == _POLL:
                just_ran = False
                self._poll_pending.clear()
                try:
                    if time.monotonic() - asked_at >= self.poll_s:
                        asked_at = time.monotonic()
                        requeue_expired(self.factory, self.lease_s, self.max_attempts)
                    for queued in queued_job_ids(self.factory, limit=self.workers):
                        self._queue.put(queued)
                    self._schedule_sweep()
                except Exception as exc:  # noqa: BLE001 - the database away (logged by _Outage): the thread outlives it
                    self._poll_outage.failed(exc, f"polling again every {self.poll_s:g} s")
                else:
                    self._poll_outage.worked()
                continue
            if job_id == _WAKE:
                continue
            try:
                run_job(self.factory, job_id, self.settings)
            except Exception:
                log.exception("worker could not run job %s", job_id)
            just_ran = True
            self._freeze_after_first_job()

    def _listen(self) -> None:
        """LISTEN on :data:`JOBS_CHANNEL` on a connection of its own and wake a job thread to poll at each
        notification (one pending wake-up at a time); after a failure, connect again ``poll_s`` later."""
        import psycopg

        conninfo = psycopg_conninfo(self.factory.kw["bind"].url)
        while not self._stop.is_set():
            try:
                with psycopg.connect(conninfo, autocommit=True) as conn:
                    conn.execute(f"LISTEN {JOBS_CHANNEL}")
                    self.listening.set()
                    self._listen_outage.worked()
                    self._poll_now()  # what was queued while nobody listened
                    while not self._stop.is_set():
                        for _ in conn.notifies(timeout=1.0, stop_after=1):  # the stop is seen within 1 s
                            self._poll_now()
            except psycopg.Error as exc:
                self._listen_outage.failed(exc, f"polling every {self.poll_s:g} s meanwhile")
                self._stop.wait(self.poll_s)
            finally:
                self.listening.clear()

    def _poll_now(self) -> None:
        if not self._poll_pending.is_set():
            self._poll_pending.set()
            self._queue.put(_POLL)

    def _freeze_after_first_job(self) -> None:
        """Once the first job ran (with ``gc_freeze``): freeze what it loaded too. The engine's kernels, the
        modules imported on first use and the statement caches (≈ 50,000 objects after a scoring job) would
        otherwise stay in the collector's oldest generation, and every full collection would scan them again."""
        if self._frozen_after_job:
            return
        self._frozen_after_job = True
        if (self.settings or get_settings()).gc_freeze:
            freeze_start_up_objects()

    def _schedule_sweep(self) -> None:
        """Queue the orphan-blob sweep when it is due (app/jobs/sweep.py), asking at most every sweep_check_s."""
        if self.sweep_check_s <= 0 or time.monotonic() < self._next_sweep_check:
            return
        self._next_sweep_check = time.monotonic() + self.sweep_check_s
        enqueue_sweep_if_due(self.factory, self.settings or get_settings(), self.submit)

    def shutdown(self) -> None:
        self._stop.set()
        for _ in self._threads:  # wakes a thread waiting on the queue (up to poll_s) at once
            self._queue.put(_WAKE)
        for thread in self._threads:
            thread.join(timeout=30)
        self._threads.clear()


class CeleryExecutor:
    """Send job ids to Celery workers (``ecoleaf worker`` with ECOLEAF_JOB_BACKEND=celery).

    A publish that fails (the Redis broker away) never fails the request that queued the job: the job is
    already committed as ``queued``, its id is held in memory and a thread (started by :meth:`start`) tries to
    publish the held ids every ``retry_s`` until Redis takes them (an attempt against a stopped Redis is one
    refused connection, a few milliseconds). A restart of the process publishes every queued job again
    (``reconcile``), so an id held here when the process dies is not lost either. Publishing twice is harmless:
    ``run_job`` claims a job only once.
    """

    def __init__(self, factory: sessionmaker[Session], *, retry_s: float = 1.0) -> None:
        self.factory = factory
        self.retry_s = retry_s
        self._pending: set[int] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        for job_id in reconcile(self.factory):
            self.submit(job_id)
        self._thread = threading.Thread(
            target=self._republish_loop, name="ecoleaf-celery-publish", daemon=True
        )
        self._thread.start()

    def submit(self, job_id: int) -> None:
        """Publish ``job_id`` at once (one attempt, no retries: a refused connection fails in milliseconds);
        on failure hold it for the re-publishing thread. Never raises: it runs after the job's commit."""
        error = self._publish(job_id)
        if error is not None:
            log.warning("job %s not published (%s): held until Redis takes it", job_id, error)
            with self._lock:
                self._pending.add(job_id)

    def pending(self) -> list[int]:
        """Job ids whose publish failed and waits for a retry, in id order."""
        with self._lock:
            return sorted(self._pending)

    def _publish(self, job_id: int) -> str | None:
        """One attempt to hand ``job_id`` to the broker; None, or why it failed."""
        from app.jobs.celery_app import run_job_task

        try:
            run_job_task.apply_async((job_id,), retry=True, retry_policy={"max_retries": 0})
        except Exception as exc:  # noqa: BLE001 - whatever the broker's client raises, the job stays held
            return f"{type(exc).__name__}: {exc}"
        return None

    def _republish_loop(self) -> None:
        while not self._stop.wait(self.retry_s):
            published = 0
            for job_id in self.pending():
                if self._publish(job_id) is not None:
                    break
                published += 1
                with self._lock:
                    self._pending.discard(job_id)
            if published:
                log.warning("Redis takes jobs again: %d held job(s) published", published)

    def shutdown(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None


def make_executor(settings: Settings, factory: sessionmaker[Session]) -> Executor:
    """The executor the settings ask for (inline, celery, a local pool, or none when workers=0)."""
    if settings.jobs_inline:
        return InlineExecutor(factory, settings)
    if settings.job_backend == "celery":
        return CeleryExecutor(factory)
    if settings.workers > 0:
        return LocalExecutor(factory, settings.workers, settings=settings)
    return NullExecutor()
