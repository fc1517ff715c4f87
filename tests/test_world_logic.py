"""The world's protocol state machine (world/logic.py), fed events by hand: no zenoh, no
threads, no clock, no plant (docs/architecture.md, "World"). The real-process tests
(test_integration, test_e2e*, test_faults, test_overload) run the same machine behind its
zenoh shell."""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import pytest

from swarm import msgs
from swarm.trajectory import OVERLOAD_SHARE
from world.logic import (
    SLIP_S,
    Behind,
    CmdArrived,
    CommandsFresh,
    Forward,
    Observed,
    Output,
    Overloaded,
    Poll,
    PoseFresh,
    PoseStale,
    Present,
    RobotBack,
    RobotLost,
    RobotToken,
    RunOver,
    SendOdom,
    Sent,
    Start,
    Step,
    Stepped,
    TickDue,
    WatchdogStopping,
    World,
)

N, DT = 3, 0.01
T = TypeVar("T")
FRESH = np.ones(N, dtype=bool)


def _cmd(i: int, tick: int, vx: float = 0.1, at: float = 0.0) -> CmdArrived:
    return CmdArrived(
        i, msgs.Cmd(msgs.SCHEMA, i, tick, tick * DT, vx, -vx, 0.0, saturated=vx > 0.5), at
    )


def _one(outputs: list[Output], kind: type[T]) -> T:
    found = [o for o in outputs if isinstance(o, kind)]
    assert len(found) == 1, outputs
    return found[0]


def _none(outputs: list[Output], kind: type[object]) -> None:
    assert not any(isinstance(o, kind) for o in outputs), outputs


def _lockstep(ticks: int = 10, n: int = N) -> World:
    """Every robot present, past the barrier and the first odometry: tick 0 waits."""
    w = World(n, ticks, DT, "lockstep", retransmit_s=0.25)
    for i in range(n):
        assert w.handle(RobotToken(i, True, 100.0)) == []
    odom = _one(w.handle(Start(0.0)), SendOdom)
    assert odom == SendOdom(0, tuple(range(n)), retransmit=False)
    assert w.busy
    assert w.handle(Sent(0.0)) == []  # nobody has answered: nothing to step
    assert not w.busy
    return w


def _finish_step(w: World, step: Step, now: float) -> list[Output]:
    """The shell's side of a Step: the plant observed fresh, odometry sent."""
    out = w.handle(Stepped(None if step.final else FRESH, 1000.0))
    if step.final:
        return out
    odom = _one(out, SendOdom)
    assert odom.tick == step.tick + 1
    assert not odom.retransmit
    return out + w.handle(Sent(now))


# ---- lockstep --------------------------------------------------------------------------------
def test_lockstep_tick_is_completed_by_the_last_command() -> None:
    w = _lockstep()
    assert w.handle(_cmd(0, 0, 0.1)) == []
    assert w.handle(_cmd(2, 0, 0.3)) == []
    step = _one(w.handle(_cmd(1, 0, 0.2)), Step)  # the last one in: the tick is complete
    assert (step.tick, step.final) == (0, False)
    assert not step.still.any()
    np.testing.assert_array_equal(step.u, [[0.1, -0.1], [0.2, -0.2], [0.3, -0.3]])
    assert w.busy  # the token is out
    assert w.handle(_cmd(0, 0, 0.1)) == []  # a repeat while it is out: no second Step
    _finish_step(w, step, 0.01)
    assert w.tick == 1
    assert not w.busy
    # a command from before the tick in hand (a late duplicate) does not count for tick 1
    assert w.handle(_cmd(0, 0)) == []
    assert w.cmd_tick[0] == 0


def test_lockstep_older_command_is_ignored_and_final_tick_ends_the_run() -> None:
    w = _lockstep(ticks=1)
    for k in range(2):
        out: list[Output] = []
        for i in range(N):
            out += w.handle(_cmd(i, k))
        step = _one(out, Step)
        assert step.final == (k == 1)
        assert w.handle(_cmd(0, k - 1)) == []  # older than the one held: ignored
        assert w.cmd_tick[0] == k
        after = _finish_step(w, step, 0.01 * (k + 1))
        assert (after == []) == step.final
    assert w.finished
    assert w.tick == 2
    assert not w.busy
    assert w.handle(Poll(100.0)) == []  # nothing to retransmit after the end


