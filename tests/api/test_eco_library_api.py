"""The eco library through the API: entries with provenance, retire/restore, and what scoring then chooses."""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
import pytest

from app.db import unit_of_work
from app.engine import car_following
from app.engine.eco_library import EcoEntry, eco_beta_for
from app.engine.synth.traffic import make_trip, write_canonical_csv
from app.services import eco_library as eco_library_service
from tests.api.report_helpers import M, add_trip, minute_rows, score, upload_and_score


@pytest.fixture(scope="module")
def highway_csv(tmp_path_factory) -> bytes:
    trace, _ = make_trip("highway", 600.0, rng=np.random.default_rng(3))
    return write_canonical_csv(trace, tmp_path_factory.mktemp("hw") / "hw.csv").read_bytes()


def _entry(source: str, band: int = 2, ratio: float = 0.8) -> EcoEntry:
    beta = eco_beta_for(2.5, 2.0, k_gap_per_s2=0.08, k_speed_per_s=0.45)
    time_gap_s, standstill_gap_m = car_following.implied_equilibrium(beta)
    return EcoEntry(
        beta=tuple(beta),
        band=band,
        time_gap_s=time_gap_s,
        standstill_gap_m=standstill_gap_m,
        source=source,
        ratio=ratio,
        n_minutes=1,
    )


def _trip_with_candidates(session_factory, tenant, driver_id: int, entries: list[EcoEntry]) -> int:
    """A hand-made trip of the driver whose minutes 0, 1, … are stored as the library candidates ``entries``."""
    trip_id = add_trip(
        session_factory,
        tenant,
        vehicle_id=tenant.vehicle_id,
        driver_id=driver_id,
        started_at=datetime(2026, 3, 1, 9, tzinfo=UTC),
        minutes=[M("green", 0.08, 0.1)] * len(entries),
    )
    with unit_of_work(session_factory) as session:
        eco_library_service.replace_trip_candidates(
            session,
            fleet_id=tenant.fleet_id,
            vehicle_class="diesel_mpv",
            trip_id=trip_id,
            candidates=list(enumerate(entries)),
        )
    return trip_id


def _learned_source_trip(session_factory, tenant) -> tuple[int, str]:
    """Bob's trip with three minutes that beat the eco-driver in the 60-90 km/h band (the support a learned
    entry needs), stored as library candidates."""
    source = f"driver:{tenant.other_driver_id}"
    entries = [_entry(source, ratio=0.78 + 0.01 * i) for i in range(3)]
    return _trip_with_candidates(session_factory, tenant, tenant.other_driver_id, entries), source


def _eco_sources(session_factory, trip_id: int) -> list[str | None]:
    return [
        (r.explanation.get("eco_entry") or {}).get("source") for r in minute_rows(session_factory, trip_id)
    ]


def test_retired_entries_are_no_longer_chosen(
    client, session_factory, settings, tenant, other_tenant, highway_csv
) -> None:
    source_trip, source = _learned_source_trip(session_factory, tenant)
    trip_id = upload_and_score(
        client, session_factory, settings, tenant, "hw.csv", highway_csv, driver_id=tenant.driver_id
    )
    first = _eco_sources(session_factory, trip_id)
    first_eco = [r.eco_l for r in minute_rows(session_factory, trip_id)]
    assert source in first, first  # the learned entry beats the built-in default for this traffic

    r = client.get(
        "/api/v1/eco-library",
        params={"vehicle_class": "diesel_mpv", "speed_band": "60-90"},
        headers=tenant.auth("viewer"),
    )
    assert r.status_code == 200, r.text
    learned = [e for e in r.json()["items"] if e["source_trip_id"] == source_trip]
    assert [e["source_minute"] for e in learned] == [0, 1, 2]  # best ratio first
    assert [e["ratio"] for e in learned] == pytest.approx([0.78, 0.79, 0.80])
    e0 = learned[0]
    assert (e0["driver_id"], e0["source"], e0["retired"], e0["retired_at"]) == (
        tenant.other_driver_id,
        source,
        False,
        None,
    )
    assert e0["trip_started_at"].startswith("2026-03-01T09:00:00") and e0["minute_t_start_s"] == 0.0
    assert e0["time_gap_s"] == pytest.approx(2.5) and e0["standstill_gap_m"] == pytest.approx(2.0)
    assert e0["beta"] == pytest.approx(list(_entry(source).beta)) and e0["speed_band"] == "60-90"

    # roles: only admins and managers retire; another fleet's id is 404 like an unknown one
    for who in ("viewer", "driver", "vehicle"):
        assert (
            client.post(f"/api/v1/eco-library/{e0['id']}/retire", headers=tenant.auth(who)).status_code == 403
        )
    for path in (f"/api/v1/eco-library/{e0['id']}/retire", f"/api/v1/eco-library/{e0['id']}/restore"):
        r = client.post(path, headers=other_tenant.auth("admin"))
        assert r.status_code == 404 and r.json()["code"] == "not-found"
    assert client.post("/api/v1/eco-library/999999/retire", headers=tenant.auth("admin")).status_code == 404

    r = client.post(f"/api/v1/eco-library/{e0['id']}/retire", headers=tenant.auth("manager"))
    assert r.status_code == 200, r.text
    retired = r.json()
    assert retired["retired"] is True and retired["retired_at"] is not None
    assert retired["driver_id"] == tenant.other_driver_id and retired["source_minute"] == 0
    again = client.post(f"/api/v1/eco-library/{e0['id']}/retire", headers=tenant.auth("admin")).json()
    assert again["retired_at"] == retired["retired_at"]  # idempotent
    only = client.get("/api/v1/eco-library", params={"retired": "true"}, headers=tenant.auth("viewer")).json()
    assert [e["id"] for e in only["items"]] == [e0["id"]] and only["total"] == 1

    # two supporting minutes left (< 3): scoring falls back to the built-in default entries
    score(session_factory, settings, trip_id)
    after = _eco_sources(session_factory, trip_id)
    assert source not in after and set(after) <= {"default", None}
    assert [r.eco_l for r in minute_rows(session_factory, trip_id)] != first_eco

    r = client.post(f"/api/v1/eco-library/{e0['id']}/restore", headers=tenant.auth("admin"))
    assert r.status_code == 200 and r.json()["retired"] is False and r.json()["retired_at"] is None
    score(session_factory, settings, trip_id)
    assert _eco_sources(session_factory, trip_id) == first
    assert [r.eco_l for r in minute_rows(session_factory, trip_id)] == pytest.approx(first_eco, rel=1e-12)


