"""The world's persisted state, so that a restarted world (``zswarm world --resume``) goes on
from where the last one was instead of from the scenario's initial positions.

The file is JSON (an operator can read it), written atomically: a temporary file in the same
folder, fsync, ``os.replace``, fsync of the folder. A reader never sees a half-written file,
also after a power cut. :class:`StateWriter` writes on a thread of its own (an fsync can
take a good share of a tick: FAULTS.md, "Choices"), every ``period_s`` and at
:meth:`StateWriter.close`, so the loop never waits for the disk.

The state of tick k is what the world held when it published truth_k: q_k, theta_k; a world
resumed from it publishes truth_k again (the dead world's truth_k may never have left its send
queue; an observer that has it takes the new one: its command is the one applied). Commands
are not kept: a resumed world holds every robot until its next fresh command (the
watchdog's rule), so a command from before the crash is never replayed.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
import numpy as np
import numpy.typing as npt

from swarm.scenario import Scenario

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

STATE_SCHEMA = 1
STATE_PERIOD_S = 0.1  # [s] between two writes at most: what a restarted world can lose


class StateError(ValueError):
    """A state file that cannot be resumed from; the message is one line naming the file."""


class WorldState(msgspec.Struct, frozen=True, kw_only=True):
    """The world at the start of tick ``tick`` (simulated time ``time`` [s]): positions ``q``
    (N rows of [x, y], m) and headings ``theta`` (N, rad). ``alive`` is the liveliness of
    each robot then (for the operator; a resumed world asks the bus again), ``written_at`` the
    wall-clock time of the write [s since the epoch]."""

    schema: int
    scenario: str
    namespace: str
    n: int
    dt: float
    tick: int
    time: float
    q: list[list[float]]
    theta: list[float]
    alive: list[bool]
    written_at: float

    def arrays(self) -> tuple[FloatArray, FloatArray]:
        """q (N, 2) and theta (N,) as float arrays."""
        return (
            np.array(self.q, dtype=np.float64).reshape(self.n, 2),
            np.array(self.theta, dtype=np.float64),
        )


def snapshot(
    scenario: Scenario, tick: int, q: FloatArray, theta: FloatArray, alive: npt.NDArray[np.bool_]
) -> WorldState:
    """The state to persist (copies the arrays)."""
    return WorldState(
        schema=STATE_SCHEMA,
        scenario=scenario.name,
        namespace=scenario.namespace,
        n=scenario.n,
        dt=scenario.run.dt,
        tick=int(tick),
        time=tick * scenario.run.dt,
        q=q.tolist(),
        theta=[float(v) for v in theta],
        alive=[bool(v) for v in alive],
        written_at=time.time(),
    )


_ENCODER = msgspec.json.Encoder()
_DECODER = msgspec.json.Decoder(WorldState)


def save(path: Path, state: WorldState) -> None:
    """Write ``state`` to ``path`` atomically and durably (tmp, fsync, replace, fsync dir)."""
    data = _ENCODER.encode(state) + b"\n"
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def load(path: Path, scenario: Scenario) -> WorldState:
    """The state in ``path``, checked against ``scenario``.

    Raises:
        StateError: unreadable, undecodable, of another scenario, namespace, size or dt, or
            with a non-finite or out-of-range value.
    """
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise StateError(f"{path}: cannot read the world state: {exc.strerror}") from None
    try:
        st = _DECODER.decode(raw)
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise StateError(f"{path}: not a world state: {exc}") from None
    if st.schema != STATE_SCHEMA:
        raise StateError(f"{path}: schema: is {st.schema}, this build reads {STATE_SCHEMA}")
    for field, have, want in (
        ("scenario", st.scenario, scenario.name),
        ("namespace", st.namespace, scenario.namespace),
        ("n", st.n, scenario.n),
        ("dt", st.dt, scenario.run.dt),
    ):
        if have != want:
            raise StateError(f"{path}: {field}: is {have!r}, the scenario has {want!r}")
    if (
        len(st.q) != st.n
        or any(len(row) != 2 for row in st.q)
        or len(st.theta) != st.n
        or len(st.alive) != st.n
    ):
        raise StateError(f"{path}: q, theta, alive: expected {st.n} robots")
    q, theta = st.arrays()
    if not (np.isfinite(q).all() and np.isfinite(theta).all()):
        raise StateError(f"{path}: q, theta: a value is not finite")
    if st.tick < 0:
        raise StateError(f"{path}: tick: is {st.tick}, must be >= 0")
    return st


class StateWriter:
    """Persists the state ``source()`` gives, on a thread of its own: every ``period_s`` (if
    the tick moved on since the last write), and once more at :meth:`close`. The world's loop
    pays nothing for it: the thread takes the state when it is ready to write.
    """

    def __init__(
        self, path: Path, source: Callable[[], WorldState], period_s: float = STATE_PERIOD_S
    ) -> None:
        self.path, self._source, self._period = path, source, period_s
        path.parent.mkdir(parents=True, exist_ok=True)
        self._closing = threading.Event()
        self.writes = 0
        self.written: WorldState | None = None
        self._thread = threading.Thread(target=self._run, name="state", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._closing.is_set():
            self._write(self._source())
            self._closing.wait(self._period)

    def _write(self, state: WorldState) -> None:
        if self.written is not None and self.written.tick == state.tick:
            return
        try:
            save(self.path, state)
        except OSError as exc:  # a full disk must not stop the world
            log.error("world: cannot persist the state to %s: %s", self.path, exc)
            return
        self.writes += 1
        self.written = state

    def close(self) -> None:
        """Stop the thread and write the state as it is now (if started)."""
        if not self._thread.is_alive():
            return
        self._closing.set()
        self._thread.join(timeout=10.0)
        self._write(self._source())
