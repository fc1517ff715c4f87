"""The batch simulator at scale, against its target (10^4 agents at >= 50 steps/s and 10^5 at
>= 5 steps/s, end to end, metrics and the three output files included; memory O(N·K)).

    python bench/batch.py [--sizes 1000,10000,100000] [--ticks 20,200] [--ticks-large 20,100]
                          [--rounds 3] [--tree DIR] [--tree-max-n 1000] [--json FILE]

For each size N a scenario is written to a temporary folder: single integrators on a ring,
``random = {box = [-b, b], min_separation = 0.3}`` with b = 0.5 √N, seed 1, the log-barrier
potential (d 0.6, k 0.02), dt 0.01 and duration K·dt for each K of ``--ticks`` (of
``--ticks-large`` from N >= ``--large-n``, 10^5, to keep the run short). Each (N, K) runs
``python -m zswarm simulate FILE --out DIR`` (cwd this tree, CI=1) as a process of its own:

* wall: time.perf_counter around the process, start-up and imports included;
* peak RSS and CPU: the child's own rusage, from ``os.wait4`` on its pid (not RUSAGE_CHILDREN,
  whose ru_maxrss is the largest of all children so far);
* the simulator's own loop time, from its line ``simulated K ticks in S s``;
* the sizes of trajectory.npz, report.json and run.rrd (the folder is removed afterwards).

Exit code 1 is the verdict FAILED (these random swarms do not converge in K ticks): expected.
Anything else, or no report.json, is an error, reported in the table and the JSON.

Derived per N: steps/s = K / wall for each K; a straight line through the median walls over K
(with two K: through both) gives the marginal rate 1 / slope (every stage, the fixed start-up
cancelled) and the fixed cost (the wall at K = 0); the same line through peak RSS gives the
memory per agent and tick.

Stage breakdown, for the largest K of each N: a fresh ``python -c`` process times the
imports, load_scenario (random placement included), simulate, Series.of,
build_report(..., series=), write_trajectory, write_report, and Recorder + log_batch + close,
as ``zswarm simulate`` calls them; also its peak RSS after each stage.

``--tree DIR`` (repeatable) runs the same ``zswarm simulate`` from another source tree (a
``git worktree`` of an earlier commit, e.g. ``git worktree add /tmp/base 037c1ba``), started
as ``python -m zswarm`` (``launch`` before the rename) with cwd DIR so that its packages
shadow this tree's, for N <= ``--tree-max-n`` only (a tree with all-pairs metrics is quadratic:
BENCHMARKS.md, "The batch simulator at scale"); the table gives old wall / new wall at equal
(N, K).

One discarded warm-up run per tree comes first (bytecode compilation, page cache). Then all
runs (variant, N, K, and the stage runs) are interleaved round robin, ``--rounds`` times, so
slow drift of the machine spreads over all of them; the tables give medians. Each run also
records the CPU time other processes used meanwhile (share of the machine; not re-run).
Numbers only: nothing here asserts a speed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as c

VENV_PY = c.ROOT / ".venv" / "bin" / "python"
PYTHON = str(VENV_PY) if VENV_PY.exists() else sys.executable
SIM_LINE = re.compile(r"simulated (\d+) ticks in ([0-9.]+) s")
FILES = ("trajectory.npz", "report.json", "run.rrd")
TARGETS = {10_000: 50.0, 100_000: 5.0}  # the target: steps/s end to end
NEW = "this tree"


# The stages of cmd_simulate (zswarm/cli.py), one by one; prints one JSON line.
STAGES = r"""
import json, os, resource, sys, time
os.environ.setdefault("CI", "1")
T = time.perf_counter
def rss():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
res = {"ms": {}, "rss_mib": {}}
def mark(name, t0):
    res["ms"][name] = 1e3 * (T() - t0)
    res["rss_mib"][name] = rss()
    return T()
