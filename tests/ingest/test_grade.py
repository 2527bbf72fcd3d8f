"""Road grade from altitude (app/ingest/grade.py): recovery of a known road from a noisy 1 Hz altitude read
through the CSV reader, no window across a pause, a logged grade kept, too little distance said, not guessed."""

from __future__ import annotations

import numpy as np
import pytest

from app.ingest import read_trace
from app.ingest.grade import HALF_WINDOW_M, grade_from_altitude

WAVELENGTH_M = 2000.0
AMPLITUDE_M = 20.0  # grade amplitude 2π·20/2000 = 6.3 %


def _road_m(s_m):
    return 100.0 + AMPLITUDE_M * np.sin(2 * np.pi * s_m / WAVELENGTH_M)


def _true_grade_rad(s_m):
    return np.arctan(AMPLITUDE_M * 2 * np.pi / WAVELENGTH_M * np.cos(2 * np.pi * s_m / WAVELENGTH_M))


def _drive(seed: int = 3, duration_s: int = 900):
    """1 Hz: speed (with two stops), the distance, a GNSS-like altitude (1 m noise, 0.1 m steps)."""
    rng = np.random.default_rng(seed)
    t = np.arange(duration_s, dtype=float)
    v = 14.0 + 4.0 * np.sin(2 * np.pi * t / 240.0)
    v[(t > 200) & (t < 260)] = 0.0
    v[(t > 600) & (t < 640)] = 0.0
    s = np.concatenate(([0.0], np.cumsum(0.5 * (v[1:] + v[:-1]))))
    h = np.round(_road_m(s) + rng.normal(0.0, 1.0, t.size), 1)
    return t, v, s, h


def _csv(t, v, h, grade_pct=None) -> bytes:
    head = "t_s,speed_mps,altitude_m" + (",slope_pct" if grade_pct is not None else "")
    rows = [head]
    for k in range(t.size):
        row = f"{t[k]:.1f},{v[k]:.4f},{h[k]:.1f}"
        rows.append(row + (f",{grade_pct[k]:.3f}" if grade_pct is not None else ""))
    return ("\n".join(rows) + "\n").encode()


def test_a_known_road_is_recovered_from_a_noisy_altitude():
    t, v, s, h = _drive()
    trace = read_trace(_csv(t, v, h), "hills.csv")
    assert trace.meta.grade_source == "altitude"
    assert any("grade_rad derived from altitude_m" in p for p in trace.meta.problems), trace.meta.problems
    g = trace.data["grade_rad"].to_numpy()
    known = np.isfinite(g)
    assert known.mean() > 0.95
    err = g[known] - _true_grade_rad(s[known])
    # the ±200 m fit of a 2 km hill keeps 96 % of its slope; 1 m noise over 400 m adds < 0.5 %
    assert np.sqrt(np.mean(err**2)) < 0.006, np.sqrt(np.mean(err**2))
    assert np.max(np.abs(err)) < 0.02
    # at a standstill the grade stays that of the place where the car stands, not the receiver's noise
    stop = (t > 205) & (t < 255)
    assert np.ptp(g[stop]) < 0.004 and abs(np.mean(g[stop]) - _true_grade_rad(s[stop][0])) < 0.006


def test_a_logged_grade_is_kept_and_the_altitude_is_not_used():
    t, v, _, h = _drive()
    logged_pct = np.full(t.size, 1.5)
    trace = read_trace(_csv(t, v, h, logged_pct), "logged.csv")
    assert trace.meta.grade_source == "logged"
    assert np.allclose(trace.data["grade_rad"], np.arctan(0.015))
    assert not any("derived from altitude" in p for p in trace.meta.problems)


def test_no_window_reaches_across_a_pause():
    # two recordings 20 minutes apart, the second 50 m higher (the car was carried up a ferry ramp, say); both
    # flat: a fit across the pause would see a 50 m climb at its edge
    t1 = np.arange(120.0)
    t2 = 1320.0 + np.arange(120.0)
    t = np.concatenate((t1, t2))
    v = np.full(t.size, 10.0)
    h = np.concatenate((np.full(t1.size, 100.0), np.full(t2.size, 150.0)))
    trace = read_trace(_csv(t, v, h), "pause.csv")
    assert len(trace.meta.segments) == 2
    g = trace.data["grade_rad"].to_numpy()
    assert np.isfinite(g).all() and np.abs(g).max() < 1e-9


def test_too_little_distance_gives_no_grade_and_says_so():
    t = np.arange(30.0)
    v = np.full(t.size, 3.0)  # 87 m in all: no window spans 200 m
    h = 100.0 + 0.05 * 3.0 * t
    trace = read_trace(_csv(t, v, h), "short.csv")
    assert trace.meta.grade_source == "none" and "grade_rad" not in trace.data.columns
    assert any("altitude_m gives no road grade" in p for p in trace.meta.problems), trace.meta.problems


def test_an_altitude_in_feet_and_an_implausible_jump():
    t, v, s, h = _drive(seed=5)
    body = _csv(t, v, h / 0.3048).replace(b"altitude_m", b"Altitude (ft)")
    trace = read_trace(body, "feet.csv")
    assert trace.meta.grade_source == "altitude"
    assert np.allclose(trace.data["altitude_m"], h, atol=0.02)  # 0.1 ft written
    # a 300 m jump of the receiver (a bad fix) over one sample: where the fit is steeper than a road, the grade
    # is unknown, not a 30 % hill
    h_bad = h.copy()
    h_bad[450] += 300.0
    g = grade_from_altitude(t, v, h_bad, [(0, t.size - 1)])
    s_bad = s[450]
    near = np.abs(s - s_bad) <= HALF_WINDOW_M
    assert not np.isfinite(g[near]).all() or np.abs(g[near]).max() <= 0.3
    far = np.abs(s - s_bad) > HALF_WINDOW_M + 20
    assert np.sqrt(np.nanmean((g[far] - _true_grade_rad(s[far])) ** 2)) < 0.006


@pytest.mark.parametrize("half", [50.0, 200.0, 400.0])
def test_a_constant_grade_is_exact_whatever_the_window(half):
    t = np.arange(600.0)
    v = np.full(t.size, 12.0)
    s = 12.0 * t
    h = 50.0 + 0.04 * s
    g = grade_from_altitude(t, v, h, [(0, t.size - 1)], half_window_m=half)
    known = np.isfinite(g)
    # unknown only where the window, cut by the segment's ends, spans less than ``half`` of distance
    assert known[1:-1].all()
    assert np.allclose(g[known], np.arctan(0.04), atol=1e-9)


def test_an_unknown_grade_is_never_bridged():
    # flat for 300 m, then 60 s without an altitude (a tunnel), then flat 30 m higher: the rows inside the gap have
    # no grade, and neither do the rows whose window would reach into it from either side
    t = np.arange(0.0, 180.0, 0.1)
    v = np.full(t.size, 10.0)
    h = np.where(t < 60, 100.0, 130.0)
    h[(t >= 60) & (t < 120)] = np.nan
    g = grade_from_altitude(t, v, h, [(0, t.size - 1)])
    assert np.isnan(g[(t >= 60) & (t < 120)]).all()
    known = np.isfinite(g)
    # known a window away from the gap's edges (the trace's last second too has less than 200 m behind it
    # among the fitted once-a-second samples: unknown, as at any segment's edge)
    assert known[t < 30].all() and known[(t > 150) & (t < 179)].all()
    assert (
        np.abs(g[known]).max() < 0.03
    )  # the 30 m step is fitted only where a window spans it (flagged steep)
