// Draws the figures the server built (app/frontend/figures.py) with plotly.js, and links a trip's minute strip
// to its plots. A figure is an element with data-figure="<id of a <script type=application/json> block>"
// holding {data, layout, config}. Static file: the Content-Security-Policy allows no inline script.
"use strict";
(function () {
  const drawn = {};

  function draw(el) {
    const block = document.getElementById(el.dataset.figure);
    if (!block || typeof Plotly === "undefined") return Promise.resolve(null);
    const spec = JSON.parse(block.textContent);
    return Plotly.newPlot(el, spec.data, spec.layout, spec.config).then(function () {
      drawn[el.id] = el;
      el.classList.add("is-drawn");
      return el;
    });
  }

  // ---- a trip's minutes: the strip, the details, the plots ----
  const minutesBlock = document.getElementById("trip-minutes");
  const minutes = minutesBlock ? JSON.parse(minutesBlock.textContent) : [];

  function minuteAt(tSeconds) {
    for (const m of minutes) {
      if (tSeconds >= m.t_start_s && tSeconds < m.t_end_s) return m;
    }
    return null;
  }

  function highlight(m) {
    const plot = drawn["trip-signals"];
    if (!plot) return;
    const shapes = m ? [{
      type: "rect", xref: "x", yref: "paper", x0: m.t_start_s / 60, x1: m.t_end_s / 60, y0: 0, y1: 1,
      fillcolor: "rgba(21, 101, 192, 0.12)", line: {width: 1, color: "rgba(21, 101, 192, 0.6)"}, layer: "below",
    }] : [];
    Plotly.relayout(plot, {shapes: shapes});
  }

  function select(index) {
    const m = minutes.find(function (item) { return item.index === index; }) || null;
    document.querySelectorAll(".minute-cell.is-selected, .minute-detail.is-selected").forEach(function (el) {
      el.classList.remove("is-selected");
    });
    const hint = document.getElementById("minute-hint");
    if (m) {
      const cell = document.querySelector('.minute-cell[data-minute="' + index + '"]');
      const detail = document.getElementById("minute-" + index);
      if (cell) { cell.classList.add("is-selected"); cell.setAttribute("aria-current", "true"); }
      if (detail) detail.classList.add("is-selected");
      if (hint) hint.hidden = true;
    } else if (hint) {
      hint.hidden = false;
    }
    document.querySelectorAll(".minute-cell[aria-current]").forEach(function (el) {
      if (!m || el.dataset.minute !== String(index)) el.removeAttribute("aria-current");
    });
    highlight(m);
  }

  function fromHash() {
    const found = /^#minute-(\d+)$/.exec(window.location.hash);
    select(found ? Number(found[1]) : -1);
  }

  function goTo(index) {
    if (window.location.hash === "#minute-" + index) {
      fromHash();
    } else {
      window.location.hash = "minute-" + index;
    }
  }

  function linkPlots() {
    const signals = drawn["trip-signals"];
    if (signals) {
      signals.on("plotly_click", function (event) {
        const point = event.points && event.points[0];
        const m = point ? minuteAt(Number(point.x) * 60) : null;
        if (m) goTo(m.index);
      });
    }
    const track = drawn["gps-track"];
    if (track) {
      track.on("plotly_click", function (event) {
        const point = event.points && event.points[0];
        if (point && point.customdata && point.customdata[0] >= 0) goTo(Number(point.customdata[0]));
      });
    }
  }

  const pending = Array.from(document.querySelectorAll("[data-figure]")).map(draw);
  Promise.all(pending).then(function () {
    if (minutesBlock) {
      linkPlots();
      fromHash();
    }
    document.documentElement.dataset.figuresReady = "true";
  });
  if (minutesBlock) window.addEventListener("hashchange", fromHash);
})();
