"""Signing in through the login form, the session cookie as an API credential, CSRF, lockout and rate limits."""

from __future__ import annotations

import hashlib
import os
import re
from datetime import timedelta
from urllib.parse import urlencode

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from app.api.deps import SESSION_COOKIE
from app.db import unit_of_work
from app.main import create_app
from app.models import ColumnMapping, User, UserSession, utcnow
from app.services import tenancy
from tests.services.test_security import legacy_scrypt_hash
from tests.signin import BROWSER_ACCEPT, PASSWORD, give_password, login_form_token, session_csrf, sign_in

MANAGER = "manager@alpha-fleet.test"
HTML = {"Accept": BROWSER_ACCEPT}


def _cookie(response, name: str = SESSION_COOKIE) -> tuple[str, dict[str, str]] | None:
    """The value and attributes (lower-case names) of the Set-Cookie for ``name``, or None."""
    for header in response.headers.get_list("set-cookie"):
        first, *attributes = [part.strip() for part in header.split(";")]
        key, _, value = first.partition("=")
        if key == name:
            attrs = {}
            for attribute in attributes:
                attr, _, attr_value = attribute.partition("=")
                attrs[attr.lower()] = attr_value
            return value, attrs
    return None


def _session_rows(session_factory) -> list[UserSession]:
    with session_factory() as session:
        return list(session.scalars(select(UserSession).order_by(UserSession.id)))


def _user(session_factory, email: str) -> User:
    with session_factory() as session:
        return tenancy.user_by_email(session, email)


def _error(page_html: str) -> str:
    found = re.search(r'<p class="alert alert-error" role="alert">(.*?)</p>', page_html, re.DOTALL)
    return found.group(1) if found else ""


@pytest.fixture
def manager(session_factory, tenant) -> str:
    give_password(session_factory, MANAGER)
    return MANAGER


def test_sign_in_sets_the_session_cookie_with_exactly_these_flags(client, tenant, manager, session_factory):
    r = sign_in(client, manager, next_path="/trips?vehicle_id=1")
    assert r.status_code == 303 and r.headers["location"] == "/trips?vehicle_id=1"
    value, attrs = _cookie(r)
    assert attrs == {"httponly": "", "path": "/", "samesite": "lax"}  # no Secure in development, no Max-Age
    assert re.fullmatch(r"[A-Za-z0-9_-]{43}", value)
    cleared = _cookie(r, "ecoleaf_login_csrf")
    assert cleared[1]["max-age"] == "0" and cleared[1]["path"] == "/login"
    [row] = _session_rows(session_factory)
    assert row.token_hash == hashlib.sha256(value.encode()).hexdigest()  # only the hash is stored
    assert value not in (row.token_hash, row.csrf_token)
    assert timedelta(hours=11, minutes=59) < row.expires_at - utcnow() <= timedelta(hours=12)
    me = client.get("/api/v1/me").json()  # the cookie is an API credential too
    assert (me["kind"], me["role"], me["user_id"], me["fleet"]["id"]) == (
        "user",
        "manager",
        _user(session_factory, manager).id,
        tenant.fleet_id,
    )
    # signing in again from a browser that holds a session (a form opened before): the old session ends
    client.cookies.delete(SESSION_COOKIE)
    token = login_form_token(client)
    client.cookies.set(SESSION_COOKIE, value)
    form = {"email": manager, "password": PASSWORD, "csrf_token": token}
    again = client.post("/login", data=form, headers=HTML, follow_redirects=False)
    assert again.status_code == 303
    assert again.headers["location"] == "/fleet"  # without next: the person's home page
    assert [r.revoked_at is not None for r in _session_rows(session_factory)] == [True, False]


def test_outside_development_the_cookie_is_secure(settings, tenant, manager):
    production = settings.model_copy(update={"env": "production", "secret_key": "s" * 32})
    with TestClient(create_app(production), base_url="https://testserver") as client:
        page = client.get("/login", headers=HTML)
        assert _cookie(page, "ecoleaf_login_csrf")[1]["secure"] == ""
        r = sign_in(client, manager)
        assert r.status_code == 303
        assert _cookie(r)[1] == {"httponly": "", "path": "/", "samesite": "lax", "secure": ""}
    forced_off = production.model_copy(update={"cookie_secure": False})
    assert (production.secure_cookies, forced_off.secure_cookies, settings.secure_cookies) == (
        True,
        False,
        False,
    )


