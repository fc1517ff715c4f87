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
    fired: list[int] = []

    def handler(signum: int, _frame: object) -> None:
        # Python runs a handler between bytecodes of the main thread, also inside this very
        # handler: a second signal arriving during stop.set() would re-enter Event.set() and
        # wait forever for the lock the first call holds. Act on the first signal only.
        if fired:
            return
        fired.append(signum)
        stop.set()
        if on_stop is not None:
            on_stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


class ParentWatch:
    """True once the launcher that started us is gone, so a child of a killed ``zswarm run``
    exits instead of running on as an orphan. Only for children of a launcher: a process
    started by hand (a shell, nohup, systemd) passes ``parent_pid=None`` and never exits for
    its parent.
    """

    def __init__(self, parent_pid: int | None) -> None:
        self._ppid = parent_pid

    def orphaned(self) -> bool:
        return self._ppid is not None and os.getppid() != self._ppid


def configure_logging(who: str, level: str = "INFO") -> None:
    """One format for every process: time, level, identity, message."""
    logging.basicConfig(
        level=level.upper(), format=f"%(asctime)s %(levelname)s {who} %(name)s: %(message)s"
    )
