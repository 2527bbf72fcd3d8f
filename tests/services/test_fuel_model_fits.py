"""Fleet fuel-model fits as jobs on a synthetic fleet uploaded through the services: the stored version equals
the engine's functions on the same calibration rows (built here from the uploaded bytes), the split is by driver
and reproducible, activation makes the version the one scoring uses, and a failed fit says why."""

from __future__ import annotations

import hashlib
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose
from scipy import stats as sps
from sqlalchemy import select

from app.blobstore import BlobStore
from app.db import unit_of_work
from app.engine import lmm, vehicle
from app.engine.pipeline import score_trip
from app.engine.synth.panel import THESIS_42, make_panel
from app.engine.synth.traffic import make_trip, write_canonical_csv
from app.errors import Conflict
from app.jobs import run_job
from app.jobs.registry import JOB_ID_KINDS
from app.models import DriverEffects, FuelModelVersion, Job, MinuteScore, Trip
from app.services import fuel_model_fits as fits
from app.services import fuel_models as fuel_model_service
from app.services.auth import Principal
from app.services.trips import Storage
from tests.services.fleet_trips import fuel_rows, synthetic_trips, upload_fleet

F42 = lmm.MODELS["42"].formula
F43 = lmm.MODELS["43"].formula
N_DRIVERS = 8


@pytest.fixture(scope="module")
def trips_csv(tmp_path_factory) -> list[bytes]:
    return synthetic_trips(tmp_path_factory.mktemp("fleet"), N_DRIVERS)


@pytest.fixture
def storage(settings) -> Storage:
    return Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)


def _manager(tenant) -> Principal:
    return Principal(kind="user", fleet_id=tenant.fleet_id, token_id=None, role="manager")


def _fit(session_factory, settings, tenant, request: fits.FitRequest) -> tuple[int, str]:
    """Ask for a fit and run its job; returns (version id, job status)."""
    with unit_of_work(session_factory) as session:
        row, job = fits.request_fit(session, _manager(tenant), request)
        version_id, job_id = row.id, job.id
    return version_id, run_job(session_factory, job_id, settings)


def _version(session_factory, version_id: int) -> FuelModelVersion:
    with session_factory() as session:
        return session.get(FuelModelVersion, version_id)


def _groups(rows, driver_ids) -> np.ndarray:
    return rows["driver"].isin([f"driver:{d}" for d in driver_ids]).to_numpy()


