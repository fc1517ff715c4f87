"""Is the closed loop stable on these robots? The loop delay of the robot model against the
law's rate, predicted before a run (``zswarm scenario check`` and ``zswarm run`` warn).

A robot moves on a command up to τ after the pose it was computed from
(``RobotModel.loop_delay``: the base's controller period, its latency and one control period).
A delayed first-order loop x' = −λ x(t − τ) is stable only while λτ < π/2. The law is not
linear, and its rate grows as bodies close in (the repulsion's stiffness). A delayed robot
also overshoots: moving at up to v̂ (the fastest the swarm moves in the batch run of the same
scenario, model included), each robot of a pair covers up to v̂τ before its command catches
up. So λ here is the largest rate of the linearised law (the spectral radius of its exact
Jacobian, ``world.ode.Flow``, saturation included) over the batch run's states, every pair
taken 2v̂τ closer than it is. When λτ ≥ π/2 the run is predicted to oscillate: the warning
says by how much, and the fastest v̂ that would keep λτ below π/2 on the same states.

Measured against the batch simulator of the model itself (README "Robots, not points"): on
fig1 it is conservative, since that simulator's robots see exact poses each tick, while a
bridge adds the odometry's age and its own hold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from swarm import metrics
from swarm.scenario import Scenario
from swarm.trajectory import Trajectory
from world.ode import Flow
from world.sim import simulate

FloatArray = npt.NDArray[np.float64]

STABLE = math.pi / 2.0  # λτ below this: a delayed first-order loop is stable
MAX_STATES = 200  # states of the batch run the rate is taken at (evenly spaced)
DENSE_MAX = 64  # robots: above, Gershgorin's bound stands for the spectral radius


@dataclass(frozen=True)
class LoopPrediction:
    """The loop delay τ [s] of the model, the peak speed v̂ [m/s] of the batch run, the law's
    largest rate λ [1/s] with pairs 2v̂τ closer, the largest v̂ [m/s] that keeps λτ below π/2
    on the same states (``peak_speed`` itself when it already does), and the closest pair of
    the batch run [m]."""

    delay: float
    peak_speed: float
    rate: float
    safe_speed: float
    closest: float  # [m] the closest pair of the batch run

    @property
    def product(self) -> float:
        return self.rate * self.delay

    @property
    def stable(self) -> bool:
        return self.product < STABLE

    def warning(self, scenario: Scenario) -> str:
        """One line: what is too fast for the robots, and what to change."""
        m, run = scenario.robots, scenario.run
        parts = [
            f"controller {m.controller_period:.3g}" if m.control_rate else "",
            f"latency {m.latency:g}" if m.latency else "",
            f"dt {run.dt:g}",
        ]
        gain = scenario.potential.gain_key
        rate = f"{self.rate:.3g} 1/s" if self.rate < 1e6 else "over 1e6 1/s"
        return (
            f"the loop is too fast for these robots: they move at up to "
            f"{self.peak_speed:.3g} m/s, so within one loop delay of {self.delay:.3g} s "
            f"({' + '.join(p for p in parts if p)}) a pair can close by "
            f"{2 * self.peak_speed * self.delay:.3g} m (the batch run's closest pair is "
            f"{self.closest:.3g} m apart), where the law's rate reaches {rate}: rate x "
            f"delay must stay below pi/2; expect oscillation and close approaches. Lower "
            f"run.max_speed to at most {self.safe_speed:.2g} m/s, or shorten run.dt, "
            f"lower potential.{gain}, or use faster bases (robots.control_rate, "
            f"robots.latency)"
        )


def predict(scenario: Scenario, traj: Trajectory | None = None) -> LoopPrediction | None:
    """The loop's prediction for ``scenario``'s robot model (None for the ideal model, whose
    loop is the sampled law itself: the stiffness warning's). ``traj``: its batch run, if
    already made."""
    if scenario.robots.ideal:
        return None
    if traj is None:
        traj = simulate(scenario)
    tau = scenario.robots.loop_delay(scenario.run.dt)
    step = max(1, math.ceil(len(traj.t) / MAX_STATES))
    ks = range(0, len(traj.t), step)
    flow = Flow(scenario)
    unicycle = scenario.kinematics == "unicycle"
    speeds = metrics.speeds(traj.u, traj.kinematics)
    peak = float(speeds.max()) if speeds.size else 0.0

    def rate(speed: float) -> float:
        closer = 2.0 * speed * tau
        worst = 0.0
        for k in ks:
            if unicycle:
                y = np.concatenate([traj.q[k].ravel(), traj.theta[k]])
                flow.start_heading(y)
                jac = flow.unicycle_jacobian(y, closer=closer)
            else:
                jac = flow.field_jacobian(traj.q[k], saturate=True, closer=closer)
            worst = max(worst, _spectral_radius(jac))
        return worst

    closest = float(metrics.min_pair_distance_series(traj.q).min())
    lam = rate(peak)
    if lam * tau < STABLE or peak == 0.0:
        return LoopPrediction(tau, peak, lam, peak, closest)
    lo, hi = 0.0, peak  # rate(lo) τ < π/2 <= rate(hi) τ
    if rate(lo) * tau >= STABLE:
        return LoopPrediction(tau, peak, lam, 0.0, closest)
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if rate(mid) * tau < STABLE:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-3 * peak:
            break
    return LoopPrediction(tau, peak, lam, lo, closest)


def _spectral_radius(jac: FloatArray) -> float:
    if not np.isfinite(jac).all():
        return math.inf
    if len(jac) <= 2 * DENSE_MAX:
        return float(np.abs(np.linalg.eigvals(jac)).max()) if len(jac) else 0.0
    return float(np.abs(jac).sum(axis=1).max())  # Gershgorin: a bound on it
