"""Faults of the disk under the data folder: a full filesystem (a real tmpfs of 2 MiB made by the test) and stored
files whose bytes changed (one byte flipped in a blob and in a trace).

A full disk answers 507 problem+json naming the store that had no room, keeps nothing of the upload (no blob,
trace, temporary file, trip or job) and accepts the same upload (same Idempotency-Key) once space is freed;
``/readyz`` reports the low space. A corrupted file is found by its SHA-256 when it is read: the scoring job fails
with the file and both checksums on the job and the trip (API and trip page), and ``ecoleaf verify-blobs`` lists
it with the missing ones.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
from pathlib import Path

import pytest
from sqlalchemy import func, select, update

from app.cli import main
from app.config import get_settings
from app.db import unit_of_work
from app.jobs import load_handlers, run_job
from app.main import create_app
from app.models import Job, Trip
from tests.api.helpers import canonical_csv
from tests.conftest import TestClient, skip_unless_ci
from tests.signin import BROWSER_ACCEPT, give_password, sign_in

pytestmark = pytest.mark.timeout(60)

PAGE = 4096  # tmpfs counts its space in pages [bytes]
DISK_BYTES = 2 * 1024 * 1024  # the tmpfs under the data folder
MAX_UPLOAD_BYTES = 1024 * 1024  # the readiness check wants room for one such upload


@pytest.fixture
def small_disk(settings):
    """A 2 MiB tmpfs mounted as the test's data folder (needs root, as in CI); unmounted after the test."""
    root = settings.data_dir
    root.mkdir(parents=True)
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={DISK_BYTES}", "tmpfs", str(root)],
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        skip_unless_ci(f"mounting a tmpfs needs root: {done.stderr.strip() or done.returncode}")
    try:
        yield root
    finally:
        subprocess.run(["umount", "-l", str(root)], check=True)


def _fill(root: Path, free_bytes: int) -> Path:
    """Write a filler file so that exactly ``free_bytes`` (whole pages) stay free on ``root``'s filesystem."""
    filler = root / "filler"
    filler.unlink(missing_ok=True)
    with open(filler, "wb") as fh:
        fh.write(b"\0" * (shutil.disk_usage(root).free - free_bytes))
    assert shutil.disk_usage(root).free == free_bytes
    return filler


def _files(root: Path) -> list[str]:
    """Every file under the data folder but the filler (blobs, traces, temporary files)."""
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and p.name != "filler")


def _rows(session_factory) -> tuple[int, int]:
    with session_factory() as session:
        return session.scalar(select(func.count()).select_from(Trip)), session.scalar(
            select(func.count()).select_from(Job)
        )


