"""The member's protocol state machine (swarm/member_logic.py), fed events by hand: no zenoh,
no threads, no clock (docs/architecture.md, "Member"). The real-process tests
(test_integration, test_e2e*, test_faults) run the same machine behind its zenoh shell."""

from __future__ import annotations

from typing import Literal

import numpy as np
import pytest

from swarm import codec, laws, msgs
from swarm.member_logic import (
    Member,
    NeedScan,
    NeighbourToken,
    Note,
    OdomArrived,
    Output,
    PoseArrived,
    ScanReady,
    SendCmd,
    SendPose,
    TickDue,
)
from swarm.scenario import AgentConfig, parse_scenario

Mode = Literal["lockstep", "realtime"]
SCAN = [0.3, 0.1]  # one body sensed at (0.3, 0.1) from q_1


def _config() -> AgentConfig:
    """Member 1 of a path 0-1-2: N_1 = (0, 2)."""
    return parse_scenario(
        {
            "name": "tri",
            "graph": {"kind": "path"},
            "agents": {"positions": [[0.0, 0.0], [0.8, 0.1], [1.5, -0.4]]},
            "potential": {"kind": "log_barrier", "d": 1.0, "k": 0.05},
            "run": {"dt": 0.01, "duration": 1.0, "max_speed": 5.0},
        }
    ).member(1)


class Law(laws.Law):
    """u = Σ (q_j − q_i) + Σ offsets, and every call's arguments."""

    def __init__(self) -> None:
        self.calls: list[
            tuple[tuple[float, float], list[tuple[float, float]], list[tuple[float, float]]]
        ] = []

    def command(self, me: laws.Me) -> codec.FloatArray:
        q_i = me.q
        nbrs = [(float(x), float(y)) for x, y in me.neighbours.values()]
        offs = [(float(x), float(y)) for x, y in me.scan]
        self.calls.append(((float(q_i[0]), float(q_i[1])), nbrs, offs))
        u = np.zeros(2)
        for x, y in nbrs:
            u += np.array([x, y]) - q_i
        for x, y in offs:
            u += np.array([x, y])
        return u


def _member(mode: Mode = "lockstep", *, uses_scan: bool = True) -> tuple[Member, Law]:
    law = Law()
    return Member(_config(), mode, (0, 2), law, uses_scan=uses_scan, stale_s=0.5), law


def odom(
    tick: int, x: float = 0.8, *, scan: list[float] | None = SCAN, at: float = 0.0
) -> OdomArrived:
    return OdomArrived(msgs.Odom(msgs.SCHEMA, 1, tick, tick * 0.01, x, 0.1, 0.0, scan), at)


def pose(j: int, tick: int, x: float, *, at: float = 0.0) -> PoseArrived:
    return PoseArrived(j, msgs.Pose(msgs.SCHEMA, j, tick, tick * 0.01, x, 0.0, 0.0), at)


def cmds(out: list[Output]) -> list[msgs.Cmd]:
    return [o.cmd for o in out if isinstance(o, SendCmd)]


def notes(out: list[Output]) -> list[Note]:
    return [o for o in out if isinstance(o, Note)]


# ---- lockstep -------------------------------------------------------------------------------
def test_lockstep_tick_is_completed_by_the_last_neighbour_pose() -> None:
    m, law = _member()
    out = m.handle(odom(5))
    assert out == [SendPose(msgs.Pose(msgs.SCHEMA, 1, 5, 0.05, 0.8, 0.1, 0.0))]
    assert m.handle(pose(0, 5, 0.0)) == []
    assert m.handle(pose(2, 4, 1.5)) == []  # an older tick of 2: still waiting
    out = m.handle(pose(2, 5, 1.6))
    [cmd] = cmds(out)
    assert len(out) == 1
    assert (cmd.agent_id, cmd.tick, cmd.time) == (1, 5, 0.05)
    # u = (0 − 0.8, 0 − 0.1) + (1.6 − 0.8, 0 − 0.1) + (0.3, 0.1), unsaturated
    assert (cmd.vx, cmd.vy) == pytest.approx((0.3, -0.1))
    assert law.calls == [((0.8, 0.1), [(0.0, 0.0), (1.6, 0.0)], [(0.3, 0.1)])]
    assert m.ticks_done == 1
    assert m.handle(pose(0, 5, 0.0)) == []  # a late duplicate acts on nothing


