"""The per-minute comparison block: eco-driver against the observed driver (thesis §4.2, Figs. 24, 34–35).

``score_minutes`` takes a trip on the control grid (``TripKinematics``), simulates the eco-driver minute by
minute (``closed_loop.simulate_closed_loop``), predicts the fuel of both (``fuel.predict_fuel_rate_lps``),
checks the vehicle profile against the car, and gives each minute its ratio, leaf, reason, explanation and
eco-library candidate (``MinuteScore``), the trip's totals and the simulated trajectory (``TripScore``,
``EcoTrajectory``). The steps are those of the package docstring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import pairwise
from typing import Any

import numpy as np
import pandas as pd

from app.engine.eco_driver.closed_loop import _zero_nan_scalar, replay_observed, simulate_closed_loop
from app.engine.eco_driver.config import (
    DEFAULT_CONFIG,
    REASON_FEW,
    REASON_GAPS,
    REASON_NO_FUEL,
    REASON_RECORDING_GAP,
    REASON_SLOW,
    ScoreConfig,
    leaf_for,
)
from app.engine.eco_driver.explanation import explain_minute
from app.engine.eco_driver.fuel import FuelModel, intercept_only, predict_fuel_rate_lps
from app.engine.eco_library import (
    DEFAULT_ECO_LIBRARY,
    EcoEntry,
    EcoLibrary,
)

__all__ = ["EcoTrajectory", "MinuteScore", "TripKinematics", "TripScore", "score_minutes"]


@dataclass(frozen=True)
class TripKinematics:
    """A preprocessed trip on the uniform control grid (what ``pipeline.score_trip`` builds).

    All arrays have the length of ``t_s``; NaN marks a missing value.

    Attributes
    ----------
    t_s : time [s], uniform step ``dt_s`` inside each recording segment.
    speed_mps, acc_mps2, x_m : follower speed [m/s], acceleration [m/s²], position ∫v dt [m].
    gap_m, v_leader_mps, a_leader_mps2 : radar gap [m], leader speed [m/s] and acceleration [m/s²]
        (NaN when no leader).
    gas_pedal_pct, rpm : observed pedal [%] and engine speed [1/min] (NaN when absent).
    fuel_rate_lps : observed fuel rate [l/s] (NaN when absent).
    grade_rad : road grade [rad] (0 when unknown).
    valid : bool, the sample is backed by a measurement within ``max_sample_gap_s``.
    segment_starts : indices of ``t_s`` where a recording segment starts (``app.engine.segments``; the
        first is 0): a pause of the recording lies before each other one, and minutes restart there.
    """

    t_s: np.ndarray
    speed_mps: np.ndarray
    acc_mps2: np.ndarray
    x_m: np.ndarray
    gap_m: np.ndarray
    v_leader_mps: np.ndarray
    a_leader_mps2: np.ndarray
    gas_pedal_pct: np.ndarray
    rpm: np.ndarray
    fuel_rate_lps: np.ndarray
    grade_rad: np.ndarray
    valid: np.ndarray
    segment_starts: tuple[int, ...] = (0,)

    def __post_init__(self) -> None:
        n = len(self.t_s)
        starts = self.segment_starts
        if not starts or starts[0] != 0 or any(b <= a for a, b in pairwise(starts)) or starts[-1] >= n:
            raise ValueError(f"segment_starts must rise from 0 to below {n}, got {starts!r}")
        for name in (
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
        ):
            arr = getattr(self, name)
            if np.shape(arr) != (n,):
                raise ValueError(f"{name} must have shape ({n},) like t_s, got {np.shape(arr)}")

    def segment_slices(self) -> list[slice]:
        """The samples of each recording segment."""
        stops = (*self.segment_starts[1:], len(self.t_s))
        return [slice(a, b) for a, b in zip(self.segment_starts, stops, strict=True)]

    def minute_slices(self, per_minute: int) -> list[slice]:
        """Consecutive slots of ``per_minute`` samples, restarting at each segment: none spans a pause."""
        return [
            slice(i, min(i + per_minute, seg.stop))
            for seg in self.segment_slices()
            for i in range(seg.start, seg.stop, per_minute)
        ]


@dataclass(frozen=True)
class MinuteScore:
    """The comparison of one minute (thesis §4.2 comparison block).

    Attributes
    ----------
    index : int
        Minute number from the trip start.
    t_start_s, t_end_s : float
        Time span [s] (end exclusive).
    observed_l, eco_l, predicted_observed_l : float
        Observed (OBD), eco-driver and model-predicted-observed fuel over the minute [l] (NaN if unknown).
    ratio, model_ratio : float
        observed/eco and predicted_observed/eco [-] (NaN if unknown).
    leaf : str
        ``green``, ``yellow``, ``red`` or ``unscored``.
    reason : str or None
        Why a minute is unscored.
    explanation : tuple of (str, float)
        Plain-words reasons with the litres each cost [l].
    eco_entry : EcoEntry or None
        The eco parameters used.
    calibration : AccCalibration or None
        The driver's ACC calibration of the minute.
    candidate : EcoEntry or None
        The eco-library candidate made from this minute (ratio < 1.0).
    distance_m, eco_distance_m : float
        Distance driven by the observed and the simulated car [m].
    mean_speed_kmh : float
        Mean observed speed [km/h].
    min_eco_gap_m : float
        Smallest simulated gap to the leader [m] (NaN without leader): > 0 means no collision.
    fuel_source : str
        Where the minute's observed fuel comes from: the trip's fuel source (``obd_rate``, ``injection``,
        ``maf``, ``speed_density``) when the minute has a fuel sample at ``min_valid_fraction`` of its
        samples, else ``none``.
    provisional : bool
        Scored with a vehicle calibration that is not yet ``calibrated`` (too few minutes, or the trip's own).
    calibration_version : str or None
        Version of the vehicle calibration used (``calibration.VehicleCalibration.version``), None without one.
    """

    index: int
    t_start_s: float
    t_end_s: float
    observed_l: float
    eco_l: float
    predicted_observed_l: float
    ratio: float
    model_ratio: float
    leaf: str
    reason: str | None
    explanation: tuple[tuple[str, float], ...]
    eco_entry: EcoEntry | None
    calibration: Any
    candidate: EcoEntry | None
    distance_m: float = math.nan
    eco_distance_m: float = math.nan
    mean_speed_kmh: float = math.nan
    min_eco_gap_m: float = math.nan
    fuel_source: str = "none"
    provisional: bool = False
    calibration_version: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly summary (NaN → None); ``provisional`` and ``calibration_version`` only when scored
        with a vehicle calibration."""

        def num(x: float) -> float | None:
            return None if x is None or not math.isfinite(x) else float(x)

        extra = (
            {}
            if self.calibration_version is None
            else {"provisional": self.provisional, "calibration_version": self.calibration_version}
        )
        return {
            "index": self.index,
            "t_start_s": self.t_start_s,
            "t_end_s": self.t_end_s,
            "observed_l": num(self.observed_l),
            "eco_l": num(self.eco_l),
            "predicted_observed_l": num(self.predicted_observed_l),
            "ratio": num(self.ratio),
            "model_ratio": num(self.model_ratio),
            "leaf": self.leaf,
            "reason": self.reason,
            "explanation": [{"message": m, "litres": num(v)} for m, v in self.explanation],
            "eco_entry": None if self.eco_entry is None else self.eco_entry.to_dict(),
            "candidate": None if self.candidate is None else self.candidate.to_dict(),
            "distance_m": num(self.distance_m),
            "eco_distance_m": num(self.eco_distance_m),
            "mean_speed_kmh": num(self.mean_speed_kmh),
            "min_eco_gap_m": num(self.min_eco_gap_m),
            "fuel_source": self.fuel_source,
            **extra,
        }


@dataclass(frozen=True)
class EcoTrajectory:
    """The eco-driver's simulated signals on the trip grid (NaN where no minute was simulated)."""

    t_s: np.ndarray
    x_m: np.ndarray
    speed_mps: np.ndarray
    acc_mps2: np.ndarray
    rpm: np.ndarray
    throttle_pct: np.ndarray
    gear: np.ndarray
    gap_m: np.ndarray
    fuel_rate_lps: np.ndarray


@dataclass(frozen=True)
class TripScore:
    """Scores of every minute of a trip.

    Attributes
    ----------
    minutes : tuple of MinuteScore
    totals : dict
        ``observed_l`` and ``eco_l`` over the scored minutes [l], ``distance_km`` of the trip [km] (the sum
        over its recording segments), and counts ``segments``, ``green``, ``yellow``, ``red``, ``unscored``.
    warnings : tuple of str
    eco : EcoTrajectory
        The simulated eco-driver.
    candidates : tuple of EcoEntry
        Eco-library candidates of the trip.
    random_effects : numpy.ndarray or None
        The driver's random effects used (full vector, ordered as the model's random_terms).
    driver_stats : object or None
        The driver's accumulated fuel-model statistics after this trip (``lmm.GroupStats``), if any.
    calibrations : tuple
        The driver's ACC calibration per minute (``car_following.AccCalibration`` or None).
    vehicle_factor : float
        Scale applied to the eco litres because the vehicle profile did not match the car (1.0: none).
    """

    minutes: tuple[MinuteScore, ...]
    totals: dict[str, float]
    warnings: tuple[str, ...]
    eco: EcoTrajectory
    candidates: tuple[EcoEntry, ...] = ()
    random_effects: np.ndarray | None = None
    driver_stats: Any = None
    calibrations: tuple[Any, ...] = field(default=())
    vehicle_factor: float = 1.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly summary: ``minutes`` and ``totals`` (the CLI's output)."""
        return {
            "minutes": [m.to_dict() for m in self.minutes],
            "totals": dict(self.totals),
            "warnings": list(self.warnings),
        }


def _start_position(
    x_obs_m: float, x_leader_m: float, v0_mps: float, entry: EcoEntry, eco_start: str
) -> float:
    """Where a minute's eco car starts [m] (``ScoreConfig.eco_start``): at its own equilibrium gap s0 + T·v0
    behind the leader seen at the minute's first sample (``x_leader_m``; v0 its starting speed), else at the
    follower's observed position ``x_obs_m``."""
    if eco_start == "observed" or not (math.isfinite(x_leader_m) and math.isfinite(v0_mps)):
        return x_obs_m
    return x_leader_m - (float(entry.standstill_gap_m) + float(entry.time_gap_s) * v0_mps)


def _cruise_speed(speed_mps: np.ndarray, window_n: int, cap_mps: float) -> np.ndarray:
    """Observed speed smoothed by a centred moving average of ``window_n`` samples, capped at ``cap_mps``."""
    v = pd.Series(speed_mps).interpolate(limit_direction="both").to_numpy(dtype=float)
    v = np.nan_to_num(v)
    smooth = pd.Series(v).rolling(max(window_n, 1), center=True, min_periods=1).mean().to_numpy()
    return np.minimum(smooth, cap_mps)


def _litres(rate_lps: np.ndarray, dt_s: float, min_fraction: float) -> float:
    """Σ q·Δt over a minute [l], the missing samples filled with the mean of the others; NaN below
    ``min_fraction`` valid samples."""
    ok = np.isfinite(rate_lps)
    if ok.mean() < min_fraction:
        return math.nan
    return float(np.sum(rate_lps[ok]) * dt_s * rate_lps.size / ok.sum())


def _first_finite(values: np.ndarray) -> float:
    ok = np.isfinite(values)
    k = int(np.argmax(ok)) if ok.size else 0
    return float(values[k]) if ok.size and ok[k] else math.nan


def _vehicle_factor(kin, profile, params, fuel_model, b, sim_idx, pred_obs, config) -> float:
    """Σ predicted fuel on the observed engine signals / Σ predicted fuel of the profile replaying the same
    speed, over up to ``config.vehicle_check_minutes`` simulated minutes with pedal and RPM (NaN if none)."""
    usable = [
        idx
        for idx in sim_idx
        if np.isfinite(kin.gas_pedal_pct[idx]).all()
        and np.isfinite(kin.rpm[idx]).all()
        and np.isfinite(pred_obs[idx]).all()
    ]
    if not usable or config.vehicle_check_minutes < 1:
        return math.nan
    pick = np.unique(np.linspace(0, len(usable) - 1, min(config.vehicle_check_minutes, len(usable))).round())
    rows, throttle, rpm = [], [], []
    for i in pick.astype(int):
        idx = usable[i]
        rep = replay_observed(
            profile,
            kin.speed_mps[idx],
            kin.acc_mps2[idx],
            grade_rad=kin.grade_rad[idx],
            dt_control_s=config.dt_s,
            dt_s=config.vehicle_dt_s,
            params=params,
        )
        rows.append(idx)
        throttle.append(rep.throttle_pct)
        rpm.append(rep.rpm)
    idx = np.concatenate(rows)
    q = predict_fuel_rate_lps(  # one model call for all replayed minutes (its cost is mostly per call)
        fuel_model,
        kin.speed_mps[idx],
        np.nan_to_num(kin.acc_mps2[idx]),
        np.concatenate(throttle),
        np.concatenate(rpm),
        b,
        cylinders=int(profile.cylinders),
        fuel_density_g_per_l=float(profile.fuel_density_g_per_l),
        grade_rad=kin.grade_rad[idx],
    )
    num = float(np.sum(pred_obs[idx]))
    den = float(np.sum(q))
    return num / den if den > 0.0 else math.nan


def score_minutes(
    kin: TripKinematics,
    profile,
    fuel_model: FuelModel,
    *,
    random_effects=None,
    eco_library: EcoLibrary | None = None,
    calibrations=None,
    source: str = "driver",
    fuel_source: str = "obd_rate",
    config: ScoreConfig = DEFAULT_CONFIG,
) -> TripScore:
    """Simulate the eco-driver minute by minute and compare its fuel with the observed (package docstring).

    Parameters
    ----------
    kin : TripKinematics
        Preprocessed trip on a uniform grid of step ``config.dt_s``.
    profile : vehicle.VehicleProfile
        The car (simulated and observed).
    fuel_model : FuelModel
        Fuel model predicting FM [mg/injection].
    random_effects : array_like, optional
        The driver's random effects ordered as ``fuel_model.random_terms`` (only the intercept is used).
    eco_library : EcoLibrary, optional
        Eco parameters (``DEFAULT_ECO_LIBRARY`` when omitted).
    calibrations : sequence of AccCalibration or None, optional
        The driver's ACC calibration per minute (for library candidates).
    source : str
        Label of the driver in library candidates.
    fuel_source : str
        Where ``kin.fuel_rate_lps`` comes from (``obd_rate``, ``injection``, ``maf``, ``speed_density``);
        each minute with enough fuel samples carries it, the others ``none`` (``MinuteScore.fuel_source``).
    config : ScoreConfig
    """
    library = DEFAULT_ECO_LIBRARY if eco_library is None else eco_library
    n = len(kin.t_s)
    if n < 2:
        raise ValueError(f"kin must hold at least 2 samples, got {n}")
    dt = config.dt_s
    steps = np.diff(kin.t_s)
    inside = np.ones(n - 1, dtype=bool)
    inside[np.asarray(kin.segment_starts[1:], dtype=np.int64) - 1] = False  # the pauses between segments
    if np.max(np.abs(steps[inside] - dt), initial=0.0) > 1e-6 or np.any(steps[~inside] <= dt):
        raise ValueError(f"kin.t_s must be a uniform grid of step {dt} s within each recording segment")
    per_minute = round(config.minute_s / dt)
    slots = kin.minute_slices(per_minute)
    pauses = set(kin.segment_starts[1:])  # a slot ending here is cut short by a pause of the recording
    if calibrations is not None and len(calibrations) != len(slots):
        raise ValueError(
            f"calibrations must have one entry per minute ({len(slots)}), got {len(calibrations)}"
        )
    params = profile.kernel_params()
    limits = config.limits_array()
    b_eco = intercept_only(fuel_model, random_effects)
    cyl, rho = int(profile.cylinders), float(profile.fuel_density_g_per_l)
    cd_a = float(profile.cd) * float(profile.frontal_area_m2)
    sub_dt = config.vehicle_dt_s

    leader_ok = (
        np.isfinite(kin.gap_m) & np.isfinite(kin.v_leader_mps) & (kin.gap_m <= config.max_leader_gap_m)
    )
    x_leader = np.where(leader_ok, kin.x_m + kin.gap_m, np.nan)
    v_set = np.concatenate(
        [
            _cruise_speed(kin.speed_mps[seg], round(config.cruise_window_s / dt), config.cruise_cap_mps)
            for seg in kin.segment_slices()
        ]
    )

    eco_cols = {
        k: np.full(n, np.nan)
        for k in ("x_m", "speed_mps", "acc_mps2", "rpm", "throttle_pct", "gear", "gap_m", "fuel_rate_lps")
    }
    eco_grade = np.zeros(n)  # the grade the eco car drove on, at its own position
    # The road under each minute: its segment's grade over the observed car's position, so that the eco car
    # drives the hill where it is, not where the driver was at that second (flat roads: the step's zero).
    segments = kin.segment_slices()
    seg_of_start = (
        np.searchsorted(np.asarray(kin.segment_starts), [sl.start for sl in slots], side="right") - 1
    )
    hilly = [bool(np.any(kin.grade_rad[seg] != 0.0)) for seg in segments]
    idle_fuel_lps = float(
        predict_fuel_rate_lps(
            fuel_model,
            [0.0],
            [0.0],
            [0.0],
            [float(profile.idle_rpm)],
            b_eco,
            cylinders=cyl,
            fuel_density_g_per_l=rho,
        )[0]
    )

    # per-minute counts for the whole trip at once; a minute's mean speed is its nanmean (the same sum of the
    # NaN-zeroed samples over the count of finite ones)
    speed_ok = np.isfinite(kin.speed_mps)
    speed_zeroed = np.where(speed_ok, kin.speed_mps, 0.0)
    starts = np.array([sl.start for sl in slots], dtype=np.int64)
    n_finite = np.add.reduceat(speed_ok.astype(np.int64), starts)
    n_valid = np.add.reduceat((kin.valid & speed_ok).astype(np.int64), starts)
    n_fuel = np.add.reduceat(np.isfinite(kin.fuel_rate_lps).astype(np.int64), starts)
    plans: list[dict[str, Any]] = []
    sim_idx: list[np.ndarray] = []
    for m, sl in enumerate(slots):
        t0 = float(kin.t_s[sl.start])
        seg_n = sl.stop - sl.start
        cut = sl.stop in pauses and seg_n < per_minute
        t1 = float(kin.t_s[sl.stop - 1]) + dt if cut else t0 + config.minute_s
        plan: dict[str, Any] = {"index": m, "sl": sl, "t0": t0, "t1": t1, "reason": None, "entry": None}
        mean_v = float(np.sum(speed_zeroed[sl]) / n_finite[m]) if n_finite[m] else math.nan
        plan["mean_speed_kmh"] = mean_v * 3.6
        if int(n_valid[m]) < config.min_valid_fraction * per_minute:
            plan["reason"] = REASON_GAPS if seg_n >= config.min_valid_fraction * per_minute else REASON_FEW
            if cut and plan["reason"] == REASON_FEW:
                plan["reason"] = REASON_RECORDING_GAP
        elif not mean_v * 3.6 >= config.min_mean_speed_kmh:
            plan["reason"] = REASON_SLOW
        plans.append(plan)
        if plan["reason"] is not None:
            continue
        lead = leader_ok[sl]
        regime_mps = float(np.mean(kin.v_leader_mps[sl][lead])) if lead.any() else mean_v
        entry = library.select(max(regime_mps, 0.0) * 3.6)
        plan["entry"] = entry
        first = sl.start
        road = segments[seg_of_start[m]]
        v0 = max(_first_finite(kin.speed_mps[sl]), 0.0)
        run = simulate_closed_loop(
            profile,
            entry.beta_array(),
            x_leader[sl],
            kin.v_leader_mps[sl],
            kin.a_leader_mps2[sl],
            v_set[sl],
            x0_m=_start_position(float(kin.x_m[first]), float(x_leader[first]), v0, entry, config.eco_start),
            v0_mps=v0,
            a0_mps2=_zero_nan_scalar(_first_finite(kin.acc_mps2[sl])),
            grade_rad=kin.grade_rad[road] if hilly[seg_of_start[m]] else kin.grade_rad[sl],
            road_x_m=kin.x_m[road] if hilly[seg_of_start[m]] else None,
            limits_arr=limits,
            dt_control_s=dt,
            dt_s=sub_dt,
            params=params,
            rpm0_rpm=float(kin.rpm[first]),
            throttle0_pct=float(kin.gas_pedal_pct[first]),
        )
        eco_cols["x_m"][sl] = run.x_m
        eco_cols["speed_mps"][sl] = run.speed_mps
        eco_cols["acc_mps2"][sl] = run.acc_mps2
        eco_cols["rpm"][sl] = run.rpm
        eco_cols["throttle_pct"][sl] = run.throttle_pct
        eco_cols["gear"][sl] = run.gear
        eco_cols["gap_m"][sl] = run.gap_m
        eco_grade[sl] = run.grade_rad
        sim_idx.append(np.arange(sl.start, sl.stop))

    # The model's prediction of the observed driving, for the whole trip in one call; a simulated minute
    # without pedal or RPM gets them by replaying the observed speed through the vehicle model.
    obs_pedal = kin.gas_pedal_pct.copy()
    obs_rpm = kin.rpm.copy()
    replayed = 0
    for idx in sim_idx:
        gaps = ~(np.isfinite(obs_pedal[idx]) & np.isfinite(obs_rpm[idx]))
        if gaps.any():
            rep = replay_observed(
                profile,
                kin.speed_mps[idx],
                kin.acc_mps2[idx],
                grade_rad=kin.grade_rad[idx],
                dt_control_s=dt,
                dt_s=sub_dt,
                params=params,
            )
            obs_pedal[idx] = np.where(gaps, rep.throttle_pct, obs_pedal[idx])
            obs_rpm[idx] = np.where(gaps, rep.rpm, obs_rpm[idx])
            replayed += 1
    pred_obs = np.full(n, np.nan)
    have = np.isfinite(obs_pedal) & np.isfinite(obs_rpm) & np.isfinite(kin.speed_mps)
    if have.any():
        idx = np.flatnonzero(have)
        pred_obs[idx] = predict_fuel_rate_lps(
            fuel_model,
            kin.speed_mps[idx],
            np.nan_to_num(kin.acc_mps2[idx]),
            obs_pedal[idx],
            obs_rpm[idx],
            b_eco,
            cylinders=cyl,
            fuel_density_g_per_l=rho,
            grade_rad=kin.grade_rad[idx],
        )

    if sim_idx:
        idx = np.concatenate(sim_idx)
        eco_cols["fuel_rate_lps"][idx] = predict_fuel_rate_lps(
            fuel_model,
            eco_cols["speed_mps"][idx],
            eco_cols["acc_mps2"][idx],
            eco_cols["throttle_pct"][idx],
            eco_cols["rpm"][idx],
            b_eco,
            cylinders=cyl,
            fuel_density_g_per_l=rho,
            grade_rad=eco_grade[idx],  # the grade its simulation drove on, at its own position
        )

    factor = _vehicle_factor(kin, profile, params, fuel_model, b_eco, sim_idx, pred_obs, config)
    warnings: list[str] = []
    if math.isfinite(factor) and abs(factor - 1.0) > config.vehicle_tolerance:
        eco_cols["fuel_rate_lps"] *= factor
        warnings.append(
            f"vehicle profile {getattr(profile, 'name', '')!r} does not match this car: driving the observed "
            f"speed, the profile needs {1 / factor:.2f}x the predicted fuel of the observed engine signals; "
            f"eco litres scaled by {factor:.3f}"
        )
    else:
        factor = 1.0
    minutes: list[MinuteScore] = []
    candidates: list[EcoEntry] = []
    if replayed:
        warnings.append(
            f"{replayed} minute(s) without pedal/RPM: reconstructed by replaying the observed speed "
            "through the vehicle model (model_ratio only)"
        )
    counts = {"green": 0, "yellow": 0, "red": 0, "unscored": 0}
    tot_obs = tot_eco = 0.0
    for plan in plans:
        sl = plan["sl"]
        calib = None if calibrations is None else calibrations[plan["index"]]
        dist = (
            float(kin.x_m[sl.stop - 1] - kin.x_m[sl.start])
            + _zero_nan_scalar(float(kin.speed_mps[sl.stop - 1])) * dt
        )
        common = {
            "index": plan["index"],
            "t_start_s": plan["t0"],
            "t_end_s": plan["t1"],
            "calibration": calib,
            "distance_m": dist,
            "mean_speed_kmh": plan["mean_speed_kmh"],
            "fuel_source": fuel_source
            if n_fuel[plan["index"]] >= config.min_valid_fraction * (sl.stop - sl.start)
            else "none",
        }
        if plan["reason"] is not None:
            counts["unscored"] += 1
            minutes.append(
                MinuteScore(
                    observed_l=math.nan,
                    eco_l=math.nan,
                    predicted_observed_l=math.nan,
                    ratio=math.nan,
                    model_ratio=math.nan,
                    leaf="unscored",
                    reason=plan["reason"],
                    explanation=(),
                    eco_entry=None,
                    candidate=None,
                    **common,
                )
            )
            continue
        eco_dist = (
            float(eco_cols["x_m"][sl.stop - 1] - eco_cols["x_m"][sl.start])
            + float(eco_cols["speed_mps"][sl.stop - 1]) * dt
        )
        eco_q = eco_cols["fuel_rate_lps"][sl]
        eco_l = float(np.sum(eco_q) * dt)
        scale = dist / eco_dist if eco_dist > 1.0 and dist > 1.0 else 1.0
        eco_l *= scale
        observed_l = _litres(kin.fuel_rate_lps[sl], dt, config.min_valid_fraction)
        pred_l = _litres(pred_obs[sl], dt, config.min_valid_fraction)
        ratio = observed_l / eco_l if math.isfinite(observed_l) and eco_l > 0 else math.nan
        model_ratio = pred_l / eco_l if math.isfinite(pred_l) and eco_l > 0 else math.nan
        gaps = eco_cols["gap_m"][sl]
        min_gap = float(np.nanmin(gaps)) if np.isfinite(gaps).any() else math.nan
        if math.isfinite(min_gap) and min_gap <= 0.0:
            warnings.append(f"minute {plan['index']}: simulated gap reached {min_gap:.2f} m")
        if math.isfinite(ratio):
            leaf, reason = leaf_for(ratio, config), None
            counts[leaf] += 1
            tot_obs += observed_l
            tot_eco += eco_l
        else:
            leaf, reason = "unscored", REASON_NO_FUEL
            counts["unscored"] += 1
        excess = (observed_l if math.isfinite(observed_l) else pred_l) - eco_l
        explanation = (
            explain_minute(
                dt,
                kin.speed_mps[sl],
                kin.acc_mps2[sl],
                np.where(leader_ok[sl], kin.gap_m[sl], np.nan),
                eco_cols["speed_mps"][sl],
                eco_cols["acc_mps2"][sl],
                gaps,
                excess,
                eco_l=eco_l,
                mass_kg=float(profile.mass_kg),
                cd_a_m2=cd_a,
                cr=float(profile.cr),
                idle_fuel_lps=idle_fuel_lps,
                idle_speed_mps=config.idle_speed_mps,
                short_gap_share=config.short_gap_share,
                leader_speed_mps=np.where(leader_ok[sl], kin.v_leader_mps[sl], np.nan),
                distance_scale=scale,
            )
            if math.isfinite(excess)
            else ()
        )
        candidate = None
        if (
            leaf != "unscored"
            and ratio < config.candidate_below
            and calib is not None
            and getattr(calib, "refused", None) is None
            and getattr(calib, "converged", False)
            and getattr(calib, "flag", None) is None  # a flagged (untrusted) window makes no candidate
            and calib.time_gap_s > 0
        ):
            candidate = EcoEntry(
                beta=tuple(np.asarray(calib.beta, dtype=float)),
                band=plan["entry"].band,
                time_gap_s=float(calib.time_gap_s),
                standstill_gap_m=max(float(calib.standstill_gap_m), 0.0),
                source=source,
                ratio=ratio,
                n_minutes=1,
            )
            candidates.append(candidate)
        minutes.append(
            MinuteScore(
                observed_l=observed_l,
                eco_l=eco_l,
                predicted_observed_l=pred_l,
                ratio=ratio,
                model_ratio=model_ratio,
                leaf=leaf,
                reason=reason,
                explanation=explanation,
                eco_entry=plan["entry"],
                candidate=candidate,
                eco_distance_m=eco_dist,
                min_eco_gap_m=min_gap,
                **common,
            )
        )
    segs = kin.segment_slices()
    dist_km = sum(
        float(np.nanmax(kin.x_m[seg]) - np.nanmin(kin.x_m[seg])) / 1000.0
        for seg in segs
        if np.isfinite(kin.x_m[seg]).any()
    )
    totals: dict[str, float] = {
        "observed_l": tot_obs,
        "eco_l": tot_eco,
        "distance_km": dist_km,
        "segments": len(segs),
        **counts,
    }
    eco = EcoTrajectory(t_s=np.asarray(kin.t_s, dtype=float).copy(), **eco_cols)
    return TripScore(
        minutes=tuple(minutes),
        totals=totals,
        warnings=tuple(warnings),
        eco=eco,
        candidates=tuple(candidates),
        random_effects=None if random_effects is None else np.asarray(random_effects, dtype=float),
        calibrations=tuple(calibrations or ()),
        vehicle_factor=factor,
    )
