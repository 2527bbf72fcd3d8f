"""Units and headers as real tools write them, decided in one place: this module and ``profiles/units.json``.

Grammar of a unit (:func:`parse_unit`), applied once per header or per distinct unit cell, never per row:

1. NFKC normalisation (``℃`` -> ``°C``, ``℉`` -> ``°F``, ``µ`` -> ``μ``, ``²`` -> ``2``, ``⁻¹`` -> U+2212 minus
   and ``1``, ``㎞`` -> ``km``), then case folding (``KPa``, ``RPM``, ``Rpm``, ``KM/H``: the only SI clash this
   folds is milli/mega — ``mV``/``MV``, ``mbar``/``Mbar`` — and no vehicle log writes mega units);
2. the minus signs U+2212/U+2013 become ``-``, ``**`` becomes ``^``, ``·`` ``⋅`` ``•`` ``×`` ``*`` a product
   dot; ``deg C``, ``degC``, ``° C``, ``deg_f`` one temperature symbol;
3. a product of factors separated by ``.`` or a space — a number (``100``) or a symbol with an optional
   exponent (``s2``, ``s^2``, ``s-2``, ``h^-1``) — optionally ``/`` another product, whose exponents are
   negated (``l/100km`` = 0.01 l·km⁻¹). One ``/`` at most; with no ``/``, a single ``_`` is one (snake-case
   headers: ``m_s``, ``m_sec2`` of Car Scanner, ``g_s``). Parentheses are not read;
4. symbols are resolved through ``aliases`` (``sec`` -> ``s``, ``kph`` -> ``km/h``, ``rpm`` -> ``rev/min``,
   ``tr``/``U`` -> ``rev``, ``°`` -> ``deg``); ``ambiguous`` symbols (``gal``: US or imperial?) and symbols
   that no table entry uses are refused.

The result is a structure: a numeric multiplier and symbols with exponents (:class:`ParsedUnit`). Every
table entry is parsed the same way when the table loads, and a unit matches the entry of its quantity with
the same structure, so every spelling of a unit hits one entry whose ``[scale, offset]`` (and ``atan`` for
a road grade in %) is data. A unit of another quantity, or one the table does not list, is refused — the
readers then leave that one signal out (:mod:`app.ingest.degrade`), they never guess. When a unit fits not
the mapped column but a sibling declared in ``columns.json`` ``alternates`` (``fuel_level_pct`` in ``l`` is
``fuel_level_l``), the sibling is used and the conversion says so (``Conversion.note``).

Why not pint (0.25.3, tried on this module's test list in a throwaway venv): it would still need all of the
normalisation above and a hand table of the logger spellings, and on our list it reads wrongly or refuses:
``1/min`` to ``rpm`` gives 0.159 (pint's rpm is 2π rad/min, so ``1/min`` and ``min-1`` differ from rpm by
2π); ``deg C`` parses as coulomb·degree; ``Nm`` as "number·meter"; ``c`` (as in ``coolant_c``) is the speed of
light, ``G`` gauss, ``F`` farad; ``gal/h`` is silently a US gallon; ``l/100km`` and ``L/100 km`` raise
"cannot have a scaling factor"; ``km.h-1``, ``m.s-2``, ``g.s-1``, ``min-1`` raise TypeError (UDUNITS
notation is not its grammar); ``℃``/``℉`` raise AssertionError; ``KPa``, ``RPM``, ``KM/H``, ``m/s2``,
``kmh``, ``lph``, ``gps``, ``tr/min``, ``rev/min``, ``m_sec2`` are undefined. It reads ``km/h``, ``kph``,
``mph``, ``km h^-1``, ``km·h⁻¹``, ``m/s²``, ``m/s^2``, ``°C``, ``degC``, ``K``, ``°F``, ``kPa``, ``psi``,
``bar``, ``V``, ``deg``, ``°``, ``rad``, ``l/h``, ``l/hr`` correctly, which our table does with a few lines
of data. Import plus registry cost 0.36 s per process. Decision: no pint; this grammar plus the table.
"""

from __future__ import annotations

import json
import math
import re
import unicodedata
from dataclasses import dataclass
from functools import cache, lru_cache
from importlib import resources

import numpy as np

from app.ingest.errors import IngestError

