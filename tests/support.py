"""Helpers of the integration and end-to-end tests: real processes, bounded waits."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

from swarm.bus import wait_until

__all__ = [
    "ROOT",
    "SCENARIOS",
    "Zswarm",
    "collect_lines",
    "free_port",
    "lines_once_alive",
    "processes_with",
    "read_report",
    "wait_until",
]

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def processes_with(text: str) -> list[int]:
    """PIDs whose command line contains ``text`` (the test's namespace marks its processes)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if text in cmdline:
            found.append(int(entry.name))
    return found


class Zswarm:
    """Runs ``zswarm`` commands as real processes, each in its own process group, and kills
    whatever is left at teardown."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[str]] = []

    def start(self, *args: str, env: dict[str, str] | None = None,
              cwd: Path = ROOT) -> subprocess.Popen[str]:
        proc = subprocess.Popen([sys.executable, "-m", "zswarm", *args], cwd=cwd,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True, env={**os.environ, "CI": "1",
                                                             **(env or {})})
        self.procs.append(proc)
        return proc

    def run(self, *args: str, timeout_s: float = 240.0,
            cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
        proc = self.start(*args, cwd=cwd)
        try:
            out, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, err = proc.communicate(timeout=10)
            raise AssertionError(f"zswarm {' '.join(args)} timed out; stderr:\n{err}") from None
        return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGINT)
        for p in self.procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5)
            for stream in (p.stdout, p.stderr):
                if stream is not None:
                    stream.close()


def collect_lines(proc: subprocess.Popen[str], stream: str = "stdout") -> list[str]:
    """A process's stdout (or stderr) lines, collected on a thread as they come."""
    seen: list[str] = []
    pipe = proc.stdout if stream == "stdout" else proc.stderr

    def read() -> None:
        assert pipe is not None
        seen.extend(pipe)

    threading.Thread(target=read, daemon=True).start()
    return seen


def read_report(out: Path) -> dict:  # type: ignore[type-arg]
    """The ``report.json`` a run wrote to ``out``."""
    return json.loads((out / "report.json").read_text())  # type: ignore[no-any-return]


def lines_once_alive(proc: subprocess.Popen[str], timeout_s: float = 60.0) -> list[str]:
    """Collects ``zswarm run``'s stdout and waits (bounded) for its "all N processes alive"
    line: the run is past its start barrier. Returns the (still filling) lines."""
    seen = collect_lines(proc)
    assert wait_until(lambda: any("processes alive" in s for s in seen), timeout_s), seen
    return seen
