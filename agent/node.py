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
    """

    def __init__(self, config: AgentConfig, session: zenoh.Session,
                 mode: Literal["lockstep", "realtime"], *, stale_s: float = 0.5) -> None:
        super().__init__(config, session, mode, stale_s=stale_s)

    def law(self, q_i: codec.FloatArray, neighbours: control.Rows,
            offsets: control.Rows) -> codec.FloatArray:
        return control.single_integrator(q_i, neighbours, offsets, self.potential)
