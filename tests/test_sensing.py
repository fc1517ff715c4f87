"""Range sensing (grid against brute force), the plant step, and the batch simulator on fig1."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarm import metrics
from swarm.scenario import load_scenario
from world.kinematics import single_integrator_step
from world.sensing import SpatialGrid
from world.sim import simulate, swarm_command

FIG1 = Path(__file__).resolve().parents[1] / "scenarios" / "fig1.toml"


def _near_brute(q: np.ndarray, i: int, d: float) -> list[int]:
    """All j ≠ i with ‖q_j − q_i‖ ≤ d, computed as the grid does (offset, then β ≤ d²)."""
    off = q - q[i]
    beta = np.einsum("ij,ij->i", off, off)
    return [j for j in range(len(q)) if j != i and beta[j] <= d * d]


def _check_grid(q: np.ndarray, d: float) -> int:
    """Compares near, offsets and pairs with brute force; returns the number of pairs."""
    grid = SpatialGrid(q, d)
    expected_pairs = set()
    for i in range(len(q)):
        expected = _near_brute(q, i, d)
        assert grid.near(i).tolist() == expected, f"agent {i}"
        offsets = grid.offsets(i)
        assert offsets.shape == (len(expected), 2)
        assert np.array_equal(offsets, q[expected] - q[i])
        expected_pairs |= {(i, j) for j in expected}
    pairs = grid.pairs()
    assert pairs.shape == (len(expected_pairs), 2)
    assert {tuple(p) for p in pairs.tolist()} == expected_pairs
    return len(expected_pairs)


@pytest.mark.parametrize("d", [1.0, 0.3, 2.5, float(np.sqrt(1e-5))])
def test_spatial_grid_matches_brute_force_random(d: float, rng: np.random.Generator) -> None:
    total = 0
    for _ in range(30):
        n = int(rng.integers(1, 60))
        centre = rng.uniform(-20.0, 20.0, size=2) * d  # negative coordinates too
        q = centre + rng.uniform(-3.0, 3.0, size=(n, 2)) * d
        total += _check_grid(q, d)
    assert total > 0


@pytest.mark.parametrize("d", [1.0, 0.1, 0.3, 0.7])
def test_spatial_grid_matches_brute_force_on_cell_borders(
    d: float, rng: np.random.Generator
) -> None:
    # integer multiples of d put points on cell borders and pairs exactly d apart
    total = 0
    for _ in range(30):
        n = int(rng.integers(2, 40))
        q = rng.integers(-4, 4, size=(n, 2)).astype(np.float64) * d
        q[rng.random(n) < 0.3] += np.array([0.5 * d, 0.0])
        total += _check_grid(q, d)
    assert total > 0


@pytest.mark.parametrize(
    ("q", "d", "expected"),
    [
        # exactly d apart across cells; -1e-17 / d rounds into cell −1, 1.0 into cell 1
        ([[-1e-17, 0.0], [1.0, 0.0]], 1.0, [[1], [0]]),
        ([[0.0, -1e-17], [0.0, 1.0]], 1.0, [[1], [0]]),
        ([[-1.5e-323, 0.0], [2.2330047246343403, 0.0]], 2.2330047246343403, [[1], [0]]),
        ([[-1e-300, 0.0], [0.1, 0.0]], 0.1, [[1], [0]]),
        ([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], 1.0, [[1], [0, 2], [1]]),
        ([[-1.0, -1.0], [-1.0, 0.0], [0.0, 0.0]], 1.0, [[1], [0, 2], [1]]),
        ([[0.0, 0.0], [np.nextafter(1.0, 2.0), 0.0]], 1.0, [[], []]),
        ([[0.5, 0.5], [0.5, 0.5]], 1.0, [[1], [0]]),  # coincident bodies see each other
    ],
    ids=["x-border", "y-border", "denormal", "tiny", "chain", "negative", "beyond", "coincident"],
)
def test_spatial_grid_border_cases(
    q: list[list[float]], d: float, expected: list[list[int]]
) -> None:
    arr = np.array(q)
    grid = SpatialGrid(arr, d)
    assert [grid.near(i).tolist() for i in range(len(arr))] == expected
    _check_grid(arr, d)


def test_spatial_grid_pairs_both_orders(rng: np.random.Generator) -> None:
    q = rng.uniform(-2.0, 2.0, size=(25, 2))
    pairs = {tuple(p) for p in SpatialGrid(q, 1.0).pairs().tolist()}
    assert pairs
    assert all((j, i) in pairs for i, j in pairs)
    assert all(i != j for i, j in pairs)


def test_spatial_grid_no_pairs() -> None:
    grid = SpatialGrid(np.array([[0.0, 0.0], [5.0, 5.0]]), 1.0)
    assert grid.pairs().shape == (0, 2)
    assert grid.offsets(0).shape == (0, 2)
    assert grid.near(1).tolist() == []


def test_single_integrator_step_by_hand() -> None:
    q = np.array([[0.0, 0.0], [1.0, 1.0]])
    u = np.array([[1.0, -2.0], [0.0, 0.5]])
    np.testing.assert_allclose(
        single_integrator_step(q, u, 0.1, 0.0), [[0.1, -0.2], [1.0, 1.05]], rtol=0, atol=1e-15
    )
    assert np.array_equal(q, [[0.0, 0.0], [1.0, 1.0]]), "the input is not modified"


def test_single_integrator_step_saturates() -> None:
    q = np.zeros((2, 2))
    u = np.array([[3.0, 4.0], [0.3, 0.4]])  # 5 m/s and 0.5 m/s
    out = single_integrator_step(q, u, 0.5, 1.0)
    np.testing.assert_allclose(out, [[0.3, 0.4], [0.15, 0.2]], rtol=0, atol=1e-15)


@pytest.fixture(scope="module")
def fig1_run():  # type: ignore[no-untyped-def]
    scenario = load_scenario(FIG1)
    return scenario, simulate(scenario)


def test_simulate_fig1_shapes(fig1_run) -> None:  # type: ignore[no-untyped-def]
    scenario, traj = fig1_run
    k = scenario.run.ticks
    assert traj.q.shape == (k + 1, scenario.n, 2)
    assert traj.u.shape == (k + 1, scenario.n, 2)
    assert traj.t[-1] == pytest.approx(scenario.run.duration)
    assert np.array_equal(traj.q[0], scenario.positions)
    assert np.all(np.isfinite(traj.q))


def test_simulate_fig1_steps_follow_the_law(fig1_run) -> None:  # type: ignore[no-untyped-def]
    scenario, traj = fig1_run
    for k in (0, 1, 100, scenario.run.ticks - 1):
        u, _ = swarm_command(scenario, traj.q[k])
        assert np.array_equal(traj.u[k], u)
        assert np.array_equal(
            traj.q[k + 1],
            single_integrator_step(traj.q[k], u, scenario.run.dt, scenario.run.max_speed),
        )


def test_simulate_fig1_centre_fixed(fig1_run) -> None:  # type: ignore[no-untyped-def]
    _, traj = fig1_run
    centres = traj.q.mean(axis=1)
    assert np.max(np.abs(centres - centres[0])) <= 1e-12


def test_simulate_fig1_lyapunov_non_increasing(fig1_run) -> None:  # type: ignore[no-untyped-def]
    scenario, traj = fig1_run
    v = np.array([metrics.lyapunov(q, scenario.edges, scenario.potential) for q in traj.q])
    assert np.all(np.diff(v) <= 1e-12 * v[0])
    assert v[-1] < 0.5 * v[0], "the swarm aggregates"


def test_simulate_fig1_collision_free_and_converged(fig1_run) -> None:  # type: ignore[no-untyped-def]
    scenario, traj = fig1_run
    dmin = min(metrics.min_pair_distance(q) for q in traj.q)
    assert dmin > 0.0
    assert dmin > scenario.checks.min_distance
    assert metrics.max_speed(traj.u[-1]) < scenario.checks.converged_speed
    assert not traj.saturated.any()
