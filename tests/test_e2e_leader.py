"""End-to-end runs with a leader process (paper section IV-D, Fig. 2)."""

from __future__ import annotations

import math
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh
from support import SCENARIOS, Zswarm, lines_once_alive, read_report, wait_until

from swarm import keys, msgs
from swarm.bus import zenoh_config

pytestmark = pytest.mark.e2e

FIG2 = str(SCENARIOS / "fig2.toml")


def _wait_ticking(endpoint: str, ns: str) -> None:
    with zenoh.open(zenoh_config("client", connect=[endpoint])) as s:
        truth = s.declare_subscriber(keys.truth(ns), zenoh.handlers.RingChannel(1))
        assert wait_until(lambda: truth.try_recv() is not None, timeout_s=60)
        truth.undeclare()


def test_fig2_lockstep_equals_simulate_and_bad_goals_change_nothing(
    zswarm: Zswarm, tmp_path: Path, namespace: str, endpoint: str
) -> None:
    batch = tmp_path / "batch"
    assert zswarm.run("simulate", FIG2, "--out", str(batch)).returncode == 0
    out = tmp_path / "run"
    proc = zswarm.start(
        "run", FIG2, "--out", str(out), "--namespace", namespace, "--listen", endpoint
    )
    lines = lines_once_alive(proc)
    with zenoh.open(zenoh_config("client", connect=[endpoint])) as s:
        truth = s.declare_subscriber(keys.truth(namespace), zenoh.handlers.RingChannel(1))
        assert wait_until(lambda: truth.try_recv() is not None, timeout_s=60)
        pub = s.declare_publisher(
            keys.goal(namespace), congestion_control=zenoh.CongestionControl.BLOCK
        )
        assert wait_until(lambda: pub.matching_status.matching, timeout_s=10)
        pub.put(b"not a goal")
        pub.put(msgspec.msgpack.encode(msgs.Goal(msgs.SCHEMA, math.nan, 1.0, 0.1)))
        pub.put(msgspec.msgpack.encode(msgs.Goal(msgs.SCHEMA, -3.0, -3.0, -1.0)))
        truth.undeclare()
    assert proc.wait(timeout=240) == 0, "".join(lines)
    report = read_report(out)
    assert report["passed"]
    assert report["leader"] == 8
    assert report["goal"] == [3.0, 2.0]  # the leader kept its goal
    assert report["runtime_goals"] == 0
    expected = {"decode": 1, "nonfinite": 1, "bad_goal": 1}
    assert report["dropped"]["leader/8"] == expected
    assert report["dropped"]["observer/0"] == expected
    assert "dropped message on" in (out / "logs" / "leader-8.log").read_text()
    for name in ("collision_free", "converged", "size_bound", "aggregated", "leader_at_goal"):
        assert report["checks"][name]["passed"], name
    run, sim = np.load(out / "trajectory.npz"), np.load(batch / "trajectory.npz")
    assert int(run["leader"]) == 8
    assert run["q"].shape == sim["q"].shape
    assert np.abs(run["q"] - sim["q"]).max() <= 1e-9


def test_fig2_realtime_passes(zswarm: Zswarm, tmp_path: Path, namespace: str) -> None:
    out = tmp_path / "rt"
    r = zswarm.run("run", FIG2, "--mode", "realtime", "--out", str(out), "--namespace", namespace)
    assert r.returncode == 0, r.stdout + r.stderr
    report = read_report(out)
    assert report["mode"] == "realtime"
    assert report["checks"]["leader_at_goal"]["passed"]
    assert report["checks"]["aggregated"]["passed"]


