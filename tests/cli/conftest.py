"""Fixtures of the command-line tests."""

from __future__ import annotations

import pytest

from app.config import get_settings


@pytest.fixture
def cli_env(tmp_path, monkeypatch):
    """A process environment for ``ecoleaf`` commands: a fresh data folder (its SQLite database), no workers."""
    monkeypatch.setenv("ECOLEAF_DATA_DIR", str(tmp_path / "var"))
    monkeypatch.delenv("ECOLEAF_DATABASE_URL", raising=False)
    monkeypatch.setenv("ECOLEAF_WORKERS", "0")
    get_settings.cache_clear()
    yield tmp_path
    get_settings.cache_clear()
