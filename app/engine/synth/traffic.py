"""Synthetic car-following traces with known truth (DESIGN.md "synth.py"; thesis §4.1 closed loop).

Leader: a speed profile per road type, tracked by a jerk-limited first-order speed controller

    a_L = clip((v_target − v_L)/τ, −b_road, a_road),  |Δa_L| ≤ j_road·Δt,  v_L ≥ 0

with piecewise-constant targets drawn from the road's regime (seeded ``rng``):

- ``highway``: 90–130 km/h cruise targets held 20–60 s, 10 % chance per segment of a slowdown to
  50–80 km/h (a_road = 1.0, b_road = 1.5 m/s², τ = 6 s);
- ``rural``: 50–90 km/h, 20 % slowdowns to 30–50 km/h for bends and villages (1.2 / 2.0 m/s², τ = 5 s);
- ``urban``: stop-to-stop cycles: accelerate to 30–50 km/h, cruise 10–40 s, stop for 5–30 s
  (1.5 / 2.0 m/s², τ = 3 s);
- ``congested``: stop-and-go waves of a busy motorway, targets alternating between 50–80 and 10–30 km/h
  every 8–20 s (2.0 / 3.0 m/s², jerk 3 m/s³, τ = 2 s).

Follower: the ONE closed loop of :func:`app.engine.eco_driver.simulate_closed_loop` (linear ACC with
KNOWN β → sampler/profiler/tutor → vehicle model at 1 ms), started at equilibrium s = s0 + T·v behind the
leader. Fuel metering FM [mg/injection] = fuel_model.predict(design frame of the follower, b) clipped at 0,
times a multiplicative sensor noise; fuel rate by eq. 34.

OBD/radar/IMU signals at 10 Hz (canonical names, DESIGN.md "Canonical trace"), with noise and quantisation:
speed integer km/h (OBD PID 0x0D) after N(0, 0.3 km/h) noise, RPM integer after N(0, 10 rpm), pedal in steps
of 100/255 % after N(0, 0.5 %), IMU acceleration N(0, 0.05 m/s²), radar gap N(0, 0.15 m) rounded to 0.1 m,
radar relative speed N(0, 0.1 m/s), FM × (1 + N(0, 0.02)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from app.engine import car_following, fuel_models, signals, vehicle
from app.engine.eco_driver import predict_fuel_rate_lps, simulate_closed_loop
from app.engine.eco_library import DEFAULT_ECO_BETA, ECO_LIMITS

__all__ = ["ROADS", "TripTruth", "leader_profile", "make_trip", "write_canonical_csv"]

# (a_max [m/s²], b_max [m/s²], jerk [m/s³], tau [s])
_ROAD_DYNAMICS = {
    "highway": (1.0, 1.5, 1.0, 6.0),
    "rural": (1.2, 2.0, 1.2, 5.0),
    "urban": (1.5, 2.0, 1.5, 3.0),
    "congested": (2.0, 3.0, 3.0, 2.0),
}
ROADS = tuple(_ROAD_DYNAMICS)


def _targets(road: str, duration_s: float, rng: np.random.Generator) -> list[tuple[float, float]]:
    """Piecewise-constant (target speed [m/s], hold [s]) segments covering ``duration_s``."""
    segs: list[tuple[float, float]] = []
    total = 0.0
    while total < duration_s:
        if road == "highway":
            if rng.random() < 0.10:
                v, hold = rng.uniform(50, 80), rng.uniform(15, 30)
            else:
                v, hold = rng.uniform(90, 130), rng.uniform(20, 60)
            segs.append((v / 3.6, hold))
        elif road == "rural":
            if rng.random() < 0.20:
                v, hold = rng.uniform(30, 50), rng.uniform(10, 25)
            else:
                v, hold = rng.uniform(50, 90), rng.uniform(20, 50)
            segs.append((v / 3.6, hold))
        elif road == "congested":
            v = rng.uniform(50, 80) if len(segs) % 2 == 0 else rng.uniform(10, 30)
            hold = rng.uniform(8, 20)
            segs.append((v / 3.6, hold))
        else:
            v, hold, stop = rng.uniform(30, 50), rng.uniform(10, 40), rng.uniform(5, 30)
            segs.append((v / 3.6, hold + 8.0))  # + the time to get there
            segs.append((0.0, stop + 8.0))
            hold += stop + 16.0
        total += hold
    return segs


def leader_profile(
    road: str, duration_s: float, *, rng: np.random.Generator, dt_s: float = 0.1, v0_mps: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seeded leader speed profile of a road type (module docstring).

    Parameters
    ----------
    road : str
        ``highway``, ``rural`` or ``urban``.
    duration_s : float
        Length [s].
    rng : numpy.random.Generator
        Random source.
    dt_s : float
        Sample step [s].
    v0_mps : float, optional
        Initial speed [m/s] (default: the first target).

    Returns
    -------
    (t_s [s], speed_mps [m/s], acc_mps2 [m/s²]) arrays.
    """
    if road not in _ROAD_DYNAMICS:
        raise ValueError(f"road must be one of {ROADS}, got {road!r}")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be > 0, got {duration_s!r}")
    a_max, b_max, jerk, tau = _ROAD_DYNAMICS[road]
    n = round(duration_s / dt_s)
    segs = _targets(road, duration_s + 60.0, rng)
    target = np.empty(n)
    k = 0
    for v, hold in segs:
        m = round(hold / dt_s)
        target[k : k + m] = v
        k += m
        if k >= n:
            break
    v = np.empty(n)
    a = np.empty(n)
    v[0] = segs[0][0] if v0_mps is None else float(v0_mps)
    a_prev = 0.0
    dj = jerk * dt_s
    for i in range(n):
        a_i = min(max((target[i] - v[i]) / tau, -b_max), a_max)
        a_i = min(max(a_i, a_prev - dj), a_prev + dj)
        if v[i] <= 0.0 and a_i < 0.0:
            a_i = 0.0
        a[i] = a_i
        a_prev = a_i
        if i + 1 < n:
            v[i + 1] = max(v[i] + a_i * dt_s, 0.0)
    return np.arange(n) * dt_s, v, a


