"""Fuel-model service: stored params round-trip to engine models that give the same predictions and BLUPs;
versions, the built-in default and drivers' per-trip statistics in a real database."""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose
from sqlalchemy import select

from app.db import unit_of_work
from app.engine import fuel_models as engine_fuel_models
from app.engine.lmm import MODELS, GroupStats, LmmFit, blup, fit_lmm, group_stats, parse_formula
from app.engine.synth.panel import THESIS_42, make_panel
from app.models import DriverStats, FuelModelVersion
from app.services import fuel_models as svc

F42 = MODELS["42"].formula


@pytest.fixture(scope="module")
def panel():
    data, truth = make_panel(10, 150, rng=np.random.default_rng(21), **THESIS_42)
    return data, truth


@pytest.fixture(scope="module")
def fit(panel) -> LmmFit:
    return fit_lmm(panel[0], F42)


def _through_json(params: dict) -> dict:
    return json.loads(json.dumps(params, allow_nan=False))


def test_json_safe_turns_nan_and_numpy_into_json() -> None:
    value = {
        "a": np.float64("nan"),
        "b": [np.inf, 1.5, np.int64(3)],
        "c": np.array([[1.0, np.nan]]),
        "d": None,
    }
    assert svc.json_safe(value) == {"a": None, "b": [None, 1.5, 3], "c": [[1.0, None]], "d": None}
    json.dumps(svc.json_safe(value), allow_nan=False)


def test_lmm_fit_round_trips_predictions_and_blups(panel, fit) -> None:
    data, _ = panel
    params = _through_json(svc.fuel_model_params(fit))
    model = svc.fuel_model_from_params(F42, params)
    assert isinstance(model, LmmFit)
    assert model.random_terms == fit.random_terms and model.fixed_terms == fit.fixed_terms
    b = np.array([0.7, -2.0, 0.03])
    assert_allclose(model.predict(data, b), fit.predict(data, b), rtol=1e-12)
    # a driver the fit has not seen: the rebuilt model's BLUP from statistics equals the original's
    new, _truth = make_panel(1, 400, rng=np.random.default_rng(5), **THESIS_42)
    stats = group_stats(new, F42)["d1"]
    assert_allclose(blup(model, stats), blup(fit, stats), rtol=1e-10, atol=1e-12)
    # and equals the fit's own BLUPs for its drivers
    for g, st in group_stats(data, F42).items():
        assert_allclose(blup(model, st), fit.blups[g], rtol=1e-8, atol=1e-10)
    assert model.sigma == pytest.approx(fit.sigma, rel=1e-12)


def test_fit_model_json_without_theta_rebuilds_theta_from_delta(panel, fit) -> None:
    """``ecoleaf fit-model --json`` output (SDs, σ, no θ): Δ = D/σ² gives the same BLUP as the fit."""
    summary = _through_json(fit.to_dict())
    assert "theta" not in summary
    model = svc.fuel_model_from_params(F42, summary)
    assert isinstance(model, LmmFit)
    stats = group_stats(panel[0], F42)
    for g in list(stats)[:3]:
        assert_allclose(blup(model, stats[g]), fit.blups[g], rtol=1e-6, atol=1e-8)


def test_linear_model_round_trip_is_the_population_model() -> None:
    default = engine_fuel_models.thesis_default_model()
    params = _through_json(svc.fuel_model_params(default))
    model = svc.fuel_model_from_params(svc.BUILTIN_FORMULA, params)
    assert isinstance(model, engine_fuel_models.LinearFuelModel)
    assert model == default
    # params without σ cannot give a BLUP: a linear (population) model
    no_sigma = {"fixed_effects": {"(Intercept)": 6.8, "v2": 0.77, "acc": 12.95, "GasPedal": 0.23}}
    assert isinstance(
        svc.fuel_model_from_params(svc.BUILTIN_FORMULA, no_sigma), engine_fuel_models.LinearFuelModel
    )


def test_fixed_only_model_is_linear() -> None:
    model = svc.fuel_model_from_params(
        "FM ~ 1 + v2", {"fixed_effects": {"(Intercept)": 1.0, "v2": 2.0}, "sigma": 1.0}
    )
    assert isinstance(model, engine_fuel_models.LinearFuelModel) and model.random_terms == ()
    assert model.beta == (1.0, 2.0)


