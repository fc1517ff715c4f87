"""The observer's journal: every message it keeps (truth, goals, stats, its own drop counts),
appended to ``OUT/observer.journal`` the moment it is accepted, so that a killed observer
loses nothing it had received, and a restarted one (``--resume``) reads it back and goes on.

Format: frames of ``kind`` (u8), the wall-clock time of arrival (f64, s since the epoch), the
payload length (u32), all little endian, then the payload: the message's own msgpack bytes
as it came off the wire (a truth, goal or stats), or JSON for the header and resume marks.
Each frame is one ``write(2)`` on an unbuffered descriptor (in the kernel's page cache at once:
it survives SIGKILL); the file is fsync'd every ``SYNC_S`` and at close (a power cut loses at
most that). A frame cut short by a crash mid-write is ignored and cut off before appending.
"""

from __future__ import annotations

import json
import logging
import os
import struct
import time
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any

from swarm.scenario import Scenario

log = logging.getLogger(__name__)

SYNC_S = 1.0  # [s] between two fsyncs at most
_FRAME = struct.Struct("<BdI")


class Kind(IntEnum):
    HEADER = 0  # JSON: scenario, namespace, n, dt, ticks
    TRUTH = 1  # a truth from the live stream
    TRUTH_HISTORY = 2  # a truth recovered from the world's history
    GOAL = 3  # a run-time goal
    STATS = 4  # another process's drop counters
    OWN_DROPS = 5  # the observer's own drop counters (a Stats message)
    RESUMED = 6  # JSON: a restarted observer took over here


class JournalError(ValueError):
    """A journal that cannot be resumed; one line naming the file and what is wrong."""


@dataclass(frozen=True)
class Frame:
    kind: Kind
    wall: float
    payload: bytes


def read_journal(path: Path) -> tuple[list[Frame], int]:
    """Every complete frame of ``path`` and the length in bytes they span (a torn last frame
    is left out).

    Raises:
        JournalError: an unknown frame kind (not a journal, or corrupt).
    """
    data = path.read_bytes()
    frames, pos = [], 0
    while pos + _FRAME.size <= len(data):
        kind, wall, size = _FRAME.unpack_from(data, pos)
        end = pos + _FRAME.size + size
        if end > len(data):
            break
        try:
            k = Kind(kind)
        except ValueError:
            raise JournalError(f"{path}: byte {pos}: not a journal frame (kind {kind})") from None
        frames.append(Frame(k, wall, data[pos + _FRAME.size : end]))
        pos = end
    return frames, pos


def header_of(scenario: Scenario) -> dict[str, Any]:
    """What identifies a run's journal: a resumed observer must be of the same run."""
    return {
        "scenario": scenario.name,
        "namespace": scenario.namespace,
        "n": scenario.n,
        "dt": scenario.run.dt,
        "ticks": scenario.run.ticks,
    }


def check_journal(path: Path, header: dict[str, Any]) -> list[Frame]:
    """The frames of ``path`` after its header, which must equal ``header``.

    Raises:
        JournalError: no header, another run's header, or not a journal.
    """
    try:
        frames, _ = read_journal(path)
    except OSError as exc:
        raise JournalError(f"{path}: cannot read the journal: {exc.strerror}") from None
    if not frames or frames[0].kind != Kind.HEADER:
        raise JournalError(f"{path}: no header frame: not a journal")
    try:
        theirs = json.loads(frames[0].payload)
    except ValueError:
        raise JournalError(f"{path}: the header frame is not JSON") from None
    for field, want in header.items():
        if theirs.get(field) != want:
            raise JournalError(f"{path}: {field}: is {theirs.get(field)!r}, this run has {want!r}")
    return frames[1:]


class Journal:
    """The journal at ``path``: fresh (truncated) unless ``resume``.

    Args:
        path: the file.
        header: what run this is (scenario, namespace, n, dt, ticks); a resumed journal must
            have the same.
        resume: read the frames already there (:attr:`replayed`) and append after them.

    Raises:
        JournalError: resuming a journal of another run, or one that is not a journal.
    """

    def __init__(self, path: Path, header: dict[str, Any], *, resume: bool) -> None:
        self.path = path
        self.replayed: list[Frame] = []
        mine = json.dumps(header, sort_keys=True).encode()
        if resume and path.exists():
            self.replayed = check_journal(path, header)
            _, good = read_journal(path)
            self._fd = os.open(path, os.O_WRONLY | os.O_APPEND)
            if good != path.stat().st_size:
                log.warning(
                    "observer: %s: a torn last frame (%d bytes) cut off",
                    path,
                    path.stat().st_size - good,
                )
                os.ftruncate(self._fd, good)
            self.append(Kind.RESUMED, json.dumps({"frames": len(self.replayed)}).encode())
        else:
            self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
            self.append(Kind.HEADER, mine)
        self._synced_at = time.monotonic()
        self.sync(force=True)

    def append(self, kind: Kind, payload: bytes, wall: float | None = None) -> None:
        """One frame, in one write(2)."""
        os.write(
            self._fd,
            _FRAME.pack(kind, time.time() if wall is None else wall, len(payload)) + payload,
        )

    def sync(self, *, force: bool = False) -> None:
        """fsync if ``SYNC_S`` passed since the last one (or ``force``)."""
        now = time.monotonic()
        if force or now - self._synced_at >= SYNC_S:
            os.fsync(self._fd)
            self._synced_at = now

    def close(self) -> None:
        if self._fd >= 0:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = -1
