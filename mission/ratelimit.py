"""A logger wrapper that bad input cannot flood, shared by the simulator, the autopilot and the
telemetry layer (all three log per-packet problems that a burst of junk would repeat)."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable


class RateLimitedLog:
    """Log a message at most once per ``interval_s`` per key, then how many were suppressed."""

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0, clock_s: Callable[[], float] = time.monotonic):
        self._log = logger
        self._interval_s = interval_s
        self._clock_s = clock_s
        self._state: dict[str, tuple[float, int]] = {}

    def __call__(self, level: int, key: str, msg: str, *args: object) -> None:
        if not self._log.isEnabledFor(level):
            return
        now = self._clock_s()
        last, suppressed = self._state.get(key, (-math.inf, 0))
        if now - last < self._interval_s:
            self._state[key] = (last, suppressed + 1)
            return
        if suppressed:
            msg = f"{msg} ({suppressed} similar suppressed)"
        self._log.log(level, msg, *args)
        if len(self._state) > 1000:  # keys come from input (message ids, senders): bound them
            self._state.clear()
        self._state[key] = (now, 0)
