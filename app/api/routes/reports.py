"""Reports the dashboard is built on: a trip's summary, a driver's profile, the fleet overview, a vehicle's data
quality."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import CurrentPrincipal, DriverDep, SessionDep, TripDep, VehicleDep
from app.api.filters import DateRangeDep, PeriodDep, TripFilterDep
from app.schemas import reports as schemas
from app.schemas.common import PROBLEM_RESPONSES
from app.schemas.tenancy import DriverRead
from app.services import quality, reports

router = APIRouter(prefix="/api/v1", tags=["reports"])


def _gap(stats: reports.GapStats) -> schemas.GapStatsRead:
    return schemas.GapStatsRead(
        windows=stats.windows,
        median=stats.median,
        q25=stats.q25,
        q75=stats.q75,
        ci_low=stats.ci_low,
        ci_high=stats.ci_high,
        ci_coverage=stats.ci_coverage,
    )


@router.get(
    "/trips/{trip_id}/summary",
    response_model=schemas.TripSummary,
    responses=PROBLEM_RESPONSES,
    summary="A trip's summary",
)
def trip_summary(trip: TripDep, session: SessionDep) -> schemas.TripSummary:
    """Litres, l/100 km, CO₂ (by the vehicle's fuel type), the leaf counts, the litres the eco-driver would have
    saved (Σ over the scored minutes of max(observed − eco, 0)) and the minutes' reasons summed by message with
    their litres. Every figure is over the trip's scored minutes; before scoring they are zero."""
    report = reports.trip_report(session, trip)
    return schemas.TripSummary(
        trip_id=trip.id,
        status=trip.status,
        vehicle_id=trip.vehicle_id,
        driver_id=trip.driver_id,
        started_at=trip.started_at,
        fuel_type=report.fuel_type,
        co2_kg_per_l=report.co2_kg_per_l,
        reasons=[
            schemas.ReasonLitres(message=r.message, litres=r.litres, minutes=r.minutes)
            for r in report.reasons
        ],
        **report.totals.as_dict(),
    )


@router.get(
    "/fleet/overview",
    response_model=schemas.FleetOverview,
    responses=PROBLEM_RESPONSES,
    summary="Fleet overview",
)
def fleet_overview(
    session: SessionDep, principal: CurrentPrincipal, where: TripFilterDep
) -> schemas.FleetOverview:
    """Drivers ranked by green share with their l/100 km and savings potential per 100 km, the leaf mix per day,
    and the vehicles with their totals, over the trips starting in [from, to) (optionally of one vehicle or
    driver). A driver user's overview covers only their own trips, a vehicle token's only its own."""
    overview = reports.fleet_overview(session, principal, where)
    return schemas.FleetOverview(
        filters=schemas.OverviewFilters(
            date_from=where.date_from,
            date_to=where.date_to,
            vehicle_id=where.vehicle_id,
            driver_id=where.driver_id,
        ),
        totals=schemas.Totals(**overview.totals.as_dict()),
        drivers=[
            schemas.DriverRank(rank=d.rank, driver_id=d.driver_id, name=d.name, **d.totals.as_dict())
            for d in overview.drivers
        ],
        days=[schemas.DayLeaves(day=d.day, **d.totals.as_dict()) for d in overview.days],
        vehicles=[
            schemas.VehicleTotals(
                vehicle_id=v.vehicle_id,
                name=v.name,
                profile=v.profile,
                fuel_type=v.fuel_type,
                **v.totals.as_dict(),
            )
            for v in overview.vehicles
        ],
    )


@router.get(
    "/drivers/{driver_id}/profile",
    response_model=schemas.DriverProfile,
    responses=PROBLEM_RESPONSES,
    summary="A driver's profile",
)
def driver_profile(
    driver: DriverDep,
    session: SessionDep,
    principal: CurrentPrincipal,
    where: DateRangeDep,
    limit: Annotated[int, Query(ge=1, le=500, description="Most trips listed (newest first).")] = 100,
) -> schemas.DriverProfile:
    """The driver against the fleet's population: their fuel-model random effects in words (intercept and
    slopes against the active model's fixed effects), the ACC time gap and stand-still gap per trip and per
    ISO week (median and quartiles, refused windows excluded), the leaf trend per ISO week and their trips, over
    the trips starting in [from, to)."""
    profile = reports.driver_profile(session, principal, driver, where, limit=limit)
    effects = None
    if profile.effects is not None:
        e = profile.effects
        effects = schemas.DriverEffectsRead(
            fuel_model_id=e.model.id,
            fuel_model_version=e.model.version,
            formula=e.model.formula,
            builtin=e.builtin,
            method=e.method,
            n_obs=e.n_obs,
            last_trip_id=e.last_trip_id,
            updated_at=e.updated_at,
            reference_fm=e.reference_fm,
            terms=[schemas.EffectTermRead(**t.__dict__) for t in e.terms],
        )
    return schemas.DriverProfile(
        driver=DriverRead.model_validate(driver),
        effects=effects,
        effects_note=profile.effects_note,
        acc=schemas.AccProfile(
            trips=[
                schemas.AccTrip(
                    trip_id=int(p.key),
                    started_at=p.started_at,
                    time_gap_s=_gap(p.time_gap_s),
                    standstill_gap_m=_gap(p.standstill_gap_m),
                )
                for p in profile.acc_trips
            ],
            weeks=[
                schemas.AccWeek(
                    week=str(p.key), time_gap_s=_gap(p.time_gap_s), standstill_gap_m=_gap(p.standstill_gap_m)
                )
                for p in profile.acc_weeks
            ],
            refused_windows=profile.refused_windows,
            accepted_windows=profile.acc_time_gap_s.windows,
            flagged_windows=profile.flagged_windows,
            flag_reasons=[schemas.AccFlagReason(**r.__dict__) for r in profile.flag_reasons],
            time_gap_s=_gap(profile.acc_time_gap_s),
            standstill_gap_m=_gap(profile.acc_standstill_gap_m),
        ),
        weeks=[schemas.WeekLeaves(week=w, week_start=start, **t.as_dict()) for w, start, t in profile.weeks],
        totals=schemas.Totals(**profile.totals.as_dict()),
        trips=[
            schemas.DriverTrip(
                trip_id=t.trip_id,
                vehicle_id=t.vehicle_id,
                status=t.status,
                started_at=t.started_at,
                **t.totals.as_dict(),
            )
            for t in profile.trips
        ],
        trips_total=profile.trips_total,
    )


@router.get(
    "/vehicles/{vehicle_id}/quality",
    response_model=schemas.VehicleQuality,
    responses=PROBLEM_RESPONSES,
    summary="A vehicle's data quality",
)
def vehicle_quality(
    vehicle: VehicleDep, session: SessionDep, principal: CurrentPrincipal, where: PeriodDep
) -> schemas.VehicleQuality:
    """How many of the vehicle's trips starting in [from, to) got each data-quality grade A–D (made when a trip
    is scored), how many have none yet, and the most common findings (check and signal) with the number of trips
    they lowered. A driver user counts only their own trips of the vehicle."""
    summary = quality.vehicle_quality(session, principal, vehicle, where)
    return schemas.VehicleQuality(
        vehicle_id=vehicle.id,
        name=vehicle.name,
        filters=schemas.PeriodFilters(date_from=where.date_from, date_to=where.date_to),
        trips=summary.trips,
        grades=summary.grades,
        ungraded=summary.ungraded,
        findings=[schemas.QualityFindingCount(**f.__dict__) for f in summary.findings],
    )
