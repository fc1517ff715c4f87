"""A user's law for zswarm: cohesion toward the communication set, with a bubble of
repulsion from every body the range scan sees. Run it with

    zswarm run examples/laws/cohesion.toml              # one process per agent
    zswarm simulate examples/laws/cohesion.toml         # the batch simulator

The contract (docs/architecture.md, "Laws"): zswarm calls ``command(me, params)`` in each
agent's process every tick, with ``me`` a read-only view of that agent's own data and
``params`` the scenario's ``[law] params`` table. It returns the world-frame velocity (ux, uy)
[m/s]; zswarm saturates it to run.max_speed, turns it into (v, omega) for unicycles, and runs
the barrier filter after it when ``[safety] filter = "barrier"``.
"""

from __future__ import annotations

import math

import numpy as np


def command(me, params):
    """u_i = gain * sum_{j in N_i} (q_j - q_i) - push * sum_{|o| < bubble} (1/|o|^2 - 1/bubble^2) o
    (the repulsion fades to zero at the bubble's edge: no jump for the loop to chatter on).

    me.q: own position (2,); me.neighbours: {j: (2,)} of N_i's latest poses; me.scan: (k, 2)
    offsets (body minus own position) of every body within the potential's d, neighbour or
    not; also me.id, me.t, me.dt, me.theta.
    """
    gain, push, bubble = params["gain"], params["push"], params["bubble"]
    u = np.zeros(2)
    for q_j in me.neighbours.values():  # attraction: the static links
        u += gain * (q_j - me.q)
    for o in me.scan:  # repulsion: anyone too close
        r2 = float(o @ o)
        if 0.0 < r2 < bubble * bubble:
            u -= push * (1.0 / r2 - 1.0 / (bubble * bubble)) * o
    return float(u[0]), float(u[1])


def checks(traj, params):
    """The law's own check, in the report beside the generic ones: at the end, every agent
    within spread_limit of the swarm's centre."""
    q = traj.q[-1]
    spread = float(np.linalg.norm(q - q.mean(axis=0), axis=1).max())
    closest = min((math.dist(a, b) for i, a in enumerate(q) for b in q[i + 1 :]), default=math.inf)
    return [
        {
            "name": "spread",
            "passed": spread <= params["spread_limit"],
            "value": spread,
            "limit": params["spread_limit"],
            "closest_pair": closest,
        }
    ]
