"""ROS 2 robots for rehearsal (``zswarm robots ros2``): nodes that behave like real bases.

Each robot is a node of its own (``robot{i}``): it takes its cmd_vel (Twist or TwistStamped),
stops by itself when no command came for ``cmd_timeout_s`` (as base drivers do), integrates
its kinematics at ``rate_hz`` and publishes ``nav_msgs/msg/Odometry`` in its own odom frame,
starting at the origin (and, with ``pose_source="pose"``, ``geometry_msgs/msg/PoseStamped`` in
the world frame, as a motion-capture system would). Between a command and the motion stands
the scenario's robot model (``[robots]``: latency, the base's controller rate, acceleration
limits), run by ``world.base.Base`` as the simulator runs it, on the monotonic clock: the
physics follows the time that really passed, so a loaded process never slows its robots down.
Options add pose noise and velocity limits. One process runs any number of robots
(``--ids``), all on one executor: a process per robot would cost an interpreter, a DDS
participant and its threads each.

Single integrators are holonomic bases (linear.x, linear.y and angular.z in the body frame);
unicycles are differential drives (linear.x, angular.z; the exact arc for a held command).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry

from swarm.control import wrap
from swarm.scenario import RobotModel, Scenario
from world import cdr
from world.base import Base
from world.kinematics import unicycle_step
from world.ros2 import (
    CMD_MESSAGES,
    COMMAND_QOS,
    DECODE_CMD,
    NO_EVENTS_PUB,
    NO_EVENTS_SUB,
    POSE_QOS,
    RosContext,
    compose,
    limited,
    quaternion_of_yaw,
    stamp_now,
    topic,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RobotOptions:
    """How the rehearsal robots behave (``zswarm robots ros2 --help``)."""

    cmd_type: str = "twist"
    cmd_topic: str = "/robot{i}/cmd_vel"
    odom_topic: str = "/robot{i}/odom"
    pose_topic: str | None = None  # also publish PoseStamped there
    rate_hz: float = 50.0
    cmd_timeout_s: float = 0.5
    # latency, controller, acceleration limits
    model: RobotModel = field(default_factory=RobotModel)
    pose_noise_m: float = 0.0
    heading_noise_rad: float = 0.0
    max_speed: float = 0.0  # [m/s], 0: no limit
    max_turn_rate: float = 0.0  # [rad/s], 0: no limit
    reliable_odom: bool = False  # default: sensor-data QoS (best effort)
    world_frame: str = "world"
    seed: int = 0


class Robot:
    """One base: its node, its command, its pose in its odom frame (x, y, yaw).

    A command takes effect ``model.latency`` after it arrives; the base (``world.base``)
    turns the commands in effect into the velocity the motors hold, and the pose is
    integrated exactly over each stretch of held velocity, as a real base's motors respond
    between two odometry samples. Odometry is sampled at the process's rate and carries the
    velocity the motors hold (not the command).
    """

    def __init__(
        self,
        ros: RosContext,
        i: int,
        start: tuple[float, float, float],
        holonomic: bool,
        options: RobotOptions,
        rng: np.random.Generator,
    ) -> None:
        self.i, self.start, self._holonomic = i, start, holonomic
        self._opt, self._rng = options, rng
        self.node = ros.node(f"robot{i}")
        self.pose = (0.0, 0.0, 0.0)  # odom frame: the origin at the start
        self.cmd = (0.0, 0.0, 0.0)  # the command in effect (limited)
        self.last_cmd: tuple[float, float, float] | None = None  # last command received
        self.commands = 0
        self.last_cmd_wall = 0.0
        self.zeroed_wall = 0.0  # when a zero last followed a motion
        self.timeouts = 0
        self._cmd_at = -math.inf  # monotonic time the command took effect
        self._moved_at = time.monotonic()  # the pose is integrated up to here
        self._base = Base(
            options.model,
            1,
            width=3,
            linear=(0, 1) if holonomic else (0,),
            angular=None if holonomic else 2,
            t0=self._moved_at,
        )
        self._pending: deque[tuple[float, tuple[float, float, float]]] = deque()
        self._stopped_for_timeout = True
        self._lock = threading.Lock()
        self._sub = self.node.create_subscription(
            CMD_MESSAGES[options.cmd_type],
            topic(options.cmd_topic, i),
            self._on_cmd,
            COMMAND_QOS,
            event_callbacks=NO_EVENTS_SUB,
            raw=True,
        )
        self._decode = DECODE_CMD[options.cmd_type]
        odom_qos = COMMAND_QOS if options.reliable_odom else POSE_QOS
        self._odom_pub = self.node.create_publisher(
            Odometry, topic(options.odom_topic, i), odom_qos, event_callbacks=NO_EVENTS_PUB
        )
        self._pose_pub = (
            self.node.create_publisher(
                PoseStamped, topic(options.pose_topic, i), odom_qos, event_callbacks=NO_EVENTS_PUB
            )
            if options.pose_topic is not None
            else None
        )
        self._odom_frame, self._base_frame = f"robot{i}/odom", f"robot{i}/base_link"
        self.bad_commands = 0

    def _on_cmd(self, raw: bytes) -> None:
        try:
            v = self._decode(raw)
        except cdr.CdrError as exc:
            self.bad_commands += 1
            log.warning("robots: robot %d: dropped a command: %s", self.i, exc)
            return
        if not all(map(math.isfinite, v)):
            self.bad_commands += 1
            log.warning("robots: robot %d: dropped a command with a non-finite value", self.i)
            return
        now = time.monotonic()
        with self._lock:
            if not any(v) and self.last_cmd is not None and any(self.last_cmd):
                self.zeroed_wall = time.time()  # told to stop, after moving
            self.last_cmd, self.commands, self.last_cmd_wall = v, self.commands + 1, time.time()
            self._pending.append((now + self._opt.model.latency, v))
        if self._opt.model.latency == 0:
            self._take_commands(now)

    def _take_commands(self, now: float) -> None:
        """Every command due by ``now`` takes effect at its time, the watchdog in between."""
        with self._lock:
            due = []
            while self._pending and self._pending[0][0] <= now:
                due.append(self._pending.popleft())
        for at, cmd in due:
            self._watchdog(at)  # (the old one may have expired first)
            self._move_to(at)
            self._set(at, cmd)
            self._cmd_at, self._stopped_for_timeout = at, False
        self._watchdog(now)

    def _set(self, at: float, cmd: tuple[float, float, float]) -> None:
        """The command in effect from monotonic time ``at`` (the latency is behind it)."""
        vx, vy, wz = cmd
        if not self._holonomic:
            vy = 0.0  # a differential drive cannot strafe
        self.cmd = limited(vx, vy, wz, self._opt.max_speed, self._opt.max_turn_rate)
        self._base.command(at, np.array([self.cmd]), delayed=False)

    def _watchdog(self, t: float) -> None:
        """The driver's own watchdog: zero once the command is older than cmd_timeout_s at
        monotonic time ``t``, from the moment it expired."""
        stop_at = self._cmd_at + self._opt.cmd_timeout_s
        if self._stopped_for_timeout or t <= stop_at:
            return
        self._move_to(stop_at)
        self._stopped_for_timeout = True
        if any(self.cmd):  # (a robot told zero is stopped already)
            self._set(stop_at, (0.0, 0.0, 0.0))
            self.timeouts += 1
            log.info(
                "robots: robot %d: no command for %.2f s; stopped", self.i, self._opt.cmd_timeout_s
            )

    def _move_to(self, t: float) -> None:
        """Integrate the pose up to monotonic time ``t``, over each stretch of the velocity
        the base held."""
        if t <= self._moved_at:
            return
        self._moved_at = t
        for dt, vel in self._base.segments(t):
            vx, vy, wz = (float(v) for v in vel[0])
            x, y, yaw = self.pose
            if self._holonomic:
                mid = yaw + 0.5 * wz * dt
                c, s = math.cos(mid), math.sin(mid)
                self.pose = (
                    x + (c * vx - s * vy) * dt,
                    y + (s * vx + c * vy) * dt,
                    wrap(yaw + wz * dt),
                )
            else:
                q, th = unicycle_step(
                    np.array([[x, y]]),
                    np.array([yaw]),
                    np.array([vx]),
                    np.array([wz]),
                    dt,
                    0.0,
                    0.0,
                )
                self.pose = (float(q[0, 0]), float(q[0, 1]), float(th[0]))

    def tick(self, now: float) -> None:
        """One odometry sample at monotonic time ``now``."""
        self._take_commands(now)
        self._move_to(now)
        vx, vy, wz = (float(v) for v in self._base.vel[0])
        self._publish(vx, vy, wz)

    def _publish(self, vx: float, vy: float, wz: float) -> None:
        o = self._opt
        x, y, yaw = self.pose
        if o.pose_noise_m > 0:
            x, y = x + self._rng.normal(0, o.pose_noise_m), y + self._rng.normal(0, o.pose_noise_m)
        if o.heading_noise_rad > 0:
            yaw = wrap(yaw + self._rng.normal(0, o.heading_noise_rad))
        sec, ns = stamp_now()
        _, _, qz, qw = quaternion_of_yaw(yaw)
        self._odom_pub.publish(
            cdr.odometry(sec, ns, self._odom_frame, self._base_frame, x, y, qz, qw, vx, vy, wz)
        )
        if self._pose_pub is not None:
            xw, yw, tw = compose(self.start, x, y, yaw)
            _, _, qz, qw = quaternion_of_yaw(tw)
            self._pose_pub.publish(cdr.pose_stamped(sec, ns, o.world_frame, xw, yw, qz, qw))

    def summary(self) -> dict[str, Any]:
        with self._lock:
            last = list(self.last_cmd) if self.last_cmd is not None else None
            return {
                "last_command": last,
                "commands": self.commands,
                "last_command_wall": self.last_cmd_wall,
                "zeroed_wall": self.zeroed_wall,
                "timeouts": self.timeouts,
                "bad_commands": self.bad_commands,
                "pose_odom": list(self.pose),
                "pose_world": list(compose(self.start, *self.pose)),
            }


def run_robots(
    scenario: Scenario,
    ids: list[int],
    options: RobotOptions,
    stop: threading.Event,
    report: Path | None = None,
) -> int:
    """Run robots ``ids`` of ``scenario`` until ``stop``; write ``report`` (JSON: per robot
    its last command received, counts, final pose) at the end. Returns 0."""
    ros = RosContext()
    holonomic = scenario.kinematics != "unicycle"
    rng = np.random.default_rng(options.seed)
    robots = [
        Robot(
            ros,
            i,
            (
                float(scenario.positions[i, 0]),
                float(scenario.positions[i, 1]),
                float(scenario.headings[i]),
            ),
            holonomic,
            options,
            rng,
        )
        for i in ids
    ]
    # One timer for the process's robots: every timer is one more entity that each spin of
    # the executor waits on and one more wake-up.
    period = 1.0 / options.rate_hz

    def tick_all() -> None:
        now = time.monotonic()
        for r in robots:
            r.tick(now)

    robots[0].node.create_timer(period, tick_all)
    log.info(
        "robots: %d %s robots (%s) on %s, odometry at %g Hz%s",
        len(robots),
        "holonomic" if holonomic else "differential-drive",
        ", ".join(map(str, ids)),
        options.cmd_type,
        options.rate_hz,
        f", world poses on {options.pose_topic}" if options.pose_topic else "",
    )
    try:
        while not stop.is_set():
            ros.executor.spin_once(timeout_sec=0.1)
    finally:
        out = {str(r.i): r.summary() for r in robots}
        for r in robots:
            s = out[str(r.i)]
            log.info(
                "robots: robot %d: last command received %s after %d commands",
                r.i,
                s["last_command"],
                s["commands"],
            )
        if report is not None:
            tmp = report.with_suffix(".tmp")
            tmp.write_text(json.dumps({"robots": out}, indent=2) + "\n")
            tmp.replace(report)
        ros.close()
    return 0
