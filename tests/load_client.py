"""Load on a real server, shared by tests/reliability/test_load.py and bench/pipeline.py.

- :func:`production_stack`: the production layout on 127.0.0.1: ``uvicorn --workers N`` (N API processes
  behind one port, ``ECOLEAF_WORKERS=0``) and one ``ecoleaf worker`` process that runs the jobs (operations.md:
  local job threads in one process per database);
- :func:`synthetic_trace`, :func:`csv_bytes`: a seeded trip of the engine's traffic generator with a GPS track (the
  demo's), as the canonical CSV an upload sends;
- :class:`Recorder`: timed requests per kind, their statuses, and the figures (throughput, p50/p95/p99);
- :func:`wait_scored`: poll trips until none is queued or processing;
- :func:`tree_cpu_seconds`: CPU seconds of a process and its children (from /proc).
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx

from tests.live_server import ServerProcess, child_output, free_port
from tests.samples import ROOT

MAIN = [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())"]


@dataclass(frozen=True)
class Stack:
    url: str
    pids: tuple[int, ...]  # the uvicorn supervisor (its API processes are its children), then the job workers
    worker_metrics: tuple[
        str, ...
    ] = ()  # each job worker's Prometheus endpoint (ecoleaf worker --metrics-port)

    def cpu_seconds(self) -> float:
        return sum(tree_cpu_seconds(pid) for pid in self.pids)

    def worker_counter(self, name: str) -> float:
        """The sum over the job workers of the Prometheus sample ``name`` as the text format writes it (with its
        labels, if any: ``ecoleaf_job_cpu_seconds_total{kind="score_trip"}``), 0 for a worker without it yet."""
        total = 0.0
        for url in self.worker_metrics:
            for line in httpx.get(url, timeout=10).text.splitlines():
                if line.startswith(name + " "):
                    total += float(line.split()[1])
        return total

    def api_pids(self) -> set[int]:
        """The API processes now (uvicorn's supervisor replaces one that misses its health check)."""
        return set(map(int, Path(f"/proc/{self.pids[0]}/task/{self.pids[0]}/children").read_text().split()))


@contextmanager
def production_stack(
    database_url: str,
    data_dir: Path,
    *,
    processes: int = 2,
    job_processes: int = 1,
    job_threads: int = 2,
    environ=None,
    **settings,
) -> Iterator[Stack]:
    """``processes`` uvicorn API processes on one port and ``job_processes`` × ``ecoleaf worker --threads
    job_threads`` on the same database and data folder; ``environ`` and ``settings`` as ServerProcess's. The workers' log is
    ``data_dir``/../worker.log."""
    server = ServerProcess(
        database_url, data_dir, free_port(), processes=processes, workers=0, environ=environ, **settings
    )
    log = open(Path(data_dir).parent / "worker.log", "wb")  # noqa: SIM115 - closed below, after the worker
    workers: list[subprocess.Popen] = []
    try:
        server.start()  # first: the processes' imports (seconds of CPU each) do not compete for the cores
        ports = [free_port() for _ in range(job_processes)]
        for port in ports:
            command = [*MAIN, "worker", "--threads", str(job_threads), "--metrics-port", str(port)]
            workers.append(subprocess.Popen(command, cwd=ROOT, env=server.env, stdout=log, stderr=log))
        metrics = tuple(f"http://127.0.0.1:{port}/" for port in ports)
        yield Stack(server.url, (server.proc.pid, *(w.pid for w in workers)), metrics)
    finally:
        server.stop()
        for worker in workers:
            worker.send_signal(signal.SIGTERM)
        for worker in workers:
            try:
                worker.wait(60)
            except subprocess.TimeoutExpired:
                worker.kill()
                worker.wait(10)
        log.close()
        child_output("workers", (Path(data_dir).parent / "worker.log").read_bytes())


def synthetic_trace(road: str, seed: int, duration_s: float, level: float = 0.35):
    """A seeded synthetic car-following trip of the diesel MPV (the demo's generator: a driving style ``level``
    from 0 = eco to 1 = harsh, with a GPS track), indexed by ``t_s``."""
    from app.services.demo import _synthetic_trace

    return _synthetic_trace(road, seed, level, duration_s=duration_s)


def csv_bytes(trace, start_s: float = 0.0, duration_s: float | None = None) -> bytes:
    """Canonical CSV of ``trace`` (or of its window from ``start_s`` for ``duration_s``, its clock from 0)."""
    if duration_s is not None:
        trace = trace.loc[start_s : start_s + duration_s]
        trace = trace.set_axis(trace.index - trace.index[0])
    return trace.to_csv(index_label="t_s", float_format="%.9g").encode()


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def percentile(values: list[float], q: float) -> float:
    """The nearest-rank ``q`` quantile (0 < q ≤ 1) of ``values``."""
    ordered = sorted(values)
    return ordered[max(0, min(len(ordered) - 1, int(q * len(ordered) + 0.999999) - 1))]


@dataclass(frozen=True)
class Figures:
    kind: str
    count: int
    per_s: float
    p50_ms: float
    p95_ms: float
    p99_ms: float
    max_ms: float
    statuses: dict[int, int]

    def line(self) -> str:
        codes = ", ".join(f"{code}: {n}" for code, n in sorted(self.statuses.items()))
        return (
            f"{self.kind:<14} {self.count:>6} req {self.per_s:>7.1f}/s   p50 {self.p50_ms:>7.1f} ms  "
            f"p95 {self.p95_ms:>7.1f} ms  p99 {self.p99_ms:>7.1f} ms  max {self.max_ms:>7.1f} ms   [{codes}]"
        )


class Recorder:
    """Thread-safe record of (kind, status, seconds) per request; status 0 is a transport error."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.calls: list[tuple[str, int, float]] = []

    def timed(self, kind: str, send: Callable[[], httpx.Response]) -> httpx.Response | None:
        """``send()`` timed under ``kind``; None after a transport error (recorded as status 0)."""
        t0 = time.perf_counter()
        try:
            response = send()
        except httpx.TransportError:
            response = None
        elapsed = time.perf_counter() - t0
        with self._lock:
            self.calls.append((kind, 0 if response is None else response.status_code, elapsed))
        return response

    def statuses(self) -> Counter:
        with self._lock:
            return Counter(status for _, status, _ in self.calls)

    def figures(self, elapsed_s: float, since: int = 0) -> list[Figures]:
        """Per kind (in order of first use), over the calls from index ``since`` on, in ``elapsed_s``."""
        with self._lock:
            calls = self.calls[since:]
        out = []
        for kind in dict.fromkeys(k for k, _, _ in calls):
            ms = [1000.0 * s for k, _, s in calls if k == kind]
            codes = Counter(status for k, status, _ in calls if k == kind)
            quantiles = [percentile(ms, q) for q in (0.5, 0.95, 0.99)]
            out.append(Figures(kind, len(ms), len(ms) / elapsed_s, *quantiles, max(ms), dict(codes)))
        return out


def wait_scored(client: httpx.Client, headers: dict[str, str], trip_ids: set[int], timeout_s: float) -> dict:
    """Poll ``GET /api/v1/trips`` until none of ``trip_ids`` is queued or processing, or ``timeout_s`` passed;
    {trip_id: status}. A poll cut off (a transport error) is asked again."""
    deadline = time.monotonic() + timeout_s
    while True:
        statuses, offset = {}, 0
        while True:
            try:
                page = client.get("/api/v1/trips", params={"limit": 500, "offset": offset}, headers=headers)
            except httpx.TransportError:  # a poll, not what is measured: ask again
                time.sleep(0.5)
                continue
            page.raise_for_status()
            items = page.json()["items"]
            statuses.update({t["id"]: t["status"] for t in items if t["id"] in trip_ids})
            offset += len(items)
            if not items or offset >= page.json()["total"]:
                break
        busy = [t for t in trip_ids if statuses.get(t) in (None, "queued", "processing")]
        if not busy or time.monotonic() > deadline:
            return statuses
        time.sleep(0.5)


def tree_cpu_seconds(pid: int) -> float:
    """utime + stime of ``pid``, its waited-for children and its live descendants [s] (from /proc)."""
    total, pids = 0.0, [pid]
    while pids:
        p = pids.pop()
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            total += sum(int(x) for x in fields[11:15]) / os.sysconf("SC_CLK_TCK")
            pids += [int(c) for c in Path(f"/proc/{p}/task/{p}/children").read_text().split()]
        except (FileNotFoundError, ProcessLookupError):
            continue
    return total
