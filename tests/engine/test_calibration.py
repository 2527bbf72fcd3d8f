"""Vehicle calibration from its own logs (app.engine.calibration): fuel model, dynamics, replay, scoring."""

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose

from app.engine import calibration as cal
from app.engine import car_following, vehicle
from app.engine import eco_library as el
from app.engine.pipeline import score_trip
from app.engine.synth import traffic
from app.ingest import read_trace
from app.ingest.grade import grade_from_altitude
from tests.samples import SAMPLES

VOLVO_LONG = SAMPLES / "carscanner-volvo-v40/2019-03-06 07-14-35.csv"
VOLVO_SHORT = SAMPLES / "carscanner-volvo-v40/2019-03-22 07-20-09.csv"
CAN = sorted((SAMPLES / "obd-can-capture").glob("*.log"))
HARSH_BETA = el.eco_beta_for(0.7, 2.0, k_gap_per_s2=0.8, k_speed_per_s=0.1)
HARSH_LIMITS = car_following.AccLimits(a_min_mps2=-6.0, a_max_mps2=3.5, jerk_max_mps3=15.0)


def _single(entry):
    return el.EcoLibrary(defaults=tuple(dataclasses.replace(entry, band=i) for i in range(4)))


def _mimic_ratio(df, c) -> float:
    """Observed/eco fuel of ``df`` scored on calibration ``c`` with an eco-driver that has the driver's own ACC
    parameters (the median of the trip's fitted windows): 1 when the eco car is the driver's car."""
    first = score_trip(df, calibration=c)
    fits = [k for k in first.calibrations if k is not None and k.refused is None and k.converged]
    assert len(fits) >= 3
    own = np.median([k.beta for k in fits], axis=0)
    t_gap, s0 = car_following.implied_equilibrium(own)
    entry = el.EcoEntry(
        beta=tuple(own), band=0, time_gap_s=float(t_gap), standstill_gap_m=max(float(s0), 0.0)
    )
    res = score_trip(df, calibration=c, eco_library=_single(entry))
    return res.totals["observed_l"] / res.totals["eco_l"]


def _car(base_name, mass_factor, ratio_factor, final_drive, alphas):
    """A car unlike both profiles: other mass, gear ratios, final drive and a convex power fuel map."""
    base = vehicle.load_profile(base_name)
    d = base.to_dict()
    d.update(
        name=f"unlike_{base_name}",
        mass_kg=base.mass_kg * mass_factor,
        gear_ratios=[g * ratio_factor for g in base.gear_ratios],
        final_drive=final_drive,
    )
    car = vehicle.VehicleProfile.from_dict(d)
    truth = cal.CalibratedFuelModel(
        "power", ("(Intercept)", "D", "P", "P2"), alphas, cal.PowerParams.from_profile(car), random_terms=()
    )
    return car, truth


CARS = {
    "diesel": _car("diesel_mpv", 1.3, 0.85, 3.9, (0.40, -0.25, 0.10, 0.0020)),
    "petrol": _car("petrol_compact", 0.7, 1.15, 3.8, (0.35, -0.20, 0.11, 0.0025)),
}


@pytest.fixture(scope="module", params=sorted(CARS))
def calibrated_car(request):
    car, truth = CARS[request.param]
    trips = [
        traffic.make_trip(road, 600.0, profile=car, fuel_model=truth, rng=np.random.default_rng(seed))[0]
        for road, seed in (("urban", 1), ("rural", 2), ("highway", 3), ("congested", 4))
    ]
    c = cal.calibrate_vehicle(trips, fuel_type=request.param)
    return request.param, car, truth, c


# ------------------------------------------------------------------------------------ known truth


