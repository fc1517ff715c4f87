"""A robot's base between a command and the motion it asks for: the robot model of
``[robots]`` (``swarm.scenario.RobotModel``) as every plant runs it, the simulator
(``world.plant.SimPlant``, so the batch simulator and the simulated world) and the rehearsal
robots on ROS 2 (``world.ros2_robots``) alike.

Per robot:

- a command that arrives at t takes effect at t + ``latency``;
- the base's controller steps at ``control_rate``: at each step it takes the latest command
  in effect, moves its velocity towards it by at most ``max_accel`` / control_rate (the linear
  part, as a vector) and ``max_turn_accel`` / control_rate (a unicycle's ω), and holds that
  velocity to its next step (a ros2_control base controller with its speed limiter does the
  same);
- ``control_rate`` 0 is a base that acts on a command when it takes effect; with an
  acceleration limit its ramp is continuous, run here as steps of :data:`CONTINUOUS_PERIOD`.

:meth:`Base.segments` yields the velocity each robot holds over each stretch of time, and the
plant integrates each stretch exactly (a held velocity: a line, or a unicycle's arc). Pure: no
clock (time comes in the calls), no ROS, no zenoh.
"""

from __future__ import annotations

import bisect

import numpy as np
import numpy.typing as npt

from swarm.scenario import RobotModel

FloatArray = npt.NDArray[np.float64]

CONTINUOUS_PERIOD = 1e-3  # [s]: the step of a continuous ramp (control_rate 0, accel limited)
_SAME = 1e-9  # [s]: instants this close are one (k·T against t + latency)


class Base:
    """The bases of ``n`` robots under one model, from time ``t0`` [s] on (controller steps at
    t0 + m / control_rate).

    Args:
        model: the robot model.
        n: robots; a command is one row (``width`` columns) per robot.
        linear: the columns of the linear velocity (limited as one vector by max_accel).
        angular: the column of the turn rate (limited by max_turn_accel), if any.
    """

    def __init__(
        self,
        model: RobotModel,
        n: int,
        *,
        width: int,
        linear: tuple[int, ...],
        angular: int | None = None,
        t0: float = 0.0,
    ) -> None:
        self._model = model
        self._linear, self._angular = list(linear), angular
        limited = model.max_accel > 0 or (angular is not None and model.max_turn_accel > 0)
        self._period = model.controller_period or (CONTINUOUS_PERIOD if limited else 0.0)
        self._t0 = t0
        self.t = t0  # the motion is known up to here
        self._step = 0  # the next controller step's index
        self.vel = np.zeros((n, width))  # what the robots do now
        self._target = np.zeros((n, width))  # the latest command in effect
        self._due: list[tuple[float, int, FloatArray]] = []  # (effect time, order, command)
        self._order = 0

    @classmethod
    def of_wire(cls, model: RobotModel, n: int, *, unicycle: bool) -> Base:
        """Bases for the wire's commands (N, 2): a single integrator's (vx, vy), one vector,
        or a unicycle's (v, ω)."""
        return cls(
            model, n, width=2, linear=(0,) if unicycle else (0, 1), angular=1 if unicycle else None
        )

    def command(self, t: float, u: FloatArray, *, delayed: bool = True) -> None:
        """Commands ``u`` (n, width) that arrived at ``t`` [s]: in effect at t + latency
        (``delayed``; a driver's own watchdog acts at once)."""
        at = t + self._model.latency if delayed else t
        self._order += 1
        bisect.insort(self._due, (at, self._order, np.array(u, dtype=np.float64)))

    def segments(self, t_end: float) -> list[tuple[float, FloatArray]]:
        """The stretches from :attr:`t` to ``t_end`` [s]: (duration [s], the velocity (n,
        width) held over it), in order; :attr:`t` becomes ``t_end``."""
        out: list[tuple[float, FloatArray]] = []
        while self.t < t_end:
            if self._period > 0.0:
                step_at = self._t0 + self._step * self._period
                if step_at <= self.t + _SAME:  # the controller steps now
                    self._take(step_at)
                    self.vel = self._limit(self.vel, self._target)
                    self._step += 1
                    continue
                until = min(step_at, t_end)
            else:  # acts when a command takes effect
                self._take(self.t)
                self.vel = self._target
                until = min(self._due[0][0], t_end) if self._due else t_end
            if until - self.t > 0.0:
                out.append((until - self.t, self.vel.copy()))
            self.t = max(until, self.t)
        return out

    def _take(self, now: float) -> None:
        while self._due and self._due[0][0] <= now + _SAME:
            self._target = self._due.pop(0)[2]

    def _limit(self, vel: FloatArray, target: FloatArray) -> FloatArray:
        """One controller step from ``vel`` towards ``target`` within the model's limits."""
        m, h = self._model, self._period
        out = target.copy()
        if m.max_accel > 0.0:
            lin = self._linear
            change = target[:, lin] - vel[:, lin]
            size = np.sqrt(np.einsum("ij,ij->i", change, change))
            cap = m.max_accel * h
            scale = np.where(size > cap, cap / np.where(size > 0.0, size, 1.0), 1.0)
            out[:, lin] = vel[:, lin] + change * scale[:, None]
        a = self._angular
        if a is not None and m.max_turn_accel > 0.0:
            cap = m.max_turn_accel * h
            out[:, a] = vel[:, a] + np.clip(target[:, a] - vel[:, a], -cap, cap)
        return out
