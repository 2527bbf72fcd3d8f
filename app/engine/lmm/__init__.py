"""Linear mixed fuel models grouped by driver (thesis §3.1–3.3, eqs. 12–33, 40–51; DESIGN.md "lmm.py").

``y_i = X_i β + Z_i b_i + ε_i``, ``b_i ~ N(0, σ²Δ)``, ``ε_i ~ N(0, σ²W_i⁻¹)``; REML or ML; Δ diagonal (``||``) or
full (``|``, log-Cholesky); optional ``varPower`` residual variance of the fitted values (model 46, eq. 47) or of a
covariate. Everything is computed from per-driver sufficient statistics, so a likelihood evaluation costs
O(groups), a fleet refit needs only the stored statistics and one driver's BLUP needs only its own.

Modules: ``formula`` (parser, MODELS), ``stats`` (GroupStats, one-pass statistics), ``params`` (packed θ),
``fit`` (likelihood, gradient, optimiser), ``results`` (LmmFit, BLUP, LRT, metrics, tables), ``validate``.
"""

from app.engine.lmm.fit import evaluate, fit_from_stats, fit_lmm
from app.engine.lmm.formula import MODELS, Formula, ModelSpec, VarPower, parse_formula, parse_variance
from app.engine.lmm.params import LmmParams
from app.engine.lmm.results import (
    LmmFit,
    LrtResult,
    ValidationMetrics,
    blup,
    format_table,
    lrt,
    split_groups,
    validation_metrics,
)
from app.engine.lmm.stats import GroupStats, group_stats
from app.engine.lmm.validate import ValidationReport, validate

__all__ = [
    "MODELS",
    "Formula",
    "GroupStats",
    "LmmFit",
    "LmmParams",
    "LrtResult",
    "ModelSpec",
    "ValidationMetrics",
    "ValidationReport",
    "VarPower",
    "blup",
    "evaluate",
    "fit_from_stats",
    "fit_lmm",
    "fit_model",
    "format_table",
    "group_stats",
    "lrt",
    "parse_formula",
    "parse_variance",
    "split_groups",
    "validate",
    "validation_metrics",
]


def fit_model(data, model: str, *, method: str = "REML", group: str | None = None) -> LmmFit:
    """Fit one of the thesis's named models (``MODELS`` key "40", "41", "42", "43" or "46") to ``data``."""
    if model not in MODELS:
        raise ValueError(f"model must be one of {sorted(MODELS)}, got {model!r}")
    spec = MODELS[model]
    return fit_lmm(data, spec.formula, method=method, variance=spec.variance, group=group)
