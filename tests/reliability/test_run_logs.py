"""The grep of the whole run's log for secrets (tests/log_capture.py) catches what it should, and sees every logger.

The run that collects these tests is itself checked at its end; these tests prove that the check is not empty:
a planted token, session secret and password are found, the records of every logger reach the file, the app's
own imports of the issuing functions are the recording ones, and a session that logs a token fails.
"""

from __future__ import annotations

import logging
import logging.config
import textwrap

import pytest

from app.frontend import login
from app.observability import install_log_redaction
from app.services import security, sessions, tenancy
from tests import log_capture
from tests.live_server import ServerProcess, free_port
from tests.log_capture import Secrets, find_leaks
from tests.samples import ROOT


def test_planted_secrets_are_found_and_not_repeated(tmp_path) -> None:
    token, cookie, password = security.new_token(), security.new_session_secret(), "a planted passphrase"
    unissued = "A" * 43  # session-secret shaped, but never issued: no finding
    known = Secrets(session_secrets={cookie}, passwords={password})
    log = tmp_path / "run.log"
    log.write_text(
        "\n".join(
            [
                "INFO ecoleaf.access a clean line",
                f"INFO app.x Authorization: Bearer {token}",
                f'WARNING app.y {{"cookie": "{cookie}"}}',
                f"ERROR app.z login failed for {password}!",
                f"INFO app.w {unissued} and {token[:12]}",
            ]
        )
    )
    leaks = find_leaks(log, known)
    assert [(leak.line, leak.kind) for leak in leaks] == [
        (2, "API token"),
        (3, "session secret"),
        (4, "password"),
    ]
    assert all(secret not in leak.describe() for leak in leaks for secret in (token, cookie, password))
    assert find_leaks(log, Secrets()) == leaks[:1]  # a token is found issued or not


def test_the_apps_issuing_functions_record() -> None:
    """What the app issues and checks is known to the grep: session secrets, passwords (right, wrong, hashed)."""
    for module in (login, sessions):
        assert module.new_session_secret is security.new_session_secret
    assert (
        tenancy.hash_password is security.hash_password
        and sessions.verify_password is security.verify_password
    )
    cookie = login.new_session_secret()
    sessions.verify_password("a wrong passphrase", tenancy.hash_password("a right passphrase"))
    assert cookie in log_capture.SECRETS.session_secrets
    assert {"a wrong passphrase", "a right passphrase"} <= log_capture.SECRETS.passwords
    log_capture.SECRETS.add_password("short")  # shorter than any password the app accepts: not searched
    assert "short" not in log_capture.SECRETS.passwords


def test_every_logger_reaches_the_run_log(caplog) -> None:
    """DEBUG of any logger, a logger that does not propagate, uvicorn's access line redacted; not the test client.
    The file survives ``logging.config.dictConfig``, which closes every handler (uvicorn configures logging so)."""
    sink = log_capture.run_log()
    assert sink is not None
    install_log_redaction()  # as create_app does
    logging.config.dictConfig({"version": 1, "disable_existing_loggers": False})  # as uvicorn's start does
    caplog.set_level(logging.INFO, logger="uvicorn.access")  # an in-process server may have set WARNING
    caplog.set_level(logging.DEBUG, logger="app.somewhere")  # and an earlier test the "app" logger's level
    quiet = logging.getLogger("tests.reliability.quiet")
    # an in-process Celery worker sets the root above WARNING: without its own level the record is dropped
    caplog.set_level(logging.DEBUG, logger=quiet.name)
    quiet.propagate = False
    token = security.new_token()
    logging.getLogger("app.somewhere").debug("debug record %d", 41)
    quiet.warning("a record of a logger that does not propagate")
    access = ("1.2.3.4", "GET", f"/api/v1/traccar/osmand?token={token}", "1.1", 200)
    logging.getLogger("uvicorn.access").info('%s - "%s %s HTTP/%s" %d', *access)  # uvicorn's own format
    logging.getLogger("httpx").info("HTTP Request: GET http://testserver/x?token=%s", "not-in-the-log")
    sink.flush()
    text = sink.path.read_text()
    assert "DEBUG app.somewhere [None] debug record 41" in text
    assert "a record of a logger that does not propagate" in text
    assert "/api/v1/traccar/osmand?token=[redacted]" in text and token not in text
    assert "not-in-the-log" not in text


