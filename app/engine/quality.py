"""Data quality of a trip, PEMS or not: per-signal figures, checks and one grade A–D with its reasons.

Input: the canonical trace (``t_s`` index, SI columns, NaN where a signal has no value; ``app.ingest``'s grid) and
a few numbers of its metadata: the source sample rate of each signal, the recording segments, where the fuel
comes from, the logger's own fuel and distance counters, a second clock, the minute results — each optional.

Figures per signal (:class:`SignalQuality`):

- ``rate_hz``: the source sample rate given by the caller (``TraceMeta.signals[name]["rate_hz"]``), else None;
- ``coverage``: share of the rows inside the recording segments where the signal has a value; ``gaps`` and
  ``longest_gap_s``: its runs without a value inside a segment (a pause between segments is not a gap);
- ``stuck_s``, ``stuck_share``: the longest stretch [s] in which the value does not change at all while the car
  moves (speed > ``moving_mps`` throughout) although the car's state does — the speed changes by more than
  ``stuck_evidence_mps`` within it, or, for the speed itself, the RPM spreads over more than ``stuck_rpm_spread``
  of its median or the GPS speed changes by more than ``stuck_evidence_mps`` (with neither, a constant speed
  that long counts as stuck) — and the share of the moving time in such stretches of at least ``stuck_s``. A
  fuel rate held at exactly 0 is fuel cut-off on overrun, not stuck, and a quantised signal's long constant
  stretches are its coarse steps (reported as quantised only);
- ``resolution``, ``levels``: the signal's quantisation step, found on its held values (a value equal to the
  one before it: on an interpolated grid those are the source readings that repeat), when at least
  ``plateau_share`` of the values are held: the largest step q (the smallest gap between the held levels,
  divided by 1…10) on whose lattice 95 % of the held levels lie within 5 % of q, with at least 5 levels (or
  any step with 2–4 levels when more than half the values are held). ``levels`` = span/q + 1: how many values
  the signal can take over its range, the span being the larger of the trip's p1–p99 range and the signal's
  span in ordinary driving (:data:`NOMINAL_SPAN`: 130 km/h, 4000 rpm, 100 %, 20 l/h …).

Checks: fuel plausibility (the idle fuel rate — speed < 0.3 m/s, engine running — and the trip's l/100 km
against the vehicle class's band, :data:`VEHICLE_CLASSES`; ∫ fuel against the logger's fuel counter), OBD
speed against GPS speed (ratio of their sums while moving, and the lag of their cross-correlation), the
clock (against a second clock: the drift of a straight-line fit; or ∫ GPS speed dt against the length of the
GPS track, which no clock enters — with the OBD speed when there is no GPS speed, then with the odometer's
bounds; or ∫ speed dt against the odometer or the logger's distance counter, where a speed bias looks the same
as a clock drift), and the unscored minutes with the data problems inside each.

Grade rules (each finding caps the grade; the grade is the lowest cap, A without findings):

=================================  ================================  ==========================  ===========================
check                              B (minor caveat)                  C (usable in part)          D (not usable for fuel)
=================================  ================================  ==========================  ===========================
signals missing                    no RPM; no pedal                  —                           no fuel signal
fuel source                        MAF (``maf``)                     speed density               —
coverage in segments               engine signal < 90 %              speed or fuel < 90 %        speed or fuel < 50 %
source rate                        speed/fuel < 1 Hz; engine         speed/fuel < 0.2 Hz         —
                                   signal < 0.5 Hz
stuck ≥ 60 s while moving          engine signal                     fuel, RPM; speed            speed ≥ 25 % of the
                                                                                                 moving time
quantised (< 20 levels)            engine signal                     speed, fuel                 —
idle fuel rate, l/100 km           —                                 outside the class's band    —
∫ fuel vs logger counter           > 3 %                             > 10 %                      —
OBD vs GPS speed                   ratio off > 3 %; lag > 2 s        ratio off > 10 %            —
clock vs second clock              drift > 0.5 %                     > 2 %                       —
∫ GPS speed vs GPS track           > 2 %                             > 5 %                       —
∫ speed vs odometer/counter        > 5 %                             > 10 %                      —
=================================  ================================  ==========================  ===========================

"Engine signal": RPM, pedal, throttle, MAF, manifold pressure, intake air, fuel metering (when a fuel rate is
there), acceleration, GPS speed and position, radar. Slow signals (temperatures, fuel level, pressures of the
air, battery) get figures only. A check that cannot run (no GPS, no counter, too short) is listed in
``unchecked`` and does not lower the grade. The thresholds are :class:`QualityRules`.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from app.engine.pems import lagged_correlation
from app.engine.segments import segments_of

__all__ = [
    "DEFAULT_RULES",
    "GRADES",
    "VEHICLE_CLASSES",
    "Finding",
    "FuelPlausibility",
    "QualityRules",
    "SignalQuality",
    "TripQuality",
    "UnscoredMinute",
    "assess_quality",
]

GRADES = ("A", "B", "C", "D")
FUEL_COLUMNS = ("fuel_rate_lps", "fuel_mg_per_injection")
#: Signals the engine uses beyond speed and fuel ("engine signals" of the grade table).
ENGINE_SIGNALS = (
    "rpm",
    "gas_pedal_pct",
    "throttle_pct",
    "maf_gps",
    "map_kpa",
    "intake_air_mg_per_cycle",
    "fuel_mg_per_injection",
    "acc_mps2",
    "gps_speed_mps",
    "lat_deg",
    "lon_deg",
    "leader_gap_m",
    "leader_rel_speed_mps",
)
#: Signals held constant legitimately for long (cruise control, foot off the pedal, an empty road ahead).
_NOT_STUCK = ("gas_pedal_pct", "throttle_pct", "leader_gap_m", "leader_rel_speed_mps")
#: Signals whose quantisation matters (positions and radar are continuous where they exist).
_QUANTISED = (
    "speed_mps",
    "fuel_rate_lps",
    "fuel_mg_per_injection",
    "rpm",
    "gas_pedal_pct",
    "throttle_pct",
    "maf_gps",
    "map_kpa",
    "intake_air_mg_per_cycle",
    "acc_mps2",
    "gps_speed_mps",
)
_FLAGS = ("ac_on", "brake_on", "clutch_on")
#: Span [unit of the column] a signal covers in ordinary driving: the quantisation is judged on the larger of
#: this and the trip's own p1–p99 range, so a short or gentle trip is not blamed for the standard OBD
#: resolution (1 km/h, 1 %, 0.05 l/h).
NOMINAL_SPAN: dict[str, float] = {
    "speed_mps": 130 / 3.6,
    "gps_speed_mps": 130 / 3.6,
    "rpm": 4000.0,
    "gas_pedal_pct": 100.0,
    "throttle_pct": 100.0,
    "fuel_rate_lps": 20.0 / 3600,
    "fuel_mg_per_injection": 50.0,
    "maf_gps": 50.0,
    "map_kpa": 100.0,
    "intake_air_mg_per_cycle": 1000.0,
    "acc_mps2": 6.0,
}
_EARTH_RADIUS_M = 6_371_008.8


@dataclass(frozen=True)
class FuelPlausibility:
    """Plausible idle fuel rate [l/h] and trip consumption [l/100 km] of a vehicle class, and their source."""

    idle_lph: tuple[float, float]
    l_per_100km: tuple[float, float]
    source: str


#: Plausibility bands per vehicle class (wide on purpose: they catch a wrong unit or a dead sensor, not a
#: thirsty driver).
VEHICLE_CLASSES: dict[str, FuelPlausibility] = {
    "car": FuelPlausibility(
        (0.25, 2.5),
        (2.5, 25.0),
        "idle: a warm passenger-car engine burns about 0.5–1.5 l/h (US DOE / Argonne National Laboratory idling "
        "figures, 0.16–0.5 US gal/h for 2–5 l engines; the Volvo V40 D2 sample idles at 0.55–0.68 l/h); trip: "
        "type-approval values are 3.5–12 l/100 km (WLTP) and short urban trips with a cold start reach about 20",
    ),
    "van": FuelPlausibility(
        (0.4, 3.5),
        (4.0, 35.0),
        "light commercial vehicles: larger engines idle up to about 3 l/h; 6–15 l/100 km type-approval",
    ),
    "truck": FuelPlausibility(
        (1.0, 6.0),
        (12.0, 70.0),
        "heavy trucks: about 3 l/h at idle (US DOE: 0.8 US gal/h), 25–45 l/100 km on the road",
    ),
}


@dataclass(frozen=True)
class QualityRules:
    """Thresholds of the checks and the grade (module docstring's table); fractions are [-]."""

    moving_mps: float = 1.0
    stuck_s: float = 60.0
    stuck_evidence_mps: float = 1.0
    stuck_rpm_spread: float = 0.10
    stuck_speed_share_d: float = 0.25
    plateau_share: float = 0.10
    min_levels: float = 20.0
    coverage_c: float = 0.90
    coverage_d: float = 0.50
    engine_coverage_b: float = 0.90
    rate_b_hz: float = 1.0
    rate_c_hz: float = 0.2
    engine_rate_b_hz: float = 0.5
    idle_speed_mps: float = 0.3
    min_idle_s: float = 20.0
    min_distance_km: float = 2.0
    counter_b: float = 0.03
    counter_c: float = 0.10
    gps_speed_b: float = 0.03
    gps_speed_c: float = 0.10
    gps_lag_b_s: float = 2.0
    gps_min_speed_mps: float = 2.0
    clock_b: float = 0.005
    clock_c: float = 0.02
    track_b: float = 0.02
    track_c: float = 0.05
    min_track_km: float = 1.0
    odometer_b: float = 0.05
    odometer_c: float = 0.10

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"QualityRules.{name} must be a positive number, got {value!r}")