def test_lockstep_late_command_triggers_a_retransmit_to_that_robot_only() -> None:
    w = _lockstep()
    w.handle(_cmd(0, 0))
    w.handle(_cmd(2, 0))
    assert w.handle(Poll(0.2)) == []  # not yet retransmit_s since odom_0 went
    again = _one(w.handle(Poll(0.3)), SendOdom)
    assert again == SendOdom(0, (1,), retransmit=True)
    assert w.handle(Poll(0.31)) == []  # the token is out while it is sent
    assert w.handle(Sent(0.31)) == []
    assert w.handle(Poll(0.5)) == []  # 0.19 s since the retransmit
    assert _one(w.handle(Poll(0.6)), SendOdom).robots == (1,)
    w.handle(Sent(0.6))
    step = _one(w.handle(_cmd(1, 0)), Step)  # the late answer completes the tick
    assert step.tick == 0


def test_lockstep_robot_lost_is_not_waited_for_and_held_then_back() -> None:
    w = _lockstep()
    w.handle(_cmd(0, 0))
    w.handle(_cmd(1, 0))
    lost = w.handle(RobotToken(2, False, 123.5))
    assert lost == [RobotLost(2, 0, 123.5)]  # a token's loss does not step by itself
    step = _one(w.handle(Poll(0.05)), Step)  # the loop's turn: no longer waited for
    np.testing.assert_array_equal(step.still, [False, False, True])
    np.testing.assert_array_equal(step.alive, [True, True, False])
    assert (step.u[2] == 0.0).all()
    assert (step.u[:2] != 0.0).all()
    out = _finish_step(w, step, 0.02)
    assert _one(out, SendOdom).robots == (0, 1)  # odometry to the live ones only
    # tick 1: completes without robot 2
    w.handle(_cmd(0, 1))
    step = _one(w.handle(_cmd(1, 1)), Step)
    assert step.still[2]
    assert not step.still[:2].any()
    _finish_step(w, step, 0.03)
    # robot 2 comes back at tick 2: waited for again, from its next command
    back = w.handle(RobotToken(2, True, 125.0))
    assert back == [RobotBack(2, 2, pytest.approx(1.5), 125.0)]
    w.handle(_cmd(0, 2))
    assert w.handle(_cmd(1, 2)) == []  # robot 2's cmd_2 is missing now
    assert _one(w.handle(Poll(0.5)), SendOdom).robots == (2,)
    w.handle(Sent(0.5))
    step = _one(w.handle(_cmd(2, 2)), Step)
    assert not step.still.any()


def test_lockstep_no_robot_alive_steps_every_tick_from_the_start() -> None:
    w = World(2, 2, DT, "lockstep")
    fresh = np.ones(2, dtype=bool)
    out = w.handle(Start(0.0))
    assert _one(out, SendOdom).robots == ()
    steps = 0
    out = w.handle(Sent(0.0))
    while out:
        step = _one(out, Step)
        assert step.still.all()
        steps += 1
        out = w.handle(Stepped(None if step.final else fresh, 0.0))
        if not step.final:
            out = w.handle(Sent(0.0))
    assert steps == 3
    assert w.finished


def test_stale_pose_is_stepped_still_and_noted_with_its_wall_time() -> None:
    w = _lockstep()
    stale = np.array([True, False, True])
    out = w.handle(Observed(stale, 50.0))
    assert out == [PoseStale(1, 0, 50.0)]
    assert w.pose_stale_events == 1
    for i in range(N):
        out = w.handle(_cmd(i, 0))
    step = _one(out, Step)
    np.testing.assert_array_equal(step.still, [False, True, False])
    np.testing.assert_array_equal(step.stale, [False, True, False])
    assert (step.u[1] == 0.0).all()
    out = w.handle(Stepped(FRESH, 52.5))
    assert _one(out, PoseFresh) == PoseFresh(1, 1, 2.5, 52.5)


# ---- realtime --------------------------------------------------------------------------------
def _realtime(
    *,
    tick: int = 0,
    ticks: int = 1000,
    cmd_timeout_s: float = 0.05,
    max_lag: int = 5,
    now: float = 0.0,
    forward: bool = False,
) -> World:
    w = World(
        N,
        ticks,
        DT,
        "realtime",
        cmd_timeout_s=cmd_timeout_s,
        max_lag=max_lag,
        tick=tick,
        now=now,
        forward=forward,
    )
    for i in range(N):
        w.handle(RobotToken(i, True, 0.0))
    odom = _one(w.handle(Start(now)), SendOdom)
    assert odom.tick == tick
    assert w.handle(Sent(now)) == []
    return w