def _pages(n_bytes: int) -> int:
    return -(-n_bytes // PAGE)


def test_full_disk_answers_507_keeps_nothing_and_the_retry_succeeds(
    small_disk, settings, session_factory, tenant
) -> None:
    data = canonical_csv(6000, seed=14)  # 94 918 bytes of CSV, a Parquet trace of about 70 KB
    app_settings = settings.model_copy(update={"max_upload_bytes": MAX_UPLOAD_BYTES})
    headers = {**tenant.auth("vehicle"), "Idempotency-Key": "full-disk-1"}
    with TestClient(create_app(app_settings)) as client:

        def upload():
            return client.post("/api/v1/trips", files={"file": ("trip.csv", data)}, headers=headers)

        # 1. not even the raw bytes fit: 12 pages free for a 24-page blob
        filler = _fill(small_disk, 12 * PAGE)
        ready = client.get("/readyz")
        assert ready.status_code == 503
        assert ready.json()["checks"]["blobs"] == (
            f"low on space: {12 * PAGE} bytes free, less than one largest upload ({MAX_UPLOAD_BYTES} bytes)"
        )
        r = upload()
        assert r.status_code == 507 and r.headers["content-type"] == "application/problem+json"
        problem = r.json()
        assert problem["code"] == "insufficient-storage" and problem["title"] == "Insufficient Storage"
        assert problem["store"] == "blob store"
        assert f"the upload's raw bytes ({len(data)} bytes) in its blob store" in problem["detail"]
        assert _files(small_disk) == [] and _rows(session_factory) == (0, 0)

        # 2. the blob fits, the trace does not: half the trace's pages free beyond the blob's
        filler = _fill(small_disk, (_pages(len(data)) + 9) * PAGE)
        r = upload()
        assert r.status_code == 507, r.text
        assert r.json()["store"] == "trace store" and "canonical trace" in r.json()["detail"]
        assert _files(small_disk) == [] and _rows(session_factory) == (0, 0)  # the new blob went with the row

        # 3. space freed: the same request is accepted, stored whole, and its job queued
        filler.unlink()
        assert client.get("/readyz").json()["status"] == "ready"
        r = upload()
        assert r.status_code == 202, r.text
        trip_id = r.json()["id"]
        sha = hashlib.sha256(data).hexdigest()
        assert _files(small_disk) == [f"blobs/{sha[:2]}/{sha[2:]}", f"traces/{trip_id}.parquet"]
        assert (small_disk / "blobs" / sha[:2] / sha[2:]).read_bytes() == data
        with session_factory() as session:
            trip = session.get(Trip, trip_id)
            trace_bytes = (small_disk / "traces" / f"{trip_id}.parquet").read_bytes()
            assert trip.trace_sha256 == hashlib.sha256(trace_bytes).hexdigest()
            assert [j.status for j in session.scalars(select(Job).where(Job.trip_id == trip_id))] == [
                "queued"
            ]
        assert upload().status_code == 200  # and again: the same trip


def _flip(path: Path) -> tuple[str, str]:
    """Flip one bit in the middle of ``path``; its SHA-256 before and after."""
    data = bytearray(path.read_bytes())
    before = hashlib.sha256(data).hexdigest()
    data[len(data) // 2] ^= 0x01
    path.write_bytes(data)
    return before, hashlib.sha256(data).hexdigest()


def test_a_corrupted_trace_or_blob_fails_the_job_and_is_listed(
    settings, session_factory, tenant, monkeypatch, capsys
) -> None:
    load_handlers()
    with TestClient(create_app(settings)) as client:
        ids = []
        for seed in (1, 2, 3):
            r = client.post(
                "/api/v1/trips",
                files={"file": (f"t{seed}.csv", canonical_csv(600, seed=seed))},
                headers=tenant.auth("vehicle"),
            )
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
        a, b, c = ids
        with session_factory() as session:
            trip_b = session.get(Trip, b)
            blob_b = settings.blob_dir / trip_b.blob_sha256[:2] / trip_b.blob_sha256[2:]
            jobs = {t: session.scalar(select(Job.id).where(Job.trip_id == t)) for t in ids}
        trace_a = settings.trace_dir / f"{a}.parquet"
        trace_expected, trace_actual = _flip(trace_a)
        blob_expected, blob_actual = _flip(blob_b)
        (settings.trace_dir / f"{b}.parquet").unlink()  # so scoring reads trip b's raw upload
        with unit_of_work(session_factory) as session:  # a trace stored before checksums were recorded
            session.execute(update(Trip).where(Trip.id == c).values(trace_sha256=None))

        assert run_job(session_factory, jobs[a], settings) == "failed"
        assert run_job(session_factory, jobs[b], settings) == "failed"
        with session_factory() as session:
            job_a, job_b = session.get(Job, jobs[a]), session.get(Job, jobs[b])
            assert job_a.error == (
                f"CorruptFile: The stored trace of trip {a} (traces/{a}.parquet) is corrupt: its SHA-256 is "
                f"{trace_actual}, but {trace_expected} was recorded when it was written. It is not used; restore "
                "it from a backup or upload the trip again."
            )
            assert f"raw upload (blobs/{blob_expected[:2]}/{blob_expected[2:]}) is corrupt" in job_b.error
            assert f"its SHA-256 is {blob_actual}, but {blob_expected}" in job_b.error
            assert session.scalar(select(func.count()).select_from(Job).where(Job.status == "done")) == 0

        # the API and the trip page say why
        got = client.get(f"/api/v1/trips/{a}", headers=tenant.auth("admin")).json()
        assert got["status"] == "failed" and got["error"] == job_a.error
        give_password(session_factory, "admin@alpha-fleet.test")
        assert sign_in(client, "admin@alpha-fleet.test").status_code == 303
        page = client.get(f"/trips/{b}", headers={"Accept": BROWSER_ACCEPT})
        assert page.status_code == 200 and "Scoring failed: CorruptFile: The stored raw upload" in page.text
        assert blob_actual in page.text

    # the admin command lists the corrupt and the missing files, and exits 1
    monkeypatch.setenv("ECOLEAF_DATA_DIR", str(settings.data_dir))
    monkeypatch.setenv("ECOLEAF_DATABASE_URL", settings.database_url)
    get_settings.cache_clear()
    try:
        capsys.readouterr()
        assert main(["verify-blobs", "--json"]) == 1
        report = json.loads(capsys.readouterr().out)
    finally:
        get_settings.cache_clear()
    assert report["bad"] == [
        {
            "path": str(blob_b),
            "kind": "blob",
            "problem": "corrupt",
            "trip_ids": [b],
            "expected_sha256": blob_expected,
            "actual_sha256": blob_actual,
        },
        {
            "path": str(trace_a),
            "kind": "trace",
            "problem": "corrupt",
            "trip_ids": [a],
            "expected_sha256": trace_expected,
            "actual_sha256": trace_actual,
        },
        {
            "path": str(settings.trace_dir / f"{b}.parquet"),
            "kind": "trace",
            "problem": "missing",
            "trip_ids": [b],
            "expected_sha256": report["bad"][2]["expected_sha256"],
            "actual_sha256": None,
        },
    ]
    assert len(report["bad"][2]["expected_sha256"]) == 64
    assert report["checked"] == 4  # three blobs and trip a's trace were hashed
    assert report["unchecked_trip_ids"] == [c]