def test_the_fit_job_stores_what_the_engine_computes_on_the_calibration_rows(
    session_factory, settings, storage, tenant, trips_csv
) -> None:
    fleet = upload_fleet(session_factory, storage, tenant, trips_csv)
    assert fits.FIT_FUEL_MODEL in JOB_ID_KINDS
    version_id, status = _fit(session_factory, settings, tenant, fits.FitRequest(seed=3))
    assert status == "done"
    row = _version(session_factory, version_id)
    report = row.report
    assert row.version == 1 and not row.active and row.activated_at is None
    assert row.formula == F42 and row.method == "REML" and row.params["kind"] == "lmm"
    assert report["request"]["trip_ids"] == list(fleet.trip_ids)
    assert report["data"]["trips_used"] == list(fleet.trip_ids) and report["data"]["trips_skipped"] == []

    # the split is by driver: disjoint, covering every driver, and the engine's seeded rule
    cal, ctl = report["split"]["calibration"]["driver_ids"], report["split"]["control"]["driver_ids"]
    assert set(cal).isdisjoint(ctl) and sorted(cal + ctl) == sorted(fleet.driver_ids)
    want_cal, want_ctl = lmm.split_groups(
        [f"driver:{d}" for d in fleet.driver_ids], calibration_fraction=0.5, rng=np.random.default_rng(3)
    )
    assert cal == sorted(int(g.split(":")[1]) for g in want_cal)
    assert ctl == sorted(int(g.split(":")[1]) for g in want_ctl)
    assert len(cal) == round(0.5 * N_DRIVERS)

    # the same rows built here from the uploaded bytes, cut by that split
    rows = fuel_rows(fleet)
    assert report["data"]["n_rows"] == len(rows) and report["data"]["n_drivers"] == N_DRIVERS
    d_cal, d_ctl = rows.loc[_groups(rows, cal)], rows.loc[_groups(rows, ctl)]
    assert report["split"]["calibration"]["n_rows"] == len(d_cal)
    assert report["split"]["control"]["n_rows"] == len(d_ctl)
    fit = lmm.fit_lmm(d_cal, F42, method="REML")
    for term, value in fit.fixed_effects.items():
        assert row.params["fixed_effects"][term] == pytest.approx(value, rel=1e-8)
    table = {r["term"]: r for r in report["fit"]["fixed_effects"]}
    df = len(d_cal) - len(cal) - 3  # nlme: N - groups - terms varying within drivers
    for term, value in fit.fixed_effects.items():
        r, se = table[term], fit.fixed_effects_se[term]
        assert r["estimate"] == pytest.approx(value, rel=1e-8) and r["se"] == pytest.approx(se, rel=1e-6)
        assert r["df"] == df and r["t"] == pytest.approx(value / se, rel=1e-6)
        assert r["p"] == pytest.approx(2 * sps.t.sf(abs(value / se), df), rel=1e-5, abs=1e-300)
        half = sps.t.ppf(0.975, df) * se
        assert (r["ci_low"], r["ci_high"]) == pytest.approx((value - half, value + half), rel=1e-6)
        if term != "(Intercept)":
            assert r["standardized_beta"] == pytest.approx(fit.standardized_betas[term], rel=1e-6)
    rnd = {r["term"]: r for r in report["fit"]["random_effects"]}
    for term, sd in fit.random_sd.items():
        assert rnd[term]["sd"] == pytest.approx(sd, rel=1e-5, abs=1e-6)
    assert report["fit"]["sigma"]["estimate"] == pytest.approx(fit.sigma, rel=1e-8)
    assert report["fit"]["sigma"]["ci_low"] < fit.sigma < report["fit"]["sigma"]["ci_high"]
    assert report["fit"]["loglik"] == pytest.approx(fit.loglik, rel=1e-9)
    assert (report["fit"]["aic"], report["fit"]["bic"], report["fit"]["df"]) == pytest.approx(
        (fit.aic, fit.bic, fit.df), rel=1e-9
    )

    # LRTs: the engine's lrt on the two ML fits of the same rows (thesis Table 9: 43 vs 42)
    tests = {t["label"]: t for t in report["lrt"]}
    ml42, ml43 = lmm.fit_lmm(d_cal, F42, method="ML"), lmm.fit_lmm(d_cal, F43, method="ML")
    want = lmm.lrt(ml43, ml42)
    got = tests["model 43 vs model 42"]
    assert got["error"] is None and got["df_diff"] == 2
    assert (got["small"]["df"], got["big"]["df"]) == want.df
    assert got["l_ratio"] == pytest.approx(want.l_ratio, rel=1e-6)
    assert got["p_value"] == pytest.approx(want.p_value, rel=1e-5, abs=1e-300)
    assert got["big"]["loglik"] == pytest.approx(ml42.loglik, rel=1e-9)
    ri = lmm.fit_lmm(d_cal, "FM ~ 1 + v2 + acc + GasPedal + (1 | driver)", method="ML")
    slopes = tests["random intercept only vs model 42"]
    assert (
        slopes["l_ratio"] == pytest.approx(lmm.lrt(ri, ml42).l_ratio, rel=1e-6)
        and "boundary" in slopes["note"]
    )
    assert {"model 40 vs model 42", "model 42 vs model 46", "without v2 vs model 42"} <= set(tests)

    # ICC of the null model, the between-driver share
    null = lmm.fit_lmm(d_cal, "FM ~ 1 + (1 | driver)")
    assert report["icc"]["icc"] == pytest.approx(null.icc, rel=1e-6)
    assert report["icc"]["icc"] == pytest.approx(
        null.random_sd["(Intercept)"] ** 2 / (null.random_sd["(Intercept)"] ** 2 + null.sigma**2), rel=1e-6
    )

    # validation: the engine's metrics on the control rows (population prediction) and calibration rows (BLUPs)
    for side, data, predicted in (
        ("control", d_ctl, fit.predict(d_ctl)),
        ("calibration", d_cal, fit.predict_groups(d_cal)),
    ):
        m = lmm.validation_metrics(
            data["FM"].to_numpy(), predicted, data["driver"].to_numpy(), data["litres_per_fm"].to_numpy()
        )
        got = report["validation"][side]
        assert got["n_rows"] == len(data) and got["n_drivers"] == len(m.err_aggr)
        for key in ("rmse", "mape", "rmse_aggr", "mape_aggr"):
            assert got[key] == pytest.approx(getattr(m, key), rel=1e-6), key
        assert {r["driver_id"]: r["err_aggr"] for r in got["err_aggr"]} == pytest.approx(
            {int(g.split(":")[1]): v for g, v in m.err_aggr.items()}, rel=1e-6
        )
        assert got["err_inst_p50"] == pytest.approx(np.median(m.err_inst), rel=1e-6)
        ecmf = report["diagnostics"]["ecmf"]["err_inst"][side]
        assert ecmf["n"] == m.err_inst.size and ecmf["p"][-1] == 1.0 and ecmf["x"] == sorted(ecmf["x"])
        assert ecmf["x"][-1] == pytest.approx(m.err_inst.max(), rel=1e-6)
        aggr = report["diagnostics"]["ecmf"]["err_aggr"][side]
        assert aggr["x"] == pytest.approx(sorted(m.err_aggr.values()), rel=1e-6)
    # the control group's litres are C = Σ FM · l/mg of its drivers (eq. 51 with eq. 34)
    assert report["validation"]["control"]["rmse_aggr"] > 0

    # diagnostics: every calibration row in the histogram; the scatter is the fit's own points (all, < 2000)
    hist = report["diagnostics"]["residual_histogram"]
    assert sum(hist["counts"]) == len(d_cal) and len(hist["edges"]) == len(hist["counts"]) + 1
    assert hist["edges"][0] == pytest.approx(fit.residuals_marginal.min(), abs=1e-6)
    scatter = report["diagnostics"]["residuals_vs_fitted"]
    assert scatter["n_total"] == len(d_cal)
    assert_allclose(scatter["fitted"], fit.fitted, rtol=1e-6, atol=1e-6)
    assert_allclose(scatter["residual"], fit.residuals_conditional, rtol=1e-5, atol=1e-5)

    # the stored params rebuild the fitted model for scoring
    model = fuel_model_service.fuel_model_from_params(row.formula, row.params)
    assert_allclose(model.predict(d_ctl), fit.predict(d_ctl), rtol=1e-8)


