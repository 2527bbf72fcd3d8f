"""Who is calling: turning a bearer token into a :class:`Principal` scoped to one fleet.

A principal is a user (with a role) or a vehicle. Every read or write is filtered by
``principal.fleet_id``; a driver additionally sees only trips of their own driver record, and a vehicle
only its own trips. A browser session (app/services/sessions.py) produces the same Principal for its user,
with ``session_id`` instead of ``token_id``, so no code below the authentication cares which was used.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import timedelta
from typing import Literal

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.models import ApiToken, User, utcnow
from app.services.security import TOKEN_PREFIX, hash_token

#: last_used_at is refreshed at most this often, so reads do not write on every request.
LAST_USED_RESOLUTION = timedelta(minutes=1)


@dataclass(frozen=True)
class Principal:
    """The authenticated caller.

    ``kind`` is ``"user"`` (``role`` set; ``driver_id`` set for role driver) or ``"vehicle"``
    (``vehicle_id`` set, ``role`` None). ``token_id`` (API token) or ``session_id`` (browser session of a
    user) identifies the credential (rate limiting, audit).
    """

    kind: Literal["user", "vehicle"]
    fleet_id: int
    token_id: int | None
    user_id: int | None = None
    role: str | None = None
    driver_id: int | None = None
    vehicle_id: int | None = None
    session_id: int | None = None

    @property
    def credential(self) -> tuple[str, int | None]:
        """The credential behind this principal: ``("token", id)`` or ``("session", id)``."""
        if self.session_id is not None:
            return ("session", self.session_id)
        return ("token", self.token_id)

    @property
    def is_vehicle(self) -> bool:
        return self.kind == "vehicle"

    def has_role(self, *roles: str) -> bool:
        return self.kind == "user" and self.role in roles


def authenticate_token(session: Session, token: str) -> Principal | None:
    """The principal owning ``token``, or None when it is unknown or revoked."""
    if not token.startswith(TOKEN_PREFIX):
        return None
    # Core statements, no ORM object: every request and every stream batch runs them
    tokens = ApiToken.__table__
    row = session.execute(
        select(
            tokens.c.id,
            tokens.c.fleet_id,
            tokens.c.user_id,
            tokens.c.vehicle_id,
            tokens.c.revoked_at,
            tokens.c.last_used_at,
        ).where(tokens.c.token_hash == hash_token(token))
    ).one_or_none()
    if row is None or row.revoked_at is not None:
        return None
    now = utcnow()
    if row.last_used_at is None or now - row.last_used_at > LAST_USED_RESOLUTION:
        session.execute(update(tokens).where(tokens.c.id == row.id).values(last_used_at=now))
    if row.vehicle_id is not None:
        return Principal(kind="vehicle", fleet_id=row.fleet_id, token_id=row.id, vehicle_id=row.vehicle_id)
    user = session.get(User, row.user_id)
    if user is None:
        return None
    return Principal(
        kind="user",
        fleet_id=user.fleet_id,
        token_id=row.id,
        user_id=user.id,
        role=user.role,
        driver_id=user.driver_id,
    )
