"""The paper's control laws, per agent (what an agent process runs) and vectorized over the
swarm (what the batch simulator runs). Both give the same numbers to rounding.

Law (5): u_i = −2 Σ_{j∈M_i} ρ_ij (q_i − q_j) − Σ_{j∈N_i} (q_i − q_j).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from swarm.potentials import Potential

__all__ = [
    "FloatArray",
    "clamp",
    "leader",
    "repulsion",
    "robot_command",
    "saturate",
    "saturate_all",
    "single_integrator",
    "single_integrator_swarm",
    "unicycle",
    "wrap",
]

FloatArray = npt.NDArray[np.float64]
Point = FloatArray | Sequence[float]  # (2,)
Rows = FloatArray | Sequence[Sequence[float]]  # (K, 2)
IntArray = npt.NDArray[np.intp]


def single_integrator(
    q_i: Point, neighbours: Rows, offsets: Rows, potential: Potential
) -> FloatArray:
    """Law (5) for one agent, from its own data only, in plain floats (a handful of
    neighbours and bodies: numpy's cost per call, paid by each agent every tick, outweighed
    the arithmetic: BENCHMARKS.md, "plain floats on the tick's path").

    Args:
        q_i: own position (2,) [m].
        neighbours: positions of the communication set N_i, (M, 2) [m] (an array or rows).
        offsets: sensed offsets q_j − q_i of the bodies within d, (S, 2) [m] (likewise).
        potential: the repulsive potential.

    Returns:
        u_i (2,) [m/s], world frame.
    """
    qx, qy = float(q_i[0]), float(q_i[1])
    ax = ay = 0.0
    for x, y in as_rows(neighbours):  # −Σ (q_i − q_j)
        ax += x - qx
        ay += y - qy
    rx, ry = _repulsion(offsets, potential)
    return np.array([rx + ax, ry + ay])


def repulsion(offsets: Rows, potential: Potential) -> FloatArray:
    """The repulsive term of law (5), −2 Σ_{j∈M_i} ρ_ij (q_i − q_j), from sensed offsets
    q_j − q_i (S, 2) [m]; (2,) [m/s]."""
    return np.array(_repulsion(offsets, potential))


def _repulsion(offsets: Rows, potential: Potential) -> tuple[float, float]:
    rx = ry = 0.0
    for ox, oy in as_rows(offsets):
        rho = potential.rho_one(ox * ox + oy * oy)
        rx += rho * ox
        ry += rho * oy
    return 2.0 * rx, 2.0 * ry


def as_rows(a: Rows) -> Sequence[Sequence[float]]:
    """(K, 2) as plain-float rows: an array's ``tolist()``, rows as they are."""
    return a.tolist() if isinstance(a, np.ndarray) else a


def leader(q_i: FloatArray, q_goal: FloatArray, epsilon: float) -> FloatArray:
    """Law (11): u = −(q − q_goal) while ‖q − q_goal‖ ≥ ε, else 0; (2,) [m/s]."""
    e = q_i - q_goal
    if float(np.sqrt(e[0] * e[0] + e[1] * e[1])) < epsilon:
        return np.zeros(2)
    return np.asarray(-e, dtype=np.float64)


def single_integrator_swarm(
    q: FloatArray, edges: IntArray, pairs: IntArray, potential: Potential
) -> FloatArray:
    """Law (5) for every agent at once: u = −(L ⊗ I₂) q − 2 (R₂ ⊗ I₂) q.

    Args:
        q: positions (N, 2) [m].
        edges: undirected communication links (E, 2), each once.
        pairs: ordered sensing pairs (P, 2) ``(i, j)`` with ‖q_i − q_j‖ ≤ d, both orders.
        potential: the repulsive potential.

    Returns:
        u (N, 2) [m/s].
    """
    u = np.zeros_like(q)
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        off = q[j] - q[i]
        rho = potential.rho(np.einsum("ij,ij->i", off, off))
        np.add.at(u, i, 2.0 * rho[:, None] * off)
    if len(edges):
        a, b = edges[:, 0], edges[:, 1]
        diff = q[b] - q[a]
        np.add.at(u, a, diff)
        np.add.at(u, b, -diff)
    return u


