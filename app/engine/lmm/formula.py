"""Mixed-model formulas in the thesis / lme4 notation and the thesis's named model specs (thesis eqs. 40–46).

Grammar (one grouping factor, column names as terms)::

    RESPONSE ~ FIXED + (RANDOM | GROUP)        unstructured Δ (log-Cholesky)
    RESPONSE ~ FIXED + (RANDOM || GROUP)       diagonal Δ (pdDiag; the thesis's models)

``FIXED`` and ``RANDOM`` are ``+``-separated column names; ``1`` adds and ``0`` / ``-1`` removes the intercept
(the intercept is implicit, as in R). Example: ``FM ~ 1 + v2 + acc + GasPedal + (1 + acc + GasPedal || driver)``
is model (42). ``MODELS`` holds the thesis's specs 40, 41, 42, 43 and 46 (= 42 with ``varPower()`` of the fitted
values, eq. 47).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

INTERCEPT = "(Intercept)"
_NAME = re.compile(r"^[A-Za-z_.][A-Za-z0-9_.]*$")
_RANDOM = re.compile(r"\(([^()|]*?)(\|\|?)\s*([^()|]+?)\s*\)")


@dataclass(frozen=True)
class Formula:
    """A parsed mixed-model formula.

    response: response column; fixed: fixed-effect term names (``"(Intercept)"`` for the intercept);
    random: random-effect term names; group: grouping column; diagonal: True for ``||`` (Δ diagonal);
    text: the formula as written.
    """

    response: str
    fixed: tuple[str, ...]
    random: tuple[str, ...]
    group: str
    diagonal: bool
    text: str

    @property
    def columns(self) -> tuple[str, ...]:
        """Data columns the model reads, regressors first, response last (no duplicates, no intercept)."""
        cols: list[str] = []
        for name in (*self.fixed, *self.random):
            if name != INTERCEPT and name not in cols:
                cols.append(name)
        return (*cols, self.response)

    def with_group(self, group: str) -> Formula:
        """The same formula grouped by another column."""
        if not _NAME.match(group):
            raise ValueError(f"group must be a column name, got {group!r}")
        return Formula(
            self.response,
            self.fixed,
            self.random,
            group,
            self.diagonal,
            self.text.replace(f"| {self.group})", f"| {group})"),
        )

    def __str__(self) -> str:
        fixed = " + ".join("1" if t == INTERCEPT else t for t in self.fixed) if self.fixed else "0"
        if INTERCEPT not in self.fixed and self.fixed:
            fixed = "0 + " + fixed
        rnd = " + ".join("1" if t == INTERCEPT else t for t in self.random)
        if INTERCEPT not in self.random:
            rnd = "0 + " + rnd
        bar = "||" if self.diagonal else "|"
        return f"{self.response} ~ {fixed} + ({rnd} {bar} {self.group})"


def _terms(text: str, where: str, formula: str) -> tuple[str, ...]:
    """Parse ``1 + a + b`` / ``0 + a`` / ``a - 1`` into term names with the intercept first."""
    body = text.strip()
    intercept = True
    terms: list[str] = []
    tokens = re.split(r"\s*([+-])\s*", "+" + body) if body else []
    signs, names = tokens[1::2], tokens[2::2]
    for sign, name in zip(signs, names):
        name = name.strip()
        if name == "":
            continue
        if name in ("0", "1"):
            if sign == "-" and name == "1" or name == "0":
                intercept = False
            else:
                intercept = True
            continue
        if sign == "-":
            raise ValueError(f"formula {formula!r}: cannot remove term {name!r} in the {where} part")
        if not _NAME.match(name):
            raise ValueError(f"formula {formula!r}: {name!r} in the {where} part is not a column name")
        if name not in terms:
            terms.append(name)
    return ((INTERCEPT,) if intercept else ()) + tuple(terms)


def parse_formula(text: str) -> Formula:
    """Parse a formula such as ``"FM ~ 1 + v2 + acc + GasPedal + (1 + acc + GasPedal || driver)"``."""
    if not isinstance(text, str) or text.count("~") != 1:
        raise ValueError(f"formula must be a string with one '~', got {text!r}")
    lhs, rhs = (s.strip() for s in text.split("~"))
    if not _NAME.match(lhs):
        raise ValueError(f"formula {text!r}: response {lhs!r} is not a column name")
    found = list(_RANDOM.finditer(rhs))
    if len(found) != 1:
        raise ValueError(
            f"formula {text!r}: need exactly one random-effects term like (1 + x || group), "
            f"found {len(found)}"
        )
    m = found[0]
    fixed_text = (rhs[: m.start()] + rhs[m.end() :]).strip()
    fixed_text = re.sub(r"\+\s*$", "", re.sub(r"^\s*\+", "", re.sub(r"\+\s*\+", "+", fixed_text))).strip()
    if "(" in fixed_text or ")" in fixed_text or "|" in fixed_text:
        raise ValueError(f"formula {text!r}: unsupported term in the fixed part {fixed_text!r}")
    fixed = _terms(fixed_text, "fixed", text)
    random = _terms(m.group(1), "random", text)
    group = m.group(3).strip()
    if not _NAME.match(group):
        raise ValueError(f"formula {text!r}: group {group!r} is not a column name")
    if not random:
        raise ValueError(f"formula {text!r}: the random part has no terms")
    if lhs in (*fixed, *random, group) or group in (*fixed, *random):
        raise ValueError(f"formula {text!r}: response and group must not be regressors")
    return Formula(lhs, fixed, random, group, m.group(2) == "||", text)


@dataclass(frozen=True)
class VarPower:
    """nlme ``varPower``: sd(ε_it) = σ·|v_it|^δ, v = ``covariate`` column or, if None, the fitted values."""

    covariate: str | None = None

    def __post_init__(self) -> None:
        if self.covariate is not None and not _NAME.match(self.covariate):
            raise ValueError(f"covariate must be a column name or None, got {self.covariate!r}")

    def __str__(self) -> str:
        return (
            "varPower(form = ~fitted(.))" if self.covariate is None else f"varPower(form = ~{self.covariate})"
        )


def parse_variance(text: str | None) -> VarPower | None:
    """``None``/``"none"`` → homoscedastic; ``"power"`` → VarPower() of the fitted values; ``"power:x"`` → of column x."""
    if text is None or text.strip().lower() in ("", "none"):
        return None
    head, _, col = text.strip().partition(":")
    if head.lower() != "power":
        raise ValueError(f"variance must be 'power' or 'power:COLUMN', got {text!r}")
    return VarPower(col.strip() or None)


@dataclass(frozen=True)
class ModelSpec:
    """A named thesis model: formula plus optional variance function."""

    formula: str
    variance: VarPower | None = None
    description: str = ""


MODELS: dict[str, ModelSpec] = {
    "40": ModelSpec("FM ~ 1 + (1 | driver)", None, "null model, random intercept (eq. 40)"),
    "41": ModelSpec(
        "FM ~ 1 + v2 + acc + GasPedal + IntakeAir + (1 + acc + GasPedal || driver)",
        None,
        "full model with IntakeAir (eq. 41, Table 3)",
    ),
    "42": ModelSpec(
        "FM ~ 1 + v2 + acc + GasPedal + (1 + acc + GasPedal || driver)",
        None,
        "reduced model (eq. 42, Table 5)",
    ),
    "43": ModelSpec(
        "FM ~ 1 + GasPedal + (1 + acc + GasPedal || driver)",
        None,
        "Lee et al. throttle form (eq. 43, Table 9)",
    ),
    "46": ModelSpec(
        "FM ~ 1 + v2 + acc + GasPedal + (1 + acc + GasPedal || driver)",
        VarPower(None),
        "reduced model with varPower of the fitted values (eqs. 46-47, Table 10)",
    ),
}
