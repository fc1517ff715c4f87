"""Communication graphs: generators, connectivity, Laplacian, components."""

from __future__ import annotations

import numpy as np
import pytest

from swarm import graph


def _valid(n: int, edges: np.ndarray) -> None:
    """Edges (E, 2) normalized: i < j, in range, unique, sorted."""
    assert edges.ndim == 2
    assert edges.shape[1] == 2
    if len(edges):
        assert np.all(edges[:, 0] < edges[:, 1])
        assert edges.min() >= 0
        assert edges.max() < n
        assert len({tuple(e) for e in edges.tolist()}) == len(edges)
        assert edges.tolist() == sorted(edges.tolist())


@pytest.mark.parametrize("n", [2, 3, 4, 9, 17])
def test_graph_generators_sizes_and_connectivity(n: int) -> None:
    for build, size in [
        (graph.path, n - 1),
        (graph.ring, n if n >= 3 else n - 1),
        (graph.star, n - 1),
        (graph.complete, n * (n - 1) // 2),
    ]:
        edges = build(n)
        _valid(n, edges)
        assert len(edges) == size, build.__name__
        assert graph.is_connected(n, edges), build.__name__


def test_graph_generators_shapes() -> None:
    assert graph.path(4).tolist() == [[0, 1], [1, 2], [2, 3]]
    assert graph.ring(4).tolist() == [[0, 1], [0, 3], [1, 2], [2, 3]]
    assert graph.star(4, centre=2).tolist() == [[0, 2], [1, 2], [2, 3]]
    assert [len(x) for x in graph.neighbours(5, graph.star(5))] == [4, 1, 1, 1, 1]
    assert all(len(x) == 2 for x in graph.neighbours(6, graph.ring(6)))
    assert graph.neighbours(4, graph.path(4)) == [[1], [0, 2], [1, 3], [2]]


def test_graph_single_agent_has_no_edges() -> None:
    for build in (graph.path, graph.ring, graph.star, graph.complete):
        assert build(1).shape == (0, 2)
    assert graph.is_connected(1, graph.path(1))


def test_graph_normalize_sorts_and_deduplicates() -> None:
    edges = graph.normalize([(2, 1), (1, 2), (0, 3), (3, 0), (0, 1)])
    assert edges.tolist() == [[0, 1], [0, 3], [1, 2]]
    assert graph.normalize([]).shape == (0, 2)


@pytest.mark.parametrize("n", [2, 5, 10, 30])
@pytest.mark.parametrize("p", [0.15, 0.5, 1.0])
def test_graph_random_connected(n: int, p: float, rng: np.random.Generator) -> None:
    edges = graph.random_graph(n, p, rng)
    _valid(n, edges)
    assert graph.is_connected(n, edges)
    if p == 1.0:
        assert len(edges) == n * (n - 1) // 2


def test_graph_random_reproducible_with_seed() -> None:
    a = graph.random_graph(20, 0.2, np.random.default_rng(7))
    b = graph.random_graph(20, 0.2, np.random.default_rng(7))
    c = graph.random_graph(20, 0.2, np.random.default_rng(8))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_graph_random_unconnected_allowed_and_failure_raises() -> None:
    edges = graph.random_graph(30, 0.01, np.random.default_rng(0), connected=False)
    assert not graph.is_connected(30, edges)
    with pytest.raises(ValueError, match="no connected"):
        graph.random_graph(30, 0.01, np.random.default_rng(0), attempts=5)


def _zero_eigenvalues(lap: np.ndarray) -> int:
    return int(np.sum(np.abs(np.linalg.eigvalsh(lap)) < 1e-9))


@pytest.mark.parametrize(
    "case", ["path", "ring", "star", "complete", "random", "split", "isolated"]
)
def test_graph_laplacian_properties(case: str, rng: np.random.Generator) -> None:
    n = 8
    edges = {
        "path": graph.path(n),
        "ring": graph.ring(n),
        "star": graph.star(n),
        "complete": graph.complete(n),
        "random": graph.random_graph(n, 0.3, rng, connected=False),
        "split": graph.normalize([(0, 1), (1, 2), (2, 3), (4, 5), (5, 6), (6, 7)]),
        "isolated": graph.normalize([(0, 1)]),
    }[case]
    lap = graph.laplacian(n, edges)
    assert lap.shape == (n, n)
    np.testing.assert_array_equal(lap.sum(axis=1), np.zeros(n))
    np.testing.assert_array_equal(lap, lap.T)
    assert np.linalg.eigvalsh(lap).min() >= -1e-12
    assert np.array_equal(np.diag(lap), np.bincount(edges.ravel(), minlength=n))
    assert _zero_eigenvalues(lap) == len(graph.components(n, edges))


def test_graph_laplacian_by_hand() -> None:
    lap = graph.laplacian(3, graph.path(3))
    assert lap.tolist() == [[1.0, -1.0, 0.0], [-1.0, 2.0, -1.0], [0.0, -1.0, 1.0]]


def test_graph_components_two_components() -> None:
    edges = graph.normalize([(0, 3), (3, 5), (1, 2), (2, 4), (4, 6)])
    assert graph.components(7, edges) == [[0, 3, 5], [1, 2, 4, 6]]
    assert not graph.is_connected(7, edges)
    assert graph.components(7, np.zeros((0, 2), np.intp)) == [[i] for i in range(7)]
