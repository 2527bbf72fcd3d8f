"""``ecoleaf fit-model`` end to end on a table (JSON keys, table layout, exit codes)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli import main

DATA = Path(__file__).resolve().parents[1] / "data" / "lmm"


def test_fit_model_json_matches_nlme_on_sleepstudy(capsys):
    rc = main(
        [
            "fit-model",
            str(DATA / "sleepstudy.csv"),
            "--formula",
            "Reaction ~ Days + (Days || Subject)",
            "--method",
            "ML",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "fixed_effects",
        "fixed_effects_se",
        "random_sd",
        "sigma",
        "delta",
        "loglik",
        "aic",
        "bic",
        "n_obs",
        "n_groups",
        "converged",
        "seconds",
    ):
        assert key in out
    ref = json.loads((DATA / "sleepstudy.json").read_text())["nlme_diag_ML"]
    assert out["loglik"] == pytest.approx(ref["loglik"], abs=1e-3)
    assert out["random_sd"]["Days"] == pytest.approx(ref["random_sd"]["Days"], rel=1e-3)
    assert out["delta"] is None and out["n_obs"] == 180 and out["n_groups"] == 18


def test_fit_model_table_and_errors(capsys, tmp_path):
    rc = main(["fit-model", str(DATA / "sleepstudy.csv"), "--formula", "Reaction ~ Days + (Days | Subject)"])
    text = capsys.readouterr().out
    assert rc == 0 and "reStruct(Subject)" in text and "Scale" in text
    rc = main(["fit-model", str(DATA / "sleepstudy.csv"), "--formula", "Reaction ~ Nope + (1 | Subject)"])
    assert rc == 2 and "Nope" in capsys.readouterr().err
    rc = main(["fit-model", str(tmp_path / "missing.csv"), "--model", "42"])
    assert rc == 2
