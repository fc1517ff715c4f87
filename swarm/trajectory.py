"""A recorded run, as the batch simulator produces it and the observer assembles it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

__all__ = ["OVERLOAD_SHARE", "Trajectory"]

FloatArray = npt.NDArray[np.float64]

# A realtime run is overloaded when more than this share of its live robot-ticks were held for
# a late command, or of its ticks ran over a period late: a machine that holds the rate gives
# at least 99 % of robot-ticks a fresh command and keeps at least 99 % of ticks on time. The
# report judges the whole run by it, the world each second of it (its warning line).
OVERLOAD_SHARE = 0.01


@dataclass
class Trajectory:
    """t (K,) [s], q (K, N, 2) [m], theta (K, N) [rad], u (K, N, 2) the commands (vx, vy) or
    (v, ω), saturated (K, N), alive (K, N), edges (E, 2), leader id or −1, wall time [s];
    stale (K, N): the robot was held because its pose was too old (a bridge's robot);
    held (K, N): the world held the live robot for a late command (realtime: no fresh one,
    or one computed from odometry over ``max_lag`` ticks old); late (K,): how far behind its
    clock the world was at the tick [s]; filtered (K, N): the barrier filter changed the
    robot's command; guarded (K, N): the world's guard watched it (world.guard)."""

    t: FloatArray
    q: FloatArray
    theta: FloatArray
    u: FloatArray
    saturated: npt.NDArray[np.bool_]
    edges: npt.NDArray[np.intp]
    leader: int = -1
    wall_s: float = 0.0
    alive: npt.NDArray[np.bool_] = field(default_factory=lambda: np.zeros((0, 0), bool))
    kinematics: str = "single_integrator"
    stale: npt.NDArray[np.bool_] = field(default_factory=lambda: np.zeros((0, 0), bool))
    held: npt.NDArray[np.bool_] = field(default_factory=lambda: np.zeros((0, 0), bool))
    late: FloatArray = field(default_factory=lambda: np.zeros(0))
    filtered: npt.NDArray[np.bool_] = field(default_factory=lambda: np.zeros((0, 0), bool))
    guarded: npt.NDArray[np.bool_] = field(default_factory=lambda: np.zeros((0, 0), bool))
    # the minimum pair distance and V of each tick (K,), when the producer computed them on
    # the way (the batch simulator past metrics.ALL_PAIRS_MAX agents); empty otherwise
    dmin: FloatArray = field(default_factory=lambda: np.zeros(0))
    v: FloatArray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        if self.alive.size == 0:
            self.alive = np.ones(self.saturated.shape, dtype=bool)
        if self.stale.size == 0:
            self.stale = np.zeros(self.saturated.shape, dtype=bool)
        if self.held.size == 0:
            self.held = np.zeros(self.saturated.shape, dtype=bool)
        if self.late.size == 0:
            self.late = np.zeros(len(self.t))
        if self.filtered.size == 0:
            self.filtered = np.zeros(self.saturated.shape, dtype=bool)
        if self.guarded.size == 0:
            self.guarded = np.zeros(self.saturated.shape, dtype=bool)

    @property
    def ticks(self) -> int:
        return len(self.t)
