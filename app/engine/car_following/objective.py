"""Learning-mode objective: residuals of the closed-loop replay and their exact Jacobian (numba), and the
packing of the optimiser vector (thesis §4.1).

At the samples k = r, 2r, ... (r the residual stride) the residuals are ``w_s·(s_sim,k − s_k)`` and
``w_v·(v_sim,k − v_F,k)``, then one row per active prior ``(s0(γ) − s̄0)/σ_s0`` and ``(T(γ) − T̄)/σ_T`` with
``s0 = −γ0/γ3`` and ``T = −(γ1+γ2)/γ3``. Their Jacobian chains the follower's forward sensitivities with the
packing: a free gain is ``γ_i = x_i·scale_i``, and the gap gain, when free, ``γ3 = exp(x_3)·scale_3``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from app.engine.car_following.follower import _simulate

# typical magnitudes of the gains γ (optimiser scaling)
_GAIN_SCALE = np.array([0.3, 0.5, 0.5, 0.1])


class _Packing:
    """Converts between the optimiser vector and the full gain vector γ.

    Free gains are scaled by their typical magnitude (``_GAIN_SCALE``); the gap gain γ3 = k_s, when free, is
    optimised as log(γ3/scale) so a fitted driver always closes a gap that opens (k_s > 0, a stable
    equilibrium and a defined time gap). Fixed gains keep their start value.
    """

    def __init__(self, free, fixed_gains: np.ndarray):
        mask = np.asarray(free, dtype=bool)
        if mask.shape != (4,) or not mask.any():
            raise ValueError(f"free must be 4 booleans with at least one True, got {free!r}")
        self.mask = mask
        self.index = np.flatnonzero(mask).astype(np.int64)
        self.fixed = np.array(fixed_gains, dtype=float)
        self.scale = _GAIN_SCALE[mask]
        self.log3 = bool(mask[3])
        if self.log3 and not self.fixed[3] > 0.0:
            raise ValueError(f"the start gap gain γ3 must be > 0 when β3 is free, got {self.fixed[3]!r}")

    def pack(self, gains: np.ndarray) -> np.ndarray:
        x = np.asarray(gains, dtype=float)[self.mask] / self.scale
        if self.log3:
            x[-1] = math.log(x[-1])
        return x

    def unpack(self, x: np.ndarray) -> np.ndarray:
        return _unpack(np.asarray(x, dtype=float), self.fixed, self.index, self.scale, self.log3)


@njit(cache=True)
def _unpack(x, fixed, free, scale, log3):
    """Full gain vector γ from the optimiser vector (see :class:`_Packing`)."""
    gains = fixed.copy()
    nf = free.shape[0]
    for j in range(nf):
        y = x[j]
        if log3 and j == nf - 1:
            y = np.exp(min(y, 50.0))
        gains[free[j]] = y * scale[j]
    return gains


@njit(cache=True)
def _objective(
    x,
    fixed,
    free,
    scale,
    log3,
    lim,
    x_l,
    v_l,
    a_l,
    v_f0,
    a_f0,
    dt_s,
    lag_keep,
    gap,
    v_f,
    w_s,
    w_v,
    priors,
    stride,
    x_sim,
    v_sim,
    a_sim,
    stage,
    jac_s,
    jac_v,
    res_out,
    jac_out,
):
    """Learning-mode residuals and their Jacobian with respect to the optimiser vector x.

    Rows 0..m−1: w_s·(s_sim − s) and rows m..2m−1: w_v·(v_sim − v_F) at the samples stride, 2·stride, ...
    (m = (n−1)//stride); then one row per active prior, ``priors = (on, mean, sd) for s0, then for T``.
    """
    gains = _unpack(x, fixed, free, scale, log3)
    _simulate(
        gains, lim, x_l, v_l, a_l, v_f0, a_f0, dt_s, lag_keep, free, x_sim, v_sim, a_sim, stage, jac_s, jac_v
    )
    n = x_l.shape[0]
    m = (n - 1) // stride
    nf = free.shape[0]
    chain = np.empty(nf)
    for j in range(nf):
        chain[j] = gains[3] if (log3 and j == nf - 1) else scale[j]
    for i in range(m):
        k = (i + 1) * stride
        res_out[i] = w_s * (x_l[k] - x_sim[k] - gap[k])
        res_out[m + i] = w_v * (v_sim[k] - v_f[k])
        for j in range(nf):
            jac_out[i, j] = w_s * jac_s[k, j] * chain[j]
            jac_out[m + i, j] = w_v * jac_v[k, j] * chain[j]
    k_s = gains[3] if abs(gains[3]) > 1e-12 else 1e-12
    row = 2 * m
    grad = np.empty(4)
    for p in range(2):
        if priors[3 * p] == 0.0:
            continue
        if p == 0:  # s0 = −γ0/γ3
            value = -gains[0] / k_s
            grad[0] = -1.0 / k_s
            grad[1] = 0.0
            grad[2] = 0.0
            grad[3] = gains[0] / (k_s * k_s)
        else:  # T = −(γ1+γ2)/γ3
            value = -(gains[1] + gains[2]) / k_s
            grad[0] = 0.0
            grad[1] = -1.0 / k_s
            grad[2] = -1.0 / k_s
            grad[3] = (gains[1] + gains[2]) / (k_s * k_s)
        sd = priors[3 * p + 2]
        res_out[row] = (value - priors[3 * p + 1]) / sd
        for j in range(nf):
            jac_out[row, j] = grad[free[j]] * chain[j] / sd
        row += 1
