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
- *Road load from coasting* (§2.2): samples at v > 8 m/s, decelerating, with the engine at idle speed
  (neutral or clutch open) satisfy −a = c0 + c2·v² with c0 = g·C_r, c2 = ½ρC_dA/m_eq; least squares on
  the added cross-products of [1, v², −a]. Used when ≥ 30 s of such samples give plausible values.
- *Mass*: fuel alone identifies only F/(η·LHV) (§2.4): the mass stays the nearest profile's.
"""

from __future__ import annotations

import math

import numpy as np

from app.engine import vehicle

__all__ = [
    "COAST_MIN_SAMPLES",
    "GEAR_EDGES",
    "coast_fit",
    "gear_clusters",
    "hist_median",
    "hist_mode",
    "nearest_profile",
]

GEAR_BIN = 0.004
GEAR_EDGES = np.arange(math.log(10.0), math.log(1500.0) + GEAR_BIN, GEAR_BIN)
IDLE_RPM_EDGES = np.arange(0.0, 3010.0, 10.0)
IDLE_FUEL_EDGES = np.arange(0.0, 5.0 + 0.0025, 0.0025)
COAST_MIN_SAMPLES = 300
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


def coast_fit(cross: np.ndarray, n: int) -> tuple[float, float] | None:
    """(c0 [m/s²], c2 [1/m]) of −a = c0 + c2·v² from the cross-products of [1, v², −a]; None if too few."""
    if n < COAST_MIN_SAMPLES:
        return None
    xtx = cross[:2, :2]
    if np.linalg.cond(xtx) > 1e12:
        return None
    c0, c2 = np.linalg.solve(xtx, cross[:2, 2])
    return float(c0), float(c2)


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
