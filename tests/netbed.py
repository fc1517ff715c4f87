"""An emulated LAN for multi-host tests: one Linux network namespace per host, a bridge in a
namespace of its own (the "switch"), hosts on 10.77.0.0/24.

Nothing is created in the root namespace. Names carry the owner's pid and a random tag, so
concurrent runs never collide and a run killed with ``kill -9`` is reaped by the next one
(:func:`reap_stale`). Every command is bounded by a timeout; cleanup signals only this bed's
own children (by process group) and whatever still runs inside this bed's own namespaces.

Topology (``tag = zswarm-net-<owner pid>-<4 hex>``)::

    ns <tag>-h1 eth0 10.77.0.1   ns <tag>-h2 eth0 10.77.0.2   ns <tag>-h3 eth0 10.77.0.3
         | veth                        |                            |
         p1 ---------------- br0 in ns <tag>-sw ------------------- p3
                                       p2
"""

from __future__ import annotations

import contextlib
import functools
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path
from types import TracebackType
from typing import IO

__all__ = ["PREFIX", "NetBed", "netns_unavailable_reason", "our_namespaces", "reap_stale"]

PREFIX = "zswarm-net-"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], check=check, capture_output=True, text=True, timeout=10)


def _namespaces() -> list[str]:
    """Names of every network namespace (``ip netns list`` prints ``name (id: n)``)."""
    out = _ip("netns", "list", check=False).stdout
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def our_namespaces(tag: str) -> list[str]:
    return [n for n in _namespaces() if n.startswith(tag)]


def _kill_inside(ns: str) -> None:
    """SIGKILL whatever still runs inside namespace ``ns`` (and only there)."""
    for pid in _ip("netns", "pids", ns, check=False).stdout.split():
        with contextlib.suppress(ProcessLookupError, ValueError):
            os.kill(int(pid), signal.SIGKILL)


def reap_stale() -> list[str]:
    """Delete the beds of dead owners: namespaces named ``PREFIX<pid>-...`` whose owner pid no
    longer exists. Names whose owner is alive (this process included) are not touched.
    Returns the names deleted."""
    reaped = []
    for name in _namespaces():
        if not name.startswith(PREFIX):
            continue
        try:
            owner = int(name[len(PREFIX) :].split("-", 1)[0])
        except ValueError:
            continue
        if owner == os.getpid():
            continue
        try:
            os.kill(owner, 0)
            continue  # owner alive: not ours to touch
        except ProcessLookupError:
            pass
        except PermissionError:
            continue  # exists, under another user
        _kill_inside(name)
        _ip("netns", "del", name, check=False)
        reaped.append(name)
    return reaped


