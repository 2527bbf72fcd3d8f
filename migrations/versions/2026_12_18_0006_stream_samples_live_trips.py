"""Streamed samples, live trips and the outbox of live events.

- ``stream_samples``: one row per sample a feeder sent (docs/api.md "Streaming"), primary key (vehicle, feeder,
  seq) so that a resend is recognised and never stored twice; ``session``, ``unix_s`` (when it was measured),
  ``data`` (its canonical columns, JSON) and ``trip_id`` (the live trip it went to; NULL while the engine was off
  and no trip was open).
- ``trips``: ``live`` (samples still arriving), ``feeder_id`` / ``feeder_session`` (the recording a streamed trip
  comes from; NULL for uploads), ``samples_received`` (distinct samples stored), ``last_sample_at`` (server time
  of the last new sample: the idle timeout), ``last_sample_unix_s`` and ``engine_off_since_unix_s`` (the sample
  clock the minute and ignition rules read). Existing trips are not live and have 0 samples.
- ``live_events``: the leaves and trip changes pushed to dashboards (Server-Sent Events), written in the
  transaction of the change they announce.

Plain ADD COLUMN on both backends (a batch of trips on SQLite would copy and drop the table).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-18
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_TRIP_COLUMNS = (
    "live",
    "feeder_id",
    "feeder_session",
    "samples_received",
    "last_sample_at",
    "last_sample_unix_s",
    "engine_off_since_unix_s",
)


def upgrade() -> None:
    op.add_column("trips", sa.Column("live", sa.Boolean(), nullable=False, server_default=sa.text("false")))
    op.add_column("trips", sa.Column("feeder_id", sa.String(length=64), nullable=True))
    op.add_column("trips", sa.Column("feeder_session", sa.BigInteger(), nullable=True))
    op.add_column("trips", sa.Column("samples_received", sa.BigInteger(), nullable=False, server_default="0"))
    op.add_column("trips", sa.Column("last_sample_at", sa.DateTime(timezone=True), nullable=True))
    op.add_column("trips", sa.Column("last_sample_unix_s", sa.Float(), nullable=True))
    op.add_column("trips", sa.Column("engine_off_since_unix_s", sa.Float(), nullable=True))
    op.create_index(
        op.f("ix_trips_vehicle_id_feeder_id_feeder_session"),
        "trips",
        ["vehicle_id", "feeder_id", "feeder_session"],
        unique=False,
    )
    op.create_index(op.f("ix_trips_live_last_sample_at"), "trips", ["live", "last_sample_at"], unique=False)
    op.create_table(
        "stream_samples",
        sa.Column("vehicle_id", sa.Integer(), nullable=False),
        sa.Column("feeder_id", sa.String(length=64), nullable=False),
        sa.Column("seq", sa.BigInteger(), nullable=False),
        sa.Column("session", sa.BigInteger(), nullable=False),
        sa.Column("unix_s", sa.Float(), nullable=False),
        sa.Column("data", sa.JSON(), nullable=False),
        sa.Column("trip_id", sa.Integer(), nullable=True),
        sa.ForeignKeyConstraint(
            ["trip_id"], ["trips.id"], name=op.f("fk_stream_samples_trip_id_trips"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["vehicle_id"],
            ["vehicles.id"],
            name=op.f("fk_stream_samples_vehicle_id_vehicles"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("vehicle_id", "feeder_id", "seq", name=op.f("pk_stream_samples")),
    )
    op.create_index(
        op.f("ix_stream_samples_trip_id_unix_s"), "stream_samples", ["trip_id", "unix_s"], unique=False
    )
    op.create_table(
        "live_events",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("fleet_id", sa.Integer(), nullable=False),
        sa.Column("vehicle_id", sa.Integer(), nullable=False),
        sa.Column("trip_id", sa.Integer(), nullable=False),
        sa.Column("driver_id", sa.Integer(), nullable=True),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("data", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["fleet_id"], ["fleets.id"], name=op.f("fk_live_events_fleet_id_fleets"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["trip_id"], ["trips.id"], name=op.f("fk_live_events_trip_id_trips"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["vehicle_id"],
            ["vehicles.id"],
            name=op.f("fk_live_events_vehicle_id_vehicles"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_live_events")),
    )
    op.create_index(op.f("ix_live_events_fleet_id_id"), "live_events", ["fleet_id", "id"], unique=False)
    op.create_index(op.f("ix_live_events_trip_id"), "live_events", ["trip_id"], unique=False)
    op.create_index(op.f("ix_live_events_created_at"), "live_events", ["created_at"], unique=False)


def downgrade() -> None:
    op.drop_index(op.f("ix_live_events_created_at"), table_name="live_events")
    op.drop_index(op.f("ix_live_events_trip_id"), table_name="live_events")
    op.drop_index(op.f("ix_live_events_fleet_id_id"), table_name="live_events")
    op.drop_table("live_events")
    op.drop_index(op.f("ix_stream_samples_trip_id_unix_s"), table_name="stream_samples")
    op.drop_table("stream_samples")
    op.drop_index(op.f("ix_trips_live_last_sample_at"), table_name="trips")
    op.drop_index(op.f("ix_trips_vehicle_id_feeder_id_feeder_session"), table_name="trips")
    with op.batch_alter_table("trips") as batch:
        for name in reversed(_TRIP_COLUMNS):
            batch.drop_column(name)
