"""Executors: where queued jobs run.

- :class:`InlineExecutor` runs a job synchronously when it is dispatched (tests, scripts);
- :class:`LocalExecutor` is the embedded default: N daemon threads take dispatched job ids from an
  in-memory queue and, when idle, poll the database for queued jobs (so work queued by another process
  or before a restart is picked up);
- :class:`CeleryExecutor` sends the job id to the Celery task of :mod:`app.jobs.celery_app`.

All of them call :func:`app.jobs.runner.run_job`, the one implementation of running a job, with the
settings they were made with (so a job runs against the same storage as the app that queued it; a Celery
worker uses its own process settings).
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import Protocol

from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.jobs.runner import queued_job_ids, reconcile, run_job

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
        for job_id in reconcile(self.factory):
            run_job(self.factory, job_id, self.settings)

    def submit(self, job_id: int) -> None:
        run_job(self.factory, job_id, self.settings)

    def shutdown(self) -> None:
        return None


class LocalExecutor:
    """A pool of worker threads in this process."""

    def __init__(
        self,
        factory: sessionmaker[Session],
        workers: int,
        *,
        poll_s: float = 2.0,
        settings: Settings | None = None,
    ) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.factory = factory
        self.settings = settings
        self.workers = workers
        self.poll_s = poll_s
        self._queue: queue.Queue[int] = queue.Queue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def start(self) -> None:
        for job_id in reconcile(self.factory):
            self._queue.put(job_id)
        for i in range(self.workers):
            thread = threading.Thread(target=self._loop, name=f"ecoleaf-job-{i}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def submit(self, job_id: int) -> None:
        self._queue.put(job_id)

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                job_id = self._queue.get(timeout=self.poll_s)
            except queue.Empty:
                for queued in queued_job_ids(self.factory, limit=self.workers):
                    self._queue.put(queued)
                continue
            try:
                run_job(self.factory, job_id, self.settings)
            except Exception:
                log.exception("worker could not run job %s", job_id)

    def shutdown(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=30)
        self._threads.clear()


class CeleryExecutor:
    """Send job ids to Celery workers (``ecoleaf worker`` with ECOLEAF_JOB_BACKEND=celery)."""

    def __init__(self, factory: sessionmaker[Session]) -> None:
        self.factory = factory

    def start(self) -> None:
        for job_id in reconcile(self.factory):
            self.submit(job_id)

    def submit(self, job_id: int) -> None:
        from app.jobs.celery_app import run_job_task

        run_job_task.delay(job_id)

    def shutdown(self) -> None:
        return None


def make_executor(settings: Settings, factory: sessionmaker[Session]) -> Executor:
    """The executor the settings ask for (inline, celery, a local pool, or none when workers=0)."""
    if settings.jobs_inline:
        return InlineExecutor(factory, settings)
    if settings.job_backend == "celery":
        return CeleryExecutor(factory)
    if settings.workers > 0:
        return LocalExecutor(factory, settings.workers, settings=settings)
    return NullExecutor()
