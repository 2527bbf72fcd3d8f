"""JSON-ready values: what the database's JSON columns and the command line's ``--json`` output hold."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

_PLAIN = (str, int, bool, type(None))


def json_safe(value: Any) -> Any:
    """``value`` with numpy scalars/arrays turned into Python lists/numbers and NaN/±inf into None."""
    kind = type(value)
    if kind is float:  # the common cases by exact type first: a scored trip's minute rows hold thousands
        return value if math.isfinite(value) else None
    if kind in _PLAIN:
        return value
    if kind is dict:
        return {str(k): json_safe(v) for k, v in value.items()}
    if kind is list:
        return [json_safe(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        x = float(value)
        return x if math.isfinite(x) else None
    return value
