"""Human-like linear ACC: running mode (sampler, profiler, tutor) and learning mode (thesis ch. IV §4.1).

Model (Bifulco, Pariota et al. 2011; thesis §4.1, "Driver" and "Simulated Driver" blocks). The follower's
desired change of gap over the next step is linear in leader speed, own speed and gap::

    Δs*(t+Δt) = β0 + β1·v_L(t) + β2·v_F(t) + β3·s(t)                              (β0 [m], β1, β2 [s], β3 [-])

§4.1 describes the model, the sampler/profiler/tutor blocks and the learning phase in words only (it has no
numbered equations); the equations here follow Bifulco et al. (2011) and DESIGN.md "car_following.py".

Equilibrium (Δs* = 0, v_L = v_F = v) gives ``s = s0 + T·v`` with the stand-still gap ``s0 = −β0/β3`` [m] and
the time gap ``T = −(β1+β2)/β3`` [s]. β belongs to the step Δt it was identified at (0.1 s at 10 Hz).

Modules (each one's docstring has the equations it implements):

* ``law`` — running mode, one call of :func:`acc_command` per control step: sampler → profiler → tutor on the
  gains γ (``a* = γ0 + γ1·v_L + γ2·v_F + γ3·s``) and the safety guarantee; :func:`cruise_command` in free
  flow; :class:`AccLimits`, the β ↔ γ ↔ physical conversions and :func:`implied_equilibrium`.
* ``follower`` — the point-mass follower in closed loop against a leader (:func:`simulate_follower`), with the
  forward sensitivities the learning mode differentiates through.
* ``objective`` — the learning-mode residuals and their exact Jacobian (numba kernels) and the packing of the
  optimiser vector.
* ``learning`` — learning mode: the closed-loop trajectory fit per window (:func:`calibrate_window`,
  :class:`AccCalibration`) and over a trace (:func:`calibrate_trace`); :data:`DEFAULT_HUMAN_BETA`; whether a
  first-order actuator lag belongs in a window's fit, by its profile likelihood (:func:`actuator_lag_profile`).
* ``live`` — the recursive live estimator :class:`RecursiveAccEstimator`.
* ``summary`` — a driver's spread of T or s0 across windows: median with a distribution-free confidence
  interval and quartiles (:func:`parameter_spread`).

Trust (``law`` and ``learning``): each fitted window's law gets its poles, damping ratio ζ and string
stability (:func:`law_stability`, :class:`LawStability`) and a ``flag`` when it is not to be trusted (not
physical, unstable, oscillating, not identified, implausible; :func:`law_flag` for the rules on β alone).
"""

from app.engine.car_following.follower import FollowerRun, leader_position_from_gap, simulate_follower
from app.engine.car_following.law import (
    L_A_MAX,
    L_A_MIN,
    L_B_LEAD,
    L_B_SAFE,
    L_CRUISE_TAU,
    L_JERK_MAX,
    L_REACTION,
    L_S_MIN,
    L_TTC_MIN,
    STAGE_ACC_LIMIT,
    STAGE_EMERGENCY,
    STAGE_JERK_LIMIT,
    STAGE_NAMES,
    STAGE_SAFE_SPEED,
    STAGE_SAMPLER,
    STAGE_TTC,
    ZETA_OSCILLATING,
    AccLimits,
    LawStability,
    acc_command,
    beta_from_gains,
    beta_from_physical,
    cruise_command,
    gains_from_beta,
    implied_equilibrium,
    law_flag,
    law_stability,
)
from app.engine.car_following.learning import (
    DEFAULT_HUMAN_BETA,
    LAG_GRID_S,
    AccCalibration,
    LagProfile,
    actuator_lag_profile,
    actuator_lag_trace,
    calibrate_trace,
    calibrate_window,
)
from app.engine.car_following.live import RecursiveAccEstimator
from app.engine.car_following.summary import ParameterSpread, parameter_spread

__all__ = [
    "DEFAULT_HUMAN_BETA",
    "LAG_GRID_S",
    "L_A_MAX",
    "L_A_MIN",
    "L_B_LEAD",
    "L_B_SAFE",
    "L_CRUISE_TAU",
    "L_JERK_MAX",
    "L_REACTION",
    "L_S_MIN",
    "L_TTC_MIN",
    "STAGE_ACC_LIMIT",
    "STAGE_EMERGENCY",
    "STAGE_JERK_LIMIT",
    "STAGE_NAMES",
    "STAGE_SAFE_SPEED",
    "STAGE_SAMPLER",
    "STAGE_TTC",
    "ZETA_OSCILLATING",
    "AccCalibration",
    "AccLimits",
    "FollowerRun",
    "LagProfile",
    "LawStability",
    "ParameterSpread",
    "RecursiveAccEstimator",
    "acc_command",
    "actuator_lag_profile",
    "actuator_lag_trace",
    "beta_from_gains",
    "beta_from_physical",
    "calibrate_trace",
    "calibrate_window",
    "cruise_command",
    "gains_from_beta",
    "implied_equilibrium",
    "law_flag",
    "law_stability",
    "leader_position_from_gap",
    "parameter_spread",
    "simulate_follower",
]
