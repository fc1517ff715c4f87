"""Bad input during a run: a rogue client (tests/rogue.py, its own process) floods
every key of the wire table of a fig1 run with invalid payloads, in a bounded loop on loopback.
Every process stays up, the run passes (lockstep: equal to the batch simulator, so nothing got
through), and
report.json counts every payload under the process that read it and the reason it was refused
for."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support import ROOT, SCENARIOS, Zswarm, lines_once_alive, processes_with, read_report

from swarm.scenario import Scenario, load_scenario
from world.sim import simulate

pytestmark = pytest.mark.e2e

FIG1 = SCENARIOS / "fig1.toml"
ROUNDS, PACE_MS = 40, 25  # a few seconds of the 8 s run (FAULTS.md, "Flood during a run")


def expected_drops(sc: Scenario, flood: dict[str, Any]) -> dict[str, dict[str, int]]:
    """Per process (``role/id``), the drops the wire table says the flood must cause: a key is
    read by its subscribers only, and an unknown or malformed agent id is refused as such."""
    ns, n, nbrs = sc.namespace, sc.n, sc.neighbours()
    exp: dict[str, Counter[str]] = defaultdict(Counter)
    for key, reason, count in flood["sent"]:
        parts = key[len(ns) + 1 :].split("/")
        if parts[0] == "agent":
            who, topic = parts[1], parts[2]
            by_key = "bad_key" if not who.isdigit() else "unknown_id" if int(who) >= n else None
            if topic == "pose":  # the observer, and every agent with i in N_j
                exp["observer/0"][by_key or reason] += count
                for j in range(n):
                    if by_key is None and int(who) in nbrs[j]:
                        exp[f"agent/{j}"][reason] += count
            elif topic == "cmd":  # the world and the observer
                exp["world/0"][by_key or reason] += count
                exp["observer/0"][by_key or reason] += count
            else:  # odometry: that robot only
                exp[f"agent/{who}"][reason] += count
        elif parts[0] == "world":  # truth: the observer
            exp["observer/0"][reason] += count
        elif parts[0] == "run":  # control: everybody
            for who in (*(f"agent/{j}" for j in range(n)), "world/0", "observer/0"):
                exp[who][reason] += count
        elif parts[0] == "stats":
            exp["observer/0"][reason] += count
        else:  # the goal: no leader in fig1, nobody reads it
            assert parts[0] == "leader", key
    for query, count in flood["asked"].items():  # sense queries: the world
        exp["world/0"]["unknown_id" if query.split("/")[1].isdigit() else "bad_key"] += count
    return {who: dict(c) for who, c in exp.items()}


@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_flood_of_bad_input_is_dropped_counted_and_the_run_passes(
    zswarm: Zswarm, tmp_path: Path, namespace: str, endpoint: str, mode: str
) -> None:
    sc = load_scenario(FIG1).replace(namespace=namespace).with_run(mode=mode)
    out = tmp_path / "flood"
    proc = zswarm.start(
        "run",
        str(FIG1),
        "--mode",
        mode,
        "--out",
        str(out),
        "--namespace",
        namespace,
        "--listen",
        endpoint,
    )
    # The rogue gets ready while the run starts, and floods from its first tick on.
    rogue = subprocess.Popen(
        [
            sys.executable,
            str(ROOT / "tests" / "rogue.py"),
            "--connect",
            endpoint,
            "--namespace",
            namespace,
            "--agents",
            str(sc.n),
            "--rounds",
            str(ROUNDS),
            "--pace-ms",
            str(PACE_MS),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        seen = lines_once_alive(proc)
        swarm = set(processes_with(namespace)) - {rogue.pid}
        assert len(swarm) == 12  # launcher, world, observer, 9 agents
        rogue_out, rogue_err = rogue.communicate(timeout=120)
    finally:
        if rogue.poll() is None:
            rogue.kill()
            rogue.communicate()
    assert rogue.returncode == 0, rogue_err
    flood = json.loads(rogue_out.splitlines()[-1])
    print(
        f"flood: {flood['messages']} messages, {flood['bytes']} bytes, "
        f"{sum(flood['asked'].values())} queries in {flood['elapsed_s']} s, "
        f"ticks {flood['ticks']}, set up in {flood['setup_s']} s"
    )
    assert set(processes_with(namespace)) == swarm  # nobody died
    assert flood["ticks"][1] < sc.run.ticks - 20, "the flood outlasted the run: shorten it"
    code = proc.wait(timeout=120)
    report = read_report(out)
    assert report["complete"]
    expected = expected_drops(sc, flood)
    assert report["dropped"] == expected
    assert report["dropped_total"] == sum(sum(c.values()) for c in expected.values())
    assert set().union(*expected.values()) == {
        "decode",
        "nonfinite",
        "range",
        "version",
        "id_mismatch",
        "shape",
        "unknown_id",
        "bad_key",
    }
    for log in (out / "logs").iterdir():  # nothing escaped a callback either
        text = log.read_text()
        assert "Traceback" not in text, log.name
        assert "callback error" not in text, log.name
    traj = np.load(out / "trajectory.npz")
    if mode == "lockstep":  # nothing bad got through, to the bit
        assert code == 0, "".join(seen)
        assert report["passed"]
        assert np.abs(traj["q"] - simulate(sc).q).max() <= 1e-9
        return
    # Realtime: every payload is dropped, so the run passes every check, V's per-tick trend
    # included (members hold still until they have heard all of N_i: FAULTS.md, "Seen, not
    # bad input").
    assert code == 0, "".join(seen)
    assert report["passed"], report["checks"]
