"""Signing a test client in through the real login form (for API, page and browser tests).

give_password(session_factory, "manager@alpha-fleet.test")    # tenant users have no password
r = sign_in(client, "manager@alpha-fleet.test")              # 303, the ecoleaf_session cookie set
csrf = session_csrf(client)                                   # for unsafe cookie requests: X-CSRF-Token

Every session secret these functions see (the login form's token and cookie, the session cookie, the session's
CSRF token) is handed to the run's secret grep (tests/log_capture.py), also when a child process issued it (a
server of tests/live_server.py or tests/load_client.py, whose ``new_session_secret`` the grep cannot wrap).
"""

from __future__ import annotations

import functools
import re
import sys

from app.db import unit_of_work
from app.services import tenancy
from app.services.security import hash_password

PASSWORD = "correct horse battery staple"
BROWSER_ACCEPT = "text/html,application/xhtml+xml,application/xml;q=0.9,*/*;q=0.8"

_FORM_TOKEN = re.compile(r'action="/login">\s*<input type="hidden" name="csrf_token" value="([^"]+)">')
_META_TOKEN = re.compile(r'<meta name="csrf-token" content="([^"]+)">')
#: the cookies whose values are session secrets (app/api/deps.py, app/frontend/login.py)
_SECRET_COOKIES = ("ecoleaf_session", "ecoleaf_login_csrf")


def _remember(client, *secrets: str) -> None:
    """Give ``secrets`` and the client's secret cookies to the run's secret grep, when it runs (under pytest)."""
    capture = sys.modules.get("tests.log_capture")
    if capture is None:  # a benchmark signing in, outside pytest
        return
    cookies = [client.cookies.get(name) for name in _SECRET_COOKIES]
    capture.SECRETS.session_secrets.update(v for v in (*secrets, *cookies) if v)


@functools.lru_cache(maxsize=16)
def _password_hash(password: str) -> str:
    """One argon2id hash per password for the whole run: a hash costs about half a second of CPU by design, and
    every sign-in still verifies the stored hash for real (a salt shared by test users changes nothing)."""
    return hash_password(password)


def give_password(session_factory, email: str, password: str = PASSWORD) -> None:
    with unit_of_work(session_factory) as session:
        tenancy.user_by_email(session, email).password_hash = _password_hash(password)


def login_form_token(client) -> str:
    """GET /login (which sets the login form's cookie) and return the form's CSRF token (signed out only:
    a signed-in client gets no form)."""
    page = client.get("/login", headers={"Accept": BROWSER_ACCEPT})
    assert page.status_code == 200, page.text
    found = _FORM_TOKEN.search(page.text)
    assert found, "no sign-in form on /login (is the client signed in already?)"
    _remember(client, found.group(1))
    return found.group(1)


def sign_in(client, email: str, password: str = PASSWORD, *, next_path: str | None = None):
    """Post the login form as a browser would; the response is not followed (303 on success)."""
    data = {"email": email, "password": password, "csrf_token": login_form_token(client)}
    if next_path is not None:
        data["next"] = next_path
    response = client.post("/login", data=data, headers={"Accept": BROWSER_ACCEPT}, follow_redirects=False)
    _remember(client)
    return response


def session_csrf(client) -> str:
    """The signed-in session's CSRF token, as a page's script reads it (``<meta name="csrf-token">``)."""
    page = client.get("/login", headers={"Accept": BROWSER_ACCEPT})
    found = _META_TOKEN.search(page.text)
    assert found, "not signed in: /login shows no csrf-token meta"
    _remember(client, found.group(1))
    return found.group(1)
