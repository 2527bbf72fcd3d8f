"""Canonical trace: what every reader produces, and the one place that validates and grids it.

Readers hand over :class:`RawSignals` — source samples per canonical signal, already in SI units —
and :func:`canonicalise` turns them into a :class:`Trace`:

1. time repair per clock: small jitter (a step back of at most ``jitter_s``) and repeated time
   stamps are sorted and de-duplicated and reported; a larger step back is a 422
   ``non-monotonic-time`` naming the line or frame;
2. physical validation, vectorised (negative speed, RPM outside 0..10,000, negative fuel rate,
   coordinates off the globe, nothing finite at all);
3. the time grid: a table whose columns share one clock keeps that clock; asynchronous per-signal
   samples (CAN, Car Scanner) go on a regular grid (default 10 Hz). Continuous signals are linearly
   interpolated between two samples no further apart than the signal's maximum gap, flags are held
   for at most that gap; beyond it the value is NaN. The maximum gap of a signal is
   ``max(max_gap_s, 2.5 * its median sampling interval)`` (default ``max_gap_s`` 5 s: phone OBD
   apps poll each PID every 0.3-5 s), recorded in ``meta.grid``;
4. metadata: per-signal source statistics, missing core signals, duration, distance (trapezoidal
   integral of ``speed_mps``) and fuel (trapezoidal integral of ``fuel_rate_lps``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from datetime import datetime

import numpy as np
import pandas as pd

from app.ingest.errors import bad_content
from app.ingest.units import CORE_SIGNALS, FLAG_COLUMNS

DEFAULT_GRID_HZ = 10.0
DEFAULT_MAX_GAP_S = 5.0
#: (low, high, code) physical limits per canonical column, checked on the source samples.
LIMITS: dict[str, tuple[float, float, str]] = {
    "speed_mps": (0.0, 125.0, "speed-out-of-range"),
    "gps_speed_mps": (0.0, 125.0, "speed-out-of-range"),
    "rpm": (0.0, 10_000.0, "rpm-out-of-range"),
    "fuel_rate_lps": (0.0, 0.1, "fuel-rate-out-of-range"),
    "fuel_mg_per_injection": (0.0, 1000.0, "fuel-out-of-range"),
    "lat_deg": (-90.0, 90.0, "latitude-out-of-range"),
    "lon_deg": (-180.0, 180.0, "longitude-out-of-range"),
}
_NEGATIVE_CODES = {
    "speed_mps": "negative-speed",
    "gps_speed_mps": "negative-speed",
    "rpm": "rpm-out-of-range",
}


@dataclass(frozen=True)
class TraceMeta:
    """What a trace is and how it was read.

    ``signals`` holds statistics of the SOURCE samples per canonical signal:
    ``{"n": int, "rate_hz": float, "min": float, "max": float}``; ``grid`` describes the time grid
    (``method``, ``dt_s`` [s], ``max_gap_s`` [s] per signal).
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


def _validate(name: str, values: np.ndarray, rows: np.ndarray, locate: Callable[[int], str]) -> None:
    limits = LIMITS.get(name)
    if limits is None:
        return
    low, high, code = limits
    with np.errstate(invalid="ignore"):
        below = values < low
        above = values > high
    if below.any():
        i = int(np.argmax(below))
        raise bad_content(
            _NEGATIVE_CODES.get(name, code),
            f"{name} = {values[i]:.6g} is below the physical limit {low:g}",
            location=locate(int(rows[i])),
        )
    if above.any():
        i = int(np.argmax(above))
        raise bad_content(
            code,
            f"{name} = {values[i]:.6g} is above the physical limit {high:g}",
            location=locate(int(rows[i])),
        )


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


