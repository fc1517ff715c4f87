"""The world's last line (``[safety] guard``): it sees every body, and holds a robot whose
command would bring it too close to another body or a wall, whatever its agent decided. It
does not replace the agents' barrier filter; it is there for an agent that is wrong, slow or
gone. The world (and the bridge) and the batch simulator both run it, so lockstep still
equals ``zswarm simulate``.

Each tick, for each pair within reach (and each robot and wall): the clearance c (centre
distance − 2 radius; wall gap − radius) against what the robots can still cover before a
zero stops them, S = v τ + v² / (2 max_accel) + v T each, with τ the world's period plus the
base's controller period T and latency (v T: a base that brakes in steps holds each speed for
one), and v the fastest the robot can be going by then: its velocity now, raised towards the
fastest command still on its way (the new one included) by at most max_accel τ. The guard
follows what it commanded through the robot model's own bases (``world.base``): in the
simulator that is the robots' velocity exactly; over a bridge, the model's idea of it. Where
c − S_i − S_j (a wall: c − S_i) is under margin/2, the pair is *guarded*: each robot of it
keeps its command only if that does not approach the other (c·ê ≤ 0; a wall: c·n ≤ 0), else
it is commanded zero, and its base brakes within max_accel. A robot is released as soon as
no clearance is that tight, with the commands still on their way counted. A unicycle's
command is along its heading, so the guard holds a guarded unicycle whatever it asks.

A bridge that forwards each command as it arrives (``world.logic``) changes commands between
the guard's ticks. So each tick the guard also says which robots *may be forwarded to*: those
whose clearances pass the same test with the fastest command a robot can get (``run.max_speed``)
on its way. Any command forwarded before the next tick is then one the guard has allowed for;
the others wait for the tick and its judgement. Without a speed limit nothing is forwarded.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import numpy.typing as npt

from swarm import metrics
from swarm.pairs import ordered_pairs
from swarm.scenario import Scenario
from world.base import Base

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


class Guard:
    """The guard of ``scenario``'s robots (:meth:`of`: None when its ``[safety]`` has none)."""

    def __init__(self, scenario: Scenario) -> None:
        m, arena = scenario.robots, scenario.arena
        self.radius, self.margin = m.radius, scenario.safety.margin
        self.delay = m.loop_delay(scenario.run.dt)  # [s] from the world's zero to its effect
        self.max_accel, self.controller = m.max_accel, m.controller_period
        self.kinematics = scenario.kinematics
        self.unicycle = self.kinematics == "unicycle"
        self.dt = scenario.run.dt
        self.low = None if arena is None else np.array(arena.low)
        self.high = None if arena is None else np.array(arena.high)
        n = scenario.n
        self.guarded = np.zeros(n, dtype=bool)
        self.may_forward = np.zeros(n, dtype=bool)  # (forwarding: see the module docstring)
        self._fastest = scenario.run.max_speed  # [m/s] (0: no limit)
        self._base = Base.of_wire(m, n, unicycle=self.unicycle)
        self._ticks = 0
        self._sent: deque[FloatArray] = deque(maxlen=max(1, math.ceil(self.delay / self.dt)))

    @classmethod
    def of(cls, scenario: Scenario) -> Guard | None:
        return cls(scenario) if scenario.safety.guarded else None

    def _reach(self, u: FloatArray, floor: float = 0.0) -> FloatArray:
        """[m] each robot may still cover if commanded ``u`` now (at least ``floor`` [m/s]
        fast) and zero from the next tick: at the fastest it can be going by then, for τ,
        then braking."""
        now = metrics.speeds(self._base.vel, self.kinematics)
        ask = np.max([metrics.speeds(c, self.kinematics) for c in (u, *self._sent)], axis=0)
        ask = np.maximum(ask, floor)
        a = self.max_accel
        if a > 0.0:
            v = np.maximum(now, np.minimum(ask, now + a * self.delay))
            # a base that brakes in controller steps holds each speed a step: up to v T more
            brake = v * v / (2.0 * a) + v * self.controller
            return np.asarray(v * self.delay + brake, dtype=np.float64)
        return np.asarray(np.maximum(now, ask) * self.delay, dtype=np.float64)

    def _tight(
        self, q: FloatArray, u: FloatArray, reach: FloatArray
    ) -> tuple[BoolArray, BoolArray]:
        """(the robots with a clearance under margin/2 once ``reach`` is counted, those of
        them whose command ``u`` closes in)."""
        n = len(q)
        hold = np.zeros(n, dtype=bool)
        guarded = np.zeros(n, dtype=bool)
        look = 2.0 * self.radius + self.margin + 2.0 * float(reach.max(initial=0.0))
        pairs = ordered_pairs(q, look) if n > 1 and look > 0.0 else np.zeros((0, 2), np.intp)
        for i, j in pairs.tolist():
            off = q[j] - q[i]
            dist = float(np.hypot(off[0], off[1]))
            if dist - 2.0 * self.radius - reach[i] - reach[j] >= 0.5 * self.margin:
                continue
            guarded[i] = True
            e = off / dist if dist > 0.0 else np.zeros(2)
            if self.unicycle or float(u[i] @ e) > 0.0:
                hold[i] = True
        if self.low is not None and self.high is not None:
            for i in range(n):
                for axis in (0, 1):
                    for sign, gap in (
                        (1.0, self.high[axis] - q[i, axis]),
                        (-1.0, q[i, axis] - self.low[axis]),
                    ):
                        if float(gap) - self.radius - reach[i] >= 0.5 * self.margin:
                            continue
                        guarded[i] = True
                        if self.unicycle or sign * float(u[i, axis]) > 0.0:
                            hold[i] = True
        return guarded, hold

    def step(
        self, q: FloatArray, u: FloatArray, *, forwarding: bool = False
    ) -> tuple[FloatArray, BoolArray]:
        """The commands u (N, 2) the robots at q (N, 2) are about to get, guarded: (u with
        the guarded robots' approaching commands zeroed, which robots are guarded (N,)).
        ``forwarding``: also judge :attr:`may_forward` (see the module docstring)."""
        out = np.array(u, dtype=np.float64)
        guarded, hold = self._tight(q, out, self._reach(out))
        out[hold] = 0.0
        self.guarded = guarded
        if forwarding and self._fastest > 0.0:
            self.may_forward = ~self._tight(q, out, self._reach(out, self._fastest))[0]
        else:
            self.may_forward = np.zeros(len(q), dtype=bool)
        self._base.command(self._ticks * self.dt, out)
        self._ticks += 1
        self._base.segments(self._ticks * self.dt)
        self._sent.append(out)
        return out, guarded
