"""AgentNode: one robot's controller, law (5), on zenoh.

Owns: the law only. The member shell (declarations, threads) is
:class:`swarm.member.MemberNode` and the protocol (odometry, neighbour poses, scan, lockstep
and realtime ticks) :class:`swarm.member_logic.Member`; this adds
u_i = −2 Σ_{j∈M_i} ρ_ij (q_i − q_j) − Σ_{j∈N_i} (q_i − q_j), which runs under the shell's lock.
"""

from __future__ import annotations

from typing import Literal

import zenoh

from swarm import codec, control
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

    def __init__(self, config: AgentConfig, session: zenoh.Session,
                 mode: Literal["lockstep", "realtime"], *, stale_s: float = 0.5,
                 inline: bool = True) -> None:
        super().__init__(config, session, mode, stale_s=stale_s, inline=inline)

    def law(self, q_i: codec.FloatArray, neighbours: control.Rows,
            offsets: control.Rows) -> codec.FloatArray:
        return control.single_integrator(q_i, neighbours, offsets, self.potential)
