"""World: the protocol state of the world, as a plain state machine.

Owns: which robots are alive, each robot's latest command (the tick it answers, when it
arrived, its velocity and saturation flag), which robots' poses are fresh, the tick in hand,
the realtime clock (when tick k is due), the watchdog's stops, the overload counts and their
per-second window, and the tick token. Touches: nothing else. No zenoh, no threads, no clock,
no plant: :meth:`World.handle` takes one typed event (time comes in it) and returns what to do,
so every run of it is a pure function of the events (tests/test_world_logic.py). The plant,
the poses it reports, the spatial grid, truth's encoding, the history and the state file stay
in the shell (world/node.py), driven by the outputs. Thread rule: whoever calls it holds the
shell's one lock; the tick token says which thread does the tick's I/O (world/node.py;
docs/architecture.md, "World").

The tick token: a :class:`Step` or :class:`SendOdom` goes out to one caller at a time, and
until that caller feeds back :class:`Stepped` or :class:`Sent` the machine hands out no
other (``busy``): that thread alone drives the plant and publishes the tick.

Lockstep: on Start, odom_k to every live robot; tick k is complete once every live robot's
command for k is in (a robot whose token is gone is not waited for and holds still), and the
event that completes it (the last command, a token gone, the odometry sent) returns the Step.
A command older than the one held is ignored. Every Poll while tick k waits, odom_k goes again
to the robots still missing once ``retransmit_s`` has passed since it last went.

Realtime: Start sets the clock (a resumed world's from its tick); every TickDue the commands
of the live robots are *answered* if they arrived within ``cmd_timeout_s`` (else the motor
driver's watchdog stops the robot), *lagging* if they answer odometry over ``max_lag`` ticks
old (or of a tick ahead: a command to the world before a resume), *fresh* if answered and
not lagging. The robots not fresh, gone or with a stale pose are stepped still; those alive,
commanding since the start, not fresh and with a fresh pose are *held* (the overload rule).
Commands are taken whatever their tick: a resumed world's ticks go back.

Forwarding (realtime, ``forward``: a bridge to real robots): a command is also sent to its
robot the moment it arrives (a :class:`Forward`), under the tick's own rules: only for a live
robot with a fresh pose, once started and before the final tick's zero, and only if it answers
odometry at most ``max_lag`` ticks old (of no tick ahead). The tick still applies every
robot's command (the holds, the watchdog). Every decision carries a sequence number, a Step
the one of the last arrival it has seen, so the shell sends a robot only decisions newer
than the last one it sent: a Step decided before a command arrived never overwrites it.

Overload: every tick's live robot-ticks, held robots, lagging commands and late ticks are
counted for the run, and per window of a second; a window whose held share exceeds
``OVERLOAD_SHARE`` (the report's bound) gets a warning. RunOver judges the last window.
"""

from __future__ import annotations

from typing import assert_never

import msgspec
import numpy as np
import numpy.typing as npt

from swarm import msgs
from swarm.trajectory import OVERLOAD_SHARE

__all__ = [
    "MAX_LAG_TICKS",
    "SLIP_S",
    "Behind",
    "CmdArrived",
    "CommandsFresh",
    "Event",
    "Forward",
    "Notice",
    "Observed",
    "Output",
    "Overloaded",
    "Poll",
    "PoseFresh",
    "PoseStale",
    "Present",
    "RobotBack",
    "RobotLost",
    "RobotToken",
    "RunOver",
    "SendOdom",
    "Sent",
    "Start",
    "Step",
    "Stepped",
    "TickDue",
    "WatchdogStopping",
    "World",
]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

# realtime: a command answering odometry older than this is not applied (the watchdog's 5 dt,
# for the data a command answers; FAULTS.md, "Why the overload rule's defaults")
MAX_LAG_TICKS = 5
# [s] realtime: a world this far behind its clock (stopped, starved) restarts its clock from now
# instead of bursting the missed ticks
SLIP_S = 0.1


# ---- events (what the shell feeds in) ---------------------------------------------------------
class CmdArrived(msgspec.Struct, frozen=True, gc=False):
    """Robot ``i``'s command (decoded, its id checked); ``at``: when it arrived [s, monotonic]."""

    i: int
    cmd: msgs.Cmd
    at: float


class RobotToken(msgspec.Struct, frozen=True, gc=False):
    """Robot ``i``'s liveliness token came (``up``) or went; ``wall``: when [s since epoch]."""

    i: int
    up: bool
    wall: float


