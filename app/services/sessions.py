"""People signing in: password check with lockout, browser sessions, and signing out.

A session is an opaque random cookie value (:func:`app.services.security.new_session_secret`); the
``user_sessions`` row keeps only its SHA-256, the session's CSRF token, and its expiry. A session ends
``policy.idle`` after its last use (``last_seen_at`` and ``expires_at`` move forward at most once per
:data:`SEEN_RESOLUTION`, so reads do not write on every request) and at the latest ``policy.max_age`` after
sign-in, or when it is revoked (sign-out, ``ecoleaf session revoke``).

Lockout: ``policy.max_failures`` consecutive wrong passwords lock the account for ``policy.lockout``; while
locked, even the right password is refused. A failed sign-in never says why (unknown e-mail, wrong
password, locked, or a user without a password all look alike, and take the time of one password check).
Vehicles have no users and so never sign in; a driver user signs in like everyone and gets a Principal
with their ``driver_id``, hence the driver role's restrictions everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import TYPE_CHECKING

from sqlalchemy import delete, or_, select
from sqlalchemy.orm import Session

from app.models import User, UserSession, utcnow
from app.services.auth import Principal
from app.services.security import (
    hash_token,
    needs_rehash,
    new_session_secret,
    rehash_password,
    spend_a_verification,
    verify_password,
)

if TYPE_CHECKING:
    from app.config import Settings

#: last_seen_at (and the sliding expiry) is refreshed at most this often.
SEEN_RESOLUTION = timedelta(minutes=1)
#: longer passwords are refused without hashing them (no ecoleaf password is this long).
MAX_PASSWORD_CHARS = 1024


@dataclass(frozen=True)
class SessionPolicy:
    """How long sessions last and when failed sign-ins lock an account."""

    idle: timedelta
    max_age: timedelta
    max_failures: int
    lockout: timedelta

    @classmethod
    def from_settings(cls, settings: Settings) -> SessionPolicy:
        return cls(
            idle=timedelta(hours=settings.session_hours),
            max_age=timedelta(hours=settings.session_max_hours),
            max_failures=settings.login_max_failures,
            lockout=timedelta(minutes=settings.login_lockout_minutes),
        )


@dataclass(frozen=True)
class BrowserLogin:
    """A signed-in person: their Principal, the session row's id, its CSRF token, and their e-mail."""

    principal: Principal
    session_id: int
    csrf_token: str
    email: str


@dataclass(frozen=True)
class NewSession:
    """A session just created by :func:`sign_in`; ``cookie`` is the plaintext value (set it, never store it)."""

    login: BrowserLogin
    cookie: str


def _login(user: User, row: UserSession) -> BrowserLogin:
    principal = Principal(
        kind="user",
        fleet_id=user.fleet_id,
        token_id=None,
        user_id=user.id,
        role=user.role,
        driver_id=user.driver_id,
        session_id=row.id,
    )
    return BrowserLogin(principal=principal, session_id=row.id, csrf_token=row.csrf_token, email=user.email)


def sign_in(
    session: Session, email: str, password: str, policy: SessionPolicy, *, now: datetime | None = None
) -> NewSession | None:
    """A new session for the user with ``email`` and ``password``, or None (for every kind of failure).

    A wrong password counts towards the lockout (flushed, so commit also when None is returned); a
    success resets the count and replaces a legacy or outdated password hash with a fresh argon2id one.
    """
    now = now or utcnow()
    user = session.scalars(select(User).where(User.email == email.strip().lower())).one_or_none()
    if len(password) > MAX_PASSWORD_CHARS:
        return None
    if user is None or not user.password_hash:
        spend_a_verification(password)
        return None
    if user.locked_until is not None:
        if user.locked_until > now:
            spend_a_verification(password)
            return None
        user.locked_until, user.failed_logins = None, 0  # the lock is over: count afresh
        session.flush()
    if not verify_password(password, user.password_hash):
        user.failed_logins = User.failed_logins + 1  # one UPDATE ... SET failed_logins = failed_logins + 1
        session.flush()
        session.refresh(user, ["failed_logins"])
        if user.failed_logins >= policy.max_failures:
            user.locked_until = now + policy.lockout
            session.flush()
        return None
    user.failed_logins = 0
    if needs_rehash(user.password_hash):
        user.password_hash = rehash_password(password)
    cookie = new_session_secret()
    row = UserSession(
        user_id=user.id,
        token_hash=hash_token(cookie),
        csrf_token=new_session_secret(),
        created_at=now,
        last_seen_at=now,
        expires_at=now + min(policy.idle, policy.max_age),
    )
    session.add(row)
    session.flush()
    return NewSession(login=_login(user, row), cookie=cookie)


def authenticate_session(
    session: Session, cookie: str, policy: SessionPolicy, *, now: datetime | None = None
) -> BrowserLogin | None:
    """The signed-in person behind a session cookie, or None when it is unknown, expired or revoked.

    Using a session pushes its expiry to ``policy.idle`` from now (never past ``policy.max_age`` after
    sign-in), at most once per :data:`SEEN_RESOLUTION`.
    """
    now = now or utcnow()
    row = session.scalars(
        select(UserSession).where(UserSession.token_hash == hash_token(cookie))
    ).one_or_none()
    if row is None or row.revoked_at is not None or row.expires_at <= now:
        return None
    user = session.get(User, row.user_id)
    if user is None:
        return None
    if row.last_seen_at is None or now - row.last_seen_at >= SEEN_RESOLUTION:
        row.last_seen_at = now
        row.expires_at = min(now + policy.idle, row.created_at + policy.max_age)
        session.flush()
    return _login(user, row)


def sign_out(session: Session, session_id: int) -> None:
    """Revoke one session (its cookie no longer authenticates)."""
    row = session.get(UserSession, session_id)
    if row is not None and row.revoked_at is None:
        row.revoked_at = utcnow()
        session.flush()


def revoke_user_sessions(session: Session, user: User) -> int:
    """Revoke every live session of ``user`` (e.g. after a password reset); returns how many."""
    now = utcnow()
    rows = session.scalars(
        select(UserSession).where(
            UserSession.user_id == user.id, UserSession.revoked_at.is_(None), UserSession.expires_at > now
        )
    ).all()
    for row in rows:
        row.revoked_at = now
    session.flush()
    return len(rows)


def prune_sessions(session: Session, older_than: timedelta, *, now: datetime | None = None) -> int:
    """Delete the sessions that expired or were revoked more than ``older_than`` ago (they can never
    authenticate again; the recent ones stay a while for an operator to look at); returns how many."""
    cutoff = (now or utcnow()) - older_than
    ended = or_(UserSession.expires_at < cutoff, UserSession.revoked_at < cutoff)
    return session.execute(delete(UserSession).where(ended)).rowcount
