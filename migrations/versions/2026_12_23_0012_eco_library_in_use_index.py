"""``ix_eco_library_entries_in_use``: a scoring job's check of its kept eco library answered from an index.

Every scoring job asks whether the library it keeps (``app.services.eco_library.load_eco_library``) is still the
fleet's: one aggregate over the rows in use of a fleet and vehicle class (count, largest and summed id, the
trip's own rows), and, when it changed, their ids. Through ``ix_eco_library_entries_lookup`` that read every
row of the table (its ``retired_at``, ``id`` and ``source_trip_id``): 20 ms of CPU at 20,000 rows on SQLite,
growing with the fleet's history. This partial index holds the rows in use (``retired_at IS NULL``, the
statements' own condition) with every column those statements read (``retired_at`` too, NULL in each of its
rows: SQLite covers a statement only with every column it names), so SQLite answers them from the index
alone (a covering index) and PostgreSQL with an index-only scan.

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-23
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0012"
down_revision: str | None = "0011"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_IN_USE = sa.text("retired_at IS NULL")


def upgrade() -> None:
    op.create_index(
        "ix_eco_library_entries_in_use",
        "eco_library_entries",
        ["fleet_id", "vehicle_class", "id", "source_trip_id", "retired_at"],
        unique=False,
        sqlite_where=_IN_USE,
        postgresql_where=_IN_USE,
    )


def downgrade() -> None:
    op.drop_index("ix_eco_library_entries_in_use", table_name="eco_library_entries")
