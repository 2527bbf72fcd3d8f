"""Calibration / control validation of a mixed fuel model (thesis §3.3, eqs. 48–51, Tables 12–13).

Drivers are split at random (seeded) into a calibration group, on which the model is fitted, and a control group
it has never seen. Calibration rows are predicted with their drivers' BLUPs (X β̂ + Z b̂_i); control drivers have no
BLUP, so they get the population prediction X β̂ — the situation of a new driver in the fleet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from app.engine.lmm.fit import fit_lmm
from app.engine.lmm.formula import Formula, VarPower, parse_formula
from app.engine.lmm.results import LmmFit, ValidationMetrics, split_groups, validation_metrics


@dataclass(frozen=True)
class ValidationReport:
    """Fit on the calibration drivers and the metrics of both groups."""

    fit: LmmFit
    calibration_groups: tuple[str, ...]
    control_groups: tuple[str, ...]
    calibration: ValidationMetrics
    control: ValidationMetrics


def validate(
    data: pd.DataFrame,
    formula: Formula | str,
    *,
    rng: np.random.Generator,
    method: str = "REML",
    variance: VarPower | str | None = None,
    calibration_fraction: float = 0.5,
    rate_column: str | None = None,
) -> ValidationReport:
    """Fit on a seeded calibration share of the drivers and score both groups.

    Parameters
    ----------
    data : fuel-model dataset (formula columns and the group column)
    formula : model formula
    rng : random generator for the split
    method, variance : as in :func:`fit_lmm`
    calibration_fraction : share of drivers in the calibration group [-]
    rate_column : optional column that converts the response to the aggregated quantity per row (ERR_aggr);
        default aggregates the response itself
    """
    f = formula if isinstance(formula, Formula) else parse_formula(formula)
    if f.group not in data.columns:
        raise ValueError(f"data has no group column {f.group!r}")
    labels = data[f.group].astype(str)
    cal, ctl = split_groups(labels.unique(), calibration_fraction=calibration_fraction, rng=rng)
    in_cal = labels.isin(cal).to_numpy()
    d_cal, d_ctl = data.loc[in_cal], data.loc[~in_cal]
    fit = fit_lmm(d_cal, f, method=method, variance=variance)

    def rate(d: pd.DataFrame) -> np.ndarray | None:
        return None if rate_column is None else d[rate_column].to_numpy(dtype=np.float64)

    m_cal = validation_metrics(
        d_cal[f.response].to_numpy(np.float64),
        fit.predict_groups(d_cal),
        d_cal[f.group].astype(str).to_numpy(),
        rate(d_cal),
    )
    m_ctl = validation_metrics(
        d_ctl[f.response].to_numpy(np.float64),
        fit.predict(d_ctl),
        d_ctl[f.group].astype(str).to_numpy(),
        rate(d_ctl),
    )
    return ValidationReport(fit, cal, ctl, m_cal, m_ctl)
