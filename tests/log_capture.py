"""Every log record of a test run in one file, and a grep of it for secrets at the end (issue 14).

Loaded by pytest's ``-p tests.log_capture`` (pyproject's addopts), before any conftest or app module:

- **Capture.** Every record that any logger handles while the run lasts (all levels from DEBUG, the root set to
  DEBUG; loggers that do not propagate, such as uvicorn's, included: the hook is ``Logger.callHandlers``, after
  the logger's own filters, so a redacted uvicorn access line is written redacted) goes to one file, one line per
  record with its exception. The records of the tests' own HTTP clients (``httpx``, ``httpcore``) are left out:
  they log the URLs the test sends, ``?token=`` included, and are not the server's. SQLAlchemy's statement
  echo stays off (``sqlalchemy.engine`` at WARNING), as in production. The file is ``--run-log PATH``, else a
  fresh temporary file; its path is printed at the end.
- **Child processes.** What a server or worker child wrote to its stderr (uvicorn's lines, the app's warnings and
  tracebacks through Python's last-resort handler) is added to the file when the test harness stops the child
  (:func:`add_child_output`, called by tests/live_server.py's ``ServerProcess`` and tests/load_client.py's
  workers), one line per line, prefixed ``child <name>:``. The session secrets a child issues itself are out of
  this process's reach; those a test's client signs in with (tests/signin.py: the login form's token and cookie,
  the session cookie, the session's CSRF token) are handed to the check, with API tokens and passwords.
- **Secrets known to the check.** Every API token (``ecl_`` + 43 url-safe characters: any such string is a
  leak, issued or not), every session cookie and CSRF token issued by ``new_session_secret``, and every password
  of 10 or more characters that ``hash_password``/``verify_password``/``rehash_password`` saw (the tests' and the
  login attempts', right or wrong). The functions of app/services/security.py are wrapped when this plugin loads,
  before anything imports them by name.
- **Check.** At the end of the session the file is scanned; any secret in it fails the run (exit status 1) and
  the report names the line, the logger and the kind of secret, never the secret itself.
  tests/reliability/test_run_logs.py proves that a planted secret is caught.
"""

from __future__ import annotations

import logging
import os
import re
import tempfile
from dataclasses import dataclass, field
from functools import wraps
from pathlib import Path

import pytest

from app.services import security

TOKEN = re.compile(re.escape(security.TOKEN_PREFIX) + r"[A-Za-z0-9_-]{43}")
#: a url-safe string of exactly 43 characters (``token_urlsafe(32)``), not part of a longer one
SESSION_SECRET = re.compile(r"(?<![A-Za-z0-9_-])[A-Za-z0-9_-]{43}(?![A-Za-z0-9_-])")
CLIENT_LOGGERS = ("httpx", "httpcore")
FORMAT = "%(asctime)s %(levelname)s %(name)s [%(request_id)s] %(message)s"


@dataclass
class Secrets:
    """What the run issued or was given: session secrets (cookies, CSRF tokens) and passwords."""

    session_secrets: set[str] = field(default_factory=set)
    passwords: set[str] = field(default_factory=set)

    def add_password(self, password: object) -> None:
        if isinstance(password, str) and len(password) >= security.MIN_PASSWORD_LENGTH:
            self.passwords.add(password)


@dataclass(frozen=True)
class Leak:
    line: int
    kind: str
    text: str

    def describe(self) -> str:
        return f"line {self.line}: {self.kind} in {self.text[:120]!r}"


SECRETS = Secrets()


def _record_issued(fn):
    @wraps(fn)
    def issued(*args, **kwargs):
        secret = fn(*args, **kwargs)
        SECRETS.session_secrets.add(secret)
        return secret

    return issued


def _record_password(fn):
    @wraps(fn)
    def checked(password, *args, **kwargs):
        SECRETS.add_password(password)
        return fn(password, *args, **kwargs)

    return checked


security.new_session_secret = _record_issued(security.new_session_secret)
for _name in ("hash_password", "verify_password", "rehash_password"):
    setattr(security, _name, _record_password(getattr(security, _name)))


def _masked(line: str, secret: str) -> str:
    return line.replace(secret, f"{secret[:4]}…[{len(secret)} chars]")


