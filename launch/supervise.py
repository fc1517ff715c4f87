"""Child processes: start each in its own session (so a terminal's Ctrl-C reaches only the
launcher, which then stops them in order), and stop them all on every path."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

log = logging.getLogger(__name__)

ZENOH_RUNTIME = "(rx: (worker_threads: 1))"


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path
    _log: IO[bytes] | None = field(default=None, repr=False)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])


class Supervisor:
    """Starts ``python -m <package> ...`` children with output to ``log_dir/<name>.log``."""

    def __init__(self, log_dir: Path, *, zenoh_runtime: str | None = None) -> None:
        self.log_dir = log_dir
        self._zenoh_runtime = zenoh_runtime or ZENOH_RUNTIME
        log_dir.mkdir(parents=True, exist_ok=True)
        self.children: list[Child] = []

    def start(self, name: str, package: str, *args: str) -> Child:
        path = self.log_dir / f"{name}.log"
        out = path.open("wb")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        # One zenoh RX worker per process: a swarm on a small machine runs a dozen sessions,
        # and the default two workers each cost context switches on every message (measured
        # in BENCHMARKS.md). A user's own ZENOH_RUNTIME wins.
        env["ZENOH_RUNTIME"] = self._zenoh_runtime
        env["ZSWARM_LAUNCHER_PID"] = str(os.getpid())   # children exit if we vanish
        proc = subprocess.Popen([sys.executable, "-m", package, *args], stdout=out,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env=env)
        child = Child(name, proc, path, out)
        self.children.append(child)
        return child

    def stop_all(self, grace_s: float = 5.0) -> None:
        """SIGTERM every child still running, wait up to ``grace_s``, then SIGKILL."""
        for c in self.children:
            if c.alive():
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(c.proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for c in self.children:
            try:
                c.proc.wait(timeout=max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("launch: %s did not stop in %.0f s; killing it", c.name, grace_s)
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(c.proc.pid, signal.SIGKILL)
                c.proc.wait(timeout=5.0)
        for c in self.children:
            if c._log is not None:
                c._log.close()
                c._log = None

    def wait_any_exit(self, names: set[str]) -> Child | None:
        """A child among ``names`` that has exited, if any."""
        return next((c for c in self.children if c.name in names and not c.alive()), None)
