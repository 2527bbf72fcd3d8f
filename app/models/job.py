"""Background jobs: their state lives in the database so restarts can reconcile them."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import CheckConstraint, ForeignKey, Index, String, Text, text
from sqlalchemy.orm import Mapped, mapped_column

from app.models.base import Base, TimestampMixin, UtcDateTime

JOB_STATUSES = ("queued", "running", "done", "failed")

SCORING_KINDS = ("score_trip", "reread_trip")
"""The job kinds that (re)score a whole stored trip (``app.jobs.registry.SCORE_TRIP``, ``REREAD_TRIP``). A trip has
at most one of them queued (``ix_jobs_one_scoring_per_trip``): two requests that arrive together queue one
scoring, not two (``app.jobs.runner.enqueue_scoring``). One may be queued while another runs: it scores the trip
again after it, with what changed meanwhile (a fuel model activated while the trip was being scored)."""

_ONE_SCORING = text("status = 'queued' AND kind IN (" + ", ".join(f"'{k}'" for k in SCORING_KINDS) + ")")


class Job(TimestampMixin, Base):
    __tablename__ = "jobs"
    __table_args__ = (
        CheckConstraint("status IN ('queued', 'running', 'done', 'failed')", name="status"),
        Index(
            "ix_jobs_one_scoring_per_trip",
            "trip_id",
            unique=True,
            sqlite_where=_ONE_SCORING,
            postgresql_where=_ONE_SCORING,
        ),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[str] = mapped_column(String(40))
    trip_id: Mapped[int | None] = mapped_column(ForeignKey("trips.id", ondelete="CASCADE"), index=True)
    status: Mapped[str] = mapped_column(String(16), default="queued", index=True)
    attempts: Mapped[int] = mapped_column(default=0)
    error: Mapped[str | None] = mapped_column(Text)
    started_at: Mapped[datetime | None] = mapped_column(UtcDateTime())
    finished_at: Mapped[datetime | None] = mapped_column(UtcDateTime())
