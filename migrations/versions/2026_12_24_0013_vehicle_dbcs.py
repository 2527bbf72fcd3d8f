"""``vehicle_dbcs``: a vehicle's DBC file, with which its CAN uploads are decoded; ``trips.grade_source``.

One row per vehicle at most (``vehicle_id`` is the key): the file's name, its text, the SHA-256 of that text and
``dbc_map`` (signal name -> canonical column for signals whose names do not map by themselves). Uploads of the
vehicle read a CAN log's manufacturer or logger signals through it (a radar gap, a GNSS altitude for the road
grade); trips stored before it was saved are unchanged.

``trips.grade_source``: where the trip's road grade comes from (``logged``, ``altitude`` derived from a GNSS
altitude, ``none``: driven as flat); NULL for trips stored before this revision.

Revision ID: 0013
Revises: 0012
Create Date: 2026-12-24
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0013"
down_revision: str | None = "0012"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("trips", sa.Column("grade_source", sa.String(length=20), nullable=True))
    op.create_table(
        "vehicle_dbcs",
        sa.Column("vehicle_id", sa.Integer(), nullable=False),
        sa.Column("filename", sa.String(length=255), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("content", sa.Text(), nullable=False),
        sa.Column("dbc_map", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["vehicle_id"],
            ["vehicles.id"],
            name=op.f("fk_vehicle_dbcs_vehicle_id_vehicles"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("vehicle_id", name=op.f("pk_vehicle_dbcs")),
    )


def downgrade() -> None:
    op.drop_table("vehicle_dbcs")
    with op.batch_alter_table("trips") as batch:
        batch.drop_column("grade_source")
