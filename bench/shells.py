"""The nodes' shells in lockstep, in-process: CPU per tick of an agent's, the world's and the
observer's Python code, fed ready-made samples (fig1, 9 robots), against another source tree.

    python bench/shells.py --tree DIR [--rounds 5] [--ticks 3000] [--json FILE]

Each node runs in a child process of its own (``--child``), with a real zenoh session that
talks to nobody (peer mode, no scouting, listening on loopback only): its publishers' puts
are real, the samples come from this script instead of the router. Per tick:

* agent (member 4 of fig1, two neighbours, the scan in its odometry): odom_k and the two
  neighbour poses through the callbacks' fast path, which puts pose_k and cmd_k;
* agent-realtime: the same samples (the callbacks store them), then the loop's tick, which
  puts the pose and the command;
* world: the nine commands of tick k through its command callback; the ninth steps the
  simulator, puts truth_k and the nine odometries of k + 1 with their scans;
* observer: truth_k through its loop's handler (the rerun recording and the journal).

What is left out is zenoh's own work (receiving, routing, sending) and the thread hand-offs:
the processes benchmarks (bench/lockstep.py, bench/processes.py) measure the whole. The
variants (this tree, ``--tree DIR``) are interleaved, round by round. Numbers only.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
KINDS = ("agent", "agent-realtime", "world", "observer")
WARMUP = 200  # ticks before the clock starts


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    """What the callbacks read of a zenoh.Sample."""

    def __init__(self, key: str, data: bytes, kind: Any = None) -> None:
        self.key_expr, self.payload, self.kind = key, _Payload(data), kind


def _child(tree: str, kind: str, ticks: int) -> dict[str, float]:
    """One node of ``tree`` fed ``ticks`` lockstep ticks; CPU per tick [µs] after WARMUP."""
    sys.path.insert(0, tree)
    import numpy as np
    import zenoh

    from swarm import bus, codec, keys
    from swarm.scenario import load_scenario

    s = load_scenario(Path(tree) / "scenarios" / "fig1.toml").with_run(duration=(ticks + 10) * 0.01)
    ns, q = s.namespace, s.positions
    session = zenoh.open(bus.zenoh_config("peer", listen=["tcp/127.0.0.1:0"]))
    feed: Any
    try:
        if kind in ("agent", "agent-realtime"):
            from agent.node import AgentNode

            i = 4
            cfg = s.member(i)
            mode = "lockstep" if kind == "agent" else "realtime"
            node: Any = AgentNode(cfg, session, mode)
            if mode == "lockstep":
                tick = None
            elif hasattr(node, "_realtime_tick"):  # a tree before swarm.member_logic
                tick = node._realtime_tick
            else:
                from swarm.member_logic import TickDue

                def tick() -> None:
                    node._feed(TickDue(time.monotonic()), on_loop=True)

            rows = [(0.3, 0.1), (-0.2, 0.4)]
            samples = [
                [
                    _Sample(
                        keys.odom(ns, i), codec.encode(codec.odom(i, k, k * 0.01, q[i], 0.0, rows))
                    )
                ]
                + [
                    _Sample(keys.pose(ns, j), codec.encode(codec.pose(j, k, k * 0.01, q[j])))
                    for j in cfg.neighbours
                ]
                for k in range(ticks)
            ]

            def feed(k: int) -> None:
                odom, *poses = samples[k]
                node._on_odom_sample(odom)
                for p in poses:
                    node._on_pose(p)
                if tick is not None:
                    tick()

            def done() -> int:
                return int(node.ticks_done)
        elif kind == "world":
            from world.node import WorldNode

            node = WorldNode(s, session, "lockstep", scan_in_odom=True, expect_observer=False)
            for i in range(s.n):
                node._on_robot_token(_Sample(keys.alive(ns, "agent", i), b"", zenoh.SampleKind.PUT))
            deadline = time.monotonic() + 5.0
            while not node.alive.all() and time.monotonic() < deadline:
                node._drain(0.001)
            if hasattr(node, "_started"):  # a tree before world.logic
                with node._tick_lock:
                    node._started = True
                    node._send_odom(node._snapshot())
            else:
                from world.logic import Start

                node._feed(Start(time.monotonic()), on_loop=True)
            u = np.array([0.01, -0.01])
            samples = [
                [
                    _Sample(keys.cmd(ns, i), codec.encode(codec.cmd(i, k, k * 0.01, u)))
                    for i in range(s.n)
                ]
                for k in range(ticks)
            ]

            def feed(k: int) -> None:
                for c in samples[k]:
                    node._on_cmd(c)

            def done() -> int:
                return int(node.tick)
        else:
            from observer.node import ObserverNode

            out = Path(tempfile.mkdtemp(prefix="zswarm-bench-shells-"))
            node = ObserverNode(s, session, out, "lockstep")
            n = s.n
            z = np.zeros(n, dtype=bool)
            truths = [
                codec.encode(
                    codec.truth(k, k * 0.01, q + 1e-4 * k, np.zeros(n), np.zeros((n, 2)), z, ~z)
                )
                for k in range(ticks)
            ]
            key = keys.truth(ns)
            fed = [0]

            def feed(k: int) -> None:
                node._handle("truth", key, truths[k])
                fed[0] += 1

            def done() -> int:
                return fed[0]

        for k in range(WARMUP):
            feed(k)
        t0 = time.process_time()
        for k in range(WARMUP, ticks):
            feed(k)
        cpu = time.process_time() - t0
        if done() != ticks:
            raise RuntimeError(f"{kind}: {done()} ticks done of {ticks}")
        if hasattr(node, "stop_event"):
            node.stop_event.set()
        node.close()
    finally:
        session.close()
    return {"us_per_tick": cpu / (ticks - WARMUP) * 1e6}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", help="another source tree (a git worktree): required")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--kinds", nargs="+", choices=KINDS, default=list(KINDS))
    ap.add_argument("--json", type=Path)
    ap.add_argument("--child", nargs=3, metavar=("TREE", "KIND", "TICKS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        tree, kind, ticks = args.child
        print(json.dumps(_child(tree, kind, int(ticks))))
        return 0
    if args.tree is None:
        ap.error("--tree DIR is required")
    trees = {"this tree": str(ROOT), f"tree {args.tree}": str(Path(args.tree).resolve())}
    runs: dict[str, dict[str, list[float]]] = {t: {k: [] for k in args.kinds} for t in trees}
    for r in range(args.rounds):  # interleaved: the host's speed drifts
        for kind in args.kinds:
            for name, tree in trees.items():
                res = subprocess.run(
                    [sys.executable, __file__, "--child", tree, kind, str(args.ticks)],
                    capture_output=True,
                    text=True,
                    timeout=300,
                    cwd=tree,
                )
                if res.returncode != 0:
                    raise SystemExit(f"{kind} of {name} failed: {res.stderr.strip()[-2000:]}")
                us = json.loads(res.stdout.strip().splitlines()[-1])["us_per_tick"]
                runs[name][kind].append(us)
                print(f"round {r + 1} {kind:8s} {name}: {us:.1f} us/tick", file=sys.stderr)
    (this, other) = trees
    print(
        f"| per lockstep tick (median of {args.rounds} rounds) | {this} [µs] | {other} [µs] "
        f"| ratio (paired median) |\n|---|---|---|---|"
    )
    for kind in args.kinds:
        a, b = runs[this][kind], runs[other][kind]
        ratio = statistics.median(x / y for x, y in zip(a, b, strict=True))
        print(f"| {kind} | {statistics.median(a):.1f} | {statistics.median(b):.1f} | {ratio:.3f} |")
    if args.json:
        args.json.write_text(json.dumps({"runs": runs, "ticks": args.ticks}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
