"""Per-vehicle calibrations: versions, their trips' additive statistics, the jobs' subjects; minutes record theirs.

- ``vehicle_calibrations``: one row per calibration of a vehicle (version from 1 per vehicle, status
  calibrated | provisional, fuel_type, the engine's calibration document as JSON, the trips it used, its
  replay error, minutes of data), at most one ``active`` per vehicle (a partial unique index).
- ``vehicle_trip_calibration_stats``: one trip's additive statistics on one basis (base profile and regressor
  constants), so a new calibration sums rows instead of re-reading every trace.
- ``vehicle_calibration_jobs``: the vehicle a ``calibrate_vehicle`` job calibrates, whether it re-scores after.
- ``minute_scores``: ``calibration_version`` (the vehicle calibration version the minute used; NULL before or
  without one) and ``provisional`` (false for minutes scored before).

Plain ADD COLUMN on both backends; the downgrade's column drop is a batch on SQLite (nothing references
minute_scores, so its copy-and-move touches no other table).

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-19
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "vehicle_calibrations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("vehicle_id", sa.Integer(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("fuel_type", sa.String(length=16), nullable=False),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("engine_version", sa.String(length=40), nullable=False),
        sa.Column("basis", sa.String(length=32), nullable=False),
        sa.Column("document", sa.JSON(), nullable=False),
        sa.Column("trip_ids", sa.JSON(), nullable=False),
        sa.Column("replay_error", sa.JSON(), nullable=True),
        sa.Column("n_minutes", sa.Float(), nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint(
            "status IN ('calibrated', 'provisional')", name=op.f("ck_vehicle_calibrations_status")
        ),
        sa.CheckConstraint(
            "fuel_type IN ('diesel', 'petrol')", name=op.f("ck_vehicle_calibrations_fuel_type")
        ),
        sa.ForeignKeyConstraint(
            ["job_id"], ["jobs.id"], name=op.f("fk_vehicle_calibrations_job_id_jobs"), ondelete="SET NULL"
        ),
        sa.ForeignKeyConstraint(
            ["vehicle_id"],
            ["vehicles.id"],
            name=op.f("fk_vehicle_calibrations_vehicle_id_vehicles"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_vehicle_calibrations")),
        sa.UniqueConstraint("vehicle_id", "version", name=op.f("uq_vehicle_calibrations_vehicle_id_version")),
    )
    op.create_index(
        "ix_vehicle_calibrations_one_active",
        "vehicle_calibrations",
        ["vehicle_id"],
        unique=True,
        sqlite_where=sa.text("active"),
        postgresql_where=sa.text("active"),
    )
    op.create_table(
        "vehicle_trip_calibration_stats",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("vehicle_id", sa.Integer(), nullable=False),
        sa.Column("trip_id", sa.Integer(), nullable=False),
        sa.Column("basis", sa.String(length=32), nullable=False),
        sa.Column("stats", sa.JSON(), nullable=True),
        sa.Column("n_rows", sa.Integer(), nullable=False),
        sa.Column("error", sa.String(length=500), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["trip_id"],
            ["trips.id"],
            name=op.f("fk_vehicle_trip_calibration_stats_trip_id_trips"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["vehicle_id"],
            ["vehicles.id"],
            name=op.f("fk_vehicle_trip_calibration_stats_vehicle_id_vehicles"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_vehicle_trip_calibration_stats")),
        sa.UniqueConstraint(
            "vehicle_id",
            "trip_id",
            "basis",
            name=op.f("uq_vehicle_trip_calibration_stats_vehicle_id_trip_id_basis"),
        ),
    )
    op.create_index(
        op.f("ix_vehicle_trip_calibration_stats_trip_id"),
        "vehicle_trip_calibration_stats",
        ["trip_id"],
        unique=False,
    )
    op.create_table(
        "vehicle_calibration_jobs",
        sa.Column("job_id", sa.Integer(), nullable=False),
        sa.Column("vehicle_id", sa.Integer(), nullable=False),
        sa.Column("rescore", sa.Boolean(), nullable=False),
        sa.Column("reason", sa.String(length=40), nullable=False),
        sa.Column("calibration_id", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["calibration_id"],
            ["vehicle_calibrations.id"],
            name=op.f("fk_vehicle_calibration_jobs_calibration_id_vehicle_calibrations"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["job_id"], ["jobs.id"], name=op.f("fk_vehicle_calibration_jobs_job_id_jobs"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["vehicle_id"],
            ["vehicles.id"],
            name=op.f("fk_vehicle_calibration_jobs_vehicle_id_vehicles"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("job_id", name=op.f("pk_vehicle_calibration_jobs")),
    )
    op.create_index(
        op.f("ix_vehicle_calibration_jobs_vehicle_id"),
        "vehicle_calibration_jobs",
        ["vehicle_id"],
        unique=False,
    )
    op.add_column("minute_scores", sa.Column("calibration_version", sa.Integer(), nullable=True))
    op.add_column(
        "minute_scores",
        sa.Column("provisional", sa.Boolean(), nullable=False, server_default=sa.text("false")),
    )


def downgrade() -> None:
    with op.batch_alter_table("minute_scores") as batch:
        batch.drop_column("provisional")
        batch.drop_column("calibration_version")
    op.drop_index(op.f("ix_vehicle_calibration_jobs_vehicle_id"), table_name="vehicle_calibration_jobs")
    op.drop_table("vehicle_calibration_jobs")
    op.drop_index(
        op.f("ix_vehicle_trip_calibration_stats_trip_id"), table_name="vehicle_trip_calibration_stats"
    )
    op.drop_table("vehicle_trip_calibration_stats")
    op.drop_index("ix_vehicle_calibrations_one_active", table_name="vehicle_calibrations")
    op.drop_table("vehicle_calibrations")
