"""Counted, rate-limited rejects: a bad message is dropped, counted and logged, never fatal."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import Any, ParamSpec, TypeVar

from swarm.errors import Rejected

__all__ = ["DropCounter"]

T = TypeVar("T")
P = ParamSpec("P")


class DropCounter:
    """Counts rejected messages by reason and logs at most one line per reason per period.

    Args:
        who: process identity for the log lines, e.g. ``agent 3``.
        log: the module's logger.
        period_s: minimum interval between two log lines of one reason [s].
        clock: monotonic clock [s] (injectable for tests).
    """

    def __init__(
        self,
        who: str,
        log: logging.Logger,
        period_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.who, self._log, self._period, self._clock = who, log, period_s, clock
        self.counts: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self.version = 0  # bumps on every drop, for change detection

    def drop(self, exc: Rejected, key: str) -> None:
        """Count ``exc`` (from ``key``) and log it unless this reason was logged recently."""
        self.counts[exc.reason] = self.counts.get(exc.reason, 0) + 1
        self.version += 1
        now = self._clock()
        if now - self._last_log.get(exc.reason, -float("inf")) >= self._period:
            self._last_log[exc.reason] = now
            self._log.warning(
                "%s: dropped message on %s (%s; %d %s so far)",
                self.who,
                key,
                exc,
                self.counts[exc.reason],
                exc.reason,
            )

    def or_count(
        self,
        lock: AbstractContextManager[Any],
        key: str,
        decode: Callable[P, T],
        *args: P.args,
        **kwargs: P.kwargs,
    ) -> T | None:
        """``decode(*args, **kwargs)``; if it raises Rejected, the message is dropped and
        counted (under ``lock``, the shell's) as from ``key``, and None is returned. The one
        way a shell takes what arrives: a malformed message is never a crash."""
        try:
            return decode(*args, **kwargs)
        except Rejected as exc:
            with lock:
                self.drop(exc, key)
            return None

    @property
    def total(self) -> int:
        return sum(self.counts.values())
