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

import base64
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson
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
    payload = orjson.loads(fig.to_json())  # plotly's encoder: numpy arrays, dates, NaN as null
    return _finish_spec(element_id, payload["data"], payload["layout"], label)


def _finish_spec(element_id: str, data: list[dict], layout: dict[str, Any], label: str) -> Figure:
    """A figure from plotly.js's own JSON (``data``, ``layout``: plain lists, numbers and numpy arrays; NaN and
    infinities are null): what :func:`_finish` makes of a ``go.Figure``, without plotly.py's validation (large
    figures are built this way: the trip's signals took 0.2 s of CPU through graph objects)."""
    payload = {"data": data, "layout": layout, "config": CONFIG}
    text = orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS)
    # safe inside <script type="application/json">: no "</script>" or "<!--" can be formed
    text = text.replace(b"<", b"\\u003c").replace(b">", b"\\u003e").replace(b"&", b"\\u0026")
    return Figure(element_id, text.decode(), int(layout["height"]), label)


def _values(values: np.ndarray, decimals: int) -> np.ndarray:
    """``values`` rounded to ``decimals``, for :func:`_finish_spec`: a JSON list where NaN and infinities are
    null (a gap in the line)."""
    return np.round(np.asarray(values, dtype=float), decimals)


def _typed(values: np.ndarray) -> dict[str, str] | list:
    """``values`` as float64 in plotly.js's typed-array spec (base64 of the bytes; a 2-d array with its shape):
    what plotly.py sends for a numpy array."""
    array = np.ascontiguousarray(values, dtype="<f8")
    if array.size == 0:
        return []
    spec = {"dtype": "f8", "bdata": base64.b64encode(array).decode("ascii")}
    if array.ndim > 1:
        spec["shape"] = str(array.shape)[1:-1]
    return spec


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
    hover_x = "%{x|%a %d %b %Y}" if dates else "%{x}"
    x = list(labels)
    data: list[dict[str, Any]] = [
        {
            "type": "bar",
            "x": x,
            "y": [int(c) for c in counts[leaf]],
            "name": leaf_name(leaf),
            "marker": {"color": LEAF_COLOURS[leaf], "line": {"width": 0}},
            "hovertemplate": f"{hover_x}: %{{y}} {leaf} minutes<extra>{LEAF_SYMBOLS[leaf]}</extra>",
        }
        for leaf in LEAVES
    ]
    if dates:
        x_axis = _axis(x_title, type="date", tickformat="%d %b", nticks=7)
    else:
        x_axis = _axis(x_title, type="category", nticks=12)
        if tick_text is not None:
            x_axis.update(tickmode="array", tickvals=x, ticktext=list(tick_text))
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
        data.append(
            {
                "type": "scatter",
                "x": x,
                "y": [None if s is None else 100.0 * s for s in share],
                "name": "green share",
                "yaxis": "y2",
                "mode": "lines+markers",
                "line": {"color": INK, "width": 2},
                "marker": {"symbol": "diamond", "size": 8, "color": INK},
                "hovertemplate": f"{hover_x}: %{{y:.0f}} % of the scored minutes green<extra></extra>",
            }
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
    return _finish_spec(element_id, data, layout, label)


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
TRIP_ECO_COLUMNS = tuple(
    dict.fromkeys(name for _, series, _ in _TRIP_ROWS for src, name, _ in series if src == "eco")
)
"""The eco-driver's signals :func:`trip_signals` plots (what the trip page reads of the eco trajectory)."""
_STYLE = {"driver": (INK, "solid", 1.6), "eco-driver": (ECO, "solid", 1.6), "car ahead": (LEADER, "dot", 1.4)}
ROW_HEIGHT_PX = 150
#: decimals the trip's signals are sent with, by unit (finer than a pixel of their rows, a third of the bytes)
_TRIP_DECIMALS = {"km/h": 2, "m": 2, "%": 1, "1/min": 0, "l/h": 3}
MARKER_EVERY_S = 5.0
"""The GPS track's leaf markers are this far apart [s] (the line joins every position)."""


def _has(values: np.ndarray | None) -> bool:
    return values is not None and bool(np.isfinite(values).any())


#: the eco car's signals that are its simulated engine's, not the driver's pedal and gear (``eco_engine``)
ECO_ENGINE_SIGNALS = frozenset({"throttle_pct", "rpm"})


def trip_signals(element_id: str, trajectory: Any, *, label: str, eco_engine: bool = True) -> Figure | None:
    """Linked plots (one shared time axis [min]) of the driver's speed, the car ahead's speed, gap, pedal, RPM
    and fuel rate with the eco-driver's simulated ones overlaid; rows without any data are left out (a trip
    without radar has no gap row). ``trajectory`` is :class:`app.services.trajectories.Trajectory`. The pedal
    row shows the throttle when the trace has no accelerator pedal. None when no row has data.

    ``eco_engine`` False leaves out the eco car's throttle and RPM (``ECO_ENGINE_SIGNALS``): with a vehicle
    calibration the eco car burns by its speed alone, and its throttle (its controller's, on the profile's torque
    map) and engine speed (the profile's shift schedule) say nothing of how the driver's pedal and gear compare."""
    observed, eco = trajectory.observed, trajectory.eco or {}
    if not eco_engine:
        eco = {k: v for k, v in eco.items() if k not in ECO_ENGINE_SIGNALS}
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
    t_min = np.asarray(trajectory.t_s, dtype=float) / 60.0
    step_min = float(trajectory.step_s) / 60.0
    # the bins are evenly spaced: x as start and step (plotly's x0/dx), not a copy of the clock per line
    regular = t_min.size < 2 or bool(np.allclose(np.diff(t_min), step_min, rtol=1e-6, atol=1e-9))
    x = (
        {"x0": float(t_min[0]) if t_min.size else 0.0, "dx": step_min}
        if regular
        else {"x": _values(t_min, 4)}
    )
    n, spacing = len(rows), 0.035
    share = (1.0 - spacing * (n - 1)) / n  # each row's height on the paper, as make_subplots lays them out
    data: list[dict[str, Any]] = []
    shown: set[str] = set()
    for i, (title, present, scale) in enumerate(rows, start=1):
        unit = title[title.index("[") + 1 : -1]
        suffix = "" if i == 1 else str(i)
        for src, name, who in present:
            colour, dash, width = _STYLE[who]
            data.append(
                {
                    "type": "scatter",
                    **x,
                    "y": _values(sources[src][name] * scale, _TRIP_DECIMALS[unit]),
                    "mode": "lines",
                    "name": who,
                    "legendgroup": who,
                    "showlegend": who not in shown,
                    "line": {"color": colour, "dash": dash, "width": width},
                    "hovertemplate": f"{who}: %{{y:.1f}} {unit}<extra></extra>",
                    "xaxis": f"x{suffix}",
                    "yaxis": f"y{suffix}",
                }
            )
            shown.add(who)
    layout = _layout(
        70 + ROW_HEIGHT_PX * n, hovermode="x unified", margin={"l": 70, "r": 16, "t": 36, "b": 52}
    )
    layout.pop("template")  # plotly.py's "none": plotly.js draws no template when there is none
    for i, (title, _, _) in enumerate(rows, start=1):
        suffix = "" if i == 1 else str(i)
        last = i == n
        top = 1.0 - (i - 1) * (share + spacing)
        layout[f"xaxis{suffix}"] = _axis(
            "Trip time [min]" if last else "", showticklabels=last, nticks=12, spikemode="across"
        ) | {"anchor": f"y{suffix}", "domain": [0.0, 1.0]}
        if not last:  # one shared time axis: every row follows the bottom one; only it says what x is
            layout[f"xaxis{suffix}"] |= {"matches": f"x{n}", "title": None}
        layout[f"yaxis{suffix}"] = _axis(title, nticks=4) | {
            "title": {"text": title, "standoff": 6, "font": {"size": 12}},
            "anchor": f"x{suffix}",
            "domain": [max(top - share, 0.0), min(top, 1.0)],
        }
    return _finish_spec(element_id, data, layout, label)


def gps_track(element_id: str, trajectory: Any, minutes: Sequence[Any], *, label: str) -> Figure | None:
    """The trip's GPS track, longitude against latitude on a neutral background (no map tiles), a marker every
    :data:`MARKER_EVERY_S` coloured and shaped by its minute's leaf; equal scales east and north. None without a
    position."""
    lat = trajectory.observed.get("lat_deg")
    lon = trajectory.observed.get("lon_deg")
    if not (_has(lat) and _has(lon)):
        return None
    t = np.asarray(trajectory.t_s, dtype=float)
    unscored = LEAVES.index("unscored")
    leaf = np.full(t.shape, unscored, dtype=np.int8)  # index in LEAVES of each bin's minute's leaf
    minute_no = np.full(t.shape, -1, dtype=int)
    spans = [
        (float(m.t_start_s), float((m.explanation or {}).get("t_end_s") or (m.t_start_s + 60.0)), m)
        for m in minutes
    ]
    # the bins' clock runs forward: a minute's bins [start, end) are one slice (searchsorted), later minutes
    # overwriting earlier ones as the masks did
    ordered = bool(np.all(t[1:] >= t[:-1])) and all(not (math.isnan(a) or math.isnan(b)) for a, b, _ in spans)
    if ordered:
        los = np.searchsorted(t, [a for a, _, _ in spans], side="left").tolist()
        his = np.searchsorted(t, [b for _, b, _ in spans], side="left").tolist()
    for i, (start, end, m) in enumerate(spans):
        inside = slice(los[i], his[i]) if ordered else (t >= start) & (t < end)
        leaf[inside] = LEAVES.index(m.leaf) if m.leaf in LEAF_COLOURS else unscored
        minute_no[inside] = m.minute_index
    ok = np.isfinite(lat) & np.isfinite(lon)
    # a plain spec (plotly.py's validation of a go.Figure cost a quarter of the trip page); positions as
    # plotly.py sends numpy arrays: float64 typed arrays
    data: list[dict[str, Any]] = [
        {
            "type": "scatter",
            "x": _typed(lon[ok]),
            "y": _typed(lat[ok]),
            "mode": "lines",
            "line": {"color": "#c3cad2", "width": 2},
            "hoverinfo": "skip",
            "showlegend": False,
        }
    ]
    every = max(1, round(MARKER_EVERY_S / float(trajectory.step_s)))
    thinned = np.arange(t.size) % every == 0
    for code, name in enumerate(LEAVES):
        pick = ok & (leaf == code) & thinned
        if not pick.any():
            continue
        data.append(
            {
                "type": "scatter",
                "x": _typed(lon[pick]),
                "y": _typed(lat[pick]),
                "mode": "markers",
                "name": leaf_name(name),
                "marker": {
                    "symbol": LEAF_MARKERS[name],
                    "size": 8,
                    "color": LEAF_COLOURS[name],
                    # a white rim on the filled symbols; the open circle (unscored) is its line
                    "line": {"width": 2} if name == "unscored" else {"width": 1, "color": "#ffffff"},
                },
                "customdata": _typed(np.stack([minute_no[pick], t[pick] / 60.0], axis=1)),
                "hovertemplate": f"minute %{{customdata[0]}} ({name}), %{{customdata[1]:.1f}} min<extra></extra>",
            }
        )
    first, last = np.flatnonzero(ok)[[0, -1]]
    for index, text, symbol in ((first, "start", "star"), (last, "end", "x")):
        data.append(
            {
                "type": "scatter",
                "x": [float(lon[index])],
                "y": [float(lat[index])],
                "mode": "markers",
                "name": text,
                "marker": {
                    "symbol": symbol,
                    "size": 13,
                    "color": INK,
                    "line": {"width": 1, "color": "#ffffff"},
                },
                "hovertemplate": f"{text}<extra></extra>",
            }
        )
    mean_lat = float(np.nanmean(lat[ok]))
    layout = _layout(
        420,
        margin={"l": 72, "r": 16, "t": 36, "b": 56},
        xaxis=_axis("Longitude [°E]", nticks=6, tickformat=".3f"),
        yaxis=_axis(
            "Latitude [°N]",
            nticks=6,
            tickformat=".3f",
            scaleanchor="x",
            scaleratio=1.0 / max(math.cos(math.radians(mean_lat)), 0.05),
        ),
    )
    layout.pop("template")  # plotly.py's "none": plotly.js draws no template when there is none
    return _finish_spec(element_id, data, layout, label)


# --- a fuel model's diagnostics (thesis Figs. 18–21) ---------------------------------------------------

#: the fuel-model page's two groups: (key, name in the legend, colour, dash); never colour alone
FIT_GROUPS = (
    ("calibration", "calibration drivers", INK, "solid"),
    ("control", "control drivers", ECO, "dash"),
)


def residual_histogram(element_id: str, histogram: dict, *, unit: str, label: str) -> Figure | None:
    """Bars of the stored histogram of the marginal residuals y − Xβ̂ [``unit``] (the report's
    ``diagnostics.residual_histogram``: ``edges``, one more than ``counts``). None without rows."""
    edges, counts = list(histogram.get("edges") or ()), list(histogram.get("counts") or ())
    if not counts or len(edges) != len(counts) + 1:
        return None
    centres = [(a + b) / 2.0 for a, b in itertools.pairwise(edges)]
    widths = [b - a for a, b in itertools.pairwise(edges)]
    fig = go.Figure()
    fig.add_bar(
        x=centres,
        y=counts,
        width=widths,
        name="rows",
        marker={"color": "#90a4ae", "line": {"width": 1, "color": "#ffffff"}},
        customdata=np.stack([edges[:-1], edges[1:]], axis=1),
        hovertemplate=f"%{{customdata[0]:.2f}} to %{{customdata[1]:.2f}} {unit}: %{{y}} rows<extra></extra>",
    )
    fig.update_layout(
        _layout(340, showlegend=False, bargap=0, margin={"l": 64, "r": 16, "t": 16, "b": 56}),
        xaxis=_axis(f"Marginal residual y − Xβ̂ [{unit}]"),
        yaxis=_axis("Rows [count]", rangemode="tozero", nticks=6),
        shapes=[
            {
                "type": "line",
                "xref": "x",
                "yref": "paper",
                "x0": 0,
                "x1": 0,
                "y0": 0,
                "y1": 1,
                "line": {"color": INK, "width": 1, "dash": "dot"},
            }
        ],
    )
    return _finish(element_id, fig, label)


def residuals_vs_fitted(element_id: str, scatter: dict, *, unit: str, label: str) -> Figure | None:
    """The stored sample of (conditional fitted value Xβ̂ + Zb̂, conditional residual) pairs [``unit``] (the
    report's ``diagnostics.residuals_vs_fitted``) as points around the zero line. None without points."""
    fitted, residual = list(scatter.get("fitted") or ()), list(scatter.get("residual") or ())
    if not fitted or len(fitted) != len(residual):
        return None
    fig = go.Figure()
    fig.add_scatter(
        x=_nan(fitted),
        y=_nan(residual),
        mode="markers",
        name="rows",
        marker={"size": 4, "color": "rgba(31, 41, 51, 0.35)", "line": {"width": 0}},
        hovertemplate=f"fitted %{{x:.2f}} {unit}, residual %{{y:.2f}} {unit}<extra></extra>",
    )
    fig.update_layout(
        _layout(340, showlegend=False, margin={"l": 64, "r": 16, "t": 16, "b": 56}),
        xaxis=_axis(f"Conditional fitted value Xβ̂ + Zb̂ [{unit}]"),
        yaxis=_axis(f"Conditional residual [{unit}]", nticks=6, zeroline=True, zerolinecolor=INK),
    )
    return _finish(element_id, fig, label)


def error_ecmf(
    element_id: str,
    ecmfs: dict,
    *,
    x_title: str,
    threshold: float,
    x_max: float,
    label: str,
    markers: bool = False,
) -> Figure | None:
    """The ECMF of an error (a share [-], drawn in %) for the calibration and the control drivers as steps, from
    the report's ``diagnostics.ecmf.err_inst`` or ``.err_aggr`` (``x``, ``p``, ``n`` per group), with the
    thesis's threshold as a dotted vertical line. The x axis ends at ``x_max`` [-] (ERR_inst has a long tail
    where FM is near zero); values beyond it are in the hover of the last step. With ``markers`` each value is
    also a marker (● calibration, ■ control: for a few drivers). None without values."""
    if not any((ecmfs.get(key) or {}).get("x") for key, *_ in FIT_GROUPS):
        return None
    fig = go.Figure()
    for key, name, colour, dash in FIT_GROUPS:
        group = ecmfs.get(key) or {}
        x, p = list(group.get("x") or ()), list(group.get("p") or ())
        if not x:
            continue
        fig.add_scatter(
            x=[0.0] + [100.0 * v for v in x],
            y=[0.0] + [100.0 * v for v in p],
            mode="lines+markers" if markers else "lines",
            line={"shape": "hv", "color": colour, "dash": dash, "width": 2},
            marker={
                "symbol": "circle" if key == "calibration" else "square",
                "size": [0] + [7] * len(x),
                "color": colour,
            },
            name=f"{name} (n = {group.get('n', len(x))})",
            hovertemplate=f"{name}: %{{y:.0f}} % at or below %{{x:.1f}} %<extra></extra>",
        )
    fig.update_layout(
        _layout(340, margin={"l": 64, "r": 16, "t": 44, "b": 56}),
        xaxis=_axis(x_title, range=[0.0, 100.0 * x_max], rangemode="tozero"),
        yaxis=_axis("Share at or below [%]", range=[0, 102], tickvals=[0, 20, 40, 60, 80, 100]),
        shapes=[
            {
                "type": "line",
                "xref": "x",
                "yref": "paper",
                "x0": 100.0 * threshold,
                "x1": 100.0 * threshold,
                "y0": 0,
                "y1": 1,
                "line": {"color": LEAF_COLOURS["red"], "width": 1.5, "dash": "dot"},
            }
        ],
        annotations=[
            {
                "x": 100.0 * threshold,
                "xref": "x",
                "y": 0.04,
                "yref": "paper",
                "text": f"{100.0 * threshold:.0f} %",
                "showarrow": False,
                "xanchor": "left",
                "xshift": 4,
                "font": {"size": 12, "color": LEAF_COLOURS["red"]},
            }
        ],
    )
    return _finish(element_id, fig, label)


# --- PEMS validation (thesis figs. 12–14) ----------------------------------------------------------------

#: the two instruments: OBD in ink, PEMS in blue (bars also patterned: colour is never the only cue)
PEMS_OBD, PEMS_PEMS = INK, ECO
#: one style per slot length of fig. 13: colour, marker, dash (the thesis's 3-min compromise drawn thicker)
_SLOT_STYLES = (
    ("#7b6fb0", "circle", "dot"),
    ("#3b528b", "square", "dash"),
    ("#21918c", "diamond", "dashdot"),
    ("#1f2933", "triangle-up", "solid"),
    ("#b35806", "cross", "longdash"),
    ("#7f2704", "x", "solid"),
)
#: fig. 14's error classes: colour (green … red, as the thesis's bars) and a bar pattern each
_ERROR_CLASS_STYLES = (("#2e7d32", ""), ("#b58900", "/"), ("#e65100", "x"), ("#c62828", "."))


def slot_words(slot_s: float) -> str:
    """A slot length as the thesis names it: ``30 s``, ``3 min``."""
    return f"{slot_s:g} s" if slot_s < 60 else f"{slot_s / 60:g} min"


def error_class_words(low: float | None, high: float | None) -> str:
    """An error class of fig. 14 as ``0–4 %`` or ``≥ 12 %`` (edges as fractions, None: no upper edge)."""
    lo = 100.0 * (low or 0.0)
    return f"≥ {lo:g} %" if high is None or not math.isfinite(high) else f"{lo:g}–{100.0 * high:g} %"


def rpm_band_words(low: float, high: float | None) -> str:
    """An RPM band of fig. 14 (in rpm): ``< 1000 (idle)``, ``1000–1500``, ``≥ 2000``."""
    if high is None or not math.isfinite(high):
        return f"≥ {low:g}"
    if low <= 0:
        return f"< {high:g}" + (" (idle)" if high <= 1000 else "")
    return f"{low:g}–{high:g}"


def _hatched(colour: str, pattern: str) -> dict[str, Any]:
    """A bar marker of ``colour`` with a white hatch ``pattern`` over it ("" none): colour is never the only cue."""
    return {
        "color": colour,
        "line": {"width": 0},
        "pattern": {
            "shape": pattern,
            "fillmode": "overlay",
            "fgcolor": "#ffffff",
            "fgopacity": 0.55,
            "size": 7,
        },
    }


def pems_litres(
    element_id: str,
    labels: Sequence[str],
    obd_l: Sequence[float],
    pems_l: Sequence[float],
    *,
    x_title: str,
    label: str,
    fc_diff: Sequence[float | None] | None = None,
    height_px: int = 340,
) -> Figure:
    """Fig. 12: OBD against PEMS fuel [l] side by side for each of ``labels`` (a vehicle's trips, or one trip's
    slots), and with ``fc_diff`` (eq. 36 [-]) the percentage difference as diamonds on a right-hand axis [%]."""
    fig = go.Figure()
    x = list(labels)
    for name, values, colour, pattern in (
        ("OBD fuel", obd_l, PEMS_OBD, ""),
        ("PEMS fuel (carbon balance)", pems_l, PEMS_PEMS, "/"),
    ):
        fig.add_bar(
            x=x,
            y=[float(v) for v in values],
            name=name,
            marker=_hatched(colour, pattern),
            hovertemplate=f"%{{x}}: %{{y:.3f}} l<extra>{name}</extra>",
        )
    layout = _layout(
        height_px,
        barmode="group",
        bargap=0.3,
        bargroupgap=0.05,
        margin={"l": 64, "r": 16, "t": 36, "b": 56},
        xaxis=_axis(x_title, type="category", nticks=14),
        yaxis=_axis("Fuel [l]", rangemode="tozero", nticks=6),
    )
    if fc_diff is not None:
        fig.add_scatter(
            x=x,
            y=[None if d is None else 100.0 * d for d in fc_diff],
            name="FC_diff (eq. 36)",
            yaxis="y2",
            mode="markers",
            marker={
                "symbol": "diamond",
                "size": 11,
                "color": "#b35806",
                "line": {"width": 1, "color": "#fff"},
            },
            hovertemplate="%{x}: FC_diff %{y:.2f} %<extra></extra>",
        )
        top = max([100.0 * d for d in fc_diff if d is not None] + [4.0])
        layout["yaxis2"] = _axis(
            "FC_diff [%] (diamonds)",
            tickformat=".1f",
            overlaying="y",
            side="right",
            range=[0, 1.15 * top],
            rangemode="tozero",
            showgrid=False,
            nticks=5,
        )
        layout["margin"] = {**layout["margin"], "r": 64}
    fig.update_layout(layout)
    return _finish(element_id, fig, label)


def pems_ecmf(
    element_id: str,
    slots: Sequence[tuple[float, Sequence[float]]],
    *,
    label: str,
    threshold: float | None = 0.08,
    quantile: float | None = 0.9,
    height_px: int = 380,
) -> Figure:
    """Fig. 13: the empirical cumulative mass function of the slot errors, one step line per slot length.

    ``slots`` are (slot length [s], its slots' errors [-]); x is the error [%], y the share of slots with at
    most that error [%]. Dotted guides at 4 % and the ``threshold``, and at the verdict's ``quantile``."""
    fig = go.Figure()
    top = 0.0
    for k, (slot_s, errors) in enumerate(slots):
        e = np.sort(np.asarray([v for v in errors if v is not None], dtype=float))
        if e.size == 0:
            continue
        ecmf = np.searchsorted(e, e, side="right") / e.size  # statsmodels' ECDF at each error
        colour, symbol, dash = _SLOT_STYLES[k % len(_SLOT_STYLES)]
        name = f"{slot_words(slot_s)} (n = {e.size})"
        fig.add_scatter(
            x=np.concatenate([[0.0], 100.0 * e]),
            y=np.concatenate([[0.0], 100.0 * ecmf]),
            mode="lines+markers",
            line={"shape": "hv", "color": colour, "dash": dash, "width": 3 if slot_s == 180 else 1.8},
            marker={"symbol": symbol, "size": 6, "color": colour},
            name=name,
            hovertemplate=f"{slot_words(slot_s)} slots: %{{y:.0f}} % with an error ≤ %{{x:.2f}} %<extra></extra>",
        )
        top = max(top, float(100.0 * e[-1]))
    guides = [
        ("x", 4.0, "4 %"),
        *(() if threshold is None else (("x", 100.0 * threshold, f"{100.0 * threshold:g} %"),)),
        *(() if quantile is None else (("y", 100.0 * quantile, f"{100.0 * quantile:g} % of slots"),)),
    ]
    shapes, notes = [], []
    for axis, value, text in guides:
        if axis == "x":
            shapes.append(
                {"type": "line", "xref": "x", "yref": "paper", "x0": value, "x1": value, "y0": 0, "y1": 1}
            )
            notes.append(
                {"x": value, "y": 0.02, "xref": "x", "yref": "paper", "yanchor": "bottom", "xanchor": "left"}
            )
        else:
            shapes.append(
                {"type": "line", "xref": "paper", "yref": "y", "x0": 0, "x1": 1, "y0": value, "y1": value}
            )
            notes.append(
                {"x": 1.0, "y": value, "xref": "paper", "yref": "y", "yanchor": "bottom", "xanchor": "right"}
            )
        shapes[-1]["line"] = {"color": LEADER, "width": 1, "dash": "dot"}
        notes[-1].update(text=text, showarrow=False, font={"size": 11, "color": "#4b5563"})
    fig.update_layout(
        _layout(height_px, shapes=shapes, annotations=notes, hovermode="closest"),
        xaxis=_axis(
            "Slot error |OBD − PEMS| / PEMS [%]",
            range=[0, max(1.05 * top, 1.1 * 100.0 * (threshold or 0.04), 5.0)],
            nticks=10,
        ),
        yaxis=_axis(
            "Slots with at most that error, ECMF [%]", range=[0, 102], tickvals=[0, 25, 50, 75, 90, 100]
        ),
    )
    return _finish(element_id, fig, label)


def pems_rpm_bands(
    element_id: str, bands: Sequence[dict[str, Any]], *, slot_s: float, label: str, height_px: int = 360
) -> Figure:
    """Fig. 14: for each band of the slots' median RPM, the share of its ``slot_s`` slots in each error class
    (the empirical probability mass function, stacked to 100 %), green for small errors to red for large ones,
    each class with its own bar pattern too. ``bands`` are the API's ``rpm_bands`` (``rpm_low``, ``rpm_high``,
    ``n``, ``pmf``, ``error_edges``)."""
    fig = go.Figure()
    x = [f"{rpm_band_words(b['rpm_low'], b['rpm_high'])}<br>n = {b['n']}" for b in bands]
    edges = list(bands[0]["error_edges"]) if bands else []
    for k in range(max(len(edges) - 1, 0)):
        colour, pattern = _ERROR_CLASS_STYLES[min(k, len(_ERROR_CLASS_STYLES) - 1)]
        name = f"error {error_class_words(edges[k], edges[k + 1])}"
        fig.add_bar(
            x=x,
            y=[None if b["pmf"][k] is None else 100.0 * b["pmf"][k] for b in bands],
            name=name,
            marker=_hatched(colour, pattern),
            hovertemplate=f"%{{x}}: %{{y:.0f}} % of the slots with an {name}<extra></extra>",
        )
    fig.update_layout(
        _layout(height_px, barmode="stack", bargap=0.35, margin={"l": 64, "r": 16, "t": 36, "b": 72}),
        legend={
            "orientation": "h",
            "x": 0,
            "xanchor": "left",
            "y": 1.0,
            "yanchor": "bottom",
            "traceorder": "normal",
        },
        xaxis=_axis(
            f"Median engine speed of the {slot_words(slot_s)} slot [rpm]", type="category", tickangle=0
        ),
        yaxis=_axis("Share of the band's slots, EPMF [%]", range=[0, 102], tickvals=[0, 25, 50, 75, 100]),
    )
    return _finish(element_id, fig, label)
