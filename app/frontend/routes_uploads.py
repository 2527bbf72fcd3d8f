"""``GET /uploads``: drop trip files into the browser and watch them being read and scored.

The page holds no upload logic of its own: ``static/uploads.js`` posts each dropped (or chosen) file to the
API's ``POST /api/v1/trips`` as multipart form data, with the session cookie and the ``X-CSRF-Token`` header
from ``<meta name="csrf-token">``, and the vehicle and driver chosen on the page. It then shows the reader's
verdict as the API gives it: the new trip and the reader's ``problems`` (repairs, missing signals), or the
problem+json ``detail``, ``code`` and ``location`` of a refused file; and follows the trip from queued to
scored (or failed, with the error) by polling ``GET /api/v1/trips/{id}``. Admins and managers only, as the API.
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response

from app.api.deps import SessionDep
from app.errors import Forbidden
from app.frontend.dashboard import choices, render_page
from app.frontend.shell import MANAGERS, PageLogin
from app.ingest.registry import READERS

router = APIRouter(include_in_schema=False)


@router.get("/uploads")
def uploads_page(request: Request, login: PageLogin, session: SessionDep) -> Response:
    principal = login.principal
    if not principal.has_role(*MANAGERS):
        raise Forbidden("Only admins and managers upload trips from the browser.")
    extensions = sorted({ext for spec in READERS.values() for ext in spec.extensions})
    return render_page(
        request,
        "uploads.html",
        login,
        title="Uploads",
        choices=choices(session, principal),
        formats=sorted(READERS),
        extensions=extensions,
    )
