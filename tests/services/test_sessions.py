"""Signing in (lockout, rehash) and session lifetime (sliding expiry, hard cap, revocation) at the service level."""

from __future__ import annotations

import os
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import select

from app.db import unit_of_work
from app.models import User, UserSession
from app.services import sessions, tenancy
from app.services.security import hash_password, hash_token
from app.services.sessions import SessionPolicy
from tests.services.test_security import legacy_scrypt_hash

PASSWORD = "correct horse battery staple"
EMAIL = "manager@alpha-fleet.test"
POLICY = SessionPolicy(
    idle=timedelta(hours=12), max_age=timedelta(hours=24), max_failures=3, lockout=timedelta(minutes=15)
)
T0 = datetime(2026, 3, 2, 8, 0, tzinfo=UTC)


@pytest.fixture
def manager(session_factory, tenant) -> int:
    with unit_of_work(session_factory) as session:
        user = tenancy.user_by_email(session, EMAIL)
        user.password_hash = hash_password(PASSWORD)
        return user.id


def _user(session_factory, user_id: int) -> User:
    with session_factory() as session:
        return session.get(User, user_id)


def test_sign_in_creates_a_session_holding_only_the_cookies_hash(session_factory, tenant, manager):
    with unit_of_work(session_factory) as session:
        created = sessions.sign_in(session, "  Manager@Alpha-Fleet.test ", PASSWORD, POLICY, now=T0)
    assert created is not None
    principal = created.login.principal
    assert (principal.kind, principal.role, principal.user_id, principal.fleet_id) == (
        "user",
        "manager",
        manager,
        tenant.fleet_id,
    )
    assert principal.token_id is None and principal.credential == ("session", created.login.session_id)
    with session_factory() as session:
        row = session.get(UserSession, created.login.session_id)
        assert row.token_hash == hash_token(created.cookie) and row.token_hash != created.cookie
        assert row.csrf_token == created.login.csrf_token and len(row.csrf_token) == 43
        assert (row.created_at, row.last_seen_at, row.expires_at) == (T0, T0, T0 + timedelta(hours=12))
        assert row.revoked_at is None


def test_sessions_slide_at_most_once_a_minute_and_never_past_the_cap(session_factory, tenant, manager):
    with unit_of_work(session_factory) as session:
        cookie = sessions.sign_in(session, EMAIL, PASSWORD, POLICY, now=T0).cookie

    def use(at: datetime):
        with unit_of_work(session_factory) as session:
            login = sessions.authenticate_session(session, cookie, POLICY, now=at)
            row = session.scalars(select(UserSession)).one()
            return login, row.last_seen_at, row.expires_at

    login, seen, expires = use(T0 + timedelta(seconds=30))
    assert login is not None and (seen, expires) == (T0, T0 + timedelta(hours=12))  # not written again
    at = T0 + timedelta(hours=11)
    login, seen, expires = use(at)
    assert (seen, expires) == (at, at + timedelta(hours=12))  # slid forward
    at = T0 + timedelta(hours=20)
    login, seen, expires = use(at)
    assert (seen, expires) == (at, T0 + timedelta(hours=24))  # capped at max_age after sign-in
    assert use(T0 + timedelta(hours=24))[0] is None  # expired at the cap, however used
    # an idle session ends idle after its last use
    with unit_of_work(session_factory) as session:
        idle_cookie = sessions.sign_in(session, EMAIL, PASSWORD, POLICY, now=T0).cookie
    with unit_of_work(session_factory) as session:
        assert sessions.authenticate_session(
            session, idle_cookie, POLICY, now=T0 + timedelta(hours=11, minutes=59)
        )
        assert (
            sessions.authenticate_session(session, idle_cookie, POLICY, now=T0 + timedelta(hours=24)) is None
        )
        assert sessions.authenticate_session(session, "not-a-session", POLICY, now=T0) is None


def test_revoked_sessions_no_longer_authenticate(session_factory, tenant, manager):
    with unit_of_work(session_factory) as session:
        first = sessions.sign_in(session, EMAIL, PASSWORD, POLICY)
        second = sessions.sign_in(session, EMAIL, PASSWORD, POLICY)
    with unit_of_work(session_factory) as session:
        sessions.sign_out(session, first.login.session_id)
    with unit_of_work(session_factory) as session:
        assert sessions.authenticate_session(session, first.cookie, POLICY) is None
        assert (
            sessions.authenticate_session(session, second.cookie, POLICY).session_id
            == second.login.session_id
        )
        assert sessions.revoke_user_sessions(session, session.get(User, manager)) == 1
    with unit_of_work(session_factory) as session:
        assert sessions.authenticate_session(session, second.cookie, POLICY) is None


