"""The barrier filter (``swarm.safety``, issue 21 item 3): the projection is the closest safe
command, and the guarantee holds: random crowds of robots, all commanded at full speed into
each other, behind bases with random controller rates, latencies and acceleration limits,
acting on poses up to a tick old, never bring two bodies (or a body and a wall) within the
margin. Pure: the plant is ``SimPlant`` with the robot model, the agents' filter the one the
member runs."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import SCENARIOS

from swarm.errors import ScenarioError
from swarm.safety import Barrier, project
from swarm.scenario import Arena, RobotModel, Safety, load_scenario, parse_scenario
from world.guard import Guard
from world.plant import SimPlant
from world.sensing import SpatialGrid
from world.sim import simulate

ROUNDING = 1e-9  # [m] the clearance the check forgives (float rounding)


def test_project_is_the_closest_feasible_point() -> None:
    """Against a brute-force search over a fine grid of the disc."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        cons = []
        for _ in range(int(rng.integers(1, 6))):
            a = rng.uniform(-math.pi, math.pi)
            cons.append((math.cos(a), math.sin(a), float(rng.uniform(0.0, 1.0))))
        cap = float(rng.uniform(0.2, 2.0))
        ux, uy = (float(x) for x in rng.uniform(-3.0, 3.0, 2))
        cx, cy = project(ux, uy, cons, cap)
        assert cx * cx + cy * cy <= cap * cap * (1 + 1e-9)
        assert all(nx * cx + ny * cy <= b + 1e-9 for nx, ny, b in cons)
        g = np.linspace(-cap, cap, 401)
        gx, gy = np.meshgrid(g, g)
        ok = gx * gx + gy * gy <= cap * cap
        for nx, ny, b in cons:
            ok &= nx * gx + ny * gy <= b
        best = float(np.min(np.hypot(gx[ok] - ux, gy[ok] - uy)))
        assert math.hypot(cx - ux, cy - uy) <= best + 1e-12


def test_project_leaves_a_safe_command_alone() -> None:
    assert project(0.3, -0.2, [(1.0, 0.0, 0.5), (0.0, 1.0, 0.0)], 1.0) == (0.3, -0.2)


def _crowd(
    rng: np.random.Generator, n: int, radius: float, margin: float, half: float
) -> np.ndarray | None:
    """n centres in [-half, half]², every clearance at least the margin (walls included)."""
    keep = radius + margin
    placed: list[np.ndarray] = []
    for _ in range(400 * n):
        p = rng.uniform(-half + keep, half - keep, 2)
        if all(np.hypot(*(p - o)) >= 2 * radius + margin for o in placed):
            placed.append(p)
            if len(placed) == n:
                return np.array(placed)
    return None


@settings(max_examples=80, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 7),
    radius=st.sampled_from([0.0, 0.1, 0.15, 0.25]),
    margin=st.sampled_from([0.02, 0.05, 0.1]),
    rate=st.sampled_from([0.0, 20.0, 30.0, 100.0]),
    latency=st.sampled_from([0.0, 0.02, 0.04]),
    accel=st.sampled_from([0.0, 1.0, 3.0]),
    dt=st.sampled_from([0.01, 0.02, 0.05]),
    lag=st.sampled_from([0, 1]),
    speed=st.sampled_from([0.5, 1.0, 3.0]),
    true_share=st.sampled_from([0.0, 0.5, 1.0]),
    rush=st.booleans(),
    unicycle=st.booleans(),
    turn=st.sampled_from([0.0, 1.0, 4.0, 10.0]),
    turn_accel=st.sampled_from([0.0, 5.0]),
)
@pytest.mark.heavy
def test_no_two_bodies_ever_come_within_the_margin(
    seed: int,
    n: int,
    radius: float,
    margin: float,
    rate: float,
    latency: float,
    accel: float,
    dt: float,
    lag: int,
    speed: float,
    true_share: float,
    rush: bool,
    unicycle: bool,
    turn: float,
    turn_accel: float,
) -> None:
    """The guarantee (README "Robots, not points"): a robot model whose loop delay bounds
    the real one (the bases' latency is ``true_share`` of the stated one; poses ``lag``
    ticks old, which the stated latency covers), every robot's desired command at full speed
    towards the crowd's centre (``rush``) or in a random direction each tick, and the
    filter: no clearance ever falls below the margin, and no body crosses a wall's.
    Unicycles: random headings, and each tick a full-speed v ahead or back (towards the
    centre with ``rush``) with a random turn rate up to ``turn`` (0: a random one up to 10
    rad/s, the plant unlimited, the filter told of no limit)."""
    rng = np.random.default_rng(seed)
    d, half = 1.0, 1.2
    q0 = _crowd(rng, n, radius, margin, half)
    if q0 is None:
        return  # no room for this crowd
    turn_accel = turn_accel if unicycle else 0.0
    stated = RobotModel(
        radius=radius,
        max_accel=accel,
        control_rate=rate,
        latency=latency + lag * dt,
        max_turn_accel=turn_accel,
    )
    real = RobotModel(
        radius=radius,
        max_accel=accel,
        control_rate=rate,
        latency=latency * true_share,
        max_turn_accel=turn_accel,
    )
    arena = Arena((-half, -half), (half, half))
    barrier = Barrier.of(
        stated,
        Safety("barrier", margin),
        arena,
        d,
        dt,
        speed,
        unicycle=unicycle,
        max_turn_rate=turn,
    )
    assert barrier is not None
    theta0 = rng.uniform(-math.pi, math.pi, n)
    plant = SimPlant(q0, theta0, unicycle=unicycle, max_speed=0.0, max_turn_rate=turn, model=real)
    seen = [(q0.copy(), theta0.copy())] * (lag + 1)
    worst, wall = math.inf, math.inf
    for _ in range(round(3.0 / dt)):
        q, theta = seen[0]  # what the agents see: lag ticks old
        grid = SpatialGrid(q, d)
        u = np.zeros((n, 2))
        centre = q.mean(axis=0)
        for i in range(n):
            aim = centre - q[i] if rush else rng.normal(size=2)
            aim = aim / max(float(np.hypot(*aim)), 1e-12) * speed
            if unicycle:  # (v, ω): ahead or back, turning
                ahead = math.cos(theta[i]) * aim[0] + math.sin(theta[i]) * aim[1]
                v = speed * (1.0 if (ahead >= 0.0 if rush else rng.random() < 0.5) else -1.0)
                aim = np.array([v, rng.uniform(-1.0, 1.0) * (turn or 10.0)])
            u[i], _ = barrier.command(
                float(q[i, 0]), float(q[i, 1]), grid.offsets(i), aim, float(theta[i])
            )
        plant.apply(u)
        for _ in range(4):  # the bodies between two ticks too
            plant.advance(dt / 4)
            now = plant.observe().q
            gaps = np.linalg.norm(now[:, None] - now[None], axis=2) + np.eye(n) * 1e9
            worst = min(worst, float(gaps.min()) - 2 * radius)
            wall = min(wall, float(np.minimum(now + half, half - now).min()) - radius)
        seen = [*seen[1:], (plant.observe().q.copy(), plant.observe().theta.copy())]
    assert worst >= margin - ROUNDING, worst
    assert wall >= margin - ROUNDING, wall


