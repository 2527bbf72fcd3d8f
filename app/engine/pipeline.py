"""The scoring orchestrator (DESIGN.md "Data flow"; thesis §4.1 Fig. 22–24), like pvlib's ModelChain.

``score_trip(trace, vehicle, fuel_model, driver_stats, eco_library)`` is pure (no I/O):

1. *Grid*: the canonical trace (indexed by ``t_s``) is put on the uniform control grid t_k = t_0 + k·Δt
   (Δt = 0.1 s) by linear interpolation of each signal between its own measured samples; a grid point
   farther than ``max_sample_gap_s`` from a measurement of that signal is NaN (speed: the sample is
   invalid — "sensor gaps"). A pause of the recording (:mod:`app.engine.segments`) splits the trace into
   segments, each with its own grid t_k = t_start + k·Δt and its own Kalman run; nothing is interpolated,
   smoothed, integrated, calibrated or simulated across a pause (minutes restart at each segment).
2. *Kinematic smoothing*: ``kalman.smooth_kinematics`` (RTS) fuses radar gap, relative speed, OBD/GPS speed
   and IMU acceleration into consistent gap, follower and leader speed/acceleration (constant-acceleration
   model; with no radar it smooths the follower alone). Position x_F = ∫ v_F dt (trapezoid). A leader
   change (cut-in or cut-out: the radar gap jumps against the relative speed, ``kalman``'s rule) starts a
   new leader segment: gap, v_L and a_L are NaN at that sample, so the calibration and the eco loop see
   two leaders, and a warning counts the changes.
3. *Fuel signal*: ``fuel_rate_lps`` when present, else eq. 34 from ``fuel_mg_per_injection`` and RPM. Where it
   comes from (``fuel_source``: the ingest's ``obd_rate``, ``injection``, ``maf``, ``speed_density``, a plain
   string from the caller, else read off the columns) is carried by every minute that has fuel.
4. *Driver random effects*: with an LMM fit (``lmm.LmmFit``) the driver's BLUP from the accumulated
   statistics ``driver_stats`` plus this trip's (``lmm.group_stats`` of ``signals.build_fuel_dataset``);
   with any other fuel model zero (the population model).
5. *ACC calibration* of the driver per minute (``car_following.calibrate_window``) on genuine
   car-following samples.
6. *Eco-driver simulation, fuel, ratio, leaf, library candidates*: ``eco_driver.score_minutes``.
"""

from __future__ import annotations

import math
import sys
from dataclasses import replace
from typing import Any

import numpy as np
import pandas as pd

from app.engine import fuel_models, kalman, signals, vehicle
from app.engine.car_following.learning import _calibrate_clean, _fit_setup
from app.engine.eco_driver import (
    DEFAULT_CONFIG,
    FuelModel,
    ScoreConfig,
    TripKinematics,
    TripScore,
    score_minutes,
)
from app.engine.eco_library import EcoLibrary
from app.engine.segments import segments_of

__all__ = ["ScoreConfig", "TripScore", "driver_random_effects", "preprocess", "score_trip"]

_REQUIRED = ("speed_mps",)


def _grid_signal(t: np.ndarray, values: np.ndarray, grid: np.ndarray, max_gap_s: float) -> np.ndarray:
    """Measured samples linearly interpolated onto ``grid``; NaN farther than ``max_gap_s`` from any."""
    ok = np.isfinite(values)
    if not ok.any():
        return np.full(grid.shape, np.nan)
    if t.shape == grid.shape and ok.all() and np.array_equal(t, grid):
        return (
            values.copy()
        )  # already complete on the grid: the interpolation below would return it unchanged
    ts, vs = t[ok], values[ok]
    out = np.interp(grid, ts, vs)
    pos = np.searchsorted(ts, grid)
    prev_t = ts[np.clip(pos - 1, 0, ts.size - 1)]
    next_t = ts[np.clip(pos, 0, ts.size - 1)]
    near = np.minimum(np.abs(grid - prev_t), np.abs(next_t - grid))
    out[near > max_gap_s] = np.nan
    return out


def _column(trace_df: pd.DataFrame, name: str) -> np.ndarray | None:
    if name not in trace_df.columns:
        return None
    return pd.to_numeric(trace_df[name], errors="coerce").to_numpy(dtype=float, na_value=np.nan)


