"""The orphan-blob sweep on a schedule (app/jobs/sweep.py, app/services/blob_sweep.py)."""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from sqlalchemy import select

from app.blobstore import BlobStore
from app.db import unit_of_work
from app.jobs import JOB_HANDLERS, LocalExecutor
from app.jobs.registry import GC_BLOBS, JOB_ID_KINDS
from app.jobs.sweep import CHECK_S, beat_schedule, check_every_s, enqueue_sweep_if_due
from app.models import Job
from app.services.blob_sweep import sweep_orphan_files
from tests.conftest import add_bare_trip

DAY_S = 86400.0


def _blob(settings, content: bytes, age_s: float) -> tuple[str, Path]:
    store = BlobStore(settings.blob_dir)
    sha256, _ = store.put(content)
    path = store.path(sha256)
    then = time.time() - age_s
    os.utime(path, (then, then))
    return sha256, path


def _sweeps(session_factory) -> list[tuple[str, str | None]]:
    with session_factory() as session:
        return list(
            session.execute(select(Job.status, Job.error).where(Job.kind == GC_BLOBS).order_by(Job.id))
        )


def test_the_scheduled_sweep_removes_old_orphans_only(settings, session_factory, monkeypatch) -> None:
    settings = settings.model_copy(update={"gc_blobs_interval_s": 0.3, "gc_blobs_grace_s": 3600.0})
    _, old_orphan = _blob(settings, b"an orphan of yesterday", DAY_S)
    _, fresh_orphan = _blob(settings, b"an upload in flight", 10.0)
    referenced_sha, referenced = _blob(settings, b"a trip's blob", DAY_S)
    with unit_of_work(session_factory) as session:
        add_bare_trip(session, blob_sha256=referenced_sha)
    # the handler itself, not load_handlers(): a test that imported the handler modules inside its own
    # JOB_HANDLERS (tests/jobs/test_runner.py's handlers fixture) leaves them imported and unregistered
    monkeypatch.setitem(JOB_HANDLERS, GC_BLOBS, sweep_orphan_files)
    assert GC_BLOBS in JOB_ID_KINDS
    executor = LocalExecutor(session_factory, 1, poll_s=0.05, settings=settings)
    executor.start()
    try:
        deadline = time.monotonic() + 30
        while not any(status == "done" for status, _ in _sweeps(session_factory)):
            assert time.monotonic() < deadline, _sweeps(session_factory)
            time.sleep(0.05)
    finally:
        executor.shutdown()
    assert not old_orphan.exists()
    assert fresh_orphan.exists() and referenced.exists()
    assert [error for status, error in _sweeps(session_factory) if status == "failed"] == []


def test_one_sweep_at_a_time_and_once_per_interval(settings, session_factory) -> None:
    settings = settings.model_copy(update={"gc_blobs_interval_s": 2.0})
    with ThreadPoolExecutor(4) as pool:  # four schedulers asking at once queue one job
        queued = [
            i for i in pool.map(lambda _: enqueue_sweep_if_due(session_factory, settings), range(4)) if i
        ]
    assert len(queued) == 1
    assert enqueue_sweep_if_due(session_factory, settings) is None  # queued: not a second one
    with unit_of_work(session_factory) as session:
        session.get(Job, queued[0]).status = "done"
    assert enqueue_sweep_if_due(session_factory, settings) is None  # done, but less than the interval ago
    time.sleep(2.1)
    assert enqueue_sweep_if_due(session_factory, settings) not in (None, queued[0])
    off = settings.model_copy(update={"gc_blobs_interval_s": 0.0})
    assert enqueue_sweep_if_due(session_factory, off) is None


def test_schedulers_ask_every_minute_and_never_when_off(settings) -> None:
    daily = settings.model_copy(update={"gc_blobs_interval_s": DAY_S})
    assert check_every_s(daily) == CHECK_S == 60.0
    assert beat_schedule(daily) == {"gc-blobs": {"task": "ecoleaf.schedule_gc_blobs", "schedule": 60.0}}
    off = settings.model_copy(update={"gc_blobs_interval_s": 0.0})
    assert check_every_s(off) == 0 and beat_schedule(off) == {}
