"""The data-quality grade in the read API: on a trip (GET /api/v1/trips/{id}) and summed per vehicle
(GET /api/v1/vehicles/{id}/quality); and a deleted trip's stored totals leave the overview with it."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest
from sqlalchemy import update

from app.db import unit_of_work
from app.engine.quality import assess_quality
from app.ingest import read_trace
from app.models import Trip
from tests.api.report_helpers import M, add_trip, score, upload, upload_and_score
from tests.samples import SAMPLES

CS1 = SAMPLES / "carscanner-volvo-v40" / "2019-03-06 07-14-35.csv"


def test_trip_shows_the_grade_the_engine_gives_with_its_reasons(client, session_factory, settings, tenant):
    trace = read_trace(CS1)
    engine = assess_quality(
        trace.data,
        fuel_source=trace.meta.fuel_source,
        source_rate_hz={k: v["rate_hz"] for k, v in trace.meta.signals.items()},
        segments=[(s.t_start_s, s.t_end_s) for s in trace.meta.segments],
    )
    queued = upload(client, tenant, CS1.name, CS1.read_bytes(), who="vehicle")
    body = client.get(f"/api/v1/trips/{queued}", headers=tenant.auth("viewer")).json()
    assert body["quality_grade"] is None and body["quality"] is None  # graded when scored

    score(session_factory, settings, queued)
    body = client.get(f"/api/v1/trips/{queued}", headers=tenant.auth("viewer")).json()
    assert body["quality_grade"] == engine.grade == "A"
    quality = body["quality"]
    assert quality["grade"] == "A" and quality["reasons"] == [] and quality["findings"] == []
    assert quality["signals"]["speed_mps"]["coverage"] == pytest.approx(
        engine.signals["speed_mps"].coverage, rel=1e-12
    )
    assert quality["signals"]["fuel_rate_lps"]["resolution"] == pytest.approx(0.05 / 3600, rel=1e-3)
    assert any("no GPS speed" in u for u in quality["unchecked"])
    minutes = client.get(f"/api/v1/trips/{queued}/minutes", headers=tenant.auth("viewer")).json()["items"]
    assert [m["index"] for m in quality["unscored"]] == [
        m["minute_index"] for m in minutes if m["leaf"] == "unscored"
    ]

    # the same drive with the RPM gone and the pedal covering half the time: B, for the stated reasons
    trip_id = upload_and_score(
        client, session_factory, settings, tenant, "degraded.csv", _degraded_csv(trace), who="vehicle"
    )
    degraded = client.get(f"/api/v1/trips/{trip_id}", headers=tenant.auth("viewer")).json()
    want = assess_quality(
        read_trace(_degraded_csv(trace), "degraded.csv").data,
        fuel_source="obd_rate",
        source_rate_hz={k: v["rate_hz"] for k, v in degraded["signals"].items()},
        segments=[(s["t_start_s"], s["t_end_s"]) for s in degraded["segments"]],
    )
    assert degraded["quality_grade"] == want.grade == "B"
    assert degraded["quality"]["reasons"] == list(want.reasons)
    assert {(f["check"], f["signal"]) for f in degraded["quality"]["findings"]} == {
        ("missing", "rpm"),
        ("coverage", "gas_pedal_pct"),
    }
    listed = client.get("/api/v1/trips", headers=tenant.auth("viewer")).json()["items"]
    assert {t["id"]: t["quality_grade"] for t in listed} == {queued: "A", trip_id: "B"}
    # the list gives the grade's reasons, not the whole report (GET /api/v1/trips/{id} has it); else the same trip
    assert {t["id"]: t["quality_reasons"] for t in listed} == {
        queued: [],
        trip_id: degraded["quality"]["reasons"],
    }
    for item in listed:
        alone = client.get(f"/api/v1/trips/{item['id']}", headers=tenant.auth("viewer")).json()
        assert "quality" not in item and item.keys() - {"quality_reasons"} == alone.keys() - {"quality"}
        assert {k: item[k] for k in alone.keys() - {"quality"}} == {
            k: alone[k] for k in alone.keys() - {"quality"}
        }


def _degraded_csv(trace) -> bytes:
    """The first ten minutes of the drive as a canonical CSV without RPM and with the pedal missing from
    every other minute."""
    data = trace.data.loc[:600.0].drop(columns=["rpm"]).copy()
    minute = (data.index.to_numpy() // 60).astype(int)
    data.loc[minute % 2 == 1, "gas_pedal_pct"] = float("nan")
    out = data.reset_index()
    return out.to_csv(index=False).encode()


def _grade(session_factory, trip_id: int, grade: str, findings: list[tuple[str, str, str | None]]) -> None:
    """Give a hand-built trip a stored grade with findings (grade, check, signal), as the scoring job does."""
    report = {
        "grade": grade,
        "reasons": [f"{g}: {check} of {signal}" for g, check, signal in findings],
        "findings": [
            {"grade": g, "check": check, "signal": signal, "text": f"{check} of {signal} (trip {trip_id})"}
            for g, check, signal in findings
        ],
    }
    with unit_of_work(session_factory) as session:
        session.execute(update(Trip).where(Trip.id == trip_id).values(quality_grade=grade, quality=report))


def test_vehicle_quality_counts_grades_and_common_findings(client, session_factory, tenant, other_tenant):
    van, car = tenant.vehicle_id, tenant.other_vehicle_id

    def trip(day: int, *, vehicle=van, driver=tenant.driver_id) -> int:
        return add_trip(
            session_factory,
            tenant,
            vehicle_id=vehicle,
            driver_id=driver,
            started_at=datetime(2026, 3, day, 8, tzinfo=UTC),
            minutes=[M("green", 0.1, 0.1)],
        )

    t = [trip(d) for d in (2, 3, 4, 5, 6)]
    other_driver = trip(7, driver=tenant.other_driver_id)
    ungraded = trip(8)
    in_car = trip(9, vehicle=car)
    _grade(session_factory, t[0], "A", [])
    _grade(session_factory, t[1], "B", [("B", "missing", "rpm")])
    _grade(session_factory, t[2], "B", [("B", "missing", "rpm"), ("B", "speed_vs_gps", "speed_mps")])
    _grade(
        session_factory,
        t[3],
        "C",
        [("C", "coverage", "fuel_rate_lps"), ("B", "missing", "rpm"), ("B", "speed_vs_gps", "speed_mps")],
    )
    _grade(session_factory, t[4], "D", [("D", "coverage", "fuel_rate_lps")])
    _grade(session_factory, other_driver, "C", [("C", "coverage", "fuel_rate_lps")])
    _grade(session_factory, in_car, "D", [("D", "missing", None)])
    assert ungraded

    r = client.get(f"/api/v1/vehicles/{van}/quality", headers=tenant.auth("viewer"))
    assert r.status_code == 200, r.text
    body = r.json()
    assert (body["vehicle_id"], body["trips"], body["ungraded"]) == (van, 7, 1)
    assert body["grades"] == {"A": 1, "B": 2, "C": 2, "D": 1}
    found = [(f["check"], f["signal"], f["grade"], f["trips"]) for f in body["findings"]]
    # by trips, then severity: rpm missing on 3 trips, fuel coverage on 3 (worst D) first
    assert found == [
        ("coverage", "fuel_rate_lps", "D", 3),
        ("missing", "rpm", "B", 3),
        ("speed_vs_gps", "speed_mps", "B", 2),
    ]
    assert body["findings"][0]["example"] == f"coverage of fuel_rate_lps (trip {other_driver})"  # the latest

    # the date range, the driver's own trips only, another fleet's vehicle 404
    march_5 = client.get(
        f"/api/v1/vehicles/{van}/quality",
        params={"from": "2026-03-05T00:00:00Z", "to": "2026-03-08T00:00:00Z"},
        headers=tenant.auth("manager"),
    ).json()
    assert march_5["grades"] == {"A": 0, "B": 0, "C": 2, "D": 1} and march_5["trips"] == 3
    mine = client.get(f"/api/v1/vehicles/{van}/quality", headers=tenant.auth("driver")).json()
    assert mine["trips"] == 6 and mine["grades"]["C"] == 1
    assert client.get(f"/api/v1/vehicles/{car}/quality", headers=tenant.auth("vehicle")).status_code == 404
    r = client.get(f"/api/v1/vehicles/{van}/quality", headers=other_tenant.auth("admin"))
    assert r.status_code == 404 and r.json()["code"] == "not-found"
    naive = client.get(
        f"/api/v1/vehicles/{van}/quality", params={"from": "2026-03-01"}, headers=tenant.auth("viewer")
    )
    assert naive.status_code == 422


def test_a_deleted_trip_leaves_the_overview_with_its_totals(client, session_factory, tenant) -> None:
    kept, gone = (
        add_trip(
            session_factory,
            tenant,
            vehicle_id=tenant.vehicle_id,
            driver_id=tenant.driver_id,
            started_at=datetime(2026, 3, 2, hour, tzinfo=UTC),
            minutes=minutes,
        )
        for hour, minutes in ((8, [M("green", 0.1, 0.09)]), (9, [M("red", 0.3, 0.1), M("unscored")]))
    )
    before = client.get("/api/v1/fleet/overview", headers=tenant.auth("viewer")).json()["totals"]
    assert (before["trips"], before["green"], before["red"], before["unscored"]) == (2, 1, 1, 1)
    assert before["saved_l"] == pytest.approx(0.01 + 0.2)
    assert client.delete(f"/api/v1/trips/{gone}", headers=tenant.auth("admin")).status_code == 204
    after = client.get("/api/v1/fleet/overview", headers=tenant.auth("viewer")).json()["totals"]
    assert (after["trips"], after["green"], after["red"], after["unscored"]) == (1, 1, 0, 0)
    assert after["fuel_l"] == pytest.approx(0.1) and after["saved_l"] == pytest.approx(0.01)
    assert kept
