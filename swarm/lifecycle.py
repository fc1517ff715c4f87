"""Process lifetime: signals become an Event, and a child notices when its parent dies."""

from __future__ import annotations

import logging
import os
import signal
import threading
from collections.abc import Callable

__all__ = ["ParentWatch", "configure_logging", "stop_on_signals"]


def stop_on_signals(on_stop: Callable[[], None] | None = None) -> threading.Event:
    """An Event set on SIGINT or SIGTERM (and ``on_stop`` called), for a clean exit path."""
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        stop.set()
        if on_stop is not None:
            on_stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


class ParentWatch:
    """True once the process that started us is gone (we were re-parented), so a child of a
    killed launcher exits instead of running on as an orphan."""

    def __init__(self) -> None:
        self._ppid = os.getppid()

    def orphaned(self) -> bool:
        return self._ppid != 1 and os.getppid() != self._ppid


def configure_logging(who: str, level: str = "INFO") -> None:
    """One format for every process: time, level, identity, message."""
    logging.basicConfig(level=level.upper(),
                        format=f"%(asctime)s %(levelname)s {who} %(name)s: %(message)s")
