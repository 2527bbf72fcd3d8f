"""Live leaves as Server-Sent Events against a real server on 127.0.0.1: who may watch what (tenancy), the
current state at connect, resuming after ``Last-Event-ID``, and fan-out through the database or Redis pub/sub."""

from __future__ import annotations

import json
import os
import time

import pytest

from app.db import unit_of_work
from app.models import Trip
from app.services.live_events import add_event, publisher_for
from tests.conftest import skip_unless_ci
from tests.live_server import SseReader, serve

pytestmark = pytest.mark.timeout(120)

REDIS_ENV = "ECOLEAF_TEST_REDIS_URL"


@pytest.fixture
def sse_settings(settings):
    return settings.model_copy(update={"live_poll_s": 0.1, "live_sweep_s": 0.0, "jobs_inline": True})


def open_trip(base: str, tenant, token: str = "vehicle", feeder: str = "f") -> int:
    import httpx

    t0 = time.time() - 10
    lines = [json.dumps({"feeder": feeder, "session": 1})] + [
        json.dumps({"seq": k, "t": t0 + 0.1 * k, "speed_mps": 9.0, "rpm": 1300.0}) for k in range(1, 6)
    ]
    r = httpx.post(f"{base}/api/v1/stream", content="\n".join(lines), headers=tenant.auth(token), timeout=30)
    assert r.status_code == 200, r.text
    r = httpx.get(f"{base}/api/v1/trips", headers=tenant.auth("admin"), params={"limit": 1}, timeout=30)
    return r.json()["items"][0]["id"]


def minute_event(session_factory, trip_id: int, index: int, leaf: str, settings=None, driver_id=None) -> None:
    with unit_of_work(session_factory) as session:
        trip = session.get(Trip, trip_id)
        if driver_id is not None:
            trip.driver_id = driver_id
        data = {"minute_index": index, "leaf": leaf, "ratio": 1.0, "t_end_unix_s": time.time()}
        add_event(session, trip, "minute", data, publisher_for(settings) if settings else None)


def kinds(reader: SseReader) -> list[tuple[str, object]]:
    return [(k, d.get("state", d.get("minute_index"))) for _, _, k, d in reader.events]


def test_tenancy_another_fleets_vehicle_is_404_and_a_vehicle_token_sees_only_its_own(
    sse_settings, tenant, other_tenant, session_factory
):
    with serve(sse_settings) as base:
        trip = open_trip(base, tenant)
        other_car = open_trip(base, tenant, token="other_vehicle", feeder="g")
        foreign = SseReader(f"{base}/api/v1/vehicles/{other_tenant.vehicle_id}/live", tenant.auth("manager"))
        assert (foreign.status, foreign.problem["code"]) == (404, "not-found")
        sibling = SseReader(f"{base}/api/v1/vehicles/{tenant.other_vehicle_id}/live", tenant.auth("vehicle"))
        assert sibling.status == 404  # a vehicle token watches only its own vehicle
        nobody = SseReader(f"{base}/api/v1/fleet/live")
        assert nobody.status == 401
        readers = {
            "manager": SseReader(f"{base}/api/v1/fleet/live", tenant.auth("manager")),
            "vehicle": SseReader(f"{base}/api/v1/fleet/live", tenant.auth("vehicle")),
            "driver": SseReader(f"{base}/api/v1/fleet/live", tenant.auth("driver")),
            "other fleet": SseReader(f"{base}/api/v1/fleet/live", other_tenant.auth("manager")),
            "own vehicle": SseReader(
                f"{base}/api/v1/vehicles/{tenant.vehicle_id}/live", tenant.auth("viewer")
            ),
        }
        try:
            assert all(r.status == 200 for r in readers.values())
            time.sleep(0.5)  # their first state read
            minute_event(session_factory, trip, 0, "green")
            minute_event(session_factory, other_car, 0, "red")
            minute_event(session_factory, trip, 1, "yellow", driver_id=tenant.driver_id)
            assert readers["manager"].wait(lambda e: len([x for x in e if x[2] == "minute"]) == 3, 10)
            time.sleep(0.5)  # what else would arrive has had five poll intervals
            seen = {
                name: [(d["vehicle_id"], d["leaf"]) for _, _, k, d in r.events if k == "minute"]
                for name, r in readers.items()
            }
        finally:
            for r in readers.values():
                r.close()
    mine, sibling_car = tenant.vehicle_id, tenant.other_vehicle_id
    assert seen["manager"] == [(mine, "green"), (sibling_car, "red"), (mine, "yellow")]
    assert seen["vehicle"] == seen["own vehicle"] == [(mine, "green"), (mine, "yellow")]
    assert seen["driver"] == [(mine, "yellow")]  # a driver sees the leaves of their own trips only
    assert seen["other fleet"] == []


def test_a_new_client_gets_the_current_state_and_a_reconnect_resumes_after_its_last_event(
    sse_settings, tenant, session_factory
):
    with serve(sse_settings) as base:
        trip = open_trip(base, tenant)
        for k, leaf in enumerate(("green", "red", "yellow")):
            minute_event(session_factory, trip, k, leaf)
        url = f"{base}/api/v1/vehicles/{tenant.vehicle_id}/live"
        first = SseReader(url, tenant.auth("manager"))
        assert first.wait(lambda e: len(e) >= 2, 10)
        time.sleep(0.3)
        first.close()
        assert first.retry_ms == 3000
        # the latest event of each kind: the trip's opening and the last minute
        assert kinds(first) == [("trip", "opened"), ("minute", 2)]
        last_id = first.events[-1][1]
        minute_event(session_factory, trip, 3, "green")
        minute_event(session_factory, trip, 4, "green")
        resumed = SseReader(url, {**tenant.auth("manager"), "Last-Event-ID": str(last_id - 1)})
        assert resumed.wait(lambda e: len(e) >= 3, 10)
        time.sleep(0.3)
        resumed.close()
    assert kinds(resumed) == [("minute", 2), ("minute", 3), ("minute", 4)]
    assert [i for _, i, _, _ in resumed.events] == sorted({i for _, i, _, _ in resumed.events})


@pytest.mark.parametrize("backend", ["database", "redis"])
def test_an_event_reaches_the_clients_of_every_process_quickly(
    sse_settings, tenant, session_factory, backend
):
    """Two app instances (two API processes) on one database: an event written anywhere reaches an SSE client of
    either, through the database (polling) or Redis pub/sub."""
    settings = sse_settings
    if backend == "redis":
        url = os.environ.get(REDIS_ENV)
        if not url:
            skip_unless_ci(f"the Redis fan-out needs a server: {REDIS_ENV} unset")
        settings = settings.model_copy(update={"live_backend": "redis", "redis_url": url})
    with serve(settings) as one, serve(settings) as two:
        trip = open_trip(one, tenant)
        readers = [SseReader(f"{base}/api/v1/fleet/live", tenant.auth("manager")) for base in (one, two)]
        try:
            assert all(r.wait(lambda e: len(e) >= 1, 10) for r in readers)  # the current state
            sent = time.time()
            minute_event(session_factory, trip, 0, "green", settings=settings)
            assert all(r.wait(lambda e: any(x[2] == "minute" for x in e), 5) for r in readers)
        finally:
            for r in readers:
                r.close()
    delays = [next(a for a, _, k, _ in r.events if k == "minute") - sent for r in readers]
    assert max(delays) < 1.0, delays
