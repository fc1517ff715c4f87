"""The member's protocol machine alone: CPU per lockstep tick of ``swarm.member_logic.Member``
(odometry, then the two neighbour poses that complete the tick), against the law and
``control.robot_command`` alone in the same run (the baseline: what any member pays).

    python bench/member.py [--ticks 20000] [--rounds 3]

No zenoh and no processes: what the protocol costs per agent-tick beyond the law (the events,
building pose_k and cmd_k, the scan's rows), to set against the ~0.8 ms an agent-tick costs in
the processes (``zswarm.cli.CPU_PER_AGENT_TICK_S``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from swarm import codec, control, laws, msgs
from swarm.member_logic import Member, OdomArrived, PoseArrived
from swarm.scenario import parse_scenario

CONFIG = parse_scenario(
    {  # member 1 of a path 0-1-2: N_1 = (0, 2)
        "name": "bench",
        "graph": {"kind": "path"},
        "agents": {"positions": [[0.0, 0.0], [0.8, 0.1], [1.5, -0.4]]},
        "potential": {"kind": "log_barrier", "d": 1.0, "k": 0.05},
        "run": {"dt": 0.01, "duration": 1.0, "max_speed": 1.0},
    }
).member(1)


LAW = laws.load(CONFIG.law, CONFIG.potential, None)  # law (5), as an agent runs it


def law(q_i: codec.FloatArray, nbrs: control.Rows, offsets: control.Rows) -> codec.FloatArray:
    return control.single_integrator(q_i, nbrs, offsets, CONFIG.potential)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    k_end = args.ticks
    odoms = [
        msgs.Odom(msgs.SCHEMA, 1, k, k * 0.01, 0.8, 0.1, 0.0, [0.3, 0.1]) for k in range(k_end)
    ]
    p0 = [codec.pose(0, k, k * 0.01, np.array([0.0, 0.0])) for k in range(k_end)]
    p2 = [codec.pose(2, k, k * 0.01, np.array([1.5, -0.4])) for k in range(k_end)]
    scan = codec.offset_rows([0.3, 0.1])
    nbr_q = [(0.0, 0.0), (1.5, -0.4)]
    machine, alone = [], []
    for _ in range(args.rounds):  # interleaved: the host's speed drifts
        m = Member(CONFIG, "lockstep", (0, 2), LAW)
        t = time.perf_counter()
        for k in range(k_end):
            m.handle(OdomArrived(odoms[k], 0.0))
            m.handle(PoseArrived(0, p0[k], 0.0))
            m.handle(PoseArrived(2, p2[k], 0.0))
        machine.append((time.perf_counter() - t) / k_end)
        assert m.ticks_done == k_end
        t = time.perf_counter()
        for _ in range(k_end):
            control.robot_command(
                law(np.array([0.8, 0.1]), nbr_q, scan), 0.0, "single_integrator", 1.0, 0.0, 0.01
            )
        alone.append((time.perf_counter() - t) / k_end)
    mm, ma = statistics.median(machine), statistics.median(alone)
    print("| per lockstep tick | µs (median of rounds) |\n|---|---|")
    print(f"| Member.handle: odometry + 2 poses, command included | {mm * 1e6:.1f} |")
    print(f"| the law and robot_command alone (baseline) | {ma * 1e6:.1f} |")
    print(f"| the protocol beyond the law (events, pose, cmd, scan rows) | {(mm - ma) * 1e6:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
