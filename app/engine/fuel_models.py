"""Fuel-consumption models: the thesis's default mixed model and the classic baselines (thesis ch. II, §3.3).

Every model follows the ``FuelModel`` protocol of the engine contracts: ``response`` (the predicted
column), ``random_terms`` (``()`` for the baselines) and ``predict(data, random_effects=None)``; the
baselines also have ``fit(data) -> fitted copy`` (a new frozen object, never mutated in place).
Column names are the fuel-dataset names of :mod:`app.engine.signals`: ``FM`` [mg/injection], ``v2``
[(m/s)²/100], ``acc`` [m/s²], ``GasPedal`` [%], ``RPM`` [1/min], ``speed_kmh``, ``fc_lps`` [l/s].

Thesis default (model 42, Tables 5 and 8), :func:`thesis_default_model`::

    FM [mg/inj] = 6.80 + 0.77·v2 + 12.95·acc + 0.23·GasPedal + b0 + b1·acc + b2·GasPedal
    v2 = speed_mps²/100,   D = diag(1.46, 88.50, 0.004),   σ = 3.505 mg

The classic baselines (VT-Micro, CMEM, VT-CPFM-1, Lee et al.) are added to this module next.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import pandas as pd

__all__ = ["FuelModel", "LinearFuelModel", "thesis_default_model"]

G_MPS2 = 9.81


class FuelModel(Protocol):
    """What every fuel model offers (engine contracts)."""

    response: str
    random_terms: tuple[str, ...]

    def predict(self, data: pd.DataFrame, random_effects: np.ndarray | None = None) -> np.ndarray: ...


def _term_column(data: pd.DataFrame, term: str) -> np.ndarray:
    if term == "(Intercept)":
        return np.ones(len(data))
    if term not in data.columns:
        raise ValueError(f"data lacks column {term!r} needed by the model; has {list(data.columns)}")
    return pd.to_numeric(data[term], errors="coerce").to_numpy(dtype=float, na_value=np.nan)


def _matrix(data: pd.DataFrame, terms: tuple[str, ...]) -> np.ndarray:
    if not isinstance(data, pd.DataFrame):
        raise ValueError(f"data must be a pandas DataFrame, got {type(data).__name__}")
    return np.column_stack([_term_column(data, t) for t in terms]) if terms else np.zeros((len(data), 0))


@dataclass(frozen=True)
class LinearFuelModel:
    """A fitted linear (mixed) fuel model ``y = X β + Z b`` with named terms.

    Attributes
    ----------
    response : str
        Predicted column (``"FM"`` [mg/injection]).
    fixed_terms : tuple of str
        Fixed-effect columns, ``"(Intercept)"`` for the constant.
    beta : tuple of float
        Fixed effects, ordered as ``fixed_terms``.
    random_terms : tuple of str
        Random-effect columns.
    random_cov : tuple of tuple of float
        Covariance D of the random effects (absolute, in squared response units per squared regressor).
    sigma : float
        Residual SD [response units].
    label : str
        Human-readable name.
    """

    response: str
    fixed_terms: tuple[str, ...]
    beta: tuple[float, ...]
    random_terms: tuple[str, ...] = ()
    random_cov: tuple[tuple[float, ...], ...] = ()
    sigma: float = float("nan")
    label: str = ""

    def __post_init__(self) -> None:
        if len(self.beta) != len(self.fixed_terms):
            raise ValueError(f"beta has {len(self.beta)} values for {len(self.fixed_terms)} fixed_terms")
        q = len(self.random_terms)
        if self.random_cov and (len(self.random_cov) != q or any(len(r) != q for r in self.random_cov)):
            raise ValueError(f"random_cov must be {q}x{q} like random_terms")

    @property
    def fixed_effects(self) -> dict[str, float]:
        """Fixed effects by term name."""
        return dict(zip(self.fixed_terms, self.beta))

    def predict(self, data: pd.DataFrame, random_effects: np.ndarray | None = None) -> np.ndarray:
        """``X β`` (+ ``Z b`` when ``random_effects`` b, ordered as ``random_terms``, is given) [response units]."""
        y = _matrix(data, self.fixed_terms) @ np.asarray(self.beta, dtype=float)
        if random_effects is not None:
            b = np.asarray(random_effects, dtype=float)
            if b.shape != (len(self.random_terms),):
                raise ValueError(f"random_effects must have shape ({len(self.random_terms)},) "
                                 f"ordered as {self.random_terms}, got {b.shape}")
            y = y + _matrix(data, self.random_terms) @ b
        return y


def thesis_default_model() -> LinearFuelModel:
    """Model (42) of the thesis with Table 5's fixed effects and Table 8's diagonal D.

    Units: FM [mg/injection]; ``v2`` = speed_mps²/100 [(m/s)²/100]; ``acc`` [m/s²]; ``GasPedal`` [%].
    Random terms ``("(Intercept)", "acc", "GasPedal")`` with D = diag(1.46, 88.50, 0.004); σ = 3.505 mg.
    """
    return LinearFuelModel(
        response="FM",
        fixed_terms=("(Intercept)", "v2", "acc", "GasPedal"),
        beta=(6.80, 0.77, 12.95, 0.23),
        random_terms=("(Intercept)", "acc", "GasPedal"),
        random_cov=((1.46, 0.0, 0.0), (0.0, 88.50, 0.0), (0.0, 0.0, 0.004)),
        sigma=3.505,
        label="thesis model (42), Tables 5 and 8",
    )