def test_lockstep_retransmitted_odom_repeats_pose_and_command() -> None:
    m, law = _member()
    first = m.handle(odom(5))
    assert m.handle(odom(5)) == first  # pending: pose_5 again, no command yet
    m.handle(pose(0, 5, 0.0))
    done = m.handle(pose(2, 5, 1.6))
    again = m.handle(odom(5))
    assert again == [first[0], *done]  # the same pose_5 and cmd_5
    assert len(law.calls) == 1  # not computed again
    assert m.ticks_done == 1


def test_lockstep_ignores_odometry_older_than_the_tick_in_hand() -> None:
    m, _ = _member()
    m.handle(odom(5, 0.8))
    assert m.handle(odom(3, 9.0)) == []  # a second source, not the world
    assert m.odom is not None
    assert (m.odom.tick, m.odom.x) == (5, 0.8)
    m.handle(pose(0, 5, 0.0))
    [cmd] = cmds(m.handle(pose(2, 5, 1.6)))
    assert cmd.tick == 5
    assert m.handle(odom(4)) == []  # older than the tick done
    out = m.handle(odom(6))
    assert [type(o) for o in out] == [SendPose]  # the next tick goes on


def test_lockstep_neighbour_lost_is_not_waited_for_and_back_is_again() -> None:
    m, law = _member()
    m.handle(pose(2, 4, 1.5))  # 2's last pose, of an earlier tick
    m.handle(odom(5))
    m.handle(pose(0, 5, 0.0))
    out = m.handle(NeighbourToken(2, up=False))
    assert notes(out) == [Note("gone", 2)]
    [cmd] = cmds(out)  # the tick completes without 2
    assert cmd.tick == 5
    assert law.calls[-1][1] == [(0.0, 0.0), (1.5, 0.0)]  # its last pose stays in the law
    assert m.stale_neighbours() == [2]
    m.handle(odom(6))
    assert cmds(m.handle(pose(0, 6, 0.0))) != []  # 2 still gone: 0 alone completes tick 6
    out = m.handle(NeighbourToken(2, up=True))
    assert out == [Note("back", 2)]  # once, and no tick to complete
    assert m.stale_neighbours() == []  # lockstep: back means fresh
    m.handle(odom(7))
    assert m.handle(pose(0, 7, 0.0)) == []  # waits for 2 again
    assert cmds(m.handle(pose(2, 7, 1.4))) != []
    assert m.handle(NeighbourToken(2, up=True)) == []  # already back: no second note


def test_lockstep_unknown_neighbour_is_ignored() -> None:
    m, _ = _member()
    m.handle(odom(5))
    assert m.handle(pose(7, 5, 0.0)) == []
    assert m.handle(NeighbourToken(7, up=False)) == []
    assert set(m.nbrs) == {0, 2}


def test_lockstep_query_path_asks_for_the_scan_and_completes_on_it() -> None:
    m, law = _member()
    assert [type(o) for o in m.handle(odom(5, scan=None))] == [SendPose]
    m.handle(pose(0, 5, 0.0))
    assert m.scan_odom(5) is None  # not ready yet: nothing to ask
    assert m.handle(pose(2, 5, 1.6)) == [NeedScan(5)]
    assert m.handle(pose(2, 5, 1.6)) == [NeedScan(5)]  # asked again; the shell checks
    assert m.scan_odom(5) is m.odom
    assert m.handle(ScanReady(5, None)) == []  # no usable reply: the world retransmits
    assert m.ticks_done == 0
    assert m.handle(ScanReady(4, [(0.3, 0.1)])) == []  # not the tick in hand
    [cmd] = cmds(m.handle(ScanReady(5, [(0.3, 0.1)])))
    assert cmd.tick == 5
    assert law.calls[-1][2] == [(0.3, 0.1)]
    assert m.scan_odom(5) is None  # done: a second NeedScan is moot
    assert m.handle(ScanReady(5, [(9.0, 9.0)])) == []
    assert m.ticks_done == 1


