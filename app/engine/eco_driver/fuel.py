"""Fuel of a driving trace by the fleet's fuel model (thesis §3.1–3.2, eq. 34).

The ``FuelModel`` protocol (what the eco-driver needs from a fuel model), ``intercept_only`` (the driver's
random intercept alone: the offset of this car and driver) and ``predict_fuel_rate_lps`` (FM
[mg/injection] from the design frame, clipped at 0 for the over-run cut-off, then eq. 34 to l/s).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import pandas as pd

from app.engine import signals

__all__ = ["FuelModel", "intercept_only", "predict_fuel_rate_lps"]


class FuelModel(Protocol):
    """What the eco-driver needs from a fuel model (contracts.md)."""

    response: str
    random_terms: tuple[str, ...]

    def predict(self, data: pd.DataFrame, random_effects: np.ndarray | None = None) -> np.ndarray: ...


def intercept_only(fuel_model: FuelModel, random_effects) -> np.ndarray | None:
    """The random-effects vector with only the ``(Intercept)`` term kept (None when the model has none)."""
    terms = tuple(getattr(fuel_model, "random_terms", ()))
    if not terms:
        return None
    b = np.zeros(len(terms))
    if random_effects is None:
        return b
    full = np.asarray(random_effects, dtype=float)
    if full.shape != (len(terms),):
        raise ValueError(
            f"random_effects must have shape ({len(terms)},) like random_terms, got {full.shape}"
        )
    if "(Intercept)" in terms:
        i = terms.index("(Intercept)")
        b[i] = full[i]
    return b


def predict_fuel_rate_lps(
    fuel_model: FuelModel,
    speed_mps,
    acc_mps2,
    gas_pedal_pct,
    rpm_rpm,
    random_effects,
    *,
    cylinders: int,
    fuel_density_g_per_l: float,
    grade_rad=None,
) -> np.ndarray:
    """Fuel rate [l/s] the model predicts for a driving trace (FM clipped at 0, then eq. 34; a model with
    ``response = "fc_lps"`` predicts the rate itself, clipped at 0).

    Parameters
    ----------
    fuel_model : FuelModel
        Predicts ``FM`` [mg/injection] from the design frame.
    speed_mps, acc_mps2, gas_pedal_pct, rpm_rpm : array_like
        Speed [m/s], acceleration [m/s²], pedal/throttle [%], engine speed [1/min].
    random_effects : numpy.ndarray or None
        b ordered as ``fuel_model.random_terms``.
    cylinders : int
        Number of cylinders [-].
    fuel_density_g_per_l : float
        Fuel density [g/l].
    grade_rad : array_like, optional
        Road grade [rad] the trace was driven on (a power-based model's grade force; 0 when omitted).
    """
    response = getattr(fuel_model, "response", "FM")
    if response not in ("FM", "fc_lps"):
        raise ValueError(
            f"fuel_model.response must be 'FM' [mg/injection] or 'fc_lps' [l/s], got {response!r}"
        )
    frame = signals.design_frame(speed_mps, acc_mps2, gas_pedal_pct, rpm_rpm, grade_rad=grade_rad)
    if response == "fc_lps":  # a model of the fuel rate itself (a vehicle calibration): clipped at 0
        return np.maximum(np.asarray(fuel_model.predict(frame, random_effects), dtype=float), 0.0)
    fm = np.asarray(fuel_model.predict(frame, random_effects), dtype=float)
    fm = np.maximum(fm, 0.0)
    return np.asarray(
        signals.fuel_rate_lps_from_fm(fm, np.asarray(rpm_rpm, dtype=float), cylinders, fuel_density_g_per_l),
        dtype=float,
    )
