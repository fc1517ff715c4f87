"""What one ROS 2 message received costs a Python process: rclpy's executors, and a message
object against its raw CDR bytes (what world.ros2 takes), interleaved.

    python bench/ros2_receive.py [--rounds 2] [--seconds 5]

A publisher process sends nav_msgs/msg/Odometry on 9 topics at 50 Hz each (what the bridge
receives from 9 robots); a subscriber process, one per variant, counts them for ``--seconds``
and reports its CPU time (every thread: DDS's own included) per message. DDS stays on
loopback (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) in a domain of its own.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, machine, median, table

ENV = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": "87"}

PEER = """
import signal, sys, time
sys.path.insert(0, ROOT_DIR)
from nav_msgs.msg import Odometry
from world.ros2 import NO_EVENTS_PUB, NO_EVENTS_SUB, POSE_QOS, RosContext
role, executor, raw, seconds = sys.argv[1], sys.argv[2], sys.argv[3] == "raw", float(sys.argv[4])
ros = RosContext(events=executor == "events")
node = ros.node(role)
if role == "pub":
    pubs = [node.create_publisher(Odometry, f"/r{i}/odom", POSE_QOS,
                                  event_callbacks=NO_EVENTS_PUB) for i in range(9)]
    m = Odometry()
    stop = []                          # SIGTERM ends the loop: rclpy shuts down cleanly
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    print("ready", flush=True)
    while not stop:
        for p in pubs:
            p.publish(m)
        time.sleep(0.02)
    ros.close()
    sys.exit(0)
count = [0]
subs = [node.create_subscription(Odometry, f"/r{i}/odom", lambda _m: count.__setitem__(
    0, count[0] + 1), POSE_QOS, raw=raw, event_callbacks=NO_EVENTS_SUB) for i in range(9)]
t0 = time.monotonic()
while time.monotonic() - t0 < 2.0:                 # discovery, start-up
    ros.executor.spin_once(timeout_sec=0.05)
c0, k0, t0 = time.process_time(), count[0], time.monotonic()
while time.monotonic() - t0 < seconds:
    ros.executor.spin_once(timeout_sec=0.05)
cpu, n = time.process_time() - c0, count[0] - k0
print(f"{n} {cpu} {time.monotonic() - t0}", flush=True)
ros.close()
""".replace("ROOT_DIR", repr(str(ROOT)))

VARIANTS = [
    ("single-threaded", "msg"),
    ("single-threaded", "raw"),
    ("events", "msg"),
    ("events", "raw"),
]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--seconds", type=float, default=5.0)
    args = p.parse_args()
    print("machine:", machine())
    pub = subprocess.Popen(
        [sys.executable, "-c", PEER, "pub", "events", "msg", "0"],
        env=ENV,
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    results: dict[tuple[str, str], list[tuple[float, float]]] = {v: [] for v in VARIANTS}
    try:
        assert pub.stdout is not None
        assert pub.stdout.readline().strip() == "ready"
        for _ in range(args.rounds):  # interleaved
            for executor, kind in VARIANTS:
                r = subprocess.run(
                    [sys.executable, "-c", PEER, "sub", executor, kind, str(args.seconds)],
                    env=ENV,
                    capture_output=True,
                    text=True,
                    timeout=60,
                    check=True,
                )
                n, cpu, wall = (float(x) for x in r.stdout.split())
                results[(executor, kind)].append((cpu / n * 1e6, 100 * cpu / wall))
    finally:
        os.killpg(pub.pid, signal.SIGTERM)
        pub.wait(timeout=15)
        if pub.stdout is not None:
            pub.stdout.close()
    base = median(r[0] for r in results[VARIANTS[0]])
    rows = [
        [
            executor,
            kind,
            f"{median(r[0] for r in rs):.0f}",
            " ".join(f"{r[0]:.0f}" for r in rs),
            f"{median(r[1] for r in rs):.1f}",
            f"{median(r[0] for r in rs) / base:.2f}",
        ]
        for (executor, kind), rs in results.items()
    ]
    print(
        table(
            [
                "executor",
                "message",
                "CPU per message [us], median",
                "per round",
                "CPU [% of a core]",
                "÷ single-threaded msg",
            ],
            rows,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