def test_wrong_password_and_unknown_email_get_the_same_answer(client, tenant, manager, session_factory):
    wrong = sign_in(client, manager, "not the password")
    unknown = sign_in(client, "nobody@alpha-fleet.test", "not the password")
    no_password = sign_in(client, "viewer@alpha-fleet.test", "not the password")  # a token-only user
    for r, email in (
        (wrong, manager),
        (unknown, "nobody@alpha-fleet.test"),
        (no_password, "viewer@alpha-fleet.test"),
    ):
        assert r.status_code == 401 and r.headers["content-type"].startswith("text/html")
        assert _cookie(r) is None
        assert _error(r.text).endswith(
            "Wrong e-mail or password. After 5 wrong passwords in a row an account is locked for 15 minutes."
        )
        assert (
            f'value="{email}"' in r.text and "not the password" not in r.text
        )  # the password is never echoed
    normalised = [
        r.text.replace(e, "EMAIL") for r, e in ((wrong, manager), (unknown, "nobody@alpha-fleet.test"))
    ]
    assert normalised[0] == normalised[1]
    assert _session_rows(session_factory) == []
    assert _user(session_factory, manager).failed_logins == 1


def test_an_account_locks_after_n_failures_and_opens_again_after_locked_until(
    settings, tenant, manager, session_factory
):
    tuned = settings.model_copy(update={"login_max_failures": 3, "login_lockout_minutes": 15})
    with TestClient(create_app(tuned)) as client:
        wrong = [sign_in(client, manager, "not the password") for _ in range(3)]
        assert [r.status_code for r in wrong] == [401, 401, 401]
        user = _user(session_factory, manager)
        assert user.failed_logins == 3
        assert timedelta(minutes=14, seconds=50) < user.locked_until - utcnow() <= timedelta(minutes=15)
        locked = sign_in(client, manager)  # the right password
        assert locked.status_code == 401 and _cookie(locked) is None
        assert _error(locked.text) == _error(wrong[0].text)  # nothing says "locked" or "exists"
        assert _session_rows(session_factory) == []
        with unit_of_work(session_factory) as session:  # time passes: the lock is over
            tenancy.user_by_email(session, manager).locked_until = utcnow() - timedelta(seconds=1)
        opened = sign_in(client, manager)
        assert opened.status_code == 303 and opened.headers["location"] == "/fleet"
        assert _cookie(opened) is not None
    user = _user(session_factory, manager)
    assert (user.failed_logins, user.locked_until) == (0, None)


def test_sign_in_attempts_are_rate_limited_per_address(settings, tenant, manager, session_factory):
    limited = settings.model_copy(update={"login_attempts_per_minute": 3})
    with TestClient(create_app(limited)) as client:
        statuses = [sign_in(client, manager, "not the password").status_code for _ in range(3)]
        refused = sign_in(client, manager)  # even the right password, from this address
        assert statuses == [401, 401, 401]
        assert refused.status_code == 429 and 1 <= int(refused.headers["retry-after"]) <= 60
        assert _error(refused.text).endswith(
            "Too many sign-in attempts from your address. Wait a minute, then try again."
        )
        assert _cookie(refused) is None
        assert (
            client.get("/api/v1/me", headers=tenant.auth("admin")).json()["role"] == "admin"
        )  # the API is not
    assert _user(session_factory, manager).failed_logins == 3  # the refused attempt was not even tried


def test_the_login_form_needs_its_own_csrf_token(client, tenant, manager, session_factory, settings):
    form = {"email": manager, "password": PASSWORD}
    no_token = client.post("/login", data=form, headers=HTML)
    assert no_token.status_code == 403 and "This sign-in form had expired" in _error(no_token.text)
    with TestClient(create_app(settings)) as elsewhere:  # a token of another browser (an attacker's)
        foreign = login_form_token(elsewhere)
    login_form_token(client)
    stolen = client.post("/login", data=form | {"csrf_token": foreign}, headers=HTML)
    assert stolen.status_code == 403 and _cookie(stolen) is None
    client.cookies.clear()
    no_cookie = client.post("/login", data=form | {"csrf_token": foreign}, headers=HTML)
    assert no_cookie.status_code == 403
    assert _session_rows(session_factory) == [] and _user(session_factory, manager).failed_logins == 0