def test_same_request_same_split_and_fit_other_seed_other_split(
    session_factory, settings, storage, tenant, trips_csv
) -> None:
    fleet = upload_fleet(session_factory, storage, tenant, trips_csv)
    splits, effects = [], []
    for seed in (5, 5, 11):
        version_id, status = _fit(session_factory, settings, tenant, fits.FitRequest(seed=seed, method="ML"))
        assert status == "done"
        row = _version(session_factory, version_id)
        splits.append(row.report["split"]["calibration"]["driver_ids"])
        effects.append(row.params["fixed_effects"])
        want, _ = lmm.split_groups(
            [f"driver:{d}" for d in fleet.driver_ids],
            calibration_fraction=0.5,
            rng=np.random.default_rng(seed),
        )
        assert splits[-1] == sorted(int(g.split(":")[1]) for g in want)
        assert row.method == "ML" and row.report["fit"]["method"] == "ML"
    assert splits[0] == splits[1] and effects[0] == pytest.approx(effects[1], rel=1e-12)
    assert splits[2] != splits[0]
    with session_factory() as session:
        versions = [v.row.version for v in fits.list_versions(session, _manager(tenant))]
    assert versions == [3, 2, 1]


def test_trips_without_usable_data_are_listed_and_too_few_drivers_fail_in_words(
    session_factory, settings, storage, tenant, trips_csv
) -> None:
    fleet = upload_fleet(session_factory, storage, tenant, trips_csv[:3])
    storage.trace_path(fleet.trip_ids[2]).unlink()
    storage.blobs.delete(hashlib.sha256(trips_csv[2]).hexdigest())
    version_id, status = _fit(session_factory, settings, tenant, fits.FitRequest(trip_ids=fleet.trip_ids))
    assert status == "failed"
    with session_factory() as session:
        view = fits.get_version(session, _manager(tenant), version_id)
        assert view.status == "failed" and not view.fitted and view.report is None
        assert view.error.startswith("FitError: The chosen trips give fuel-model data for 2 driver(s)")
        assert "needs at least 4" in view.error
        assert session.scalars(select(FuelModelVersion).where(FuelModelVersion.active.is_(True))).all() == []
    with unit_of_work(session_factory) as session, pytest.raises(Conflict, match="failed: FitError"):
        fits.activate_version(session, _manager(tenant), version_id)


def test_a_trace_that_gives_no_rows_is_skipped_with_its_reason(
    session_factory, settings, storage, tenant, trips_csv, tmp_path
) -> None:
    no_pedal, _ = make_trip("rural", 60.0, rng=np.random.default_rng(1))
    path = write_canonical_csv(no_pedal.drop(columns=["gas_pedal_pct"]), tmp_path / "nopedal.csv")
    fleet = upload_fleet(session_factory, storage, tenant, [*trips_csv[:4], path.read_bytes()])
    version_id, status = _fit(session_factory, settings, tenant, fits.FitRequest())
    assert status == "done"
    data = _version(session_factory, version_id).report["data"]
    assert data["trips_used"] == list(fleet.trip_ids[:4])
    assert [s["trip_id"] for s in data["trips_skipped"]] == [fleet.trip_ids[4]]
    assert "gas_pedal_pct" in data["trips_skipped"][0]["reason"]


