"""``ecoleaf backfill-trip-totals``: trips scored before migration 0005 (minute rows, NULL totals and grade) get the
totals of their minute rows and a grade from their stored trace; a trip whose trace is gone is listed; a second
run does nothing."""

from __future__ import annotations

import json
import math

import pytest
from sqlalchemy import select, update

from app.blobstore import BlobStore
from app.cli import main
from app.config import get_settings
from app.db import make_engine, make_session_factory, unit_of_work
from app.models import MinuteScore, Trip
from app.services import tenancy, trips
from app.services.scoring import score_stored_trip
from tests.samples import SAMPLES

CS2 = SAMPLES / "carscanner-volvo-v40" / "2019-03-22 07-20-09.csv"  # 2 minutes


def test_backfill_trip_totals_command(cli_env, capsys) -> None:
    assert main(["migrate", "--json"]) == 0
    settings = get_settings()
    engine = make_engine(settings.sqlalchemy_url)
    factory = make_session_factory(engine)
    storage = trips.Storage(blobs=BlobStore(settings.blob_dir), trace_dir=settings.trace_dir)
    try:
        with unit_of_work(factory) as session:
            fleet = tenancy.create_fleet(session, "Old fleet")
            van = tenancy.create_vehicle(session, fleet, "van")
            kept = trips.accept_upload(session, storage, vehicle=van, data=CS2.read_bytes(), filename="a.csv")
            lost = trips.accept_upload(
                session, storage, vehicle=van, data=CS2.read_bytes() + b"\n", filename="b.csv"
            )
            ids = kept.trip.id, lost.trip.id
        for trip_id in ids:
            with unit_of_work(factory) as session:
                score_stored_trip(session, storage, trip_id)
        with factory() as session:
            want = {tid: _columns(session.get(Trip, tid)) for tid in ids}
            grade = session.get(Trip, ids[0]).quality_grade
        # as migration 0005 leaves trips scored before it; the second one's trace and blob are gone too
        with unit_of_work(factory) as session:
            session.execute(
                update(Trip)
                .where(Trip.id.in_(ids))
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
            sha = session.get(Trip, ids[1]).blob_sha256
        storage.trace_path(ids[1]).unlink()
        storage.blobs.delete(sha)
        capsys.readouterr()

        assert main(["backfill-trip-totals", "--json", "--batch", "1"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert (out["totals"], out["quality"]) == (2, 1)
        assert [s["trip_id"] for s in out["quality_skipped"]] == [ids[1]]
        assert "no longer stored" in out["quality_skipped"][0]["reason"]
        with factory() as session:
            for tid in ids:
                trip = session.get(Trip, tid)
                rows = session.scalars(select(MinuteScore).where(MinuteScore.trip_id == tid)).all()
                got = _columns(trip)
                assert got == pytest.approx(want[tid], rel=1e-12)
                scored = [r for r in rows if r.leaf != "unscored"]
                assert got[4] == pytest.approx(math.fsum(r.observed_l for r in scored), rel=1e-12)
            assert session.get(Trip, ids[0]).quality_grade == grade == "A"
            assert session.get(Trip, ids[1]).quality_grade is None

        assert main(["backfill-trip-totals", "--no-quality"]) == 0
        assert capsys.readouterr().out.strip() == "0 trip(s) given their totals, 0 graded"
    finally:
        engine.dispose()
    with pytest.raises(SystemExit) as refused:
        main(["backfill-trip-totals", "--batch", "0"])
    assert refused.value.code == 2 and "--batch must be >= 1" in capsys.readouterr().err


def _columns(trip: Trip) -> tuple:
    return (
        trip.minutes_green,
        trip.minutes_yellow,
        trip.minutes_red,
        trip.minutes_unscored,
        trip.scored_fuel_l,
        trip.scored_eco_l,
        trip.saved_l,
        trip.scored_distance_km,
    )
