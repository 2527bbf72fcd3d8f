"""A trip stored and scored the way an upload is, for the browser tests whose live server runs no jobs."""

from __future__ import annotations


def scored_trip(session_factory, settings, tenant, data: bytes, filename: str = "drive.csv") -> int:
    """Upload ``data`` as the tenant's van and driver, run the jobs it queued (its scoring); the trip's id."""
    from app.blobstore import BlobStore
    from app.db import unit_of_work
    from app.models import Driver, Vehicle
    from app.services import trips

    storage = trips.Storage(BlobStore(settings.blob_dir), settings.trace_dir)
    with unit_of_work(session_factory) as session:
        trip_id = trips.accept_upload(
            session,
            storage,
            vehicle=session.get(Vehicle, tenant.vehicle_id),
            data=data,
            filename=filename,
            driver=session.get(Driver, tenant.driver_id),
        ).trip.id
    run_queued(session_factory, settings)
    return trip_id


def run_queued(session_factory, settings) -> None:
    """Run every queued job here, each to ``done``."""
    from app.jobs import load_handlers
    from app.jobs.runner import queued_job_ids, run_job

    load_handlers()
    for job_id in queued_job_ids(session_factory):
        assert run_job(session_factory, job_id, settings) == "done"
