"""Regenerate the frozen R references in this folder (needs Rscript with nlme and lme4; CI does not).

    .venv/bin/python tests/data/lmm/make_references.py [CASE ...]      # default: homo powcov powfit sleepstudy

Each case draws a seeded panel with ``app.engine.synth.panel.make_panel`` (spec in ``CASES``), writes it to a
temporary CSV with 17 significant digits, runs ``make_references.R`` on it and stores R's numbers in
``<case>.json`` together with the spec and the data checksum, so the tests can regenerate the exact data.
``m46``/``m46_raw`` (model 46 at thesis size, nlme needs minutes) and ``powcov_nlmefail`` run on request only.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from app.engine.synth.panel import THESIS_42, THESIS_46, make_panel, panel_checksum

HERE = Path(__file__).resolve().parent
CASES = {
    "homo": {"seed": 3001, "n_groups": 50, "n_per_group": 1717, **THESIS_42},
    "powcov": {
        "seed": 5000,
        "n_groups": 30,
        "n_per_group": 400,
        "beta": THESIS_42["beta"],
        "random_sd": THESIS_42["random_sd"],
        "sigma": 0.05,
        "delta": 1.0,
        "variance_covariate": "speed_kmh",
    },
    # nlme stops at a worse local optimum here (random-intercept SD -> 0); kept as a "peer fails" case.
    "powcov_nlmefail": {
        "seed": 3002,
        "n_groups": 30,
        "n_per_group": 400,
        "beta": THESIS_42["beta"],
        "random_sd": THESIS_42["random_sd"],
        "sigma": 0.15,
        "delta": 0.8,
        "variance_covariate": "speed_kmh",
    },
    "powfit": {"seed": 4000, "n_groups": 10, "n_per_group": 200, **THESIS_46},
    # model 46 at thesis size, after the thesis's first filter rule (FM >= 8.62 mg/injection, §3.3): without it
    # fitted values near 0 make nlme's covariate update cycle (kept as m46_raw: nlme stops at its limit).
    "m46": {"seed": 3004, "n_groups": 50, "n_per_group": 1717, **THESIS_46, "min_fm": 8.62},
    "m46_raw": {"seed": 3004, "n_groups": 50, "n_per_group": 1717, **THESIS_46},
}


def panel_for(spec: dict):
    """The panel a case spec describes (same call in the tests)."""
    kw = {k: v for k, v in spec.items() if k not in ("seed", "min_fm")}
    data, truth = make_panel(rng=np.random.default_rng(spec["seed"]), **kw)
    if "min_fm" in spec:
        data = data[data["FM"] >= spec["min_fm"]].reset_index(drop=True)
    return data, truth


def run(case: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        csv = Path(tmp) / f"{case}.csv"
        out = Path(tmp) / f"{case}.json"
        meta: dict = {}
        if case != "sleepstudy":
            spec = CASES[case]
            data, _ = panel_for(spec)
            data.to_csv(csv, index=False, float_format="%.17g")
            meta = {"spec": spec, "checksum": panel_checksum(data)}
        subprocess.run(["Rscript", str(HERE / "make_references.R"), case, str(csv), str(out)], check=True)
        ref = json.loads(out.read_text())
        if case == "sleepstudy":
            (HERE / "sleepstudy.csv").write_text(csv.read_text())
    ref.update(meta)
    (HERE / f"{case}.json").write_text(json.dumps(ref, indent=1) + "\n")
    print(f"wrote {case}.json")


if __name__ == "__main__":
    for name in sys.argv[1:] or ["homo", "powcov", "powfit", "sleepstudy"]:
        run(name)
