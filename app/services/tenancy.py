"""Fleets, vehicles, drivers, users and tokens: creation (admin CLI, demo) and scoped reads (API)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session

from app.errors import BadRequest, Conflict, NotFound
from app.models import ROLES, ApiToken, Driver, Fleet, User, Vehicle, utcnow
from app.services.auth import Principal
from app.services.security import hash_password, hash_token, new_token, token_display_prefix

DEFAULT_PROFILE = "diesel_mpv"


@dataclass(frozen=True)
class IssuedToken:
    """A newly created token row and its plaintext (returned once, never stored)."""

    token: ApiToken
    plaintext: str


def create_fleet(session: Session, name: str) -> Fleet:
    name = name.strip()
    if not name:
        raise BadRequest("A fleet needs a non-empty name.", code="invalid-name")
    if session.scalars(select(Fleet).where(Fleet.name == name)).first() is not None:
        raise Conflict(f"A fleet named {name!r} already exists.", code="fleet-exists")
    fleet = Fleet(name=name)
    session.add(fleet)
    session.flush()
    return fleet


def fleet_by_name(session: Session, name: str) -> Fleet:
    fleet = session.scalars(select(Fleet).where(Fleet.name == name)).first()
    if fleet is None:
        raise NotFound(f"No fleet named {name!r}.", code="fleet-not-found")
    return fleet


def create_vehicle(
    session: Session,
    fleet: Fleet,
    name: str,
    *,
    profile: str = DEFAULT_PROFILE,
    vehicle_class: str | None = None,
) -> Vehicle:
    if session.scalars(select(Vehicle).where(Vehicle.fleet_id == fleet.id, Vehicle.name == name)).first():
        raise Conflict(f"Fleet {fleet.name!r} already has a vehicle named {name!r}.", code="vehicle-exists")
    vehicle = Vehicle(fleet_id=fleet.id, name=name, profile=profile, vehicle_class=vehicle_class or profile)
    session.add(vehicle)
    session.flush()
    return vehicle


def create_driver(session: Session, fleet: Fleet, name: str) -> Driver:
    if session.scalars(select(Driver).where(Driver.fleet_id == fleet.id, Driver.name == name)).first():
        raise Conflict(f"Fleet {fleet.name!r} already has a driver named {name!r}.", code="driver-exists")
    driver = Driver(fleet_id=fleet.id, name=name)
    session.add(driver)
    session.flush()
    return driver


def create_user(
    session: Session,
    fleet: Fleet,
    email: str,
    role: str,
    *,
    password: str | None,
    driver_id: int | None = None,
) -> User:
    email = email.strip().lower()
    if "@" not in email:
        raise BadRequest(f"{email!r} is not an e-mail address.", code="invalid-email")
    if role not in ROLES:
        raise BadRequest(f"role must be one of {', '.join(ROLES)}; got {role!r}.", code="invalid-role")
    if role == "driver":
        driver = session.get(Driver, driver_id) if driver_id is not None else None
        if driver is None or driver.fleet_id != fleet.id:
            raise BadRequest(
                "A user with role driver needs a driver of the same fleet.", code="invalid-driver"
            )
    elif driver_id is not None:
        raise BadRequest("Only users with role driver are linked to a driver.", code="invalid-driver")
    if session.scalars(select(User).where(User.email == email)).first() is not None:
        raise Conflict(f"A user with e-mail {email!r} already exists.", code="user-exists")
    try:
        password_hash = hash_password(password) if password is not None else None
    except ValueError as exc:
        raise BadRequest(str(exc), code="weak-password") from exc
    user = User(fleet_id=fleet.id, email=email, role=role, driver_id=driver_id, password_hash=password_hash)
    session.add(user)
    session.flush()
    return user


def user_by_email(session: Session, email: str) -> User:
    user = session.scalars(select(User).where(User.email == email.strip().lower())).first()
    if user is None:
        raise NotFound(f"No user with e-mail {email!r}.", code="user-not-found")
    return user


def create_token(
    session: Session, *, user: User | None = None, vehicle: Vehicle | None = None
) -> IssuedToken:
    """A new token owned by exactly one of ``user`` or ``vehicle``."""
    if (user is None) == (vehicle is None):
        raise ValueError("create_token needs exactly one of user= or vehicle=")
    plaintext = new_token()
    owner_fleet = user.fleet_id if user is not None else vehicle.fleet_id  # type: ignore[union-attr]
    row = ApiToken(
        fleet_id=owner_fleet,
        token_hash=hash_token(plaintext),
        prefix=token_display_prefix(plaintext),
        user_id=user.id if user is not None else None,
        vehicle_id=vehicle.id if vehicle is not None else None,
    )
    session.add(row)
    session.flush()
    return IssuedToken(row, plaintext)


def revoke_tokens(session: Session, *, user: User | None = None, vehicle: Vehicle | None = None) -> int:
    """Revoke every live token of ``user`` or ``vehicle``; returns how many were revoked."""
    query = select(ApiToken).where(ApiToken.revoked_at.is_(None))
    if user is not None:
        query = query.where(ApiToken.user_id == user.id)
    if vehicle is not None:
        query = query.where(ApiToken.vehicle_id == vehicle.id)
    rows = session.scalars(query).all()
    for row in rows:
        row.revoked_at = utcnow()
    session.flush()
    return len(rows)


def get_fleet(session: Session, principal: Principal) -> Fleet:
    fleet = session.get(Fleet, principal.fleet_id)
    if fleet is None:
        raise NotFound("Fleet not found.")
    return fleet


def visible_vehicles(principal: Principal, *columns) -> Select:
    """``SELECT`` of ``columns`` (default: the whole row) over the vehicles ``principal`` may see."""
    query = (
        select(*(columns or (Vehicle,))).select_from(Vehicle).where(Vehicle.fleet_id == principal.fleet_id)
    )
    if principal.is_vehicle:
        query = query.where(Vehicle.id == principal.vehicle_id)
    return query


def list_vehicles(
    session: Session, principal: Principal, *, limit: int, offset: int
) -> tuple[Sequence[Vehicle], int]:
    query = visible_vehicles(principal)
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    return session.scalars(query.order_by(Vehicle.id).limit(limit).offset(offset)).all(), total


def get_vehicle(session: Session, principal: Principal, vehicle_id: int) -> Vehicle:
    vehicle = session.get(Vehicle, vehicle_id)
    if vehicle is None or vehicle.fleet_id != principal.fleet_id:
        raise NotFound(f"Vehicle {vehicle_id} not found.")
    if principal.is_vehicle and vehicle.id != principal.vehicle_id:
        raise NotFound(f"Vehicle {vehicle_id} not found.")
    return vehicle


def visible_drivers(principal: Principal, *columns) -> Select:
    """``SELECT`` of ``columns`` (default: the whole row) over the drivers ``principal`` may see."""
    query = select(*(columns or (Driver,))).select_from(Driver).where(Driver.fleet_id == principal.fleet_id)
    if principal.has_role("driver"):
        query = query.where(Driver.id == principal.driver_id)
    return query


def list_drivers(
    session: Session, principal: Principal, *, limit: int, offset: int
) -> tuple[Sequence[Driver], int]:
    query = visible_drivers(principal)
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    return session.scalars(query.order_by(Driver.id).limit(limit).offset(offset)).all(), total


def get_driver(session: Session, principal: Principal, driver_id: int) -> Driver:
    driver = session.get(Driver, driver_id)
    if driver is None or driver.fleet_id != principal.fleet_id:
        raise NotFound(f"Driver {driver_id} not found.")
    if principal.has_role("driver") and driver.id != principal.driver_id:
        raise NotFound(f"Driver {driver_id} not found.")
    return driver
