"""What the link to real robots adds to the loop delay, as a bridge measures it per robot:
the pose period (between arrivals) and the pose age (arrival against the header stamp, where
the two clocks agree). Pure: the bridge feeds it times, and logs :meth:`LinkStats.line`
when every robot has reported, then once a minute and at the end (README "Robots, not
points": the model's latency must cover the age, the bridge's hold and the base's own).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

WINDOW = 600               # arrivals kept per robot (20 s at 30 Hz)
# [s] a stamp this far from the bridge's clock (ahead, or behind by more than a second) means
# the robot's clock is not the bridge's: its age is not measured, its period still is
CLOCK_AHEAD_S, CLOCK_BEHIND_S = 0.05, 1.0


class LinkStats:
    """Per robot: the last :data:`WINDOW` pose periods and ages [s]."""

    def __init__(self, n: int) -> None:
        self._last = [-math.inf] * n
        self.periods: list[deque[float]] = [deque(maxlen=WINDOW) for _ in range(n)]
        self.ages: list[deque[float]] = [deque(maxlen=WINDOW) for _ in range(n)]
        self.unsynced = [0] * n            # stamps too far from the bridge's clock

    def pose(self, i: int, arrived: float, wall: float, stamp: float | None) -> None:
        """Robot i's pose arrived at monotonic ``arrived`` [s], wall clock ``wall`` [s],
        stamped ``stamp`` [s, wall] (None: no stamp)."""
        if self._last[i] > -math.inf:
            self.periods[i].append(arrived - self._last[i])
        self._last[i] = arrived
        if stamp is None:
            return
        age = wall - stamp
        if -CLOCK_AHEAD_S <= age <= CLOCK_BEHIND_S:
            self.ages[i].append(max(age, 0.0))
        else:
            self.unsynced[i] += 1

    def ready(self, least: int = 20) -> bool:
        """Every robot has reported at least ``least`` periods."""
        return all(len(p) >= least for p in self.periods)

    def summary(self) -> dict[str, float]:
        """p50 and p99 of every robot's periods and ages pooled, and the worst robot's p99
        [s]; NaN where nothing was measured."""
        out: dict[str, float] = {}
        for name, rows in (("pose_period", self.periods), ("pose_age", self.ages)):
            pooled = [x for r in rows for x in r]
            p50, p99 = (np.percentile(pooled, [50, 99]) if pooled else (math.nan, math.nan))
            worst = max((float(np.percentile(r, 99)) for r in rows if r), default=math.nan)
            out |= {f"{name}_p50": float(p50), f"{name}_p99": float(p99),
                    f"{name}_p99_worst": worst}
        return out

    def line(self) -> str:
        """One log line of :meth:`summary`, in ms."""
        s = self.summary()

        def ms(key: str) -> str:
            return "?" if math.isnan(s[key]) else f"{1e3 * s[key]:.1f}"

        clocks = ("" if not any(self.unsynced) else
                  f"; robots {[i for i, k in enumerate(self.unsynced) if k]} stamp on another "
                  f"clock (their age is not measured)")
        return (f"link: pose period p50 {ms('pose_period_p50')} ms, p99 "
                f"{ms('pose_period_p99')} ms (worst robot {ms('pose_period_p99_worst')}); "
                f"pose age p50 {ms('pose_age_p50')} ms, p99 {ms('pose_age_p99')} ms (worst "
                f"robot {ms('pose_age_p99_worst')}){clocks}")
