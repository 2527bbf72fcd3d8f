"""A trip's signals over time, for the dashboard's linked plots: the observed trace beside the eco-driver.

The scoring job stores the eco-driver's simulated trajectory (the engine's ``EcoTrajectory``: position, speed,
acceleration, RPM, throttle, gear, gap to the same leader and fuel rate on the 0.1 s control grid, NaN where no
minute was simulated) as Parquet beside the canonical trace, ``<data_dir>/traces/<trip_id>.eco.parquet``
(:meth:`app.services.trips.Storage.eco_path`): :func:`write_eco_trajectory`, replaced on every re-scoring,
removed with the trip, and an orphan for ``ecoleaf gc-blobs`` like a trace once its trip is gone.

:func:`trip_trajectory` puts both on one clock for plotting: bins of ``step_s`` seconds from the trip start,
each the mean of the samples inside [t, t + step) (an empty bin, such as a recording pause, is NaN), so that a
long trip stays a few thousand points. Observed columns (SI units, as in the trace): ``speed_mps``,
``leader_speed_mps`` (own speed + the radar's relative speed), ``gap_m``, ``gas_pedal_pct``, ``throttle_pct``,
``rpm``, ``fuel_rate_lps`` (from fuel metering per injection by eq. 34 when the trace has no fuel rate),
``lat_deg`` and ``lon_deg``; columns the trace lacks are left out. Eco columns: those of
:data:`ECO_COLUMNS` (or the ones asked for: the trip page reads only those it plots); ``eco`` is None for a trip
scored before the trajectory was stored (re-score it). Only the trace's columns these need are decoded
(:data:`TRACE_COLUMNS`), and the bins are sums and counts of the samples (``numpy.bincount``), the values
pandas' groupby mean gives.

The trip page plots the trajectory at its default bin width, so the scoring job stores that too, binned,
``<data_dir>/traces/<trip_id>.view.parquet`` (:func:`write_trip_view`: the observed and the eco columns above,
float64, tagged with the trace's SHA-256 and the bin width), and :func:`load_trip_trajectory` answers a request at
the default width from it: a page view then reads a 3,600-row file instead of decoding and checking the whole
trace and the 0.1 s eco trajectory (a third of a one-hour trip page's CPU). The view is derived data, replaced and
removed with the eco trajectory; one that is damaged (its pages' CRC-32), from another format or another trace is
not used: the trajectory is computed from the files, as for any other bin width.
"""

from __future__ import annotations

import io
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache, partial

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from sqlalchemy.orm import Session

from app.blobstore import write_durably
from app.engine import signals
from app.engine.eco_driver import EcoTrajectory
from app.engine.vehicle import load_profile
from app.errors import NotFound
from app.models import Trip, Vehicle
from app.services.trips import PARQUET_OPTIONS, Storage, upload_options

log = logging.getLogger(__name__)

ECO_COLUMNS = ("x_m", "speed_mps", "acc_mps2", "rpm", "throttle_pct", "gear", "gap_m", "fuel_rate_lps")
"""The eco-driver's stored signals (units in their names; ``gear`` the gear number)."""

OBSERVED_COLUMNS = (
    "speed_mps",
    "leader_speed_mps",
    "gap_m",
    "gas_pedal_pct",
    "throttle_pct",
    "rpm",
    "fuel_rate_lps",
    "lat_deg",
    "lon_deg",
)

TRACE_COLUMNS = (
    "speed_mps",
    "leader_rel_speed_mps",
    "leader_gap_m",
    "gas_pedal_pct",
    "throttle_pct",
    "rpm",
    "fuel_rate_lps",
    "fuel_mg_per_injection",
    "lat_deg",
    "lon_deg",
)
"""The canonical trace's columns :func:`observed_signals` reads (the only ones decoded of a stored trace)."""

MAX_POINTS = 3600
"""The automatic bin width keeps a trajectory at most this many bins long."""