def _segment_rows(t: np.ndarray, segments, config: ScoreConfig) -> np.ndarray:
    """[start, stop) rows of ``t`` in each recording segment: inside the given ``(t_start_s, t_end_s)``
    pairs [s], else by the rule of :mod:`app.engine.segments` on ``t`` (floor ``config.recording_gap_s``)."""
    if segments is None:
        return segments_of(t, config.recording_gap_s)
    bounds = np.asarray(segments, dtype=float)
    if (
        bounds.ndim != 2
        or bounds.shape[1] != 2
        or not np.all(np.isfinite(bounds))
        or np.any(bounds[:, 1] < bounds[:, 0])
        or np.any(bounds[1:, 0] <= bounds[:-1, 1])
    ):
        raise ValueError(
            f"segments must be ordered, non-overlapping (t_start_s, t_end_s) pairs [s], got {segments!r}"
        )
    starts = np.searchsorted(t, bounds[:, 0] - 1e-9, side="left")
    stops = np.searchsorted(t, bounds[:, 1] + 1e-9, side="right")
    rows = np.column_stack([starts, stops])[stops > starts]
    if rows.size == 0:
        raise ValueError(f"no sample of trace_df lies inside the segments {segments!r}")
    return rows


def preprocess(
    trace_df: pd.DataFrame,
    profile,
    config: ScoreConfig = DEFAULT_CONFIG,
    segments=None,
    *,
    causal: bool = False,
) -> tuple[TripKinematics, list[str]]:
    """Canonical trace → :class:`eco_driver.TripKinematics` on the control grid (module docstring, steps 1–3).

    Where the smoother detects a leader change (a cut-in or cut-out: the radar gap jumps between two grid
    samples, ``kalman.Kinematics.leader_change``) the gap, leader speed and leader acceleration are NaN at
    that one sample, so downstream sees two leader segments: the per-minute calibration keeps the longest
    contiguous stretch (one side of the change) and the eco loop follows the new leader only once it is
    ahead of the simulated car. The count goes into the warnings. A radar sampled off the grid (another rate,
    jittered timestamps) is first tested on its own samples with the same rule (``kalman.DEFAULT_NOISE``,
    ``kalman.DEFAULT_CUT_IN_GAP_M``): the grid points between the two raw samples of a change take the
    nearer sample's leader (extrapolated with its relative speed) instead of a blend of the two leaders.

    Recording segments (:mod:`app.engine.segments`): each segment gets its own grid t_start + k·Δt up to its
    last sample, from its own samples only, so no grid point lies in a pause, nothing is interpolated across
    one, the Kalman smoother restarts at every segment start (``segment_starts``), x_F adds nothing across a
    pause and ``TripKinematics.segment_starts`` tells the minutes where to restart.

    Parameters
    ----------
    trace_df : pandas.DataFrame
        Canonical trace indexed by ``t_s`` [s] with at least ``speed_mps`` [m/s].
    profile : vehicle.VehicleProfile
        The car (cylinders and fuel density for eq. 34).
    config : ScoreConfig
    segments : array_like, optional
        (k, 2) ``(t_start_s, t_end_s)`` [s] of the recording segments as ingest found them
        (``TraceMeta.segments``); rows outside them are left out. Default: the segments of the index by the
        rule of :mod:`app.engine.segments` (floor ``config.recording_gap_s``).
    causal : bool
        Filter only (``kalman.filter_kinematics``: each grid point from the samples up to it) instead of the RTS
        smoother, for live minutes (:mod:`app.engine.live_minute`).
    """
    if not isinstance(trace_df, pd.DataFrame):
        raise ValueError(f"trace_df must be a pandas DataFrame, got {type(trace_df).__name__}")
    missing = [c for c in _REQUIRED if c not in trace_df.columns]
    if missing:
        raise ValueError(f"trace_df lacks required column(s) {missing}; has {list(trace_df.columns)}")
    t = np.asarray(trace_df.index, dtype=float)
    if t.size < 2 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise ValueError("trace_df must be indexed by t_s [s]: finite, strictly increasing, >= 2 samples")
    warnings: list[str] = []
    dt = config.dt_s
    rows = _segment_rows(t, segments, config)
    lengths = rows[:, 1] - rows[:, 0]
    if lengths.sum() < t.size:  # the given segments leave rows out: drop them
        keep = np.concatenate([np.arange(a, b) for a, b in rows])
        trace_df, t = trace_df.iloc[keep], t[keep]
        stops = np.cumsum(lengths)
        rows = np.column_stack([stops - lengths, stops])
    sizes = [math.floor((t[b - 1] - t[a]) / dt + 1e-9) + 1 for a, b in rows]
    seg_starts = np.cumsum([0, *sizes[:-1]]).astype(np.int64)  # grid index of each segment's first point
    grid = np.concatenate([t[a] + np.arange(m) * dt for (a, _), m in zip(rows, sizes, strict=True)])
    n = grid.size
    pieces = [(slice(a, b), slice(g, g + m)) for (a, b), g, m in zip(rows, seg_starts, sizes, strict=True)]
    gmax = config.max_sample_gap_s

    def on_grid(name: str) -> np.ndarray:
        col = _column(trace_df, name)
        if col is None:
            return np.full(n, np.nan)
        return np.concatenate([_grid_signal(t[r], col[r], grid[g], gmax) for r, g in pieces])

    speed = on_grid("speed_mps")
    if np.isfinite(speed).sum() < 2:
        raise ValueError("trace_df.speed_mps must hold at least 2 valid samples")
    speed_raw_ok = np.isfinite(speed)
    gap_raw = on_grid("leader_gap_m")
    rel_raw = on_grid("leader_rel_speed_mps")
    gap_col = _column(trace_df, "leader_gap_m")
    if gap_col is not None and not (t.shape == grid.shape and np.array_equal(t, grid)):
        # A radar sampled off the grid: a grid point between the two raw samples of a leader change would
        # interpolate between the two leaders. Put the jump between grid points instead: such a point
        # takes the nearer raw sample's leader, extrapolated with its relative speed.
        rel_col = _column(trace_df, "leader_rel_speed_mps")
        ok = np.isfinite(gap_col)
        t_g, g = t[ok], gap_col[ok]
        r = np.full(g.shape, np.nan) if rel_col is None else rel_col[ok]
        z = np.column_stack([g, r, np.full((g.size, 2), np.nan)])
        sd_gap, sd_rel = kalman.DEFAULT_NOISE.sd_gap_m, kalman.DEFAULT_NOISE.sd_rel_speed_mps
        raw_changes = np.flatnonzero(
            # the rows are the gap samples only, so each is tested against the one before (no dropout test)
            kalman._leader_changes(t_g, z, sd_gap, sd_rel, kalman.DEFAULT_CUT_IN_GAP_M, 0.0)
        )
        segment_of = np.searchsorted(t[rows[:, 0]], t_g, side="right")  # never a change across a pause
        raw_changes = raw_changes[segment_of[raw_changes] == segment_of[raw_changes - 1]]
        for j in raw_changes:
            inside = np.arange(
                np.searchsorted(grid, t_g[j - 1], "right"), np.searchsorted(grid, t_g[j], "left")
            )
            inside = inside[np.isfinite(gap_raw[inside])]
            near = np.where(grid[inside] - t_g[j - 1] <= t_g[j] - grid[inside], j - 1, j)
            gap_raw[inside] = g[near] + np.nan_to_num(r[near]) * (grid[inside] - t_g[near])
            rel_raw[inside] = r[near]
    gap_raw[gap_raw > config.max_leader_gap_m] = np.nan
    rel_raw[~np.isfinite(gap_raw)] = np.nan
    acc_raw = on_grid("acc_mps2")
    has_leader = bool(np.isfinite(gap_raw).any())
    smooth = (kalman.filter_kinematics if causal else kalman.smooth_kinematics)(
        grid,
        gap_m=gap_raw if has_leader else None,
        rel_speed_mps=rel_raw if has_leader else None,
        speed_mps=speed,
        acc_mps2=acc_raw if np.isfinite(acc_raw).any() else None,
        segment_starts=seg_starts,
    )
    v_f = np.maximum(np.asarray(smooth.v_f_mps, dtype=float), 0.0)
    a_f = np.asarray(smooth.a_f_mps2, dtype=float)
    step_m = 0.5 * (v_f[1:] + v_f[:-1]) * dt
    step_m[seg_starts[1:] - 1] = 0.0  # nothing is driven across a pause of the recording
    x_f = np.concatenate([[0.0], np.cumsum(step_m)])
    if len(seg_starts) > 1:
        warnings.append(
            f"{len(seg_starts) - 1} pause(s) of the recording: {len(seg_starts)} segments scored apart "
            "(no minute, smoothing or distance spans a pause)"
        )
    if has_leader:
        changes = np.asarray(smooth.leader_change, dtype=bool)
        leader_seen = np.isfinite(gap_raw) & ~changes
        n_changes = int(np.count_nonzero(changes))
        if n_changes:
            warnings.append(
                f"{n_changes} leader change(s) (cut-in or cut-out: the radar gap jumped); "
                "the leader is taken as a new one from there"
            )
        gap = np.where(leader_seen, np.asarray(smooth.gap_m, dtype=float), np.nan)
        v_l = np.where(leader_seen, np.maximum(np.asarray(smooth.v_l_mps, dtype=float), 0.0), np.nan)
        a_l = np.where(leader_seen, np.asarray(smooth.a_l_mps2, dtype=float), np.nan)
    else:
        gap = v_l = a_l = np.full(n, np.nan)
    rpm = on_grid("rpm")
    pedal = on_grid("gas_pedal_pct")
    fuel = on_grid("fuel_rate_lps")
    if not np.isfinite(fuel).any():
        fm = on_grid("fuel_mg_per_injection")
        if np.isfinite(fm).any() and np.isfinite(rpm).any():
            fuel = np.asarray(
                signals.fuel_rate_lps_from_fm(
                    fm, rpm, int(profile.cylinders), float(profile.fuel_density_g_per_l)
                ),
                dtype=float,
            )
            warnings.append("observed fuel from fuel metering via eq. 34")
    if not np.isfinite(fuel).any():
        warnings.append("no fuel signal: minutes are unscored, model_ratio only")
    grade = np.nan_to_num(on_grid("grade_rad"))
    kin = TripKinematics(
        t_s=grid,
        speed_mps=np.where(speed_raw_ok, v_f, np.nan),
        acc_mps2=a_f,
        x_m=x_f,
        gap_m=gap,
        v_leader_mps=v_l,
        a_leader_mps2=a_l,
        gas_pedal_pct=pedal,
        rpm=rpm,
        fuel_rate_lps=fuel,
        grade_rad=grade,
        valid=speed_raw_ok,
        segment_starts=tuple(int(k) for k in seg_starts),
    )
    return kin, warnings


