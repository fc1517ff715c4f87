"""Shared helpers of the benchmark scripts: machine facts, the load-average gate, process
clean-up, statistics and tables. No zenoh here (the scripts that need it import it)."""

from __future__ import annotations

import contextlib
import math
import os
import platform
import signal
import socket
import statistics
import subprocess
import sys
import time
import uuid
from collections.abc import Iterable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent  # /work/main
SCENARIO = ROOT / "scenarios" / "fig1.toml"


# ---- the machine ------------------------------------------------------------------------------
def _read(path: str) -> str:
    try:
        return Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""


def nproc() -> int:
    return len(os.sched_getaffinity(0))


def machine() -> dict[str, Any]:
    """nproc, CPU model, RAM, kernel, Python and library versions."""
    cpu = next(
        (
            line.split(":", 1)[1].strip()
            for line in _read("/proc/cpuinfo").splitlines()
            if line.startswith("model name")
        ),
        platform.processor() or "?",
    )
    mem_kb = next(
        (
            int(line.split()[1])
            for line in _read("/proc/meminfo").splitlines()
            if line.startswith("MemTotal:")
        ),
        0,
    )

    def ver(dist: str) -> str:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return "absent"

    return {
        "nproc": nproc(),
        "cpu_count": os.cpu_count(),
        "cpu_model": cpu,
        "ram_gib": round(mem_kb / 1024 / 1024, 1),
        "kernel": platform.release(),
        "python": platform.python_version(),
        "eclipse-zenoh": ver("eclipse-zenoh"),
        "numpy": ver("numpy"),
        "msgspec": ver("msgspec"),
    }


# ---- the load-average gate ----------------------------------------------------------------------
def wait_for_quiet(
    threshold: float = 1.0, max_wait_s: float = 300.0, poll_s: float = 10.0, *, quiet: bool = False
) -> dict[str, float]:
    """Wait (bounded) until the 1-min load average is at most ``threshold``.

    Returns ``{"load_at_start": ..., "waited_s": ...}``; measurement starts either way (after
    ``max_wait_s`` it starts on a loaded machine, and says so).
    """
    t0 = time.monotonic()
    load = os.getloadavg()[0]
    while load > threshold and time.monotonic() - t0 < max_wait_s:
        if not quiet:
            print(
                f"bench: load average {load:.2f} > {threshold}; waiting "
                f"({time.monotonic() - t0:.0f}/{max_wait_s:.0f} s)",
                file=sys.stderr,
                flush=True,
            )
        time.sleep(poll_s)
        load = os.getloadavg()[0]
    waited = time.monotonic() - t0
    if load > threshold and not quiet:
        print(
            f"bench: load average still {load:.2f} after {waited:.0f} s; measuring anyway",
            file=sys.stderr,
            flush=True,
        )
    return {"load_at_start": round(load, 2), "waited_s": round(waited, 1)}


def load_now() -> float:
    return round(os.getloadavg()[0], 2)


# ---- network and names ------------------------------------------------------------------------
def free_port() -> int:
    """A TCP port free on loopback now (bind port 0: the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def unique_ns(prefix: str) -> str:
    """A zenoh namespace nobody else uses (letters and digits only)."""
    return f"bench{prefix}{uuid.uuid4().hex[:12]}"


def zswarm_cmd() -> list[str]:
    """The ``zswarm`` console script of this interpreter's venv (same Python)."""
    exe = Path(sys.executable).parent / "zswarm"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "zswarm"]