@cache
def _eco_schema() -> pa.Schema:
    """The eco trajectory's Parquet schema with the pandas metadata of a frame of :data:`ECO_COLUMNS` (float32)
    indexed by ``t_s`` (float64): what pandas writes for that frame (no row count enters it)."""
    empty = pd.DataFrame(
        {name: np.empty(0, dtype=np.float32) for name in ECO_COLUMNS},
        index=pd.Index(np.empty(0, dtype=float), name="t_s"),
    )
    return pa.Schema.from_pandas(empty, preserve_index=True)


def eco_trajectory_bytes(eco: EcoTrajectory) -> bytes:
    """The stored Parquet file of ``eco``: the bytes :func:`app.services.trips.parquet_bytes` writes for the
    frame of :data:`ECO_COLUMNS` as float32 indexed by ``t_s``, built from the arrays without that frame
    (the frame's conversion took 60 % of the write)."""
    columns = [np.asarray(getattr(eco, name), dtype=np.float32) for name in ECO_COLUMNS]
    columns.append(np.asarray(eco.t_s, dtype=float))  # the index, last as pandas writes it
    arrays = [pa.array(c, mask=np.isnan(c)) for c in columns]  # NaN (not simulated) as null, as pandas has it
    buffer = io.BytesIO()
    table = pa.Table.from_arrays(arrays, schema=_eco_schema())
    pq.write_table(table, buffer, **PARQUET_OPTIONS)
    return buffer.getvalue()


def _eco_arrays(eco: EcoTrajectory) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The clock and :data:`ECO_COLUMNS` of ``eco`` as the stored file gives them back (float32 values)."""
    columns = {name: np.asarray(getattr(eco, name), dtype=np.float32).astype(float) for name in ECO_COLUMNS}
    return np.asarray(eco.t_s, dtype=float), columns


def write_eco_trajectory(
    storage: Storage, trip: Trip, profile_name: str, trace: pd.DataFrame, eco: EcoTrajectory
) -> None:
    """Store the eco-driver's trajectory of ``trip`` (durably: temporary file, fsync, rename), and the trip
    page's view of it beside ``trace`` (the trip's canonical trace, as scored; ``profile_name`` its vehicle's
    profile): :func:`write_trip_view`."""
    what = f"trip {trip.id}'s eco-driver trajectory"
    data = eco_trajectory_bytes(eco)
    write_durably(storage.eco_path(trip.id), lambda fh: fh.write(data), what=what, store="trace store")
    write_trip_view(storage, trip, profile_name, trace, _eco_arrays(eco))


VIEW_FORMAT = 1
"""The stored view's layout (:func:`view_bytes`); a view of another is not read. Raise it with any change of
what a view holds or how it is binned (:data:`MAX_POINTS`, :func:`observed_signals`): the stored ones are then
computed again from the files until their trips are re-scored."""

_VIEW_KEY = b"ecoleaf.view"


def view_bytes(view: Trajectory, trace_sha256: str | None) -> bytes:
    """The stored view of ``view`` (a :class:`Trajectory`): ``t_s`` and a float64 column per signal, named
    ``observed.<name>`` and ``eco.<name>``, with the format, the trip, the bin width and the SHA-256 of the
    trace it was binned from in the schema's metadata (``ecoleaf.view``, JSON)."""
    columns = {"t_s": view.t_s} | {f"observed.{k}": v for k, v in view.observed.items()}
    columns |= {f"eco.{k}": v for k, v in view.eco.items()}
    tag = {
        "format": VIEW_FORMAT,
        "trip_id": view.trip_id,
        "step_s": view.step_s,
        "trace_sha256": trace_sha256,
    }
    table = pa.table({k: np.asarray(v, dtype=float) for k, v in columns.items()})
    table = table.replace_schema_metadata({_VIEW_KEY: json.dumps(tag).encode()})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, **PARQUET_OPTIONS)
    return sink.getvalue().to_pybytes()


