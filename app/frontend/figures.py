"""The dashboard's plotly figures, built on the server as JSON and drawn in the browser by ``static/figures.js``.

Every builder takes the read models of the services (the API's figures, nothing computed that the API lacks)
and returns a :class:`Figure`: plotly's JSON of data and layout, the element id it is drawn into, and a
one-line description for screen readers. The page puts the JSON in a ``<script type="application/json">``
block (no inline script under the CSP) and figures.js draws it with the plotly.js the app serves
(app/frontend/plotly_assets.py).

Conventions every figure follows (tests/frontend/test_figures.py checks them):

- leaves have the colours of the badges (:data:`LEAF_COLOURS`, the ``--green``/``--yellow``/``--red``/``--grey``
  variables of static/ecoleaf.css) and, since colour is never the only cue, the badges' symbols in their names
  and markers (● green, ▲ yellow, ■ red, ○ unscored);
- the driver is drawn in ink, the eco-driver in blue, the car ahead dashed grey;
- every axis has a title with its unit in brackets;
- legends sit above the plot area, horizontal, and tick labels are thinned (``nticks``) so that nothing
  overlaps at 390 px.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

LEAF_COLOURS = {"green": "#2e7d32", "yellow": "#b58900", "red": "#c62828", "unscored": "#6b7280"}
LEAF_SYMBOLS = {"green": "●", "yellow": "▲", "red": "■", "unscored": "○"}
LEAF_MARKERS = {"green": "circle", "yellow": "triangle-up", "red": "square", "unscored": "circle-open"}
LEAVES = ("green", "yellow", "red", "unscored")
SCORED_LEAVES = ("green", "yellow", "red")

INK, ECO, LEADER, GRID, PLOT_BG = "#1f2933", "#1565c0", "#8a94a0", "#e3e7eb", "#fafbfc"
FONT = 'system-ui, -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif'

#: the figures' config: no plotly logo, a few modebar buttons, sized by the element (static/dashboard.css)
CONFIG = {
    "displaylogo": False,
    "responsive": True,
    "displayModeBar": "hover",
    "modeBarButtonsToRemove": ["select2d", "lasso2d", "autoScale2d", "toggleSpikelines"],
}


@dataclass(frozen=True)
class Figure:
    """A figure for a page: its element id, plotly's JSON (``{"data", "layout", "config"}``), its height [px]
    and what it shows, in words (the element's ``aria-label``)."""

    element_id: str
    json: str
    height_px: int
    label: str


def leaf_name(leaf: str) -> str:
    """A leaf as the legend names it: its symbol and its word."""
    return f"{LEAF_SYMBOLS[leaf]} {leaf}"


def _layout(height_px: int, **extra: Any) -> dict[str, Any]:
    layout = {
        "height": height_px,
        "margin": {"l": 64, "r": 16, "t": 36, "b": 56},
        "font": {"family": FONT, "size": 13, "color": INK},
        "paper_bgcolor": "#ffffff",
        "plot_bgcolor": PLOT_BG,
        "legend": {"orientation": "h", "x": 0, "xanchor": "left", "y": 1.0, "yanchor": "bottom"},
        "hoverlabel": {"font": {"family": FONT}},
        "template": "none",
    }
    layout.update(extra)
    return layout


def _axis(title: str, **extra: Any) -> dict[str, Any]:
    axis = {
        "title": {"text": title, "standoff": 8},
        "gridcolor": GRID,
        "zerolinecolor": GRID,
        "linecolor": "#b8c1cb",
        "automargin": True,
        "nticks": 8,
    }
    axis.update(extra)
    return axis


def _finish(element_id: str, fig: go.Figure, label: str) -> Figure:
    payload = json.loads(fig.to_json())  # plotly's encoder: numpy arrays, dates, NaN as null
    payload["config"] = CONFIG
    text = json.dumps(payload, separators=(",", ":"))
    # safe inside <script type="application/json">: no "</script>" or "<!--" can be formed
    text = text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
    return Figure(element_id, text, int(fig.layout.height), label)


def _nan(values: Sequence[float | None]) -> np.ndarray:
    return np.array([np.nan if v is None else float(v) for v in values], dtype=float)


# --- leaves over time -----------------------------------------------------------------------------------


def leaf_bars(
    element_id: str,
    labels: Sequence[str],
    counts: dict[str, Sequence[int]],
    *,
    x_title: str,
    label: str,
    height_px: int = 320,
    dates: bool = False,
    tick_text: Sequence[str] | None = None,
    share: Sequence[float | None] | None = None,
) -> Figure:
    """Stacked bars of minutes per leaf for each period: ``labels`` are ISO dates (``dates``: a date axis, one
    bar a day) or category labels such as ISO weeks (shown as ``tick_text`` when given). With ``share``, the
    green share [0–1] of each period as a line on a right-hand axis [%]. The leaves' legend is the page's
    badges (symbol, word, colour) under the figure; each bar's hover names its leaf."""
    fig = go.Figure()
    hover_x = "%{x|%a %d %b %Y}" if dates else "%{x}"
    for leaf in LEAVES:
        fig.add_bar(
            x=list(labels),
            y=list(counts[leaf]),
            name=leaf_name(leaf),
            marker={"color": LEAF_COLOURS[leaf], "line": {"width": 0}},
            hovertemplate=f"{hover_x}: %{{y}} {leaf} minutes<extra>{LEAF_SYMBOLS[leaf]}</extra>",
        )
    if dates:
        x_axis = _axis(x_title, type="date", tickformat="%d %b", nticks=7)
    else:
        x_axis = _axis(x_title, type="category", nticks=12)
        if tick_text is not None:
            x_axis.update(tickmode="array", tickvals=list(labels), ticktext=list(tick_text))
    layout = _layout(
        height_px,
        barmode="stack",
        bargap=0.25,
        showlegend=False,
        margin={"l": 60, "r": 16, "t": 16, "b": 56},
        xaxis=x_axis,
        yaxis=_axis("Minutes [min]", rangemode="tozero", nticks=6),
    )
    if share is not None:
        fig.add_scatter(
            x=list(labels),
            y=[None if s is None else 100.0 * s for s in share],
            name="green share",
            yaxis="y2",
            mode="lines+markers",
            line={"color": INK, "width": 2},
            marker={"symbol": "diamond", "size": 8, "color": INK},
            hovertemplate=f"{hover_x}: %{{y:.0f}} % of the scored minutes green<extra></extra>",
        )
        layout["yaxis2"] = _axis(
            "Green share [%] (line)",
            overlaying="y",
            side="right",
            range=[0, 104],
            tickvals=[0, 25, 50, 75, 100],
            showgrid=False,
        )
        layout["margin"] = {**layout["margin"], "r": 60}
    fig.update_layout(layout)
    return _finish(element_id, fig, label)


# --- a driver's ACC gaps --------------------------------------------------------------------------------


def acc_gaps(element_id: str, rows: Sequence[Any], *, label: str) -> Figure:
    """The driver's calibrated ACC time gap [s] and stand-still gap [m] per trip over time: median with the
    quartiles as error bars. ``rows`` are the driver profile's ``acc_trips`` (``started_at``, ``time_gap_s``,
    ``standstill_gap_m`` as GapStats)."""
    fig = make_subplots(rows=2, cols=1, shared_xaxes=True, vertical_spacing=0.12)
    when = [r.started_at.isoformat() if r.started_at is not None else None for r in rows]
    for row, (attr, unit, colour) in enumerate(
        (("time_gap_s", "s", INK), ("standstill_gap_m", "m", ECO)), start=1
    ):
        stats = [getattr(r, attr) for r in rows]
        median = _nan([s.median for s in stats])
        fig.add_scatter(
            x=when,
            y=median,
            mode="lines+markers",
            name="time gap" if row == 1 else "stand-still gap",
            line={"color": colour, "width": 1.5},
            marker={"size": 7, "color": colour},
            error_y={
                "type": "data",
                "symmetric": False,
                "array": _nan([s.q75 for s in stats]) - median,
                "arrayminus": median - _nan([s.q25 for s in stats]),
                "color": colour,
                "thickness": 1,
                "width": 3,
            },
            customdata=[s.windows for s in stats],
            hovertemplate=f"%{{x|%d %b %H:%M}}: %{{y:.2f}} {unit} (%{{customdata}} windows)<extra></extra>",
            row=row,
            col=1,
        )
    fig.update_layout(
        _layout(420, showlegend=False, margin={"l": 64, "r": 16, "t": 16, "b": 56}),
        xaxis=_axis("", type="date", showticklabels=False),
        xaxis2=_axis("Trip start [UTC]", type="date", nticks=6),
        yaxis=_axis("Time gap [s]", rangemode="tozero", nticks=5),
        yaxis2=_axis("Stand-still gap [m]", rangemode="tozero", nticks=5),
    )
    fig.layout.xaxis.title = None
    return _finish(element_id, fig, label)


# --- one trip -------------------------------------------------------------------------------------------

#: rows of the trip plot: (title with unit, [(series, label, colour, dash)], scale from SI)
_TRIP_ROWS = (
    (
        "Speed [km/h]",
        (
            ("observed", "speed_mps", "driver"),
            ("eco", "speed_mps", "eco-driver"),
            ("observed", "leader_speed_mps", "car ahead"),
        ),
        3.6,
    ),
    ("Gap ahead [m]", (("observed", "gap_m", "driver"), ("eco", "gap_m", "eco-driver")), 1.0),
    (
        "Pedal [%]",
        (("observed", "gas_pedal_pct", "driver"), ("eco", "throttle_pct", "eco-driver")),
        1.0,
    ),
    ("RPM [1/min]", (("observed", "rpm", "driver"), ("eco", "rpm", "eco-driver")), 1.0),
    (
        "Fuel rate [l/h]",
        (("observed", "fuel_rate_lps", "driver"), ("eco", "fuel_rate_lps", "eco-driver")),
        3600.0,
    ),
)
_STYLE = {"driver": (INK, "solid", 1.6), "eco-driver": (ECO, "solid", 1.6), "car ahead": (LEADER, "dot", 1.4)}
ROW_HEIGHT_PX = 150
MARKER_EVERY_S = 5.0
"""The GPS track's leaf markers are this far apart [s] (the line joins every position)."""


def _has(values: np.ndarray | None) -> bool:
    return values is not None and bool(np.isfinite(values).any())


def trip_signals(element_id: str, trajectory: Any, *, label: str) -> Figure | None:
    """Linked plots (one shared time axis [min]) of the driver's speed, the car ahead's speed, gap, pedal, RPM
    and fuel rate with the eco-driver's simulated ones overlaid; rows without any data are left out (a trip
    without radar has no gap row). ``trajectory`` is :class:`app.services.trajectories.Trajectory`. The pedal
    row shows the throttle when the trace has no accelerator pedal. None when no row has data."""
    observed, eco = trajectory.observed, trajectory.eco or {}
    sources = {"observed": observed, "eco": eco}
    pedal_title = "Pedal [%]"
    if "gas_pedal_pct" not in observed and "throttle_pct" in observed:
        observed = {**observed, "gas_pedal_pct": observed["throttle_pct"]}
        sources["observed"] = observed
        pedal_title = "Throttle [%]"
    rows = []
    for title, series, scale in _TRIP_ROWS:
        present = [(src, name, who) for src, name, who in series if _has(sources[src].get(name))]
        if any(src == "observed" for src, _, _ in present):
            rows.append((pedal_title if title == "Pedal [%]" else title, present, scale))
    if not rows:
        return None
    minutes = np.asarray(trajectory.t_s, dtype=float) / 60.0
    fig = make_subplots(rows=len(rows), cols=1, shared_xaxes=True, vertical_spacing=0.035)
    shown: set[str] = set()
    for i, (title, present, scale) in enumerate(rows, start=1):
        unit = title[title.index("[") + 1 : -1]
        for src, name, who in present:
            colour, dash, width = _STYLE[who]
            fig.add_scatter(
                x=minutes,
                y=sources[src][name] * scale,
                mode="lines",
                name=who,
                legendgroup=who,
                showlegend=who not in shown,
                line={"color": colour, "dash": dash, "width": width},
                hovertemplate=f"{who}: %{{y:.1f}} {unit}<extra></extra>",
                row=i,
                col=1,
            )
            shown.add(who)
    height = 70 + ROW_HEIGHT_PX * len(rows)
    layout = _layout(height, hovermode="x unified", margin={"l": 70, "r": 16, "t": 36, "b": 52})
    for i, (title, _, _) in enumerate(rows, start=1):
        suffix = "" if i == 1 else str(i)
        last = i == len(rows)
        layout[f"xaxis{suffix}"] = _axis(
            "Trip time [min]" if last else "", showticklabels=last, nticks=12, spikemode="across"
        )
        layout[f"yaxis{suffix}"] = _axis(title, nticks=4) | {
            "title": {"text": title, "standoff": 6, "font": {"size": 12}}
        }
    fig.update_layout(layout)
    for i in range(1, len(rows)):  # only the bottom axis says what x is
        fig.layout[f"xaxis{'' if i == 1 else i}"].title = None
    return _finish(element_id, fig, label)


def gps_track(element_id: str, trajectory: Any, minutes: Sequence[Any], *, label: str) -> Figure | None:
    """The trip's GPS track, longitude against latitude on a neutral background (no map tiles), a marker every
    :data:`MARKER_EVERY_S` coloured and shaped by its minute's leaf; equal scales east and north. None without a
    position."""
    lat = trajectory.observed.get("lat_deg")
    lon = trajectory.observed.get("lon_deg")
    if not (_has(lat) and _has(lon)):
        return None
    t = np.asarray(trajectory.t_s, dtype=float)
    leaf = np.full(t.shape, "unscored", dtype=object)
    minute_no = np.full(t.shape, -1, dtype=int)
    for m in minutes:
        end = (m.explanation or {}).get("t_end_s") or (m.t_start_s + 60.0)
        inside = (t >= m.t_start_s) & (t < end)
        leaf[inside] = m.leaf if m.leaf in LEAF_COLOURS else "unscored"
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
    every = max(1, round(MARKER_EVERY_S / float(trajectory.step_s)))
    thinned = np.arange(t.size) % every == 0
    for name in LEAVES:
        pick = ok & (leaf == name) & thinned
        if not pick.any():
            continue
        fig.add_scatter(
            x=lon[pick],
            y=lat[pick],
            mode="markers",
            name=leaf_name(name),
            marker={
                "symbol": LEAF_MARKERS[name],
                "size": 8,
                "color": LEAF_COLOURS[name],
                # a white rim on the filled symbols; the open circle (unscored) is its line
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
            marker={"symbol": symbol, "size": 13, "color": INK, "line": {"width": 1, "color": "#ffffff"}},
            hovertemplate=f"{text}<extra></extra>",
        )
    mean_lat = float(np.nanmean(lat[ok]))
    fig.update_layout(
        _layout(420, margin={"l": 72, "r": 16, "t": 36, "b": 56}),
        xaxis=_axis("Longitude [°E]", nticks=6, tickformat=".3f"),
        yaxis=_axis(
            "Latitude [°N]",
            nticks=6,
            tickformat=".3f",
            scaleanchor="x",
            scaleratio=1.0 / max(math.cos(math.radians(mean_lat)), 0.05),
        ),
    )
    return _finish(element_id, fig, label)
