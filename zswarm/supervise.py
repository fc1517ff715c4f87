"""Child processes: start each in its own session (so a terminal's Ctrl-C reaches only the
launcher, which then stops them in order), restart one that failed (when asked to), and stop
them all on every path."""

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


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path
    _log: IO[bytes] | None = field(default=None, repr=False)
    argv: tuple[str, ...] = ()          # package and arguments, for a restart
    restarts: int = 0

    def alive(self) -> bool:
        return self.proc.poll() is None

    def how_it_ended(self) -> str:
        """``exited with status 3`` or ``was killed by SIGKILL``."""
        code = self.proc.returncode
        if code is not None and code < 0:
            try:
                return f"was killed by {signal.Signals(-code).name}"
            except ValueError:
                return f"was killed by signal {-code}"
        return f"exited with status {code}"

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])


@dataclass(frozen=True)
class RestartPolicy:
    """systemd's ``Restart=`` for ``zswarm run``'s children: ``no``, or ``on-failure`` (a
    child that exits with a non-zero status or is killed by a signal is started again), at
    most ``limit`` times per child (``StartLimitBurst``), after ``delay_s`` doubled on every
    restart of that child (``RestartSec``, with a backoff)."""

    mode: str = "no"
    limit: int = 3
    delay_s: float = 0.1

    def delay(self, child: Child) -> float | None:
        """The wait before restarting ``child`` (which has ended), or None: not restarted."""
        if self.mode != "on-failure" or child.proc.returncode == 0:
            return None
        if child.restarts >= self.limit:
            return None
        return float(self.delay_s * 2 ** child.restarts)


class Supervisor:
    """Starts ``python -m <package> ...`` children with output to ``log_dir/<name>.log``."""

    def __init__(self, log_dir: Path, *, zenoh_runtime: str | None = None) -> None:
        self.log_dir = log_dir
        self._zenoh_runtime = zenoh_runtime        # the user's ZENOH_RUNTIME, if any
        log_dir.mkdir(parents=True, exist_ok=True)
        self.children: list[Child] = []

    def start(self, name: str, package: str, *args: str) -> Child:
        path = self.log_dir / f"{name}.log"
        out = path.open("wb")
        child = Child(name, self._spawn(out, package, args), path, out, argv=(package, *args))
        self.children.append(child)
        return child

    def restart(self, child: Child, *extra: str) -> None:
        """Start ``child`` (which has ended) again with its arguments and ``extra``; its log
        goes on in the same file, after a separator line."""
        if child._log is not None:
            child._log.close()
        child.restarts += 1
        out = child.log_path.open("ab")
        out.write(f"---- zswarm run: {child.name} {child.how_it_ended()}; restart "
                  f"{child.restarts} ----\n".encode())
        out.flush()
        package, *args = child.argv
        child.proc = self._spawn(out, package, (*args, *extra))
        child._log = out

    def _spawn(self, out: IO[bytes], package: str,
               args: tuple[str, ...] | list[str]) -> subprocess.Popen[bytes]:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        # Each child picks its zenoh threads (swarm.bus.CLIENT_RUNTIME) unless the user set
        # ZENOH_RUNTIME; never the launcher's own router setting.
        env.pop("ZENOH_RUNTIME", None)
        if self._zenoh_runtime:
            env["ZENOH_RUNTIME"] = self._zenoh_runtime
        env["ZSWARM_LAUNCHER_PID"] = str(os.getpid())   # children exit if we vanish
        proc = subprocess.Popen([sys.executable, "-m", package, *args], stdout=out,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env=env)
        return proc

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
