"""Plant integration for a command held over one period dt (exact for a held command)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from swarm.control import saturate_all

FloatArray = npt.NDArray[np.float64]


def single_integrator_step(q: FloatArray, u: FloatArray, dt: float,
                           max_speed: float) -> FloatArray:
    """q_{k+1} = q_k + sat(u_k) dt for every robot; q, u (N, 2) [m], [m/s]; dt [s].

    The world clamps to ``max_speed`` as a motor driver would; an agent that already
    saturated its command is unaffected (its ‖u‖ is within the limit).
    """
    u_sat, _ = saturate_all(u, max_speed)
    return np.asarray(q + u_sat * dt, dtype=np.float64)
