"""Trip use cases: accept an upload (parse, store durably, queue scoring), read, list and delete trips.

An upload is parsed by :func:`app.ingest.read_trace` *before* anything is stored, so a rejected file
leaves no row and no blob; the vehicle's profile gives the parser its fuel type and displacement (a fuel rate
from intake air when the file has none), and ``trips.fuel_source`` says where the fuel figure comes from. Accepted bytes go to the content-addressed blob store (durable before the
row commits), the canonical trace to ``<data_dir>/traces/<trip_id>.parquet``, and a ``score_trip`` job
is queued in the same transaction as the trip.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Literal

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from sqlalchemy import delete, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.blobstore import BlobStore, read_verified, sha256_of_file, write_durably
from app.db import after_commit, after_rollback
from app.engine.vehicle import load_profile
from app.errors import AppError, Conflict, NotFound
from app.ingest import FUELS, IngestError, Trace, read_trace
from app.jobs.registry import SCORE_TRIP
from app.jobs.runner import Dispatch, enqueue
from app.models import Driver, MinuteScore, PemsValidation, Trip, Vehicle
from app.services import vehicle_dbc
from app.services.auth import Principal
from app.services.column_mappings import fleet_column_map
from app.services.trip_totals import minute_totals

PARQUET_OPTIONS = {"compression": "snappy", "use_dictionary": False, "write_page_checksum": True}
"""How traces and eco trajectories are written (:func:`parquet_bytes`): each page carries its CRC-32, which a
reader checks with ``page_checksum_verification=True`` (an eco trajectory has no SHA-256 in the database)."""


def parquet_bytes(frame: pd.DataFrame) -> bytes:
    """``frame`` as a Parquet file: snappy pages without dictionary encoding, each with its CRC-32.

    The stored traces and eco trajectories are float signals with few repeated values, so pyarrow's default
    dictionary pages only cost time: without them a one-hour 10 Hz trace is written 2.4x faster and is 7 %
    smaller (bench/pipeline.py, BENCHMARKS.md). Any Parquet reader reads the files as before.

    The bytes ``frame.to_parquet(**PARQUET_OPTIONS)`` writes, made without its detours:
    the frame converted in this thread (pandas' call starts a thread pool for it) and written into an Arrow
    buffer rather than a BytesIO (a one-hour trace: ≈ 10 -> 8.7 ms of CPU, /tmp measurement of issue 14).
    """
    table = pa.Table.from_pandas(frame, nthreads=1)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, **PARQUET_OPTIONS)
    return sink.getvalue().to_pybytes()


TRIP_FILE_KINDS = ("", ".eco", ".view")
"""The trace store's files of a trip, ``<trip_id><kind>.parquet``: its trace, eco trajectory and view."""


@dataclass(frozen=True)
class Storage:
    """Where raw uploads and canonical traces live."""

    blobs: BlobStore
    trace_dir: Path

    def trace_path(self, trip_id: int) -> Path:
        return self.trip_files(trip_id)[0]

    def write_trace(self, trip_id: int, frame: pd.DataFrame) -> str:
        """Store ``frame`` as trip ``trip_id``'s canonical trace (Parquet, durably); returns the file's SHA-256,
        which the caller records in ``trips.trace_sha256``. A full disk raises ``InsufficientStorage``."""
        data = parquet_bytes(frame)
        what = f"trip {trip_id}'s canonical trace ({len(data)} bytes)"
        write_durably(self.trace_path(trip_id), lambda fh: fh.write(data), what=what, store="trace store")
        return hashlib.sha256(data).hexdigest()

    def read_trace(self, trip: Trip, columns: Sequence[str] | None = None) -> pd.DataFrame:
        """The trip's stored trace, checked against ``trip.trace_sha256`` when one is recorded (``CorruptFile``
        when the bytes differ). With ``columns``, only those of them the trace has are decoded (and its index);
        the whole file is read and checked all the same."""
        path = self.trace_path(trip.id)
        name = f"{self.trace_dir.name}/{path.name}"
        data = read_verified(path, trip.trace_sha256, what=f"trace of trip {trip.id}", name=name)
        # the frame pandas.read_parquet gives, from the file's reader (its dataset layer took a third longer)
        parquet = pq.ParquetFile(pa.BufferReader(data))
        if columns is not None:
            present = set(parquet.schema_arrow.names)
            columns = [c for c in columns if c in present]
        return parquet.read(columns=columns, use_pandas_metadata=True).to_pandas()

    def eco_path(self, trip_id: int) -> Path:
        """The eco-driver's simulated trajectory the scoring job stores beside the trace
        (:mod:`app.services.trajectories`); removed with the trip."""
        return self.trip_files(trip_id)[1]

    def view_path(self, trip_id: int) -> Path:
        """The trip page's binned trajectory the scoring job stores with the eco trajectory
        (:func:`app.services.trajectories.write_trip_view`); removed with the trip."""
        return self.trip_files(trip_id)[2]

    def trip_files(self, trip_id: int) -> tuple[Path, Path, Path]:
        """The files of the trace store that belong to trip ``trip_id``: trace, eco trajectory and view
        (:data:`TRIP_FILE_KINDS`)."""
        trace, eco, view = (self.trace_dir / f"{trip_id}{kind}.parquet" for kind in TRIP_FILE_KINDS)
        return trace, eco, view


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


def vehicle_ingest_options(vehicle: Vehicle) -> dict[str, object]:
    """``read_trace`` options from the vehicle's profile: fuel type, displacement and fuel density, for a fuel
    rate derived from intake air when a file has none (:mod:`app.ingest.fuel`); empty for an unknown profile
    (the trace then says the fuel type is needed)."""
    try:
        profile = load_profile(vehicle.profile)
    except (ValueError, KeyError, FileNotFoundError):
        return {}
    if profile.fuel not in FUELS:
        return {}
    return {
        "fuel_type": profile.fuel,
        "displacement_l": float(profile.displacement_l),
        "fuel_density_g_per_l": float(profile.fuel_density_g_per_l),
    }


def upload_options(session: Session, vehicle: Vehicle, *, dbc: bool = True) -> dict[str, object]:
    """Everything an upload of ``vehicle`` is read with: :func:`vehicle_ingest_options`, its fleet's column
    mappings (:mod:`app.services.column_mappings`, as ``column_map``) and, unless ``dbc`` is False (a stream's
    NDJSON, which no DBC decodes: its DBC, up to megabytes, is not read every live minute), its DBC
    (:mod:`app.services.vehicle_dbc`, as ``dbc_text`` and ``dbc_map``)."""
    options = vehicle_ingest_options(vehicle)
    if dbc:
        options.update(vehicle_dbc.ingest_options(session, vehicle))
    column_map = fleet_column_map(session, vehicle.fleet_id)
    if column_map:
        options["column_map"] = column_map
    return options


def apply_trace_meta(trip: Trip, meta) -> None:
    """The trip's columns that come from reading its trace (a ``TraceMeta``): duration, distance, fuel and where
    it came from, the grade's source, segments, signals and the reader's problems. The start is the caller's:
    an upload's own ``started_at`` wins over the file's."""
    trip.duration_s = float(meta.duration_s)
    trip.distance_km = meta.distance_km
    trip.fuel_l = meta.fuel_l
    trip.fuel_source = meta.fuel_source
    trip.grade_source = meta.grade_source
    trip.segments = [seg.to_dict() for seg in meta.segments]
    trip.signals = meta.signals
    trip.problems = list(meta.problems)


def _parse(
    data: bytes, filename: str, source_format: str | None, max_bytes: int | None, options: dict[str, object]
) -> Trace:
    options = {**options, "max_bytes": max_bytes} if max_bytes is not None else options
    try:
        return read_trace(data, filename, source_format, options=options)
    except IngestError as exc:
        raise reader_refusal(exc, filename) from exc


def reader_refusal(exc: IngestError, filename: str) -> AppError:
    """A reader's :class:`IngestError` as the service's problem (status, code, where; the upload's name when the
    reader gave none): how every upload path (trips, PEMS exports) answers a file it cannot read."""
    return AppError(
        exc.detail, status=exc.status, code=exc.code, location=exc.location, filename=exc.filename or filename
    )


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

    trace = _parse(data, filename, source_format, max_bytes, upload_options(session, vehicle))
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
    )
    apply_trace_meta(trip, meta)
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

    trace_path = storage.trace_path(trip.id)
    new_blob = False

    def undo_files() -> None:
        trace_path.unlink(missing_ok=True)
        if new_blob:
            storage.blobs.delete(sha256)

    # registered before the first write: a full disk at the trace still takes the new blob away with the row
    after_rollback(session, undo_files)
    _, new_blob = storage.blobs.put(data, sha256)
    trip.trace_sha256 = storage.write_trace(trip.id, trace.data)
    enqueue(session, SCORE_TRIP, trip.id, dispatch)
    return UploadResult(trip, created=True)


