"""``GET /eco-library`` (the learned eco ACC parameters with their provenance) and the retire/restore forms.

The list is ``GET /api/v1/eco-library`` (filters: vehicle class, speed band, in use or retired; 100 a page):
each entry's band, ratio, time gap and stand-still gap, β, and where it was learned (driver, trip and minute,
when). Admins and managers get a Retire or Restore button per entry: a form that posts (with the session's CSRF
token) to ``POST /eco-library/{id}/retire|restore``, which does what ``POST /api/v1/eco-library/{id}/retire``
does and returns to the list (303). Other roles get no buttons, and 403 if they post anyway.
"""

from __future__ import annotations

import math
from typing import Annotated

from fastapi import APIRouter, Form, Request
from fastapi.responses import RedirectResponse, Response

from app.api.deps import RowId, SessionDep
from app.errors import Forbidden
from app.frontend.dashboard import render_page
from app.frontend.shell import MANAGERS, PageLogin, safe_next
from app.services import eco_library, reports

router = APIRouter(include_in_schema=False)

SPEED_BANDS = ("0-30", "30-60", "60-90", "90+")
PAGE_SIZE = 100


@router.get("/eco-library")
def library_page(request: Request, login: PageLogin, session: SessionDep) -> Response:
    principal = login.principal
    params = request.query_params
    vehicle_class = params.get("vehicle_class") or None
    speed_band = params.get("speed_band") if params.get("speed_band") in SPEED_BANDS else None
    state = params.get("state") if params.get("state") in ("in-use", "retired") else None
    raw_page = params.get("page", "1")
    page = int(raw_page) if raw_page.isdigit() and int(raw_page) >= 1 else 1
    rows, total = eco_library.list_entries(
        session,
        principal,
        vehicle_class=vehicle_class,
        speed_band=speed_band,
        retired=None if state is None else state == "retired",
        limit=PAGE_SIZE,
        offset=(page - 1) * PAGE_SIZE,
    )
    classes, _ = eco_library.list_entries(session, principal, limit=500)
    drivers = reports.driver_names(session, sorted({r[1] for r in rows if r[1] is not None}))
    here = request.url.path + (f"?{request.url.query}" if request.url.query else "")
    return render_page(
        request,
        "eco_library.html",
        login,
        title="Eco library",
        entries=rows,
        unusable={entry.id: eco_library.unusable_because(entry) for entry, *_ in rows},
        total=total,
        page=page,
        pages=max(1, math.ceil(total / PAGE_SIZE)),
        drivers=drivers,
        vehicle_classes=sorted({entry.vehicle_class for entry, *_ in classes}),
        speed_bands=SPEED_BANDS,
        selected={"vehicle_class": vehicle_class, "speed_band": speed_band, "state": state},
        can_change=principal.has_role(*MANAGERS),
        here=here,
    )


def _set_retired(session, login, entry_id: int, retired: bool, return_to: str | None) -> RedirectResponse:
    if not login.principal.has_role(*MANAGERS):
        raise Forbidden("Only admins and managers retire or restore eco-library entries.")
    eco_library.set_retired(session, login.principal, entry_id, retired)
    target = safe_next(return_to) or "/eco-library"
    if not target.startswith("/eco-library"):
        target = "/eco-library"
    return RedirectResponse(target, status_code=303)


ReturnTo = Annotated[str | None, Form()]


@router.post("/eco-library/{entry_id}/retire")
def retire(entry_id: RowId, login: PageLogin, session: SessionDep, return_to: ReturnTo = None) -> Response:
    return _set_retired(session, login, entry_id, True, return_to)


@router.post("/eco-library/{entry_id}/restore")
def restore(entry_id: RowId, login: PageLogin, session: SessionDep, return_to: ReturnTo = None) -> Response:
    return _set_retired(session, login, entry_id, False, return_to)
