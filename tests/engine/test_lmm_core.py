"""Core algebra of the mixed-model engine: gradients, statistics, refits from statistics, BLUPs, outputs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.engine.lmm import (
    MODELS,
    GroupStats,
    LmmParams,
    blup,
    fit_from_stats,
    fit_lmm,
    fit_model,
    format_table,
    group_stats,
    parse_formula,
    split_groups,
    validate,
    validation_metrics,
)
from app.engine.lmm import fit as fitmod
from app.engine.lmm.stats import group_codes, rows_matrix, stacked_stats, stat_columns
from app.engine.synth.panel import THESIS_42, THESIS_46, make_panel

F42 = MODELS["42"].formula


@pytest.fixture(scope="module")
def small():
    data, truth = make_panel(12, 150, rng=np.random.default_rng(7), **THESIS_42)
    return data, truth


@pytest.fixture(scope="module")
def hetero():
    data, truth = make_panel(10, 200, rng=np.random.default_rng(4000), **THESIS_46)
    return data, truth


def _numgrad(fun, x, h=1e-6):
    g = np.empty_like(x)
    for i in range(len(x)):
        e = np.zeros_like(x)
        e[i] = h
        g[i] = (fun(x + e) - fun(x - e)) / (2 * h)
    return g


@pytest.mark.parametrize("diagonal", [True, False])
@pytest.mark.parametrize("reml", [True, False])
def test_analytic_theta_gradient_matches_numerical(small, diagonal, reml):
    data, _ = small
    f = parse_formula(F42 if diagonal else F42.replace("||", "|"))
    blk = fitmod.Blocks.from_stacked(stacked_stats(data, f), f)
    par = LmmParams(3, diagonal)
    rng = np.random.default_rng(1)
    for _ in range(3):
        theta = rng.normal(-1.0, 0.7, par.n_theta)
        ev = fitmod.evaluate(theta, blk, par, reml)
        num = _numgrad(lambda t: fitmod.evaluate(t, blk, par, reml, gradient=False).deviance, theta)
        assert_allclose(ev.grad, num, rtol=1e-5, atol=1e-5 * np.abs(num).max())


@pytest.mark.parametrize("reml", [True, False])
@pytest.mark.parametrize("covariate", [None, "speed_kmh"])
def test_analytic_delta_gradient_matches_numerical(hetero, reml, covariate):
    data, _ = hetero
    f = parse_formula(F42)
    codes, labels = group_codes(data, f.group)
    cols = stat_columns(f)
    u = rows_matrix(data, cols)
    rows = fitmod._Rows(
        u, codes, u[:, [cols.index(t) for t in f.fixed]], u[:, [cols.index(t) for t in f.random]], u[:, -1]
    )
    base = data["FM"].to_numpy() if covariate is None else data[covariate].to_numpy()
    logv = np.log(np.abs(base))
    par = LmmParams(3, True)
    for x in (np.array([-1.0, 0.5, -3.0, 0.3]), np.array([-2.0, 1.0, -4.0, 0.8])):
        _, g, _, _ = fitmod.deviance_delta(x, rows, f, par, reml, logv, len(labels), cols, labels)
        num = _numgrad(
            lambda y: fitmod.deviance_delta(y, rows, f, par, reml, logv, len(labels), cols, labels)[0], x
        )
        assert_allclose(g, num, rtol=1e-5, atol=1e-5 * np.abs(num).max())


def test_group_stats_are_additive_and_round_trip(small):
    data, _ = small
    f = parse_formula(F42)
    whole = group_stats(data, f)
    half = len(data) // 2
    a, b = group_stats(data.iloc[:half], f), group_stats(data.iloc[half:], f)
    for g, s in whole.items():
        parts = [x[g] for x in (a, b) if g in x]
        total = parts[0] if len(parts) == 1 else parts[0] + parts[1]
        assert total.n == s.n
        assert_allclose(total.crossprod, s.crossprod, rtol=1e-12)
    d = json.loads(json.dumps(whole["d01"].to_dict()))
    back = GroupStats.from_dict(d)
    assert back.columns == whole["d01"].columns and back.n == whole["d01"].n
    assert_allclose(back.crossprod, whole["d01"].crossprod, rtol=0)
    with pytest.raises(ValueError, match="cannot add"):
        whole["d01"] + GroupStats(("(Intercept)", "FM"), np.eye(2), 1)
    rows = data[data["driver"] == "d01"]
    X = rows_matrix(rows, stat_columns(f))
    assert_allclose(whole["d01"].crossprod, X.T @ X, rtol=1e-12)


def test_fit_from_stats_equals_fit_from_rows(small):
    data, _ = small
    full = fit_lmm(data, F42)
    refit = fit_from_stats(group_stats(data, F42), F42)
    assert refit.converged
    assert refit.loglik == pytest.approx(full.loglik, abs=1e-8)
    assert_allclose(refit.beta, full.beta, rtol=1e-8)
    assert_allclose(list(refit.random_sd.values()), list(full.random_sd.values()), rtol=1e-6)
    assert refit.residuals_marginal is None and full.residuals_marginal is not None


def test_incremental_blup_equals_fit_blups_and_tracks_new_data(small):
    data, _ = small
    fit = fit_lmm(data, F42)
    stats = group_stats(data, F42)
    for g in ("d01", "d07"):
        assert_allclose(blup(fit, stats[g]), fit.blups[g], rtol=1e-9, atol=1e-12)
    # a new driver whose rows follow a known random effect: the BLUP approaches it as data accumulate
    new, truth = make_panel(1, 3000, rng=np.random.default_rng(99), **THESIS_42)
    b_true = truth.random_effects["d1"]
    acc = None
    errors = []
    for chunk in np.array_split(np.arange(len(new)), 6):
        s = group_stats(new.iloc[chunk], F42)["d1"]
        acc = s if acc is None else acc + s
        errors.append(np.abs(blup(fit, acc) - b_true)[0])
    assert errors[-1] < 0.5  # intercept within 0.5 mg/injection after 3000 s
    assert errors[-1] < errors[0]


def test_residuals_predict_and_fitted_are_consistent(small):
    data, _ = small
    fit = fit_lmm(data, F42)
    y = data["FM"].to_numpy()
    assert_allclose(fit.residuals_marginal, y - fit.predict(data), rtol=1e-10, atol=1e-9)
    assert_allclose(fit.residuals_conditional, y - fit.predict_groups(data), rtol=1e-10, atol=1e-9)
    one = data[data["driver"] == "d03"]
    assert_allclose(
        fit.predict(one, fit.blups["d03"]), fit.fitted[data["driver"].to_numpy() == "d03"], rtol=1e-12
    )
    # BLUP mean-zero-ish and conditional residuals orthogonal to Z within each group (normal equations)
    Z = rows_matrix(one, ["(Intercept)", "acc", "GasPedal"])
    rc = fit.residuals_conditional[data["driver"].to_numpy() == "d03"]
    D = fit.random_cov / fit.sigma**2
    assert_allclose(Z.T @ rc, np.linalg.solve(D, fit.blups["d03"]), rtol=1e-6)
    with pytest.raises(ValueError, match="random_effects must have shape"):
        fit.predict(one, np.zeros(2))


def test_icc_is_between_driver_share(small):
    data, _ = small
    fit = fit_model(data, "40")
    vb, ve = fit.random_sd["(Intercept)"] ** 2, fit.sigma**2
    assert fit.icc == pytest.approx(vb / (vb + ve))
    assert 0 < fit.icc < 1
    with pytest.raises(ValueError, match="null model"):
        _ = fit_lmm(data, F42).icc


def test_standardized_betas(small):
    data, _ = small
    fit = fit_lmm(data, F42)
    sy = data["FM"].std(ddof=0)
    for t in ("v2", "acc", "GasPedal"):
        assert fit.standardized_betas[t] == pytest.approx(
            fit.fixed_effects[t] * data[t].std(ddof=0) / sy, rel=1e-9
        )


def test_boundary_random_effect_is_reported_not_hidden():
    beta = THESIS_42["beta"]
    data, _ = make_panel(
        15,
        200,
        beta=beta,
        random_sd={"(Intercept)": 1.0, "acc": 5.0, "GasPedal": 0.0},
        sigma=3.0,
        rng=np.random.default_rng(5),
    )
    fit = fit_lmm(data, F42)
    assert fit.converged
    if fit.random_sd["GasPedal"] < 1e-4:
        assert any("GasPedal" in w and "boundary" in w for w in fit.warnings)
    assert fit.random_sd["GasPedal"] < 0.02


def test_fit_from_10000_driver_stats_is_fast_and_right():
    rng = np.random.default_rng(11)
    data, truth = make_panel(10_000, 30, rng=rng, **THESIS_42)
    stats = group_stats(data, F42)
    fit_from_stats(stats, F42, intervals=False)  # warm numba caches
    import time

    t0 = time.perf_counter()
    fit = fit_from_stats(stats, F42)
    elapsed = time.perf_counter() - t0
    assert fit.converged and fit.n_groups == 10_000
    assert elapsed < 15.0  # target < 1 s is measured by bench/lmm.py; this only guards against regressions
    for t, sd in truth.random_sd.items():
        lo, hi = fit.random_sd_ci[t]
        assert lo < sd < hi


def test_validation_metrics_definitions():
    x = np.array([10.0, 20.0, 0.0, 40.0])
    xh = np.array([11.0, 18.0, 1.0, 40.0])
    g = np.array(["a", "a", "b", "b"])
    m = validation_metrics(x, xh, g)
    assert_allclose(m.err_inst, [0.1, 0.1, 0.0])
    assert m.n_zero == 1
    assert m.rmse == pytest.approx(math.sqrt((1 + 4 + 1 + 0) / 4))
    assert m.mape == pytest.approx(0.2 / 3)
    assert m.err_aggr == pytest.approx({"a": 1 / 30, "b": 1 / 40})
    with pytest.raises(ValueError, match="one length"):
        validation_metrics(x, xh[:3], g)


def test_validate_splits_drivers_and_scores_control_group(small):
    data, _ = small
    rep = validate(data, F42, rng=np.random.default_rng(3))
    assert set(rep.calibration_groups).isdisjoint(rep.control_groups)
    assert len(rep.calibration_groups) == 6 and len(rep.control_groups) == 6
    assert rep.fit.n_groups == 6
    # control drivers get only the population prediction, so their error is larger than the calibration's
    assert rep.control.rmse > rep.calibration.rmse
    assert 2.5 < rep.calibration.rmse < 4.5  # ≈ σ = 3.5
    again = validate(data, F42, rng=np.random.default_rng(3))
    assert again.control_groups == rep.control_groups
    with pytest.raises(ValueError, match="calibration_fraction"):
        split_groups(["a", "b", "c", "d"], calibration_fraction=1.0, rng=np.random.default_rng(0))


def test_input_errors_name_the_argument(small):
    data, _ = small
    with pytest.raises(ValueError, match="method"):
        fit_lmm(data, F42, method="GLS")
    with pytest.raises(ValueError, match="no column 'IntakeAirX'"):
        fit_lmm(data, "FM ~ IntakeAirX + (1 | driver)")
    with pytest.raises(ValueError, match="variance"):
        fit_lmm(data, F42, variance="exp")
    bad = data.copy()
    bad.loc[3, "acc"] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        fit_lmm(bad, F42)
    with pytest.raises(ValueError, match="at least 2 groups"):
        fit_lmm(data[data["driver"] == "d01"], F42)
    zero = data.assign(GasPedal=np.maximum(data["GasPedal"], 0.0))
    zero.loc[0, "GasPedal"] = 0.0
    with pytest.raises(ValueError, match="zero"):
        fit_lmm(zero, F42, variance="power:GasPedal")


def test_format_table_lays_out_like_table_5(small):
    data, _ = small
    text = format_table(fit_lmm(data, F42), "(42)")
    for needle in (
        "Model Label",
        "(42)",
        "AIC",
        "BIC",
        "logLik",
        "Fixed effect",
        "Intercept",
        "reStruct(driver)",
        "SD(b_i0)",
        "Scale",
    ):
        assert needle in text
    het = format_table(
        fit_lmm(make_panel(10, 200, rng=np.random.default_rng(4000), **THESIS_46)[0], F42, variance="power"),
        "(46)",
    )
    assert "Power(Fitted^δ)" in het


def test_row_order_does_not_matter(hetero):
    data, _ = hetero
    shuffled = data.sample(frac=1.0, random_state=0).reset_index(drop=True)
    for variance in (None, "power:speed_kmh"):
        a = fit_lmm(data, F42, variance=variance, intervals=False)
        b = fit_lmm(shuffled, F42, variance=variance, intervals=False)
        assert b.loglik == pytest.approx(a.loglik, abs=1e-6)
        assert_allclose(b.beta, a.beta, rtol=1e-7)
        assert_allclose(b.blups["d03"], a.blups["d03"], rtol=1e-6, atol=1e-9)
