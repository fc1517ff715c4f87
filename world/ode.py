"""The paper's continuous-time closed loop, integrated by scipy's Radau (an implicit Runge-Kutta
method for stiff systems) and sampled every run.dt: ``zswarm simulate --integrator radau``.

The batch simulator (``world.sim``) is the sampled-data loop the processes run: each agent
holds its command for a period, q_{k+1} = q_k + u_k dt, forward Euler of the flow. At the
paper's own scale (d² = 1e-5 m², potential ``paper``) the flow is stiff, eigenvalues near
−5.7e6 1/s (``metrics.stiffness``), and that loop needs dt ≲ 1e-7 s. Radau is L-stable: its
step follows the slow motion of the swarm, not the stiff repulsion. Its Jacobian is exact for
single integrators (:meth:`Flow.jacobian`), finite differences for unicycles; it is dense,
(2N)² or (3N)², which suits the paper's swarms (tens of agents), not 10⁴.

The right-hand side is the paper's, with the batch simulator's maths (``world.sim``):

- single integrators: q' = sat(u(q)), followers law (5), the leader law (11), saturated to
  max_speed (``world.sim.swarm_command``);
- unicycles (12): x' = v cos θ, y' = v sin θ, θ' = ω, with (v, ω) of laws (14)-(15) and v's
  sign taken at θ itself (``control.robot_command(..., dt=0.0)``, the continuous-time law).
  sgn(f·h) makes v jump between ±‖f‖² where a heading crosses the perpendicular to f. Where
  the crossing is transversal (Theorem 5's proof: |ω| = π/2 there) Radau passes it by
  shrinking its step. Where both sides push the robot back onto f·h = 0 (a sliding mode) the
  law has no classical solution and Radau stops (:class:`UsageError`): at the paper's scale
  this happens on the first contact with the potential's stiff wall (paper-fig3: t = 59.8 s).

Law (11) switches too, to u = 0 once ‖q_L − q_goal‖ < ε. The integration stops there (a
terminal event, at ARRIVAL ε, so that the law's own test ``< ε`` sees the leader inside despite
the event's rounding) and goes on with the leader's other branch: the held goal's
u = −(q − q_goal) outside, 0 (or the repulsion alone, with ``avoid``) inside. With ``avoid``
the leader can be pushed out again (an event at ε going out). A waypoint plan moves to its
next goal only at sample instants, where the leader's command is evaluated as the leader
process does it each tick (``goals.leader_command``); between samples the goal is held, and a
new goal starts a new integration from that sample.

Samples: t_k = k dt, k = 0..K as the batch simulator's (K = run.ticks); q_k and θ_k from
Radau's dense output, u_k the law's command at that state (for unicycles (v, ω) with the sign
at θ_k), saturated_k its saturation flags.

scipy is the optional extra ``[ode]``: imported on first use; without it :func:`integrate`
raises :class:`UsageError` saying how to install it.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from swarm import metrics
from swarm.errors import UsageError
from swarm.goals import GoalPlan
from swarm.pairs import ordered_pairs
from swarm.scenario import Leader, Scenario
from swarm.trajectory import Trajectory
from world.kinematics import wrap_all
from world.sim import swarm_command, unicycle_rows

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
BoolArray = npt.NDArray[np.bool_]

INSTALL_HINT = "--integrator radau needs scipy: pip install 'zswarm[ode]'"
RTOL = 1e-10               # Radau's relative tolerance
ATOL_PER_D = 1e-12         # its absolute tolerance on positions, relative to d [m/m]
ATOL_THETA = 1e-10         # and on headings [rad]
ARRIVAL = 1.0 - 1e-6       # the leader stops at ARRIVAL ε (strictly inside the open ε ball)
MAX_SWITCHES = 10_000      # leader branch changes (events) over a run before giving up


def require_scipy() -> None:
    """Fail early, in one line, when scipy is missing.

    Raises:
        UsageError: saying how to install the ``[ode]`` extra.
    """
    _solve_ivp()


def _solve_ivp() -> Callable[..., Any]:
    try:
        from scipy.integrate import solve_ivp  # type: ignore[import-untyped]
    except ImportError:
        raise UsageError(INSTALL_HINT) from None
    return solve_ivp  # type: ignore[no-any-return]


class Flow:
    """The closed loop's right-hand side y' = F(y), with the leader's goal and branch held:
    y = q.ravel() (2N,) for single integrators, (q.ravel(), θ) (3N,) for unicycles.

    ``tests/test_ode.py`` runs its law (5) against the batch simulator.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.n = scenario.n
        self.unicycle = scenario.kinematics == "unicycle"
        # unicycles: the law's u before saturation (robot_command clamps v, not u)
        self._free = scenario.replace(run=dataclasses.replace(scenario.run, max_speed=0.0))
        self._held: GoalPlan | None = None
        self._inside = False
        self._d = scenario.potential.d
        self._i: IntArray | None = None
        self._j: IntArray | None = None
        if self.n <= metrics.ALL_PAIRS_MAX:
            i, j = np.meshgrid(np.arange(self.n), np.arange(self.n), indexing="ij")
            off_diagonal = i != j                   # all N (N − 1) ordered pairs, i then j
            self._i, self._j = i[off_diagonal].astype(np.intp), j[off_diagonal].astype(np.intp)
        if scenario.leader is not None:
            self._held = GoalPlan([], scenario.leader.epsilon)   # stationary until held

    def hold(self, goal: FloatArray | None, inside: bool) -> None:
        """The leader's goal (2,) [m] over the next integration, and its branch of law (11):
        ``inside`` the ε ball u = 0 (plus the repulsion with ``avoid``), else −(q − q_goal).
        A one-waypoint plan with ε = ∞ or 0 gives exactly that branch and never advances."""
        if self._held is None or goal is None:
            return
        self._held = GoalPlan([(float(goal[0]), float(goal[1]))],
                              math.inf if inside else 0.0)
        self._inside = inside

    def pairs(self, q: FloatArray) -> IntArray:
        """The ordered sensing pairs (i, j) within d at q (N, 2), (P, 2), sorted by i then j:
        by brute force up to ALL_PAIRS_MAX agents (17 µs at N = 9 against 0.2 ms for
        ``swarm.pairs``' grid, which Radau's thousands of evaluations would pay), else the
        grid."""
        i, j = self._i, self._j
        if i is None or j is None:
            return ordered_pairs(q, self._d)
        diff = q[i] - q[j]
        within = np.einsum("ij,ij->i", diff, diff) <= self._d * self._d
        return np.stack([i[within], j[within]], axis=1)

    def u(self, q: FloatArray) -> FloatArray:
        """The single integrators' velocity sat(u(q)) (N, 2) [m/s] at q (N, 2)."""
        return swarm_command(self.scenario, q, self._held, self.pairs(q))[0]

    def __call__(self, _t: float, y: FloatArray) -> FloatArray:
        n = self.n
        if not self.unicycle:
            return self.u(y.reshape(n, 2)).ravel()
        q, theta = y[:2 * n].reshape(n, 2), y[2 * n:]
        v, omega = self.unicycle_command(q, theta, self._held)[0].T
        dq = np.stack([v * np.cos(theta), v * np.sin(theta)], axis=1)
        return np.concatenate([dq.ravel(), omega])

    def jacobian(self, _t: float, y: FloatArray) -> FloatArray:
        """∂F/∂y (2N, 2N) of the single integrators' field, exactly (unicycles: Radau's
        finite differences). Row block i, column block j (2 × 2 each):

        - each link (i, j): +I at (i, j), −I at (i, i);
        - each sensing pair (i, j), o = q_j − q_i, β = ‖o‖²: G = 2ρ(β) I + 4ρ'(β) o oᵀ at
          (i, j), −G at (i, i), with ρ'β = ``Potential.curvature`` (exact for both kinds);
        - the leader's row is law (11)'s: −I at (i, i) outside ε, 0 inside, plus its pairs'
          terms with ``avoid``;
        - a saturated row, u_i scaled to m = max_speed: (m/‖u_i‖) (I − û ûᵀ) times the row.

        Against Radau's own finite differences (2N evaluations a Jacobian): paper-fig1 in
        1.9 s instead of 2.4 s, paper-fig2 in 22 s instead of 31 s (contacts with the stiff
        wall, where ρ′ jumps at d²/3, renew it every step or two).
        """
        n = self.n
        q = y.reshape(n, 2)
        blocks = np.zeros((n, n, 2, 2))          # blocks[i, j] = ∂F_i/∂q_j
        eye = np.eye(2)
        close = self.pairs(q)
        if len(close):
            i, j = close[:, 0], close[:, 1]
            off = q[j] - q[i]
            beta = np.einsum("ij,ij->i", off, off)
            pot = self.scenario.potential
            g = (2.0 * pot.rho(beta)[:, None, None] * eye
                 + 4.0 * (pot.curvature(beta) / beta)[:, None, None]
                 * off[:, :, None] * off[:, None, :])
            np.add.at(blocks, (i, j), g)
            np.add.at(blocks, (i, i), -g)
        lead, plan = self.scenario.leader, self._held
        goal = plan.goal if plan is not None else None
        row = np.zeros((n, 2, 2))
        if lead is not None and lead.avoid and goal is not None:
            row = blocks[lead.agent_id].copy()   # its pairs' terms, before the links'
        edges = self.scenario.edges
        if len(edges):
            a, b = edges[:, 0], edges[:, 1]
            for x, z in ((a, b), (b, a)):
                np.add.at(blocks, (x, z), eye)
                np.add.at(blocks, (x, x), -eye)
        if lead is not None:                     # law (11); a stationary leader's is 0
            blocks[lead.agent_id] = row
            if goal is not None and not self._inside:
                blocks[lead.agent_id, lead.agent_id] -= eye
        limit = self.scenario.run.max_speed
        if limit > 0.0:
            raw = swarm_command(self._free, q, plan, close)[0]
            norm = np.sqrt((raw * raw).sum(axis=1))
            for m in np.flatnonzero(norm > limit):
                e = raw[m] / norm[m]
                scale = (limit / norm[m]) * (eye - np.outer(e, e))
                blocks[m] = np.einsum("ab,jbc->jac", scale, blocks[m])
        return np.asarray(blocks.transpose(0, 2, 1, 3).reshape(2 * n, 2 * n), dtype=np.float64)

    def unicycle_command(self, q: FloatArray, theta: FloatArray,
                         plan: GoalPlan | None) -> tuple[FloatArray, BoolArray]:
        """Every unicycle's (v [m/s], ω [rad/s]) (N, 2) of laws (14)-(15) with v's sign at θ
        (the continuous-time law), and the saturation flags (N,)."""
        u = swarm_command(self._free, q, plan, self.pairs(q))[0]
        return unicycle_rows(self.scenario, u, theta, 0.0)

    def command(self, q: FloatArray, theta: FloatArray,
                plan: GoalPlan | None) -> tuple[FloatArray, BoolArray]:
        """The law's command at a sample and its saturation flags, with the scenario's
        ``plan`` (which advances, as the leader's does each tick)."""
        if self.unicycle:
            return self.unicycle_command(q, theta, plan)
        return swarm_command(self.scenario, q, plan, self.pairs(q))

    def state(self, q: FloatArray, theta: FloatArray) -> FloatArray:
        """y from positions (N, 2) and headings (N,)."""
        return np.concatenate([q.ravel(), theta]) if self.unicycle else q.ravel().copy()

    def pose(self, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(q (N, 2), θ (N,) unwrapped; the scenario's headings for single integrators)."""
        n = self.n
        if self.unicycle:
            return y[:2 * n].reshape(n, 2).copy(), y[2 * n:].copy()
        return y.reshape(n, 2).copy(), self.scenario.headings.copy()


def _arrival_event(i: int, goal: FloatArray, epsilon: float,
                   inside: bool) -> Callable[[float, FloatArray], float]:
    """The terminal event that ends leader ``i``'s branch of law (11): reaching ARRIVAL ε of
    ``goal`` from outside, or (``avoid``) leaving the ε ball from inside."""
    radius = epsilon if inside else ARRIVAL * epsilon

    def event(_t: float, y: FloatArray) -> float:
        return math.hypot(float(y[2 * i] - goal[0]), float(y[2 * i + 1] - goal[1])) - radius

    event.terminal = True                           # type: ignore[attr-defined]
    event.direction = 1.0 if inside else -1.0       # type: ignore[attr-defined]
    return event


def _failure(scenario: Scenario, t: float, message: str) -> str:
    why = ""
    if scenario.kinematics == "unicycle":
        why = (" (most likely a sliding mode of law (14): sgn(f·h) pushes a robot back onto "
               "f·h = 0 from both sides, where the continuous-time law has no classical "
               "solution; see world/ode.py)")
    return f"{scenario.source}: Radau stopped at t = {t:.6g} s: {message}{why}"


def integrate(scenario: Scenario, rtol: float = RTOL,
              atol_per_d: float = ATOL_PER_D) -> Trajectory:
    """Integrate ``scenario``'s continuous-time closed loop with Radau over run.duration and
    sample it every run.dt (the module docstring says how).

    Args:
        scenario: the scenario; run.dt is the sampling period [s], not an integration step.
        rtol: Radau's relative tolerance.
        atol_per_d: its absolute tolerance on positions, as a share of d.

    Returns:
        The :class:`Trajectory` ``world.sim.simulate`` returns for the same scenario, with
        states 0..K at t_k = k dt.

    Raises:
        UsageError: scipy is not installed; Radau failed (a unicycle's sliding mode, see the
            module docstring); or the leader switched branch more than MAX_SWITCHES times
            (it chatters on its ε circle).
    """
    solve_ivp = _solve_ivp()
    run = scenario.run
    k_end, n = run.ticks, scenario.n
    t: FloatArray = np.arange(k_end + 1, dtype=np.float64) * run.dt
    q = np.empty((k_end + 1, n, 2))
    theta = np.empty((k_end + 1, n))
    u = np.empty((k_end + 1, n, 2))
    sat = np.empty((k_end + 1, n), dtype=bool)
    start = time.perf_counter()
    flow = Flow(scenario)
    lead = scenario.leader
    plan = GoalPlan.from_leader(lead) if lead is not None else None
    atol = np.full(len(flow.state(scenario.positions, scenario.headings)),
                   atol_per_d * scenario.potential.d)
    atol[2 * n:] = ATOL_THETA

    y = flow.state(scenario.positions, scenario.headings)
    q[0], raw = flow.pose(y)
    theta[0] = wrap_all(raw)
    u[0], sat[0] = flow.command(q[0], raw, plan)
    t0, k, switches = 0.0, 0, 0
    inside = _inside(plan, q[0], lead)
    while k < k_end:
        goal = plan.goal if plan is not None else None
        flow.hold(goal, inside)
        events = None
        if goal is not None and plan is not None and lead is not None:
            events = _arrival_event(lead.agent_id, goal, plan.epsilon, inside)
        sol = solve_ivp(flow, (t0, float(t[-1])), y, method="Radau", rtol=rtol, atol=atol,
                        jac=None if flow.unicycle else flow.jacobian, dense_output=True,
                        events=events)
        if sol.status < 0:
            raise UsageError(_failure(scenario, float(sol.t[-1]), str(sol.message)))
        t_stop = float(sol.t[-1])
        index = plan.index if plan is not None else 0
        new_goal = False
        while k < k_end and t[k + 1] <= t_stop:
            k += 1
            y_k = sol.sol(t[k])
            q[k], raw = flow.pose(y_k)
            theta[k] = wrap_all(raw)
            u[k], sat[k] = flow.command(q[k], raw, plan)
            if plan is not None and plan.index != index:     # the next waypoint, at t_k
                t0, y, new_goal = float(t[k]), y_k, True
                break
        if new_goal:
            inside = _inside(plan, q[k], lead)
        elif sol.status == 1:                                # the leader's branch changed
            t0, y, inside = t_stop, sol.y[:, -1], not inside
            switches += 1
            if switches > MAX_SWITCHES:
                raise UsageError(f"{scenario.source}: the leader switched law (11)'s branch "
                                 f"{switches} times by t = {t_stop:.6g} s (it chatters on its "
                                 f"ε circle): use --integrator euler")
    wall = time.perf_counter() - start
    return Trajectory(t, q, theta, u, sat, scenario.edges,
                      lead.agent_id if lead is not None else -1, wall,
                      kinematics=scenario.kinematics)


def _inside(plan: GoalPlan | None, q: FloatArray, lead: Leader | None) -> bool:
    """Whether the leader at q (N, 2) is inside its goal's ε ball (law (11)'s u = 0)."""
    goal = plan.goal if plan is not None else None
    if goal is None or lead is None or plan is None:
        return False
    i = lead.agent_id
    return math.hypot(float(q[i, 0] - goal[0]), float(q[i, 1] - goal[1])) < plan.epsilon
