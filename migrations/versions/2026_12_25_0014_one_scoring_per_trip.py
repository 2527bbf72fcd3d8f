"""``ix_jobs_one_scoring_per_trip``: a trip has at most one scoring job (``score_trip``, ``reread_trip``) queued.

The services checked for a queued or running job of the trip and then queued one: two statements, so two
requests that arrived together (two re-reads, a re-read and a fleet's re-score) could both pass the check and
queue two scorings of one trip. They ran one after the other (the trip's row lock), so the cost was one scoring
wasted. This partial unique index makes the second insert fail, and ``app.jobs.runner.enqueue_scoring`` answers
it as "already queued".

A database that already holds such twins keeps the oldest queued one of each trip and finishes the others as
``done`` with the reason in ``error``, before the index is made. Running jobs are left alone: one scoring may
be queued while another runs.

Revision ID: 0014
Revises: 0013
Create Date: 2026-12-25
"""

from collections.abc import Sequence
from datetime import UTC, datetime

import sqlalchemy as sa
from alembic import op

revision: str = "0014"
down_revision: str | None = "0013"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_KINDS = ("score_trip", "reread_trip")
_ONE_SCORING = sa.text("status = 'queued' AND kind IN ('score_trip', 'reread_trip')")
_JOBS = sa.table(
    "jobs",
    sa.column("id", sa.Integer),
    sa.column("kind", sa.String),
    sa.column("trip_id", sa.Integer),
    sa.column("status", sa.String),
    sa.column("error", sa.Text),
    sa.column("finished_at", sa.DateTime(timezone=True)),
    sa.column("updated_at", sa.DateTime(timezone=True)),
)


def _finish_twins() -> None:
    conn = op.get_bind()
    rows = conn.execute(
        sa.select(_JOBS.c.id, _JOBS.c.trip_id)
        .where(
            _JOBS.c.status == "queued",
            _JOBS.c.kind.in_(_KINDS),
            _JOBS.c.trip_id.is_not(None),
        )
        .order_by(_JOBS.c.trip_id, _JOBS.c.id)
    ).all()
    by_trip: dict[int, list] = {}
    for row in rows:
        by_trip.setdefault(row.trip_id, []).append(row)
    now = datetime.now(UTC)
    for jobs in by_trip.values():
        if len(jobs) < 2:
            continue
        kept, twins = jobs[0], [j.id for j in jobs[1:]]
        conn.execute(
            sa.update(_JOBS)
            .where(_JOBS.c.id.in_(twins))
            .values(
                status="done",
                error=f"superseded by job {kept.id}, queued for the same trip (one queued scoring of a trip)",
                finished_at=now,
                updated_at=now,
            )
        )


def upgrade() -> None:
    _finish_twins()
    op.create_index(
        "ix_jobs_one_scoring_per_trip",
        "jobs",
        ["trip_id"],
        unique=True,
        sqlite_where=_ONE_SCORING,
        postgresql_where=_ONE_SCORING,
    )


def downgrade() -> None:
    op.drop_index("ix_jobs_one_scoring_per_trip", table_name="jobs")