def driver_random_effects(
    fuel_model: FuelModel,
    trace_df: pd.DataFrame,
    profile,
    driver: str,
    driver_stats=None,
    *,
    fuel_dataset: signals.FuelDataset | None = None,
) -> tuple[np.ndarray | None, Any, list[str]]:
    """The driver's random effects for the fuel model, and the driver's updated statistics.

    With an ``lmm.LmmFit``: BLUP from ``driver_stats`` + this trip's ``lmm.group_stats`` (step 4); with any
    other model: zeros (or None when the model has no random terms). ``fuel_dataset``: the trip's
    ``signals.build_fuel_dataset`` (of ``trace_df`` with the profile's cylinders and fuel density, group
    ``driver``) when the caller has built it already; else it is built here.

    Returns
    -------
    (b, updated_stats, warnings)
    """
    terms = tuple(getattr(fuel_model, "random_terms", ()))
    if not terms:
        return None, driver_stats, []
    # An LmmFit exists only once app.engine.lmm is imported; looking it up there keeps scipy.stats (used by
    # the LMM) out of the start-up of a process that scores with a fixed model (bench: first-minute latency).
    lmm = sys.modules.get("app.engine.lmm")
    if lmm is None or not isinstance(fuel_model, lmm.LmmFit):
        return np.zeros(len(terms)), driver_stats, []
    warnings: list[str] = []
    stats = driver_stats
    try:
        dataset = fuel_dataset
        if dataset is None:
            dataset = signals.build_fuel_dataset(
                trace_df,
                cylinders=int(profile.cylinders),
                fuel_density_g_per_l=float(profile.fuel_density_g_per_l),
                driver=driver,
            )
        if dataset.n_out > 0:
            trip = lmm.group_stats(dataset.data, fuel_model.formula).get(str(driver))
            if trip is not None:
                stats = trip if stats is None else stats + trip
    except ValueError as exc:
        warnings.append(f"driver statistics not updated: {exc}")
    if stats is None:
        return np.zeros(len(terms)), None, warnings
    return np.asarray(lmm.blup(fuel_model, stats), dtype=float), stats, warnings