def test_goal_changed_mid_run_is_reached_and_the_swarm_follows(
    zswarm: Zswarm, tmp_path: Path, namespace: str, endpoint: str
) -> None:
    out = tmp_path / "goal"
    # 60 s: the goal lands once `zswarm goal` has started, a few wall seconds in, which is
    # later in simulated time on a faster host. The batch simulator's residual at the end for
    # a goal landing at t = 15 s: 1.1e-3 by 35 s (over the 1e-3 limit), 2.3e-8 by 60 s; for
    # one landing as late as t = 35 s, 1.3e-4 by 60 s.
    proc = zswarm.start(
        "run",
        FIG2,
        "--duration",
        "60",
        "--out",
        str(out),
        "--namespace",
        namespace,
        "--listen",
        endpoint,
    )
    lines = lines_once_alive(proc)
    _wait_ticking(endpoint, namespace)
    # Beyond the first goal, away from the followers, so the leader never drives through them
    # whenever the goal arrives (the paper's leader law has no repulsion).
    r = zswarm.run(
        "goal", "5.0", "3.5", "--epsilon", "0.02", "--connect", endpoint, "--namespace", namespace
    )
    assert r.returncode == 0, r.stderr
    assert "sent to the leader" in r.stdout
    assert proc.wait(timeout=300) == 0, "".join(lines)
    report = read_report(out)
    assert report["goal"] == [5.0, 3.5]
    assert report["runtime_goals"] == 1
    assert report["checks"]["leader_at_goal"]["passed"]
    assert report["checks"]["aggregated"]["passed"]
    traj = np.load(out / "trajectory.npz")
    assert np.linalg.norm(traj["q"][-1, 8] - [5.0, 3.5]) <= 0.02
    followers = np.delete(traj["q"][-1], 8, axis=0)
    # the followers came with it: their centre is nearer the new goal than the old one
    centre = followers.mean(axis=0)
    assert np.linalg.norm(centre - [5.0, 3.5]) < np.linalg.norm(centre - [3.0, 2.0])
    assert "new goal (5, 3.5)" in (out / "logs" / "leader-8.log").read_text()


def test_goal_without_a_leader_gives_up(zswarm: Zswarm, namespace: str, endpoint: str) -> None:
    router = zswarm.start("router", "--listen", endpoint)
    assert router.poll() is None
    r = zswarm.run(
        "goal", "1", "1", "--connect", endpoint, "--namespace", namespace, "--timeout", "1"
    )
    assert r.returncode == 3
    assert "no leader" in r.stderr


def test_waypoint_scenario_passes(zswarm: Zswarm, tmp_path: Path, namespace: str) -> None:
    out = tmp_path / "wp"
    r = zswarm.run(
        "run", str(SCENARIOS / "waypoints.toml"), "--out", str(out), "--namespace", namespace
    )
    assert r.returncode == 0, r.stdout + r.stderr
    report = read_report(out)
    assert report["waypoints_reached"] == 2
    assert report["goal"] == [3.0, 1.5]


def test_stationary_leader_run_gathers_followers_around_it(
    zswarm: Zswarm, tmp_path: Path, namespace: str
) -> None:
    out = tmp_path / "st"
    r = zswarm.run(
        "run", str(SCENARIOS / "stationary.toml"), "--out", str(out), "--namespace", namespace
    )
    assert r.returncode == 0, r.stdout + r.stderr
    report = read_report(out)
    assert report["checks"]["leader_fixed"]["value"] == 0.0
    assert report["checks"]["aggregated"]["passed"]
    traj = np.load(out / "trajectory.npz")
    start = traj["q"][0, 8]
    assert np.linalg.norm(traj["q"][-1] - start, axis=1).max() < 1.0


@pytest.mark.parametrize(
    ("scenario", "extra", "says"),
    [
        ("fig1.toml", [], "no [leader] table"),
        ("fig2.toml", ["--id", "3"], "--id 3: the scenario's leader is agent 8"),
    ],
)
def test_a_leader_process_refuses_a_scenario_that_is_not_its_own(
    zswarm: Zswarm, namespace: str, endpoint: str, scenario: str, extra: list[str], says: str
) -> None:
    r = zswarm.run(
        "leader",
        str(SCENARIOS / scenario),
        "--connect",
        endpoint,
        "--namespace",
        namespace,
        *extra,
        timeout_s=60,
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("zswarm: leader: ")
    assert says in lines[0]