def write_trip_view(
    storage: Storage,
    trip: Trip,
    profile_name: str,
    trace: pd.DataFrame,
    eco: tuple[np.ndarray, dict[str, np.ndarray]],
) -> None:
    """Store the trip page's trajectory of ``trip``: ``trace`` and ``eco`` (its clock and columns) binned at
    :func:`auto_step_s` (module docstring; durably)."""
    view = _binned_trajectory(trip, trace, profile_name, None, eco, None)
    data = view_bytes(view, trip.trace_sha256)
    what = f"trip {trip.id}'s trajectory view"
    write_durably(storage.view_path(trip.id), lambda fh: fh.write(data), what=what, store="trace store")


def _stored_view(storage: Storage, trip: Trip, eco_columns: Sequence[str]) -> Trajectory | None:
    """The stored view of ``trip`` with ``eco_columns`` (module docstring), None when there is none or it
    cannot be used (another format or trace, a damaged file: logged)."""
    path = storage.view_path(trip.id)
    try:
        with pq.ParquetFile(path, page_checksum_verification=True) as parquet:
            tag = json.loads((parquet.schema_arrow.metadata or {}).get(_VIEW_KEY, b"{}"))
            if (tag.get("format"), tag.get("trip_id"), tag.get("trace_sha256")) != (
                VIEW_FORMAT,
                trip.id,
                trip.trace_sha256,
            ):
                return None
            names = parquet.schema_arrow.names
            eco_names = [f"eco.{c}" for c in eco_columns]
            if not set(eco_names) <= set(names):
                return None
            wanted = [n for n in names if n == "t_s" or n.startswith("observed.")]
            table = parquet.read(columns=wanted + eco_names)
    except FileNotFoundError:
        return None
    except (OSError, pa.ArrowException, ValueError) as exc:  # CRC mismatch, broken footer or tag
        log.error(
            "trip %s: the stored trajectory view is damaged (%s); computed from the files (re-score the trip to "
            "rebuild it)",
            trip.id,
            exc,
        )
        return None
    values = {name: table.column(name).to_numpy() for name in table.column_names}
    t_s = values.pop("t_s")
    observed = {n.removeprefix("observed."): v for n, v in values.items() if n.startswith("observed.")}
    eco = {c: values[f"eco.{c}"] for c in eco_columns}
    return Trajectory(trip.id, float(tag["step_s"]), t_s, observed, eco, None)


class DamagedTrajectory(Exception):
    """The stored eco trajectory cannot be read as written: a page's CRC-32 or the file's structure is broken."""


def _eco_signals(
    storage: Storage, trip_id: int, columns: Sequence[str]
) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
    """The clock ``t_s`` [s] and ``columns`` of the stored eco trajectory as float arrays (NaN where not
    simulated), None when there is none (read with pyarrow: through pandas took twice the time of
    decoding). ``DamagedTrajectory`` when the file is damaged (its pages' checksums are verified)."""
    path = storage.eco_path(trip_id)
    if not path.exists():
        return None
    try:
        with pq.ParquetFile(path, page_checksum_verification=True) as parquet:
            table = parquet.read(columns=list(columns), use_pandas_metadata=True)
    except (OSError, pa.ArrowException) as exc:  # a CRC mismatch is an OSError, a broken footer ArrowInvalid
        raise DamagedTrajectory(f"{storage.trace_dir.name}/{path.name}: {exc}") from exc
    if (table.schema.pandas_metadata or {}).get("index_columns") != ["t_s"]:  # not as written here: by pandas
        frame = table.to_pandas()
        return frame.index.to_numpy(dtype=float), {c: frame[c].to_numpy(dtype=float) for c in columns}
    # a float column's nulls (NaN as pandas stores it) are NaN again
    values = {name: table.column(name).to_numpy().astype(float) for name in ("t_s", *columns)}
    return values.pop("t_s"), values


