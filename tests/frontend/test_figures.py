"""The dashboard's figures keep their conventions: the badges' leaf colours and symbols, an axis title with its
unit on every axis, and JSON that cannot end the <script> block it is embedded in."""

from __future__ import annotations

import base64
import json
import re
from datetime import UTC, date, datetime
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import plotly.graph_objects as go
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


def _decoded(value):
    """A figure's JSON with plotly.js's typed arrays as lists and without plotly.py's empty template."""
    if isinstance(value, dict):
        if "bdata" in value:
            array = np.frombuffer(base64.b64decode(value["bdata"]), dtype=value["dtype"])
            if "shape" in value:
                array = array.reshape([int(n) for n in value["shape"].split(",")])
            return array.tolist()
        return {k: _decoded(v) for k, v in value.items() if k != "template"}
    if isinstance(value, list):
        return [_decoded(v) for v in value]
    return value


def _gps_track_through_graph_objects(trajectory, minutes) -> dict:
    """The GPS track as figures.gps_track built it with plotly's graph objects (before its plain spec)."""
    lat, lon = trajectory.observed["lat_deg"], trajectory.observed["lon_deg"]
    t = np.asarray(trajectory.t_s, dtype=float)
    leaf = np.full(t.shape, "unscored", dtype=object)
    minute_no = np.full(t.shape, -1, dtype=int)
    for m in minutes:
        end = (m.explanation or {}).get("t_end_s") or (m.t_start_s + 60.0)
        inside = (t >= m.t_start_s) & (t < end)
        leaf[inside] = m.leaf if m.leaf in figures.LEAF_COLOURS else "unscored"
        minute_no[inside] = m.minute_index
    ok = np.isfinite(lat) & np.isfinite(lon)
    fig = go.Figure()
    fig.add_scatter(
        x=lon[ok],
        y=lat[ok],
        mode="lines",
        line={"color": "#c3cad2", "width": 2},
        hoverinfo="skip",
        showlegend=False,
    )
    every = max(1, round(figures.MARKER_EVERY_S / float(trajectory.step_s)))
    thinned = np.arange(t.size) % every == 0
    for name in figures.LEAVES:
        pick = ok & (leaf == name) & thinned
        if not pick.any():
            continue
        fig.add_scatter(
            x=lon[pick],
            y=lat[pick],
            mode="markers",
            name=figures.leaf_name(name),
            marker={
                "symbol": figures.LEAF_MARKERS[name],
                "size": 8,
                "color": figures.LEAF_COLOURS[name],
                "line": {"width": 2} if name == "unscored" else {"width": 1, "color": "#ffffff"},
            },
            customdata=np.stack([minute_no[pick], t[pick] / 60.0], axis=1),
            hovertemplate=f"minute %{{customdata[0]}} ({name}), %{{customdata[1]:.1f}} min<extra></extra>",
        )
    first, last = np.flatnonzero(ok)[[0, -1]]
    for index, text, symbol in ((first, "start", "star"), (last, "end", "x")):
        fig.add_scatter(
            x=[lon[index]],
            y=[lat[index]],
            mode="markers",
            name=text,
            marker={
                "symbol": symbol,
                "size": 13,
                "color": figures.INK,
                "line": {"width": 1, "color": "#ffffff"},
            },
            hovertemplate=f"{text}<extra></extra>",
        )
    mean_lat = float(np.nanmean(lat[ok]))
    fig.update_layout(
        figures._layout(420, margin={"l": 72, "r": 16, "t": 36, "b": 56}),
        xaxis=figures._axis("Longitude [°E]", nticks=6, tickformat=".3f"),
        yaxis=figures._axis(
            "Latitude [°N]",
            nticks=6,
            tickformat=".3f",
            scaleanchor="x",
            scaleratio=1.0 / max(np.cos(np.radians(mean_lat)), 0.05),
        ),
    )
    return json.loads(fig.to_json())


def test_gps_track_is_the_graph_objects_figure_as_a_plain_spec():
    trajectory = _trajectory(600)
    lat = trajectory.observed["lat_deg"]
    lat[[0, 1, 2, 333]] = np.nan  # no position: not on the track, the start is the first position
    minutes = [
        SimpleNamespace(minute_index=0, t_start_s=0.0, leaf="green", explanation={"t_end_s": 60.0}),
        SimpleNamespace(minute_index=1, t_start_s=60.0, leaf="red", explanation=None),  # ends 60 s later
        SimpleNamespace(minute_index=2, t_start_s=150.0, leaf="yellow", explanation={"t_end_s": 240.0}),
        SimpleNamespace(
            minute_index=3, t_start_s=200.0, leaf="green", explanation={"t_end_s": 260.5}
        ),  # overlaps
        SimpleNamespace(minute_index=4, t_start_s=300.0, leaf="unscored", explanation={"t_end_s": 360.0}),
        SimpleNamespace(minute_index=5, t_start_s=400.0, leaf="weird", explanation={"t_end_s": 460.0}),
    ]
    fig = figures.gps_track("e", trajectory, minutes, label="x")
    spec = _spec(fig)
    before = _gps_track_through_graph_objects(trajectory, minutes)
    assert _decoded(spec["data"]) == _decoded(before["data"])  # same traces, colours, markers, hover, data
    assert _decoded(spec["layout"]) == _decoded(before["layout"])
    assert "template" not in spec["layout"] and fig.height_px == 420
    go.Figure(data=spec["data"], layout=spec["layout"])  # every property one plotly knows
    names = [t.get("name") for t in spec["data"]]
    assert names == [None, "● green", "▲ yellow", "■ red", "○ unscored", "start", "end"]


def test_trip_signals_send_rounded_values_and_gaps_as_null():
    trajectory = _trajectory()
    trajectory.observed["speed_mps"][[3, 4]] = [np.nan, np.inf]
    spec = _spec(figures.trip_signals("d", trajectory, label="x"))
    driver_speed = spec["data"][0]
    assert driver_speed["name"] == "driver" and driver_speed["y"][3:5] == [None, None]
    expected = np.round(3.6 * trajectory.observed["speed_mps"][5:], 2)  # km/h with two decimals
    assert driver_speed["y"][5:] == expected.tolist()
    rpm = next(t for t in spec["data"] if t["yaxis"] == "y4" and t["name"] == "driver")
    assert rpm["y"][:3] == [2000.0, 2001.0, 2002.0]
