"""Lockstep throughput: ``zswarm run scenarios/fig1.toml --mode lockstep`` (9 agents, world,
observer and the launcher's router as processes) against the batch simulator on the same
scenario, in the same run.

    python bench/lockstep.py [--repeats 3] [--json FILE]

Distributed ticks/s is the world's own figure, from the line
``world: N ticks in S s (X ticks/s)`` of ``<out>/logs/world.log`` (N / S: the time from the
start barrier to the last tick, so process start-up is excluded). Variants:

* ``default``: ``--sense odom`` (the scan rides in the odometry); every child on
  ``swarm.bus.CLIENT_RUNTIME`` (two zenoh worker threads, the other runtimes handed over to them);
* ``sense-query``: ``--sense query`` (each agent queries ``{ns}/sense/{i}`` every tick);
* ``own-tx-thread``: ``ZENOH_RUNTIME="(rx: (worker_threads: 1))"``, the setting before
  CLIENT_RUNTIME: one RX worker, and zenoh's own thread for each other runtime (TX, accept,
  app, net). Set in the launcher's environment, so it reaches the embedded router too (a
  user's ZENOH_RUNTIME wins everywhere), which otherwise has 2 RX workers;
* ``rx-workers-2``: ``ZENOH_RUNTIME="(rx: (worker_threads: 2))"`` (zenoh's default),
  likewise everywhere;
* ``--tree DIR`` adds a variant ``tree DIR``: the default run from another source tree (a
  ``git worktree`` of an earlier commit), started as ``python -m zswarm`` (``launch`` before
  the rename) in DIR so that its
  packages shadow this tree's: before/after comparisons in the same minutes.

Runs of the variants are interleaved (round robin) so slow drift of the machine spreads over
all of them. Each run also reports the CPU time other processes used meanwhile (machine busy
time minus ours, as a share of the machine): a run above ``--max-others`` (5 %) was disturbed
(another job's tests, say); it is dropped from the medians and re-run, at most
``--extra-runs`` (3) times.
Numbers only: nothing here asserts a speed.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as c

WORLD_LINE = re.compile(r"world: (\d+) ticks in ([0-9.]+) s \(([0-9.]+) ticks/s\)")

VARIANTS: dict[str, dict[str, Any]] = {
    "default": {"sense": "odom", "env": {}},
    "sense-query": {"sense": "query", "env": {}},
    "own-tx-thread": {"sense": "odom", "env": {"ZENOH_RUNTIME": "(rx: (worker_threads: 1))"}},
    "rx-workers-2": {"sense": "odom", "env": {"ZENOH_RUNTIME": "(rx: (worker_threads: 2))"}},
}


def run_distributed(variant: str, timeout_s: float, keep: bool = False) -> dict[str, Any]:
    """One ``zswarm run`` of fig1 in lockstep; the world's ticks/s and the report's fields."""
    spec = VARIANTS[variant]
    ns = c.unique_ns("ls")
    tmp = Path(tempfile.mkdtemp(prefix="zswarm-bench-lockstep-"))
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    env.update(spec["env"])
    env["PYTHONUNBUFFERED"] = "1"
    cwd = spec.get("cwd", c.ROOT)
    # (a tree from before the rename of launch/ to zswarm/ starts as python -m launch)
    package = "zswarm" if (Path(cwd) / "zswarm" / "__main__.py").exists() else "launch"
    launcher = c.zswarm_cmd() if cwd == c.ROOT else [sys.executable, "-m", package]
    cmd = [
        *launcher,
        "run",
        str(c.SCENARIO),
        "--mode",
        "lockstep",
        "--out",
        str(tmp),
        "--namespace",
        ns,
        "--sense",
        spec["sense"],
        "--timeout",
        str(timeout_s),
        "--progress",
        "5",
    ]
    result: dict[str, Any] = {"variant": variant, "namespace": ns, "out": str(tmp)}
    t0 = time.monotonic()
    cpu0 = c.children_cpu_s()
    meter = c.Interference().start()
    with (tmp / "launcher.out").open("wb") as out:
        proc = subprocess.Popen(
            cmd,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env=env,
            cwd=cwd,
        )
        try:
            proc.wait(timeout=timeout_s + 30)
        except subprocess.TimeoutExpired:
            result["error"] = f"timed out after {timeout_s + 30:.0f} s"
        finally:
            result["exit"] = c.stop_process(proc, token=ns)
    result["total_s"] = round(time.monotonic() - t0, 2)
    result["interference"] = meter.stop()
    # CPU of the launcher and of every child it waited for, start-up included
    result["cpu_s"] = round(c.children_cpu_s() - cpu0, 2)
    result["cpu_utilisation"] = round(result["cpu_s"] / result["total_s"] / c.nproc(), 3)
    world_log = tmp / "logs" / "world.log"
    m = WORLD_LINE.search(world_log.read_text(errors="replace")) if world_log.exists() else None
    if m:
        n, s, x = int(m.group(1)), float(m.group(2)), float(m.group(3))
        result.update(
            world_ticks=n,
            world_s=s,
            world_tps_logged=x,
            ticks_per_s=n / s if s > 0 else float("nan"),
        )
    else:
        result.setdefault("error", "no 'world: N ticks in S s' line in world.log")
        result["ticks_per_s"] = float("nan")
    report = tmp / "report.json"
    if report.exists():
        r = json.loads(report.read_text())
        result.update(
            report_ticks=r.get("ticks"), report_wall_s=r.get("wall_s"), passed=r.get("passed")
        )
    else:
        result.setdefault("error", "no report.json")
        result["passed"] = None
    if "error" in result:
        result["launcher_tail"] = (tmp / "launcher.out").read_text(errors="replace")[-2000:]
        keep = True
    if not keep:
        shutil.rmtree(tmp, ignore_errors=True)
    return result


def run_batch(repeats: int) -> dict[str, Any]:
    """The batch simulator in this process, ``repeats`` times: ticks / wall_s of each."""
    from swarm.scenario import load_scenario
    from world.sim import simulate

    scenario = load_scenario(c.SCENARIO)
    tps, walls, ticks = [], [], 0
    for _ in range(repeats):
        traj = simulate(scenario)
        ticks = traj.ticks
        walls.append(traj.wall_s)
        tps.append(traj.ticks / traj.wall_s)
    return {
        "ticks": ticks,
        "wall_s": walls,
        "ticks_per_s": tps,
        "median_ticks_per_s": c.median(tps),
    }


def measure(
    repeats: int,
    timeout_s: float,
    variants: list[str],
    keep: bool = False,
    log: bool = True,
    max_others: float = 0.05,
    extra_runs: int = 3,
) -> dict[str, Any]:
    """``repeats`` runs of each variant, round robin; a run during which other processes used
    more than ``max_others`` of the machine is marked disturbed and, while ``extra_runs``
    lasts, run again. Medians are over the undisturbed runs (over all if none is)."""
    runs: dict[str, list[dict[str, Any]]] = {v: [] for v in variants}

    def one(v: str, label: str) -> None:
        r = run_distributed(v, timeout_s, keep)
        r["disturbed"] = r["interference"]["other_share_of_capacity"] > max_others
        runs[v].append(r)
        if log:
            print(
                f"lockstep: {v} run {label}: "
                f"{r['ticks_per_s']:.1f} ticks/s, report wall {r.get('report_wall_s')} s, "
                f"passed {r.get('passed')}, total {r['total_s']} s, others' CPU "
                f"{100 * r['interference']['other_share_of_capacity']:.0f} %"
                + (" (disturbed)" if r["disturbed"] else "")
                + (f"  ERROR {r['error']}" if "error" in r else ""),
                file=sys.stderr,
                flush=True,
            )

    for rep in range(repeats):
        for v in variants:
            one(v, f"{rep + 1}/{repeats}")
    for extra in range(extra_runs):
        short = [v for v in variants if sum(not r["disturbed"] for r in runs[v]) < repeats]
        if not short:
            break
        one(short[0], f"extra {extra + 1}/{extra_runs} (replacing a disturbed run)")
    batch = run_batch(max(repeats, 10))
    summary = {}
    for v, all_rs in runs.items():
        rs = [r for r in all_rs if not r["disturbed"]] or all_rs
        tps = [r["ticks_per_s"] for r in rs]
        summary[v] = {
            "runs_used": len(rs),
            "runs_disturbed": sum(r["disturbed"] for r in all_rs),
            "all_disturbed": all(r["disturbed"] for r in all_rs),
            "median_ticks_per_s": c.median(tps),
            "min_ticks_per_s": min(tps),
            "max_ticks_per_s": max(tps),
            "median_report_wall_s": c.median(r.get("report_wall_s") or float("nan") for r in rs),
            "median_total_s": c.median(r["total_s"] for r in rs),
            "median_cpu_s": c.median(r["cpu_s"] for r in rs),
            "median_cpu_utilisation": c.median(r["cpu_utilisation"] for r in rs),
            "max_other_share": max(r["interference"]["other_share_of_capacity"] for r in rs),
            "ticks_per_s_all_runs": [r["ticks_per_s"] for r in all_rs],
            "ticks": rs[0].get("world_ticks"),
            "passed": [r.get("passed") for r in rs],
            "errors": [r["error"] for r in rs if "error" in r],
        }
    base = summary.get("default", next(iter(summary.values())))["median_ticks_per_s"]
    for s in summary.values():
        s["ratio_to_default"] = c.ratio(s["median_ticks_per_s"], base)
        s["ratio_to_batch"] = c.ratio(s["median_ticks_per_s"], batch["median_ticks_per_s"])
    return {
        "repeats": repeats,
        "max_others": max_others,
        "runs": runs,
        "summary": summary,
        "batch": batch,
    }


def render(res: dict[str, Any]) -> str:
    rows = []
    for v, s in res["summary"].items():
        used = f"{s['runs_used']}" + (
            f" (+{s['runs_disturbed']} disturbed, dropped)"
            if s["runs_disturbed"] and not s["all_disturbed"]
            else " (all disturbed!)"
            if s["all_disturbed"]
            else ""
        )
        rows.append(
            [
                v,
                used,
                s["median_ticks_per_s"],
                f"{s['min_ticks_per_s']:.1f}–{s['max_ticks_per_s']:.1f}",
                f"{s['ratio_to_default']:.2f}",
                f"{s['ratio_to_batch']:.4f}",
                s["median_report_wall_s"],
                s["median_total_s"],
                s["median_cpu_s"],
                f"{100 * s['median_cpu_utilisation']:.0f} %",
                f"{100 * s['max_other_share']:.0f} %",
                "/".join("y" if p else "n" for p in s["passed"]),
            ]
        )
    b = res["batch"]
    rows.append(
        [
            "batch (in-process)",
            len(b["ticks_per_s"]),
            b["median_ticks_per_s"],
            f"{min(b['ticks_per_s']):.0f}–{max(b['ticks_per_s']):.0f}",
            "",
            "1",
            c.median(b["wall_s"]),
            "",
            "",
            "",
            "",
            "",
        ]
    )
    return c.table(
        [
            "variant",
            "runs",
            "ticks/s (median)",
            "range",
            "÷ default",
            "÷ batch",
            "wall_s (report)",
            "total s (launch→exit)",
            "CPU s",
            "CPU use",
            "others' CPU (worst run used)",
            "passed",
        ],
        rows,
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--timeout", type=float, default=120.0, help="per run [s]")
    p.add_argument(
        "--variants",
        default=",".join(VARIANTS),
        help=f"comma-separated subset of {','.join(VARIANTS)}",
    )
    p.add_argument(
        "--no-load-wait", action="store_true", help="do not wait for a load average <= 1.0 first"
    )
    p.add_argument(
        "--max-others",
        type=float,
        default=0.05,
        help="a run during which other processes used more than this share of "
        "the machine is disturbed: dropped and re-run",
    )
    p.add_argument(
        "--extra-runs", type=int, default=3, help="at most this many re-runs of disturbed runs"
    )
    p.add_argument(
        "--tree",
        type=Path,
        action="append",
        default=[],
        help="also run the default from this source tree (repeatable)",
    )
    p.add_argument("--keep", action="store_true", help="keep each run's output folder")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    args = p.parse_args(argv)
    gate = (
        {"load_at_start": c.load_now(), "waited_s": 0.0}
        if args.no_load_wait
        else c.wait_for_quiet()
    )
    variants = args.variants.split(",")
    for tree in args.tree:
        VARIANTS[f"tree {tree}"] = {"sense": "odom", "env": {}, "cwd": tree.resolve()}
        variants.append(f"tree {tree}")
    res = measure(
        args.repeats,
        args.timeout,
        variants,
        args.keep,
        max_others=args.max_others,
        extra_runs=args.extra_runs,
    )
    res["load"] = gate
    ticks = next(iter(res["summary"].values()))["ticks"]
    print(
        f"\nlockstep, scenarios/fig1.toml ({ticks} ticks), load average at start "
        f"{gate['load_at_start']}"
    )
    print(render(res), flush=True)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
