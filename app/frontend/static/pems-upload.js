// The trip page's PEMS upload (templates/trip.html, admins and managers): the chosen export goes to the API's
// POST /api/v1/trips/{id}/pems as multipart form data with the session cookie and the X-CSRF-Token header (a
// multipart body is never read for a csrf_token field). A validation (201, or 200 for the same bytes again) opens
// its page /pems/{id}, a refused alignment included (it is a stored validation with its reason); a refused file
// shows the problem+json detail, code and location in the page.
"use strict";
(function () {
  const form = document.getElementById("pems-form");
  if (!form) return;
  const result = document.getElementById("pems-result");
  const csrf = (document.querySelector('meta[name="csrf-token"]') || {}).content || "";
  const button = form.querySelector('button[type="submit"]');

  function say(text, refused) {
    result.textContent = text;
    result.classList.toggle("is-refused", Boolean(refused));
  }

  form.addEventListener("submit", async function (event) {
    event.preventDefault();
    const file = form.elements.file.files[0];
    if (!file) { say("Choose the PEMS export first.", true); return; }
    const body = new FormData();
    body.append("file", file, file.name);
    body.append("fuel", form.elements.fuel.value);
    if (form.elements.density.value) body.append("density", form.elements.density.value);
    button.disabled = true;
    say("Uploading " + file.name + " (" + Math.ceil(file.size / 1024) + " KiB) and aligning it with the trip…");
    let r, answer = {};
    try {
      r = await fetch(form.getAttribute("action"), {
        method: "POST", body: body, headers: {"X-CSRF-Token": csrf, Accept: "application/json"},
      });
      try { answer = await r.json(); } catch (err) { answer = {detail: "the server's answer was not JSON"}; }
    } catch (err) {
      button.disabled = false;
      say("■ The upload did not reach the server (" + err + ").", true);
      return;
    }
    if ((r.status === 201 || r.status === 200) && answer.id) {
      say((answer.refused ? "■ Refused: " + answer.refused : "● Validated: " + answer.message) + " Opening validation "
        + answer.id + "…", Boolean(answer.refused));
      window.location.assign("/pems/" + answer.id);
      return;
    }
    button.disabled = false;
    say("■ Refused (" + r.status + (answer.code ? ", " + answer.code : "") + "): "
      + (answer.detail || answer.title || "the server refused the file")
      + (answer.location ? " Where: " + answer.location : ""), true);
  });
})();
