"""The cell list (swarm.pairs) and the metrics that use it beyond ALL_PAIRS_MAX bodies: the
same pairs, distances, V, β_max and residual as the all-pairs formulas, on random cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from swarm import graph, metrics, pairs
from swarm.errors import ScenarioError
from swarm.potentials import Potential
from swarm.scenario import parse_scenario
from world.sim import swarm_command


def all_pairs(q: np.ndarray) -> np.ndarray:
    """‖q_i − q_j‖² of every i, j (N, N), as the brute force has it."""
    diff = q[:, None, :] - q[None, :, :]
    return np.asarray(np.einsum("ijk,ijk->ij", diff, diff))


# clustered points (many in one cell), duplicates, points on the cells' edges, wide spreads
coords = st.one_of(
    st.floats(-3.0, 3.0), st.sampled_from([0.0, 0.5, 1.0, -1.0, 0.25]), st.floats(-300.0, 300.0)
)
clouds = st.integers(0, 40).flatmap(lambda n: hnp.arrays(np.float64, (n, 2), elements=coords))
radii = st.sampled_from([0.1, 0.25, 0.5, 1.0, 1.0 / 3.0, 7.0])


@given(clouds, radii)
def test_close_pairs_are_exactly_the_pairs_within_r(q: np.ndarray, r: float) -> None:
    i, j, beta = pairs.close_pairs(q, r)
    d2 = all_pairs(q)
    want_i, want_j = np.nonzero(np.triu(d2 <= r * r, 1))
    assert np.array_equal(i, want_i)
    assert np.array_equal(j, want_j)
    np.testing.assert_array_equal(beta, d2[want_i, want_j])


@given(clouds, radii)
def test_ordered_pairs_are_both_orders_sorted_as_law_5_sums_them(q: np.ndarray, r: float) -> None:
    d2 = all_pairs(q)
    np.fill_diagonal(d2, np.inf)
    want = np.argwhere(d2 <= r * r)  # row-major: by i, then j
    assert np.array_equal(pairs.ordered_pairs(q, r), want.reshape(-1, 2))


@given(clouds.filter(lambda q: len(q) >= 2), radii)
def test_min_distance_is_exact_whatever_the_first_radius(q: np.ndarray, r: float) -> None:
    d2 = all_pairs(q)
    np.fill_diagonal(d2, np.inf)
    assert pairs.min_distance(q, r) == np.sqrt(d2.min())


@pytest.mark.parametrize(
    "potential",
    [Potential("log_barrier", 0.6, 0.02), Potential("paper", 0.6, 1.0)],
    ids=["log", "paper"],
)
def test_metrics_past_all_pairs_max_equal_the_all_pairs_values(
    potential: Potential, rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    n = 60
    qs = rng.uniform(-2.0, 2.0, (4, n, 2))
    qs[1, 7] = qs[1, 8] + 0.01  # one close pair: repulsion counts
    qs[3] = rng.uniform(-40.0, 40.0, (n, 2))  # sparse: no pair within d
    edges = graph.ring(n)
    want = (
        metrics.min_pair_distance_series(qs),
        metrics.lyapunov_series(qs, edges, potential),
        [metrics.beta_max(q) for q in qs],
        [metrics.equilibrium_residual(q, edges, potential) for q in qs],
    )
    monkeypatch.setattr(metrics, "ALL_PAIRS_MAX", 1)
    dmin, v = metrics.distance_and_lyapunov_series(qs, edges, potential)
    np.testing.assert_array_equal(dmin, want[0])
    np.testing.assert_allclose(v, want[1], rtol=1e-13)
    np.testing.assert_array_equal(metrics.min_pair_distance_series(qs), want[0])
    np.testing.assert_allclose(metrics.lyapunov_series(qs, edges, potential), want[1], rtol=1e-13)
    assert [metrics.beta_max(q) for q in qs] == want[2]
    for got, w in zip(
        [metrics.equilibrium_residual(q, edges, potential) for q in qs], want[3], strict=True
    ):
        np.testing.assert_array_equal(got, w)


@given(clouds.filter(lambda q: len(q) >= 2))
def test_the_diameter_from_the_hull_is_the_largest_pair_distance(q: np.ndarray) -> None:
    assert metrics.diameter_squared(q) == all_pairs(q).max()


def test_the_diameter_of_points_on_a_circle_every_one_a_hull_vertex() -> None:
    a = np.linspace(0.0, 2.0 * np.pi, 2001)[:-1]
    q = np.stack([np.cos(a), np.sin(a)], axis=1) * 5.0
    assert metrics.diameter_squared(q) == all_pairs(q).max()


def test_the_batch_law_with_a_leader_avoiding_equals_the_agents_scan(
    rng: np.random.Generator,
) -> None:
    """swarm_command takes the leader's scan from the cell list's pairs: the offsets are the
    bodies within d in ascending index, as world.sensing's grid serves them."""
    from swarm.goals import GoalPlan, leader_command
    from world.sensing import SpatialGrid

    sc = parse_scenario(
        {
            "name": "lead",
            "seed": 3,
            "graph": {"kind": "ring"},
            "agents": {"count": 30, "random": {"box": [-1.5, 1.5], "min_separation": 0.2}},
            "potential": {"kind": "log_barrier", "d": 0.6, "k": 0.02},
            "leader": {"id": 4, "mode": "goal", "goal": [3.0, 0.0], "avoid": True},
            "run": {"dt": 0.01, "duration": 1.0, "max_speed": 0.0},
        }
    )
    assert sc.leader is not None
    plan = GoalPlan.from_leader(sc.leader)
    u, _ = swarm_command(sc, sc.positions, plan)
    want = leader_command(
        plan, sc.positions[4], SpatialGrid(sc.positions, 0.6).offsets(4), sc.potential, avoid=True
    )
    np.testing.assert_array_equal(u[4], want)


