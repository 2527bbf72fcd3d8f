"""The dashboard's number, time and leaf formatting, registered as Jinja filters on every template.

``{{ m.observed_l|num(4) }}``, ``{{ t.green_share|pct }}``, ``{{ trip.started_at|when }}``,
``{{ m.t_start_s|clock }}``, ``{{ trip.totals|period_leaf }}``: filters, not functions in the context, because
Jinja calls a filter directly and a context function through ``Context.call``, which was 14 % of a one-hour
trip page's CPU (py-spy), most of it these ≈ 1,500 calls. Each returns text with an en dash for a missing value;
Python code may call them as functions too.
"""

from __future__ import annotations

import math
from datetime import UTC, date, datetime
from typing import Any

from app.engine.eco_driver import leaf_for

FUEL_SOURCE_WORDS = {
    "obd_rate": "the car's fuel-rate signal (OBD PID 0x5E)",
    "injection": "fuel metered per injection",
    "maf": "the mass air flow of a petrol engine",
    "speed_density": "an estimate from manifold pressure, RPM and displacement (speed density)",
    "none": "no fuel signal",
}
GRADE_SOURCE_WORDS = {
    "logged": "logged with the trip",
    "altitude": "derived from the GNSS altitude (its slope over ±200 m)",
    "none": "none logged: driven as flat",
}


def num(value: Any, digits: int = 2, unit: str = "") -> str:
    """``value`` with ``digits`` decimals (and `` unit``), or an en dash for None/NaN."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    text = f"{float(value):,.{digits}f}"
    return f"{text} {unit}" if unit else text


def pct(share: float | None, digits: int = 0) -> str:
    """A share [0–1] as a percentage, or an en dash."""
    return "–" if share is None else f"{100.0 * share:.{digits}f} %"


def when(value: datetime | date | None, with_time: bool = True) -> str:
    """A UTC date-time as ``2026-12-03 07:14`` (a date as ``2026-12-03``), or an en dash."""
    if value is None:
        return "–"
    if isinstance(value, datetime):
        value = value.astimezone(UTC) if value.tzinfo else value
        return value.strftime("%Y-%m-%d %H:%M") if with_time else value.strftime("%Y-%m-%d")
    return value.isoformat()


def clock(seconds: float | None) -> str:
    """Trip time as ``mm:ss`` (``h:mm:ss`` past an hour)."""
    if seconds is None or not math.isfinite(seconds):
        return "–"
    whole = round(seconds)
    hours, rest = divmod(whole, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes:02d}:{secs:02d}"


def period_leaf(totals: Any) -> str:
    """The leaf of a trip, a day or any period (a reports ``Totals``): that of its fuel ratio Σ observed / Σ eco
    litres, read with the minutes' thresholds (``app.engine.eco_driver.leaf_for``); unscored without a scored
    minute."""
    return "unscored" if totals.ratio is None else leaf_for(totals.ratio)


FILTERS = {"num": num, "pct": pct, "when": when, "clock": clock, "period_leaf": period_leaf}
"""The Jinja filters :func:`app.frontend.shell.templates` registers."""
