"""The time grid for asynchronous signals: linear between close samples, flags held, NaN past the gap."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.ingest.trace import RawSignals, Signal, canonicalise, resample


def _sig(t, v):
    t = np.asarray(t, float)
    return Signal(t, np.asarray(v, float), np.arange(1, t.size + 1))


def test_linear_hold_and_gap():
    signals = {
        "speed_mps": _sig([0.0, 1.0, 2.0, 3.0, 4.0, 12.0, 13.0], [0, 2, 4, 6, 8, 10, 12]),
        "brake_on": _sig([0.3, 1.3, 2.3, 3.3, 4.3], [0, 1, 1, 0, 1]),
    }
    grid, values, gaps = resample(signals, 0.5, 1.5)
    assert_allclose(grid, 0.5 * np.arange(27))
    assert gaps == {"speed_mps": 2.5, "brake_on": 2.5}  # 2.5 x the 1 s step beats the 1.5 s floor
    v = values["speed_mps"]
    assert_allclose(v[:9], [0, 1, 2, 3, 4, 5, 6, 7, 8])
    assert np.isnan(v[9:24]).all()  # 4 s -> 12 s is past the 2.5 s gap
    assert_allclose(v[24:], [10, 11, 12])
    b = values["brake_on"]
    assert np.isnan(b[0])  # before the first sample
    assert_allclose(b[1:9], [0, 0, 1, 1, 1, 1, 0, 0])  # held, not interpolated
    assert_allclose(b[9:14], [1, 1, 1, 1, 1])  # held up to 2.5 s after the 4.3 s sample
    assert np.isnan(b[14:]).all()


def test_canonicalise_async_meta_and_relative_index():
    raw = RawSignals(
        source_format="test",
        signals={
            "speed_mps": _sig(100 + 0.5 * np.arange(21), np.full(21, 10.0)),
            "fuel_rate_lps": _sig(100.2 + np.arange(10), np.full(10, 0.001)),
        },
        locate=lambda r: f"row {r}",
    )
    trace = canonicalise(raw)
    assert trace.data.index[0] == 0.0 and trace.meta.sample_rate_hz == pytest.approx(10.0)
    assert trace.meta.duration_s == pytest.approx(10.0)
    assert trace.meta.distance_km == pytest.approx(0.1)
    assert trace.meta.fuel_l == pytest.approx(0.009)  # 9 s between the first and last fuel samples
    assert trace.meta.signals["fuel_rate_lps"] == {
        "n": 10,
        "rate_hz": pytest.approx(1.0),
        "min": 0.001,
        "max": 0.001,
    }
    assert trace.meta.grid["method"].startswith("linear")
    assert set(trace.meta.missing) == {"rpm", "gas_pedal_pct", "leader"}
