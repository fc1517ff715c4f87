"""One-way pose latency, agent -> neighbour, through a router, against a bare zenoh baseline.

    python bench/latency.py [--count 2000] [--rounds 2] [--json FILE]

This process hosts the router (a router-mode session on ``tcp/127.0.0.1:<free port>``, like
``zswarm run``'s launcher). Two client processes (``bench/_latency_peer.py``) make a pair:

* ``pose+codec``: a Pose encoded with ``swarm.codec`` on ``swarm.keys.pose(ns, 0)``, decoded
  with the agent's checks (``agent_id`` against the key), publisher not express + BLOCK
  as in ``agent/node.py``;
* ``raw 64 B`` (baseline): 64-byte payloads, same key shape, same publisher options, no codec.

Each pair sends ``warmup + count`` samples at ``rate`` Hz; the first ``warmup`` are not
counted. Latency = receive time after decoding - send time before encoding (``time.time_ns``,
one clock: same host). Rounds alternate the order of the pairs. The clients run with
``swarm.bus.CLIENT_RUNTIME`` (two zenoh worker threads), as agents do; the router has zenoh's
default.

A third row, ``sleep loop (no zenoh)``, is the publisher's pacing loop alone in a process:
how late each wake-up is against its schedule. That is the machine's own scheduling noise, a
floor under both tails (on a small VM it has multi-millisecond stalls even when idle).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as c

PEER = Path(__file__).resolve().parent / "_latency_peer.py"
KINDS = {"pose+codec": "codec", "raw 64 B": "raw", "sleep loop (no zenoh)": "sleep"}


def _spawn(
    role: str,
    endpoint: str,
    ns: str,
    payload: str,
    count: int,
    warmup: int,
    rate: float,
    timeout_s: float,
) -> tuple[subprocess.Popen[bytes], c.LineReader]:
    from swarm.bus import CLIENT_RUNTIME

    env = {**os.environ, "PYTHONUNBUFFERED": "1", "ZENOH_RUNTIME": CLIENT_RUNTIME}
    cmd = [
        sys.executable,
        str(PEER),
        "--role",
        role,
        "--connect",
        endpoint,
        "--namespace",
        ns,
        "--payload",
        payload,
        "--count",
        str(count),
        "--warmup",
        str(warmup),
        "--rate",
        str(rate),
        "--timeout",
        str(timeout_s),
    ]
    # stderr to a file, not a pipe: a chatty child cannot block on it
    with tempfile.NamedTemporaryFile(
        prefix=f"zswarm-bench-{role}-", suffix=".err", delete=False
    ) as err:
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=err,
            start_new_session=True,
            env=env,
            cwd=c.ROOT,
        )
    proc.err_path = err.name  # type: ignore[attr-defined]
    return proc, c.LineReader(proc.stdout)


def _stderr_tail(proc: subprocess.Popen[bytes] | None) -> str:
    if proc is None:
        return ""
    return Path(proc.err_path).read_text(errors="replace")[-1500:]  # type: ignore[attr-defined]


def _json_line(reader: c.LineReader, timeout_s: float) -> dict[str, Any] | None:
    line = reader.until(lambda s: s.startswith("{"), timeout_s)
    return json.loads(line) if line else None


def run_pair(endpoint: str, payload: str, count: int, warmup: int, rate: float) -> dict[str, Any]:
    """One publisher/subscriber pair; the subscriber's latencies [ns] and both reports."""
    ns = c.unique_ns("lat")
    send_s = (count + warmup) / rate
    sub, sub_out = _spawn("sub", endpoint, ns, payload, count, warmup, rate, send_s + 30)
    pub = None
    try:
        if sub_out.until(lambda s: s == "ready", 20.0) is None:
            return {"error": "subscriber not ready in 20 s", "stderr": _stderr_tail(sub)}
        pub, pub_out = _spawn("pub", endpoint, ns, payload, count, warmup, rate, 10.0)
        pub_res = _json_line(pub_out, send_s + 30)
        time.sleep(0.5)  # let the last samples land, then release the sub
        if sub.stdin is not None:
            sub.stdin.close()
        sub_res = _json_line(sub_out, 10.0)
        for proc in (pub, sub):
            proc.wait(timeout=10.0)
        if pub_res is None or sub_res is None:
            return {
                "error": "no JSON result",
                "pub": pub_res,
                "sub": sub_res,
                "stderr": _stderr_tail(pub) + _stderr_tail(sub),
            }
        return {"pub": pub_res, "sub": sub_res}
    finally:
        for proc in (sub, pub):
            if proc is not None:
                c.stop_process(proc, sig=15, grace_s=5.0)
                Path(proc.err_path).unlink(missing_ok=True)  # type: ignore[attr-defined]


