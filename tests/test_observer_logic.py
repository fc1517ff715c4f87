"""The observer's protocol state machine (observer/logic.py), fed events by hand: no zenoh,
no threads, no clock (docs/architecture.md, "Observer"). The real-process tests
(test_integration, test_e2e*, test_faults, test_recording) run the same machine behind its
zenoh shell."""

from __future__ import annotations

from typing import Any

import pytest

from observer.journal import Kind
from observer.logic import (
    HISTORY_RETRY_S,
    LOG_BATCH_S,
    AskHistory,
    Finish,
    GoalArrived,
    LastCall,
    LogGoal,
    LogTicks,
    Note,
    Observer,
    Output,
    Quiet,
    Record,
    ReplayDone,
    ResumeMark,
    StatsArrived,
    Stop,
    Timer,
    TruthArrived,
)
from swarm import codec, msgs
from swarm.scenario import Scenario, parse_scenario

N = 3
T = 10  # the final tick: 0.1 s at dt 0.01


def _scenario(leader: dict[str, Any] | None = None) -> Scenario:
    data: dict[str, Any] = {
        "name": "tri",
        "graph": {"kind": "path"},
        "agents": {"positions": [[0.0, 0.0], [0.8, 0.1], [1.5, -0.4]]},
        "potential": {"kind": "log_barrier", "d": 1.0, "k": 0.05},
        "run": {"dt": 0.01, "duration": 0.1},
    }
    if leader is not None:
        data["leader"] = leader
    return parse_scenario(data)


def _truth(k: int, *, x: float = 0.0) -> msgs.Truth:
    return msgs.Truth(
        msgs.SCHEMA,
        k,
        k * 0.01,
        [x + k, 0.0, 1.0, 0.0, 2.0, 0.0],
        [0.0] * N,
        [0.0] * (2 * N),
        [False] * N,
        [True] * N,
        final=k == T,
    )


def _arrive(
    k: int,
    at: float,
    *,
    live: bool = True,
    x: float = 0.0,
    replay: bool = False,
    wall: float = 1000.0,
) -> TruthArrived:
    msg = _truth(k, x=x)
    return TruthArrived(msg, codec.encode(msg), live, at, wall, replay)


def _feed(
    obs: Observer,
    ticks: range | list[int],
    at: float = 0.0,
    *,
    step: float = 0.001,
    live: bool = True,
) -> list[Output]:
    out: list[Output] = []
    for i, k in enumerate(ticks):
        out += obs.handle(_arrive(k, at + i * step, live=live))
    return out


def _of(outs: list[Output], kind: type[Any]) -> list[Any]:
    return [o for o in outs if isinstance(o, kind)]


def _logged(outs: list[Output]) -> list[int]:
    return [r.tick for batch in _of(outs, LogTicks) for r in batch.rows]


def _finish(obs: Observer, now: float = 50.0) -> Finish:
    outs = obs.handle(Stop(now))
    assert isinstance(outs[-1], Finish)
    return outs[-1]


# ---- truth in order ---------------------------------------------------------------------------
def test_truth_in_order_completes_the_run_at_the_final_tick() -> None:
    obs = Observer(_scenario(), log_every=1, now=0.0)
    outs = _feed(obs, range(T))
    assert obs.final is None
    assert [o.kind for o in _of(outs, Record)] == [Kind.TRUTH] * T
    assert [codec.decode(o.payload, msgs.Truth).tick for o in _of(outs, Record)] == list(range(T))
    outs = obs.handle(_arrive(T, 0.05))
    assert obs.final is not None
    assert obs.final.tick == T
    assert _of(outs, Record) == [Record(Kind.TRUTH, codec.encode(_truth(T)))]
    assert isinstance(outs[-1], LogTicks)
    assert outs[-1].rows[-1].tick == T
    assert obs.missing() == []
    assert obs.recovered == obs.superseded == 0
    assert obs.handle(Timer(10.0)) == []  # nothing missing, final: nothing to ask
    assert obs.handle(LastCall(10.0)) == []
    end = _finish(obs)
    assert end.final
    assert end.complete
    assert end.missing == ()
    assert [r.tick for r in end.rows] == list(range(T + 1))