def _calibrations(kin: TripKinematics, config: ScoreConfig) -> list[Any]:
    """``car_following.calibrate_window`` with its defaults on each minute with a leader at least half of it:
    the options are checked once for the trip and the float grid arrays passed as they are (its private
    entry after the checks, the same computation)."""
    per_minute = round(config.minute_s / config.dt_s)
    setup = _fit_setup(dt_s=config.dt_s)
    t = np.asarray(kin.t_s, dtype=float)
    gap = np.asarray(kin.gap_m, dtype=float)
    v_l = np.asarray(kin.v_leader_mps, dtype=float)
    v_f = np.asarray(kin.speed_mps, dtype=float)
    lead = np.isfinite(gap) & np.isfinite(v_l) & np.isfinite(v_f)
    slots = kin.minute_slices(per_minute)
    starts = np.asarray([sl.start for sl in slots], dtype=np.int64)
    lead_n = np.add.reduceat(lead.astype(np.int64), starts) if len(t) else []
    out: list[Any] = []
    for sl, n_lead in zip(slots, lead_n):
        if n_lead < 0.5 * per_minute:
            out.append(None)
            continue
        out.append(_calibrate_clean(setup, t[sl], gap[sl], v_l[sl], v_f[sl]))
    return out


def _fuel_source(trace_df: pd.DataFrame) -> str:
    """``obd_rate`` / ``injection`` / ``none`` by the fuel columns that hold a value."""
    for column, source in (("fuel_rate_lps", "obd_rate"), ("fuel_mg_per_injection", "injection")):
        values = _column(trace_df, column)
        if values is not None and np.isfinite(values).any():
            return source
    return "none"