class Present(msgspec.Struct, frozen=True, gc=False):
    """A resumed world's barrier: the bus says these robots are present."""

    robots: tuple[int, ...]


class Observed(msgspec.Struct, frozen=True, gc=False):
    """The plant's pose freshness (N,) at the barrier; ``wall`` [s since the epoch]."""

    fresh: BoolArray
    wall: float


class Start(msgspec.Struct, frozen=True, gc=False):
    """Past the barrier; ``now`` [s, monotonic]."""

    now: float


class Sent(msgspec.Struct, frozen=True, gc=False):
    """The :class:`SendOdom` is out (gives the token back); ``now`` [s, monotonic]."""

    now: float


class Stepped(msgspec.Struct, frozen=True, gc=False):
    """The :class:`Step` is done (gives the token back unless odometry follows): the plant's
    pose freshness (N,) observed after it (None after the final tick: not observed)."""

    fresh: BoolArray | None
    wall: float


class Poll(msgspec.Struct, frozen=True, gc=False):
    """Lockstep: the loop's turn (retransmits, and a tick a token's loss completed)."""

    now: float


class TickDue(msgspec.Struct, frozen=True, gc=False):
    """Realtime: the loop's clock reached :attr:`World.due`; ``now`` [s, monotonic] and
    ``wall`` [s since the epoch]."""

    now: float
    wall: float


class RunOver(msgspec.Struct, frozen=True, gc=False):
    """The run's ticks are over; ``now`` [s, monotonic]."""

    now: float


Event = (
    CmdArrived | RobotToken | Present | Observed | Start | Sent | Stepped | Poll | TickDue | RunOver
)


# ---- outputs (what the shell does) ------------------------------------------------------------
class Step(msgspec.Struct, frozen=True, gc=False):
    """Publish truth ``tick`` with these commands ``u`` (N, 2) (zero where ``still``),
    ``saturated``, ``alive``, ``stale`` (poses), ``held``, ``late`` [s], ``filtered`` (the
    barrier changed the command); unless ``final``
    apply ``u`` and let the plant advance one period (``final``: command every robot zero).
    Then observe the plant (unless ``final``) and feed :class:`Stepped`."""

    tick: int
    final: bool
    still: BoolArray
    u: FloatArray
    saturated: BoolArray
    alive: BoolArray
    stale: BoolArray
    held: BoolArray
    late: float
    filtered: BoolArray
    seq: int = 0


class Forward(msgspec.Struct, frozen=True, gc=False):
    """Realtime, forwarding: send robot ``i`` its command ``u`` (2,) now; ``seq``: this
    decision's number (see the module docstring)."""

    i: int
    u: FloatArray
    seq: int


class SendOdom(msgspec.Struct, frozen=True, gc=False):
    """odom_``tick`` to ``robots``, from a new grid snapshot (from the last one for a
    ``retransmit``); then feed :class:`Sent`."""

    tick: int
    robots: tuple[int, ...]
    retransmit: bool = False


class RobotLost(msgspec.Struct, frozen=True, gc=False):
    i: int
    tick: int
    wall: float


class RobotBack(msgspec.Struct, frozen=True, gc=False):
    i: int
    tick: int
    after_s: float
    wall: float


class PoseStale(msgspec.Struct, frozen=True, gc=False):
    """Robot ``i``'s pose went stale (the shell names its last pose)."""

    i: int
    tick: int
    wall: float


class PoseFresh(msgspec.Struct, frozen=True, gc=False):
    i: int
    tick: int
    after_s: float
    wall: float


class Behind(msgspec.Struct, frozen=True, gc=False):
    """Realtime: ``late`` [s] behind the clock at ``tick``; the clock goes on from now."""

    late: float
    tick: int


class WatchdogStopping(msgspec.Struct, frozen=True, gc=False):
    """Robots whose stop lasts past one tick: (robot, command age [s] and wall time at the
    stop's start); ``brief``: stops over by the next tick since the last such line."""

    robots: tuple[tuple[int, float, float], ...]
    brief: int


class CommandsFresh(msgspec.Struct, frozen=True, gc=False):
    """Robots whose logged stop is over: (robot, how long it lasted [s])."""

    robots: tuple[tuple[int, float], ...]
    wall: float


class Overloaded(msgspec.Struct, frozen=True, gc=False):
    """A window of ``span_s`` where ``share`` of the robot-ticks were held."""

    share: float
    span_s: float
    tick: int


