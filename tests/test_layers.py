"""Imports run down the layers: the API may use services, never the reverse.

``app/api`` (routers, dependencies, the problem+json handler) sits on top. Services, readers, models, jobs and
the modules at the package root raise ``app.errors`` and know nothing of HTTP frameworks, so they can run in a
worker, the CLI or a test without an ASGI app. (The engine's own, stricter rule is tests/engine/test_purity.py.)
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

APP = Path(__file__).resolve().parents[1] / "app"
BELOW_API = ("services", "ingest", "models", "jobs", "schemas", "engine")
ROOT_MODULES = ("errors.py", "config.py", "db.py", "blobstore.py", "serialize.py", "metrics.py")
FORBIDDEN = ("app.api", "app.main", "fastapi", "starlette")


def _imported(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append((node.lineno, node.module))
    return names


def _violations(path: Path) -> list[str]:
    return [
        f"{path.parent.name}/{path.name}:{lineno} imports {name}"
        for lineno, name in _imported(path)
        if any(name == bad or name.startswith(bad + ".") for bad in FORBIDDEN)
    ]


def _below_api_files() -> list[Path]:
    files = [p for pkg in BELOW_API for p in sorted((APP / pkg).rglob("*.py"))]
    return files + [APP / name for name in ROOT_MODULES]


def test_nothing_below_the_api_imports_it():
    files = _below_api_files()
    assert len(files) > 40
    assert [v for f in files for v in _violations(f)] == []


@pytest.mark.parametrize(
    "source",
    ["from app.api.errors import NotFound", "import fastapi", "from starlette.requests import Request"],
)
def test_checker_catches_an_upward_import(tmp_path, source):
    module = tmp_path / "bad.py"
    module.write_text(source + "\n")
    assert _violations(module)
