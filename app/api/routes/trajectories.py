"""A trip's signals over time beside the eco-driver's, and the fleet's worst minutes (the dashboard's plots)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import CurrentPrincipal, SessionDep, StorageDep, TripDep
from app.api.filters import TripFilterDep
from app.schemas.common import PROBLEM_RESPONSES
from app.schemas.trajectory import TrajectoryRead, WorstMinuteRead, WorstMinuteReason, WorstMinutesRead
from app.serialize import json_safe
from app.services import minute_reports, trajectories

router = APIRouter(prefix="/api/v1", tags=["reports"])


def _series(columns: dict | None) -> dict | None:
    return None if columns is None else {name: json_safe(values.tolist()) for name, values in columns.items()}


@router.get(
    "/trips/{trip_id}/trajectory",
    response_model=TrajectoryRead,
    responses=PROBLEM_RESPONSES,
    summary="A trip's signals beside the eco-driver's",
)
def trip_trajectory(
    trip: TripDep,
    session: SessionDep,
    storage: StorageDep,
    step_s: Annotated[
        float | None,
        Query(gt=0, le=3600, description="Bin width [s]; default 1 s (wider for trips over an hour)."),
    ] = None,
) -> TrajectoryRead:
    """Speed, leader speed, gap, pedal, RPM, fuel rate and GPS position of the driver, and the eco-driver's
    simulated speed, gap, throttle, RPM and fuel rate against the same leader, on one clock (the mean of each
    bin). The eco-driver's trajectory is stored when the trip is scored."""
    t = trajectories.load_trip_trajectory(session, storage, trip, step_s)
    return TrajectoryRead(
        trip_id=t.trip_id,
        step_s=t.step_s,
        t_s=t.t_s.tolist(),
        observed=_series(t.observed),
        eco=_series(t.eco),
        eco_note=t.eco_note,
    )


@router.get(
    "/fleet/worst-minutes",
    response_model=WorstMinutesRead,
    responses=PROBLEM_RESPONSES,
    summary="The week's worst minutes",
)
def worst_minutes(
    session: SessionDep,
    principal: CurrentPrincipal,
    where: TripFilterDep,
    limit: Annotated[int, Query(ge=1, le=100, description="Most minutes listed.")] = 10,
    days: Annotated[float, Query(gt=0, le=366, description="Length of the window [days].")] = 7.0,
    per_trip: Annotated[
        int | None,
        Query(ge=1, description="At most this many minutes of one trip (its worst); default no limit."),
    ] = None,
) -> WorstMinutesRead:
    """The scored minutes with the most litres above the eco-driver (observed − eco) over the last `days` days
    of driving: the window ends at the start of the newest trip matching the filters (from, to, vehicle_id,
    driver_id), so it is the last week with trips, not an empty calendar week. A driver user sees only their
    own minutes, a vehicle token only its own."""
    found = minute_reports.worst_minutes(session, principal, where, limit=limit, days=days, per_trip=per_trip)
    return WorstMinutesRead(
        window_from=found.window_from,
        window_to=found.window_to,
        items=[
            WorstMinuteRead(
                **{k: v for k, v in m.__dict__.items() if k != "reasons"},
                reasons=[WorstMinuteReason(message=msg, litres=litres) for msg, litres in m.reasons],
            )
            for m in found.minutes
        ],
    )