def blob_referenced(session: Session, sha256: str) -> bool:
    """Whether a trip (its raw upload) or a PEMS validation (its export) has the blob ``sha256``."""
    return any(
        session.scalar(select(func.count()).select_from(column.class_).where(column == sha256))
        for column in (Trip.blob_sha256, PemsValidation.pems_sha256)
    )


def _visible(query, principal: Principal):
    query = query.where(Trip.fleet_id == principal.fleet_id)
    if principal.is_vehicle:
        query = query.where(Trip.vehicle_id == principal.vehicle_id)
    elif principal.has_role("driver"):
        query = query.where(Trip.driver_id == principal.driver_id)
    return query


def visible_trips(query, principal: Principal):
    """``query`` (over ``trips``) cut to the trips ``principal`` may see: the fleet's for users, a driver user's
    own, a vehicle's own (the rule of every trip read, also for reports and exports)."""
    return _visible(query, principal)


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
    """Remove the trip and its results; its blob, and the PEMS exports of its validations, go too unless another
    trip or validation has the same bytes."""
    from app.services.fuel_models import remove_trip_stats

    trip = get_trip(session, principal, trip_id)
    sha256, files = trip.blob_sha256, storage.trip_files(trip.id)
    blobs = {
        sha256,
        *session.scalars(select(PemsValidation.pems_sha256).where(PemsValidation.trip_id == trip.id)),
    }
    # the cascade would drop the trip's statistics rows but not their shares in the drivers' totals
    remove_trip_stats(session, trip.id)
    session.execute(delete(Trip).where(Trip.id == trip.id))
    session.expunge(trip)
    unused = [sha for sha in sorted(blobs - {None}) if not blob_referenced(session, sha)]

    def remove_files() -> None:
        for path in files:
            path.unlink(missing_ok=True)
        for sha in unused:
            storage.blobs.delete(sha)

    after_commit(session, remove_files)


