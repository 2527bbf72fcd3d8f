"""Longitudinal parameters a vehicle's logs identify, from additive histograms and cross-products.

- *Overall ratio per gear* (research note §1.1–1.2): in a locked gear N = v·i_g·i_0·60/(2π r), so the
  ratio N/v [rpm per m/s] clusters at one value per gear. The trips add counts to a fixed histogram of
  ln(N/v) (bins ``GEAR_BIN``); only samples at v > 3 m/s, N above 1.05·idle, |a| < 1.5 m/s² and a steady
  ratio (|Δ ln(N/v)| < 0.02 over 1 s: no shift, no clutch slip) count. Clusters are the local maxima of
  the smoothed histogram holding ≥ 2 % of the samples and ≥ 8 % apart, refined to the weighted median of
  their ±4 % window (1-D clustering with medians, as JRC ``idgears``). Only the products i_g·i_0/r are
  identified; the calibrated profile keeps the nearest profile's wheel radius and final drive and gets
  i_g = (N/v)·2πr/(60·i_0).
- *Idle*: idle speed = mode of the rpm histogram at v < 0.2 m/s (engine running); idle fuel rate = median
  of the fuel-rate histogram at v < 0.2 m/s and N < 1.3·idle [ml/s].
- *Road load from coasting* (§2.2): samples at v > 8 m/s, decelerating, with the engine at idle speed or
  off (neutral or clutch open: no engine braking) satisfy −a = c0 + c2·v² with c0 = g·C_r, c2 = ½ρC_dA/m_eq;
  least squares on the added cross-products of [1, v², −a], with standard errors for one independent
  sample per second (the 10 Hz grid is smoothed: ``COAST_SAMPLES_PER_INDEPENDENT``). Used when ≥ 30 s of
  such samples give plausible values.
- *Mass and drag* (§2.4, ``road_load``): neither the fuel nor the coasting identifies the scale of the
  forces, only the mass relative to the drag (the fuel model's φ: the car's m/C_dA over the reference's;
  coasting: C_dA/m_eq) and, from coasting, C_r. The scale is anchored by a given mass, else by the nearest
  profile's C_dA (φ's own convention), so the simulated car is the fuel model's car. φ counts as the
  car's (not the fuel map's shape) only when the power formula with the engine-speed term gives the same
  φ (``PHI_AGREEMENT``): on the diesel_mpv itself with model 42's fuel, φ is 1.41 without and 2.5 (the
  bound) with it, a fuel-map artefact; on a car whose fuel follows its power, 1.297 and 1.297. With a
  speed-only fuel formula the predicted fuel follows the fuel model's own power, so the simulated car's mass
  and drag bound what it can do (full-load tracking, throttle, gear) rather than what it burns: the replay
  and the eco-driver of a 1.2×-mass, 1.3×-drag car moved by < 1e-4 between the profile's and the true values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.engine import vehicle
from app.engine.calibration.fuel import mass_factor_at_bound

__all__ = [
    "COAST_MIN_SAMPLES",
    "GEAR_EDGES",
    "RoadLoad",
    "car_mass_factor",
    "coast_fit",
    "gear_clusters",
    "hist_median",
    "hist_mode",
    "nearest_profile",
    "road_load",
]

GEAR_BIN = 0.004
GEAR_EDGES = np.arange(math.log(10.0), math.log(1500.0) + GEAR_BIN, GEAR_BIN)
IDLE_RPM_EDGES = np.arange(0.0, 3010.0, 10.0)
IDLE_FUEL_EDGES = np.arange(0.0, 5.0 + 0.0025, 0.0025)
COAST_MIN_SAMPLES = 300
COAST_SAMPLES_PER_INDEPENDENT = 10
"""Coasting samples (0.1 s, Kalman-smoothed) per independent one in the standard errors of the fit."""
PHI_AGREEMENT = 0.05
"""|ln φ_a − ln φ_b| below which the power formulas without and with the engine-speed term agree on φ
(or their 95 % intervals overlap)."""
PHI_MAX_CI_RATIO = 1.2
"""Upper over lower end of φ's 95 % interval above which φ is not identified (not used for the car)."""
MASS_RANGE_KG = (800.0, 3000.0)
CDA_RANGE_M2 = (0.3, 1.5)
CR_RANGE = (0.003, 0.03)
"""Sanity bounds of a passenger car's mass, C_dA and C_r (research note §2.1): outside them a derived value
is not used (the profile's is kept, with a warning)."""
_MIN_SHARE = 0.02
MIN_SEPARATION = 0.08
_WINDOW = 0.04


