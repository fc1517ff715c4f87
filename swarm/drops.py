"""Counted, rate-limited rejects: a bad message is dropped, counted and logged, never fatal."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from swarm.errors import Rejected

__all__ = ["DropCounter"]


class DropCounter:
    """Counts rejected messages by reason and logs at most one line per reason per period.

    Args:
        who: process identity for the log lines, e.g. ``agent 3``.
        log: the module's logger.
        period_s: minimum interval between two log lines of one reason [s].
        clock: monotonic clock [s] (injectable for tests).
    """

    def __init__(self, who: str, log: logging.Logger, period_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.who, self._log, self._period, self._clock = who, log, period_s, clock
        self.counts: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self.version = 0                      # bumps on every drop, for change detection

    def drop(self, exc: Rejected, key: str) -> None:
        """Count ``exc`` (from ``key``) and log it unless this reason was logged recently."""
        self.counts[exc.reason] = self.counts.get(exc.reason, 0) + 1
        self.version += 1
        now = self._clock()
        if now - self._last_log.get(exc.reason, -float("inf")) >= self._period:
            self._last_log[exc.reason] = now
            self._log.warning("%s: dropped message on %s (%s; %d %s so far)", self.who, key,
                              exc, self.counts[exc.reason], exc.reason)

    @property
    def total(self) -> int:
        return sum(self.counts.values())
