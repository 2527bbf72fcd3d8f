"""The trip totals and data-quality grade the scoring job stores on the trip row, on a real Car Scanner drive.

The stored totals are checked against sums over the stored minute rows written out here (not the service's
helper), and the grade against :func:`app.engine.quality.assess_quality` run here on the same file; re-scoring
with other thresholds replaces both, and the backfill of a trip scored before migration 0005 gives it the same
figures again from its minute rows.
"""

from __future__ import annotations

import math
from collections import Counter

import pytest
from sqlalchemy import select, update

from app.blobstore import BlobStore
from app.db import unit_of_work
from app.engine.eco_driver import ScoreConfig
from app.engine.quality import assess_quality
from app.ingest import read_trace
from app.models import Driver, MinuteScore, Trip, Vehicle
from app.services.quality import stored_trip_grader
from app.services.scoring import score_stored_trip
from app.services.trip_totals import backfill_trip_totals
from app.services.trips import Storage, accept_upload
from tests.samples import SAMPLES

CS1 = SAMPLES / "carscanner-volvo-v40" / "2019-03-06 07-14-35.csv"  # 26 min, 34 km: all four leaves
TOTAL_COLUMNS = (
    "minutes_green",
    "minutes_yellow",
    "minutes_red",
    "minutes_unscored",
    "scored_fuel_l",
    "scored_eco_l",
    "saved_l",
    "scored_distance_km",
)


@pytest.fixture
def storage(settings) -> Storage:
    return Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)


def _upload(session_factory, storage, tenant) -> int:
    with unit_of_work(session_factory) as session:
        car = session.get(Vehicle, tenant.vehicle_id)
        driver = session.get(Driver, tenant.driver_id)
        return accept_upload(
            session, storage, vehicle=car, data=CS1.read_bytes(), filename=CS1.name, driver=driver
        ).trip.id


def _score(session_factory, storage, trip_id: int, config: ScoreConfig | None = None) -> None:
    with unit_of_work(session_factory) as session:
        score_stored_trip(session, storage, trip_id, config)


def _stored(session_factory, trip_id: int) -> tuple[dict, list[MinuteScore], Trip]:
    with session_factory() as session:
        trip = session.get(Trip, trip_id)
        rows = list(session.scalars(select(MinuteScore).where(MinuteScore.trip_id == trip_id)))
        session.expunge_all()
    return {c: getattr(trip, c) for c in TOTAL_COLUMNS}, rows, trip


def _sums(rows: list[MinuteScore]) -> dict:
    """The totals written out independently from the stored minute rows."""
    leaves = Counter(r.leaf for r in rows)
    scored = [r for r in rows if r.leaf in ("green", "yellow", "red")]
    return {
        "minutes_green": leaves["green"],
        "minutes_yellow": leaves["yellow"],
        "minutes_red": leaves["red"],
        "minutes_unscored": leaves["unscored"],
        "scored_fuel_l": math.fsum(r.observed_l for r in scored),
        "scored_eco_l": math.fsum(r.eco_l for r in scored),
        "saved_l": math.fsum(max(r.observed_l - r.eco_l, 0.0) for r in scored),
        "scored_distance_km": math.fsum(r.explanation["distance_m"] for r in scored) / 1000.0,
    }


def _assert_totals(stored: dict, want: dict) -> None:
    for column in TOTAL_COLUMNS[:4]:
        assert stored[column] == want[column], column
    for column in TOTAL_COLUMNS[4:]:
        assert stored[column] == pytest.approx(want[column], rel=1e-12), column


def _engine_quality():
    trace = read_trace(CS1)
    return assess_quality(
        trace.data,
        fuel_source=trace.meta.fuel_source,
        source_rate_hz={k: v["rate_hz"] for k, v in trace.meta.signals.items()},
        segments=[(s.t_start_s, s.t_end_s) for s in trace.meta.segments],
        vehicle_class="car",
    )