def run_floor(count: int, warmup: int, rate: float) -> dict[str, Any]:
    """The pacing loop alone, in a process of its own: wake-up lateness [ns]."""
    proc, out = _spawn("sleep", "", "", "none", count, warmup, rate, 0.0)
    try:
        res = _json_line(out, (count + warmup) / rate + 20)
        if res is None:
            return {"error": "no JSON result", "stderr": _stderr_tail(proc)}
        proc.wait(timeout=10.0)
        return {
            "sub": res,
            "pub": {
                "rate_hz": res["rate_hz"],
                "late": 0,
                "matched_after_s": 0.0,
                "payload_bytes": 0,
            },
        }
    finally:
        c.stop_process(proc, sig=15, grace_s=5.0)
        Path(proc.err_path).unlink(missing_ok=True)  # type: ignore[attr-defined]


def codec_cost(n: int = 500, idle_s: float = 0.002) -> dict[str, dict[str, float]]:
    """CPU cost [µs] of the pose path's encode and decode (with the agent's checks) and of the
    raw pack+unpack: hot (back to back) and cold (each after ``idle_s`` of sleep, as at 500 Hz,
    where caches and the idle vCPU have gone cold). Runs in this process, before the router."""
    import struct

    import numpy as np

    from swarm import codec, keys, msgs

    ns, xy, raw = "benchcodec", np.array([1.0, 2.0]), struct.Struct("<qq48x")
    key = keys.pose(ns, 0)
    ops = {
        "encode (codec.pose + codec.encode)": lambda: codec.encode(
            codec.pose(0, 5, time.time_ns() / 1e9, xy, 0.5)
        ),
        "decode (agent_id_of + codec.decode)": lambda: codec.decode(
            payload, msgs.Pose, agent_id=keys.agent_id_of(ns, key)
        ),
        "raw struct pack + unpack": lambda: raw.unpack(raw.pack(1, time.time_ns())),
    }
    payload = codec.encode(codec.pose(0, 5, 1.0, xy, 0.5))
    out: dict[str, dict[str, float]] = {}
    for name, op in ops.items():
        hot, cold = [], []
        for _ in range(n):
            t0 = time.perf_counter_ns()
            op()
            hot.append((time.perf_counter_ns() - t0) / 1e3)
        for _ in range(n):
            time.sleep(idle_s)
            t0 = time.perf_counter_ns()
            op()
            cold.append((time.perf_counter_ns() - t0) / 1e3)
        hot.sort()
        cold.sort()
        out[name] = {
            "hot_p50": c.percentile(hot, 50),
            "cold_p50": c.percentile(cold, 50),
            "cold_p99": c.percentile(cold, 99),
        }
    return out


def stats_us(lat_ns: list[int]) -> dict[str, float]:
    xs = sorted(x / 1000 for x in lat_ns)
    return {
        "n": len(xs),
        "p50": c.percentile(xs, 50),
        "p90": c.percentile(xs, 90),
        "p99": c.percentile(xs, 99),
        "max": xs[-1] if xs else float("nan"),
        "min": xs[0] if xs else float("nan"),
    }