def _tick(w: World, *, late: float = 0.0, wall: float = 0.0) -> tuple[Step, list[Output]]:
    """One realtime tick at its due time (plus ``late``), done by the shell."""
    now = w.due + late
    out = w.handle(TickDue(now, wall))
    step = _one(out, Step)
    after = w.handle(Stepped(None if step.final else FRESH, wall))
    if not step.final:
        _one(after, SendOdom)
        assert w.handle(Sent(now)) == []
    return step, out + after


def test_realtime_commands_do_not_step_and_are_applied_at_the_tick() -> None:
    w = _realtime()
    assert w.handle(_cmd(0, 0, 0.2, at=0.0)) == []  # realtime: only stored
    step, _ = _tick(w)
    assert step.u[0, 0] == 0.2
    assert step.still.tolist() == [False, True, True]
    assert not step.held.any()  # 1 and 2 never commanded: not a load


def test_forwarding_sends_a_command_on_arrival_under_the_rules_of_the_tick() -> None:
    """A bridge's world forwards each command the moment it arrives, but only where the tick
    would apply it; every decision is numbered, a Step with the last arrival it has seen."""
    before = World(N, 1000, DT, "realtime", max_lag=2, forward=True)
    for i in range(N):
        before.handle(RobotToken(i, True, 0.0))
    assert before.handle(_cmd(0, 0, 0.2)) == []  # not started: nothing moves yet
    w = _realtime(max_lag=2, forward=True)
    fwd = _one(w.handle(_cmd(0, 0, 0.2)), Forward)
    assert (fwd.i, fwd.u.tolist(), fwd.seq) == (0, [0.2, -0.2], 1)
    step, _ = _tick(w)
    assert step.seq == 1
    assert step.u[0, 0] == 0.2  # the tick still applies it
    for _ in range(3):
        _tick(w)
    assert w.handle(_cmd(1, w.tick - 3)) == []  # lagging: held at the tick, not sent
    assert w.handle(_cmd(1, w.tick + 1)) == []  # a tick ahead (before a resume): not ours
    assert _one(w.handle(_cmd(1, w.tick - 2)), Forward).seq == 4
    w.handle(RobotToken(2, False, 0.0))
    assert w.handle(_cmd(2, w.tick)) == []  # gone
    w.handle(Observed(np.array([True, False, True]), 0.0))
    assert w.handle(_cmd(1, w.tick)) == []  # its pose stale
    step, _ = _tick(w)
    assert step.seq == 6


def test_forwarding_stops_before_the_final_tick_and_is_off_in_lockstep() -> None:
    w = _realtime(ticks=2, forward=True)
    _one(w.handle(_cmd(0, 0)), Forward)
    _tick(w)
    _one(w.handle(_cmd(0, 1)), Forward)
    _tick(w)
    assert w.handle(_cmd(0, 2)) == []  # the final tick is the zero: nothing after
    assert _tick(w)[0].final
    lock = World(N, 10, DT, "lockstep", forward=True)
    assert not lock.forward


def test_realtime_stale_command_is_stopped_by_the_watchdog_and_brief_stop_counted() -> None:
    w = _realtime(cmd_timeout_s=0.05)
    for k in range(3):  # fresh commands: applied
        for i in range(N):
            w.handle(_cmd(i, k, at=w.due))
        step, out = _tick(w)
        assert not step.still.any()
        _none(out, WatchdogStopping)
    # robot 1 falls silent; the others go on
    stopped_at = None
    for _k in range(12):
        for i in (0, 2):
            w.handle(_cmd(i, w.tick, at=w.due))
        step, out = _tick(w, wall=500.0 + w.tick)
        if step.still[1] and stopped_at is None:
            stopped_at = w.tick - 1
    assert stopped_at is not None
    # the first tick whose due time is over cmd_timeout past robot 1's last command
    assert stopped_at * DT - w.cmd_at[1] > 0.05 >= (stopped_at - 1) * DT - w.cmd_at[1]
    assert w.watchdog_stops == 1
    assert w.brief_stops == 0
    assert step.held[1]
    assert not step.held[[0, 2]].any()
    # its commands come back: one CommandsFresh line, the stop lasted since it began
    w.handle(_cmd(1, w.tick, at=w.due))
    step, out = _tick(w, wall=900.0)
    assert not step.still[1]
    fresh = _one(out, CommandsFresh)
    assert fresh.robots[0][0] == 1
    assert fresh.robots[0][1] > 0
    # a brief stop: one tick late, over by the next; counted, not logged
    w.handle(_cmd(1, w.tick, at=w.due - 0.06))
    for i in (0, 2):
        w.handle(_cmd(i, w.tick, at=w.due))
    step, out = _tick(w)
    assert step.still[1]
    assert w.watchdog_stops == 2
    _none(out, WatchdogStopping)
    for i in range(N):
        w.handle(_cmd(i, w.tick, at=w.due))
    step, out = _tick(w)
    assert not step.still.any()
    assert w.brief_stops == 1
    _none(out, CommandsFresh)
    # the next lasting stop's line says one brief stop came before it
    for _k in range(8):
        for i in (0, 2):
            w.handle(_cmd(i, w.tick, at=w.due))
        _, out = _tick(w)
        if any(isinstance(o, WatchdogStopping) for o in out):
            assert _one(out, WatchdogStopping).brief == 1
            break
    else:
        pytest.fail("no WatchdogStopping")


