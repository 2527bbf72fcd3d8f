"""Profiled (RE)ML fitting of the linear mixed model from sufficient statistics (thesis eqs. 19–33, 46–47).

Model (DESIGN.md "lmm.py"): ``y_i = X_i β + Z_i b_i + ε_i``, ``b_i ~ N(0, σ²Δ)``, ``ε_i ~ N(0, σ² W_i⁻¹)``.
With L the Cholesky factor of Δ and, per group, A_i = Z_iᵀW_iZ_i, M_i = I + LᵀA_iL (Woodbury / determinant lemma)::

    log|V_i| = log|M_i| − Σ_t log w_it,        V_i = W_i⁻¹ + Z_iΔZ_iᵀ
    XᵀV⁻¹X = Σ_i (X_iᵀW_iX_i − B_iᵀM_i⁻¹B_i),   B_i = LᵀZ_iᵀW_iX_i    (likewise XᵀV⁻¹y, yᵀV⁻¹y)
    β̂(θ) = (XᵀV⁻¹X)⁻¹XᵀV⁻¹y,  r²(θ) = yᵀV⁻¹y − β̂ᵀXᵀV⁻¹y

so that the profiled deviances (σ² profiled out, eqs. 28–33) cost O(groups·(p+q)³), independent of the rows::

    −2ℓ_ML   = Σ log|M_i| − Σ log w + N [1 + log(2π r²/N)]
    −2ℓ_REML = Σ log|M_i| − Σ log w + log|XᵀV⁻¹X| + (N−p) [1 + log(2π r²/(N−p))]

Analytic gradient with respect to Δ (dF = tr(G dΔ)), with P_i = L M_i⁻¹ Lᵀ, u_i = Z_iᵀV_i⁻¹r_i,
C = XᵀV⁻¹X, s² = r²/N (ML) or r²/(N−p) (REML)::

    G = Σ_i (A_i − A_iP_iA_i) − Σ_i u_iu_iᵀ / s²  [ − Σ_i G_i C⁻¹ G_iᵀ,  G_i = Z_iᵀV_i⁻¹X_i, REML only ]

mapped to θ in :mod:`app.engine.lmm.params`. BLUPs are b̂_i = P_i Z_iᵀW_i(y_i − X_iβ̂) (eq. 33).

Variance function ``varPower`` (eq. 47): w_it = |v_it|^(−2δ). For a fixed covariate v the weighted statistics
are recomputed (one numba pass over the rows) at every evaluation and (θ, δ) are optimised jointly with the
analytic δ-gradient (w' = ∂w/∂δ = −2 log|v|·w, h_t = x_t − z_tᵀP_iZ_iᵀW_iX_i, ε̂ the conditional residuals)::

    ∂(−2ℓ)/∂δ = Σ_t w'_t (z_tᵀP_i z_t + ε̂_t²/s² [+ h_tᵀC⁻¹h_t, REML]) + 2 Σ_t log|v_t|

For ``~fitted(.)`` we do what nlme 3.1 does (``lme.formula``, ``update.varFunc``, ``fitted.lmeStruct(level = Q)``):
v are the *within-group (conditional) fitted values* X_itβ̂ + Z_it b̂_i of the previous fit, held fixed while
(θ, δ) are optimised; then the covariate is updated and the loop repeats until the relative change of every
parameter is ≤ 1e-6 (nlme's ``tolerance``), at most ``max_outer`` times. The reported likelihood is that of the
last optimisation, as in nlme; if the updates never settle the fit is flagged not converged and the update with
the highest likelihood is returned.

Every optimisation ends with Newton steps on a finite-difference Hessian of the analytic gradient; ``converged``
means that Hessian is positive definite and the Newton decrement ½gᵀH⁻¹g is below 1e-6 (the deviance cannot be
lowered by more), with SDs at the lower bound (e^−20 relative to σ) treated as boundary estimates and reported.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import optimize
from scipy import stats as sps
from threadpoolctl import ThreadpoolController

from app.engine.lmm.formula import Formula, VarPower, parse_formula, parse_variance
from app.engine.lmm.kernels import delta_gradient, fitted_rows, profiled
from app.engine.lmm.params import LmmParams
from app.engine.lmm.results import LmmFit
from app.engine.lmm.stats import (
    GroupStats,
    StackedStats,
    design,
    group_codes,
    rows_matrix,
    stack_group_stats,
    stack_rows,
    stack_rows_pair,
    stat_columns,
)

METHODS = ("REML", "ML")
LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class Blocks:
    """Sub-blocks of stacked statistics for one formula (G groups, p fixed, q random terms)."""

    A: np.ndarray  # (G, q, q)  ZᵀWZ
    ZX: np.ndarray  # (G, q, p)  ZᵀWX
    Zy: np.ndarray  # (G, q)     ZᵀWy
    XX: np.ndarray  # (p, p)     Σ XᵀWX
    Xy: np.ndarray  # (p,)       Σ XᵀWy
    yy: float  # Σ yᵀWy
    n_obs: int
    sum_log_w: float

    @classmethod
    def from_stacked(cls, st: StackedStats, formula: Formula) -> Blocks:
        xi = st.index(formula.fixed)
        zi = st.index(formula.random)
        yi = st.index([formula.response])[0]
        cp = st.crossprod
        c = np.ascontiguousarray
        return cls(
            A=c(cp[:, zi][:, :, zi]),
            ZX=c(cp[:, zi][:, :, xi]),
            Zy=c(cp[:, zi, yi]),
            XX=cp[:, xi][:, :, xi].sum(axis=0),
            Xy=cp[:, xi, yi].sum(axis=0),
            yy=float(cp[:, yi, yi].sum()),
            n_obs=int(st.n.sum()),
            sum_log_w=float(st.sum_log_w.sum()),
        )


@dataclass(frozen=True)
class Evaluation:
    """One likelihood evaluation: deviance (−2ℓ), θ-gradient, β̂, r², C = XᵀV⁻¹X, C⁻¹, P_i, BLUPs, s²."""

    deviance: float
    grad: np.ndarray | None
    beta: np.ndarray
    r2: float
    C: np.ndarray
    P: np.ndarray
    blups: np.ndarray | None = None
    Cinv: np.ndarray | None = None
    s2: float = math.nan


def evaluate(
    theta: np.ndarray,
    blk: Blocks,
    par: LmmParams,
    reml: bool,
    *,
    sigma2: float | None = None,
    gradient: bool = True,
) -> Evaluation:
    """Deviance −2ℓ at θ (σ² profiled out, or fixed at ``sigma2``) and its analytic gradient in θ."""
    L = par.cholesky(theta)
    ok, dev, beta, r2, s2, C, Cinv, P, gd, blups = profiled(
        L,
        blk.A,
        blk.ZX,
        blk.Zy,
        blk.XX,
        blk.Xy,
        blk.yy,
        blk.n_obs,
        blk.sum_log_w,
        reml,
        -1.0 if sigma2 is None else float(sigma2),
        gradient,
    )
    if not ok:
        return Evaluation(math.inf, None, beta, r2, C, P)
    if not gradient:
        return Evaluation(float(dev), None, beta, r2, C, P, None, Cinv, s2)
    grad = par.gradient(theta, 0.5 * (gd + gd.T))
    return Evaluation(float(dev), grad, beta, r2, C, P, blups, Cinv, s2)


def _start_theta(blk: Blocks, par: LmmParams) -> np.ndarray:
    """Method-of-moments start: per-group OLS of pooled-OLS residuals on Z, between-group spread over σ²."""
    G, q = blk.Zy.shape
    p = blk.XX.shape[0]
    beta0 = np.linalg.lstsq(blk.XX, blk.Xy, rcond=None)[0]
    ztr = blk.Zy - blk.ZX @ beta0
    ok = np.linalg.cond(blk.A) < 1e10
    within = 0.0
    bs = np.zeros((G, q))
    if ok.any():
        bs[ok] = np.linalg.solve(blk.A[ok], ztr[ok][:, :, None])[:, :, 0]
    rr = blk.yy - 2.0 * beta0 @ blk.Xy + beta0 @ blk.XX @ beta0
    within = rr - float(np.einsum("gi,gi->", bs[ok], ztr[ok]))
    dof = blk.n_obs - int(ok.sum()) * q - p
    s2 = within / dof if dof > 0 and within > 0 else max(rr / max(blk.n_obs - p, 1), 1e-12)
    if ok.sum() >= 2:
        var_b = bs[ok].var(axis=0, ddof=1)
        samp = s2 * np.mean(np.diagonal(np.linalg.inv(blk.A[ok]), axis1=1, axis2=2), axis=0)
        d = np.maximum(var_b - samp, 0.05 * var_b) / s2
        d = np.where(np.isfinite(d) & (d > 0), d, 1.0)
    else:
        d = np.ones(q)
    return par.from_delta(np.diag(d))


@dataclass(frozen=True)
class InnerResult:
    """Optimiser outcome: θ (and δ for varPower), the evaluation there, its blocks, status."""

    theta: np.ndarray
    ev: Evaluation
    converged: bool
    message: str
    nit: int
    delta: float | None = None
    blk: Blocks | None = None


def _newton(
    fun, x: np.ndarray, f: float, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, free_of, max_steps: int = 8
) -> tuple[np.ndarray, float, np.ndarray, float, bool, int]:
    """Newton steps on a forward-difference Hessian of the analytic gradient over the free coordinates.

    Returns (x, f, g, decrement ½gᵀH⁻¹g at the last Hessian, Hessian positive definite, steps taken).
    """
    decrement = math.inf
    pd_ok = False
    steps = 0
    for _ in range(max_steps):
        idx = np.flatnonzero(free_of(x))
        if idx.size == 0:
            return x, f, g, 0.0, True, steps
        H = np.empty((idx.size, idx.size))
        for a, i in enumerate(idx):  # forward differences: one extra gradient per coordinate
            h = 1e-5 * max(1.0, abs(x[i]))
            if x[i] + h > hi[i]:
                h = -h
            e = np.zeros_like(x)
            e[i] = h
            H[:, a] = (fun(x + e)[1][idx] - g[idx]) / h
        H = 0.5 * (H + H.T)
        try:
            cf = np.linalg.cholesky(H)
        except np.linalg.LinAlgError:
            return x, f, g, decrement, False, steps
        pd_ok = True
        step = np.linalg.solve(cf.T, np.linalg.solve(cf, g[idx]))
        decrement = 0.5 * float(g[idx] @ step)
        if decrement < 1e-9:
            break
        t = 1.0
        while t > 1e-4:
            xn = x.copy()
            xn[idx] = np.clip(x[idx] - t * step, lo[idx], hi[idx])
            fn, gn = fun(xn)
            if fn <= f:
                x, f, g = xn, fn, gn
                break
            t *= 0.5
        else:
            break
        steps += 1
    return x, f, g, decrement, pd_ok, steps


def _minimise(
    fun, x0: np.ndarray, bounds: list, free_of, ftol: float = 1e-15, newton_first: bool = False
) -> tuple[np.ndarray, float, np.ndarray, bool, str, int]:
    """L-BFGS-B with the analytic gradient, then Newton polish on a finite-difference Hessian of the gradient.

    ``free_of(x)`` marks coordinates not stuck at a bound. Converged when the Newton decrement ½gᵀH⁻¹g over the
    free coordinates is below 1e-6 (the deviance cannot drop by more than that) and H is positive definite.
    A looser ``ftol`` hands over to Newton earlier (used where each evaluation costs a pass over the rows);
    ``newton_first`` tries Newton from a warm start x0 and runs L-BFGS-B only if that does not converge.
    """
    lo = np.array([-np.inf if b[0] is None else b[0] for b in bounds])
    hi = np.array([np.inf if b[1] is None else b[1] for b in bounds])
    if newton_first:
        f0, g0 = fun(x0)
        if math.isfinite(f0) and f0 < 1e299:
            x, f, g, dec, pd_ok, steps = _newton(fun, x0, f0, g0, lo, hi, free_of, max_steps=4)
            if pd_ok and dec < 1e-6:
                return x, f, g, True, f"converged: Newton decrement {dec:.2g} from the warm start", steps
    res = optimize.minimize(
        fun,
        x0,
        jac=True,
        method="L-BFGS-B",
        bounds=bounds,
        options={"maxiter": 2000, "ftol": ftol, "gtol": 1e-9, "maxcor": 20},
    )
    x = np.asarray(res.x, dtype=np.float64)
    f, g = fun(x)
    x, f, g, decrement, pd_ok, steps = _newton(fun, x, f, g, lo, hi, free_of)
    nit = int(res.nit) + steps
    converged = bool(math.isfinite(f) and f < 1e299 and pd_ok and decrement < 1e-6)
    if converged:
        msg = f"converged: Newton decrement {decrement:.2g} after L-BFGS-B ({res.message})"
    elif not pd_ok:
        msg = f"L-BFGS-B: {res.message}; the Hessian at the end point is not positive definite"
    else:
        msg = f"L-BFGS-B: {res.message}; Newton decrement {decrement:.3g} > 1e-6"
    return x, f, g, converged, msg, nit


def _optimise(blk: Blocks, par: LmmParams, reml: bool, theta0: np.ndarray) -> InnerResult:
    """Minimise the profiled deviance over θ (analytic gradient)."""

    def fun(th: np.ndarray) -> tuple[float, np.ndarray]:
        ev = evaluate(th, blk, par, reml)
        if not math.isfinite(ev.deviance):
            return 1e300, np.zeros_like(th)
        return ev.deviance, ev.grad

    def free_of(th: np.ndarray) -> np.ndarray:
        out = np.ones(par.n_theta, dtype=bool)
        out[: par.q] = th[: par.q] > par.bounds()[0][0] + 1e-6
        return out

    theta, _, _, ok, msg, nit = _minimise(fun, theta0, par.bounds(), free_of)
    return InnerResult(theta, evaluate(theta, blk, par, reml), ok, msg, nit, None, blk)


def _conditional_fitted(
    X: np.ndarray, Z: np.ndarray, codes: np.ndarray, beta: np.ndarray, b: np.ndarray
) -> np.ndarray:
    """X β + Z b_group per row (nlme fitted level Q)."""
    return fitted_rows(X, Z, codes, np.ascontiguousarray(beta), np.ascontiguousarray(b))


@dataclass(frozen=True)
class _Rows:
    """Row-level arrays kept for the variance function and the residuals."""

    u: np.ndarray
    codes: np.ndarray
    X: np.ndarray
    Z: np.ndarray
    y: np.ndarray


DELTA_BOUNDS = (-4.0, 4.0)


@dataclass(frozen=True)
class WeightedBlocks:
    """Blocks of the varPower-weighted statistics at one δ and what the δ-gradient needs."""

    blk: Blocks
    cpd: np.ndarray  # (G, k, k) Σ ∂w/∂δ u uᵀ
    sum_log_v: float
    xi: np.ndarray
    zi: np.ndarray
    yi: int


def weighted_blocks(
    rows: _Rows, formula: Formula, logv: np.ndarray, delta: float, n_groups: int, cols: tuple, labels: tuple
) -> WeightedBlocks:
    """Statistics weighted by w = |v|^(−2δ) and their δ-derivative, in one pass over the rows."""
    cp, cpd, n, slw = stack_rows_pair(rows.u, rows.codes, n_groups, float(delta), logv)
    st = StackedStats(cols, cp, n, slw, labels)
    return WeightedBlocks(
        Blocks.from_stacked(st, formula),
        cpd,
        float(logv.sum()),
        st.index(formula.fixed),
        st.index(formula.random),
        int(st.index([formula.response])[0]),
    )


def delta_derivative(wb: WeightedBlocks, ev: Evaluation, reml: bool) -> float:
    """∂(−2ℓ)/∂δ at the evaluation ``ev`` of the weighted blocks (σ² = ev.s2)."""
    return (
        delta_gradient(wb.cpd, wb.xi, wb.zi, wb.yi, ev.P, wb.blk.ZX, ev.beta, ev.blups, ev.Cinv, ev.s2, reml)
        + 2.0 * wb.sum_log_v
    )


def deviance_delta(
    x: np.ndarray,
    rows: _Rows,
    formula: Formula,
    par: LmmParams,
    reml: bool,
    logv: np.ndarray,
    n_groups: int,
    cols: tuple,
    labels: tuple,
    cache: dict | None = None,
) -> tuple[float, np.ndarray, Evaluation, Blocks]:
    """Profiled deviance at x = (θ, δ) for a fixed variance covariate and its analytic gradient.

    ``cache`` (δ → weighted blocks, a few entries) skips the pass over the rows when only θ moves.
    """
    theta, delta = x[:-1], float(x[-1])
    wb = None if cache is None else cache.get(delta)
    if wb is None:
        wb = weighted_blocks(rows, formula, logv, delta, n_groups, cols, labels)
        if cache is not None:
            if len(cache) >= 4:
                cache.pop(next(iter(cache)))
            cache[delta] = wb
    ev = evaluate(theta, wb.blk, par, reml)
    if not math.isfinite(ev.deviance):
        return 1e300, np.zeros_like(x), ev, wb.blk
    return ev.deviance, np.append(ev.grad, delta_derivative(wb, ev, reml)), ev, wb.blk


def moment_delta(resid: np.ndarray, base: np.ndarray) -> float:
    """Start value of δ: half the slope of log ε̂² on log|v| (log ε̂² ≈ 2 log σ + 2δ log|v|)."""
    lv = np.log(np.abs(base))
    le = np.log(np.maximum(resid**2, 1e-300))
    keep = np.isfinite(lv) & np.isfinite(le) & (resid != 0)
    if keep.sum() < 3 or np.ptp(lv[keep]) == 0:
        return 0.0
    slope = np.polyfit(lv[keep], le[keep], 1)[0]
    return float(np.clip(0.5 * slope, DELTA_BOUNDS[0] + 0.5, DELTA_BOUNDS[1] - 0.5))


def _fit_weighted(
    rows: _Rows,
    formula: Formula,
    par: LmmParams,
    reml: bool,
    base: np.ndarray,
    starts: Sequence[float],
    theta0: np.ndarray,
    n_groups: int,
    cols: tuple,
    labels: tuple,
    warm: bool = False,
) -> InnerResult:
    """Minimise the deviance jointly over (θ, δ) for a fixed variance covariate ``base``.

    Joint L-BFGS-B + Newton from each δ in ``starts``; the best converged end point wins. If none converges
    (the surface can have ridges when some |v| are tiny), δ is profiled with Brent's method (θ optimised for
    each δ) and the joint problem is polished from there.
    """
    if np.any(base == 0) or not np.all(np.isfinite(base)):
        raise ValueError(
            f"variance covariate has {int(np.sum(base == 0))} zero and "
            f"{int(np.sum(~np.isfinite(base)))} non-finite values; varPower needs finite |v| > 0"
        )
    logv = np.ascontiguousarray(np.log(np.abs(base)))
    cache: dict[float, WeightedBlocks] = {}

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        d, g, _, _ = deviance_delta(x, rows, formula, par, reml, logv, n_groups, cols, labels, cache)
        return d, g

    def free_of(x: np.ndarray) -> np.ndarray:
        out = np.ones(len(x), dtype=bool)
        out[: par.q] = x[: par.q] > par.bounds()[0][0] + 1e-6
        return out

    bounds = par.bounds() + [DELTA_BOUNDS]
    best = None
    nit = 0
    for d0 in starts:
        x, fx, _, ok, msg, it = _minimise(
            fun, np.append(theta0, d0), bounds, free_of, ftol=1e-11, newton_first=warm
        )
        nit += it
        if best is None or (ok, -fx) > (best[2], -best[1]):
            best = (x, fx, ok, msg)
    if not best[2]:

        def profile(delta: float) -> float:
            blk = weighted_blocks(rows, formula, logv, delta, n_groups, cols, labels).blk
            return _optimise(blk, par, reml, theta0).ev.deviance

        opt = optimize.minimize_scalar(
            profile, bounds=DELTA_BOUNDS, method="bounded", options={"xatol": 1e-6}
        )
        blk = weighted_blocks(rows, formula, logv, float(opt.x), n_groups, cols, labels).blk
        th = _optimise(blk, par, reml, theta0).theta
        x, fx, _, ok, msg, it = _minimise(fun, np.append(th, opt.x), bounds, free_of, ftol=1e-11)
        nit += it + int(opt.nfev)
        if (ok, -fx) > (best[2], -best[1]):
            best = (x, fx, ok, "after a profile search over delta: " + msg)
    x, _, ok, msg = best
    _, _, ev, blk = deviance_delta(x, rows, formula, par, reml, logv, n_groups, cols, labels, cache)
    if abs(x[-1]) >= DELTA_BOUNDS[1] - 1e-6:
        ok, msg = False, f"delta at its bound {x[-1]:g}; " + msg
    return InnerResult(x[:-1], ev, ok, msg, nit, float(x[-1]), blk)


@functools.cache
def _blas_controller() -> ThreadpoolController:
    """The process's thread-pool controller (scanning the loaded libraries once)."""
    return ThreadpoolController()


