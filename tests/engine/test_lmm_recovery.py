"""Known-truth recovery: fits of seeded generator panels find the parameters that generated them."""

from __future__ import annotations

import numpy as np
import pytest

from app.engine.lmm import MODELS, fit_lmm
from app.engine.synth.panel import THESIS_42, THESIS_46, make_panel

F42 = MODELS["42"].formula


def _inside(lo_hi, value, slack=1.0):
    lo, hi = lo_hi
    mid = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo) * slack
    return mid - half <= value <= mid + half


@pytest.mark.parametrize("seed", [21, 22])
def test_homoscedastic_model_42_recovers_truth(seed):
    data, truth = make_panel(40, 400, rng=np.random.default_rng(seed), **THESIS_42)
    fit = fit_lmm(data, F42)
    assert fit.converged
    z = 2.576  # 99 % for the fixed effects (two seeds x four terms)
    for term, b in truth.beta.items():
        se = fit.fixed_effects_se[term]
        assert abs(fit.fixed_effects[term] - b) < z * se, (term, fit.fixed_effects[term], b, se)
    for term, sd in truth.random_sd.items():
        assert _inside(fit.random_sd_ci[term], sd, slack=1.3), (term, fit.random_sd_ci[term], sd)
    assert _inside(fit.sigma_ci, truth.sigma, slack=1.3)
    # BLUPs track the drawn random effects
    drawn = np.stack([truth.random_effects[g] for g in fit.groups])
    est = np.stack([fit.blups[g] for g in fit.groups])
    for j in range(3):
        assert np.corrcoef(drawn[:, j], est[:, j])[0, 1] > 0.8


def test_full_covariance_recovers_diagonal_truth():
    data, truth = make_panel(40, 400, rng=np.random.default_rng(23), **THESIS_42)
    fit = fit_lmm(data, F42.replace("||", "|"))
    assert fit.converged
    off = fit.random_cor[np.tril_indices(3, -1)]
    assert np.all(np.abs(off) < 0.45)  # true correlations are 0; 40 drivers give SE ≈ 0.15
    for term, sd in truth.random_sd.items():
        assert _inside(fit.random_sd_ci[term], sd, slack=1.3)


@pytest.mark.parametrize(("covariate", "variance"), [("speed_kmh", "power:speed_kmh"), (None, "power")])
def test_varpower_recovers_delta_and_sigma(covariate, variance):
    kw = dict(THESIS_46)
    if covariate is not None:
        kw.update(sigma=0.05, delta=1.0)
    else:  # a larger intercept keeps the fitted values well away from 0, where |fitted|^delta degenerates
        kw["beta"] = {**kw["beta"], "(Intercept)": 25.0}
    data, truth = make_panel(20, 500, rng=np.random.default_rng(24), variance_covariate=covariate, **kw)
    fit = fit_lmm(data, F42, variance=variance)
    assert fit.converged, fit.message
    assert _inside(fit.delta_ci, truth.delta, slack=1.3), (fit.delta_ci, truth.delta)
    assert _inside(fit.sigma_ci, truth.sigma, slack=1.3), (fit.sigma_ci, truth.sigma)
    for term, b in truth.beta.items():
        assert abs(fit.fixed_effects[term] - b) < 3.0 * fit.fixed_effects_se[term]
