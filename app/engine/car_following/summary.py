"""Spread of a driver's ACC parameter (T or s0) across calibration windows: median with a distribution-free
confidence interval, and the quartiles.

Windows of one driver are treated as n exchangeable draws of the parameter; nothing is assumed of its
distribution (a time gap across minutes is skewed and heavy-tailed). With x₍₁₎ ≤ … ≤ x₍ₙ₎ the sorted values
and B ~ Binomial(n, ½) the number of values below the median m::

    P(x₍ⱼ₎ ≤ m ≤ x₍ₙ₊₁₋ⱼ₎) = 1 − 2·P(B ≤ j − 1)

so the interval is [x₍ⱼ₎, x₍ₙ₊₁₋ⱼ₎] with the largest j such that ``2·P(B ≤ j − 1) ≤ 1 − level`` (its actual
coverage, ``coverage``, is at least ``level``; Conover, *Practical nonparametric statistics*, 3rd ed., §3.2).
With fewer than 6 values no such j exists at 95 % (2·½⁵ = 6.25 % > 5 %) and the interval is None. The quartiles
are numpy's linear interpolation (``np.quantile``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import binom


@dataclass(frozen=True)
class ParameterSpread:
    """Median, its distribution-free confidence interval and the quartiles of one parameter over windows.

    n : number of finite values [-]; median, q25, q75 : [unit of the parameter], None when n = 0;
    ci_low, ci_high : the order-statistics interval of the median [unit], None when n is too small for
    ``level``; coverage : its exact coverage probability (≥ level) [-], None with the interval; level : the
    nominal confidence level [-].
    """

    n: int
    median: float | None
    q25: float | None
    q75: float | None
    ci_low: float | None
    ci_high: float | None
    coverage: float | None
    level: float


def parameter_spread(values, level: float = 0.95) -> ParameterSpread:
    """:class:`ParameterSpread` of the finite ``values`` (module docstring).

    Parameters
    ----------
    values : the parameter per window [its unit]; NaN are left out.
    level : nominal confidence level of the median's interval, in (0, 1) [-].
    """
    if not (math.isfinite(level) and 0.0 < level < 1.0):
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    x = np.asarray(values, dtype=float).ravel()
    x = np.sort(x[np.isfinite(x)])
    n = int(x.size)
    if n == 0:
        return ParameterSpread(0, None, None, None, None, None, None, float(level))
    q25, median, q75 = (float(q) for q in np.quantile(x, [0.25, 0.5, 0.75]))
    # 2·P(B ≤ j − 1) for j = 1 … ⌊n/2⌋; the largest j whose tail fits within 1 − level
    j = np.arange(1, n // 2 + 1)
    tails = 2.0 * binom.cdf(j - 1, n, 0.5)
    ok = j[tails <= 1.0 - level]
    if ok.size == 0:
        return ParameterSpread(n, median, q25, q75, None, None, None, float(level))
    jj = int(ok[-1])
    coverage = 1.0 - 2.0 * float(binom.cdf(jj - 1, n, 0.5))
    return ParameterSpread(n, median, q25, q75, float(x[jj - 1]), float(x[n - jj]), coverage, float(level))
