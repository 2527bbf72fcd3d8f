"""Streaming benchmark: N simulated vehicles stream 10 Hz samples in 1 s batches into one ecoleaf server.

The server is uvicorn on 127.0.0.1 (``--server-workers`` processes; with more than one, jobs run in a separate
``ecoleaf worker``) on PostgreSQL: ``--database-url``, else a throwaway server made here with the machine's
``initdb``/``pg_ctl`` under /tmp (durable: fsync and synchronous_commit on, as in production; ``--synchronous-commit
off`` as the CI cluster: a commit returns before its WAL is flushed) and stopped after.
Each vehicle has its own vehicle token and one keep-alive connection; every ``--batch-s`` it POSTs the
``--rate-hz`` × ``--batch-s`` samples measured since its last batch (speed, RPM, pedal, fuel rate: one OBD-II
multi-PID answer each; gzip NDJSON with the feeder's header line, exactly the protocol), waits for the
acknowledgement, and sends the same batch again after 0.5 s if the answer is not a 200 (as the feeder would).
Vehicles start spread over the first batch interval. ``--transport ws``: each vehicle opens one WebSocket
(``/api/v1/stream/ws``, docs/api.md) and sends each batch as a binary message, waiting for its answer. The load
generator is a plain asyncio HTTP/1.1 and WebSocket client (no httpx, no websockets package: a few lines of
framing), so that it takes as little of the shared CPU as it can.

Figures (one line each): samples/s acknowledged, the acknowledgement latency (send → whole answer) p50 / p99 /
max, requests and retries, then — counted in the database after the run — samples lost (acknowledged but not
stored) and doubled (stored twice: impossible by the primary key, counted anyway), and the machine's load
(load average, the CPU seconds of the server processes and of the load generator).

``--no-live-minutes`` sets ``ECOLEAF_LIVE_MAX_MINUTE_AGE_S=0``: the samples are stored and live trips kept, but
minutes are not scored live (the storage path alone). Otherwise every vehicle's minute is scored as it closes
(one job per vehicle and minute), on the same two cores.

The peer, in the same run and under the same load (``--peer``, on by default): :func:`peer_app`, a bare ASGI
application under the same uvicorn that inflates the batch, parses its lines, INSERTs the same rows with
``ON CONFLICT DO NOTHING`` into a copy of ``stream_samples`` through psycopg (async, a pool of 8 connections),
commits and acknowledges (per POST, or per WebSocket message with ``--transport ws``) — durable storage and exactly-once with nothing else (no token look-up, no live trip,
no validation of columns). The ratios ecoleaf / peer are printed.

PostgreSQL: ``--database-url``, else ``ECOLEAF_BENCH_POSTGRES_URL``, else the throwaway server on port
``--pg-port`` (54413).

Run: ``.venv/bin/python bench/stream.py [--vehicles 1000] [--duration-s 60] [--server-workers 1] [--transport ws]
[--synchronous-commit off] [--no-peer]``
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import gzip
import json
import os
import random
import resource
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.load_client import tree_cpu_seconds


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ThrowawayPostgres:
    """A PostgreSQL server in a temporary folder (``runuser -u postgres`` when run as root)."""

    def __init__(
        self, port: int | None = None, synchronous_commit: str = "on", statements: bool = False
    ) -> None:
        bins = sorted(Path("/usr/lib/postgresql").glob("*/bin"))
        if not bins:
            raise SystemExit("no PostgreSQL binaries under /usr/lib/postgresql: pass --database-url")
        self.bin = bins[-1]
        self.dir = Path(tempfile.mkdtemp(prefix="ecoleaf-bench-pg-"))
        self.port = port or _free_port()
        self.synchronous_commit = synchronous_commit
        self.statements = statements  # pg_stat_statements loaded (--pg-statements)
        self.run_as = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []

    def _run(self, *args: str) -> None:
        subprocess.run([*self.run_as, *args], check=True, stdout=subprocess.DEVNULL)

    def start(self) -> str:
        if self.run_as:
            shutil.chown(self.dir, "postgres")
        self._run(
            str(self.bin / "initdb"),
            "-D",
            str(self.dir / "data"),
            "-U",
            "postgres",
            "--auth=trust",
            "-E",
            "UTF8",
        )
        options = (
            f"-p {self.port} -k {self.dir} -c listen_addresses=127.0.0.1 -c max_connections=200 "
            f"-c synchronous_commit={self.synchronous_commit}"
        )
        if self.statements:
            options += " -c shared_preload_libraries=pg_stat_statements -c pg_stat_statements.track=all"
        self._run(str(self.bin / "pg_ctl"), "-D", str(self.dir / "data"), "-l", str(self.dir / "log"), "-w", "-o",
                  options, "start")  # fmt: skip
        self._run(
            str(self.bin / "createdb"), "-h", "127.0.0.1", "-p", str(self.port), "-U", "postgres", "bench"
        )
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/bench"

    def pid(self) -> int:
        """The postmaster's process id (its CPU counter takes in every backend that ended)."""
        return int((self.dir / "data" / "postmaster.pid").read_text().split()[0])

    def stop(self) -> None:
        subprocess.run(
            [
                *self.run_as,
                str(self.bin / "pg_ctl"),
                "-D",
                str(self.dir / "data"),
                "-m",
                "fast",
                "-w",
                "stop",
            ],
            check=False,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        shutil.rmtree(self.dir, ignore_errors=True)


def make_fleet(url: str, n: int) -> list[tuple[int, str]]:
    """A fleet with ``n`` vehicles and a token each: [(vehicle_id, token)]."""
    from app.db import make_engine, make_session_factory, migrate, unit_of_work
    from app.services import tenancy

    migrate(url)
    engine = make_engine(url)
    try:
        with unit_of_work(make_session_factory(engine)) as session:
            fleet = tenancy.create_fleet(session, f"bench {time.time():.0f}")
            out = []
            for i in range(n):
                vehicle = tenancy.create_vehicle(session, fleet, f"bench van {i}", profile="diesel_mpv")
                out.append((vehicle.id, tenancy.create_token(session, vehicle=vehicle).plaintext))
            return out
    finally:
        engine.dispose()


def count_stored(url: str) -> dict[int, tuple[int, int, int]]:
    """{vehicle_id: (rows, distinct seqs, max seq)} of the stream samples."""
    from sqlalchemy import func, select

    from app.db import make_engine
    from app.models import StreamSample

    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            query = (
                select(
                    StreamSample.vehicle_id,
                    func.count(),
                    func.count(func.distinct(StreamSample.seq)),
                    func.max(StreamSample.seq),
                )
                .where(StreamSample.feeder_id != WARM_UP_FEEDER)
                .group_by(StreamSample.vehicle_id)
            )
            return {v: (rows, distinct, top) for v, rows, distinct, top in conn.execute(query)}
    finally:
        engine.dispose()


def reset_statements(url: str) -> None:
    """pg_stat_statements emptied (created first): the figures of the load alone (``--pg-statements``)."""
    from sqlalchemy import text

    from app.db import make_engine

    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            conn.execute(text("CREATE EXTENSION IF NOT EXISTS pg_stat_statements"))
            conn.execute(text("SELECT pg_stat_statements_reset()"))
    finally:
        engine.dispose()


def top_statements(url: str, n: int) -> list[tuple[int, int, float, float, str]]:
    """The ``n`` statements that took the most execution time since :func:`reset_statements`: (calls, rows,
    total [ms], shared blocks hit + read per call, the query's first 150 characters)."""
    from sqlalchemy import text

    from app.db import make_engine

    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            query = text(
                "SELECT calls, rows, total_exec_time + total_plan_time, "
                "(shared_blks_hit + shared_blks_read)::float8 / greatest(calls, 1), "
                "left(regexp_replace(query, '\\s+', ' ', 'g'), 150) FROM pg_stat_statements "
                "WHERE query NOT LIKE '%pg_stat_statements%' ORDER BY 3 DESC LIMIT :n"
            )
            return [tuple(r) for r in conn.execute(query, {"n": n})]
    finally:
        engine.dispose()


def autovacuum_runs(url: str) -> dict[str, tuple[int, int]]:
    """{table: (vacuums, analyzes)} by autovacuum so far, of the tables with any."""
    from sqlalchemy import text

    from app.db import make_engine

    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            query = text(
                "SELECT relname, autovacuum_count, autoanalyze_count FROM pg_stat_user_tables "
                "WHERE autovacuum_count + autoanalyze_count > 0"
            )
            return {name: (v, a) for name, v, a in conn.execute(query)}
    finally:
        engine.dispose()


def pg_backend_cpu(pg_pid: int) -> dict[str, float]:
    """CPU seconds of the live PostgreSQL processes by kind (their titles without the client's address)."""
    out: dict[str, float] = {}
    for child in Path(f"/proc/{pg_pid}/task/{pg_pid}/children").read_text().split():
        try:
            title = Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
            fields = Path(f"/proc/{child}/stat").read_text().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError):
            continue
        kind = " ".join(w for w in title.split() if not w.startswith("127.0.0.1")).split(" idle")[0]
        cpu = sum(int(x) for x in fields[11:13]) / os.sysconf("SC_CLK_TCK")
        out[kind] = out.get(kind, 0.0) + cpu
    return out


