"""How many agent processes this machine holds in realtime: the curve, against the target.

    python bench/processes.py [--sizes 10,25,50,75,100] [--duration 10] [--dt 0.05]
                              [--rounds 1] [--timeout 240] [--no-load-wait] [--keep]
                              [--layout ring|random] [--spawn fork|exec|fork,exec]
                              [--tree DIR] [--json FILE]

``--tree DIR`` also runs each N from another source tree (a ``git worktree`` of an earlier
commit, with that tree's own defaults), interleaved with this tree's runs: a baseline
measured in the same minutes.

For each N of ``--sizes`` a scenario is written to a temporary folder: single integrators on
a ring graph, the log-barrier potential (d 0.6, k 0.02), realtime, dt ``--dt`` (0.05 s:
20 Hz), max_speed 1.0, checks min_distance 0.05 and converged_speed 0.001, placed by
``--layout``:

* ``ring`` (the default): the agents on the circle where the ring is at rest under law (5)
  (``_common.ring_rest_spacing``: 0.227 m apart at N = 100), each moved by up to ±2 cm
  (seed 1). The batch simulator passes every check of it within 10 s at 20 Hz (BENCHMARKS.md,
  "Processes at 20 Hz"), so a realtime run can be held to the target's "every check passes".
* ``random``: the scale scenario's ``random = {box = [-b, b], min_separation = 0.3}`` with
  b = 0.5 √N · 2 = √N, seed 1. At 20 Hz it collides in the batch simulator too and a random
  ring needs minutes to converge: a load test only.

Each run is ``python -m zswarm run FILE --mode realtime --out DIR --duration D --namespace
NS`` (cwd this tree, NS unique to the run) as a process of its own, in a session of its own.
Per run:

* alive after: the launcher's line ``all M processes alive after X s; running`` (M = N + 2:
  the world and the observer too; the launcher hosts the router);
* world ticks/s: K / S from ``world: K ticks in S s`` of DIR/logs/world.log (start barrier
  to last tick), against the target 1 / dt;
* on-time share = 1 − report.json ``overload.late_share`` (ticks that ran more than a period
  late), fresh-command share = 1 − ``overload.held_share`` (live robot-ticks held still for
  want of a fresh command);
* CPU, three ways: (a) the tree: ``os.wait4`` on the launcher's pid gives its rusage, which
  includes every descendant it waited for (the launcher waits for each child it starts; a
  child killed after the launcher died would be missed); (b) the machine: busy CPU-seconds
  from /proc/stat over the same interval (everything: our processes, kernel threads, anyone
  else; the cross-check of (a)); both divided by N × K, start-up (imports and sessions of N + 3
  processes) included; (c) steady: utime + stime of every process of the run (from
  /proc/PID/stat) between the first and the last launcher progress line of the running
  swarm, divided by N × the ticks between those lines (start-up and shut-down excluded), and
  that CPU over that wall (cores in use). A saturated machine (steady cores near nproc) gives
  about nproc / (N × achieved ticks/s) there: the cost of an agent-tick on a full machine,
  not on an idle one. Also the machine's capacity, cores × wall, and the share of it the tree
  and the machine used;
* memory: the sum of ``Pss`` (/proc/PID/smaps_rollup) over every process of the run, sampled
  once, D / 2 after the alive line; the processes are the launcher and its descendants (by
  /proc/*/stat ppid chains) plus any process with NS in its command line; a least-squares
  line over N gives MB per added agent and the fixed part;
* the verdict (passed, and the names of any failed checks), its collision_free value (the
  report's min_distance) and the exit code: 0 or 1 with a report.json is a verdict; anything
  else is an error, shown in the table.

After each run no process with NS in its command line may remain: any is killed and
reported (``leftovers``). A run that overruns ``--timeout`` gets SIGINT (the launcher's own
clean stop), then after 20 s SIGKILL for its group and every process with NS.

Sizes are interleaved round robin over ``--rounds``; the tables give medians. "The knee" is
the largest N whose world kept >= 99 % of ticks on time and gave >= 99 % of robot-ticks a
fresh command (the overload rule's bound, swarm/trajectory.py OVERLOAD_SHARE), medians.
Each run also records the CPU time other processes used meanwhile (not re-run).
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
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as c

VENV_PY = c.ROOT / ".venv" / "bin" / "python"
PYTHON = str(VENV_PY) if VENV_PY.exists() else sys.executable
ALIVE = re.compile(r"all (\d+) processes alive after ([0-9.]+) s; running")
TICK = re.compile(r"^t = .* tick\s+(\d+)/(\d+)")
WORLD_LINE = re.compile(r"world: (\d+) ticks in ([0-9.]+) s \(([0-9.]+) ticks/s\)")
SHARE_LIMIT = 0.99  # the target: >= 99 % on time and >= 99 % fresh commands
GRACE_S = 20.0  # SIGINT to SIGKILL when a run overruns


def write_scenario(
    folder: Path, n: int, dt: float, duration: float, layout: str, safety: str = "off"
) -> Path:
    path = folder / f"bench_processes_{n}_{safety}.toml"
    if layout == "ring":
        c.write_ring_scenario(path, n, mode="realtime", dt=dt, duration=duration)
    else:
        c.write_scale_scenario(path, n, mode="realtime", dt=dt, duration=duration, spread=2.0)
    if safety != "off":  # every agent's barrier filter on
        with path.open("a", encoding="utf-8") as f:
            f.write(f'\n[safety]\nfilter = "{safety}"\n')
    return path


# ---- the processes of a run -----------------------------------------------------------------
def run_pids(launcher: int, ns: str) -> list[int]:
    """Every live process of the run: the launcher, its descendants, anything with ``ns``."""
    pids = {launcher, *c.descendants(launcher), *c.pids_with_arg(ns)}
    return sorted(p for p in pids if Path(f"/proc/{p}").exists())


def _signal_run(pid: int, ns: str, sig: int) -> None:
    """``sig`` to the launcher's group and to every process of the run."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, sig)
    for p in {*c.descendants(pid), *c.pids_with_arg(ns)}:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(p, sig)