def test_scoring_stores_the_minutes_totals_and_grade_and_rescoring_replaces_them(
    session_factory, storage, tenant
) -> None:
    trip_id = _upload(session_factory, storage, tenant)
    stored, rows, trip = _stored(session_factory, trip_id)
    assert stored["scored_fuel_l"] is None and trip.quality_grade is None  # queued: nothing yet
    _score(session_factory, storage, trip_id)
    stored, rows, trip = _stored(session_factory, trip_id)
    want = _sums(rows)
    assert all(want[c] > 0 for c in TOTAL_COLUMNS[:4])  # every leaf occurs, unscored minutes included
    assert want["saved_l"] > want["scored_fuel_l"] - want["scored_eco_l"]  # some minutes beat the eco-driver
    _assert_totals(stored, want)
    # the grade is the engine's on the same drive (A: OBD fuel rate, speed, RPM and pedal, no fault), with
    # its reasons and per-signal figures, and the unscored minutes explained
    engine = _engine_quality()
    assert trip.quality_grade == engine.grade == "A"
    assert trip.quality["grade"] == "A" and trip.quality["reasons"] == list(engine.reasons)
    assert set(trip.quality["signals"]) == set(engine.signals)
    assert trip.quality["signals"]["fuel_rate_lps"]["rate_hz"] == pytest.approx(
        engine.signals["fuel_rate_lps"].rate_hz, rel=1e-9
    )
    unscored = sorted(r.minute_index for r in rows if r.leaf == "unscored")
    assert [m["index"] for m in trip.quality["unscored"]] == unscored

    # re-scoring with other leaf thresholds replaces the minutes and with them the totals (a stale value set
    # here is overwritten); the litres stay those of the same minutes
    with unit_of_work(session_factory) as session:
        session.execute(update(Trip).where(Trip.id == trip_id).values(scored_fuel_l=999.0, quality_grade="D"))
    _score(session_factory, storage, trip_id, ScoreConfig(green_below=1.3, red_above=1.8))
    again, rows_again, trip = _stored(session_factory, trip_id)
    assert len(rows_again) == len(rows)
    want_again = _sums(rows_again)
    _assert_totals(again, want_again)
    assert want_again["minutes_green"] > want["minutes_green"]
    assert again["scored_fuel_l"] == pytest.approx(stored["scored_fuel_l"], rel=1e-12)
    assert trip.quality_grade == "A"


def test_backfill_gives_a_trip_scored_before_0005_the_same_totals_and_grade(
    session_factory, storage, tenant
) -> None:
    trip_id = _upload(session_factory, storage, tenant)
    _score(session_factory, storage, trip_id)
    scored, _, trip = _stored(session_factory, trip_id)
    grade, report = trip.quality_grade, trip.quality
    unscored_trip = _upload_other(session_factory, storage, tenant)  # queued: no minutes, nothing to fill
    # what migration 0005 leaves on a trip scored before it: zero counts, NULL litres and grade
    with unit_of_work(session_factory) as session:
        session.execute(
            update(Trip)
            .where(Trip.id == trip_id)
            .values(
                minutes_green=0,
                minutes_yellow=0,
                minutes_red=0,
                minutes_unscored=0,
                scored_fuel_l=None,
                scored_eco_l=None,
                saved_l=None,
                scored_distance_km=None,
                quality_grade=None,
                quality=None,
            )
        )
    with unit_of_work(session_factory) as session:
        result = backfill_trip_totals(session, batch=1, quality=stored_trip_grader(storage))
    assert (result.totals, result.quality, result.quality_skipped) == (1, 1, [])
    stored, rows, trip = _stored(session_factory, trip_id)
    _assert_totals(stored, _sums(rows))
    _assert_totals(stored, scored)
    assert trip.quality_grade == grade and trip.quality["reasons"] == report["reasons"]
    assert trip.quality["unscored"] == report["unscored"]  # the stored minutes give what scoring gave
    with session_factory() as session:
        assert session.get(Trip, unscored_trip).scored_fuel_l is None
    with unit_of_work(session_factory) as session:  # idempotent
        assert backfill_trip_totals(session, quality=stored_trip_grader(storage)).totals == 0


def _upload_other(session_factory, storage, tenant) -> int:
    data = (SAMPLES / "carscanner-volvo-v40" / "2019-03-22 07-20-09.csv").read_bytes()
    with unit_of_work(session_factory) as session:
        car = session.get(Vehicle, tenant.vehicle_id)
        return accept_upload(session, storage, vehicle=car, data=data, filename="short.csv").trip.id
