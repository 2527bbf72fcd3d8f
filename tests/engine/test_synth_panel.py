"""The seeded thesis-like panel generator: ranges, reproducibility, and that its truth is what it says."""

from __future__ import annotations

import numpy as np
import pytest

from app.engine.synth.panel import THESIS_42, THESIS_46, make_panel, panel_checksum


def test_shape_ranges_and_reproducibility():
    a, truth = make_panel(6, 500, rng=np.random.default_rng(1), **THESIS_42)
    b, _ = make_panel(6, 500, rng=np.random.default_rng(1), **THESIS_42)
    c, _ = make_panel(6, 500, rng=np.random.default_rng(2), **THESIS_42)
    assert len(a) == 3000 and a["driver"].nunique() == 6
    assert panel_checksum(a) == panel_checksum(b) != panel_checksum(c)
    assert a["speed_kmh"].between(10, 130).all()
    assert a["GasPedal"].between(0, 100).all()
    assert a["acc"].between(-3, 3).all()
    np.testing.assert_allclose(a["v2"], (a["speed_kmh"] / 3.6) ** 2 / 100)
    assert truth.delta is None and set(truth.random_effects) == set(a["driver"].unique())


def test_response_follows_the_stated_model():
    data, truth = make_panel(4, 4000, rng=np.random.default_rng(3), **THESIS_42)
    b = np.array([truth.beta[k] for k in ("(Intercept)", "v2", "acc", "GasPedal")])
    re = np.stack([truth.random_effects[g] for g in data["driver"]])
    mu = (
        b[0]
        + b[1] * data["v2"]
        + b[2] * data["acc"]
        + b[3] * data["GasPedal"]
        + re[:, 0]
        + re[:, 1] * data["acc"]
        + re[:, 2] * data["GasPedal"]
    )
    eps = data["FM"] - mu
    assert eps.std() == pytest.approx(THESIS_42["sigma"], rel=0.03)
    assert abs(eps.mean()) < 0.1


@pytest.mark.parametrize("covariate", [None, "speed_kmh"])
def test_heteroscedastic_residuals_scale_as_power(covariate):
    kw = dict(THESIS_46)
    data, truth = make_panel(5, 4000, rng=np.random.default_rng(4), variance_covariate=covariate, **kw)
    b = np.array([truth.beta[k] for k in ("(Intercept)", "v2", "acc", "GasPedal")])
    re = np.stack([truth.random_effects[g] for g in data["driver"]])
    mu = (
        b[0]
        + b[1] * data["v2"]
        + b[2] * data["acc"]
        + b[3] * data["GasPedal"]
        + re[:, 0]
        + re[:, 1] * data["acc"]
        + re[:, 2] * data["GasPedal"]
    ).to_numpy()
    v = np.abs(mu) if covariate is None else data[covariate].to_numpy()
    z = (data["FM"].to_numpy() - mu) / (truth.sigma * v**truth.delta)
    assert z.std() == pytest.approx(1.0, rel=0.03)
    keep = v > 1
    slope = np.polyfit(np.log(v[keep]), np.log((data["FM"].to_numpy() - mu)[keep] ** 2), 1)[0]
    assert slope / 2 == pytest.approx(truth.delta, abs=0.08)


def test_input_errors_name_the_argument():
    with pytest.raises(ValueError, match="beta"):
        make_panel(
            2, 10, beta={"v2": 1.0}, random_sd=THESIS_42["random_sd"], sigma=1.0, rng=np.random.default_rng(0)
        )
    with pytest.raises(ValueError, match="sigma"):
        make_panel(
            2,
            10,
            beta=THESIS_42["beta"],
            random_sd=THESIS_42["random_sd"],
            sigma=-1.0,
            rng=np.random.default_rng(0),
        )
    with pytest.raises(ValueError, match="rng"):
        make_panel(2, 10, rng=1, **THESIS_42)
    with pytest.raises(ValueError, match="variance_covariate"):
        make_panel(
            2,
            10,
            rng=np.random.default_rng(0),
            variance_covariate="x",
            delta=0.5,
            beta=THESIS_42["beta"],
            random_sd=THESIS_42["random_sd"],
            sigma=1.0,
        )