def test_gear_ratios_and_idle_recovered_on_a_known_profile():
    prof = vehicle.load_profile("diesel_mpv")
    trips = [
        traffic.make_trip(road, 600.0, rng=np.random.default_rng(seed))[0]
        for road, seed in (("urban", 5), ("rural", 6))
    ]
    c = cal.calibrate_vehicle(trips, fuel_type="diesel")
    assert c.base_profile == "diesel_mpv"
    fitted = c.dynamics["gear_ratios"]
    assert fitted["source"] == "fitted"
    overall = np.array(c.dynamics["overall_ratios"]["value"])
    true = np.array(prof.gear_ratios) * prof.final_drive
    # every cluster found is one of the profile's gears, within 1.5 %; at least three gears are seen
    nearest = true[np.argmin(np.abs(true[None, :] - overall[:, None]), axis=1)]
    assert overall.size >= 3 and len(set(nearest)) == overall.size
    assert_allclose(overall, nearest, rtol=0.015)
    assert c.dynamics["idle_rpm"]["source"] == "fitted"
    assert abs(c.dynamics["idle_rpm"]["value"] - prof.idle_rpm) <= 20.0
    # idle fuel of the generating model (42): FM 6.80 mg at idle, eq. 34
    idle_mlps = 6.80 * prof.idle_rpm * prof.cylinders / (120.0 * prof.fuel_density_g_per_l)
    assert_allclose(c.dynamics["idle_fuel_mlps"]["value"], idle_mlps, rtol=0.05)
    for name in ("mass_kg", "cr", "cd_a_m2", "mass_to_drag"):
        assert c.dynamics[name]["source"] == "profile default"
    # model 42's fuel is not a function of power: φ 1.41 without the engine-speed term, 2.5 (the bound) with
    # it, so it is the fuel map's shape and the simulated car keeps the profile's mass (1450 kg, not 2046)
    assert "disagree" in c.dynamics["mass_to_drag"]["note"]
    assert c.profile().mass_kg == prof.mass_kg and c.profile().cd == prof.cd


@pytest.mark.parametrize("convex", [True, False])
def test_candidate_choice_by_likelihood_follows_the_truth(convex):
    car, _ = CARS["diesel"]
    alphas = (0.40, -0.25, 0.10, 0.0020 if convex else 0.0)
    truth = cal.CalibratedFuelModel(
        "power", ("(Intercept)", "D", "P", "P2"), alphas, cal.PowerParams.from_profile(car), random_terms=()
    )
    trips = [
        traffic.make_trip(road, 600.0, profile=car, fuel_model=truth, rng=np.random.default_rng(seed))[0]
        for road, seed in (("urban", 11), ("congested", 12), ("rural", 13))
    ]
    c = cal.calibrate_vehicle(trips, fuel_type="diesel")
    test = next(t for t in c.candidates["lrt"] if (t["small"], t["big"]) == ("power_linear", "power"))
    chosen = c.fuel_model.terms
    p2 = next(f for f in c.candidates["fits"] if f["name"] == "power")["fixed_effects"]["P2"]
    fit = next(f for f in c.candidates["fits"] if f["name"] == "power")
    # the car's mass (1.3× the reference profile's) found by the profile likelihood, kept by BIC
    assert_allclose(fit["mass_factor"], 1.3, rtol=0.03)
    assert fit["mass_factor_p_value"] < 1e-6
    # the intercept held at the measured idle fuel, the truth's α0
    assert_allclose(fit["intercept_held_mlps"], 0.40, rtol=0.02)
    if convex:
        assert "P2" in chosen and test["p_value"] < 1e-6
        # measured α2 2.11e-3 for a truth of 2e-3 (3.9e-3 before the mass factor: the reference mass's
        # P⁺ mixed inertia and drag in the wrong proportion, and P⁺² made up for it)
        assert_allclose(p2, 0.0020, rtol=0.15)
    else:
        # measured α2 2e-5 (1 % of the convex truth): BIC keeps P⁺² by 1.2 (LRT p ≈ 0.003), a negligible term
        assert p2 < 0.05 * 0.0020
    # every candidate reported, each against model 42 refitted on the vehicle
    assert {f["name"] for f in c.candidates["fits"]} >= {"m42", "power", "power_linear"}
    assert c.candidates["reference"] == "m42" and c.candidates["fleet_m42"] is not None


