"""Every benchmark, one after the other: ``python bench/run_all.py [--json FILE]``.

Waits (at most 5 minutes, checking every 10 s) for a 1-min load average <= 1.0 first, since
another job's tests may be running; then runs bench/lockstep.py, bench/latency.py,
bench/rss.py, bench/batch.py and bench/processes.py, each as its own process (none of them
shares a zenoh session with another), and prints the machine, the tables and the project's
targets. About 2-3 minutes on 2 cores for the first three; bench/batch.py (10^3 to 10^5
agents, 2 rounds) adds several, bench/processes.py (10 to 100 agent processes in realtime,
1 round) about 2.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as c

HERE = Path(__file__).resolve().parent
BENCHES = [  # script, extra arguments, wall limit [s]
    ("lockstep", ["--repeats", "3"], 240.0),
    ("latency", ["--count", "1000", "--rounds", "4"], 120.0),
    ("rss", [], 120.0),
    ("batch", ["--rounds", "2"], 1200.0),
    ("processes", ["--rounds", "1"], 1500.0),
]


def run_bench(name: str, extra: list[str], limit_s: float, out: Path) -> dict[str, Any]:
    cmd = [sys.executable, str(HERE / f"{name}.py"), "--no-load-wait", "--json", str(out), *extra]
    print(f"\n===== {name}: {' '.join(cmd[1:])}  (load average {c.load_now()})", flush=True)
    t0 = time.monotonic()
    meter = c.Interference().start()
    proc = subprocess.Popen(cmd, start_new_session=True, cwd=c.ROOT, stdin=subprocess.DEVNULL)
    try:
        proc.wait(timeout=limit_s)
    except subprocess.TimeoutExpired:
        print(f"run_all: {name} took over {limit_s:.0f} s; stopping it", file=sys.stderr)
    finally:
        code = c.stop_process(proc, sig=signal.SIGINT, grace_s=30.0)
    wall = time.monotonic() - t0
    cpu = meter.stop()
    res: dict[str, Any] = json.loads(out.read_text()) if out.exists() else {"error": "no result"}
    res["exit"], res["bench_wall_s"], res["interference"] = code, round(wall, 1), cpu
    print(
        f"===== {name}: {wall:.0f} s, exit {code}; CPU: machine {cpu['machine_cpu_s']} s, "
        f"ours {cpu['our_cpu_s']} s, other processes ~{cpu['other_cpu_s']} s "
        f"({100 * cpu['other_share_of_capacity']:.0f} % of the machine); "
        f"steal {cpu['steal_s']} s",
        flush=True,
    )
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--json", type=Path, default=None, help="write every result here")
    p.add_argument("--no-load-wait", action="store_true")
    args = p.parse_args(argv)
    mach = c.machine()
    print("machine: " + ", ".join(f"{k} {v}" for k, v in mach.items()), flush=True)
    gate = (
        {"load_at_start": c.load_now(), "waited_s": 0.0}
        if args.no_load_wait
        else c.wait_for_quiet()
    )
    print(
        f"load average at measurement start: {gate['load_at_start']} "
        f"(waited {gate['waited_s']:.0f} s)",
        flush=True,
    )
    t0 = time.monotonic()
    results: dict[str, Any] = {
        "machine": mach,
        "load": gate,
        "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }
    with tempfile.TemporaryDirectory(prefix="zswarm-bench-") as tmp:
        for name, extra, limit in BENCHES:
            results[name] = run_bench(name, extra, limit, Path(tmp) / f"{name}.json")
    results["total_wall_s"] = round(time.monotonic() - t0, 1)

    print("\n===== targets")
    ls = results["lockstep"].get("summary", {}).get("default", {})
    tps = ls.get("median_ticks_per_s", float("nan"))
    print(
        f"lockstep ticks/s, 9 agent processes on {mach['nproc']} cores: median {tps:.0f} "
        f"(target >= 200): {'MET' if tps >= 200 else 'NOT MET'}"
    )
    rs = results["rss"].get("summary", {})
    if rs:
        print(
            f"agent RSS: max {rs['agent_rss_mib_max']:.1f} MiB = "
            f"{rs['agent_rss_mib_max'] * 1.048576:.1f} MB (target <= 60 MB): "
            f"{'MET' if rs['target_met'] else 'NOT MET'}"
        )
    cpu = results["rss"].get("cpu", {})
    if "total_ms_per_tick" in cpu:
        need = 1000 * mach["nproc"] / 200
        print(
            f"steady-state CPU per tick: {cpu['total_ms_per_tick']:.1f} ms at "
            f"{cpu['ticks_per_s']:.0f} ticks/s (200 ticks/s on {mach['nproc']} cores leaves "
            f"at most {need:.0f} ms per tick)"
        )
    lat = results["latency"].get("summary", {})
    if lat:
        a, b = lat["pose+codec"], lat["raw 64 B"]
        print(
            f"pose latency p50 {a['p50']:.0f} µs / p99 {a['p99']:.0f} µs vs raw "
            f"{b['p50']:.0f} / {b['p99']:.0f} µs (x{a['p50_ratio']:.2f} / x{a['p99_ratio']:.2f})"
        )
    for f in results["batch"].get("summary", {}).get("fits", []):
        if f["variant"] != "this tree" or not f.get("target_steps_per_s"):
            continue
        pts = [
            q
            for q in results["batch"]["summary"]["points"]
            if q["variant"] == f["variant"] and q["n"] == f["n"]
        ]
        top = max(pts, key=lambda q: q["k"]) if pts else None
        e2e = top["steps_per_s"] if top else float("nan")
        goal = f["target_steps_per_s"]
        print(
            f"zswarm simulate, {f['n']} agents: {e2e:.1f} steps/s end to end at K = "
            f"{top['k'] if top else '?'} (marginal {f['marginal_steps_per_s']:.1f}, fixed "
            f"{f['fixed_s']:.1f} s; target >= {goal:.0f}): "
            f"{'MET' if e2e >= goal else 'NOT MET'}"
        )
    pr = results["processes"].get("summary", {})
    if pr:
        knee = pr.get("knee")
        print(
            f"agent processes held in realtime on {mach['nproc']} cores (>= 99 % of ticks on "
            f"time and >= 99 % fresh commands): up to N = {knee if knee is not None else 'none'}"
            f" of {', '.join(str(n) for n in pr.get('per_n', {}))}"
        )
    print(f"total {results['total_wall_s']:.0f} s; load average now {c.load_now()}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