def find_leaks(path: Path, secrets: Secrets) -> list[Leak]:
    """Every line of the log at ``path`` holding a token, an issued session secret or a known password."""
    leaks = []
    with path.open(encoding="utf-8", errors="replace") as log:
        for number, line in enumerate(log, 1):
            found = [("API token", m) for m in TOKEN.findall(line)]
            found += [
                ("session secret", m) for m in SESSION_SECRET.findall(line) if m in secrets.session_secrets
            ]
            found += [("password", p) for p in secrets.passwords if p in line]
            for kind, secret in found:
                leaks.append(Leak(number, kind, _masked(line.rstrip("\n"), secret)))
    return leaks


class RunLog(logging.Handler):
    """The one file every record of the run goes to."""

    def __init__(self, path: Path) -> None:
        super().__init__(logging.DEBUG)
        self.path = path
        self._file = path.open("a", encoding="utf-8")
        self.setFormatter(logging.Formatter(FORMAT))

    def emit(self, record: logging.LogRecord) -> None:
        if record.name.startswith(CLIENT_LOGGERS):
            return
        if not hasattr(record, "request_id"):
            record.request_id = None
        try:
            self._file.write(self.format(record) + "\n")
        except (OSError, ValueError, TypeError):  # a closed file, a record whose arguments do not format
            self.handleError(record)

    def flush(self) -> None:
        with self.lock:
            self._file.flush()

    def close(self) -> None:
        """Only flush: ``logging.config.dictConfig`` (uvicorn's start) closes every handler there is."""
        self.flush()

    def add_lines(self, name: str, text: str) -> None:
        """``text`` (a child's output) as lines ``child <name>: ...``."""
        with self.lock:
            for line in text.splitlines():
                self._file.write(f"child {name}: {line}\n")

    def finish(self) -> None:
        """Close the file, at the end of the session."""
        with self.lock:
            self._file.close()


_call_handlers = logging.Logger.callHandlers
_sink: RunLog | None = None


def _call_handlers_and_log(self: logging.Logger, record: logging.LogRecord) -> None:
    if _sink is not None:
        _sink.handle(record)
    _call_handlers(self, record)


def run_log() -> RunLog | None:
    """The run's log (None when this plugin is not capturing)."""
    return _sink


def add_child_output(name: str, data: bytes) -> None:
    """What child process ``name`` wrote (its stderr), into the run's log for the secret grep; nothing when this
    plugin is not capturing (bench/ scripts start the same children outside pytest)."""
    if _sink is not None and data:
        _sink.add_lines(name, data.decode("utf-8", errors="replace"))


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--run-log", default=None, help="file that receives every log record of the run")


def pytest_configure(config: pytest.Config) -> None:
    global _sink
    option = config.getoption("--run-log")
    if option:
        path = Path(option)
    else:
        descriptor, name = tempfile.mkstemp(prefix="ecoleaf-test-run-", suffix=".log")
        os.close(descriptor)
        path = Path(name)
    path.write_text("")
    _sink = RunLog(path)
    logging.getLogger().setLevel(logging.DEBUG)
    logging.getLogger("sqlalchemy.engine").setLevel(logging.WARNING)
    logging.getLogger("numba").setLevel(logging.WARNING)  # its DEBUG dumps every compiled function's bytecode
    logging.Logger.callHandlers = _call_handlers_and_log


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session: pytest.Session) -> None:
    global _sink
    if _sink is None:
        return
    logging.Logger.callHandlers = _call_handlers
    sink, _sink = _sink, None
    sink.finish()
    leaks = find_leaks(sink.path, SECRETS)
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    lines = [
        f"run log: {sink.path} ({sink.path.stat().st_size} bytes); searched for API tokens, "
        f"{len(SECRETS.session_secrets)} session secret(s), {len(SECRETS.passwords)} password(s): "
        + (f"{len(leaks)} LEAK(S)" if leaks else "none found")
    ]
    lines += [f"  {leak.describe()}" for leak in leaks[:50]]
    if reporter is not None:
        reporter.line("")
        reporter.write_sep("-", "secrets in the run log")
        for line in lines:
            reporter.write_line(line, red=bool(leaks))
    if leaks:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