def test_lockstep_law_without_scan_never_asks() -> None:
    m, law = _member(uses_scan=False)
    m.handle(odom(5, scan=None))
    m.handle(pose(0, 5, 0.0))
    assert len(cmds(m.handle(pose(2, 5, 1.6)))) == 1
    assert law.calls[-1][2] == []


def test_lockstep_ignores_tick_due() -> None:
    m, _ = _member()
    m.handle(odom(5))
    assert m.handle(TickDue(10.0)) == []


# ---- realtime -------------------------------------------------------------------------------
def _heard(m: Member, at: float = 0.0) -> None:
    m.handle(odom(3, at=at))
    m.handle(pose(0, 3, 0.0, at=at))
    m.handle(pose(2, 3, 1.6, at=at))


def test_realtime_arrivals_only_store_and_the_tick_sends() -> None:
    m, _ = _member("realtime")
    assert m.handle(TickDue(0.0)) == []  # the world has not spoken: nothing
    assert m.handle(odom(3)) == []
    assert m.handle(pose(0, 3, 0.0)) == []
    assert m.handle(pose(2, 3, 1.6)) == []
    out = m.handle(TickDue(0.1))
    assert [type(o) for o in out] == [SendPose, SendCmd]
    assert cmds(out)[0].tick == 3
    assert (cmds(out)[0].vx, cmds(out)[0].vy) == pytest.approx((0.3, -0.1))
    assert m.ticks_done == 1


def test_realtime_holds_still_until_every_live_neighbour_is_heard() -> None:
    m, law = _member("realtime")
    m.handle(odom(3))
    m.handle(pose(0, 3, 0.0))
    [cmd] = cmds(m.handle(TickDue(0.1)))
    assert (cmd.vx, cmd.vy, cmd.saturated) == (0.0, 0.0, False)
    assert law.calls == []
    m.handle(NeighbourToken(2, up=False))  # 2 is gone: not waited for
    [cmd] = cmds(m.handle(TickDue(0.2)))
    assert law.calls[-1][1] == [(0.0, 0.0)]
    assert (cmd.vx, cmd.vy) != (0.0, 0.0)


def test_realtime_stale_odometry_gives_zero_and_no_pose_noted_once() -> None:
    m, law = _member("realtime")
    _heard(m, at=0.0)
    assert cmds(m.handle(TickDue(0.4)))[0].vx != 0.0
    out = m.handle(TickDue(0.7))  # odometry 0.7 s old > 0.5 s
    assert Note("odom_old", age=pytest.approx(0.7)) in notes(out)
    assert not any(isinstance(o, SendPose) for o in out)
    [cmd] = cmds(out)
    assert (cmd.tick, cmd.vx, cmd.vy) == (3, 0.0, 0.0)
    calls = len(law.calls)
    out = m.handle(TickDue(0.8))
    assert notes(out) == []  # noted once
    assert cmds(out)[0].vx == 0.0
    assert len(law.calls) == calls
    m.handle(odom(4, at=0.85))
    m.handle(pose(0, 4, 0.0, at=0.85))
    m.handle(pose(2, 4, 1.6, at=0.85))
    out = m.handle(TickDue(0.9))
    assert Note("odom_fresh") in notes(out)
    assert [type(o) for o in out if not isinstance(o, Note)] == [SendPose, SendCmd]
    assert cmds(out)[0].vx != 0.0