#: Core signals the engine needs; ``TraceMeta.missing`` names those a file lacks.
CORE_SIGNALS: tuple[str, ...] = ("speed_mps", "rpm", "gas_pedal_pct", "fuel", "leader")
#: Canonical columns holding on/off states (held, never interpolated, on a time grid).
FLAG_COLUMNS: frozenset[str] = frozenset({"ac_on", "brake_on", "clutch_on"})
#: Whole-name epoch time headers and their scale to seconds; ISO 8601 stamp headers; relative time bases.
EPOCH_TIME: dict[str, float] = {
    "unix_s": 1.0,
    "epoch_s": 1.0,
    "unix_ms": 1e-3,
    "epoch_ms": 1e-3,
    "timestamp_s": 1.0,
    "timestamp_ms": 1e-3,
}
ISO_TIME: tuple[str, ...] = (
    "timestamp",
    "datetime",
    "date_time",
    "time_utc",
    "timestamp_utc",
    "iso_time",
    "utc",
)
RELATIVE_TIME: tuple[str, ...] = ("t", "time", "elapsed", "elapsed_time", "seconds_since_start")


class UnitSyntaxError(ValueError):
    """A text that is not a unit this module reads (bad syntax, unknown or ambiguous symbol): ``reason``."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class ParsedUnit:
    """The structure of a unit: ``multiplier`` times the product of ``symbol ** exponent`` over ``atoms``."""

    multiplier: float
    atoms: tuple[tuple[str, int], ...]

    def __str__(self) -> str:
        parts = [f"{s}{'' if e == 1 else e}" for s, e in self.atoms]
        if self.multiplier != 1.0:
            parts.insert(0, f"{self.multiplier:g}")
        return ".".join(parts) or "1"


@dataclass(frozen=True)
class Conversion:
    """``canonical = raw * scale + offset`` (then ``atan`` when ``function == "atan"``) into ``column``.

    ``note`` says why ``column`` is not the one the header or profile named (a sibling chosen by the unit).
    """

    column: str
    scale: float = 1.0
    offset: float = 0.0
    function: str | None = None
    note: str | None = None

    @property
    def identity(self) -> bool:
        return self.scale == 1.0 and self.offset == 0.0 and self.function is None

    def apply(self, values: np.ndarray) -> np.ndarray:
        """``values`` [source unit] in the canonical unit of ``column``."""
        if self.scale != 1.0 or self.offset != 0.0:
            values = values * self.scale + self.offset
        if self.function == "atan":
            values = np.arctan(values)
        return values


class UnitError(IngestError):
    """422 ``unknown-unit``: ``unit`` is not a unit the canonical ``column`` can be read in."""

    def __init__(self, column: str, unit: str, detail: str, *, location: str | None = None) -> None:
        super().__init__(422, "unknown-unit", detail, location=location)
        self.column = column
        self.unit = unit


@dataclass(frozen=True)
class TimeHeader:
    """A time column: ``kind`` ``"relative"`` | ``"epoch"`` | ``"iso"``, ``scale`` [s per unit]; ``problem``
    says why it cannot be read (no unit, an unknown unit)."""

    kind: str
    scale: float = 1.0
    problem: str | None = None


# --------------------------------------------------------------------------------------------- tables
def _load(name: str) -> dict:
    text = resources.files("app.ingest").joinpath("profiles", name).read_text(encoding="utf-8")
    return {k: v for k, v in json.loads(text).items() if not k.startswith("_")}


@cache
def column_table() -> dict[str, dict]:
    """canonical column -> {"quantity", "bases", "exact", optional "alternates"}."""
    return _load("columns.json")


@cache
def _profile() -> dict:
    return _load("units.json")


@cache
def _alias_units() -> dict[str, ParsedUnit]:
    return {a: _parse(target, {}, None) for a, target in _profile()["aliases"].items()}


@cache
def unit_table() -> dict[str, dict[ParsedUnit, tuple[float, float, str | None]]]:
    """quantity -> {parsed unit: (scale, offset, function)}; two spellings of one unit in a quantity is a
    data error."""
    aliases = _alias_units()
    out: dict[str, dict[ParsedUnit, tuple[float, float, str | None]]] = {}
    for quantity, spec in _profile()["quantities"].items():
        entries: dict[ParsedUnit, tuple[float, float, str | None]] = {}
        for spelling, (scale, offset, *function) in spec["units"].items():
            key = _parse(spelling, aliases, None)
            if key in entries:
                raise ValueError(f"units.json: {quantity} lists {spelling!r} twice (as {key})")
            entries[key] = (float(scale), float(offset), function[0] if function else None)
        out[quantity] = entries
    return out


@cache
def _vocabulary() -> frozenset[str]:
    return frozenset(s for entries in unit_table().values() for key in entries for s, _ in key.atoms)


def known_units(quantity: str) -> list[str]:
    """The table's spellings of ``quantity`` (for messages)."""
    return [u for u in _profile()["quantities"][quantity]["units"] if u]


