// The uploads page (app/frontend/routes_uploads.py): each dropped or chosen file goes to the API's
// POST /api/v1/trips with the session cookie and the X-CSRF-Token header; the reader's verdict is shown as the
// API gives it, then the trip is followed from queued to scored by polling GET /api/v1/trips/{id}.
"use strict";
(function () {
  const form = document.getElementById("upload-form");
  if (!form) return;
  const input = document.getElementById("u-file");
  const zone = document.getElementById("dropzone");
  const results = document.getElementById("upload-results");
  const empty = document.getElementById("upload-empty");
  const csrf = (document.querySelector('meta[name="csrf-token"]') || {}).content || "";
  const STEPS = ["read", "queued", "processing", "scored"];
  const POLL_MS = 1000;
  const POLL_LIMIT_MS = 10 * 60 * 1000;
  let queue = Promise.resolve();

  function el(tag, className, text) {
    const node = document.createElement(tag);
    if (className) node.className = className;
    if (text !== undefined) node.textContent = text;
    return node;
  }

  function card(file) {
    const item = el("li", "upload-result");
    item.dataset.filename = file.name;
    item.append(el("div", "upload-name", file.name));
    const steps = el("ol", "upload-steps");
    steps.setAttribute("aria-label", "Progress");
    for (const step of STEPS) {
      const li = el("li", "", step);
      li.dataset.step = step;
      steps.append(li);
    }
    const verdict = el("p", "upload-verdict", "Uploading " + Math.ceil(file.size / 1024) + " KiB…");
    item.append(steps, verdict);
    results.prepend(item);
    empty.hidden = true;
    return {item: item, steps: steps, verdict: verdict};
  }

  function progress(view, status) {
    const at = {queued: 1, processing: 2, scored: 3, failed: 3}[status] || 0;
    view.steps.querySelectorAll("li").forEach(function (li, i) {
      li.classList.toggle("is-done", i < at || (status === "scored" && i === at));
      li.classList.toggle("is-now", i === at && status !== "scored" && status !== "failed");
      li.classList.toggle("is-failed", i === at && status === "failed");
    });
    if (status === "failed") view.steps.querySelector('li[data-step="scored"]').textContent = "failed";
    view.item.dataset.status = status;
  }

  function refused(view, status, problem) {
    view.item.dataset.status = "refused";
    const first = view.steps.querySelector('li[data-step="read"]');
    first.textContent = "refused";
    first.classList.add("is-failed");
    view.verdict.textContent = "";
    view.verdict.append(el("strong", "", "Refused (" + status + (problem.code ? ", " + problem.code : "") + "): "));
    view.verdict.append(document.createTextNode(problem.detail || problem.title || "the server refused the file"));
    if (problem.location) {
      view.item.append(el("p", "upload-location", "Where: " + problem.location));
    }
  }

  function problems(view, trip) {
    const old = view.item.querySelector(".upload-problems");
    if (old) old.remove();
    const list = (trip.problems || []).filter(function (p) { return !String(p).startsWith("scoring: "); });
    if (!list.length) return;
    const ul = el("ul", "upload-problems");
    ul.setAttribute("aria-label", "What the reader reported");
    for (const p of list) ul.append(el("li", "", p));
    view.item.append(ul);
  }

  function link(trip) {
    const a = el("a", "", "trip " + trip.id);
    a.href = "/trips/" + trip.id;
    return a;
  }

  async function follow(view, id) {
    const started = Date.now();
    for (;;) {
      const r = await fetch("/api/v1/trips/" + id, {headers: {Accept: "application/json"}});
      const trip = await r.json();
      if (!r.ok) {
        view.verdict.textContent = "Could not follow trip " + id + ": " + (trip.detail || r.status);
        return;
      }
      progress(view, trip.status);
      problems(view, trip);
      view.verdict.textContent = "";
      view.verdict.append(document.createTextNode("Read as " + trip.source_format + ": "), link(trip),
        document.createTextNode(", " + (trip.distance_km === null ? "no distance" : trip.distance_km.toFixed(1) + " km")
          + ", " + Math.round(trip.duration_s / 60) + " min, " + trip.status + "."));
      if (trip.status === "scored") {
        const s = await (await fetch("/api/v1/trips/" + id + "/summary", {headers: {Accept: "application/json"}})).json();
        view.verdict.append(document.createTextNode(" Leaves: " + s.green + " green, " + s.yellow + " yellow, "
          + s.red + " red, " + s.unscored + " unscored."));
        return;
      }
      if (trip.status === "failed") {
        view.verdict.append(document.createTextNode(" " + (trip.error || "")));
        return;
      }
      if (Date.now() - started > POLL_LIMIT_MS) {
        view.verdict.append(document.createTextNode(" Still " + trip.status + "; see the trip's page later."));
        return;
      }
      await new Promise(function (done) { setTimeout(done, POLL_MS); });
    }
  }

  async function upload(file) {
    const view = card(file);
    const body = new FormData();
    body.append("file", file, file.name);
    body.append("vehicle_id", form.elements.vehicle_id.value);
    if (form.elements.driver_id.value) body.append("driver_id", form.elements.driver_id.value);
    let r;
    try {
      r = await fetch("/api/v1/trips", {
        method: "POST", body: body, headers: {"X-CSRF-Token": csrf, Accept: "application/json"},
      });
    } catch (err) {
      refused(view, "network", {detail: "the upload did not reach the server (" + err + ")"});
      return;
    }
    let answer = {};
    try { answer = await r.json(); } catch (err) { answer = {detail: "the server's answer was not JSON"}; }
    if (r.status !== 200 && r.status !== 202) {
      refused(view, r.status, answer);
      return;
    }
    if (r.status === 200) view.item.append(el("p", "muted", "Already uploaded: this is the same trip."));
    progress(view, answer.status);
    await follow(view, answer.id);
  }

  function enqueue(files) {
    for (const file of Array.from(files)) {
      queue = queue.then(function () { return upload(file); });
    }
    return queue;
  }

  input.addEventListener("change", function () {
    const files = Array.from(input.files);
    input.value = "";
    enqueue(files);
  });
  ["dragenter", "dragover"].forEach(function (name) {
    zone.addEventListener(name, function (event) { event.preventDefault(); zone.classList.add("is-over"); });
  });
  ["dragleave", "drop"].forEach(function (name) {
    zone.addEventListener(name, function (event) { event.preventDefault(); zone.classList.remove("is-over"); });
  });
  zone.addEventListener("drop", function (event) {
    if (event.dataTransfer && event.dataTransfer.files.length) enqueue(event.dataTransfer.files);
  });
  form.addEventListener("submit", function (event) { event.preventDefault(); });
})();
