"""Shared fixtures: a migrated database on SQLite (always) and PostgreSQL (when reachable), the real app.

PostgreSQL is used when ``ECOLEAF_TEST_POSTGRES_URL`` names a reachable server (e.g.
``postgresql+psycopg://postgres@127.0.0.1:54329/ecoleaf_test``); each test session works in its own
schema, dropped at the end, so concurrent runs against one server do not collide.
"""

from __future__ import annotations

import os
import secrets
import uuid
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError

from app.config import Settings
from app.db import make_engine, make_session_factory, migrate
from app.models import Base

with warnings.catch_warnings():
    # Starlette's TestClient warns at import that httpx is deprecated in favour of httpx2; the
    # project's HTTP client is httpx (pyproject), so the test client is imported once here, quietly.
    warnings.filterwarnings("ignore", message=".*httpx2.*")
    from fastapi.testclient import TestClient

#: every log record of the run in one file, grepped for secrets at the end (tests/log_capture.py); pytester
#: runs that check in a session of its own (tests/reliability/test_run_logs.py)
pytest_plugins = ["pytester", "tests.log_capture"]

POSTGRES_ENV = "ECOLEAF_TEST_POSTGRES_URL"


#: Skips that stay skips under CI: deliberate choices of a test, not something missing from the machine.
CI_ALLOWED_SKIPS = ("one database backend is enough",)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    """Under CI every skip but the deliberate ones is a failure: a missing service (PostgreSQL, Redis) or
    Chromium must not pass as a skip there. (The real sample logs are in the repository: their tests never skip.)"""
    outcome = yield
    report = outcome.get_result()
    if not (os.environ.get("CI") and report.skipped) or hasattr(report, "wasxfail"):
        return
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    if not any(allowed in reason for allowed in CI_ALLOWED_SKIPS):
        report.outcome = "failed"
        report.longrepr = f"CI run, but {item.nodeid} was skipped: {reason}"


def skip_unless_ci(reason: str) -> None:
    """Skip for a missing service (PostgreSQL, Redis) on a developer machine; fail under CI, which provides them
    (.ci/run), so that a broken service start there cannot turn its tests into silent skips."""
    if os.environ.get("CI"):
        pytest.fail(f"CI run, but {reason}", pytrace=False)
    pytest.skip(reason)


def _postgres_url() -> str | None:
    url = os.environ.get(POSTGRES_ENV)
    if not url:
        return None
    engine = create_engine(url, connect_args={"connect_timeout": 3})
    try:
        with engine.connect():
            return url
    except OperationalError:
        return None
    finally:
        engine.dispose()


@pytest.fixture(scope="session")
def postgres_url() -> str:
    """The reachable PostgreSQL server's URL, or a clean skip naming the reason."""
    url = _postgres_url()
    if url is None:
        reason = (
            f"{POSTGRES_ENV} unset" if not os.environ.get(POSTGRES_ENV) else f"{POSTGRES_ENV} unreachable"
        )
        skip_unless_ci(f"PostgreSQL tests need a server: {reason}")
    return url


@pytest.fixture(scope="session")
def postgres_schema_factory(postgres_url: str) -> Iterator:
    """Make fresh schemas on the test server; each gets its own URL whose search_path points at it."""
    admin = create_engine(postgres_url, isolation_level="AUTOCOMMIT")
    made: list[str] = []

    def make() -> str:
        name = f"t_{uuid.uuid4().hex[:12]}"
        with admin.connect() as conn:
            conn.execute(text(f'CREATE SCHEMA "{name}"'))
        made.append(name)
        url = make_url(postgres_url).update_query_dict({"options": f"-csearch_path={name}"})
        return url.render_as_string(hide_password=False)

    yield make
    with admin.connect() as conn:
        for name in made:
            conn.execute(text(f'DROP SCHEMA IF EXISTS "{name}" CASCADE'))
    admin.dispose()


