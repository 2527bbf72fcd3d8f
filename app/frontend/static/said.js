// A page that says what its form has just done (the trip page's "Read again": ?reread=…; the fuel-model page's
// "Activate": ?activated=…; the vehicles page's "Calibrate": ?calibrating=…) takes that parameter out of its
// address once the words are shown (data-said-param on the message), so that reloading the page, or coming back
// to it, does not say it again.
"use strict";
(function () {
  const said = document.querySelector("[data-said-param]");
  if (!said || !window.history.replaceState) {
    return;
  }
  const url = new URL(window.location.href);
  url.searchParams.delete(said.dataset.saidParam);
  window.history.replaceState(window.history.state, "", url.pathname + url.search + url.hash);
})();
