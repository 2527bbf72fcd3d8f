"""The page shell: the page dependency (redirect to /login), role-aware navigation, the leaf badge macro."""

from __future__ import annotations

import re

import pytest
from fastapi import APIRouter, Request
from fastapi.testclient import TestClient

from app.api.deps import SESSION_COOKIE, SessionDep
from app.frontend.shell import PageLogin, navigation, render, safe_next, templates
from app.main import create_app
from app.services import tenancy
from app.services.auth import Principal
from tests.signin import BROWSER_ACCEPT, give_password, session_csrf, sign_in

HTML = {"Accept": BROWSER_ACCEPT}


def _nav(page_html: str) -> list[tuple[str, str]]:
    nav = re.search(r'<nav class="site-nav".*?</nav>', page_html, re.DOTALL)
    return re.findall(r'<a href="([^"]+)"[^>]*>([^<]+)</a>', nav.group(0)) if nav else []


@pytest.fixture
def shell_client(settings):
    """The real app plus one test-only page behind the page dependency (the product registers no such page)."""
    app = create_app(settings)
    router = APIRouter()

    @router.get("/test-page/{driver_id}")
    def test_page(request: Request, login: PageLogin, session: SessionDep, driver_id: int):
        driver = tenancy.get_driver(session, login.principal, driver_id)  # tenancy as in the API
        return render(request, "base.html", login, title=f"Driver {driver.name}")

    @router.post("/test-page")
    def test_post(request: Request, login: PageLogin):
        return {"signed_in_as": login.email}

    app.include_router(router)
    with TestClient(app) as client:
        yield client


def test_a_page_sends_a_browser_without_a_session_to_login_with_next(shell_client, tenant):
    r = shell_client.get(f"/test-page/{tenant.driver_id}?tab=trips&x=1", headers=HTML, follow_redirects=False)
    assert r.status_code == 303
    assert r.headers["location"] == f"/login?next=%2Ftest-page%2F{tenant.driver_id}%3Ftab%3Dtrips%26x%3D1"
    login_page = shell_client.get(r.headers["location"], headers=HTML)
    assert f'name="next" value="/test-page/{tenant.driver_id}?tab=trips&amp;x=1"' in login_page.text
    api_client = shell_client.get(f"/test-page/{tenant.driver_id}", headers={"Accept": "application/json"})
    assert api_client.status_code == 401 and api_client.json()["code"] == "unauthorized"
    dead = shell_client.get(
        f"/test-page/{tenant.driver_id}",
        headers=HTML | {"Cookie": f"{SESSION_COOKIE}=not-a-session"},
        follow_redirects=False,
    )
    assert dead.status_code == 303 and dead.headers["location"].startswith("/login?next=")
    assert any(h.startswith(f'{SESSION_COOKIE}=""') for h in dead.headers.get_list("set-cookie"))  # dropped


def test_a_signed_in_page_has_the_shell(shell_client, tenant, session_factory):
    give_password(session_factory, "manager@alpha-fleet.test")
    sign_in(shell_client, "manager@alpha-fleet.test")
    csrf = session_csrf(shell_client)
    r = shell_client.get(f"/test-page/{tenant.other_driver_id}", headers=HTML)
    assert r.status_code == 200 and "<title>Driver Alpha Fleet Bob · ecoleaf</title>" in r.text
    assert f'<meta name="csrf-token" content="{csrf}">' in r.text
    assert (
        '<span class="account-who" title="manager@alpha-fleet.test">manager@alpha-fleet.test</span>' in r.text
    )
    assert re.search(
        rf'<form class="logout-form" method="post" action="/logout">\s*'
        rf'<input type="hidden" name="csrf_token" value="{csrf}">',
        r.text,
    )
    assert _nav(r.text) == [
        ("/fleet", "Fleet"),
        ("/trips", "Trips"),
        ("/fuel-models", "Fuel models"),
        ("/eco-library", "Eco library"),
        ("/uploads", "Uploads"),
        ("/vehicles", "Vehicles"),
    ]
    # unsafe page requests need the CSRF token like the API
    refused = shell_client.post("/test-page", headers=HTML)
    assert refused.status_code == 403 and refused.json()["code"] == "csrf-failed"
    accepted = shell_client.post("/test-page", data={"csrf_token": csrf}, headers=HTML)
    assert accepted.json() == {"signed_in_as": "manager@alpha-fleet.test"}


def test_a_driver_sees_only_their_own_pages(shell_client, tenant, session_factory):
    give_password(session_factory, "driver@alpha-fleet.test")
    sign_in(shell_client, "driver@alpha-fleet.test")
    own = shell_client.get(f"/test-page/{tenant.driver_id}", headers=HTML)
    assert _nav(own.text) == [(f"/drivers/{tenant.driver_id}", "My driving"), ("/trips", "My trips")]
    other = shell_client.get(f"/test-page/{tenant.other_driver_id}", headers=HTML)
    # the API's tenancy answer, as a page for a browser (app/frontend/page_errors.py)
    assert other.status_code == 404 and 'data-code="not-found"' in other.text


def _principal(role: str, driver_id: int | None = None) -> Principal:
    return Principal(kind="user", fleet_id=1, token_id=None, role=role, driver_id=driver_id, session_id=1)


def test_navigation_by_role_marks_the_current_page():
    assert [(i.label, i.active) for i in navigation(_principal("viewer"), "/trips/12")] == [
        ("Fleet", False),
        ("Trips", True),
        ("Fuel models", False),
        ("Eco library", False),
        ("Vehicles", False),
    ]  # no uploads for a viewer, who may not upload
    assert [i.href for i in navigation(_principal("admin"), "/")] == [
        "/fleet",
        "/trips",
        "/fuel-models",
        "/eco-library",
        "/uploads",
        "/vehicles",
    ]
    driver = navigation(_principal("driver", driver_id=7), "/drivers/7")
    assert [(i.label, i.href, i.active) for i in driver] == [
        ("My driving", "/drivers/7", True),
        ("My trips", "/trips", False),
    ]
    assert not any(
        i.active for i in navigation(_principal("manager"), "/fleetwide")
    )  # a prefix is not a page


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("/trips?driver_id=2", "/trips?driver_id=2"),
        ("/drivers/3", "/drivers/3"),
        (None, None),
        ("", None),
        ("trips", None),
        ("//evil.example/", None),
        ("/\\evil.example", None),
        ("https://evil.example/", None),
        ("/login?next=/x", None),
        ("/logout", None),
        ("/x\r\nSet-Cookie: a=b", None),
    ],
)
def test_safe_next(value, expected):
    assert safe_next(value) == expected


@pytest.mark.parametrize(
    ("leaf", "ratio", "symbol", "word"),
    [
        ("green", 1.04, "●", "green"),
        ("yellow", 1.3, "▲", "yellow"),
        ("red", 2.0, "■", "red"),
        ("unscored", None, "○", "unscored"),
        (None, None, "○", "unscored"),
        ("<script>", None, "○", "unscored"),
    ],
)
def test_the_leaf_badge_is_never_colour_alone(client, leaf, ratio, symbol, word):
    badge = str(templates().env.get_template("macros.html").make_module().leaf(leaf, ratio))
    ratio_html = f' <span class="badge-ratio">{ratio:.2f}×</span>' if ratio is not None else ""
    assert badge == (
        f'<span class="badge badge-{word}"><span class="badge-symbol" aria-hidden="true">{symbol}</span> '
        f"{word}{ratio_html}</span>"
    )
    css = client.get("/static/ecoleaf/ecoleaf.css").text
    assert f".badge-{word} {{ background: var(--" in css  # every leaf's colour is in the stylesheet
