"""Packed parameters of the linear mixed model: optimiser vector ↔ named quantities (thesis eqs. 20–21).

Δ is the random-effects covariance relative to σ² (Cov(b_i) = σ²Δ). The optimiser works on θ:

* diagonal Δ (``||``, pdDiag): θ_j = log(√Δ_jj), the log of the relative SD of term j;
* full Δ (``|``, pdSymm / unstructured): Δ = LLᵀ with L lower-triangular, θ = (log L_11, ..., log L_qq,
  L_21, L_31, L_32, ...) — the log-Cholesky parametrisation (Pinheiro & Bates 1996).

The full parameter vector used for intervals appends log σ and, with a variance function, δ.
Every transform (log, Cholesky, chain rule of the gradient) lives here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Bounds of a log relative SD / log Cholesky diagonal: e^-20 ≈ 2e-9 counts as a zero SD (boundary).
LOG_SD_BOUNDS = (-20.0, 12.0)
BOUNDARY_LOG_SD = -12.0


@dataclass(frozen=True)
class LmmParams:
    """Layout of θ for ``q`` random terms with a diagonal (``diagonal=True``) or full Δ."""

    q: int
    diagonal: bool

    def __post_init__(self) -> None:
        if self.q < 1:
            raise ValueError(f"q must be >= 1, got {self.q}")

    @property
    def n_theta(self) -> int:
        """Length of θ [-]."""
        return self.q if self.diagonal else self.q * (self.q + 1) // 2

    def _tril(self) -> tuple[np.ndarray, np.ndarray]:
        r, c = np.tril_indices(self.q, -1)
        return r, c

    def cholesky(self, theta: np.ndarray) -> np.ndarray:
        """Lower-triangular L (q, q) with Δ = LLᵀ."""
        theta = np.asarray(theta, dtype=np.float64)
        if theta.shape != (self.n_theta,):
            raise ValueError(f"theta must have shape ({self.n_theta},), got {theta.shape}")
        L = np.zeros((self.q, self.q))
        d = np.arange(self.q)
        L[d, d] = np.exp(theta[: self.q])
        if not self.diagonal:
            r, c = self._tril()
            L[r, c] = theta[self.q :]
        return L

    def delta(self, theta: np.ndarray) -> np.ndarray:
        """Relative covariance Δ = LLᵀ (q, q)."""
        L = self.cholesky(theta)
        return L @ L.T

    def from_delta(self, delta: np.ndarray) -> np.ndarray:
        """θ for a positive-definite relative covariance Δ (the diagonal of Δ only, if ``diagonal``)."""
        d = np.asarray(delta, dtype=np.float64)
        lo, hi = LOG_SD_BOUNDS
        if self.diagonal:
            return np.clip(0.5 * np.log(np.maximum(np.diag(d), np.exp(2 * lo))), lo, hi)
        L = np.linalg.cholesky(d)
        r, c = self._tril()
        return np.concatenate([np.clip(np.log(np.diag(L)), lo, hi), L[r, c]])

    def gradient(self, theta: np.ndarray, grad_delta: np.ndarray) -> np.ndarray:
        """∂F/∂θ from the symmetric gradient G = ∂F/∂Δ (dF = tr(G dΔ)): ∂F/∂L = 2GL, chain rule through exp."""
        L = self.cholesky(theta)
        gl = 2.0 * grad_delta @ L
        out = np.empty(self.n_theta)
        out[: self.q] = np.diag(gl) * np.diag(L)
        if not self.diagonal:
            r, c = self._tril()
            out[self.q :] = gl[r, c]
        return out

    def bounds(self) -> list[tuple[float | None, float | None]]:
        """Box bounds of θ for L-BFGS-B."""
        return [LOG_SD_BOUNDS] * self.q + [(None, None)] * (self.n_theta - self.q)

    def at_boundary(self, theta: np.ndarray) -> np.ndarray:
        """Which terms have a (numerically) zero relative SD (q,) bool."""
        return np.log(np.sqrt(np.diag(self.delta(theta)))) < BOUNDARY_LOG_SD

    def log_sd(self, phi: np.ndarray) -> np.ndarray:
        """log absolute SDs of the random effects from φ = (θ, log σ, ...): log σ + ½ log Δ_jj."""
        theta, log_sigma = phi[: self.n_theta], phi[self.n_theta]
        return log_sigma + 0.5 * np.log(np.diag(self.delta(theta)))