@dataclass(frozen=True)
class TripTruth:
    """What generated a synthetic trip.

    Attributes
    ----------
    road, profile : str
        Road type and vehicle profile name.
    beta : numpy.ndarray
        (4,) the follower's ACC β [m, s, s, -].
    time_gap_s, standstill_gap_m : float
        Implied equilibrium [s], [m].
    random_effects : numpy.ndarray or None
        Driver random effects used for the fuel (ordered as the model's random_terms).
    t_s, leader_speed_mps, leader_x_m : numpy.ndarray
        Time [s], leader speed [m/s] and position [m].
    speed_mps, acc_mps2, x_m, gap_m, rpm, throttle_pct, gear, fm_mg, fuel_rate_lps : numpy.ndarray
        The follower's true signals.
    fuel_l : float
        True fuel used [l] (Σ fuel_rate·Δt).
    min_gap_m : float
        Smallest true gap [m].
    """

    road: str
    profile: str
    beta: np.ndarray
    time_gap_s: float
    standstill_gap_m: float
    random_effects: np.ndarray | None
    t_s: np.ndarray
    leader_speed_mps: np.ndarray
    leader_x_m: np.ndarray
    speed_mps: np.ndarray
    acc_mps2: np.ndarray
    x_m: np.ndarray
    gap_m: np.ndarray
    rpm: np.ndarray
    throttle_pct: np.ndarray
    gear: np.ndarray
    fm_mg: np.ndarray
    fuel_rate_lps: np.ndarray
    fuel_l: float
    min_gap_m: float


