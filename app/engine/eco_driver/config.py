"""Leaves, unscored reasons and the settings of the per-minute comparison (thesis §4.2).

``ScoreConfig`` holds the thresholds (leaf: ratio < 1.1 green, 1.1 ≤ ratio ≤ 1.5 yellow, > 1.5 red; the
eco-library candidate below 1.0; the unscored rules) and the simulation settings; ``leaf_for`` turns a
ratio into its leaf.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.engine import car_following
from app.engine.eco_library import ECO_LIMITS
from app.engine.segments import DEFAULT_MAX_GAP_S

__all__ = [
    "DEFAULT_CONFIG",
    "LEAVES",
    "REASON_FEW",
    "REASON_GAPS",
    "REASON_NO_FUEL",
    "REASON_RECORDING_GAP",
    "REASON_SLOW",
    "ScoreConfig",
    "leaf_for",
]

LEAVES = ("green", "yellow", "red", "unscored")

REASON_FEW = "too few valid samples"
REASON_GAPS = "sensor gaps"
REASON_SLOW = "stop-and-go below 10 km/h"
REASON_NO_FUEL = "no fuel signal"
#: A minute cut short by a pause of the recording (``app.engine.segments``) with too few valid samples left.
REASON_RECORDING_GAP = "recording gap"


ECO_STARTS = ("own_gap", "observed")
"""Where a minute's eco car may start behind the leader (``ScoreConfig.eco_start``)."""


@dataclass(frozen=True)
class ScoreConfig:
    """Thresholds and settings of the per-minute comparison.

    Attributes
    ----------
    minute_s : float
        Length of a scored slot [s] (the thesis's one minute).
    dt_s : float
        Control / sample step of the closed loop [s] (10 Hz).
    vehicle_dt_s : float
        Integration step of the vehicle model [s] (1 ms).
    green_below, red_above : float
        Leaf thresholds on the ratio [-]: < green_below green, > red_above red, else yellow.
    candidate_below : float
        A minute with ratio below this makes an eco-library candidate [-].
    min_mean_speed_kmh : float
        Minutes with a lower mean observed speed are unscored as stop-and-go [km/h].
    min_valid_fraction : float
        Share of a full minute's samples that must be valid [-].
    max_sample_gap_s : float
        A grid sample further than this from a measured sample is invalid (sensor gap) [s].
    recording_gap_s : float
        Floor of the recording-gap rule (``app.engine.segments``) when the segments are found on the trace's
        index: a time step over ``max(recording_gap_s, 2.5 · median step)`` is a pause [s].
    max_leader_gap_m : float
        Radar gaps above this are treated as "no leader" (free flow) [m].
    cruise_window_s : float
        Smoothing window of the observed speed that sets the free-flow eco cruise speed [s].
    cruise_cap_mps : float
        Upper bound of the eco cruise speed [m/s] (130 km/h: the speed limit when none is known).
    limits : car_following.AccLimits or None
        Profiler/tutor limits of the eco ACC (default ``eco_library.ECO_LIMITS``; None → ``AccLimits()``).
    idle_speed_mps : float
        Below this speed a sample counts as idling / stop-and-go for the explanation [m/s].
    short_gap_share : float
        The observed mean gap is "short" below this share of the eco mean gap [-].
    calibrate : bool
        Calibrate the driver's ACC per minute (needed for library candidates).
    vehicle_check_minutes : int
        Minutes (spread over the trip) replayed to check the vehicle profile against the car (0: no check).
    vehicle_tolerance : float
        The eco litres are rescaled when the profile's replay needs more than this relative difference of
        predicted fuel than the observed engine signals [-].
    eco_start : str
        Where a minute's eco car starts when a leader is seen at the minute's first sample: ``"own_gap"`` (the
        default) at its own equilibrium gap s0 + T·v behind that leader, with the follower's observed speed and
        acceleration; ``"observed"`` at the follower's observed position too (the thesis's refresh of the observed
        initial conditions, §4.1). Without a leader both start at the observed position. With ``"observed"`` the
        eco-driver spends every minute opening or closing its gap from the driver's, and that transient is
        charged to it: behind the same leader a 0.7 s tailgater then burns less than the eco-driver by a car's
        power-based fuel model (tests/engine/test_eco_library.py).
    """

    minute_s: float = 60.0
    dt_s: float = 0.1
    vehicle_dt_s: float = 0.001
    green_below: float = 1.1
    red_above: float = 1.5
    candidate_below: float = 1.0
    min_mean_speed_kmh: float = 10.0
    min_valid_fraction: float = 0.8
    max_sample_gap_s: float = 1.0
    recording_gap_s: float = DEFAULT_MAX_GAP_S
    max_leader_gap_m: float = 150.0
    cruise_window_s: float = 10.0
    cruise_cap_mps: float = 130.0 / 3.6
    limits: car_following.AccLimits | None = ECO_LIMITS
    idle_speed_mps: float = 0.5
    short_gap_share: float = 0.85
    calibrate: bool = True
    vehicle_check_minutes: int = 6
    vehicle_tolerance: float = 0.10
    eco_start: str = "own_gap"

    def __post_init__(self) -> None:
        for name in (
            "minute_s",
            "dt_s",
            "vehicle_dt_s",
            "green_below",
            "red_above",
            "max_sample_gap_s",
            "recording_gap_s",
            "max_leader_gap_m",
            "cruise_window_s",
            "cruise_cap_mps",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if self.eco_start not in ECO_STARTS:
            raise ValueError(f"eco_start must be one of {ECO_STARTS}, got {self.eco_start!r}")
        if self.red_above < self.green_below:
            raise ValueError(f"red_above ({self.red_above!r}) must be >= green_below ({self.green_below!r})")
        if not 0.0 < self.min_valid_fraction <= 1.0:
            raise ValueError(f"min_valid_fraction must be in (0, 1], got {self.min_valid_fraction!r}")
        if self.minute_s < 10 * self.dt_s:
            raise ValueError(f"minute_s must hold at least 10 control steps, got {self.minute_s!r}")
        n_sub = self.dt_s / self.vehicle_dt_s
        if abs(n_sub - round(n_sub)) > 1e-6:
            raise ValueError(f"dt_s/vehicle_dt_s must be an integer, got {self.dt_s!r}/{self.vehicle_dt_s!r}")

    def limits_array(self) -> np.ndarray:
        """The eco ACC limits as the float64 array the kernels take."""
        limits = self.limits if self.limits is not None else car_following.AccLimits()
        return np.ascontiguousarray(limits.as_array(), dtype=np.float64)


DEFAULT_CONFIG = ScoreConfig()
"""The default comparison settings (thesis thresholds)."""


def leaf_for(ratio: float, config: ScoreConfig = DEFAULT_CONFIG) -> str:
    """Leaf colour of a ratio [-]: ``green`` < 1.1 ≤ ``yellow`` ≤ 1.5 < ``red`` (configurable)."""
    if not math.isfinite(ratio):
        raise ValueError(f"ratio must be finite, got {ratio!r}")
    if ratio < config.green_below:
        return "green"
    if ratio > config.red_above:
        return "red"
    return "yellow"
