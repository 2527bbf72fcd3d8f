"""What the file commands share: reading a trace with the rejection printed, and JSON output."""

from __future__ import annotations

import json
import os
import sys
from typing import Any

from app.serialize import json_safe


def print_json(value: Any) -> None:
    """Print ``value`` as indented JSON (numpy values converted, NaN/inf as null)."""
    print(json.dumps(json_safe(value), indent=2, allow_nan=False))


def load_trace(command: str, path: str | os.PathLike, *, json_output: bool, **read_options):
    """``app.ingest.read_trace(path, **read_options)``, or None after printing why the file was refused.

    A rejected file prints its problem+json body (on stdout with ``--json``, else stderr); a missing file or a
    bad option value prints one line on stderr. The caller then exits 2.
    """
    from app.ingest import IngestError, read_trace

    try:
        return read_trace(path, **read_options)
    except IngestError as exc:
        print(json.dumps(exc.to_problem(), indent=2), file=sys.stdout if json_output else sys.stderr)
    except (FileNotFoundError, ValueError) as exc:
        print(f"ecoleaf {command}: {exc}", file=sys.stderr)
    return None
