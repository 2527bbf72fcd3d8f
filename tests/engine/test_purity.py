"""The engine stays pure: no web, database, validation, plotting or other app imports."""

import ast
from pathlib import Path

import pytest

ENGINE = Path(__file__).resolve().parents[2] / "app" / "engine"
FORBIDDEN = ("fastapi", "sqlalchemy", "pydantic", "pydantic_settings", "plotly", "starlette", "celery", "app")
ALLOWED_APP = ("app.engine",)


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
    return found


def _violations(path: Path) -> list[str]:
    bad = []
    for lineno, name in _imports(path):
        root = name.split(".")[0]
        if root in FORBIDDEN and not name.startswith(ALLOWED_APP):
            bad.append(f"{path.name}:{lineno} imports {name}")
    return bad


def test_engine_imports_nothing_forbidden():
    files = sorted(ENGINE.rglob("*.py"))
    assert files, "app/engine has no modules"
    bad = [v for f in files for v in _violations(f)]
    assert bad == []


@pytest.mark.parametrize(
    "source", ["import fastapi", "from sqlalchemy import select", "from app.db import x"]
)
def test_checker_catches_forbidden_imports(tmp_path, source):
    module = tmp_path / "bad.py"
    module.write_text(source + "\n")
    assert _violations(module)
