"""Static communication graphs (undirected): edges, generators, connectivity, Laplacian.

Edges are an ``(E, 2)`` int array with ``i < j`` in each row, sorted, each link once.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import numpy.typing as npt

__all__ = [
    "IntArray",
    "complete",
    "components",
    "is_connected",
    "laplacian",
    "neighbours",
    "normalize",
    "path",
    "random_graph",
    "ring",
    "star",
]

IntArray = npt.NDArray[np.intp]


def normalize(edges: Iterable[tuple[int, int]] | IntArray) -> IntArray:
    """Sorted, de-duplicated (E, 2) edges with i < j in every row."""
    arr = np.asarray(
        list(map(tuple, edges)) if not isinstance(edges, np.ndarray) else edges, dtype=np.intp
    ).reshape(-1, 2)
    arr = np.sort(arr, axis=1)
    if len(arr) == 0:
        return arr
    return np.unique(arr, axis=0)


def path(n: int) -> IntArray:
    """0 – 1 – … – n−1."""
    return normalize([(i, i + 1) for i in range(n - 1)])


def ring(n: int) -> IntArray:
    """A path closed into a cycle (n ≥ 3)."""
    return normalize([(i, (i + 1) % n) for i in range(n)] if n >= 3 else path(n))


def star(n: int, centre: int = 0) -> IntArray:
    """Every agent linked to ``centre``."""
    return normalize([(centre, i) for i in range(n) if i != centre])


def complete(n: int) -> IntArray:
    """Every pair linked."""
    return normalize([(i, j) for i in range(n) for j in range(i + 1, n)])


def random_graph(
    n: int, p: float, rng: np.random.Generator, *, connected: bool = True, attempts: int = 1000
) -> IntArray:
    """An Erdős–Rényi G(n, p) graph; with ``connected``, redrawn until it is connected.

    Raises:
        ValueError: no connected draw within ``attempts``.
    """
    iu, ju = np.triu_indices(n, k=1)
    for _ in range(attempts):
        keep = rng.random(len(iu)) < p
        edges = normalize(np.stack([iu[keep], ju[keep]], axis=1))
        if not connected or is_connected(n, edges):
            return edges
    raise ValueError(f"no connected G({n}, {p}) in {attempts} draws; raise p")


def neighbours(n: int, edges: IntArray) -> list[list[int]]:
    """N_i for every agent, sorted."""
    out: list[list[int]] = [[] for _ in range(n)]
    for i, j in edges.tolist():
        out[i].append(j)
        out[j].append(i)
    return [sorted(x) for x in out]


def laplacian(n: int, edges: IntArray) -> npt.NDArray[np.float64]:
    """L = Δ − A, (n, n)."""
    lap = np.zeros((n, n))
    for i, j in edges.tolist():
        lap[i, j] -= 1.0
        lap[j, i] -= 1.0
        lap[i, i] += 1.0
        lap[j, j] += 1.0
    return lap


def components(n: int, edges: IntArray) -> list[list[int]]:
    """Connected components, each sorted, ordered by smallest member."""
    parent = list(range(n))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for i, j in edges.tolist():
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return sorted(groups.values(), key=lambda g: g[0])


def is_connected(n: int, edges: IntArray) -> bool:
    return len(components(n, edges)) == 1
