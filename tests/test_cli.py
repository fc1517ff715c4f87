"""The launcher's own checks: the stiffness warning, refusals with exit status 2, and the
zenoh threads of the router and of the processes it starts."""

from __future__ import annotations

import contextlib
import math
import os
import signal
from pathlib import Path

import pytest
from support import (
    SCENARIOS,
    Zswarm,
    argv_of,
    fork_servers_of,
    lines_once_alive,
    parent_of,
    pid_of,
    processes_with,
    running,
)

from swarm.scenario import load_scenario, parse_scenario
from zswarm.cli import LOOPBACK_ROUTER_RUNTIME, ROUTER_RUNTIME, router_runtime, warn_stiffness

# The paper's Fig. 1 parameters: d^2 = 1e-5, h = 1, a = (4/27) 1e-15, agents micrometres apart.
PAPER_SCALE = {
    "name": "paper-scale",
    "graph": {"kind": "ring"},
    "agents": {"positions": [[0.0, 0.0], [4e-3, 0.0], [2e-3, 3e-3], [-1e-3, 3e-3]]},
    "potential": {"kind": "paper", "d": math.sqrt(1e-5), "h": 1.0},
    "run": {"dt": 0.01, "duration": 0.05},
}


def test_stiffness_warning_fires_at_paper_scale(capsys: pytest.CaptureFixture[str]) -> None:
    ratio = warn_stiffness(parse_scenario(PAPER_SCALE))
    err = capsys.readouterr().err
    assert ratio > 1e3
    assert "warning: dt = 0.01 s is large" in err
    assert err.count("\n") == 1


def test_stiffness_warning_is_silent_for_fig1(capsys: pytest.CaptureFixture[str]) -> None:
    ratio = warn_stiffness(load_scenario(SCENARIOS / "fig1.toml"))
    assert ratio < 1.0
    assert capsys.readouterr().err == ""


@pytest.mark.e2e
def test_simulate_warns_at_paper_scale(zswarm: Zswarm, tmp_path: Path) -> None:
    path = tmp_path / "paper.toml"
    path.write_text(
        'name = "paper-scale"\n[graph]\nkind = "ring"\n'
        "[agents]\npositions = [[0.0, 0.0], [4e-3, 0.0], [2e-3, 3e-3], [-1e-3, 3e-3]]\n"
        f'[potential]\nkind = "paper"\nd = {math.sqrt(1e-5)!r}\nh = 1.0\n'
        "[run]\ndt = 0.01\nduration = 0.05\n"
    )
    r = zswarm.run("simulate", str(path), "--out", str(tmp_path / "out"))
    assert "large against the potential's stiffness" in r.stderr
    assert (tmp_path / "out" / "report.json").exists()


@pytest.mark.e2e
@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (('kinematics = "single_integrator"', 'kinematics = "hovercraft"'), "kinematics"),
        (("k = 0.05", "k = -1.0"), "potential.k"),
        (("[0, 1], [1, 2]", "[0, 1], [1, 20]"), "graph.edges[1]"),
        (("seed = 1", 'seed = 1\ncolour = "red"'), "colour"),
    ],
)
def test_simulate_refuses_bad_scenarios_naming_the_field(
    zswarm: Zswarm, tmp_path: Path, edit: tuple[str, str], field: str
) -> None:
    text = (SCENARIOS / "fig1.toml").read_text()
    assert edit[0] in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(edit[0], edit[1], 1))
    r = zswarm.run("simulate", str(bad), "--out", str(tmp_path / "out"))
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1
    assert f": {field}:" in r.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("listen", "expected"),
    [
        (["tcp/127.0.0.1:7447"], LOOPBACK_ROUTER_RUNTIME),
        (["tcp/localhost:7447", "tcp/[::1]:7448"], LOOPBACK_ROUTER_RUNTIME),
        (["tcp/127.0.0.1:7447", "tcp/0.0.0.0:7448"], ROUTER_RUNTIME),
        (["tcp/10.77.0.1:7447"], ROUTER_RUNTIME),
        ([], ROUTER_RUNTIME),  # a config file's endpoints: unknown
    ],
)
def test_router_threads_many_only_when_it_may_lose_a_lan_client(
    listen: list[str], expected: str
) -> None:
    assert router_runtime(listen) == expected