@dataclass(frozen=True)
class Trajectory:
    """A trip's observed and eco signals on one clock (module docstring).

    Attributes
    ----------
    trip_id : int
    step_s : float
        Bin width [s].
    t_s : numpy.ndarray
        Start of each bin in trip time [s].
    observed : dict of str to numpy.ndarray
        The observed signals present in the trace, one value per bin (NaN where the bin has no sample).
    eco : dict of str to numpy.ndarray or None
        The eco-driver's signals per bin; None when no eco trajectory is stored.
    eco_note : str or None
        Why ``eco`` is None, in words.
    """

    trip_id: int
    step_s: float
    t_s: np.ndarray
    observed: dict[str, np.ndarray]
    eco: dict[str, np.ndarray] | None
    eco_note: str | None


def auto_step_s(duration_s: float) -> float:
    """The bin width [s] for a trip of ``duration_s``: 1 s, or wider to stay within :data:`MAX_POINTS` bins."""
    return float(max(1, math.ceil(max(duration_s, 0.0) / MAX_POINTS)))


def _column(frame: pd.DataFrame, name: str) -> np.ndarray | None:
    if name not in frame.columns:
        return None
    column = frame[name]
    if isinstance(column.dtype, np.dtype) and column.dtype.kind in "fiub":  # numbers already: no parsing
        values = column.to_numpy(dtype=float)
    else:
        values = pd.to_numeric(column, errors="coerce").to_numpy(dtype=float, na_value=np.nan)
    return values if np.isfinite(values).any() else None


def observed_signals(trace: pd.DataFrame, profile_name: str) -> dict[str, np.ndarray]:
    """The plotted observed signals of a canonical trace (module docstring), at the trace's own samples."""
    out: dict[str, np.ndarray] = {}
    speed = _column(trace, "speed_mps")
    rel = _column(trace, "leader_rel_speed_mps")
    direct = {"speed_mps": speed, "gap_m": _column(trace, "leader_gap_m")}
    if speed is not None and rel is not None:
        direct["leader_speed_mps"] = speed + rel
    for name in ("gas_pedal_pct", "throttle_pct", "rpm", "fuel_rate_lps", "lat_deg", "lon_deg"):
        direct[name] = _column(trace, name)
    fm, rpm = _column(trace, "fuel_mg_per_injection"), direct["rpm"]
    if direct["fuel_rate_lps"] is None and fm is not None and rpm is not None:
        try:
            profile = load_profile(profile_name)
        except (ValueError, KeyError, FileNotFoundError):
            profile = None
        if profile is not None:
            direct["fuel_rate_lps"] = signals.fuel_rate_lps_from_fm(
                fm, rpm, int(profile.cylinders), float(profile.fuel_density_g_per_l)
            )
    for name in OBSERVED_COLUMNS:
        if direct.get(name) is not None:
            out[name] = direct[name]
    return out


def _binned(t_s: np.ndarray, columns: dict[str, np.ndarray], step_s: float, n_bins: int) -> dict:
    """Mean of each column per bin k = floor(t / step) (0 ≤ k < n_bins), skipping NaN samples; NaN for a bin
    without any other (pandas' groupby mean, as sums and counts per bin)."""
    if not columns:
        return {}
    k = np.floor(np.asarray(t_s, dtype=float) / step_s)
    inside = (k >= 0) & (k < n_bins)  # a NaN time is in no bin
    every_inside = bool(inside.all())
    bins = (k if every_inside else k[inside]).astype(np.intp)
    every = np.bincount(bins, minlength=n_bins)  # samples per bin, for columns without NaN
    out = {}
    with np.errstate(invalid="ignore", divide="ignore"):
        for name, values in columns.items():
            v = np.asarray(values, dtype=float)
            if not every_inside:
                v = v[inside]
            missing = np.isnan(v)
            if missing.any():
                keep = ~missing
                sums = np.bincount(bins[keep], weights=v[keep], minlength=n_bins)
                counts = np.bincount(bins[keep], minlength=n_bins)
            else:
                sums = np.bincount(bins, weights=v, minlength=n_bins)
                counts = every
            out[name] = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    return out