# --------------------------------------------------------------------------------------------- parser
_SUBSTITUTIONS = (("**", "^"), ("\u2212", "-"), ("\u2013", "-"), ("\u2215", "/"), ("\u2044", "/"))
_PRODUCT_SIGNS = re.compile(r"\s*[·⋅•×*]\s*")
_DEGREE_LETTER = re.compile(r"(?:\bdeg(?:rees?)?|°)[\s_]*([cf])\b")
_GALLON = re.compile(r"\b(us|imp|uk)[\s.]*gal\b")
_FACTOR = re.compile(
    r"(?P<num>\d+(?:\.\d+)?(?:e[+-]?\d+)?)|(?P<sym>[^\W\d_]+|[°%‰][^\W\d_]*)(?:\^?(?P<exp>[+-]?\d+))?"
)
_SEPARATOR = re.compile(r"\s*\.\s*|\s+")


def _prepare(text: str) -> str:
    s = unicodedata.normalize("NFKC", text).strip().lower()
    for old, new in _SUBSTITUTIONS:
        s = s.replace(old, new)
    s = _PRODUCT_SIGNS.sub(".", s)
    s = _DEGREE_LETTER.sub(r"°\1", s)
    s = _GALLON.sub(lambda m: "usgal" if m[1] == "us" else "impgal", s)
    if "_" in s:
        if "/" in s or s.count("_") > 1:
            raise UnitSyntaxError("'_' is read as '/' only once and only without another '/'")
        s = s.replace("_", "/")
    return s


def _product(side: str) -> list[tuple[str, object, int]]:
    """Factors of one side of the quotient: ("num", value, 1) or ("sym", symbol, exponent)."""
    factors: list[tuple[str, object, int]] = []
    pos = 0
    while pos < len(side):
        if factors:
            sep = _SEPARATOR.match(side, pos)
            if sep and sep.end() > pos:
                pos = sep.end()
            elif factors[-1][0] != "num":  # only a number may touch the symbol after it: 100km
                raise UnitSyntaxError(f"cannot read {side[pos:]!r}")
        m = _FACTOR.match(side, pos)
        if m is None or m.end() == pos:
            raise UnitSyntaxError(f"cannot read {side[pos:]!r}")
        if m["num"] is not None:
            if float(m["num"]) == 0.0:
                raise UnitSyntaxError("a factor 0")
            factors.append(("num", float(m["num"]), 1))
        else:
            exp = int(m["exp"]) if m["exp"] is not None else 1
            if exp == 0:
                raise UnitSyntaxError("exponent 0")
            factors.append(("sym", m["sym"], exp))
        pos = m.end()
    if not factors:
        raise UnitSyntaxError("an empty side of '/'")
    return factors


def _parse(text: str, aliases: dict[str, ParsedUnit], vocabulary: frozenset[str] | None) -> ParsedUnit:
    s = _prepare(text)
    if s == "":
        return ParsedUnit(1.0, ())
    sides = s.split("/")
    if len(sides) > 2:
        raise UnitSyntaxError("more than one '/' is ambiguous")
    multiplier = 1.0
    atoms: dict[str, int] = {}
    ambiguous = _profile()["ambiguous"]
    for sign, side in zip((1, -1), sides, strict=False):
        for kind, value, exp in _product(side.strip()):
            if kind == "num":
                multiplier *= float(value) ** sign
                continue
            if value in ambiguous:
                raise UnitSyntaxError(ambiguous[value])
            expansion = aliases.get(value, ParsedUnit(1.0, ((value, 1),)))
            multiplier *= expansion.multiplier ** (sign * exp)
            for symbol, e in expansion.atoms:
                if vocabulary is not None and symbol not in vocabulary:
                    raise UnitSyntaxError(f"unknown symbol {value!r}")
                atoms[symbol] = atoms.get(symbol, 0) + sign * exp * e
    if not math.isfinite(multiplier):
        raise UnitSyntaxError(f"multiplier {multiplier!r}")
    return ParsedUnit(float(f"{multiplier:.12g}"), tuple(sorted((k, v) for k, v in atoms.items() if v)))