def _smooth(counts: np.ndarray, width_bins: float) -> np.ndarray:
    half = int(3 * width_bins)
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / width_bins) ** 2)
    return np.convolve(counts, k / k.sum(), mode="same")


def gear_clusters(counts: np.ndarray) -> np.ndarray:
    """Cluster centres N/v [rpm per m/s] of the ln(N/v) histogram, highest ratio (1st gear) first."""
    counts = np.asarray(counts, dtype=float)
    total = counts.sum()
    if total < 100:
        return np.zeros(0)
    centres = 0.5 * (GEAR_EDGES[1:] + GEAR_EDGES[:-1])
    s = _smooth(counts, 2.0)
    peaks = np.flatnonzero((s[1:-1] > s[:-2]) & (s[1:-1] >= s[2:])) + 1
    half = round(_WINDOW / GEAR_BIN)
    mass = np.array([counts[max(p - half, 0) : p + half + 1].sum() for p in peaks])
    peaks = peaks[mass >= _MIN_SHARE * total]
    kept: list[int] = []
    for p in sorted(peaks, key=lambda p: -s[p]):
        if all(abs(centres[p] - centres[q]) >= MIN_SEPARATION for q in kept):
            kept.append(p)
    out = []
    for p in sorted(kept):
        lo, hi = max(p - half, 0), min(p + half + 1, counts.size)
        c = counts[lo:hi]
        cum = np.cumsum(c)
        out.append(math.exp(centres[lo + int(np.searchsorted(cum, 0.5 * cum[-1]))]))
    return np.array(sorted(out, reverse=True))


def hist_mode(counts: np.ndarray, edges: np.ndarray) -> float:
    """Centre of the fullest (smoothed) bin; NaN for an empty histogram."""
    counts = np.asarray(counts, dtype=float)
    if counts.sum() <= 0:
        return math.nan
    k = int(np.argmax(_smooth(counts, 1.5)))
    return float(0.5 * (edges[k] + edges[k + 1]))


def hist_median(counts: np.ndarray, edges: np.ndarray) -> float:
    """Median of a histogram (bin centre); NaN for an empty one."""
    counts = np.asarray(counts, dtype=float)
    if counts.sum() <= 0:
        return math.nan
    cum = np.cumsum(counts)
    k = int(np.searchsorted(cum, 0.5 * cum[-1]))
    return float(0.5 * (edges[k] + edges[k + 1]))


def coast_fit(cross: np.ndarray, n: int) -> tuple[float, float, float, float] | None:
    """(c0 [m/s²], c2 [1/m], se(c0), se(c2)) of −a = c0 + c2·v² from the cross-products of [1, v², −a]
    (standard errors with n/``COAST_SAMPLES_PER_INDEPENDENT`` independent samples); None if too few."""
    if n < COAST_MIN_SAMPLES:
        return None
    cross = np.asarray(cross, dtype=float)
    xtx = cross[:2, :2]
    if np.linalg.cond(xtx) > 1e12:
        return None
    beta = np.linalg.solve(xtx, cross[:2, 2])
    rss = max(float(cross[2, 2] - beta @ cross[:2, 2]), 0.0)
    n_eff = n / COAST_SAMPLES_PER_INDEPENDENT
    cov = rss / max(n - 2, 1) * np.linalg.inv(xtx) * (n / max(n_eff, 1.0))
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return float(beta[0]), float(beta[1]), float(se[0]), float(se[1])


def nearest_profile(
    fuel_type: str | None, ratio_top_rpm_per_mps: float = math.nan, mass_kg: float = math.nan
):
    """The shipped profile nearest the car: same fuel type first, then |ln| distance of the top-gear N/v and
    of the mass (whichever is known)."""
    profiles = [vehicle.load_profile(p) for p in vehicle.PROFILES]
    same = [p for p in profiles if p.fuel == fuel_type] or profiles

    def distance(p) -> float:
        d = 0.0
        top = p.gear_ratios[-1] * p.final_drive * 60.0 / (2.0 * math.pi * p.wheel_radius_m)
        if math.isfinite(ratio_top_rpm_per_mps) and ratio_top_rpm_per_mps > 0:
            d += abs(math.log(ratio_top_rpm_per_mps / top))
        if math.isfinite(mass_kg) and mass_kg > 0:
            d += abs(math.log(mass_kg / p.mass_kg))
        return d

    return min(same, key=lambda p: (distance(p), p.name != vehicle.DEFAULT_PROFILE))


