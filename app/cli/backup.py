"""``ecoleaf backup DIR`` and ``ecoleaf restore DIR`` (``--json``): the database and the data folder's files.

Backup, while the service runs: the database first — SQLite through its online backup API (one consistent
snapshot, ``DIR/ecoleaf.db``), PostgreSQL with ``pg_dump --format=custom`` (one snapshot, ``DIR/ecoleaf.dump``) —
then ``blobs/`` and ``traces/`` (the immutable raw uploads and canonical traces, in-flight ``.tmp-*`` files left
out). Files copied after the dump can only add files no trip of the dump references (``ecoleaf gc-blobs``
removes them later); ``DIR/manifest.json`` says what is where. Restore, with the service stopped, into an
empty database (no tables; PostgreSQL through ``pg_restore --single-transaction``) and a data folder without
``blobs/`` and ``traces/``; then every file the database references is hashed, as ``ecoleaf verify-blobs``
does (exit 1 and the list of missing or corrupt files, if any). The schema is the backup's: run
``ecoleaf migrate`` before serving with a newer ecoleaf.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sqlite3
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import inspect
from sqlalchemy.engine import URL, make_url

from app.blobstore import BlobStore
from app.config import Settings, get_settings
from app.db import make_engine, make_session_factory

FILE_STORES = ("blobs", "traces")
SQLITE_FILE = "ecoleaf.db"
POSTGRES_FILE = "ecoleaf.dump"


class BackupError(Exception):
    """Why a backup or restore cannot go on (printed, exit 2)."""


def _backend(url: URL) -> str:
    backend = url.get_backend_name()
    if backend == "sqlite" and url.database in (None, "", ":memory:"):
        raise BackupError("an in-memory SQLite database has nothing to back up")
    if backend not in ("sqlite", "postgresql"):
        raise BackupError(f"no backup for a {backend} database")
    return backend


def _pg_tool(tool: str, url: URL, *args: str) -> None:
    """Run ``pg_dump``/``pg_restore`` (from PATH) on ``url``; its password goes in PGPASSWORD, not the arguments."""
    if shutil.which(tool) is None:
        raise BackupError(f"{tool} is not on PATH (the PostgreSQL client, same major version as the server)")
    conninfo = url.set(drivername="postgresql", password=None).render_as_string(hide_password=False)
    env = {**os.environ, **({"PGPASSWORD": url.password} if url.password else {})}
    done = subprocess.run(
        [tool, *args, f"--dbname={conninfo}"], env=env, capture_output=True, text=True, check=False
    )
    if done.returncode != 0:
        raise BackupError(f"{tool} failed ({done.returncode}): {done.stderr.strip()[-2000:]}")


def _copy_tree(source: Path, target: Path) -> tuple[int, int]:
    """Copy the regular files under ``source`` (not ``.tmp-*``) to ``target``, fsynced; (files, bytes)."""
    files = size = 0
    for path in sorted(source.rglob("*")) if source.exists() else []:
        if not path.is_file() or path.name.startswith(".tmp-"):
            continue
        out = target / path.relative_to(source)
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, out)
        with open(out, "rb") as f:
            os.fsync(f.fileno())
        files, size = files + 1, size + out.stat().st_size
    return files, size


def backup(settings: Settings, target: Path) -> dict:
    """Back the database and the files of ``settings`` up into the new or empty folder ``target``; the manifest."""
    url = make_url(settings.sqlalchemy_url)
    backend = _backend(url)
    if target.exists() and any(target.iterdir()):
        raise BackupError(f"{target} is not empty")
    target.mkdir(parents=True, exist_ok=True)
    started = datetime.now(UTC)
    if backend == "sqlite":
        source = sqlite3.connect(url.database)
        copy = sqlite3.connect(target / SQLITE_FILE)
        try:
            source.backup(copy)  # all pages in one step: one read transaction, a consistent snapshot
        finally:
            copy.close()
            source.close()
        database_file = SQLITE_FILE
    else:
        _pg_tool("pg_dump", url, "--format=custom", f"--file={target / POSTGRES_FILE}")
        database_file = POSTGRES_FILE
    files = {store: _copy_tree(settings.data_dir / store, target / store) for store in FILE_STORES}
    manifest = {
        "database": backend,
        "database_file": database_file,
        "started_at": started.isoformat(),
        "finished_at": datetime.now(UTC).isoformat(),
        "files": {store: {"files": n, "bytes": b} for store, (n, b) in files.items()},
    }
    (target / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def check_files(settings: Settings) -> list[dict]:
    """The files the configured database references that are missing or corrupt in the data folder
    (``app.services.trips.verify_stored_files``, as ``ecoleaf verify-blobs``)."""
    from app.services.trips import Storage, verify_stored_files

    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    engine = make_engine(settings.sqlalchemy_url)
    try:
        with make_session_factory(engine)() as session:
            found = verify_stored_files(session, storage)
    finally:
        engine.dispose()
    return [{"path": str(f.path), "kind": f.kind, "problem": f.problem, "trip_ids": list(f.trip_ids)}
            for f in found.bad]  # fmt: skip


def restore(settings: Settings, source: Path) -> dict:
    """Restore the backup in ``source`` into the empty database and data folder of ``settings``."""
    manifest = json.loads((source / "manifest.json").read_text())
    url = make_url(settings.sqlalchemy_url)
    backend = _backend(url)
    if manifest["database"] != backend:
        raise BackupError(f"the backup is of a {manifest['database']} database, the target is {backend}")
    busy = [store for store in FILE_STORES if (settings.data_dir / store).exists()]
    if busy:
        raise BackupError(f"the data folder {settings.data_dir} already has {' and '.join(busy)}")
    engine = make_engine(settings.sqlalchemy_url)
    try:
        with engine.connect() as conn:
            tables = inspect(conn).get_table_names()
    finally:
        engine.dispose()
    if tables:
        raise BackupError(f"the database is not empty ({len(tables)} tables): restore into a new one")
    if backend == "sqlite":
        database = Path(url.database)
        for stale in (database.with_name(database.name + "-wal"), database.with_name(database.name + "-shm")):
            stale.unlink(missing_ok=True)  # of the empty database just inspected
        database.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source / SQLITE_FILE, database)
        with open(database, "rb") as f:
            os.fsync(f.fileno())
    else:
        _pg_tool("pg_restore", url, "--exit-on-error", "--single-transaction", "--no-owner", "--no-acl",
                 str(source / POSTGRES_FILE))  # fmt: skip
    files = {store: _copy_tree(source / store, settings.data_dir / store) for store in FILE_STORES}
    return {
        "database": backend,
        "files": {store: {"files": n, "bytes": b} for store, (n, b) in files.items()},
        "bad_files": check_files(settings),
    }


def _summary(files: dict) -> str:
    return ", ".join(f"{store}: {f['files']} files, {f['bytes']} bytes" for store, f in files.items())


def cmd_backup(args: argparse.Namespace) -> int:
    try:
        manifest = backup(get_settings(), Path(args.dir))
    except BackupError as error:
        print(f"ecoleaf backup: {error}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(manifest))
    else:
        print(
            f"backed up the {manifest['database']} database and {_summary(manifest['files'])} to {args.dir}"
        )
    return 0


def cmd_restore(args: argparse.Namespace) -> int:
    try:
        result = restore(get_settings(), Path(args.dir))
    except BackupError as error:
        print(f"ecoleaf restore: {error}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    else:
        print(f"restored the {result['database']} database and {_summary(result['files'])} from {args.dir}")
        for bad in result["bad_files"]:
            print(
                f"  {bad['problem']} {bad['kind']} {bad['path']} (trips {', '.join(map(str, bad['trip_ids']))})"
            )
    return 1 if result["bad_files"] else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "backup",
        help="back the database, blobs and traces up into a new folder (while the service runs)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dir", help="a new or empty folder")
    p.add_argument("--json", action="store_true", help="print the manifest as JSON")
    p.set_defaults(func=cmd_backup)
    p = subparsers.add_parser(
        "restore",
        help="restore a backup into an empty database and data folder (service stopped)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dir", help="a folder written by ecoleaf backup")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_restore)
