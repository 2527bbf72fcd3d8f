"""One minute of a live trip scored as soon as it closes (DESIGN.md "Streaming and live leaves").

``score_live_minute(trace_df, vehicle, fuel_model, eco_library, minute_start_s=…)`` is pure, like
``pipeline.score_trip``, and runs the same blocks on the samples of one minute (plus a few seconds before it, so
that the filter has settled when the minute starts):

1. *Grid and kinematics*: ``pipeline.preprocess`` with ``causal=True``: the Kalman **filter**
   (``kalman.filter_kinematics``) instead of the RTS smoother, so each grid point uses the samples up to it
   (and the ≤ ``leader_hold_s`` look-ahead of the leader segmentation), never the minutes that follow.
2. The grid points of ``[minute_start_s, minute_start_s + minute_s)`` are cut out (at most one minute) and
   scored by ``eco_driver.score_minutes`` with the driver's random effects (``pipeline.driver_random_effects``
   from the stored statistics plus these samples) and the eco library; a minute that a pause of the recording
   splits is scored on its longest stretch.
3. *ACC estimate*: ``car_following.RecursiveAccEstimator`` (recursive least squares with forgetting) over the
   minute's filtered gap, leader and own speed, started from the human prior: the live time gap and stand-still
   gap. It replaces the closed-loop window fit (``calibrate_window``) of the whole-trip scoring.

What differs from the whole-trip score (``pipeline.score_trip``), which replaces the live minutes once the trip
closes: the filter instead of the smoother (speeds, accelerations and the leader's state lag a little, a
minute's first seconds come from the warm-up instead of the whole trip); the recursive ACC estimate instead of
the calibration, so a live minute makes no eco-library candidate; the vehicle-profile check replays this minute
only (the whole trip spreads it over up to ``vehicle_check_minutes``); minute boundaries run from the trip's
first sample every ``minute_s`` (the whole trip restarts them after each pause of the recording).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from app.engine import fuel_models, vehicle
from app.engine.car_following.live import RecursiveAccEstimator
from app.engine.eco_driver import (
    DEFAULT_CONFIG,
    FuelModel,
    MinuteScore,
    ScoreConfig,
    TripKinematics,
    score_minutes,
)
from app.engine.eco_library import EcoLibrary
from app.engine.pipeline import _fuel_source, driver_random_effects, preprocess

__all__ = ["LiveMinute", "score_live_minute"]

_KIN_ARRAYS = (
    "t_s",
    "speed_mps",
    "acc_mps2",
    "x_m",
    "gap_m",
    "v_leader_mps",
    "a_leader_mps2",
    "gas_pedal_pct",
    "rpm",
    "fuel_rate_lps",
    "grade_rad",
    "valid",
)


@dataclass(frozen=True)
class LiveMinute:
    """A live minute's comparison and the live ACC estimate.

    Attributes
    ----------
    minute : MinuteScore
        The comparison of the minute (``index`` 0; times [s] on ``trace_df``'s clock).
    time_gap_s, standstill_gap_m : float
        The recursive ACC estimate's implied time gap [s] and stand-still gap [m] at the minute's end (NaN when
        the minute had no car following the estimator could use).
    acc_samples : int
        Samples the estimator learnt from [-].
    warnings : tuple of str
    """

    minute: MinuteScore
    time_gap_s: float
    standstill_gap_m: float
    acc_samples: int
    warnings: tuple[str, ...] = ()


def _cut(kin: TripKinematics, start: int, stop: int) -> TripKinematics:
    """The grid points ``[start, stop)`` of ``kin`` as kinematics of their own (segments re-based)."""
    starts = [0] + [s - start for s in kin.segment_starts if start < s < stop]
    return TripKinematics(
        **{name: np.asarray(getattr(kin, name))[start:stop] for name in _KIN_ARRAYS},
        segment_starts=tuple(starts),
    )


def _acc_estimate(kin: TripKinematics, dt_s: float) -> tuple[float, float, int]:
    est = RecursiveAccEstimator(dt_s)
    breaks = set(kin.segment_starts[1:])
    for k, (gap, v_l, v_f) in enumerate(zip(kin.gap_m, kin.v_leader_mps, kin.speed_mps, strict=True)):
        if k in breaks:
            est.update(math.nan, math.nan, math.nan)  # never learn across a pause of the recording
        est.update(float(gap), float(v_l), float(v_f))
    if est.n == 0:
        return math.nan, math.nan, 0
    time_gap, standstill = (float(x) for x in (est.time_gap_s, est.standstill_gap_m))
    return time_gap, standstill, int(est.n)


def score_live_minute(
    trace_df: pd.DataFrame,
    vehicle_profile=None,
    fuel_model: FuelModel | None = None,
    eco_library: EcoLibrary | None = None,
    *,
    minute_start_s: float,
    driver_stats=None,
    driver: str = "driver",
    random_effects=None,
    fuel_source: str | None = None,
    calibration=None,
    config: ScoreConfig = DEFAULT_CONFIG,
) -> LiveMinute:
    """Score the minute starting at ``minute_start_s`` from the samples up to its end (module docstring).

    Parameters
    ----------
    trace_df : pandas.DataFrame
        Canonical trace indexed by ``t_s`` [s]: the minute's samples and, before them, a few seconds of warm-up.
    vehicle_profile : vehicle.VehicleProfile or str, optional
        The car or a profile name (default ``"diesel_mpv"``).
    fuel_model : FuelModel, optional
        FM [mg/injection] predictor (default ``fuel_models.thesis_default_model()``).
    eco_library : EcoLibrary, optional
        Eco parameters by speed band (default ``DEFAULT_ECO_LIBRARY``).
    minute_start_s : float
        Start of the minute on ``trace_df``'s clock [s]; it ends ``config.minute_s`` later.
    driver_stats : lmm.GroupStats, optional
        The driver's stored fuel-model statistics (LMM fits only; this minute's samples are added).
    driver : str
        Driver label.
    random_effects : array_like, optional
        Use these random effects instead of estimating them.
    fuel_source : str, optional
        Where the fuel comes from (the ingest's ``TraceMeta.fuel_source``); default read off the columns.
    calibration : calibration.VehicleCalibration, optional
        The vehicle's own calibration, as in ``pipeline.score_trip``: the car is its calibrated profile and both
        sides of the ratio use its fuel model with this driver's intercept (``vehicle_profile``, ``fuel_model``
        and ``driver_stats`` are then ignored); the minute carries ``provisional`` and ``calibration_version``.
    config : ScoreConfig

    Raises
    ------
    ValueError
        ``minute_start_s`` is not finite, or fewer than 2 grid points of the trace fall inside the minute.
    """
    if not math.isfinite(minute_start_s):
        raise ValueError(f"minute_start_s must be finite, got {minute_start_s!r}")
    if calibration is not None:
        profile, model = calibration.profile(), calibration.fuel_model
        if random_effects is None:
            random_effects = calibration.driver_effect(driver)
        if "gas_pedal_pct" not in trace_df.columns and "throttle_pct" in trace_df.columns:
            trace_df = trace_df.assign(gas_pedal_pct=trace_df["throttle_pct"])
    else:
        if vehicle_profile is None or isinstance(vehicle_profile, str):
            profile = vehicle.load_profile(vehicle_profile or vehicle.DEFAULT_PROFILE)
        else:
            profile = vehicle_profile
        model = fuel_models.thesis_default_model() if fuel_model is None else fuel_model
    kin, warnings = preprocess(trace_df, profile, config, causal=True)
    t = np.asarray(kin.t_s, dtype=float)
    half = 0.5 * config.dt_s  # a grid point belongs to the minute its nearest half-step lies in
    start = int(np.searchsorted(t, minute_start_s - half, side="left"))
    stop = int(np.searchsorted(t, minute_start_s + config.minute_s - half, side="left"))
    if stop - start < 2:
        raise ValueError(
            f"the trace holds {max(stop - start, 0)} grid point(s) in the minute starting at {minute_start_s} s"
        )
    minute_kin = _cut(kin, start, stop)
    if random_effects is None:
        b, _, w = driver_random_effects(model, trace_df, profile, driver, driver_stats)
        warnings += w
    else:
        b = np.asarray(random_effects, dtype=float)
    result = score_minutes(
        minute_kin,
        profile,
        model,
        random_effects=b,
        eco_library=eco_library,
        calibrations=None,
        source=str(driver),
        fuel_source=_fuel_source(trace_df) if fuel_source is None else fuel_source,
        config=config,
    )
    slots = minute_kin.minute_slices(round(config.minute_s / config.dt_s))
    longest = max(range(len(slots)), key=lambda i: slots[i].stop - slots[i].start)
    minute = replace(result.minutes[longest], index=0)
    if calibration is not None:
        minute = replace(
            minute, provisional=bool(calibration.provisional), calibration_version=str(calibration.version)
        )
    time_gap, standstill, n = _acc_estimate(minute_kin, config.dt_s)
    return LiveMinute(
        minute=minute,
        time_gap_s=time_gap,
        standstill_gap_m=standstill,
        acc_samples=n,
        warnings=tuple(warnings) + result.warnings,
    )
