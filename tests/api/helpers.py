"""Small helpers for API tests: canonical CSV traces and counts of what an upload left behind."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import func, select

from app.models import Job, Trip


def canonical_csv(n: int = 600, *, seed: int = 0, speed_kmh: float = 50.0) -> bytes:
    """A 10 Hz canonical CSV (t_s, speed_kmh, rpm); ``seed`` makes the bytes unique."""
    rows = ["t_s,speed_kmh,rpm"]
    for i in range(n):
        rows.append(f"{i / 10:.1f},{speed_kmh + (i + seed) % 7:.1f},{1500 + i + seed}")
    return ("\n".join(rows) + "\n").encode()


def counts(session_factory, data_dir: Path) -> dict[str, int]:
    """Rows of trips and jobs, and files in the blob and trace stores."""
    with session_factory() as session:
        trips = session.scalar(select(func.count()).select_from(Trip))
        jobs = session.scalar(select(func.count()).select_from(Job))
    blob_root, trace_root = data_dir / "blobs", data_dir / "traces"
    blobs = [p for p in blob_root.glob("*/*") if p.is_file()] if blob_root.exists() else []
    traces = list(trace_root.glob("*.parquet")) if trace_root.exists() else []
    return {"trips": trips, "jobs": jobs, "blobs": len(blobs), "traces": len(traces)}