def parse_unit(text: str) -> ParsedUnit:
    """The structure of unit ``text`` (module docstring); UnitSyntaxError for what it cannot read."""
    if not isinstance(text, str):
        raise ValueError(f"text must be a str, got {type(text).__name__}")
    return _parse(text, _alias_units(), _vocabulary())


def quantities_of(unit: str) -> list[str]:
    """Every quantity whose table lists ``unit`` (empty when it parses to nothing listed or not at all)."""
    try:
        key = parse_unit(unit)
    except UnitSyntaxError:
        return []
    return [q for q, entries in unit_table().items() if key in entries]


def lookup_unit(quantity: str, unit: str) -> tuple[float, float, str | None] | None:
    """(scale, offset, function) of ``unit`` in ``quantity``, or None; ValueError for an unknown quantity."""
    if quantity not in unit_table():
        raise ValueError(f"quantity must be one of {sorted(unit_table())}, got {quantity!r}")
    try:
        return unit_table()[quantity].get(parse_unit(unit))
    except UnitSyntaxError:
        return None


def convert_unit(column: str, unit: str, *, location: str | None = None) -> Conversion:
    """The conversion of ``unit`` into canonical ``column`` (or a declared sibling), or UnitError (422)."""
    spec = column_table()[column]
    quantity = spec["quantity"]
    try:
        key = parse_unit(unit)
    except UnitSyntaxError as exc:
        detail = f"unit {unit!r} of {column} ({quantity}) is not read: {exc.reason}"
        raise UnitError(column, unit, detail, location=location) from exc
    factors = unit_table()[quantity].get(key)
    if factors is not None:
        return Conversion(column, *factors)
    for sibling in spec.get("alternates", ()):
        sibling_quantity = column_table()[sibling]["quantity"]
        factors = unit_table()[sibling_quantity].get(key)
        if factors is not None:
            note = f"unit {unit!r} is a {sibling_quantity} unit: read as {sibling} instead of {column}"
            return Conversion(sibling, *factors, note=note)
    others = [q for q, entries in unit_table().items() if key in entries]
    if others:
        detail = f"unit {unit!r} is a unit of {' or '.join(others)}, not of {quantity} ({column})"
    else:
        detail = f"unit {unit!r} is not a known unit of {quantity} for {column}; known: {', '.join(known_units(quantity))}"
    raise UnitError(column, unit, detail, location=location)


# --------------------------------------------------------------------------------------------- headers
def normalise_name(name: str) -> str:
    """A header compared as a name: NFKC, lower case, runs of spaces, dashes and brackets as one ``_``."""
    s = unicodedata.normalize("NFKC", name).strip().lower()
    return re.sub(r"[\s\-\[\]()/]+", "_", s).strip("_")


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


_BRACKET = re.compile(r"^(?P<base>.+?)\s*[\[(](?P<unit>[^\])]*)[\])]\s*$")


def _split_suffix(name: str) -> list[tuple[str, str]]:
    """(normalised base, unit text) candidates of a ``<base>_<unit>`` header, longest base first."""
    tokens = re.split(r"[\s_]+", unicodedata.normalize("NFKC", name).strip().lower())
    return [
        (normalise_name("_".join(tokens[:k])), "_".join(tokens[k:])) for k in range(len(tokens) - 1, 0, -1)
    ]


