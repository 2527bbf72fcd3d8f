"""What the dashboard's pages share: rendering with plotly's assets and the filter form.

- :func:`render_page` is :func:`app.frontend.shell.render` plus what ``templates/charts.html`` needs to draw
  figures (plotly's stylesheets, see app/frontend/plotly_assets.py) and ``fuel_source_words``; the number
  formatting is the templates' filters (app/frontend/formatting.py).
- :class:`FilterForm` is the GET form of the fleet, trips and driver pages: ``from`` and ``to`` as calendar dates
  (UTC; ``to`` included, so the reports' exclusive end is the day after), ``vehicle_id`` and ``driver_id``. A
  value that does not parse is ignored and named in ``errors``, never a failed page. ``api_query`` gives the
  same filter as the API's query string (``from``/``to`` with a UTC offset), for export links and scripts.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from datetime import UTC, date, datetime, time, timedelta
from typing import Any
from urllib.parse import urlencode

from fastapi import Request
from fastapi.responses import HTMLResponse
from sqlalchemy.orm import Session

from app.frontend.formatting import FUEL_SOURCE_WORDS, GRADE_SOURCE_WORDS
from app.frontend.plotly_assets import plotly_styles
from app.frontend.shell import render
from app.models import Driver, Vehicle
from app.services import tenancy
from app.services.auth import Principal
from app.services.reports import TripFilter
from app.services.sessions import BrowserLogin


def render_page(
    request: Request, template: str, login: BrowserLogin, *, status_code: int = 200, **context: Any
) -> HTMLResponse:
    """Render a dashboard page in the shell, with plotly's stylesheets and the fuel and grade sources' words."""
    return render(
        request,
        template,
        login,
        status_code=status_code,
        plotly_styles=plotly_styles(),
        fuel_source_words=FUEL_SOURCE_WORDS,
        grade_source_words=GRADE_SOURCE_WORDS,
        **context,
    )


def _utc_midnight(day: date) -> datetime:
    return datetime.combine(day, time(0, 0), tzinfo=UTC)


@dataclass(frozen=True)
class FilterForm:
    """The filter form's values (module docstring)."""

    date_from: date | None = None
    date_to: date | None = None
    vehicle_id: int | None = None
    driver_id: int | None = None
    errors: tuple[str, ...] = field(default=())

    @classmethod
    def from_request(cls, request: Request, *, driver: bool = True) -> FilterForm:
        """Read ``from``, ``to``, ``vehicle_id`` (and ``driver_id`` unless ``driver`` is False)."""
        params = request.query_params
        errors: list[str] = []

        def as_date(name: str) -> date | None:
            raw = (params.get(name) or "").strip()
            if not raw:
                return None
            try:
                return date.fromisoformat(raw[:10])
            except ValueError:
                errors.append(f"'{raw}' is not a date (YYYY-MM-DD): the {name} filter was ignored.")
                return None

        def as_id(name: str) -> int | None:
            raw = (params.get(name) or "").strip()
            if not raw:
                return None
            if raw.isdigit():
                return int(raw)
            errors.append(f"'{raw}' is not an id: the {name} filter was ignored.")
            return None

        form = cls(
            as_date("from"), as_date("to"), as_id("vehicle_id"), as_id("driver_id") if driver else None
        )
        if form.date_from and form.date_to and form.date_to < form.date_from:
            errors.append("The end date is before the start date: no trip can match.")
        return replace(form, errors=tuple(errors))

    def trip_filter(self) -> TripFilter:
        """The reports' filter: [from 00:00 UTC, the day after ``to`` 00:00 UTC)."""
        return TripFilter(
            _utc_midnight(self.date_from) if self.date_from else None,
            _utc_midnight(self.date_to + timedelta(days=1)) if self.date_to else None,
            self.vehicle_id,
            self.driver_id,
        )

    def api_query(self, **extra: Any) -> str:
        """The same filter as an API query string (``from``/``to`` ISO 8601 with ``Z``), ``extra`` appended."""
        where = self.trip_filter()
        params: dict[str, Any] = {}
        if where.date_from:
            params["from"] = where.date_from.strftime("%Y-%m-%dT%H:%M:%SZ")
        if where.date_to:
            params["to"] = where.date_to.strftime("%Y-%m-%dT%H:%M:%SZ")
        for name in ("vehicle_id", "driver_id"):
            if getattr(self, name) is not None:
                params[name] = getattr(self, name)
        params.update({k: v for k, v in extra.items() if v is not None})
        return urlencode(params)

    def page_query(self, **extra: Any) -> str:
        """The form's own query string (for paging links), ``extra`` overriding."""
        params: dict[str, Any] = {
            "from": self.date_from.isoformat() if self.date_from else None,
            "to": self.date_to.isoformat() if self.date_to else None,
            "vehicle_id": self.vehicle_id,
            "driver_id": self.driver_id,
        }
        params.update(extra)
        return urlencode({k: v for k, v in params.items() if v is not None})

    @property
    def active(self) -> bool:
        return any(v is not None for v in (self.date_from, self.date_to, self.vehicle_id, self.driver_id))


CHOICES_MAX = 500
"""The filter forms offer at most this many vehicles and drivers (the first by id)."""


@dataclass(frozen=True)
class Choices:
    """The vehicles and drivers a filter form offers: {id: name}."""

    vehicles: dict[int, str]
    drivers: dict[int, str]


def choices(session: Session, principal: Principal) -> Choices:
    """The vehicles and drivers the principal may see (the API's lists)."""
    vehicles = session.execute(
        tenancy.visible_vehicles(principal, Vehicle.id, Vehicle.name).order_by(Vehicle.id).limit(CHOICES_MAX)
    )
    drivers = session.execute(
        tenancy.visible_drivers(principal, Driver.id, Driver.name).order_by(Driver.id).limit(CHOICES_MAX)
    )
    return Choices(dict(vehicles.all()), dict(drivers.all()))