def make_trip(
    road: str = "highway",
    duration_s: float = 600.0,
    beta=None,
    profile: str = "diesel_mpv",
    fuel_model=None,
    rng: np.random.Generator | None = None,
    *,
    limits=ECO_LIMITS,
    random_effects=None,
    noise: bool = True,
    dt_s: float = 0.1,
    leader=None,
) -> tuple[pd.DataFrame, TripTruth]:
    """A synthetic car-following trip: leader profile → known ACC follower on the vehicle model → sensors.

    Parameters
    ----------
    road : str
        ``highway``, ``rural`` or ``urban``.
    duration_s : float
        Length [s].
    beta : array_like, optional
        (4,) follower ACC β [m, s, s, -] at Δt = ``dt_s`` (default ``DEFAULT_ECO_BETA``).
    profile : str or vehicle.VehicleProfile
        Vehicle profile name (``vehicle.load_profile``) or a profile.
    fuel_model : FuelModel, optional
        Fuel model for FM (default ``fuel_models.thesis_default_model()``), or of the fuel rate itself
        (``response = "fc_lps"``, e.g. ``calibration.CalibratedFuelModel``: FM by the inverse of eq. 34).
    rng : numpy.random.Generator, optional
        Random source (default ``np.random.default_rng(0)``).
    limits : car_following.AccLimits
        The follower's profiler/tutor limits (default the eco limits, so an "eco" follower is exactly eco).
    random_effects : array_like, optional
        The driver's true random effects in the fuel model (ordered as the model's random_terms), all of
        them applied to the follower's FM (the eco-driver keeps only the intercept).
    noise : bool
        Add sensor noise and quantisation (False: exact signals).
    dt_s : float
        Sample step [s].
    leader : tuple of arrays, optional
        (speed_mps, acc_mps2) of a given leader instead of a generated one.

    Returns
    -------
    (trace_df, TripTruth)
        ``trace_df`` indexed by ``t_s`` with ``speed_mps``, ``acc_mps2``, ``rpm``, ``gas_pedal_pct``,
        ``fuel_mg_per_injection``, ``fuel_rate_lps``, ``leader_gap_m``, ``leader_rel_speed_mps``.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    prof = profile if isinstance(profile, vehicle.VehicleProfile) else vehicle.load_profile(profile)
    model = fuel_models.thesis_default_model() if fuel_model is None else fuel_model
    b = np.asarray(DEFAULT_ECO_BETA if beta is None else beta, dtype=float)
    time_gap_s, standstill_gap_m = car_following.implied_equilibrium(b)
    if leader is None:
        _, v_l, a_l = leader_profile(road, duration_s, rng=rng, dt_s=dt_s)
    else:
        v_l, a_l = (np.asarray(x, dtype=float) for x in leader)
    n = len(v_l)
    t = np.arange(n) * dt_s
    gap0 = standstill_gap_m + time_gap_s * v_l[0] if math.isfinite(time_gap_s) else 30.0
    x_l = gap0 + np.concatenate([[0.0], np.cumsum(0.5 * (v_l[1:] + v_l[:-1]) * dt_s)])
    run = simulate_closed_loop(
        prof,
        b,
        x_l,
        v_l,
        a_l,
        v_l,
        x0_m=0.0,
        v0_mps=float(v_l[0]),
        a0_mps2=0.0,
        limits_arr=limits.as_array(),
        dt_control_s=dt_s,
    )
    terms = tuple(getattr(model, "random_terms", ()))
    b_fuel = None if random_effects is None or not terms else np.asarray(random_effects, dtype=float)
    cyl, rho = int(prof.cylinders), float(prof.fuel_density_g_per_l)
    frame = signals.design_frame(run.speed_mps, run.acc_mps2, run.throttle_pct, run.rpm)
    q_true = predict_fuel_rate_lps(
        model,
        run.speed_mps,
        run.acc_mps2,
        run.throttle_pct,
        run.rpm,
        b_fuel,
        cylinders=cyl,
        fuel_density_g_per_l=rho,
    )
    if getattr(model, "response", "FM") == "fc_lps":  # a fuel-rate model: FM by the inverse of eq. 34
        fm = np.asarray(signals.fm_from_fuel_rate_lps(q_true, run.rpm, cyl, rho), dtype=float)
    else:
        fm = np.maximum(np.asarray(model.predict(frame, b_fuel), dtype=float), 0.0)
    gap = x_l - run.x_m
    if noise:
        speed_kmh = np.maximum(np.round(run.speed_mps * 3.6 + rng.normal(0, 0.3, n)), 0.0)
        speed = speed_kmh / 3.6
        rpm = np.round(run.rpm + rng.normal(0, 10.0, n))
        pedal = np.clip(np.round((run.throttle_pct + rng.normal(0, 0.5, n)) * 2.55) / 2.55, 0.0, 100.0)
        acc = run.acc_mps2 + rng.normal(0, 0.05, n)
        gap_obs = np.round((gap + rng.normal(0, 0.15, n)) * 10.0) / 10.0
        rel = (v_l - run.speed_mps) + rng.normal(0, 0.1, n)
        fm_obs = np.maximum(fm * (1.0 + rng.normal(0, 0.02, n)), 0.0)
    else:
        speed, rpm, pedal, acc = run.speed_mps, run.rpm, run.throttle_pct, run.acc_mps2
        gap_obs, rel, fm_obs = gap, v_l - run.speed_mps, fm
    q_obs = np.asarray(signals.fuel_rate_lps_from_fm(fm_obs, run.rpm, cyl, rho), dtype=float)
    trace = pd.DataFrame(
        {
            "speed_mps": speed,
            "acc_mps2": acc,
            "rpm": rpm,
            "gas_pedal_pct": pedal,
            "fuel_mg_per_injection": fm_obs,
            "fuel_rate_lps": q_obs,
            "leader_gap_m": gap_obs,
            "leader_rel_speed_mps": rel,
        },
        index=pd.Index(t, name="t_s"),
    )
    truth = TripTruth(
        road=road,
        profile=prof.name,
        beta=b,
        time_gap_s=time_gap_s,
        standstill_gap_m=standstill_gap_m,
        random_effects=None if random_effects is None else np.asarray(random_effects, dtype=float),
        t_s=t,
        leader_speed_mps=v_l,
        leader_x_m=x_l,
        speed_mps=run.speed_mps,
        acc_mps2=run.acc_mps2,
        x_m=run.x_m,
        gap_m=gap,
        rpm=run.rpm,
        throttle_pct=run.throttle_pct,
        gear=run.gear,
        fm_mg=fm,
        fuel_rate_lps=q_true,
        fuel_l=float(np.sum(q_true) * dt_s),
        min_gap_m=float(np.min(gap)),
    )
    return trace, truth


def write_canonical_csv(trace_df: pd.DataFrame, path: str | Path) -> Path:
    """Write a trace as canonical CSV (header ``t_s`` and the canonical unit-suffixed names).

    Parameters
    ----------
    trace_df : pandas.DataFrame
        Canonical trace indexed by ``t_s`` [s].
    path : str or Path
        Destination file.
    """
    path = Path(path)
    trace_df.to_csv(path, index_label="t_s", float_format="%.6g")
    return path
