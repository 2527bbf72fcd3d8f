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
:data:`ECO_COLUMNS`; ``eco`` is None for a trip scored before the trajectory was stored (re-score it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from sqlalchemy.orm import Session

from app.blobstore import write_durably
from app.engine import signals
from app.engine.eco_driver import EcoTrajectory
from app.engine.vehicle import load_profile
from app.errors import NotFound
from app.models import Trip, Vehicle
from app.services.trips import Storage, parquet_bytes, upload_options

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

MAX_POINTS = 3600
"""The automatic bin width keeps a trajectory at most this many bins long."""


def write_eco_trajectory(storage: Storage, trip_id: int, eco: EcoTrajectory) -> None:
    """Store the eco-driver's trajectory of trip ``trip_id`` (durably: temporary file, fsync, rename)."""
    frame = pd.DataFrame(
        {name: np.asarray(getattr(eco, name), dtype=np.float32) for name in ECO_COLUMNS},
        index=pd.Index(np.asarray(eco.t_s, dtype=float), name="t_s"),
    )
    what = f"trip {trip_id}'s eco-driver trajectory"
    data = parquet_bytes(frame)
    write_durably(storage.eco_path(trip_id), lambda fh: fh.write(data), what=what, store="trace store")


def read_eco_trajectory(storage: Storage, trip_id: int) -> pd.DataFrame | None:
    """The stored eco trajectory of trip ``trip_id`` (indexed by ``t_s`` [s]), None when there is none."""
    path = storage.eco_path(trip_id)
    if not path.exists():
        return None
    return pd.read_parquet(path)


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
    values = pd.to_numeric(frame[name], errors="coerce").to_numpy(dtype=float, na_value=np.nan)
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
    """Mean of each column per bin k = floor(t / step) (0 ≤ k < n_bins); NaN for an empty bin."""
    if not columns:
        return {}
    frame = pd.DataFrame(columns)
    frame["_bin"] = np.floor(np.asarray(t_s, dtype=float) / step_s)
    frame = frame[(frame["_bin"] >= 0) & (frame["_bin"] < n_bins)]
    means = frame.groupby("_bin").mean().reindex(np.arange(n_bins, dtype=float))
    return {name: means[name].to_numpy(dtype=float) for name in columns}


def trip_trajectory(
    storage: Storage, trip: Trip, vehicle: Vehicle, trace: pd.DataFrame, step_s: float | None = None
) -> Trajectory:
    """The observed signals of ``trace`` (the trip's canonical trace) and its stored eco trajectory, binned.

    Parameters
    ----------
    step_s : float, optional
        Bin width [s] (> 0); default :func:`auto_step_s` of the trip's duration.
    """
    t_obs = trace.index.to_numpy(dtype=float)
    duration_s = float(t_obs[-1]) if t_obs.size else 0.0
    step_s = auto_step_s(duration_s) if step_s is None else float(step_s)
    if not (math.isfinite(step_s) and step_s > 0):
        raise ValueError(f"step_s must be a positive number of seconds, got {step_s!r}")
    n_bins = math.floor(duration_s / step_s) + 1
    observed = _binned(t_obs, observed_signals(trace, vehicle.profile), step_s, n_bins)
    stored = read_eco_trajectory(storage, trip.id)
    eco = note = None
    if stored is not None:
        t_eco = stored.index.to_numpy(dtype=float)
        eco = _binned(t_eco, {c: stored[c].to_numpy(dtype=float) for c in ECO_COLUMNS}, step_s, n_bins)
    elif trip.status == "scored":
        note = "this trip was scored before the eco-driver's trajectory was stored; re-score it to see it"
    else:
        note = f"the trip is {trip.status}: the eco-driver is simulated when it is scored"
    t_s = np.arange(n_bins, dtype=float) * step_s
    return Trajectory(trip.id, step_s, t_s, observed, eco, note)


def load_trip_trajectory(
    session: Session, storage: Storage, trip: Trip, step_s: float | None = None
) -> Trajectory:
    """:func:`trip_trajectory` of a stored trip (load it with ``trips.get_trip`` for the caller): its canonical
    trace as the scoring job reads it (the Parquet file, else the raw upload parsed again).

    Raises
    ------
    NotFound
        Neither the trace nor the raw upload is stored any more.
    """
    from app.services.scoring import ScoringError, read_stored_trace  # scoring writes the eco trajectory

    vehicle = session.get(Vehicle, trip.vehicle_id)
    try:
        trace = read_stored_trace(storage, trip, upload_options(session, vehicle))
    except ScoringError as exc:
        raise NotFound(str(exc), code="trace-not-stored") from exc
    return trip_trajectory(storage, trip, vehicle, trace, step_s)