def test_ticks_go_to_rerun_in_batches_every_log_every_and_the_final_one() -> None:
    obs = Observer(_scenario(), log_every=3, now=0.0)
    outs = _feed(obs, range(8), step=LOG_BATCH_S / 10)  # 0.07 s: no batch yet
    assert _of(outs, LogTicks) == []
    outs = obs.handle(_arrive(8, LOG_BATCH_S))  # a batch is due
    assert _logged(outs) == [0, 3, 6]
    assert obs.handle(_arrive(9, LOG_BATCH_S + 0.01)) == [
        Record(Kind.TRUTH, codec.encode(_truth(9)))
    ]  # held, not yet sent
    assert _logged(obs.handle(Quiet(LOG_BATCH_S + 0.02))) == [9]
    assert obs.handle(Quiet(LOG_BATCH_S + 0.03)) == []  # nothing held
    assert _logged(obs.handle(_arrive(T, LOG_BATCH_S + 0.04))) == [T]  # final: not a multiple


def test_the_default_log_every_keeps_rerun_at_50_hz() -> None:
    assert Observer(_scenario(), now=0.0).log_every == 2  # dt 0.01
    assert Observer(_scenario(), log_every=5, now=0.0).log_every == 5


def test_stop_flushes_what_is_held_then_finishes() -> None:
    obs = Observer(_scenario(), log_every=1, now=0.0)
    _feed(obs, range(3))
    outs = obs.handle(Stop(0.01))
    assert _logged(outs) == [0, 1, 2]
    assert isinstance(outs[-1], Finish)
    assert not outs[-1].final
    assert not outs[-1].complete


def test_a_stop_before_any_truth_finishes_empty() -> None:
    end = _finish(Observer(_scenario(), now=0.0))
    assert end == Finish((), False, False, ())


# ---- missing ticks and the world's history ----------------------------------------------------
def test_a_gap_is_asked_from_history_retried_and_filled_by_the_reply() -> None:
    obs = Observer(_scenario(), log_every=1, now=0.0)
    _feed(obs, [0, 1, 2, 5, 6], at=10.0)
    assert obs.missing() == [(3, 4)]
    assert obs.handle(Timer(10.01)) == [AskHistory(((3, 4),))]
    assert obs.handle(Timer(10.01 + HISTORY_RETRY_S / 2)) == []  # asked just now
    _feed(obs, [7], at=10.9)
    assert obs.handle(Timer(10.01 + HISTORY_RETRY_S)) == [AskHistory(((3, 4),))]  # again
    outs = obs.handle(_arrive(3, 11.1, live=False)) + obs.handle(_arrive(4, 11.1, live=False))
    assert [o.kind for o in _of(outs, Record)] == [Kind.TRUTH_HISTORY] * 2
    assert obs.recovered == 2
    assert obs.missing() == []
    _feed(obs, [8], at=11.9)
    assert obs.handle(Timer(12.05)) == []  # nothing missing, the stream not quiet
    assert obs.handle(Timer(11.9 + HISTORY_RETRY_S)) == [AskHistory(((9, -1),))]  # quiet


def test_several_gaps_are_asked_in_one_go() -> None:
    obs = Observer(_scenario(), now=0.0)
    _feed(obs, [1, 2, 5, 9])
    assert obs.handle(Timer(0.01)) == [AskHistory(((0, 0), (3, 4), (6, 8)))]


def test_a_quiet_stream_before_the_final_tick_asks_for_every_tick_after_the_last() -> None:
    obs = Observer(_scenario(), now=0.0)
    _feed(obs, range(4), at=5.0, step=0.0)
    assert obs.handle(Timer(5.0 + HISTORY_RETRY_S * 0.9)) == []
    assert obs.handle(Timer(5.0 + HISTORY_RETRY_S)) == [AskHistory(((4, -1),))]
    assert obs.handle(Timer(5.0 + HISTORY_RETRY_S * 1.5)) == []  # not again at once
    _feed(obs, [7], at=7.0)  # a gap too: both asked
    assert obs.handle(Timer(8.0)) == [AskHistory(((4, 6), (8, -1)))]


