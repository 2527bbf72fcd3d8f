"""Query parameters shared by the report and export routes: the date range and the vehicle/driver filters."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import Depends, Query

from app.api.deps import MAX_ROW_ID
from app.errors import UnprocessableContent
from app.services.reports import TripFilter

DateFrom = Annotated[
    datetime | None,
    Query(
        alias="from",
        description="Trips starting at or after this time (ISO 8601 with a UTC offset, e.g. 2026-03-01T00:00:00Z).",
    ),
]
DateTo = Annotated[
    datetime | None, Query(alias="to", description="Trips starting before this time (UTC offset).")
]


def _aware(name: str, value: datetime | None) -> datetime | None:
    if value is not None and value.tzinfo is None:
        raise UnprocessableContent(f"{name} needs a UTC offset.", code="validation-error", field=name)
    return value


#: the trips of one vehicle / driver (the reports' and the trip list's query parameters)
VehicleIdQuery = Annotated[int | None, Query(ge=1, le=MAX_ROW_ID, description="Only trips of this vehicle.")]
DriverIdQuery = Annotated[int | None, Query(ge=1, le=MAX_ROW_ID, description="Only trips of this driver.")]


def trip_filter(
    date_from: DateFrom = None,
    date_to: DateTo = None,
    vehicle_id: VehicleIdQuery = None,
    driver_id: DriverIdQuery = None,
) -> TripFilter:
    """The trips a report covers (``from`` inclusive, ``to`` exclusive, on the trip's start)."""
    return TripFilter(_aware("from", date_from), _aware("to", date_to), vehicle_id, driver_id)


def date_range(
    date_from: DateFrom = None,
    date_to: DateTo = None,
    vehicle_id: Annotated[
        int | None, Query(ge=1, le=MAX_ROW_ID, description="Only trips of this vehicle.")
    ] = None,
) -> TripFilter:
    """A date range (and optional vehicle) for reports on one driver."""
    return TripFilter(_aware("from", date_from), _aware("to", date_to), vehicle_id, None)


def period(date_from: DateFrom = None, date_to: DateTo = None) -> TripFilter:
    """Only a date range (for reports on one vehicle)."""
    return TripFilter(_aware("from", date_from), _aware("to", date_to))


TripFilterDep = Annotated[TripFilter, Depends(trip_filter)]
DateRangeDep = Annotated[TripFilter, Depends(date_range)]
PeriodDep = Annotated[TripFilter, Depends(period)]
