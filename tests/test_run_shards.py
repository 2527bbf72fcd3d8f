"""tests/run_shards.py: the shards run side by side, every line says its shard, any failing shard fails the run."""

from __future__ import annotations

import io
import sys

from tests import run_shards

SLEEPER = """import time
from pathlib import Path


def test_{name}():
    start = time.time()
    time.sleep(6.0)
    Path({out!r}).write_text(f"{{start}} {{time.time()}}")
    assert {ok}
"""


def test_shards_run_side_by_side_and_a_failing_one_fails_the_run(tmp_path):
    for name, ok in (("ok", True), ("bad", False)):
        body = SLEEPER.format(name=name, out=str(tmp_path / f"{name}.span"), ok=ok)
        (tmp_path / f"test_{name}.py").write_text(body)
    out = io.BytesIO()
    shards = tuple(
        (name, ("-p", "no:cacheprovider", str(tmp_path / f"test_{name}.py"))) for name in ("ok", "bad")
    )
    assert run_shards.run(shards, python=sys.executable, out=out) == 1
    lines = out.getvalue().decode().splitlines()
    assert any(line.startswith("[ok] ") and "1 passed" in line for line in lines), lines
    assert any(line.startswith("[bad] ") and "1 failed" in line for line in lines), lines
    assert lines[-1].startswith("run_shards: shard ok exit 0, shard bad exit 1; "), lines[-1]
    # side by side: each test's six seconds overlap the other's
    (a0, a1), (b0, b1) = (
        [float(x) for x in (tmp_path / f"{n}.span").read_text().split()] for n in ("ok", "bad")
    )
    assert a0 < b1 and b0 < a1, (a0, a1, b0, b1)


def test_the_shards_cover_the_suite_once():
    first, second = run_shards.SHARDS
    assert second[1][0] == "tests" and {f"--ignore={p}" for p in first[1]} == set(second[1][1:])


def test_a_hung_test_fails_on_its_own_rather_than_silencing_its_shard(request) -> None:
    """pyproject's default pytest-timeout (600 s, the slowest test passing in about 80 s) applies to every test
    without a mark of its own, this one included: a test that hangs fails with its stacks, named, and its shard
    goes on."""
    assert request.config.getini("timeout") == "600"
    assert request.node.get_closest_marker("timeout") is None
    assert request.config.pluginmanager.hasplugin("timeout")
