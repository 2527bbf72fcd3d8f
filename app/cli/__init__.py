"""The ``ecoleaf`` command.

Every module in this package that defines ``register(subparsers)`` adds its sub-commands; each
sub-command sets ``func`` (called with the parsed namespace, returns the exit code).

Start-up cost: the command modules import the engine (numba, scipy) or the web stack (fastapi,
sqlalchemy). ``COMMAND_MODULES`` says which module owns which command, so ``ecoleaf score FILE``
imports only ``app.cli.score``; ``ecoleaf --help`` or an unknown command imports them all.
``tests/cli/test_main.py`` checks that the table matches what the modules register.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Iterable, Sequence

COMMAND_MODULES: dict[str, str] = {
    "calibrate-acc": "acc",
    "calibrate-vehicle": "calibrate",
    "migrate": "admin",
    "serve": "admin",
    "worker": "admin",
    "demo": "admin",
    "fleet": "admin",
    "vehicle": "admin",
    "driver": "admin",
    "user": "admin",
    "token": "admin",
    "session": "admin",
    "gc-blobs": "admin",
    "verify-blobs": "admin",
    "rescore": "admin",
    "backfill-trip-totals": "backfill",
    "backup": "backup",
    "restore": "backup",
    "feed": "feed",
    "sim-ecu": "feed",
    "fit-model": "fit",
    "fuel-dataset": "fuel",
    "ingest": "ingest",
    "score": "score",
    "validate-pems": "pems",
    "quality": "quality",
}


def command_modules() -> list[str]:
    """Names of the modules of this package that may register commands."""
    return sorted(info.name for info in pkgutil.iter_modules(__path__))


def build_parser(modules: Iterable[str] | None = None) -> argparse.ArgumentParser:
    """The argument parser with the commands of ``modules`` (default: every module of the package)."""
    parser = argparse.ArgumentParser(prog="ecoleaf", description="Fleet eco-driving service and engine.")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in command_modules() if modules is None else modules:
        register = getattr(importlib.import_module(f"{__name__}.{name}"), "register", None)
        if register is not None:
            register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    module = COMMAND_MODULES.get(command) if command is not None else None
    parser = build_parser(None if module is None else [module])
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
