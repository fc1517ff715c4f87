"""The bridge to ROS 2 (``zswarm bridge ros2``): command -> pose round trip, and the bridge's
CPU per tick against the simulated world's, each against a baseline measured in the same run.

    python bench/bridge.py [--rounds 3] [--samples 100] [--cpu-runs 2] [--json FILE]

1. **Round trip**, command -> pose, two variants alternating A, B, A, B ... for ``--rounds``
   rounds of ``--samples`` counted sign changes each (after ``--warmup`` uncounted ones):

   * ``A bare rclpy pair`` (baseline): ``zswarm robots ros2 SCENARIO`` (odometry at 50 Hz)
     and, in this process, a plain rclpy node that publishes ``geometry_msgs/msg/Twist`` on
     ``/robot0/cmd_vel`` (``world.ros2.COMMAND_QOS``) and subscribes ``/robot0/odom``
     (``nav_msgs/msg/Odometry``, ``POSE_QOS``, raw CDR, ``world.cdr.pose_of_odometry``);
   * ``B through the bridge``: ``zswarm router``, ``zswarm bridge ros2 SCENARIO --mode
     realtime --no-observer``, the same robots, and in this process a zenoh client that holds
     ``alive/agent/{i}`` for every agent (the bridge's start barrier waits for them),
     publishes ``msgs.Cmd`` on ``keys.cmd(ns, i)`` and subscribes ``keys.odom(ns, i)``.

   Both clients publish the current command every 10 ms (the bridge's watchdog zeroes a
   command older than 5 dt), robot 0's linear x / vx alternating +0.2 / -0.2 m/s every
   150 ms (the other robots: zero). Round trip = from the first publish with the new sign
   to the first pose of robot 0 whose x moved in the new direction against the previous
   pose received (time read on entry of the receiving callback, one monotonic clock). A sign
   change with no such pose before the next one is counted as missed.

   The scenario (written to a temp dir): 2 single integrators 5 m apart (sensing sees
   nobody), dt 0.01 s, 600 s, max_speed 1.0. Both variants run every robot of the scenario
   (``--ids 0,1``), because the bridge's start barrier also waits for a pose of every robot.

   Sampling periods inside each path: A, the robot's odometry period (20 ms at 50 Hz); B,
   the same plus the bridge's tick (dt = 10 ms) twice: a command is applied to the robot at
   the bridge's next tick, and a robot's pose reaches the agent with the bridge's next
   odometry. A robot integrates exactly between commands, so its next odometry shows the new
   direction only if the new command was in force for more than half of that 20 ms period
   (else one period later): A alone is 10-30 ms before any transport.

2. **CPU per tick at N = 9**, ``scenarios/fig1.toml`` in realtime (dt 0.01 s, 801 ticks),
   runs alternating sim, bridge, sim, bridge ... (``--cpu-runs`` of each):

   * ``sim`` (baseline): ``zswarm run scenarios/fig1.toml --mode realtime --out DIR
     --namespace NS``;
   * ``bridge``: ``zswarm robots ros2 scenarios/fig1.toml`` first, then ``zswarm run
     scenarios/fig1.toml --mode realtime --world ros2 --out DIR --namespace NS``.

   The world process (command line ``-m world`` resp. ``-m world.bridge`` with NS) is read
   from ``/proc/PID/stat`` (utime + stime, all threads) from the launcher's ``processes
   alive`` line until ``DIR/logs/world.log`` has its ``ticks in`` line, and divided by the
   ticks of that line; so is the robots process. Also the world's achieved tick rate (that
   line), its "behind the clock" slips, and the verdict (``report.json`` ``passed``).

Every ROS 2 process gets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and ``ROS_DOMAIN_ID``
``--domain`` (default 97); zenoh on loopback only. Every wait is for a signal (a log line, a
first message, a matched subscriber), bounded. Each run reports the CPU other processes used
meanwhile (machine busy time minus ours, as a share of the machine). Numbers only: nothing
here asserts a speed.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import json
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
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as c

sys.path.insert(0, str(c.ROOT))

CMD_PERIOD_S = 0.010  # a command is published this often
FLIP_PERIOD_S = 0.150  # robot 0's command changes sign this often
SPEED = 0.2  # [m/s]
ROBOT_RATE_HZ = 50.0  # zswarm robots ros2's default odometry rate
MOVED_EPS = 1e-9  # [m] x "moved" when it changed by more than this
SCENARIO_TOML = """\
# bench/bridge.py: two single integrators far apart (sensing sees nobody)
name = "benchbridge"
kinematics = "single_integrator"
seed = 1

