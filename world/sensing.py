"""Range sensing through a uniform grid of cell size d: each query looks at the 3 × 3 cells
around the agent, so its cost depends on the local density, not on N."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from swarm.pairs import ordered_pairs

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]


class SpatialGrid:
    """A snapshot of the swarm's positions q (N, 2) [m], indexed by cells of size d [m]."""

    def __init__(self, q: FloatArray, d: float) -> None:
        self.q, self.d, self._d2 = q, d, d * d
        # Cells a hair larger than d: with cells of exactly d, rounding in q / d can put two
        # bodies exactly d apart two cells apart (x = -1e-17 and x = 1.0 with d = 1), outside
        # the 3 x 3 search. The margin keeps the search exact while |q| / d < 1e6.
        cells = np.floor(q / (d * (1.0 + 1e-9))).astype(np.int64)
        self._cell_of = [tuple(c) for c in cells.tolist()]
        self._members: dict[tuple[int, int], list[int]] = {}
        for i, c in enumerate(self._cell_of):
            self._members.setdefault(c, []).append(i)
        # Queries in plain floats: a cell holds a handful of bodies, and numpy's cost per call
        # (six calls a query) outweighs the arithmetic (BENCHMARKS.md, "plain floats on the
        # tick's path").
        self._pts: list[list[float]] = q.tolist()

    def _candidates(self, i: int) -> list[int]:
        cx, cy = self._cell_of[i]
        out: list[int] = []
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                out.extend(self._members.get((cx + dx, cy + dy), ()))
        return out

    def _near(self, i: int) -> tuple[list[int], list[tuple[float, float]]]:
        """(j, and q_j − q_i) of every j ≠ i within d, ascending j."""
        xi, yi = self._pts[i]
        near: list[int] = []
        rows: list[tuple[float, float]] = []
        for j in sorted(self._candidates(i)):
            x, y = self._pts[j]
            dx, dy = x - xi, y - yi
            if j != i and dx * dx + dy * dy <= self._d2:
                near.append(j)
                rows.append((dx, dy))
        return near, rows

    def near(self, i: int) -> IntArray:
        """Indices j ≠ i with ‖q_j − q_i‖ ≤ d, ascending."""
        return np.array(self._near(i)[0], dtype=np.intp)

    def offsets(self, i: int) -> FloatArray:
        """The scan of agent i: offsets q_j − q_i (S, 2) [m] of every body within d, ordered
        by index (anonymous: no ids leave the world)."""
        return np.array(self._near(i)[1], dtype=np.float64).reshape(-1, 2)

    def offset_rows(self, i: int) -> list[tuple[float, float]]:
        """:meth:`offsets` as (x, y) rows, for a message."""
        return self._near(i)[1]

    def pairs(self) -> IntArray:
        """Every ordered pair (i, j), i ≠ j, within d, (P, 2), sorted by i then j."""
        return ordered_pairs(self.q, self.d)
