"""A trip's data-quality report (``trips.quality``, app/engine/quality.py) and a vehicle's grade summary, as the
trip and vehicles pages show them: the grade with its meaning in words, the reasons, and per-signal figures
with units. Nothing here is computed that the API's ``GET /api/v1/trips/{id}`` (``quality``) and ``GET
/api/v1/vehicles/{id}/quality`` lack: shares are counts divided by counts, units are read off the canonical
column names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from app.engine.quality import GRADES

#: what each grade means (app/engine/quality.py's grade table)
GRADE_WORDS = {
    "A": "good: no finding",
    "B": "minor caveats",
    "C": "usable in part",
    "D": "not usable for fuel",
}

#: SI unit of a canonical column, by the end of its name (the ingest layer's naming)
_UNIT_SUFFIXES = (
    ("_mps2", "m/s²"),
    ("_mps", "m/s"),
    ("_lps", "l/s"),
    ("_pct", "%"),
    ("_deg", "°"),
    ("_gps", "g/s"),
    ("_kpa", "kPa"),
    ("_mg_per_cycle", "mg"),
    ("_mg_per_injection", "mg"),
    ("_degc", "°C"),
    ("_c", "°C"),
    ("_m", "m"),
    ("_l", "l"),
    ("_km", "km"),
    ("_v", "V"),
)


def signal_unit(name: str) -> str:
    """The unit of a canonical column (``rpm`` → ``rpm``, ``speed_mps`` → ``m/s``), empty when unknown."""
    if name == "rpm":
        return "rpm"
    for suffix, unit in _UNIT_SUFFIXES:
        if name.endswith(suffix):
            return unit
    return ""


@dataclass(frozen=True)
class SignalRow:
    name: str
    unit: str
    figures: dict[str, Any]


@dataclass(frozen=True)
class QualityView:
    """A trip's stored report for the page."""

    grade: str
    words: str
    reasons: list[str]
    findings: list[dict[str, Any]]
    signals: list[SignalRow]
    checks: dict[str, dict[str, Any]]
    unchecked: list[str]
    unscored: list[dict[str, Any]]
    warnings: list[str]


#: units the page shows a signal's min, max and resolution in instead of its SI one: (suffix, unit, factor)
_SHOWN_IN = (("_lps", "l/h", 3600.0),)
_SCALED_FIGURES = ("min", "max", "resolution")


def _shown(name: str, figures: dict[str, Any]) -> SignalRow:
    """A signal's row with its values in the unit a reader knows (a fuel rate in l/h: in l/s its max reads 0.00)."""
    for suffix, unit, factor in _SHOWN_IN:
        if name.endswith(suffix):
            scaled = {
                k: v * factor if k in _SCALED_FIGURES and isinstance(v, int | float) else v
                for k, v in figures.items()
            }
            return SignalRow(name, unit, scaled)
    return SignalRow(name, signal_unit(name), dict(figures))


def trip_quality(grade: str | None, report: dict[str, Any] | None) -> QualityView | None:
    """The view of ``trips.quality_grade`` and ``trips.quality``; None for an ungraded trip."""
    if grade is None:
        return None
    report = report or {}
    signals = [
        _shown(name, figures)
        for name, figures in sorted((report.get("signals") or {}).items())
        if isinstance(figures, dict)
    ]
    return QualityView(
        grade=grade,
        words=GRADE_WORDS.get(grade, ""),
        reasons=[str(r) for r in report.get("reasons") or ()],
        findings=list(report.get("findings") or ()),
        signals=signals,
        checks={k: dict(v) for k, v in (report.get("checks") or {}).items() if isinstance(v, dict)},
        unchecked=[str(u) for u in report.get("unchecked") or ()],
        unscored=[m for m in report.get("unscored") or () if isinstance(m, dict)],
        warnings=[str(w) for w in report.get("warnings") or ()],
    )


@dataclass(frozen=True)
class GradeShare:
    grade: str
    trips: int
    share: float


def grade_shares(summary: Any) -> list[GradeShare]:
    """Each grade's trips and share of the vehicle's trips [0–1] (``services.quality.VehicleQuality``), the
    ungraded ones last as grade ``"–"``; only grades with trips."""
    total = summary.trips
    if not total:
        return []
    rows = [GradeShare(g, summary.grades.get(g, 0), summary.grades.get(g, 0) / total) for g in GRADES]
    rows.append(GradeShare("–", summary.ungraded, summary.ungraded / total))
    return [r for r in rows if r.trips]