@lru_cache(maxsize=4096)  # a table asks it of every header, twice (headers repeat from upload to upload)
def time_header(name: str) -> TimeHeader | None:
    """The time column ``name`` names (``t_s``, ``time_ms``, ``Time [s]``, ``unix_ms``, ``timestamp``), or None."""
    norm = normalise_name(name)
    if norm in EPOCH_TIME:
        return TimeHeader("epoch", EPOCH_TIME[norm])
    if norm in ISO_TIME:
        return TimeHeader("iso")
    if norm in RELATIVE_TIME:
        return TimeHeader(
            "relative", 0.0, f"time column {name!r} has no unit; use e.g. {norm}_s or {norm}_ms"
        )
    bracket = _BRACKET.match(name.strip())
    if bracket and normalise_name(bracket["base"]) in RELATIVE_TIME:
        factors = lookup_unit("time", bracket["unit"])
        if factors is None:
            known = ", ".join(known_units("time"))
            return TimeHeader(
                "relative", 0.0, f"time column {name!r}: unit {bracket['unit']!r} is not one of {known}"
            )
        return TimeHeader("relative", factors[0])
    for base, unit in _split_suffix(name):
        if base in RELATIVE_TIME:
            factors = lookup_unit("time", unit)
            return TimeHeader("relative", factors[0]) if factors is not None else None
    return None


def map_column(name: str) -> Conversion | None:
    """Map a foreign column header onto a canonical column.

    Accepts canonical names, ``<base>_<unit>`` (``speed_kmh``, ``fuel_rate_lph``, ``acc_m_s2``) and
    ``<base> [<unit>]`` / ``<base> (<unit>)`` (``Vehicle Speed [km.h-1]``, ``Speed (OBD)(km/h)``). Returns
    None for a header that names no known quantity; raises UnitError (422 ``unknown-unit``) for a known
    quantity with a missing, unknown or wrong-dimension unit.
    """
    bases, exact = _alias_index()
    norm = normalise_name(name)
    location = f"column {name!r}"
    if norm in exact:
        return Conversion(exact[norm])
    bracket = _BRACKET.match(name.strip())
    if bracket:
        base = normalise_name(bracket["base"])
        if base in bases or base in exact:
            return convert_unit(bases.get(base) or exact[base], bracket["unit"], location=location)
        return None
    for base, unit in _split_suffix(name):
        if base not in bases:
            continue
        if "_" in unit:  # "speed_limit_kmh": another quantity whose name starts like ours
            try:
                return convert_unit(bases[base], unit, location=location)
            except UnitError:
                continue
        return convert_unit(bases[base], unit, location=location)
    if norm in bases:
        raise UnitError(
            bases[norm],
            "",
            f"column {name!r} names {bases[norm]} but carries no unit; add one, e.g. {norm}_<unit>",
            location=location,
        )
    return None


def check_target(target: str) -> str:
    """The canonical column (``"t_s"`` for a time column) that a column-map target names, or ValueError
    naming it: a target is a header as any table could write it (``speed_kmh``, ``Speed [km/h]``, ``t_s``)."""
    if not isinstance(target, str) or not target.strip():
        raise ValueError(f"column map target must be a non-empty header, got {target!r}")
    time = time_header(target)
    if time is not None:
        if time.problem:
            raise ValueError(f"column map target {target!r}: {time.problem}")
        return "t_s"
    try:
        conversion = map_column(target)
    except UnitError as exc:
        raise ValueError(f"column map target {target!r}: {exc.detail}") from exc
    if conversion is None:
        raise ValueError(
            f"column map target {target!r} names no canonical column; write it as a header with its unit, "
            "e.g. speed_kmh, fuel_rate_lph, rpm, t_s"
        )
    return conversion.column


def _plain_words(name: str) -> list[str]:
    s = unicodedata.normalize("NFKD", name.lower())
    s = "".join(ch for ch in s if not unicodedata.combining(ch))
    return [w for w in re.split(r"[^a-z0-9]+", s) if w]


def guess_quantity(name: str) -> str | None:
    """A hint for an unmapped header: the quantity its unit belongs to, else one its words suggest, else
    None. Never used to read a column (a person confirms it with a column map)."""
    if time_header(name) is not None:
        return "time"
    words = set(_plain_words(name))
    hinted = [q for q, hints in _profile()["guess_words"].items() if words & set(hints)]
    bracket = _BRACKET.match(name.strip())
    units = [bracket["unit"]] if bracket else [unit for _, unit in _split_suffix(name)]
    for unit in units:
        found = [q for q in quantities_of(unit) if q not in ("flag", "ratio")]
        if found:  # "%" is a percent or a grade: the words decide between the quantities the unit allows
            return next((q for q in hinted if q in found), found[0])
    return hinted[0] if hinted else None