_RPM_COUNTERPART = {
    "power_linear": "power_rpm_linear",
    "power": "power_rpm",
    "power_rpm_linear": "power_linear",
    "power_rpm": "power",
}
_Z95 = 1.959964


def _param(value, source: str, unit: str, note: str | None = None, **extra) -> dict:
    out = {"value": value, "source": source, "unit": unit}
    if note:
        out["note"] = note
    out.update({k: v for k, v in extra.items() if v is not None})
    return out


def car_mass_factor(chosen, fits) -> tuple[float | None, tuple[float, float] | None, str]:
    """(φ, its 95 % interval, why) when the chosen fuel formula's φ is the car's (module docstring), else
    (None, None, why): kept by BIC inside the range and the same with or without the engine-speed term."""
    if chosen.mass_factor_fitted is None:
        return None, None, "the chosen fuel formula has no power term"
    if chosen.mass_factor == 1.0:
        return None, None, f"φ {chosen.mass_factor_fitted:.3f} not kept by the fuel model (BIC or a bound)"
    phi, ci = float(chosen.mass_factor), chosen.mass_factor_ci
    other = fits.get(_RPM_COUNTERPART.get(chosen.candidate.name, ""))
    if other is None or other.mass_factor_fitted is None:
        return (
            None,
            None,
            (f"φ {phi:.3f} unchecked: without rpm the fuel map's shape cannot be told from the car's mass"),
        )
    b = float(other.mass_factor_fitted)
    overlap = ci is not None and other.mass_factor_ci is not None
    overlap = overlap and ci[0] <= other.mass_factor_ci[1] and other.mass_factor_ci[0] <= ci[1]
    text = f"φ {phi:.3f} ({chosen.candidate.name}) and {b:.3f} ({other.candidate.name})"
    if mass_factor_at_bound(b) or not (abs(math.log(phi / b)) <= PHI_AGREEMENT or overlap):
        return None, None, f"{text} disagree: the fuel map's shape, not the car's mass"
    if ci is None or ci[1] / ci[0] > PHI_MAX_CI_RATIO:
        span = "" if ci is None else f" (95 % {ci[0]:.3f}–{ci[1]:.3f})"
        return None, None, f"{text} agree but φ is not identified{span}"
    return phi, ci, f"{text} agree"


@dataclass(frozen=True)
class RoadLoad:
    """The simulated car's mass and road load and where each comes from (``road_load``).

    mass_kg [kg], cd_a_m2 [m²], cr [-]: the calibrated car's; fuel_scale [-]: the factor that brings the fuel
    model's forces to the car's (``fuel.rescaled``; 1 when the scale is the reference's C_dA); params: the
    report entries (``mass_kg``, ``cd_a_m2``, ``cr``, ``mass_to_drag``, ``road_load``); warnings.
    """

    mass_kg: float
    cd_a_m2: float
    cr: float
    fuel_scale: float
    params: dict
    warnings: tuple[str, ...]


