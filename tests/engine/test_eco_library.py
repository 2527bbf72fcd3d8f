"""What the eco library learns on a car whose fuel follows its power. Started at the driver's gap every minute (the
thesis's refresh, ``ScoreConfig(eco_start="observed")``), the eco-driver pays for opening it, and a tailgater's
minutes beat it; started at its own gap (the default), the tailgater costs more, as it should. Either way the library
does not learn tailgating (``eco_library.MIN_ECO_TIME_GAP_S``)."""

from __future__ import annotations

import numpy as np
import pytest

from app.engine import calibration as cal
from app.engine import eco_library as el
from app.engine import vehicle
from app.engine.eco_driver import ScoreConfig
from app.engine.pipeline import score_trip
from app.engine.synth.traffic import make_trip
from app.services.demo import style_options

THESIS_START = ScoreConfig(eco_start="observed")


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


def _ratio(score) -> float:
    return score.totals["observed_l"] / score.totals["eco_l"]


def test_started_at_its_own_gap_the_eco_driver_costs_a_tailgater_more_fuel(power_car):
    drive, c = power_car
    assert c.fuel_model.name.startswith("power")
    ratios = {}
    for level in (0.0, 0.35, 1.0):  # the eco-driver's own style, normal (1.55 s), harsh (0.7 s)
        for road in ("highway", "rural"):
            ratios[level, road] = _ratio(
                score_trip(drive(road, 501, level), calibration=c, fuel_source="obd_rate")
            )
    # measured: eco 1.002 / 0.999, normal 1.014 / 1.017, harsh 1.041 / 1.038 (highway / rural); with the thesis's
    # start the harsh style scores 0.975 / 0.985, below the eco-driver (the next test)
    for road in ("highway", "rural"):
        assert abs(ratios[0.0, road] - 1.0) < 0.02, ratios
        assert ratios[1.0, road] > ratios[0.35, road] > ratios[0.0, road] - 0.005, ratios
        assert ratios[1.0, road] > 1.02, ratios


def test_with_the_thesis_start_a_tailgater_beats_the_eco_driver_but_the_library_does_not_learn_it(power_car):
    drive, c = power_car
    harsh = score_trip(drive("rural", 501, 1.0), calibration=c, fuel_source="obd_rate", config=THESIS_START)
    close = score_trip(drive("rural", 501, 0.6), calibration=c, fuel_source="obd_rate", config=THESIS_START)
    harsh_candidates = [m.candidate for m in harsh.minutes if m.candidate is not None]
    close_candidates = [m.candidate for m in close.minutes if m.candidate is not None]
    # measured: trip 0.985, 7 of 10 minutes below 1 (the eco-driver's own style 0.997, a 1.2 s follower 1.007)
    assert _ratio(harsh) < 1.0
    assert len(harsh_candidates) >= 3 and all(0.6 < k.time_gap_s < 0.8 for k in harsh_candidates)
    assert close_candidates and all(1.0 < k.time_gap_s < 1.4 for k in close_candidates)
    lib = el.DEFAULT_ECO_LIBRARY.with_candidates(harsh_candidates + close_candidates)
    assert sum(e.n_minutes for e in lib.entries) == len(close_candidates)  # none of the tailgater's
    assert all(e.time_gap_s >= el.MIN_ECO_TIME_GAP_S for e in lib.entries)
    assert lib.select(70.0).time_gap_s > 1.0
