"""The leader's goals: a plan of waypoints (each held until reached, then the next), run-time
replacement, and the leader's command, law (11), shared by the leader process and the batch
simulator so both give the same numbers."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from swarm import control, msgs
from swarm.errors import Rejected
from swarm.potentials import Potential
from swarm.scenario import Leader

__all__ = ["GoalPlan", "check_goal", "leader_command"]

FloatArray = npt.NDArray[np.float64]


@dataclass
class GoalPlan:
    """Waypoints [m] with one arrival radius ε [m]; ``index`` is the goal being held.

    A stationary leader has no waypoints (law: u = 0 throughout, section IV-D).
    """

    waypoints: list[tuple[float, float]]
    epsilon: float
    index: int = 0
    reached: list[bool] = field(default_factory=list)

    @classmethod
    def from_leader(cls, leader: Leader) -> GoalPlan:
        if leader.mode == "stationary":
            return cls([], leader.epsilon)
        points = list(leader.waypoints) or ([leader.goal] if leader.goal is not None else [])
        return cls(points, leader.epsilon)

    @property
    def goal(self) -> FloatArray | None:
        """The goal held now (2,), or None for a stationary leader."""
        if not self.waypoints:
            return None
        return np.asarray(self.waypoints[self.index], dtype=np.float64)

    def advance(self, q: FloatArray) -> bool:
        """Move to the next waypoint once within ε of the current one (the last is held).
        Returns whether the goal changed."""
        goal = self.goal
        if goal is None or self.index + 1 >= len(self.waypoints):
            return False
        if float(np.hypot(*(q - goal))) < self.epsilon:
            self.index += 1
            return True
        return False

    def replace(self, goal: tuple[float, float], epsilon: float) -> None:
        """A run-time goal: it replaces the whole plan."""
        self.waypoints, self.epsilon, self.index = [goal], epsilon, 0


def check_goal(msg: msgs.Goal) -> msgs.Goal:
    """Refuse a goal whose epsilon is not positive (the codec has refused non-finite ones).

    Raises:
        Rejected: ``bad_goal``.
    """
    if not (math.isfinite(msg.epsilon) and msg.epsilon > 0):
        raise Rejected("bad_goal", f"epsilon must be > 0, got {msg.epsilon}")
    return msg


def leader_command(
    plan: GoalPlan, q: FloatArray, offsets: control.Rows, potential: Potential, *, avoid: bool
) -> FloatArray:
    """The leader's u (2,) [m/s] before saturation: law (11) toward the plan's goal (after
    advancing it), plus with ``avoid`` the repulsive term of law (5) so the leader cannot drive
    into a follower. Stationary: 0."""
    plan.advance(q)
    goal = plan.goal
    if goal is None:
        return np.zeros(2)
    u = control.leader(q, goal, plan.epsilon)
    if avoid:
        u = u + control.repulsion(offsets, potential)
    return np.asarray(u, dtype=np.float64)
