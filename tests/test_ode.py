"""The batch simulator against the paper's continuous-time closed loop, and Theorem 1 / eq. (6)
along that closed loop.

The reference is q' = u(q) with law (5),
u_i = −2 Σ_{j∈M_i} ρ_ij (q_i − q_j) − Σ_{j∈N_i} (q_i − q_j),
M_i = every j with ‖q_i − q_j‖ ≤ d, integrated by scipy's Radau (stiff, implicit) at tight
tolerances: ``world.ode.Flow``, the right-hand side of ``zswarm simulate --integrator radau``,
with its exact Jacobian. Flow finds M_i by brute force over all ordered pairs (up to
metrics.ALL_PAIRS_MAX agents), not through the simulator's sensing grid, so the comparison also
covers the grid. (tests/test_integrator.py tests the sampled integration, ``world.ode.integrate``.)

Why agreement is only O(dt): the simulator is a sampled-data loop, q_{k+1} = q_k + u(q_k) dt
(each agent holds its command over the period), i.e. forward Euler of the continuous flow,
whose global error is O(dt) on a finite horizon. It does not shrink back to zero at the end:
the equilibrium set is not a point but a continuum (V is invariant under rotation about the
fixed centre, Lemma 3), so the two runs settle on different points of it, and where they land
depends on the path taken; the O(dt) gap accumulated along the way survives as a small
rotation of the final configuration.

scipy is a declared dev dependency: it is imported unconditionally, so without it this module
fails to import (an error, not a skip).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from swarm import graph, metrics
from swarm.scenario import Scenario, load_scenario
from swarm.trajectory import Trajectory
from world.ode import Flow
from world.sim import simulate

pytestmark = pytest.mark.heavy  # in process, but seconds per test (Radau)

ODE12 = Path(__file__).resolve().parent / "data" / "ode12.toml"

RTOL, ATOL = 1e-10, 1e-12  # Radau tolerances
AGREEMENT = 0.005  # max_i ‖q_sim − q_ode‖ at the end, relative to the diameter
CENTER_LIMIT = 1e-9  # [m], Lemma 3 for the Radau solution
V_RTOL = 1e-9  # V may rise along the solution by rounding only
SAMPLES_PER_STEP = 8  # dense sampling of the Radau solution inside every step


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario(ODE12)


@pytest.fixture(scope="module")
def loop(scenario: Scenario) -> Flow:
    """q' = u(q) of law (5): ode12 has no leader and no saturation."""
    return Flow(scenario)


@pytest.fixture(scope="module")
def batch(scenario: Scenario) -> Trajectory:
    return simulate(scenario)


@pytest.fixture(scope="module")
def ode(scenario: Scenario, loop: Flow, batch: Trajectory) -> Any:
    """The Radau solution over the batch run's horizon, with dense output."""
    sol = solve_ivp(
        loop,
        (0.0, float(batch.t[-1])),
        scenario.positions.ravel(),
        method="Radau",
        rtol=RTOL,
        atol=ATOL,
        jac=loop.jacobian,
        dense_output=True,
    )
    assert sol.success, sol.message
    return sol


def _final(sol: Any, n: int) -> np.ndarray:
    return np.asarray(sol.y[:, -1]).reshape(n, 2)


def _gap(q_sim: np.ndarray, q_ode: np.ndarray) -> tuple[float, float]:
    """(max_i ‖q_sim_i − q_ode_i‖, diameter of q_ode) [m]."""
    diameter = float(np.sqrt(metrics.beta_max(q_ode)))
    return float(np.linalg.norm(q_sim - q_ode, axis=1).max()), diameter


def test_ode12_is_the_intended_case(scenario: Scenario, batch: Trajectory) -> None:
    assert scenario.n == 12
    assert graph.is_connected(scenario.n, scenario.edges)
    assert scenario.run.max_speed == 0.0
    assert scenario.potential.kind == "log_barrier"
    assert (scenario.potential.d, scenario.potential.gain) == (1.0, 0.05)
    assert not batch.saturated.any()
    # sensing is active along the run (otherwise the repulsion would be untested)
    assert (metrics.pair_betas(batch.q[-1]) < scenario.potential.d**2).sum() >= 5