def _wait4(pid: int, timeout_s: float) -> tuple[int, Any] | None:
    """``os.wait4(pid)`` bounded by ``timeout_s``: (status, rusage), or None if still running."""
    deadline = time.monotonic() + timeout_s
    while True:
        got, status, ru = os.wait4(pid, os.WNOHANG)
        if got == pid:
            return status, ru
        if time.monotonic() >= deadline:
            return None
        time.sleep(0.05)


# ---- one run --------------------------------------------------------------------------------
def run_one(
    n: int,
    scenario: Path,
    duration: float,
    dt: float,
    timeout_s: float,
    keep: bool,
    spawn: str = "fork",
) -> dict[str, Any]:
    ns = c.unique_ns("proc")
    out = Path(tempfile.mkdtemp(prefix="zswarm-bench-processes-"))
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    env.update(CI="1", PYTHONUNBUFFERED="1")
    tree = Path(spawn.removeprefix("tree:")) if spawn.startswith("tree:") else None
    cmd = [
        PYTHON,
        "-m",
        "zswarm",
        "run",
        str(scenario),
        "--mode",
        "realtime",
        "--out",
        str(out / "run"),
        "--duration",
        str(duration),
        "--namespace",
        ns,
        "--timeout",
        str(timeout_s),
        *(["--spawn", spawn] if tree is None else []),
    ]
    res: dict[str, Any] = {"n": n, "spawn": spawn, "namespace": ns, "out": str(out)}
    meter = c.Interference().start()
    busy0 = c.cpu_busy_s()
    t0 = time.monotonic()
    with (out / "launcher.err").open("wb") as err:
        proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=err,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env=env,
            cwd=tree or c.ROOT,
        )
    reader = c.LineReader(proc.stdout)
    deadline = t0 + timeout_s + 15.0  # zswarm's own --timeout fires first, normally
    alive_at: float | None = None
    samples: list[dict[str, Any]] = []  # CPU of the run's processes at progress lines
    got: tuple[int, Any] | None = None
    try:
        while (left := deadline - time.monotonic()) > 0:
            line = reader.next(min(left, 0.25))
            now = time.monotonic()
            if line is None and reader.eof:
                break
            if line is not None and alive_at is None and (m := ALIVE.search(line)):
                alive_at = now
                res["alive_after_s"] = float(m.group(2))
                res["processes_expected"] = int(m.group(1))
            elif line is not None and alive_at is not None and (m := TICK.search(line)):
                tick, total_ticks = int(m.group(1)), int(m.group(2))
                if tick < total_ticks and (not samples or tick > samples[-1]["tick"]):
                    pids = run_pids(proc.pid, ns)
                    cpus = [c.cpu_s_of(p) for p in pids]
                    samples.append(
                        {
                            "t": now,
                            "tick": tick,
                            "pids": len(pids),
                            "cpu_s": sum(x for x in cpus if x is not None),
                            "busy_s": c.cpu_busy_s(),
                        }
                    )
            if alive_at is not None and "pss_kib" not in res and now >= alive_at + duration / 2:
                pids = run_pids(proc.pid, ns)
                pss = [c.rollup_kib(p) for p in pids]
                res["pss_kib"] = sum(x.get("Pss", 0) for x in pss if x)
                res["pss_processes"] = sum(x is not None for x in pss)
                res["pss_at_s_after_alive"] = round(now - alive_at, 2)
        got = _wait4(proc.pid, max(0.0, deadline - time.monotonic()) + 5.0)
        if got is None:
            res["error"] = f"timed out after {time.monotonic() - t0:.0f} s"
            _signal_run(proc.pid, ns, signal.SIGINT)
            got = _wait4(proc.pid, GRACE_S)
        if got is None:
            _signal_run(proc.pid, ns, signal.SIGKILL)
            got = _wait4(proc.pid, 10.0)
    finally:
        if got is None:  # an exception, or SIGKILL did not end it
            _signal_run(proc.pid, ns, signal.SIGKILL)
            with contextlib.suppress(ChildProcessError):
                got = _wait4(proc.pid, 10.0)
    wall = time.monotonic() - t0
    busy = c.cpu_busy_s() - busy0
    res["interference"] = meter.stop()
    if got is not None:
        status, ru = got
        proc.returncode = os.waitstatus_to_exitcode(status)
        res["tree_cpu_s"] = ru.ru_utime + ru.ru_stime
    res["exit"] = proc.returncode
    res["wall_s"] = wall
    res["machine_busy_s"] = busy
    res["capacity_cpu_s"] = c.nproc() * wall
    # nothing of the run may remain: kill and report whatever does
    time.sleep(0.2)
    left_over = c.pids_with_arg(ns)
    for p in left_over:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(p, signal.SIGKILL)
    res["leftovers"] = left_over
    if proc.stdout is not None:
        reader.drain()
        proc.stdout.close()
    res["stdout_tail"] = reader.lines[-12:]

    if len(samples) >= 2 and samples[-1]["tick"] > samples[0]["tick"]:
        a, b = samples[0], samples[-1]
        ticks = b["tick"] - a["tick"]
        res["steady"] = {
            "ticks": ticks,
            "wall_s": b["t"] - a["t"],
            "cpu_s": b["cpu_s"] - a["cpu_s"],
            "busy_s": b["busy_s"] - a["busy_s"],
            "pids": [a["pids"], b["pids"]],
            "ms_per_agent_tick": 1e3 * (b["cpu_s"] - a["cpu_s"]) / (n * ticks),
            "busy_ms_per_agent_tick": 1e3 * (b["busy_s"] - a["busy_s"]) / (n * ticks),
        }
    world_log = out / "run" / "logs" / "world.log"
    m = WORLD_LINE.search(world_log.read_text(errors="replace")) if world_log.exists() else None
    if m:
        k, s = int(m.group(1)), float(m.group(2))
        res.update(world_ticks=k, world_s=s, world_tps=k / s if s > 0 else float("nan"))
        if "tree_cpu_s" in res and k:
            res["tree_ms_per_agent_tick"] = 1e3 * res["tree_cpu_s"] / (n * k)
            res["machine_ms_per_agent_tick"] = 1e3 * busy / (n * k)
    report = out / "run" / "report.json"
    if report.exists():
        r = json.loads(report.read_text())
        load = r.get("overload") or {}
        res.update(
            passed=r.get("passed"),
            report_ticks=r.get("ticks"),
            failed=[k for k, v in r.get("checks", {}).items() if not v.get("passed")],
            min_distance=r.get("min_distance"),
            collision_free=r.get("checks", {}).get("collision_free", {}).get("passed"),
            overload=load,
            on_time_share=1.0 - load["late_share"] if "late_share" in load else None,
            fresh_share=1.0 - load["held_share"] if "held_share" in load else None,
        )
    if "error" not in res and (res["exit"] not in (0, 1) or not report.exists() or not m):
        res["error"] = (
            f"exit {res['exit']}"
            + ("" if report.exists() else ", no report.json")
            + ("" if m else ", no world line")
        )
    if "error" in res:
        res["launcher_err_tail"] = (out / "launcher.err").read_text(errors="replace")[-2000:]
        keep = True
    if not keep:
        shutil.rmtree(out, ignore_errors=True)
    return res


