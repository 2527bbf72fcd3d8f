"""``trips.trace_sha256``: the SHA-256 of the trip's stored canonical trace, checked whenever it is read.

Blobs are checked against their address; a trace (``<data_dir>/traces/<trip_id>.parquet``) has no address, so its
checksum is stored on the trip when the trace is written (an upload, a finished live trip). Trips stored before
this revision keep NULL: their traces are read unchecked, and ``ecoleaf verify-blobs`` lists them as unchecked.
The migration does not read the data folder (it may run where the files are not mounted).

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-20
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("trips", sa.Column("trace_sha256", sa.String(length=64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("trips") as batch:
        batch.drop_column("trace_sha256")
