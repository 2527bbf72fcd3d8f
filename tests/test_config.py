"""Settings: ECOLEAF_* environment, defaults, and the refusal to run production with the default secret."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from app.cli import main
from app.config import DEFAULT_SECRET_KEY, Settings, get_settings


def test_defaults(monkeypatch) -> None:
    for name in ("ECOLEAF_DATA_DIR", "ECOLEAF_DATABASE_URL", "ECOLEAF_ENV", "ECOLEAF_SECRET_KEY"):
        monkeypatch.delenv(name, raising=False)
    settings = Settings(_env_file=None)
    assert settings.env == "development"
    assert settings.max_upload_bytes == 200 * 1024 * 1024
    assert settings.workers == 1 and settings.job_backend == "local"
    assert settings.sqlalchemy_url == f"sqlite:///{(Path('var') / 'ecoleaf.db').resolve()}"
    assert settings.blob_dir == Path("var") / "blobs"
    assert settings.trace_dir == Path("var") / "traces"


def test_environment_variables(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("ECOLEAF_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("ECOLEAF_MAX_UPLOAD_BYTES", "1234")
    monkeypatch.setenv("ECOLEAF_JOB_BACKEND", "celery")
    monkeypatch.setenv("ECOLEAF_DATABASE_URL", "postgresql+psycopg://u@h/db")
    settings = Settings(_env_file=None)
    assert settings.data_dir == tmp_path and settings.max_upload_bytes == 1234
    assert settings.job_backend == "celery"
    assert settings.sqlalchemy_url == "postgresql+psycopg://u@h/db"
    monkeypatch.setenv("ECOLEAF_JOB_BACKEND", "rabbit")
    with pytest.raises(ValidationError, match="job_backend"):
        Settings(_env_file=None)


def test_get_settings_is_cached(monkeypatch, tmp_path) -> None:
    get_settings.cache_clear()
    monkeypatch.setenv("ECOLEAF_DATA_DIR", str(tmp_path))
    try:
        assert get_settings() is get_settings()
        assert get_settings().data_dir == tmp_path
    finally:
        get_settings.cache_clear()


def test_production_refuses_the_default_secret(monkeypatch, capsys) -> None:
    with pytest.raises(ValidationError, match="ECOLEAF_SECRET_KEY"):
        Settings(_env_file=None, env="production", secret_key=DEFAULT_SECRET_KEY)
    with pytest.raises(ValidationError, match="at least 16"):
        Settings(_env_file=None, env="production", secret_key="short")
    assert Settings(_env_file=None, env="production", secret_key="x" * 32).env == "production"
    monkeypatch.setenv("ECOLEAF_ENV", "production")
    monkeypatch.delenv("ECOLEAF_SECRET_KEY", raising=False)
    get_settings.cache_clear()
    try:
        assert main(["serve", "--port", "1"]) == 2
    finally:
        get_settings.cache_clear()
    assert "ECOLEAF_SECRET_KEY must be set" in capsys.readouterr().err
