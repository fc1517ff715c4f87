"""AgentNode: one robot's controller, the scenario's law (``[law]``: law (5) by default), on
zenoh.

Owns: the choice of the law only (``swarm.laws.load``). The member shell (declarations,
threads) is :class:`swarm.member.MemberNode` and the protocol (odometry, neighbour poses,
scan, lockstep and realtime ticks) :class:`swarm.member_logic.Member`.
"""

from __future__ import annotations

from typing import Literal

import zenoh

from swarm import laws
from swarm.member import MemberNode
from swarm.scenario import AgentConfig


class AgentNode(MemberNode):
    """The controller of agent ``agent_id``: subscribes to the poses of N_i and its own
    odometry, asks only its own sense key.

    Args:
        config: this agent's part of the scenario (``Scenario.member(i)``, or an agent
            config file): its id, N_i, the potential, rates and kinematics.
        session: an open zenoh session (owned by the caller).
        mode: ``lockstep`` or ``realtime``.
        stale_s: realtime: odometry older than this [s] makes the command zero.
        inline: lockstep: the callback fast path (``MemberNode``; off only in tests).
    """

    def __init__(
        self,
        config: AgentConfig,
        session: zenoh.Session,
        mode: Literal["lockstep", "realtime"],
        *,
        stale_s: float = 0.5,
        inline: bool = True,
    ) -> None:
        law = laws.load(config.law, config.potential, None, config.source)
        super().__init__(
            config, session, mode, law=law, uses_scan=law.uses_scan, stale_s=stale_s, inline=inline
        )