def test_statistics_are_additive_and_the_calibration_round_trips_as_json(calibrated_car):
    _, car, truth, c = calibrated_car
    more = traffic.make_trip("rural", 300.0, profile=car, fuel_model=truth, rng=np.random.default_rng(9))[0]
    c2 = c.add_trip(more, driver="other")
    assert c2.stats.n_trips == c.stats.n_trips + 1 and c2.version != c.version
    assert set(c2.driver_effects) == {"driver", "other"}
    direct = cal.trip_statistics(more, c.power, vehicle.load_profile(c.base_profile), driver="other")
    assert_allclose(c2.stats.fuel["other"].crossprod, direct.fuel["other"].crossprod, rtol=1e-12)
    body = json.loads(json.dumps(c2.to_dict(), allow_nan=False))
    back = cal.VehicleCalibration.from_dict(body)
    assert back.to_dict() == c2.to_dict()
    assert back.profile() == c2.profile()
    assert c.status == "provisional" and c.n_minutes < cal.CALIBRATED_MINUTES
    # the simulated car is the fuel model's car: the mass relative to the profile's C_dA, fitted (φ the same
    # with and without the engine-speed term); measured 1881 kg for 1885 (diesel), 848 kg for 833 (petrol)
    assert c.dynamics["mass_to_drag"]["source"] == "fitted (fuel/power regression)"
    assert_allclose(c.profile().mass_kg, car.mass_kg, rtol=0.03)
    assert_allclose(c.fuel_model.power.mass_kg, c.profile().mass_kg, rtol=1e-12)


# ---------------------------------------------------------------- scoring with the calibration


def test_mismatched_car_scores_right_only_after_calibration(calibrated_car):
    fuel, car, truth, c = calibrated_car
    entry = el.DEFAULT_ECO_LIBRARY.defaults[1]
    lib = _single(entry)
    eco_df, _ = traffic.make_trip(
        "congested",
        300.0,
        beta=entry.beta_array(),
        profile=car,
        fuel_model=truth,
        rng=np.random.default_rng(21),
    )
    harsh_df, _ = traffic.make_trip(
        "congested",
        300.0,
        beta=HARSH_BETA,
        limits=HARSH_LIMITS,
        profile=car,
        fuel_model=truth,
        rng=np.random.default_rng(21),
    )
    base = "diesel_mpv" if fuel == "diesel" else "petrol_compact"
    eco = score_trip(eco_df, calibration=c, eco_library=lib)
    harsh = score_trip(harsh_df, calibration=c, eco_library=lib)
    raw = score_trip(eco_df, base, None, eco_library=lib)
    r_eco = eco.totals["observed_l"] / eco.totals["eco_l"]
    r_harsh = harsh.totals["observed_l"] / harsh.totals["eco_l"]
    r_raw = raw.totals["observed_l"] / raw.totals["eco_l"]
    assert abs(r_eco - 1.0) < 0.1, r_eco
    leaves = [m.leaf for m in eco.minutes if m.leaf != "unscored"]
    # measured: every minute green on both fuels (r_eco 0.989 diesel, 0.996 petrol)
    assert leaves and set(leaves) == {"green"}, leaves
    assert r_harsh > r_eco + 0.15, (r_harsh, r_eco)  # measured 1.42 (diesel), 1.24 (petrol)
    assert abs(r_raw - 1.0) > 0.3, r_raw  # the mismatch the calibration fixes: measured 1.51, 0.57
    for m in eco.minutes:
        assert m.provisional and m.calibration_version == c.version
        assert m.to_dict()["calibration_version"] == c.version
    # replay consistency on trips not used to calibrate (target ±5 % per trip, per-minute median ≤ 15 % with
    # speed only): measured −0.01/+0.25 % (eco) and −1.1/−0.1 % (harsh), per-minute medians ≤ 1.1 %
    for df in (eco_df, harsh_df):
        r = cal.replay_error(c, df)
        assert abs(r["trip_pct"]) < 2.0 and r["minute_median_abs_pct"] < 5.0, r
    assert abs(eco.totals["replay_error_pct"]) < 2.0
    assert "provisional" not in raw.minutes[0].to_dict()