def _single_thread_blas(func):
    """Run ``func`` with one BLAS thread: the algebra is many tiny matrices, where OpenBLAS threads only add
    start-up cost (several milliseconds per call on a loaded machine)."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with _blas_controller().limit(limits=1, user_api="blas"):
            return func(*args, **kwargs)

    return wrapper


def _check_method(method: str) -> str:
    m = str(method).upper()
    if m not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    return m


def _as_formula(formula: Formula | str) -> Formula:
    return parse_formula(formula) if isinstance(formula, str) else formula


@_single_thread_blas
def fit_lmm(
    data: pd.DataFrame,
    formula: Formula | str,
    *,
    method: str = "REML",
    variance: VarPower | str | None = None,
    group: str | None = None,
    intervals: bool = True,
    max_outer: int = 50,
) -> LmmFit:
    """Fit a linear mixed model to the rows of ``data``.

    Parameters
    ----------
    data : table with the formula's columns (response [its unit], regressors [their units], group label)
    formula : e.g. ``"FM ~ 1 + v2 + acc + GasPedal + (1 + acc + GasPedal || driver)"`` or a parsed Formula
    method : ``"REML"`` (default) or ``"ML"``
    variance : None, ``VarPower(None)`` / ``"power"`` (of the fitted values) or ``VarPower("x")`` / ``"power:x"``
    group : grouping column overriding the formula's
    intervals : compute the approximate-Hessian 95 % intervals of the variance components
    max_outer : cap on nlme-style covariate updates for ``varPower`` of the fitted values [-]
    """
    t0 = time.perf_counter()
    f = _as_formula(formula)
    if group is not None:
        f = f.with_group(group)
    m = _check_method(method)
    var = parse_variance(variance) if isinstance(variance, str) or variance is None else variance
    if not isinstance(data, pd.DataFrame):
        raise ValueError(f"data must be a pandas DataFrame, got {type(data).__name__}")
    if len(data) == 0:
        raise ValueError("data has no rows")
    reml = m == "REML"
    codes, labels = group_codes(data, f.group)
    cols = stat_columns(f)
    u = rows_matrix(data, cols)
    G = len(labels)
    X = u[:, [cols.index(t) for t in f.fixed]]
    Z = u[:, [cols.index(t) for t in f.random]]
    rows = _Rows(u, codes, X, Z, u[:, -1])
    cp, n, slw = stack_rows(u, codes, G)
    st0 = StackedStats(cols, cp, n, slw, labels)
    par = LmmParams(len(f.random), f.diagonal)
    _check_identifiable(st0, f)
    blk0 = Blocks.from_stacked(st0, f)
    theta0 = _start_theta(blk0, par)
    res = _optimise(blk0, par, reml, theta0)
    notes: list[str] = []
    nit = res.nit
    delta = None
    blk = blk0
    base = None
    history: list[tuple[float, float]] = []
    if var is not None:
        if var.covariate is not None:
            base = design(data, [var.covariate])[:, 0]
            if np.any(base == 0):
                raise ValueError(
                    f"variance covariate {var.covariate!r} has {int(np.sum(base == 0))} zero values; "
                    "varPower needs |v| > 0"
                )
            resid = rows.y - _conditional_fitted(rows.X, rows.Z, codes, res.ev.beta, res.ev.blups)
            res = _fit_weighted(
                rows, f, par, reml, base, [moment_delta(resid, base)], res.theta, G, cols, labels
            )
            nit += res.nit
        else:
            res, base, n_out, settled = _fit_power_fitted(
                rows, f, par, reml, res, G, cols, labels, max_outer, notes, history
            )
            nit += n_out
            if not settled:
                notes.append(
                    f"varPower(fitted): {max_outer} covariate updates without the parameters settling "
                    "to 1e-6 relative (nlme's tolerance)"
                )
                res = InnerResult(res.theta, res.ev, False, notes[-1], res.nit, res.delta, res.blk)
        delta, blk = res.delta, res.blk
    return _assemble(
        f,
        m,
        var,
        par,
        res,
        blk,
        st0,
        labels,
        nit,
        notes,
        delta,
        base,
        rows,
        intervals,
        time.perf_counter() - t0,
        tuple(history),
    )


def _fit_power_fitted(
    rows: _Rows,
    f: Formula,
    par: LmmParams,
    reml: bool,
    res: InnerResult,
    G: int,
    cols: tuple,
    labels: tuple,
    max_outer: int,
    notes: list,
    history: list,
):
    """nlme's scheme for varPower(~fitted(.)): covariate = conditional fitted values of the previous fit.

    Like nlme, the covariate is replaced by the new fitted values, and the loop stops when the relative change of
    every parameter (θ, δ) between consecutive fits is ≤ 1e-6 (nlme's ``tolerance``). If that never happens within
    ``max_outer`` updates (fitted values near 0 can make the map cycle; damping the update did not help) the fit
    is marked not converged and the update with the highest likelihood is returned (nlme returns its last).
    """
    delta = 0.0
    prev = np.append(res.theta, delta)
    settled = False
    base = None
    best: tuple[float, InnerResult, np.ndarray] | None = None
    k = 0
    for k in range(1, max_outer + 1):
        b = res.ev.blups if res.ev.blups is not None else _blups(res.ev, res.blk)
        base = _conditional_fitted(rows.X, rows.Z, rows.codes, res.ev.beta, b)
        if np.any(base == 0):
            base = np.where(base == 0, 1e-12, base)
            notes.append("some fitted values were exactly 0; |fitted| was floored at 1e-12 for varPower")
        starts = [moment_delta(rows.y - base, base)] if k == 1 else [delta]
        res = _fit_weighted(rows, f, par, reml, base, starts, res.theta, G, cols, labels, warm=k > 1)
        delta = res.delta
        history.append((delta, -0.5 * res.ev.deviance))
        if best is None or -0.5 * res.ev.deviance > best[0]:
            best = (-0.5 * res.ev.deviance, res, base)
        cur = np.append(res.theta, delta)
        denom = np.where(cur == 0, 1.0, cur)
        change = float(np.max(np.abs((prev - cur) / denom)))
        if change <= 1e-6:
            settled = True
            break
        prev = cur
    if not settled and best is not None:
        notes.append(f"returned the covariate update with the highest likelihood ({best[0]:.6f}) of {k}")
        _, res, base = best
    return res, base, k, settled


def _check_identifiable(st: StackedStats, f: Formula) -> None:
    blk = Blocks.from_stacked(st, f)
    p = blk.XX.shape[0]
    if np.linalg.matrix_rank(blk.XX) < p:
        raise ValueError(
            f"fixed-effect design {f.fixed} is rank deficient (rank {np.linalg.matrix_rank(blk.XX)} < {p})"
        )
    if blk.n_obs <= p:
        raise ValueError(f"need more rows than fixed effects: n_obs={blk.n_obs}, p={p}")
    if len(st.groups) < 2:
        raise ValueError(f"need at least 2 groups in {f.group!r}, got {len(st.groups)}")


def _blups(ev: Evaluation, blk: Blocks) -> np.ndarray:
    """b̂_i = P_i Z_iᵀW_i(y_i − X_iβ̂), (G, q)."""
    ztr = blk.Zy - blk.ZX @ ev.beta
    return np.einsum("gij,gj->gi", ev.P, ztr)


@_single_thread_blas
def fit_from_stats(
    stats: Mapping[str, GroupStats] | Sequence[GroupStats],
    formula: Formula | str,
    method: str = "REML",
    *,
    intervals: bool = True,
) -> LmmFit:
    """Refit the homoscedastic model from stored per-group statistics (no rows needed).

    Parameters
    ----------
    stats : per-group :class:`GroupStats` (dict keyed by driver, or a sequence)
    formula : formula whose columns the statistics hold
    method : ``"REML"`` or ``"ML"``
    intervals : compute the 95 % intervals of the variance components
    """
    t0 = time.perf_counter()
    f = _as_formula(formula)
    m = _check_method(method)
    st = stack_group_stats(stats)
    if any(abs(s) > 0 for s in st.sum_log_w):
        raise ValueError("fit_from_stats fits homoscedastic models; the statistics carry variance weights")
    _check_identifiable(st, f)
    par = LmmParams(len(f.random), f.diagonal)
    blk = Blocks.from_stacked(st, f)
    res = _optimise(blk, par, m == "REML", _start_theta(blk, par))
    return _assemble(
        f,
        m,
        None,
        par,
        res,
        blk,
        st,
        st.groups,
        res.nit,
        [],
        None,
        None,
        None,
        intervals,
        time.perf_counter() - t0,
    )


def _assemble(
    f: Formula,
    method: str,
    var: VarPower | None,
    par: LmmParams,
    res: InnerResult,
    blk: Blocks,
    st0: StackedStats,
    labels: tuple,
    nit: int,
    notes: list,
    delta: float | None,
    base: np.ndarray | None,
    rows: _Rows | None,
    intervals: bool,
    seconds: float,
    history: tuple = (),
) -> LmmFit:
    reml = method == "REML"
    ev = res.ev
    p, q = len(f.fixed), len(f.random)
    n_eff = blk.n_obs - p if reml else blk.n_obs
    sigma2 = ev.r2 / n_eff
    sigma = math.sqrt(sigma2)
    delta_rel = par.delta(res.theta)
    cov_re = sigma2 * delta_rel
    sd = np.sqrt(np.diag(cov_re))
    cov_beta = sigma2 * np.linalg.inv(ev.C)
    warnings_: list[str] = list(notes)
    if not res.converged and res.message not in warnings_:
        warnings_.append(f"optimiser did not converge: {res.message}")
    bnd = par.at_boundary(res.theta)
    for name in np.array(f.random)[bnd]:
        warnings_.append(f"random-effect SD of {name} is at the boundary (estimated as 0)")
    n_var = 1 if delta is not None else 0
    df = p + par.n_theta + 1 + n_var
    loglik = -0.5 * ev.deviance
    nobs_bic = blk.n_obs - p if reml else blk.n_obs
    sd_ci = {t: (math.nan, math.nan) for t in f.random}
    sigma_ci = (math.nan, math.nan)
    delta_ci = None if delta is None else (math.nan, math.nan)
    if intervals:
        phi = np.concatenate([res.theta, [math.log(sigma)], [] if delta is None else [delta]])
        logb = None if base is None else np.ascontiguousarray(np.log(np.abs(base)))

        wb_cache: dict[float, WeightedBlocks] = {}

        def grad_phi(x: np.ndarray) -> np.ndarray:
            """Analytic gradient of the deviance with σ not profiled, in φ = (θ, log σ[, δ])."""
            th, ls = x[: par.n_theta], x[par.n_theta]
            s2 = math.exp(2.0 * ls)
            b, wb = blk, None
            if delta is not None:
                wb = wb_cache.get(float(x[-1]))
                if wb is None:
                    wb = weighted_blocks(rows, f, logb, float(x[-1]), len(labels), st0.columns, labels)
                    wb_cache[float(x[-1])] = wb
                b = wb.blk
            e = evaluate(th, b, par, reml, sigma2=s2)
            n_eff = b.n_obs - p if reml else b.n_obs
            g = np.append(e.grad, 2.0 * n_eff - 2.0 * e.r2 / s2)
            if wb is not None:
                g = np.append(g, delta_derivative(wb, e, reml))
            return g

        free = np.ones(len(phi), dtype=bool)
        free[:q] = ~bnd if par.diagonal else True
        idx = np.flatnonzero(free)
        H = np.empty((idx.size, idx.size))
        for a, i in enumerate(idx):
            hstep = 1e-5 * max(1.0, abs(phi[i]))
            e_i = np.zeros(len(phi))
            e_i[i] = hstep
            H[:, a] = (grad_phi(phi + e_i)[idx] - grad_phi(phi - e_i)[idx]) / (2.0 * hstep)
        H = 0.5 * (H + H.T)
        z = float(sps.norm.ppf(0.975))
        try:
            cov_phi = np.zeros((len(phi), len(phi)))
            cov_phi[np.ix_(idx, idx)] = 2.0 * np.linalg.inv(H)
            if not np.all(np.isfinite(cov_phi)) or np.any(np.diag(cov_phi)[idx] <= 0):
                raise np.linalg.LinAlgError("Hessian not positive definite")
            J = np.empty((q, len(phi)))
            for j in range(len(phi)):
                e = np.zeros(len(phi))
                e[j] = 1e-6
                J[:, j] = (par.log_sd(phi + e) - par.log_sd(phi - e)) / 2e-6
            se_lsd = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", J, cov_phi, J), 0.0))
            lsd = par.log_sd(phi)
            with np.errstate(over="ignore"):  # a barely identified SD: its Wald interval reaches 0 and inf
                sd_ci = {
                    t: (
                        (0.0, math.nan)
                        if bnd[i]
                        else (float(np.exp(lsd[i] - z * se_lsd[i])), float(np.exp(lsd[i] + z * se_lsd[i])))
                    )
                    for i, t in enumerate(f.random)
                }
            se_ls = math.sqrt(cov_phi[par.n_theta, par.n_theta])
            sigma_ci = (sigma * math.exp(-z * se_ls), sigma * math.exp(z * se_ls))
            if delta is not None:
                se_d = math.sqrt(cov_phi[-1, -1])
                delta_ci = (delta - z * se_d, delta + z * se_d)
        except np.linalg.LinAlgError:
            warnings_.append(
                "approximate Hessian of the variance parameters is not positive definite; intervals are NaN"
            )
    b = _blups(ev, blk)
    resid_m = resid_c = fitted = None
    std_betas: dict[str, float] = {}
    if rows is not None:
        resid_m = rows.y - rows.X @ ev.beta
        fitted = _conditional_fitted(rows.X, rows.Z, rows.codes, ev.beta, b)
        resid_c = rows.y - fitted
    std_betas = _standardized_betas(st0, f, ev.beta)
    sd_safe = np.where(sd > 0, sd, 1.0)
    cor = cov_re / np.outer(sd_safe, sd_safe)
    return LmmFit(
        formula=f,
        method=method,
        variance=var,
        response=f.response,
        fixed_terms=f.fixed,
        random_terms=f.random,
        group=f.group,
        fixed_effects=dict(zip(f.fixed, ev.beta.tolist())),
        fixed_effects_se=dict(zip(f.fixed, np.sqrt(np.diag(cov_beta)).tolist())),
        cov_fixed=cov_beta,
        random_cov=cov_re,
        random_cor=cor,
        random_sd=dict(zip(f.random, sd.tolist())),
        random_sd_ci=sd_ci,
        sigma=sigma,
        sigma_ci=sigma_ci,
        delta=delta,
        delta_ci=delta_ci,
        loglik=loglik,
        aic=-2 * loglik + 2 * df,
        bic=-2 * loglik + df * math.log(nobs_bic),
        df=df,
        n_obs=blk.n_obs,
        n_groups=len(labels),
        groups=tuple(labels),
        blups={g: b[i].copy() for i, g in enumerate(labels)},
        residuals_marginal=resid_m,
        residuals_conditional=resid_c,
        fitted=fitted,
        standardized_betas=std_betas,
        theta=res.theta.copy(),
        converged=bool(res.converged),
        message=res.message,
        nit=int(nit),
        warnings=tuple(warnings_),
        seconds=seconds,
        history=history,
    )


def _standardized_betas(st: StackedStats, f: Formula, beta: np.ndarray) -> dict[str, float]:
    """β_j · sd(x_j) / sd(y) for the non-intercept fixed effects (Tables 4/6), from unweighted statistics."""
    cp = st.crossprod.sum(axis=0)
    n = float(st.n.sum())
    i0 = st.columns.index("(Intercept)")
    mean = cp[i0] / n
    var = np.diag(cp) / n - mean**2
    yi = len(st.columns) - 1
    sdy = math.sqrt(max(var[yi], 0.0))
    out = {}
    for j, t in enumerate(f.fixed):
        if t == "(Intercept)":
            continue
        k = st.columns.index(t)
        out[t] = float(beta[j] * math.sqrt(max(var[k], 0.0)) / sdy) if sdy > 0 else math.nan
    return out
