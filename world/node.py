"""WorldNode: the world's contract on zenoh, over a plant (``world.plant``).

Drives the plant (the simulator, or a bridge to real robots) from each robot's latest
command, publishes each robot's odometry to that robot only, serves range sensing on
``{ns}/sense/{i}`` from the observed poses, and publishes ground truth. Agents, leader and
observer cannot tell one plant from another.

Start barrier: nothing moves until every expected agent's liveliness token is present, every
odometry publisher and the truth publisher have a matching subscriber.

lockstep: for each k, odom_k to every live robot; wait for cmd_k of every live robot
(retransmitting odom_k every ``retransmit_s`` to those missing); truth_k; integrate dt.
A robot whose token is gone is not waited for and holds still. The command that completes a
tick steps the world and sends the next odometry from its own callback (puts only queue), so
a tick costs no hand-off to the loop's thread; the loop retransmits and follows liveliness.
A tick whose messages would not fit in zenoh's send queue is stepped on the loop's thread
instead (``INLINE_BURST_MAX``).
realtime: every dt of wall time, apply each robot's latest command (zero once older than
``cmd_timeout_s``: the motor driver's watchdog stops the robot, and zero for a robot whose
pose the plant reports stale), let the plant advance where it steps, then publish. A plant
that cannot step (real robots) runs in realtime only. Every robot is commanded zero when the
run ends and at close.

Overload (realtime): a command is applied only if it was computed from odometry at most
``max_lag`` ticks old (a command carries the tick of the odometry it answers). On a machine
that cannot keep up, agents answer late, from poses the robots have left: such a command is
replaced by zero, so a robot moves only on what it saw at most ``max_lag`` periods ago and
slows down or stops instead of running into another. Each tick's truth says which robots
were held for a late command (``held``) and how far behind its clock the world was
(``late``); the observer's report sums them up (``overload``).

Faults (README "Faults and stale data"): the state is persisted (``state_path``, see
``world.state``) and a world built with ``resume`` goes on from it; the last ``history_s`` of
truth is served on ``{ns}/world/history`` for an observer that missed ticks; a robot's token
going and coming back, and its commands going stale, are logged with the wall time.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt
import zenoh

from swarm import codec, keys, msgs
from swarm.bus import Inbox, StatsReporter, direct, matching, stream_congestion, undeclare_all
from swarm.drops import DropCounter
from swarm.errors import Rejected, UsageError
from swarm.lifecycle import ParentWatch
from swarm.scenario import Scenario
from swarm.trajectory import OVERLOAD_SHARE
from world.plant import Plant, SimPlant
from world.sensing import SpatialGrid
from world.state import StateWriter, WorldState, snapshot

log = logging.getLogger(__name__)

MAX_LAG_TICKS = 5     # realtime: a command answering odometry older than this is not applied
                      # (the watchdog's 5 dt, for the data a command answers; FAULTS.md,
                      # "Why the overload rule's defaults")
# [s] over real robots (a plant that cannot step) the bound is at least this much time, twice
# the bridge's own p99 command -> pose round trip, so that real robots' normal latency does not
# hold them (BENCHMARKS.md, "Bridge to ROS 2"; FAULTS.md, "Why the overload rule's defaults")
BRIDGE_MIN_LAG_S = 0.1
SLIP_S = 0.1          # [s] realtime: a world this far behind its clock (stopped, starved)
                      # restarts its clock from now instead of bursting the missed ticks
RESUME_WAIT_S = 5.0   # [s] a resumed world waits at most this long for its subscribers
# [bytes] lockstep: a tick whose odometry and truth took more than this is stepped on the
# loop's thread. The command callback runs on a zenoh worker that also sends
# (swarm.bus.CLIENT_RUNTIME): a burst beyond the send queue (2 batches of 64 KB) would block it
# on a queue only those workers drain. A quarter of it leaves room for a batch in flight.
INLINE_BURST_MAX = 32 * 1024


class BarrierTimeout(RuntimeError):
    """The expected processes did not all appear in time."""


class WorldNode:
    """The world of ``scenario``.

    Args:
        scenario: the scenario (positions, kinematics, dt, duration).
        session: an open zenoh session (owned by the caller).
        mode: ``lockstep`` or ``realtime``.
        scan_in_odom: carry each robot's scan in its odometry (a simulator's shortcut that
            spares the sense query; the queryable is served either way).
        expect_observer: hold the start until an observer's truth subscriber is present.
        cmd_timeout_s: realtime command watchdog [s].
        max_lag_ticks: realtime: apply a command only if computed from odometry at most
            this many ticks old (None: MAX_LAG_TICKS; over a plant that cannot step, at least
            BRIDGE_MIN_LAG_S of ticks).
        retransmit_s: lockstep: resend odom_k to robots silent this long [s].
        state_path: persist the state there once running (atomically, every
            ``world.state.STATE_PERIOD_S`` and at close); None: not persisted.
        resume: a persisted state to go on from (realtime): its tick, time and poses.
        history_s: keep this much of the latest truth for ``{ns}/world/history`` [s].
        plant: the robots (default: the simulator of ``scenario``, from ``resume``'s poses
            if given); the node closes it.

    Raises:
        UsageError: lockstep with a plant that cannot step on demand.
    """

    def __init__(self, scenario: Scenario, session: zenoh.Session,
                 mode: Literal["lockstep", "realtime"], *, scan_in_odom: bool = False,
                 expect_observer: bool = True, cmd_timeout_s: float | None = None,
                 max_lag_ticks: int | None = None,
                 retransmit_s: float = 0.25, state_path: Path | None = None,
                 resume: WorldState | None = None, history_s: float = 30.0,
                 inline_burst_max: int = INLINE_BURST_MAX, plant: Plant | None = None) -> None:
        if plant is not None and mode == "lockstep" and not plant.steps:
            raise UsageError("--mode lockstep: these robots cannot be stepped on demand; "
                                "a bridge to real robots runs in realtime only")
        self.scenario, self.mode, self._session = scenario, mode, session
        ns = self._ns = scenario.namespace
        n = self.n = scenario.n
        self._unicycle = scenario.kinematics == "unicycle"
        self._dt = scenario.run.dt
        self._scan_in_odom, self._expect_observer = scan_in_odom, expect_observer
        self._cmd_timeout = cmd_timeout_s if cmd_timeout_s is not None else 5 * self._dt
        if max_lag_ticks is not None and max_lag_ticks < 0:
            raise UsageError(f"--max-lag: must be >= 0 ticks, got {max_lag_ticks}")
        self._retransmit = retransmit_s
        self.tick = 0
        self.resumed = resume is not None
        if resume is not None:
            self.tick = resume.tick
        if plant is None:
            plant = SimPlant.of(scenario, *(resume.arrays() if resume is not None else ()))
        self._plant = plant
        self._max_lag = (max_lag_ticks if max_lag_ticks is not None
                         else MAX_LAG_TICKS if plant.steps
                         else max(MAX_LAG_TICKS, math.ceil(BRIDGE_MIN_LAG_S / self._dt - 1e-9)))
        seen = plant.observe()
        # fresh until observed otherwise: a robot without a pose yet (a resumed bridge's)
        # then gets its "stale" line at the first observation
        self.q, self.theta, self.pose_fresh = seen.q, seen.theta, np.ones(n, dtype=bool)
        self._stale_since = np.full(n, np.nan)     # wall time a robot's pose went stale
        self.pose_stale_events = 0
        self._history: deque[tuple[int, bytes]] = deque(
            maxlen=max(1, round(history_s / self._dt)))
        self._lost_at: dict[int, float] = {}       # robot -> wall time its token went
        self._cmd_stale = np.zeros(n, dtype=bool)   # realtime watchdog holding the robot
        self._stop_open = np.zeros(n, dtype=bool)   # a logged stop not yet over
        self._stop_began = np.zeros((n, 2))         # (command age [s], wall time) at a stop
        self.watchdog_stops = self.brief_stops = self._brief_logged = 0
        # overload (realtime): robots held this tick for a late command, how late the tick
        # was [s], and the run's counts (robot-ticks) for the summary and the warning
        self._held = np.zeros(n, dtype=bool)
        self._late = 0.0
        self.overload = {"robot_ticks": 0, "held": 0, "lagging": 0, "late_ticks": 0}
        self._window = [0, 0, time.monotonic()]    # robot-ticks, held, since
        self._t0 = 0.0
        self._published: tuple[int, npt.NDArray[np.float64], npt.NDArray[np.float64]] | None = None
        self.drops = DropCounter("world", log)
        self.stop_event = threading.Event()
        self.alive = np.zeros(n, dtype=bool)
        self._events = Inbox()
        self._u = np.zeros((n, 2))
        self._sat = np.zeros(n, dtype=bool)
        self._cmd_tick = np.full(n, -1)
        self._cmd_at = np.full(n, -np.inf)
        self._lock = threading.Lock()
        self._tick_lock = threading.RLock()       # lockstep: stepping (taken before _lock)
        self._finished = threading.Event()        # lockstep: the final tick is out
        self._sent_at = 0.0                       # lockstep: when odom_k last went out
        self._started = False                     # lockstep: past the barrier
        self._inline_burst_max = inline_burst_max
        self._burst = 0                           # lockstep: bytes the tick in hand sent
        self.loop_steps = 0                       # lockstep: ticks stepped on the loop's thread
        self._ticks = scenario.run.ticks
        self._grid = SpatialGrid(self.q.copy(), scenario.potential.d)
        self._grid_tick = 0

        # Not express: a tick's odometry (and truth) leave in one burst that zenoh batches into
        # a few writes, which the router reads at once (BENCHMARKS.md, "lockstep after the
        # callback-driven tick").
        self._odom_pubs = [session.declare_publisher(keys.odom(ns, i),
                                                     congestion_control=stream_congestion(mode))
                           for i in range(n)]
        # truth goes to the observer, which records every tick it gets: must-arrive
        self._truth_pub = session.declare_publisher(
            keys.truth(ns), congestion_control=zenoh.CongestionControl.BLOCK)
        self._subs = [session.declare_subscriber(keys.all_cmds(ns), direct(self._on_cmd)),
                      session.declare_subscriber(keys.control(ns), self._events.handler("control"))]
        self._alive_sub = session.liveliness().declare_subscriber(
            keys.alive_of(ns, "agent"), direct(self._on_robot_token), history=True)
        self._observer_sub = session.liveliness().declare_subscriber(
            keys.alive(ns, "observer"), self._events.liveliness(), history=True)
        self.observer_alive = False
        self._sense = session.declare_queryable(keys.all_sense(ns),
                                                zenoh.handlers.FifoChannel(1024))
        self._sense_thread = threading.Thread(target=self._serve_sense, name="sense",
                                              daemon=True)
        self._sense_thread.start()
        self._history_q = session.declare_queryable(keys.history(ns),
                                                    zenoh.handlers.FifoChannel(16))
        self._history_thread = threading.Thread(target=self._serve_history, name="history",
                                                daemon=True)
        self._history_thread.start()
        self._writer = (StateWriter(state_path, self._state) if state_path is not None
                        else None)
        self._stats = StatsReporter(session, keys.stats(ns, "world"), "world", 0, self.drops)
        self._token = session.liveliness().declare_token(keys.alive(ns, "world"))

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        """Decode and store a command; wake the loop only when it completes the tick."""
        key = str(sample.key_expr)
        try:
            i = keys.member_of(self._ns, key, self.n)
            c = codec.decode(sample.payload.to_bytes(), msgs.Cmd, agent_id=i)
        except Rejected as exc:
            with self._lock:
                self.drops.drop(exc, key)
            return
        with self._lock:
            # realtime takes the latest command, whatever its tick: after a resume from an
            # earlier state the ticks go back, and a single publisher's samples arrive in order
            if self.mode == "lockstep" and c.tick < self._cmd_tick[i]:
                return
            self._cmd_tick[i], self._cmd_at[i] = c.tick, time.monotonic()
            # single integrator: (vx, vy) world frame; unicycle: (v, ω) body frame
            self._u[i] = (c.vx, c.wz) if self._unicycle else (c.vx, c.vy)
            self._sat[i] = c.saturated
            complete = self.mode == "lockstep" and not (
                self.alive & (self._cmd_tick < self.tick)).any()
        if complete and self._started:
            if self._burst <= self._inline_burst_max:
                self._advance()
            else:                                  # too much to queue on zenoh's thread
                self._events.put("advance")

    def request_stop(self) -> None:
        self.stop_event.set()
        self._events.put("stop")

    # ---- sensing --------------------------------------------------------------------------
    def _serve_sense(self) -> None:
        for query in self._sense:                  # ends when the queryable is undeclared
            with query:                            # no reply to a bad query: counted
                key = str(query.key_expr)
                try:
                    i = keys.member_of(self._ns, key, self.n)
                except Rejected as exc:
                    with self._lock:
                        self.drops.drop(exc, key)
                    continue
                with self._lock:
                    grid, tick = self._grid, self._grid_tick
                scan = codec.scan(i, tick, tick * self._dt, grid.offsets(i))
                query.reply(query.key_expr, codec.encode(scan))

    def _serve_history(self) -> None:
        """Replies to ``{ns}/world/history?from=K;to=L``: every truth held with K <= tick <= L,
        in tick order (both bounds optional)."""
        for query in self._history_q:              # ends when the queryable is undeclared
            with query:
                try:
                    lo = int(query.parameters.get("from") or 0)
                    hi = int(query.parameters.get("to") or -1)
                except ValueError:
                    query.reply_err(b"from and to must be integers")
                    continue
                with self._lock:
                    held = [b for k, b in self._history if k >= lo and (hi < 0 or k <= hi)]
                for payload in held:
                    query.reply(query.key_expr, payload)

    def _snapshot(self) -> SpatialGrid:
        grid = SpatialGrid(self.q.copy(), self.scenario.potential.d)
        with self._lock:
            self._grid, self._grid_tick = grid, self.tick
        return grid

    # ---- events ---------------------------------------------------------------------------
    def _drain(self, timeout: float) -> None:
        """Handle queued events, waiting at most ``timeout`` [s] for the first."""
        event = self._events.get(timeout)
        while event is not None:
            self._handle(*event)
            event = self._events.get_nowait()

    def _handle(self, kind: str, key: str, payload: bytes) -> None:
        if kind == "stop":
            return
        if kind == "advance":
            self.loop_steps += 1
            self._advance()
            return
        if kind == "alive" and key == keys.alive(self._ns, "observer"):
            self.observer_alive = payload == b"1"
            return
        if kind == "robot":
            up, wall = payload.split(b" ")
            self._presence_changed(keys.agent_id_of(self._ns, key), up == b"1", float(wall))
            if up != b"1" and self.mode == "lockstep" and self._started:
                self._advance()                    # it is no longer waited for
            return
        try:
            if kind == "control" and codec.decode(payload, msgs.Control).command == "stop":
                self.stop_event.set()
        except Rejected as exc:
            with self._lock:
                self.drops.drop(exc, key)

    def _on_robot_token(self, sample: zenoh.Sample) -> None:
        """A robot's token came or went: the robot is held (or free) from this moment, on
        zenoh's receiving thread, whatever the loop is doing; the loop logs it."""
        key, up = str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT
        try:
            i = keys.agent_id_of(self._ns, key)
        except ValueError:
            return
        if not 0 <= i < self.n:
            return
        with self._lock:
            if up and not self.alive[i]:
                self._cmd_at[i] = -np.inf          # no command yet: held until its first
            self.alive[i] = up
        self._events.put("robot", key, f"{int(up)} {time.time():.6f}".encode())

    def _presence_changed(self, i: int, up: bool, wall: float) -> None:
        """One line when robot i's token goes, and when it comes back, with the wall time it
        was seen (so the detection latency can be measured against the fault)."""
        if not up:
            self._lost_at[i] = wall
            log.warning("world: robot %d lost its token at tick %d; holding it (wall %.6f)",
                        i, self.tick, wall)
        elif i in self._lost_at:
            log.warning("world: robot %d is back at tick %d after %.2f s; its odometry "
                        "resumes (wall %.6f)", i, self.tick, wall - self._lost_at.pop(i), wall)

    def _watch_commands(self, fresh: npt.NDArray[np.bool_], now: float) -> None:
        """Log the watchdog's stops: a live robot whose last command is older than
        ``cmd_timeout`` is stopped. The robots whose stop lasts past one tick get a line
        (each with its command's age and the wall time when its stop began: one line for a
        stall that stops them all), and another when their commands are fresh again. A stop
        over by the next tick (a command a little late: a loaded machine makes them now and
        then) is only counted, in the next line and in the run's summary."""
        with self._lock:
            had = np.isfinite(self._cmd_at)
            alive = self.alive.copy()
            stale = alive & had & ~fresh
            age = now - self._cmd_at
        if not stale.any() and not self._cmd_stale.any():
            return                                 # the usual tick: nothing to say
        self._stop_open &= alive                   # a robot gone is held for that reason
        began = stale & ~self._cmd_stale
        self.watchdog_stops += int(began.sum())
        self._stop_began[began, 0] = age[began]
        self._stop_began[began, 1] = time.time()
        lasting = np.flatnonzero(stale & self._cmd_stale & ~self._stop_open)
        if lasting.size:
            log.warning("world: watchdog stopping %s (> %.3f s; %d brief stop(s) before)",
                        ", ".join(f"robot {i} (command {self._stop_began[i, 0]:.3f} s old at "
                                  f"wall {self._stop_began[i, 1]:.6f})" for i in lasting),
                        self._cmd_timeout, self.brief_stops - self._brief_logged)
            self._brief_logged = self.brief_stops
            self._stop_open[lasting] = True
        ended = self._cmd_stale & ~stale & alive
        over = np.flatnonzero(ended & self._stop_open)
        if over.size:
            log.info("world: commands fresh again: %s (wall %.6f)", ", ".join(
                f"robot {i} after {time.time() - self._stop_began[i, 1]:.3f} s" for i in over),
                time.time())
        self.brief_stops += int((ended & ~self._stop_open).sum())
        self._stop_open &= ~ended
        self._cmd_stale = stale

    # ---- the run --------------------------------------------------------------------------
    def wait_resumed(self, timeout_s: float = RESUME_WAIT_S) -> None:
        """The barrier of a resumed world: no waiting for every robot (a missing one is held,
        as always, and joins when its token comes); asks the bus who is present, then waits at
        most ``timeout_s`` for their odometry subscribers and the observer's truth subscriber,
        so that the first ticks after the restart are not lost."""
        ns = self._ns
        present = set()
        for reply in self._session.liveliness().get(keys.alive_of(ns, "agent"), timeout=2.0):
            if reply.ok is not None:
                try:
                    present.add(keys.agent_id_of(ns, str(reply.ok.key_expr)))
                except ValueError:
                    continue
        observer = any(r.ok is not None for r in self._session.liveliness().get(
            keys.alive(ns, "observer"), timeout=2.0))
        with self._lock:
            for i in present:
                if 0 <= i < self.n:
                    self.alive[i] = True
        self.observer_alive = self.observer_alive or observer
        deadline = time.monotonic() + timeout_s
        while not self.stop_event.is_set() and time.monotonic() < deadline:
            self._drain(0.01)
            odom_ok = all(matching(self._odom_pubs[i]) for i in np.flatnonzero(self.alive))
            truth_ok = not self.observer_alive or matching(self._truth_pub)
            if odom_ok and truth_ok:
                break
        self._observe()
        log.warning("world: resumed at tick %d (t = %.2f s) with robots %s present%s",
                    self.tick, self.tick * self._dt, sorted(np.flatnonzero(self.alive).tolist()),
                    "" if self.observer_alive else "; no observer")

    def wait_ready(self, timeout_s: float) -> None:
        """The start barrier.

        Raises:
            BarrierTimeout: not everything appeared within ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        last_report = 0.0
        while not self.stop_event.is_set():
            self._drain(0.01)
            odom_ok = all(matching(p) for p in self._odom_pubs)
            truth_ok = not self._expect_observer or (
                self.observer_alive and matching(self._truth_pub))
            no_pose = self._plant.missing()
            if self.alive.all() and odom_ok and truth_ok and not no_pose:
                self._observe()
                log.info("world: all %d robots and the observer present; starting", self.n)
                return
            now = time.monotonic()
            poses = f", robots without a pose {no_pose}" if no_pose else ""
            if now >= deadline:
                missing = [i for i in range(self.n) if not self.alive[i]]
                raise BarrierTimeout(f"world: start barrier timed out: agents missing "
                                     f"{missing}, observer {'ok' if truth_ok else 'missing'}"
                                     f"{poses}")
            if now - last_report > 5.0:
                last_report = now
                log.info("world: waiting for agents %s%s%s",
                         [i for i in range(self.n) if not self.alive[i]],
                         "" if truth_ok else " and the observer", poses)

    def _publish_odom(self, i: int, grid: SpatialGrid) -> None:
        scan = grid.offset_rows(i) if self._scan_in_odom else None
        msg = codec.odom(i, self.tick, self.tick * self._dt, self.q[i], float(self.theta[i]),
                         scan)
        payload = codec.encode(msg)
        self._burst += len(payload)
        self._odom_pubs[i].put(payload)

    def _truth(self, final: bool) -> bytes:
        """truth_k, encoded (hold the lock: it reads the commands callbacks write)."""
        return codec.encode(codec.truth(self.tick, self.tick * self._dt, self.q, self.theta,
                                        self._u, self._sat, self.alive, final=final,
                                        stale=~self.pose_fresh, held=self._held,
                                        late=self._late))

    def run(self, *, start_timeout_s: float = 120.0, parent: ParentWatch | None = None) -> int:
        """Barrier, then the whole run, then serve until stopped. Returns the exit status."""
        self._parent = parent
        try:
            if self.resumed:
                self.wait_resumed()
            else:
                self.wait_ready(start_timeout_s)
        except BarrierTimeout as exc:
            log.error("%s", exc)
            return 3
        t0 = self._t0 = time.monotonic() - self.tick * self._dt
        if self._writer is not None:
            self._writer.start()
        ticks = self.scenario.run.ticks
        if self.mode == "realtime":
            grid = self._snapshot()
            for i in np.flatnonzero(self.alive):
                self._publish_odom(int(i), grid)
        if self.mode == "lockstep":
            self._run_lockstep()
        while self.mode == "realtime" and self.tick <= ticks and not self._should_stop():
            if not self._realtime_tick(ticks, t0):
                break
            self._stats.poll()
        wall = time.monotonic() - t0
        log.info("world: %d ticks in %.2f s (%.0f ticks/s)", self.tick, wall,
                 self.tick / wall if wall > 0 else 0.0)
        self._plant.stop_all()                     # the run is over: every robot to zero
        if self.mode == "realtime":
            self._judge_window(time.monotonic())
            log.info("world: the watchdog stopped a robot %d times, %d of them for one tick",
                     self.watchdog_stops, self.brief_stops)
            o = self.overload
            log.info("world: robots held for a late command on %d of %d robot-ticks "
                     "(%.2f %%), %d of them for a command computed from odometry over %d "
                     "ticks old; %d ticks ran over a period late", o["held"],
                     o["robot_ticks"], 100.0 * o["held"] / max(o["robot_ticks"], 1),
                     o["lagging"], self._max_lag, o["late_ticks"])
        while not self._should_stop():             # keep serving sense until told to stop
            self._drain(0.2)
            self._stats.poll()
        self._stats.poll(force=True)
        return 0

    def _should_stop(self) -> bool:
        if self._parent is not None and self._parent.orphaned():
            log.warning("world: launcher gone, exiting")
            return True
        return self.stop_event.is_set()

    def _run_lockstep(self) -> None:
        """Until the final tick is out (or stop): the ticks themselves advance in
        :meth:`_advance`; this loop retransmits odom_k to silent robots and follows tokens."""
        with self._tick_lock:
            self._started = True
            self._send_odom(self._snapshot())
            self._advance()                        # no robot alive: nothing to wait for
        while not self._finished.is_set() and not self._should_stop():
            self._drain(self._retransmit / 2)
            with self._tick_lock:
                if self._finished.is_set():
                    break
                if time.monotonic() - self._sent_at > self._retransmit:
                    with self._lock:
                        waiting = np.flatnonzero(self.alive & (self._cmd_tick < self.tick))
                    self._send_odom(self._grid, waiting)
            with self._lock:
                self._stats.poll()

    def _send_odom(self, grid: SpatialGrid, robots: npt.NDArray[np.intp] | None = None) -> None:
        """odom_k to ``robots`` (default: every live one)."""
        if robots is None:
            with self._lock:
                robots = np.flatnonzero(self.alive)
        for i in robots:
            self._publish_odom(int(i), grid)
        self._sent_at = time.monotonic()

    def _advance(self) -> None:
        """Lockstep: while tick k has the command of every live robot, publish truth_k,
        integrate, and send odom_{k+1} (a callback's thread or the loop's)."""
        with self._tick_lock:
            while not self._finished.is_set() and not self.stop_event.is_set():
                k = self.tick
                with self._lock:
                    if (self.alive & (self._cmd_tick < k)).any():
                        return
                    still = ~self.alive | (self._cmd_tick != k)   # no token: holds still
                self._burst = 0
                if not self._step(still, final=k == self._ticks):
                    self._finished.set()
                    return
                self._send_odom(self._snapshot())

    def _step(self, still: npt.NDArray[np.bool_], *, final: bool) -> bool:
        """Zero the commands of the ``still`` robots (and of those whose pose is stale),
        publish truth_k, and unless ``final`` apply the commands and let the plant advance
        one period; then observe. Returns whether the run goes on."""
        with self._lock:
            still = still | ~self.alive | ~self.pose_fresh   # (a token may have gone since)
            self._u[still] = 0.0
            self._sat[still] = False
            truth = self._truth(final=final)
            self._history.append((self.tick, truth))
            self._burst += len(truth)
            u = self._u.copy()
        # the robots first: the truth's put may block (BLOCK) while the router is congested
        if final:
            self._plant.stop_all()
        else:
            self._plant.apply(u)
            if self._plant.steps:
                self._plant.advance(self._dt)
        self._truth_pub.put(truth)                 # outside the lock: put may block
        with self._lock:
            self._published = (self.tick, self.q, self.theta)   # observing makes new arrays
            self.tick += 1
        if not final:
            self._observe()
        return not final

    def _observe(self) -> None:
        """The plant's poses become q_k; a robot whose pose went stale (or fresh again) gets
        one log line with the wall time."""
        seen = self._plant.observe()
        with self._lock:
            self.q, self.theta = seen.q, seen.theta
            changed = seen.fresh != self.pose_fresh
            self.pose_fresh = seen.fresh
        if not changed.any():
            return
        now = time.time()
        for i in np.flatnonzero(changed):
            if not seen.fresh[i]:
                self._stale_since[i] = now
                self.pose_stale_events += 1
                log.warning("world: robot %d's pose is stale at tick %d; holding it (commanded "
                            "zero) at its last pose (%.3f, %.3f) (wall %.6f)", i, self.tick,
                            seen.q[i, 0], seen.q[i, 1], now)
            elif not np.isnan(self._stale_since[i]):   # (not a first pose)
                log.warning("world: robot %d's pose is fresh again at tick %d after %.2f s "
                            "(wall %.6f)", i, self.tick, now - self._stale_since[i], now)

    def _state(self) -> WorldState:
        """The state to persist (on the state writer's thread): that of the last truth
        published, not the one integrated since, so a resumed world publishes that tick
        again; a truth still in the send queue of a killed world is not lost for good."""
        with self._lock:
            tick, q, theta = self._published or (self.tick, self.q, self.theta)
            return snapshot(self.scenario, tick, q, theta, self.alive)

    def _realtime_tick(self, ticks: int, _t0: float) -> bool:
        k = self.tick
        due = self._t0 + k * self._dt
        while (now := time.monotonic()) < due:
            self._drain(due - now)
            if self._should_stop():
                return False
        self._late = now - due
        if self._late > SLIP_S:                    # stopped or starved: no burst of ticks
            log.warning("world: %.2f s behind the clock at tick %d; %s", self._late, k,
                        "going on from now" if self._plant.steps else
                        "the robots ran on their last commands meanwhile (up to their own "
                        "command timeout)")
            self._t0 += self._late
        self._drain(0.0)
        with self._lock:                           # watchdog: stale command, robot stops
            answered = self.alive & (now - self._cmd_at <= self._cmd_timeout)
            lag = k - self._cmd_tick               # (< 0: a command to the world before a
            lagging = answered & ((lag > self._max_lag) | (lag < 0))   # resume: not ours)
            pose_fresh = self.pose_fresh.copy()
            started = np.isfinite(self._cmd_at)    # (not yet: the start, not a load)
        self._watch_commands(answered, now)
        fresh = answered & ~lagging
        self._held = self.alive & started & ~fresh & pose_fresh
        self._count_overload(int((self.alive & started).sum()), lagging, now)
        if not self._step(~fresh, final=k == ticks):
            return False
        grid = self._snapshot()
        for i in np.flatnonzero(self.alive):
            self._publish_odom(int(i), grid)
        return True

    def _count_overload(self, live: int, lagging: npt.NDArray[np.bool_], now: float) -> None:
        """Count this tick's held robots among the ``live`` ones (alive, commanding since the
        start), and judge the second they close."""
        held = int(self._held.sum())
        o = self.overload
        o["robot_ticks"] += live
        o["held"] += held
        o["lagging"] += int(lagging.sum())
        o["late_ticks"] += int(self._late > self._dt)
        w = self._window
        w[0] += live
        w[1] += held
        if now - w[2] >= 1.0:
            self._judge_window(now)

    def _judge_window(self, now: float) -> None:
        """A warning line when more than OVERLOAD_SHARE of the window's robot-ticks were held
        (the report's bound for the whole run, so an overloaded run has at least one: the
        windows cover every tick, the last one judged at the end of the run)."""
        w = self._window
        if w[0] and w[1] > OVERLOAD_SHARE * w[0]:
            log.warning("world: overloaded: robots held for a late command on %.1f %% of "
                        "robot-ticks over the last %.1f s (tick %d)", 100.0 * w[1] / w[0],
                        now - w[2], self.tick)
        self._window = [0, 0, now]

    def close(self) -> None:
        try:
            try:
                self._plant.stop_all()             # on every way out, before anything else
            finally:
                self._plant.close()
        finally:
            undeclare_all(self._token, *self._subs, self._alive_sub, self._observer_sub,
                          self._sense, self._history_q)
            self._sense_thread.join(timeout=2.0)
            self._history_thread.join(timeout=2.0)
            if self._writer is not None:
                self._writer.close()               # the last state, on disk
