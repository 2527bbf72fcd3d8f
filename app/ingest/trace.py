"""Canonical trace: what every reader produces, and the one place that validates and grids it.

Readers hand over :class:`RawSignals` — source samples per canonical signal, already in SI units —
and :func:`canonicalise` turns them into a :class:`Trace`:

1. time repair per clock: small jitter (a step back of at most ``jitter_s``) and repeated time
   stamps are sorted and de-duplicated and reported; a larger step back is a 422
   ``non-monotonic-time`` naming the line or frame;
2. physical validation, vectorised (``LIMITS``: negative speed, RPM outside 0..10,000, negative fuel
   rate, coordinates off the globe, nothing finite at all): a speed out of range is a 422, any other
   signal loses its samples out of range (reported; left out when most are); no usable vehicle speed
   (``speed_mps``, else ``gps_speed_mps``) is a 422 ``no-speed``;
3. the time grid: a table whose columns share one clock keeps that clock; asynchronous per-signal
   samples (CAN, Car Scanner) go on a regular grid (default 10 Hz). Continuous signals are linearly
   interpolated between two samples no further apart than the signal's maximum gap, flags are held
   for at most that gap; beyond it the value is NaN. The maximum gap of a signal is
   ``max(max_gap_s, 2.5 * its median sampling interval)`` (default ``max_gap_s`` 5 s: phone OBD
   apps poll each PID every 0.3-5 s), recorded in ``meta.grid``;
4. recording segments (the one rule, :mod:`app.engine.segments`): a pause of the clock (logger left on in
   a parked car, ignition off, lost link) longer than ``g = max(max_gap_s, 2.5 * median step)`` starts a
   new segment. The clock is the rows' time of a shared-clock table, else the source times of
   ``speed_mps`` (the union of all signals' times without a speed): a stretch where the speed has no
   source sample within its maximum gap is a pause. A segment spans its clock samples, and the samples of
   the other signals up to ``g`` beyond them (never past the middle of the pause: one polling round stays
   together); the first and last segments reach the trace's first and last samples. The grid has points
   inside segments only (the index keeps the jump, no NaN rows fill a pause), no signal is interpolated
   or held from one segment into the next, and ``meta.segments`` lists them (:class:`Segment`, times
   relative to the trip start like the index); ``meta.grid["segment_gap_s"]`` is ``g``;
5. metadata: per-signal source statistics, missing core signals, duration, distance (trapezoidal
   integral of ``speed_mps``) and fuel (trapezoidal integral of ``fuel_rate_lps``), each the sum over
   the segments of the integral of the source samples inside the segment: nothing across a pause.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from datetime import datetime
from itertools import pairwise

import numpy as np
import pandas as pd

from app.engine.segments import DEFAULT_MAX_GAP_S, max_gap_of, segments_and_gap_of
from app.ingest.errors import bad_content
from app.ingest.fuel import derive_fuel_rate
from app.ingest.grade import derive_grade
from app.ingest.units import CORE_SIGNALS, FLAG_COLUMNS

DEFAULT_GRID_HZ = 10.0
#: (low, high, code) physical limits per canonical column, checked on the source samples (:func:`_validate`):
#: the vehicle speed out of range rejects the file; any other signal loses the samples out of range.
LIMITS: dict[str, tuple[float, float, str]] = {
    "speed_mps": (0.0, 125.0, "speed-out-of-range"),
    "gps_speed_mps": (0.0, 125.0, "speed-out-of-range"),
    "rpm": (0.0, 10_000.0, "rpm-out-of-range"),
    "fuel_rate_lps": (0.0, 0.1, "fuel-rate-out-of-range"),
    "fuel_mg_per_injection": (0.0, 1000.0, "fuel-out-of-range"),
    "lat_deg": (-90.0, 90.0, "latitude-out-of-range"),
    "lon_deg": (-180.0, 180.0, "longitude-out-of-range"),
    "gas_pedal_pct": (0.0, 100.0, "pedal-out-of-range"),
    "throttle_pct": (0.0, 100.0, "throttle-out-of-range"),
    "fuel_level_pct": (0.0, 100.0, "fuel-level-out-of-range"),
    "coolant_c": (-40.0, 215.0, "coolant-out-of-range"),
    "grade_rad": (-0.5, 0.5, "grade-out-of-range"),
    "altitude_m": (-500.0, 9000.0, "altitude-out-of-range"),
}
#: Out-of-range fraction of a signal's samples above which the signal is left out rather than thinned.
MOSTLY_OUT_OF_RANGE = 0.5
_NEGATIVE_CODES = {
    "speed_mps": "negative-speed",
    "gps_speed_mps": "negative-speed",
    "rpm": "rpm-out-of-range",
}


@dataclass(frozen=True)
class Segment:
    """A stretch of continuous recording (module docstring, step 4).

    ``t_start_s`` and ``t_end_s`` [s from the trip start, like the index] are its first and last rows;
    ``distance_km`` [km] and ``fuel_l`` [l] are the integrals of the speed and fuel-rate source samples
    inside it (None without a speed or fuel-rate signal).
    """

    t_start_s: float
    t_end_s: float
    distance_km: float | None
    fuel_l: float | None

    def to_dict(self) -> dict[str, float | None]:
        """JSON-ready form ``{t_start_s, t_end_s, distance_km, fuel_l}``."""
        return asdict(self)


@dataclass(frozen=True)
class TraceMeta:
    """What a trace is and how it was read.

    ``signals`` holds statistics of the SOURCE samples per canonical signal:
    ``{"n": int, "rate_hz": float, "min": float, "max": float}``; ``grid`` describes the time grid
    (``method``, ``dt_s`` [s], ``max_gap_s`` [s] per signal, ``segment_gap_s`` [s]); ``segments`` the
    stretches of continuous recording (:class:`Segment`): ``distance_km`` and ``fuel_l`` are their sums.
    """

    source_format: str
    started_at: datetime | None
    sample_rate_hz: float
    signals: dict[str, dict[str, float]]
    missing: list[str]
    duration_s: float
    distance_km: float | None
    fuel_l: float | None
    problems: list[str]
    grid: dict[str, object]
    filename: str | None = None
    extra: dict[str, object] = field(default_factory=dict)
    segments: tuple[Segment, ...] = ()
    #: where the fuel figure comes from, one of ``app.ingest.fuel.FUEL_SOURCES``
    fuel_source: str = "none"
    #: where the road grade comes from, one of ``app.ingest.grade.GRADE_SOURCES``
    grade_source: str = "none"

    def to_dict(self) -> dict[str, object]:
        """JSON-ready form (datetime as ISO 8601)."""
        out = asdict(self)
        out["started_at"] = self.started_at.isoformat() if self.started_at else None
        return out


@dataclass(frozen=True)
class Trace:
    """A canonical trace: ``data`` indexed by ``t_s`` [s from trip start], SI columns; ``meta``."""

    data: pd.DataFrame
    meta: TraceMeta


@dataclass(frozen=True)
class Signal:
    """Source samples of one canonical signal: times ``t_s`` [s], values in SI, source rows."""

    t_s: np.ndarray
    values: np.ndarray
    rows: np.ndarray


@dataclass
class RawSignals:
    """A reader's output before canonicalisation.

    ``shared_clock`` is True when every signal was sampled at the same instants (a table); the
    trace then keeps that clock unless a grid rate is requested. ``locate(row)`` turns a source row
    number into words for error messages ("trip.csv line 17", "frame 1234").
    """

    source_format: str
    signals: dict[str, Signal]
    locate: Callable[[int], str]
    shared_clock: bool = False
    started_at: datetime | None = None
    problems: list[str] = field(default_factory=list)
    extra: dict[str, object] = field(default_factory=dict)


def _repair_time(
    t: np.ndarray, rows: np.ndarray, locate: Callable[[int], str], what: str, jitter_s: float | None
):
    """Index that sorts and de-duplicates ``t`` (None if already strictly increasing), and notes."""
    bad = ~np.isfinite(t)
    if bad.any():
        raise bad_content(
            "bad-time",
            f"time of {what} is missing or not a number",
            location=locate(int(rows[np.argmax(bad)])),
        )
    step = np.diff(t)
    if step.size == 0 or (step > 0).all():
        return None, []
    notes = []
    back = step < 0
    if back.any():
        forward = step[step > 0]
        tol = (
            jitter_s
            if jitter_s is not None
            else max(2.0 * float(np.median(forward)) if forward.size else 0.0, 1e-3)
        )
        big = step < -tol
        if big.any():
            i = int(np.argmax(big)) + 1
            raise bad_content(
                "non-monotonic-time",
                f"time of {what} goes back by {-step[i - 1]:.6g} s (from {t[i - 1]:.6g} to {t[i]:.6g}); "
                f"only jitter up to {tol:.3g} s is repaired",
                location=locate(int(rows[i])),
            )
        notes.append(
            f"{what}: time went backwards {int(back.sum())} times by at most {-step.min():.3g} s; samples re-ordered"
        )
    order = np.argsort(t, kind="stable")
    ts = t[order]
    keep = np.ones(ts.size, dtype=bool)
    keep[1:] = ts[1:] != ts[:-1]
    n_dup = int((~keep).sum())
    if n_dup:
        notes.append(f"{what}: {n_dup} samples with a repeated time stamp dropped (first kept)")
    return order[keep], notes


def _validate(
    signals: Mapping[str, Signal], locate: Callable[[int], str], *, shared_clock: bool
) -> tuple[dict[str, Signal], list[str]]:
    """The physical limits (``LIMITS``) on the source samples; returns the signals kept and the notes.

    The speed — ``speed_mps``, or ``gps_speed_mps`` when it is the only one — out of range is a 422 naming the
    first such sample. Any other signal loses its samples out of range (NaN on a shared clock, removed from
    asynchronous samples), reported with their count and the first location; a signal with more than
    ``MOSTLY_OUT_OF_RANGE`` of its samples out of range is left out.
    """
    strict = "speed_mps" if "speed_mps" in signals else "gps_speed_mps"
    kept: dict[str, Signal] = {}
    notes: list[str] = []
    for name, sig in signals.items():
        limits = LIMITS.get(name)
        if limits is None:
            kept[name] = sig
            continue
        low, high, code = limits
        values = sig.values.astype(np.float64, copy=False)
        with np.errstate(invalid="ignore"):
            below = values < low
            above = values > high
        out = below | above
        if not out.any():
            kept[name] = sig
            continue
        first = int(np.argmax(below)) if below.any() else int(np.argmax(above))
        side, limit = ("below", low) if below[first] else ("above", high)
        what = f"{name} = {values[first]:.6g} is {side} the physical limit {limit:g}"
        where = locate(int(sig.rows[first]))
        if name == strict:
            raise bad_content(_NEGATIVE_CODES.get(name, code) if below[first] else code, what, location=where)
        n_out, n = int(out.sum()), int(np.isfinite(values).sum())
        first = int(np.argmax(out))
        summary = f"{name}: {n_out} of {n} samples outside {low:g}..{high:g}, the first {values[first]:.6g} ({locate(int(sig.rows[first]))})"
        if n_out > MOSTLY_OUT_OF_RANGE * n:
            notes.append(f"{summary}: left out")
        elif shared_clock:
            notes.append(f"{summary}: set to NaN")
            kept[name] = Signal(sig.t_s, np.where(out, np.nan, values), sig.rows)
        else:
            notes.append(f"{summary}: dropped")
            keep = ~out
            kept[name] = Signal(sig.t_s[keep], values[keep], sig.rows[keep])
    return kept, notes


def _stats(t: np.ndarray, v: np.ndarray) -> dict[str, float]:
    ok = np.isfinite(v)
    n = int(np.count_nonzero(ok))
    if n == 0:
        return {"n": 0, "rate_hz": 0.0, "min": float("nan"), "max": float("nan")}
    if n == v.size:
        first, last, lo, hi = 0, v.size - 1, v.min(), v.max()
    else:
        first, last = int(np.argmax(ok)), v.size - 1 - int(np.argmax(ok[::-1]))
        lo, hi = np.nanmin(v), np.nanmax(v)
    span = float(t[last] - t[first])
    return {"n": n, "rate_hz": (n - 1) / span if span > 0 else 0.0, "min": float(lo), "max": float(hi)}


def _integral(t: np.ndarray, v: np.ndarray, max_gap_s: float = np.inf) -> float:
    """Trapezoidal integral over consecutive samples both finite and at most ``max_gap_s`` apart."""
    if t.size < 2:
        return 0.0
    step = np.diff(t)
    seg = 0.5 * (v[1:] + v[:-1]) * step
    ok = np.isfinite(seg) & (step <= max_gap_s)
    return float(seg[ok].sum())


def _onto(grid: np.ndarray, t: np.ndarray, v: np.ndarray, gap: float, hold: bool) -> np.ndarray:
    """Samples ``(t, v)`` on ``grid``: linear between two samples at most ``gap`` apart (``hold``: the last
    sample held for at most ``gap``), exact at a sample, NaN elsewhere."""
    if t.size == 0:
        return np.full(grid.shape, np.nan)
    i = np.searchsorted(t, grid, side="right") - 1
    valid = i >= 0
    ic = np.clip(i, 0, t.size - 1)
    age = grid - t[ic]
    if hold:
        ok = valid & (age <= gap)
        return np.where(ok, v[ic], np.nan)
    j = np.clip(ic + 1, 0, t.size - 1)
    span = t[j] - t[ic]
    inside = valid & (j > ic) & (span <= gap)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(inside, age / np.where(span > 0, span, 1.0), 0.0)
    res = np.where(inside, v[ic] + w * (v[j] - v[ic]), np.nan)
    exact = valid & (age == 0.0)
    return np.where(exact, v[ic], res)


def resample(
    signals: Mapping[str, Signal],
    dt_s: float,
    max_gap_s: float,
    spans: Sequence[tuple[float, float]] | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, float]]:
    """Put asynchronous signals on one regular grid per recording segment.

    Parameters
    ----------
    signals : mapping of name to Signal with strictly increasing ``t_s`` [s] and finite values.
    dt_s : grid step [s].
    max_gap_s : smallest maximum gap [s]; each signal's gap is ``max(max_gap_s, 2.5 * median step)``
        (``app.engine.segments.max_gap_of``).
    spans : (first, last) times [s, absolute] of the recording segments, in order (default: one from the
        first to the last sample). Each gets the grid ``first + k * dt_s`` up to ``last`` from its own
        samples only: nothing is interpolated or held from one segment into the next, and no grid point
        falls between two segments.

    Returns the grid times [s, absolute like the input], the gridded values, and the gap used per signal.
    """
    if spans is None:
        spans = [
            (min(float(s.t_s[0]) for s in signals.values()), max(float(s.t_s[-1]) for s in signals.values()))
        ]
    grids = [_span_grid(lo, hi, dt_s) for lo, hi in spans]
    grid = np.concatenate(grids)
    out: dict[str, np.ndarray] = {}
    gaps: dict[str, float] = {}
    for name, sig in signals.items():
        t, v = sig.t_s, sig.values.astype(np.float64)
        gap = max_gap_of(t, max_gap_s)
        gaps[name] = gap
        hold = name in FLAG_COLUMNS or t.size == 1
        pieces = []
        for (lo, hi), g in zip(spans, grids, strict=True):
            a, b = np.searchsorted(t, lo, side="left"), np.searchsorted(t, hi, side="right")
            pieces.append(_onto(g, t[a:b], v[a:b], gap, hold))
        out[name] = pieces[0] if len(pieces) == 1 else np.concatenate(pieces)
    return grid, out, gaps


def _span_grid(lo: float, hi: float, dt_s: float) -> np.ndarray:
    """The grid ``lo + k * dt_s`` [s] up to ``hi`` of one recording segment."""
    return lo + dt_s * np.arange(int(np.floor((hi - lo) / dt_s + 1e-9)) + 1)


def _segment_spans(
    clock: np.ndarray, signals: Mapping[str, Signal], max_gap_s: float
) -> tuple[list[tuple[float, float]], float]:
    """(first, last) source time [s, absolute] of each recording segment of ``clock``, and the gap g [s].

    A segment holds its clock samples and every signal's samples up to g beyond them, but none past the
    middle of the pause (a sample exactly there stays with the earlier segment); the first and the last
    segment reach the trace's first and last samples (module docstring, step 4).
    """
    bounds, gap = segments_and_gap_of(clock, max_gap_s)
    if len(bounds) == 1:
        first = min(float(s.t_s[0]) for s in signals.values())
        last = max(float(s.t_s[-1]) for s in signals.values())
        return [(first, last)], gap
    times = np.unique(np.concatenate([s.t_s for s in signals.values()]))
    spans = []
    for k, (i0, i1) in enumerate(bounds):
        lo = -np.inf if k == 0 else max(clock[i0] - gap, 0.5 * (clock[i0 - 1] + clock[i0]))
        hi = np.inf if k == len(bounds) - 1 else min(clock[i1 - 1] + gap, 0.5 * (clock[i1 - 1] + clock[i1]))
        a, b = np.searchsorted(times, lo, side="right"), np.searchsorted(times, hi, side="right")
        spans.append((float(times[a]), float(times[b - 1])))
    return spans, gap


def _column(name: str, values: np.ndarray) -> np.ndarray:
    """Flags become bool when complete (NaN marks a gap otherwise); everything else float64."""
    values = values.astype(np.float64, copy=False)
    if name in FLAG_COLUMNS and not np.isnan(values).any():
        return values != 0.0
    return values


def canonicalise(
    raw: RawSignals, *, filename: str | None = None, options: Mapping[str, object] | None = None
) -> Trace:
    """Validate, repair time, grid and describe a reader's output.

    Options: ``grid_hz`` [Hz] (default: keep a table's own clock, 10 Hz for asynchronous samples),
    ``max_gap_s`` [s] (default 5.0: the floor of each signal's interpolation gap and of the recording-gap
    rule, module docstring steps 3-4), ``jitter_s`` [s] (largest step back in time repaired; default
    twice the median sampling interval); ``fuel_type``, ``displacement_l``, ``volumetric_efficiency``,
    ``fuel_density_g_per_l``: a fuel rate derived from intake air when there is no fuel signal
    (:func:`app.ingest.fuel.derive_fuel_rate`).
    """
    opts = dict(options or {})
    grid_hz = opts.get("grid_hz")
    if grid_hz is not None and not (isinstance(grid_hz, (int, float)) and grid_hz > 0):
        raise ValueError(f"options['grid_hz'] must be a positive number [Hz], got {grid_hz!r}")
    max_gap_s = float(opts.get("max_gap_s", DEFAULT_MAX_GAP_S))
    if not max_gap_s > 0:
        raise ValueError(f"options['max_gap_s'] must be positive [s], got {max_gap_s!r}")
    jitter = opts.get("jitter_s")
    jitter_s = None if jitter is None else float(jitter)
    problems = list(raw.problems)
    locate = raw.locate

    if not raw.signals:
        raise bad_content(
            "no-signals", "no column or reading maps onto a known signal of the canonical trace"
        )

    # Drop signals with nothing finite; everything empty is an error.
    signals: dict[str, Signal] = {}
    for name, sig in raw.signals.items():
        if np.isfinite(sig.values.astype(np.float64, copy=False)).any():
            signals[name] = sig
        else:
            problems.append(f"{name}: present but never has a value; left out")
    if not signals:
        raise bad_content("all-nan", "every signal in the file is empty or not a number")

    if raw.shared_clock:
        first = next(iter(signals.values()))
        order, notes = _repair_time(first.t_s, first.rows, locate, "rows", jitter_s)
        problems += notes
        if order is not None:
            signals = {n: Signal(s.t_s[order], s.values[order], s.rows[order]) for n, s in signals.items()}
    else:
        fixed = {}
        for name, sig in signals.items():
            ok = np.isfinite(sig.values.astype(np.float64, copy=False))
            sig = Signal(sig.t_s[ok], sig.values[ok], sig.rows[ok]) if not ok.all() else sig
            order, notes = _repair_time(sig.t_s, sig.rows, locate, name, jitter_s)
            problems += notes
            fixed[name] = sig if order is None else Signal(sig.t_s[order], sig.values[order], sig.rows[order])
        signals = fixed

    timed = [s for s in signals.values() if s.t_s.size]
    if not timed or max(float(s.t_s[-1]) for s in timed) <= min(float(s.t_s[0]) for s in timed):
        where = next(iter(signals.values()))
        raise bad_content(
            "time-does-not-advance",
            "the time axis does not advance (every sample has the same time stamp): not a trip",
            location=locate(int(where.rows[0])) if where.rows.size else "time column",
        )

    signals, notes = _validate(signals, locate, shared_clock=raw.shared_clock)
    problems += notes

    fuel = derive_fuel_rate(signals, opts, shared_clock=raw.shared_clock, max_gap_s=max_gap_s)
    problems += fuel.problems
    if fuel.values is not None:
        signals["fuel_rate_lps"] = Signal(fuel.t_s, fuel.values, fuel.rows)

    stats = {
        name: _stats(sig.t_s, sig.values.astype(np.float64, copy=False)) for name, sig in signals.items()
    }

    if "speed_mps" not in signals and "gps_speed_mps" in signals:
        signals["speed_mps"] = signals["gps_speed_mps"]
        stats["speed_mps"] = dict(stats["gps_speed_mps"])
        problems.append("no vehicle speed; speed_mps taken from gps_speed_mps")
    if "speed_mps" not in signals:
        raise bad_content(
            "no-speed",
            "no usable vehicle speed (speed_mps or gps_speed_mps): a trip cannot be scored without it; "
            f"the file has {', '.join(sorted(signals)) or 'no usable signal'}",
        )

    if raw.shared_clock:
        clock = next(iter(signals.values())).t_s
    elif "speed_mps" in signals:
        clock = signals["speed_mps"].t_s
    else:
        clock = np.unique(np.concatenate([s.t_s for s in signals.values()]))
    spans, segment_gap_s = _segment_spans(clock, signals, max_gap_s)
    if raw.shared_clock and grid_hz is None:
        t_abs = clock
        columns = {n: s.values for n, s in signals.items()}
        steps = np.diff(np.round(t_abs - t_abs[0], 6))
        dt = round(float(np.median(steps)), 6) if steps.size else 0.0
        grid_desc: dict[str, object] = {"method": "source", "dt_s": dt, "max_gap_s": None}
        rows = [
            (int(np.searchsorted(t_abs, lo)), int(np.searchsorted(t_abs, hi, side="right")) - 1)
            for lo, hi in spans
        ]
    else:
        dt = 1.0 / float(grid_hz if grid_hz is not None else DEFAULT_GRID_HZ)
        t_abs, columns, gaps = resample(signals, dt, max_gap_s, spans)
        grid_desc = {"method": "linear (flags held)", "dt_s": dt, "max_gap_s": gaps}
        sizes = [_span_grid(lo, hi, dt).size for lo, hi in spans]
        firsts = np.cumsum([0, *sizes[:-1]])
        rows = [(int(a), int(a) + n - 1) for a, n in zip(firsts, sizes, strict=True)]
    grid_desc["segment_gap_s"] = segment_gap_s

    t_rel = np.round(t_abs - t_abs[0], 6)
    grade = derive_grade(columns, t_rel, rows)
    if grade.problem is not None:
        problems.append(grade.problem)
    if grade.values is not None:
        columns = {**columns, "grade_rad": grade.values}
        known = np.isfinite(grade.values)
        stats["grade_rad"] = _stats(t_abs[known], grade.values[known])
    data = pd.DataFrame({n: _column(n, v) for n, v in columns.items()}, index=pd.Index(t_rel, name="t_s"))

    present = set(data.columns)
    missing = []
    for core in CORE_SIGNALS:
        found = {
            "fuel": bool(present & {"fuel_rate_lps", "fuel_mg_per_injection"}),
            "leader": "leader_gap_m" in present,
        }.get(core, core in present)
        if not found:
            missing.append(core)
    words = {
        "speed_mps": "no vehicle speed",
        "rpm": "no engine speed (rpm)",
        "gas_pedal_pct": "no accelerator pedal position (gas_pedal_pct)",
        "fuel": "no fuel signal (fuel rate or fuel metering)",
        "leader": "no leader vehicle (radar gap)",
    }
    problems += [words[m] for m in missing]

    def source_integral(name: str) -> list[float]:
        # integrate the source samples, not the grid: exact at the edges and for any grid rate; one
        # integral per recording segment, of the samples inside it (nothing across a pause)
        sig = signals[name]
        values = sig.values.astype(np.float64, copy=False)
        gap = np.inf if grid_desc["max_gap_s"] is None else grid_desc["max_gap_s"][name]
        out = []
        for lo, hi in spans:
            a, b = np.searchsorted(sig.t_s, lo), np.searchsorted(sig.t_s, hi, side="right")
            out.append(_integral(sig.t_s[a:b], values[a:b], gap))
        return out

    n_seg = len(spans)
    seg_km = [d / 1000.0 for d in source_integral("speed_mps")] if "speed_mps" in present else [None] * n_seg
    seg_fuel = source_integral("fuel_rate_lps") if "fuel_rate_lps" in present else [None] * n_seg
    segments = tuple(
        Segment(float(t_rel[r0]), float(t_rel[r1]), km, litres)
        for (r0, r1), km, litres in zip(rows, seg_km, seg_fuel, strict=True)
    )
    if n_seg > 1:
        pauses = [b.t_start_s - a.t_end_s for a, b in pairwise(segments)]
        problems.append(
            f"recording paused {n_seg - 1} time(s) (longest {max(pauses):.0f} s, steps over "
            f"{segment_gap_s:.3g} s): {n_seg} segments; nothing is integrated or interpolated across a pause"
        )

    fuel_l = None
    if "fuel_rate_lps" in present:
        fuel_l = sum(seg_fuel)
    elif "fuel_mg_per_injection" in present:
        problems.append(
            "fuel given as mg per injection only: litres need the vehicle's cylinders and fuel density"
        )

    meta = TraceMeta(
        source_format=raw.source_format,
        started_at=raw.started_at,
        sample_rate_hz=1.0 / dt if dt > 0 else 0.0,
        signals=stats,
        missing=missing,
        duration_s=float(t_rel[-1]),
        distance_km=sum(seg_km) if "speed_mps" in present else None,
        fuel_l=fuel_l,
        problems=problems,
        grid=grid_desc,
        filename=filename,
        extra=dict(raw.extra),
        segments=segments,
        fuel_source=fuel.source,
        grade_source=grade.source,
    )
    return Trace(data=data, meta=meta)