def _graded(trip: pd.DataFrame, truth, offset: float) -> pd.DataFrame:
    """``trip`` on a hilly road: grade ``offset`` + 3 % · sin(2π t / 200 s) logged, and the fuel the truth burns
    there (its power with the grade force m·g·sin θ·v)."""
    t = np.asarray(trip.index, dtype=float)
    grade = offset + 0.03 * np.sin(2 * np.pi * t / 200.0)
    q = truth.rate_mlps(trip["speed_mps"].to_numpy(), trip["acc_mps2"].to_numpy(), grade_rad=grade)
    return trip.assign(grade_rad=grade, fuel_rate_lps=np.maximum(q, 0.0) / 1000.0)


def test_a_logged_grade_is_in_the_replay_as_in_the_fit(calibrated_car):
    """A trace with a grade column: the calibration fits the power with the grade force, and the replay (and the
    eco car) must predict with it too; predicted on a flat road, a held-out trip climbing 2 % on average was
    under-predicted by a third (measured −38.7 % diesel, −28.7 % petrol before the fix)."""
    name, car, truth, _ = calibrated_car
    trips = [
        _graded(traffic.make_trip(road, 600.0, profile=car, fuel_model=truth, rng=np.random.default_rng(seed))[0],
                truth, offset)
        for road, seed, offset in (("rural", 21, 0.0), ("highway", 22, -0.01), ("rural", 23, 0.02))
    ]  # fmt: skip
    c = cal.calibrate_vehicle(trips[:2], fuel_type=name)
    r = cal.replay_error(c, trips[2])
    # measured −0.1 % (diesel) and +0.7 % (petrol), per-minute medians 0.4 and 0.6 %
    assert abs(r["trip_pct"]) < 3.0 and r["minute_median_abs_pct"] < 5.0, r


def test_eco_driver_with_the_drivers_own_acc_parameters_scores_one(calibrated_car):
    _, car, truth, c = calibrated_car
    beta = el.eco_beta_for(1.4, 2.5, k_gap_per_s2=0.15, k_speed_per_s=0.4)
    df, _ = traffic.make_trip(
        "rural", 300.0, beta=beta, profile=car, fuel_model=truth, rng=np.random.default_rng(31)
    )
    # target 1.00 ± 0.05: measured 0.998 (diesel) and 0.996 (petrol); 1.051 and 0.941 before the fitted mass
    assert_allclose(_mimic_ratio(df, c), 1.0, atol=0.02)


def test_without_a_calibration_scoring_is_unchanged():
    df, _ = traffic.make_trip("rural", 120.0, rng=np.random.default_rng(3))
    res = score_trip(df, "diesel_mpv", None)
    assert "replay_error_pct" not in res.totals
    assert all(not m.provisional and m.calibration_version is None for m in res.minutes)


# ----------------------------------------------------------- mass and road load of the simulated car


def _heavy_draggy():
    """The diesel_mpv with 1.2× its mass and 1.3× its C_d, and a power fuel map on its own road load."""
    base = vehicle.load_profile("diesel_mpv")
    car = vehicle.VehicleProfile.from_dict(
        {**base.to_dict(), "name": "heavy_draggy", "mass_kg": 1.2 * base.mass_kg, "cd": 1.3 * base.cd}
    )
    truth = cal.CalibratedFuelModel(
        "power",
        ("(Intercept)", "D", "P", "P2"),
        (0.40, -0.25, 0.10, 0.0020),
        cal.PowerParams.from_profile(car),
        random_terms=(),
    )
    return car, truth


HEAVY, HEAVY_TRUTH = _heavy_draggy()


def _coast_down(car, v0_mps, seconds, rng):
    """A coast-down in neutral (engine at idle, idle fuel) as an OBD log: 1 km/h speed, noisy IMU and rpm."""
    run = vehicle.simulate_pedals(car, np.zeros(round(seconds * 10)), 0.0, v0_mps, neutral=True)
    n = run.speed_mps.size
    return pd.DataFrame(
        {
            "speed_mps": np.round(run.speed_mps * 3.6) / 3.6,
            "acc_mps2": run.acc_mps2 + rng.normal(0.0, 0.05, n),
            "rpm": run.rpm + rng.normal(0.0, 5.0, n),
            "gas_pedal_pct": np.zeros(n),
            "fuel_rate_lps": 0.40e-3 + rng.normal(0.0, 1e-5, n),
        },
        index=pd.Index(run.t_s, name="t_s"),
    )


