"""Background jobs: registry of handlers, the runner, executors (inline, local threads, Celery)."""

from app.jobs.executor import (
    CeleryExecutor,
    Executor,
    InlineExecutor,
    LocalExecutor,
    NullExecutor,
    make_executor,
)
from app.jobs.registry import JOB_HANDLERS, SCORE_TRIP, load_handlers, register_handler
from app.jobs.runner import enqueue, reconcile, run_job

__all__ = [
    "JOB_HANDLERS",
    "SCORE_TRIP",
    "CeleryExecutor",
    "Executor",
    "InlineExecutor",
    "LocalExecutor",
    "NullExecutor",
    "enqueue",
    "load_handlers",
    "make_executor",
    "reconcile",
    "register_handler",
    "run_job",
]