[graph]
edges = [[0, 1]]

[agents]
positions = [[0.0, 0.0], [5.0, 0.0]]

[potential]
kind = "log_barrier"
d = 1.0
k = 0.05

[run]
mode = "realtime"
dt = 0.01
duration = 600.0
max_speed = 1.0

[checks]
min_distance = 0.05
converged_speed = 0.001
"""
WORLD_LINE = re.compile(r"world: (\d+) ticks in ([0-9.]+) s \(([0-9.]+) ticks/s\)")
WATCHDOG_LINE = re.compile(r"the watchdog stopped a robot (\d+) times, (\d+) of them")
VARIANT_A, VARIANT_B = "A bare rclpy pair", "B through the bridge"

_live: list[tuple[subprocess.Popen[bytes], str | None]] = []  # every process we started


# ---- processes ------------------------------------------------------------------------------
def child_env(domain: int) -> dict[str, str]:
    """This environment with DDS on loopback in our domain, and without ZENOH_RUNTIME (each
    zswarm process picks its own: a router must not get the client's runtime)."""
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    env.update(
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED="1"
    )
    return env


def start(
    args: list[str],
    log: Path,
    env: dict[str, str],
    token: str | None = None,
    stdout_pipe: bool = False,
) -> subprocess.Popen[bytes]:
    """``args`` in a session of its own; stderr (and stdout unless piped) to ``log``."""
    with log.open("ab") as f:
        proc = subprocess.Popen(
            args,
            stdout=subprocess.PIPE if stdout_pipe else f,
            stderr=f,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env=env,
            cwd=c.ROOT,
        )
    _live.append((proc, token))
    return proc


def stop(
    proc: subprocess.Popen[bytes] | None, token: str | None = None, grace_s: float = 15.0
) -> int | None:
    """SIGINT to its group, then SIGKILL (``_common.stop_process``); forgotten afterwards."""
    if proc is None:
        return None
    code = c.stop_process(proc, token=token, sig=signal.SIGINT, grace_s=grace_s)
    for entry in list(_live):
        if entry[0] is proc:
            _live.remove(entry)
    return code


def stop_everything() -> None:
    """Every process still ours, newest first (also at exit and on SIGTERM)."""
    for proc, token in reversed(list(_live)):
        stop(proc, token, grace_s=5.0)


def wait_for_text(
    path: Path, text: str, timeout_s: float, proc: subprocess.Popen[bytes] | None = None
) -> bool:
    """Until ``path`` contains ``text`` (polled every 20 ms), ``proc`` exits, or timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError):
            if text in path.read_text(errors="replace"):
                return True
        if proc is not None and proc.poll() is not None:
            return False
        time.sleep(0.02)
    return False


def tail(path: Path, n: int = 1500) -> str:
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return ""


def proc_cpu_s(pid: int) -> float:
    """utime + stime [s] of process ``pid`` (all its threads), from /proc/PID/stat."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    fields = stat[stat.rfind(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def find_world(module: str, ns: str, timeout_s: float = 10.0) -> int | None:
    """The pid of ``python -m MODULE ... NS ...`` (the world of our run)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for pid in c.pids_with_arg(ns):
            args = c.cmdline(pid)
            if args[1:3] == ["-m", module]:
                return pid
        time.sleep(0.02)
    return None


# ---- part 1: the round trip -----------------------------------------------------------------
class Flipper:
    """Alternates robot 0's command and times each sign change until robot 0's pose moves
    in the new direction (``on_x`` is called from the receiving callback)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.sign = 1.0
        self._flip_ns = 0
        self._pending = False
        self._prev_x: float | None = None
        self.first_pose = threading.Event()
        self.poses = 0
        self.rtt_ms: list[float] = []  # one per answered sign change, in order
        self.answered: list[bool] = []  # per sign change
        self.watchdog: tuple[int, int] | None = None  # the bridge's watchdog stops (B)

    def on_x(self, x: float, t_ns: int) -> None:
        with self._lock:
            self.poses += 1
            prev, self._prev_x = self._prev_x, x
            if self._pending and prev is not None and (x - prev) * self.sign > MOVED_EPS:
                self._pending = False
                self.rtt_ms.append((t_ns - self._flip_ns) / 1e6)
                self.answered[-1] = True
        self.first_pose.set()

    def drive(self, publish: Callable[[float], None], flips: int) -> None:
        """Publish every CMD_PERIOD_S; change the sign every FLIP_PERIOD_S, ``flips`` times,
        then wait one more flip period for the last answer."""
        per_flip = round(FLIP_PERIOD_S / CMD_PERIOD_S)
        t0 = time.monotonic()
        k = 0
        while True:
            if k % per_flip == 0:
                if len(self.answered) == flips:
                    break
                with self._lock:
                    self._pending = True
                    self.sign = -self.sign if self.answered else 1.0
                    self.answered.append(False)
                    self._flip_ns = time.monotonic_ns()  # just before the first publish
            publish(SPEED * self.sign)
            k += 1
            due = t0 + k * CMD_PERIOD_S
            now = time.monotonic()
            if now - due > CMD_PERIOD_S:  # a stall: go on from now, no burst
                t0 += now - due
                due = now
            time.sleep(max(0.0, due - time.monotonic()))

    def counted(self, warmup: int) -> tuple[list[float], int]:
        """Round trips [ms] after the first ``warmup`` sign changes, and how many of the
        counted ones got no answer."""
        with self._lock:
            done = self.answered[warmup:]
            skip = sum(self.answered[:warmup])
            return self.rtt_ms[skip:], done.count(False)


def robots_cmd(scenario: Path, ids: str | None = None) -> list[str]:
    return [
        *c.zswarm_cmd(),
        "robots",
        "ros2",
        str(scenario),
        *(["--ids", ids] if ids else []),
        "--rate",
        str(ROBOT_RATE_HZ),
    ]


def run_bare(
    scenario: Path, n: int, env: dict[str, str], logs: Path, flips: int, timeout_s: float
) -> dict[str, Any]:
    """Variant A: the robots, and a plain rclpy node in this process."""
    from geometry_msgs.msg import Twist  # type: ignore[import-untyped]
    from nav_msgs.msg import Odometry  # type: ignore[import-untyped]

    from world import cdr
    from world.ros2 import COMMAND_QOS, NO_EVENTS_PUB, NO_EVENTS_SUB, POSE_QOS, RosContext

    log = logs / f"A-robots-{time.monotonic_ns()}.log"
    robots = start(robots_cmd(scenario, ",".join(map(str, range(n)))), log, env)
    flip = Flipper()
    ros = None
    try:
        ros = RosContext()
        node = ros.node("zswarm_bench_client")
        pub = node.create_publisher(
            Twist, "/robot0/cmd_vel", COMMAND_QOS, event_callbacks=NO_EVENTS_PUB
        )
        zero = cdr.twist(0.0, 0.0, 0.0)

        def on_odom(raw: bytes) -> None:
            t = time.monotonic_ns()
            flip.on_x(cdr.pose_of_odometry(raw)[0], t)

        node.create_subscription(
            Odometry, "/robot0/odom", on_odom, POSE_QOS, event_callbacks=NO_EVENTS_SUB, raw=True
        )
        ros.spin_in_background()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not (
            flip.first_pose.is_set() and pub.get_subscription_count() >= 1
        ):
            if robots.poll() is not None:
                break
            flip.first_pose.wait(0.05)
        if not (flip.first_pose.is_set() and pub.get_subscription_count() >= 1):
            return {
                "error": f"no odometry on /robot0/odom or no subscriber of "
                f"/robot0/cmd_vel within {timeout_s:.0f} s",
                "log": tail(log),
            }
        strangers = node.count_publishers("/robot0/cmd_vel") - 1
        if strangers:
            return {
                "error": f"{strangers} other publisher(s) of /robot0/cmd_vel in ROS "
                f"domain {env['ROS_DOMAIN_ID']}: pick another --domain"
            }
        flip.drive(lambda vx: pub.publish(cdr.twist(vx, 0.0, 0.0)), flips)
        pub.publish(zero)
        return {"flip": flip}
    finally:
        if ros is not None:
            ros.close()
        stop(robots)


def run_bridged(
    scenario: Path, n: int, env: dict[str, str], logs: Path, flips: int, timeout_s: float
) -> dict[str, Any]:
    """Variant B: router, bridge, the robots, and a zenoh client in this process."""
    import zenoh

    from swarm import codec, keys, msgs
    from swarm.bus import (
        direct,
        stream_congestion,
        undeclare_all,
        use_client_runtime,
        zenoh_config,
    )

    ns = c.unique_ns("br")
    endpoint = f"tcp/127.0.0.1:{c.free_port()}"
    stamp = time.monotonic_ns()
    rlog, blog, olog = (logs / f"B-{x}-{stamp}.log" for x in ("router", "bridge", "robots"))
    router = start([*c.zswarm_cmd(), "router", "--listen", endpoint], rlog, env)
    robots = bridge = session = None
    flip = Flipper()
    try:
        if not wait_for_text(rlog, "listening on", 20.0, router):
            return {"error": "router not listening in 20 s", "log": tail(rlog)}
        robots = start(robots_cmd(scenario, ",".join(map(str, range(n)))), olog, env)
        bridge = start(
            [
                *c.zswarm_cmd(),
                "bridge",
                "ros2",
                str(scenario),
                "--mode",
                "realtime",
                "--connect",
                endpoint,
                "--namespace",
                ns,
                "--no-observer",
                "--start-timeout",
                "60",
            ],
            blog,
            env,
            token=ns,
        )
        use_client_runtime()
        session = zenoh.open(zenoh_config("client", connect=[endpoint]))
        tokens = [session.liveliness().declare_token(keys.alive(ns, "agent", i)) for i in range(n)]
        cc = stream_congestion("realtime")
        pubs = [
            session.declare_publisher(keys.cmd(ns, i), congestion_control=cc, express=True)
            for i in range(n)
        ]

        def on_odom0(sample: zenoh.Sample) -> None:
            t = time.monotonic_ns()
            m = codec.decode(sample.payload.to_bytes(), msgs.Odom, agent_id=0)
            flip.on_x(m.x, t)

        subs = [session.declare_subscriber(keys.odom(ns, 0), direct(on_odom0))]
        subs += [
            session.declare_subscriber(keys.odom(ns, i), direct(lambda _s: None))
            for i in range(1, n)
        ]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not flip.first_pose.is_set():
            if bridge.poll() is not None or robots.poll() is not None:
                break
            flip.first_pose.wait(0.05)
        if not flip.first_pose.is_set():
            return {
                "error": f"no odometry from the bridge within {timeout_s:.0f} s",
                "log": tail(blog),
            }
        tick = [0]

        def publish(vx: float) -> None:
            tick[0] += 1
            now = time.monotonic()
            for i, p in enumerate(pubs):
                p.put(
                    codec.encode(msgs.Cmd(msgs.SCHEMA, i, tick[0], now, vx if i == 0 else 0.0, 0.0))
                )

        flip.drive(publish, flips)
        undeclare_all(*subs, *pubs, *tokens)
        return {"flip": flip}
    finally:
        if session is not None:
            session.close()  # type: ignore[no-untyped-call]
        stop(bridge, ns)
        stop(robots)
        stop(router)
        if bridge is not None:
            m = WATCHDOG_LINE.search(tail(blog, 10**6))
            flip.watchdog = (int(m.group(1)), int(m.group(2))) if m else None


def stats_ms(xs: list[float]) -> dict[str, float]:
    s = sorted(xs)
    return {
        "n": len(s),
        "p50": c.percentile(s, 50),
        "p90": c.percentile(s, 90),
        "p99": c.percentile(s, 99),
        "max": s[-1] if s else float("nan"),
        "min": s[0] if s else float("nan"),
    }


def measure_rtt(
    rounds: int,
    samples: int,
    warmup: int,
    env: dict[str, str],
    logs: Path,
    timeout_s: float,
    log: bool = True,
) -> dict[str, Any]:
    from swarm.scenario import load_scenario

    scenario = logs / "benchbridge.toml"
    scenario.write_text(SCENARIO_TOML)
    n = load_scenario(scenario).n
    runners = {VARIANT_A: run_bare, VARIANT_B: run_bridged}
    pooled: dict[str, list[float]] = {v: [] for v in runners}
    per_round: dict[str, list[dict[str, Any]]] = {v: [] for v in runners}
    for rnd in range(rounds):
        for v, run in runners.items():
            meter = c.Interference().start()
            t0 = time.monotonic()
            r = run(scenario, n, env, logs, warmup + samples, timeout_s)
            others = meter.stop()["other_share_of_capacity"]
            if "error" in r:
                per_round[v].append({"error": r["error"]})
                print(
                    f"bridge: {v} round {rnd + 1}: ERROR {r['error']}\n{r.get('log', '')}",
                    file=sys.stderr,
                    flush=True,
                )
                continue
            flip = r["flip"]
            rtt, missed = flip.counted(warmup)
            pooled[v] += rtt
            info = {
                **stats_ms(rtt),
                "missed": missed,
                "poses": flip.poses,
                "others_cpu_share": others,
                "wall_s": round(time.monotonic() - t0, 1),
                "watchdog": flip.watchdog,
            }
            per_round[v].append(info)
            if log:
                print(
                    f"bridge: {v} round {rnd + 1}/{rounds}: p50 {info['p50']:.1f} ms, p99 "
                    f"{info['p99']:.1f} ms, {info['n']} answered, {missed} missed, "
                    f"{info['wall_s']} s, others' CPU {100 * others:.0f} %"
                    + (
                        f", bridge watchdog stops {info['watchdog'][0]}" if info["watchdog"] else ""
                    ),
                    file=sys.stderr,
                    flush=True,
                )
    summary = {v: stats_ms(xs) for v, xs in pooled.items()}
    base = summary[VARIANT_A]
    for s in summary.values():
        s["p50_ratio"] = c.ratio(s["p50"], base["p50"])
        s["p99_ratio"] = c.ratio(s["p99"], base["p99"])
    return {
        "rounds": rounds,
        "samples": samples,
        "warmup": warmup,
        "robots": n,
        "scenario": SCENARIO_TOML,
        "per_round": per_round,
        "summary": summary,
    }


def render_rtt(res: dict[str, Any]) -> str:
    rows = []
    for v, s in res["summary"].items():
        rs = [r for r in res["per_round"][v] if "p50" in r]
        errors = len(res["per_round"][v]) - len(rs)
        medians = " ".join(f"{r['p50']:.1f}" for r in rs)
        p99s = " ".join(f"{r['p99']:.1f}" for r in rs)
        worst = max((r["others_cpu_share"] for r in rs), default=float("nan"))
        wd = [r["watchdog"][0] for r in rs if r.get("watchdog")]
        missed = f"{sum(r['missed'] for r in rs)}" + (
            f" (+{errors} rounds failed)" if errors else ""
        )
        rows.append(
            [
                v,
                s["n"],
                missed,
                s["p50"],
                s["p90"],
                s["p99"],
                s["max"],
                f"{s['p50_ratio']:.2f}",
                f"{s['p99_ratio']:.2f}",
                medians,
                p99s,
                " ".join(map(str, wd)) if wd else "-",
                f"{100 * worst:.0f} %",
            ]
        )
    return c.table(
        [
            "variant",
            "samples",
            "missed",
            "p50 ms",
            "p90 ms",
            "p99 ms",
            "max ms",
            "p50 ÷ A",
            "p99 ÷ A",
            "p50 per round ms",
            "p99 per round ms",
            "bridge watchdog stops per round",
            "others' CPU (worst round)",
        ],
        rows,
    )


# ---- part 2: CPU per tick -------------------------------------------------------------------
def run_cpu(variant: str, env: dict[str, str], logs: Path, timeout_s: float) -> dict[str, Any]:
    """One realtime fig1 run with the simulated world or with the bridge (and the robots)."""
    ns = c.unique_ns("cpu")
    out = Path(tempfile.mkdtemp(prefix=f"run-{variant}-", dir=logs))
    world_log = out / "logs" / "world.log"
    launcher_log = out / "launcher.err"
    robots = run = None
    res: dict[str, Any] = {"variant": variant, "namespace": ns}
    meter = c.Interference().start()
    try:
        if variant == "bridge":
            robots = start(robots_cmd(c.SCENARIO), out / "robots.log", env)
        cmd = [
            *c.zswarm_cmd(),
            "run",
            str(c.SCENARIO),
            "--mode",
            "realtime",
            *(["--world", "ros2"] if variant == "bridge" else []),
            "--out",
            str(out),
            "--namespace",
            ns,
            "--timeout",
            str(timeout_s),
        ]
        run = start(cmd, launcher_log, env, token=ns, stdout_pipe=True)
        lines = c.LineReader(run.stdout)
        if lines.until(lambda s: "processes alive" in s, timeout_s) is None:
            res["error"] = "no 'processes alive' line"
            return res
        world = find_world("world.bridge" if variant == "bridge" else "world", ns)
        if world is None:
            res["error"] = "world process not found"
            return res
        w0, t0 = proc_cpu_s(world), time.monotonic()
        r0 = proc_cpu_s(robots.pid) if robots is not None else 0.0
        if not wait_for_text(world_log, "ticks in", timeout_s, run):
            res["error"] = "no 'ticks in' line in world.log"
            return res
        w1, t1 = proc_cpu_s(world), time.monotonic()
        r1 = proc_cpu_s(robots.pid) if robots is not None else float("nan")
        m = WORLD_LINE.search(world_log.read_text(errors="replace"))
        if m is None:
            res["error"] = "world.log: no 'N ticks in S s' line"
            return res
        ticks = int(m.group(1))
        res.update(
            ticks=ticks,
            world_s=float(m.group(2)),
            ticks_per_s=float(m.group(3)),
            window_s=round(t1 - t0, 2),
            world_cpu_ms_per_tick=(w1 - w0) * 1e3 / ticks,
            world_core_share=(w1 - w0) / (t1 - t0),
            robots_cpu_ms_per_tick=(
                (r1 - r0) * 1e3 / ticks if robots is not None else float("nan")
            ),
            slips=world_log.read_text(errors="replace").count("behind the clock"),
        )
        try:
            run.wait(timeout=60.0)  # the observer's verdict, then exit
        except subprocess.TimeoutExpired:
            res["error"] = "the run did not end within 60 s of its last tick"
        report = out / "report.json"
        res["passed"] = json.loads(report.read_text()).get("passed") if report.exists() else None
        res["exit"] = run.returncode
        return res
    finally:
        stop(run, ns)
        stop(robots)
        res["others_cpu_share"] = meter.stop()["other_share_of_capacity"]
        if "error" in res:
            res["log"] = tail(launcher_log) + tail(world_log) + tail(out / "robots.log")


def measure_cpu(
    runs: int, env: dict[str, str], logs: Path, timeout_s: float, log: bool = True
) -> dict[str, Any]:
    order = [v for _ in range(runs) for v in ("sim", "bridge")]
    results = []
    for k, v in enumerate(order):
        r = run_cpu(v, env, logs, timeout_s)
        r["order"] = k + 1
        results.append(r)
        if log:
            if "error" in r:
                print(
                    f"bridge: cpu {v} run {k + 1}: ERROR {r['error']}\n{r.get('log', '')}",
                    file=sys.stderr,
                    flush=True,
                )
            else:
                robots = (
                    f", robots {r['robots_cpu_ms_per_tick']:.2f} ms/tick" if v == "bridge" else ""
                )
                print(
                    f"bridge: cpu {v} run {k + 1}/{len(order)}: world "
                    f"{r['world_cpu_ms_per_tick']:.2f} ms/tick{robots}, "
                    f"{r['ticks_per_s']:.0f} "
                    f"ticks/s, passed {r.get('passed')}, others' CPU "
                    f"{100 * r['others_cpu_share']:.0f} %",
                    file=sys.stderr,
                    flush=True,
                )
    summary: dict[str, dict[str, Any]] = {}
    for v in ("sim", "bridge"):
        ok = [r for r in results if r["variant"] == v and "error" not in r]
        summary[v] = {
            "runs": len(ok),
            "world_cpu_ms_per_tick": c.median(r["world_cpu_ms_per_tick"] for r in ok),
            "robots_cpu_ms_per_tick": c.median(r["robots_cpu_ms_per_tick"] for r in ok),
            "world_core_share": c.median(r["world_core_share"] for r in ok),
            "ticks_per_s": c.median(r["ticks_per_s"] for r in ok),
            "passed": [r.get("passed") for r in ok],
        }
    summary["bridge"]["world_ratio"] = c.ratio(
        summary["bridge"]["world_cpu_ms_per_tick"], summary["sim"]["world_cpu_ms_per_tick"]
    )
    summary["sim"]["world_ratio"] = 1.0
    return {"runs": results, "summary": summary}


def render_cpu(res: dict[str, Any]) -> str:
    def yn(p: Any) -> str:
        return "y" if p else "n" if p is not None else "?"

    rows = []
    for r in res["runs"]:
        if "error" in r:
            rows.append([r["order"], r["variant"], f"ERROR {r['error']}", *[""] * 8])
            continue
        rows.append(
            [
                r["order"],
                r["variant"],
                r["world_cpu_ms_per_tick"],
                f"{100 * r['world_core_share']:.0f} %",
                r["robots_cpu_ms_per_tick"] if r["variant"] == "bridge" else "-",
                r["ticks"],
                r["ticks_per_s"],
                r["slips"],
                r["window_s"],
                yn(r.get("passed")),
                f"{100 * r['others_cpu_share']:.0f} %",
            ]
        )
    runs = c.table(
        [
            "run",
            "world",
            "world CPU ms/tick",
            "world CPU (of a core)",
            "robots CPU ms/tick",
            "ticks",
            "ticks/s (world.log)",
            "slips",
            "window s",
            "passed",
            "others' CPU",
        ],
        rows,
    )
    srows = []
    for v, s in res["summary"].items():
        srows.append(
            [
                f"{v} world" + (" (baseline)" if v == "sim" else " (bridge)"),
                s["runs"],
                s["world_cpu_ms_per_tick"],
                f"{s['world_ratio']:.2f}",
                s["robots_cpu_ms_per_tick"] if v == "bridge" else "-",
                s["ticks_per_s"],
                "/".join(yn(p) for p in s["passed"]),
            ]
        )
    summ = c.table(
        [
            "variant (medians)",
            "runs",
            "world CPU ms/tick",
            "÷ sim world",
            "robots CPU ms/tick",
            "ticks/s",
            "passed",
        ],
        srows,
    )
    return runs + "\n\n" + summ


# ---- main -----------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--rounds", type=int, default=3, help="round-trip rounds (A then B each)")
    p.add_argument(
        "--samples", type=int, default=100, help="counted sign changes per variant and round"
    )
    p.add_argument(
        "--warmup", type=int, default=3, help="uncounted sign changes at the start of each round"
    )
    p.add_argument("--cpu-runs", type=int, default=2, help="CPU runs of each world (0: none)")
    p.add_argument("--domain", type=int, default=97, help="ROS_DOMAIN_ID of every ROS 2 process")
    p.add_argument("--timeout", type=float, default=90.0, help="per wait [s]")
    p.add_argument(
        "--load-wait",
        type=float,
        default=60.0,
        help="wait at most this long [s] for a load average <= 1.0 first",
    )
    p.add_argument("--no-load-wait", action="store_true")
    p.add_argument("--keep", action="store_true", help="keep the logs and run folders")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    args = p.parse_args(argv)

    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(args.domain))
    env = child_env(args.domain)
    atexit.register(stop_everything)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    logs = Path(tempfile.mkdtemp(prefix="zswarm-bench-bridge-"))
    command = shlex.join(
        [
            os.path.relpath(sys.executable, c.ROOT),
            os.path.relpath(Path(__file__).resolve(), c.ROOT),
            *(sys.argv[1:] if argv is None else argv),
        ]
    )
    mach = c.machine()
    try:
        from importlib import metadata

        from rclpy.utilities import get_rmw_implementation_identifier

        mach["ros-rclpy"] = metadata.version("ros-rclpy")
        mach["rmw"] = get_rmw_implementation_identifier()
    except Exception as exc:  # reported, not fatal here
        mach["ros-rclpy"] = f"not importable ({exc})"
    gate = (
        {"load_at_start": c.load_now(), "waited_s": 0.0}
        if args.no_load_wait
        else c.wait_for_quiet(max_wait_s=args.load_wait)
    )
    t_start = time.monotonic()
    res: dict[str, Any] = {
        "command": command,
        "machine": mach,
        "load": gate,
        "ros_domain_id": args.domain,
    }
    failed = False
    try:
        res["rtt"] = measure_rtt(args.rounds, args.samples, args.warmup, env, logs, args.timeout)
        if args.cpu_runs > 0:
            res["cpu"] = measure_cpu(args.cpu_runs, env, logs, args.timeout)
    finally:
        stop_everything()
        res["total_s"] = round(time.monotonic() - t_start, 1)
        failed = any(
            "error" in r for rs in res.get("rtt", {}).get("per_round", {}).values() for r in rs
        ) or any("error" in r for r in res.get("cpu", {}).get("runs", []))
        if args.keep or failed:
            print(f"bridge: logs kept in {logs}", file=sys.stderr)
        else:
            shutil.rmtree(logs, ignore_errors=True)

    print(f"\ncommand: cd {c.ROOT} && {command}")
    print("machine: " + ", ".join(f"{k} {v}" for k, v in mach.items()))
    print(
        f"load average gate: 1-min load {gate['load_at_start']} when measurement started, "
        f"after {gate['waited_s']:.0f} s of waiting (threshold 1.0, at most "
        f"{0 if args.no_load_wait else args.load_wait:.0f} s); ROS_DOMAIN_ID "
        f"{args.domain}, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST; total "
        f"{res['total_s']:.0f} s"
    )
    rtt = res["rtt"]
    print(
        f"\n1. command -> pose round trip, robot 0; {rtt['rounds']} rounds x "
        f"{rtt['samples']} sign changes per variant (A, B alternating; {rtt['warmup']} "
        f"warm-up changes per round not counted); commands every "
        f"{CMD_PERIOD_S * 1e3:.0f} ms, sign change every {FLIP_PERIOD_S * 1e3:.0f} ms"
    )
    print(
        f"   sampling periods inside: A the robot's odometry ({1e3 / ROBOT_RATE_HZ:.0f} ms, "
        f"{ROBOT_RATE_HZ:g} Hz); B the same plus the bridge's tick (dt 10 ms, 100 Hz) twice "
        f"(command applied at its next tick, pose forwarded at its next tick)"
    )
    print(render_rtt(rtt))
    if "cpu" in res:
        print(
            f"\n2. CPU per tick, scenarios/fig1.toml (N = 9) realtime dt 0.01 s, "
            f"{args.cpu_runs} runs of each world, alternating sim, bridge; window: "
            f"'processes alive' -> world.log 'ticks in'"
        )
        print(render_cpu(res["cpu"]), flush=True)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1, default=str))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
