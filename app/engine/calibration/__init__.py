"""The user's own car: a per-vehicle calibration learnt from its own trips (DESIGN.md "calibration.py").

Statistics are additive (a fresh trip adds its statistics; the calibration is recomputed from the totals,
like the drivers' sufficient statistics of :mod:`app.engine.lmm.stats`); the result is a frozen, versioned,
JSON-safe ``VehicleCalibration``:

- the fuel model on the signals this vehicle logs (``features``: candidate formulas on the fuel-rate scale,
  model 42 and its reductions, the VT-CPFM-1 power family with convex terms; ``fuel``: fitted from the
  statistics, the power formulas with the car's mass factor φ (profile likelihood, kept when BIC prefers it)
  and their intercept held at the measured idle fuel, chosen by BIC with LRTs of nested pairs, reported
  against model 42; drivers as random intercepts when there are several);
- the longitudinal parameters the logs identify (``dynamics``: overall ratio per gear, idle speed and fuel,
  C_r and the mass relative to the drag from coasting or from the fuel model's φ when it is the car's, fuel
  type), each with its source, 95 % interval and sanity bounds, and the calibrated ``VehicleProfile`` built
  from the nearest shipped profile: the simulated car the eco-driver drives, whose mass and road load the
  fuel model's power uses too (the scale of the forces: a given mass, else the profile's C_dA);
- ``status``: ``calibrated`` from ``CALIBRATED_MINUTES`` usable minutes, else ``provisional``.

Modules: ``features`` (regressors, candidates), ``fuel`` (fits, choice, ``CalibratedFuelModel``),
``dynamics`` (histograms → gears, idle, road load; nearest profile), ``core`` (statistics, calibration,
replay check, time-block cross-validation).
"""

from app.engine.calibration.core import (
    CALIBRATED_MINUTES,
    VehicleCalibration,
    VehicleStats,
    block_cross_validation,
    calibrate,
    calibrate_vehicle,
    raw_top_ratio,
    replay_error,
    trip_statistics,
    with_pedal,
)
from app.engine.calibration.features import CANDIDATES, Candidate, PowerParams
from app.engine.calibration.fuel import STAT_COLUMNS, CalibratedFuelModel, choose, fit_candidates

__all__ = [
    "CALIBRATED_MINUTES",
    "CANDIDATES",
    "STAT_COLUMNS",
    "CalibratedFuelModel",
    "Candidate",
    "PowerParams",
    "VehicleCalibration",
    "VehicleStats",
    "block_cross_validation",
    "calibrate",
    "calibrate_vehicle",
    "choose",
    "fit_candidates",
    "raw_top_ratio",
    "replay_error",
    "trip_statistics",
    "with_pedal",
]