# ---- processes --------------------------------------------------------------------------------
def stat_fields(pid: int) -> list[str] | None:
    """/proc/PID/stat's fields after the command name (state, ppid, ...); None if gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # the comm field is in parentheses and may contain spaces: split after the last ')'
    return stat[stat.rfind(")") + 2 :].split()


def descendants(root: int) -> list[int]:
    """``root``'s descendants (by ppid chains over /proc/*/stat), ``root`` excluded: with
    ``zswarm run --spawn fork`` the agents are the fork server's children, not the launcher's."""
    kids: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (f := stat_fields(int(entry.name))) is not None:
            kids.setdefault(int(f[1]), []).append(int(entry.name))
    out, todo = [], list(kids.get(root, []))
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo += kids.get(pid, [])
    return sorted(out)


def cpu_s_of(pid: int) -> float | None:
    """utime + stime [s] of ``pid`` (every thread, its own: not its children's)."""
    f = stat_fields(pid)
    return None if f is None else (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def rollup_kib(pid: int, keys: Sequence[str] = ("Pss",)) -> dict[str, int] | None:
    """Those fields of /proc/PID/smaps_rollup [KiB] (Pss: RSS with shared pages divided among
    the processes sharing them); None if gone."""
    try:
        rollup = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return None
    out = {}
    for line in rollup.splitlines():
        key, _, rest = line.partition(":")
        if key in keys:
            out[key] = int(rest.split()[0])
    return out


# The scale scenario of the targets: single integrators on a ring, placed at random in [-b, b]² with
# b = spread · 0.5 √N, log barrier d 0.6 k 0.02, max_speed 1
SCALE_SCENARIO = """\
name = "{name}"
kinematics = "single_integrator"
seed = 1
[graph]
kind = "ring"
[agents]
count = {n}
random = {{ box = [{lo!r}, {hi!r}], min_separation = 0.3 }}
[potential]
kind = "log_barrier"
d = 0.6
k = 0.02
[run]
mode = "{mode}"
dt = {dt!r}
duration = {duration!r}
max_speed = 1.0
[checks]
min_distance = 0.05
converged_speed = 0.001
"""


def write_scale_scenario(
    path: Path, n: int, *, mode: str, dt: float, duration: float, spread: float = 1.0
) -> Path:
    """:data:`SCALE_SCENARIO` for ``n`` agents, written to ``path``."""
    b = spread * 0.5 * math.sqrt(n)
    path.write_text(
        SCALE_SCENARIO.format(
            name=path.stem, n=n, lo=-b, hi=b, mode=mode, dt=dt, duration=duration
        ),
        encoding="utf-8",
    )
    return path


# A ring of N on the circle where it is at rest (law (5) gives u = 0 there by symmetry), every
# agent moved by up to ±perturb [m] in x and y (seeded): it settles within seconds at 20 Hz.
# The random layout above cannot pass every check at that rate in any implementation: its
# batch run collides and a random ring needs minutes to converge (BENCHMARKS.md, "Processes
# at 20 Hz").
RING_SCENARIO = SCALE_SCENARIO.replace("seed = 1\n", "").replace(
    "count = {n}\nrandom = {{ box = [{lo!r}, {hi!r}], min_separation = 0.3 }}",
    "positions = [{positions}]",
)


def ring_rest_spacing(n: int, d: float = 0.6, k: float = 0.02) -> float:
    """The neighbour spacing [m] at which a ring of ``n`` on a circle is at rest under law (5)
    with the log barrier (d, k): the attraction's inward pull balances the repulsion of
    neighbours and second neighbours (bisection on the mean radial speed, to 1e-15 m)."""
    import numpy as np

    from swarm.metrics import equilibrium_field
    from swarm.potentials import Potential

    pot = Potential("log_barrier", d, k)
    edges = np.array([[i, (i + 1) % n] for i in range(n)])

    def outward(spacing: float) -> float:  # mean radial speed of law (5): −f·q
        q = circle(n, spacing)
        return -float(np.mean(np.einsum("ij,ij->i", equilibrium_field(q, edges, pot), q)))

    lo, hi = 0.05 * d, d  # pushed out when too close, pulled in when too far
    if not outward(lo) > 0 > outward(hi):
        raise ValueError(f"no rest spacing for a ring of {n} in [{lo}, {hi}] m")
    while hi - lo > 1e-15:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if outward(mid) > 0 else (lo, mid)
    return 0.5 * (lo + hi)


def circle(n: int, spacing: float) -> Any:
    """``n`` points (n, 2) [m] evenly on a circle, ``spacing`` apart along it."""
    import numpy as np

    th = 2 * math.pi * np.arange(n) / n
    r = n * spacing / (2 * math.pi)
    return np.c_[r * np.cos(th), r * np.sin(th)]


def write_ring_scenario(
    path: Path,
    n: int,
    *,
    mode: str,
    dt: float,
    duration: float,
    perturb: float = 0.02,
    seed: int = 1,
) -> Path:
    """:data:`RING_SCENARIO` for ``n`` agents, written to ``path``."""
    import numpy as np

    q = circle(n, ring_rest_spacing(n)) + np.random.default_rng(seed).uniform(
        -perturb, perturb, (n, 2)
    )
    positions = ", ".join(f"[{x!r}, {y!r}]" for x, y in q.tolist())
    path.write_text(
        RING_SCENARIO.format(
            name=path.stem, positions=positions, mode=mode, dt=dt, duration=duration
        ),
        encoding="utf-8",
    )
    return path


def cmdline(pid: int) -> list[str]:
    """A process's arguments; a forked agent's title (its command line as one string, set by
    setproctitle) split at its spaces."""
    argv = [a for a in _read(f"/proc/{pid}/cmdline").split("\0") if a]
    return argv[0].split() if len(argv) == 1 else argv


def pids_with_arg(token: str) -> list[int]:
    """Live processes whose command line has ``token`` as an argument (a unique namespace: the
    processes of one benchmark run, and no one else's)."""
    me = os.getpid()
    return [
        int(e.name)
        for e in Path("/proc").iterdir()
        if e.name.isdigit() and int(e.name) != me and token in cmdline(int(e.name))
    ]


def _kill(pid: int, sig: int) -> None:
    """Signal ``pid``'s process group when it leads one (every process we start does), else
    the process alone."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        if os.getpgid(pid) == pid:
            os.killpg(pid, sig)
        else:
            os.kill(pid, sig)


def stop_process(
    proc: subprocess.Popen[Any],
    *,
    token: str | None = None,
    sig: int = signal.SIGINT,
    grace_s: float = 15.0,
) -> int | None:
    """Stop ``proc`` (started with ``start_new_session=True``) and everything it started.

    Sends ``sig`` to its group, waits up to ``grace_s``, then SIGKILLs the group. The
    launcher's children run in sessions of their own, so they are found and killed by pid: as
    its children now, and (if ``token`` is given) by the unique ``token`` in their command
    line, which also finds the ones orphaned by a launcher that already exited.
    """
    kids = descendants(proc.pid) if proc.poll() is None else []
    if proc.poll() is None:
        _kill(proc.pid, sig)
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            _kill(proc.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=5.0)
    leftovers = set(kids) | set(pids_with_arg(token) if token else [])
    for pid in leftovers:
        if Path(f"/proc/{pid}").exists():
            _kill(pid, signal.SIGKILL)
    return proc.returncode


# ---- statistics and tables --------------------------------------------------------------------
def median(xs: Iterable[float]) -> float:
    v = [x for x in xs if x is not None]
    return statistics.median(v) if v else float("nan")


def percentile(sorted_xs: Sequence[float], q: float) -> float:
    """Nearest-rank percentile of an ascending list (q in 0..100)."""
    if not sorted_xs:
        return float("nan")
    k = max(0, min(len(sorted_xs) - 1, math.ceil(q / 100 * len(sorted_xs)) - 1))
    return float(sorted_xs[k])


def ratio(a: float, b: float) -> float:
    return a / b if b else float("nan")


def line_fit(xs: list[float], ys: list[float]) -> tuple[float, float]:
    """Least-squares slope and intercept (nan for fewer than two distinct x)."""
    pts = [(x, y) for x, y in zip(xs, ys, strict=True) if not math.isnan(y)]
    if len({x for x, _ in pts}) < 2:
        return float("nan"), float("nan")
    mx = sum(x for x, _ in pts) / len(pts)
    my = sum(y for _, y in pts) / len(pts)
    sxx = sum((x - mx) ** 2 for x, _ in pts)
    slope = sum((x - mx) * (y - my) for x, y in pts) / sxx
    return slope, my - slope * mx


def table(headers: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A Markdown table (also readable as plain text)."""

    def fmt(x: Any) -> str:
        if isinstance(x, float):
            return f"{x:.3g}" if abs(x) < 10 else f"{x:.0f}" if abs(x) >= 1000 else f"{x:.1f}"
        return str(x)

    cells = [[fmt(c) for c in r] for r in rows]
    widths = [
        max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(headers)
    ]

    def line(r: Sequence[str]) -> str:
        return "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) + " |"

    return "\n".join(
        [
            line(headers),
            "|" + "|".join("-" * (w + 2) for w in widths) + "|",
            *(line(r) for r in cells),
        ]
    )


class LineReader:
    """Lines of a child's stdout, read on a daemon thread, so every wait can be bounded."""

    def __init__(self, stream: Any) -> None:
        import queue
        import threading

        self._q: queue.Queue[str | None] = queue.Queue()
        self.lines: list[str] = []
        self.eof = False

        def pump() -> None:
            for raw in stream:
                self._q.put(raw.decode("utf-8", errors="replace").rstrip("\n"))
            self._q.put(None)

        threading.Thread(target=pump, daemon=True).start()

    def next(self, timeout_s: float) -> str | None:
        """The next line, or None at EOF or when ``timeout_s`` passes."""
        import queue

        if self.eof:
            return None
        try:
            line = self._q.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None
        if line is None:
            self.eof = True
        else:
            self.lines.append(line)
        return line

    def drain(self) -> list[str]:
        """Every line already read, without waiting; also kept in ``lines``."""
        got = []
        while not self.eof:
            line = self.next(0.0)
            if line is None:
                break
            got.append(line)
        return got

    def until(self, predicate: Any, timeout_s: float) -> str | None:
        """Read lines until one satisfies ``predicate`` (returned), EOF or the deadline."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            line = self.next(left)
            if line is None:
                return None
            if predicate(line):
                return line
        return None


# ---- CPU accounting ---------------------------------------------------------------------------
def cpu_times_s() -> dict[str, float]:
    """The machine's CPU seconds since boot by kind, from /proc/stat's first line."""
    names = ["user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal"]
    fields = _read("/proc/stat").splitlines()[0].split()[1 : 1 + len(names)]
    hz = os.sysconf("SC_CLK_TCK")
    return {n: int(x) / hz for n, x in zip(names, fields, strict=True)}


def cpu_busy_s() -> float:
    """CPU seconds spent in user, nice, system, irq and softirq mode by the whole machine since
    boot (idle, iowait and steal left out)."""
    t = cpu_times_s()
    return t["user"] + t["nice"] + t["system"] + t["irq"] + t["softirq"]


def children_cpu_s() -> float:
    """User + system CPU seconds of this process's waited-for children (and theirs)."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def self_cpu_s() -> float:
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


class Interference:
    """CPU seconds used by processes other than ours between ``start()`` and ``stop()``:
    the machine's busy time minus ours and our waited-for descendants' (approximate: it counts
    kernel threads and interrupts too, and misses descendants killed rather than waited for;
    it can come out slightly negative). Also the hypervisor's steal time over the interval."""

    def start(self) -> Interference:
        self._t = time.monotonic()
        self._busy, self._ours = cpu_busy_s(), children_cpu_s() + self_cpu_s()
        self._steal = cpu_times_s()["steal"]
        return self

    def stop(self) -> dict[str, float]:
        wall = time.monotonic() - self._t
        busy = cpu_busy_s() - self._busy
        ours = children_cpu_s() + self_cpu_s() - self._ours
        other = busy - ours
        steal = cpu_times_s()["steal"] - self._steal
        return {
            "wall_s": round(wall, 1),
            "machine_cpu_s": round(busy, 1),
            "our_cpu_s": round(ours, 1),
            "other_cpu_s": round(other, 1),
            "steal_s": round(steal, 2),
            "other_share_of_capacity": round(other / (wall * nproc()), 3),
        }