def test_realtime_first_lasting_stop_is_logged_once_with_its_start() -> None:
    w = _realtime(cmd_timeout_s=0.025)
    for i in range(N):
        w.handle(_cmd(i, 0, at=0.0))
    lines = []
    for k in range(8):
        _, out = _tick(w, wall=float(k))
        lines += [o for o in out if isinstance(o, WatchdogStopping)]
    assert len(lines) == 1  # one line for a stall that stops them all
    robots = lines[0].robots
    assert [r[0] for r in robots] == [0, 1, 2]
    began_tick = 3  # first tick with age 0.03 > 0.025
    assert all(r[1] == pytest.approx(began_tick * DT) and r[2] == began_tick for r in robots)
    assert w.watchdog_stops == 3


def test_realtime_lagging_command_is_held() -> None:
    w = _realtime(max_lag=2)
    for k in range(4):
        for i in range(N):
            w.handle(_cmd(i, k, at=w.due))
        step, _ = _tick(w)
        assert not step.held.any()
    # robot 0 answers odometry 3 ticks old (fresh by arrival, lagging by tick): held
    w.handle(_cmd(0, w.tick - 3, at=w.due))
    w.handle(_cmd(1, w.tick - 2, at=w.due))  # 2 ticks old: still applied
    w.handle(_cmd(2, w.tick, at=w.due))
    step, _ = _tick(w)
    np.testing.assert_array_equal(step.held, [True, False, False])
    np.testing.assert_array_equal(step.still, [True, False, False])
    assert (step.u[0] == 0.0).all()
    assert step.u[1, 0] == 0.1
    assert w.overload["lagging"] == 1
    assert w.overload["held"] == 1
    # a robot with a stale pose is stepped still but not counted held
    w.handle(Observed(np.array([False, True, True]), 0.0))
    w.handle(_cmd(0, w.tick - 3, at=w.due))
    step, _ = _tick(w)
    assert step.still[0]
    assert not step.held[0]


def test_realtime_overload_window_warns_past_the_bound_and_last_window_is_judged() -> None:
    w = _realtime(max_lag=0, now=0.0)

    def run(ticks: int, held_at: set[int]) -> list[Output]:
        """``ticks`` ticks of 3 commanding robots, robot 0 lagging at ticks ``held_at``."""
        out: list[Output] = []
        for _ in range(ticks):
            lag = 1 if w.tick in held_at else 0
            for i in range(N):
                w.handle(_cmd(i, w.tick - (lag if i == 0 else 0), at=w.due))
            out += _tick(w)[1]
        return out

    # the first window (built at 0 s) closes at tick 100 (due at 1 s): ticks 0..100, 303
    # robot-ticks, 4 held: 1.3 % > OVERLOAD_SHARE, one warning at that tick
    assert OVERLOAD_SHARE < 4 / 303
    out = run(100, {10, 20, 30, 40})
    _none(out, Overloaded)  # not judged before the second is over
    assert w.overload["held"] == 4
    assert w.overload["lagging"] == 4
    out = run(101, set())  # ticks 100..200: two windows close
    warned = [o for o in out if isinstance(o, Overloaded)]
    assert len(warned) == 1  # the second one (101..200) held nobody
    assert warned[0].share == pytest.approx(4 / 303)
    assert (warned[0].tick, warned[0].span_s) == (100, pytest.approx(1.0))
    # a partial last window (ticks 201..250), 5 of its 150 robot-ticks held: judged at the end
    _none(run(50, set(range(201, 206))), Overloaded)
    last = w.handle(RunOver(w.due))
    assert len(last) == 1
    assert isinstance(last[0], Overloaded)
    assert last[0].share == pytest.approx(5 / 150)
    assert w.handle(RunOver(w.due + 0.1)) == []  # that window is judged: a new empty one
    assert w.overload["robot_ticks"] == 3 * 251
    assert w.overload["held"] == 9