def _thread_names(pid: int) -> list[str]:
    names = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):
            names.append((task / "comm").read_text().strip())
    return names


def _role(pid: int) -> str:
    argv = argv_of(pid)
    return "launcher" if argv[1:4] == ["-m", "zswarm", "run"] else argv[2]


@pytest.mark.parametrize(
    "user_runtime", [None, "(rx: (worker_threads: 1))"], ids=["default", "user's"]
)
@pytest.mark.e2e
def test_children_send_from_their_rx_workers_and_the_router_does_not(
    zswarm: Zswarm, tmp_path: Path, namespace: str, user_runtime: str | None
) -> None:
    """swarm.bus.CLIENT_RUNTIME: each child's zenoh runs on its RX workers alone (no TX,
    accept, app or net thread); the embedded router keeps its own TX thread (handed over, it
    loses every token: BENCHMARKS.md, "zenoh's threads"); a user's ZENOH_RUNTIME reaches every
    process instead."""
    env = {} if user_runtime is None else {"ZENOH_RUNTIME": user_runtime}
    proc = zswarm.start(
        "run",
        str(SCENARIOS / "fig1.toml"),
        "--mode",
        "lockstep",
        "--duration",
        "100",
        "--out",
        str(tmp_path / "run"),
        "--namespace",
        namespace,
        env=env,
    )
    lines_once_alive(proc)
    threads = {pid: _thread_names(pid) for pid in processes_with(namespace)}
    roles = {pid: _role(pid) for pid in threads}
    assert sorted(roles.values()) == ["agent"] * 9 + ["launcher", "observer", "world"]
    other = ("tx-", "acc-", "app-", "net-")
    for pid, names in threads.items():
        mine = [n for n in names if n.startswith(other)]
        if roles[pid] == "launcher" or user_runtime is not None:
            assert "tx-0" in mine, (roles[pid], names)
        else:
            assert mine == [], (roles[pid], names)
            assert "rx-0" in names, (roles[pid], names)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=30) == 130
    assert processes_with(namespace) == []


@pytest.mark.parametrize("spawn", ["fork", "exec"])
@pytest.mark.e2e
def test_spawn_fork_forks_agents_from_one_server_and_exec_starts_interpreters(
    zswarm: Zswarm, tmp_path: Path, namespace: str, spawn: str
) -> None:
    """--spawn fork (the default): the agents are children of one fork server (a child of
    the launcher), each its own process and session, titled with its python -m command line;
    the world and observer are exec'd. --spawn exec: every child is the launcher's. Either
    way Ctrl-C leaves nothing behind, the fork server included."""
    proc = zswarm.start(
        "run",
        str(SCENARIOS / "fig1.toml"),
        "--mode",
        "lockstep",
        "--duration",
        "100",
        "--out",
        str(tmp_path / "run"),
        "--namespace",
        namespace,
        "--spawn",
        spawn,
    )
    lines_once_alive(proc)
    agents = {
        pid: argv_of(pid)
        for pid in processes_with(namespace)
        if argv_of(pid)[1:3] == ["-m", "agent"]
    }
    assert sorted(int(a[a.index("--id") + 1]) for a in agents.values()) == list(range(9))
    parents = {parent_of(pid) for pid in agents}
    servers = fork_servers_of(proc.pid)
    assert len(servers) == (1 if spawn == "fork" else 0), servers
    assert parents == (set(servers) if spawn == "fork" else {proc.pid}), (parents, servers)
    assert all(os.getsid(pid) == pid for pid in agents)  # each in its own session
    for role in ("world", "observer"):
        assert parent_of(pid_of(namespace, role)) == proc.pid
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=30) == 130
    assert processes_with(namespace) == []
    assert not any(running(pid) for pid in servers)
