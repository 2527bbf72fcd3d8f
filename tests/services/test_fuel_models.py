"""Fuel-model service: stored params round-trip to engine models that give the same predictions and BLUPs;
versions, the built-in default and drivers' per-trip statistics in a real database."""

from __future__ import annotations

import json
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from numpy.testing import assert_allclose
from sqlalchemy import delete, event, select

from app.blobstore import BlobStore
from app.db import unit_of_work
from app.engine import fuel_models as engine_fuel_models
from app.engine.lmm import MODELS, GroupStats, LmmFit, blup, fit_lmm, group_stats, parse_formula
from app.engine.signals import design_frame
from app.engine.synth.panel import THESIS_42, make_panel
from app.models import DriverStats, DriverTripStats, FuelModelVersion, Trip
from app.services import fuel_models as svc
from app.services import trips as trips_service
from app.services.auth import Principal
from app.services.trips import Storage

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
    # (effects other than the default's, so that falling back to the built-in model would fail)
    no_sigma = {"fixed_effects": {"(Intercept)": 5.0, "v2": 1.0, "acc": 10.0, "GasPedal": 0.2}}
    population = svc.fuel_model_from_params(svc.BUILTIN_FORMULA, no_sigma)
    assert isinstance(population, engine_fuel_models.LinearFuelModel)
    # ... with the given effects on the right terms, by hand at 25 m/s, 0.4 m/s², 30 % pedal (v2 = 6.25):
    # 5.0 + 1.0·6.25 + 10.0·0.4 + 0.2·30 = 21.25 mg; "isinstance" alone passed any linear model
    assert population.fixed_effects == no_sigma["fixed_effects"]
    assert_allclose(population.predict(design_frame([25.0], [0.4], [30.0])), [21.25], rtol=1e-12)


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


def _trips(session_factory, tenant, count: int) -> list[int]:
    """``count`` trip rows of the tenant's first vehicle and driver (committed; no trace behind them)."""
    with unit_of_work(session_factory) as session:
        rows = [
            Trip(
                fleet_id=tenant.fleet_id,
                vehicle_id=tenant.vehicle_id,
                driver_id=tenant.driver_id,
                source_format="csv",
                filename=f"t{i}.csv",
                blob_sha256=f"{i:064x}",
                size_bytes=1,
                duration_s=60.0,
            )
            for i in range(count)
        ]
        session.add_all(rows)
        session.flush()
        return [r.id for r in rows]


def _two_trips_saved(session_factory, tenant, a, b) -> tuple[int, int, int]:
    """Two trips of the tenant's driver with shares ``a`` and ``b`` saved under the built-in model (committed)."""
    t1, t2 = _trips(session_factory, tenant, 2)
    with unit_of_work(session_factory) as session:
        model_id = svc.builtin_fuel_model(session, tenant.fleet_id).id
        svc.save_driver_trip_stats(session, tenant.driver_id, model_id, t1, a)
        svc.save_driver_trip_stats(session, tenant.driver_id, model_id, t2, b)
    return model_id, t1, t2


def _total(session, model_id: int) -> GroupStats:
    return GroupStats.from_dict(
        session.scalars(select(DriverStats).where(DriverStats.fuel_model_id == model_id)).one().stats
    )


def _assert_stats_equal(got: GroupStats, want: GroupStats) -> None:
    assert got.columns == want.columns and got.n == want.n
    assert_allclose(got.crossprod, want.crossprod, rtol=1e-9, atol=1e-9)
    assert got.sum_log_w == pytest.approx(want.sum_log_w, abs=1e-9)


@pytest.fixture(scope="module")
def shares(panel) -> list[GroupStats]:
    """Per-trip statistics computed independently: four drivers' data of the panel stand for four trips."""
    stats = group_stats(panel[0], F42)
    return [stats[g] for g in ("d01", "d02", "d03", "d04")]


