"""Law (5), per agent and vectorized, and saturation (README "Control maths")."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarm import graph
from swarm.control import saturate, saturate_all, single_integrator, single_integrator_swarm
from swarm.potentials import Potential
from world.sensing import SpatialGrid

LOG = Potential("log_barrier", 1.0, 0.05)
PAPER = Potential("paper", 1.0, 1.0)

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


def _random_case(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """q (N, 2) with N in 2..30 in a box dense enough for sensing pairs, and a connected
    random graph on it."""
    n = int(rng.integers(2, 31))
    side = max(1.0, np.sqrt(n) * 0.6)
    q = rng.uniform(-side, side, size=(n, 2))
    edges = graph.random_graph(n, float(rng.uniform(0.2, 0.9)), rng)
    assert graph.is_connected(n, edges)
    return q, edges


def _scale(u: np.ndarray) -> float:
    return max(1.0, float(np.abs(u).max()))


@pytest.mark.parametrize("potential", [LOG, PAPER], ids=["log_barrier", "paper"])
def test_single_integrator_matches_swarm(potential: Potential, rng: np.random.Generator) -> None:
    sensed = 0
    for _ in range(40):
        q, edges = _random_case(rng)
        n = len(q)
        grid = SpatialGrid(q, potential.d)
        u_all = single_integrator_swarm(q, edges, grid.pairs(), potential)
        nbrs = graph.neighbours(n, edges)
        u_each = np.array(
            [single_integrator(q[i], q[nbrs[i]], grid.offsets(i), potential) for i in range(n)]
        )
        assert u_all.shape == u_each.shape == (n, 2)
        assert np.max(np.abs(u_all - u_each)) <= 1e-12 * _scale(u_all)
        sensed += len(grid.pairs())
    assert sensed > 0, "the random cases must exercise repulsion"


def test_single_integrator_two_agents_by_hand() -> None:
    # β = 0.25, ρ = k (1/d² − 1/β) = 0.05 (1 − 4) = −0.15
    # u_0 = −2ρ (q_0 − q_1) − (q_0 − q_1) = 0.3 (−0.5, 0) + (0.5, 0) = (0.35, 0)
    q = np.array([[0.0, 0.0], [0.5, 0.0]])
    edges = np.array([[0, 1]], dtype=np.intp)
    pairs = np.array([[0, 1], [1, 0]], dtype=np.intp)
    expected = np.array([[0.35, 0.0], [-0.35, 0.0]])
    u = single_integrator_swarm(q, edges, pairs, LOG)
    np.testing.assert_allclose(u, expected, rtol=0, atol=1e-15)
    u0 = single_integrator(q[0], q[[1]], q[[1]] - q[0], LOG)
    np.testing.assert_allclose(u0, expected[0], rtol=0, atol=1e-15)


def test_single_integrator_three_agents_by_hand() -> None:
    # link 0 – 1 only (2 m apart, beyond d, no repulsion); 2 is sensed by 0 at β = 0.25
    # u_0 = −2ρ (q_0 − q_2) − (q_0 − q_1) = 0.3 (0, −0.5) + (2, 0) = (2, −0.15)
    # u_1 = −(q_1 − q_0) = (−2, 0); u_2 = −2ρ (q_2 − q_0) = 0.3 (0, 0.5) = (0, 0.15)
    q = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 0.5]])
    edges = np.array([[0, 1]], dtype=np.intp)
    pairs = SpatialGrid(q, LOG.d).pairs()
    assert sorted(map(tuple, pairs.tolist())) == [(0, 2), (2, 0)]
    expected = np.array([[2.0, -0.15], [-2.0, 0.0], [0.0, 0.15]])
    np.testing.assert_allclose(
        single_integrator_swarm(q, edges, pairs, LOG), expected, rtol=0, atol=1e-15
    )
    # agent 2 has no links: an empty (0, 2) neighbour array
    u2 = single_integrator(q[2], np.zeros((0, 2)), np.array([[0.0, -0.5]]), LOG)
    np.testing.assert_allclose(u2, expected[2], rtol=0, atol=1e-15)


def test_single_integrator_swarm_empty_sets_give_zero() -> None:
    q = np.array([[0.0, 0.0], [5.0, 0.0]])
    u = single_integrator_swarm(q, np.zeros((0, 2), np.intp), np.zeros((0, 2), np.intp), LOG)
    assert np.array_equal(u, np.zeros((2, 2)))


@pytest.mark.parametrize("potential", [LOG, PAPER], ids=["log_barrier", "paper"])
def test_single_integrator_swarm_fixes_centre(
    potential: Potential, rng: np.random.Generator
) -> None:
    # Lemma 3: Σ_i u_i = 0 (attraction and repulsion are both antisymmetric in i, j)
    for _ in range(40):
        q, edges = _random_case(rng)
        u = single_integrator_swarm(q, edges, SpatialGrid(q, potential.d).pairs(), potential)
        assert np.abs(u).sum() > 0
        assert np.all(np.abs(u.sum(axis=0)) <= 1e-12 * max(1.0, float(np.abs(u).sum())))


@given(ux=finite, uy=finite, max_speed=st.floats(1e-3, 1e3))
def test_saturate_keeps_direction_and_caps_norm(ux: float, uy: float, max_speed: float) -> None:
    u = np.array([ux, uy])
    out, scaled = saturate(u, max_speed)
    norm = float(np.sqrt(ux * ux + uy * uy))  # as saturate computes it
    out_norm = float(np.hypot(*out))
    assert out_norm <= max_speed * (1.0 + 1e-15)
    assert scaled == (norm > max_speed)
    if scaled:
        assert out_norm == pytest.approx(max_speed, rel=1e-12)
        # same direction: no cross component, positive projection
        assert abs(out[0] * uy - out[1] * ux) <= 1e-12 * norm * out_norm
        assert out[0] * ux + out[1] * uy > 0
    else:
        assert np.array_equal(out, u)


def test_saturate_by_hand() -> None:
    out, scaled = saturate(np.array([3.0, 4.0]), 1.0)
    assert scaled
    np.testing.assert_allclose(out, [0.6, 0.8], rtol=0, atol=1e-15)


@given(ux=finite, uy=finite)
def test_saturate_zero_means_none(ux: float, uy: float) -> None:
    u = np.array([ux, uy])
    out, scaled = saturate(u, 0.0)
    assert not scaled
    assert np.array_equal(out, u)
    out_all, sat_all = saturate_all(u[None, :], 0.0)
    assert not sat_all.any()
    assert np.array_equal(out_all, u[None, :])


@given(
    rows=st.lists(st.tuples(finite, finite), min_size=1, max_size=20),
    max_speed=st.sampled_from([0.0, 1e-3, 0.5, 1.0, 5.0, 100.0]),
)
def test_saturate_all_equals_saturate_row_by_row(
    rows: list[tuple[float, float]], max_speed: float
) -> None:
    u = np.array([*rows, (0.0, 0.0), (3.0, 4.0), (0.6, 0.8)])  # zero, 5 m/s, exactly 1 m/s
    out, sat = saturate_all(u, max_speed)
    assert out.shape == u.shape
    assert sat.shape == (len(u),)
    for i in range(len(u)):
        row, scaled = saturate(u[i], max_speed)
        assert np.array_equal(out[i], row), f"row {i} differs"
        assert bool(sat[i]) == scaled


def test_saturate_all_does_not_modify_input() -> None:
    u = np.array([[3.0, 4.0], [0.1, 0.0]])
    before = u.copy()
    out, sat = saturate_all(u, 1.0)
    assert np.array_equal(u, before)
    assert sat.tolist() == [True, False]
    np.testing.assert_allclose(out, [[0.6, 0.8], [0.1, 0.0]], rtol=0, atol=1e-15)