class Vehicle:
    def __init__(self, index: int, vehicle_id: int, token: str, rate_hz: float, batch_s: float) -> None:
        self.index = index
        self.vehicle_id = vehicle_id
        self.auth = f"Bearer {token}"
        self.per_batch = round(rate_hz * batch_s)
        self.dt = 1.0 / rate_hz
        self.seq = 0
        self.acked_to = 0
        self.header = json.dumps({"feeder": f"bench-{index}", "session": 1, "source": "bench/stream.py"})
        self.rng = random.Random(index)

    def batch(self, t_end: float) -> tuple[bytes, int]:
        lines = [self.header]
        t = t_end - self.per_batch * self.dt
        for _ in range(self.per_batch):
            self.seq += 1
            t += self.dt
            speed = 12.0 + 3.0 * self.rng.random()
            lines.append(
                json.dumps(
                    {
                        "seq": self.seq,
                        "t": round(t, 3),
                        "speed_mps": round(speed, 3),
                        "rpm": round(1400 + 40 * speed),
                        "gas_pedal_pct": round(18 + 4 * self.rng.random(), 1),
                        "fuel_rate_lps": round(0.0008 + 0.0002 * self.rng.random(), 6),
                    },
                    separators=(",", ":"),
                )
            )
        return gzip.compress(("\n".join(lines) + "\n").encode(), 5), self.seq