DEFAULT_RULES = QualityRules()


@dataclass(frozen=True)
class SignalQuality:
    """Figures of one signal (module docstring); None where a figure does not apply or cannot be found."""

    name: str
    n: int
    coverage: float
    gaps: int
    longest_gap_s: float
    rate_hz: float | None
    min: float | None
    max: float | None
    stuck_s: float | None
    stuck_share: float | None
    resolution: float | None
    levels: float | None

    def to_dict(self) -> dict[str, Any]:
        return {k: _num(v) if isinstance(v, float) else v for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class Finding:
    """One problem: the grade it caps at (``B``–``D``), the check, the signal (if one) and plain words."""

    grade: str
    check: str
    signal: str | None
    text: str

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class UnscoredMinute:
    """An unscored minute: its span [s], the scoring's reason, and the data problems found inside it."""

    index: int
    t_start_s: float
    t_end_s: float
    reason: str | None
    issues: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        return {**self.__dict__, "issues": list(self.issues)}


@dataclass(frozen=True)
class TripQuality:
    """The grade of a trip and everything it rests on.

    Attributes
    ----------
    grade : str
        ``A`` … ``D`` (module docstring's table).
    reasons : tuple of str
        Why not A, the most severe first.
    findings : tuple of Finding
    signals : dict
        Canonical column → :class:`SignalQuality`.
    checks : dict
        Check name → its figures (``status``: ``ok``, ``fault`` or ``unchecked``).
    segments : tuple of (float, float)
        The recording segments used [s].
    unscored : tuple of UnscoredMinute
    unchecked : tuple of str
        Checks that could not run, and why.
    warnings : tuple of str
    """

    grade: str
    reasons: tuple[str, ...]
    findings: tuple[Finding, ...]
    signals: dict[str, SignalQuality]
    checks: dict[str, dict[str, Any]]
    segments: tuple[tuple[float, float], ...]
    unscored: tuple[UnscoredMinute, ...] = ()
    unchecked: tuple[str, ...] = ()
    warnings: tuple[str, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready view (the CLI's ``--json``)."""
        return {
            "grade": self.grade,
            "reasons": list(self.reasons),
            "findings": [f.to_dict() for f in self.findings],
            "signals": {k: s.to_dict() for k, s in self.signals.items()},
            "checks": {
                k: {kk: _num(vv) if isinstance(vv, float) else vv for kk, vv in c.items()}
                for k, c in self.checks.items()
            },
            "segments": [list(s) for s in self.segments],
            "unscored": [m.to_dict() for m in self.unscored],
            "unchecked": list(self.unchecked),
            "warnings": list(self.warnings),
        }


def _num(x):
    return None if x is None or not math.isfinite(float(x)) else float(x)


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


# ------------------------------------------------------------------------------------------------ helpers
def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and stop (exclusive) indices of the runs of True in ``mask``."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def _segment_rows(t: np.ndarray, segments) -> np.ndarray:
    """(k, 2) row ranges of the segments: given spans [s], else the one gap rule on the index."""
    if segments is None:
        return segments_of(t)
    rows = []
    for span in segments:
        lo, hi = (
            (float(span[0]), float(span[1]))
            if not hasattr(span, "t_start_s")
            else (span.t_start_s, span.t_end_s)
        )
        a, b = np.searchsorted(t, lo - 1e-9, side="left"), np.searchsorted(t, hi + 1e-9, side="right")
        if b > a:
            rows.append((a, b))
    if not rows:
        raise ValueError("segments cover no row of data")
    return np.asarray(rows, dtype=np.int64)


def _integral(t: np.ndarray, v: np.ndarray, rows: np.ndarray, keep: np.ndarray | None = None) -> float:
    """Trapezoidal ∫ v dt inside the segments over consecutive finite samples (and ``keep`` at both ends)."""
    total = 0.0
    for a, b in rows:
        tt, vv = t[a:b], v[a:b]
        seg = 0.5 * (vv[1:] + vv[:-1]) * np.diff(tt)
        ok = np.isfinite(seg)
        if keep is not None:
            ok &= keep[a : b - 1] & keep[a + 1 : b]
        total += float(seg[ok].sum())
    return total


def _uniform(t: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
    """``v`` on the uniform grid t[0] + k·dt (nearest slot; NaN where no row falls)."""
    k = np.rint((t - t[0]) / dt).astype(np.int64)
    out = np.full(int(k[-1]) + 1, np.nan)
    out[k] = v
    return out


def _lattice_step(levels: np.ndarray, few_ok: bool) -> float | None:
    """The largest step on whose lattice 95 % of ``levels`` lie (module docstring), or None."""
    if levels.size < 2 or (levels.size < 5 and not few_ok):
        return None
    q0 = float(np.min(np.diff(levels)))
    if levels.size < 5:
        return q0
    for k in range(1, 11):
        q = q0 / k
        frac = np.abs((levels - levels[0]) / q - np.rint((levels - levels[0]) / q))
        if np.mean(frac <= 0.05) >= 0.95:
            return q
    return None


def _quantisation(
    v: np.ndarray, same: np.ndarray, nominal: float, rules: QualityRules
) -> tuple[float | None, float | None]:
    finite = np.isfinite(v)
    n = int(finite.sum())
    held = same & finite
    if n < 20 or held.sum() < max(20, rules.plateau_share * n):
        return None, None
    lo, hi = np.percentile(v[finite], [1, 99])
    span = float(hi - lo)
    if span <= 0:
        return None, None
    values = np.unique(v[held])
    tol = 1e-4 * span
    clustered = values[np.concatenate([[True], np.diff(values) > tol])]
    q = _lattice_step(clustered, few_ok=held.sum() > 0.5 * n)
    if q is None or q <= 0:
        return None, None
    return q, max(span, nominal) / q + 1.0


def _haversine_m(lat_deg: np.ndarray, lon_deg: np.ndarray) -> np.ndarray:
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    cos_lat = np.cos(lat)
    a = np.sin(np.diff(lat) / 2) ** 2 + cos_lat[1:] * cos_lat[:-1] * np.sin(np.diff(lon) / 2) ** 2
    return 2.0 * _EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


def _minute_fields(m) -> tuple[int, float, float, str | None, str | None]:
    get = m.get if isinstance(m, Mapping) else lambda k, d=None: getattr(m, k, d)
    t0 = float(get("t_start_s"))
    t1 = get("t_end_s")
    return int(get("index", 0)), t0, float(t1) if t1 is not None else t0 + 60.0, get("leaf"), get("reason")


# ------------------------------------------------------------------------------------------------- checks
class _Findings:
    def __init__(self) -> None:
        self.items: list[Finding] = []
        self.unchecked: list[str] = []

    def add(self, grade: str, check: str, signal: str | None, text: str) -> None:
        self.items.append(Finding(grade, check, signal, text))

    def skip(self, text: str) -> None:
        self.unchecked.append(text)


@dataclass(frozen=True)
class _Motion:
    """Where the car moves (speed > ``moving_mps``), as every signal's stuck check reads it."""

    moving: np.ndarray  # the sample moves
    moving_on: np.ndarray  # the sample and the one before it move
    moving_s: float  # time between two moving samples [s]


def _motion(t: np.ndarray, speed: np.ndarray, rules: QualityRules) -> _Motion:
    moving = np.isfinite(speed) & (speed > rules.moving_mps)
    moving_on = moving & np.concatenate([[False], moving[:-1]])
    moving_s = float(np.sum(np.diff(t)[moving[1:] & moving[:-1]])) if t.size > 1 else 0.0
    return _Motion(moving, moving_on, moving_s)


def _stuck(
    name: str,
    v: np.ndarray,
    t: np.ndarray,
    speed: np.ndarray,
    rpm,
    gps,
    starts: np.ndarray,
    rules: QualityRules,
    motion: _Motion,
) -> tuple[float, float, list[tuple[float, float]]]:
    """Longest stuck stretch [s], share of the moving time in stretches ≥ ``stuck_s``, and those stretches."""
    same = np.zeros(v.size, dtype=bool)
    same[1:] = (v[1:] == v[:-1]) & np.isfinite(v[1:])
    same[starts] = False
    if name == "fuel_rate_lps":
        same &= v != 0.0
    # a run of k "same" flags spans k + 1 samples: the run's first sample is the one before it
    cand = same & motion.moving_on
    a, b = _runs(cand)
    longest, stretches = 0.0, []
    shortest = min(5.0, rules.stuck_s)  # shorter constant stretches are not examined (nor reported)
    durations = t[b - 1] - t[a - 1]
    examined = np.flatnonzero(durations >= shortest)  # most runs are a few samples: not looped over
    for i0, i1, dur in zip(a[examined] - 1, b[examined], durations[examined].tolist(), strict=True):
        if dur <= longest and dur < rules.stuck_s:
            continue
        window = slice(i0, i1)
        if name == "speed_mps":
            evidence = []
            if rpm is not None and np.isfinite(rpm[window]).sum() > 2:
                r = rpm[window][np.isfinite(rpm[window])]
                evidence.append(
                    np.percentile(r, 95) - np.percentile(r, 5) > rules.stuck_rpm_spread * np.median(r)
                )
            if gps is not None and np.isfinite(gps[window]).sum() > 2:
                g = gps[window][np.isfinite(gps[window])]
                evidence.append(np.ptp(g) > rules.stuck_evidence_mps)
            changes = any(evidence) if evidence else True
        else:
            s = speed[window]
            changes = np.ptp(s[np.isfinite(s)]) > rules.stuck_evidence_mps
        if not changes:
            continue
        longest = max(longest, dur)
        if dur >= rules.stuck_s:
            stretches.append((float(t[i0]), float(t[i1 - 1])))
    stuck_time = sum(e - s for s, e in stretches)
    moving_s = motion.moving_s
    return longest, (stuck_time / moving_s if moving_s > 0 else 0.0), stretches


def assess_quality(
    data: pd.DataFrame,
    *,
    fuel_source: str | None = None,
    source_rate_hz: Mapping[str, float] | None = None,
    segments: Sequence | None = None,
    vehicle_class: str = "car",
    logger_fuel_l: float | None = None,
    logger_distance_km: float | None = None,
    second_clock: tuple[Sequence[float], Sequence[float]] | None = None,
    minutes: Sequence | None = None,
    rules: QualityRules = DEFAULT_RULES,
) -> TripQuality:
    """Figures, checks and grade of a canonical trace (module docstring).

    Parameters
    ----------
    data : pandas.DataFrame
        Canonical trace indexed by ``t_s`` [s] (``app.ingest``: ``speed_mps`` and whatever else it has).
    fuel_source : str, optional
        ``TraceMeta.fuel_source`` (``obd_rate``, ``injection``, ``maf``, ``speed_density``, ``none``).
    source_rate_hz : mapping, optional
        Column → source sample rate [Hz] (``TraceMeta.signals[c]["rate_hz"]``).
    segments : sequence, optional
        Recording segments as (t_start_s, t_end_s) [s] or objects with those attributes (``TraceMeta.segments``);
        default: the one gap rule (``app.engine.segments``) on the index.
    vehicle_class : str
        A key of :data:`VEHICLE_CLASSES`.
    logger_fuel_l, logger_distance_km : float, optional
        The logger's own fuel-used [l] and distance [km] counters over the trip.
    second_clock : (array_like, array_like), optional
        Times of this trace [s] and the same instants on a second clock [s] (e.g. GNSS time).
    minutes : sequence, optional
        The trip's minute results (objects or mappings with ``index``, ``t_start_s``, ``t_end_s``, ``leaf``,
        ``reason``: ``MinuteScore`` or its ``to_dict()``).
    rules : QualityRules
    """
    if not isinstance(data, pd.DataFrame):
        raise ValueError(f"data must be a pandas DataFrame indexed by t_s, got {type(data).__name__}")
    t = np.asarray(data.index, dtype=float)
    if t.size < 2 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise ValueError("data must be indexed by t_s [s]: finite, strictly increasing, >= 2 rows")
    if "speed_mps" not in data.columns:
        raise ValueError(f"data lacks speed_mps; has {list(data.columns)}")
    if vehicle_class not in VEHICLE_CLASSES:
        raise ValueError(f"vehicle_class must be one of {sorted(VEHICLE_CLASSES)}, got {vehicle_class!r}")
    band = VEHICLE_CLASSES[vehicle_class]
    rows = _segment_rows(t, segments)
    inside = np.zeros(t.size, dtype=bool)
    for a, b in rows:
        inside[a:b] = True
    starts = rows[:, 0]
    rates = dict(source_rate_hz or {})

    columns: dict[str, np.ndarray] = {}

    def col(name: str) -> np.ndarray | None:
        """The column as floats (NaN where not a number), converted once."""
        if name not in data.columns:
            return None
        if name not in columns:
            values = data[name]
            if isinstance(values.dtype, np.dtype) and values.dtype.kind == "f":  # floats already: no parsing
                columns[name] = values.to_numpy(dtype=float)
            else:
                columns[name] = pd.to_numeric(values, errors="coerce").to_numpy(dtype=float, na_value=np.nan)
        return columns[name]

    speed = col("speed_mps")
    rpm, gps = col("rpm"), col("gps_speed_mps")
    fuel_col = next((c for c in FUEL_COLUMNS if c in data.columns), None)
    found = _Findings()
    motion = _motion(t, speed, rules)
    signals: dict[str, SignalQuality] = {}
    stuck_spans: dict[str, list[tuple[float, float]]] = {}
    gap_spans: dict[str, list[tuple[float, float]]] = {}

    for name in data.columns:
        v = col(name)
        finite = np.isfinite(v) & inside
        n = int(finite.sum())
        coverage = n / max(int(inside.sum()), 1)
        gaps, longest_gap = 0, 0.0
        spans = []
        for a, b in rows:
            ga, gb = _runs(~np.isfinite(v[a:b]))
            for i0, i1 in zip(ga + a, gb + a, strict=True):
                lo = t[i0 - 1] if i0 > a else t[i0]
                hi = t[i1] if i1 < b else t[i1 - 1]
                gaps += 1
                longest_gap = max(longest_gap, float(hi - lo))
                spans.append((float(t[i0]), float(t[i1 - 1])))
        gap_spans[name] = spans
        stuck_s = stuck_share = resolution = levels = None
        if name not in _FLAGS and n:
            if (
                name == "speed_mps"
                or name in FUEL_COLUMNS
                or (name in ENGINE_SIGNALS and name not in _NOT_STUCK)
            ):
                stuck_s, stuck_share, stuck_spans[name] = _stuck(
                    name,
                    v,
                    t,
                    speed,
                    rpm if name == "speed_mps" else None,
                    gps if name == "speed_mps" else None,
                    starts,
                    rules,
                    motion,
                )
            if name in _QUANTISED:
                same = np.zeros(v.size, dtype=bool)
                same[1:] = v[1:] == v[:-1]
                same[starts] = False
                resolution, levels = _quantisation(v, same, NOMINAL_SPAN.get(name, 0.0), rules)
        vals = v[finite]
        signals[name] = SignalQuality(
            name=name,
            n=n,
            coverage=float(coverage),
            gaps=gaps,
            longest_gap_s=longest_gap,
            rate_hz=float(rates[name]) if name in rates and rates[name] is not None else None,
            min=float(vals.min()) if n else None,
            max=float(vals.max()) if n else None,
            stuck_s=stuck_s,
            stuck_share=stuck_share,
            resolution=resolution,
            levels=levels,
        )

    _grade_signals(signals, fuel_col, fuel_source, stuck_spans, rpm, rules, found, bool(rates))
    checks: dict[str, dict[str, Any]] = {}
    checks["fuel"] = _check_fuel(
        t,
        speed,
        rpm,
        col(fuel_col) if fuel_col else None,
        fuel_col,
        rows,
        band,
        vehicle_class,
        logger_fuel_l,
        rules,
        found,
    )
    checks["speed_vs_gps"] = _check_gps_speed(t, speed, gps, rows, rules, found)
    checks["clock"] = _check_clock(
        t,
        speed,
        gps,
        col("lat_deg"),
        col("lon_deg"),
        col("odometer_km"),
        rows,
        logger_distance_km,
        second_clock,
        rules,
        found,
    )
    seg_spans = tuple((float(t[a]), float(t[b - 1])) for a, b in rows)
    checks["segments"] = {
        "status": "ok",
        "n": len(seg_spans),
        "recorded_s": float(sum(e - s for s, e in seg_spans)),
        "paused_s": float(sum(seg_spans[i + 1][0] - seg_spans[i][1] for i in range(len(seg_spans) - 1))),
    }
    unscored = _unscored(minutes, t, signals, gap_spans, stuck_spans, seg_spans, fuel_col) if minutes else ()
    if minutes is None:
        found.skip("minutes: no minute results given")
    order = {g: i for i, g in enumerate(GRADES)}
    findings = sorted(found.items, key=lambda f: -order[f.grade])
    grade = findings[0].grade if findings else "A"
    return TripQuality(
        grade=grade,
        reasons=tuple(f"{f.grade}: {f.text}" for f in findings),
        findings=tuple(findings),
        signals=signals,
        checks=checks,
        segments=seg_spans,
        unscored=tuple(unscored),
        unchecked=tuple(found.unchecked),
    )


def _grade_signals(
    signals, fuel_col, fuel_source, stuck_spans, rpm, rules: QualityRules, found: _Findings, have_rates: bool
) -> None:
    if fuel_col is None:
        found.add(
            "D",
            "missing",
            None,
            "no fuel signal (fuel rate or fuel metering): no minute can be compared with the eco-driver",
        )
    if "rpm" not in signals:
        found.add(
            "B",
            "missing",
            "rpm",
            "no engine speed (rpm): the thesis fuel models and the driver's fuel effects cannot be used",
        )
    if "gas_pedal_pct" not in signals:
        found.add(
            "B",
            "missing",
            "gas_pedal_pct",
            "no accelerator pedal position: the thesis fuel models "
            "(42, 46) and the driver's fuel effects cannot be used",
        )
    if fuel_source == "speed_density":
        found.add(
            "C",
            "fuel_source",
            fuel_col,
            "fuel estimated from manifold pressure (speed density) with a "
            "volumetric efficiency not calibrated for this engine: about ±15 % on the litres",
        )
    elif fuel_source == "maf":
        found.add(
            "B",
            "fuel_source",
            fuel_col,
            "fuel estimated from the mass air flow (λ and trims assumed where "
            "not logged): a few per cent on the litres",
        )
    if not have_rates:
        found.skip("source rates: not given")
    core = ["speed_mps"] + ([fuel_col] if fuel_col else [])
    engine = [c for c in ENGINE_SIGNALS if c in signals and c not in core]
    for name in core + engine:
        s = signals[name]
        is_core = name in core
        cov_text = f"{name} has a value in {_pct(s.coverage)} of the recorded time ({s.gaps} gaps, the longest {s.longest_gap_s:.0f} s)"
        if is_core and s.coverage < rules.coverage_d:
            found.add("D", "coverage", name, cov_text)
        elif is_core and s.coverage < rules.coverage_c:
            found.add("C", "coverage", name, cov_text)
        elif not is_core and s.coverage < rules.engine_coverage_b:
            found.add("B", "coverage", name, cov_text)
        if s.rate_hz is not None:
            rate_text = f"{name} is sampled at {s.rate_hz:.2g} Hz"
            if is_core and s.rate_hz < rules.rate_c_hz:
                found.add("C", "rate", name, rate_text)
            elif is_core and s.rate_hz < rules.rate_b_hz:
                found.add("B", "rate", name, rate_text + " (the thesis works at 1 Hz)")
            elif not is_core and s.rate_hz < rules.engine_rate_b_hz:
                found.add("B", "rate", name, rate_text)
        quantised = s.levels is not None and s.levels < rules.min_levels
        if s.stuck_s is not None and s.stuck_s >= rules.stuck_s and not quantised:  # coarse steps hold long
            spans = stuck_spans.get(name, [])
            where = ", ".join(f"{a:.0f}–{b:.0f} s" for a, b in spans[:3]) + (" …" if len(spans) > 3 else "")
            text = (
                f"{name} does not change for {s.stuck_s:.0f} s while the car moves ({where}; "
                f"{_pct(s.stuck_share)} of the moving time): a stuck signal"
            )
            if name == "speed_mps":
                found.add("D" if s.stuck_share >= rules.stuck_speed_share_d else "C", "stuck", name, text)
            elif is_core or name == "rpm":
                found.add("C", "stuck", name, text)
            else:
                found.add("B", "stuck", name, text)
        if quantised:
            text = (
                f"{name} is quantised: steps of {s.resolution:.3g} give only {s.levels:.0f} values over its "
                f"range (the trip's {s.min:.3g} … {s.max:.3g})"
            )
            found.add("C" if is_core else "B", "quantised", name, text)


def _check_fuel(
    t,
    speed,
    rpm,
    fuel,
    fuel_col,
    rows,
    band: FuelPlausibility,
    vehicle_class,
    logger_fuel_l,
    rules: QualityRules,
    found: _Findings,
) -> dict[str, Any]:
    out: dict[str, Any] = {"status": "ok", "vehicle_class": vehicle_class}
    if fuel is None or fuel_col != "fuel_rate_lps":
        why = (
            "no fuel signal"
            if fuel is None
            else "fuel given in mg per injection only (litres need cylinders and density)"
        )
        found.skip(f"fuel plausibility: {why}")
        out["status"] = "unchecked"
        return out
    dt = np.concatenate([np.diff(t), [0.0]])
    idle = np.isfinite(speed) & (speed < rules.idle_speed_mps) & np.isfinite(fuel) & (fuel > 0)
    if rpm is not None:
        idle &= np.isfinite(rpm) & (rpm > 300.0)
    idle_s = float(dt[idle].sum())
    out["idle_s"] = idle_s
    if idle_s >= rules.min_idle_s:
        idle_lph = float(np.median(fuel[idle]) * 3600.0)
        out["idle_lph"] = idle_lph
        lo, hi = band.idle_lph
        if not lo <= idle_lph <= hi:
            found.add(
                "C",
                "fuel",
                fuel_col,
                f"idle fuel rate {idle_lph:.2f} l/h is outside the {lo:g}–{hi:g} l/h "
                f"of a {vehicle_class} engine: a wrong unit or a faulty fuel signal",
            )
    else:
        found.skip(f"idle fuel rate: {idle_s:.0f} s of idling (< {rules.min_idle_s:g} s)")
    litres = _integral(t, fuel, rows)
    km = _integral(t, speed, rows) / 1000.0
    out["fuel_l"], out["distance_km"] = litres, km
    if km >= rules.min_distance_km:
        per100 = 100.0 * litres / km
        out["l_per_100km"] = per100
        lo, hi = band.l_per_100km
        if not lo <= per100 <= hi:
            found.add(
                "C",
                "fuel",
                fuel_col,
                f"{per100:.1f} l/100 km over the trip is outside the {lo:g}–{hi:g} "
                f"l/100 km of a {vehicle_class}: a wrong unit or a faulty fuel signal",
            )
    else:
        found.skip(f"l/100 km: {km:.2f} km driven (< {rules.min_distance_km:g} km)")
    if logger_fuel_l is not None and logger_fuel_l > 0:
        rel = litres / float(logger_fuel_l) - 1.0
        out["logger_fuel_l"], out["fuel_vs_counter"] = float(logger_fuel_l), rel
        text = (
            f"∫ fuel rate = {litres:.3f} l against the logger's own fuel counter {logger_fuel_l:.3f} l "
            f"({100 * rel:+.1f} %)"
        )
        if abs(rel) > rules.counter_c:
            found.add("C", "fuel_counter", fuel_col, text)
        elif abs(rel) > rules.counter_b:
            found.add("B", "fuel_counter", fuel_col, text)
    else:
        found.skip("fuel counter: the logger's fuel-used counter is not given")
    if any(f.check in ("fuel", "fuel_counter") for f in found.items):
        out["status"] = "fault"
    return out


def _check_gps_speed(t, speed, gps, rows, rules: QualityRules, found: _Findings) -> dict[str, Any]:
    if gps is None:
        found.skip("OBD speed against GPS speed: no GPS speed")
        return {"status": "unchecked"}
    both = (
        np.isfinite(speed)
        & np.isfinite(gps)
        & (speed > rules.gps_min_speed_mps)
        & (gps > rules.gps_min_speed_mps)
    )
    if both.sum() < 30:
        found.skip("OBD speed against GPS speed: too few moving samples with both")
        return {"status": "unchecked"}
    ratio = float(speed[both].sum() / gps[both].sum())
    dt = float(np.median(np.diff(t)))
    x, y = _uniform(t, speed, dt), _uniform(t, gps, dt)
    lags, r, _ = lagged_correlation(x, y, min_overlap=30)
    near = np.abs(lags * dt) <= 10.0
    lags, r = lags[near], r[near]
    lag_s = float(lags[np.nanargmax(r)] * dt) if np.isfinite(r).any() else math.nan
    out = {
        "status": "ok",
        "ratio": ratio,
        "lag_s": lag_s,
        "correlation": float(np.nanmax(r)) if np.isfinite(r).any() else None,
    }
    off = ratio - 1.0
    text = f"OBD speed reads {100 * off:+.1f} % against the GPS speed"
    if abs(off) > rules.gps_speed_c:
        found.add("C", "speed_vs_gps", "speed_mps", text)
    elif abs(off) > rules.gps_speed_b:
        found.add("B", "speed_vs_gps", "speed_mps", text)
    if math.isfinite(lag_s) and abs(lag_s) > rules.gps_lag_b_s:
        found.add(
            "B",
            "speed_vs_gps",
            "speed_mps",
            f"OBD speed lags the GPS speed by {lag_s:+.1f} s (a logger delay: accelerations are shifted)",
        )
    if any(f.check == "speed_vs_gps" for f in found.items):
        out["status"] = "fault"
    return out


def _check_clock(
    t,
    speed,
    gps,
    lat,
    lon,
    odometer,
    rows,
    logger_distance_km,
    second_clock,
    rules: QualityRules,
    found: _Findings,
) -> dict[str, Any]:
    out: dict[str, Any] = {"status": "unchecked"}
    checked = False
    if second_clock is not None:
        ts, ref = (np.asarray(x, dtype=float) for x in second_clock)
        ok = np.isfinite(ts) & np.isfinite(ref)
        if ts.shape != ref.shape or ok.sum() < 2 or np.ptp(ts[ok]) <= 0:
            raise ValueError(
                "second_clock must be two arrays of one shape with at least 2 distinct finite times"
            )
        slope, offset = np.polyfit(ts[ok], ref[ok], 1)
        drift = float(1.0 / slope - 1.0)  # > 0: this clock runs fast against the second one
        resid = ref[ok] - (slope * ts[ok] + offset)
        out.update(drift=drift, offset_s=float(offset), jump_s=float(np.max(np.abs(resid))))
        text = f"the clock runs {100 * drift:+.2f} % against the second clock"
        if abs(drift) > rules.clock_c:
            found.add("C", "clock", None, text)
        elif abs(drift) > rules.clock_b:
            found.add("B", "clock", None, text)
        checked = True
    if lat is not None and lon is not None:
        v = gps if gps is not None else speed
        moving = np.isfinite(v) & (v > rules.gps_min_speed_mps) & np.isfinite(lat) & np.isfinite(lon)
        path = 0.0
        for a, b in rows:
            d = _haversine_m(lat[a:b], lon[a:b])
            ok = moving[a : b - 1] & moving[a + 1 : b] & np.isfinite(d)
            path += float(d[ok].sum())
        integ = _integral(t, v, rows, keep=moving)
        if path >= 1000.0 * rules.min_track_km:
            rel = integ / path - 1.0
            out.update(track_km=path / 1000.0, speed_km=integ / 1000.0, track_ratio=integ / path)
            source = "GPS speed" if gps is not None else "speed"
            text = f"∫ {source} dt = {integ / 1000:.2f} km against the GPS track's {path / 1000:.2f} km ({100 * rel:+.1f} %): the clock drifts"
            b_lim, c_lim = (
                (rules.track_b, rules.track_c) if gps is not None else (rules.odometer_b, rules.odometer_c)
            )
            if abs(rel) > c_lim:
                found.add("C", "clock", None, text)
            elif abs(rel) > b_lim:
                found.add("B", "clock", None, text)
            checked = True
    km_counter = None
    if odometer is not None and np.isfinite(odometer).sum() >= 2:
        odo = odometer[np.isfinite(odometer)]
        steps = np.diff(odo)
        resolution = float(np.min(steps[steps > 0])) if (steps > 0).any() else math.inf
        if odo[-1] - odo[0] >= 20 * resolution:
            km_counter, what = float(odo[-1] - odo[0]), "odometer"
    if km_counter is None and logger_distance_km is not None and logger_distance_km > 0:
        km_counter, what = float(logger_distance_km), "logger's distance counter"
    if km_counter is not None:
        km = _integral(t, speed, rows) / 1000.0
        rel = km / km_counter - 1.0
        out.update(counter_km=km_counter, speed_km=km, counter_ratio=km / km_counter)
        text = (
            f"∫ speed dt = {km:.2f} km against the {what}'s {km_counter:.2f} km ({100 * rel:+.1f} %): "
            "a drifting clock or a speed bias"
        )
        if abs(rel) > rules.odometer_c:
            found.add("C", "clock", None, text)
        elif abs(rel) > rules.odometer_b:
            found.add("B", "clock", None, text)
        checked = True
    if not checked:
        found.skip("clock: no second clock, GPS track, odometer or distance counter")
    else:
        out["status"] = "fault" if any(f.check == "clock" for f in found.items) else "ok"
    return out


def _unscored(minutes, t, signals, gap_spans, stuck_spans, seg_spans, fuel_col) -> list[UnscoredMinute]:
    out = []
    watched = [
        c for c in ("speed_mps", fuel_col, "rpm", "gas_pedal_pct", "leader_gap_m") if c and c in signals
    ]
    for m in minutes:
        index, t0, t1, leaf, reason = _minute_fields(m)
        if leaf != "unscored":
            continue
        issues = []
        recorded = sum(max(0.0, min(b, t1) - max(a, t0)) for a, b in seg_spans)
        if recorded < 0.8 * (t1 - t0):
            issues.append(f"only {recorded:.1f} s of the minute recorded")
        if fuel_col is None:
            issues.append("no fuel signal in the trace")
        for name in watched:
            gaps = [(a, b) for a, b in gap_spans.get(name, []) if a < t1 and b >= t0]
            missing = sum(min(b, t1) - max(a, t0) for a, b in gaps)
            if missing >= 1.0:
                issues.append(f"{name} missing for {missing:.0f} s")
            if any(a < t1 and b >= t0 for a, b in stuck_spans.get(name, [])):
                issues.append(f"{name} stuck")
        for (_, a1), (b0, _) in itertools.pairwise(seg_spans):
            if a1 < t1 and b0 > t0:
                issues.append(f"recording paused {a1:.0f}–{b0:.0f} s")
        out.append(UnscoredMinute(index, t0, t1, reason, tuple(issues)))
    return out
