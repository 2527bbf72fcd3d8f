"""Preprocessing of the fuel dataset (thesis §3.2–3.3): eq. 34, 1 Hz resampling, FM smoothing, rules."""

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose

from app.engine.signals import (
    RULE_ORDER,
    FilterRules,
    build_fuel_dataset,
    design_frame,
    fc_l_per_km,
    fm_from_fuel_rate_lps,
    fuel_rate_lps_from_fm,
    intake_air_mg_from_maf,
    resample_1hz,
)


def test_eq34_hand_computed_thesis_constants():
    # 4 cylinders, 2000 rpm, 20 mg/injection, diesel 825 g/l:
    # 2000 rpm = 1000 injections/min per cylinder -> 4000/min -> 66.67/s; 66.67 * 20 mg = 1333.3 mg/s
    # = 1.3333 g/s / 825 g/l = 1.61616e-3 l/s (5.818 l/h)
    assert_allclose(fuel_rate_lps_from_fm(20.0, 2000.0, 4, 825.0), 1.3333333333 / 825.0, rtol=1e-9)
    assert_allclose(fuel_rate_lps_from_fm(20.0, 2000.0, 4, 825.0) * 3600.0, 5.8181818, rtol=1e-7)


def test_eq34_round_trip():
    rng = np.random.default_rng(0)
    fm = rng.uniform(5.0, 60.0, 200)
    rpm = rng.uniform(800.0, 4500.0, 200)
    fc = fuel_rate_lps_from_fm(fm, rpm, 4, 825.0)
    assert_allclose(fm_from_fuel_rate_lps(fc, rpm, 4, 825.0), fm, rtol=1e-12)
    fc6 = fuel_rate_lps_from_fm(fm, rpm, 6, 745.0)
    assert_allclose(fm_from_fuel_rate_lps(fc6, rpm, 6, 745.0), fm, rtol=1e-12)


def test_inverse_eq34_is_nan_with_engine_off():
    fm = fm_from_fuel_rate_lps(np.array([0.001, 0.0]), np.array([0.0, 900.0]), 4, 825.0)
    assert np.isnan(fm[0]) and fm[1] == 0.0


def test_litres_per_km_and_intake_air():
    # 1.61616e-3 l/s at 100 km/h: 5.818 l/h over 100 km/h = 0.05818 l/km
    assert_allclose(fc_l_per_km(1.3333333333 / 825.0, 100.0), 0.058181818, rtol=1e-7)
    assert np.isnan(fc_l_per_km(0.001, 0.0))
    # 20 g/s at 2000 rpm on 4 cylinders: 2000/120 = 16.67 cycles/s per cylinder, 66.67 intakes/s
    # -> 20000 mg/s / 66.67 = 300 mg per cylinder per cycle
    assert_allclose(intake_air_mg_from_maf(20.0, 2000.0, 4), 300.0, rtol=1e-12)


@pytest.mark.parametrize(("arg", "value"), [("cylinders", 0), ("fuel_density_g_per_l", -1.0)])
def test_eq34_rejects_bad_constants(arg, value):
    kwargs = {"cylinders": 4, "fuel_density_g_per_l": 825.0} | {arg: value}
    with pytest.raises(ValueError, match=arg):
        fuel_rate_lps_from_fm(10.0, 1000.0, **kwargs)


def _synthetic_trace(rate_hz=10, duration_s=120, seed=1):
    """A trace with a stop phase, low-FM readings, an FC spike and a sensor drop-out."""
    rng = np.random.default_rng(seed)
    n = duration_s * rate_hz + 1
    t = np.arange(n) / rate_hz
    speed_kmh = np.where(t < 20.0, t * 1.0, 20.0 + 40.0 * (1 - np.exp(-(t - 20.0) / 30.0)))  # slow start
    speed = speed_kmh / 3.6
    acc = rng.normal(0.2, 0.3, n)
    rpm = 900.0 + 40.0 * speed_kmh
    pedal = np.clip(20.0 + rng.normal(0, 5, n), 0, 100)
    fm = 15.0 + rng.normal(0, 2.0, n)
    fm[(t > 40) & (t <= 50)] = 5.0  # implausibly low readings
    fm[(t > 70) & (t <= 73)] = 400.0  # spike: FC far above 0.12 l/km
    fm[(t > 90) & (t <= 92)] = np.nan  # drop-out
    df = pd.DataFrame(
        {
            "speed_mps": speed,
            "rpm": rpm,
            "gas_pedal_pct": pedal,
            "fuel_mg_per_injection": fm,
            "acc_mps2": acc,
            "maf_gps": 0.01 * rpm,
        },
        index=pd.Index(t, name="t_s"),
    )
    return df


