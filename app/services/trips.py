"""Trip use cases: accept an upload (parse, store durably, queue scoring), read, list and delete trips.

An upload is parsed by :func:`app.ingest.read_trace` *before* anything is stored, so a rejected file
leaves no row and no blob. Accepted bytes go to the content-addressed blob store (durable before the
row commits), the canonical trace to ``<data_dir>/traces/<trip_id>.parquet``, and a ``score_trip`` job
is queued in the same transaction as the trip.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from sqlalchemy import delete, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.api.errors import AppError, Conflict, NotFound
from app.blobstore import BlobStore, write_durably
from app.db import after_commit, after_rollback
from app.ingest import IngestError, Trace, read_trace
from app.jobs.registry import SCORE_TRIP
from app.jobs.runner import Dispatch, enqueue
from app.models import Driver, MinuteScore, Trip, Vehicle
from app.services.auth import Principal


@dataclass(frozen=True)
class Storage:
    """Where raw uploads and canonical traces live."""

    blobs: BlobStore
    trace_dir: Path

    def trace_path(self, trip_id: int) -> Path:
        return self.trace_dir / f"{trip_id}.parquet"


@dataclass(frozen=True)
class UploadResult:
    """The trip an upload maps to and whether this request created it."""

    trip: Trip
    created: bool


def _existing(session: Session, vehicle_id: int, sha256: str, idempotency_key: str | None) -> Trip | None:
    if idempotency_key is not None:
        trip = session.scalars(
            select(Trip).where(Trip.vehicle_id == vehicle_id, Trip.idempotency_key == idempotency_key)
        ).first()
        if trip is not None:
            if trip.blob_sha256 != sha256:
                raise Conflict(
                    "This Idempotency-Key was already used for a different file of this vehicle.",
                    code="idempotency-key-reused",
                )
            return trip
    return session.scalars(
        select(Trip).where(Trip.vehicle_id == vehicle_id, Trip.blob_sha256 == sha256)
    ).first()


def _parse(data: bytes, filename: str, source_format: str | None, max_bytes: int | None) -> Trace:
    options = {"max_bytes": max_bytes} if max_bytes is not None else None
    try:
        return read_trace(data, filename, source_format, options=options)
    except IngestError as exc:
        raise AppError(
            exc.detail,
            status=exc.status,
            code=exc.code,
            location=exc.location,
            filename=exc.filename or filename,
        ) from exc


def accept_upload(
    session: Session,
    storage: Storage,
    *,
    vehicle: Vehicle,
    data: bytes,
    filename: str,
    driver: Driver | None = None,
    started_at: datetime | None = None,
    idempotency_key: str | None = None,
    source_format: str | None = None,
    dispatch: Dispatch | None = None,
    max_bytes: int | None = None,
) -> UploadResult:
    """Turn uploaded bytes into a queued trip of ``vehicle`` (or return the trip they already are)."""
    sha256 = hashlib.sha256(data).hexdigest()
    existing = _existing(session, vehicle.id, sha256, idempotency_key)
    if existing is not None:
        return UploadResult(existing, created=False)

    trace = _parse(data, filename, source_format, max_bytes)
    meta = trace.meta
    trip = Trip(
        fleet_id=vehicle.fleet_id,
        vehicle_id=vehicle.id,
        driver_id=driver.id if driver is not None else None,
        status="queued",
        source_format=meta.source_format,
        filename=filename[:255],
        blob_sha256=sha256,
        size_bytes=len(data),
        idempotency_key=idempotency_key,
        started_at=started_at or meta.started_at,
        duration_s=float(meta.duration_s),
        distance_km=meta.distance_km,
        fuel_l=meta.fuel_l,
        signals=meta.signals,
        problems=list(meta.problems),
    )
    try:
        with session.begin_nested():
            session.add(trip)
            session.flush()
    except IntegrityError:
        # A concurrent request stored the same bytes or key first: answer with its trip.
        existing = _existing(session, vehicle.id, sha256, idempotency_key)
        if existing is None:
            raise
        return UploadResult(existing, created=False)

    _, new_blob = storage.blobs.put(data)
    trace_path = storage.trace_path(trip.id)
    write_durably(trace_path, lambda fh: trace.data.to_parquet(fh))

    def undo_files() -> None:
        trace_path.unlink(missing_ok=True)
        if new_blob:
            storage.blobs.delete(sha256)

    after_rollback(session, undo_files)
    enqueue(session, SCORE_TRIP, trip.id, dispatch)
    return UploadResult(trip, created=True)


def _blob_referenced(session: Session, sha256: str) -> bool:
    return bool(session.scalar(select(func.count()).select_from(Trip).where(Trip.blob_sha256 == sha256)))


def _visible(query, principal: Principal):
    query = query.where(Trip.fleet_id == principal.fleet_id)
    if principal.is_vehicle:
        query = query.where(Trip.vehicle_id == principal.vehicle_id)
    elif principal.has_role("driver"):
        query = query.where(Trip.driver_id == principal.driver_id)
    return query


def get_trip(session: Session, principal: Principal, trip_id: int) -> Trip:
    """The trip if ``principal`` may see it, else NotFound (the same answer as for a missing id)."""
    trip = session.scalars(_visible(select(Trip).where(Trip.id == trip_id), principal)).first()
    if trip is None:
        raise NotFound(f"Trip {trip_id} not found.")
    return trip


def list_trips(
    session: Session,
    principal: Principal,
    *,
    vehicle_id: int | None = None,
    driver_id: int | None = None,
    date_from: datetime | None = None,
    date_to: datetime | None = None,
    limit: int = 50,
    offset: int = 0,
) -> tuple[Sequence[Trip], int]:
    """Visible trips, newest first, filtered; returns one page and the total count."""
    query = _visible(select(Trip), principal)
    if vehicle_id is not None:
        query = query.where(Trip.vehicle_id == vehicle_id)
    if driver_id is not None:
        query = query.where(Trip.driver_id == driver_id)
    when = func.coalesce(Trip.started_at, Trip.created_at)
    if date_from is not None:
        query = query.where(when >= date_from)
    if date_to is not None:
        query = query.where(when < date_to)
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = session.scalars(query.order_by(Trip.id.desc()).limit(limit).offset(offset)).all()
    return rows, total


def delete_trip(session: Session, storage: Storage, principal: Principal, trip_id: int) -> None:
    """Remove the trip and its results; its blob goes too unless another trip has the same bytes."""
    trip = get_trip(session, principal, trip_id)
    sha256, trace_path = trip.blob_sha256, storage.trace_path(trip.id)
    session.execute(delete(Trip).where(Trip.id == trip.id))
    session.expunge(trip)
    others = _blob_referenced(session, sha256)

    def remove_files() -> None:
        trace_path.unlink(missing_ok=True)
        if not others:
            storage.blobs.delete(sha256)

    after_commit(session, remove_files)


def list_minutes(session: Session, trip: Trip) -> Sequence[MinuteScore]:
    """The minute scores of a trip the caller may see (load it with :func:`get_trip`), in time order."""
    return session.scalars(
        select(MinuteScore).where(MinuteScore.trip_id == trip.id).order_by(MinuteScore.minute_index)
    ).all()


@dataclass(frozen=True)
class TripSummary:
    """Totals of a scored trip derived from its minute rows (litres over scored minutes [l], leaf counts)."""

    observed_l: float
    eco_l: float
    green: int
    yellow: int
    red: int
    unscored: int

    @property
    def ratio(self) -> float | None:
        """observed/eco over the scored minutes [-] (None when nothing was scored)."""
        return self.observed_l / self.eco_l if self.eco_l > 0 else None


def trip_summary(session: Session, trip_id: int) -> TripSummary:
    """Totals of trip ``trip_id`` from its ``minute_scores`` (the same sums as ``TripScore.totals``)."""
    rows = session.scalars(select(MinuteScore).where(MinuteScore.trip_id == trip_id)).all()
    counts = {leaf: 0 for leaf in ("green", "yellow", "red", "unscored")}
    observed = eco = 0.0
    for r in rows:
        counts[r.leaf] += 1
        if r.leaf != "unscored":
            observed += r.observed_l or 0.0
            eco += r.eco_l or 0.0
    return TripSummary(observed_l=observed, eco_l=eco, **counts)