def road_load(base, power, coast, chosen, fits, mass_kg: float | None = None) -> RoadLoad:
    """Mass and road load of the calibrated car from coasting (``coast_fit``) and the fuel model's φ.

    The logs identify the mass-to-drag multiplier μ/δ of the car over the reference (``power``: mass μ·m,
    C_dA δ·C_dA): from coasting μ/δ = C_dA,ref/(m_eq,ref·2c2/ρ), preferred (kinematics only); else the
    chosen fuel formula's φ when it is the car's (``car_mass_factor``). The scale: μ = given mass/m_ref,
    else δ = 1 (the reference's C_dA, φ's convention). C_r from coasting (c0/g), else the profile's. A value
    outside ``MASS_RANGE_KG``, ``CDA_RANGE_M2``, ``CR_RANGE`` is not used. Intervals are 95 %.
    """
    m_ref, cda_ref, meq_ref, rho = power.mass_kg, power.cd_a_m2, power.m_eq_kg, power.rho_air_kgpm3
    warnings: list[str] = []
    cr, cr_entry = float(base.cr), None
    ratio = ratio_ci = None
    ratio_src = ratio_note = None
    if coast is None:
        coast_note = f"coasting not identified (needs {COAST_MIN_SAMPLES} samples at idle rpm above 8 m/s)"
    else:
        c0, c2, s0, s2 = coast
        cr_c = c0 / vehicle.G_MPS2
        q = 2.0 * c2 / rho  # C_dA per m_eq [m²/kg]
        cda_at_ref = q * meq_ref
        coast_note = f"coasting: C_r {cr_c:.4f} ± {_Z95 * s0 / vehicle.G_MPS2:.4f}, C_dA/m_eq {q:.3e} 1/kg"
        if CR_RANGE[0] < cr_c < CR_RANGE[1] and CDA_RANGE_M2[0] < cda_at_ref < CDA_RANGE_M2[1]:
            cr = cr_c
            ci = (cr_c - _Z95 * s0 / vehicle.G_MPS2, cr_c + _Z95 * s0 / vehicle.G_MPS2)
            cr_entry = _param(cr, "fitted", "-", "coast-down stretches (c0/g)", ci_95=list(ci))
            ratio = cda_ref / (meq_ref * q)
            lo, hi = max(c2 - _Z95 * s2, 1e-12), c2 + _Z95 * s2
            ratio_ci = (ratio * c2 / hi, ratio * c2 / lo)
            ratio_src, ratio_note = "fitted (coast-down)", coast_note
        else:
            warnings.append(
                f"coasting fit implausible (C_r {cr_c:.4f}, C_dA {cda_at_ref:.2f} m² at the profile's mass): "
                "profile road load kept"
            )
    phi, phi_ci, phi_note = car_mass_factor(chosen, fits)
    if ratio is None and phi is not None:
        ratio, ratio_ci, ratio_src, ratio_note = phi, phi_ci, "fitted (fuel/power regression)", phi_note
    mu = 1.0 if mass_kg is None else float(mass_kg) / m_ref
    delta = 1.0
    if ratio is not None:
        mu_r, delta_r = (mu, mu / ratio) if mass_kg is not None else (ratio, 1.0)
        ok_m = MASS_RANGE_KG[0] <= mu_r * m_ref <= MASS_RANGE_KG[1]
        ok_c = CDA_RANGE_M2[0] <= delta_r * cda_ref <= CDA_RANGE_M2[1]
        if ok_m and ok_c:
            mu, delta = mu_r, delta_r
        else:
            ratio_note = (
                f"{ratio_src} {ratio:.3f} × the profile's gives {mu_r * m_ref:.0f} kg, "
                f"{delta_r * cda_ref:.2f} m² (bounds {MASS_RANGE_KG} kg, {CDA_RANGE_M2} m²): not used"
            )
            warnings.append(f"mass-to-drag {ratio_note}")
            ratio_src = None
    why_scale = "the logs identify mass relative to drag, not their scale"
    params: dict[str, dict] = {}
    used = ratio_src is not None
    params["mass_to_drag"] = _param(
        ratio if used else 1.0,
        ratio_src if used else "profile default",
        "-",
        "; ".join(
            [ratio_note if used or ratio_note is not None else "not identified"]
            + ([] if used and ratio_note == phi_note else [f"fuel: {phi_note}"])
            + ([] if used and ratio_note == coast_note else [coast_note])
        ),
        ci_95=None if not used or ratio_ci is None else list(ratio_ci),
    )
    if mass_kg is not None:
        params["mass_kg"] = _param(float(mass_kg), "given", "kg")
    elif used:
        ci = None if ratio_ci is None else [ratio_ci[0] * m_ref, ratio_ci[1] * m_ref]
        params["mass_kg"] = _param(
            mu * m_ref,
            ratio_src,
            "kg",
            f"{why_scale}: at the profile's C_dA (give the mass to set the scale)",
            ci_95=ci,
            bounds=list(MASS_RANGE_KG),
        )
    else:
        params["mass_kg"] = _param(m_ref, "profile default", "kg", f"{why_scale}; give --mass-kg to set it")
    if mass_kg is not None and used:
        ci = None if ratio_ci is None else [mu / ratio_ci[1] * cda_ref, mu / ratio_ci[0] * cda_ref]
        params["cd_a_m2"] = _param(
            delta * cda_ref, ratio_src, "m²", "at the given mass", ci_95=ci, bounds=list(CDA_RANGE_M2)
        )
    else:
        params["cd_a_m2"] = _param(
            cda_ref, "profile default", "m²", "the scale of the forces" if used else "not identified"
        )
    params["cr"] = cr_entry or _param(float(base.cr), "profile default", "-", coast_note)
    m = mu * m_ref
    params["road_load"] = _param(
        {
            "f0_n": m * vehicle.G_MPS2 * cr,
            "f2_n_per_mps2": 0.5 * rho * delta * cda_ref,
            "m_eq_kg": mu * meq_ref,
        },
        "calibrated car",
        "N, N/(m/s)², kg",
        "F = f0 + f2·v² + m_eq·a on level road (f0 = m g C_r, f2 = ½ρC_dA)",
    )
    return RoadLoad(m, delta * cda_ref, cr, delta, params, tuple(warnings))
