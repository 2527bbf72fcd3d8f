"""What the eco library learns on a car whose fuel follows its power: a tailgater's minutes beat the eco-driver
there, and the library still does not learn tailgating (``eco_library.MIN_ECO_TIME_GAP_S``)."""

from __future__ import annotations

import numpy as np
import pytest

from app.engine import calibration as cal
from app.engine import eco_library as el
from app.engine import vehicle
from app.engine.pipeline import score_trip
from app.engine.synth.traffic import make_trip
from app.services.demo import style_options


@pytest.fixture(scope="module")
def power_car():
    """The petrol compact with a fuel rate that follows its tractive power (idle 0.19 ml/s, fuel cut on overrun,
    0.11 ml/s per kW, slightly convex: 5-8 l/100 km), calibrated from three ten-minute drives."""
    car = vehicle.load_profile("petrol_compact")
    truth = cal.CalibratedFuelModel(
        "power",
        ("(Intercept)", "D", "P", "P2"),
        (0.19, -0.18, 0.11, 0.0010),
        cal.PowerParams.from_profile(car),
        random_terms=(),
    )

    def drive(road: str, seed: int, level: float):
        options = style_options(level)
        options.pop("random_effects", None)  # a power fuel map has no driver slopes
        trace, _ = make_trip(
            road, 600.0, profile=car.name, fuel_model=truth, rng=np.random.default_rng(seed), **options
        )
        return trace

    train = [
        drive(r, 100 + i, lv) for i, (r, lv) in enumerate((("urban", 0.0), ("rural", 0.35), ("highway", 1.0)))
    ]
    return drive, cal.calibrate_vehicle(train, fuel_sources=["obd_rate"] * len(train))


def test_a_tailgaters_minutes_beat_the_eco_driver_but_the_library_does_not_learn_them(power_car):
    drive, c = power_car
    assert c.fuel_model.name.startswith("power")
    harsh = score_trip(drive("rural", 501, 1.0), calibration=c, fuel_source="obd_rate")  # 0.7 s behind
    close = score_trip(drive("rural", 501, 0.6), calibration=c, fuel_source="obd_rate")  # 1.2 s behind
    harsh_candidates = [m.candidate for m in harsh.minutes if m.candidate is not None]
    close_candidates = [m.candidate for m in close.minutes if m.candidate is not None]
    # the motivation, measured: by the car's own power model the 0.7 s follower burns less than the eco-driver
    # (measured: trip 0.985, 7 of 10 minutes below 1; the eco-driver's own style 0.997, a 1.2 s follower 1.007)
    assert harsh.totals["observed_l"] / harsh.totals["eco_l"] < 1.0
    assert len(harsh_candidates) >= 3 and all(0.6 < k.time_gap_s < 0.8 for k in harsh_candidates)
    assert close_candidates and all(1.0 < k.time_gap_s < 1.4 for k in close_candidates)
    lib = el.DEFAULT_ECO_LIBRARY.with_candidates(harsh_candidates + close_candidates)
    assert sum(e.n_minutes for e in lib.entries) == len(close_candidates)  # none of the tailgater's
    assert all(e.time_gap_s >= el.MIN_ECO_TIME_GAP_S for e in lib.entries)
    assert lib.select(70.0).time_gap_s > 1.0
