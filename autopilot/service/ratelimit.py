"""Rate limits for what bad input could otherwise flood: the log and STATUSTEXT."""

from __future__ import annotations

import time
from collections.abc import Callable

from mission.ratelimit import RateLimitedLog

__all__ = ["RateLimitedLog", "TokenBucket"]


class TokenBucket:
    """``burst`` events at once, ``rate_per_s`` sustained."""

    def __init__(self, *, rate_per_s: float, burst: float, clock_s: Callable[[], float] = time.monotonic) -> None:
        self._rate = rate_per_s
        self._burst = burst
        self._tokens = burst
        self._clock_s = clock_s
        self._last_s = clock_s()

    def available(self) -> float:
        """The tokens there are now (nothing taken)."""
        now = self._clock_s()
        self._tokens = min(self._burst, self._tokens + (now - self._last_s) * self._rate)
        self._last_s = now
        return self._tokens

    def take(self) -> bool:
        if self.available() >= 1.0:
            self._tokens -= 1.0
            return True
        return False
