"""Recording segments: the stretches of a trace between pauses of its clock (the one gap rule).

A logger left on while the car is parked, an ignition-off, a paused app or a lost link leaves a jump in the
time axis. Nothing may be interpolated, smoothed, filtered, integrated or simulated across it. The rule, for
sample times t_0 < t_1 < … < t_{n−1} [s] of one clock::

    g = max(max_gap_s, 2.5 · median(t_k − t_{k−1}))      the clock's largest step inside a segment [s]
    a new segment starts at sample k   ⇔   t_k − t_{k−1} > g

with ``max_gap_s`` = 5 s by default: phone OBD apps poll each PID every 0.3–5 s, so a step up to 5 s (and up
to 2.5 sampling intervals of a slower clock) is a dropout the readers bridge; a longer one is a pause. The
same g is the largest span a signal is linearly interpolated over on the ingest grid (``app.ingest.trace``).

Who applies it to which clock:

- ``app.ingest.trace.canonicalise``: a table with one shared clock on its rows' times; asynchronous signals
  (CAN, Car Scanner) on the source times of ``speed_mps`` (a stretch where the speed has no source sample
  within its maximum gap is a pause). The trace's distance and fuel are sums over the segments, and its grid
  has points inside segments only (the index keeps the jump).
- ``app.engine.pipeline.preprocess`` on a trace's ``t_s`` index (a 10 Hz grid from ingest has a median step
  of 0.1 s, so its jumps of more than g split exactly where ingest split), unless the caller passes the
  segments ingest found.

Pure numpy, no numba: ``app.ingest`` imports it without loading the engine's kernels.
"""

from __future__ import annotations

import numpy as np

__all__ = ["DEFAULT_MAX_GAP_S", "GAP_SAMPLING_FACTOR", "max_gap_of", "segments_and_gap_of", "segments_of"]

#: Default floor of the largest step inside a segment [s] (module docstring).
DEFAULT_MAX_GAP_S = 5.0
#: Sampling intervals a step may last before it is a gap [-] (module docstring).
GAP_SAMPLING_FACTOR = 2.5


def _steps(t_s) -> tuple[np.ndarray, np.ndarray]:
    """Clock ``t_s`` as float and its steps [s], once checked."""
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"t_s must be a non-empty 1-D array of times [s], got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("t_s must be finite and strictly increasing [s]")
    step = np.diff(t)
    if np.any(step <= 0.0):
        raise ValueError("t_s must be finite and strictly increasing [s]")
    return t, step


def _check_floor(max_gap_s: float) -> None:
    if not (np.isfinite(max_gap_s) and max_gap_s > 0):
        raise ValueError(f"max_gap_s must be a positive number [s], got {max_gap_s!r}")


def _gap(step: np.ndarray, max_gap_s: float) -> float:
    if step.size == 0:
        return float(max_gap_s)
    return max(float(max_gap_s), GAP_SAMPLING_FACTOR * float(np.median(step)))


def max_gap_of(t_s, max_gap_s: float = DEFAULT_MAX_GAP_S) -> float:
    """The largest step of clock ``t_s`` inside a segment: ``max(max_gap_s, 2.5 · median step)`` [s].

    Parameters
    ----------
    t_s : array_like
        Sample times [s], strictly increasing.
    max_gap_s : float
        Floor of the gap [s], positive.
    """
    _check_floor(max_gap_s)
    return _gap(_steps(t_s)[1], max_gap_s)


def segments_of(t_s, max_gap_s: float = DEFAULT_MAX_GAP_S) -> np.ndarray:
    """Recording segments of clock ``t_s`` (module docstring): one row ``[start, stop)`` of sample indices each.

    Parameters
    ----------
    t_s : array_like
        Sample times [s], strictly increasing.
    max_gap_s : float
        Floor of the gap [s] (default 5 s).

    Returns
    -------
    numpy.ndarray
        (k, 2) int64: segment j holds samples ``start_j ≤ i < stop_j``; the rows cover ``0 … n`` in order.
    """
    return segments_and_gap_of(t_s, max_gap_s)[0]


def segments_and_gap_of(t_s, max_gap_s: float = DEFAULT_MAX_GAP_S) -> tuple[np.ndarray, float]:
    """:func:`segments_of` and :func:`max_gap_of` of clock ``t_s`` [s] in one pass over its steps.

    Returns the (k, 2) int64 segment rows and the gap g [s].
    """
    t, step = _steps(t_s)
    _check_floor(max_gap_s)
    gap = _gap(step, max_gap_s)
    starts = np.concatenate([[0], np.flatnonzero(step > gap) + 1]).astype(np.int64)
    stops = np.concatenate([starts[1:], [t.size]]).astype(np.int64)
    return np.column_stack([starts, stops]), gap
