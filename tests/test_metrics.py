"""The paper's quantities of a configuration: distances, centre, V, bound (9), stiffness."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarm import graph, metrics
from swarm.potentials import Potential
from swarm.scenario import load_scenario

FIG1 = Path(__file__).resolve().parents[1] / "scenarios" / "fig1.toml"
LOG = Potential("log_barrier", 1.0, 0.05)
PAPER_SCALE = Potential("paper", float(np.sqrt(1e-5)), 1.0)

# a 3-4-5 triangle plus a far point: pair distances 5, 10, √65
Q = np.array([[0.0, 0.0], [3.0, 4.0], [10.0, 0.0]])


def test_metrics_pair_betas_by_hand() -> None:
    assert metrics.pair_betas(Q).tolist() == [25.0, 100.0, 65.0]  # (0,1), (0,2), (1,2)


def test_metrics_min_pair_distance_by_hand() -> None:
    assert metrics.min_pair_distance(Q) == 5.0
    assert metrics.min_pair_distance(np.array([[1.0, 1.0], [1.0, 1.0], [9.0, 9.0]])) == 0.0


def test_metrics_beta_max_by_hand() -> None:
    assert metrics.beta_max(Q) == 100.0
    assert metrics.beta_max(Q[:1]) == 0.0
    assert metrics.beta_max(np.array([[-1.0, 0.0], [1.0, 0.0]])) == 4.0


def test_metrics_center_by_hand() -> None:
    np.testing.assert_allclose(metrics.center(Q), [13.0 / 3.0, 4.0 / 3.0], rtol=1e-15)
    assert metrics.center(Q).shape == (2,)


def test_metrics_max_speed_by_hand() -> None:
    assert metrics.max_speed(np.array([[3.0, 4.0], [0.0, -1.0]])) == 5.0
    assert metrics.max_speed(np.zeros((0, 2))) == 0.0


def _lyapunov_brute(q: np.ndarray, edges: np.ndarray, p: Potential) -> float:
    n = len(q)
    total = 0.0
    for i, j in edges.tolist():
        total += float(np.sum((q[i] - q[j]) ** 2))
    for i in range(n):
        for j in range(n):
            if i != j:
                total += float(p.value(np.array(np.sum((q[i] - q[j]) ** 2))))
    return total


@pytest.mark.parametrize(
    "potential", [LOG, Potential("paper", 1.0, 1.0)], ids=["log_barrier", "paper"]
)
def test_metrics_lyapunov_equals_brute_force(
    potential: Potential, rng: np.random.Generator
) -> None:
    repulsive = 0
    for _ in range(20):
        n = int(rng.integers(2, 15))
        q = rng.uniform(-1.5, 1.5, size=(n, 2))
        edges = graph.random_graph(n, 0.4, rng, connected=False)
        expected = _lyapunov_brute(q, edges, potential)
        assert metrics.lyapunov(q, edges, potential) == pytest.approx(expected, rel=1e-12)
        repulsive += int(np.any(potential.value(metrics.pair_betas(q)) > 0))
    assert repulsive > 0


def test_metrics_lyapunov_by_hand() -> None:
    # two agents 0.5 m apart, linked: β = 0.25, V(β) = 0.05 (ln 4 + 0.25 − 1)
    q = np.array([[0.0, 0.0], [0.5, 0.0]])
    expected = 0.25 + 2.0 * 0.05 * (np.log(4.0) - 0.75)
    assert metrics.lyapunov(q, graph.path(2), LOG) == pytest.approx(expected, rel=1e-14)
    assert metrics.lyapunov(q, np.zeros((0, 2), np.intp), LOG) == pytest.approx(
        expected - 0.25, rel=1e-14
    )


@pytest.mark.parametrize(
    ("rho_bar", "n", "expected"), [(0.05, 9, 57.6), (1.0, 2, 4.0), (0.5, 3, 12.0), (2.0, 1, 0.0)]
)
def test_metrics_size_bound_formula(rho_bar: float, n: int, expected: float) -> None:
    assert metrics.size_bound(rho_bar, n) == pytest.approx(expected, rel=1e-15)
    assert metrics.size_bound(rho_bar, n) == pytest.approx(2 * rho_bar * n * (n - 1) ** 2)


def test_metrics_stiffness_log_barrier_by_hand() -> None:
    # no links: only the pair term. 1 + 2ρ(β*) = 0 ⇒ 1/β* = 1/d² + 1/(2k) = 11;
    # rate 8 |ρ'(β*)| β* = 8 k / β* = 4.4 [1/s]
    no_links = np.zeros((0, 2), np.intp)
    q = np.zeros((3, 2))
    assert metrics.stiffness(LOG, q, no_links) == pytest.approx(4.4, rel=1e-6)
    # a star of 9: the Laplacian's 2 · max degree = 16 dominates
    assert metrics.stiffness(LOG, np.zeros((9, 2)), graph.star(9)) == pytest.approx(16.0)


def test_metrics_stiffness_paper_scale_exceeds_fig1() -> None:
    fig1 = load_scenario(FIG1)
    dt = 0.01
    fig1_stiffness = metrics.stiffness(fig1.potential, fig1.positions, fig1.edges)
    paper_stiffness = metrics.stiffness(PAPER_SCALE, fig1.positions * 1e-3, fig1.edges)
    assert dt * fig1_stiffness < 2.0, "fig1 is stable at its own dt"
    assert paper_stiffness > 1e3 * fig1_stiffness
    assert dt * paper_stiffness > 1.0
    assert 1e6 < paper_stiffness < 1e7  # scenarios/fig1.toml: eigenvalues of order −5.7e6 1/s


@pytest.mark.parametrize("potential", [LOG, PAPER_SCALE], ids=["log_barrier", "paper"])
def test_metrics_series_equal_the_per_configuration_values(
    potential: Potential, rng: np.random.Generator
) -> None:
    edges = graph.ring(7)
    qs = rng.uniform(-1.0, 1.0, (5, 7, 2)) * potential.d * 3
    qs[2, 3] = qs[2, 4] + potential.d * 1e-3  # one close pair: repulsion counts
    np.testing.assert_allclose(
        metrics.min_pair_distance_series(qs), [metrics.min_pair_distance(q) for q in qs], rtol=1e-15
    )
    np.testing.assert_allclose(
        metrics.lyapunov_series(qs, edges, potential),
        [metrics.lyapunov(q, edges, potential) for q in qs],
        rtol=1e-12,
    )
    assert metrics.lyapunov_series(qs, np.zeros((0, 2), np.intp), potential).shape == (5,)