# ---- summary and tables ---------------------------------------------------------------------
def _med(rs: list[dict[str, Any]], key: str) -> float:
    return c.median(r[key] for r in rs if r.get(key) is not None)


def summarise(runs: list[dict[str, Any]], sizes: list[int], dt: float) -> dict[str, Any]:
    per: dict[int, dict[str, Any]] = {}
    for n in sizes:
        rs = [r for r in runs if r["n"] == n]
        steady = [r["steady"] for r in rs if "steady" in r]
        pss_mb = c.median(r["pss_kib"] * 1024 / 1e6 for r in rs if "pss_kib" in r)
        per[n] = {
            "runs": len(rs),
            "errors": [r["error"] for r in rs if "error" in r],
            "alive_after_s": _med(rs, "alive_after_s"),
            "world_tps": _med(rs, "world_tps"),
            "target_tps": 1 / dt,
            "world_ticks": _med(rs, "world_ticks"),
            "on_time_share": _med(rs, "on_time_share"),
            "fresh_share": _med(rs, "fresh_share"),
            "max_late_s": c.median(
                r["overload"].get("max_late_s") for r in rs if r.get("overload")
            ),
            "tree_ms": _med(rs, "tree_ms_per_agent_tick"),
            "machine_ms": _med(rs, "machine_ms_per_agent_tick"),
            "steady_ms": c.median(s["ms_per_agent_tick"] for s in steady),
            "steady_busy_ms": c.median(s["busy_ms_per_agent_tick"] for s in steady),
            "steady_ticks": c.median(s["ticks"] for s in steady),
            "steady_cores": c.median(s["cpu_s"] / s["wall_s"] for s in steady if s["wall_s"] > 0),
            "wall_s": _med(rs, "wall_s"),
            "capacity_cpu_s": _med(rs, "capacity_cpu_s"),
            "tree_cpu_s": _med(rs, "tree_cpu_s"),
            "machine_busy_s": _med(rs, "machine_busy_s"),
            "tree_share": c.median(
                c.ratio(r["tree_cpu_s"], r["capacity_cpu_s"]) for r in rs if "tree_cpu_s" in r
            ),
            "machine_share": c.median(
                c.ratio(r["machine_busy_s"], r["capacity_cpu_s"]) for r in rs
            ),
            "others_share": c.median(r["interference"]["other_share_of_capacity"] for r in rs),
            "pss_mb": pss_mb,
            "pss_mb_per_agent": pss_mb / n,
            "pss_processes": _med(rs, "pss_processes"),
            "min_distance": _med(rs, "min_distance"),
            "collision_free": [r.get("collision_free") for r in rs],
            "passed": [r.get("passed") for r in rs],
            "failed": sorted({k for r in rs for k in r.get("failed", [])}),
            "exit": [r["exit"] for r in rs],
            "leftovers": sum(len(r["leftovers"]) for r in rs),
        }
    held = [
        n
        for n, s in per.items()
        if s["on_time_share"] >= SHARE_LIMIT and s["fresh_share"] >= SHARE_LIMIT
    ]
    slope, icpt = c.line_fit([float(n) for n in per], [s["pss_mb"] for s in per.values()])
    return {
        "per_n": per,
        "knee": max(held) if held else None,
        "held": held,
        "pss_mb_per_added_agent": slope,
        "pss_mb_fixed": icpt,
    }


