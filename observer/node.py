"""ObserverNode: collects ground truth and everything public, streams it to rerun, and
writes the run's files and verdict when the world's final tick arrives.

It only reads: truth, every pose and command (validated and counted, so spoofed or broken
messages show in the report), and every process's drop counters.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from observer.recorder import Recorder, write_report, write_trajectory
from observer.report import build_report
from swarm import codec, keys, metrics, msgs
from swarm.bus import Inbox, direct, undeclare_all
from swarm.drops import DropCounter
from swarm.errors import Rejected
from swarm.goals import check_goal
from swarm.lifecycle import ParentWatch
from swarm.scenario import Scenario
from swarm.trajectory import Trajectory

log = logging.getLogger(__name__)

LOG_BATCH_S = 0.1     # [s] of wall time: how long a tick may wait to be sent to rerun


class ObserverNode:
    """The observer of ``scenario``, writing to ``out``.

    Args:
        scenario: the scenario being run.
        session: an open zenoh session (owned by the caller).
        out: output folder (created).
        mode: ``lockstep`` or ``realtime`` (which checks apply).
        log_every: log every n-th tick to rerun (the .npz keeps every tick); 0 picks the
            smallest n that keeps the recording at or below 50 Hz of simulated time.
        serve_port: also serve the recording live on this loopback port (rerun gRPC).
    """

    def __init__(self, scenario: Scenario, session: zenoh.Session, out: Path, mode: str, *,
                 log_every: int = 0, serve_port: int | None = None) -> None:
        self.scenario, self.out, self.mode = scenario, out, mode
        ns = self._ns = scenario.namespace
        out.mkdir(parents=True, exist_ok=True)
        self.drops = DropCounter("observer", log)
        self.stop_event = threading.Event()
        self._events = Inbox()
        self._lock = threading.Lock()              # drop counters (callbacks count too)
        self._rows: dict[int, msgs.Truth] = {}
        self._final: msgs.Truth | None = None
        self._remote: dict[str, dict[str, int]] = {}
        self._log_every = log_every or max(1, round(0.02 / scenario.run.dt))
        self._unlogged: list[msgs.Truth] = []      # ticks for rerun's next batch
        self._logged_at = time.monotonic()
        self._recorder = Recorder(scenario, out / "run.rrd", serve_port=serve_port)
        self._subs = [
            session.declare_subscriber(keys.truth(ns), self._events.handler("truth")),
            session.declare_subscriber(keys.all_poses(ns), self._validator(msgs.Pose)),
            session.declare_subscriber(keys.all_cmds(ns), self._validator(msgs.Cmd)),
            session.declare_subscriber(keys.all_stats(ns), self._events.handler("stats")),
            session.declare_subscriber(keys.control(ns), self._events.handler("control")),
            session.declare_subscriber(keys.goal(ns), self._events.handler("goal")),
        ]
        self.goals: list[tuple[float, float, float]] = []   # run-time goals, as the leader
        self._token = session.liveliness().declare_token(keys.alive(ns, "observer"))
        self.report: dict[str, Any] | None = None

    def _validator(self, kind: type[msgs.Pose] | type[msgs.Cmd]
                   ) -> zenoh.handlers.Callback[zenoh.Sample]:
        """A callback that validates (and counts) a pose or command in place: the observer
        keeps nothing of them, so they need not cross to the main thread."""
        def handler(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                i = keys.agent_id_of(self._ns, key)
                if not 0 <= i < self.scenario.n:
                    raise Rejected("unknown_id", f"no agent {i}")
                codec.decode(sample.payload.to_bytes(), kind, agent_id=i)
            except Rejected as exc:
                with self._lock:
                    self.drops.drop(exc, key)
            except ValueError as exc:
                with self._lock:
                    self.drops.drop(Rejected("bad_key", str(exc)), key)
        return direct(handler)

    def request_stop(self) -> None:
        self.stop_event.set()
        self._events.put("stop")

    def _handle(self, kind: str, key: str, payload: bytes) -> None:
        try:
            if kind == "truth":
                self._on_truth(codec.decode(payload, msgs.Truth))
            elif kind == "stats":
                st = codec.decode(payload, msgs.Stats)
                if key != keys.stats(self._ns, st.role, st.agent_id):  # its own key only
                    raise Rejected("id_mismatch", f"Stats of {st.role}/{st.agent_id} on {key}")
                self._remote[f"{st.role}/{st.agent_id}"] = dict(st.dropped)
            elif kind == "control" and codec.decode(payload, msgs.Control).command == "stop":
                self.stop_event.set()
            elif kind == "goal" and self.scenario.leader is not None:
                goal = check_goal(codec.decode(payload, msgs.Goal))
                if self.scenario.leader.mode != "stationary":
                    self.goals.append((goal.x, goal.y, goal.epsilon))
                    self._recorder.log_goal(goal.x, goal.y, goal.epsilon)
        except Rejected as exc:
            with self._lock:
                self.drops.drop(exc, key)

    def _on_truth(self, msg: msgs.Truth) -> None:
        if len(msg.theta) != self.scenario.n:
            raise Rejected("shape", f"truth has {len(msg.theta)} robots, expected "
                                    f"{self.scenario.n}")
        if msg.tick in self._rows:
            return
        self._rows[msg.tick] = msg
        if msg.final:
            self._final = msg
        if msg.tick % self._log_every == 0 or msg.final:
            self._unlogged.append(msg)
        if msg.final or time.monotonic() - self._logged_at >= LOG_BATCH_S:
            self._log_unlogged()

    def _log_unlogged(self) -> None:
        """Send the ticks held for rerun as one batch of columns (cheaper than a call per
        tick: the observer's CPU per tick fell from 2.46 to 1.74 ms)."""
        self._logged_at = time.monotonic()
        rows, self._unlogged = self._unlogged, []
        if not rows:
            return
        sc, n = self.scenario, self.scenario.n
        q = np.array([r.q for r in rows]).reshape(len(rows), n, 2)
        u = np.array([r.u for r in rows]).reshape(len(rows), n, 2)
        theta = np.array([r.theta for r in rows]) if sc.kinematics == "unicycle" else None
        self._recorder.log_ticks(np.array([r.tick for r in rows]),
                                 np.array([r.time for r in rows]), q,
                                 metrics.min_pair_distance_series(q),
                                 metrics.lyapunov_series(q, sc.edges, sc.potential),
                                 metrics.speeds(u, sc.kinematics).max(axis=-1), theta=theta)

    def trajectory(self) -> Trajectory:
        """Everything received so far, in tick order."""
        rows = [self._rows[k] for k in sorted(self._rows)]
        n = self.scenario.n
        if not rows:
            z = np.zeros((0, n, 2))
            return Trajectory(np.zeros(0), z, np.zeros((0, n)), z.copy(),
                              np.zeros((0, n), bool), self.scenario.edges)
        return Trajectory(
            t=np.array([r.time for r in rows]),
            q=np.array([r.q for r in rows]).reshape(len(rows), n, 2),
            theta=np.array([r.theta for r in rows]),
            u=np.array([r.u for r in rows]).reshape(len(rows), n, 2),
            saturated=np.array([r.saturated for r in rows], dtype=bool),
            edges=self.scenario.edges,
            leader=self.scenario.leader.agent_id if self.scenario.leader is not None else -1,
            alive=np.array([r.alive for r in rows], dtype=bool),
            kinematics=self.scenario.kinematics)

    def run(self, *, timeout_s: float = 600.0, parent: ParentWatch | None = None) -> int:
        """Collect until the final tick (or stop, or ``timeout_s``), then write the files.

        Returns:
            0 if every applicable check passed, 1 otherwise.
        """
        start = time.monotonic()
        first_at: float | None = None
        while self._final is None and not self.stop_event.is_set():
            if time.monotonic() - start > timeout_s:
                log.error("observer: no final tick within %.0f s", timeout_s)
                break
            if parent is not None and parent.orphaned():
                log.warning("observer: launcher gone, writing what it has")
                break
            event = self._events.get(LOG_BATCH_S)
            if event is None:
                self._log_unlogged()               # a quiet world: show what is held
                continue
            self._handle(*event)
            if first_at is None and self._rows:
                first_at = time.monotonic()
        while (event := self._events.get_nowait()) is not None:    # what is already queued
            self._handle(*event)
        wall = time.monotonic() - (first_at if first_at is not None else start)
        return self.finish(wall)

    def finish(self, wall_s: float) -> int:
        self._log_unlogged()
        traj = self.trajectory()
        with self._lock:
            dropped = {**self._remote, "observer/0": dict(self.drops.counts)}
        dropped = {who: c for who, c in dropped.items() if c}
        expected = self.scenario.run.ticks + 1
        complete = self._final is not None and traj.ticks == expected
        if self._final is not None and traj.ticks != expected:
            log.error("observer: %d of %d ticks received", traj.ticks, expected)
        write_trajectory(self.out / "trajectory.npz", traj)
        if traj.ticks:
            self.report = build_report(self.scenario, traj, self.mode, wall_s=wall_s,
                                       dropped=dropped, complete=complete, goals=self.goals)
        else:
            self.report = {"scenario": self.scenario.name, "mode": self.mode, "passed": False,
                           "complete": False, "checks": {}, "ticks": 0, "wall_s": wall_s,
                           "dropped": dropped}
        write_report(self.out / "report.json", self.report)
        verdict = "PASSED" if self.report["passed"] else "FAILED"
        self._recorder.event(f"verdict: {verdict}", "INFO" if self.report["passed"] else "WARN")
        self._recorder.close()
        log.info("observer: %s (%d ticks, %d dropped)", verdict, traj.ticks,
                 sum(sum(c.values()) for c in dropped.values()))
        return 0 if self.report["passed"] else 1

    def close(self) -> None:
        undeclare_all(self._token, *self._subs)