def _reference(df, rate_hz, rules, cylinders=4, density=825.0):
    """Independent computation: reshape to seconds, convolve, loop over rules."""
    t = df.index.to_numpy()
    seconds = np.arange(1, int(t[-1]) + 1)
    idx_end = seconds * rate_hz  # sample at t = k
    acc = df["acc_mps2"].to_numpy()
    acc_1hz = np.array([acc[i - rate_hz + 1 : i + 1].mean() for i in idx_end])
    fm_raw = df["fuel_mg_per_injection"].to_numpy()[idx_end]
    w = rules.fm_window_s
    fm_s = np.full(seconds.size, np.nan)
    fm_s[w // 2 : seconds.size - w // 2] = np.convolve(fm_raw, np.ones(w) / w, mode="valid")
    speed_kmh = df["speed_mps"].to_numpy()[idx_end] * 3.6
    rpm = df["rpm"].to_numpy()[idx_end]
    fc_km = 3600 * cylinders * rpm * fm_s / (2 * 1000 * 60 * density) / speed_kmh
    counts = dict.fromkeys(RULE_ORDER, 0)
    kept = []
    for k in range(seconds.size):
        if np.isnan(fm_s[k]):
            counts["missing"] += 1
        elif speed_kmh[k] < rules.speed_min_kmh:
            counts["speed_min"] += 1
        elif fm_s[k] < rules.fm_min_mg:
            counts["fm_min"] += 1
        elif fc_km[k] > rules.fc_max_l_per_km:
            counts["fc_max"] += 1
        else:
            kept.append(k)
    kept = np.array(kept)
    return seconds, acc_1hz, fm_s, counts, kept


def test_fuel_dataset_matches_independent_reference_at_10hz():
    df = _synthetic_trace()
    rules = FilterRules()
    ds = build_fuel_dataset(df, cylinders=4, fuel_density_g_per_l=825.0, driver="d7", rules=rules)
    seconds, acc_1hz, fm_s, counts, kept = _reference(df, 10, rules)
    assert ds.n_in == seconds.size == 120
    assert ds.removed == counts
    # every rule fires on this trace, so the counts are a real check
    assert all(v > 0 for v in counts.values())
    assert ds.n_out == len(kept) == ds.n_in - sum(counts.values())
    assert_allclose(ds.data["t_s"], seconds[kept])
    assert_allclose(ds.data["acc"], acc_1hz[kept], rtol=1e-12)
    assert_allclose(ds.data["FM"], fm_s[kept], rtol=1e-12)
    speed = df["speed_mps"].to_numpy()[seconds[kept] * 10]
    assert_allclose(ds.data["v2"], speed**2 / 100, rtol=1e-12)
    assert_allclose(ds.data["IntakeAir"], 0.01 * ds.data["RPM"] * 1000 * 120 / (ds.data["RPM"] * 4))
    assert_allclose(ds.data["fc_l_per_km"], 3600 * ds.data["fc_lps"] / ds.data["speed_kmh"])
    assert (ds.data["driver"] == "d7").all()
    assert ds.sources["FM"] == "fuel_mg_per_injection" and ds.sources["acc"].startswith("acc_mps2")


def test_each_rule_counted_on_rows_reaching_it():
    # with a speed rule that removes everything, later rules see no rows and count zero
    df = _synthetic_trace()
    ds = build_fuel_dataset(
        df, cylinders=4, fuel_density_g_per_l=825.0, rules=FilterRules(speed_min_kmh=1000.0)
    )
    assert ds.removed["fm_min"] == 0 and ds.removed["fc_max"] == 0 and ds.n_out == 0
    assert ds.removed["missing"] + ds.removed["speed_min"] == ds.n_in


def test_fuel_rate_only_trace_gives_the_same_dataset():
    df = _synthetic_trace()
    fm = df.pop("fuel_mg_per_injection")
    df["fuel_rate_lps"] = fuel_rate_lps_from_fm(fm.to_numpy(), df["rpm"].to_numpy(), 4, 825.0)
    ref = build_fuel_dataset(_synthetic_trace(), cylinders=4, fuel_density_g_per_l=825.0)
    ds = build_fuel_dataset(df, cylinders=4, fuel_density_g_per_l=825.0)
    assert ds.removed == ref.removed
    assert_allclose(ds.data["FM"], ref.data["FM"], rtol=1e-10)
    assert ds.sources["FM"].startswith("fuel_rate_lps")


def test_phone_rate_trace_4hz():
    df = _synthetic_trace(rate_hz=4, seed=3)
    rules = FilterRules()
    ds = build_fuel_dataset(df, cylinders=4, fuel_density_g_per_l=825.0, rules=rules)
    _, acc_1hz, fm_s, counts, kept = _reference(df, 4, rules)
    assert ds.removed == counts
    assert_allclose(ds.data["acc"], acc_1hz[kept], rtol=1e-12)
    assert_allclose(ds.data["FM"], fm_s[kept], rtol=1e-12)


def test_trailing_window_option():
    df = _synthetic_trace()
    ds = build_fuel_dataset(
        df,
        cylinders=4,
        fuel_density_g_per_l=825.0,
        rules=FilterRules(fm_centred=False, speed_min_kmh=0.0, fm_min_mg=0.0, fc_max_l_per_km=1e9),
    )
    fm_raw = df["fuel_mg_per_injection"].to_numpy()[np.arange(1, 121) * 10]
    trailing = np.convolve(fm_raw, np.ones(5) / 5, mode="valid")  # value at second k uses k-4..k
    expected = pd.Series(trailing, index=np.arange(5, 121)).dropna()
    got = ds.data.set_index("t_s")["FM"]
    assert_allclose(got.loc[expected.index.astype(float)], expected.to_numpy(), rtol=1e-12)


def test_acceleration_derived_from_speed_when_no_imu():
    t = np.arange(0, 60.01, 0.1)
    speed = 12.0 + 0.5 * t  # constant 0.5 m/s^2
    rng = np.random.default_rng(5)
    df = pd.DataFrame(
        {
            "speed_mps": speed + rng.normal(0, 0.05, t.size),
            "rpm": 1500.0,
            "gas_pedal_pct": 30.0,
            "fuel_mg_per_injection": 20.0,
        },
        index=pd.Index(t, name="t_s"),
    )
    ds = build_fuel_dataset(
        df, cylinders=4, fuel_density_g_per_l=825.0, rules=FilterRules(fc_max_l_per_km=1.0)
    )
    assert "IntakeAir" not in ds.data.columns
    assert ds.sources["acc"].startswith("derived")
    err = ds.data["acc"].to_numpy()[3:-3] - 0.5
    # a backward difference of the noisy speed over 1 s would scatter with SD 0.07 m/s^2
    assert np.abs(err).max() < 0.1 and np.sqrt(np.mean(err**2)) < 0.04


def test_imu_gaps_filled_from_speed():
    t = np.round(np.arange(0, 60.01, 0.1), 1)
    df = pd.DataFrame(
        {
            "speed_mps": 12.0 + 0.5 * t,
            "rpm": 1500.0,
            "gas_pedal_pct": 30.0,
            "fuel_mg_per_injection": 20.0,
            "acc_mps2": 0.5,
        },
        index=pd.Index(t, name="t_s"),
    )
    df.loc[(df.index > 20) & (df.index <= 30), "acc_mps2"] = np.nan
    ds = build_fuel_dataset(
        df, cylinders=4, fuel_density_g_per_l=825.0, rules=FilterRules(fc_max_l_per_km=1.0)
    )
    assert ds.removed["missing"] == 4  # only the incomplete FM windows at the ends
    assert "100 missing samples derived" in ds.sources["acc"]
    assert_allclose(ds.data["acc"], 0.5, atol=0.02)


def test_resample_keeps_empty_seconds_as_nan():
    t = np.r_[np.arange(0, 5.01, 0.5), np.arange(8.0, 10.01, 0.5)]
    df = pd.DataFrame({"x": t * 2, "acc_mps2": t}, index=pd.Index(t, name="t_s"))
    out = resample_1hz(df)
    assert_allclose(out.index, np.arange(1.0, 11.0))
    assert np.isnan(out.loc[6.0, "x"]) and np.isnan(out.loc[7.0, "x"])
    assert_allclose(out.loc[3.0, "x"], 6.0)  # last sample of (2, 3]
    assert_allclose(out.loc[3.0, "acc_mps2"], 2.75)  # mean of 2.5 and 3.0
    assert_allclose(out.loc[8.0, "acc_mps2"], 8.0)  # only the sample at 8.0 lies in (7, 8]


def test_resample_matches_a_pandas_groupby_on_irregular_traces_with_missing_samples():
    # the peer: each sample's second ceil(t), the window's last valid sample (pandas' groupby last skips NaN)
    # or its mean, the seconds without a sample kept as NaN rows; numbers given as text are parsed (bad -> NaN)
    rng = np.random.default_rng(11)
    for _ in range(20):
        n = int(rng.integers(20, 2000))
        t = np.cumsum(rng.uniform(0.02, 0.9, n)) + rng.uniform(0.0, 3.0)
        t[n // 2 :] += rng.uniform(0.0, 6.0)  # a stretch of empty seconds
        df = pd.DataFrame(
            {
                "speed_mps": rng.normal(10, 3, n),
                "acc_mps2": rng.normal(0, 1, n),
                "rpm": rng.normal(1500, 200, n),
            },
            index=pd.Index(t, name="t_s"),
        )
        for name in df.columns:
            df.loc[rng.random(n) < 0.3, name] = np.nan
        df["text"] = df["rpm"].map(lambda x: "n/a" if np.isnan(x) or x > 1700 else f"{x!r}")
        out = resample_1hz(df)
        numeric = df.apply(pd.to_numeric, errors="coerce")
        sec = np.ceil(t - 1e-9).astype(int)
        inside = (sec >= np.ceil(t[0] + 1 - 1e-9)) & (sec <= np.floor(t[-1] + 1e-9))
        grouped = numeric[inside].groupby(sec[inside])
        peer = grouped.last()
        peer["acc_mps2"] = grouped["acc_mps2"].mean()
        grid = np.arange(sec[inside].min(), sec[inside].max() + 1)
        peer = peer.reindex(grid)
        assert_allclose(out.index, grid)
        for name in df.columns:
            assert_allclose(out[name].to_numpy(), peer[name].to_numpy(), rtol=1e-12, equal_nan=True)
        assert out["text"].notna().sum() > 0 and out["text"].isna().sum() > 0


def test_build_rejects_bad_input():
    df = _synthetic_trace()
    with pytest.raises(ValueError, match="gas_pedal_pct"):
        build_fuel_dataset(df.drop(columns="gas_pedal_pct"), cylinders=4, fuel_density_g_per_l=825.0)
    with pytest.raises(ValueError, match="fuel_rate_lps"):
        build_fuel_dataset(df.drop(columns="fuel_mg_per_injection"), cylinders=4, fuel_density_g_per_l=825.0)
    with pytest.raises(ValueError, match="strictly increasing"):
        build_fuel_dataset(df.iloc[::-1], cylinders=4, fuel_density_g_per_l=825.0)
    with pytest.raises(ValueError, match="fm_window_s"):
        FilterRules(fm_window_s=4)


def test_design_frame_names_and_units():
    f = design_frame([10.0, 20.0], [0.5, -0.2], [30.0, 0.0], rpm_rpm=[1500.0, 2000.0])
    assert list(f.columns) == ["v2", "acc", "GasPedal", "speed_kmh", "RPM"]
    assert_allclose(f["v2"], [1.0, 4.0])
    assert_allclose(f["speed_kmh"], [36.0, 72.0])
    with pytest.raises(ValueError, match="acc_mps2"):
        design_frame([10.0, 20.0], [0.5], [30.0, 0.0])
