"""ObserverNode: collects ground truth and everything public, streams it to rerun, and
writes the run's files and verdict when the world's final tick arrives.

It only reads: truth, every pose and command (validated and counted, so spoofed or broken
messages show in the report), and every process's drop counters.

Faults: everything it keeps is appended to its journal as it arrives (``observer.journal``);
with ``resume`` a restarted observer reads it back, keeps the previous recording as
``run.part-N.rrd`` and writes the whole run again to ``run.rrd``. Ticks it missed (it was down,
or the router was) are asked from the world's history (``{ns}/world/history``). A live truth
with a tick at or below the last one means the world went back to a persisted state: its
rows from that tick on are superseded by the new ones.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any, cast

import numpy as np
import zenoh

from observer.journal import Frame, Journal, Kind, header_of
from observer.recorder import Recorder, write_report, write_trajectory
from observer.report import Series, build_report
from swarm import codec, keys, msgs
from swarm.bus import Inbox, direct, undeclare_all
from swarm.drops import DropCounter
from swarm.errors import Rejected
from swarm.goals import check_goal
from swarm.lifecycle import ParentWatch
from swarm.scenario import Scenario
from swarm.trajectory import Trajectory

log = logging.getLogger(__name__)

LOG_BATCH_S = 0.1     # [s] of wall time: how long a tick may wait to be sent to rerun
HISTORY_RETRY_S = 1.0  # [s] between two requests for ticks still missing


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
        resume: go on from ``out``'s journal (a restarted observer of the same run).

    Raises:
        observer.journal.JournalError: ``resume`` with a journal of another run.
    """

    def __init__(self, scenario: Scenario, session: zenoh.Session, out: Path, mode: str, *,
                 log_every: int = 0, serve_port: int | None = None,
                 resume: bool = False) -> None:
        self.scenario, self.out, self.mode = scenario, out, mode
        self._session = session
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
        self._last_live: int | None = None         # tick of the last truth of the stream
        self._first_wall: float | None = None      # wall time of the first truth [s]
        self._asked_at = -float("inf")
        self._live_at = time.monotonic()           # when the last live truth came
        self._drops_journaled = 0
        self.resumes = self.recovered = self.superseded = 0
        self._top = -1                             # the highest tick held
        self._journal = Journal(out / "observer.journal", header_of(scenario), resume=resume)
        self.goals: list[tuple[float, float, float]] = []   # run-time goals, as the leader
        if self._journal.replayed:
            self._keep_previous_recording(out / "run.rrd")
        else:                                      # a new run: no parts of an earlier one
            for part in out.glob("run.part-*.rrd"):
                part.unlink()
        self._recorder = Recorder(scenario, out / "run.rrd", serve_port=serve_port)
        self._replaying = False
        if self._journal.replayed:
            self._replay(self._journal.replayed)
        self._subs = [
            session.declare_subscriber(keys.truth(ns), self._events.handler("truth")),
            session.declare_subscriber(keys.all_poses(ns), self._validator(msgs.Pose)),
            session.declare_subscriber(keys.all_cmds(ns), self._validator(msgs.Cmd)),
            session.declare_subscriber(keys.all_stats(ns), self._events.handler("stats")),
            session.declare_subscriber(keys.control(ns), self._events.handler("control")),
            session.declare_subscriber(keys.goal(ns), self._events.handler("goal")),
        ]
        self._token = session.liveliness().declare_token(keys.alive(ns, "observer"))
        self.report: dict[str, Any] | None = None

    def _validator(self, kind: type[msgs.Pose] | type[msgs.Cmd]
                   ) -> zenoh.handlers.Callback[zenoh.Sample]:
        """A callback that validates (and counts) a pose or command in place: the observer
        keeps nothing of them, so they need not cross to the main thread."""
        def handler(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                codec.decode(sample.payload.to_bytes(), kind,
                             agent_id=keys.member_of(self._ns, key, self.scenario.n))
            except Rejected as exc:
                with self._lock:
                    self.drops.drop(exc, key)
        return direct(handler)

    def request_stop(self) -> None:
        self.stop_event.set()
        self._events.put("stop")

    def _handle(self, kind: str, key: str, payload: bytes) -> None:
        try:
            if kind in ("truth", "history"):
                self._on_truth(codec.decode(payload, msgs.Truth), payload, live=kind == "truth")
            elif kind == "stats":
                st = codec.decode(payload, msgs.Stats)
                # its own key only (a role off the wire is any string; the key decides)
                if key != keys.stats(self._ns, cast(keys.Role, st.role), st.agent_id):
                    raise Rejected("id_mismatch", f"Stats of {st.role}/{st.agent_id} on {key}")
                self._remote[f"{st.role}/{st.agent_id}"] = dict(st.dropped)
                self._record(Kind.STATS, payload)
            elif kind == "control" and codec.decode(payload, msgs.Control).command == "stop":
                self.stop_event.set()
            elif kind == "goal" and self.scenario.leader is not None:
                goal = check_goal(codec.decode(payload, msgs.Goal))
                self._record(Kind.GOAL, payload)
                if self.scenario.leader.mode != "stationary":
                    self.goals.append((goal.x, goal.y, goal.epsilon))
                    self._recorder.log_goal(goal.x, goal.y, goal.epsilon)
        except Rejected as exc:
            with self._lock:
                self.drops.drop(exc, key)

    # ---- the journal ----------------------------------------------------------------------
    def _record(self, kind: Kind, payload: bytes) -> None:
        if not self._replaying:
            self._journal.append(kind, payload)

    def _record_drops(self) -> None:
        """The observer's own drop counters, into the journal when they changed."""
        with self._lock:
            if self.drops.version == self._drops_journaled:
                return
            self._drops_journaled = self.drops.version
            counts = dict(self.drops.counts)
        self._record(Kind.OWN_DROPS, codec.encode(msgs.Stats(msgs.SCHEMA, "observer", 0,
                                                             counts)))

    def _keep_previous_recording(self, path: Path) -> None:
        """A resumed observer writes the whole run to ``run.rrd`` again; the previous
        recording stays as it was written, as ``run.part-N.rrd``."""
        if not path.exists():
            return
        n = 1
        while (kept := path.with_name(f"run.part-{n}.rrd")).exists():
            n += 1
        path.replace(kept)
        log.warning("observer: resuming; the previous recording is kept as %s", kept)

    def _replay(self, frames: list[Frame]) -> None:
        """Rebuild the state of the observer that wrote ``frames`` (the same handlers, not
        journaled again), then send all of it to the new recording."""
        self._replaying = True
        kinds = {Kind.TRUTH: "truth", Kind.TRUTH_HISTORY: "history", Kind.GOAL: "goal",
                 Kind.STATS: "stats"}
        for f in frames:
            if f.kind in kinds:
                if f.kind in (Kind.TRUTH, Kind.TRUTH_HISTORY) and self._first_wall is None:
                    self._first_wall = f.wall
                self._handle(kinds[f.kind], "journal", f.payload)
            elif f.kind == Kind.OWN_DROPS:
                with self._lock:
                    self.drops.counts = dict(codec.decode(f.payload, msgs.Stats).dropped)
            elif f.kind == Kind.RESUMED:
                self.resumes += 1
        self._replaying = False
        self.resumes += 1
        self._unlogged = [self._rows[k] for k in sorted(self._rows)
                          if k % self._log_every == 0 or self._rows[k].final]
        self._log_unlogged()
        self._recorder.event(f"observer resumed with {len(self._rows)} ticks from its journal",
                             "WARN")
        log.warning("observer: resumed from %s: %d ticks (last %s), %d goals, restart %d",
                    self._journal.path, len(self._rows), max(self._rows, default=None),
                    len(self.goals), self.resumes)

    # ---- truth ----------------------------------------------------------------------------
    def _on_truth(self, msg: msgs.Truth, payload: bytes, *, live: bool) -> None:
        """A truth from the live stream (``live``) or from the world's history."""
        if len(msg.theta) != self.scenario.n:
            raise Rejected("shape", f"truth has {len(msg.theta)} robots, expected "
                                    f"{self.scenario.n}")
        if live:
            if self._last_live is not None and msg.tick <= self._last_live:
                # the world went back to a persisted state: what it said after it is void
                gone = [k for k in self._rows if k >= msg.tick]
                for k in gone:
                    del self._rows[k]
                self._top = max(self._rows, default=-1)
                self.superseded += len(gone)
                if not self._replaying:
                    log.warning("observer: the world went back to tick %d (restarted from its "
                                "state?); %d later ticks superseded", msg.tick, len(gone))
            self._last_live, self._live_at = msg.tick, time.monotonic()
        elif msg.tick in self._rows:
            return
        else:
            self.recovered += 1
        self._record(Kind.TRUTH if live else Kind.TRUTH_HISTORY, payload)
        if self._first_wall is None:
            self._first_wall = time.time()
        self._rows[msg.tick] = msg
        self._top = max(self._top, msg.tick)
        if msg.final:
            self._final = msg
        if self._replaying:
            return                                 # sent to rerun in one go after the replay
        if msg.tick % self._log_every == 0 or msg.final:
            self._unlogged.append(msg)
        if msg.final or time.monotonic() - self._logged_at >= LOG_BATCH_S:
            self._log_unlogged()

    def _log_unlogged(self) -> None:
        """Send the ticks held for rerun as one batch of columns (cheaper than a call per
        tick: BENCHMARKS.md, "lockstep after the callback-driven tick")."""
        self._logged_at = time.monotonic()
        rows, self._unlogged = self._unlogged, []
        if not rows:
            return
        traj = self._trajectory_of(rows)
        series = Series.of(self.scenario, traj)
        self._recorder.log_ticks(np.array([r.tick for r in rows]), traj.t, traj.q,
                                 series.dmin, series.v, series.speed,
                                 theta=traj.theta if traj.kinematics == "unicycle" else None)

    def missing(self) -> list[tuple[int, int]]:
        """Ranges [a, b] of ticks not held, below the last one held."""
        held = sorted(self._rows)
        gaps, expect = [], 0
        for k in held:
            if k > expect:
                gaps.append((expect, k - 1))
            expect = k + 1
        return gaps

    def _ask_history(self, *, force: bool = False) -> None:
        """Ask the world for the ticks missing (at most every ``HISTORY_RETRY_S``): gaps, and
        while the live stream is quiet before the final tick, every tick after the last held
        (the world may be done with ticks this observer never got: it was down)."""
        now = time.monotonic()
        quiet = self._final is None and now - self._live_at >= HISTORY_RETRY_S
        if (len(self._rows) == self._top + 1 and not quiet) or (
                not force and now - self._asked_at < HISTORY_RETRY_S):
            return                                 # nothing missing, or asked just now
        self._asked_at = now
        gaps = self.missing() + ([(self._top + 1, -1)] if quiet else [])
        before = self.recovered
        for a, b in gaps:
            selector = zenoh.Selector(keys.history(self._ns),
                                      f"from={a};to={b}" if b >= 0 else f"from={a}")
            # every reply is on the same key: no consolidation, or only the last one is kept
            for reply in self._session.get(selector, timeout=2.0,
                                           consolidation=zenoh.ConsolidationMode.NONE):
                if reply.ok is not None:
                    self._handle("history", str(reply.ok.key_expr),
                                 reply.ok.payload.to_bytes())
        got = self.recovered - before
        if got or gaps[0][1] >= 0:                 # (a quiet world that has nothing: debug)
            log.warning("observer: asked the world for ticks %s; recovered %d", ", ".join(
                f"{a}-{b}" if b >= 0 else f"{a}-" for a, b in gaps), got)
        else:
            log.debug("observer: nothing new in the world's history after tick %d", self._top)

    def trajectory(self) -> Trajectory:
        """Everything received so far, in tick order."""
        return self._trajectory_of([self._rows[k] for k in sorted(self._rows)])

    def _trajectory_of(self, rows: list[msgs.Truth]) -> Trajectory:
        """Truth rows as a Trajectory (in the order given)."""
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
            kinematics=self.scenario.kinematics,
            stale=np.array([r.stale or [False] * n for r in rows], dtype=bool),
            held=np.array([r.held or [False] * n for r in rows], dtype=bool),
            late=np.array([r.late for r in rows], dtype=np.float64))

    def run(self, *, timeout_s: float = 600.0, parent: ParentWatch | None = None) -> int:
        """Collect until the final tick (or stop, or ``timeout_s``), then write the files.

        Returns:
            0 if every applicable check passed, 1 otherwise.
        """
        start = time.monotonic()
        start_wall = time.time()
        while self._final is None and not self.stop_event.is_set():
            if time.monotonic() - start > timeout_s:
                log.error("observer: no final tick within %.0f s", timeout_s)
                break
            if parent is not None and parent.orphaned():
                log.warning("observer: launcher gone, writing what it has")
                break
            self._record_drops()
            self._journal.sync()
            self._ask_history()
            event = self._events.get(LOG_BATCH_S)
            if event is None:
                self._log_unlogged()               # a quiet world: show what is held
                continue
            self._handle(*event)
        while (event := self._events.get_nowait()) is not None:    # what is already queued
            self._handle(*event)
        if self._final is not None:
            self._ask_history(force=True)          # the last chance for ticks still missing
        wall = time.time() - (self._first_wall if self._first_wall is not None else start_wall)
        return self.finish(wall)

    def finish(self, wall_s: float) -> int:
        self._log_unlogged()
        self._record_drops()
        self._journal.sync(force=True)
        traj = self.trajectory()
        with self._lock:
            dropped = {**self._remote, "observer/0": dict(self.drops.counts)}
        dropped = {who: c for who, c in dropped.items() if c}
        expected = self.scenario.run.ticks + 1
        complete = self._final is not None and traj.ticks == expected
        if self._final is not None and traj.ticks != expected:
            log.error("observer: %d of %d ticks received; missing %s", traj.ticks, expected,
                      self.missing())
        series = Series.of(self.scenario, traj) if traj.ticks else None
        write_trajectory(self.out / "trajectory.npz", traj, series)
        if traj.ticks:
            self.report = build_report(self.scenario, traj, self.mode, wall_s=wall_s,
                                       dropped=dropped, complete=complete, goals=self.goals,
                                       series=series)
        else:
            self.report = {"scenario": self.scenario.name, "mode": self.mode, "passed": False,
                           "complete": False, "checks": {}, "ticks": 0, "wall_s": wall_s,
                           "dropped": dropped}
        self.report["recovery"] = {
            "observer_resumes": self.resumes,
            "ticks_recovered_from_history": self.recovered,
            "ticks_superseded": self.superseded,
            "ticks_missing": [list(g) for g in self.missing()],
        }
        write_report(self.out / "report.json", self.report)
        verdict = "PASSED" if self.report["passed"] else "FAILED"
        self._recorder.event(f"verdict: {verdict}", "INFO" if self.report["passed"] else "WARN")
        self._recorder.close()
        log.info("observer: %s (%d ticks, %d dropped)", verdict, traj.ticks,
                 sum(sum(c.values()) for c in dropped.values()))
        return 0 if self.report["passed"] else 1

    def close(self) -> None:
        undeclare_all(self._token, *self._subs)
        self._journal.close()