_HEX = frozenset("0123456789abcdef")
_ORPHAN_BATCH = 500


@dataclass(frozen=True)
class OrphanFile:
    """A stored file no trip references: a raw blob, a canonical trace, or a temporary file left by a crash."""

    path: Path
    size_bytes: int
    kind: Literal["blob", "trace", "temp"]


@dataclass(frozen=True)
class OrphanFiles:
    """The orphans found by :func:`find_orphan_files`, in path order."""

    files: tuple[OrphanFile, ...]

    @property
    def size_bytes(self) -> int:
        """Total size of the orphans [bytes]."""
        return sum(f.size_bytes for f in self.files)


def _blob_sha256(path: Path, root: Path) -> str | None:
    """The SHA-256 a blob path stands for (``<root>/ab/<62 hex>``), None for a file not named like a blob."""
    if path.parent.parent != root:
        return None
    sha256 = path.parent.name + path.name
    return sha256 if len(sha256) == 64 and set(sha256) <= _HEX else None


def _trace_trip_id(path: Path) -> int | None:
    """The trip id of a trace file ``<trip_id>.parquet``, of its eco trajectory ``<trip_id>.eco.parquet`` or of
    its view ``<trip_id>.view.parquet`` (:meth:`Storage.trip_files`), None for any other name."""
    trip_id, dot, kind = path.name.removesuffix(".parquet").partition(".")
    if path.suffix != ".parquet" or dot + kind not in TRIP_FILE_KINDS:
        return None
    return int(trip_id) if trip_id.isdigit() and trip_id.isascii() else None


def _referenced(session: Session, column, values: list) -> set:
    """The subset of ``values`` present in ``column`` (of trips or pems_validations; queried in batches)."""
    found: set = set()
    for start in range(0, len(values), _ORPHAN_BATCH):
        batch = values[start : start + _ORPHAN_BATCH]
        found.update(session.scalars(select(column).where(column.in_(batch)).distinct()))
    return found


def find_orphan_files(
    session: Session, storage: Storage, older_than_s: float, now: float | None = None
) -> OrphanFiles:
    """Stored files no trip or PEMS validation references whose mtime is more than ``older_than_s`` before ``now``.

    A blob is an orphan when no trip of any fleet has its SHA-256 and no PEMS validation its export's
    (blobs are content-addressed and shared across fleets); a trace ``<trip_id>.parquet`` (and the eco
    trajectory and view beside it) when no trip has that id; a ``.tmp-*`` file in either store is
    what a crash inside a durable write leaves. Files younger than the grace period are never listed, so
    uploads in flight (blob written, trip not yet committed) are safe. Files named otherwise are not the
    stores' and are left alone.

    Parameters
    ----------
    older_than_s : grace period [s], finite and >= 0.
    now : the current time as a POSIX timestamp [s] (default: ``time.time()``).
    """
    if not (math.isfinite(older_than_s) and older_than_s >= 0):
        raise ValueError(f"older_than_s must be a finite number >= 0, got {older_than_s!r}")
    cutoff_s = (time.time() if now is None else now) - older_than_s

    def old_size(path: Path) -> int | None:
        try:
            stat = path.stat()
        except FileNotFoundError:  # removed meanwhile (a trip deleted, a temp file renamed)
            return None
        return stat.st_size if stat.st_mtime < cutoff_s else None

    blobs: dict[str, tuple[Path, int]] = {}
    traces: dict[int, list[tuple[Path, int]]] = {}
    found: list[OrphanFile] = []
    root = storage.blobs.root
    for path in storage.blobs.files():
        sha256 = _blob_sha256(path, root)
        if sha256 is not None and (size := old_size(path)) is not None:
            blobs[sha256] = (path, size)
    if storage.trace_dir.is_dir():
        for path in storage.trace_dir.iterdir():
            trip_id = _trace_trip_id(path)
            if trip_id is not None and path.is_file() and (size := old_size(path)) is not None:
                traces.setdefault(trip_id, []).append((path, size))
    temps = [*root.glob("*/.tmp-*"), *storage.trace_dir.glob(".tmp-*")]
    for path in temps:
        if path.is_file() and (size := old_size(path)) is not None:
            found.append(OrphanFile(path, size, "temp"))

    kept = _referenced(session, Trip.blob_sha256, sorted(blobs))
    kept |= _referenced(session, PemsValidation.pems_sha256, sorted(set(blobs) - kept))
    found += [OrphanFile(*blobs[sha], "blob") for sha in blobs if sha not in kept]
    kept = _referenced(session, Trip.id, sorted(traces))
    found += [OrphanFile(*f, "trace") for i in traces if i not in kept for f in traces[i]]
    return OrphanFiles(tuple(sorted(found, key=lambda f: str(f.path))))