def test_linear_formula_is_the_thesis_notation() -> None:
    assert svc.linear_formula(engine_fuel_models.thesis_default_model()) == F42
    assert parse_formula(svc.linear_formula(engine_fuel_models.thesis_default_model())).random == (
        "(Intercept)",
        "acc",
        "GasPedal",
    )


def test_bad_params_name_what_is_wrong() -> None:
    with pytest.raises(ValueError, match="fixed_effects"):
        svc.fuel_model_from_params(F42, {"kind": "lmm", "theta": [0.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match="theta"):
        svc.fuel_model_from_params(
            F42,
            {
                "kind": "lmm",
                "theta": [0.0],
                "sigma": 1.0,
                "fixed_effects": {"(Intercept)": 1, "v2": 1, "acc": 1, "GasPedal": 1},
            },
        )


def test_versions_active_model_and_builtin(session_factory, tenant, fit) -> None:
    with unit_of_work(session_factory) as session:
        active = svc.active_fuel_model(session, tenant.fleet_id)
        assert active.builtin and active.row.version == svc.BUILTIN_VERSION
        assert active.row.method == svc.BUILTIN_METHOD and not active.row.active
        assert active.model == engine_fuel_models.thesis_default_model()
        # asking again reuses the same built-in row
        assert svc.active_fuel_model(session, tenant.fleet_id).row.id == active.row.id
        v1 = svc.store_fuel_model(session, tenant.fleet_id, fit)
        v2 = svc.store_fuel_model(session, tenant.fleet_id, engine_fuel_models.thesis_heteroscedastic_model())
    with unit_of_work(session_factory) as session:
        rows = session.scalars(
            select(FuelModelVersion)
            .where(FuelModelVersion.fleet_id == tenant.fleet_id)
            .order_by(FuelModelVersion.version)
        ).all()
        assert [(r.version, r.active) for r in rows] == [(0, False), (1, False), (2, True)]
        assert (v1.version, v2.version) == (1, 2)
        session.execute(
            FuelModelVersion.__table__.update().where(FuelModelVersion.id == v2.id).values(active=False)
        )
        session.execute(
            FuelModelVersion.__table__.update().where(FuelModelVersion.id == v1.id).values(active=True)
        )
    with unit_of_work(session_factory) as session:
        active = svc.active_fuel_model(session, tenant.fleet_id)
        assert not active.builtin and active.row.id == v1.id and isinstance(active.model, LmmFit)
        assert active.model.fixed_effects == pytest.approx(fit.fixed_effects, rel=1e-12)


def test_driver_trip_stats_replace_rather_than_add(session_factory, tenant, panel) -> None:
    stats = group_stats(panel[0], F42)
    a, b = stats["d01"], stats["d02"]
    with unit_of_work(session_factory) as session:
        model_id = svc.builtin_fuel_model(session, tenant.fleet_id).id
        svc.save_driver_trip_stats(session, tenant.driver_id, model_id, 11, a)
        svc.save_driver_trip_stats(session, tenant.driver_id, model_id, 12, b)
        svc.save_driver_trip_stats(session, tenant.driver_id, model_id, 11, a)  # re-scored: replaced
    with unit_of_work(session_factory) as session:
        row = session.scalars(select(DriverStats)).one()
        total = GroupStats.from_dict(row.stats)
        assert row.n == a.n + b.n == total.n
        assert_allclose(total.crossprod, (a + b).crossprod, rtol=1e-12)
        without = svc.driver_stats_excluding(session, tenant.driver_id, model_id, F42, exclude_trip_id=11)
        assert_allclose(without.crossprod, b.crossprod, rtol=1e-12)
        svc.save_driver_trip_stats(session, tenant.driver_id, model_id, 12, None)
        only_a = svc.driver_stats_excluding(session, tenant.driver_id, model_id, F42)
        assert only_a.n == a.n
        assert (
            svc.driver_stats_excluding(session, tenant.driver_id, model_id, F42, exclude_trip_id=11) is None
        )