async def _exchange(reader, writer, request: bytes) -> tuple[int, bytes]:
    writer.write(request)
    await writer.drain()
    head = await reader.readuntil(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    length = 0
    for line in head.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            length = int(value)
    return status, await reader.readexactly(length)


WS_PATH = "/api/v1/stream/ws"


def ws_frame(payload: bytes, opcode: int = 2) -> bytes:
    """One client WebSocket frame (FIN, masked with a random key as RFC 6455 asks)."""
    n = len(payload)
    if n < 126:
        head = bytes((0x80 | opcode, 0x80 | n))
    elif n < 65536:
        head = bytes((0x80 | opcode, 0x80 | 126)) + n.to_bytes(2, "big")
    else:
        head = bytes((0x80 | opcode, 0x80 | 127)) + n.to_bytes(8, "big")
    mask = os.urandom(4)
    key = int.from_bytes((mask * (n // 4 + 1))[:n], "big")
    return head + mask + (int.from_bytes(payload, "big") ^ key).to_bytes(n, "big")


async def ws_connect(host: str, port: int, auth: str):
    """(reader, writer) of a WebSocket to ``WS_PATH`` after its handshake; ConnectionError when refused."""
    reader, writer = await asyncio.open_connection(host, port)
    key = base64.b64encode(os.urandom(16)).decode()
    writer.write(
        f"GET {WS_PATH} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nAuthorization: {auth}\r\n\r\n".encode()
    )
    head = await reader.readuntil(b"\r\n\r\n")
    if int(head.split(b" ", 2)[1]) != 101:
        writer.close()
        raise ConnectionError(head.split(b"\r\n", 1)[0].decode())
    return reader, writer


async def ws_exchange(reader, writer, body: bytes) -> tuple[int, bytes]:
    """Send one batch as a binary message, read the answer (answering pings): (200 or the problem's status, it)."""
    writer.write(ws_frame(body))
    await writer.drain()
    while True:
        b0, b1 = await reader.readexactly(2)
        n = b1 & 0x7F
        if n >= 126:
            n = int.from_bytes(await reader.readexactly(2 if n == 126 else 8), "big")
        payload = await reader.readexactly(n)  # a server's frames are not masked
        opcode = b0 & 0x0F
        if opcode == 9:  # ping
            writer.write(ws_frame(payload, 10))
        elif opcode == 8:
            raise ConnectionError("the server closed the WebSocket")
        elif opcode in (1, 2):
            return (200 if payload.startswith(b'{"acked"') else json.loads(payload)["status"]), payload


async def drive(
    vehicle: Vehicle, host: str, port: int, start: float, stop: float, batch_s: float, stats, transport: str
) -> None:
    next_send = start + batch_s * vehicle.index / stats["n"]
    reader = writer = None
    while next_send < stop and time.time() < stop:  # a vehicle behind its schedule stops at the deadline too
        delay = next_send - time.time()
        if delay > 0:
            await asyncio.sleep(delay)
        body, last = vehicle.batch(next_send)
        request = (
            f"POST /api/v1/stream HTTP/1.1\r\nHost: {host}:{port}\r\nAuthorization: {vehicle.auth}\r\n"
            f"Content-Type: application/x-ndjson\r\nContent-Encoding: gzip\r\nContent-Length: {len(body)}\r\n\r\n"
        ).encode() + body
        while time.time() < stop + 30.0:  # the last batch may still be retried for a while
            sent, sent_at = time.perf_counter(), time.time()
            try:
                if transport == "ws":
                    if writer is None:
                        reader, writer = await ws_connect(host, port, vehicle.auth)
                    status, answer = await ws_exchange(reader, writer, body)
                else:
                    if writer is None:
                        reader, writer = await asyncio.open_connection(host, port)
                    status, answer = await _exchange(reader, writer, request)
            except (OSError, asyncio.IncompleteReadError, ValueError):
                status, answer = 0, b""
                if writer is not None:
                    writer.close()
                reader = writer = None
            stats["latency"].append(time.perf_counter() - sent)
            if sent_at - start >= STEADY_AFTER_S:
                stats["latency_steady"].append(stats["latency"][-1])
            stats["requests"] += 1
            if status == 200 and json.loads(answer)["acked"][-1][1] >= last:
                vehicle.acked_to = last
                stats["acked"] += vehicle.per_batch
                stats["behind"] = max(stats["behind"], time.time() - next_send)
                break
            stats["retries"] += 1
            stats["statuses"][status] = stats["statuses"].get(status, 0) + 1
            await asyncio.sleep(0.5)
        next_send += batch_s
    if writer is not None:
        writer.close()


async def load(vehicles: list[Vehicle], port: int, duration_s: float, batch_s: float, transport: str) -> dict:
    stats = {
        "latency": [],
        "latency_steady": [],
        "requests": 0,
        "retries": 0,
        "acked": 0,
        "statuses": {},
        "n": len(vehicles),
        "behind": 0.0,
    }
    start = time.time() + 1.0
    stop = start + duration_s
    await asyncio.gather(
        *(drive(v, "127.0.0.1", port, start, stop, batch_s, stats, transport) for v in vehicles)
    )
    stats["elapsed_s"] = time.time() - start
    return stats


#: the latency of the batches sent this long after the start is shown alone too: the steady state, past the
#: second when every vehicle connects and opens its trip at once [s]
STEADY_AFTER_S = 10.0
PEER_TABLE = "bench_peer_samples"
#: the feeder of the warm-up batches (left out of the counts)
WARM_UP_FEEDER = "bench-warm-up"
PEER_INSERT = (
    f"INSERT INTO {PEER_TABLE} (vehicle_id, feeder_id, seq, session, unix_s, data) "
    "VALUES (%s, %s, %s, %s, %s, %s) ON CONFLICT DO NOTHING"
)


def _peer_dsn() -> str:
    return os.environ["BENCH_PEER_DSN"]


class _PeerPool:
    """A fixed pool of async psycopg connections (psycopg_pool is not a dependency)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.queue: asyncio.Queue | None = None

    async def get(self):
        if self.queue is None:
            import psycopg

            self.queue = asyncio.Queue()
            for _ in range(self.size):
                self.queue.put_nowait(await psycopg.AsyncConnection.connect(_peer_dsn()))
        return await self.queue.get()


_peer_pool = _PeerPool(8)
_peer_tokens: dict[str, int] = {}


async def _peer_store(vehicle_id: int, body: bytes) -> bytes:
    """The peer's work on one batch: the rows INSERTed and committed -> ``{"acked": [[a, b]]}``."""
    lines = gzip.decompress(body).decode().splitlines()
    header = json.loads(lines[0])
    rows, seqs = [], []
    for line in lines[1:]:
        obj = json.loads(line)
        seq, t = obj.pop("seq"), obj.pop("t")
        seqs.append(seq)
        rows.append((vehicle_id, header["feeder"], seq, header["session"], t, json.dumps(obj)))
    conn = await _peer_pool.get()
    try:
        async with conn.cursor() as cur:
            await cur.executemany(PEER_INSERT, rows)
        await conn.commit()
    finally:
        _peer_pool.queue.put_nowait(conn)
    return json.dumps({"acked": [[min(seqs), max(seqs)]]}).encode()


async def peer_app(scope, receive, send) -> None:
    """The peer: a POST with a gzip NDJSON batch, or each binary message of a WebSocket, stored by
    :func:`_peer_store` and answered with its acknowledgement."""
    if scope["type"] == "lifespan":
        while True:
            message = await receive()
            if message["type"] == "lifespan.startup":
                _peer_tokens.update(json.loads(Path(os.environ["BENCH_PEER_TOKENS"]).read_text()))
                await send({"type": "lifespan.startup.complete"})
            elif message["type"] == "lifespan.shutdown":
                await send({"type": "lifespan.shutdown.complete"})
                return
    headers = dict(scope["headers"])
    vehicle_id = _peer_tokens[headers[b"authorization"].decode().removeprefix("Bearer ")]
    if scope["type"] == "websocket":
        await receive()  # websocket.connect
        await send({"type": "websocket.accept"})
        while (message := await receive())["type"] == "websocket.receive":
            await send(
                {"type": "websocket.send", "text": (await _peer_store(vehicle_id, message["bytes"])).decode()}
            )
        return
    body = bytearray()
    while True:
        message = await receive()
        body += message.get("body", b"")
        if not message.get("more_body"):
            break
    answer = await _peer_store(vehicle_id, bytes(body))
    await send({"type": "http.response.start", "status": 200,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(answer)).encode())]})  # fmt: skip
    await send({"type": "http.response.body", "body": answer})


def make_peer_table(url: str) -> None:
    from sqlalchemy import text

    from app.db import make_engine

    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            conn.execute(text(f"DROP TABLE IF EXISTS {PEER_TABLE}"))
            conn.execute(text(f"CREATE TABLE {PEER_TABLE} (LIKE stream_samples INCLUDING ALL)"))
    finally:
        engine.dispose()


def count_peer(url: str) -> dict[int, tuple[int, int, int]]:
    from sqlalchemy import text

    from app.db import make_engine

    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            query = text(
                f"SELECT vehicle_id, count(*), count(DISTINCT seq), max(seq) FROM {PEER_TABLE} "
                f"WHERE feeder_id != '{WARM_UP_FEEDER}' GROUP BY vehicle_id"
            )
            return {v: (rows, distinct, top) for v, rows, distinct, top in conn.execute(query)}
    finally:
        engine.dispose()


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def _wait_listening(port: int, server: subprocess.Popen) -> None:
    deadline = time.time() + 120
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                return
        except OSError:
            if time.time() > deadline or server.poll() is not None:
                raise SystemExit("the server did not start") from None
            time.sleep(0.3)


def warm_up(port: int, fleet: list[tuple[int, str]], procs, quiet_cpu: float = 0.15, limit_s: float = 90.0):
    """One batch of feeder ``bench-warm-up`` from each of the first 8 vehicles at once (each its own connection,
    so that every server process likely takes one and opens a trip), then wait until the servers use less than
    ``quiet_cpu`` of a core for 2 s in a row (a process's one-time work: imports, compiling the live scorer's
    kernels): (seconds, CPU seconds) it took, so that the figures are of the steady state."""
    requests = []
    for vid, token in fleet[:8]:
        v = Vehicle(0, vid, token, 10.0, 1.0)
        v.header = json.dumps({"feeder": WARM_UP_FEEDER, "session": 1, "source": "bench/stream.py"})
        body, _ = v.batch(time.time())
        head = (
            f"POST /api/v1/stream HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAuthorization: {v.auth}\r\n"
            f"Content-Type: application/x-ndjson\r\nContent-Encoding: gzip\r\nContent-Length: {len(body)}\r\n\r\n"
        )
        requests.append(head.encode() + body)

    async def post(request: bytes) -> int:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        try:
            return (await _exchange(reader, writer, request))[0]
        finally:
            writer.close()

    async def post_all() -> list[int]:
        return await asyncio.gather(*(post(r) for r in requests))

    t0, cpu0 = time.time(), sum(tree_cpu_seconds(p.pid) for p in procs)
    statuses = asyncio.run(post_all())
    if set(statuses) != {200}:
        raise SystemExit(f"the warm-up batches got HTTP {statuses}")
    quiet, last = 0, cpu0
    while quiet < 4 and time.time() - t0 < limit_s:
        time.sleep(0.5)
        cpu = sum(tree_cpu_seconds(p.pid) for p in procs)
        quiet = quiet + 1 if cpu - last < quiet_cpu * 0.5 else 0
        last = cpu
    return time.time() - t0, last - cpu0


def run_phase(
    name: str,
    cmds: list[list[str]],
    env: dict,
    fleet,
    args,
    port: int,
    counter,
    url: str,
    pg_pid: int | None = None,
) -> dict:
    """Start ``cmds`` (the first is the HTTP server on ``port``), drive the fleet into it, stop them, count."""
    procs: list[subprocess.Popen] = []
    try:
        for i, cmd in enumerate(cmds):
            procs.append(
                subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=None if i == 0 else subprocess.DEVNULL)
            )
        _wait_listening(port, procs[0])
        stats_warm = warm_up(port, fleet, procs)
        if args.pg_statements:
            reset_statements(url)
            pg_cpu0 = pg_backend_cpu(pg_pid) if pg_pid else {}
            vacuums0 = autovacuum_runs(url)
        vehicles = [Vehicle(i, vid, tok, args.rate_hz, args.batch_s) for i, (vid, tok) in enumerate(fleet)]
        load_before = os.getloadavg()
        cpu_procs0 = [tree_cpu_seconds(p.pid) for p in procs]
        cpu_pg0 = tree_cpu_seconds(pg_pid) if pg_pid else None
        cpu_self0 = resource.getrusage(resource.RUSAGE_SELF)
        stats = asyncio.run(load(vehicles, port, args.duration_s, args.batch_s, args.transport))
        cpu_self1 = resource.getrusage(resource.RUSAGE_SELF)
        stats["cpu_pg"] = tree_cpu_seconds(pg_pid) - cpu_pg0 if pg_pid else None
        stats["cpu_procs"] = [tree_cpu_seconds(p.pid) - c0 for p, c0 in zip(procs, cpu_procs0, strict=True)]
        stats["cpu_server"] = sum(stats["cpu_procs"])
        stats["load"] = (load_before[0], os.getloadavg()[0])
        if args.pg_statements:
            stats["statements"] = top_statements(url, args.pg_statements)
            time.sleep(0.6)  # the statistics collector's figures
            stats["autovacuum"] = [
                (table, f"{v - vacuums0.get(table, (0, 0))[0]} + {a - vacuums0.get(table, (0, 0))[1]}")
                for table, (v, a) in autovacuum_runs(url).items()
                if (v, a) != vacuums0.get(table)
            ]
            if pg_pid:
                stats["pg_backends"] = {k: v - pg_cpu0.get(k, 0.0) for k, v in pg_backend_cpu(pg_pid).items()}
    finally:
        for proc in reversed(procs):
            proc.send_signal(signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
    stored = counter()
    stats["warm_up"] = stats_warm
    stats["cpu_client"] = (cpu_self1.ru_utime + cpu_self1.ru_stime) - (
        cpu_self0.ru_utime + cpu_self0.ru_stime
    )
    lost = doubled = gaps = unacked = 0
    for v in vehicles:
        rows, distinct, top = stored.get(v.vehicle_id, (0, 0, 0))
        doubled += rows - distinct
        if distinct != top:  # not the unbroken 1..top: a number is missing somewhere
            gaps += 1
        lost += max(0, v.acked_to - min(distinct, top))
        unacked += v.seq - v.acked_to
    stats.update(name=name, lost=lost, doubled=doubled, gaps=gaps, unacked=unacked,
                 rows=sum(r for r, _, _ in stored.values()))  # fmt: skip
    lat = stats["latency"]
    stats["p50"], stats["p99"], stats["max"] = pct(lat, 0.5), pct(lat, 0.99), max(lat)
    steady = stats["latency_steady"] or [float("nan")]
    stats["p50_steady"], stats["p99_steady"] = pct(steady, 0.5), pct(steady, 0.99)
    stats["sps"] = stats["acked"] / stats["elapsed_s"]
    return stats


def _split(cpu_procs: list[float]) -> str:
    """``(HTTP processes a s, job worker b s)`` when the jobs run in a worker process of their own."""
    return (
        f" (HTTP processes {cpu_procs[0]:.0f} s, job worker {cpu_procs[1]:.0f} s)"
        if len(cpu_procs) > 1
        else ""
    )


def report(stats: dict, args) -> None:
    print(f"[{stats['name']}] samples acknowledged: {stats['acked']:,} = {stats['sps']:,.0f} samples/s "
          f"(offered {args.vehicles * args.rate_hz:,.0f}/s; the slowest vehicle ended "
          f"{stats['behind']:.1f} s behind its schedule)")  # fmt: skip
    print(f"[{stats['name']}] acknowledgement latency: p50 {stats['p50'] * 1000:.0f} ms, p99 "
          f"{stats['p99'] * 1000:.0f} ms, max {stats['max'] * 1000:.0f} ms over {stats['requests']:,} requests "
          f"({stats['retries']} retried: {stats['statuses'] or 'none'}); sent after the first {STEADY_AFTER_S:g} s: "
          f"p50 {stats['p50_steady'] * 1000:.0f} ms, p99 {stats['p99_steady'] * 1000:.0f} ms")  # fmt: skip
    print(f"[{stats['name']}] lost (acknowledged, not stored): {stats['lost']}; doubled (stored twice): "
          f"{stats['doubled']}; vehicles with a gap in their numbers: {stats['gaps']}; never acknowledged by the "
          f"end: {stats['unacked']}; stored rows {stats['rows']:,}")  # fmt: skip
    print(f"[{stats['name']}] warm-up before the load (one batch, then until the server is quiet): "
          f"{stats['warm_up'][0]:.0f} s, {stats['warm_up'][1]:.0f} CPU seconds")  # fmt: skip
    batches = max(1, stats["requests"])
    pg = (
        ""
        if stats["cpu_pg"] is None
        else (f", PostgreSQL {stats['cpu_pg']:.0f} ({stats['cpu_pg'] / batches * 1000:.2f} ms per batch)")
    )
    print(f"[{stats['name']}] load average {stats['load'][0]:.1f} before, {stats['load'][1]:.1f} after; CPU "
          f"seconds: server {stats['cpu_server']:.0f}{_split(stats['cpu_procs'])} "
          f"({stats['cpu_server'] / batches * 1000:.2f} ms per batch){pg}, load generator "
          f"{stats['cpu_client']:.0f} over "
          f"{stats['elapsed_s']:.0f} s")  # fmt: skip
    backends = stats.get("pg_backends", {})
    for kind, cpu in sorted(backends.items(), key=lambda kv: -kv[1]):
        if cpu >= 0.05:
            print(f"[{stats['name']}] PostgreSQL processes {kind!r}: {cpu:.1f} CPU s")
    if backends and stats["cpu_pg"] is not None:
        print(f"[{stats['name']}] PostgreSQL processes that ended (autovacuum workers, closed connections) and the "
              f"postmaster: {stats['cpu_pg'] - sum(backends.values()):.1f} CPU s")  # fmt: skip
    for table, runs in stats.get("autovacuum", []):
        print(f"[{stats['name']}] autovacuum / autoanalyze runs of {table} during the load: {runs}")
    for calls, rows, total_ms, blocks, query in stats.get("statements", []):
        print(f"[{stats['name']}] {total_ms / batches:.3f} ms per batch, {calls:,} calls, {rows:,} rows, "
              f"{total_ms / max(calls, 1):.2f} ms and {blocks:.0f} blocks a call: {query}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=1000)
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--batch-s", type=float, default=1.0)
    ap.add_argument("--server-workers", type=int, default=1, help="uvicorn processes")
    ap.add_argument("--transport", choices=("http", "ws"), default="http",
                    help="a POST per batch, or one WebSocket per vehicle with a message per batch")  # fmt: skip
    ap.add_argument("--database-url", default=os.environ.get("ECOLEAF_BENCH_POSTGRES_URL"))
    ap.add_argument("--pg-port", type=int, default=54413, help="port of the throwaway PostgreSQL")
    ap.add_argument("--synchronous-commit", choices=("on", "off"), default="on",
                    help="the throwaway PostgreSQL's synchronous_commit (off: the CI cluster's setting)")  # fmt: skip
    ap.add_argument("--no-live-minutes", action="store_true", help="store only: no minute scored live")
    ap.add_argument("--no-peer", dest="peer", action="store_false", help="ecoleaf only, no bare-INSERT peer")
    ap.add_argument("--pg-statements", type=int, default=0, metavar="N",
                    help="load pg_stat_statements and print the N statements that took the most time")  # fmt: skip
    args = ap.parse_args()
    signal.signal(signal.SIGTERM, _interrupt)  # clean up (servers, throwaway PostgreSQL) on SIGTERM too

    pg = (
        None
        if args.database_url
        else ThrowawayPostgres(args.pg_port, args.synchronous_commit, statements=args.pg_statements > 0)
    )
    try:
        url = args.database_url or pg.start()
    except BaseException:
        if pg is not None:
            pg.stop()  # removes its folder (a port in use, say)
        raise
    data_dir = Path(tempfile.mkdtemp(prefix="ecoleaf-bench-data-"))
    try:
        fleet = make_fleet(url, args.vehicles)
        uvicorn = [sys.executable, "-m", "uvicorn", "--host", "127.0.0.1", "--log-level", "warning", "--workers",
                   str(args.server_workers), "--backlog", "4096", "--timeout-graceful-shutdown", "2"]  # fmt: skip
        phases = []
        if args.peer:
            make_peer_table(url)
            tokens = data_dir / "peer-tokens.json"
            tokens.write_text(json.dumps({tok: vid for vid, tok in fleet}))
            port = _free_port()
            env = {**os.environ, "BENCH_PEER_DSN": url.replace("postgresql+psycopg://", "postgresql://"),
                   "BENCH_PEER_TOKENS": str(tokens)}  # fmt: skip
            cmd = [*uvicorn, "--app-dir", str(ROOT / "bench"), "--port", str(port), "stream:peer_app"]
            phases.append(
                run_phase(
                    "peer", [cmd], env, fleet, args, port, lambda: count_peer(url), url, pg and pg.pid()
                )
            )
        port = _free_port()
        env = {
            **os.environ,
            "PYTHONPATH": str(ROOT),
            "ECOLEAF_DATABASE_URL": url,
            "ECOLEAF_DATA_DIR": str(data_dir),
            "ECOLEAF_WORKERS": "1" if args.server_workers == 1 else "0",
            "ECOLEAF_STREAM_IDLE_TIMEOUT_S": "600",
        }
        if args.no_live_minutes:
            env["ECOLEAF_LIVE_MAX_MINUTE_AGE_S"] = "0"
        cmds = [[*uvicorn, "--port", str(port), "--factory", "app.main:create_app"]]
        if args.server_workers > 1:
            cmds.append(
                [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())", "worker"]
            )
        phases.append(
            run_phase(
                "ecoleaf", cmds, env, fleet, args, port, lambda: count_stored(url), url, pg and pg.pid()
            )
        )
    finally:
        if pg is not None:
            pg.stop()
        shutil.rmtree(data_dir, ignore_errors=True)

    live = "off (--no-live-minutes)" if args.no_live_minutes else "on (one job per vehicle and minute)"
    print(f"vehicles: {args.vehicles} at {args.rate_hz:g} Hz in {args.batch_s:g} s batches ({args.transport}) for {args.duration_s:g} s "
          f"per phase; ecoleaf: {args.server_workers} uvicorn process(es), PostgreSQL (synchronous_commit {args.synchronous_commit if pg else 'as configured'}), live minutes "
          f"{live}; machine: {os.cpu_count()} cores")  # fmt: skip
    for stats in phases:
        report(stats, args)
    if len(phases) == 2:
        peer, ours = phases
        print(f"ratios ecoleaf / peer: samples/s {ours['sps'] / peer['sps']:.2f}, p50 {ours['p50'] / peer['p50']:.1f}, "
              f"p99 {ours['p99'] / peer['p99']:.1f} (after {STEADY_AFTER_S:g} s: p50 "
              f"{ours['p50_steady'] / peer['p50_steady']:.1f}, p99 {ours['p99_steady'] / peer['p99_steady']:.1f}), "
              f"server CPU seconds "
              f"{ours['cpu_server'] / max(peer['cpu_server'], 1e-9):.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
