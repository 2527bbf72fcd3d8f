"""Drivers' per-trip fuel statistics in their own table instead of the ``trips`` map of driver_stats.stats.

Upgrade creates ``driver_trip_stats`` and moves every ``driver_stats.stats["trips"]`` entry into a row
(``stats`` = {crossprod, n, sum_log_w, columns}); entries whose trip no longer exists are dropped and the
total is then the sum of the moved shares. Downgrade rebuilds the map from the rows and drops the table.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-13
"""

from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# the tables as this revision knows them (the data migration must not follow later model changes)
_driver_stats = sa.table(
    "driver_stats",
    sa.column("id", sa.Integer()),
    sa.column("driver_id", sa.Integer()),
    sa.column("fuel_model_id", sa.Integer()),
    sa.column("stats", sa.JSON()),
    sa.column("n", sa.Integer()),
)
_trips = sa.table("trips", sa.column("id", sa.Integer()))
_driver_trip_stats = sa.table(
    "driver_trip_stats",
    sa.column("driver_id", sa.Integer()),
    sa.column("fuel_model_id", sa.Integer()),
    sa.column("trip_id", sa.Integer()),
    sa.column("stats", sa.JSON()),
    sa.column("n", sa.Integer()),
    sa.column("created_at", sa.DateTime(timezone=True)),
    sa.column("updated_at", sa.DateTime(timezone=True)),
)

_SHARE_KEYS = ("crossprod", "n", "sum_log_w")


def _sum_shares(shares: list[dict[str, Any]], k: int) -> dict[str, Any]:
    """The sum of trip shares in trip-id order, as the service summed them (zeros when there are none)."""
    crossprod = [[0.0] * k for _ in range(k)]
    n, sum_log_w = 0, 0.0
    for share in shares:
        crossprod = [[a + float(b) for a, b in zip(ra, rb)] for ra, rb in zip(crossprod, share["crossprod"])]
        n += int(share["n"])
        sum_log_w += float(share.get("sum_log_w", 0.0))
    return {"crossprod": crossprod, "n": n, "sum_log_w": sum_log_w}


def upgrade() -> None:
    op.create_table(
        "driver_trip_stats",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("driver_id", sa.Integer(), nullable=False),
        sa.Column("fuel_model_id", sa.Integer(), nullable=False),
        sa.Column("trip_id", sa.Integer(), nullable=False),
        sa.Column("stats", sa.JSON(), nullable=False),
        sa.Column("n", sa.Integer(), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["driver_id"],
            ["drivers.id"],
            name=op.f("fk_driver_trip_stats_driver_id_drivers"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["fuel_model_id"],
            ["fuel_models.id"],
            name=op.f("fk_driver_trip_stats_fuel_model_id_fuel_models"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["trip_id"], ["trips.id"], name=op.f("fk_driver_trip_stats_trip_id_trips"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_driver_trip_stats")),
        sa.UniqueConstraint(
            "driver_id",
            "fuel_model_id",
            "trip_id",
            name=op.f("uq_driver_trip_stats_driver_id_fuel_model_id_trip_id"),
        ),
    )
    op.create_index(
        op.f("ix_driver_trip_stats_fuel_model_id"), "driver_trip_stats", ["fuel_model_id"], unique=False
    )
    op.create_index(op.f("ix_driver_trip_stats_trip_id"), "driver_trip_stats", ["trip_id"], unique=False)

    conn = op.get_bind()
    now = datetime.now(UTC)
    rows = conn.execute(sa.select(_driver_stats)).mappings().all()
    for row in rows:
        stats = dict(row["stats"] or {})
        if "trips" not in stats:
            continue
        trips = stats.pop("trips") or {}
        wanted = sorted(int(k) for k in trips)
        existing = (
            set(conn.scalars(sa.select(_trips.c.id).where(_trips.c.id.in_(wanted)))) if wanted else set()
        )
        columns = list(stats.get("columns") or ())
        kept = [t for t in wanted if t in existing]
        shares = [
            {
                "crossprod": trips[str(t)]["crossprod"],
                "n": int(trips[str(t)]["n"]),
                "sum_log_w": float(trips[str(t)].get("sum_log_w", 0.0)),
            }
            for t in kept
        ]
        moved = [
            {
                "driver_id": row["driver_id"],
                "fuel_model_id": row["fuel_model_id"],
                "trip_id": t,
                "stats": {**share, "columns": columns},
                "n": share["n"],
                "created_at": now,
                "updated_at": now,
            }
            for t, share in zip(kept, shares, strict=True)
        ]
        if moved:
            conn.execute(sa.insert(_driver_trip_stats), moved)
        n = row["n"]
        if len(kept) < len(wanted):
            # shares of deleted trips were still in the total: it becomes the sum of the kept shares
            stats.update(_sum_shares(shares, len(columns)))
            n = stats["n"]
        conn.execute(sa.update(_driver_stats).where(_driver_stats.c.id == row["id"]).values(stats=stats, n=n))


def downgrade() -> None:
    conn = op.get_bind()
    for row in conn.execute(sa.select(_driver_stats)).mappings().all():
        stats = dict(row["stats"] or {})
        shares = conn.execute(
            sa.select(_driver_trip_stats.c.trip_id, _driver_trip_stats.c.stats)
            .where(
                _driver_trip_stats.c.driver_id == row["driver_id"],
                _driver_trip_stats.c.fuel_model_id == row["fuel_model_id"],
            )
            .order_by(_driver_trip_stats.c.trip_id)
        ).all()
        columns = list(stats.get("columns") or ())
        stats["trips"] = {
            str(trip_id): {key: share[key] for key in _SHARE_KEYS if key in share}
            for trip_id, share in shares
            if list(share.get("columns") or ()) == columns
        }
        conn.execute(sa.update(_driver_stats).where(_driver_stats.c.id == row["id"]).values(stats=stats))
    op.drop_index(op.f("ix_driver_trip_stats_trip_id"), table_name="driver_trip_stats")
    op.drop_index(op.f("ix_driver_trip_stats_fuel_model_id"), table_name="driver_trip_stats")
    op.drop_table("driver_trip_stats")
