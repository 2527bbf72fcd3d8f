"""The simulated eco-driver and the per-minute comparison block (thesis §4.1–4.2, Figs. 22–24, 34–35).

For each minute m of a trip on the uniform control grid t_k = t_0 + k·Δt (Δt = 0.1 s):

1. *Initial state* = the observed follower's speed v_F and acceleration a_F at the minute's first sample
   (``vehicle.init_state``; the gearbox picks the gear for that speed), refreshed every minute as in the thesis,
   at the eco-driver's own equilibrium gap s0 + T·v_F behind the leader seen at that sample
   (``ScoreConfig.eco_start = "own_gap"``), else (no leader, or ``"observed"``: the thesis's exact refresh) at the
   follower's position x_F. Started at the driver's gap, the eco-driver would spend each minute opening or
   closing it, and that transient, charged to it every minute, let a 0.7 s tailgater beat it by a power-based
   fuel model (tests/engine/test_eco_library.py).
2. *Leader* = the observed leader: v_L = v_F + Δv (radar relative speed), x_L = x_F + s (radar gap), with
   x_F = ∫ v_F dt. The simulated gap is s_sim = x_L − x_sim.
3. *Closed loop* at each 10 Hz step k (one numba kernel, :func:`closed_loop._closed_loop`): the eco ACC command
   ``car_following.acc_command`` (sampler → profiler → tutor) while a leader is seen, else
   ``car_following.cruise_command`` towards the free-flow eco cruise speed v_set (the observed speed
   smoothed over ``cruise_window_s`` and capped at ``cruise_cap_mps``: the speed the traffic allowed);
   then ``vehicle.step_control`` integrates the powertrain at 1 ms for one control step. A leader that
   (re)appears at or behind the simulated car is not followed until it is ahead of it.
4. *Fuel*: the simulated speed, acceleration, RPM and throttle (= the fuel model's GasPedal) form the
   design frame (``signals.design_frame``); FM [mg/injection] = fuel_model.predict(X, b) with b holding
   only the driver's random intercept (the offset of this car and driver; DESIGN.md), clipped at 0
   (over-run fuel cut-off: the linear model goes negative under hard deceleration); the fuel rate is
   eq. 34, q = cylinders·RPM·FM / (2·1000·60·ρ_fuel) [l/s], and litres are Σ_k q_k·Δt over the minute,
   scaled by d_obs/d_eco so that both cars are compared over the same distance (an eco car that opens a
   longer gap ends the minute some metres behind and would otherwise be credited for driving less).
5. *Observed fuel*: the OBD fuel rate (PID 0x5E or FM through eq. 34) integrated the same way;
   *predicted observed fuel*: the same fuel model and b on the observed speed/acceleration/pedal/RPM
   (a trace without pedal or RPM gets them from :func:`replay_observed`, the vehicle model driven along
   the observed speed, so model_ratio exists even without any engine signal).
6. ratio = observed / eco; model_ratio = predicted(observed) / eco (free of OBD sensor bias).
   Leaf (thesis §4.2): ratio < 1.1 green, 1.1 ≤ ratio ≤ 1.5 yellow, ratio > 1.5 red. A minute with
   ratio < 1.0 makes the driver's calibrated ACC parameters of that minute an eco-library candidate.
7. *Vehicle check*: the eco car is the vehicle profile, the observed car is real. Up to six minutes spread
   over the trip are replayed through the profile (:func:`replay_observed`) and the fuel model is applied to
   both the observed engine signals and the replay's; when the totals differ by more than
   ``vehicle_tolerance`` (10 %) the profile is not this car (e.g. another gearbox or engine) and the eco
   litres are scaled by k = Σ predicted(observed signals) / Σ predicted(replay), with a warning. Within the
   tolerance nothing is changed (the replay of the same car agrees to a few per cent).
8. *Unscored* minutes (reason given): too few valid samples, sensor gaps, mean speed below 10 km/h
   (stop-and-go), no fuel signal (the simulation and model_ratio are still produced then), recording gap.
   Minutes restart at each recording segment (``TripKinematics.segment_starts``, :mod:`app.engine.segments`):
   a minute never spans a pause of the recording; one cut short by a pause ends there (``t_end_s``) and is
   unscored as "recording gap" when too few valid samples are left.

Modules
-------
- :mod:`.config`: the leaves, the unscored reasons, ``ScoreConfig`` (thresholds and settings),
  ``DEFAULT_CONFIG``, ``leaf_for`` (step 6).
- :mod:`.fuel`: the ``FuelModel`` protocol, ``intercept_only`` and ``predict_fuel_rate_lps`` (steps 4–5,
  eq. 34).
- :mod:`.closed_loop`: ``SimRun``, the closed-loop kernel and ``simulate_closed_loop`` (steps 1–3), the
  replay of the observed driving ``replay_observed`` and ``observed_gear``.
- :mod:`.explanation`: ``explain_minute``, the plain-words reasons of a minute and their litres.
- :mod:`.comparison`: ``TripKinematics`` (the trip on the control grid), ``MinuteScore``, ``EcoTrajectory``,
  ``TripScore`` and ``score_minutes``, the per-minute comparison (steps 1–8).
"""

from __future__ import annotations

from app.engine.eco_driver.closed_loop import SimRun, observed_gear, replay_observed, simulate_closed_loop
from app.engine.eco_driver.comparison import (
    EcoTrajectory,
    MinuteScore,
    TripKinematics,
    TripScore,
    score_minutes,
)
from app.engine.eco_driver.config import (
    DEFAULT_CONFIG,
    LEAVES,
    REASON_FEW,
    REASON_GAPS,
    REASON_NO_FUEL,
    REASON_RECORDING_GAP,
    REASON_SLOW,
    ScoreConfig,
    leaf_for,
)
from app.engine.eco_driver.explanation import (
    MSG_ACC_FREE,
    MSG_ACC_LEADER,
    MSG_BRAKE,
    MSG_ECO,
    MSG_IDLE,
    MSG_OTHER,
    MSG_SPEED,
    explain_minute,
)
from app.engine.eco_driver.fuel import FuelModel, intercept_only, predict_fuel_rate_lps

__all__ = [
    "DEFAULT_CONFIG",
    "LEAVES",
    "MSG_ACC_FREE",
    "MSG_ACC_LEADER",
    "MSG_BRAKE",
    "MSG_ECO",
    "MSG_IDLE",
    "MSG_OTHER",
    "MSG_SPEED",
    "REASON_FEW",
    "REASON_GAPS",
    "REASON_NO_FUEL",
    "REASON_RECORDING_GAP",
    "REASON_SLOW",
    "EcoTrajectory",
    "FuelModel",
    "MinuteScore",
    "ScoreConfig",
    "SimRun",
    "TripKinematics",
    "TripScore",
    "explain_minute",
    "intercept_only",
    "leaf_for",
    "observed_gear",
    "predict_fuel_rate_lps",
    "replay_observed",
    "score_minutes",
    "simulate_closed_loop",
]
