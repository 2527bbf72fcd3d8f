"""``make test``: the whole suite as two pytest sessions side by side, each line of their output prefixed.

Much of the suite waits rather than computes (feeders replaying logs in real time, servers starting, Chromium
drawing pages), so two sessions on the two cores of a CI machine finish in about two thirds of the time of one.
Each shard is an ordinary, complete pytest session — its own run log and secret grep (tests/log_capture.py), its
own session databases (SQLite files, PostgreSQL schemas of their own), its own summary — so nothing about a test
changes with the split; only what runs beside it.

- :data:`SHARDS`: the first shard is the folders of mostly waiting tests (the feeder, the browser) and the
  dashboard pages; the second is everything else (a new test folder lands there by itself). On a fresh clone in CI
  (2026-12-18 11:09 UTC, a slow hour of this 2-core machine) the feeder and browser took 836 s and the rest 1130 s,
  1139 s in all, the whole `.ci/run` 23 min; one session of the suite had reached 41 % in 22 minutes in the hour
  before (1326 s for all of it that morning). The pages (≈ 100 s) have since moved over to even the shards out. Every test that uses the shared Redis server
  (``ECOLEAF_TEST_REDIS_URL``: tests/api, tests/jobs) is in the second shard, so no two sessions share its queues
  or channels; the fault tests that stop a server run their own (tests/reliability/pg_cluster.py, a private
  ``redis-server``).
- The exit status is the first non-zero shard status (so a failure, a leak found by the secret grep, an error
  in collection all fail the run), else 0. A test that hangs fails by itself after pyproject's default
  pytest-timeout (600 s), named and with every thread's stack, and its shard goes on.
- ``python -m tests.run_shards ARGS...`` with arguments runs one ordinary session with them instead (``make test
  PYTEST_ARGS="tests/ingest -x"``).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIRST = ("tests/feeder", "tests/browser", "tests/frontend")
#: (name, pytest arguments) of each shard
SHARDS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("a", FIRST),
    ("b", ("tests", *(f"--ignore={p}" for p in FIRST))),
)


def _pump(name: str, stream, out, lock: threading.Lock) -> None:
    for line in iter(stream.readline, b""):
        with lock:
            out.write(f"[{name}] ".encode() + line)
            out.flush()
    stream.close()


def run(shards=SHARDS, *, python: str = sys.executable, out=None) -> int:
    """Run ``shards`` side by side (module docstring); returns the run's exit status."""
    out = out if out is not None else sys.stdout.buffer
    lock = threading.Lock()
    began = time.monotonic()
    procs, pumps = [], []
    for name, args in shards:
        proc = subprocess.Popen(
            [python, "-m", "pytest", *args],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=dict(os.environ),
        )
        pump = threading.Thread(target=_pump, args=(name, proc.stdout, out, lock), daemon=True)
        pump.start()
        procs.append((name, proc))
        pumps.append(pump)
    codes = []
    for (name, proc), pump in zip(procs, pumps, strict=True):
        codes.append((name, proc.wait()))
        pump.join()
    with lock:
        summary = ", ".join(f"shard {name} exit {code}" for name, code in codes)
        out.write(f"run_shards: {summary}; {time.monotonic() - began:.0f} s in all\n".encode())
        out.flush()
    return next((code for _, code in codes if code != 0), 0)


def main(argv: list[str]) -> int:
    if argv:  # a chosen part of the suite: one ordinary session
        return subprocess.call([sys.executable, "-m", "pytest", *argv], cwd=ROOT)
    return run()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