@pytest.fixture(scope="module")
def heavy_car():
    """1.2× the diesel_mpv's mass and 1.3× its C_dA, a power fuel map; four trips and two coast-downs."""
    rng = np.random.default_rng(7)
    trips = [
        traffic.make_trip(
            road, 600.0, profile=HEAVY, fuel_model=HEAVY_TRUTH, rng=np.random.default_rng(seed)
        )[0]
        for road, seed in (("urban", 41), ("rural", 42), ("highway", 43), ("congested", 44))
    ]
    trips += [_coast_down(HEAVY, 33.0, 100.0, rng), _coast_down(HEAVY, 30.0, 90.0, rng)]
    return cal.calibrate_vehicle(trips, fuel_type="diesel")


def test_mass_and_road_load_recovered_from_coasting_and_fuel(heavy_car):
    c = heavy_car
    ref = vehicle.load_profile("diesel_mpv")
    ratio = c.dynamics["mass_to_drag"]
    # the logs identify the mass relative to the drag (1.2/1.3 = 0.923 of the profile's) and C_r, not the
    # scale: coasting (preferred) measured 0.919 (95 % 0.898–0.941), the fuel's φ 0.922 with and without rpm
    assert ratio["source"] == "fitted (coast-down)" and "agree" in ratio["note"]
    assert ratio["ci_95"][0] < 1.2 / 1.3 < ratio["ci_95"][1]
    assert_allclose(ratio["value"], 1.2 / 1.3, rtol=0.02)
    phi = next(f for f in c.candidates["fits"] if f["name"] == "power")["mass_factor"]
    assert_allclose(phi, 1.2 / 1.3, rtol=0.02)
    assert_allclose(c.dynamics["cr"]["value"], HEAVY.cr, rtol=0.05)  # measured 0.01075 for 0.011
    assert c.dynamics["cr"]["source"] == "fitted"
    # at the profile's C_dA (the scale) the car is 0.92× as heavy; its profile and its fuel model carry it
    car = c.profile()
    assert c.dynamics["cd_a_m2"]["source"] == "profile default" and car.cd == ref.cd
    assert_allclose(car.mass_kg, ratio["value"] * ref.mass_kg, rtol=1e-12)
    assert car.cr == c.dynamics["cr"]["value"]
    # with the mass given the drag follows: C_dA measured 1.188 m² for 1.183, and the fuel model's slopes on
    # the car's own power are the truth's (α1 0.0997 for 0.100, α2 0.00198 for 0.00200)
    given = cal.calibrate(c.stats, c.base_profile, fuel_type="diesel", power=c.power, mass_kg=HEAVY.mass_kg)
    assert given.dynamics["mass_kg"]["source"] == "given"
    cda = given.dynamics["cd_a_m2"]
    assert cda["source"] == "fitted (coast-down)"
    assert_allclose(cda["value"], HEAVY.cd * HEAVY.frontal_area_m2, rtol=0.03)
    assert_allclose(given.profile().cd * given.profile().frontal_area_m2, cda["value"], rtol=1e-12)
    fe = given.fuel_model.fixed_effects
    assert_allclose(fe["P"], 0.10, rtol=0.03)
    assert_allclose(fe["P2"], 0.0020, rtol=0.05)
    # the rescaled fuel model predicts the same fuel (only the power's scale moved)
    df, _ = traffic.make_trip("rural", 60.0, profile=HEAVY, rng=np.random.default_rng(1), noise=False)
    v, a = df["speed_mps"].to_numpy(), df["acc_mps2"].to_numpy()
    assert_allclose(given.fuel_model.rate_mlps(v, a), c.fuel_model.rate_mlps(v, a), rtol=1e-9)


