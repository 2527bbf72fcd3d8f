"""Database engine and session factory.

SQLite (WAL journal, foreign keys on) is the embedded default; PostgreSQL is selected by
``ECOLEAF_DATABASE_URL``. Engines are made by :func:`make_engine` when the application starts (the
lifespan), never at import time. Services only ``flush()``; the caller owning the unit of work commits.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import orjson
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

SQLITE_MMAP_BYTES = 1 << 31
"""SQLite reads the database file through a memory map of up to this size [bytes] (clamped to the library's
``SQLITE_MAX_MMAP_SIZE``, 2 GiB in common builds), not ``read()`` calls into its page cache: a scan of the trips
table for the fleet reports (a few KiB of JSON per row, one row a page) runs about 6× faster
(``bench/dashboard.py``). Address space only; the OS page cache holds the pages either way. Temporary b-trees
(sorts, ``GROUP BY``, materialized CTEs) are kept in memory (``temp_store=MEMORY``) instead of temporary files:
the fleet overview's grouping took half its time writing them."""


CONNECT_TIMEOUT_S = 10
"""A PostgreSQL connection attempt gives up after this long [s] (unless the URL sets ``connect_timeout``): a server
that does not answer makes a request fail (503) in bounded time, not hang."""


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=10000")
    cursor.execute(f"PRAGMA mmap_size={SQLITE_MMAP_BYTES}")
    cursor.execute("PRAGMA temp_store=MEMORY")
    cursor.close()


def _sqlite_savepoint(connection, _name) -> None:
    # pysqlite opens a transaction by itself only before INSERT/UPDATE/DELETE. A SAVEPOINT issued
    # outside one becomes the transaction, and its RELEASE then commits: the outer rollback could no
    # longer undo it. Open the real transaction first (SQLite: a deferred BEGIN, as pysqlite's own).
    dbapi_connection = connection.connection.dbapi_connection
    if not dbapi_connection.in_transaction:
        dbapi_connection.execute("BEGIN")


def json_loads(text: str | bytes) -> Any:
    """A JSON column's value: orjson's parse (a trip list's JSON columns took a quarter of its CPU through the
    standard library's), or the standard library's for what only it reads: the NaN and Infinity that
    ``json.dumps`` writes. (orjson gives an integer past 64 bits as a float; the columns hold none.)"""
    try:
        return orjson.loads(text)
    except orjson.JSONDecodeError:
        return json.loads(text)


def make_engine(url: str) -> Engine:
    """Create an engine for ``url``; for a SQLite file, create its folder and enable WAL. JSON columns are
    read with :func:`json_loads` (written as SQLAlchemy does, with ``json.dumps``)."""
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        if parsed.database and parsed.database != ":memory:":
            Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url, connect_args={"check_same_thread": False, "timeout": 10}, json_deserializer=json_loads
        )
        event.listen(engine, "connect", _sqlite_pragmas)
        event.listen(engine, "savepoint", _sqlite_savepoint)
        return engine
    # pre-ping: a connection the server dropped (a restart, an outage) is replaced at checkout, not handed out
    connect_args = {} if "connect_timeout" in parsed.query else {"connect_timeout": CONNECT_TIMEOUT_S}
    return create_engine(url, pool_pre_ping=True, connect_args=connect_args, json_deserializer=json_loads)


def psycopg_conninfo(url) -> str:
    """A psycopg connection string of the SQLAlchemy PostgreSQL URL ``url`` (its query kept: the schema's
    ``options``), with the engine's connect timeout unless it sets one."""
    url = make_url(url).set(drivername="postgresql")
    if "connect_timeout" not in url.query:
        url = url.update_query_dict({"connect_timeout": str(CONNECT_TIMEOUT_S)})
    return url.render_as_string(hide_password=False)


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    """Sessions that keep loaded attributes after commit (responses are built from them)."""
    return sessionmaker(bind=engine, expire_on_commit=False, autoflush=False)


@contextmanager
def unit_of_work(factory: sessionmaker[Session]) -> Iterator[Session]:
    """One transaction: commit when the block ends normally, roll back on any exception."""
    session = factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def migrations_dir() -> Path:
    """The Alembic script folder shipped beside the ``app`` package."""
    return Path(__file__).resolve().parent.parent / "migrations"


def alembic_config(url: str):
    """An Alembic configuration for ``url`` that does not depend on the current directory."""
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", str(migrations_dir()))
    config.set_main_option("path_separator", "os")
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def migrate(url: str, revision: str = "head") -> None:
    """Upgrade the database at ``url`` to ``revision`` (``ecoleaf migrate``)."""
    from alembic import command

    if make_url(url).get_backend_name() == "sqlite" and make_url(url).database not in (None, "", ":memory:"):
        Path(make_url(url).database).parent.mkdir(parents=True, exist_ok=True)
    command.upgrade(alembic_config(url), revision)


def _once_on(session: Session, happens: str, cancelled_by: str, callback) -> None:
    """Call ``callback()`` once if the transaction current now ends with ``happens``; ending the other way
    cancels it.

    Only the outermost commit is a commit: SQLAlchemy's ``after_commit`` also fires when a savepoint
    (``begin_nested``) is released, which would dispatch a job, publish an event or delete files before the rows
    they go with are committed. A savepoint opened later and rolled back ends neither way: the work done before
    it stands (``after_soft_rollback`` fires for savepoints too; before this check, a failed savepoint inside a
    job deleted the files an earlier write had registered for clean-up, though the job then committed the rows
    naming them). A callback registered inside a savepoint ends with that savepoint's rollback, or with the
    outer commit.
    """
    owner = session.get_nested_transaction() or session.get_transaction()
    done = False

    def ends_owner(previous) -> bool:
        """Whether the transaction that rolled back is the one current at registration or one enclosing it."""
        if owner is None:  # registered before the transaction began: the one that began is a root
            return previous.parent is None
        t = owner
        while t is not None:
            if t is previous:
                return True
            t = t.parent
        return False

    def ours(previous) -> bool:
        """Whether this event ends the transaction: a rollback of it (or around it), the outermost commit."""
        if previous is None:  # after_commit
            return not session.in_nested_transaction()
        return ends_owner(previous)

    def fire(_session, previous=None) -> None:
        nonlocal done
        if done or not ours(previous):
            return
        done = True
        event.remove(session, cancelled_by, cancel)
        callback()

    def cancel(_session, previous=None) -> None:
        nonlocal done
        if done or not ours(previous):
            return
        done = True
        event.remove(session, happens, fire)

    event.listen(session, happens, fire)
    event.listen(session, cancelled_by, cancel)


def after_commit(session: Session, callback) -> None:
    """Run ``callback()`` once the session's current transaction has committed (files, job dispatch);
    a rollback drops it."""
    _once_on(session, "after_commit", "after_soft_rollback", callback)


def after_rollback(session: Session, callback) -> None:
    """Run ``callback()`` if the session's current transaction rolls back (undo file writes); a commit
    drops it."""
    _once_on(session, "after_soft_rollback", "after_commit", callback)