@functools.lru_cache(maxsize=1)
def netns_unavailable_reason() -> str | None:
    """Why network namespaces cannot be used here, or None when they can."""
    if os.geteuid() != 0:
        return "network namespaces need root (CAP_NET_ADMIN + CAP_SYS_ADMIN)"
    for tool in ("ip", "timeout"):
        if not shutil.which(tool):
            return f"{tool} not installed ({'iproute2' if tool == 'ip' else 'coreutils'})"
    probe = f"{PREFIX}{os.getpid()}-probe"
    try:
        r = _ip("netns", "add", probe, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"ip netns add failed: {exc}"
    if r.returncode:
        return f"ip netns add failed: {r.stderr.strip()}"
    try:
        r = _ip("-n", probe, "link", "add", "v0", "type", "veth", "peer", "name", "v1", check=False)
        if r.returncode:
            return f"veth not supported: {r.stderr.strip()}"
        r = _ip("-n", probe, "link", "add", "b0", "type", "bridge", check=False)
        return f"bridge not supported: {r.stderr.strip()}" if r.returncode else None
    finally:
        _ip("netns", "del", probe, check=False)


class NetBed:
    """``n_hosts`` namespaces ``<tag>-h1..hN`` (host i has ``<subnet>.i/24`` on ``eth0``) on
    a bridge ``br0`` in ``<tag>-sw``, host i plugged into switch port ``p<i>``.

    Use as a context manager: ``__enter__`` builds it, ``__exit__`` tears everything down
    (also when building failed half-way).
    """

    def __init__(self, n_hosts: int = 3, subnet: str = "10.77.0") -> None:
        self.tag = f"{PREFIX}{os.getpid()}-{os.urandom(2).hex()}"
        self.sw, self.n, self.subnet = f"{self.tag}-sw", n_hosts, subnet
        self.created: list[str] = []
        self.procs: list[subprocess.Popen[bytes]] = []
        self._logs: list[IO[bytes]] = []

    def ns(self, i: int) -> str:
        return f"{self.tag}-h{i}"

    def addr(self, i: int) -> str:
        return f"{self.subnet}.{i}"

    def _add_ns(self, ns: str) -> None:
        _ip("netns", "add", ns)
        self.created.append(ns)  # recorded before anything else can fail
        _ip("-n", ns, "link", "set", "lo", "up")

    def up(self) -> NetBed:
        self._add_ns(self.sw)
        _ip("-n", self.sw, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.sw, "link", "set", "br0", "up")
        for i in range(1, self.n + 1):
            self._add_ns(self.ns(i))
            # the pair is born in the switch namespace; one end goes straight into the host
            _ip(
                "-n",
                self.sw,
                "link",
                "add",
                f"p{i}",
                "type",
                "veth",
                "peer",
                "name",
                "eth0",
                "netns",
                self.ns(i),
            )
            _ip("-n", self.sw, "link", "set", f"p{i}", "master", "br0", "up")
            _ip("-n", self.ns(i), "addr", "add", f"{self.addr(i)}/24", "dev", "eth0")
            _ip("-n", self.ns(i), "link", "set", "eth0", "up")
        return self

    # ---- impairments ----------------------------------------------------------------------
    def port(self, i: int, up: bool) -> None:
        """Plug host i in (``up``) or out of the switch: its switch-side port up or down."""
        _ip("-n", self.sw, "link", "set", f"p{i}", "up" if up else "down")

    # ---- processes ------------------------------------------------------------------------
    def spawn(
        self,
        i: int,
        *cmd: str,
        log: Path,
        timeout_s: float = 60.0,
        env: dict[str, str] | None = None,
        cwd: Path | None = None,
    ) -> subprocess.Popen[bytes]:
        """Run ``cmd`` in host i under ``timeout`` (SIGTERM after ``timeout_s``, SIGKILL 5 s
        later), in a new session (its own process group), stdout and stderr to the file
        ``log`` (a file, so a chatty child never blocks on a full pipe).

        ``ip netns exec`` execs ``timeout``, so ``Popen.pid`` is timeout's pid and the
        group's id. ``--foreground`` makes timeout pass a signal to its child once; without
        it timeout sends it twice (to the child, then to the group).
        """
        out = log.open("wb")
        self._logs.append(out)
        p = subprocess.Popen(
            [
                "ip",
                "netns",
                "exec",
                self.ns(i),
                "timeout",
                "--foreground",
                "-k",
                "5",
                f"{timeout_s:g}",
                *cmd,
            ],
            start_new_session=True,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env={**os.environ, **(env or {})},
            cwd=cwd,
        )
        self.procs.append(p)
        return p

    def stop(self, procs: list[subprocess.Popen[bytes]], grace_s: float = 5.0) -> list[int]:
        """Ask each still running process to stop (one SIGTERM, which ``timeout`` passes to
        its child), wait up to ``grace_s`` in all, then SIGKILL the process groups of those
        left. Returns the exit statuses (negative: killed by that signal)."""
        for p in procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        codes = []
        for p in procs:
            try:
                codes.append(p.wait(timeout=max(0.1, deadline - time.monotonic())))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                codes.append(p.wait(timeout=5))
        return codes

    def down(self) -> None:
        """Stop own children (by process group), then kill whatever still runs inside own
        namespaces and delete them (which destroys their veth ends)."""
        try:
            self.stop(self.procs)
        finally:
            for f in self._logs:
                f.close()
            for ns in reversed(self.created):  # own namespaces only
                _kill_inside(ns)
                _ip("netns", "del", ns, check=False)
            self.created.clear()

    def __enter__(self) -> NetBed:
        try:
            return self.up()
        except BaseException:
            self.down()
            raise

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.down()