def test_eco_driver_on_the_calibrated_heavy_car_mimics_the_observed_fuel(heavy_car):
    c = heavy_car
    beta = el.eco_beta_for(1.4, 2.5, k_gap_per_s2=0.15, k_speed_per_s=0.4)
    df, _ = traffic.make_trip(
        "rural", 300.0, beta=beta, profile=HEAVY, fuel_model=HEAVY_TRUTH, rng=np.random.default_rng(51)
    )
    r = cal.replay_error(c, df)
    assert abs(r["trip_pct"]) < 2.0, r  # measured +0.58 %, per-minute median 0.50 %
    # the eco-driver with the driver's own ACC parameters on the calibrated car: measured 0.996
    # (the same to 1e-5 with the profile's or the true mass and drag in the simulated car: with a speed-only
    # formula the fuel follows the fuel model's own power, the car's dynamics only bound what it can do)
    assert_allclose(_mimic_ratio(df, c), 1.0, atol=0.02)


# ------------------------------------------------------------------------- real logs: replay


@pytest.fixture(scope="module")
def volvo():
    return read_trace(VOLVO_LONG), read_trace(VOLVO_SHORT)


def test_volvo_replay_on_the_other_drive(volvo):
    long_, short = volvo
    c = cal.calibrate_vehicle([long_.data], fuel_sources=[long_.meta.fuel_source])
    assert c.stats.signals == {"speed", "rpm", "pedal"}
    assert c.fuel_type == "diesel" and c.base_profile == "diesel_mpv"
    r = cal.replay_error(c, short.data)
    # Measured +20.6 % over the trip, per-minute 21.6 and 18.4 % (2 minutes, 0.04 l): the ±5 % target is
    # missed on this drive of another day (+4.6 % before the fitted mass, the then too light car's
    # under-prediction of accelerations cancelling the offset below). The drive's own idle fuel, at the same
    # idle speed, is 16 % below the calibration drive's: the offset is the day's fuel level (load, ambient,
    # sensor), not the car's model, and removing it leaves +0.9 %.
    assert 0.0 < r["trip_pct"] < 22.0, r
    own = cal.calibrate_vehicle([short.data], fuel_sources=[short.meta.fuel_source])
    day = own.dynamics["idle_fuel_mlps"]["value"] / c.dynamics["idle_fuel_mlps"]["value"]
    assert own.dynamics["idle_rpm"]["value"] == c.dynamics["idle_rpm"]["value"]
    assert 0.80 < day < 0.88, day
    assert abs((1.0 + r["trip_pct"] / 100.0) * day - 1.0) < 0.05, (r["trip_pct"], day)


def test_volvo_replay_on_held_out_time_blocks(volvo):
    long_, _ = volvo
    cv = cal.block_cross_validation(long_.data, blocks=4)
    errors = [b["trip_pct"] for b in cv["blocks"]]
    # measured −12.8, −7.1, +15.1, −4.0 % (−13.2, −2.3, +20.9, −0.9 % before the fitted mass and the held
    # idle intercept): the ±5 % target holds on one of four 6.5 min blocks only (each block one regime
    # predicted from the others; the speed-only formula cannot see the gear or load the driver chose). The
    # blocks differ by road, not by driving: steady cruising (> 72 km/h, |dv/dt| < 0.1 m/s²) burned 3.3 to 4.5
    # l/100 km from one 5-minute stretch to the next at 86–99 km/h (the grade and the wind, presumably: the log
    # carries neither; the pedal sees the load: model 42 refitted with it has BIC −426 against 675 for the best
    # speed-only formula, but the simulated car on a flat road has no such pedal). Tried (2026-12-18, not kept): the
    # road's load inferred from the pedal, pedal·T_max(N)·ω scaled to the flat-road power on the training blocks,
    # as a logged grade (which the fit and the replay now both use): blocks +0.5, −8.5, +6.8, −7.9 % (per-minute
    # 8.4 %), closer but still one block of four within ±5 %, and a grade made of the driver's own pedal would
    # also load the eco-driver where the driver pulled
    assert all(abs(e) < 16.0 for e in errors), errors
    assert sum(abs(e) < 5.0 for e in errors) >= 1, errors
    # per-minute median |error|: target 10 % met, measured 8.8 % (15.4 % before)
    assert cv["minute_median_abs_pct"] < 10.0, cv["minute_median_abs_pct"]


