"""ORM tables on the migrated database: tz-aware timestamps, constraints that protect tenancy and trips."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta, timezone

import pytest
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError, StatementError

from app.models import ApiToken, Fleet, Trip, User, Vehicle


def _trip(fleet: Fleet, vehicle: Vehicle, **kw) -> Trip:
    values = {
        "fleet_id": fleet.id,
        "vehicle_id": vehicle.id,
        "status": "queued",
        "source_format": "csv",
        "filename": "a.csv",
        "blob_sha256": "a" * 64,
        "size_bytes": 10,
        "duration_s": 1.0,
    }
    values.update(kw)
    return Trip(**values)


@pytest.fixture
def fleet_vehicle(session_factory):
    with session_factory() as session:
        fleet = Fleet(name="F")
        session.add(fleet)
        session.flush()
        vehicle = Vehicle(fleet_id=fleet.id, name="V", profile="diesel_mpv", vehicle_class="diesel_mpv")
        session.add(vehicle)
        session.commit()
        return fleet, vehicle


def test_timestamps_round_trip_timezone_aware(session_factory, fleet_vehicle) -> None:
    fleet, vehicle = fleet_vehicle
    started = datetime(2026, 3, 6, 7, 14, 35, tzinfo=timezone(timedelta(hours=2)))
    with session_factory() as session:
        session.add(_trip(fleet, vehicle, started_at=started))
        session.commit()
    with session_factory() as session:
        trip = session.scalars(select(Trip)).one()
        assert trip.started_at == started
        assert trip.started_at.utcoffset() == timedelta(0)
        assert trip.started_at.hour == 5
        assert trip.created_at.tzinfo is not None
        assert abs(trip.created_at - datetime.now(UTC)) < timedelta(minutes=1)
        assert trip.signals == {} and trip.problems == []


def test_naive_timestamp_refused(session_factory, fleet_vehicle) -> None:
    fleet, vehicle = fleet_vehicle
    with session_factory() as session:
        session.add(_trip(fleet, vehicle, started_at=datetime(2026, 3, 6, 7, 0)))
        with pytest.raises(StatementError, match="naive datetime"):
            session.commit()


def test_idempotency_key_and_blob_unique_per_vehicle(session_factory, fleet_vehicle) -> None:
    fleet, vehicle = fleet_vehicle
    with session_factory() as session:
        other = Vehicle(fleet_id=fleet.id, name="W", profile="diesel_mpv", vehicle_class="diesel_mpv")
        session.add(other)
        session.flush()
        session.add(_trip(fleet, vehicle, idempotency_key="k1"))
        session.add(_trip(fleet, other, idempotency_key="k1"))  # same key, other vehicle: allowed
        session.add(_trip(fleet, vehicle, blob_sha256="b" * 64))  # no key twice (NULLs distinct)
        session.commit()
        # each refusal must come from the constraint under test (PostgreSQL names it, SQLite lists its
        # columns), not from any other IntegrityError such as a NOT NULL column the row happens to miss
        session.add(_trip(fleet, vehicle, idempotency_key="k1", blob_sha256="c" * 64))
        with pytest.raises(IntegrityError, match=_unique("vehicle_id", "idempotency_key")):
            session.commit()
        session.rollback()
        session.add(_trip(fleet, vehicle, blob_sha256="a" * 64))
        with pytest.raises(IntegrityError, match=_unique("vehicle_id", "blob_sha256")):
            session.commit()


def _unique(*columns: str) -> str:
    """The message of a violated trips unique constraint on SQLite or PostgreSQL."""
    return (
        f"uq_trips_{'_'.join(columns)}|UNIQUE constraint failed: {', '.join(f'trips.{c}' for c in columns)}"
    )


@pytest.mark.parametrize(
    "row, constraint",
    [
        (lambda f, v: User(fleet_id=f.id, email="x@y.z", role="root"), "ck_users_role"),
        (
            lambda f, v: User(fleet_id=f.id, email="x@y.z", role="driver", driver_id=None),
            "ck_users_driver_has_driver_id",
        ),
        (
            lambda f, v: ApiToken(
                fleet_id=f.id, token_hash="h" * 64, prefix="ecl_x", user_id=None, vehicle_id=None
            ),
            "ck_api_tokens_one_owner",
        ),
        (lambda f, v: _trip(f, v, status="done"), "ck_trips_status"),
    ],
    ids=["unknown-role", "driver-without-driver", "token-without-owner", "bad-trip-status"],
)
def test_check_constraints(session_factory, fleet_vehicle, row, constraint) -> None:
    """The named CHECK refuses the row (both backends put the name in the message): a bare IntegrityError
    would also pass if the check were dropped and some other constraint refused the row instead."""
    fleet, vehicle = fleet_vehicle
    with session_factory() as session:
        session.add(row(fleet, vehicle))
        with pytest.raises(IntegrityError, match=rf"\b{constraint}\b"):
            session.commit()