def resample(
    signals: Mapping[str, Signal], dt_s: float, max_gap_s: float
) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, float]]:
    """Put asynchronous signals on one regular grid.

    Parameters
    ----------
    signals : mapping of name to Signal with strictly increasing ``t_s`` [s] and finite values.
    dt_s : grid step [s].
    max_gap_s : smallest maximum gap [s]; each signal's gap is ``max(max_gap_s, 2.5 * median step)``.

    Returns the grid times [s, absolute like the input], the gridded values, and the gap used per signal.
    """
    t0 = min(float(s.t_s[0]) for s in signals.values())
    t1 = max(float(s.t_s[-1]) for s in signals.values())
    grid = t0 + dt_s * np.arange(int(np.floor((t1 - t0) / dt_s + 1e-9)) + 1)
    out: dict[str, np.ndarray] = {}
    gaps: dict[str, float] = {}
    for name, sig in signals.items():
        t, v = sig.t_s, sig.values.astype(np.float64)
        gap = max_gap_s
        if t.size > 1:
            gap = max(max_gap_s, 2.5 * float(np.median(np.diff(t))))
        gaps[name] = gap
        i = np.searchsorted(t, grid, side="right") - 1
        valid = i >= 0
        ic = np.clip(i, 0, t.size - 1)
        age = grid - t[ic]
        if name in FLAG_COLUMNS or t.size == 1:
            ok = valid & (age <= gap)
            res = np.where(ok, v[ic], np.nan)
        else:
            j = np.clip(ic + 1, 0, t.size - 1)
            span = t[j] - t[ic]
            inside = valid & (j > ic) & (span <= gap)
            with np.errstate(invalid="ignore", divide="ignore"):
                w = np.where(inside, age / np.where(span > 0, span, 1.0), 0.0)
            res = np.where(inside, v[ic] + w * (v[j] - v[ic]), np.nan)
            exact = valid & (age == 0.0)
            res = np.where(exact, v[ic], res)
        out[name] = res
    return grid, out, gaps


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
    ``max_gap_s`` [s] (default 5.0), ``jitter_s`` [s] (largest step back in time repaired; default
    twice the median sampling interval).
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

    for name, sig in signals.items():
        _validate(name, sig.values, sig.rows, locate)

    stats = {
        name: _stats(sig.t_s, sig.values.astype(np.float64, copy=False)) for name, sig in signals.items()
    }

    if "speed_mps" not in signals and "gps_speed_mps" in signals:
        signals["speed_mps"] = signals["gps_speed_mps"]
        stats["speed_mps"] = dict(stats["gps_speed_mps"])
        problems.append("no vehicle speed; speed_mps taken from gps_speed_mps")

    if raw.shared_clock and grid_hz is None:
        t_abs = next(iter(signals.values())).t_s
        columns = {n: s.values for n, s in signals.items()}
        steps = np.diff(np.round(t_abs - t_abs[0], 6))
        dt = round(float(np.median(steps)), 6) if steps.size else 0.0
        grid_desc: dict[str, object] = {"method": "source", "dt_s": dt, "max_gap_s": None}
    else:
        dt = 1.0 / float(grid_hz if grid_hz is not None else DEFAULT_GRID_HZ)
        t_abs, columns, gaps = resample(signals, dt, max_gap_s)
        grid_desc = {"method": "linear (flags held)", "dt_s": dt, "max_gap_s": gaps}

    t_rel = np.round(t_abs - t_abs[0], 6)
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

    def source_integral(name: str) -> float:
        # integrate the source samples, not the grid: exact at the edges and for any grid rate
        sig = signals[name]
        gap = np.inf if grid_desc["max_gap_s"] is None else grid_desc["max_gap_s"][name]
        return _integral(sig.t_s, sig.values.astype(np.float64, copy=False), gap)

    fuel_l = None
    if "fuel_rate_lps" in present:
        fuel_l = source_integral("fuel_rate_lps")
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
        distance_km=source_integral("speed_mps") / 1000.0 if "speed_mps" in present else None,
        fuel_l=fuel_l,
        problems=problems,
        grid=grid_desc,
        filename=filename,
        extra=dict(raw.extra),
    )
    return Trace(data=data, meta=meta)
