"""Backup and restore, as an operator runs them (docs/operations.md "Storage and backups"): an instance with a
user, uploads scored into minutes (two synthetic trips and a real Car Scanner drive) is backed up by
``ecoleaf backup DIR`` while its server runs, restored by ``ecoleaf restore DIR`` into a fresh instance (a new
database and a new data folder), and the app started on it is ready and answers every trip exactly as the
original did: the trip, its minutes, the minutes export, the stored blob (the uploaded bytes) and trace. On
SQLite (the embedded default: the online backup API) and PostgreSQL (pg_dump custom format, pg_restore into a
new database)."""

from __future__ import annotations

import json
import os
import subprocess
import uuid
from pathlib import Path

import httpx
import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from app.config import Settings
from app.db import make_engine, make_session_factory, migrate
from tests.conftest import make_tenant
from tests.live_server import serve
from tests.load_client import MAIN, csv_bytes, sha256, synthetic_trace, wait_scored
from tests.samples import ROOT, SAMPLES
from tests.signin import give_password, sign_in

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]

REAL_DRIVE = SAMPLES / "carscanner-volvo-v40" / "2019-03-22 07-20-09.csv"


@pytest.fixture
def new_database(backend, request):
    """Make empty databases of ``backend`` (PostgreSQL: whole databases, as pg_dump and pg_restore take them;
    dropped at the end); ``new_database(name)`` is its URL (None for SQLite: the data folder's default)."""
    if backend == "sqlite":
        yield lambda name: None
        return
    admin = create_engine(request.getfixturevalue("postgres_url"), isolation_level="AUTOCOMMIT")
    made: list[str] = []

    def make(name: str) -> str:
        database = f"ecoleaf_bk_{uuid.uuid4().hex[:8]}_{name}"
        with admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{database}"'))
        made.append(database)
        return make_url(admin.url).set(database=database).render_as_string(hide_password=False)

    yield make
    with admin.connect() as conn:
        for database in made:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{database}" WITH (FORCE)'))
    admin.dispose()


def _instance(root: Path, database_url: str | None, workers: int) -> Settings:
    return Settings(_env_file=None, data_dir=root / "var", database_url=database_url, workers=workers,
                    rate_limit_per_minute=0)  # fmt: skip


def _ecoleaf(settings: Settings, *args: str) -> subprocess.CompletedProcess:
    """The ``ecoleaf`` command in its own process, configured by environment like a service's."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("ECOLEAF_")}
    env.update(PYTHONPATH=str(ROOT), ECOLEAF_DATA_DIR=str(settings.data_dir))
    if settings.database_url:
        env["ECOLEAF_DATABASE_URL"] = settings.database_url
    return subprocess.run(
        [*MAIN, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120, check=False
    )


def _read_back(url: str, headers: dict, trip_ids: list[int], data_dir: Path) -> dict:
    """Everything a client and an operator see of the trips: API detail, minutes, export, blob and trace bytes."""
    with httpx.Client(base_url=url, headers=headers, timeout=60) as client:
        seen = {"export": client.get("/api/v1/exports/minutes.csv").text}
        for trip_id in trip_ids:
            trip = client.get(f"/api/v1/trips/{trip_id}").json()
            blob = data_dir / "blobs" / trip["blob_sha256"][:2] / trip["blob_sha256"][2:]
            seen[trip_id] = {
                "trip": trip,
                "minutes": client.get(f"/api/v1/trips/{trip_id}/minutes").json(),
                "blob_sha256": sha256(blob.read_bytes()),
                "trace": (data_dir / "traces" / f"{trip_id}.parquet").read_bytes(),
            }
    return seen


def test_backup_while_serving_then_restore_into_a_fresh_instance(backend, new_database, tmp_path):
    source = _instance(tmp_path / "source", new_database("source"), workers=1)
    migrate(source.sqlalchemy_url)
    engine = make_engine(source.sqlalchemy_url)
    tenant = make_tenant(make_session_factory(engine), "Alpha Fleet")
    give_password(make_session_factory(engine), "manager@alpha-fleet.test")
    engine.dispose()
    uploads = {
        "highway.csv": csv_bytes(synthetic_trace("highway", 71, 150.0)),
        "urban.csv": csv_bytes(synthetic_trace("urban", 72, 130.0, level=1.0)),
        REAL_DRIVE.name: REAL_DRIVE.read_bytes(),
    }
    manager = tenant.auth("manager")
    with serve(source) as url, httpx.Client(base_url=url, timeout=120) as client:
        trip_ids = []
        for i, (name, data) in enumerate(uploads.items()):
            r = client.post("/api/v1/trips", files={"file": (name, data)}, headers=tenant.auth("vehicle"),
                            data={"driver_id": str(tenant.driver_id), "started_at": f"2026-12-0{i + 1}T07:00:00Z"})  # fmt: skip
            assert r.status_code == 202, r.text
            trip_ids.append(r.json()["id"])
        statuses = wait_scored(client, manager, set(trip_ids), 90)
        assert set(statuses.values()) == {"scored"}, statuses
        before = _read_back(url, manager, trip_ids, source.data_dir)
        done = _ecoleaf(source, "backup", str(tmp_path / "backup"), "--json")  # the server still running
        assert done.returncode == 0, done.stderr
        assert client.get("/readyz").status_code == 200
    manifest = json.loads(done.stdout)
    assert manifest["database"] == backend
    assert manifest["files"]["blobs"]["files"] == 3
    assert (
        manifest["files"]["traces"]["files"] == 9
    )  # a trace, an eco-driver trajectory and its view per trip
    assert sum(m["minutes"]["totals"]["green"] + m["minutes"]["totals"]["yellow"] + m["minutes"]["totals"]["red"]
               for k, m in before.items() if k != "export") >= 5  # fmt: skip

    target = _instance(tmp_path / "target", new_database("target"), workers=0)
    done = _ecoleaf(target, "restore", str(tmp_path / "backup"), "--json")
    assert done.returncode == 0, done.stderr
    restored = json.loads(done.stdout)
    assert restored["bad_files"] == [] and restored["files"] == manifest["files"]
    again = _ecoleaf(target, "restore", str(tmp_path / "backup"))
    assert again.returncode == 2 and "already has blobs and traces" in again.stderr  # never over an instance

    with serve(target) as url, httpx.Client(base_url=url, timeout=60) as client:
        ready = client.get("/readyz")
        assert ready.status_code == 200 and set(ready.json()["checks"].values()) == {"ok"}, ready.text
        after = _read_back(url, manager, trip_ids, target.data_dir)
        assert sign_in(client, "manager@alpha-fleet.test").status_code == 303  # the user and their password
    assert after == before
    for trip_id, data in zip(trip_ids, uploads.values(), strict=True):
        assert after[trip_id]["blob_sha256"] == sha256(data)