t = T()
from pathlib import Path
from observer.recorder import Recorder, write_report, write_trajectory
from observer.report import Series, build_report
from swarm.scenario import load_scenario
from world.sim import simulate
t = mark("imports", t)
sc = load_scenario(Path(sys.argv[1]))
t = mark("load_scenario", t)
traj = simulate(sc)
t = mark("simulate", t)
s = Series.of(sc, traj)
t = mark("Series.of", t)
r = build_report(sc, traj, "batch", wall_s=traj.wall_s, series=s)
t = mark("build_report", t)
out = Path(sys.argv[2]); out.mkdir(parents=True, exist_ok=True)
write_trajectory(out / "trajectory.npz", traj, s)
t = mark("write_trajectory", t)
write_report(out / "report.json", r)
t = mark("write_report", t)
rec = Recorder(sc, out / "run.rrd"); rec.log_batch(traj, s.dmin, s.v, s.speed); rec.close()
t = mark("Recorder+log_batch+close", t)
res["ticks"] = sc.run.ticks
res["sim_wall_s"] = traj.wall_s
print("STAGES " + json.dumps(res))
"""
PER_TICK = (
    "simulate",
    "Series.of",
    "build_report",
    "write_trajectory",
    "write_report",
    "Recorder+log_batch+close",
)


# ---- scenarios and runs -------------------------------------------------------------------------
def write_scenario(folder: Path, n: int, k: int, dt: float = 0.01) -> Path:
    return c.write_scale_scenario(
        folder / f"bench_batch_{n}_{k}.toml", n, mode="lockstep", dt=dt, duration=round(k * dt, 12)
    )


def _package(tree: Path) -> str:
    # (a tree from before the rename of launch/ to zswarm/ starts as python -m launch)
    return "zswarm" if (tree / "zswarm" / "__main__.py").exists() else "launch"


def run_child(cmd: list[str], cwd: Path, log: Path, timeout_s: float) -> dict[str, Any]:
    """Run ``cmd`` (stdout and stderr to ``log``); wall, exit code and its own rusage."""
    env = dict(os.environ, CI="1", PYTHONUNBUFFERED="1")
    timed_out = threading.Event()
    meter = c.Interference().start()
    with log.open("wb") as out:
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            cmd,
            cwd=cwd,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )

        def kill() -> None:
            timed_out.set()
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)

        timer = threading.Timer(timeout_s, kill)
        timer.start()
        try:
            _, status, ru = os.wait4(proc.pid, 0)
        finally:
            timer.cancel()
        wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    # anything the child left in its group (nothing, normally)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    res: dict[str, Any] = {
        "exit": proc.returncode,
        "wall_s": wall,
        "peak_rss_mib": ru.ru_maxrss / 1024,
        "cpu_s": ru.ru_utime + ru.ru_stime,
        "others_share": meter.stop()["other_share_of_capacity"],
    }
    if timed_out.is_set():
        res["error"] = f"timed out after {timeout_s:.0f} s"
    return res


def run_simulate(tree: Path, scenario: Path, timeout_s: float, keep: bool) -> dict[str, Any]:
    """One ``zswarm simulate`` of ``scenario`` from source tree ``tree``."""
    out = Path(tempfile.mkdtemp(prefix="zswarm-bench-batch-"))
    cmd = [PYTHON, "-m", _package(tree), "simulate", str(scenario), "--out", str(out / "run")]
    if (tree / "observer" / "figure.py").exists():
        cmd.append("--no-figure")  # the target's three files; figure.png is not one
    res = run_child(cmd, tree, out / "stdout.txt", timeout_s)
    text = (out / "stdout.txt").read_text(errors="replace")
    res["sizes_mb"] = {
        f: (out / "run" / f).stat().st_size / 1e6 for f in FILES if (out / "run" / f).exists()
    }
    m = SIM_LINE.search(text)
    if m:
        res["sim_wall_s"] = float(m.group(2))
    report = out / "run" / "report.json"
    if report.exists():
        r = json.loads(report.read_text())
        res["passed"], res["report_ticks"] = r.get("passed"), r.get("ticks")
    if "error" not in res and (
        res["exit"] not in (0, 1)
        or not report.exists()
        or not m
        or res["exit"] != (0 if res.get("passed") else 1)
    ):
        res["error"] = f"exit {res['exit']}" + ("" if report.exists() else ", no report.json")
    if "error" in res:
        res["output_tail"] = text[-2000:]
        keep = True
    res["out"] = str(out)
    if not keep:
        shutil.rmtree(out, ignore_errors=True)
    return res


def run_stages(scenario: Path, timeout_s: float) -> dict[str, Any]:
    """The stage breakdown of one ``zswarm simulate`` of ``scenario``, in a fresh process."""
    out = Path(tempfile.mkdtemp(prefix="zswarm-bench-batch-stages-"))
    cmd = [PYTHON, "-c", STAGES, str(scenario), str(out / "run")]
    res = run_child(cmd, c.ROOT, out / "stdout.txt", timeout_s)
    text = (out / "stdout.txt").read_text(errors="replace")
    line = next((ln for ln in text.splitlines() if ln.startswith("STAGES ")), None)
    if line is not None and res["exit"] == 0:
        res.update(json.loads(line[len("STAGES ") :]))
    else:
        res.setdefault("error", f"exit {res['exit']}")
        res["output_tail"] = text[-2000:]
    shutil.rmtree(out, ignore_errors=True)
    return res


def check_tree(tree: Path) -> str:
    """Where ``world.sim`` comes from when started in ``tree`` (must be inside it)."""
    out = subprocess.run(
        [PYTHON, "-c", "import world.sim; print(world.sim.__file__)"],
        cwd=tree,
        capture_output=True,
        text=True,
        timeout=60,
    )
    where = out.stdout.strip()
    if out.returncode != 0 or not Path(where).resolve().is_relative_to(tree.resolve()):
        raise SystemExit(
            f"bench/batch.py: --tree {tree}: world.sim is imported from "
            f"{where or out.stderr.strip()[-300:]!r}, not from the tree"
        )
    return where


# ---- statistics -------------------------------------------------------------------------------
def summarise(runs: list[dict[str, Any]], stages: list[dict[str, Any]]) -> dict[str, Any]:
    cells: dict[tuple[str, int, int], list[dict[str, Any]]] = {}
    for r in runs:
        cells.setdefault((r["variant"], r["n"], r["k"]), []).append(r)
    points = []
    for (v, n, k), rs in cells.items():
        ok = [r for r in rs if "error" not in r]
        walls = [r["wall_s"] for r in ok]
        wall = c.median(walls)
        sizes = ok[0]["sizes_mb"] if ok else {}
        points.append(
            {
                "variant": v,
                "n": n,
                "k": k,
                "runs": len(ok),
                "errors": len(rs) - len(ok),
                "error_list": [r["error"] for r in rs if "error" in r],
                "wall_s": wall,
                "wall_min": min(walls, default=float("nan")),
                "wall_max": max(walls, default=float("nan")),
                "steps_per_s": c.ratio(k, wall),
                "sim_wall_s": c.median(r.get("sim_wall_s", float("nan")) for r in ok),
                "peak_rss_mib": c.median(r["peak_rss_mib"] for r in ok),
                "cpu_s": c.median(r["cpu_s"] for r in ok),
                "others_max": max((r["others_share"] for r in rs), default=float("nan")),
                "sizes_mb": sizes,
                "exits": sorted({r["exit"] for r in rs}),
            }
        )
    for p in points:
        p["rss_kib_per_agent"] = 1024 * p["peak_rss_mib"] / p["n"]
        if p["variant"] != NEW:
            new = next(
                (q for q in points if q["variant"] == NEW and (q["n"], q["k"]) == (p["n"], p["k"])),
                None,
            )
            p["old_over_new"] = c.ratio(p["wall_s"], new["wall_s"]) if new else float("nan")
    fits = []
    for v, n in dict.fromkeys((p["variant"], p["n"]) for p in points):
        ps = sorted((p for p in points if (p["variant"], p["n"]) == (v, n)), key=lambda p: p["k"])
        ks = [float(p["k"]) for p in ps]
        slope, fixed = c.line_fit(ks, [p["wall_s"] for p in ps])
        rss_slope, rss0 = c.line_fit(ks, [p["peak_rss_mib"] for p in ps])
        fits.append(
            {
                "variant": v,
                "n": n,
                "ks": [p["k"] for p in ps],
                "marginal_steps_per_s": 1 / slope if slope > 0 else float("nan"),
                "marginal_ms_per_step": 1e3 * slope,
                "fixed_s": fixed,
                "rss_bytes_per_agent_tick": rss_slope * 2**20 / n,
                "rss_at_k0_mib": rss0,
                "target_steps_per_s": TARGETS.get(n),
            }
        )
    stage_sum: dict[int, dict[str, Any]] = {}
    for n in sorted({s["n"] for s in stages}):
        ss = [s for s in stages if s["n"] == n and "error" not in s]
        names = list(ss[0]["ms"]) if ss else []
        stage_sum[n] = {
            "k": next(s["k"] for s in stages if s["n"] == n),
            "runs": len(ss),
            "errors": [s["error"] for s in stages if s["n"] == n and "error" in s],
            "ms": {m: c.median(s["ms"][m] for s in ss) for m in names},
            "rss_mib": {m: c.median(s["rss_mib"][m] for s in ss) for m in names},
            "wall_s": c.median(s["wall_s"] for s in ss),
            "peak_rss_mib": c.median(s["peak_rss_mib"] for s in ss),
        }
    return {"points": points, "fits": fits, "stages": stage_sum}


# ---- tables ---------------------------------------------------------------------------------
def _f(x: float | None, spec: str) -> str:
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def render(summary: dict[str, Any]) -> str:
    rows = []
    for p in summary["points"]:
        sz = p["sizes_mb"]
        rows.append(
            [
                p["variant"],
                p["n"],
                p["k"],
                f"{p['runs']}" + (f" (+{p['errors']} failed)" if p["errors"] else ""),
                _f(p["wall_s"], ".2f"),
                f"{_f(p['wall_min'], '.2f')}–{_f(p['wall_max'], '.2f')}",
                _f(p["steps_per_s"], ".1f"),
                _f(p["sim_wall_s"], ".2f"),
                _f(p["cpu_s"], ".2f"),
                _f(p["peak_rss_mib"], ".0f"),
                _f(p["rss_kib_per_agent"], ".1f"),
                " / ".join(_f(sz.get(f), ".2f") or "-" for f in FILES),
                _f(p.get("old_over_new"), ".1f"),
                f"{100 * p['others_max']:.0f} %",
            ]
        )
    out = [
        c.table(
            [
                "tree",
                "N",
                "K",
                "runs",
                "wall s (median)",
                "range",
                "steps/s (K/wall)",
                "simulate loop s",
                "CPU s",
                "peak RSS MiB",
                "RSS KiB/agent",
                "npz / json / rrd MB",
                "old ÷ new wall",
                "others' CPU (worst)",
            ],
            rows,
        )
    ]
    rows = []
    for f in summary["fits"]:
        rows.append(
            [
                f["variant"],
                f["n"],
                ",".join(map(str, f["ks"])),
                _f(f["fixed_s"], ".2f"),
                _f(f["marginal_ms_per_step"], ".2f"),
                _f(f["marginal_steps_per_s"], ".1f"),
                _f(f["rss_at_k0_mib"], ".0f"),
                _f(f["rss_bytes_per_agent_tick"], ".0f"),
                _f(f["target_steps_per_s"], ".0f") or "-",
            ]
        )
    out += [
        "",
        c.table(
            [
                "tree",
                "N",
                "K fitted",
                "fixed cost s (wall at K = 0)",
                "marginal ms/step",
                "marginal steps/s",
                "RSS at K = 0 MiB",
                "RSS B per agent·step",
                "issue 12 target steps/s",
            ],
            rows,
        ),
    ]
    st = summary["stages"]
    if st:
        ns = list(st)
        names = list(dict.fromkeys(m for s in st.values() for m in s["ms"]))
        head = ["stage"]
        for n in ns:
            head += [f"N={n} K={st[n]['k']} ms", "ms/step", "peak RSS MiB"]
        rows = []
        for m in names:
            row: list[Any] = [m]
            for n in ns:
                ms = st[n]["ms"].get(m, float("nan"))
                row += [
                    _f(ms, ".1f"),
                    _f(ms / st[n]["k"], ".2f") if m in PER_TICK else "",
                    _f(st[n]["rss_mib"].get(m, float("nan")), ".0f"),
                ]
            rows.append(row)
        total: list[Any] = ["sum (per step: the stages above)"]
        wall: list[Any] = ["process wall (start-up included)"]
        for n in ns:
            ms = st[n]["ms"]
            total += [
                _f(sum(ms.values()), ".1f"),
                _f(sum(ms.get(m, 0.0) for m in PER_TICK) / st[n]["k"], ".2f"),
                "",
            ]
            wall += [_f(1e3 * st[n]["wall_s"], ".1f"), "", _f(st[n]["peak_rss_mib"], ".0f")]
        rows += [total, wall]
        out += ["", c.table(head, rows)]
        errs = {n: s["errors"] for n, s in st.items() if s["errors"]}
        if errs:
            out.append(f"stage runs failed: {errs}")
    errs = [
        (p["variant"], p["n"], p["k"], p["error_list"])
        for p in summary["points"]
        if p["error_list"]
    ]
    if errs:
        out.append(f"failed runs: {errs}")
    return "\n".join(out)


def _ints(s: str) -> list[int]:
    return [int(x) for x in s.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--sizes",
        type=_ints,
        default=[1000, 10_000, 100_000],
        help="numbers of agents N, comma-separated",
    )
    p.add_argument("--ticks", type=_ints, default=[20, 200], help="steps K, comma-separated")
    p.add_argument(
        "--ticks-large", type=_ints, default=[20, 100], help="steps K from N >= --large-n on"
    )
    p.add_argument("--large-n", type=int, default=100_000)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument(
        "--tree",
        type=Path,
        action="append",
        default=[],
        help="also run zswarm simulate from this source tree (repeatable)",
    )
    p.add_argument(
        "--tree-max-n", type=int, default=1000, help="run the --tree variants only up to this N"
    )
    p.add_argument("--no-stages", action="store_true", help="skip the stage breakdown")
    p.add_argument("--timeout", type=float, default=900.0, help="per run [s]")
    p.add_argument(
        "--no-load-wait", action="store_true", help="do not wait for a load average <= 1.0 first"
    )
    p.add_argument("--keep", action="store_true", help="keep each run's output folder")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    args = p.parse_args(argv)
    command = "python bench/batch.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    mach = c.machine()
    trees = {NEW: c.ROOT}
    for tree in args.tree:
        check_tree(tree)
        trees[f"tree {tree}"] = tree.resolve()
    gate = (
        {"load_at_start": c.load_now(), "waited_s": 0.0}
        if args.no_load_wait
        else c.wait_for_quiet()
    )
    ticks = {n: args.ticks_large if n >= args.large_n else args.ticks for n in args.sizes}
    runs: list[dict[str, Any]] = []
    stages: list[dict[str, Any]] = []
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="zswarm-bench-batch-scen-") as tmp:
        files = {(n, k): write_scenario(Path(tmp), n, k) for n in args.sizes for k in ticks[n]}
        jobs: list[tuple[str, int, int]] = []
        for n in args.sizes:
            for k in ticks[n]:
                jobs += [(v, n, k) for v in trees if v == NEW or n <= args.tree_max_n]
            if not args.no_stages:
                jobs.append(("stages", n, max(ticks[n])))
        # one discarded run per tree first: bytecode compilation (a fresh worktree has no
        # __pycache__) and a cold page cache would land on whichever run came first
        for v, tree in trees.items():
            n0 = min(args.sizes)
            w = run_simulate(tree, files[n0, min(ticks[n0])], args.timeout, False)
            print(
                f"batch: warm-up {v}: {w['wall_s']:.2f} s, exit {w['exit']}"
                + (f"  ERROR {w['error']}" if "error" in w else ""),
                file=sys.stderr,
                flush=True,
            )
        for rnd in range(args.rounds):
            for v, n, k in jobs:
                if v == "stages":
                    r = run_stages(files[n, k], args.timeout)
                    stages.append({"n": n, "k": k, "round": rnd, **r})
                else:
                    r = run_simulate(trees[v], files[n, k], args.timeout, args.keep)
                    runs.append({"variant": v, "n": n, "k": k, "round": rnd, **r})
                print(
                    f"batch: round {rnd + 1}/{args.rounds} {v} N={n} K={k}: "
                    f"{r['wall_s']:.2f} s, peak RSS {r['peak_rss_mib']:.0f} MiB, "
                    f"exit {r['exit']}, others' CPU {100 * r['others_share']:.0f} %"
                    + (f"  ERROR {r['error']}" if "error" in r else ""),
                    file=sys.stderr,
                    flush=True,
                )
    summary = summarise(runs, stages)
    print(f"\ncommand: {command}")
    print("machine: " + ", ".join(f"{k} {v}" for k, v in mach.items()))
    print(
        f"load average at start {gate['load_at_start']}, now {c.load_now()}; "
        f"{args.rounds} round(s), {time.monotonic() - t_start:.0f} s"
    )
    print(render(summary), flush=True)
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "command": command,
                    "machine": mach,
                    "load": gate,
                    "rounds": args.rounds,
                    "trees": {k: str(v) for k, v in trees.items()},
                    "runs": runs,
                    "stages": stages,
                    "summary": {
                        **summary,
                        "stages": {str(n): s for n, s in summary["stages"].items()},
                    },
                },
                indent=1,
                default=str,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