def test_batch_simulator_agrees_with_continuous_closed_loop(
    scenario: Scenario, loop: Flow, batch: Trajectory, ode: Any
) -> None:
    q_ode = _final(ode, scenario.n)
    # both have converged: the comparison is between two equilibria, not two moving states
    assert metrics.max_speed(loop.u(q_ode)) < scenario.checks.converged_speed
    assert metrics.max_speed(batch.u[-1]) < scenario.checks.converged_speed
    gap, diameter = _gap(batch.q[-1], q_ode)
    ratio = gap / diameter
    print(
        f"ode12: max_i |q_sim - q_ode| = {gap:.3g} m, diameter {diameter:.3g} m, "
        f"ratio {ratio:.3g} (limit {AGREEMENT}), dt {scenario.run.dt:g} s, "
        f"Radau {len(ode.t)} steps, {ode.nfev} evaluations"
    )
    assert diameter > scenario.potential.d  # a real swarm, not a point
    assert ratio <= AGREEMENT


def test_batch_simulator_error_is_first_order_in_dt(
    scenario: Scenario, batch: Trajectory, ode: Any
) -> None:
    """Doubling dt doubles the gap to the ODE: the simulator is a first-order discretization
    of the paper's closed loop, not merely close to it."""
    q_ode = _final(ode, scenario.n)
    coarse = simulate(scenario.with_run(dt=2.0 * scenario.run.dt))
    assert coarse.t[-1] == pytest.approx(batch.t[-1], rel=1e-12)
    fine_gap, _ = _gap(batch.q[-1], q_ode)
    coarse_gap, _ = _gap(coarse.q[-1], q_ode)
    print(
        f"ode12: gap {fine_gap:.3g} m at dt, {coarse_gap:.3g} m at 2 dt, "
        f"order ratio {coarse_gap / fine_gap:.3f}"
    )
    assert 1.6 <= coarse_gap / fine_gap <= 2.4


def test_ode_center_fixed_and_lyapunov_nonincreasing(
    scenario: Scenario, loop: Flow, ode: Any
) -> None:
    """Lemma 3, Lemma 2 and Theorem 1 / eq. (6) along the continuous solution: the centre
    does not move, no pair collides, V never rises, and it falls by exactly 2 ∫ ‖u‖² dt
    (V' = −2 ‖u‖²)."""
    steps = np.asarray(ode.t)
    frac = np.arange(SAMPLES_PER_STEP) / SAMPLES_PER_STEP
    t = np.append((steps[:-1, None] + frac[None, :] * np.diff(steps)[:, None]).ravel(), steps[-1])
    y = ode.sol(t)
    q = y.T.reshape(len(t), scenario.n, 2)
    assert len(t) > 1000

    drift = float(np.linalg.norm(q.mean(axis=1) - metrics.center(scenario.positions), axis=1).max())
    print(f"ode12: Radau centre drift {drift:.3g} m over {len(t)} samples")
    assert drift <= CENTER_LIMIT

    closest = min(metrics.min_pair_distance(qk) for qk in q)  # Lemma 2
    assert closest > scenario.checks.min_distance

    v = np.array([metrics.lyapunov(qk, scenario.edges, scenario.potential) for qk in q])
    rise = float(np.diff(v).max())
    print(f"ode12: V {v[0]:.6g} -> {v[-1]:.6g}, largest rise between samples {rise:.3g}")
    assert rise <= V_RTOL * max(1.0, abs(float(v[0])))
    assert v[-1] < 0.5 * v[0]  # it did aggregate

    speed2 = np.array([float((loop.u(qk) ** 2).sum()) for qk in q])
    dissipated = 2.0 * float(np.sum(0.5 * (speed2[1:] + speed2[:-1]) * np.diff(t)))
    print(f"ode12: V(0) - V(T) = {v[0] - v[-1]:.9g}, 2 ∫ |u|^2 dt = {dissipated:.9g}")
    assert v[0] - v[-1] == pytest.approx(dissipated, rel=1e-5)
