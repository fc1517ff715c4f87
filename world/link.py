"""What the link to real robots adds to the loop delay, as a bridge measures it per robot:
the pose period (between arrivals), the pose age (arrival against the header stamp, where
the two clocks agree) and the command-to-motion latency. Pure: the bridge feeds it times,
poses and the commands it sent, and logs :meth:`LinkStats.line` when every robot has
reported, then once a minute and at the end; the report has :meth:`LinkStats.wire`
(README "Robots, not points": the model's latency must cover the age, the bridge's hold and
the base's own).

Command to motion: the lag L that best aligns the velocity the bridge commanded (world
frame, as sent, held until the next) with the velocity the poses show (their differences,
at the pose's own time: its stamp where the clocks agree, else its arrival, age included),
over the last :data:`MOTION_WINDOW_S`: the L in [0, :data:`MAX_MOTION_LAG_S`] maximising the
correlation (Pearson's) of the two. It is what a base's controller step, latency and
acceleration ramp add together. A robot whose commands barely changed (a steady command
says nothing of a lag), or whose motion does not follow them (correlation under
:data:`MIN_CORRELATION`), has no estimate.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

import numpy as np

WINDOW = 600  # arrivals kept per robot (20 s at 30 Hz)
# [s] a stamp this far from the bridge's clock (ahead, or behind by more than a second) means
# the robot's clock is not the bridge's: its age is not measured, its period still is
CLOCK_AHEAD_S, CLOCK_BEHIND_S = 0.05, 1.0
MOTION_WINDOW_S = 10.0  # [s] of commands and poses the command-to-motion lag is fitted on
MAX_MOTION_LAG_S = 0.5  # [s] the longest lag looked for
MOTION_STEP_S = 0.002  # [s] the lag's resolution (and the resampling grid's)
# [m/s] spread of the commands (rms about their mean) below which there is nothing to fit
MIN_MOTION_SPEED = 0.01
MIN_CORRELATION = 0.5


class LinkStats:
    """Per robot: the last :data:`WINDOW` pose periods and ages [s]. ``ids``: the scenario's
    id of each robot, as the log names them (default 0..n-1)."""

    def __init__(self, n: int, ids: Sequence[int] | None = None) -> None:
        self.ids = list(range(n)) if ids is None else list(ids)
        self._last = [-math.inf] * n
        self.periods: list[deque[float]] = [deque(maxlen=WINDOW) for _ in range(n)]
        self.ages: list[deque[float]] = [deque(maxlen=WINDOW) for _ in range(n)]
        self.unsynced = [0] * n  # stamps too far from the bridge's clock
        # (time [s, monotonic], x, y): commands sent (world-frame velocity), poses seen
        self.commands: list[deque[tuple[float, float, float]]] = [
            deque(maxlen=4 * WINDOW) for _ in range(n)
        ]
        self.positions: list[deque[tuple[float, float, float]]] = [
            deque(maxlen=WINDOW) for _ in range(n)
        ]

    def frozen(self) -> LinkStats:
        """A copy to compute on away from the lock (the rows are copied, not their
        immutable entries)."""
        out = LinkStats(0, self.ids)
        out._last = list(self._last)
        out.unsynced = list(self.unsynced)
        out.periods = [deque(r, maxlen=r.maxlen) for r in self.periods]
        out.ages = [deque(r, maxlen=r.maxlen) for r in self.ages]
        out.commands = [deque(r, maxlen=r.maxlen) for r in self.commands]
        out.positions = [deque(r, maxlen=r.maxlen) for r in self.positions]
        return out

    def command(self, i: int, sent: float, vx: float, vy: float) -> None:
        """Robot i was sent the world-frame velocity (vx, vy) [m/s] at monotonic ``sent``."""
        self.commands[i].append((sent, vx, vy))

    def pose(
        self,
        i: int,
        arrived: float,
        wall: float,
        stamp: float | None,
        xy: tuple[float, float] | None = None,
    ) -> None:
        """Robot i's pose ``xy`` [m, world] arrived at monotonic ``arrived`` [s], wall clock
        ``wall`` [s], stamped ``stamp`` [s, wall] (None: no stamp)."""
        if self._last[i] > -math.inf:
            self.periods[i].append(arrived - self._last[i])
        self._last[i] = arrived
        seen = arrived
        if stamp is not None:
            age = wall - stamp
            if -CLOCK_AHEAD_S <= age <= CLOCK_BEHIND_S:
                self.ages[i].append(max(age, 0.0))
                seen = arrived - max(age, 0.0)
            else:
                self.unsynced[i] += 1
        if xy is not None:
            self.positions[i].append((seen, xy[0], xy[1]))

    def motion_lag(self, i: int) -> float:
        """Robot i's command-to-motion lag [s] (see the module docstring); NaN: none."""
        if len(self.positions[i]) < 10 or len(self.commands[i]) < 2:
            return math.nan
        p = np.array(self.positions[i])
        c = np.array(self.commands[i])
        dt = np.diff(p[:, 0])
        keep = np.flatnonzero(dt > 0.0)  # (a stamp repeated: no motion)
        if keep.size < 2:
            return math.nan
        t_mid = 0.5 * (p[keep, 0] + p[keep + 1, 0])
        vel = (p[keep + 1, 1:] - p[keep, 1:]) / dt[keep, None]
        shifts = round(MAX_MOTION_LAG_S / MOTION_STEP_S)
        lo = max(t_mid[0], c[0, 0] + MAX_MOTION_LAG_S, t_mid[-1] - MOTION_WINDOW_S)
        grid = np.arange(lo, t_mid[-1], MOTION_STEP_S)
        if grid.size < 10:
            return math.nan
        v = np.stack([np.interp(grid, t_mid, vel[:, k]) for k in (0, 1)], axis=-1)
        # the commands held at grid times from lo - MAX_MOTION_LAG_S on (the last one sent)
        ext = np.concatenate([grid[0] - MOTION_STEP_S * np.arange(shifts, 0, -1), grid])
        cmd = c[np.maximum(np.searchsorted(c[:, 0], ext, side="right") - 1, 0), 1:]
        m = grid.size
        if float(np.sqrt(np.sum(np.var(cmd[shifts:], axis=0)))) < MIN_MOTION_SPEED:
            return math.nan  # (a steady command says nothing of a lag)
        # Pearson's r of cmd shifted by L against v: r[k] = sum_g cmd[k + g] . (v[g] - mean v)
        # over the centred norms (cumulative sums); the lag L = (shifts - k) steps
        v = v - v.mean(axis=0)
        r = sum(np.correlate(cmd[:, k], v[:, k], mode="valid") for k in (0, 1))
        total = np.concatenate([[[0.0, 0.0]], np.cumsum(cmd, axis=0)])
        energy = np.concatenate([[0.0], np.cumsum(np.sum(cmd**2, axis=-1))])
        mean = (total[m:] - total[:-m]) / m
        spread = energy[m:] - energy[:-m] - m * np.sum(mean**2, axis=-1)
        norm = np.sqrt(np.maximum(spread, 0.0) * float(np.sum(v**2)))
        corr = np.divide(r, norm, out=np.zeros_like(r), where=norm > 0.0)[::-1]
        best = int(np.argmax(corr))
        return best * MOTION_STEP_S if corr[best] >= MIN_CORRELATION else math.nan

    def ready(self, least: int = 20) -> bool:
        """Every robot has reported at least ``least`` periods."""
        return all(len(p) >= least for p in self.periods)

    def summary(self) -> dict[str, float]:
        """p50 and p99 of every robot's periods and ages pooled, and the worst robot's p99
        [s]; of the robots' command-to-motion lags, p50, p99 and the worst; NaN where
        nothing was measured."""
        out: dict[str, float] = {}
        for name, rows in (("pose_period", self.periods), ("pose_age", self.ages)):
            pooled = [x for r in rows for x in r]
            p50, p99 = np.percentile(pooled, [50, 99]) if pooled else (math.nan, math.nan)
            worst = max((float(np.percentile(r, 99)) for r in rows if r), default=math.nan)
            out |= {
                f"{name}_p50": float(p50),
                f"{name}_p99": float(p99),
                f"{name}_p99_worst": worst,
            }
        lags = [x for x in map(self.motion_lag, range(len(self.periods))) if not math.isnan(x)]
        p50, p99 = np.percentile(lags, [50, 99]) if lags else (math.nan, math.nan)
        out |= {
            "cmd_to_motion_p50": float(p50),
            "cmd_to_motion_p99": float(p99),
            "cmd_to_motion_worst": max(lags, default=math.nan),
            "cmd_to_motion_robots": float(len(lags)),
        }
        return out

    def wire(self) -> dict[str, float]:
        """What goes to the observer (``msgs.Stats.link``): :meth:`summary` without the
        measures not taken, and the robots' count (``robots``)."""
        return {
            "robots": float(len(self.periods)),
            **{k: v for k, v in self.summary().items() if not math.isnan(v)},
        }

    def line(self, s: dict[str, float] | None = None) -> str:
        """One log line of :meth:`summary` (or the one given), in ms."""
        s = self.summary() if s is None else s

        def ms(key: str) -> str:
            return "?" if math.isnan(s[key]) else f"{1e3 * s[key]:.1f}"

        other = [self.ids[i] for i, k in enumerate(self.unsynced) if k]
        clocks = (
            f"; robots {other} stamp on another clock (their age is not measured)" if other else ""
        )
        return (
            f"link: pose period p50 {ms('pose_period_p50')} ms, p99 "
            f"{ms('pose_period_p99')} ms (worst robot {ms('pose_period_p99_worst')}); "
            f"pose age p50 {ms('pose_age_p50')} ms, p99 {ms('pose_age_p99')} ms (worst "
            f"robot {ms('pose_age_p99_worst')}); command to motion p50 "
            f"{ms('cmd_to_motion_p50')} ms, p99 {ms('cmd_to_motion_p99')} ms "
            f"({int(s['cmd_to_motion_robots'])} robots measured){clocks}"
        )
