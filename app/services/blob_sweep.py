"""The handler of the scheduled orphan-blob sweep (``gc_blobs`` jobs, queued by app/jobs/sweep.py).

It removes what ``ecoleaf gc-blobs --delete --older-than-s <gc_blobs_grace_s>`` would: blobs, traces and
temporary files no trip or PEMS validation references, last modified more than the grace period ago; and it
deletes the browser sessions that ended (expired or revoked) more than ``SESSION_KEEP`` ago, which would
otherwise pile up in ``user_sessions`` (one row per sign-in).
"""

from __future__ import annotations

import logging
from datetime import timedelta

from sqlalchemy.orm import Session

from app.blobstore import BlobStore
from app.config import Settings
from app.jobs.registry import GC_BLOBS, register_handler
from app.services.sessions import prune_sessions
from app.services.trips import Storage, delete_orphan_files, find_orphan_files

log = logging.getLogger(__name__)

#: how long an expired or revoked browser session is kept before the sweep deletes it
SESSION_KEEP = timedelta(days=7)


@register_handler(GC_BLOBS, by_job_id=True)
def sweep_orphan_files(session: Session, job_id: int, settings: Settings) -> None:
    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    orphans = find_orphan_files(session, storage, settings.gc_blobs_grace_s)
    delete_orphan_files(storage, orphans)
    pruned = prune_sessions(session, SESSION_KEEP)
    log.info(
        "gc_blobs job %s: %d orphan file(s), %d bytes removed (older than %g s); %d ended browser session(s) "
        "deleted",
        job_id,
        len(orphans.files),
        orphans.size_bytes,
        settings.gc_blobs_grace_s,
        pruned,
    )
