"""The barrier filter (``[safety] filter = "barrier"``): each agent makes its own command safe
under the robot model, from its own range scan and the arena's walls, after whatever law
computed it. README "Robots, not points" states the guarantee and derives it.

For a single integrator at q with the desired velocity u, the filtered command c is the
closest point to u in

    ‖c‖ ≤ v̄,
    c·ê_j ≤ κ h_j        for each body j in the scan (ê_j towards it, clearance
                         h_j = max(0, ‖o_j‖ − 2 radius − margin)),
    c·n_w ≤ 2κ h_w       for each wall w (n_w its outward normal, h_w = max(0, gap − radius −
                         margin)),

a barrier certificate: the approach speed towards every body falls in proportion to the
clearance left beyond the margin. κ = 1 / (8 τ), with τ the delay between a scan and the
velocity it allows: the model's loop delay, plus 2 v̄ / max_accel (with a limit, the time a
base needs to turn its velocity round). A pair's closing rate 2κh, applied up to τ late, is
then a quarter of the clearance per τ; both robots of a pair carry half (a wall does not
move, so the robot carries all of it). The speed cap v̄ = min(max_speed, κ (d − 2 radius −
margin)) makes the unseen safe: a body beyond d enters the scan with h ≥ d − 2 radius −
margin, where the bound κh is already at least v̄, so no constraint ever appears already
broken. With a limit, κ depends on v̄ and v̄ on κ: v̄ (τ + 2 v̄ / a) = room / 8, a quadratic.

The problem is a projection onto a convex set in the plane: its minimiser has at most two
active constraints, so it is one of the candidates (u itself, u projected onto one constraint,
the meeting points of two) that is feasible and closest to u: exact, in plain floats (a few
bodies per agent; numpy's cost per call would outweigh the arithmetic), with no solver and no
iteration. The origin is always feasible (every bound is ≥ 0), so there is always an answer.

Unicycles: the centre moves at v e_θ, a single integrator's velocity restricted to the
heading's line, so the same constraints on the centre hold the same guarantee, and the scan
of centres is all it needs (no point ahead, no one else's heading). What changes is that
the heading turns while a command is on its way: by at most Δ = max_turn_rate · τ (π with
no turn limit) between the scan and the end of the command's effect. So each constraint
n·ċ ≤ b bounds v by the worst heading within Δ of the one seen: v ≤ b / cos(max(α − Δ, 0))
forward and −v ≤ b / cos(max(π − α − Δ, 0)) in reverse, α the angle from the heading to n
(no bound where the cosine is ≤ 0). With |v| ≤ v̄ that is an interval holding 0; the filter
clips v into it and leaves ω alone (turning does not move the centre).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from swarm.control import Rows, as_rows
from swarm.scenario import Arena, RobotModel, Safety

FloatArray = npt.NDArray[np.float64]

GAIN = 1.0 / 8.0  # κ τ: a pair closes at most 2κh, a quarter of h per loop delay
_TOL = 1e-12  # [m/s] a candidate this far outside a constraint is feasible
# [m] kept beyond the margin: a swarm that the filter holds comes to rest at the margin from
# above, and rounding would otherwise leave it a hair inside (0.05 - 4e-14 m on fig1)
SLACK = 1e-6


@dataclass(frozen=True)
class Barrier:
    """One agent's barrier filter (:meth:`of` builds it from the scenario's tables).

    ``kappa`` [1/s] the pairs' gain, ``cap`` [m/s] the speed cap v̄, ``delay`` [s] the delay
    it was derived for: the model's loop delay, plus 2 v̄ / max_accel with a limit.
    """

    radius: float
    margin: float
    kappa: float
    cap: float
    delay: float
    low: tuple[float, float] | None = None
    high: tuple[float, float] | None = None
    unicycle: bool = False
    turn: float = math.pi  # [rad] Δ: how far a unicycle's heading turns within delay

    @classmethod
    def of(
        cls,
        robots: RobotModel,
        safety: Safety,
        arena: Arena | None,
        d: float,
        dt: float,
        max_speed: float,
        *,
        unicycle: bool = False,
        max_turn_rate: float = 0.0,
    ) -> Barrier | None:
        """The filter of these tables, or None when ``safety.filter`` is off; ``unicycle``
        with its ``max_turn_rate`` [rad/s] (0: no limit).

        Raises:
            ValueError: the bodies and the margin leave no room within the sensing range
                (the scenario refuses that first).
        """
        if safety.filter == "off":
            return None
        tau, a = robots.loop_delay(dt), robots.max_accel
        room = d - 2.0 * robots.radius - safety.margin - SLACK
        if room <= 0.0:
            raise ValueError(
                f"safety.margin: the barrier needs room within the sensing range "
                f"d = {d:g} m, but 2 radius + margin is {d - room:g} m"
            )
        # v̄ = κ room with κ = GAIN / (τ + 2 v̄ / a): a base turns its velocity round (a change
        # of up to 2 v̄) in 2 v̄ / a, a lag that counts as delay
        if a > 0.0:
            cap = (-tau + math.sqrt(tau * tau + 8.0 * GAIN * room / a)) * a / 4.0
        else:
            cap = GAIN * room / tau
        if max_speed > 0.0:
            cap = min(cap, max_speed)
        delay = tau + (2.0 * cap / a if a > 0.0 else 0.0)
        low, high = (arena.low, arena.high) if arena is not None else (None, None)
        turn = min(math.pi, max_turn_rate * delay) if max_turn_rate > 0.0 else math.pi
        return cls(
            robots.radius, safety.margin, GAIN / delay, cap, delay, low, high, unicycle, turn
        )

    def constraints(self, x: float, y: float, offsets: Rows) -> list[tuple[float, float, float]]:
        """(nx, ny, bound) of each constraint n·c ≤ bound at (x, y) with these offsets of the
        bodies (S, 2) [m]."""
        out: list[tuple[float, float, float]] = []
        reach = 2.0 * self.radius + self.margin + SLACK
        for ox, oy in as_rows(offsets):
            s = math.hypot(ox, oy)
            if s > 0.0:
                out.append((ox / s, oy / s, self.kappa * max(s - reach, 0.0)))
        if self.low is not None and self.high is not None:
            wall = 2.0 * self.kappa
            keep = self.radius + self.margin + SLACK
            (x0, y0), (x1, y1) = self.low, self.high
            out += [
                (1.0, 0.0, wall * max(x1 - x - keep, 0.0)),
                (-1.0, 0.0, wall * max(x - x0 - keep, 0.0)),
                (0.0, 1.0, wall * max(y1 - y - keep, 0.0)),
                (0.0, -1.0, wall * max(y - y0 - keep, 0.0)),
            ]
        return out

    def command(
        self, x: float, y: float, offsets: Rows, u: FloatArray, theta: float = 0.0
    ) -> tuple[FloatArray, bool]:
        """A robot's command u (2,) as ``control.robot_command`` gives it, filtered at (x,
        y) (heading ``theta``) with this scan: (u, whether it changed). A single integrator's
        (vx, vy) [m/s]; a unicycle's v [m/s] first, the second entry (0, or ω) kept. The
        member and the batch simulator both call it."""
        if self.unicycle:
            v = self.speed(x, y, theta, offsets, float(u[0]))
            return np.array([v, float(u[1])]), v != float(u[0])
        cx, cy, changed = self.filter(x, y, offsets, float(u[0]), float(u[1]))
        return np.array([cx, cy]), changed

    def speed(self, x: float, y: float, theta: float, offsets: Rows, v: float) -> float:
        """A unicycle's forward speed v [m/s] at (x, y) heading ``theta``, filtered (see
        the module docstring)."""
        hx, hy = math.cos(theta), math.sin(theta)
        hi, lo = self.cap, -self.cap
        for nx, ny, b in self.constraints(x, y, offsets):
            alpha = math.acos(max(-1.0, min(1.0, hx * nx + hy * ny)))
            ahead = math.cos(max(alpha - self.turn, 0.0))
            behind = math.cos(max(math.pi - alpha - self.turn, 0.0))
            if ahead > 0.0:
                hi = min(hi, b / ahead)
            if behind > 0.0:
                lo = max(lo, -b / behind)
        return min(max(v, lo), hi)

    def filter(
        self, x: float, y: float, offsets: Rows, ux: float, uy: float
    ) -> tuple[float, float, bool]:
        """A single integrator's command (ux, uy) [m/s] at (x, y), filtered: (cx, cy, whether
        the filter changed it)."""
        cx, cy = project(ux, uy, self.constraints(x, y, offsets), self.cap)
        return cx, cy, (cx, cy) != (ux, uy)


def project(
    ux: float, uy: float, cons: list[tuple[float, float, float]], cap: float
) -> tuple[float, float]:
    """The point closest to (ux, uy) with n·c ≤ bound for every (nx, ny, bound) of ``cons``
    (unit normals, bounds ≥ 0) and ‖c‖ ≤ ``cap``; (ux, uy) itself when it is feasible."""
    if _feasible(ux, uy, cons, cap):
        return ux, uy
    best, best_d = (0.0, 0.0), ux * ux + uy * uy  # the origin: always feasible

    def consider(cx: float, cy: float) -> None:
        nonlocal best, best_d
        dist = (cx - ux) ** 2 + (cy - uy) ** 2
        if dist < best_d and _feasible(cx, cy, cons, cap):
            best, best_d = (cx, cy), dist

    norm = math.hypot(ux, uy)
    if norm > cap:  # onto the circle
        consider(ux * cap / norm, uy * cap / norm)
    for k, (nx, ny, b) in enumerate(cons):
        over = nx * ux + ny * uy - b
        if over > 0.0:  # onto the line n·c = b
            consider(ux - over * nx, uy - over * ny)
        for mx, my, e in cons[k + 1 :]:  # two lines meet
            det = nx * my - ny * mx
            if abs(det) > 1e-12:
                consider((b * my - ny * e) / det, (nx * e - b * mx) / det)
        # the line meets the circle: foot of the origin b n, then ± along the line
        if b < cap:
            half = math.sqrt(cap * cap - b * b)
            for sign in (1.0, -1.0):
                consider(b * nx - sign * half * ny, b * ny + sign * half * nx)
    return best


def _feasible(cx: float, cy: float, cons: list[tuple[float, float, float]], cap: float) -> bool:
    if cx * cx + cy * cy > cap * cap * (1.0 + 1e-12) + _TOL:
        return False
    return all(nx * cx + ny * cy <= b + _TOL for nx, ny, b in cons)