def _checked_source(fuel_source: object) -> str:
    if not isinstance(fuel_source, str) or not fuel_source:
        raise ValueError(f"fuel_source must be a non-empty string, got {fuel_source!r}")
    return fuel_source


def score_trip(
    trace_df: pd.DataFrame,
    vehicle_profile=None,
    fuel_model: FuelModel | None = None,
    driver_stats=None,
    eco_library: EcoLibrary | None = None,
    *,
    driver: str = "driver",
    random_effects=None,
    fuel_source: str | None = None,
    segments=None,
    calibration=None,
    fuel_dataset: signals.FuelDataset | None = None,
    config: ScoreConfig = DEFAULT_CONFIG,
) -> TripScore:
    """Score a trip minute by minute against the eco-driver (module docstring).

    Parameters
    ----------
    trace_df : pandas.DataFrame
        Canonical trace indexed by ``t_s`` [s] (DESIGN.md "Canonical trace").
    vehicle_profile : vehicle.VehicleProfile or str, optional
        The car or a profile name (default ``"diesel_mpv"``).
    fuel_model : FuelModel, optional
        FM [mg/injection] predictor (default ``fuel_models.thesis_default_model()``).
    driver_stats : lmm.GroupStats, optional
        The driver's accumulated fuel-model statistics before this trip (LMM fits only).
    eco_library : EcoLibrary, optional
        Eco parameters by speed band (default ``DEFAULT_ECO_LIBRARY``).
    driver : str
        Driver label (statistics group and library-candidate source).
    random_effects : array_like, optional
        Use these random effects instead of estimating them.
    fuel_source : str, optional
        Where the trace's fuel comes from (``TraceMeta.fuel_source`` of the ingest, e.g. ``"maf"``); default
        ``"obd_rate"`` with a ``fuel_rate_lps`` column, ``"injection"`` with ``fuel_mg_per_injection`` only,
        else ``"none"``. Each minute with fuel carries it (``MinuteScore.fuel_source``).
    segments : array_like, optional
        (k, 2) ``(t_start_s, t_end_s)`` [s] of the recording segments (``TraceMeta.segments`` of the ingest;
        :func:`preprocess`). Default: found on the index by the rule of :mod:`app.engine.segments`.
    calibration : calibration.VehicleCalibration, optional
        The vehicle's own calibration: the eco car is its calibrated profile and both sides of the ratio use
        its fuel model (the vehicle's fixed effects plus this driver's random intercept); ``vehicle_profile``
        and ``fuel_model`` are then ignored. Minutes carry ``provisional`` and ``calibration_version``; the
        totals gain ``replay_error_pct`` = 100·(Σ predicted_observed − Σ observed)/Σ observed over the scored
        minutes (the calibrated model on the observed driving, replayed through the calibrated car where
        pedal or RPM is missing).
    fuel_dataset : signals.FuelDataset, optional
        The trip's fuel-model dataset when the caller has built it (``signals.build_fuel_dataset`` of
        ``trace_df`` with the profile's cylinders and fuel density, group ``driver``): the driver's random
        effects of an LMM fit are then estimated from it instead of building it again (the same result).
    config : ScoreConfig

    Returns
    -------
    TripScore
        With ``driver_stats`` = the driver's statistics after this trip.
    """
    if calibration is not None:
        return _score_calibrated(
            trace_df,
            calibration,
            driver_stats,
            eco_library,
            driver,
            random_effects,
            fuel_source,
            segments,
            config,
        )
    if vehicle_profile is None or isinstance(vehicle_profile, str):
        profile = vehicle.load_profile(vehicle_profile or vehicle.DEFAULT_PROFILE)
    else:
        profile = vehicle_profile
    model = fuel_models.thesis_default_model() if fuel_model is None else fuel_model
    kin, warnings = preprocess(trace_df, profile, config, segments)
    if random_effects is None:
        b, stats, w = driver_random_effects(
            model, trace_df, profile, driver, driver_stats, fuel_dataset=fuel_dataset
        )
        warnings += w
    else:
        b, stats = np.asarray(random_effects, dtype=float), driver_stats
    calibrations = _calibrations(kin, config) if config.calibrate else None
    result = score_minutes(
        kin,
        profile,
        model,
        random_effects=b,
        eco_library=eco_library,
        calibrations=calibrations,
        source=str(driver),
        fuel_source=_fuel_source(trace_df) if fuel_source is None else _checked_source(fuel_source),
        config=config,
    )
    return replace(result, warnings=tuple(warnings) + result.warnings, driver_stats=stats)