def _pct(x: float) -> str:
    return "" if x is None or math.isnan(x) else f"{100 * x:.2f} %"


def _yn(xs: list[Any]) -> str:
    return "/".join("y" if x else "n" if x is not None else "?" for x in xs)


def render(summary: dict[str, Any]) -> str:
    per = summary["per_n"]
    rows = []
    for n, s in per.items():
        rows.append(
            [
                n,
                s["runs"],
                s["alive_after_s"],
                f"{s['world_tps']:.2f} / {s['target_tps']:g}",
                s["world_ticks"],
                _pct(s["on_time_share"]),
                _pct(s["fresh_share"]),
                f"{1e3 * s['max_late_s']:.0f}" if not math.isnan(s["max_late_s"]) else "",
                f"{s['min_distance']:.3f}",
                _yn(s["collision_free"]),
                _yn(s["passed"]),
                ", ".join(s["failed"]) or "-",
                "/".join(str(x) for x in s["exit"]),
                "; ".join(s["errors"]) or "",
            ]
        )
    t1 = c.table(
        [
            "N",
            "runs",
            "alive after s",
            "world ticks/s vs target",
            "ticks",
            "on time",
            "fresh commands",
            "max late ms",
            "min distance m",
            "collision free",
            "passed",
            "failed checks",
            "exit",
            "errors",
        ],
        rows,
    )
    rows = []
    for n, s in per.items():
        rows.append(
            [
                n,
                s["tree_ms"],
                s["machine_ms"],
                s["steady_ms"],
                s["steady_busy_ms"],
                s["steady_cores"],
                s["wall_s"],
                s["capacity_cpu_s"],
                s["tree_cpu_s"],
                s["machine_busy_s"],
                _pct(s["tree_share"]),
                _pct(s["machine_share"]),
                _pct(s["others_share"]),
                s["pss_mb"],
                s["pss_mb_per_agent"],
                int(s["pss_processes"]) if not math.isnan(s["pss_processes"]) else "",
            ]
        )
    t2 = c.table(
        [
            "N",
            "CPU ms/agent-tick tree",
            "machine",
            "steady tree",
            "steady machine",
            "steady cores (tree)",
            "wall s",
            "capacity CPU s",
            "tree CPU s",
            "machine busy s",
            "tree share",
            "machine share",
            "others' share",
            "Pss MB total",
            "Pss MB / agent",
            "processes",
        ],
        rows,
    )
    knee = summary["knee"]
    held = ", ".join(str(n) for n in summary["held"]) or "none"
    fit = (
        f"Pss, least squares over N: {summary['pss_mb_per_added_agent']:.1f} MB per added "
        f"agent + {summary['pss_mb_fixed']:.0f} MB fixed"
    )
    return (
        t1 + "\n\n" + t2 + "\n" + fit + "\n\nthe knee (largest N with >= 99 % of ticks "
        f"on time and >= 99 % fresh commands, medians): {knee if knee is not None else 'none'} "
        f"(held at N = {held})"
    )