def delete_orphan_files(storage: Storage, orphans: OrphanFiles) -> None:
    """Remove the files :func:`find_orphan_files` listed (blobs through the blob store)."""
    root = storage.blobs.root
    for orphan in orphans.files:
        sha256 = _blob_sha256(orphan.path, root) if orphan.kind == "blob" else None
        if sha256 is not None:
            storage.blobs.delete(sha256)
        else:
            orphan.path.unlink(missing_ok=True)


@dataclass(frozen=True)
class BadFile:
    """A stored file that a trip or PEMS validation needs and that is gone or no longer has its recorded bytes."""

    path: Path
    kind: Literal["blob", "trace"]
    problem: Literal["missing", "corrupt"]
    trip_ids: tuple[int, ...]
    expected_sha256: str | None  # None: a trace stored before checksums were recorded (missing only)
    actual_sha256: str | None  # None when missing


@dataclass(frozen=True)
class FileCheck:
    """What :func:`verify_stored_files` found: the bad files, how many files were hashed, and the trips whose
    trace has no recorded checksum (stored before migration 0009: present, but not checkable)."""

    bad: tuple[BadFile, ...]
    checked: int
    unchecked_trip_ids: tuple[int, ...]


def verify_stored_files(session: Session, storage: Storage) -> FileCheck:
    """Hash every blob and trace the database references and compare it with the SHA-256 recorded for it.

    Blobs (raw uploads of trips, PEMS exports) are checked against their address, each once however many trips
    share it; a trace ``<trip_id>.parquet`` against ``trips.trace_sha256``. Trips with nothing stored (a live
    trip, a stream that never became a trace: ``size_bytes`` 0) are skipped. Reads every byte: an admin
    command's work (``ecoleaf verify-blobs``), not a health check's.
    """
    blob_trips: dict[str, list[int]] = {}
    traces: list[tuple[int, str | None]] = []
    for trip_id, blob, trace in session.execute(
        select(Trip.id, Trip.blob_sha256, Trip.trace_sha256).where(Trip.size_bytes > 0).order_by(Trip.id)
    ):
        blob_trips.setdefault(blob, []).append(trip_id)
        traces.append((trip_id, trace))
    for blob, trip_id in session.execute(select(PemsValidation.pems_sha256, PemsValidation.trip_id)):
        if blob is not None:
            blob_trips.setdefault(blob, []).append(trip_id)

    bad: list[BadFile] = []
    unchecked: list[int] = []
    checked = 0

    def check(path: Path, kind, expected: str | None, trip_ids: tuple[int, ...]) -> None:
        nonlocal checked
        if not path.is_file():
            bad.append(BadFile(path, kind, "missing", trip_ids, expected, None))
            return
        if expected is None:
            unchecked.extend(trip_ids)
            return
        checked += 1
        actual = sha256_of_file(path)
        if actual != expected:
            bad.append(BadFile(path, kind, "corrupt", trip_ids, expected, actual))

    for blob, trip_ids in sorted(blob_trips.items()):
        check(storage.blobs.path(blob), "blob", blob, tuple(sorted(set(trip_ids))))
    for trip_id, trace in traces:
        check(storage.trace_path(trip_id), "trace", trace, (trip_id,))
    return FileCheck(tuple(bad), checked, tuple(unchecked))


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
    t = minute_totals(session.scalars(select(MinuteScore).where(MinuteScore.trip_id == trip_id)))
    return TripSummary(
        observed_l=t.fuel_l, eco_l=t.eco_l, green=t.green, yellow=t.yellow, red=t.red, unscored=t.unscored
    )