def _score_calibrated(
    trace_df, calibration, driver_stats, eco_library, driver, random_effects, fuel_source, segments, config
) -> TripScore:
    """``score_trip`` with a vehicle calibration (its docstring, ``calibration``)."""
    profile = calibration.profile()
    model = calibration.fuel_model
    b = calibration.driver_effect(driver) if random_effects is None else np.asarray(random_effects, float)
    if "gas_pedal_pct" not in trace_df.columns and "throttle_pct" in trace_df.columns:
        trace_df = trace_df.assign(gas_pedal_pct=trace_df["throttle_pct"])
    kin, warnings = preprocess(trace_df, profile, config, segments)
    result = score_minutes(
        kin,
        profile,
        model,
        random_effects=b,
        eco_library=eco_library,
        calibrations=_calibrations(kin, config) if config.calibrate else None,
        source=str(driver),
        fuel_source=_fuel_source(trace_df) if fuel_source is None else _checked_source(fuel_source),
        config=config,
    )
    minutes = tuple(
        replace(m, provisional=bool(calibration.provisional), calibration_version=str(calibration.version))
        for m in result.minutes
    )
    scored = [m for m in minutes if m.leaf != "unscored" and math.isfinite(m.predicted_observed_l)]
    obs = sum(m.observed_l for m in scored)
    pred = sum(m.predicted_observed_l for m in scored)
    totals = dict(result.totals)
    totals["replay_error_pct"] = 100.0 * (pred - obs) / obs if obs > 0 else math.nan
    totals["calibration_version"] = str(calibration.version)
    totals["provisional"] = bool(calibration.provisional)
    if calibration.provisional:
        warnings.append(
            f"vehicle calibration {calibration.version} is provisional ({calibration.n_minutes:.0f} minutes)"
        )
    return replace(
        result,
        minutes=minutes,
        totals=totals,
        warnings=tuple(warnings) + result.warnings,
        driver_stats=driver_stats,
        random_effects=b,
    )
