"""Reading stored trips again: their raw uploads with what the vehicle's uploads are read with now.

A trip's canonical trace is made once, when it is uploaded, from the raw bytes and the vehicle's options of that
moment (its profile's fuel type, the fleet's column mappings, its DBC: :func:`app.services.trips.upload_options`).
A manager who saves a DBC after the first CAN logs arrived, or maps a column the reader did not know, wants those
trips read again; uploading them again does not do it (an upload is idempotent on its bytes: the same trip comes
back). ``POST /api/v1/trips/{id}/reread`` and ``POST /api/v1/vehicles/{id}/reread`` queue one ``reread_trip``
job per trip; the job, in one transaction:

1. reads the trip's raw upload (its checksum checked) with the vehicle's current options;
2. when the reader refuses the file with them, or the raw upload is missing or corrupt (``ecoleaf verify-blobs``
   lists it too), keeps the trip as it was and says so in its ``problems`` (``reread: ...``), without failing it;
3. else replaces the canonical trace (the old file put back if the transaction rolls back) and the columns that
   come from the reading (:func:`app.services.trips.apply_trace_meta`), and scores the trip again in a savepoint:
   a scoring failure fails the trip as an upload's would, and its new trace stays for a re-score.

A live trip (still streaming) has no raw upload yet and is not read again; a streamed trip that was closed has
its samples as its raw upload and is read again like a file.
"""

from __future__ import annotations

import logging

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.blobstore import BlobStore, write_durably
from app.config import Settings
from app.db import after_rollback
from app.errors import Conflict, CorruptFile
from app.ingest import READERS, IngestError, read_trace
from app.jobs.registry import REREAD_TRIP, register_handler
from app.jobs.runner import Dispatch, enqueue_scoring
from app.models import Job, Trip, Vehicle
from app.services.auth import Principal
from app.services.scoring import score_stored_trip
from app.services.tenancy import get_vehicle
from app.services.trips import Storage, apply_trace_meta, get_trip, upload_options

log = logging.getLogger(__name__)

#: Prefix of the problem a refused re-read leaves on the trip (replaced by the next re-read).
PROBLEM_PREFIX = "reread: "


def _busy(session: Session, trip_ids: list[int]) -> set[int]:
    """The trips among ``trip_ids`` with a job queued or running (a score or a re-read)."""
    if not trip_ids:
        return set()
    query = select(Job.trip_id).where(Job.trip_id.in_(trip_ids), Job.status.in_(("queued", "running")))
    return set(session.scalars(query))


def request_trip_reread(
    session: Session, principal: Principal, trip_id: int, *, dispatch: Dispatch | None = None
) -> tuple[Trip, Job]:
    """Queue the re-read of one trip (404 if not visible; 409 ``trip-live`` for a trip still streaming,
    ``trip-busy`` while a job of it is queued or running)."""
    trip = get_trip(session, principal, trip_id)
    if trip.live:
        raise Conflict(f"Trip {trip.id} is still streaming: it is read once it is closed.", code="trip-live")
    job = None if _busy(session, [trip.id]) else enqueue_scoring(session, REREAD_TRIP, trip.id, dispatch)
    if job is None:
        raise Conflict(
            f"Trip {trip.id} has a job queued or running; try again when it is done.", code="trip-busy"
        )
    return trip, job


def request_vehicle_reread(
    session: Session, principal: Principal, vehicle_id: int, *, dispatch: Dispatch | None = None
) -> tuple[Vehicle, list[int], list[int], int]:
    """Queue the re-read of every trip of the vehicle that is not streaming and has no job queued or running;
    returns (vehicle, trip ids, job ids, trips skipped), oldest trip first (404 for a vehicle the caller does not
    see)."""
    car = get_vehicle(session, principal, vehicle_id)
    rows = session.execute(
        select(Trip.id, Trip.live).where(Trip.vehicle_id == car.id).order_by(Trip.id)
    ).all()
    busy = _busy(session, [i for i, live in rows if not live])
    queued = [
        (i, job)
        for i, live in rows
        if not live and i not in busy
        if (job := enqueue_scoring(session, REREAD_TRIP, i, dispatch)) is not None
    ]
    return car, [i for i, _ in queued], [job.id for _, job in queued], len(rows) - len(queued)


def reread_stored_trip(
    session: Session, storage: Storage, trip: Trip, settings: Settings | None = None
) -> str:
    """Read ``trip``'s raw upload again and score it (module docstring); returns ``rescored``, ``refused`` (the
    raw upload is missing or corrupt, or the reader refused it with the current options: the trip is unchanged
    but for the problem saying so) or ``failed`` (read, but the scoring failed: the trip is failed with the
    reason, its new trace kept)."""
    car = session.get(Vehicle, trip.vehicle_id)
    fmt = trip.source_format if trip.source_format in READERS else None
    why = None
    try:
        trace = read_trace(
            storage.blobs.read(trip.blob_sha256), trip.filename, fmt, options=upload_options(session, car)
        )
    except CorruptFile as exc:  # the trip's own trace may be fine: it is kept (verify-blobs lists the blob)
        why = exc.detail
    except FileNotFoundError:
        why = f"The stored raw upload is missing ({storage.blobs.name(trip.blob_sha256)})."
    except IngestError as exc:
        where = f" (at {exc.location})" if exc.location else ""
        why = f"the raw upload could not be read with the vehicle's current settings{where}: {exc.detail}"
    if why is not None:
        log.warning("trip %s was not read again: %s", trip.id, why)
        kept = [p for p in (trip.problems or []) if not str(p).startswith(PROBLEM_PREFIX)]
        trip.problems = [*kept, f"{PROBLEM_PREFIX}{why} The trip keeps the trace it was read with."]
        session.flush()
        return "refused"

    path = storage.trace_path(trip.id)
    old = path.read_bytes() if path.exists() else None

    def put_back() -> None:
        if old is None:
            path.unlink(missing_ok=True)
        else:
            write_durably(path, lambda fh: fh.write(old), what=f"trip {trip.id}'s trace", store="trace store")

    after_rollback(session, put_back)  # before the write: a full disk midway puts the old file back too
    trip.trace_sha256 = storage.write_trace(trip.id, trace.data)
    apply_trace_meta(trip, trace.meta)
    trip.problems = [*trip.problems, f"{PROBLEM_PREFIX}read again with the vehicle's current settings"]
    trip.status, trip.error = "processing", None
    session.flush()
    try:
        with session.begin_nested():
            score_stored_trip(session, storage, trip.id, settings=settings)
    except Exception as exc:  # noqa: BLE001 - the scoring's failure fails the trip, as an upload's would
        log.warning("trip %s was read again but could not be scored: %s", trip.id, exc)
        session.refresh(trip)
        trip.status, trip.error = "failed", f"{type(exc).__name__}: {exc}"[:2000]
        session.flush()
        return "failed"
    return "rescored"


@register_handler(REREAD_TRIP)
def reread_trip_job(session: Session, trip_id: int, settings: Settings) -> None:
    """Job handler of ``reread_trip``: a trip deleted or gone live since the request is left alone."""
    # locked for the job's transaction, as the scoring does: two re-reads of one trip run one after the other
    trip = session.scalars(select(Trip).where(Trip.id == trip_id).with_for_update()).first()
    if trip is None or trip.live or not trip.blob_sha256:
        return
    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    reread_stored_trip(session, storage, trip, settings)