def test_realtime_stale_neighbour_flagged_once_and_kept_in_the_law() -> None:
    m, law = _member("realtime")
    _heard(m, at=0.0)
    m.handle(odom(4, at=0.55))  # own odometry fresh, 0 and 2 not
    out = m.handle(TickDue(0.6))
    assert notes(out) == [
        Note("pose_old", 0, pytest.approx(0.6)),
        Note("pose_old", 2, pytest.approx(0.6)),
    ]
    assert m.stale_neighbours() == [0, 2]
    assert law.calls[-1][1] == [(0.0, 0.0), (1.6, 0.0)]
    assert cmds(out)[0].vx != 0.0  # stale poses still count as heard
    m.handle(odom(5, at=0.65))
    assert notes(m.handle(TickDue(0.7))) == []
    m.handle(pose(0, 5, 0.1, at=0.7))
    m.handle(odom(6, at=0.7))
    assert notes(m.handle(TickDue(0.75))) == [Note("fresh", 0)]
    assert m.stale_neighbours() == [2]


def test_realtime_neighbour_token_lost_and_back() -> None:
    m, _ = _member("realtime")
    _heard(m, at=0.0)
    assert notes(m.handle(NeighbourToken(0, up=False))) == [Note("gone", 0)]
    assert notes(m.handle(TickDue(0.1))) == []  # already stale: no pose_old note
    assert notes(m.handle(NeighbourToken(0, up=True))) == [Note("back", 0)]
    assert m.stale_neighbours() == [0]  # realtime: stale until a fresh pose
    m.handle(pose(0, 4, 0.0, at=0.15))
    assert notes(m.handle(TickDue(0.2))) == [Note("fresh", 0)]
    assert m.stale_neighbours() == []


def test_realtime_keeps_the_latest_pose_when_a_resumed_worlds_ticks_go_back() -> None:
    m, law = _member("realtime")
    _heard(m)
    m.handle(pose(0, 100, 0.0))
    m.handle(pose(0, 3, -0.2))  # the world resumed from an earlier state
    nb = m.nbrs[0].pose
    assert nb is not None
    assert (nb.tick, nb.x) == (3, -0.2)
    m.handle(odom(2))  # its odometry goes back too: kept
    out = m.handle(TickDue(0.1))
    assert cmds(out)[0].tick == 2
    assert law.calls[-1][1][0] == (-0.2, 0.0)
    ls, _ = _member("lockstep")  # lockstep keeps the newest tick
    ls.handle(pose(0, 100, 0.0))
    ls.handle(pose(0, 3, -0.2))
    held = ls.nbrs[0].pose
    assert held is not None
    assert held.tick == 100


def test_realtime_query_path_asks_and_completes_on_the_scan() -> None:
    m, law = _member("realtime")
    m.handle(odom(3, scan=None))
    m.handle(pose(0, 3, 0.0))
    m.handle(pose(2, 3, 1.6))
    out = m.handle(TickDue(0.1))
    assert [type(o) for o in out] == [SendPose, NeedScan]
    assert out[-1] == NeedScan(3)
    m.handle(odom(4, scan=None))  # a newer odometry during the query
    assert m.scan_odom(4) is None
    odom3 = m.scan_odom(3)
    assert odom3 is not None
    assert odom3.tick == 3
    [cmd] = cmds(m.handle(ScanReady(3, [(0.3, 0.1)])))
    assert cmd.tick == 3  # the tick's own odometry
    assert law.calls[-1][2] == [(0.3, 0.1)]
    assert m.handle(ScanReady(3, [(0.3, 0.1)])) == []  # answered already
    m.handle(TickDue(0.2))
    [cmd] = cmds(m.handle(ScanReady(4, None)))  # blind: stand still
    assert (cmd.tick, cmd.vx, cmd.vy) == (4, 0.0, 0.0)
    assert m.ticks_done == 2


def test_an_event_of_no_known_type_raises() -> None:
    """handle is exhaustive: an event it does not know is a bug, never taken as a scan."""
    member, _ = _member()
    with pytest.raises(AssertionError):
        member.handle(object())  # type: ignore[arg-type]