def test_lockout_after_consecutive_failures_then_the_right_password_works_again(
    session_factory, tenant, manager
):
    for attempt in range(1, 4):
        with unit_of_work(session_factory) as session:
            assert sessions.sign_in(session, EMAIL, "wrong password!", POLICY, now=T0) is None
        user = _user(session_factory, manager)
        assert user.failed_logins == attempt
        assert user.locked_until == (T0 + timedelta(minutes=15) if attempt == 3 else None)
    locked_at = T0 + timedelta(minutes=14, seconds=59)
    with unit_of_work(session_factory) as session:
        assert sessions.sign_in(session, EMAIL, PASSWORD, POLICY, now=locked_at) is None  # even the right one
    assert _user(session_factory, manager).failed_logins == 3  # attempts while locked change nothing
    with unit_of_work(session_factory) as session:
        assert sessions.sign_in(session, EMAIL, PASSWORD, POLICY, now=T0 + timedelta(minutes=15)) is not None
    user = _user(session_factory, manager)
    assert (user.failed_logins, user.locked_until) == (0, None)


def test_a_success_resets_the_count_and_an_expired_lock_starts_a_fresh_count(
    session_factory, tenant, manager
):
    with unit_of_work(session_factory) as session:
        for _ in range(2):
            assert sessions.sign_in(session, EMAIL, "wrong password!", POLICY, now=T0) is None
        assert sessions.sign_in(session, EMAIL, PASSWORD, POLICY, now=T0) is not None
    assert _user(session_factory, manager).failed_logins == 0
    with unit_of_work(session_factory) as session:
        user = session.get(User, manager)
        user.failed_logins, user.locked_until = 3, T0 - timedelta(seconds=1)
    with unit_of_work(session_factory) as session:
        assert sessions.sign_in(session, EMAIL, "wrong password!", POLICY, now=T0) is None
    user = _user(session_factory, manager)
    assert (user.failed_logins, user.locked_until) == (1, None)


def test_every_failure_looks_alike(session_factory, tenant, manager):
    with unit_of_work(session_factory) as session:
        assert sessions.sign_in(session, "nobody@alpha-fleet.test", PASSWORD, POLICY) is None
        assert (
            sessions.sign_in(session, "viewer@alpha-fleet.test", PASSWORD, POLICY) is None
        )  # no password set
        assert sessions.sign_in(session, EMAIL, "x" * 5000, POLICY) is None  # absurdly long: not even hashed
        assert session.scalars(select(UserSession)).all() == []


def test_a_legacy_scrypt_hash_is_replaced_by_argon2id_on_sign_in(session_factory, tenant, manager):
    legacy = legacy_scrypt_hash(PASSWORD, os.urandom(16))
    with unit_of_work(session_factory) as session:
        session.get(User, manager).password_hash = legacy
    with unit_of_work(session_factory) as session:
        assert sessions.sign_in(session, EMAIL, "wrong password!", POLICY) is None
    assert _user(session_factory, manager).password_hash == legacy  # a failure rehashes nothing
    with unit_of_work(session_factory) as session:
        assert sessions.sign_in(session, EMAIL, PASSWORD, POLICY) is not None
    stored = _user(session_factory, manager).password_hash
    assert stored.startswith("$argon2id$v=19$m=65536,t=3,p=4$")
    with unit_of_work(session_factory) as session:
        assert sessions.sign_in(session, EMAIL, PASSWORD, POLICY) is not None  # the new hash works
    assert _user(session_factory, manager).password_hash == stored  # and is not rewritten again


def test_a_driver_signs_in_with_the_driver_role(session_factory, tenant):
    with unit_of_work(session_factory) as session:
        tenancy.user_by_email(session, "driver@alpha-fleet.test").password_hash = hash_password(PASSWORD)
    with unit_of_work(session_factory) as session:
        principal = sessions.sign_in(session, "driver@alpha-fleet.test", PASSWORD, POLICY).login.principal
    assert (principal.role, principal.driver_id, principal.has_role("driver")) == (
        "driver",
        tenant.driver_id,
        True,
    )


def test_policy_from_settings(settings):
    tuned = settings.model_copy(
        update={
            "session_hours": 2,
            "session_max_hours": 10,
            "login_max_failures": 7,
            "login_lockout_minutes": 1.5,
        }
    )
    assert SessionPolicy.from_settings(tuned) == SessionPolicy(
        idle=timedelta(hours=2), max_age=timedelta(hours=10), max_failures=7, lockout=timedelta(seconds=90)
    )


def test_ended_sessions_are_pruned_after_the_keep_period(session_factory, tenant, manager):
    with unit_of_work(session_factory) as session:
        live = sessions.sign_in(session, EMAIL, PASSWORD, POLICY, now=T0).login.session_id
        expired = sessions.sign_in(
            session, EMAIL, PASSWORD, POLICY, now=T0 - timedelta(days=9)
        ).login.session_id
        revoked = sessions.sign_in(session, EMAIL, PASSWORD, POLICY, now=T0).login.session_id
        session.get(UserSession, revoked).revoked_at = T0 - timedelta(days=8)
        recent = sessions.sign_in(
            session, EMAIL, PASSWORD, POLICY, now=T0 - timedelta(days=3)
        ).login.session_id
    with unit_of_work(session_factory) as session:
        assert sessions.prune_sessions(session, timedelta(days=7), now=T0) == 2
    with session_factory() as session:
        left = set(session.scalars(select(UserSession.id)))
    assert {live, recent} <= left and not ({expired, revoked} & left)  # expired 3 days ago: kept a while