def test_driver_trip_stats_replace_rather_than_add(session_factory, tenant, shares) -> None:
    a, b, c, _ = shares
    t1, t2 = _trips(session_factory, tenant, 2)
    with unit_of_work(session_factory) as session:
        model_id = svc.builtin_fuel_model(session, tenant.fleet_id).id
        svc.save_driver_trip_stats(session, tenant.driver_id, model_id, t1, a)
        svc.save_driver_trip_stats(session, tenant.driver_id, model_id, t2, b)
        svc.save_driver_trip_stats(session, tenant.driver_id, model_id, t1, a)  # re-scored: replaced
    with unit_of_work(session_factory) as session:
        row = session.scalars(select(DriverStats)).one()
        assert "trips" not in row.stats and row.n == a.n + b.n
        _assert_stats_equal(GroupStats.from_dict(row.stats), a + b)
        _assert_stats_equal(svc.driver_stats_excluding(session, tenant.driver_id, model_id, F42), a + b)
        # the trip re-scored with other numbers: its share is replaced, not added
        svc.save_driver_trip_stats(session, tenant.driver_id, model_id, t1, c)
    with unit_of_work(session_factory) as session:
        _assert_stats_equal(_total(session, model_id), b + c)
        shares_rows = session.scalars(select(DriverTripStats).order_by(DriverTripStats.trip_id)).all()
        assert [(r.trip_id, r.n) for r in shares_rows] == [(t1, c.n), (t2, b.n)]
        _assert_stats_equal(GroupStats.from_dict(shares_rows[0].stats), c)
        assert {r.driver_id for r in shares_rows} == {tenant.driver_id}
        without = svc.driver_stats_excluding(session, tenant.driver_id, model_id, F42, exclude_trip_id=t1)
        _assert_stats_equal(without, b)
        svc.save_driver_trip_stats(session, tenant.driver_id, model_id, t2, None)  # share removed
        _assert_stats_equal(svc.driver_stats_excluding(session, tenant.driver_id, model_id, F42), c)
        assert (
            svc.driver_stats_excluding(session, tenant.driver_id, model_id, F42, exclude_trip_id=t1) is None
        )
        # another formula's columns under the same model row: nothing over them
        assert (
            svc.driver_stats_excluding(session, tenant.driver_id, model_id, "FM ~ 1 + v2 + (1 | driver)")
            is None
        )


def test_totals_are_the_sum_of_independent_trip_stats_and_json_does_not_grow(
    session_factory, tenant, shares
) -> None:
    ids = _trips(session_factory, tenant, len(shares))
    sizes = []
    with unit_of_work(session_factory) as session:
        model_id = svc.builtin_fuel_model(session, tenant.fleet_id).id
    for trip_id, share in zip(ids, shares, strict=True):
        with unit_of_work(session_factory) as session:
            row = svc.save_driver_trip_stats(session, tenant.driver_id, model_id, trip_id, share)
            sizes.append(len(json.dumps(row.stats)))
    with session_factory() as session:
        want = shares[0] + shares[1] + shares[2] + shares[3]
        _assert_stats_equal(_total(session, model_id), want)
        assert session.scalars(select(DriverStats)).one().n == want.n
        rows = session.scalars(select(DriverTripStats).where(DriverTripStats.fuel_model_id == model_id)).all()
        assert sorted(r.trip_id for r in rows) == ids  # one row per scored trip of the driver under the model
        for i, trip_id in enumerate(ids):
            others = [s for j, s in enumerate(shares) if j != i]
            _assert_stats_equal(
                svc.driver_stats_excluding(session, tenant.driver_id, model_id, F42, exclude_trip_id=trip_id),
                others[0] + others[1] + others[2],
            )
    # the total's JSON holds one k×k matrix whatever the number of trips (digits may vary by a few)
    assert max(sizes) - min(sizes) < 0.2 * min(sizes)


def test_excluding_reads_the_total_and_one_share_only(session_factory, tenant, shares) -> None:
    """``driver_stats_excluding`` reads two rows, and saving a share never loads the other trips' shares."""
    ids = _trips(session_factory, tenant, 3)
    with unit_of_work(session_factory) as session:
        model_id = svc.builtin_fuel_model(session, tenant.fleet_id).id
        for trip_id, share in zip(ids, shares[:3], strict=True):
            svc.save_driver_trip_stats(session, tenant.driver_id, model_id, trip_id, share)
    statements: list[tuple[str, object]] = []

    def record(_conn, _cursor, statement, parameters, _context, _executemany) -> None:
        statements.append((statement, parameters))

    with unit_of_work(session_factory) as session:
        engine = session.get_bind()
        event.listen(engine, "before_cursor_execute", record)
        try:
            got = svc.driver_stats_excluding(session, tenant.driver_id, model_id, F42, exclude_trip_id=ids[1])
            reads = [s for s, _ in statements if s.lstrip().upper().startswith("SELECT")]
            statements.clear()
            svc.save_driver_trip_stats(session, tenant.driver_id, model_id, ids[0], shares[3])
        finally:
            event.remove(engine, "before_cursor_execute", record)
    _assert_stats_equal(got, shares[0] + shares[2])
    assert len(reads) == 2 and "driver_trip_stats.trip_id =" in reads[1]
    share_reads = [
        s for s, _ in statements if "driver_trip_stats.stats" in s and s.lstrip().upper().startswith("SELECT")
    ]
    assert share_reads and all("driver_trip_stats.trip_id =" in s for s in share_reads)
    with session_factory() as session:
        _assert_stats_equal(_total(session, model_id), shares[3] + shares[1] + shares[2])