def test_an_observer_that_never_heard_the_stream_asks_from_tick_0() -> None:
    obs = Observer(_scenario(), now=3.0)
    assert obs.handle(Timer(3.5)) == []
    assert obs.handle(Timer(3.0 + HISTORY_RETRY_S)) == [AskHistory(((0, -1),))]


def test_the_final_tick_with_gaps_gets_a_last_call_at_once_and_is_not_complete() -> None:
    obs = Observer(_scenario(), now=0.0)
    assert obs.handle(LastCall(0.0)) == []  # no final tick: nothing to complete
    _feed(obs, [0, 1, 2, 6, 7, 8, 9, T])
    assert obs.handle(Timer(0.01)) == [AskHistory(((3, 5),))]
    assert obs.handle(Timer(0.02)) == []  # the retry rule
    assert obs.handle(LastCall(0.02)) == [AskHistory(((3, 5),))]  # forced
    _feed(obs, [3, 4], live=False)
    end = _finish(obs)
    assert end.final
    assert not end.complete
    assert end.missing == ((5, 5),)
    assert [r.tick for r in end.rows] == [0, 1, 2, 3, 4, 6, 7, 8, 9, T]


def test_history_fills_a_run_to_complete() -> None:
    obs = Observer(_scenario(), now=0.0)
    _feed(obs, [0, 1, 8, 9, T])
    assert obs.handle(LastCall(1.0)) == [AskHistory(((2, 7),))]
    _feed(obs, range(2, 8), live=False)
    assert obs.handle(LastCall(1.1)) == []
    assert _finish(obs).complete


def test_a_history_truth_of_a_tick_held_is_ignored() -> None:
    obs = Observer(_scenario(), now=0.0)
    _feed(obs, range(4))
    assert obs.handle(_arrive(2, 0.1, live=False, x=9.0)) == []
    assert obs.recovered == 0
    assert obs.rows[2].q[0] == 2.0
    assert obs.handle(_arrive(2, 0.1, live=False)) == []  # the same again
    assert len(obs.rows) == 4


# ---- a world that went back -------------------------------------------------------------------
def test_a_live_truth_going_back_supersedes_the_later_rows() -> None:
    obs = Observer(_scenario(), log_every=1, now=0.0)
    _feed(obs, range(7))
    outs = obs.handle(_arrive(4, 0.1, x=5.0))  # the world restarted from tick 4's state
    assert outs[0] == Note("went_back", 4, 3)  # 4, 5, 6 superseded
    assert Record(Kind.TRUTH, codec.encode(_truth(4, x=5.0))) in outs
    assert obs.superseded == 3
    assert sorted(obs.rows) == [0, 1, 2, 3, 4]
    assert obs.rows[4].q[0] == 9.0  # the new one
    assert obs.missing() == []
    assert obs.handle(Timer(0.1)) == []
    _feed(obs, range(5, T + 1), at=0.2, live=True)
    end = _finish(obs)
    assert end.complete
    assert len(end.rows) == T + 1


def test_a_live_repeat_of_the_last_tick_supersedes_it() -> None:
    obs = Observer(_scenario(), now=0.0)
    _feed(obs, range(3))
    outs = obs.handle(_arrive(2, 0.1, x=1.0))
    assert outs[0] == Note("went_back", 2, 1)
    assert obs.superseded == 1
    assert obs.rows[2].q[0] == 3.0


def test_going_back_below_a_gap_drops_the_rows_above_it_and_the_gap_with_them() -> None:
    obs = Observer(_scenario(), now=0.0)
    _feed(obs, [0, 1, 5, 6])
    assert obs.missing() == [(2, 4)]
    outs = obs.handle(_arrive(1, 0.1))
    assert outs[0] == Note("went_back", 1, 3)  # 1, 5, 6 (held), not 2-4 (missing)
    assert obs.missing() == []
    assert sorted(obs.rows) == [0, 1]


def test_a_history_truth_after_the_live_stream_is_not_going_back() -> None:
    obs = Observer(_scenario(), now=0.0)
    _feed(obs, [0, 5])
    assert _of(obs.handle(_arrive(3, 0.1, live=False)), Note) == []
    outs = obs.handle(_arrive(6, 0.2))  # live, after the last live: no going back
    assert _of(outs, Note) == []
    assert obs.superseded == 0