def test_a_start_collision_among_many_agents_names_the_closest_pair() -> None:
    n = 400
    side = int(np.ceil(np.sqrt(n)))
    q = np.array([[x * 0.5, y * 0.5] for x in range(side) for y in range(side)][:n])
    q[123] = q[321] + [0.01, 0.0]  # 0.01 m apart
    q[50] = q[51] + [0.03, 0.0]  # also too close, but farther
    data = {
        "name": "many",
        "graph": {"kind": "ring"},
        "agents": {"positions": q.tolist()},
        "potential": {"kind": "log_barrier", "d": 0.4, "k": 0.02},
        "run": {"dt": 0.01, "duration": 1.0},
        "checks": {"min_distance": 0.05},
    }
    with pytest.raises(
        ScenarioError,
        match=r"agents 123 and 321 collide at the start "
        r"\(0\.01 m apart",
    ):
        parse_scenario(data, "many.toml")
    q[123] = q[321]  # coincident
    data["agents"] = {"positions": q.tolist()}
    with pytest.raises(ScenarioError, match=r"agents 123 and 321 collide .*\(0 m apart"):
        parse_scenario(data, "many.toml")


@pytest.mark.parametrize("kinematics", ["single_integrator", "unicycle"])
def test_the_batch_simulators_own_metrics_equal_the_reports_search(kinematics: str) -> None:
    """Past ALL_PAIRS_MAX agents simulate() keeps each tick's minimum distance and V from its
    own search for the pairs within d; they are exactly what the report would compute."""
    from observer.report import Series
    from world.sim import simulate

    n = metrics.ALL_PAIRS_MAX + 72
    sc = parse_scenario(
        {
            "name": "many",
            "seed": 2,
            "kinematics": kinematics,
            "graph": {"kind": "ring"},
            "agents": {"count": n, "random": {"box": [-4.0, 4.0], "min_separation": 0.3}},
            "potential": {"kind": "log_barrier", "d": 0.6, "k": 0.02},
            "run": {"dt": 0.01, "duration": 0.05, "max_speed": 1.0},
        }
    )
    traj = simulate(sc)
    assert len(traj.dmin) == len(traj.v) == traj.ticks
    dmin, v = metrics.distance_and_lyapunov_series(traj.q, sc.edges, sc.potential)
    np.testing.assert_array_equal(traj.dmin, dmin)
    np.testing.assert_array_equal(traj.v, v)
    series = Series.of(sc, traj)
    assert series.dmin is traj.dmin
