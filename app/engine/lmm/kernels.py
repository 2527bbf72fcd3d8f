"""numba kernels of the per-group likelihood algebra (see :mod:`app.engine.lmm.fit` for the equations).

``group_pass`` accumulates, over groups, log|M_i|, XᵀV⁻¹X, XᵀV⁻¹y, yᵀV⁻¹y and stores P_i = L M_i⁻¹ Lᵀ;
``gradient_pass`` accumulates Σ(A_i − A_iP_iA_i), Σ u_iu_iᵀ and Σ G_iC⁻¹G_iᵀ for the analytic gradient;
``delta_gradient`` gives ∂(−2ℓ)/∂δ of varPower from the δ-derivative cross-products (fit.py docstring). Small dense algebra is written out
(q and p are a handful), so a likelihood evaluation is a few microseconds per group.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _chol_inplace(M: np.ndarray) -> bool:
    """Lower Cholesky factor of a small SPD matrix, in place; False if not positive definite."""
    q = M.shape[0]
    for j in range(q):
        s = M[j, j]
        for k in range(j):
            s -= M[j, k] * M[j, k]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        M[j, j] = d
        for i in range(j + 1, q):
            t = M[i, j]
            for k in range(j):
                t -= M[i, k] * M[j, k]
            M[i, j] = t / d
        for i in range(j):
            M[i, j] = 0.0
    return True


@njit(cache=True)
def _chol_solve(R: np.ndarray, B: np.ndarray) -> None:
    """Solve (R Rᵀ) X = B in place (B is q × m)."""
    q, m = B.shape
    for c in range(m):
        for i in range(q):
            t = B[i, c]
            for k in range(i):
                t -= R[i, k] * B[k, c]
            B[i, c] = t / R[i, i]
        for i in range(q - 1, -1, -1):
            t = B[i, c]
            for k in range(i + 1, q):
                t -= R[k, i] * B[k, c]
            B[i, c] = t / R[i, i]


@njit(cache=True)
def group_pass(
    L: np.ndarray,
    A: np.ndarray,
    ZX: np.ndarray,
    Zy: np.ndarray,
    C: np.ndarray,
    Xy_v: np.ndarray,
    P: np.ndarray,
) -> tuple[float, float, bool]:
    """Subtract the Woodbury terms of every group from C (XᵀWX) and Xy_v (XᵀWy) in place, fill P.

    Returns (Σ log|M_i|, Σ c_iᵀM_i⁻¹c_i, ok).
    """
    G, q, p = ZX.shape
    logdet = 0.0
    yq = 0.0
    M = np.empty((q, q))
    B = np.empty((q, p + 1 + q))
    S = np.empty((q, p + 1 + q))
    T = np.empty((q, q))
    for g in range(G):
        for i in range(q):
            for j in range(q):
                s = 0.0
                for k in range(q):
                    s += A[g, i, k] * L[k, j]
                T[i, j] = s
        for i in range(q):
            for j in range(q):
                s = 0.0
                for k in range(q):
                    s += L[k, i] * T[k, j]
                M[i, j] = s + (1.0 if i == j else 0.0)
        if not _chol_inplace(M):
            return 0.0, 0.0, False
        for i in range(q):
            logdet += 2.0 * np.log(M[i, i])
        for i in range(q):
            for c in range(p):
                s = 0.0
                for k in range(q):
                    s += L[k, i] * ZX[g, k, c]
                B[i, c] = s
            s = 0.0
            for k in range(q):
                s += L[k, i] * Zy[g, k]
            B[i, p] = s
            for c in range(q):
                B[i, p + 1 + c] = L[c, i]
        for i in range(q):
            for c in range(p + 1 + q):
                S[i, c] = B[i, c]
        _chol_solve(M, S)
        for a in range(p):
            for b in range(p):
                s = 0.0
                for k in range(q):
                    s += B[k, a] * S[k, b]
                C[a, b] -= s
            s = 0.0
            for k in range(q):
                s += B[k, a] * S[k, p]
            Xy_v[a] -= s
        for k in range(q):
            yq += B[k, p] * S[k, p]
        for i in range(q):
            for j in range(q):
                s = 0.0
                for k in range(q):
                    s += L[i, k] * S[k, p + 1 + j]
                P[g, i, j] = s
    return logdet, yq, True


@njit(cache=True)
def gradient_pass(
    A: np.ndarray,
    ZX: np.ndarray,
    Zy: np.ndarray,
    P: np.ndarray,
    beta: np.ndarray,
    Cinv: np.ndarray,
    reml: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(ΣW_i, Σu_iu_iᵀ, ΣG_iC⁻¹G_iᵀ, b̂ (G, q)) with W_i = A_i − A_iP_iA_i, u_i = Z_iᵀV_i⁻¹r_i, G_i = Z_iᵀV_i⁻¹X_i."""
    G, q, p = ZX.shape
    sw = np.zeros((q, q))
    suu = np.zeros((q, q))
    sgg = np.zeros((q, q))
    blup = np.empty((G, q))
    AP = np.empty((q, q))
    ztr = np.empty(q)
    u = np.empty(q)
    Gi = np.empty((q, p))
    GC = np.empty((q, p))
    for g in range(G):
        for i in range(q):
            for j in range(q):
                s = 0.0
                for k in range(q):
                    s += A[g, i, k] * P[g, k, j]
                AP[i, j] = s
        for i in range(q):
            for j in range(q):
                s = 0.0
                for k in range(q):
                    s += AP[i, k] * A[g, k, j]
                sw[i, j] += A[g, i, j] - s
        for i in range(q):
            s = Zy[g, i]
            for c in range(p):
                s -= ZX[g, i, c] * beta[c]
            ztr[i] = s
        for i in range(q):
            s = ztr[i]
            t = 0.0
            for k in range(q):
                s -= AP[i, k] * ztr[k]
                t += P[g, i, k] * ztr[k]
            u[i] = s
            blup[g, i] = t
        for i in range(q):
            for j in range(q):
                suu[i, j] += u[i] * u[j]
        if reml:
            for i in range(q):
                for c in range(p):
                    s = ZX[g, i, c]
                    for k in range(q):
                        s -= AP[i, k] * ZX[g, k, c]
                    Gi[i, c] = s
            for i in range(q):
                for c in range(p):
                    s = 0.0
                    for d in range(p):
                        s += Gi[i, d] * Cinv[d, c]
                    GC[i, c] = s
            for i in range(q):
                for j in range(q):
                    s = 0.0
                    for c in range(p):
                        s += GC[i, c] * Gi[j, c]
                    sgg[i, j] += s
    return sw, suu, sgg, blup