def test_library_visibility(client, session_factory, settings, tenant, other_tenant) -> None:
    source_trip, _ = _learned_source_trip(session_factory, tenant)
    everyone = client.get("/api/v1/eco-library", headers=tenant.auth("admin")).json()
    assert everyone["total"] == 3
    # Bob's entries are not Ann's (driver user) nor the petrol car's (vehicle token); another fleet sees none
    assert client.get("/api/v1/eco-library", headers=tenant.auth("driver")).json() == {
        "items": [],
        "total": 0,
    }
    car = client.get("/api/v1/eco-library", headers=tenant.auth("other_vehicle")).json()
    assert car == {"items": [], "total": 0}
    van = client.get("/api/v1/eco-library", headers=tenant.auth("vehicle")).json()
    assert van["total"] == 3 and {e["source_trip_id"] for e in van["items"]} == {source_trip}
    assert client.get("/api/v1/eco-library", headers=other_tenant.auth("admin")).json()["total"] == 0
    page = client.get(
        "/api/v1/eco-library", params={"limit": 2, "offset": 2}, headers=tenant.auth("admin")
    ).json()
    assert page["total"] == 3 and [e["source_minute"] for e in page["items"]] == [2]


def test_an_entry_scoring_never_chooses_is_listed_as_not_used_and_why(
    client, session_factory, tenant
) -> None:
    """A stored minute whose time gap no ACC may keep (0.7 s < ISO 15622's 0.8 s) is listed, not usable, with
    the reason; a plausible one is usable; a retired one is not usable and says so by ``retired`` alone."""
    from tests.signin import BROWSER_ACCEPT, give_password, sign_in

    close = eco_beta_for(0.7, 2.0, k_gap_per_s2=0.8, k_speed_per_s=0.1)
    t_close, s_close = car_following.implied_equilibrium(close)
    tailgater = EcoEntry(
        beta=tuple(close), band=2, time_gap_s=t_close, standstill_gap_m=s_close, source="driver:x", ratio=0.9
    )
    _trip_with_candidates(
        session_factory, tenant, tenant.driver_id, [tailgater, _entry("driver:y"), _entry("driver:z")]
    )
    items = client.get("/api/v1/eco-library", headers=tenant.auth("viewer")).json()["items"]
    by_minute = {e["source_minute"]: e for e in items}
    assert by_minute[0]["time_gap_s"] == pytest.approx(0.7, abs=0.01)
    assert by_minute[0]["usable"] is False
    assert by_minute[0]["unusable_because"] == "its time gap 0.70 s is below the 0.8 s an ACC may keep"
    assert (by_minute[1]["usable"], by_minute[1]["unusable_because"]) == (True, None)
    retired = client.post(f"/api/v1/eco-library/{by_minute[2]['id']}/retire", headers=tenant.auth("manager"))
    assert retired.status_code == 200
    assert (retired.json()["usable"], retired.json()["unusable_because"]) == (False, None)
    # the page says the same: "not used" and why, instead of "in use"
    give_password(session_factory, "viewer@alpha-fleet.test")
    assert sign_in(client, "viewer@alpha-fleet.test").status_code == 303
    page = client.get("/eco-library", headers={"Accept": BROWSER_ACCEPT}).text
    row = page[page.index(f'data-entry-id="{by_minute[0]["id"]}"') :]
    row = row[: row.index("</tr>")]
    assert "not used</span>" in row and "its time gap 0.70 s is below the 0.8 s an ACC may keep" in row
    good = page[page.index(f'data-entry-id="{by_minute[1]["id"]}"') :]
    assert "in use</span>" in good[: good.index("</tr>")]