def measure(count: int, rounds: int, warmup: int, rate: float, log: bool = True) -> dict[str, Any]:
    import zenoh

    from swarm.bus import zenoh_config

    cost = codec_cost()
    endpoint = f"tcp/127.0.0.1:{c.free_port()}"
    pooled: dict[str, list[int]] = {k: [] for k in KINDS}
    per_round: dict[str, list[dict[str, Any]]] = {k: [] for k in KINDS}
    with zenoh.open(zenoh_config("router", listen=[endpoint])):
        for rnd in range(rounds):
            order = list(KINDS) if rnd % 2 == 0 else list(reversed(KINDS))
            for kind in order:
                meter = c.Interference().start()
                r = (
                    run_floor(count, warmup, rate)
                    if KINDS[kind] == "sleep"
                    else run_pair(endpoint, KINDS[kind], count, warmup, rate)
                )
                others = meter.stop()["other_share_of_capacity"]
                if "error" in r:
                    per_round[kind].append({"error": r["error"]})
                    if log:
                        print(f"latency: {kind} round {rnd + 1}: ERROR {r}", file=sys.stderr)
                    continue
                lat = r["sub"]["latency_ns"]
                pooled[kind] += lat
                s = stats_us(lat)
                info = {
                    **s,
                    "received": r["sub"]["received"],
                    "expected": r["sub"]["expected"],
                    "rate_hz": r["pub"]["rate_hz"],
                    "late": r["pub"]["late"],
                    "matched_after_s": r["pub"]["matched_after_s"],
                    "payload_bytes": r["pub"]["payload_bytes"],
                    "errors": r["sub"]["errors"],
                    "others_cpu_share": others,
                }
                per_round[kind].append(info)
                if log:
                    print(
                        f"latency: {kind} round {rnd + 1}/{rounds}: p50 {s['p50']:.0f} µs, "
                        f"p99 {s['p99']:.0f} µs, max {s['max']:.0f} µs, "
                        f"{info['received']}/{info['expected']} received, "
                        f"{info['rate_hz']:.0f} Hz, {info['payload_bytes']} B, "
                        f"others' CPU {100 * others:.0f} %",
                        file=sys.stderr,
                        flush=True,
                    )
    summary = {k: stats_us(v) for k, v in pooled.items()}
    base = summary["raw 64 B"]
    for s in summary.values():
        for q in ("p50", "p99", "max"):
            s[f"{q}_ratio"] = c.ratio(s[q], base[q])
    return {
        "endpoint": endpoint,
        "count": count,
        "warmup": warmup,
        "rate_hz": rate,
        "rounds": rounds,
        "per_round": per_round,
        "summary": summary,
        "codec_cost_us": cost,
    }


def render(res: dict[str, Any]) -> str:
    rows = []
    for kind, s in res["summary"].items():
        rounds = res["per_round"][kind]
        size = next((r["payload_bytes"] or "-" for r in rounds if "payload_bytes" in r), "?")
        lost = sum(r.get("expected", 0) - r.get("received", 0) for r in rounds)
        p99s = " ".join(f"{r['p99']:.0f}" for r in rounds if "p99" in r)
        worst = max((r.get("others_cpu_share", 0.0) for r in rounds), default=0.0)
        rows.append(
            [
                kind,
                size,
                s["n"],
                lost,
                s["p50"],
                s["p90"],
                s["p99"],
                s["max"],
                f"{s['p50_ratio']:.2f}",
                f"{s['p99_ratio']:.2f}",
                f"{s['max_ratio']:.2f}",
                p99s,
                f"{100 * worst:.0f} %",
            ]
        )
    lat = c.table(
        [
            "pair",
            "bytes",
            "samples",
            "lost",
            "p50 µs",
            "p90 µs",
            "p99 µs",
            "max µs",
            "p50 ÷ raw",
            "p99 ÷ raw",
            "max ÷ raw",
            "p99 per round µs",
            "others' CPU (worst round)",
        ],
        rows,
    )
    cost = c.table(
        ["operation (in-process)", "hot p50 µs", "after 2 ms idle: p50 µs", "p99 µs"],
        [[k, v["hot_p50"], v["cold_p50"], v["cold_p99"]] for k, v in res["codec_cost_us"].items()],
    )
    return lat + "\n\n" + cost


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--count", type=int, default=1000, help="counted samples per pair and round")
    p.add_argument("--warmup", type=int, default=100)
    p.add_argument("--rate", type=float, default=500.0, help="[Hz]")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--no-load-wait", action="store_true")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    gate = (
        {"load_at_start": c.load_now(), "waited_s": 0.0}
        if args.no_load_wait
        else c.wait_for_quiet()
    )
    res = measure(args.count, args.rounds, args.warmup, args.rate)
    res["load"] = gate
    print(
        f"\none-way latency, client -> router (this process) -> client, {args.rate:g} Hz, "
        f"{args.rounds} x {args.count} samples per pair; load average at start "
        f"{gate['load_at_start']}"
    )
    print(render(res), flush=True)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
