"""A fixed-rate control clock for the robot computer."""

from __future__ import annotations

import dataclasses
import time
from typing import Callable


@dataclasses.dataclass
class LoopStats:
    """What a :class:`RobotLoop` run did.

    Attributes:
        ticks: ticks whose callback ran.
        overruns: ticks whose callback ended after the next tick was due.
        skipped: ticks that were never run because an overrun had already passed their start time (the loop
            resumes on the clock's grid instead of bursting to catch up).
        max_lateness_s: the latest a callback started after its tick time.
        period_s: the tick period.
    """

    ticks: int = 0
    overruns: int = 0
    skipped: int = 0
    max_lateness_s: float = 0.0
    period_s: float = 0.0


class RobotLoop:
    """Runs ``tick(t)`` at ticks t = 0, 1, ... on the grid ``start + t / rate_hz`` of a monotonic clock.

    ``tick`` returns ``False`` to stop (anything else continues). A tick that runs past the next tick time is an
    overrun; the ticks whose start time already passed are skipped (counted), so the robot never receives a burst
    of stale commands. ``clock`` / ``sleep`` are injectable for tests.
    """

    def __init__(self, rate_hz: float, *, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        if not rate_hz > 0:
            raise ValueError(f"RobotLoop: rate_hz must be > 0, got {rate_hz!r}")
        self.period = 1.0 / float(rate_hz)
        self.clock, self.sleep = clock, sleep
        self.stats = LoopStats(period_s=self.period)

    def run(self, tick: Callable[[int], object], *, steps: int | None = None,
            duration_s: float | None = None) -> LoopStats:
        """Run until ``tick`` returns False, ``steps`` ticks were due, or ``duration_s`` passed."""
        stats = self.stats = LoopStats(period_s=self.period)
        start = self.clock()
        t = 0
        while (steps is None or t < steps) and (duration_s is None or t * self.period < duration_s):
            due = start + t * self.period
            wait = due - self.clock()
            if wait > 0:
                self.sleep(wait)
            stats.max_lateness_s = max(stats.max_lateness_s, self.clock() - due)
            keep = tick(t)
            stats.ticks += 1
            if keep is False:
                break
            now = self.clock()
            nxt = t + 1
            if now > start + nxt * self.period:
                stats.overruns += 1
                behind = int((now - start) / self.period)  # the tick whose slot we are in
                stats.skipped += max(0, behind - nxt)
                nxt = max(nxt, behind)
            t = nxt
        return stats
