"""``GET /live/{vehicle_id}``: the in-cab view — the vehicle's latest live leaf, large, for a phone in the cab.

The page shows the latest ``minute`` event of the vehicle (``GET /api/v1/vehicles/{id}/live``'s first state) with
the ``leaf`` macro (symbol, word and colour), its ratio, speed and reason, and the trip's state; ``static/live.js``
then follows the same Server-Sent Events stream with ``EventSource`` (the session cookie authenticates it) and
swaps the leaf in place. Another fleet's vehicle is 404, as in the API; a driver sees only the leaves of their own
trips (the stream's rule).
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response

from app.api.deps import RowId, SessionDep
from app.frontend.shell import PageLogin, render
from app.services import live_events, tenancy
from app.services.live_events import Scope

router = APIRouter(include_in_schema=False)


@router.get("/live/{vehicle_id}")
def live_page(vehicle_id: RowId, request: Request, login: PageLogin, session: SessionDep) -> Response:
    vehicle = tenancy.get_vehicle(session, login.principal, vehicle_id)
    state = live_events.current_state(session, Scope.of(login.principal, vehicle.id))
    minute = next((m for m in reversed(state) if m["kind"] == "minute"), None)
    trip = next((m for m in reversed(state) if m["kind"] == "trip"), None)
    return render(
        request,
        "live.html",
        login,
        title=f"Live · {vehicle.name}",
        vehicle=vehicle,
        minute=minute,
        trip=trip,
        stream_url=f"/api/v1/vehicles/{vehicle.id}/live",
    )
