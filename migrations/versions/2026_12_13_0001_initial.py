"""Initial schema: tenancy, trips and scores, fuel models, ACC, eco library, PEMS, jobs.

Revision ID: 0001
Revises:
Create Date: 2026-12-13
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "fleets",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_fleets")),
        sa.UniqueConstraint("name", name=op.f("uq_fleets_name")),
    )
    op.create_table(
        "drivers",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("fleet_id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["fleet_id"], ["fleets.id"], name=op.f("fk_drivers_fleet_id_fleets"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_drivers")),
        sa.UniqueConstraint("fleet_id", "name", name=op.f("uq_drivers_fleet_id_name")),
    )
    op.create_index(op.f("ix_drivers_fleet_id"), "drivers", ["fleet_id"], unique=False)
    op.create_table(
        "fuel_models",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("fleet_id", sa.Integer(), nullable=True),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("formula", sa.Text(), nullable=False),
        sa.Column("method", sa.String(length=40), nullable=False),
        sa.Column("params", sa.JSON(), nullable=False),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["fleet_id"], ["fleets.id"], name=op.f("fk_fuel_models_fleet_id_fleets"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_fuel_models")),
        sa.UniqueConstraint("fleet_id", "version", name=op.f("uq_fuel_models_fleet_id_version")),
    )
    op.create_index(op.f("ix_fuel_models_fleet_id"), "fuel_models", ["fleet_id"], unique=False)
    op.create_table(
        "vehicles",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("fleet_id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("profile", sa.String(length=100), nullable=False),
        sa.Column("vehicle_class", sa.String(length=100), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["fleet_id"], ["fleets.id"], name=op.f("fk_vehicles_fleet_id_fleets"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_vehicles")),
        sa.UniqueConstraint("fleet_id", "name", name=op.f("uq_vehicles_fleet_id_name")),
    )
    op.create_index(op.f("ix_vehicles_fleet_id"), "vehicles", ["fleet_id"], unique=False)
    op.create_table(
        "driver_effects",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("driver_id", sa.Integer(), nullable=False),
        sa.Column("fuel_model_id", sa.Integer(), nullable=False),
        sa.Column("effects", sa.JSON(), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["driver_id"],
            ["drivers.id"],
            name=op.f("fk_driver_effects_driver_id_drivers"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["fuel_model_id"],
            ["fuel_models.id"],
            name=op.f("fk_driver_effects_fuel_model_id_fuel_models"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_driver_effects")),
        sa.UniqueConstraint(
            "driver_id", "fuel_model_id", name=op.f("uq_driver_effects_driver_id_fuel_model_id")
        ),
    )
    op.create_index(
        op.f("ix_driver_effects_fuel_model_id"), "driver_effects", ["fuel_model_id"], unique=False
    )
    op.create_table(
        "driver_stats",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("driver_id", sa.Integer(), nullable=False),
        sa.Column("fuel_model_id", sa.Integer(), nullable=False),
        sa.Column("stats", sa.JSON(), nullable=False),
        sa.Column("n", sa.Integer(), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["driver_id"], ["drivers.id"], name=op.f("fk_driver_stats_driver_id_drivers"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["fuel_model_id"],
            ["fuel_models.id"],
            name=op.f("fk_driver_stats_fuel_model_id_fuel_models"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_driver_stats")),
        sa.UniqueConstraint(
            "driver_id", "fuel_model_id", name=op.f("uq_driver_stats_driver_id_fuel_model_id")
        ),
    )
    op.create_index(op.f("ix_driver_stats_fuel_model_id"), "driver_stats", ["fuel_model_id"], unique=False)
    op.create_table(
        "trips",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("fleet_id", sa.Integer(), nullable=False),
        sa.Column("vehicle_id", sa.Integer(), nullable=False),
        sa.Column("driver_id", sa.Integer(), nullable=True),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("source_format", sa.String(length=40), nullable=False),
        sa.Column("filename", sa.String(length=255), nullable=False),
        sa.Column("blob_sha256", sa.String(length=64), nullable=False),
        sa.Column("size_bytes", sa.BigInteger(), nullable=False),
        sa.Column("idempotency_key", sa.String(length=255), nullable=True),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("duration_s", sa.Float(), nullable=False),
        sa.Column("distance_km", sa.Float(), nullable=True),
        sa.Column("fuel_l", sa.Float(), nullable=True),
        sa.Column("signals", sa.JSON(), nullable=False),
        sa.Column("problems", sa.JSON(), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint(
            "status IN ('queued', 'processing', 'scored', 'failed', 'rejected')", name=op.f("ck_trips_status")
        ),
        sa.ForeignKeyConstraint(
            ["driver_id"], ["drivers.id"], name=op.f("fk_trips_driver_id_drivers"), ondelete="SET NULL"
        ),
        sa.ForeignKeyConstraint(
            ["fleet_id"], ["fleets.id"], name=op.f("fk_trips_fleet_id_fleets"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["vehicle_id"], ["vehicles.id"], name=op.f("fk_trips_vehicle_id_vehicles"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_trips")),
        sa.UniqueConstraint("vehicle_id", "blob_sha256", name=op.f("uq_trips_vehicle_id_blob_sha256")),
        sa.UniqueConstraint(
            "vehicle_id", "idempotency_key", name=op.f("uq_trips_vehicle_id_idempotency_key")
        ),
    )
    op.create_index(op.f("ix_trips_blob_sha256"), "trips", ["blob_sha256"], unique=False)
    op.create_index(op.f("ix_trips_driver_id"), "trips", ["driver_id"], unique=False)
    op.create_index("ix_trips_fleet_id_started_at", "trips", ["fleet_id", "started_at"], unique=False)
    op.create_index(op.f("ix_trips_vehicle_id"), "trips", ["vehicle_id"], unique=False)
    op.create_table(
        "users",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("fleet_id", sa.Integer(), nullable=False),
        sa.Column("email", sa.String(length=320), nullable=False),
        sa.Column("role", sa.String(length=16), nullable=False),
        sa.Column("driver_id", sa.Integer(), nullable=True),
        sa.Column("password_hash", sa.String(length=300), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint(
            "role <> 'driver' OR driver_id IS NOT NULL", name=op.f("ck_users_driver_has_driver_id")
        ),
        sa.CheckConstraint("role IN ('admin', 'manager', 'viewer', 'driver')", name=op.f("ck_users_role")),
        sa.ForeignKeyConstraint(
            ["driver_id"], ["drivers.id"], name=op.f("fk_users_driver_id_drivers"), ondelete="SET NULL"
        ),
        sa.ForeignKeyConstraint(
            ["fleet_id"], ["fleets.id"], name=op.f("fk_users_fleet_id_fleets"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_users")),
        sa.UniqueConstraint("email", name=op.f("uq_users_email")),
    )
    op.create_index(op.f("ix_users_fleet_id"), "users", ["fleet_id"], unique=False)
    op.create_table(
        "acc_calibrations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("trip_id", sa.Integer(), nullable=False),
        sa.Column("minute_index", sa.Integer(), nullable=True),
        sa.Column("window_start_s", sa.Float(), nullable=False),
        sa.Column("window_s", sa.Float(), nullable=False),
        sa.Column("beta", sa.JSON(), nullable=True),
        sa.Column("time_gap_s", sa.Float(), nullable=True),
        sa.Column("standstill_gap_m", sa.Float(), nullable=True),
        sa.Column("rmse_m", sa.Float(), nullable=True),
        sa.Column("refused", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["trip_id"], ["trips.id"], name=op.f("fk_acc_calibrations_trip_id_trips"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_acc_calibrations")),
    )
    op.create_index(op.f("ix_acc_calibrations_trip_id"), "acc_calibrations", ["trip_id"], unique=False)
    op.create_table(
        "api_tokens",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("fleet_id", sa.Integer(), nullable=False),
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("prefix", sa.String(length=16), nullable=False),
        sa.Column("user_id", sa.Integer(), nullable=True),
        sa.Column("vehicle_id", sa.Integer(), nullable=True),
        sa.Column("last_used_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("(user_id IS NULL) <> (vehicle_id IS NULL)", name=op.f("ck_api_tokens_one_owner")),
        sa.ForeignKeyConstraint(
            ["fleet_id"], ["fleets.id"], name=op.f("fk_api_tokens_fleet_id_fleets"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["user_id"], ["users.id"], name=op.f("fk_api_tokens_user_id_users"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["vehicle_id"],
            ["vehicles.id"],
            name=op.f("fk_api_tokens_vehicle_id_vehicles"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_api_tokens")),
        sa.UniqueConstraint("token_hash", name=op.f("uq_api_tokens_token_hash")),
    )
    op.create_index("ix_api_tokens_fleet_id", "api_tokens", ["fleet_id"], unique=False)
    op.create_table(
        "eco_library_entries",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("fleet_id", sa.Integer(), nullable=False),
        sa.Column("vehicle_class", sa.String(length=100), nullable=False),
        sa.Column("speed_band", sa.String(length=40), nullable=False),
        sa.Column("beta", sa.JSON(), nullable=False),
        sa.Column("source_trip_id", sa.Integer(), nullable=True),
        sa.Column("source_minute", sa.Integer(), nullable=True),
        sa.Column("ratio", sa.Float(), nullable=False),
        sa.Column("params", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["fleet_id"],
            ["fleets.id"],
            name=op.f("fk_eco_library_entries_fleet_id_fleets"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["source_trip_id"],
            ["trips.id"],
            name=op.f("fk_eco_library_entries_source_trip_id_trips"),
            ondelete="SET NULL",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_eco_library_entries")),
    )
    op.create_index(
        "ix_eco_library_entries_lookup",
        "eco_library_entries",
        ["fleet_id", "vehicle_class", "speed_band"],
        unique=False,
    )
    op.create_table(
        "jobs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=40), nullable=False),
        sa.Column("trip_id", sa.Integer(), nullable=True),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("status IN ('queued', 'running', 'done', 'failed')", name=op.f("ck_jobs_status")),
        sa.ForeignKeyConstraint(
            ["trip_id"], ["trips.id"], name=op.f("fk_jobs_trip_id_trips"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_jobs")),
    )
    op.create_index(op.f("ix_jobs_status"), "jobs", ["status"], unique=False)
    op.create_index(op.f("ix_jobs_trip_id"), "jobs", ["trip_id"], unique=False)
    op.create_table(
        "minute_scores",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("trip_id", sa.Integer(), nullable=False),
        sa.Column("minute_index", sa.Integer(), nullable=False),
        sa.Column("t_start_s", sa.Float(), nullable=False),
        sa.Column("observed_l", sa.Float(), nullable=True),
        sa.Column("eco_l", sa.Float(), nullable=True),
        sa.Column("model_ratio", sa.Float(), nullable=True),
        sa.Column("ratio", sa.Float(), nullable=True),
        sa.Column("leaf", sa.String(length=16), nullable=False),
        sa.Column("reason", sa.Text(), nullable=True),
        sa.Column("explanation", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint(
            "leaf IN ('green', 'yellow', 'red', 'unscored')", name=op.f("ck_minute_scores_leaf")
        ),
        sa.ForeignKeyConstraint(
            ["trip_id"], ["trips.id"], name=op.f("fk_minute_scores_trip_id_trips"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_minute_scores")),
        sa.UniqueConstraint("trip_id", "minute_index", name=op.f("uq_minute_scores_trip_id_minute_index")),
    )
    op.create_table(
        "pems_validations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("trip_id", sa.Integer(), nullable=False),
        sa.Column("results", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["trip_id"], ["trips.id"], name=op.f("fk_pems_validations_trip_id_trips"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_pems_validations")),
    )
    op.create_index(op.f("ix_pems_validations_trip_id"), "pems_validations", ["trip_id"], unique=False)


def downgrade() -> None:
    op.drop_index(op.f("ix_pems_validations_trip_id"), table_name="pems_validations")
    op.drop_table("pems_validations")
    op.drop_table("minute_scores")
    op.drop_index(op.f("ix_jobs_trip_id"), table_name="jobs")
    op.drop_index(op.f("ix_jobs_status"), table_name="jobs")
    op.drop_table("jobs")
    op.drop_index("ix_eco_library_entries_lookup", table_name="eco_library_entries")
    op.drop_table("eco_library_entries")
    op.drop_index("ix_api_tokens_fleet_id", table_name="api_tokens")
    op.drop_table("api_tokens")
    op.drop_index(op.f("ix_acc_calibrations_trip_id"), table_name="acc_calibrations")
    op.drop_table("acc_calibrations")
    op.drop_index(op.f("ix_users_fleet_id"), table_name="users")
    op.drop_table("users")
    op.drop_index(op.f("ix_trips_vehicle_id"), table_name="trips")
    op.drop_index("ix_trips_fleet_id_started_at", table_name="trips")
    op.drop_index(op.f("ix_trips_driver_id"), table_name="trips")
    op.drop_index(op.f("ix_trips_blob_sha256"), table_name="trips")
    op.drop_table("trips")
    op.drop_index(op.f("ix_driver_stats_fuel_model_id"), table_name="driver_stats")
    op.drop_table("driver_stats")
    op.drop_index(op.f("ix_driver_effects_fuel_model_id"), table_name="driver_effects")
    op.drop_table("driver_effects")
    op.drop_index(op.f("ix_vehicles_fleet_id"), table_name="vehicles")
    op.drop_table("vehicles")
    op.drop_index(op.f("ix_fuel_models_fleet_id"), table_name="fuel_models")
    op.drop_table("fuel_models")
    op.drop_index(op.f("ix_drivers_fleet_id"), table_name="drivers")
    op.drop_table("drivers")
    op.drop_table("fleets")
