"""Fixed-rate tick on absolute deadlines (pure; the caller passes ``now``).

Deadline n is ``start + n * period``, computed from the start time and never
accumulated, so the loop does not drift over hours. A wake-up later than a
whole period skips the missed ticks instead of bunching them: the sample index
stays tied to time, which the compensator's alignment relies on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Tick:
    """One tick as it was served."""

    k: int  # sample index
    deadline: float  # when it was due (s, monotonic)
    lateness: float  # now - deadline at wake-up (s), the tick jitter
    skipped: int  # ticks missed since the previous one


class TickSchedule:
    """Absolute-deadline schedule of period ``period`` starting at ``start``.

    Parameters
    ----------
    period
        Sample period Ts in seconds, > 0.
    start
        Monotonic time of tick 0.
    """

    def __init__(self, period: float, start: float) -> None:
        if not (period > 0 and math.isfinite(period)):
            raise ValueError(f"period must be a positive number of seconds, got {period!r}")
        self.period = period
        self.start = start
        self._next_k = 0
        #: Total ticks skipped because the loop woke too late.
        self.skipped = 0

    @property
    def next_deadline(self) -> float:
        """Monotonic time at which the next tick is due."""
        return self.start + self._next_k * self.period

    def wake(self, now: float) -> Tick | None:
        """Serve the tick due at or before ``now``, or return None if none is due.

        When ``now`` is past several deadlines, only the newest one is served
        and the others are counted as skipped.
        """
        k = due_k = self._next_k
        start, period = self.start, self.period
        if now < start + due_k * period:
            return None
        newest = math.floor((now - start) / period)
        if newest > k:
            k = newest
            self.skipped += k - due_k
        self._next_k = k + 1
        deadline = start + k * period
        return Tick(k, deadline, now - deadline, k - due_k)
