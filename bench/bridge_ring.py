"""The bridge's own delay at 50 robots: a command forwarded as it arrives against one held to
the bridge's next tick, and both against the simulated world, in the same minutes.

    python bench/bridge_ring.py [--n 50] [--rounds 3] [--duration 20] [--json FILE]

The scenario (written to a temp dir) is the scale scenario at half size
(``_common.SCALE_SCENARIO``, N = 50 in the box of N = 100, [-5, 5]², seed 1): single
integrators on a ring graph placed at random, log barrier d 0.6 with k 0.04, max_speed 0.5,
dt 0.05 s (20 Hz), 20 s, checks min_distance 0.01. Each round runs, in this order:

* ``sim`` (baseline): ``zswarm run FILE --mode realtime`` (the simulated world);
* ``tick``: ``zswarm robots ros2 FILE --rate 30`` (the rehearsal robots: commands act on
  arrival, odometry at 30 Hz), then ``zswarm run FILE --mode realtime --world ros2
  --forward tick``;
* ``arrival``: the same robots and ``--forward arrival`` (the default).

Per run: the closest pair (report.json ``min_distance``), ``collision_free``, the world's
ticks and rate, and for the bridge the link it measured (``link``). ``zswarm simulate`` of
the scenario once, for reference. Every ROS 2 process gets ``ROS_AUTOMATIC_DISCOVERY_RANGE=
LOCALHOST`` and ``ROS_DOMAIN_ID`` ``--domain``; zenoh on loopback only. Numbers only.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as c
from bridge import WORLD_LINE, child_env, start, stop, stop_everything

VARIANTS = ("sim", "tick", "arrival")


def write_scenario(path: Path, n: int, duration: float) -> Path:
    c.write_scale_scenario(
        path, n, mode="realtime", dt=0.05, duration=duration, spread=math.sqrt(100 / n)
    )
    text = (
        path.read_text(encoding="utf-8")
        .replace("k = 0.02", "k = 0.04")
        .replace("max_speed = 1.0", "max_speed = 0.5")
        .replace("min_distance = 0.05", "min_distance = 0.01")
    )
    path.write_text(text, encoding="utf-8")
    return path


def run_one(
    variant: str, scenario: Path, env: dict[str, str], logs: Path, timeout_s: float
) -> dict[str, Any]:
    ns = c.unique_ns(f"ring-{variant}")
    out = Path(tempfile.mkdtemp(prefix=f"run-{variant}-", dir=logs))
    res: dict[str, Any] = {"variant": variant}
    robots = None
    try:
        if variant != "sim":
            robots = start(
                [*c.zswarm_cmd(), "robots", "ros2", str(scenario), "--rate", "30"],
                out / "robots.log",
                env,
            )
        cmd = [
            *c.zswarm_cmd(),
            "run",
            str(scenario),
            "--mode",
            "realtime",
            "--out",
            str(out),
            "--namespace",
            ns,
            "--timeout",
            str(timeout_s),
        ]
        if variant != "sim":
            cmd += ["--world", "ros2", "--forward", variant]
        r = subprocess.run(
            cmd,
            capture_output=True,
            text=True,
            env=env,
            cwd=c.ROOT,
            timeout=timeout_s + 120,
            check=False,
        )
        report_path = out / "report.json"
        if not report_path.exists():
            res["error"] = r.stderr[-1500:]
            return res
        report = json.loads(report_path.read_text())
        m = WORLD_LINE.search((out / "logs" / "world.log").read_text(errors="replace"))
        res.update(
            min_distance=report["min_distance"],
            collision_free=report["checks"]["collision_free"]["passed"],
            passed=report["passed"],
            late_share=report["overload"]["late_share"],
            held_share=report["overload"]["held_share"],
            ticks=int(m.group(1)) if m else None,
            ticks_per_s=float(m.group(3)) if m else None,
            link=report.get("link"),
        )
        return res
    finally:
        stop(robots)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--n", type=int, default=50)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--domain", type=int, default=96, help="ROS_DOMAIN_ID of every ROS 2 process")
    p.add_argument("--timeout", type=float, default=180.0)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    env = child_env(args.domain)
    logs = Path(tempfile.mkdtemp(prefix="bench-bridge-ring-"))
    scenario = write_scenario(logs / "ring50.toml", args.n, args.duration)
    results: dict[str, Any] = {"machine": c.machine(), "n": args.n, "runs": []}
    try:
        sim = subprocess.run(
            [
                *c.zswarm_cmd(),
                "simulate",
                str(scenario),
                "--out",
                str(logs / "simulate"),
                "--no-figure",
            ],
            capture_output=True,
            text=True,
            cwd=c.ROOT,
            timeout=600,
            check=False,
        )
        results["simulate_min_distance"] = (
            json.loads((logs / "simulate" / "report.json").read_text())["min_distance"]
            if sim.returncode in (0, 1)
            else None
        )
        print(f"zswarm simulate: closest pair {results['simulate_min_distance']}", flush=True)
        for k in range(args.rounds):
            for variant in VARIANTS:
                t0 = time.monotonic()
                res = run_one(variant, scenario, env, logs, args.timeout)
                res["round"] = k
                results["runs"].append(res)
                link = res.get("link") or {}
                c2m = (link.get("cmd_to_motion_s") or {}).get("p50")
                error = f" {res['error']}" if "error" in res else ""
                print(
                    f"round {k} {variant:8s} closest pair {res.get('min_distance')} "
                    f"collision_free {res.get('collision_free')} ticks "
                    f"{res.get('ticks')} ({res.get('ticks_per_s')}/s) late "
                    f"{res.get('late_share')} held {res.get('held_share')} cmd->motion "
                    f"p50 {c2m} [{time.monotonic() - t0:.0f} s]{error}",
                    flush=True,
                )
    finally:
        stop_everything()
    for variant in VARIANTS:
        dists = [
            r["min_distance"]
            for r in results["runs"]
            if r["variant"] == variant and "min_distance" in r
        ]
        print(f"{variant:8s} closest pair: {', '.join(f'{d:.4f}' for d in dists)}")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
