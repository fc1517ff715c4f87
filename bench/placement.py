"""Random placement (``[agents] count = N, random = {box, min_separation}``): the grid of
``swarm.scenario.place_apart`` against the all-pairs check it replaced, interleaved.

    python bench/placement.py [--rounds 3]

The scale scenario's placement (``_common.SCALE_SCENARIO``): box [-b, b] with b = 0.5 √N,
min_separation 0.3 m, seed 1. The all-pairs check runs up to N = 1000 (it is quadratic); both
must give the same positions.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, median, table

from swarm.scenario import place_apart


def all_pairs(
    count: int, box: tuple[float, float], sep: float, rng: np.random.Generator
) -> np.ndarray | None:
    placed: list[np.ndarray] = []
    for _ in range(200 * count):
        p = rng.uniform(box[0], box[1], size=2)
        if all(np.hypot(*(p - o)) >= sep for o in placed):
            placed.append(p)
            if len(placed) == count:
                return np.asarray(placed)
    return None


def timed(fn, n: int) -> tuple[float, np.ndarray | None]:  # type: ignore[no-untyped-def]
    b = 0.5 * n**0.5
    t0 = time.perf_counter()
    out = fn(n, (-b, b), 0.3, np.random.default_rng(1))
    return time.perf_counter() - t0, out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    print("machine:", machine())
    rows = []
    for n in (100, 1000, 10_000, 100_000):
        grid, old = [], []
        same = True
        for _ in range(args.rounds):  # interleaved
            tg, a = timed(place_apart, n)
            grid.append(tg)
            if n <= 1000:
                to, o = timed(all_pairs, n)
                old.append(to)
                same = same and a is not None and o is not None and np.array_equal(a, o)
        g = median(grid)
        o = median(old) if old else float("nan")
        rows.append(
            [
                n,
                f"{g * 1e3:.1f}",
                f"{o * 1e3:.0f}" if old else "-",
                f"{o / g:.0f}" if old else "-",
                "y" if same and old else "-",
            ]
        )
    print(
        table(
            ["N", "grid [ms], median", "all pairs [ms]", "all pairs ÷ grid", "same positions"], rows
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
