"""The rehearsal robots: one process running N robots against N processes of one robot each,
interleaved.

    python bench/robots.py [--rounds 3] [--seconds 8]

Each variant runs ``zswarm robots ros2 scenarios/fig1.toml`` (9 robots, odometry at 50 Hz)
with a command stream of 100 Hz per robot from a plain rclpy publisher (what the bridge sends
for fig1), and reads, over ``--seconds``, the CPU time (utime + stime of every thread) and Pss
of the robot processes, and their threads. DDS stays on loopback
(ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) in a domain of its own.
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
from _common import ROOT, machine, median, table

SCENARIO = ROOT / "scenarios" / "fig1.toml"
N = 9
ENV = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": "88"}
TICK = os.sysconf("SC_CLK_TCK")

COMMANDER = """
import signal, sys, time
sys.path.insert(0, ROOT_DIR)
from world.ros2 import RosContext, COMMAND_QOS, NO_EVENTS_PUB
from world import cdr
from geometry_msgs.msg import Twist
ros = RosContext()
node = ros.node("bench_commander")
pubs = [node.create_publisher(Twist, f"/robot{i}/cmd_vel", COMMAND_QOS,
                              event_callbacks=NO_EVENTS_PUB) for i in range(N_ROBOTS)]
stop = []                              # SIGTERM ends the loop: rclpy shuts down cleanly
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
print("ready", flush=True)
end = time.monotonic() + float(sys.argv[1])
k = 0
while time.monotonic() < end and not stop:
    for p in pubs:
        p.publish(cdr.twist(0.01 if k % 2 else -0.01, 0.0, 0.0))
    k += 1
    time.sleep(0.01)
ros.close()
""".replace("ROOT_DIR", repr(str(ROOT))).replace("N_ROBOTS", str(N))


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def status(pid: int, field: str) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field):
            return float(line.split()[1])
    return float("nan")


def pss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
        if line.startswith("Pss:"):
            return float(line.split()[1]) / 1024
    return float("nan")


def variant(split: bool, seconds: float) -> tuple[float, float, float]:
    """(CPU [% of a core], Pss [MiB], threads) of the robot processes together."""
    zswarm = [sys.executable, "-m", "zswarm", "robots", "ros2", str(SCENARIO)]
    groups = [["--ids", str(i)] for i in range(N)] if split else [[]]
    procs = [
        subprocess.Popen(
            [*zswarm, *g],
            cwd=ROOT,
            env=ENV,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        for g in groups
    ]
    commander = subprocess.Popen(
        [sys.executable, "-c", COMMANDER, str(seconds + 6)],
        env=ENV,
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert commander.stdout is not None
        assert commander.stdout.readline().strip() == "ready"
        time.sleep(3.0)  # discovery, and the robots' start-up out of the window
        c0, t0 = sum(cpu_s(p.pid) for p in procs), time.monotonic()
        time.sleep(seconds)
        c1, t1 = sum(cpu_s(p.pid) for p in procs), time.monotonic()
        pss = sum(pss_mib(p.pid) for p in procs)
        threads = sum(status(p.pid, "Threads:") for p in procs)
        return 100 * (c1 - c0) / (t1 - t0), pss, threads
    finally:
        for p in (*procs, commander):
            if p.poll() is None:  # the commander ends on TERM
                os.killpg(p.pid, signal.SIGINT if p is not commander else signal.SIGTERM)
        for p in (*procs, commander):
            p.wait(timeout=20)
        if commander.stdout is not None:
            commander.stdout.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--seconds", type=float, default=8.0)
    args = p.parse_args()
    print("machine:", machine())
    results: dict[str, list[tuple[float, float, float]]] = {"one process": [], "a process each": []}
    for _ in range(args.rounds):  # interleaved
        results["one process"].append(variant(False, args.seconds))
        results["a process each"].append(variant(True, args.seconds))
    rows = [
        [
            name,
            f"{median(r[0] for r in rs):.1f}",
            " ".join(f"{r[0]:.1f}" for r in rs),
            f"{median(r[1] for r in rs):.0f}",
            f"{median(r[2] for r in rs):.0f}",
        ]
        for name, rs in results.items()
    ]
    print(
        table(
            [f"{N} robots", "CPU [% of a core], median", "per round", "Pss [MiB]", "threads"], rows
        )
    )
    one, each = (median(r[0] for r in results[k]) for k in results)
    print(f"CPU, a process each / one process: {each / one:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
