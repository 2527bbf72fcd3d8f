"""The feeder against the real server (uvicorn in its own process on 127.0.0.1, the test's migrated database):
a simulated ECU on a virtual bus streamed live, its first minute's leaf at an SSE client within 2 s of the
minute's end, and the whole-trip score replacing the live minutes; a real capture replayed into a server that is
SIGKILLed and restarted (at once, and after 10 s unreachable) ends with every decoded sample stored exactly once."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import httpx
import pytest
from sqlalchemy import select

from app.feeder.sim_ecu import SIM_DBC
from app.models import StreamSample
from tests.feeder.conftest import CAPTURE, decode_log
from tests.live_server import ServerProcess, SseReader, free_port
from tests.samples import ROOT

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]

MAIN = [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())"]


@pytest.fixture
def server_factory(database_url, tmp_path):
    made: list[ServerProcess] = []

    def make(**settings) -> ServerProcess:
        server = ServerProcess(database_url, tmp_path / "var", free_port(), **settings)
        made.append(server)
        return server

    yield make
    for server in made:
        server.stop()


def _feed(args: list[str], state_dir, **env_vars: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), **env_vars}
    cmd = [
        *MAIN,
        "feed",
        *args,
        "--state-dir",
        str(state_dir),
        "--max-backoff-s",
        "1",
        "--progress-s",
        "0.5",
        "--json",
    ]
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _stop(proc: subprocess.Popen) -> tuple[str, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


#: the feeder-side faults (its own SIGKILL, the network cut) and the real-time live test do not depend on the
#: server's database: they run on the production one only (the server's SIGKILL runs on both), which keeps the CI
#: run inside its 30 minutes
ON_POSTGRESQL = pytest.mark.parametrize(
    "migrated_url", [pytest.param("postgresql", marks=pytest.mark.postgres)], indirect=True
)


@ON_POSTGRESQL  # real time: the trip is driven at 1x for 150 s
def test_a_live_minutes_leaf_reaches_an_sse_client_within_2_s_and_the_whole_trip_replaces_it(
    server_factory, tenant, tmp_path
):
    server = server_factory(stream_idle_timeout_s=4, live_sweep_s=1).start()
    sse = SseReader(f"{server.url}/api/v1/vehicles/{tenant.vehicle_id}/live", tenant.auth("manager"))
    feeder = _feed(
        ["--server", server.url, "--token", tenant.tokens["vehicle"], "--interface", "virtual", "--channel",
         f"live-{tmp_path.name}", "--sim", "urban", "--sim-duration-s", "150", "--sim-speed", "1x", "--dbc",
         str(SIM_DBC), "--pids-per-request", "6", "--rate-hz", "10", "--batch-s", "0.3"],
        tmp_path / "feeder",
    )  # fmt: skip
    try:
        first_minute = sse.wait(lambda e: any(k == "minute" for _, _, k, _ in e), 150)
        _, err = _stop(feeder)
        assert first_minute, f"no live minute within 150 s; feeder: {err[-2000:]}"
        scored = sse.wait(lambda e: any(d.get("state") == "scored" for _, _, _, d in e), 60)
    finally:
        _stop(feeder)
        sse.close()
    arrival, _, _, minute = next(e for e in sse.events if e[2] == "minute")
    assert minute["minute_index"] == 0 and minute["leaf"] in ("green", "yellow", "red")
    delay = arrival - minute["t_end_unix_s"]
    print(f"the first live leaf reached the SSE client {delay:.2f} s after its minute ended")
    assert delay < 2.0, f"the leaf arrived {delay:.2f} s after the minute's end"
    assert scored, [(k, d.get("state")) for _, _, k, d in sse.events]
    trip_id = minute["trip_id"]
    trip = httpx.get(f"{server.url}/api/v1/trips/{trip_id}", headers=tenant.auth("manager")).json()
    minutes = httpx.get(f"{server.url}/api/v1/trips/{trip_id}/minutes", headers=tenant.auth("manager")).json()
    assert (trip["live"], trip["status"]) == (False, "scored")
    assert trip["samples_received"] > 600 and trip["source_format"] == "stream"
    assert minutes["items"] and not any(m["explanation"].get("live") for m in minutes["items"])
    assert [k for _, _, k, _ in sse.events].count("minute") >= 1


@pytest.fixture(scope="module")
def expected():
    return decode_log(CAPTURE).samples


def _wait_stored(session_factory, vehicle_id: int, n: int, feeder: subprocess.Popen, timeout_s: float) -> int:
    """Wait until ``n`` samples of the vehicle are stored (the feeder still running); their count. On failure the
    assertion says how many were stored after how long and what the feeder said."""
    t0 = time.monotonic()
    while (stored := len(_stored(session_factory, vehicle_id))) < n:
        if feeder.poll() is not None or time.monotonic() - t0 > timeout_s:
            out, err = _stop(feeder)
            raise AssertionError(
                f"{stored} of {n} samples stored after {time.monotonic() - t0:.0f} s (feeder exit "
                f"{feeder.returncode}): {out[-1500:]} {err[-1500:]}"
            )
        time.sleep(0.1)
    return stored


def _stored(session_factory, vehicle_id: int) -> list[tuple[int, float, dict]]:
    with session_factory() as session:
        rows = session.execute(
            select(StreamSample.seq, StreamSample.unix_s, StreamSample.data)
            .where(StreamSample.vehicle_id == vehicle_id)
            .order_by(StreamSample.seq)
        ).all()
    return [tuple(r) for r in rows]


@pytest.mark.parametrize("unreachable_s", [0.0, 10.0])
def test_a_replayed_capture_survives_a_sigkilled_server_and_is_stored_exactly_once(
    server_factory, tenant, session_factory, tmp_path, expected, unreachable_s
):
    server = server_factory().start()
    feeder = _feed(
        ["--server", server.url, "--token", tenant.tokens["vehicle"], "--log", str(CAPTURE), "--speed", "50x",
         "--batch-s", "0.5"],
        tmp_path / "feeder",
    )  # fmt: skip
    try:
        _wait_stored(session_factory, tenant.vehicle_id, 2000, feeder, 120)
        server.kill()  # mid-stream: whatever was committed is acknowledged or will be again
        at_kill = len(_stored(session_factory, tenant.vehicle_id))
        time.sleep(unreachable_s)
        server.start()
        out, err = feeder.communicate(timeout=180)
    finally:
        _stop(feeder)
    assert feeder.returncode == 0, err[-2000:]
    assert 2000 <= at_kill < len(expected)
    events = [json.loads(line) for line in out.splitlines()]
    assert events[-1]["event"] == "done" and events[-1]["queued"] == 0 and events[-1]["quarantined"] == 0
    rows = _stored(session_factory, tenant.vehicle_id)
    assert [seq for seq, _, _ in rows] == list(range(1, len(expected) + 1))  # each sample once, none lost
    assert [(t, data) for _, t, data in rows] == [(e.t, e.values) for e in expected]
    problems = [e["message"] for e in events if e["event"] == "problem"]
    assert any("retrying with backoff" in p for p in problems)


def _assert_stored_exactly_once(session_factory, vehicle_id: int, expected) -> None:
    rows = _stored(session_factory, vehicle_id)
    assert len(rows) == len(expected), (len(rows), len(expected))
    assert [seq for seq, _, _ in rows] == list(range(1, len(expected) + 1))  # each sample once, none lost
    assert [(t, data) for _, t, data in rows] == [(e.t, e.values) for e in expected]


@ON_POSTGRESQL
def test_a_replayed_capture_survives_a_sigkilled_feeder_and_is_stored_exactly_once(
    server_factory, tenant, session_factory, tmp_path, expected
):
    server = server_factory().start()
    args = ["--server", server.url, "--token", tenant.tokens["vehicle"], "--log", str(CAPTURE), "--speed", "50x",
            "--batch-s", "0.5"]  # fmt: skip
    first = _feed(args, tmp_path / "feeder")
    try:
        _wait_stored(session_factory, tenant.vehicle_id, 2000, first, 120)
        first.send_signal(
            signal.SIGKILL
        )  # mid-replay: decoded, spooled, sent and unsent samples all in flight
        first_out, _ = first.communicate(timeout=30)
        at_kill = len(_stored(session_factory, tenant.vehicle_id))
        second = _feed(args, tmp_path / "feeder")  # the same state folder: the same spool
        out, err = second.communicate(timeout=180)
    finally:
        _stop(first)
        if "second" in locals():
            _stop(second)
    assert first.returncode == -signal.SIGKILL
    assert not any(json.loads(line)["event"] == "done" for line in first_out.splitlines())
    assert second.returncode == 0, err[-2000:]
    assert 2000 <= at_kill < len(expected)
    events = [json.loads(line) for line in out.splitlines()]
    assert events[-1]["event"] == "done" and events[-1]["queued"] == 0 and events[-1]["quarantined"] == 0
    # the second run resumed the log where the spool's last commit left it, not from its first frame
    assert any(e["event"] == "problem" and "resuming" in e["message"] for e in events)
    assert 0 < events[-1]["decoded"] < len(expected)
    _assert_stored_exactly_once(session_factory, tenant.vehicle_id, expected)


@ON_POSTGRESQL
def test_a_replayed_capture_survives_a_10_s_network_cut_and_is_stored_exactly_once(
    server_factory, tenant, session_factory, tmp_path, expected
):
    from tests.feeder.tcp_proxy import TcpProxy

    server = server_factory().start()
    with TcpProxy(server.port) as proxy:
        feeder = _feed(
            ["--server", proxy.url, "--token", tenant.tokens["vehicle"], "--log", str(CAPTURE), "--speed",
             "100x", "--batch-s", "0.5"],
            tmp_path / "feeder",
            ECOLEAF_FEED_TRANSPORT="http",  # POSTs (the default, auto, is the WebSocket: the test below)
        )  # fmt: skip
        try:
            _wait_stored(session_factory, tenant.vehicle_id, 1000, feeder, 120)
            # the next answer (of a batch the server has committed) is lost, then the address refuses for 10 s
            swallowed = proxy.cut()
            at_cut = len(_stored(session_factory, tenant.vehicle_id))
            time.sleep(10.0)
            during_cut = len(_stored(session_factory, tenant.vehicle_id))
            cut_over = time.time()
            proxy.restore()
            out, err = feeder.communicate(timeout=180)
        finally:
            _stop(feeder)
    assert swallowed and proxy.swallowed.startswith(b"HTTP/1.1 200"), proxy.swallowed
    assert feeder.returncode == 0, err[-2000:]
    assert 1000 <= at_cut == during_cut < len(expected)  # nothing reached the server while cut
    events = [json.loads(line) for line in out.splitlines()]
    assert events[-1]["event"] == "done" and events[-1]["queued"] == 0 and events[-1]["quarantined"] == 0
    assert events[-1]["decoded"] == len(expected)
    problems = [e for e in events if e["event"] == "problem"]
    assert any("retrying with backoff" in e["message"] and e["t"] < cut_over for e in problems)
    # while the server was unreachable the replay ended and the spool held everything not acknowledged
    assert any(
        e["event"] == "progress"
        and e["server"] != "ok"
        and e["decoded"] == len(expected)
        and e["queued"] >= len(expected) - at_cut
        for e in events
    ), [(e.get("decoded"), e.get("queued"), e.get("server")) for e in events if e["event"] == "progress"]
    _assert_stored_exactly_once(session_factory, tenant.vehicle_id, expected)


@ON_POSTGRESQL
def test_over_a_websocket_a_replayed_capture_survives_a_network_cut_and_is_stored_exactly_once(
    server_factory, tenant, session_factory, tmp_path, expected
):
    """The feeder on the WebSocket (``ECOLEAF_FEED_TRANSPORT=ws``; the server's group commit on PostgreSQL): an
    answer the server sent for a committed batch is swallowed and the address refuses for 2 s; the batch sent
    again is acknowledged again, not stored twice, and nothing acknowledged is lost."""
    from tests.feeder.tcp_proxy import TcpProxy

    server = server_factory().start()
    with TcpProxy(server.port) as proxy:
        feeder = _feed(
            ["--server", proxy.url, "--token", tenant.tokens["vehicle"], "--log", str(CAPTURE), "--speed",
             "100x", "--batch-s", "0.5"],
            tmp_path / "feeder",
            ECOLEAF_FEED_TRANSPORT="ws",
        )  # fmt: skip
        try:
            _wait_stored(session_factory, tenant.vehicle_id, 1000, feeder, 120)
            swallowed = proxy.cut()
            at_cut = len(_stored(session_factory, tenant.vehicle_id))
            time.sleep(2.0)
            proxy.restore()
            out, err = feeder.communicate(timeout=180)
        finally:
            _stop(feeder)
    # a WebSocket text frame from the server (FIN + text opcode, unmasked): the acknowledgement, not a POST's answer
    assert swallowed and proxy.swallowed[:1] == b"\x81" and b'{"acked"' in proxy.swallowed, proxy.swallowed
    assert feeder.returncode == 0, err[-2000:]
    assert 1000 <= at_cut < len(expected)
    events = [json.loads(line) for line in out.splitlines()]
    assert events[-1]["event"] == "done" and events[-1]["queued"] == 0 and events[-1]["quarantined"] == 0
    assert events[-1]["decoded"] == len(expected)
    assert any(e["event"] == "problem" and "retrying with backoff" in e["message"] for e in events)
    _assert_stored_exactly_once(session_factory, tenant.vehicle_id, expected)