@njit(cache=True)
def delta_gradient(
    cpd: np.ndarray,
    xi: np.ndarray,
    zi: np.ndarray,
    yi: int,
    P: np.ndarray,
    ZX: np.ndarray,
    beta: np.ndarray,
    blups: np.ndarray,
    Cinv: np.ndarray,
    s2: float,
    reml: bool,
) -> float:
    """Σ_t w'_t (z_tᵀP z_t + ε̂_t²/s² [+ h_tᵀC⁻¹h_t]) from S'_i = Σ_t w'_t u_t u_tᵀ (fit.py docstring).

    With u-space vectors c_i (ε̂_t = c_iᵀu_t) and H_i (h_t = H_iᵀu_t) each sum is a quadratic form in S'_i.
    The constant 2Σ log|v| is added by the caller.
    """
    G, k, _ = cpd.shape
    q = zi.shape[0]
    p = xi.shape[0]
    total = 0.0
    c = np.empty(k)
    H = np.empty((k, p))
    SH = np.empty((k, p))
    for g in range(G):
        for a in range(q):
            for b in range(q):
                total += P[g, a, b] * cpd[g, zi[b], zi[a]]
        for a in range(k):
            c[a] = 0.0
        c[yi] += 1.0
        for j in range(p):
            c[xi[j]] -= beta[j]
        for i in range(q):
            c[zi[i]] -= blups[g, i]
        e2 = 0.0
        for a in range(k):
            s = 0.0
            for b in range(k):
                s += cpd[g, a, b] * c[b]
            e2 += c[a] * s
        total += e2 / s2
        if reml:
            for a in range(k):
                for j in range(p):
                    H[a, j] = 0.0
            for j in range(p):
                H[xi[j], j] += 1.0
                for i in range(q):
                    s = 0.0
                    for m in range(q):
                        s += P[g, i, m] * ZX[g, m, j]
                    H[zi[i], j] -= s
            for a in range(k):
                for j in range(p):
                    s = 0.0
                    for b in range(k):
                        s += cpd[g, a, b] * H[b, j]
                    SH[a, j] = s
            for j in range(p):
                for m in range(p):
                    s = 0.0
                    for a in range(k):
                        s += H[a, j] * SH[a, m]
                    total += Cinv[m, j] * s
    return total


