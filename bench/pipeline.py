"""Benchmark: one-hour trips uploaded through the API and scored by the production layout, against the engine alone.

The trips (``--trips``, default 100) are seeded synthetic one-hour drives of the diesel MPV from the demo's generator
(urban, rural and highway in turn, driving styles from eco to harsh, GPS tracks), cached as CSV under
``--cache-dir``. The server is tests/load_client.py's production layout: two uvicorn API processes and two
``ecoleaf worker`` processes of one job thread each (``--job-processes``, ``--job-threads``: one CPU-bound job per
process, as Celery's prefork pool runs them; two job threads in one process cost 20-25 % more CPU per job, the
GIL's hand-offs), on PostgreSQL (``--database-url``, else a throwaway durable server made with the machine's
``initdb``, as bench/stream.py's, whose CPU is then counted too).

- **peer**: ``app.engine.pipeline.score_trip`` on each parsed trip in this process (the engine alone), with the
  eco library the job would give it (the candidates of the trips scored before, merged in memory): CPU seconds
  per driving hour (``time.process_time`` around the call); the same with the built-in library only is printed
  beside it, and the CPU of reading the files (``app.ingest.read_trace``): reading the log and scoring it is what
  ``ecoleaf score FILE`` does without the service, so the service's CPU is also printed as a ratio to the two.
- **phase 1, scoring**: every trip POSTed (one client, back to back) and scored; trips per minute from the first
  upload to the last trip scored, and the CPU seconds of the API processes (up to the last upload: after it they
  only answer this script's status polls, printed apart), the workers and PostgreSQL per driving hour, as a ratio
  to the peer's (target: storage and jobs add < 20 %, a ratio < 1.20); and the same CPU as a ratio to the engine's
  own calls inside the jobs in the same minutes (each worker's ``ecoleaf_engine_cpu_seconds_total``, served with
  ``--metrics-port``): this shared machine's speed drifts by ±20 % from minute to minute, so a peer measured
  before the run can be off by as much; the two engine figures are printed side by side.
- **phase 2, reads while scoring**: ``--read-trips`` more trips uploaded while two signed-in readers GET the
  overview (API), the trips list (API) and a trip's page in turn (0.1 s apart) until they are scored: p50/p99
  per kind and over all GETs (target p99 < 100 ms), and the same GETs' time in the server (its Server-Timing
  header: arrival to the response's start), which tells the server's work from queueing and transfer.

Warm-up trips (five minutes; two per job thread, so that every API process and every worker has scored one,
numba's compiled kernels loaded) are scored before anything is measured.

Run: ``.venv/bin/python bench/pipeline.py [--trips 100] [--read-trips 20] [--database-url URL]``
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime, timedelta
from functools import partial
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx

from bench.stream import ThrowawayPostgres
from tests.load_client import (
    Recorder,
    csv_bytes,
    percentile,
    production_stack,
    synthetic_trace,
    tree_cpu_seconds,
    wait_scored,
)

ROADS = ("urban", "rural", "highway")
ENGINE_CPU = "ecoleaf_engine_cpu_seconds_total"  # the workers' counter of the engine's CPU inside their jobs
HOUR_S = 3600.0


def trip_files(n: int, cache: Path, *, first_seed: int = 9000, duration_s: float = HOUR_S) -> list[Path]:
    """``n`` seeded synthetic trips as CSV files in ``cache`` (made once; re-runs read them)."""
    cache.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(n):
        seed = first_seed + k
        path = cache / f"trip-{seed}-{ROADS[k % 3]}-{duration_s:.0f}s.csv"
        if not path.exists():
            trace = synthetic_trace(ROADS[k % 3], seed, duration_s, level=(k % 5) / 4)
            path.write_bytes(csv_bytes(trace))
        paths.append(path)
    return paths


def engine_cpu_seconds(paths: list[Path], *, growing_library: bool = True) -> tuple[float, float, float]:
    """The peer: CPU seconds of ``app.ingest.read_trace`` of each trip's file and of ``pipeline.score_trip`` on
    the parsed trip, and the wall seconds of the latter (warmed up first): what ``ecoleaf score FILE`` does.

    With ``growing_library`` the engine gets what the scoring job gives it: the eco library with the candidates
    of the trips scored before (the job loads them from the database; here they are merged in memory, outside
    the timed call), so the peer's engine work is the job's. Without, every trip gets the built-in library."""
    from app.engine import pipeline
    from app.engine.eco_library import EcoLibrary
    from app.ingest import read_trace

    pipeline.score_trip(read_trace(paths[0].read_bytes(), paths[0].name).data, "diesel_mpv")
    library = EcoLibrary(fleet="bench", vehicle_class="")
    read = cpu = wall = 0.0
    for path in paths:
        data = path.read_bytes()
        c0 = time.process_time()
        parsed = read_trace(data, path.name)
        c1, w1 = time.process_time(), time.perf_counter()
        result = pipeline.score_trip(parsed.data, "diesel_mpv", eco_library=library, driver="driver:1")
        read, cpu, wall = read + c1 - c0, cpu + time.process_time() - c1, wall + time.perf_counter() - w1
        if growing_library:
            library = library.with_candidates(m.candidate for m in result.minutes if m.candidate is not None)
    return read, cpu, wall


def upload_all(
    client: httpx.Client, token: str, driver_id: int, paths: list[Path], recorder: Recorder
) -> set[int]:
    ids = set()
    for k, path in enumerate(paths):
        started_at = datetime.now(UTC).replace(microsecond=0) - timedelta(hours=2 * k + 2)
        send = partial(client.post, "/api/v1/trips", files={"file": (path.name, path.read_bytes())},
                       data={"driver_id": str(driver_id), "started_at": started_at.isoformat()},
                       headers={"Authorization": f"Bearer {token}", "Idempotency-Key": path.stem})  # fmt: skip
        r = recorder.timed("upload", send)
        if r is None:  # cut off (status 0 in the figures): the same key again, as a client retries
            r = recorder.timed("upload", send)
        if r is None or r.status_code not in (200, 202):
            raise SystemExit(f"upload of {path.name} failed: {r and r.text}")
        ids.add(r.json()["id"])
    return ids


def server_ms(response: httpx.Response | None) -> float | None:
    """The server's time to the response's start [ms], from its ``Server-Timing: app;dur=`` header."""
    timing = response.headers.get("server-timing", "") if response is not None else ""
    return float(timing.split("dur=", 1)[1].split(",")[0]) if "app;dur=" in timing else None


def reader(
    url: str,
    token: str,
    email: str,
    trip_ids: list[int],
    recorder: Recorder,
    stop: threading.Event,
    in_server: list[float],
):
    """Read the overview, the trips list and a trip page in turn until ``stop``; each recorded request's
    server time (Server-Timing) goes to ``in_server``."""
    from tests.signin import BROWSER_ACCEPT, sign_in

    api = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=url, timeout=60) as client:
        if sign_in(client, email).status_code != 303:
            raise SystemExit("the reader could not sign in")
        warm, k = Recorder(), 0
        while not stop.is_set():
            into = (
                warm if k < 2 else recorder
            )  # two unrecorded rounds first: each process's first page render
            trip_id = trip_ids[k % len(trip_ids)]
            for kind, send in (
                ("overview", partial(client.get, "/api/v1/fleet/overview", headers=api)),
                ("trips-list", partial(client.get, "/api/v1/trips", params={"limit": 50}, headers=api)),
                ("trip-page", partial(client.get, f"/trips/{trip_id}", headers={"Accept": BROWSER_ACCEPT})),
            ):
                ms = server_ms(into.timed(kind, send))
                if into is recorder and ms is not None:
                    in_server.append(ms)
            k += 1
            stop.wait(0.1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trips", type=int, default=100, help="one-hour trips scored in phase 1")
    ap.add_argument(
        "--read-trips", type=int, default=20, help="one-hour trips scored in phase 2, under reads (>= 1)"
    )
    ap.add_argument("--api-processes", type=int, default=2, help="uvicorn API processes")
    ap.add_argument("--job-processes", type=int, default=2, help="`ecoleaf worker` processes")
    ap.add_argument("--job-threads", type=int, default=1, help="job threads per worker process")
    ap.add_argument("--database-url", default=os.environ.get("ECOLEAF_BENCH_POSTGRES_URL"))
    ap.add_argument("--pg-port", type=int, default=54414, help="port of the throwaway PostgreSQL")
    ap.add_argument("--cache-dir", type=Path, default=Path(tempfile.gettempdir()) / "ecoleaf-bench-pipeline")
    args = ap.parse_args()

    from app.db import make_engine, make_session_factory, migrate
    from tests.conftest import make_tenant
    from tests.signin import give_password

    t0 = time.perf_counter()
    paths = trip_files(args.trips + args.read_trips, args.cache_dir)
    warm = trip_files(
        2 * args.job_processes * args.job_threads, args.cache_dir, first_seed=8000, duration_s=300.0
    )
    print(
        f"{len(paths)} one-hour trips ready in {time.perf_counter() - t0:.0f} s ({args.cache_dir})",
        flush=True,
    )
    scored, reads = paths[: args.trips], paths[args.trips :]
    hours = len(scored) * HOUR_S / 3600.0
    _, plain_cpu, _ = engine_cpu_seconds(scored, growing_library=False)
    read_cpu, engine_cpu, engine_wall = engine_cpu_seconds(scored)
    print(f"peer: pipeline.score_trip in-process, {len(scored)} trips, the library growing as in the job: "
          f"{engine_cpu:.1f} CPU s ({engine_wall:.1f} s wall) = {engine_cpu / hours:.3f} CPU s per driving hour "
          f"(the built-in library only: {plain_cpu / hours:.3f}); reading the files (app.ingest.read_trace) "
          f"{read_cpu / hours:.3f} CPU s per driving hour", flush=True)  # fmt: skip

    pg = None if args.database_url else ThrowawayPostgres(args.pg_port)
    url = args.database_url or pg.start()
    data_dir = Path(tempfile.mkdtemp(prefix="ecoleaf-bench-pipeline-")) / "var"
    try:
        migrate(url)
        engine = make_engine(url)
        tenant = make_tenant(make_session_factory(engine), "Bench Fleet")
        give_password(make_session_factory(engine), "manager@bench-fleet.test")
        engine.dispose()
        pg_pid = int((pg.dir / "data" / "postmaster.pid").read_text().split()[0]) if pg else None
        layout = {
            "processes": args.api_processes,
            "job_processes": args.job_processes,
            "job_threads": args.job_threads,
        }
        with production_stack(url, data_dir, **layout) as stack:
            recorder = Recorder()
            manager = tenant.auth("manager")
            with httpx.Client(base_url=stack.url, timeout=300) as client:
                warm_ids = upload_all(client, tenant.tokens["vehicle"], tenant.driver_id, warm, Recorder())
                wait_scored(client, manager, warm_ids, 600)

                def cpu() -> list[float]:  # API processes, workers, PostgreSQL
                    workers = sum(tree_cpu_seconds(pid) for pid in stack.pids[1:])
                    return [
                        tree_cpu_seconds(stack.pids[0]),
                        workers,
                        tree_cpu_seconds(pg_pid) if pg_pid else 0.0,
                    ]

                api_pids = stack.api_pids()
                engine0 = stack.worker_counter(ENGINE_CPU)
                load0, cpu0, began = os.getloadavg()[0], cpu(), time.perf_counter()
                ids = upload_all(client, tenant.tokens["vehicle"], tenant.driver_id, scored, recorder)
                uploaded, cpu_uploaded = time.perf_counter() - began, cpu()
                statuses = wait_scored(client, manager, ids, 3600)
                parts = [b - a for a, b in zip(cpu0, cpu(), strict=True)]
                in_jobs = stack.worker_counter(ENGINE_CPU) - engine0
                # the API processes' CPU after the last upload is this script's status polls (wait_scored asks
                # for the trips list every 0.5 s), not the service's work: counted up to the last upload only
                polls = parts[0] - (cpu_uploaded[0] - cpu0[0])
                parts[0] -= polls
                elapsed, server_cpu, load1 = time.perf_counter() - began, sum(parts), os.getloadavg()[0]
                failed = sorted(t for t, s in statuses.items() if s != "scored")

                reads_recorder, stop, in_server = Recorder(), threading.Event(), []
                readers = [threading.Thread(target=reader, args=(stack.url, tenant.tokens["manager"],
                                                                 "manager@bench-fleet.test", sorted(ids),
                                                                 reads_recorder, stop, in_server))
                           for _ in range(2)]  # fmt: skip
                for thread in readers:
                    thread.start()
                began2 = time.perf_counter()
                more = upload_all(client, tenant.tokens["vehicle"], tenant.driver_id, reads, Recorder())
                wait_scored(client, manager, more, 3600)
                stop.set()
                for thread in readers:
                    thread.join(60)
                elapsed2 = time.perf_counter() - began2
                replaced = len(api_pids - stack.api_pids())
    finally:
        if pg is not None:
            pg.stop()
        shutil.rmtree(data_dir.parent, ignore_errors=True)

    ratio = (server_cpu / hours) / (engine_cpu / hours)
    pg_note = (
        "API processes + workers + PostgreSQL" if pg else "API processes + workers (PostgreSQL not counted)"
    )
    print(
        f"layout: {args.api_processes} API processes, {args.job_processes} worker process(es) x {args.job_threads} job thread(s); "
        f"machine: {os.cpu_count()} cores; load average {load0:.1f} at the start of phase 1, {load1:.1f} at its end; "
        f"API processes replaced by uvicorn's supervisor (a missed health check) in phases 1-2: {replaced}"
    )
    print(f"phase 1: {len(scored)} one-hour trips uploaded in {uploaded:.0f} s, all scored after {elapsed:.0f} s = "
          f"{60 * len(scored) / elapsed:.1f} trips per minute ({len(failed)} not scored: {failed or 'none'})")  # fmt: skip
    print(f"phase 1: CPU s per driving hour: API processes {parts[0] / hours:.3f} (up to the last upload; the "
          f"status polls after it, {polls:.1f} CPU s, not counted), workers {parts[1] / hours:.3f}, "
          f"PostgreSQL {parts[2] / hours:.3f}")  # fmt: skip
    print(f"phase 1: {server_cpu:.1f} CPU s ({pg_note}) = {server_cpu / hours:.3f} CPU s per driving hour; ratio to "
          f"the engine alone {ratio:.2f} (target < 1.20: {'met' if ratio < 1.2 else 'MISSED'})")  # fmt: skip
    file_ratio = server_cpu / (read_cpu + engine_cpu)
    print(f"phase 1: ratio to the engine alone on the files (read_trace + score_trip, `ecoleaf score FILE`'s "
          f"work; the service adds storage, HTTP and jobs) {file_ratio:.2f} (target < 1.20: "
          f"{'met' if file_ratio < 1.2 else 'MISSED'})")  # fmt: skip
    in_ratio = server_cpu / in_jobs
    print(f"phase 1: the engine's calls inside the scoring jobs (the workers' {ENGINE_CPU}, same minutes): "
          f"{in_jobs / hours:.3f} CPU s per driving hour ({in_jobs / engine_cpu:.2f}x the peer's, measured before "
          f"the run); all CPU {in_ratio:.2f}x the engine's in the same minutes (target < 1.20: "
          f"{'met' if in_ratio < 1.2 else 'MISSED'})")  # fmt: skip
    for figures in recorder.figures(elapsed):
        print(f"phase 1: {figures.line()}")
    for figures in reads_recorder.figures(elapsed2):
        print(f"phase 2 ({len(reads)} trips scoring, {elapsed2:.0f} s): {figures.line()}")
    all_ms = [1000 * s for _, status, s in reads_recorder.calls]
    if all_ms:
        p99 = percentile(all_ms, 0.99)
        errors = sum(1 for _, status, _ in reads_recorder.calls if status != 200)
        print(f"phase 2: all {len(all_ms)} GETs p50 {percentile(all_ms, 0.5):.1f} ms, p99 {p99:.1f} ms (target < 100 ms: "
              f"{'met' if p99 < 100 else 'MISSED'}); not 200: {errors}")  # fmt: skip
    if (
        in_server
    ):  # what of it the server spent (to the response's start), the rest queueing, transfer, client
        print(f"phase 2: the same GETs in the server (Server-Timing): p50 {percentile(in_server, 0.5):.1f} ms, "
              f"p99 {percentile(in_server, 0.99):.1f} ms")  # fmt: skip
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