# ---- stats, goals ----------------------------------------------------------------------------
def test_stats_keep_the_latest_counters_per_process() -> None:
    obs = Observer(_scenario(), now=0.0)
    a, b = b"a", b"b"
    assert obs.handle(StatsArrived("agent/1", {"decode": 1}, a)) == [Record(Kind.STATS, a)]
    obs.handle(StatsArrived("world/0", {"shape": 2}, b))
    obs.handle(StatsArrived("agent/1", {"decode": 3, "range": 1}, b))
    assert obs.remote == {"agent/1": {"decode": 3, "range": 1}, "world/0": {"shape": 2}}


@pytest.mark.parametrize(("mode", "moves"), [("goal", True), ("stationary", False)])
def test_goals_are_journaled_and_kept_when_the_leader_moves(mode: str, moves: bool) -> None:
    leader: dict[str, Any] = {"id": 0, "mode": mode}
    if moves:
        leader["goal"] = [1.0, 1.0]
    obs = Observer(_scenario(leader), now=0.0)
    goal = msgs.Goal(msgs.SCHEMA, 2.0, -1.0, 0.2)
    outs = obs.handle(GoalArrived(goal, b"g"))
    assert outs[0] == Record(Kind.GOAL, b"g")
    assert outs[1:] == ([LogGoal(2.0, -1.0, 0.2)] if moves else [])
    assert obs.goals == ([(2.0, -1.0, 0.2)] if moves else [])


# ---- resume from the journal ------------------------------------------------------------------
def test_a_replay_rebuilds_the_state_without_journaling_it_again() -> None:
    obs = Observer(_scenario({"id": 0, "goal": [1.0, 1.0]}), log_every=2, now=0.0)
    outs: list[Output] = []
    for k in range(6):
        outs += obs.handle(_arrive(k, 1.0 + k, replay=True, wall=100.0 + k))
    outs += obs.handle(_arrive(3, 7.0, replay=True, wall=107.0))  # the world went back
    outs += obs.handle(_arrive(8, 8.0, live=False, replay=True))  # recovered from history
    outs += obs.handle(StatsArrived("world/0", {"decode": 1}, b"s", replay=True))
    outs += obs.handle(GoalArrived(msgs.Goal(msgs.SCHEMA, 1.0, 2.0, 0.1), b"g", replay=True))
    outs += obs.handle(ResumeMark())
    assert outs == [LogGoal(1.0, 2.0, 0.1)]  # no Record, no LogTicks, no Note
    assert obs.superseded == 3
    assert obs.recovered == 1
    assert obs.resumes == 1
    assert obs.remote == {"world/0": {"decode": 1}}
    assert obs.goals == [(1.0, 2.0, 0.1)]
    assert obs.first_wall == 100.0  # the journal's time of the first truth
    outs = obs.handle(ReplayDone(9.0))
    assert _logged(outs) == [0, 2, 8]  # every held tick, by log_every, in one go
    assert outs[-1] == Note("resumed", 8, 5)  # ticks 0-3 and 8
    assert obs.resumes == 2
    assert obs.missing() == [(4, 7)]
    # the stream goes on: what comes now is journaled, and tick 3 was the last live one
    outs = obs.handle(_arrive(9, 9.1))
    assert _of(outs, Record) == [Record(Kind.TRUTH, codec.encode(_truth(9)))]
    assert _of(outs, Note) == []
    assert obs.handle(Timer(9.2)) == [AskHistory(((4, 7),))]


def test_a_replay_of_a_finished_run_is_complete() -> None:
    obs = Observer(_scenario(), now=0.0)
    for k in range(T + 1):
        obs.handle(_arrive(k, 0.0, replay=True))
    obs.handle(ReplayDone(1.0))
    assert obs.final is not None
    assert obs.handle(LastCall(1.0)) == []
    assert _finish(obs).complete


def test_an_event_of_no_known_type_raises() -> None:
    """handle is exhaustive: an event it does not know is a bug, never taken as a Stop."""
    with pytest.raises(AssertionError):
        Observer(_scenario(), now=0.0).handle(object())  # type: ignore[arg-type]