def test_realtime_under_the_bound_never_warns() -> None:
    w = _realtime(max_lag=0)
    for k in range(250):
        for i in range(N):
            w.handle(_cmd(i, w.tick - (1 if i == 0 and k == 50 else 0), at=w.due))
        _, out = _tick(w)
        _none(out, Overloaded)
    assert w.handle(RunOver(w.due)) == []
    assert w.overload["held"] == 1


def test_realtime_late_tick_is_counted_and_slipping_moves_the_clock() -> None:
    w = _realtime()
    step, out = _tick(w, late=0.02)
    assert step.late == pytest.approx(0.02)
    assert w.overload["late_ticks"] == 1
    _none(out, Behind)
    due = w.due
    step, out = _tick(w, late=SLIP_S + 0.05)
    assert _one(out, Behind).tick == 1
    assert w.due == pytest.approx(due + SLIP_S + 0.05 + DT)  # the clock goes on from now


def test_resumed_world_ticks_go_back() -> None:
    """A world resumed at tick 500 (its clock from that tick); the agents still answer the
    dead world's later ticks, then its own, which are lower: those are taken (realtime takes
    the latest), and a command of a tick ahead of the world's is not applied (not ours)."""
    w = _realtime(tick=500, ticks=600, now=7.0)
    assert w.due == pytest.approx(7.0)  # tick 500 is due at once
    for i in range(N):
        w.handle(_cmd(i, 540, at=7.0))  # answers the dead world's tick 540
    step, _ = _tick(w)
    assert step.tick == 500
    assert step.still.all()
    assert step.held.all()
    assert w.overload["lagging"] == 3
    for i in range(N):
        w.handle(_cmd(i, 500, at=w.due))  # the tick went back: taken
    assert (w.cmd_tick == 500).all()
    step, _ = _tick(w)
    assert step.tick == 501
    assert not step.still.any()
    assert not step.held.any()
    while not w.finished:
        for i in range(N):
            w.handle(_cmd(i, w.tick, at=w.due))
        step, _ = _tick(w)
    assert step.final
    assert step.tick == 600
    assert w.tick == 601
    assert w.handle(TickDue(w.due, 0.0)) == []  # no tick after the final one


def test_resumed_world_barrier_present_robots() -> None:
    w = World(N, 10, DT, "realtime", tick=5)
    assert w.handle(Present((0, 2))) == []
    assert w.alive.tolist() == [True, False, True]
    assert _one(w.handle(Start(3.0)), SendOdom) == SendOdom(5, (0, 2))
    w.handle(Sent(3.0))
    # a robot back after a resume starts held until its first command
    assert w.handle(RobotToken(1, True, 9.0)) == []
    assert not np.isfinite(w.cmd_at[1])
    step, _ = _tick(w)
    assert step.still.all()
    assert not step.held.any()


def test_realtime_robot_lost_and_back_waits_for_a_new_command() -> None:
    w = _realtime(cmd_timeout_s=1.0)
    for i in range(N):
        w.handle(_cmd(i, 0, at=0.0))
    step, _ = _tick(w)
    assert not step.still.any()
    assert w.handle(RobotToken(0, False, 10.0)) == [RobotLost(0, 1, 10.0)]
    step, _ = _tick(w)
    assert step.still[0]
    assert not step.alive[0]
    assert not step.held[0]  # gone: not a load
    assert w.handle(RobotToken(0, True, 10.5)) == [RobotBack(0, 2, 0.5, 10.5)]
    step, _ = _tick(w)  # its old command is within the timeout,
    assert step.still[0]  # but it stands still until a new one
    assert not step.held[0]
    w.handle(_cmd(0, w.tick, at=w.due))
    step, _ = _tick(w)
    assert not step.still.any()


def test_an_event_of_no_known_type_raises() -> None:
    """handle is exhaustive: an event it does not know is a bug, never taken as another."""
    with pytest.raises(AssertionError):
        World(2, 2, DT, "realtime").handle(object())  # type: ignore[arg-type]