def test_deleting_a_trip_takes_its_share_out_of_the_total(session_factory, settings, tenant, shares) -> None:
    a, b, _, _ = shares
    model_id, t1, t2 = _two_trips_saved(session_factory, tenant, a, b)
    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    admin = Principal(kind="user", fleet_id=tenant.fleet_id, token_id=None, role="admin")
    with unit_of_work(session_factory) as session:
        trips_service.delete_trip(session, storage, admin, t1)
    with session_factory() as session:
        _assert_stats_equal(_total(session, model_id), b)
        assert session.scalars(select(DriverStats)).one().n == b.n
        assert [r.trip_id for r in session.scalars(select(DriverTripStats))] == [t2]
    with unit_of_work(session_factory) as session:
        trips_service.delete_trip(session, storage, admin, t2)
    with session_factory() as session:
        row = session.scalars(select(DriverStats)).one()
        # nothing left: exact zeros, no floating residue of the subtractions
        assert row.n == 0 and row.stats["sum_log_w"] == 0.0
        assert np.all(np.asarray(row.stats["crossprod"]) == 0.0)
        assert session.scalars(select(DriverTripStats)).all() == []
        assert svc.driver_stats_excluding(session, tenant.driver_id, model_id, F42) is None


def test_delete_through_the_api_corrects_the_total(client, session_factory, tenant, shares) -> None:
    a, b, _, _ = shares
    model_id, t1, t2 = _two_trips_saved(session_factory, tenant, a, b)
    response = client.delete(f"/api/v1/trips/{t2}", headers=tenant.auth("admin"))
    assert response.status_code == 204
    with session_factory() as session:
        _assert_stats_equal(_total(session, model_id), a)
        assert (
            svc.driver_stats_excluding(session, tenant.driver_id, model_id, F42, exclude_trip_id=t1) is None
        )


def test_missing_share_or_changed_columns_recompute_from_the_rows(
    session_factory, tenant, shares, panel
) -> None:
    a, b, c, _ = shares
    t1, t2, t3 = _trips(session_factory, tenant, 3)
    with unit_of_work(session_factory) as session:
        model_id = svc.builtin_fuel_model(session, tenant.fleet_id).id
        svc.save_driver_trip_stats(session, tenant.driver_id, model_id, t1, a)
        svc.save_driver_trip_stats(session, tenant.driver_id, model_id, t2, b)
        # a trip row deleted behind the service's back: the cascade drops its share, the total keeps it
        session.execute(delete(Trip).where(Trip.id == t2))
    with unit_of_work(session_factory) as session:
        _assert_stats_equal(_total(session, model_id), a + b)
        svc.save_driver_trip_stats(session, tenant.driver_id, model_id, t3, c)  # Σ n differs: recomputed
    with unit_of_work(session_factory) as session:
        _assert_stats_equal(_total(session, model_id), a + c)
        # the formula's columns change under the same model row: the shares over the old columns go
        other = group_stats(panel[0], "FM ~ 1 + v2 + (1 | driver)")["d05"]
        svc.save_driver_trip_stats(session, tenant.driver_id, model_id, t1, other)
    with session_factory() as session:
        _assert_stats_equal(_total(session, model_id), other)
        assert [r.trip_id for r in session.scalars(select(DriverTripStats))] == [t1]


def test_concurrent_shares_of_one_driver_all_count(session_factory, tenant, shares) -> None:
    """Two workers saving different trips of one driver at the same moment, three times: no lost update
    (both read the total before either writes), no duplicate row."""
    rounds = 3
    ids = _trips(session_factory, tenant, 2 * rounds)
    with unit_of_work(session_factory) as session:
        model_id = svc.builtin_fuel_model(session, tenant.fleet_id).id

    def work(trip_id: int, share: GroupStats, barrier: threading.Barrier) -> None:
        with unit_of_work(session_factory) as session:
            svc.driver_stats_excluding(session, tenant.driver_id, model_id, F42, exclude_trip_id=trip_id)
            barrier.wait(timeout=10)
            svc.save_driver_trip_stats(session, tenant.driver_id, model_id, trip_id, share)

    with ThreadPoolExecutor(max_workers=2) as pool:
        for r in range(rounds):
            barrier = threading.Barrier(2)
            futures = [pool.submit(work, ids[2 * r + i], shares[i], barrier) for i in range(2)]
            for f in futures:
                f.result(timeout=60)
    with session_factory() as session:
        want = shares[0] + shares[1]
        for _ in range(rounds - 1):
            want = want + shares[0] + shares[1]
        _assert_stats_equal(_total(session, model_id), want)
        assert session.scalars(select(DriverStats)).one().n == want.n
        assert sorted(r.trip_id for r in session.scalars(select(DriverTripStats))) == ids
