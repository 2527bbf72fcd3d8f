"""The handler of the scheduled orphan-blob sweep (``gc_blobs`` jobs, queued by app/jobs/sweep.py).

It removes what ``ecoleaf gc-blobs --delete --older-than-s <gc_blobs_grace_s>`` would: blobs, traces and
temporary files no trip or PEMS validation references, last modified more than the grace period ago.
"""

from __future__ import annotations

import logging

from sqlalchemy.orm import Session

from app.blobstore import BlobStore
from app.config import Settings
from app.jobs.registry import GC_BLOBS, register_handler
from app.services.trips import Storage, delete_orphan_files, find_orphan_files

log = logging.getLogger(__name__)


@register_handler(GC_BLOBS, by_job_id=True)
def sweep_orphan_files(session: Session, job_id: int, settings: Settings) -> None:
    storage = Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    orphans = find_orphan_files(session, storage, settings.gc_blobs_grace_s)
    delete_orphan_files(storage, orphans)
    log.info(
        "gc_blobs job %s: %d orphan file(s), %d bytes removed (older than %g s)",
        job_id,
        len(orphans.files),
        orphans.size_bytes,
        settings.gc_blobs_grace_s,
    )