@njit(cache=True)
def profiled(
    L: np.ndarray,
    A: np.ndarray,
    ZX: np.ndarray,
    Zy: np.ndarray,
    XX: np.ndarray,
    Xy: np.ndarray,
    yy: float,
    n_obs: int,
    sum_log_w: float,
    reml: bool,
    sigma2: float,
    want_grad: bool,
):
    """One likelihood evaluation (fit.py docstring) in a single compiled call.

    ``sigma2`` ≤ 0 profiles σ² out. Returns (ok, deviance, beta, r2, s2, C, Cinv, P, grad_delta (q, q), blups).
    """
    G, q, p = ZX.shape
    C = XX.copy()
    Xy_v = Xy.copy()
    P = np.empty((G, q, q))
    beta = np.zeros(p)
    Cinv = np.zeros((p, p))
    gd = np.zeros((q, q))
    blups = np.zeros((G, q))
    logdet_m, yq, ok = group_pass(L, A, ZX, Zy, C, Xy_v, P)
    if not ok:
        return False, np.inf, beta, np.nan, np.nan, C, Cinv, P, gd, blups
    R = C.copy()
    if not _chol_inplace(R):
        return False, np.inf, beta, np.nan, np.nan, C, Cinv, P, gd, blups
    rhs = np.empty((p, 1 + p))
    for i in range(p):
        rhs[i, 0] = Xy_v[i]
        for j in range(p):
            rhs[i, 1 + j] = 1.0 if i == j else 0.0
    _chol_solve(R, rhs)
    r2 = yy - yq
    for i in range(p):
        beta[i] = rhs[i, 0]
        r2 -= beta[i] * Xy_v[i]
        for j in range(p):
            Cinv[i, j] = rhs[i, 1 + j]
    n_eff = n_obs - p if reml else n_obs
    if not r2 > 0.0:
        return False, np.inf, beta, r2, np.nan, C, Cinv, P, gd, blups
    logdet_c = 0.0
    if reml:
        for i in range(p):
            logdet_c += 2.0 * np.log(R[i, i])
    log2pi = np.log(2.0 * np.pi)
    if sigma2 <= 0.0:
        s2 = r2 / n_eff
        dev = logdet_m - sum_log_w + logdet_c + n_eff * (1.0 + log2pi + np.log(s2))
    else:
        s2 = sigma2
        dev = logdet_m - sum_log_w + logdet_c + n_eff * (log2pi + np.log(s2)) + r2 / s2
    if want_grad:
        sw, suu, sgg, blups = gradient_pass(A, ZX, Zy, P, beta, Cinv, reml)
        for i in range(q):
            for j in range(q):
                gd[i, j] = sw[i, j] - suu[i, j] / s2 - (sgg[i, j] if reml else 0.0)
    return True, dev, beta, r2, s2, C, Cinv, P, gd, blups


@njit(cache=True)
def fitted_rows(
    X: np.ndarray, Z: np.ndarray, codes: np.ndarray, beta: np.ndarray, b: np.ndarray
) -> np.ndarray:
    """Conditional fitted values X_t β + Z_t b_{group(t)} per row."""
    n, p = X.shape
    q = Z.shape[1]
    out = np.empty(n)
    for t in range(n):
        s = 0.0
        for c in range(p):
            s += X[t, c] * beta[c]
        g = codes[t]
        for i in range(q):
            s += Z[t, i] * b[g, i]
        out[t] = s
    return out