def _no_eco_note(trip: Trip) -> str:
    if trip.status == "scored":
        return "this trip was scored before the eco-driver's trajectory was stored; re-score it to see it"
    return f"the trip is {trip.status}: the eco-driver is simulated when it is scored"


def _binned_trajectory(
    trip: Trip,
    trace: pd.DataFrame,
    profile_name: str,
    step_s: float | None,
    eco: tuple[np.ndarray, dict[str, np.ndarray]] | None,
    eco_note: str | None,
) -> Trajectory:
    """``trace``'s observed signals and ``eco`` (a clock and its columns, or None: ``eco_note`` says why)
    binned at ``step_s`` (default :func:`auto_step_s` of the trace's duration)."""
    t_obs = trace.index.to_numpy(dtype=float)
    duration_s = float(t_obs[-1]) if t_obs.size else 0.0
    step_s = auto_step_s(duration_s) if step_s is None else float(step_s)
    if not (math.isfinite(step_s) and step_s > 0):
        raise ValueError(f"step_s must be a positive number of seconds, got {step_s!r}")
    n_bins = math.floor(duration_s / step_s) + 1
    observed = _binned(t_obs, observed_signals(trace, profile_name), step_s, n_bins)
    binned_eco = None if eco is None else _binned(*eco, step_s, n_bins)
    t_s = np.arange(n_bins, dtype=float) * step_s
    return Trajectory(trip.id, step_s, t_s, observed, binned_eco, None if eco is not None else eco_note)


def trip_trajectory(
    storage: Storage,
    trip: Trip,
    vehicle: Vehicle,
    trace: pd.DataFrame,
    step_s: float | None = None,
    eco_columns: Sequence[str] = ECO_COLUMNS,
) -> Trajectory:
    """The observed signals of ``trace`` (the trip's canonical trace) and its stored eco trajectory, binned.

    Parameters
    ----------
    step_s : float, optional
        Bin width [s] (> 0); default :func:`auto_step_s` of the trip's duration.
    eco_columns : sequence of str, optional
        The eco signals wanted (of :data:`ECO_COLUMNS`; default all): only these are read and binned.
    """
    eco = note = None
    try:
        eco = _eco_signals(storage, trip.id, eco_columns)
    except DamagedTrajectory as exc:  # the observed signals are still shown, and why the eco ones are not
        log.error(
            "trip %s: the stored eco-driver trajectory is damaged (%s); re-score the trip", trip.id, exc
        )
        note = "the stored eco-driver trajectory is damaged; re-score the trip to rebuild it"
    else:
        if eco is None:
            note = _no_eco_note(trip)
    return _binned_trajectory(trip, trace, vehicle.profile, step_s, eco, note)


def load_trip_trajectory(
    session: Session,
    storage: Storage,
    trip: Trip,
    step_s: float | None = None,
    eco_columns: Sequence[str] = ECO_COLUMNS,
) -> Trajectory:
    """:func:`trip_trajectory` of a stored trip (load it with ``trips.get_trip`` for the caller): its canonical
    trace as the scoring job reads it (the Parquet file, only the columns of :data:`TRACE_COLUMNS`, else the
    raw upload parsed again). At the default bin width, the stored view when it can be used (module docstring).

    Raises
    ------
    NotFound
        Neither the trace nor the raw upload is stored any more.
    """
    from app.services.scoring import ScoringError, read_stored_trace  # scoring writes the eco trajectory

    if step_s is None and (view := _stored_view(storage, trip, eco_columns)) is not None:
        return view
    vehicle = session.get(Vehicle, trip.vehicle_id)
    options = partial(upload_options, session, vehicle)  # called only when the raw upload is read again
    try:
        trace = read_stored_trace(storage, trip, options, columns=TRACE_COLUMNS)
    except ScoringError as exc:
        raise NotFound(str(exc), code="trace-not-stored") from exc
    return trip_trajectory(storage, trip, vehicle, trace, step_s, eco_columns)
