"""Formula parser (thesis / lme4 notation) and the named thesis model specs."""

from __future__ import annotations

import pytest

from app.engine.lmm import MODELS, VarPower, parse_formula, parse_variance


def _structure(f):
    """What a formula means (its ``text`` is kept as written, so equal meanings may differ there)."""
    return (f.response, f.fixed, f.random, f.group, f.diagonal)


def test_thesis_model_42():
    f = parse_formula("FM ~ 1 + v2 + acc + GasPedal + (1 + acc + GasPedal || driver)")
    assert f.response == "FM" and f.group == "driver" and f.diagonal
    assert f.fixed == ("(Intercept)", "v2", "acc", "GasPedal")
    assert f.random == ("(Intercept)", "acc", "GasPedal")
    assert f.columns == ("v2", "acc", "GasPedal", "FM")
    # str() gives the thesis notation back and parses to the same formula (was: the parse of str(f) compared
    # with itself, which holds for any str)
    assert str(f) == "FM ~ 1 + v2 + acc + GasPedal + (1 + acc + GasPedal || driver)"
    assert _structure(parse_formula(str(f))) == _structure(f)


@pytest.mark.parametrize(
    ("text", "fixed", "random", "diagonal"),
    [
        ("y ~ x + (x | g)", ("(Intercept)", "x"), ("(Intercept)", "x"), False),
        ("y ~ 0 + x + (1 | g)", ("x",), ("(Intercept)",), False),
        ("y ~ x - 1 + (0 + x || g)", ("x",), ("x",), True),
        ("y ~ (1|g) + x", ("(Intercept)", "x"), ("(Intercept)",), False),
        ("y ~ 1 + (1 + a + b || g)", ("(Intercept)",), ("(Intercept)", "a", "b"), True),
    ],
)
def test_intercept_rules_and_bars(text, fixed, random, diagonal):
    f = parse_formula(text)
    assert (f.fixed, f.random, f.diagonal, f.group) == (fixed, random, diagonal, "g")
    # the round trip keeps a dropped intercept and the || (a str() writing "1 +" or "|" always would fail)
    assert _structure(parse_formula(str(f))) == _structure(f)


@pytest.mark.parametrize(
    "text",
    [
        "y ~ x",
        "y ~ x + (1 | g) + (x | h)",
        "y x (1|g)",
        "y ~ log(x) + (1 | g)",
        "y ~ x + (0 | g)",
        "y ~ x + (1 | y)",
        "1y ~ x + (1 | g)",
    ],
)
def test_bad_formulas_raise(text):
    with pytest.raises(ValueError, match="formula"):
        parse_formula(text)


def test_models_and_variance_specs():
    assert set(MODELS) == {"40", "41", "42", "43", "46"}
    assert parse_formula(MODELS["40"].formula).random == ("(Intercept)",)
    assert "IntakeAir" in parse_formula(MODELS["41"].formula).fixed
    assert parse_formula(MODELS["43"].formula).fixed == ("(Intercept)", "GasPedal")
    assert MODELS["46"].formula == MODELS["42"].formula and MODELS["46"].variance == VarPower(None)
    assert parse_variance(None) is None and parse_variance("power") == VarPower(None)
    assert parse_variance("power:speed_kmh") == VarPower("speed_kmh")
    with pytest.raises(ValueError, match="variance"):
        parse_variance("exp")
