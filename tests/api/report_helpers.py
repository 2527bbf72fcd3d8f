"""Helpers of the read-API tests: trips scored through the real pipeline, and hand-built trips with known minutes."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import select

from app.blobstore import BlobStore
from app.db import unit_of_work
from app.models import MinuteScore, Trip
from app.services.scoring import score_stored_trip
from app.services.trip_totals import write_trip_totals
from app.services.trips import Storage


def storage_of(settings) -> Storage:
    return Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)


def upload(client, tenant, name: str, data: bytes, *, who: str = "vehicle", **form) -> int:
    """POST the file as ``who`` with the form fields ``form``; returns the trip id."""
    fields = {k: str(v) for k, v in form.items() if v is not None}
    r = client.post("/api/v1/trips", files={"file": (name, data)}, data=fields, headers=tenant.auth(who))
    assert r.status_code == 202, r.text
    return r.json()["id"]


def score(session_factory, settings, trip_id: int) -> None:
    """Score the stored trip inline (what the job does), committing the results."""
    with unit_of_work(session_factory) as session:
        score_stored_trip(session, storage_of(settings), trip_id)


def upload_and_score(client, session_factory, settings, tenant, name: str, data: bytes, **kw) -> int:
    trip_id = upload(client, tenant, name, data, **kw)
    score(session_factory, settings, trip_id)
    return trip_id


def minute_rows(session_factory, trip_id: int) -> list[MinuteScore]:
    with session_factory() as session:
        return list(
            session.scalars(
                select(MinuteScore).where(MinuteScore.trip_id == trip_id).order_by(MinuteScore.minute_index)
            )
        )


@dataclass(frozen=True)
class M:
    """A hand-made minute: leaf, litres of the driver and the eco-driver [l], distance [m], reasons."""

    leaf: str
    observed_l: float | None = None
    eco_l: float | None = None
    distance_m: float = 1000.0
    reasons: tuple[tuple[str, float], ...] = ()


_counter = [0]


def add_trip(
    session_factory, tenant, *, vehicle_id: int, driver_id: int | None, started_at: datetime, minutes
) -> int:
    """A scored trip row with the given minute rows and their totals (no trace behind it); committed; returns
    its id."""
    _counter[0] += 1
    with unit_of_work(session_factory) as session:
        trip = Trip(
            fleet_id=tenant.fleet_id,
            vehicle_id=vehicle_id,
            driver_id=driver_id,
            status="scored",
            source_format="csv",
            filename="hand.csv",
            blob_sha256=f"{_counter[0]:064x}",
            size_bytes=1,
            started_at=started_at,
            duration_s=60.0 * len(minutes),
        )
        session.add(trip)
        session.flush()
        rows = []
        for i, m in enumerate(minutes):
            ratio = m.observed_l / m.eco_l if m.observed_l is not None and m.eco_l else None
            rows.append(
                MinuteScore(
                    trip_id=trip.id,
                    minute_index=i,
                    t_start_s=60.0 * i,
                    observed_l=m.observed_l,
                    eco_l=m.eco_l,
                    ratio=ratio,
                    model_ratio=ratio,
                    leaf=m.leaf,
                    reason="sensor gaps" if m.leaf == "unscored" else None,
                    explanation={
                        "reasons": [{"message": msg, "litres": litres} for msg, litres in m.reasons],
                        "distance_m": m.distance_m,
                        "mean_speed_kmh": m.distance_m * 3.6 / 60.0,
                    },
                )
            )
        session.add_all(rows)
        write_trip_totals(trip, rows)  # what the scoring job stores with the minutes
        return trip.id
