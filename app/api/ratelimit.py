"""Per-token request rate limit: a sliding one-minute window kept in process memory."""

from __future__ import annotations

import math
import threading
import time
from collections import deque


class RateLimiter:
    """Allow ``per_minute`` requests per key in any 60 s window (0 disables the limit)."""

    def __init__(self, per_minute: int, *, clock=time.monotonic) -> None:
        self.per_minute = per_minute
        self.clock = clock
        self._hits: dict[object, deque[float]] = {}
        self._lock = threading.Lock()

    def check(self, key: object) -> float | None:
        """Record a request; returns None when allowed, else the seconds to wait."""
        if self.per_minute <= 0:
            return None
        now = self.clock()
        with self._lock:
            hits = self._hits.setdefault(key, deque())
            while hits and now - hits[0] >= 60.0:
                hits.popleft()
            if len(hits) >= self.per_minute:
                return max(1.0, math.ceil(60.0 - (now - hits[0])))
            hits.append(now)
            return None
