"""One side of a latency pair (started by bench/latency.py; not for direct use).

    python bench/_latency_peer.py --role sub|pub --connect ENDPOINT --namespace NS
                                  --payload codec|raw --count N --warmup W --rate HZ

Both are zenoh clients of the router ENDPOINT, on key ``swarm.keys.pose(NS, 0)``.

* ``codec``: the publisher encodes a ``swarm.msgs.Pose`` with ``swarm.codec`` (as the agent
  does: ``codec.encode(codec.pose(...))``), the send time ``time.time_ns()`` in ``Pose.time``
  [s] and the sequence number in ``Pose.tick``; the subscriber decodes it with
  ``codec.decode(..., msgs.Pose, agent_id=keys.agent_id_of(ns, key))``, as the agent's pose
  callback does, then takes the receive time.
* ``raw``: 64 bytes, ``struct`` packed (sequence, send ns) plus padding; no codec.

The publisher uses the agent's pose publisher options (not express, BLOCK) and waits
(bounded) for ``matching_status.matching`` before its first put. The subscriber prints
``ready`` once declared, then, when it has every sample or its stdin closes, one JSON line.
The publisher prints one JSON line at the end.

``--role sleep`` (no zenoh session): the publisher's pacing loop alone, reporting how late
each wake-up is against its schedule: the machine's timing noise, a floor for the tails.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import threading
import time

import numpy as np
import zenoh

from swarm import codec, keys, msgs
from swarm.bus import zenoh_config

RAW = struct.Struct("<qq48x")  # seq, send time [ns], padding: 64 bytes


def run_sub(args: argparse.Namespace, session: zenoh.Session, key: str) -> dict[str, object]:
    total = args.warmup + args.count
    lat: list[int] = []
    seen = [0]
    errors: list[str] = []
    done = threading.Event()
    ns = args.namespace

    def on_codec(sample: zenoh.Sample) -> None:
        try:
            k = str(sample.key_expr)
            pose = codec.decode(
                sample.payload.to_bytes(), msgs.Pose, agent_id=keys.agent_id_of(ns, k)
            )
            t = time.time_ns()
            seen[0] += 1
            if pose.tick >= args.warmup:
                lat.append(t - round(pose.time * 1e9))
        except Exception as exc:  # callbacks swallow exceptions: keep it visible
            errors.append(repr(exc))
        if seen[0] >= total:
            done.set()

    def on_raw(sample: zenoh.Sample) -> None:
        try:
            seq, sent = RAW.unpack(sample.payload.to_bytes())
            t = time.time_ns()
            seen[0] += 1
            if seq >= args.warmup:
                lat.append(t - sent)
        except Exception as exc:
            errors.append(repr(exc))
        if seen[0] >= total:
            done.set()

    sub = session.declare_subscriber(key, on_codec if args.payload == "codec" else on_raw)

    def watch_stdin() -> None:  # the parent closes our stdin: stop waiting
        sys.stdin.read()
        done.set()

    threading.Thread(target=watch_stdin, daemon=True).start()
    print("ready", flush=True)
    done.wait(timeout=args.timeout)
    sub.undeclare()
    return {
        "role": "sub",
        "payload": args.payload,
        "received": seen[0],
        "expected": total,
        "latency_ns": lat,
        "errors": errors[:5],
    }


def run_pub(args: argparse.Namespace, session: zenoh.Session, key: str) -> dict[str, object]:
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    t0 = time.monotonic()
    deadline = t0 + args.match_timeout
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.001)
    matched_after = time.monotonic() - t0
    if not pub.matching_status.matching:
        return {"role": "pub", "error": f"no matching subscriber after {args.match_timeout} s"}
    period = 1.0 / args.rate
    total = args.warmup + args.count
    xy = np.array([1.0, 2.0])
    start = nxt = time.perf_counter()
    late = 0
    for seq in range(total):
        if args.payload == "codec":
            t = time.time_ns()
            pub.put(codec.encode(codec.pose(0, seq, t / 1e9, xy, 0.5)))
        else:
            t = time.time_ns()
            pub.put(RAW.pack(seq, t))
        nxt += period
        wait = nxt - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        elif wait < -period:  # fell behind by a whole period: do not burst
            late += 1
            nxt = time.perf_counter()
    wall = time.perf_counter() - start
    size = len(
        codec.encode(codec.pose(0, total, time.time_ns() / 1e9, xy, 0.5))
        if args.payload == "codec"
        else RAW.pack(0, 0)
    )
    pub.undeclare()
    return {
        "role": "pub",
        "payload": args.payload,
        "sent": total,
        "wall_s": wall,
        "rate_hz": total / wall,
        "late": late,
        "matched_after_s": matched_after,
        "payload_bytes": size,
    }


def run_sleep(args: argparse.Namespace) -> dict[str, object]:
    """The publisher's pacing loop with no zenoh: how late each wake-up is against its
    schedule. This is the machine's own timing noise, a floor under any latency tail."""
    period = 1.0 / args.rate
    total = args.warmup + args.count
    lat: list[int] = []
    start = nxt = time.perf_counter()
    for seq in range(total):
        woke = time.perf_counter()
        if seq >= args.warmup:
            lat.append(round((woke - nxt) * 1e9))  # nxt: when this wake-up was due
        nxt += period
        wait = nxt - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        elif wait < -period:
            nxt = time.perf_counter()
    wall = time.perf_counter() - start
    return {
        "role": "sleep",
        "received": len(lat),
        "expected": args.count,
        "latency_ns": lat,
        "errors": [],
        "rate_hz": total / wall,
        "wall_s": wall,
    }


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--role", choices=["pub", "sub", "sleep"], required=True)
    p.add_argument("--connect", default="")
    p.add_argument("--namespace", default="")
    p.add_argument("--payload", choices=["codec", "raw", "none"], default="none")
    p.add_argument("--count", type=int, default=2000)
    p.add_argument("--warmup", type=int, default=100)
    p.add_argument("--rate", type=float, default=500.0)
    p.add_argument("--timeout", type=float, default=60.0, help="sub: longest wait [s]")
    p.add_argument("--match-timeout", type=float, default=10.0, help="pub: [s]")
    args = p.parse_args()
    if args.role == "sleep":
        print(json.dumps(run_sleep(args)), flush=True)
        return 0
    key = keys.pose(args.namespace, 0)
    with zenoh.open(zenoh_config("client", connect=[args.connect])) as session:
        result = (run_sub if args.role == "sub" else run_pub)(args, session, key)
    print(json.dumps(result), flush=True)
    return 0 if "error" not in result else 3


if __name__ == "__main__":
    sys.exit(main())