def _label(key: str) -> str:
    spawn, _, safety = key.partition("+")
    label = (
        f"tree {spawn.removeprefix('tree:')}" if spawn.startswith("tree:") else f"--spawn {spawn}"
    )
    return f"{label}, [safety] filter = {safety}" if safety else label


def _ints(s: str) -> list[int]:
    return [int(x) for x in s.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--sizes",
        type=_ints,
        default=[10, 25, 50, 75, 100],
        help="numbers of agent processes N, comma-separated",
    )
    p.add_argument("--duration", type=float, default=10.0, help="simulated = wall [s]")
    p.add_argument("--dt", type=float, default=0.05, help="the tick [s] (20 Hz)")
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--timeout", type=float, default=240.0, help="per run [s]")
    p.add_argument(
        "--no-load-wait", action="store_true", help="do not wait for a load average <= 1.0 first"
    )
    p.add_argument("--keep", action="store_true", help="keep each run's output folder")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    p.add_argument(
        "--layout",
        choices=("ring", "random"),
        default="ring",
        help="ring: a ring at rest on its circle, perturbed (every check can "
        "pass); random: issue 12's random placement (collides at 20 Hz, batch too)",
    )
    p.add_argument(
        "--spawn",
        default="fork",
        help="zswarm run --spawn: fork, exec or fork,exec (both, interleaved run by run)",
    )
    p.add_argument(
        "--safety",
        default="off",
        help="the scenario's [safety] filter: off, "
        "barrier, or off,barrier (both, interleaved run by run)",
    )
    p.add_argument(
        "--tree",
        type=Path,
        action="append",
        default=[],
        help="also run from this source tree (a git worktree of an earlier "
        "commit, its own defaults), interleaved; repeatable",
    )
    args = p.parse_args(argv)
    spawns = [x.strip() for x in args.spawn.split(",") if x.strip()]
    spawns += [f"tree:{t.resolve()}" for t in args.tree]
    safeties = [x.strip() for x in args.safety.split(",") if x.strip()]
    keys = [sp if sf == "off" else f"{sp}+{sf}" for sp in spawns for sf in safeties]
    command = "python bench/processes.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    mach = c.machine()
    gate = (
        {"load_at_start": c.load_now(), "waited_s": 0.0}
        if args.no_load_wait
        else c.wait_for_quiet()
    )
    runs: list[dict[str, Any]] = []
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="zswarm-bench-processes-scen-") as tmp:
        files = {
            (n, sf): write_scenario(Path(tmp), n, args.dt, args.duration, args.layout, sf)
            for n in args.sizes
            for sf in safeties
        }
        for rnd in range(args.rounds):
            for n, key in [(n, k) for n in args.sizes for k in keys]:
                spawn, _, safety = key.partition("+")
                r = run_one(
                    n,
                    files[(n, safety or "off")],
                    args.duration,
                    args.dt,
                    args.timeout,
                    args.keep,
                    spawn,
                )
                r["spawn"], r["round"] = key, rnd
                runs.append(r)
                print(
                    f"processes: round {rnd + 1}/{args.rounds} N={n} {_label(key)}: "
                    f"alive after "
                    f"{r.get('alive_after_s')} s, world {r.get('world_tps', float('nan')):.2f}"
                    f" ticks/s, on time {_pct(r.get('on_time_share'))}, fresh "
                    f"{_pct(r.get('fresh_share'))}, wall {r['wall_s']:.0f} s, exit "
                    f"{r['exit']}, others' CPU "
                    f"{100 * r['interference']['other_share_of_capacity']:.0f} %"
                    + (f", leftovers {r['leftovers']}" if r["leftovers"] else "")
                    + (f"  ERROR {r['error']}" if "error" in r else ""),
                    file=sys.stderr,
                    flush=True,
                )
    summaries = {
        k: summarise([r for r in runs if r["spawn"] == k], args.sizes, args.dt) for k in keys
    }
    print(f"\ncommand: {command}")
    print("machine: " + ", ".join(f"{k} {v}" for k, v in mach.items()))
    print(
        f"load average at start {gate['load_at_start']}, now {c.load_now()}; "
        f"{args.rounds} round(s), {time.monotonic() - t_start:.0f} s; duration "
        f"{args.duration:g} s at dt {args.dt:g} s (target {1 / args.dt:g} ticks/s)"
    )
    for sp, summary in summaries.items():
        print(f"\n{_label(sp)}\n{render(summary)}", flush=True)
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "command": command,
                    "machine": mach,
                    "load": gate,
                    "rounds": args.rounds,
                    "duration": args.duration,
                    "dt": args.dt,
                    "runs": runs,
                    "summary": {
                        sp: {**sm, "per_n": {str(n): s for n, s in sm["per_n"].items()}}
                        for sp, sm in summaries.items()
                    },
                },
                indent=1,
                default=str,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
