"""MemberNode: the zenoh shell of one swarm member (an agent or the leader).

Reads its own odometry, the poses of its communication set N_i and a range scan M_i (from
the odometry when the world carries it, else by querying its own sense key); computes its
control law (a subclass's :meth:`MemberNode.law`); publishes its command and its pose.
Subscribes to nothing else.

Lockstep: odom_k → publish pose_k → wait for pose_k of every live neighbour → scan_k → cmd_k.
A repeated odom_k (the world's retransmit) repeats pose_k and cmd_k, so a lost message only
delays the tick. When the scan rides in the odometry (or the law needs none) the whole tick runs
in zenoh's callbacks: odom_k's callback publishes pose_k, and the callback of the neighbour pose
that completes the tick computes and publishes cmd_k. Nothing there blocks (put only queues;
lockstep traffic is a few messages a tick), and it saves two thread hand-offs per tick (fig1 in
lockstep: BENCHMARKS.md). A sense query (``--sense query``) blocks, so that tick runs on the
loop's thread. Realtime: every dt, with the latest data held; stale odometry → zero command.

A neighbour whose token is gone, or (realtime) whose pose is older than ``stale_s``, is flagged
stale (logged once when it goes stale and once when it is fresh again); its last pose stays in
the law: the links are static (the paper's N_i), and the world holds a robot that has stopped
talking where its last pose says (README "Faults and stale data").
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import zenoh

from swarm import codec, control, keys, msgs
from swarm.bus import Inbox, StatsReporter, direct, stream_congestion, undeclare_all
from swarm.drops import DropCounter
from swarm.errors import Rejected
from swarm.lifecycle import ParentWatch
from swarm.scenario import AgentConfig

__all__ = ["MemberNode"]

log = logging.getLogger(__name__)

_RETRY_S = 0.5          # lockstep: wait this long for a scan reply before retrying


@dataclass
class _Neighbour:
    pose: msgs.Pose | None = None
    alive: bool = True   # lockstep waits for a neighbour until its token is seen to go
    at: float = -float("inf")     # monotonic time its last pose arrived [s]
    stale: bool = False           # token gone, or (realtime) pose older than stale_s


class MemberNode:
    """The controller shell of swarm member ``agent_id``.

    Args:
        config: this member's part of the scenario (id, N_i, potential, rates, kinematics).
        session: an open zenoh session (owned by the caller).
        mode: ``lockstep`` or ``realtime``.
        neighbours: the ids whose poses this member's law uses (N_i for an agent; default
            the config's).
        role: ``agent`` or ``leader``: the leader declares ``alive/leader/{i}`` too.
        uses_scan: whether the law needs the range scan (else no sense query is made).
        stale_s: realtime: odometry older than this [s] makes the command zero.
    """

    def __init__(self, config: AgentConfig, session: zenoh.Session,
                 mode: Literal["lockstep", "realtime"], *,
                 neighbours: tuple[int, ...] | None = None, role: keys.Role = "agent",
                 uses_scan: bool = True, stale_s: float = 0.5) -> None:
        agent_id = config.agent_id
        self.agent_id, self.mode, self._session = agent_id, mode, session
        self.role = role
        self.potential = config.potential
        self._dt, self._max_speed = config.run.dt, config.run.max_speed
        self._max_turn_rate, self.kinematics = config.run.max_turn_rate, config.kinematics
        if neighbours is None:
            neighbours = config.neighbours
        self._stale_s, self._uses_scan = stale_s, uses_scan
        ns = self._ns = config.namespace
        self._nbrs = {j: _Neighbour() for j in neighbours}
        self.drops = DropCounter(f"{role} {agent_id}", log)
        self._events = Inbox()
        self._lock = threading.Lock()              # neighbours, pending tick, drop counters
        self._tick_lock = threading.RLock()        # the lockstep tick (taken before _lock)
        self._odom: msgs.Odom | None = None
        self._odom_at = -float("inf")
        self._odom_stale = False
        self._pending: int | None = None         # lockstep tick waiting for neighbours
        self._inline = False                     # lockstep: this tick runs in callbacks
        self._done_tick = -1
        self._last_pose: bytes | None = None
        self._last_cmd: bytes | None = None
        self.stop_event = threading.Event()
        self.ticks_done = 0

        cc = stream_congestion(mode)
        # Not express: a tick's pose and command leave in one batch (one write, one wake-up
        # of the router); on a plain thread express gained no latency (BENCHMARKS.md).
        self._pose_pub = session.declare_publisher(keys.pose(ns, agent_id), congestion_control=cc)
        self._cmd_pub = session.declare_publisher(keys.cmd(ns, agent_id), congestion_control=cc)
        self._querier = session.declare_querier(keys.sense(ns, agent_id), timeout=_RETRY_S)
        self._subs = [
            session.declare_subscriber(keys.odom(ns, agent_id), direct(self._on_odom_sample)),
            session.declare_subscriber(keys.control(ns), self._events.handler("control")),
            *(session.declare_subscriber(keys.pose(ns, j), direct(self._on_pose))
              for j in self._nbrs),
        ]
        # Presence of the communication set only: this agent watches nobody else.
        self._alive_subs = [
            session.liveliness().declare_subscriber(keys.alive(ns, "agent", j),
                                                    self._events.liveliness(), history=True)
            for j in self._nbrs]
        self._stats = StatsReporter(session, keys.stats(ns, role, agent_id), role, agent_id,
                                    self.drops)
        self._extra = self.subscribe(session)
        # Declared last: presence means every subscription above is in place. Every member,
        # the leader included, is a robot under alive/agent/{i}; the leader says so too.
        self._tokens = [session.liveliness().declare_token(keys.alive(ns, "agent", agent_id))]
        if role != "agent":
            self._tokens.append(session.liveliness().declare_token(
                keys.alive(ns, role, agent_id)))

    # ---- what a member's law adds ---------------------------------------------------------
    def law(self, q_i: codec.FloatArray, neighbours: control.Rows,
            offsets: control.Rows) -> codec.FloatArray:
        """u_i (2,) [m/s] before saturation, from own position, neighbour positions (M, 2)
        and sensed offsets (S, 2) (rows: lists of (x, y), not arrays)."""
        raise NotImplementedError

    def subscribe(self, session: zenoh.Session) -> list[zenoh.Subscriber[None]]:
        """Extra subscriptions of a subclass (their events reach :meth:`handle_extra`)."""
        return []

    def handle_extra(self, kind: str, key: str, payload: bytes) -> None:
        """An event from :meth:`subscribe`'s subscriptions, on the loop's thread."""

    # ---- zenoh callbacks: decode and store (poses), or queue (the rest); no zenoh calls ----
    def _on_pose(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            j = keys.agent_id_of(self._ns, key)
            pose = codec.decode(sample.payload.to_bytes(), msgs.Pose, agent_id=j)
        except Rejected as exc:
            with self._lock:
                self.drops.drop(exc, key)
            return
        with self._lock:
            nb = self._nbrs[j]
            # realtime keeps the latest arrival: a resumed world's ticks may go back
            if nb.pose is None or pose.tick >= nb.pose.tick or self.mode == "realtime":
                nb.pose, nb.at = pose, time.monotonic()
            wake = self._ready_locked()
        if wake:                                   # only the pose that completes a tick acts
            if self._inline:
                self._try_lockstep()
            else:
                self._events.put("ready", key)

    def _on_odom_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            odom = codec.decode(sample.payload.to_bytes(), msgs.Odom, agent_id=self.agent_id)
        except Rejected as exc:
            with self._lock:
                self.drops.drop(exc, key)
            return
        if self.mode == "realtime":
            with self._lock:
                self._odom, self._odom_at = odom, time.monotonic()
        elif odom.scan is not None or not self._uses_scan:
            self._on_odom(odom)                    # the whole tick on this thread
        else:                                      # the tick's sense query blocks: the loop
            self._events.put("odom", key, sample.payload.to_bytes())

    def request_stop(self) -> None:
        """Thread- and signal-safe: ask the loop to exit."""
        self.stop_event.set()
        self._events.put("stop")

    # ---- the loop -------------------------------------------------------------------------
    def run(self, *, parent: ParentWatch | None = None) -> int:
        """Serve until stopped; returns the exit status (0)."""
        next_tick = time.monotonic()
        while not self.stop_event.is_set():
            if parent is not None and parent.orphaned():
                log.warning("%s %d: launcher gone, exiting", self.role, self.agent_id)
                break
            timeout = max(0.0, next_tick - time.monotonic()) if self.mode == "realtime" else 0.25
            event = self._events.get(timeout)
            if event is not None:
                self._handle(*event)
            if self.mode == "realtime" and time.monotonic() >= next_tick:
                self._realtime_tick()
                next_tick += self._dt
                if next_tick < time.monotonic() - self._dt:     # fell behind: do not burst
                    next_tick = time.monotonic() + self._dt
            with self._lock:
                self._stats.poll()
        with self._lock:
            self._stats.poll(force=True)
        return 0

    def _handle(self, kind: str, key: str, payload: bytes) -> None:
        if kind == "ready":
            self._try_lockstep()
            return
        if kind == "alive":
            j = keys.agent_id_of(self._ns, key)
            if j in self._nbrs:
                with self._lock:
                    self._nbrs[j].alive = payload == b"1"
                if payload != b"1":
                    self._nbrs[j].stale = True
                    log.warning("%s %d: neighbour %d is gone; keeping its last pose (stale)",
                                self.role, self.agent_id, j)
                elif self._nbrs[j].stale:
                    self._nbrs[j].stale = self.mode == "realtime"   # until a fresh pose
                    log.warning("%s %d: neighbour %d is back", self.role, self.agent_id, j)
                self._try_lockstep()
            return
        try:
            if kind == "odom":
                self._on_odom(codec.decode(payload, msgs.Odom, agent_id=self.agent_id))
            elif kind == "control":
                if codec.decode(payload, msgs.Control).command == "stop":
                    self.stop_event.set()
            else:
                self.handle_extra(kind, key, payload)
        except Rejected as exc:
            with self._lock:
                self.drops.drop(exc, key)

    def _on_odom(self, odom: msgs.Odom) -> None:
        """Lockstep: odom_k arrived (a callback's thread when inline, else the loop's)."""
        with self._tick_lock:
            in_hand = max(self._done_tick, -1 if self._pending is None else self._pending)
            if odom.tick < in_hand:
                return      # older than the tick in hand: not the world's (a second source)
            self._odom, self._odom_at = odom, time.monotonic()
            self._inline = odom.scan is not None or not self._uses_scan
            if odom.tick <= self._done_tick:       # the world retransmits: repeat ourselves
                if odom.tick == self._done_tick and self._last_pose and self._last_cmd:
                    self._pose_pub.put(self._last_pose)
                    self._cmd_pub.put(self._last_cmd)
                return
            with self._lock:
                self._pending = odom.tick
            self._last_pose = codec.encode(codec.pose(self.agent_id, odom.tick, odom.time,
                                                      np.array([odom.x, odom.y]), odom.theta))
            self._pose_pub.put(self._last_pose)
            self._try_lockstep()

    def _ready_locked(self) -> bool:
        """Lockstep: the pending tick has pose_k of every live neighbour (hold the lock)."""
        k = self._pending
        if k is None:
            return False
        return all(not nb.alive or (nb.pose is not None and nb.pose.tick >= k)
                   for nb in self._nbrs.values())

    def _try_lockstep(self) -> None:
        """Publish cmd_k if the pending tick has everything it needs."""
        if self.mode != "lockstep":
            return
        with self._tick_lock:
            odom = self._odom
            with self._lock:
                if odom is None or not self._ready_locked():
                    return
                k = self._pending
            assert k is not None
            assert odom.tick == k
            offsets = self._scan(odom)
            if offsets is None:
                return                             # the world will retransmit odom_k
            u, wz, saturated = self._command(odom, offsets)
            self._last_cmd = codec.encode(codec.cmd(self.agent_id, k, odom.time, u, wz=wz,
                                                    saturated=saturated))
            self._cmd_pub.put(self._last_cmd)
            with self._lock:
                self._pending = None
            self._done_tick = k
            self.ticks_done += 1

    def stale_neighbours(self) -> list[int]:
        """Neighbours flagged stale now (token gone, or realtime pose older than stale_s)."""
        return [j for j, nb in self._nbrs.items() if nb.stale]

    def _watch_staleness(self, now: float) -> bool:
        """Realtime: flag stale data, logging each change once. Returns whether the own
        odometry is stale (then the command is zero)."""
        age = now - self._odom_at
        stale = age > self._stale_s
        if stale != self._odom_stale:
            self._odom_stale = stale
            if stale:
                log.warning("%s %d: odometry %.3f s old (> %.3f s); commanding zero "
                            "(wall %.6f)", self.role, self.agent_id, age, self._stale_s,
                            time.time())
            else:
                log.warning("%s %d: odometry fresh again (wall %.6f)", self.role,
                            self.agent_id, time.time())
        with self._lock:
            changed = []
            for j, nb in self._nbrs.items():
                now_stale = not nb.alive or now - nb.at > self._stale_s
                if now_stale != nb.stale and nb.pose is not None:
                    nb.stale = now_stale
                    changed.append((j, now_stale, now - nb.at))
        for j, now_stale, pose_age in changed:
            if now_stale:
                log.warning("%s %d: neighbour %d's pose is %.2f s old; keeping it (stale)",
                            self.role, self.agent_id, j, pose_age)
            else:
                log.warning("%s %d: neighbour %d is fresh again", self.role, self.agent_id, j)
        return stale

    def _heard_every_neighbour(self) -> bool:
        """Realtime start: every live neighbour's pose has arrived once. Until then the
        member holds still: a law over part of N_i is not the paper's, and V can rise under
        it (FAULTS.md)."""
        with self._lock:
            return all(nb.pose is not None or not nb.alive for nb in self._nbrs.values())

    def _realtime_tick(self) -> None:
        with self._lock:                           # the odometry callback writes both
            odom = self._odom
        if odom is None:
            return                                 # not started: the world has not spoken
        if self._watch_staleness(time.monotonic()):
            u, wz, saturated = np.zeros(2), 0.0, False   # stale odometry: stand still
        else:
            self._pose_pub.put(codec.encode(codec.pose(
                self.agent_id, odom.tick, odom.time, np.array([odom.x, odom.y]), odom.theta)))
            offsets = self._scan(odom)
            if offsets is None:
                u, wz, saturated = np.zeros(2), 0.0, False   # blind: no range data, stop
            elif not self._heard_every_neighbour():
                u, wz, saturated = np.zeros(2), 0.0, False   # the law needs all of N_i
            else:
                u, wz, saturated = self._command(odom, offsets)
        self._cmd_pub.put(codec.encode(codec.cmd(self.agent_id, odom.tick, odom.time, u, wz=wz,
                                                 saturated=saturated)))
        self.ticks_done += 1

    def _scan(self, odom: msgs.Odom) -> control.Rows | None:
        """This tick's offsets (S, 2) as rows: from the odometry if carried, else a sense
        query."""
        if not self._uses_scan:
            return []
        if odom.scan is not None:
            return codec.offset_rows(odom.scan)
        for reply in self._querier.get(parameters=f"tick={odom.tick}"):
            if reply.ok is None:
                continue
            try:
                scan = codec.decode(reply.ok.payload.to_bytes(), msgs.Scan,
                                    agent_id=self.agent_id)
            except Rejected as exc:
                with self._lock:
                    self.drops.drop(exc, str(reply.ok.key_expr))
                continue
            if self.mode == "lockstep" and scan.tick != odom.tick:
                continue
            return codec.offset_rows(scan.offsets)
        return None

    def _command(self, odom: msgs.Odom,
                 offsets: control.Rows) -> tuple[codec.FloatArray, float, bool]:
        with self._lock:
            nbr_q = [(nb.pose.x, nb.pose.y) for nb in self._nbrs.values() if nb.pose is not None]
        return control.robot_command(self.law(np.array([odom.x, odom.y]), nbr_q, offsets),
                                     odom.theta, self.kinematics, self._max_speed,
                                     self._max_turn_rate, self._dt)

    def close(self) -> None:
        """Undeclare everything; the caller closes the session."""
        undeclare_all(*self._tokens, *self._subs, *self._extra, *self._alive_subs)