def empty_database_url(backend: str, tmp_path: Path, request: pytest.FixtureRequest) -> str:
    """A URL of an empty database on ``backend`` ("sqlite" or "postgresql")."""
    if backend == "sqlite":
        return f"sqlite:///{tmp_path / f'test-{secrets.token_hex(4)}.db'}"
    return request.getfixturevalue("postgres_schema_factory")()


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def backend(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture(scope="session", params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def migrated_url(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """One database per backend per session, built by running the migrations to head."""
    url = empty_database_url(request.param, tmp_path_factory.mktemp("db"), request)
    migrate(url)
    yield url
    engine = _truncate_engines.pop(url, None)
    if engine is not None:
        engine.dispose()


#: PostgreSQL engines of :func:`_truncate`, one per session database: a new connection after every test would
#: cost more than the DELETEs (SQLite's are opened afresh: a file connection is nearly free)
_truncate_engines: dict = {}


def _truncate(url: str) -> None:
    if url.startswith("sqlite"):
        engine = make_engine(url)
    elif (engine := _truncate_engines.get(url)) is None:
        engine = _truncate_engines[url] = make_engine(url)  # pre-pinged: a restarted server is no problem
    try:
        with engine.begin() as conn:  # DELETE, not TRUNCATE: far cheaper on PostgreSQL for tiny tables
            for table in reversed(Base.metadata.sorted_tables):
                conn.execute(table.delete())
    finally:
        if url.startswith("sqlite"):
            engine.dispose()


@pytest.fixture
def database_url(migrated_url: str) -> Iterator[str]:
    """The session's migrated database, emptied after each test."""
    yield migrated_url
    _truncate(migrated_url)


@pytest.fixture
def settings(database_url: str, tmp_path: Path) -> Settings:
    """Settings for one test: its own data folder, the migrated database, jobs run inline, no threads."""
    return Settings(
        _env_file=None,
        data_dir=tmp_path / "var",
        database_url=database_url,
        workers=0,
        jobs_inline=False,
        rate_limit_per_minute=0,
        gc_freeze=False,  # an app per test in one process: freezing each one's objects would keep them all
    )


@pytest.fixture
def session_factory(settings: Settings) -> Iterator:
    engine = make_engine(settings.sqlalchemy_url)
    yield make_session_factory(engine)
    engine.dispose()


@dataclass(frozen=True)
class Tenant:
    """One fleet with a vehicle, two drivers and a token per role (plaintext tokens for requests)."""

    fleet_id: int
    vehicle_id: int
    other_vehicle_id: int
    driver_id: int
    other_driver_id: int
    tokens: dict[str, str]

    def auth(self, who: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[who]}"}


def make_tenant(session_factory, name: str) -> Tenant:
    """Create a fleet through the services, commit it, and return its ids and tokens."""
    from app.db import unit_of_work
    from app.services import tenancy

    with unit_of_work(session_factory) as session:
        fleet = tenancy.create_fleet(session, name)
        vehicle = tenancy.create_vehicle(session, fleet, f"{name} van", profile="diesel_mpv")
        other_vehicle = tenancy.create_vehicle(session, fleet, f"{name} car", profile="petrol_compact")
        driver = tenancy.create_driver(session, fleet, f"{name} Ann")
        other_driver = tenancy.create_driver(session, fleet, f"{name} Bob")
        tokens: dict[str, str] = {}
        slug = name.lower().replace(" ", "-")
        for role in ("admin", "manager", "viewer"):
            # no password: these users only use tokens (argon2 per user would slow every test);
            # tests/signin.py gives one a password and signs a client in
            user = tenancy.create_user(session, fleet, f"{role}@{slug}.test", role, password=None)
            tokens[role] = tenancy.create_token(session, user=user).plaintext
        driver_user = tenancy.create_user(
            session, fleet, f"driver@{slug}.test", "driver", password=None, driver_id=driver.id
        )
        tokens["driver"] = tenancy.create_token(session, user=driver_user).plaintext
        tokens["vehicle"] = tenancy.create_token(session, vehicle=vehicle).plaintext
        tokens["other_vehicle"] = tenancy.create_token(session, vehicle=other_vehicle).plaintext
        return Tenant(fleet.id, vehicle.id, other_vehicle.id, driver.id, other_driver.id, tokens)


@pytest.fixture
def tenant(session_factory) -> Tenant:
    return make_tenant(session_factory, "Alpha Fleet")


@pytest.fixture
def other_tenant(session_factory) -> Tenant:
    return make_tenant(session_factory, "Beta Fleet")


@pytest.fixture
def client(settings: Settings) -> Iterator:
    """The real application (lifespan run) on the migrated database, through a TestClient."""
    from app.main import create_app

    with TestClient(create_app(settings)) as test_client:
        yield test_client


def add_bare_trip(session, *, filename: str = "t.csv", blob_sha256: str = "0" * 64):
    """A fleet, a vehicle and a trip row with no stored trace behind it (for job-machinery tests); flushed."""
    from app.models import Fleet, Trip, Vehicle

    fleet = Fleet(name="F")
    session.add(fleet)
    session.flush()
    vehicle = Vehicle(fleet_id=fleet.id, name="V", profile="diesel_mpv", vehicle_class="diesel_mpv")
    session.add(vehicle)
    session.flush()
    trip = Trip(
        fleet_id=fleet.id,
        vehicle_id=vehicle.id,
        source_format="csv",
        filename=filename,
        blob_sha256=blob_sha256,
        size_bytes=1,
        duration_s=60.0,
    )
    session.add(trip)
    session.flush()
    return trip