def test_next_only_leads_to_this_site(client, tenant, manager):
    for hostile in (
        "//evil.example/x",
        "https://evil.example/",
        "/\\evil.example",
        "/login",
        "javascript:alert(1)",
    ):
        assert (
            f'name="next" value="{hostile}"'
            not in client.get("/login", params={"next": hostile}, headers=HTML).text
        )
        r = sign_in(client, manager, next_path=hostile)
        assert r.headers["location"] == "/fleet", hostile
        client.cookies.clear()
    sign_in(client, manager)
    page = client.get("/login", params={"next": "/trips/7"}, headers=HTML)
    assert 'href="/trips/7">Continue</a>' in page.text  # signed in: the page offers to continue there


def test_cookie_requests_that_change_something_need_the_csrf_token(client, tenant, manager, session_factory):
    sign_in(client, manager)
    csrf = session_csrf(client)
    body = {"source_name": "Vitesse (km/h)", "target": "speed_kmh"}
    for headers in ({}, {"X-CSRF-Token": "wrong"}, {"X-CSRF-Token": csrf[:-1]}):
        r = client.put("/api/v1/column-mappings", json=body, headers=headers)
        assert r.status_code == 403 and r.headers["content-type"] == "application/problem+json"
        assert r.json()["code"] == "csrf-failed" and csrf not in r.text
    assert client.get("/api/v1/column-mappings").json()["total"] == 0  # nothing was saved; GET needs no token
    saved = client.put("/api/v1/column-mappings", json=body, headers={"X-CSRF-Token": csrf})
    assert saved.status_code == 201 and saved.json()["target"] == "speed_kmh"
    mapping_id = saved.json()["id"]
    # an HTML form carries the token as the form field csrf_token
    form = {"headers": {"Content-Type": "application/x-www-form-urlencoded"}}
    r = client.request(
        "DELETE", f"/api/v1/column-mappings/{mapping_id}", content=urlencode({"csrf_token": "x"}), **form
    )
    assert r.json()["code"] == "csrf-failed"
    r = client.request(
        "DELETE", f"/api/v1/column-mappings/{mapping_id}", content=urlencode({"csrf_token": csrf}), **form
    )
    assert r.status_code == 204
    with session_factory() as session:
        assert session.scalars(select(ColumnMapping)).all() == []
    # a multipart body is never read for the token: an upload with a cookie sends the header
    upload = client.post(
        "/api/v1/trips", files={"file": ("t.csv", b"t_s,speed_mps\n0,1\n")}, data={"csrf_token": csrf}
    )
    assert upload.status_code == 403 and upload.json()["code"] == "csrf-failed"


def test_bearer_requests_need_no_csrf_token_even_beside_a_cookie(client, tenant, manager):
    body = {"source_name": "Régime (tr/min)", "target": "rpm"}
    r = client.put("/api/v1/column-mappings", json=body, headers=tenant.auth("admin"))
    assert r.status_code == 201 and r.json()["source_name"] == "Régime (tr/min)"
    sign_in(client, manager)  # now the client also holds a session cookie: the bearer token still wins
    r = client.put("/api/v1/column-mappings", json=body, headers=tenant.auth("viewer"))
    assert (
        r.status_code == 403 and r.json()["code"] == "forbidden"
    )  # the viewer's token, not the manager's cookie


def test_sign_out_revokes_the_session(client, tenant, manager, session_factory):
    sign_in(client, manager)
    cookie = client.cookies[SESSION_COOKIE]
    csrf = session_csrf(client)
    stale = client.post("/logout", data={"csrf_token": "stale-page"}, follow_redirects=False)
    assert (stale.status_code, stale.headers["location"]) == (303, "/login")
    assert _cookie(stale) is None and client.get("/api/v1/me").status_code == 200  # still signed in
    r = client.post("/logout", data={"csrf_token": csrf}, follow_redirects=False)
    assert (r.status_code, r.headers["location"]) == (303, "/login")
    assert _cookie(r)[0] in ('""', "") and _cookie(r)[1]["max-age"] == "0"
    [row] = _session_rows(session_factory)
    assert row.revoked_at is not None
    client.cookies.clear()
    old = client.get("/api/v1/me", headers={"Cookie": f"{SESSION_COOKIE}={cookie}"})
    assert (
        old.status_code == 401
        and old.json()["detail"] == "The session has ended (signed out or expired); sign in again."
    )
    assert cookie not in old.text
    page = client.get("/login", headers=HTML | {"Cookie": f"{SESSION_COOKIE}={cookie}"})
    assert 'action="/login"' in page.text and "Sign out" not in page.text  # the form again, no shell account
    assert _cookie(page)[1]["max-age"] == "0"  # and the dead cookie is dropped


