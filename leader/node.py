"""LeaderNode: the member that knows the goal, law (11), on zenoh.

Goals come from the scenario's ``[leader]`` table (a goal, or waypoints each held until
reached) and at run time from ``{ns}/leader/goal`` (``zswarm goal``), which replaces the plan.
A bad goal (undecodable, non-finite, epsilon not positive) is dropped, counted and logged; the
leader keeps its current goal.

Owns: the goal plan and law (11); the rest is :class:`swarm.member.MemberNode`'s. The plan is
touched only under the shell's lock (:meth:`LeaderNode.handle_extra` and the law both run
under it), so a run-time goal never lands halfway through a tick.
"""

from __future__ import annotations

import logging
from typing import Literal

import zenoh

from swarm import codec, keys, msgs
from swarm.errors import ScenarioError
from swarm.goals import GoalPlan, check_goal, leader_command
from swarm.laws import Law, Me
from swarm.member import MemberNode
from swarm.scenario import Scenario

log = logging.getLogger(__name__)


class LeaderNode(MemberNode):
    """The leader, member ``scenario.leader.agent_id``.

    Its law needs no neighbour poses; it needs the range scan only with ``avoid``.
    """

    def __init__(
        self,
        scenario: Scenario,
        session: zenoh.Session,
        mode: Literal["lockstep", "realtime"],
        *,
        stale_s: float = 0.5,
    ) -> None:
        if scenario.leader is None:
            raise ScenarioError(f"{scenario.source}: no [leader] table")
        self.spec = scenario.leader
        self.plan = GoalPlan.from_leader(self.spec)
        super().__init__(
            scenario.member(self.spec.agent_id),
            session,
            mode,
            law=_GoalLaw(self),
            neighbours=(),
            role="leader",
            uses_scan=self.spec.avoid,
            stale_s=stale_s,
        )
        log.info(
            "leader %d: %s",
            self.agent_id,
            "stationary"
            if self.plan.goal is None
            else f"goals {self.plan.waypoints}, epsilon {self.plan.epsilon}",
        )

    def subscribe(self, session: zenoh.Session) -> list[zenoh.Subscriber[None]]:
        return [session.declare_subscriber(keys.goal(self._ns), self._events.handler("goal"))]

    def handle_extra(self, kind: str, key: str, payload: bytes) -> None:
        if kind != "goal":
            return
        goal = check_goal(codec.decode(payload, msgs.Goal))  # Rejected: counted upstream
        if self.spec.mode == "stationary":
            log.warning(
                "leader %d: stationary; ignoring goal (%g, %g)", self.agent_id, goal.x, goal.y
            )
            return
        self.plan.replace((goal.x, goal.y), goal.epsilon)
        log.info(
            "leader %d: new goal (%g, %g), epsilon %g", self.agent_id, goal.x, goal.y, goal.epsilon
        )


class _GoalLaw(Law):
    """Law (11) toward the leader's plan (with avoid, plus the repulsion of law (5))."""

    name = "leader"

    def __init__(self, leader: LeaderNode) -> None:
        self.leader = leader

    def command(self, me: Me) -> codec.FloatArray:
        node = self.leader
        before = node.plan.index
        u = leader_command(node.plan, me.q, me._scan_rows, node.potential, avoid=node.spec.avoid)
        if node.plan.index != before:
            log.info(
                "leader %d: waypoint %d reached; heading for %s",
                node.agent_id,
                before,
                node.plan.waypoints[node.plan.index],
            )
        return u