# the outputs that are a log line for the shell
Notice = (
    RobotLost
    | RobotBack
    | PoseStale
    | PoseFresh
    | Behind
    | WatchdogStopping
    | CommandsFresh
    | Overloaded
)
Output = Step | Forward | SendOdom | Notice


class World:
    """The protocol state of the world of ``n`` robots.

    Args:
        n: robots; ticks: the final tick; dt: the period [s].
        mode: ``lockstep`` or ``realtime``.
        unicycle: commands are (v, ω) (``vx``, ``wz``), else (vx, vy).
        cmd_timeout_s: realtime watchdog [s] (None: 5 dt).
        max_lag: realtime: the oldest odometry [ticks] a command applied may answer.
        retransmit_s: lockstep: resend odom_k to robots silent this long [s].
        tick: the first tick (a resumed world's).
        now: when it is built [s, monotonic] (the first overload window's start).
        forward: realtime: forward each command as it arrives (see the module docstring).
    """

    def __init__(
        self,
        n: int,
        ticks: int,
        dt: float,
        mode: str,
        *,
        unicycle: bool = False,
        cmd_timeout_s: float | None = None,
        max_lag: int = MAX_LAG_TICKS,
        retransmit_s: float = 0.25,
        tick: int = 0,
        now: float = 0.0,
        forward: bool = False,
    ) -> None:
        self.n, self.ticks, self.dt, self.mode, self._unicycle = n, ticks, dt, mode, unicycle
        self.forward = forward and mode == "realtime"
        self.seq = 0  # decisions taken (commands arrived)
        self.cmd_timeout = cmd_timeout_s if cmd_timeout_s is not None else 5 * dt
        self.max_lag, self.retransmit = max_lag, retransmit_s
        self.tick = tick
        self.alive = np.zeros(n, dtype=bool)
        self.cmd_tick = np.full(n, -1)
        self._waiting: int | None = None  # live robots without a command for tick
        self.cmd_at = np.full(n, -np.inf)
        self.u = np.zeros((n, 2))
        self.sat = np.zeros(n, dtype=bool)
        self.filtered = np.zeros(n, dtype=bool)
        # fresh until observed otherwise: a robot without a pose yet (a resumed bridge's)
        # then gets its PoseStale at the first observation
        self.pose_fresh = np.ones(n, dtype=bool)
        self._stale_since = np.full(n, np.nan)  # wall time a robot's pose went stale
        self.pose_stale_events = 0
        self._lost_at: dict[int, float] = {}  # robot -> wall time its token went
        self.started = False
        self.busy = False  # the tick token is out
        self._sent_at = 0.0  # lockstep: when odom_k last went out
        self._t0 = 0.0  # realtime: tick k is due at t0 + k dt
        self._cmd_stale = np.zeros(n, dtype=bool)  # realtime watchdog holding the robot
        self._stop_open = np.zeros(n, dtype=bool)  # a logged stop not yet over
        self._stop_began = np.zeros((n, 2))  # (command age [s], wall time) at a stop
        self.watchdog_stops = self.brief_stops = self._brief_logged = 0
        # overload (realtime): robots held this tick for a late command, how late the tick
        # was [s], and the run's counts (robot-ticks) for the summary and the warning
        self.held = np.zeros(n, dtype=bool)
        self.late = 0.0
        self.overload = {"robot_ticks": 0, "held": 0, "lagging": 0, "late_ticks": 0}
        self._window = [0, 0, now]  # robot-ticks, held, since

    @property
    def finished(self) -> bool:
        """The final tick is out."""
        return self.tick > self.ticks

    @property
    def due(self) -> float:
        """Realtime: when the tick in hand is due [s, monotonic]."""
        return self._t0 + self.tick * self.dt

    def handle(self, event: Event) -> list[Output]:
        """Take one event; returns what to do, in order. An event of no known type raises."""
        match event:
            case CmdArrived():
                return self._on_cmd(event)
            case RobotToken():
                return self._on_token(event)
            case Present():
                self.alive[list(event.robots)] = True
                self._waiting = None
                return []
            case Observed():
                return self._observed(event.fresh, event.wall)
            case Start():
                self.started = True
                self._t0 = event.now - self.tick * self.dt
                return self._send(retransmit=False)
            case Sent():
                self._sent_at = event.now
                self.busy = False
                return self._try_step()
            case Stepped():
                return self._stepped(event)
            case Poll():
                return self._poll(event.now)
            case TickDue():
                return self._realtime_tick(event.now, event.wall)
            case RunOver():
                return self._judge_window(event.now) if self.mode == "realtime" else []
            case _:
                assert_never(event)

    # ---- both modes ---------------------------------------------------------------------------
    def _on_cmd(self, ev: CmdArrived) -> list[Output]:
        i, c = ev.i, ev.cmd
        # realtime takes the latest command, whatever its tick: after a resume from an
        # earlier state the ticks go back, and a single publisher's samples arrive in order
        if self.mode == "lockstep" and c.tick < self.cmd_tick[i]:
            return []
        if self._waiting is not None and self.alive[i]:  # kept per command: cheaper than a scan
            self._waiting += int(c.tick < self.tick) - int(self.cmd_tick[i] < self.tick)
        self.cmd_tick[i], self.cmd_at[i] = c.tick, ev.at
        # single integrator: (vx, vy) world frame; unicycle: (v, ω) body frame
        self.u[i] = (c.vx, c.wz) if self._unicycle else (c.vx, c.vy)
        self.sat[i], self.filtered[i] = c.saturated, c.filtered
        self.seq += 1
        if self.forward:
            lag = self.tick - c.tick
            if (
                self.started
                and self.tick < self.ticks
                and self.alive[i]
                and self.pose_fresh[i]
                and 0 <= lag <= self.max_lag
            ):
                return [Forward(i, self.u[i].copy(), self.seq)]
            return []
        return self._try_step()

    def _on_token(self, ev: RobotToken) -> list[Output]:
        """Robot i is held (or free) from this moment; one line when its token goes, and
        when it comes back, with the wall time it was seen."""
        i = ev.i
        if ev.up and not self.alive[i]:
            self.cmd_at[i] = -np.inf  # no command yet: held until its first
        self.alive[i] = ev.up
        self._waiting = None
        if not ev.up:
            self._lost_at[i] = ev.wall
            return [RobotLost(i, self.tick, ev.wall)]
        if i in self._lost_at:
            return [RobotBack(i, self.tick, ev.wall - self._lost_at.pop(i), ev.wall)]
        return []

    def _observed(self, fresh: BoolArray, wall: float) -> list[Output]:
        """The plant's freshness; one output per robot whose pose went stale (or fresh)."""
        changed = fresh != self.pose_fresh
        self.pose_fresh = fresh
        out: list[Output] = []
        for i in map(int, np.flatnonzero(changed)):
            if not fresh[i]:
                self._stale_since[i] = wall
                self.pose_stale_events += 1
                out.append(PoseStale(i, self.tick, wall))
            elif not np.isnan(self._stale_since[i]):  # (not a first pose)
                out.append(PoseFresh(i, self.tick, wall - float(self._stale_since[i]), wall))
        return out

    def _send(self, *, retransmit: bool) -> list[Output]:
        """Hand out the token: odom_k to the live robots (to those still missing odom_k's
        answer for a retransmit)."""
        waiting = self.alive & (self.cmd_tick < self.tick) if retransmit else self.alive
        self.busy = True
        return [SendOdom(self.tick, tuple(int(i) for i in np.flatnonzero(waiting)), retransmit)]

    def _step(self, still: BoolArray) -> list[Output]:
        """Hand out the token: tick k with the ``still`` robots (and those gone or with a
        stale pose) commanded zero, from now on."""
        still = still | ~self.alive | ~self.pose_fresh
        self.u[still] = 0.0
        self.sat[still] = self.filtered[still] = False
        self.busy = True
        return [
            Step(
                self.tick,
                self.tick == self.ticks,
                still,
                self.u.copy(),
                self.sat.copy(),
                self.alive.copy(),
                ~self.pose_fresh,
                self.held.copy(),
                self.late,
                self.filtered.copy(),
                self.seq,
            )
        ]

    def _stepped(self, ev: Stepped) -> list[Output]:
        self.tick += 1
        self._waiting = None
        if ev.fresh is None:  # the final tick
            self.busy = False
            return []
        out = self._observed(ev.fresh, ev.wall)
        return out + self._send(retransmit=False)

    # ---- lockstep -----------------------------------------------------------------------------
    def _try_step(self) -> list[Output]:
        """Lockstep: the Step of tick k if it is complete (and the token is in)."""
        if (
            self.mode != "lockstep"
            or not self.started
            or self.busy
            or self.finished
            or self._waiting_count()
        ):
            return []
        return self._step(~self.alive | (self.cmd_tick != self.tick))  # no token: still

    def _waiting_count(self) -> int:
        """How many live robots have no command for the tick in hand yet."""
        if self._waiting is None:
            self._waiting = int((self.alive & (self.cmd_tick < self.tick)).sum())
        return self._waiting

    def _poll(self, now: float) -> list[Output]:
        out = self._try_step()  # (a token gone: no longer waited for)
        if out or self.mode != "lockstep" or not self.started or self.busy or self.finished:
            return out
        if now - self._sent_at > self.retransmit:
            return self._send(retransmit=True)
        return []

    # ---- realtime -----------------------------------------------------------------------------
    def _realtime_tick(self, now: float, wall: float) -> list[Output]:
        if self.mode != "realtime" or self.busy or self.finished:
            return []
        k = self.tick
        out: list[Output] = []
        self.late = now - self.due
        if self.late > SLIP_S:  # stopped or starved: no burst of ticks
            out.append(Behind(self.late, k))
            self._t0 += self.late
        answered = self.alive & (now - self.cmd_at <= self.cmd_timeout)  # else: watchdog
        lag = k - self.cmd_tick  # (< 0: a command to the world before a
        lagging = answered & ((lag > self.max_lag) | (lag < 0))  # resume: not ours)
        started = np.isfinite(self.cmd_at)  # (not yet: the start, not a load)
        out += self._watch_commands(answered, now, wall)
        fresh = answered & ~lagging
        self.held = self.alive & started & ~fresh & self.pose_fresh
        out += self._count_overload(int((self.alive & started).sum()), lagging, now)
        return out + self._step(~fresh)

    def _watch_commands(self, answered: BoolArray, now: float, wall: float) -> list[Output]:
        """The watchdog's stops: a live robot whose last command is older than
        ``cmd_timeout`` is stopped. The robots whose stop lasts past one tick get a
        WatchdogStopping (each with its command's age and the wall time when its stop began:
        one line for a stall that stops them all), and a CommandsFresh when their commands
        are fresh again. A stop over by the next tick (a command a little late: a loaded
        machine makes them now and then) is only counted, in the next line and in the run's
        summary."""
        stale = self.alive & np.isfinite(self.cmd_at) & ~answered
        if not stale.any() and not self._cmd_stale.any():
            return []  # the usual tick: nothing to say
        out: list[Output] = []
        self._stop_open &= self.alive  # a robot gone is held for that reason
        began = stale & ~self._cmd_stale
        self.watchdog_stops += int(began.sum())
        self._stop_began[began, 0] = (now - self.cmd_at)[began]
        self._stop_began[began, 1] = wall
        lasting = np.flatnonzero(stale & self._cmd_stale & ~self._stop_open)
        if lasting.size:
            out.append(
                WatchdogStopping(
                    tuple(
                        (int(i), float(self._stop_began[i, 0]), float(self._stop_began[i, 1]))
                        for i in lasting
                    ),
                    self.brief_stops - self._brief_logged,
                )
            )
            self._brief_logged = self.brief_stops
            self._stop_open[lasting] = True
        ended = self._cmd_stale & ~stale & self.alive
        over = np.flatnonzero(ended & self._stop_open)
        if over.size:
            out.append(
                CommandsFresh(
                    tuple((int(i), wall - float(self._stop_began[i, 1])) for i in over), wall
                )
            )
        self.brief_stops += int((ended & ~self._stop_open).sum())
        self._stop_open &= ~ended
        self._cmd_stale = stale
        return out

    def _count_overload(self, live: int, lagging: BoolArray, now: float) -> list[Output]:
        """Count this tick's held robots among the ``live`` ones (alive, commanding since the
        start), and judge the second they close."""
        held = int(self.held.sum())
        o = self.overload
        o["robot_ticks"] += live
        o["held"] += held
        o["lagging"] += int(lagging.sum())
        o["late_ticks"] += int(self.late > self.dt)
        w = self._window
        w[0] += live
        w[1] += held
        return self._judge_window(now) if now - w[2] >= 1.0 else []

    def _judge_window(self, now: float) -> list[Output]:
        """An Overloaded when more than OVERLOAD_SHARE of the window's robot-ticks were held
        (the report's bound for the whole run, so an overloaded run has at least one: the
        windows cover every tick, the last one judged at RunOver)."""
        w = self._window
        out: list[Output] = []
        if w[0] and w[1] > OVERLOAD_SHARE * w[0]:
            out.append(Overloaded(w[1] / w[0], now - w[2], self.tick))
        self._window = [0, 0, now]
        return out