@pytest.mark.heavy
def test_fig1_with_fat_bodies_rests_at_the_margin_with_the_filter() -> None:
    """Radius 0.25 on fig1: the law would rest at 0.39 m, closer than 2 radius; with the
    filter the swarm rests with every clearance at least the margin."""
    fig1 = load_scenario(SCENARIOS / "fig1.toml").with_run(duration=30.0)
    fat = fig1.replace(robots=RobotModel(radius=0.25), safety=Safety("barrier", 0.05))
    traj = simulate(fat)
    gaps = np.linalg.norm(traj.q[:, :, None] - traj.q[:, None], axis=3)
    gaps += np.eye(fig1.n) * 1e9
    assert float(gaps.min()) >= 0.55 - ROUNDING
    assert float(np.linalg.norm(traj.u[-1], axis=1).max()) < 1e-6  # at rest
    assert traj.filtered.any()
    off = simulate(fig1.replace(robots=RobotModel(radius=0.25)))
    assert float(np.linalg.norm(off.q[-1, 0] - off.q[-1, 1:], axis=1).min()) < 0.5


def test_filter_off_leaves_the_law_untouched() -> None:
    fig1 = load_scenario(SCENARIOS / "fig1.toml")
    assert Barrier.of(fig1.robots, fig1.safety, None, 1.0, 0.01, 5.0) is None
    np.testing.assert_array_equal(
        simulate(fig1.replace(safety=Safety("off", 0.2))).q, simulate(fig1).q
    )


def test_speed_cap_comes_from_the_delay_the_range_and_the_brakes() -> None:
    model = RobotModel(radius=0.15, max_accel=3.0, control_rate=30.0, latency=0.04)
    b = Barrier.of(model, Safety("barrier", 0.05), None, 1.0, 0.01, 5.0)
    assert b is not None
    tau = 1 / 30 + 0.04 + 0.01
    assert b.delay == pytest.approx(tau + 2 * b.cap / 3.0)  # the brakes' lag counts
    assert b.kappa == pytest.approx(1 / (8 * b.delay))
    assert b.cap == pytest.approx(b.kappa * 0.65, rel=1e-5)  # v̄ = κ (d − 2r − margin)
    assert b.cap == pytest.approx(0.292, abs=1e-3)  # README's worked number
    stiff = Barrier.of(
        RobotModel(radius=0.15, control_rate=30.0, latency=0.04),
        Safety("barrier", 0.05),
        None,
        1.0,
        0.01,
        5.0,
    )
    assert stiff is not None
    assert stiff.kappa == pytest.approx(1 / (8 * tau))  # no limit: no lag
    assert stiff.cap == pytest.approx(stiff.kappa * 0.65, rel=1e-5)
    slow = Barrier.of(model, Safety("barrier", 0.05), None, 1.0, 0.01, 0.2)
    assert slow is not None
    assert slow.cap == 0.2  # max_speed below it
    assert slow.kappa > b.kappa  # less to brake from