def test_a_drivers_cookie_reads_only_their_own_records(client, tenant, session_factory):
    give_password(session_factory, "driver@alpha-fleet.test")
    r = sign_in(client, "driver@alpha-fleet.test")
    assert r.headers["location"] == f"/drivers/{tenant.driver_id}"
    me = client.get("/api/v1/me").json()
    assert (me["role"], me["driver_id"]) == ("driver", tenant.driver_id)
    own = client.get(f"/api/v1/drivers/{tenant.driver_id}")
    assert own.status_code == 200 and own.json()["id"] == tenant.driver_id
    other = client.get(f"/api/v1/drivers/{tenant.other_driver_id}")
    never = client.get("/api/v1/drivers/10000")
    assert other.status_code == never.status_code == 404
    assert other.json()["detail"].replace(str(tenant.other_driver_id), "N") == never.json()["detail"].replace(
        "10000", "N"
    )
    assert [d["id"] for d in client.get("/api/v1/drivers").json()["items"]] == [tenant.driver_id]
    home = client.get("/", headers=HTML, follow_redirects=False)
    assert (home.status_code, home.headers["location"]) == (303, f"/drivers/{tenant.driver_id}")


def test_root_sends_a_signed_in_browser_home_and_others_as_before(client, tenant, manager):
    assert client.get("/", headers=HTML).text.count('href="/login"') >= 1  # the landing page: Sign in
    sign_in(client, manager)
    home = client.get("/", headers=HTML, follow_redirects=False)
    assert (home.status_code, home.headers["location"]) == (303, "/fleet")
    api = client.get("/", headers={"Accept": "application/json"}, follow_redirects=False)
    assert (api.status_code, api.headers["location"]) == (307, "/docs")


def test_a_legacy_password_hash_is_upgraded_by_signing_in(client, tenant, session_factory):
    with unit_of_work(session_factory) as session:
        tenancy.user_by_email(session, MANAGER).password_hash = legacy_scrypt_hash(PASSWORD, os.urandom(16))
    assert sign_in(client, MANAGER).status_code == 303
    assert _user(session_factory, MANAGER).password_hash.startswith("$argon2id$v=19$m=65536,t=3,p=4$")
    client.cookies.clear()
    assert sign_in(client, MANAGER).status_code == 303  # the new hash verifies


SECURITY_HEADERS = {
    "content-security-policy": (
        "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
        "frame-ancestors 'none'; base-uri 'self'; form-action 'self'"
    ),
    "x-content-type-options": "nosniff",
    "referrer-policy": "same-origin",
    "x-frame-options": "DENY",
}


def test_security_headers_on_pages_api_static_files_and_errors(client, tenant, manager):
    responses = {
        "landing": client.get("/", headers=HTML),
        "login page": client.get("/login", headers=HTML),
        "failed sign-in": sign_in(client, manager, "not the password"),
        "api 401": client.get("/api/v1/me"),
        "api 200": client.get("/api/v1/me", headers=tenant.auth("viewer")),
        "api 404": client.get("/api/v1/trips/999", headers=tenant.auth("viewer")),
        "health": client.get("/healthz"),
        "docs": client.get("/docs"),
        "schema": client.get("/openapi.json"),
        "stylesheet": client.get("/static/ecoleaf/ecoleaf.css"),
        "swagger asset": client.get("/static/swagger-ui/swagger-ui-bundle.js"),
        "no such page": client.get("/no-such-page", headers=HTML),
        "redirect": client.get("/", follow_redirects=False),
    }
    for what, r in responses.items():
        assert {name: r.headers.get(name) for name in SECURITY_HEADERS} == SECURITY_HEADERS, what
        assert "strict-transport-security" not in r.headers, what  # plain HTTP: HSTS would be ignored
    assert "unsafe-inline" not in responses["docs"].headers["content-security-policy"]
    assert "<script>" not in responses["docs"].text  # /docs has no inline script: its start-up is a file
    init = client.get("/static/ecoleaf/swagger-init.js")
    assert "SwaggerUIBundle(" in init.text and init.headers["content-type"].startswith("text/javascript")


def test_https_responses_carry_strict_transport_security(settings, tenant):
    # the scheme as uvicorn gives it behind a trusted TLS proxy (X-Forwarded-Proto: https)
    with TestClient(create_app(settings), base_url="https://testserver") as client:
        for r in (client.get("/healthz"), client.get("/api/v1/me"), client.get("/login", headers=HTML)):
            assert r.headers["strict-transport-security"] == "max-age=31536000", r.url
            assert r.headers["x-content-type-options"] == "nosniff"
