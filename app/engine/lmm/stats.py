"""Per-group sufficient statistics of a linear mixed model (DESIGN.md "lmm.py", thesis eqs. 19–27).

For homoscedastic residuals the (RE)ML likelihood depends on the rows of group i only through the cross-products
of ``u_it = [1, x_1, ..., x_m, y]`` (the intercept, every regressor column once, the response last)::

    S_i = Σ_t w_it · u_it u_itᵀ       (ZᵀZ, ZᵀX, XᵀX, Zᵀy, Xᵀy, yᵀy are sub-blocks),   n_i,   Σ_t log w_it

with weights ``w_it = 1`` or ``w_it = λ_it⁻²`` of a variance function. One pass over the rows (numba, in chunks)
builds every group's ``S_i``; ``GroupStats`` is the per-driver record that is stored after each trip and is
additive (``a + b`` for two trips of one driver).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from numba import njit

from app.engine.lmm.formula import INTERCEPT, Formula, parse_formula

CHUNK_ROWS = 1 << 18


@njit(cache=True)
def _accumulate(
    u: np.ndarray,
    codes: np.ndarray,
    w: np.ndarray,
    weighted: bool,
    out: np.ndarray,
    n: np.ndarray,
    slw: np.ndarray,
) -> None:
    """out[g] += w·u uᵀ (upper triangle, mirrored later), n[g] += 1, slw[g] += log w, for each row."""
    k = u.shape[1]
    for r in range(u.shape[0]):
        g = codes[r]
        wr = w[r] if weighted else 1.0
        for a in range(k):
            ua = u[r, a] * wr
            for b in range(a, k):
                out[g, a, b] += ua * u[r, b]
        n[g] += 1
        if weighted:
            slw[g] += np.log(wr)


@dataclass(frozen=True)
class StackedStats:
    """Statistics of G groups stacked: ``crossprod`` (G, k, k) over ``columns`` (intercept first, response last),
    ``n`` (G,) rows per group, ``sum_log_w`` (G,), ``groups`` labels."""

    columns: tuple[str, ...]
    crossprod: np.ndarray
    n: np.ndarray
    sum_log_w: np.ndarray
    groups: tuple[str, ...]

    def index(self, names: Sequence[str]) -> np.ndarray:
        """Positions of ``names`` (``"(Intercept)"`` = the constant column) in ``columns``."""
        pos = {c: i for i, c in enumerate(self.columns)}
        missing = [c for c in names if c not in pos]
        if missing:
            raise ValueError(f"statistics lack columns {missing}; they hold {self.columns}")
        return np.array([pos[c] for c in names], dtype=np.intp)


@dataclass(frozen=True)
class GroupStats:
    """Sufficient statistics of one group (driver); additive over trips.

    columns: names of u (``"(Intercept)"`` first, response last); crossprod: Σ w u uᵀ (k, k); n: rows [-];
    sum_log_w: Σ log w [-] (0 for unit weights).
    """

    columns: tuple[str, ...]
    crossprod: np.ndarray
    n: int
    sum_log_w: float = 0.0

    def __post_init__(self) -> None:
        cp = np.asarray(self.crossprod, dtype=np.float64)
        k = len(self.columns)
        if cp.shape != (k, k):
            raise ValueError(f"crossprod must be ({k}, {k}) for columns {self.columns}, got shape {cp.shape}")
        if self.n < 0:
            raise ValueError(f"n must be >= 0, got {self.n}")
        cp = cp.copy()
        cp.setflags(write=False)
        object.__setattr__(self, "crossprod", cp)
        object.__setattr__(self, "columns", tuple(self.columns))

    def __add__(self, other: GroupStats) -> GroupStats:
        if not isinstance(other, GroupStats):
            return NotImplemented
        if other.columns != self.columns:
            raise ValueError(f"cannot add statistics over {self.columns} and {other.columns}")
        return GroupStats(
            self.columns, self.crossprod + other.crossprod, self.n + other.n, self.sum_log_w + other.sum_log_w
        )

    def to_dict(self) -> dict:
        """JSON-ready dict (lists of floats)."""
        return {
            "columns": list(self.columns),
            "crossprod": self.crossprod.tolist(),
            "n": int(self.n),
            "sum_log_w": float(self.sum_log_w),
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> GroupStats:
        """Inverse of :meth:`to_dict`."""
        for key in ("columns", "crossprod", "n"):
            if key not in d:
                raise ValueError(f"GroupStats dict lacks {key!r}: keys {sorted(d)}")
        return cls(
            tuple(d["columns"]),
            np.asarray(d["crossprod"], dtype=np.float64),
            int(d["n"]),
            float(d.get("sum_log_w", 0.0)),
        )


def stat_columns(formula: Formula) -> tuple[str, ...]:
    """Columns of u for a formula: intercept, regressors (each once), response."""
    return (INTERCEPT, *formula.columns)


def _column(data: pd.DataFrame, name: str) -> np.ndarray:
    if name not in data.columns:
        raise ValueError(f"data has no column {name!r}; columns are {list(data.columns)}")
    col = data[name]
    try:
        arr = col.to_numpy(dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"column {name!r} must be numeric, got dtype {col.dtype}") from err
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"column {name!r} has {int(np.sum(~np.isfinite(arr)))} non-finite values")
    return arr


def design(data: pd.DataFrame, names: Sequence[str]) -> np.ndarray:
    """Design matrix (n, len(names)) for term names (``"(Intercept)"`` → ones)."""
    out = np.empty((len(data), len(names)))
    for j, name in enumerate(names):
        out[:, j] = 1.0 if name == INTERCEPT else _column(data, name)
    return out


def group_codes(data: pd.DataFrame, group: str) -> tuple[np.ndarray, tuple[str, ...]]:
    """Integer codes 0..G-1 (sorted labels) and labels of the grouping column."""
    if group not in data.columns:
        raise ValueError(f"data has no group column {group!r}; columns are {list(data.columns)}")
    col = data[group]
    if col.isna().any():
        raise ValueError(f"group column {group!r} has {int(col.isna().sum())} missing labels")
    codes, labels = pd.factorize(col, sort=True)
    return codes.astype(np.int64), tuple(str(x) for x in labels)


@njit(cache=True)
def _accumulate_pair(
    u: np.ndarray,
    codes: np.ndarray,
    delta: float,
    lv: np.ndarray,
    out: np.ndarray,
    outd: np.ndarray,
    n: np.ndarray,
    slw: np.ndarray,
) -> None:
    """out[g] += w·u uᵀ and outd[g] += w'·u uᵀ, w = exp(−2δ·lv), w' = ∂w/∂δ = −2·lv·w (upper triangles).

    Sums run in a local buffer flushed when the group changes (rows of a driver are usually contiguous).
    """
    k = u.shape[1]
    m = k * (k + 1) // 2
    acc = np.zeros(m)
    accd = np.zeros(m)
    cur = -1
    cnt = 0
    sl = 0.0
    for r in range(u.shape[0] + 1):
        g = codes[r] if r < u.shape[0] else -2
        if g != cur:
            if cur >= 0:
                j = 0
                for a in range(k):
                    for b in range(a, k):
                        out[cur, a, b] += acc[j]
                        outd[cur, a, b] += accd[j]
                        acc[j] = 0.0
                        accd[j] = 0.0
                        j += 1
                n[cur] += cnt
                slw[cur] += sl
            if g == -2:
                break
            cur, cnt, sl = g, 0, 0.0
        lr = lv[r]
        wr = np.exp(-2.0 * delta * lr)
        wd = -2.0 * lr * wr
        j = 0
        for a in range(k):
            ua = u[r, a]
            wa = wr * ua
            wda = wd * ua
            for b in range(a, k):
                acc[j] += wa * u[r, b]
                accd[j] += wda * u[r, b]
                j += 1
        cnt += 1
        sl += -2.0 * delta * lr


def stack_rows_pair(
    u: np.ndarray, codes: np.ndarray, n_groups: int, delta: float, log_v: np.ndarray
) -> tuple:
    """(Σ w u uᵀ, Σ ∂w/∂δ u uᵀ, n, Σ log w) per group for varPower weights w = exp(−2δ·log_v), one pass."""
    k = u.shape[1]
    out = np.zeros((n_groups, k, k))
    outd = np.zeros((n_groups, k, k))
    n = np.zeros(n_groups, dtype=np.int64)
    slw = np.zeros(n_groups)
    for start in range(0, len(u), CHUNK_ROWS):
        sl = slice(start, start + CHUNK_ROWS)
        _accumulate_pair(u[sl], codes[sl], delta, log_v[sl], out, outd, n, slw)
    iu = np.triu_indices(k, 1)
    out[:, iu[1], iu[0]] = out[:, iu[0], iu[1]]
    outd[:, iu[1], iu[0]] = outd[:, iu[0], iu[1]]
    return out, outd, n, slw


def stack_rows(u: np.ndarray, codes: np.ndarray, n_groups: int, weights: np.ndarray | None = None) -> tuple:
    """(crossprod (G,k,k), n (G,), sum_log_w (G,)) of rows ``u`` (n, k) with group ``codes``, in chunks."""
    k = u.shape[1]
    out = np.zeros((n_groups, k, k))
    n = np.zeros(n_groups, dtype=np.int64)
    slw = np.zeros(n_groups)
    weighted = weights is not None
    w = np.ascontiguousarray(weights, dtype=np.float64) if weighted else np.ones(1)
    for start in range(0, len(u), CHUNK_ROWS):
        sl = slice(start, start + CHUNK_ROWS)
        _accumulate(u[sl], codes[sl], w[sl] if weighted else w, weighted, out, n, slw)
    iu = np.triu_indices(k, 1)
    out[:, iu[1], iu[0]] = out[:, iu[0], iu[1]]
    return out, n, slw


def rows_matrix(data: pd.DataFrame, columns: Sequence[str]) -> np.ndarray:
    """The rows u_it (n, k) for stat ``columns``."""
    return design(data, columns)


def stacked_stats(data: pd.DataFrame, formula: Formula, weights: np.ndarray | None = None) -> StackedStats:
    """All groups' statistics in one pass over ``data``."""
    codes, labels = group_codes(data, formula.group)
    cols = stat_columns(formula)
    cp, n, slw = stack_rows(rows_matrix(data, cols), codes, len(labels), weights)
    return StackedStats(cols, cp, n, slw, labels)


