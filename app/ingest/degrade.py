"""Per-signal degradation: a signal a reader cannot use is left out and reported, the trip is kept.

A column with an unknown unit, a unit of another quantity, or a cell that is not a number is left out, and
``problems`` says which column, where (the line of the first bad value) and why. Only the vehicle speed is
essential (the engine cannot do without it): when no usable speed remains — neither ``speed_mps`` nor its
fallback ``gps_speed_mps`` — the speed column's own rejection is raised, with its location. Time is checked
by each reader before any signal, and a bad time is always a rejection.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from app.ingest.errors import IngestError

#: The vehicle speed and its fallback: a trace without either is rejected.
SPEED_COLUMNS: tuple[str, ...] = ("speed_mps", "gps_speed_mps")
_MISSING_WORDS = ("nan", "na", "null", "none")


def parse_numbers(series: np.ndarray | pd.Series) -> tuple[np.ndarray, int | None]:
    """``series`` as float64 [its own unit] and the position of its first cell that is not a number.

    A numpy array holds numbers already (a numeric column read without pandas: NaN where missing). Empty
    cells and the words nan, NA, null, none are missing values (NaN), not bad ones.
    """
    if isinstance(series, np.ndarray):
        return series.astype(np.float64, copy=False), None
    if pd.api.types.is_bool_dtype(series.dtype) or pd.api.types.is_numeric_dtype(series.dtype):
        return series.to_numpy(np.float64, na_value=np.nan), None
    text = series.astype("string").str.strip()
    values = pd.to_numeric(text, errors="coerce").to_numpy(np.float64, na_value=np.nan)
    bad = np.isnan(values) & text.notna().to_numpy() & (text != "").to_numpy(dtype=bool, na_value=False)
    if bad.any():
        bad &= ~text.str.lower().isin(_MISSING_WORDS).to_numpy(dtype=bool, na_value=False)
    return values, (int(np.argmax(bad)) if bad.any() else None)


@dataclass
class LeftOut:
    """The signals a reader left out: a problem line each, and the rejection each would have been."""

    problems: list[str] = field(default_factory=list)
    errors: dict[str, IngestError] = field(default_factory=dict)

    def add(self, column: str | None, error: IngestError) -> None:
        """Leave out the source of canonical ``column`` (None: of no known column) because of ``error``."""
        where = f" ({error.location})" if error.location else ""
        self.problems.append(f"{error.detail}{where}: left out")
        if column is not None and column not in self.errors:
            self.errors[column] = error

    def check_speed(self, present: Iterable[str]) -> None:
        """Raise the speed's own rejection when a speed source was left out and none is ``present``."""
        if set(present) & set(SPEED_COLUMNS):
            return
        for column in SPEED_COLUMNS:
            if column in self.errors:
                raise self.errors[column]
