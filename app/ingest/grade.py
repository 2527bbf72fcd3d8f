"""Road grade from altitude, for a trace that logs an altitude but no grade.

Every trace says where its road grade comes from (``TraceMeta.grade_source``, one of :data:`GRADE_SOURCES`):
``logged`` a grade signal was read (a grade or slope column, a DBC signal mapped onto ``grade_rad`` such as a
GNSS/IMU logger's vehicle pitch), ``altitude`` derived here from ``altitude_m``, ``none`` no grade (the
engine then drives on a flat road).

The grade is the slope of altitude against the distance driven (``dh/ds``, ``θ = atan(dh/ds)``), fitted by
least squares to the altitude samples within ±:data:`HALF_WINDOW_M` of distance around each sample (one sample
per :data:`EVAL_STEP_S` read and fitted, the grade interpolated in time between), inside one recording segment
(never across a pause). Distance, not time: at a standstill the car's altitude does not
change, so a window in time would divide the receiver's vertical noise by nothing. The window is long because
consumer GNSS altitude carries metre-level error: a 2 m error (the CANedge logger's own reported altitude
accuracy) over the 400 m baseline is a 1 % grade error, over 100 m it would be 4 % — the size of a real
hill. Where the window does not span :data:`HALF_WINDOW_M` of distance (a segment shorter than that, a
standstill at a segment's edge) or the fit is not a road's (:data:`MAX_GRADE_RAD`), the grade is unknown
(NaN, driven as flat).

Why it matters (tests/engine/test_calibration.py, the CAN capture): the grade is the largest term of the road
load that a log without it leaves out. Over 12 km the capture's drives climb and fall 57 m; a 1 % grade is
147 N on a 1500 kg car, the size of its whole rolling resistance. The calibrated car replaying the observed
speed predicts the other drive's fuel at +9.2 % on a flat road, +3.3 % with the grade from the GNSS
altitude and +1.2 % with the logger's own pitch.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

#: Where a trace's road grade comes from (``TraceMeta.grade_source``).
GRADE_SOURCES = ("logged", "altitude", "none")
#: Half the distance window of the altitude slope [m] (module docstring).
HALF_WINDOW_M = 200.0
#: Steeper than this [rad] (≈ 30 %) is not a road: a jump of the receiver's altitude; the grade there is NaN.
MAX_GRADE_RAD = 0.3
#: The fit reads and is evaluated at one sample per this interval [s], interpolated in time between (a GNSS
#: altitude is a 1 Hz signal).
EVAL_STEP_S = 1.0


def _every(t: np.ndarray, step_s: float) -> np.ndarray:
    """Indices of the first sample at or after each multiple of ``step_s`` from ``t[0]`` (``t`` sorted), and the
    last sample."""
    marks = t[0] + step_s * np.arange(int((t[-1] - t[0]) // step_s) + 1)
    idx = np.append(np.searchsorted(t, marks, side="left"), t.size - 1)
    return idx[np.concatenate(([True], idx[1:] != idx[:-1]))]  # sorted already: drop the repeats


def grade_from_altitude(
    t_s: np.ndarray,
    speed_mps: np.ndarray,
    altitude_m: np.ndarray,
    rows: list[tuple[int, int]],
    half_window_m: float = HALF_WINDOW_M,
) -> np.ndarray:
    """Road grade [rad] on the trace's own rows from its altitude and speed.

    Parameters
    ----------
    t_s, speed_mps, altitude_m : numpy.ndarray
        The trace's time [s], speed [m/s] and altitude [m] (NaN where not known), one value per row.
    rows : list of (first, last)
        The recording segments as inclusive row ranges: the distance restarts in each, no window crosses one.
    half_window_m : float
        Half the distance window of the fit [m].

    Returns
    -------
    numpy.ndarray
        ``atan`` of the least-squares slope of altitude over distance within ±``half_window_m`` of each row
        with an altitude; NaN where the altitude is unknown, the window spans less than ``half_window_m`` or
        the slope is steeper than :data:`MAX_GRADE_RAD`.
    """
    t = np.asarray(t_s, dtype=np.float64)
    v = np.nan_to_num(np.asarray(speed_mps, dtype=np.float64), nan=0.0)
    h = np.asarray(altitude_m, dtype=np.float64)
    out = np.full(t.shape, np.nan)
    for first, last in rows:
        ts, vs, hs = t[first : last + 1], v[first : last + 1], h[first : last + 1]
        ok = np.isfinite(hs)
        n_ok = int(np.count_nonzero(ok))
        if n_ok < 3:
            continue
        s_all = np.empty(ts.size)  # the distance driven [m] from the segment's start: non-decreasing
        s_all[0] = 0.0
        np.cumsum(np.diff(ts) * (vs[1:] + vs[:-1]) * 0.5, out=s_all[1:])
        # the fit reads and is evaluated at one sample per EVAL_STEP_S, then interpolated in time between: a
        # 10 Hz grid's altitude is a 1 Hz receiver's interpolated, the same fit ten times over
        rows_ok = None if n_ok == ts.size else np.flatnonzero(ok)
        t_ok = ts if rows_ok is None else ts[rows_ok]
        pick = _every(t_ok, EVAL_STEP_S)
        if rows_ok is not None:
            pick = rows_ok[pick]
        s0, y = s_all[pick], hs[pick]
        yc = y - y.mean()  # y about its mean (and s from the segment's start): the running sums stay precise
        c = [np.concatenate(([0.0], np.cumsum(x))) for x in (np.ones_like(s0), s0, s0 * s0, yc, s0 * yc)]
        # the window to the millimetre: a distance summed from speeds lands a hair either side of its edge
        reach = half_window_m + 1e-3
        lo = np.searchsorted(s0, s0 - reach, side="left")
        hi = np.searchsorted(s0, s0 + reach, side="right")
        n, sx, sxx, sy, sxy = (ci[hi] - ci[lo] for ci in c)
        with np.errstate(invalid="ignore", divide="ignore"):
            var_x = sxx - sx * sx / n
            grade = np.arctan((sxy - sx * sy / n) / var_x)
        span = s0[hi - 1] - s0[lo]
        good = (n >= 3) & (span >= half_window_m - 1e-3) & (var_x > 0) & (np.abs(grade) <= MAX_GRADE_RAD)
        known = np.where(good, grade, np.nan)
        # between two evaluated samples; NaN on either side gives NaN (np.interp's arithmetic: an unknown grade is
        # never bridged), a row on an evaluated sample takes its value (tests/ingest/test_grade.py)
        graded = np.interp(t_ok, ts[pick], known)
        if rows_ok is None:
            out[first : last + 1] = graded
        else:
            out[first + rows_ok] = graded
    return out


@dataclass(frozen=True)
class GradeDerivation:
    """What :func:`derive_grade` found: the source, the derived ``grade_rad`` on the trace's rows (None unless
    derived) and a note for the trace's problems (None without one)."""

    source: str
    values: np.ndarray | None = None
    problem: str | None = None


