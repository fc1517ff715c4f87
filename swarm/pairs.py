"""Every pair of bodies within a distance, in O(N) expected for bounded density: a cell list
in numpy (cells a hair over r, each cell against itself and four of its neighbours), with no
Python loop over the bodies. What the batch simulator steps with and what the metrics of a
10⁴- or 10⁵-agent run (V, the minimum distance, the residual) are computed from.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["close_pairs", "min_distance", "ordered_pairs"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

# Cells a hair larger than r: with cells of exactly r, rounding in q / r can put two bodies
# exactly r apart two cells apart, outside the search (see world.sensing.SpatialGrid).
_CELL_MARGIN = 1.0 + 1e-9
# Each cell against itself and the cells at these offsets: every adjacent pair of cells once.
_HALF = ((0, 0), (1, -1), (1, 0), (1, 1), (0, 1))


def _candidates(q: FloatArray, r: float) -> tuple[IntArray, IntArray]:
    """(a, b), a < b, of every pair in the same or adjacent cells of size r: a superset of
    the pairs within r, each once."""
    n = len(q)
    cell = np.floor(q / (r * _CELL_MARGIN)).astype(np.int64)
    cell -= cell.min(axis=0) - 1  # ≥ 1, so offsets of −1 stay ≥ 0
    width = int(cell[:, 1].max()) + 2
    key = cell[:, 0] * width + cell[:, 1]
    order = np.argsort(key)
    sorted_key = key[order]
    first = np.flatnonzero(np.diff(sorted_key)) + 1
    start = np.concatenate([[0], first])
    count = np.diff(np.concatenate([start, [n]]))
    keys = sorted_key[start]
    aa: list[IntArray] = []
    bb: list[IntArray] = []
    for dx, dy in _HALF:
        other = keys + (dx * width + dy)
        at = np.minimum(np.searchsorted(keys, other), len(keys) - 1)
        hit = np.flatnonzero(keys[at] == other)
        a_start, a_count = start[hit], count[hit]
        b_start, b_count = start[at[hit]], count[at[hit]]
        if dx == 0 and dy == 0:
            many = a_count > 1  # a cell against itself: pairs inside
            a_start, a_count = a_start[many], a_count[many]
            b_start, b_count = b_start[many], b_count[many]
        size = a_count * b_count
        total = int(size.sum())
        if total == 0:
            continue
        group = np.repeat(np.arange(len(size)), size)
        within = np.arange(total) - np.repeat(np.cumsum(size) - size, size)
        bc = b_count[group]
        a = order[a_start[group] + within // bc]
        b = order[b_start[group] + within % bc]
        if dx == 0 and dy == 0:
            keep = a < b  # each pair once
            a, b = a[keep], b[keep]
        aa.append(np.minimum(a, b))
        bb.append(np.maximum(a, b))
    if not aa:
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    return np.concatenate(aa), np.concatenate(bb)


def _within(q: FloatArray, r: float) -> tuple[IntArray, IntArray, FloatArray]:
    """(a, b, β) of every unordered pair a < b within r, in the cell list's order."""
    if len(q) < 2 or not r > 0:
        return np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0)
    a, b = _candidates(q, r)
    off = q[b] - q[a]
    beta = np.einsum("ij,ij->i", off, off)
    near = beta <= r * r
    return a[near], b[near], beta[near]


def close_pairs(q: FloatArray, r: float) -> tuple[IntArray, IntArray, FloatArray]:
    """Every unordered pair i < j with ‖q_i − q_j‖ ≤ r, positions q (N, 2) [m].

    Returns (i, j, β) with β = ‖q_i − q_j‖² [m²], sorted by i then j (so a sum over them does
    not depend on the cells' layout).
    """
    n = len(q)
    a, b, _ = _within(q, r)
    key = np.sort(a * n + b)  # i then j, in one sort of one key
    i, j = (key // n).astype(np.intp), (key % n).astype(np.intp)
    off = q[j] - q[i]
    return i, j, np.einsum("ij,ij->i", off, off)


def ordered_pairs(q: FloatArray, r: float) -> IntArray:
    """Every ordered pair (i, j), i ≠ j, within r, (P, 2), sorted by i then j: both orders of
    each close pair, as the law (5) sums them."""
    n = len(q)
    a, b, _ = _within(q, r)
    key = np.sort(np.concatenate([a * n + b, b * n + a]))
    return np.stack([key // n, key % n], axis=1).astype(np.intp)


def min_distance(q: FloatArray, r: float) -> float:
    """min_{i<j} ‖q_i − q_j‖ [m], exactly, looking first within r and widening the search
    (r doubled) until a pair is found: O(N) expected when some pair is within r. inf for
    fewer than two bodies."""
    if len(q) < 2:
        return float("inf")
    # past the minimum distance m the search stops, at a radius under 2 m: a cell then holds
    # a bounded number of bodies (they are m apart), so each try is O(N)
    radius = r if r > 0 else 1.0
    while True:
        beta = _within(q, radius)[2]  # (the minimum needs no order)
        if len(beta):
            return float(np.sqrt(beta.min()))
        radius *= 2.0
