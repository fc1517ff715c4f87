"""AgentNode: one robot's controller, law (5), on zenoh.

The member shell (odometry, neighbour poses, scan, lockstep and realtime ticks) is
:class:`swarm.member.MemberNode`; this adds the law:
u_i = −2 Σ_{j∈M_i} ρ_ij (q_i − q_j) − Σ_{j∈N_i} (q_i − q_j).
"""

from __future__ import annotations

from typing import Literal

import zenoh

from swarm import codec, control
from swarm.member import MemberNode
from swarm.scenario import Scenario


class AgentNode(MemberNode):
    """The controller of agent ``agent_id``: subscribes to the poses of N_i and its own
    odometry, asks only its own sense key.

    Args:
        scenario: the scenario (only this agent's part of it is used).
        agent_id: this robot's id.
        session: an open zenoh session (owned by the caller).
        mode: ``lockstep`` or ``realtime``.
        stale_s: realtime: odometry older than this [s] makes the command zero.
    """

    def __init__(self, scenario: Scenario, agent_id: int, session: zenoh.Session,
                 mode: Literal["lockstep", "realtime"], *, stale_s: float = 0.5) -> None:
        super().__init__(scenario, agent_id, session, mode,
                         neighbours=scenario.neighbours()[agent_id], stale_s=stale_s)

    def law(self, q_i: codec.FloatArray, neighbours: codec.FloatArray,
            offsets: codec.FloatArray) -> codec.FloatArray:
        return control.single_integrator(q_i, neighbours, offsets, self.potential)
