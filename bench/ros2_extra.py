"""What installing the ros2 extra costs a process that does not use it: an agent's start time
and memory in a venv with ``zswarm[ros2]`` against one without, interleaved.

    python bench/ros2_extra.py --with VENV_WITH --without VENV_WITHOUT [--rounds 8]

The pip wheels' bootstrap package restarts every Python of its venv once through a ``.pth``
hook (to set LD_LIBRARY_PATH), whether the process imports rclpy or not; zswarm's agents
never import it. Per round and venv:

* start: wall time from ``python -m agent SCENARIO --id 0 --connect tcp/127.0.0.1:PORT``
  (against a router) until its liveliness token is seen (interpreter, imports, session);
* RSS and Pss of that agent, read once its token is seen;
* the interpreter alone (``python -c pass``) and with the agent's imports (``import zenoh,
  numpy, msgspec``), wall time.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import zenoh
from _common import ROOT, free_port, machine, median, table, unique_ns

from swarm import keys
from swarm.bus import zenoh_config

SCENARIO = ROOT / "scenarios" / "fig1.toml"


def _kb(pid: int, path: str, field: str) -> float:
    for line in Path(f"/proc/{pid}/{path}").read_text().splitlines():
        if line.startswith(field):
            return float(line.split()[1])
    return float("nan")


def one(venv: Path, endpoint: str, session: zenoh.Session) -> tuple[float, float, float]:
    """(start [s], RSS [MiB], Pss [MiB]) of one agent started from ``venv``."""
    ns = unique_ns("extra")
    seen: list[float] = []

    def on(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            seen.append(time.perf_counter())

    sub = session.liveliness().declare_subscriber(keys.alive(ns, "agent", 0), on)
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [
            str(venv / "bin" / "python"),
            "-m",
            "agent",
            str(SCENARIO),
            "--id",
            "0",
            "--connect",
            endpoint,
            "--namespace",
            ns,
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 30
        while not seen and time.monotonic() < deadline:
            time.sleep(0.001)
        if not seen:
            raise RuntimeError(f"no token from the agent of {venv}")
        start = seen[0] - t0
        rss = _kb(proc.pid, "status", "VmRSS:") / 1024
        pss = _kb(proc.pid, "smaps_rollup", "Pss:") / 1024
    finally:
        sub.undeclare()
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=15)
    return start, rss, pss


def wall(venv: Path, code: str) -> float:
    t0 = time.perf_counter()
    subprocess.run([str(venv / "bin" / "python"), "-c", code], check=True, timeout=60)
    return time.perf_counter() - t0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--with", dest="with_", type=Path, required=True, metavar="VENV")
    p.add_argument("--without", type=Path, required=True, metavar="VENV")
    p.add_argument("--rounds", type=int, default=8)
    args = p.parse_args()
    print("machine:", machine())
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(
        [sys.executable, "-m", "zswarm", "router", "--listen", endpoint],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    results: dict[str, list[tuple[float, float, float]]] = {"with": [], "without": []}
    bare: dict[str, list[tuple[float, float]]] = {"with": [], "without": []}
    try:
        with zenoh.open(zenoh_config("client", connect=[endpoint])) as session:
            for _ in range(args.rounds):  # interleaved: drift hits both
                for name, venv in (("without", args.without), ("with", args.with_)):
                    results[name].append(one(venv, endpoint, session))
                    bare[name].append(
                        (wall(venv, "pass"), wall(venv, "import zenoh, numpy, msgspec"))
                    )
    finally:
        os.killpg(router.pid, signal.SIGINT)
        router.wait(timeout=15)
    rows = []
    for name in ("without", "with"):
        r = results[name]
        rows.append(
            [
                name,
                f"{median(x[0] for x in r) * 1e3:.0f}",
                f"{min(x[0] for x in r) * 1e3:.0f}",
                f"{median(x[1] for x in r):.1f}",
                f"{median(x[2] for x in r):.1f}",
            ]
        )
    for row, name in zip(rows, ("without", "with"), strict=True):
        row += [
            f"{median(b[0] for b in bare[name]) * 1e3:.0f}",
            f"{median(b[1] for b in bare[name]) * 1e3:.0f}",
        ]
    print(
        table(
            [
                "venv",
                "agent start to token, median [ms]",
                "min [ms]",
                "RSS [MiB]",
                "Pss [MiB]",
                "python -c pass [ms]",
                "+ import zenoh, numpy, msgspec [ms]",
            ],
            rows,
        )
    )
    w, wo = (median(x[0] for x in results[k]) for k in ("with", "without"))
    print(f"start with the extra / without: {w / wo:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
