"""Memory of each process of a running swarm, against bare Python/zenoh processes.

    python bench/rss.py [--json FILE]

Starts ``zswarm run scenarios/fig1.toml --duration 20`` (lockstep, 2000 ticks), waits
(bounded) for its ``all 11 processes alive`` line, lets it run ``--settle`` seconds, then reads
for the launcher (it hosts the router), the world, the observer and every agent (the
launcher's children, from /proc/*/stat): ``VmRSS``, ``VmHWM`` (peak RSS), ``RssAnon`` and
``Threads`` from /proc/PID/status, and ``Pss`` from /proc/PID/smaps_rollup (RSS with shared
pages divided among the processes sharing them; the sum of Pss is what the swarm really costs).

Baselines, started while the swarm runs and measured at the same moment:

* ``python (idle)``: the interpreter alone;
* ``python + imports``: ``import zenoh, numpy, msgspec``, no session;
* ``python + imports + session``: the same plus a client session connected to the swarm's
  router (the client config of ``swarm.bus.zenoh_config``), with the agents' ZENOH_RUNTIME.

Then, over three of the launcher's one-second progress lines, the CPU time (utime + stime,
every thread) each of those processes spends per lockstep tick: where the tick's time goes.

Then SIGINT to the launcher, a bounded wait, and SIGKILL for anything left.
"""

from __future__ import annotations

import argparse
import json
import os
import re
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

ALIVE = re.compile(r"all (\d+) processes alive")
TICK = re.compile(r"^t = .* tick\s+(\d+)/(\d+)")
ROUTER = re.compile(r"router (tcp/127\.0\.0\.1:\d+)")

_WAIT = (
    "import select, sys\nprint('ready', flush=True)\nselect.select([sys.stdin], [], [], {hold})\n"
)
BASELINES = {
    "python (idle)": _WAIT,
    "python + imports": "import zenoh, numpy, msgspec\n" + _WAIT,
    "python + imports + session": (
        "import json, zenoh, numpy, msgspec\n"
        "c = zenoh.Config()\n"
        "for k, v in [('mode', 'client'), ('scouting/multicast/enabled', False),\n"
        "             ('connect/endpoints', [{endpoint!r}]), ('listen/endpoints', []),\n"
        "             ('transport/link/tx/lease', 1000), ('connect/timeout_ms', -1),\n"
        "             ('connect/exit_on_failure', False)]:\n"
        "    c.insert_json5(k, json.dumps(v))\n"
        "with zenoh.open(c) as s:\n"
        "    pub = s.declare_publisher('{ns}/agent/99/pose')\n"
        "    sub = s.declare_subscriber('{ns}/agent/0/pose', lambda sample: None)\n"
        "    tok = s.liveliness().declare_token('{ns}/bench/alive/99')\n"
        "    import select, sys\n"
        "    print('ready', flush=True)\n"
        "    select.select([sys.stdin], [], [], {hold})\n"
        "    sub.undeclare()\n"
    ),
}