def test_a_session_that_logs_a_token_fails(pytester, monkeypatch) -> None:
    """A whole pytest session (in a child process) whose test logs a token passes its test and fails the run."""
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    pytester.makeconftest('pytest_plugins = ["tests.log_capture"]')
    pytester.makepyfile(
        textwrap.dedent(
            """
            import logging
            from app.services import security

            def test_leaks():
                logging.getLogger("app.leaky").info("issued %s", security.new_token())
            """
        )
    )
    pytester.makeini("[pytest]\naddopts = -p no:cacheprovider\n")
    result = pytester.runpytest_subprocess("--run-log", str(pytester.path / "run.log"))
    assert result.ret == 1
    result.stdout.fnmatch_lines(
        ["*1 LEAK(S)*", "*line *: API token in *app.leaky [[]None[]] issued ecl_…*", "*1 passed*"]
    )
    assert log_capture.TOKEN.search((pytester.path / "run.log").read_text())
    assert not any(
        log_capture.TOKEN.search(line) for line in result.outlines
    )  # the report does not repeat it


def test_a_server_childs_stderr_reaches_the_run_log(tmp_path) -> None:
    """A uvicorn child of tests/live_server.py writes its stderr to a file, not an undrained pipe (a server that
    logged 64 KB into a pipe would block); on stop its lines join the run's log, so the grep sees them. Here a
    server refused at start (production with the default secret): its traceback is in the start's assertion and
    in the run log."""
    sink = log_capture.run_log()
    assert sink is not None
    server = ServerProcess(f"sqlite:///{tmp_path}/e.db", tmp_path / "var", free_port(), env="production")
    with pytest.raises(AssertionError, match="ECOLEAF_SECRET_KEY must be set to a non-default value"):
        server.start()
    assert server.log is not None  # kept until the harness stops the child
    server.stop()
    assert server.log is None
    sink.flush()
    lines = [
        line
        for line in sink.path.read_text().splitlines()
        if line.startswith(f"child server :{server.port}: ")
    ]
    assert any("ECOLEAF_SECRET_KEY must be set to a non-default value" in line for line in lines), lines[-5:]


def test_the_session_secrets_a_child_server_issues_are_known_to_the_grep(tmp_path) -> None:
    """A child server's ``new_session_secret`` runs in its own process, out of the grep's reach; what a test's
    client signs in with there (tests/signin.py: the login form's token and cookie, the session cookie, the
    session's CSRF token) is handed to the grep, so a child that logged one of them fails the run."""
    import httpx

    from app.db import make_engine, make_session_factory, migrate, unit_of_work
    from tests.signin import give_password, session_csrf, sign_in

    url = f"sqlite:///{tmp_path}/c.db"
    migrate(url)
    engine = make_engine(url)
    with unit_of_work(make_session_factory(engine)) as session:
        fleet = tenancy.create_fleet(session, "F")
        tenancy.create_user(session, fleet, "m@child.test", "manager", password=None)
    give_password(make_session_factory(engine), "m@child.test")
    engine.dispose()
    server = ServerProcess(url, tmp_path / "var", free_port()).start()
    try:
        with httpx.Client(base_url=server.url, timeout=30) as client:
            assert sign_in(client, "m@child.test").status_code == 303
            cookie, csrf = client.cookies.get("ecoleaf_session"), session_csrf(client)
    finally:
        server.stop()
    assert cookie and csrf and len(cookie) == len(csrf) == 43
    assert {cookie, csrf} <= log_capture.SECRETS.session_secrets
    log = tmp_path / "child.log"
    log.write_text(f"child server :{server.port}: INFO app.leaky session {cookie} csrf={csrf}\n")
    assert [leak.kind for leak in find_leaks(log, log_capture.SECRETS)] == [
        "session secret",
        "session secret",
    ]
