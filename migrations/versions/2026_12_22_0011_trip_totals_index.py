"""The fleet reads from indexes: ``ix_trips_fleet_id_started_at`` widened to cover the overview
(``ix_trips_fleet_id_started_at_totals``), and ``ix_trips_fleet_id_max_excess_l`` for the worst minutes.

The fleet overview (``app.services.reports.grouped_totals``) and the week's worst minutes
(``app.services.minute_reports.worst_minutes``) read, of every trip in a fleet's date range, only its keys and
stored totals — but a trip row is wide (its signals, segments and data-quality JSON: ~2 KB a trip), so those
reads went through the whole table: on PostgreSQL a sequential scan of 59 MB for 30,000 trips (85 ms; a table
that size is scanned through a small ring buffer, so it stays out of shared buffers), on SQLite a page per row
or two. An index whose columns are everything those statements read answers them from the index alone
(PostgreSQL: index-only scan of 3.6 MB; SQLite: covering index): the key of the old index (``fleet_id``,
``started_at``) is its prefix, so it replaces it. The stream's per-batch UPDATE of a live trip
(``samples_received``, ``last_sample_*``, ``duration_s``) writes none of its columns.

The worst minutes look for the trips of the week with the largest ``max_excess_l`` (the 10th largest, then
the trips at or above it): ``ix_trips_fleet_id_max_excess_l`` reads them largest first instead of every trip of
the range (PostgreSQL: 9 ms → 0.2 ms for the threshold; the fleet page's worst minutes on SQLite 85 → 49 ms).

An index-only scan reads the table for every row on a page not marked all-visible, i.e. written since the last
vacuum; the scoring job writes each new trip's totals, so the newest trips — the ones the dashboard shows — are
on such pages until autovacuum runs, by default once 20 % of the table changed (for a fleet with a year of
trips, its last 73 days). Measured on the bench fleet (the overview's statement, PostgreSQL's CPU per run):
54 ms vacuumed; 62–65 ms with the newest 20 % of the trips updated since (12,000 heap fetches); with 30 % and
fresh statistics PostgreSQL chose the sequential scan again, 83–92 ms. So on PostgreSQL autovacuum visits
``trips`` after every 1,000 updated or inserted rows (it skips the pages still all-visible: each run reads the
changed pages only).

Downgrade restores the old index and the default autovacuum settings.

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-22
"""

from collections.abc import Sequence

from alembic import op

revision: str = "0011"
down_revision: str | None = "0010"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

#: the columns of the index in ``app.models.trip`` at this revision
_COLUMNS = [
    "fleet_id",
    "started_at",
    "created_at",
    "driver_id",
    "vehicle_id",
    "minutes_green",
    "minutes_yellow",
    "minutes_red",
    "minutes_unscored",
    "scored_fuel_l",
    "scored_eco_l",
    "saved_l",
    "scored_distance_km",
    "max_excess_l",
    "id",
]


#: the worst minutes' trips, largest worst minute first, with what their filters read
_EXCESS_COLUMNS = ["fleet_id", "max_excess_l", "started_at", "created_at", "driver_id", "vehicle_id", "id"]


#: PostgreSQL: vacuum ``trips`` after every 1,000 updated or inserted rows, not 20 % of the table
_AUTOVACUUM = {
    "autovacuum_vacuum_scale_factor": "0",
    "autovacuum_vacuum_threshold": "1000",
    "autovacuum_vacuum_insert_scale_factor": "0",
    "autovacuum_vacuum_insert_threshold": "1000",
}


def _postgresql() -> bool:
    return op.get_bind().dialect.name == "postgresql"


def upgrade() -> None:
    op.create_index("ix_trips_fleet_id_started_at_totals", "trips", _COLUMNS, unique=False)
    op.drop_index("ix_trips_fleet_id_started_at", table_name="trips")
    op.create_index("ix_trips_fleet_id_max_excess_l", "trips", _EXCESS_COLUMNS, unique=False)
    if _postgresql():
        options = ", ".join(f"{k} = {v}" for k, v in _AUTOVACUUM.items())
        op.execute(f"ALTER TABLE trips SET ({options})")


def downgrade() -> None:
    if _postgresql():
        op.execute(f"ALTER TABLE trips RESET ({', '.join(_AUTOVACUUM)})")
    op.drop_index("ix_trips_fleet_id_max_excess_l", table_name="trips")
    op.create_index("ix_trips_fleet_id_started_at", "trips", ["fleet_id", "started_at"], unique=False)
    op.drop_index("ix_trips_fleet_id_started_at_totals", table_name="trips")
