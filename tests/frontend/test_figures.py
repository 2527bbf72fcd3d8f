"""The dashboard's figures keep their conventions: the badges' leaf colours and symbols, an axis title with its
unit on every axis, and JSON that cannot end the <script> block it is embedded in."""

from __future__ import annotations

import json
import re
from datetime import UTC, date, datetime
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from app.frontend import figures
from app.services.reports import GapStats

CSS = Path(figures.__file__).resolve().parent / "static" / "ecoleaf.css"
SYMBOLS_OF_THE_BADGE = re.compile(
    r'LEAF_SYMBOLS = \{"green": "(.)", "yellow": "(.)", "red": "(.)", "unscored": "(.)"\}'
)


def _spec(fig: figures.Figure) -> dict:
    return json.loads(fig.json)


def _axes(layout: dict) -> dict[str, str | None]:
    return {
        k: (v.get("title") or {}).get("text") for k, v in layout.items() if re.fullmatch(r"[xy]axis\d*", k)
    }


def _trajectory(n: int = 180, *, gps: bool = True, eco: bool = True):
    t = np.arange(n, dtype=float)
    speed = 10 + np.sin(t / 20)
    observed = {
        "speed_mps": speed,
        "leader_speed_mps": speed + 0.5,
        "gap_m": 20 + t * 0,
        "throttle_pct": 30 + t * 0,
        "rpm": 2000 + t,
        "fuel_rate_lps": 0.001 + t * 0,
    }
    if gps:
        observed |= {"lat_deg": 40.85 + t * 1e-5, "lon_deg": 14.27 + t * 1e-5}
    eco_cols = {
        "speed_mps": speed - 0.2,
        "gap_m": 25 + t * 0,
        "throttle_pct": 25 + t * 0,
        "rpm": 1900 + t,
        "fuel_rate_lps": 0.0008 + t * 0,
    }
    return SimpleNamespace(t_s=t, step_s=1.0, observed=observed, eco=eco_cols if eco else None)


def test_leaf_colours_and_symbols_are_the_badges():
    css = CSS.read_text()
    for leaf, colour in figures.LEAF_COLOURS.items():
        variable = "grey" if leaf == "unscored" else leaf
        assert re.search(rf"--{variable}: {colour};", css), leaf
    macros = (CSS.parent.parent / "templates" / "macros.html").read_text()
    assert SYMBOLS_OF_THE_BADGE.search(macros).groups() == tuple(figures.LEAF_SYMBOLS.values())


def test_every_figure_titles_every_axis_with_its_unit():
    days = [date(2026, 3, d).isoformat() for d in (2, 3, 5)]
    counts = {"green": [3, 4, 0], "yellow": [1, 0, 2], "red": [0, 1, 0], "unscored": [0, 0, 1]}
    gaps = [
        SimpleNamespace(
            started_at=datetime(2026, 3, d, tzinfo=UTC),
            time_gap_s=GapStats(5, 1.5, 1.2, 1.8),
            standstill_gap_m=GapStats(5, 3.0, 2.5, 3.5),
        )
        for d in (2, 9)
    ]
    minutes = [
        SimpleNamespace(minute_index=i, t_start_s=60.0 * i, leaf=leaf, explanation={"t_end_s": 60.0 * i + 60})
        for i, leaf in enumerate(("green", "yellow", "red"))
    ]
    built = [
        figures.leaf_bars("a", days, counts, x_title="Day [UTC]", dates=True, label="x"),
        figures.leaf_bars(
            "b",
            ["2026-W10", "2026-W11", "2026-W12"],
            counts,
            x_title="ISO week [yyyy-Www]",
            share=[0.75, None, 0.0],
            label="x",
        ),
        figures.acc_gaps("c", gaps, label="x"),
        figures.trip_signals("d", _trajectory(), label="x"),
        figures.gps_track("e", _trajectory(), minutes, label="x"),
    ]
    for fig in built:
        layout = _spec(fig)["layout"]
        for name, title in _axes(layout).items():
            if name.startswith("x") and title is None:
                # an x axis shared with the one below (subplots): the bottom one names it
                assert layout[name].get("showticklabels") is False or name == "xaxis", (fig.element_id, name)
                continue
            assert title and re.search(r"\[[^\]]+\]", title), (fig.element_id, name, title)
        assert _spec(fig)["config"]["displaylogo"] is False


def test_leaf_traces_have_the_badges_colour_and_symbol():
    counts = {leaf: [1] for leaf in figures.LEAVES}
    bars = _spec(figures.leaf_bars("a", ["2026-03-02"], counts, x_title="Day [UTC]", dates=True, label="x"))
    assert [(t["name"], t["marker"]["color"]) for t in bars["data"]] == [
        ("● green", "#2e7d32"),
        ("▲ yellow", "#b58900"),
        ("■ red", "#c62828"),
        ("○ unscored", "#6b7280"),
    ]
    minutes = [
        SimpleNamespace(minute_index=i, t_start_s=60.0 * i, leaf=leaf, explanation={"t_end_s": 60.0 * i + 60})
        for i, leaf in enumerate(("green", "yellow", "red"))
    ]
    track = _spec(figures.gps_track("e", _trajectory(), minutes, label="x"))
    markers = {t.get("name"): (t["marker"]["symbol"], t["marker"]["color"]) for t in track["data"][1:]}
    assert markers == {
        "● green": ("circle", "#2e7d32"),
        "▲ yellow": ("triangle-up", "#b58900"),
        "■ red": ("square", "#c62828"),
        "start": ("star", figures.INK),
        "end": ("x", figures.INK),
    }
    layout = track["layout"]
    assert layout["yaxis"]["scaleanchor"] == "x"
    assert layout["yaxis"]["scaleratio"] == pytest.approx(
        1 / np.cos(np.radians(40.85 + 179e-5 / 2)), rel=1e-4
    )


def test_trip_signals_leave_out_rows_without_data_and_say_throttle():
    no_radar = _trajectory(eco=False)
    for name in ("gap_m", "leader_speed_mps"):
        del no_radar.observed[name]
    spec = _spec(figures.trip_signals("d", no_radar, label="x"))
    titles = [t for k, t in sorted(_axes(spec["layout"]).items()) if k.startswith("y")]
    assert titles == ["Speed [km/h]", "Throttle [%]", "RPM [1/min]", "Fuel rate [l/h]"]
    assert {t["name"] for t in spec["data"]} == {"driver"}
    assert spec["data"][0]["y"]  # km/h = 3.6 · m/s
    nothing = SimpleNamespace(t_s=np.arange(3.0), step_s=1.0, observed={}, eco=None)
    assert figures.trip_signals("d", nothing, label="x") is None
    assert figures.gps_track("e", _trajectory(gps=False), [], label="x") is None


def test_figure_json_cannot_end_its_script_block():
    counts = {leaf: [1] for leaf in figures.LEAVES}
    fig = figures.leaf_bars(
        "a", ["</script><script>alert(1)</script>"], counts, x_title="Week [-]", label="x"
    )
    assert "<" not in fig.json and ">" not in fig.json and "&" not in fig.json
    assert _spec(fig)["data"][0]["x"] == ["</script><script>alert(1)</script>"]
