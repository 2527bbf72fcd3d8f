"""A vehicle's calibration (``GET /api/v1/vehicles/{id}``'s ``calibration``, app/services/vehicle_calibration.py's
``summary``) as the vehicles page shows it: the status in words, the fuel formula against the thesis's model 42,
the held-out replay per trip against the ±5 % target, and each longitudinal parameter with its source. Nothing
here is computed that the summary lacks: values are formatted, not derived.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from app.engine.calibration.core import CALIBRATED_MINUTES

REPLAY_TARGET_PCT = 5.0
"""Issue 10's replay target: the calibrated car's predicted fuel within ±5 % of a held-out trip's."""

#: the longitudinal parameters the card lists, in this order, with their names in words
PARAMETER_WORDS = (
    ("idle_rpm", "idle speed"),
    ("idle_fuel_mlps", "idle fuel rate"),
    ("overall_ratios", "overall ratios seen"),
    ("mass_kg", "mass"),
    ("cd_a_m2", "drag area C_dA"),
    ("cr", "rolling resistance C_r"),
    ("fuel_mass_kg", "the fuel model's mass"),
)


@dataclass(frozen=True)
class Parameter:
    words: str
    value: str
    source: str
    note: str


@dataclass(frozen=True)
class CalibrationView:
    version: int
    job_id: int | None
    created_at: Any
    status: str
    provisional: bool
    n_minutes: float
    minutes_needed: float
    n_trips: int
    fuel_type: str | None
    base_profile: str | None
    signals: list[str]
    fuel_model: str | None
    formula: str | None
    aic_vs_fleet_m42: float | None
    replay: list[tuple[int | None, float, bool]]
    replay_method: str | None
    minute_median_abs_pct: float | None
    parameters: list[Parameter]
    warnings: list[str]


def _finite(x: Any) -> float | None:
    return float(x) if isinstance(x, int | float) and math.isfinite(x) else None


def _value(key: str, p: dict) -> str:
    value, unit = p.get("value"), p.get("unit") or ""
    if value is None:
        return "not identified"
    if isinstance(value, list):
        return f"{len(value)} gear{'' if len(value) == 1 else 's'}: " + ", ".join(f"{v:.3g}" for v in value)
    if isinstance(value, int | float):
        digits = 3 if key == "cr" else 2 if abs(value) < 10 else 0
        text = f"{value:,.{digits}f}"
        return text if unit in ("", "-") else f"{text} {unit}"
    return str(value)


def calibration_view(summary: dict | None) -> CalibrationView | None:
    """The card's view of a calibration summary; None without one."""
    if summary is None:
        return None
    replay_doc = summary.get("replay_error") or {}
    per_trip = replay_doc.get("per_trip_pct")
    if per_trip:
        pairs = [(r.get("trip_id"), _finite(r.get("trip_pct"))) for r in per_trip]
    else:
        pairs = [(None, _finite(replay_doc.get("trip_pct")))]
    replay = [(tid, e, abs(e) <= REPLAY_TARGET_PCT) for tid, e in pairs if e is not None]
    dynamics = summary.get("dynamics") or {}
    parameters = [
        Parameter(
            words,
            _value(key, dynamics[key]),
            str(dynamics[key].get("source", "")),
            dynamics[key].get("note") or "",
        )
        for key, words in PARAMETER_WORDS
        if isinstance(dynamics.get(key), dict)
    ]
    fuel = summary.get("fuel_model") or {}
    return CalibrationView(
        version=summary["version"],
        job_id=summary.get("job_id"),
        created_at=summary.get("created_at"),
        status=summary["status"],
        provisional=summary["status"] != "calibrated",
        n_minutes=float(summary.get("n_minutes") or 0.0),
        minutes_needed=CALIBRATED_MINUTES,
        n_trips=int(summary.get("n_trips") or 0),
        fuel_type=summary.get("fuel_type"),
        base_profile=summary.get("base_profile"),
        signals=list(summary.get("signals") or ()),
        fuel_model=fuel.get("name"),
        formula=fuel.get("formula"),
        aic_vs_fleet_m42=_finite(fuel.get("aic_vs_fleet_m42")),
        replay=replay,
        replay_method=replay_doc.get("method"),
        minute_median_abs_pct=_finite(replay_doc.get("minute_median_abs_pct")),
        parameters=parameters,
        warnings=list(summary.get("warnings") or ()),
    )