def test_activation_makes_the_version_the_one_scoring_uses(
    session_factory, settings, storage, tenant, trips_csv
) -> None:
    fleet = upload_fleet(session_factory, storage, tenant, trips_csv[:5])
    scored = fleet.trip_ids[0]
    with session_factory() as session:
        upload_job = session.scalars(select(Job.id).where(Job.trip_id == scored)).one()
    assert run_job(session_factory, upload_job, settings) == "done"  # scored with the built-in model
    with session_factory() as session:
        before = session.scalars(select(MinuteScore).where(MinuteScore.trip_id == scored)).all()
        assert {m.explanation["fuel_model"]["version"] for m in before} == {0}
    version_id, status = _fit(session_factory, settings, tenant, fits.FitRequest())
    assert status == "done"
    other_id, _ = _fit(session_factory, settings, tenant, fits.FitRequest(seed=1))
    manager = _manager(tenant)
    with unit_of_work(session_factory) as session:
        fits.activate_version(session, manager, other_id)
    with unit_of_work(session_factory) as session:
        view, jobs = fits.activate_version(session, manager, version_id, rescore=True)
        assert view.row.active and view.row.activated_at is not None
    with session_factory() as session:
        active = session.scalars(
            select(FuelModelVersion).where(
                FuelModelVersion.fleet_id == tenant.fleet_id, FuelModelVersion.active.is_(True)
            )
        ).all()
        assert [r.id for r in active] == [version_id]
        assert session.get(FuelModelVersion, other_id).activated_at is not None
        assert fuel_model_service.active_fuel_model(session, tenant.fleet_id).row.id == version_id
        views = {v.row.version: v for v in fits.list_versions(session, manager)}
        assert sorted(views) == [0, 1, 2]  # the built-in row, made when the first trip was scored
        assert views[0].builtin and views[0].fitted and views[0].status is None and not views[0].row.active
        assert views[1].status == views[2].status == "done" and views[1].row.active
        queued = session.scalars(select(Job).where(Job.id.in_(jobs))).all()
        assert [j.trip_id for j in queued] == [scored]  # the only scored trip; the others' jobs are queued
    assert run_job(session_factory, jobs[0], settings) == "done"

    # the re-scored minutes are those of the new model: the engine run here with it gives the same numbers
    row = _version(session_factory, version_id)
    model = fuel_model_service.fuel_model_from_params(row.formula, row.params)
    with session_factory() as session:
        trip = session.get(Trip, scored)
        after = session.scalars(
            select(MinuteScore).where(MinuteScore.trip_id == scored).order_by(MinuteScore.minute_index)
        ).all()
        effects = session.scalars(
            select(DriverEffects).where(DriverEffects.fuel_model_id == version_id)
        ).one()
        segments = [(s["t_start_s"], s["t_end_s"]) for s in trip.segments]
    trace = pd.read_parquet(storage.trace_path(scored))
    expected = score_trip(
        trace,
        vehicle.load_profile("diesel_mpv"),
        model,
        None,
        None,
        driver=f"driver:{fleet.driver_ids[0]}",
        fuel_source=trip.fuel_source,
        segments=segments,
    )
    assert {m.explanation["fuel_model"]["id"] for m in after} == {version_id}
    assert [m.leaf for m in after] == [m.leaf for m in expected.minutes]
    for got, want in zip(after, expected.minutes, strict=True):
        if np.isfinite(want.model_ratio):
            assert got.model_ratio == pytest.approx(want.model_ratio, rel=1e-9)
    assert_allclose(effects.effects["values"], expected.random_effects, rtol=1e-9, atol=1e-12)
    changed = [
        (a.model_ratio, b.model_ratio)
        for a, b in zip(before, after, strict=True)
        if a.model_ratio is not None
    ]
    assert changed and any(a != pytest.approx(b, rel=1e-6) for a, b in changed)


def test_concurrent_activations_leave_exactly_one_active(session_factory, tenant) -> None:
    """Two managers activating different versions at the same moment, five times: one active version each time."""
    panel, _ = make_panel(5, 60, rng=np.random.default_rng(2), **THESIS_42)
    model = lmm.fit_lmm(panel, F42, intervals=False)
    with unit_of_work(session_factory) as session:
        ids = [
            fuel_model_service.store_fuel_model(session, tenant.fleet_id, model, activate=False).id
            for _ in range(2)
        ]
    manager = _manager(tenant)

    def work(version_id: int, barrier: threading.Barrier) -> None:
        with unit_of_work(session_factory) as session:
            fits.get_version(session, manager, version_id)
            barrier.wait(timeout=10)
            fits.activate_version(session, manager, version_id)

    with ThreadPoolExecutor(max_workers=2) as pool:
        for _ in range(5):
            barrier = threading.Barrier(2)
            for f in [pool.submit(work, v, barrier) for v in ids]:
                f.result(timeout=60)
            with session_factory() as session:
                active = session.scalars(
                    select(FuelModelVersion.id).where(
                        FuelModelVersion.fleet_id == tenant.fleet_id, FuelModelVersion.active.is_(True)
                    )
                ).all()
            assert len(active) == 1 and active[0] in ids
