"""The demo fleet shows what the product does: eco-like synthetic drivers score green, the harsh one does not."""

from __future__ import annotations

from collections import Counter
from datetime import date

from app.engine.pipeline import score_trip
from app.engine.vehicle import load_profile
from app.ingest import read_trace
from app.models import Vehicle
from app.services.demo import (
    DEMO_DAYS,
    DEMO_DRIVERS,
    DEMO_ROSTER,
    DEMO_VEHICLES,
    REAL_CARS,
    REAL_VEHICLES,
    SYNTHETIC_TRIPS,
    _synthetic_trace,
    demo_files,
    style_options,
    synthetic_files,
)
from app.services.trips import vehicle_ingest_options


def test_harsh_demo_driver_gets_yellow_and_red_leaves_and_the_eco_like_one_green():
    harsh = score_trip(_synthetic_trace("urban", 102, "harsh"), "diesel_mpv")
    eco = score_trip(_synthetic_trace("urban", 101, "eco"), "diesel_mpv")
    assert harsh.totals["green"] == 0 and harsh.totals["red"] >= 1 and harsh.totals["unscored"] == 0
    assert eco.totals["green"] == len(eco.minutes) == 10
    assert harsh.totals["observed_l"] / harsh.totals["eco_l"] > 1.3


def test_synthetic_demo_files_are_made_once_and_reused(tmp_path):
    first = synthetic_files(tmp_path, today=date(2026, 3, 29))
    assert [f.filename for f in first] == [t.filename for t in SYNTHETIC_TRIPS]
    (tmp_path / first[0].filename).write_bytes(b"t_s,speed_mps\n0,1\n")  # a later run re-reads the cache
    again = synthetic_files(tmp_path, today=date(2026, 4, 30))
    assert again[0].data == b"t_s,speed_mps\n0,1\n"
    assert [f.started_at for f in again] == [f.started_at for f in first]  # dated from the first run
    trace = read_trace(first[1].data, first[1].filename).data
    assert {"lat_deg", "lon_deg", "leader_gap_m", "fuel_rate_lps"} <= set(trace.columns)


def test_the_demo_fleet_has_drivers_of_every_style_on_every_road_and_both_vehicles(tmp_path):
    styles = Counter(d.style for d in DEMO_ROSTER)
    assert len(DEMO_ROSTER) >= 12
    assert len(DEMO_DRIVERS) == len(set(DEMO_DRIVERS)) == len(DEMO_ROSTER) + len(REAL_CARS)
    assert set(styles) == {"eco", "normal", "harsh"} and min(styles.values()) >= 3
    assert {d.vehicle_index for d in DEMO_ROSTER} == {0, 1}
    per_driver = Counter(t.driver_index for t in SYNTHETIC_TRIPS)
    assert set(per_driver) == set(range(len(DEMO_ROSTER))) and min(per_driver.values()) >= 3
    assert {t.road for t in SYNTHETIC_TRIPS} == {"highway", "rural", "urban"}
    assert all(0 <= t.days_before < DEMO_DAYS for t in SYNTHETIC_TRIPS)
    assert len({t.filename for t in SYNTHETIC_TRIPS}) == len(SYNTHETIC_TRIPS)
    # a level between eco and harsh interpolates the harsh driver's ACC and limits
    half, harsh = style_options(0.5), style_options(1.0)
    assert style_options(0.0) == {}
    assert 0.0 < half["random_effects"][1] < harsh["random_effects"][1]
    assert harsh["limits"].a_max_mps2 == 3.5 and half["limits"].a_max_mps2 == 2.5


def test_real_demo_logs_are_their_own_cars_on_the_profile_of_their_fuel(tmp_path):
    # each real car is a vehicle of its own, driven by its own driver (neither is a synthetic one): the CANedge
    # captures are a petrol car's (throttled intake, data/samples/obd-can-capture/README.md), on the petrol
    # profile they get a speed-density fuel estimate; the Volvo D2 drives (diesel, with a fuel rate) are on
    # the diesel one
    files = demo_files(tmp_path, synthetic=False)
    fuel = {f.filename: load_profile(DEMO_VEHICLES[f.vehicle_index][1]).fuel for f in files}
    cars = {f.filename: DEMO_VEHICLES[f.vehicle_index][0] for f in files}
    assert cars == {
        "2019-03-06 07-14-35.csv": "Volvo V40 D2",
        "2019-03-22 07-20-09.csv": "Volvo V40 D2",
        "3BA199E2_00000164_00000002-60FE415D.log": "CANedge car 1.4 turbo",
        "3BA199E2_00000164_00000003-60FE43B2.log": "CANedge car 1.4 turbo",
    }
    assert {f.vehicle_index for f in files} == set(REAL_VEHICLES)
    assert not {d.vehicle_index for d in DEMO_ROSTER} & set(REAL_VEHICLES)
    for f in files:  # driven by the real driver of that car, dated into the demo's weeks
        assert f.driver_index >= len(DEMO_ROSTER)
        assert REAL_CARS[f.driver_index - len(DEMO_ROSTER)].vehicle_index == f.vehicle_index
        assert f.started_at is not None
    assert fuel == {
        "2019-03-06 07-14-35.csv": "diesel",
        "2019-03-22 07-20-09.csv": "diesel",
        "3BA199E2_00000164_00000002-60FE415D.log": "petrol",
        "3BA199E2_00000164_00000003-60FE43B2.log": "petrol",
    }
    can = next(f for f in files if f.filename.endswith(".log"))
    car = Vehicle(name="demo", profile=DEMO_VEHICLES[can.vehicle_index][1])
    assert vehicle_ingest_options(car) == {
        "fuel_type": "petrol",
        "displacement_l": 1.37,
        "fuel_density_g_per_l": 745.0,
    }
    assert (
        read_trace(can.data, can.filename, options=vehicle_ingest_options(car)).meta.fuel_source
        == "speed_density"
    )
