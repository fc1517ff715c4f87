"""A rogue zenoh client, for the flood test and the spoof measurements in FAULTS.md.

    python tests/rogue.py --connect E --namespace NS --agents N --rounds R --pace-ms P
        once the run ticks (it may start before the run: it waits for the router, its readers
        and the first truth), floods every key of the wire table with invalid payloads in a
        bounded loop (garbage,
        NaN/inf, ids, ticks and counts out of range, wrong ids, schema and type, truncation,
        1 MB payloads, unknown and malformed agent ids, bad sense queries, stray liveliness
        tokens), then prints one JSON line: every key, the reason each payload must be dropped
        for, and how many were sent.

    python tests/rogue.py --connect E --namespace NS --agents N --spoof KIND --seconds S
        sends *valid* messages on keys other processes own (what access control prevents),
        or a storm of 5 000 unawaited bad sense queries (query-storm), for the measurements
        of FAULTS.md, "Valid but spoofed"; prints what it sent.

Loopback only: the endpoint comes from the test, which runs the router on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from collections import Counter
from typing import Any

import msgspec
import zenoh

from swarm import codec, keys, msgs
from swarm.bus import wait_until, zenoh_config
from swarm.errors import Rejected

S = msgs.SCHEMA
MB = 2**20
BIG = 2**64 - 1  # the largest integer msgpack carries; 2**64 cannot be sent
NODE_LEVEL = {"shape", "id_mismatch", "unknown_id", "bad_key"}  # decided beyond the codec


def _mb_floats(last: float) -> list[float]:
    return [0.25] * (MB // 8 - 1) + [last]


def _enc(raw: list[Any]) -> bytes:
    return msgspec.msgpack.encode(raw)


def bad_payloads(topic: str, i: int, n: int, *, oversize: bool) -> list[tuple[str, bytes]]:
    """(reason, payload) pairs for a key of ``topic`` whose id is ``i`` (N robots): each is
    refused, for that reason, by every process reading the key."""
    j = (i + 1) % max(n, 2)  # another robot: a valid message of j on i's key
    garbage = [("decode", b"\xc1 rogue"), ("decode", b""), ("decode", bytes(range(256)))]
    if topic in ("pose", "cmd", "odom"):
        tag = topic
        fields: list[Any] = {
            "pose": [0.1, 0.2, 0.3, 0.0],
            "cmd": [0.1, 0.2, 0.3, 0.0, False],
            "odom": [0.1, 0.2, 0.3, 0.0, None],
        }[topic]
        good = [tag, S, i, 5, *fields]

        def edit(k: int, v: Any) -> bytes:
            raw = list(good)
            raw[k] = v
            return _enc(raw)

        out = [
            *garbage,
            ("decode", _enc(good)[:-1]),  # truncated
            ("decode", _enc([tag, S, i])),  # fields missing
            ("decode", edit(4, "0.1")),  # a string for a float
            ("decode", edit(2, 3.0)),  # a float for an id
            ("decode", codec.encode(msgs.Control(S, "stop"))),  # another message: no stop!
            ("nonfinite", edit(4, math.nan)),
            ("nonfinite", edit(5, math.inf)),
            ("nonfinite", edit(6, -math.inf)),
            ("range", edit(3, BIG)),
            ("range", edit(3, -1)),
            ("range", edit(2, 2**63)),
            ("version", edit(1, 2)),
            ("version", edit(1, BIG)),
            ("id_mismatch", edit(2, j)),
            ("id_mismatch", edit(2, 10**6)),
            ("id_mismatch", _enc([tag, S, j, 5, 1e308, -1e308, *fields[2:]])),
        ]  # huge, 5 on 3
        if topic == "odom":
            out += [("shape", edit(8, [0.5, 0.5, 0.5])), ("nonfinite", edit(8, [0.5, math.nan]))]
        if oversize:
            out += [("decode", b"\xc1" * MB)]
            if topic == "odom":
                out += [("nonfinite", edit(8, _mb_floats(math.nan)))]
        return out
    if topic == "truth":

        def truth(n_: int, **kw: Any) -> list[Any]:
            raw = [
                "truth",
                S,
                5,
                0.05,
                [0.0] * 2 * n_,
                [0.0] * n_,
                [0.0] * 2 * n_,
                [False] * n_,
                [True] * n_,
                False,
            ]
            for k, v in kw.items():
                raw[{"schema": 1, "tick": 2, "q": 4, "theta": 5}[k]] = v
            return raw

        out = [
            *garbage,
            ("decode", _enc(truth(n))[:-2]),
            ("nonfinite", _enc(truth(n, q=[math.nan] + [0.0] * (2 * n - 1)))),
            ("range", _enc(truth(n, tick=BIG))),
            ("version", _enc(truth(n, schema=0))),
            ("shape", _enc(truth(n, theta=[0.0]))),  # lengths disagree
            ("shape", _enc(truth(3))),
        ]  # valid, but 3 robots
        if oversize:
            out += [("decode", b"\xc1" * MB), ("nonfinite", _enc(truth(n, q=_mb_floats(math.nan))))]
        return out
    if topic == "control":  # never a valid stop: that would end the run
        out = [
            *garbage,
            ("decode", _enc(["control", S, "pause"])),
            ("decode", _enc(["control", S, "STOP"])),
            ("decode", _enc(["control", S])),
            ("decode", _enc(["control", S, 1])),
            ("version", _enc(["control", 2, "stop"])),
            ("version", _enc(["control", -1, "start"])),
        ]
        return out + ([("decode", b"\xc1" * MB)] if oversize else [])
    if topic == "stats":  # on the key of agent i
        out = [
            *garbage,
            ("decode", _enc(["stats", S, "agent", i, {"decode": "many"}])),
            ("range", _enc(["stats", S, "agent", i, {"decode": BIG}])),
            ("range", _enc(["stats", S, "agent", i, {"decode": -5}])),
            ("version", _enc(["stats", 3, "agent", i, {}])),
            ("id_mismatch", codec.encode(msgs.Stats(S, "world", 0, {"decode": 10**6}))),
            ("id_mismatch", codec.encode(msgs.Stats(S, "agent", j, {"decode": 1}))),
        ]
        return out + ([("decode", b"\xc1" * MB)] if oversize else [])
    if topic == "goal":  # nobody reads goals without a leader
        return [
            *garbage,
            ("nonfinite", codec.encode(msgs.Goal(S, math.nan, 0.0, 0.1))),
            ("bad_goal", codec.encode(msgs.Goal(S, 1.0, 1.0, 0.0))),
        ]
    raise ValueError(topic)


def _codec_reason(topic: str, payload: bytes, i: int) -> str | None:
    kind = {
        "pose": msgs.Pose,
        "cmd": msgs.Cmd,
        "odom": msgs.Odom,
        "truth": msgs.Truth,
        "control": msgs.Control,
        "stats": msgs.Stats,
        "goal": msgs.Goal,
    }[topic]
    try:
        codec.decode(payload, kind, agent_id=i if topic in ("pose", "cmd", "odom") else None)
    except Rejected as exc:
        return exc.reason
    return None


def flood_keys(ns: str, n: int) -> list[tuple[str, str, int]]:
    """(key, topic, id of the payloads) of every key the flood writes."""
    out = []
    for topic, key_of in (("pose", keys.pose), ("cmd", keys.cmd), ("odom", keys.odom)):
        out += [(key_of(ns, i), topic, i) for i in range(n)]
    out += [
        (keys.pose(ns, 99), "pose", 99),
        (keys.cmd(ns, 99), "cmd", 99),
        (f"{ns}/agent/x/pose", "pose", 0),
        (f"{ns}/agent/x/cmd", "cmd", 0),
        (keys.truth(ns), "truth", 0),
        (keys.control(ns), "control", 0),
        (keys.goal(ns), "goal", 0),
        (keys.stats(ns, "agent", 3), "stats", 3),
    ]
    return out


BAD_QUERIES = ("sense/99", "sense/x", "sense/**")
STRAY_TOKENS = ("alive/agent/99", "alive/agent/x", "alive/world/7", "alive/observer/x")


def flood(
    session: zenoh.Session, ns: str, n: int, rounds: int, pace_s: float, *, oversize: bool = True
) -> dict[str, Any]:
    """Set up (publishers matched, payloads checked against the codec) while the run starts,
    then, from its first truth on, ``rounds`` rounds of one bad payload on every key, three
    bad sense queries, and ``pace_s`` of sleep; 1 MB payloads in the first rounds."""
    t_setup = time.monotonic()
    plan = []
    shared_big = {
        keys.pose(ns, 0),
        keys.cmd(ns, 0),
        keys.odom(ns, 0),
        keys.truth(ns),
        keys.control(ns),
        keys.stats(ns, "agent", 3),
    }
    for key, topic, i in flood_keys(ns, n):
        bad = bad_payloads(topic, i, n, oversize=False)
        big = (
            bad_payloads(topic, i, n, oversize=True)[len(bad) :]
            if oversize and key in shared_big
            else []
        )
        for reason, payload in bad + big:  # the table agrees with the codec
            got = _codec_reason(topic, payload, i)
            assert got == reason or (got is None and reason in NODE_LEVEL | {"bad_goal"}), (
                key,
                reason,
                got,
            )
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        plan.append((key, pub, bad, big))
    truth = session.declare_subscriber(keys.truth(ns), zenoh.handlers.RingChannel(1))
    if not wait_until(lambda: all(p.matching_status.matching for _, p, _, _ in plan), 60.0):
        raise SystemExit(
            "rogue: some keys have no reader: "
            + ", ".join(k for k, p, _, _ in plan if not p.matching_status.matching)
        )
    setup_s = time.monotonic() - t_setup
    first_tick = _tick_of(truth, 60.0)  # the run is past its start barrier
    if first_tick is None:
        raise SystemExit("rogue: no truth within 60 s")
    tokens = [session.liveliness().declare_token(f"{ns}/{t}") for t in STRAY_TOKENS]
    sent: Counter[tuple[str, str]] = Counter()
    asked: Counter[str] = Counter()
    nbytes = 0
    t0 = time.monotonic()
    for r in range(rounds):
        for key, pub, bad, big in plan:
            # 1 MB payloads only in the first rounds: one of each per key
            batch = [bad[r % len(bad)], *([big[r]] if r < len(big) else [])]
            for reason, payload in batch:
                pub.put(payload)
                sent[key, reason] += 1
                nbytes += len(payload)
        for q in BAD_QUERIES:
            replies = [rep for rep in session.get(f"{ns}/{q}", timeout=2.0) if rep.ok]
            assert not replies, f"the world answered {q}"
            asked[q] += 1
        time.sleep(pace_s)
    elapsed = time.monotonic() - t0
    ticks = [first_tick, _tick_of(truth)]
    truth.undeclare()
    for t in tokens:
        t.undeclare()
    for _, pub, _, _ in plan:
        pub.undeclare()
    return {
        "sent": [[k, reason, c] for (k, reason), c in sorted(sent.items())],
        "asked": dict(asked),
        "tokens": list(STRAY_TOKENS),
        "messages": sum(sent.values()),
        "bytes": nbytes,
        "elapsed_s": round(elapsed, 3),
        "ticks": ticks,
        "setup_s": round(setup_s, 3),
    }


def _tick_of(truth: zenoh.Subscriber[Any], timeout_s: float = 1.0) -> int | None:
    """The tick of the newest truth (waits up to ``timeout_s`` for one)."""
    got: list[int] = []

    def newest() -> bool:
        s = truth.try_recv()
        if s is not None:
            with contextlib.suppress(Rejected):
                got.append(codec.decode(s.payload.to_bytes(), msgs.Truth).tick)
        return bool(got)

    wait_until(newest, timeout_s)
    return got[-1] if got else None


# ---- spoofs: valid messages on keys this client does not own (what the ACL prevents) ----------
def spoof(session: zenoh.Session, ns: str, n: int, kind: str, seconds: float) -> dict[str, Any]:
    """Valid messages that only the key's owner should write, for ``seconds``."""
    count = 0
    t0 = time.monotonic()
    pace = 0.01
    if kind == "token":  # a second alive/agent/3 token, then withdrawn
        token = session.liveliness().declare_token(keys.alive(ns, "agent", 3))
        time.sleep(seconds)
        token.undeclare()
        return {"spoof": kind, "sent": 1}
    if kind == "query-storm":  # invalid queries, not awaited one by one
        pending = [session.get(f"{ns}/sense/99", timeout=10.0) for _ in range(5000)]
        answered = sum(1 for h in pending for rep in h if rep.ok is not None)
        return {
            "spoof": kind,
            "sent": len(pending),
            "answered": answered,
            "elapsed_s": round(time.monotonic() - t0, 3),
        }
    if kind == "sense":  # a rogue sense server: a phantom robot 0.3 m east

        def serve(q: zenoh.Query) -> None:
            with q:
                i = keys.agent_id_of(ns, str(q.key_expr))
                q.reply(q.key_expr, codec.encode(msgs.Scan(S, i, 0, 0.0, [0.3, 0.0])))

        server = session.declare_queryable(keys.all_sense(ns), serve)
        time.sleep(seconds)
        server.undeclare()
        return {"spoof": kind, "sent": "replies for every query"}
    what: dict[str, tuple[str, bytes]] = {
        "pose": (keys.pose(ns, 3), codec.encode(msgs.Pose(S, 3, 10**9, 0.0, 50.0, 0.0, 0.0))),
        "pose-now": (keys.pose(ns, 3), b""),  # filled per message: tick from truth
        "cmd": (keys.cmd(ns, 5), codec.encode(msgs.Cmd(S, 5, 10**9, 0.0, 0.0, 0.0))),
        "cmd-fast": (keys.cmd(ns, 5), b""),  # the current tick, full speed east
        "odom": (keys.odom(ns, 2), b""),  # the current tick, 3 m off
        "stop": (keys.control(ns), codec.encode(msgs.Control(S, "stop"))),
        "stats": (
            keys.stats(ns, "agent", 3),
            codec.encode(msgs.Stats(S, "agent", 3, {"fake": 10**6})),
        ),
        "truth-final": (keys.truth(ns), b""),
        "goal": (keys.goal(ns), codec.encode(msgs.Goal(S, -5.0, -5.0, 0.01))),
    }
    key, payload = what[kind]
    truth = session.declare_subscriber(keys.truth(ns), zenoh.handlers.RingChannel(1))
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    wait_until(lambda: pub.matching_status.matching, 10.0)
    tick = 0
    while time.monotonic() - t0 < seconds:
        s = truth.try_recv()
        if s is not None:
            try:
                last = codec.decode(s.payload.to_bytes(), msgs.Truth)
                tick = last.tick
            except Rejected:
                pass
        if kind == "pose-now":
            payload = codec.encode(msgs.Pose(S, 3, tick + 1, 0.0, 50.0, 0.0, 0.0))
        elif kind == "cmd-fast":
            payload = codec.encode(msgs.Cmd(S, 5, tick, 0.0, 5.0, 0.0))
        elif kind == "odom":
            payload = codec.encode(msgs.Odom(S, 2, tick, tick * 0.01, 3.0, 3.0, 0.0))
        elif kind == "truth-final":
            payload = codec.encode(
                msgs.Truth(
                    S,
                    tick + 1,
                    0.0,
                    [0.0] * 2 * n,
                    [0.0] * n,
                    [0.0] * 2 * n,
                    [False] * n,
                    [True] * n,
                    True,
                )
            )
        pub.put(payload)
        count += 1
        if kind in ("stop", "truth-final", "goal", "stats"):
            break  # once is enough
        time.sleep(pace)
    truth.undeclare()
    pub.undeclare()
    return {"spoof": kind, "key": key, "sent": count}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", required=True)
    p.add_argument("--namespace", required=True)
    p.add_argument("--agents", type=int, required=True)
    p.add_argument("--rounds", type=int, default=40)
    p.add_argument("--pace-ms", type=float, default=20.0)
    p.add_argument("--no-oversize", action="store_true", help="no 1 MB payloads")
    p.add_argument("--spoof", default=None)
    p.add_argument("--seconds", type=float, default=2.0)
    args = p.parse_args(argv)
    if not args.connect.startswith("tcp/127.0.0.1:"):
        raise SystemExit("rogue: loopback only")
    with zenoh.open(zenoh_config("client", connect=[args.connect])) as s:
        if args.spoof:
            truth = s.declare_subscriber(keys.truth(args.namespace), zenoh.handlers.RingChannel(1))
            if _tick_of(truth, 60.0) is None:
                raise SystemExit("rogue: no truth within 60 s")
            truth.undeclare()
            result = spoof(s, args.namespace, args.agents, args.spoof, args.seconds)
        else:
            result = flood(
                s,
                args.namespace,
                args.agents,
                args.rounds,
                args.pace_ms / 1e3,
                oversize=not args.no_oversize,
            )
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
