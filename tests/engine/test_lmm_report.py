"""The fuel-model report's own rules: nlme's denominator degrees of freedom, t/p/CI, the ECMF, which nested
models are tested, and that the report's numbers are the engine's functions on the calibration rows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from app.engine import lmm
from app.engine.lmm.report import (
    denominator_df,
    ecmf,
    fixed_effects_table,
    fuel_model_report,
    nested_models,
)
from app.engine.synth.panel import THESIS_42, make_panel

DATA = Path(__file__).resolve().parents[1] / "data" / "lmm"
F42 = lmm.parse_formula(lmm.MODELS["42"].formula)


def test_denominator_df_is_nlmes_for_sleepstudy() -> None:
    """summary(lme(Reaction ~ Days, random = ~ Days | Subject, sleepstudy)) prints DF 161 for both terms
    (180 rows, 18 subjects, Days varies within subjects)."""
    d = pd.read_csv(DATA / "sleepstudy.csv")
    d["Subject"] = d["Subject"].astype(str)
    f = lmm.parse_formula("Reaction ~ 1 + Days + (1 + Days | Subject)")
    assert denominator_df(d, f) == {"(Intercept)": 161, "Days": 161}


def test_denominator_df_of_a_term_constant_within_groups() -> None:
    """Orthodont's layout (27 children × 4 ages, Sex fixed per child): nlme gives DF 80 to (Intercept) and age,
    25 to Sex (between-child: 27 − 1 − 1)."""
    rng = np.random.default_rng(0)
    child = np.repeat(np.arange(27), 4).astype(str)
    d = pd.DataFrame(
        {
            "distance": rng.normal(24.0, 2.0, 108),
            "age": np.tile([8.0, 10.0, 12.0, 14.0], 27),
            "Sex": np.repeat((np.arange(27) < 11).astype(float), 4),
            "Subject": child,
        }
    )
    f = lmm.parse_formula("distance ~ 1 + age + Sex + (1 | Subject)")
    assert denominator_df(d, f) == {"(Intercept)": 80, "age": 80, "Sex": 25}
    no_intercept = lmm.parse_formula("distance ~ 0 + age + (1 | Subject)")
    assert denominator_df(d, no_intercept) == {"age": 108 - 27 - 1 + 1}


def test_fixed_effects_table_is_wald_t_with_those_df() -> None:
    data, _ = make_panel(6, 80, rng=np.random.default_rng(4), **THESIS_42)
    fit = lmm.fit_lmm(data, F42)
    df = denominator_df(data, F42)
    assert set(df.values()) == {6 * 80 - 6 - 3}
    rows = fixed_effects_table(fit, df)
    assert [r["symbol"] for r in rows] == ["β0", "β1", "β2", "β3"]
    for r in rows:
        est, se, d = fit.fixed_effects[r["term"]], fit.fixed_effects_se[r["term"]], df[r["term"]]
        assert r["t"] == pytest.approx(est / se, rel=1e-12)
        assert r["p"] == pytest.approx(2 * sps.t.sf(abs(est / se), d), rel=1e-10, abs=1e-300)
        assert r["ci_high"] - est == pytest.approx(sps.t.ppf(0.975, d) * se, rel=1e-12)
        assert r["ci_low"] == pytest.approx(2 * est - r["ci_high"], rel=1e-12)
    assert rows[0]["standardized_beta"] is None
    assert rows[3]["standardized_beta"] == fit.standardized_betas["GasPedal"]


def test_ecmf_lies_on_the_step_function() -> None:
    got = ecmf([0.3, 0.1, np.nan, 0.1, 0.2])
    assert got == {"x": [0.1, 0.1, 0.2, 0.3], "p": [0.5, 0.5, 0.75, 1.0], "n": 4}
    values = np.random.default_rng(1).exponential(size=5000)
    big = ecmf(values, max_points=101)
    assert len(big["x"]) == 101 and big["x"][0] == values.min() and big["x"][-1] == values.max()
    for x, p in zip(big["x"], big["p"], strict=True):
        assert p == np.mean(values <= x)
    assert ecmf([]) == {"x": [], "p": [], "n": 0}


def test_nested_models_follow_the_thesis_tables() -> None:
    columns = ("FM", "v2", "acc", "GasPedal", "driver")
    labels = [m.label for m in nested_models(F42, None, columns)]
    assert labels == [
        "model 40",
        "model 43",
        "model 46",
        "without v2",
        "without acc",
        "without GasPedal",
        "random intercept only",
    ]
    with_air = [m.label for m in nested_models(F42, None, (*columns, "IntakeAir"))]
    assert with_air[:4] == ["model 40", "model 41", "model 43", "model 46"]  # Table 7: 42 in 41
    f41 = lmm.parse_formula(lmm.MODELS["41"].formula)
    m41 = {m.label: m for m in nested_models(f41, None, (*columns, "IntakeAir"))}
    assert not m41["model 42"].bigger and "without IntakeAir" not in m41  # listed once, as model 42
    assert m41["model 40"].note and not m41["model 42"].note
    power = lmm.VarPower(None)
    m46 = [m.label for m in nested_models(F42, power, columns)]
    assert m46[:3] == ["model 40", "model 42", "model 43"] and m46[-1] == "random intercept only"


def test_the_report_is_the_engines_functions_on_the_calibration_rows() -> None:
    data, _ = make_panel(8, 120, rng=np.random.default_rng(9), **THESIS_42)
    report = fuel_model_report(data, F42, rng=np.random.default_rng(2), label="model 42")
    want = lmm.validate(data, F42, rng=np.random.default_rng(2))
    assert report.validation.calibration_groups == want.calibration_groups
    assert report.fit.fixed_effects == pytest.approx(want.fit.fixed_effects, rel=1e-12)
    cal = data.loc[data["driver"].isin(want.calibration_groups)]
    assert len(report.calibration) == len(cal) and len(report.control) == len(data) - len(cal)
    ml = lmm.fit_lmm(cal, F42, method="ML")
    tests = {c.label: c for c in report.comparisons}
    small = lmm.fit_lmm(cal, lmm.MODELS["43"].formula, method="ML")
    assert tests["model 43 vs model 42"].test.l_ratio == pytest.approx(lmm.lrt(small, ml).l_ratio, rel=1e-6)
    assert report.null_fit.icc == pytest.approx(lmm.fit_lmm(cal, "FM ~ 1 + (1 | driver)").icc, rel=1e-8)
    d = report.to_dict()
    assert d["split"]["calibration"]["groups"] == list(want.calibration_groups)
    assert d["validation"]["control"]["rmse"] == pytest.approx(want.control.rmse, rel=1e-12)
    scatter = d["diagnostics"]["residuals_vs_fitted"]
    assert len(scatter["fitted"]) == len(cal) == scatter["n_total"]
    few = fuel_model_report(data, F42, rng=np.random.default_rng(2), max_points=50)
    assert len(few.diagnostics["residuals_vs_fitted"]["fitted"]) == 50
