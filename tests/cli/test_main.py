"""The ``ecoleaf`` entry point: the command → module table is what the modules register."""

import argparse
import importlib

import pytest

from app import cli


def _registered(module: str) -> set[str]:
    register = getattr(importlib.import_module(f"app.cli.{module}"), "register", None)
    if register is None:  # a helper module such as app.cli.common
        return set()
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    register(sub)
    return set(sub.choices)


def test_command_table_matches_the_registered_commands():
    registered = {name: mod for mod in cli.command_modules() for name in _registered(mod)}
    assert registered == cli.COMMAND_MODULES


def test_a_command_imports_only_its_module(monkeypatch):
    seen = []
    real = cli.build_parser

    def spy(modules=None):
        seen.append(None if modules is None else list(modules))
        return real(modules)

    monkeypatch.setattr(cli, "build_parser", spy)
    with pytest.raises(SystemExit) as exc:
        cli.main(["ingest", "--help"])
    assert exc.value.code == 0
    assert seen == [["ingest"]]


def test_unknown_command_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["no-such-command"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