CAN_OPTIONS = {"fuel_type": "petrol", "displacement_l": 1.4}
CANEDGE_DBC = SAMPLES / "obd-can-capture" / "canedge_gnss_imu.dbc"


@pytest.fixture(scope="module")
def can():
    return tuple(read_trace(p, options=CAN_OPTIONS) for p in CAN)


@pytest.fixture(scope="module")
def can_with_grade():
    """The CAN capture read with its logger's GNSS frames: the pitch is the logged grade (``pitch``); the same
    drive with the grade ecoleaf derives from the GNSS altitude instead (``altitude``)."""
    logged = tuple(read_trace(p, dbc=CANEDGE_DBC, options=CAN_OPTIONS) for p in CAN)
    derived = []
    for x in logged:
        d = x.data.drop(columns=["grade_rad"])
        t = np.asarray(d.index, dtype=float)
        d["grade_rad"] = grade_from_altitude(
            t, d["speed_mps"].to_numpy(), d["altitude_m"].to_numpy(), _rows(x)
        )
        derived.append(d)
    return {"pitch": tuple(x.data for x in logged), "altitude": tuple(derived)}


def _rows(trace):
    """A trace's recording segments as inclusive row ranges."""
    t = np.asarray(trace.data.index, dtype=float)
    return [
        (int(np.searchsorted(t, s.t_start_s)), int(np.searchsorted(t, s.t_end_s, side="right")) - 1)
        for s in trace.meta.segments
    ]


def test_can_capture_replay_of_the_speed_density_estimate_on_a_flat_road(can):
    a, b = can
    c = cal.calibrate_vehicle([a.data], fuel_sources=[a.meta.fuel_source])
    assert c.fuel_type == "petrol" and c.base_profile == "petrol_compact"
    assert "pedal" in c.stats.signals  # the throttle stands in for the pedal
    assert "grade" not in c.stats.signals
    r = cal.replay_error(c, b.data)
    # the observed fuel is itself a speed-density estimate (assumed VE): figures are estimate vs estimate;
    # measured +9.2 % over the trip, per-minute median 17.0 %: without the road's grade the targets are missed
    # (the test with the grade below is what fixes it)
    assert 5.0 < r["trip_pct"] < 13.0, r
    assert r["minute_median_abs_pct"] > 12.0, r


@pytest.mark.parametrize("source", ["pitch", "altitude"])
def test_can_capture_replay_with_the_road_grade_meets_the_targets(can, can_with_grade, source):
    """Each drive replayed by the calibration of the other, the road's grade in the fit and in the replay.
    Measured (trip %, per-minute median |error| %): a → b +1.2 / 2.7 and b → a −1.4 / 5.1 with the logger's
    pitch; +3.4 / 3.2 and −2.6 / 4.4 with the grade from the GNSS altitude; +9.2 / 17.0 and −8.1 / 19.6 flat."""
    x, y = can_with_grade[source]
    fuel = can[0].meta.fuel_source
    for train, test in ((x, y), (y, x)):
        c = cal.calibrate_vehicle([train], fuel_sources=[fuel])
        assert "grade" in c.stats.signals
        r = cal.replay_error(c, test)
        assert abs(r["trip_pct"]) < 5.0, r  # the target, per trip, on a trip not used to calibrate
        assert r["minute_median_abs_pct"] < 10.0, r  # target with rpm and pedal (the throttle)


