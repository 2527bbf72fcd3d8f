"""Job kinds and their handlers.

A service registers the function that does a kind of work: ``JOB_HANDLERS["score_trip"] = fn`` where
``fn(session, trip_id, settings)`` runs inside one transaction (it only flushes; the runner commits) with the
settings of the executor that runs it (the app's, or the worker process's). The runner looks the handler up
when a job runs, so the job machinery does not import the services.

Work that is not about one trip (a fleet's fuel-model fit) registers with ``by_job_id=True``: its handler gets
the job's own id instead of its ``trip_id`` and finds its subject from that (``JOB_ID_KINDS``).
"""

from __future__ import annotations

from collections.abc import Callable

from sqlalchemy.orm import Session

from app.config import Settings

JobHandler = Callable[[Session, int, Settings], None]

SCORE_TRIP = "score_trip"
#: a vehicle's calibration from its trips (app/services/vehicle_calibration.py; by job id)
CALIBRATE_VEHICLE = "calibrate_vehicle"
#: a stored trip's raw upload read again with its vehicle's current options, then scored (app/services/reread.py)
REREAD_TRIP = "reread_trip"
#: the orphan-blob sweep on a schedule (app/jobs/sweep.py, app/services/blob_sweep.py; by job id)
GC_BLOBS = "gc_blobs"

JOB_HANDLERS: dict[str, JobHandler] = {}
#: kinds whose handler is called with the job's id instead of its trip id
JOB_ID_KINDS: set[str] = set()


def register_handler(kind: str, *, by_job_id: bool = False) -> Callable[[JobHandler], JobHandler]:
    """Decorator: ``@register_handler("score_trip")`` makes the function the handler of that kind;
    ``by_job_id=True`` passes the handler the job's id instead of its trip id."""

    def decorate(fn: JobHandler) -> JobHandler:
        JOB_HANDLERS[kind] = fn
        if by_job_id:
            JOB_ID_KINDS.add(kind)
        else:
            JOB_ID_KINDS.discard(kind)
        return fn

    return decorate


def load_handlers() -> None:
    """Import the service modules that register handlers (a missing optional module is skipped)."""
    import importlib

    for module in (
        "app.services.scoring",
        "app.services.fuel_model_fits",
        "app.services.live",
        "app.services.vehicle_calibration",
        "app.services.blob_sweep",
        "app.services.reread",
    ):
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
