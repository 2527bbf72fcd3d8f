// The vehicles page's DBC forms (templates/vehicles.html, admins and managers): the chosen file is read as text in
// the browser and saved with the API's PUT /api/v1/vehicles/{id}/dbc as JSON {filename, dbc, dbc_map}, the
// vehicle's own dbc_map kept (data-dbc-map), with the session cookie and the X-CSRF-Token header. A saved file
// (201, or 200 replacing one) shows the columns it gives and updates the card; a refused one shows the
// problem+json detail, code and location. Trips already stored keep their reading until "Read its trips again".
"use strict";
(function () {
  const csrf = (document.querySelector('meta[name="csrf-token"]') || {}).content || "";

  function wire(form) {
    const result = form.parentElement.querySelector(".dbc-result");
    const button = form.querySelector('button[type="submit"]');
    const card = form.closest(".vehicle-card");
    function say(text, refused) {
      result.textContent = text;
      result.classList.toggle("is-refused", Boolean(refused));
    }
    form.addEventListener("submit", async function (event) {
      event.preventDefault();
      const file = form.elements.file.files[0];
      if (!file) { say("Choose a DBC file first.", true); return; }
      let dbcMap = {};
      try { dbcMap = JSON.parse(form.dataset.dbcMap || "{}"); } catch (err) { dbcMap = {}; }
      button.disabled = true;
      say("Checking " + file.name + " (" + Math.ceil(file.size / 1024) + " KiB)…");
      let r, answer = {};
      try {
        const body = JSON.stringify({filename: file.name, dbc: await file.text(), dbc_map: dbcMap});
        r = await fetch(form.getAttribute("action"), {
          method: "PUT", body: body,
          headers: {"X-CSRF-Token": csrf, "Content-Type": "application/json", Accept: "application/json"},
        });
        try { answer = await r.json(); } catch (err) { answer = {detail: "the server's answer was not JSON"}; }
      } catch (err) {
        button.disabled = false;
        say("■ The file did not reach the server (" + err + ").", true);
        return;
      }
      button.disabled = false;
      if (r.status === 201 || r.status === 200) {
        const columns = [...new Set((answer.mapped || []).map(function (m) { return m.column; }))].sort();
        const decoded = card && card.querySelector('[data-field="dbc"]');
        if (decoded) {
          decoded.textContent = "DBC " + answer.filename + ": " + (columns.length ? columns.join(", ") : "maps no signal");
        }
        say("● Saved: later CAN uploads give " + (columns.length ? columns.join(", ") : "no canonical column")
          + ". Read its trips again to apply it to the trips already stored.", false);
        return;
      }
      let detail = answer.detail || answer.title || "the server refused the file";
      if (Array.isArray(detail)) detail = detail.map(function (d) { return d.msg || String(d); }).join("; ");
      say("■ Refused (" + r.status + (answer.code ? ", " + answer.code : "") + "): " + detail
        + (answer.location ? " Where: " + answer.location : ""), true);
    });
  }

  document.querySelectorAll("form.dbc-form").forEach(wire);
})();
