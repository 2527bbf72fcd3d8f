// The in-cab view (/live/{vehicle_id}): follow the vehicle's live leaves (Server-Sent Events) and show the latest.
// The badges come from the page's <template id="leaf-..."> elements, which the leaf macro rendered.
(function () {
  "use strict";
  const root = document.querySelector("[data-live-stream]");
  if (!root || !window.EventSource) {
    return;
  }
  const byId = (id) => document.getElementById(id);
  const leafBox = byId("live-leaf");
  const STALE_MS = 150000; // no new minute for 2.5 minutes: the leaf is shown faded
  let lastMinuteAt = Date.now();

  function setText(id, text) {
    byId(id).textContent = text;
  }

  function showLeaf(kind) {
    const template = byId("leaf-" + kind) || byId("leaf-unscored");
    leafBox.replaceChildren(template.content.cloneNode(true));
  }

  function clock(iso) {
    const when = new Date(iso);
    return Number.isNaN(when.getTime()) ? "" : when.toLocaleTimeString([], {hour: "2-digit", minute: "2-digit"});
  }

  function onMinute(ev) {
    showLeaf(ev.leaf);
    if (typeof ev.ratio === "number") {
      setText("live-figures", ev.ratio.toFixed(2) + "\u00d7 the eco-driver's fuel");
    } else {
      setText("live-figures", "no comparison this minute");
    }
    const first = Array.isArray(ev.reasons) && ev.reasons.length ? ev.reasons[0].message : "";
    setText("live-reason", ev.reason || first || "");
    setText("live-when", "minute ending " + clock(ev.t_end));
    lastMinuteAt = Date.now();
    root.classList.remove("live-stale");
  }

  const TRIP_WORDS = {
    opened: "Trip started",
    closed: "Trip ended: scoring the whole trip",
    scored: "Trip scored",
    failed: "Trip could not be scored",
  };

  function onTrip(ev) {
    setText("live-trip", TRIP_WORDS[ev.state] || "");
  }

  const source = new EventSource(root.dataset.liveStream);
  source.addEventListener("minute", (e) => onMinute(JSON.parse(e.data)));
  source.addEventListener("trip", (e) => onTrip(JSON.parse(e.data)));
  source.addEventListener("open", () => setText("live-status", "Live"));
  source.addEventListener("error", () => setText("live-status", "Reconnecting\u2026"));
  window.setInterval(() => {
    if (Date.now() - lastMinuteAt > STALE_MS) {
      root.classList.add("live-stale");
    }
  }, 10000);
})();