def test_a_mass_factor_at_its_bound_is_not_used():
    # the CAN capture's second drive without its second quarter (7.5 min of speed-density fuel): the
    # likelihood's maximum lies at the bound 0.4 (LRT p ≈ 5e-7); the replay of the held-out quarter was −17 %
    # with it and is −1.2 % at the reference mass
    b = read_trace(CAN[1], options=CAN_OPTIONS).data
    t = np.asarray(b.index, dtype=float)
    edges = np.linspace(t[0], t[-1] + 1e-9, 5)
    inside = (t >= edges[1]) & (t < edges[2])
    c = cal.calibrate_vehicle([b[~inside]])
    fit = next(f for f in c.candidates["fits"] if f["name"] == c.fuel_model.name)
    assert fit["mass_factor_fitted"] == pytest.approx(cal.fuel.MASS_FACTOR_RANGE[0], rel=0.01)
    assert fit["mass_factor"] == 1.0 and c.fuel_model.power == c.power
    assert any("bound" in w for w in c.warnings), c.warnings
    assert abs(cal.replay_error(c, b[inside])["trip_pct"]) < 5.0


def _share_below_one(res):
    """(share of the scored minutes with observed/eco < 1, trip observed/eco)."""
    r = [m.observed_l / m.eco_l for m in res.minutes if m.leaf != "unscored" and m.eco_l > 0]
    return float(np.mean(np.asarray(r) < 1.0)), res.totals["observed_l"] / res.totals["eco_l"]


def test_real_logs_eco_driver_burning_more_than_the_driver_is_the_exception_after_calibration(volvo, can):
    """The issue's symptom (the eco car burning more than the real one on cars unlike the profiles, all green
    with no warning), on the real logs: each car calibrated from its two drives, each drive scored with the
    calibration and with the nearest profile and the fleet's model 42."""
    out = {}
    for name, logs in (("volvo", volvo), ("can", can)):
        c = cal.calibrate_vehicle([x.data for x in logs], fuel_sources=[x.meta.fuel_source for x in logs])
        # the simulated car: the profile's mass and drag on the Volvo (φ 1.55 against 2.17 with rpm: the fuel
        # map's shape); on the CAN capture φ 0.576 is not identified (95 % 0.48–0.71)
        assert c.profile().mass_kg == vehicle.load_profile(c.base_profile).mass_kg
        for x in logs if name == "can" else logs[:1]:  # the Volvo's second drive has 2 scored minutes
            kw = {"fuel_source": x.meta.fuel_source}
            calibrated = score_trip(x.data, calibration=c, **kw)
            out.setdefault(name, []).append(
                (
                    _share_below_one(calibrated),
                    _share_below_one(score_trip(x.data, c.base_profile, None, **kw)),
                )
            )
            # Where observed/eco < 1, the model itself does not put the eco-driver above the driver: the model's
            # ratio (its prediction on the observed driving over its eco prediction, free of the OBD fuel's
            # per-minute difference from the model) is at least 0.985 on every minute. Measured: Volvo 0.990–1.383
            # (20 % of minutes below 1, by at most 1 %), CAN capture 0.999–1.129 and 1.003–1.094, against
            # observed/eco 0.74–1.95 and 0.68–1.44: the dips below 1 are the replay's per-minute error.
            model_ratios = [m.model_ratio for m in calibrated.minutes if m.leaf != "unscored"]
            assert min(model_ratios) >= 0.985, (name, min(model_ratios))
    ((v_cal, v_prof),) = out["volvo"]
    # Volvo V40 (diesel, 25 minutes): measured with the calibration 32 % of minutes < 1, trip 1.072; with
    # diesel_mpv and model 42 36 %, trip 1.054 (this car is near the profile's: both are honest)
    assert v_cal[0] <= 0.4 and 1.0 < v_cal[1] < 1.15, v_cal
    assert v_prof[0] <= 0.45 and 1.0 < v_prof[1] < 1.15, v_prof
    # CAN capture (petrol, speed-density fuel, 10 + 10 minutes): with petrol_compact and model 42 every minute
    # < 1 (the symptom; trips 0.686, 0.644); with the calibration 30 % and 60 % (9 of 20), trips 1.065, 0.973
    for cal_, prof in out["can"]:
        assert prof[0] >= 0.9 and prof[1] < 0.75, prof
        assert cal_[0] <= 0.7 and abs(cal_[1] - 1.0) < 0.1, cal_
    assert np.mean([c_[0] for c_, _ in out["can"]]) <= 0.5