def test_the_barrier_is_refused_where_it_cannot_hold() -> None:
    fig1 = tomllib.loads((SCENARIOS / "fig1.toml").read_text(encoding="utf-8"))
    with pytest.raises(ScenarioError, match=r"2 \* robots.radius \+ margin is 1.05 m"):
        parse_scenario(
            {**fig1, "robots": {"radius": 0.45}, "safety": {"filter": "barrier", "margin": 0.15}}
        )


# ---- the world's guard ------------------------------------------------------------------------
def _guarded_run(
    q0: np.ndarray,
    model: RobotModel,
    margin: float,
    dt: float,
    steps: int,
    aim: Callable[[int, np.ndarray], np.ndarray],
    arena: Arena | None = None,
) -> tuple[float, float, np.ndarray]:
    """Wrong agents (``aim``: tick, positions -> commands), the guard in between, SimPlant
    behind it: (smallest clearance between bodies, smallest to a wall, guarded (K, N))."""
    n = len(q0)
    sc = parse_scenario(
        {
            "name": "g",
            "graph": {"edges": [[0, 1]]},
            "agents": {"positions": q0.tolist()},
            "potential": {"kind": "log_barrier", "d": 1.0, "k": 0.05},
            "run": {"dt": dt, "duration": steps * dt},
            "robots": {f.name: getattr(model, f.name) for f in dataclasses.fields(RobotModel)},
            "safety": {"margin": margin, "guard": True},
            **({"arena": {"box": [list(arena.low), list(arena.high)]}} if arena else {}),
        }
    )
    guard = Guard.of(sc)
    assert guard is not None
    plant = SimPlant.of(sc)
    worst, wall, flags = math.inf, math.inf, []
    for k in range(steps):
        q = plant.observe().q
        u, g = guard.step(q, aim(k, q))
        flags.append(g)
        plant.apply(u)
        for _ in range(4):
            plant.advance(dt / 4)
            now = plant.observe().q
            gaps = np.linalg.norm(now[:, None] - now[None], axis=2) + np.eye(n) * 1e9
            worst = min(worst, float(gaps.min()) - 2 * model.radius)
            if arena is not None:
                room = np.minimum(now - np.array(arena.low), np.array(arena.high) - now)
                wall = min(wall, float(room.min()) - model.radius)
    return worst, wall, np.array(flags)


@settings(max_examples=60, deadline=None)
@given(
    speed=st.sampled_from([0.3, 1.0, 2.0]),
    accel=st.sampled_from([0.0, 1.0, 3.0]),
    rate=st.sampled_from([0.0, 30.0]),
    latency=st.sampled_from([0.0, 0.04]),
    dt=st.sampled_from([0.01, 0.05]),
    radius=st.sampled_from([0.0, 0.15]),
    gap=st.floats(0.2, 2.0),
)
@pytest.mark.heavy
def test_the_guard_stops_two_robots_driven_into_each_other(
    speed: float, accel: float, rate: float, latency: float, dt: float, radius: float, gap: float
) -> None:
    """Agents that are wrong (full speed straight at each other, no filter): the guard holds
    them in time, so no clearance falls below half the margin."""
    margin = 0.1
    q0 = np.array([[0.0, 0.0], [2 * radius + margin + gap, 0.0]])
    model = RobotModel(radius=radius, max_accel=accel, control_rate=rate, latency=latency)

    def rush(_k: int, q: np.ndarray) -> np.ndarray:
        return np.array([[speed, 0.0], [-speed, 0.0]])

    worst, _, flags = _guarded_run(q0, model, margin, dt, round(4.0 / dt), rush)
    assert worst >= 0.5 * margin - ROUNDING, worst
    assert flags.any()


def test_the_guard_stops_a_robot_at_a_wall_and_releases_it_when_it_turns_back() -> None:
    model = RobotModel(radius=0.15, max_accel=2.0, control_rate=30.0, latency=0.04)
    arena = Arena((-1.0, -1.0), (1.0, 1.0))
    q0 = np.array([[0.0, 0.0], [-0.6, -0.6]])

    def east_then_west(k: int, q: np.ndarray) -> np.ndarray:
        return np.array([[1.0 if k < 150 else -1.0, 0.0], [0.0, 0.0]])

    _, wall, flags = _guarded_run(q0, model, 0.1, 0.01, 250, east_then_west, arena)
    assert wall >= 0.05 - ROUNDING, wall
    assert flags[100:150, 0].any()  # held at the wall
    assert not flags[-1, 0]  # released once it went back


@pytest.mark.heavy
def test_the_guard_leaves_a_safe_swarm_alone() -> None:
    """fig1-bases: the barrier keeps every clearance at the margin or more, so the guard
    never acts, and the run is the filter's alone."""
    s = load_scenario(SCENARIOS / "fig1-bases.toml")
    assert s.safety.guarded
    traj = simulate(s)
    assert not traj.guarded.any()
    np.testing.assert_array_equal(
        traj.q, simulate(s.replace(safety=Safety("barrier", 0.05, guard=False))).q
    )