def group_stats(
    data: pd.DataFrame, formula: Formula | str, weights: np.ndarray | None = None
) -> dict[str, GroupStats]:
    """Per-group :class:`GroupStats` of ``data`` for ``formula`` (keyed by group label)."""
    f = parse_formula(formula) if isinstance(formula, str) else formula
    st = stacked_stats(data, f, weights)
    return {
        g: GroupStats(st.columns, st.crossprod[i], int(st.n[i]), float(st.sum_log_w[i]))
        for i, g in enumerate(st.groups)
    }


def stack_group_stats(stats: Mapping[str, GroupStats] | Sequence[GroupStats]) -> StackedStats:
    """Stack stored per-group statistics (a dict keyed by label, or a sequence labelled 0..G-1)."""
    if isinstance(stats, Mapping):
        labels, items = tuple(str(k) for k in stats), list(stats.values())
    else:
        items = list(stats)
        labels = tuple(str(i) for i in range(len(items)))
    if not items:
        raise ValueError("stats must hold at least one group")
    cols = items[0].columns
    for lab, s in zip(labels, items):
        if not isinstance(s, GroupStats):
            raise ValueError(f"stats[{lab!r}] must be a GroupStats, got {type(s).__name__}")
        if s.columns != cols:
            raise ValueError(f"stats[{lab!r}] has columns {s.columns}, expected {cols}")
    cp = np.stack([s.crossprod for s in items])
    n = np.array([s.n for s in items], dtype=np.int64)
    slw = np.array([s.sum_log_w for s in items])
    return StackedStats(cols, cp, n, slw, labels)