def saturate(u: FloatArray, max_speed: float) -> tuple[FloatArray, bool]:
    """Scale ``u`` (2,) down to ‖u‖ ≤ ``max_speed`` keeping its direction (so V still falls).

    ``max_speed`` 0 means no saturation. Returns (u, whether it was scaled).
    """
    if max_speed <= 0.0:
        return u, False
    norm = float(np.sqrt(u[0] * u[0] + u[1] * u[1]))
    if norm <= max_speed:
        return u, False
    return u * (max_speed / norm), True


def saturate_all(u: FloatArray, max_speed: float) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """:func:`saturate` row by row for u (N, 2); returns (u, saturated (N,))."""
    sat = np.zeros(len(u), dtype=bool)
    if max_speed <= 0.0:
        return u, sat
    norm = np.sqrt(u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1])
    sat = norm > max_speed
    out = u.copy()
    out[sat] = u[sat] * (max_speed / norm[sat])[:, None]
    return out, sat


def wrap(angle: float) -> float:
    """An angle [rad] wrapped into (−π, π] (unchanged if already there)."""
    if -math.pi < angle <= math.pi:
        return angle
    a = math.fmod(angle + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def unicycle(
    f: FloatArray, theta: float, dt: float = 0.0, max_turn_rate: float = 0.0
) -> tuple[float, float]:
    """Laws (14)-(15) for one unicycle: (v [m/s], ω [rad/s]) from f_i (2,) and heading θ_i.

    f_i = ((L + 2 R₂) q)_i, the negative of the single-integrator command, evaluated from the
    agent's own data. ω = −wrap(θ − atan2(f_y, f_x)), clamped to ``max_turn_rate`` (0: none);
    v = −sgn(f·h) ‖f‖² with sgn(0) = 1 as the paper defines it, and h the heading the robot
    holds on average over the coming period dt, h = (cos θ̄, sin θ̄) with θ̄ = θ + ω dt / 2:
    a held (v, ω) moves the robot along the chord of its arc, v dt sinc(ω dt / 2) h̄, so the
    first-order change of V over the period, 2 v (f·h̄) dt sinc(ω dt / 2), is never positive
    (the sign also takes sinc's, negative only once |ω| dt > 2π).
    With the sign from θ (dt = 0, the paper's continuous-time law) that change is positive
    whenever f·h changes sign within the period (README "Unicycles in sampled time"). Where
    f is exactly zero (a leader inside ε, a stationary leader) its direction is undefined
    and ω = 0: a robot at rest does not spin.
    """
    v, omega, _ = _unicycle(f, theta, dt, max_turn_rate)
    return v, omega


def _unicycle(
    f: FloatArray, theta: float, dt: float, max_turn_rate: float
) -> tuple[float, float, bool]:
    """:func:`unicycle`, and whether ω was clamped."""
    fx, fy = float(f[0]), float(f[1])
    if fx == 0.0 and fy == 0.0:
        return 0.0, 0.0, False
    omega, clamped = clamp(-wrap(theta - math.atan2(fy, fx)), max_turn_rate)
    half = 0.5 * omega * dt
    mean = theta + half
    along = fx * math.cos(mean) + fy * math.sin(mean)
    if half != 0.0 and math.sin(half) / half < 0.0:  # |ω| dt > 2π: the chord points back
        along = -along
    v = -(1.0 if along >= 0.0 else -1.0) * (fx * fx + fy * fy)
    return v, omega, clamped


def clamp(value: float, limit: float) -> tuple[float, bool]:
    """``value`` limited to [−limit, limit] (``limit`` 0 means none); and whether it was."""
    if limit <= 0.0 or abs(value) <= limit:
        return value, False
    return math.copysign(limit, value), True


def robot_command(
    u: FloatArray, theta: float, kinematics: str, max_speed: float, max_turn_rate: float, dt: float
) -> tuple[FloatArray, float, bool]:
    """What a member sends its robot for the coming period dt [s], from its
    single-integrator law's u (2,) [m/s].

    Single integrator: u saturated to ``max_speed`` (direction kept); unicycle: laws
    (14)-(15) with f = −u and v's sign from the heading over the period (:func:`unicycle`),
    v clamped to ``max_speed`` and ω to ``max_turn_rate``.

    Returns:
        (command (2,), wz, saturated): ((vx, vy), 0) world frame, or ((v, 0), ω) body frame.
    """
    if kinematics == "unicycle":
        v, omega, sat_w = _unicycle(-u, theta, dt, max_turn_rate)
        v, sat_v = clamp(v, max_speed)
        return np.array([v, 0.0]), omega, sat_v or sat_w
    out, sat = saturate(u, max_speed)
    return out, 0.0, sat
