"""Fleets and what belongs to them: users, vehicles, drivers and API tokens."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, CheckConstraint, ForeignKey, Index, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from app.models.base import Base, CreatedMixin, TimestampMixin, UtcDateTime

ROLES = ("admin", "manager", "viewer", "driver")


class Fleet(CreatedMixin, Base):
    __tablename__ = "fleets"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)


class Driver(CreatedMixin, Base):
    __tablename__ = "drivers"
    __table_args__ = (UniqueConstraint("fleet_id", "name"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    fleet_id: Mapped[int] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(200))


class ColumnMapping(CreatedMixin, Base):
    """A fleet's own name for a canonical column: ``source_name`` (a header as its logger writes it, e.g.
    ``Vitesse (km/h)``) read as ``target`` (a canonical header with its unit, e.g. ``speed_kmh``)."""

    __tablename__ = "column_mappings"
    __table_args__ = (UniqueConstraint("fleet_id", "source_name"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    fleet_id: Mapped[int] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"))
    source_name: Mapped[str] = mapped_column(String(255))
    target: Mapped[str] = mapped_column(String(100))


class Vehicle(CreatedMixin, Base):
    __tablename__ = "vehicles"
    __table_args__ = (UniqueConstraint("fleet_id", "name"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    fleet_id: Mapped[int] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(200))
    profile: Mapped[str] = mapped_column(String(100), default="diesel_mpv")
    vehicle_class: Mapped[str] = mapped_column(String(100), default="diesel_mpv")


class VehicleDbc(TimestampMixin, Base):
    """A vehicle's DBC file: its CAN uploads are decoded with it (app/services/vehicle_dbc.py). ``content`` is the
    file's text, ``sha256`` its hash (UTF-8), ``dbc_map`` signal name -> canonical column for signals whose names
    do not map by themselves."""

    __tablename__ = "vehicle_dbcs"

    vehicle_id: Mapped[int] = mapped_column(ForeignKey("vehicles.id", ondelete="CASCADE"), primary_key=True)
    filename: Mapped[str] = mapped_column(String(255))
    sha256: Mapped[str] = mapped_column(String(64))
    content: Mapped[str] = mapped_column(Text)
    dbc_map: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)


class User(CreatedMixin, Base):
    __tablename__ = "users"
    __table_args__ = (
        CheckConstraint("role IN ('admin', 'manager', 'viewer', 'driver')", name="role"),
        CheckConstraint("role <> 'driver' OR driver_id IS NOT NULL", name="driver_has_driver_id"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    fleet_id: Mapped[int] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"), index=True)
    email: Mapped[str] = mapped_column(String(320), unique=True)
    role: Mapped[str] = mapped_column(String(16))
    driver_id: Mapped[int | None] = mapped_column(ForeignKey("drivers.id", ondelete="SET NULL"))
    password_hash: Mapped[str | None] = mapped_column(String(300))
    #: consecutive failed logins; reset by a successful one
    failed_logins: Mapped[int] = mapped_column(default=0, server_default="0")
    #: no login accepted before this instant (set after too many failed logins)
    locked_until: Mapped[datetime | None] = mapped_column(UtcDateTime())


class UserSession(CreatedMixin, Base):
    """A person's browser login: the cookie's SHA-256 (never the value), its CSRF token, expiry, revocation."""

    __tablename__ = "user_sessions"

    id: Mapped[int] = mapped_column(primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    csrf_token: Mapped[str] = mapped_column(String(64))
    expires_at: Mapped[datetime] = mapped_column(UtcDateTime())
    last_seen_at: Mapped[datetime | None] = mapped_column(UtcDateTime())
    revoked_at: Mapped[datetime | None] = mapped_column(UtcDateTime())


class ApiToken(CreatedMixin, Base):
    __tablename__ = "api_tokens"
    __table_args__ = (
        CheckConstraint("(user_id IS NULL) <> (vehicle_id IS NULL)", name="one_owner"),
        Index("ix_api_tokens_fleet_id", "fleet_id"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    fleet_id: Mapped[int] = mapped_column(ForeignKey("fleets.id", ondelete="CASCADE"))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    prefix: Mapped[str] = mapped_column(String(16))
    user_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"))
    vehicle_id: Mapped[int | None] = mapped_column(ForeignKey("vehicles.id", ondelete="CASCADE"))
    last_used_at: Mapped[datetime | None] = mapped_column(UtcDateTime())
    revoked_at: Mapped[datetime | None] = mapped_column(UtcDateTime())
