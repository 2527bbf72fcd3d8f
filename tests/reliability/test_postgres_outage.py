"""PostgreSQL stopped for 10 s under a small load: every request fails cleanly (503 problem+json
``database-unavailable`` with Retry-After, in bounded time, never a 500), /readyz says so, the same server serves
again once PostgreSQL is back (its pool replaces the dead connections), and nothing that was accepted is lost:
clients that retry their 503s with the same Idempotency-Key / sequence numbers end with everything stored once.

The server is the app under uvicorn in a thread (``serve()``) on a throwaway cluster of the test's own
(tests/reliability/pg_cluster.py), which the test stops (``pg_ctl stop -m fast``) and starts again.
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
from collections import Counter
from dataclasses import dataclass

import httpx
import pytest
from sqlalchemy import select

from app.config import Settings
from app.db import make_engine, make_session_factory, migrate
from app.models import StreamSample, Trip
from app.services.trips import find_orphan_files
from tests.api.helpers import canonical_csv
from tests.api.report_helpers import storage_of
from tests.conftest import make_tenant
from tests.live_server import serve
from tests.reliability.pg_cluster import pg_cluster

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

OUTAGE_S = 10.0
#: load before the outage, and at most this long after PostgreSQL is back [s]
BEFORE_S, AFTER_MAX_S = 2.0, 20.0
#: no answer may take longer than this [s] (a hang is a failure, not a slow 503)
ANSWER_BOUND_S = 15.0
#: a client retries a 503 after this long [s] (impatient on purpose, to measure the recovery; Retry-After is checked)
RETRY_S = 0.25
#: samples per stream batch [-]
BATCH = 20


@dataclass(frozen=True)
class Answer:
    """One request: its kind, when it was sent and answered [s, monotonic], its status (0: no answer), its body."""

    kind: str
    sent: float
    done: float
    status: int
    body: dict
    retry_after: str | None


class Load:
    """Client threads recording every answer; ``stop`` ends them once each has finished its current item."""

    def __init__(self, url: str, tenant) -> None:
        self.url, self.tenant = url, tenant
        self.answers: list[Answer] = []
        self.stored_uploads: dict[str, str] = {}  # Idempotency-Key -> sha256 of the bytes acknowledged 2xx
        self.acked_seqs: list[int] = []
        self.ws_acked_seqs: list[int] = []
        self.stop = threading.Event()
        self._lock = threading.Lock()

    def _send(self, client: httpx.Client, kind: str, method: str, path: str, **kw) -> Answer:
        sent = time.monotonic()
        try:
            r = client.request(method, f"{self.url}{path}", timeout=ANSWER_BOUND_S, **kw)
            body = r.json() if r.headers.get("content-type", "").endswith("json") else {}
            answer = Answer(kind, sent, time.monotonic(), r.status_code, body, r.headers.get("retry-after"))
        except httpx.HTTPError as exc:
            answer = Answer(kind, sent, time.monotonic(), 0, {"error": repr(exc)}, None)
        with self._lock:
            self.answers.append(answer)
        return answer

    def _until_accepted(self, client, kind: str, method: str, path: str, **kw) -> Answer:
        """Send until a 2xx; 503s are retried as they were. Any other answer ends the retries (and fails the test)."""
        while True:
            answer = self._send(client, kind, method, path, **kw)
            if answer.status != 503:
                return answer
            time.sleep(RETRY_S)

    def reads(self) -> None:
        with httpx.Client(headers=self.tenant.auth("manager")) as client:
            while not self.stop.is_set():
                self._send(client, "read", "GET", "/api/v1/trips")
                time.sleep(0.05)

    def ready(self) -> None:
        with httpx.Client() as client:
            while not self.stop.is_set():
                self._send(client, "readyz", "GET", "/readyz")
                time.sleep(0.2)

    def uploads(self) -> None:
        with httpx.Client(headers=self.tenant.auth("vehicle")) as client:
            i = 0
            while not self.stop.is_set():
                data, key = canonical_csv(600, seed=i), f"outage-{i}"
                answer = self._until_accepted(
                    client, "upload", "POST", "/api/v1/trips", params={"filename": f"{key}.csv"}, content=data,
                    headers={"Idempotency-Key": key, "Content-Type": "text/csv"},
                )  # fmt: skip
                if answer.status in (200, 202):
                    self.stored_uploads[key] = hashlib.sha256(data).hexdigest()
                i += 1

    def ws_stream(self) -> None:
        """The feeder's default transport: batches over one WebSocket (another vehicle), a problem answer
        retried as it was. The socket opened before the outage stays open into it, so that messages meet the
        outage; after three refused messages it is opened again, so that handshakes meet it too. (Reopening it
        on a schedule as well let the outage begin between two sockets, and then no message met it.)"""
        from websockets.exceptions import InvalidStatus, WebSocketException
        from websockets.sync.client import connect

        url = "ws" + self.url.removeprefix("http") + "/api/v1/stream/ws"
        auth = {"Authorization": f"Bearer {self.tenant.tokens['other_vehicle']}"}
        seq, t0, ws, refused = 1, 1_780_000_000.0, None, 0
        while not self.stop.is_set():
            lines = [
                json.dumps({"seq": s, "t": t0 + s / 10, "speed_mps": 0.0, "rpm": 0.0})
                for s in range(seq, seq + BATCH)
            ]
            sent = time.monotonic()
            try:
                if ws is None:
                    ws = connect(url, additional_headers=auth, open_timeout=ANSWER_BOUND_S, close_timeout=1)
                    ws.__enter__()  # as websockets >= 17.1 wants it (as the feeder does); closed below
                ws.send("\n".join(lines) + "\n")
                body = json.loads(ws.recv(timeout=ANSWER_BOUND_S))
                status = 200 if "acked" in body else int(body["status"])
                self._record(Answer("ws", sent, time.monotonic(), status, body, body.get("retry_after_s")))
            except InvalidStatus as exc:  # the handshake refused: its status and problem, as a POST's
                body = json.loads(exc.response.body or b"{}")
                retry = exc.response.headers.get("Retry-After")
                self._record(
                    Answer("ws-handshake", sent, time.monotonic(), exc.response.status_code, body, retry)
                )
                status, ws = exc.response.status_code, None
            except (OSError, TimeoutError, WebSocketException) as exc:
                self._record(Answer("ws", sent, time.monotonic(), 0, {"error": repr(exc)}, None))
                status, ws = 0, None
            if status == 200:
                self.ws_acked_seqs += range(seq, seq + BATCH)
                seq += BATCH
                time.sleep(0.1)
            elif status in (0, 503):
                refused = refused + 1 if ws is not None else 0
                if refused >= 3:  # three messages refused on the open socket: then handshakes meet the outage
                    ws.close()
                    ws, refused = None, 0
                time.sleep(RETRY_S)
            else:
                return  # any other answer fails the test below
        if ws is not None:
            ws.close()

    def _record(self, answer: Answer) -> None:
        with self._lock:
            self.answers.append(answer)

    def stream(self) -> None:
        with httpx.Client(headers=self.tenant.auth("vehicle")) as client:
            seq, t0 = 1, 1_780_000_000.0
            while not self.stop.is_set():
                lines = [
                    json.dumps({"seq": s, "t": t0 + s / 10, "speed_mps": 0.0, "rpm": 0.0})
                    for s in range(seq, seq + BATCH)
                ]
                answer = self._until_accepted(
                    client, "stream", "POST", "/api/v1/stream", content="\n".join(lines) + "\n",
                    headers={"Content-Type": "application/x-ndjson"},
                )  # fmt: skip
                if answer.status == 200:
                    self.acked_seqs += range(seq, seq + BATCH)
                seq += BATCH
                time.sleep(0.1)


def test_postgresql_stopped_for_10_s_under_load_gives_503s_then_loses_nothing(tmp_path) -> None:
    with pg_cluster() as cluster:
        url = cluster.create_database("ecoleaf")
        migrate(url)
        engine = make_engine(url)
        factory = make_session_factory(engine)
        tenant = make_tenant(factory, "Outage Fleet")
        settings = Settings(
            _env_file=None, data_dir=tmp_path / "var", database_url=url, workers=0, rate_limit_per_minute=0
        )
        with serve(settings) as base:
            load = Load(base, tenant)
            clients = (load.reads, load.ready, load.uploads, load.stream, load.ws_stream)
            threads = [threading.Thread(target=client, daemon=True) for client in clients]
            for thread in threads:
                thread.start()
            time.sleep(BEFORE_S)
            cluster.stop()
            down = time.monotonic()
            time.sleep(OUTAGE_S)
            restarting = (
                time.monotonic()
            )  # the server may answer before pg_ctl start returns: the outage ends here
            cluster.start()
            back = time.monotonic()
            kinds = ("read", "readyz", "upload", "stream", "ws")
            deadline = back + AFTER_MAX_S
            while time.monotonic() < deadline and not all(
                sum(a.kind == k and a.sent > back and a.status in (200, 202) for a in load.answers) >= 3
                for k in kinds
            ):
                time.sleep(0.1)
            load.stop.set()
            for thread in threads:
                thread.join(ANSWER_BOUND_S * 2)
            assert not any(t.is_alive() for t in threads), "a client thread hangs"
        with factory() as session:
            trips = {t.idempotency_key: t.blob_sha256 for t in session.scalars(select(Trip))}
            seqs, ws_seqs = (
                list(
                    session.scalars(
                        select(StreamSample.seq)
                        .where(StreamSample.vehicle_id == v)
                        .order_by(StreamSample.seq)
                    )
                )
                for v in (tenant.vehicle_id, tenant.other_vehicle_id)
            )
            orphans = find_orphan_files(session, storage_of(settings), older_than_s=0)
        engine.dispose()

    answers = load.answers
    statuses = Counter((a.kind, a.status) for a in answers)
    outage = [a for a in answers if down <= a.sent and a.done <= restarting]
    unavailable = [a for a in answers if a.status == 503]
    print(f"answers by (kind, status): {dict(sorted(statuses.items()))}")
    assert {a.status for a in answers} <= {200, 202, 503}, [
        a for a in answers if a.status not in (200, 202, 503)
    ]
    assert max(a.done - a.sent for a in answers) < ANSWER_BOUND_S
    # during the outage: 503 problem+json saying the database is away, every kind of request
    assert outage and all(a.status == 503 for a in outage)
    assert {a.kind for a in outage} == {*kinds, "ws-handshake"}
    for a in unavailable:
        if a.kind == "readyz":
            assert a.body["code"] == "not-ready" and a.body["checks"]["database"].startswith("unreachable")
        elif a.kind == "ws":  # a message's problem: the socket stays open, retry_after_s for Retry-After
            assert a.body["code"] == "database-unavailable" and a.body["status"] == 503
            assert isinstance(a.retry_after, int) and a.retry_after > 0
        elif a.kind == "ws-handshake":  # a new socket refused as a POST is: 503 problem+json, Retry-After
            assert a.body["code"] == "database-unavailable" and a.body["status"] == 503
            assert a.retry_after is not None and int(a.retry_after) > 0
        else:
            assert a.body["type"] == "urn:ecoleaf:problem:database-unavailable" and a.body["status"] == 503
            assert a.retry_after is not None and int(a.retry_after) > 0
    # after: the same server answers again, without a restart
    first_ok = {
        k: min(a.done for a in answers if a.kind == k and a.sent >= back and a.status < 300) for k in kinds
    }
    recovery = {k: done - back for k, done in first_ok.items()}
    assert max(recovery.values()) < 5.0, recovery
    # nothing accepted lost, nothing stored twice: every 2xx upload is its one trip with its bytes
    assert load.stored_uploads and all(trips.get(key) == sha for key, sha in load.stored_uploads.items())
    assert set(trips) == set(load.stored_uploads)  # and no trip that was never acknowledged
    assert seqs == sorted(set(load.acked_seqs)) == list(range(1, len(seqs) + 1))
    assert ws_seqs == sorted(set(load.ws_acked_seqs)) == list(range(1, len(ws_seqs) + 1)) and ws_seqs
    assert orphans.files == ()  # an upload that failed to commit left no blob or trace behind
    ok = sum(a.status in (200, 202) for a in answers)
    print(
        f"{len(answers)} requests: {ok} ok, {len(unavailable)} 503, {len(answers) - ok - len(unavailable)} other; "
        f"{len(outage)} during the {OUTAGE_S:.0f} s outage; recovery after PostgreSQL was back [s]: "
        + ", ".join(f"{k} {v:.2f}" for k, v in recovery.items())
        + f"; {len(trips)} trips, {len(seqs)} + {len(ws_seqs)} stream samples (POST + WebSocket) stored once"
    )