def derive_grade(
    columns: Mapping[str, np.ndarray], t_s: np.ndarray, rows: list[tuple[int, int]]
) -> GradeDerivation:
    """The trace's grade source, and ``grade_rad`` from ``altitude_m`` when the trace logs no grade.

    ``columns`` are the trace's canonical columns on its rows (``speed_mps`` among them), ``t_s`` their times [s]
    and ``rows`` the recording segments as inclusive row ranges.
    """
    if "grade_rad" in columns:
        return GradeDerivation("logged")
    if "altitude_m" not in columns:
        return GradeDerivation("none")
    speed = np.asarray(columns["speed_mps"], dtype=np.float64)
    grade = grade_from_altitude(t_s, speed, np.asarray(columns["altitude_m"], dtype=np.float64), rows)
    known = np.isfinite(grade)
    if not known.any():
        return GradeDerivation(
            "none",
            problem=f"altitude_m gives no road grade (no stretch of {HALF_WINDOW_M:.0f} m with an altitude): "
            "the trip is driven as flat",
        )
    return GradeDerivation(
        "altitude",
        grade,
        f"no road grade logged: grade_rad derived from altitude_m (its slope over ±{HALF_WINDOW_M:.0f} m of "
        f"distance), known on {known.mean():.0%} of the rows (flat elsewhere)",
    )
