"""``trips.max_excess_l``: the most litres one scored minute of the trip used above the eco-driver.

The fleet's worst minutes (``app.services.minute_reports.worst_minutes``) are the minutes of the few trips with
the largest ``max_excess_l``: reading those trips first keeps the fleet page from ranking every minute of the
week (420,000 rows for 1,000 drivers). Trips scored before this revision get it from their minute rows here;
the scoring job writes it with the other totals (``app.services.trip_totals``).

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-19
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("trips", sa.Column("max_excess_l", sa.Float(), nullable=True))
    op.execute(
        "UPDATE trips SET max_excess_l = (SELECT max(m.observed_l - m.eco_l) FROM minute_scores m "
        "WHERE m.trip_id = trips.id AND m.leaf IN ('green', 'yellow', 'red') AND m.observed_l - m.eco_l > 0)"
    )


def downgrade() -> None:
    with op.batch_alter_table("trips") as batch:
        batch.drop_column("max_excess_l")
