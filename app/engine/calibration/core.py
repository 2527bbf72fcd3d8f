"""A vehicle's calibration: additive statistics of its trips and what is recomputed from their totals.

``trip_statistics(trace, power, profile)`` → ``VehicleStats`` of one trip (the fuel-model cross-products per
driver, the gear, idle and coasting histograms/cross-products); ``a + b`` adds two trips. ``calibrate``
recomputes a ``VehicleCalibration`` from the totals: the fuel model (``calibration.fuel``), the longitudinal
parameters (``calibration.dynamics``) and the calibrated ``VehicleProfile`` (the nearest profile with the
fitted parameters: gears, idle, mass and road load, ``dynamics.road_load``; the fuel model is re-expressed
on that car's forces, ``fuel.rescaled``, so the eco-driver's car and the fuel model's power are one car).
``VehicleCalibration.add_trip`` is the same for one more trip. Status ``calibrated`` once the statistics
hold ``CALIBRATED_MINUTES`` minutes of usable fuel data, else ``provisional``.

``replay_error`` is the honesty check: the calibrated car driven along an observed speed
(``eco_driver.replay_observed``) and its fuel predicted by the calibrated model, against the observed fuel,
per trip and per minute. ``block_cross_validation`` runs it on time blocks of one trip, each predicted by a
calibration fitted without it (for a trip that calibrates itself).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from itertools import pairwise

import numpy as np
import pandas as pd

from app.engine import lmm, vehicle
from app.engine.calibration import dynamics as dyn
from app.engine.calibration.features import PEDAL_SIGNAL, PowerParams, features_10hz
from app.engine.calibration.fuel import (
    MASS_FACTOR_RANGE,
    STAT_COLUMNS,
    CalibratedFuelModel,
    choose,
    driver_model,
    fit_candidates,
    mass_factor_at_bound,
    rescaled,
)

__all__ = [
    "CALIBRATED_MINUTES",
    "VehicleCalibration",
    "VehicleStats",
    "block_cross_validation",
    "calibrate",
    "calibrate_vehicle",
    "replay_error",
    "trip_statistics",
]

CALIBRATED_MINUTES = 60.0
"""Usable fuel minutes (1 s rows with speed, acceleration, fuel and every logged signal) for ``calibrated``."""
ENGINE_RUNNING_MIN_RPM = 300.0
"""Below this engine speed [1/min] a logged engine is off (end of a trip, stop-start): the simulated car's
engine never stops, so these samples are neither fitted nor compared (the replay predicts 0 there)."""
_PETROL_SOURCES = frozenset({"maf", "speed_density"})
_SIGNAL_MIN_SHARE = 0.5


def with_pedal(trace_df: pd.DataFrame) -> pd.DataFrame:
    """The trace with ``gas_pedal_pct`` from ``throttle_pct`` when it has no pedal (nomenclature: the
    throttle is the pedal's fallback)."""
    has = "gas_pedal_pct" in trace_df.columns and trace_df["gas_pedal_pct"].notna().any()
    if has or "throttle_pct" not in trace_df.columns:
        return trace_df
    out = trace_df.copy()
    out["gas_pedal_pct"] = out["throttle_pct"]
    return out


@dataclass(frozen=True)
class VehicleStats:
    """Additive statistics of a vehicle's trips (``a + b``; JSON with ``to_dict``/``from_dict``).

    fuel: {driver: lmm.GroupStats over ``fuel.STAT_COLUMNS``}; signals: what every trip logged (``speed``,
    ``rpm``, ``pedal``, and ``grade`` for a road grade logged or derived from altitude); gear_counts,
    idle_rpm_counts, idle_fuel_counts: histogram counts over ``dynamics.GEAR_EDGES`` (ln rpm per m/s),
    ``IDLE_RPM_EDGES`` [rpm], ``IDLE_FUEL_EDGES`` [ml/s]; coast_cross (3, 3) Σ[1, v², −a]ᵀ[1, v², −a] and coast_n
    of coasting samples; n_trips; fuel_sources.
    """

    fuel: Mapping[str, lmm.GroupStats]
    signals: frozenset[str]
    gear_counts: np.ndarray
    idle_rpm_counts: np.ndarray
    idle_fuel_counts: np.ndarray
    coast_cross: np.ndarray
    coast_n: int
    n_trips: int = 1
    fuel_sources: tuple[str, ...] = ()

    def __add__(self, other: VehicleStats) -> VehicleStats:
        if not isinstance(other, VehicleStats):
            return NotImplemented
        fuel = dict(self.fuel)
        for d, s in other.fuel.items():
            fuel[d] = fuel[d] + s if d in fuel else s
        return VehicleStats(
            fuel=fuel,
            signals=self.signals & other.signals,
            gear_counts=self.gear_counts + other.gear_counts,
            idle_rpm_counts=self.idle_rpm_counts + other.idle_rpm_counts,
            idle_fuel_counts=self.idle_fuel_counts + other.idle_fuel_counts,
            coast_cross=self.coast_cross + other.coast_cross,
            coast_n=self.coast_n + other.coast_n,
            n_trips=self.n_trips + other.n_trips,
            fuel_sources=tuple(sorted(set(self.fuel_sources) | set(other.fuel_sources))),
        )

    @property
    def n_rows(self) -> int:
        return int(sum(s.n for s in self.fuel.values()))

    @property
    def minutes(self) -> float:
        """Usable fuel minutes (one row per second)."""
        return self.n_rows / 60.0

    def to_dict(self) -> dict:
        return {
            "fuel": {d: s.to_dict() for d, s in sorted(self.fuel.items())},
            "signals": sorted(self.signals),
            "gear_counts": _sparse(self.gear_counts),
            "idle_rpm_counts": _sparse(self.idle_rpm_counts),
            "idle_fuel_counts": _sparse(self.idle_fuel_counts),
            "coast_cross": np.asarray(self.coast_cross).tolist(),
            "coast_n": int(self.coast_n),
            "n_trips": int(self.n_trips),
            "fuel_sources": list(self.fuel_sources),
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> VehicleStats:
        return cls(
            fuel={k: lmm.GroupStats.from_dict(v) for k, v in d["fuel"].items()},
            signals=frozenset(d["signals"]),
            gear_counts=_dense(d["gear_counts"], dyn.GEAR_EDGES.size - 1),
            idle_rpm_counts=_dense(d["idle_rpm_counts"], dyn.IDLE_RPM_EDGES.size - 1),
            idle_fuel_counts=_dense(d["idle_fuel_counts"], dyn.IDLE_FUEL_EDGES.size - 1),
            coast_cross=np.asarray(d["coast_cross"], dtype=float),
            coast_n=int(d["coast_n"]),
            n_trips=int(d.get("n_trips", 1)),
            fuel_sources=tuple(d.get("fuel_sources", ())),
        )


def _sparse(counts: np.ndarray) -> dict:
    nz = np.flatnonzero(counts)
    return {"index": nz.tolist(), "count": np.asarray(counts)[nz].tolist()}


def _dense(d: Mapping, size: int) -> np.ndarray:
    out = np.zeros(size)
    out[np.asarray(d["index"], dtype=int)] = np.asarray(d["count"], dtype=float)
    return out


def _present(x: np.ndarray, valid: np.ndarray) -> bool:
    return bool(valid.any() and np.isfinite(x[valid]).mean() >= _SIGNAL_MIN_SHARE)


def trip_statistics(
    trace_df: pd.DataFrame,
    power: PowerParams,
    profile,
    *,
    driver: str = "driver",
    segments=None,
    fuel_source: str | None = None,
    rows_out: list | None = None,
) -> VehicleStats:
    """The additive statistics of one trip (module docstring; ``dynamics`` for the histograms).

    Parameters
    ----------
    trace_df : pandas.DataFrame
        Canonical trace indexed by ``t_s`` [s] with ``speed_mps`` and a fuel signal.
    power : PowerParams
        The calibration's reference constants (fixed for all its trips).
    profile : vehicle.VehicleProfile
        The reference profile (idle speed for the sample filters).
    driver : str
        Driver label (the fuel statistics are kept per driver).
    segments : array_like, optional
        ``(t_start_s, t_end_s)`` recording segments (``pipeline.preprocess``).
    fuel_source : str, optional
        Where the trace's fuel comes from (``TraceMeta.fuel_source``).
    rows_out : list, optional
        When given, the trip's 1 s rows (n, len(``fuel.STAT_COLUMNS``)) are appended to it (peers, checks).
    """
    from app.engine.pipeline import preprocess

    kin, _ = preprocess(with_pedal(trace_df), profile, segments=segments)
    v = np.asarray(kin.speed_mps, dtype=float)
    a = np.nan_to_num(np.asarray(kin.acc_mps2, dtype=float))
    q_mlps = np.asarray(kin.fuel_rate_lps, dtype=float) * 1000.0
    rpm = np.asarray(kin.rpm, dtype=float)
    pedal = np.asarray(kin.gas_pedal_pct, dtype=float)
    valid = np.asarray(kin.valid, dtype=bool) & np.isfinite(v)
    if not _present(q_mlps, valid):
        raise ValueError("trace_df has no usable fuel signal (fuel_rate_lps or fuel_mg_per_injection + rpm)")
    signals = {"speed"}
    if _present(rpm, valid):
        signals.add("rpm")
    if _present(pedal, valid):
        signals.add(PEDAL_SIGNAL)
    if np.any(kin.grade_rad[valid] != 0.0):  # a road grade logged or derived (flat: 0 where unknown)
        signals.add("grade")
    f = features_10hz(
        power,
        v,
        a,
        pedal if PEDAL_SIGNAL in signals else None,
        rpm if "rpm" in signals else None,
        kin.grade_rad,
    )
    need = valid & np.isfinite(q_mlps)
    if "rpm" in signals:
        need &= np.isfinite(rpm) & (rpm >= ENGINE_RUNNING_MIN_RPM)
    if PEDAL_SIGNAL in signals:
        need &= np.isfinite(pedal)
    u = np.column_stack(
        [np.ones(v.size)] + [np.nan_to_num(f[c]) for c in STAT_COLUMNS[1:-1]] + [np.nan_to_num(q_mlps)]
    )
    # one row per second: the mean of 10 grid samples inside a segment, all of them usable
    per = 10
    block = np.empty(v.size, dtype=np.int64)
    nb = 0
    for sl in kin.segment_slices():
        m = sl.stop - sl.start
        block[sl] = nb + np.arange(m) // per
        nb += -(-m // per)
    full = np.bincount(block, weights=need.astype(float), minlength=nb) == per
    rows = full[block]
    sums = np.zeros((nb, u.shape[1]))
    np.add.at(sums, block[rows], u[rows])
    ub = sums[full] / per
    if rows_out is not None:
        rows_out.append(ub)
    cp = ub.T @ ub
    fuel = {str(driver): lmm.GroupStats(STAT_COLUMNS, cp, int(ub.shape[0]))}

    idle_ref = float(profile.idle_rpm)
    gear = np.zeros(dyn.GEAR_EDGES.size - 1)
    if "rpm" in signals:
        with np.errstate(divide="ignore", invalid="ignore"):
            lr = np.log(rpm / v)
            fwd = np.concatenate([lr[per:], np.full(per, np.nan)])
            back = np.concatenate([np.full(per, np.nan), lr[:-per]])
            steady = (np.abs(fwd - lr) < 0.02) & (np.abs(lr - back) < 0.02)
        ok = valid & (v > 3.0) & (rpm > 1.05 * idle_ref) & (np.abs(a) < 1.5) & steady & np.isfinite(lr)
        gear = np.histogram(lr[ok], dyn.GEAR_EDGES)[0].astype(float)
    stopped = valid & (v < 0.2) & np.isfinite(rpm) & (rpm >= ENGINE_RUNNING_MIN_RPM)
    idle_rpm = np.histogram(rpm[stopped], dyn.IDLE_RPM_EDGES)[0].astype(float)
    at_idle = stopped & (rpm < 1.3 * idle_ref) & np.isfinite(q_mlps)
    idle_fuel = np.histogram(q_mlps[at_idle], dyn.IDLE_FUEL_EDGES)[0].astype(float)
    coast = valid & (v > 8.0) & (a < 0.0) & (a > -1.5) & np.isfinite(rpm) & (rpm < 1.2 * idle_ref)
    xc = np.column_stack([np.ones(int(coast.sum())), v[coast] ** 2, -a[coast]])
    return VehicleStats(
        fuel=fuel,
        signals=frozenset(signals),
        gear_counts=gear,
        idle_rpm_counts=idle_rpm,
        idle_fuel_counts=idle_fuel,
        coast_cross=xc.T @ xc,
        coast_n=int(coast.sum()),
        n_trips=1,
        fuel_sources=() if fuel_source is None else (str(fuel_source),),
    )


def _param(value, source: str, unit: str, note: str | None = None) -> dict:
    out = {"value": value, "source": source, "unit": unit}
    if note:
        out["note"] = note
    return out


def _idle_fuel_mlps(stats: VehicleStats) -> float | None:
    """Idle fuel rate [ml/s]: median of the standstill histogram, None with fewer than 50 samples."""
    idle = dyn.hist_median(stats.idle_fuel_counts, dyn.IDLE_FUEL_EDGES)
    return idle if math.isfinite(idle) and stats.idle_fuel_counts.sum() >= 50 else None


def _dynamics(stats: VehicleStats, base, power: PowerParams, mass_kg: float | None, chosen, fits):
    """The fitted longitudinal parameters (each with its source), the calibrated profile's JSON mapping, the
    warnings and the factor of the fuel model's forces (``dynamics.road_load``)."""
    data = base.to_dict()
    out: dict[str, dict] = {}
    warnings: list[str] = []
    r, i0 = float(base.wheel_radius_m), float(base.final_drive)
    idle = dyn.hist_mode(stats.idle_rpm_counts, dyn.IDLE_RPM_EDGES)
    if (
        math.isfinite(idle)
        and stats.idle_rpm_counts.sum() >= 50
        and data["map_rpm"][0] <= idle < base.launch_rpm
    ):
        data["idle_rpm"] = idle
        out["idle_rpm"] = _param(idle, "fitted", "rpm", "mode of rpm at standstill")
    else:
        out["idle_rpm"] = _param(base.idle_rpm, "profile default", "rpm", "too few standstill samples")
    idle_fuel = _idle_fuel_mlps(stats)
    if idle_fuel is not None:
        out["idle_fuel_mlps"] = _param(idle_fuel, "fitted", "ml/s", "median fuel at standstill, idle rpm")
    else:
        out["idle_fuel_mlps"] = _param(None, "not identified", "ml/s", "too few standstill samples")
    centres = dyn.gear_clusters(stats.gear_counts)
    overall = centres * 2.0 * math.pi * r / 60.0
    if centres.size >= 2:
        # the clusters replace the profile's gears in their range; lower gears the logs never show stay
        kept = [g for g in base.gear_ratios if g * i0 > overall[0] * (1.0 + dyn.MIN_SEPARATION)]
        ratios = (kept + [float(x) / i0 for x in overall])[:8]
        step = min(b / a for a, b in pairwise(ratios))
        data["gear_ratios"] = ratios
        eff = list(base.gear_efficiency)
        data["gear_efficiency"] = [eff[min(k, len(eff) - 1)] for k in range(len(ratios))]
        data["downshift_rpm"] = [
            min(dn, 0.95 * up * step) for dn, up in zip(base.downshift_rpm, base.upshift_rpm, strict=True)
        ]
        data["downshift_rpm"] = [max(x, data["idle_rpm"]) for x in data["downshift_rpm"]]
        out["overall_ratios"] = _param(
            [float(x) for x in overall],
            "fitted",
            "-",
            "i_g·i_0 per gear from N/v clusters (wheel radius of the profile)",
        )
        out["gear_ratios"] = _param(
            ratios,
            "fitted",
            "-",
            f"with the profile's final drive {i0}; {len(kept)} lower gear(s) never seen kept from the profile",
        )
    else:
        out["overall_ratios"] = _param(
            [g * i0 for g in base.gear_ratios],
            "profile default",
            "-",
            f"{centres.size} N/v cluster(s) found (needs 2; no RPM or too few steady samples)",
        )
        out["gear_ratios"] = _param(list(base.gear_ratios), "profile default", "-")
    road = dyn.road_load(base, power, dyn.coast_fit(stats.coast_cross, stats.coast_n), chosen, fits, mass_kg)
    warnings += road.warnings
    data["mass_kg"] = road.mass_kg
    data["cd"] = road.cd_a_m2 / float(base.frontal_area_m2)
    data["cr"] = road.cr
    out.update(road.params)
    data["name"] = f"{base.name}-calibrated"
    data["description"] = f"calibrated from the vehicle's logs, starting from {base.name}"
    return out, data, warnings, road.fuel_scale


@dataclass(frozen=True)
class VehicleCalibration:
    """A vehicle calibrated from its own trips (frozen; ``to_dict``/``from_dict`` JSON-safe).

    version: ``"<n_trips>-<hash of the statistics>"``; status ``calibrated``/``provisional``; fuel_type and
    its source; base_profile: the nearest shipped profile; power: the regressors' reference constants;
    stats: the additive totals; fuel_model: the chosen ``CalibratedFuelModel``; driver_effects: each
    driver's random intercept [ml/s]; candidates: the model-choice report; dynamics: each longitudinal
    parameter with its value and source; profile_data: the calibrated profile's JSON mapping; n_minutes.
    """

    version: str
    status: str
    fuel_type: str
    fuel_type_source: str
    base_profile: str
    power: PowerParams
    stats: VehicleStats
    fuel_model: CalibratedFuelModel
    driver_effects: Mapping[str, float]
    candidates: Mapping
    dynamics: Mapping
    profile_data: Mapping
    n_minutes: float
    mass_kg: float | None = None
    warnings: tuple[str, ...] = ()
    replay: Mapping | None = field(default=None, compare=False)

    @property
    def provisional(self) -> bool:
        return self.status != "calibrated"

    def profile(self) -> vehicle.VehicleProfile:
        """The calibrated car."""
        return vehicle.VehicleProfile.from_dict(self.profile_data)

    def driver_effect(self, driver: str) -> np.ndarray:
        """The driver's random effects (ordered as ``fuel_model.random_terms``; 0 for an unknown driver)."""
        return np.array([float(self.driver_effects.get(str(driver), 0.0))])

    def add_trip(self, trace_df: pd.DataFrame, *, driver: str = "driver", segments=None, fuel_source=None):
        """The calibration recomputed with one more trip's statistics added."""
        trip = trip_statistics(
            trace_df,
            self.power,
            vehicle.load_profile(self.base_profile),
            driver=driver,
            segments=segments,
            fuel_source=fuel_source,
        )
        return calibrate(
            self.stats + trip,
            self.base_profile,
            fuel_type=self.fuel_type,
            fuel_type_source=self.fuel_type_source,
            power=self.power,
            mass_kg=self.mass_kg,
        )

    def to_dict(self) -> dict:
        return {
            "version": self.version,
            "status": self.status,
            "fuel_type": self.fuel_type,
            "fuel_type_source": self.fuel_type_source,
            "base_profile": self.base_profile,
            "power": self.power.to_dict(),
            "stats": self.stats.to_dict(),
            "fuel_model": self.fuel_model.to_dict(),
            "driver_effects": dict(self.driver_effects),
            "candidates": self.candidates,
            "dynamics": self.dynamics,
            "profile": dict(self.profile_data),
            "n_minutes": self.n_minutes,
            "mass_kg": self.mass_kg,
            "warnings": list(self.warnings),
            "replay_error": None if self.replay is None else dict(self.replay),
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> VehicleCalibration:
        """Inverse of :meth:`to_dict` (ValueError naming a missing key)."""
        for key in (
            "version",
            "status",
            "fuel_type",
            "base_profile",
            "power",
            "stats",
            "fuel_model",
            "profile",
        ):
            if key not in d:
                raise ValueError(f"vehicle calibration lacks {key!r}; keys {sorted(d)}")
        return cls(
            version=str(d["version"]),
            status=str(d["status"]),
            fuel_type=str(d["fuel_type"]),
            fuel_type_source=str(d.get("fuel_type_source", "")),
            base_profile=str(d["base_profile"]),
            power=PowerParams.from_dict(d["power"]),
            stats=VehicleStats.from_dict(d["stats"]),
            fuel_model=CalibratedFuelModel.from_dict(d["fuel_model"]),
            driver_effects={str(k): float(v) for k, v in d.get("driver_effects", {}).items()},
            candidates=d.get("candidates", {}),
            dynamics=d.get("dynamics", {}),
            profile_data=dict(d["profile"]),
            n_minutes=float(d.get("n_minutes", 0.0)),
            mass_kg=None if d.get("mass_kg") is None else float(d["mass_kg"]),
            warnings=tuple(d.get("warnings", ())),
            replay=d.get("replay_error"),
        )

    def with_replay(self, replay: Mapping) -> VehicleCalibration:
        return replace(self, replay=dict(replay))


def _version(stats: VehicleStats) -> str:
    digest = hashlib.sha256(json.dumps(stats.to_dict(), sort_keys=True).encode()).hexdigest()[:12]
    return f"{stats.n_trips}-{digest}"


def calibrate(
    stats: VehicleStats,
    base_profile: str,
    *,
    fuel_type: str,
    fuel_type_source: str = "profile default",
    power: PowerParams | None = None,
    mass_kg: float | None = None,
) -> VehicleCalibration:
    """Recompute the calibration from the accumulated statistics (module docstring)."""
    base = vehicle.load_profile(base_profile)
    power = PowerParams.from_profile(base) if power is None else power
    report = fit_candidates(stats.fuel, stats.signals, _idle_fuel_mlps(stats))
    chosen = choose(report)
    model, effects, warnings = driver_model(chosen, stats.fuel, power)
    dynamics, data, w, scale = _dynamics(stats, base, power, mass_kg, chosen, report["fits"])
    warnings += w
    if scale != 1.0:  # the fuel model on the calibrated car's forces (the same predictions)
        model = rescaled(model, scale)
    if chosen.mass_factor_fitted is not None and mass_factor_at_bound(chosen.mass_factor_fitted):
        warnings.append(
            f"the fuel model's mass factor reached the bound {chosen.mass_factor_fitted:.2f} of "
            f"{MASS_FACTOR_RANGE}: not used (φ = 1, the reference mass)"
        )
    if chosen.mass_factor != 1.0:
        same = math.isclose(model.power.mass_kg, float(data["mass_kg"]), rel_tol=1e-9)
        dynamics["fuel_mass_kg"] = _param(
            model.power.mass_kg,
            "fitted",
            "kg",
            f"mass of the fuel model's power (φ = {chosen.mass_factor:.3f} × the reference, profile likelihood, "
            f"kept by BIC, at C_dA {model.power.cd_a_m2:.3f} m²): "
            + ("the simulated car's" if same else "not the simulated car's (dynamics.mass_to_drag)"),
        )
    fits = report["fits"]
    ref = fits.get("m42") or fits.get("m42_no_pedal")
    candidates = {
        "chosen": chosen.candidate.name,
        "rule": "lowest BIC among eligible candidates (fuel.choose)",
        "mass_factor": chosen.mass_factor,
        "intercept_held_mlps": chosen.intercept_held_mlps,
        "fits": [f.to_dict() for f in fits.values()],
        "fleet_m42": report["fleet_m42"],
        "reference": None if ref is None else ref.candidate.name,
        "delta_aic_vs_reference": None if ref is None else chosen.aic - ref.aic,
        "delta_aic_vs_fleet_m42": None
        if report["fleet_m42"] is None
        else chosen.aic - report["fleet_m42"]["aic"],
        "lrt": report["lrt"],
    }
    minutes = stats.minutes
    return VehicleCalibration(
        version=_version(stats),
        status="calibrated" if minutes >= CALIBRATED_MINUTES else "provisional",
        fuel_type=fuel_type,
        fuel_type_source=fuel_type_source,
        base_profile=base.name,
        power=power,
        stats=stats,
        fuel_model=model,
        driver_effects=effects,
        candidates=candidates,
        dynamics={"fuel_type": _param(fuel_type, fuel_type_source, "-"), **dynamics},
        profile_data=data,
        n_minutes=minutes,
        mass_kg=mass_kg,
        warnings=tuple(warnings),
    )


def _fuel_type(fuel_type: str | None, fuel_sources: Sequence[str | None]) -> tuple[str | None, str]:
    if fuel_type is not None:
        if fuel_type not in ("diesel", "petrol"):
            raise ValueError(f"fuel_type must be 'diesel' or 'petrol', got {fuel_type!r}")
        return fuel_type, "given"
    if any(s in _PETROL_SOURCES for s in fuel_sources):
        return "petrol", "fuel source (fuel from intake air: a petrol engine)"
    return None, "profile default"


def raw_top_ratio(traces: Sequence[pd.DataFrame]) -> float:
    """Median N/v [rpm per m/s] of the lowest ratio cluster seen in the raw traces (profile choice only)."""
    counts = np.zeros(dyn.GEAR_EDGES.size - 1)
    for df in traces:
        if "rpm" not in df.columns:
            continue
        v = pd.to_numeric(df["speed_mps"], errors="coerce").to_numpy(dtype=float)
        n = pd.to_numeric(df["rpm"], errors="coerce").to_numpy(dtype=float)
        ok = np.isfinite(v) & np.isfinite(n) & (v > 3.0) & (n > 500.0)
        counts += np.histogram(np.log(n[ok] / v[ok]), dyn.GEAR_EDGES)[0]
    c = dyn.gear_clusters(counts)
    return float(c[-1]) if c.size else math.nan


def calibrate_vehicle(
    traces: Sequence[pd.DataFrame],
    *,
    drivers: Sequence[str] | None = None,
    segments: Sequence | None = None,
    fuel_sources: Sequence[str | None] | None = None,
    fuel_type: str | None = None,
    mass_kg: float | None = None,
    base_profile: str | None = None,
) -> VehicleCalibration:
    """Calibrate a vehicle from its trips: nearest profile (fuel type, top-gear N/v, mass), the trips'
    statistics added, :func:`calibrate` on the totals.

    Parameters
    ----------
    traces : sequence of pandas.DataFrame
        Canonical traces of one vehicle.
    drivers, segments, fuel_sources : sequences, optional
        Per trace: driver label, recording segments, ``TraceMeta.fuel_source``.
    fuel_type : ``"diesel"`` or ``"petrol"``, optional
        Given fuel type (else petrol when the fuel came from intake air, else the nearest profile's).
    mass_kg : float, optional
        Known mass [kg] (the logs do not identify it).
    base_profile : str, optional
        Start from this profile instead of the nearest.
    """
    if not traces:
        raise ValueError("traces must hold at least one trace")
    k = len(traces)
    drivers = ["driver"] * k if drivers is None else list(drivers)
    segments = [None] * k if segments is None else list(segments)
    fuel_sources = [None] * k if fuel_sources is None else list(fuel_sources)
    for name, seq in (("drivers", drivers), ("segments", segments), ("fuel_sources", fuel_sources)):
        if len(seq) != k:
            raise ValueError(f"{name} must have one entry per trace ({k}), got {len(seq)}")
    ftype, fsource = _fuel_type(fuel_type, fuel_sources)
    if base_profile is not None:
        base = vehicle.load_profile(base_profile)
    else:
        base = dyn.nearest_profile(ftype, raw_top_ratio(traces), math.nan if mass_kg is None else mass_kg)
    if ftype is None:
        ftype = base.fuel
    power = PowerParams.from_profile(base)
    total = None
    for df, drv, seg, src in zip(traces, drivers, segments, fuel_sources, strict=True):
        s = trip_statistics(df, power, base, driver=drv, segments=seg, fuel_source=src)
        total = s if total is None else total + s
    return calibrate(
        total, base.name, fuel_type=ftype, fuel_type_source=fsource, power=power, mass_kg=mass_kg
    )


def replay_error(
    calibration: VehicleCalibration,
    trace_df: pd.DataFrame,
    *,
    driver: str = "driver",
    segments=None,
    minute_s: float = 60.0,
    min_minute_l: float = 0.005,
) -> dict:
    """The calibrated car driven along the observed speed, its predicted fuel against the observed.

    Where the logged engine is off (rpm below ``ENGINE_RUNNING_MIN_RPM``) the prediction is 0.
    Returns ``trip_pct`` = 100·(Σ predicted − Σ observed)/Σ observed over the samples with fuel,
    ``minute_median_abs_pct`` (median |error| of the minutes with ≥ 80 % fuel samples and at least
    ``min_minute_l`` observed litres), ``minutes_pct``, ``observed_l``, ``predicted_l``, ``n_minutes``.
    """
    from app.engine.eco_driver import predict_fuel_rate_lps, replay_observed
    from app.engine.pipeline import preprocess

    profile = calibration.profile()
    kin, _ = preprocess(with_pedal(trace_df), profile, segments=segments)
    params = profile.kernel_params()
    pred = np.full(len(kin.t_s), np.nan)
    b = calibration.driver_effect(driver)
    for sl in kin.segment_slices():
        if sl.stop - sl.start < 2 or not np.isfinite(kin.speed_mps[sl]).any():
            continue
        run = replay_observed(
            profile, kin.speed_mps[sl], kin.acc_mps2[sl], grade_rad=kin.grade_rad[sl], params=params
        )
        pred[sl] = predict_fuel_rate_lps(
            calibration.fuel_model,
            run.speed_mps,
            run.acc_mps2,
            run.throttle_pct,
            run.rpm,
            b,
            cylinders=int(profile.cylinders),
            fuel_density_g_per_l=float(profile.fuel_density_g_per_l),
            grade_rad=kin.grade_rad[sl],
        )
    pred[np.asarray(kin.rpm, dtype=float) < ENGINE_RUNNING_MIN_RPM] = 0.0  # engine off (NaN rpm: unknown)
    obs = np.asarray(kin.fuel_rate_lps, dtype=float)
    ok = np.isfinite(obs) & np.isfinite(pred)
    dt = float(np.median(np.diff(kin.t_s))) if len(kin.t_s) > 1 else 0.1
    obs_l, pred_l = float(obs[ok].sum() * dt), float(pred[ok].sum() * dt)
    per = round(minute_s / 0.1)
    minutes = []
    for sl in kin.minute_slices(per):
        m = ok[sl]
        if m.mean() < 0.8 or sl.stop - sl.start < 0.8 * per:
            continue
        o = float(obs[sl][m].sum() * dt)
        if o < min_minute_l:
            continue
        minutes.append(100.0 * (float(pred[sl][m].sum() * dt) - o) / o)
    return {
        "trip_pct": 100.0 * (pred_l - obs_l) / obs_l if obs_l > 0 else math.nan,
        "minute_median_abs_pct": float(np.median(np.abs(minutes))) if minutes else math.nan,
        "minutes_pct": minutes,
        "observed_l": obs_l,
        "predicted_l": pred_l,
        "n_minutes": len(minutes),
    }


def block_cross_validation(
    trace_df: pd.DataFrame, *, blocks: int = 4, driver: str = "driver", **calibrate_options
) -> dict:
    """Each of ``blocks`` equal time blocks of one trip replayed by a calibration fitted on the others.

    Returns ``blocks`` [replay_error of each block], ``trip_pct`` (mean of the blocks' signed errors),
    ``block_max_abs_pct`` and ``minute_median_abs_pct`` (over every held-out minute).
    """
    if blocks < 2:
        raise ValueError(f"blocks must be >= 2, got {blocks}")
    t = np.asarray(trace_df.index, dtype=float)
    edges = np.linspace(t[0], t[-1] + 1e-9, blocks + 1)
    out = []
    for j in range(blocks):
        inside = (t >= edges[j]) & (t < edges[j + 1])
        train, test = trace_df[~inside], trace_df[inside]
        cal = calibrate_vehicle([train], drivers=[driver], **calibrate_options)
        out.append(replay_error(cal, test, driver=driver))
    minutes = [m for r in out for m in r["minutes_pct"]]
    return {
        "blocks": out,
        "trip_pct": float(np.mean([r["trip_pct"] for r in out])),
        "block_max_abs_pct": float(np.max([abs(r["trip_pct"]) for r in out])),
        "minute_median_abs_pct": float(np.median(np.abs(minutes))) if minutes else math.nan,
    }
