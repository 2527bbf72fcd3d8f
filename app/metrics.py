"""The process's Prometheus metrics: counters and histograms that the API, the services and the job workers
update (no web framework here, so a worker or the CLI imports it without an ASGI app).

The API serves them on ``GET /metrics`` with the database's gauges (:mod:`app.observability`); a separate
``ecoleaf worker --metrics-port N`` serves its own (:func:`serve_worker_metrics`). Names and meanings:
docs/operations.md, "Health, logs and metrics".

Several processes behind one port (``uvicorn --workers N``) answer a scrape in turn, each with its own counts;
with ``PROMETHEUS_MULTIPROC_DIR`` set (prometheus_client's multiprocess mode, read when prometheus_client is
imported: an empty folder shared by the host's API and worker processes, emptied before they start) every process
keeps its values in a file there and ``GET /metrics`` answers the sums over all of them
(:func:`exposition_registry`), whichever process it reaches.
"""

from __future__ import annotations

import os
import time
from functools import wraps

from prometheus_client import CollectorRegistry, Counter, Histogram

#: The process's own metrics (one registry per process, as Prometheus scrapes each process).
REGISTRY = CollectorRegistry(auto_describe=True)
UPLOADS = Counter(
    "ecoleaf_uploads",
    "Trip uploads answered, by outcome (accepted | rejected) and reason (the problem code; 'ok' when accepted).",
    ["outcome", "reason"],
    registry=REGISTRY,
)
STREAM_SAMPLES = Counter(
    "ecoleaf_stream_samples_acked", "Stream samples acknowledged (POST /api/v1/stream).", registry=REGISTRY
)
JOB_SECONDS = Histogram(
    "ecoleaf_job_seconds",
    "Run time of a job handler by kind (score_trip is the scoring time) and status (done | failed).",
    ["kind", "status"],
    buckets=(0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 900),
    registry=REGISTRY,
)
JOB_CPU_SECONDS = Counter(
    "ecoleaf_job_cpu_seconds",
    "CPU time of job handlers by kind (the running thread's CPU: time.thread_time).",
    ["kind"],
    registry=REGISTRY,
)
ENGINE_CPU_SECONDS = Counter(
    "ecoleaf_engine_cpu_seconds",
    "CPU time of the engine's trip scoring calls (app.engine.pipeline.score_trip) inside the scoring jobs; "
    "job CPU minus this is what storage and the job's bookkeeping add.",
    registry=REGISTRY,
)


def exposition_registry() -> CollectorRegistry:
    """What ``GET /metrics`` answers: :data:`REGISTRY`, or in multiprocess mode (``PROMETHEUS_MULTIPROC_DIR``)
    a registry of the values of every process that shares the folder, summed (module docstring)."""
    folder = os.environ.get("PROMETHEUS_MULTIPROC_DIR")
    if not folder:
        return REGISTRY
    from prometheus_client import multiprocess

    registry = CollectorRegistry()
    multiprocess.MultiProcessCollector(registry, path=folder)
    return registry


def serve_worker_metrics(port: int, host: str = "127.0.0.1", *, every_process: bool = False) -> None:
    """Serve this process's metrics (``ecoleaf worker``: its jobs' run and CPU time) in a daemon thread on
    ``host:port``, the Prometheus text format at any path; the database's gauges stay on the API's /metrics.
    Its own values even in multiprocess mode (the API's /metrics has them in its sums too), unless
    ``every_process``: the sums over the folder's processes (a Celery worker's pool children)."""
    from prometheus_client import start_http_server

    start_http_server(port, addr=host, registry=exposition_registry() if every_process else REGISTRY)


def instrument_jobs() -> None:
    """Time every registered job handler (once per handler, whatever the number of apps)."""
    from app.jobs import JOB_HANDLERS

    for kind, handler in list(JOB_HANDLERS.items()):
        if getattr(handler, "_ecoleaf_timed", False):
            continue

        def timed(*args, _handler=handler, _kind=kind, **kwargs):
            started, cpu = time.perf_counter(), time.thread_time()
            status = "failed"
            try:
                result = _handler(*args, **kwargs)
                status = "done"
                return result
            finally:
                JOB_SECONDS.labels(_kind, status).observe(time.perf_counter() - started)
                JOB_CPU_SECONDS.labels(_kind).inc(time.thread_time() - cpu)

        timed = wraps(handler)(timed)
        timed._ecoleaf_timed = True
        JOB_HANDLERS[kind] = timed
