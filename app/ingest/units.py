"""Declarative mapping of foreign column names and units onto the canonical trace columns.

The tables are data (``profiles/units.json``, ``profiles/columns.json``): a canonical value is
``value * scale + offset``; a unit that its quantity does not list is refused with 422
``unknown-unit``, never guessed.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from functools import cache
from importlib import resources

from app.ingest.errors import bad_content

#: Core signals the engine needs; ``TraceMeta.missing`` names those a file lacks.
CORE_SIGNALS: tuple[str, ...] = ("speed_mps", "rpm", "gas_pedal_pct", "fuel", "leader")
#: Canonical columns holding on/off states (held, never interpolated, on a time grid).
FLAG_COLUMNS: frozenset[str] = frozenset({"ac_on", "brake_on", "clutch_on"})


@dataclass(frozen=True)
class Conversion:
    """``canonical = raw * scale + offset`` into ``column``."""

    column: str
    scale: float = 1.0
    offset: float = 0.0

    @property
    def identity(self) -> bool:
        return self.scale == 1.0 and self.offset == 0.0


def _load(name: str) -> dict:
    text = resources.files("app.ingest").joinpath("profiles", name).read_text(encoding="utf-8")
    return {k: v for k, v in json.loads(text).items() if not k.startswith("_")}


@cache
def unit_table() -> dict[str, dict[str, tuple[float, float]]]:
    """quantity -> {normalised unit: (scale, offset)}."""
    return {
        q: {u: (float(s), float(o)) for u, (s, o) in spec["units"].items()}
        for q, spec in _load("units.json").items()
    }


@cache
def column_table() -> dict[str, dict]:
    """canonical column -> {"quantity", "bases", "exact"}."""
    return _load("columns.json")


@cache
def _alias_index() -> tuple[dict[str, str], dict[str, str]]:
    bases: dict[str, str] = {}
    exact: dict[str, str] = {}
    for column, spec in column_table().items():
        exact[column] = column
        for name in spec["exact"]:
            exact[name] = column
        for name in spec["bases"]:
            bases[name] = column
    return bases, exact


def normalise_unit(unit: str) -> str:
    return unit.strip().lower().replace(" ", "")


def normalise_name(name: str) -> str:
    return re.sub(r"[\s\-]+", "_", name.strip().lower())


def convert_unit(column: str, unit: str, *, location: str | None = None) -> Conversion:
    """The conversion of ``unit`` into canonical ``column``'s unit, or 422 ``unknown-unit``."""
    quantity = column_table()[column]["quantity"]
    factors = unit_table()[quantity].get(normalise_unit(unit))
    if factors is None:
        raise bad_content(
            "unknown-unit",
            f"unit {unit!r} is not a known unit of {quantity} for {column}; "
            f"known: {', '.join(sorted(u for u in unit_table()[quantity] if u))}",
            location=location,
        )
    return Conversion(column, *factors)


_BRACKET = re.compile(r"^(?P<base>.+?)\s*[\[(](?P<unit>[^\])]*)[\])]\s*$")


def map_column(name: str) -> Conversion | None:
    """Map a foreign column header onto a canonical column.

    Accepts canonical names, ``<base>_<unit>`` (``speed_kmh``, ``fuel_rate_lph``) and
    ``<base> [<unit>]`` / ``<base> (<unit>)``. Returns None for a header that names no known
    quantity; raises 422 ``unknown-unit`` for a known quantity with a missing or unknown unit.
    """
    bases, exact = _alias_index()
    norm = normalise_name(name)
    if norm in exact:
        return Conversion(exact[norm])
    bracket = _BRACKET.match(name.strip())
    if bracket:
        base = normalise_name(bracket["base"])
        if base in bases or base in exact:
            return convert_unit(bases.get(base) or exact[base], bracket["unit"], location=f"column {name!r}")
        return None
    parts = norm.split("_")
    for k in range(len(parts) - 1, 0, -1):
        base, unit = "_".join(parts[:k]), "_".join(parts[k:])
        if base not in bases:
            continue
        quantity = column_table()[bases[base]]["quantity"]
        if "_" in unit and normalise_unit(unit) not in unit_table()[quantity]:
            continue  # "speed_limit_kmh": another quantity whose name starts like ours
        return convert_unit(bases[base], unit, location=f"column {name!r}")
    if norm in bases:
        raise bad_content(
            "unknown-unit",
            f"column {name!r} names {bases[norm]} but carries no unit; add one, e.g. {norm}_<unit>",
            location=f"column {name!r}",
        )
    return None