def mem_of(pid: int) -> dict[str, Any] | None:
    """VmRSS, VmHWM, RssAnon, Threads [KiB / count] and Pss [KiB] of ``pid``; None if gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    rollup = c.rollup_kib(pid, ("Pss", "Pss_Anon"))
    if rollup is None:
        return None
    out: dict[str, Any] = {}
    for line in status.splitlines():
        key, _, rest = line.partition(":")
        if key in ("VmRSS", "VmHWM", "RssAnon", "RssFile", "Threads"):
            out[key] = int(rest.split()[0])
    return {**out, **rollup}


def cpu_per_tick(out: c.LineReader, procs: dict[str, int], lines: int = 3) -> dict[str, Any]:
    """CPU [ms] each process spends per lockstep tick, between two progress lines of the
    launcher ``lines`` apart (one a second): steady state, start-up excluded."""
    is_tick = lambda s: TICK.search(s) is not None  # noqa: E731
    first = out.until(is_tick, 5.0)
    if first is None:
        return {"error": "no progress line"}
    t1, k1 = time.monotonic(), int(TICK.search(first).group(1))  # type: ignore[union-attr]
    cpu1 = {name: c.cpu_s_of(pid) for name, pid in procs.items()}
    last = first
    for _ in range(lines):
        nxt = out.until(is_tick, 5.0)
        if nxt is None:
            return {"error": "the run ended inside the CPU window (raise --duration)"}
        last = nxt
    t2, k2 = time.monotonic(), int(TICK.search(last).group(1))  # type: ignore[union-attr]
    cpu2 = {name: c.cpu_s_of(pid) for name, pid in procs.items()}
    if any(v is None for v in (*cpu1.values(), *cpu2.values())):
        return {"error": "a process exited inside the CPU window (raise --duration)"}
    ticks = k2 - k1
    if k2 >= int(TICK.search(last).group(2)):  # type: ignore[union-attr]
        return {"error": "the run ended inside the CPU window (raise --duration)"}
    if ticks <= 0:
        return {"error": f"no ticks between progress lines ({first!r}, {last!r})"}
    per = {
        name: 1000 * (cpu2[name] - cpu1[name]) / ticks
        for name in procs
        if cpu1[name] is not None and cpu2[name] is not None
    }
    return {
        "ticks": ticks,
        "wall_s": t2 - t1,
        "ticks_per_s": ticks / (t2 - t1),
        "ms_per_tick": per,
        "total_ms_per_tick": sum(per.values()),
    }


def role_of(pid: int) -> str:
    argv = c.cmdline(pid)
    if "-m" in argv:
        pkg = argv[argv.index("-m") + 1]
        if pkg == "agent" and "--id" in argv:
            return f"agent-{argv[argv.index('--id') + 1]}"
        return pkg
    if any("multiprocessing.forkserver" in a for a in argv):
        return "fork server"
    if any("multiprocessing.resource_tracker" in a for a in argv):
        return "resource tracker"
    return " ".join(argv[:3])


def measure(duration: float, settle_s: float, timeout_s: float, log: bool = True) -> dict[str, Any]:
    from swarm.bus import CLIENT_RUNTIME

    ns = c.unique_ns("rss")
    tmp = Path(tempfile.mkdtemp(prefix="zswarm-bench-rss-"))
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    env["PYTHONUNBUFFERED"] = "1"
    cmd = [
        *c.zswarm_cmd(),
        "run",
        str(c.SCENARIO),
        "--out",
        str(tmp),
        "--namespace",
        ns,
        "--duration",
        str(duration),
        "--timeout",
        str(timeout_s),
    ]
    res: dict[str, Any] = {"namespace": ns, "duration": duration, "settle_s": settle_s}
    baselines: dict[str, subprocess.Popen[bytes]] = {}
    with (tmp / "launcher.err").open("wb") as err:
        launcher = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=err,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env=env,
            cwd=c.ROOT,
        )
    out = c.LineReader(launcher.stdout)
    try:
        first = out.until(lambda s: ROUTER.search(s) is not None, 30.0)
        if first is None:
            raise RuntimeError("no 'router tcp/...' line from the launcher in 30 s")
        endpoint = ROUTER.search(first).group(1)  # type: ignore[union-attr]
        alive = out.until(lambda s: ALIVE.search(s) is not None, 60.0)
        if alive is None:
            raise RuntimeError("no 'all N processes alive' line in 60 s")
        res["alive_line"] = alive
        for name, code in BASELINES.items():
            src = code.format(endpoint=endpoint, ns=ns, hold=timeout_s)
            benv = {**env, "ZENOH_RUNTIME": CLIENT_RUNTIME}
            baselines[name] = subprocess.Popen(
                [sys.executable, "-c", src],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                start_new_session=True,
                env=benv,
                cwd=c.ROOT,
            )
        for name, proc in baselines.items():
            if c.LineReader(proc.stdout).until(lambda s: s == "ready", 20.0) is None:
                raise RuntimeError(f"baseline {name!r} not ready in 20 s")
        time.sleep(settle_s)
        procs: dict[str, int] = {"launcher (+ router)": launcher.pid}
        for pid in c.descendants(launcher.pid):
            procs[role_of(pid)] = pid
        out.drain()
        progress = [ln for ln in out.lines if ln.startswith("t = ")]
        res["progress_at_sample"] = progress[-1] if progress else None
        res["load_at_sample"] = c.load_now()
        mem = {name: mem_of(pid) for name, pid in procs.items()}
        mem.update({name: mem_of(p.pid) for name, p in baselines.items()})
        res["mem_kib"] = mem
        res["cpu"] = cpu_per_tick(out, procs)
        if log:
            print(
                f"rss: sampled {len(mem)} processes at {res['progress_at_sample']}",
                file=sys.stderr,
                flush=True,
            )
    finally:
        res["launcher_exit"] = c.stop_process(launcher, token=ns, sig=signal.SIGINT, grace_s=20.0)
        for proc in baselines.values():
            if proc.stdin is not None:
                proc.stdin.close()
            c.stop_process(proc, sig=signal.SIGTERM, grace_s=5.0)
        res["leftovers"] = c.pids_with_arg(ns)
        shutil.rmtree(tmp, ignore_errors=True)
    return summarize(res)


def summarize(res: dict[str, Any]) -> dict[str, Any]:
    mem = res["mem_kib"]
    agents = {k: v for k, v in mem.items() if k.startswith("agent-") and v}
    mib = lambda kib: kib / 1024  # noqa: E731
    rss = sorted(mib(v["VmRSS"]) for v in agents.values())
    pss = sorted(mib(v["Pss"]) for v in agents.values())
    base = mem.get("python + imports + session") or {}
    swarm = [v for k, v in mem.items() if not k.startswith("python") and v]
    res["summary"] = {
        "agents": len(agents),
        "agent_rss_mib_median": c.median(rss),
        "agent_rss_mib_max": max(rss, default=0.0),
        "agent_pss_mib_median": c.median(pss),
        "agent_pss_mib_max": max(pss, default=0.0),
        "agent_hwm_mib_max": max((mib(v["VmHWM"]) for v in agents.values()), default=0.0),
        "baseline_rss_mib": mib(base.get("VmRSS", 0)),
        "baseline_pss_mib": mib(base.get("Pss", 0)),
        "agent_rss_ratio_to_baseline": c.ratio(c.median(rss), mib(base.get("VmRSS", 0))),
        "agent_pss_ratio_to_baseline": c.ratio(c.median(pss), mib(base.get("Pss", 0))),
        "swarm_pss_mib_total": sum(mib(v["Pss"]) for v in swarm),
        "swarm_rss_mib_total": sum(mib(v["VmRSS"]) for v in swarm),
        "target_agent_rss_mb": 60.0,
        "target_met": max(rss, default=1e9) * 1.048576 <= 60.0,  # 60 MB = 57.2 MiB
    }
    return res


def render(res: dict[str, Any]) -> str:
    base = (res["mem_kib"].get("python + imports + session") or {}).get("VmRSS") or 0
    rows = []
    for name, m in res["mem_kib"].items():
        if not m:
            rows.append([name, "gone", "", "", "", "", "", ""])
            continue
        rows.append(
            [
                name,
                m["VmRSS"] / 1024,
                m["Pss"] / 1024,
                m["VmHWM"] / 1024,
                m["RssAnon"] / 1024,
                m["RssFile"] / 1024,
                m["Threads"],
                f"{c.ratio(m['VmRSS'], base):.2f}",
            ]
        )
    return c.table(
        [
            "process",
            "VmRSS MiB",
            "Pss MiB",
            "VmHWM MiB",
            "RssAnon MiB",
            "RssFile MiB",
            "threads",
            "RSS ÷ baseline",
        ],
        rows,
    )


def render_cpu(res: dict[str, Any]) -> str:
    cpu = res.get("cpu", {})
    if "ms_per_tick" not in cpu:
        return f"CPU per tick: {cpu.get('error', 'not measured')}"
    total = cpu["total_ms_per_tick"]
    per = cpu["ms_per_tick"]
    agents = sum(v for k, v in per.items() if k.startswith("agent-"))
    rows = [
        [k, v, f"{100 * v / total:.0f} %"] for k, v in per.items() if not k.startswith("agent-")
    ]
    rows.append(
        [
            f"agents ({sum(k.startswith('agent-') for k in per)}), together",
            agents,
            f"{100 * agents / total:.0f} %",
        ]
    )
    rows.append(["all", total, "100 %"])
    head = (
        f"CPU per lockstep tick, steady state: {cpu['ticks']} ticks in {cpu['wall_s']:.2f} s "
        f"({cpu['ticks_per_s']:.0f} ticks/s); capacity at {c.nproc()} cores = "
        f"{1000 * c.nproc() / cpu['ticks_per_s']:.1f} ms per tick"
    )
    return head + "\n" + c.table(["process", "CPU ms / tick", "share"], rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--duration", type=float, default=20.0, help="simulated [s]")
    p.add_argument("--settle", type=float, default=3.0, help="seconds of running before the sample")
    p.add_argument("--timeout", type=float, default=90.0, help="the run's wall limit [s]")
    p.add_argument("--no-load-wait", action="store_true")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    gate = (
        {"load_at_start": c.load_now(), "waited_s": 0.0}
        if args.no_load_wait
        else c.wait_for_quiet()
    )
    res = measure(args.duration, args.settle, args.timeout)
    res["load"] = gate
    s = res["summary"]
    print(
        f"\nmemory, fig1 (9 agents) running, sampled {args.settle:g} s after all alive "
        f"({res.get('progress_at_sample')}); load average at start {gate['load_at_start']}; "
        f"baseline = python + imports + session"
    )
    print(render(res), flush=True)
    print("\n" + render_cpu(res), flush=True)
    print(
        f"agents: RSS median {s['agent_rss_mib_median']:.1f} MiB, max "
        f"{s['agent_rss_mib_max']:.1f} MiB ({s['agent_rss_ratio_to_baseline']:.2f} x baseline); "
        f"Pss median {s['agent_pss_mib_median']:.1f} MiB; whole swarm Pss "
        f"{s['swarm_pss_mib_total']:.0f} MiB; launcher exit {res['launcher_exit']}, "
        f"leftovers {res['leftovers']}"
    )
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
