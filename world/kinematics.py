"""Plant integration for a command held over one period dt (exact for a held command)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from swarm.control import saturate_all

FloatArray = npt.NDArray[np.float64]


def single_integrator_step(q: FloatArray, u: FloatArray, dt: float, max_speed: float) -> FloatArray:
    """q_{k+1} = q_k + sat(u_k) dt for every robot; q, u (N, 2) [m], [m/s]; dt [s].

    The world clamps to ``max_speed`` as a motor driver would; an agent that already
    saturated its command is unaffected (its ‖u‖ is within the limit).
    """
    u_sat, _ = saturate_all(u, max_speed)
    return np.asarray(q + u_sat * dt, dtype=np.float64)


def unicycle_step(
    q: FloatArray,
    theta: FloatArray,
    v: FloatArray,
    omega: FloatArray,
    dt: float,
    max_speed: float,
    max_turn_rate: float,
) -> tuple[FloatArray, FloatArray]:
    """The exact motion of unicycles (12) holding (v, ω) for dt: an arc of radius v/ω (a
    straight line when ω = 0).

    Args:
        q: positions (N, 2) [m]; theta: headings (N,) [rad].
        v: forward speeds (N,) [m/s]; omega: turn rates (N,) [rad/s], clamped to
            ``max_speed`` and ``max_turn_rate`` (0: no limit) as a motor driver would.

    Returns:
        (q (N, 2), theta (N,)) after dt, theta wrapped into (−π, π].
    """
    v = np.asarray(v, dtype=np.float64)
    omega = np.asarray(omega, dtype=np.float64)
    if max_speed > 0:
        v = np.clip(v, -max_speed, max_speed)
    if max_turn_rate > 0:
        omega = np.clip(omega, -max_turn_rate, max_turn_rate)
    turn = omega * dt
    theta_next = theta + turn
    # sin(θ+a) − sin θ = 2 cos(θ + a/2) sin(a/2), and likewise for cos: the arc as
    # v dt · sinc(a/2) along the mean heading, exact for every ω and free of the cancellation
    # v/ω (sin(θ+a) − sin θ) suffers as ω → 0 (a straight line at ω = 0).
    chord = v * dt * np.sinc(turn / (2.0 * np.pi))  # np.sinc(x) = sin(πx) / (πx)
    mid = theta + 0.5 * turn
    dx = chord * np.cos(mid)
    dy = chord * np.sin(mid)
    q_next = q + np.stack([dx, dy], axis=1)
    return np.asarray(q_next, dtype=np.float64), wrap_all(theta_next)


def wrap_all(theta: FloatArray) -> FloatArray:
    """Angles [rad] wrapped into (−π, π] (unchanged if already there; −π becomes π)."""
    a = np.mod(theta + np.pi, 2.0 * np.pi)
    a = np.where(a <= 0.0, a + 2.0 * np.pi, a) - np.pi
    inside = (theta > -np.pi) & (theta <= np.pi)
    return np.asarray(np.where(inside, theta, a), dtype=np.float64)
