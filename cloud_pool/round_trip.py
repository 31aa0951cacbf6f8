"""What delay-aware DDPC takes from a node's measured round trips: committed count and horizon.

Every SAMPLE carries ``delay_us``, the edge's measured total delay (send of a sample to
receipt of its CONTROL, on the edge's clock). In ticks of ``Ts`` it decides two things of the
delay-aware law (``docs/ddpc.md``, "Time alignment"):

* **Committed count** ``d``. The answer to sample ``k`` lands during tick ``k + d + 1`` when its
  round trip lasts ``d`` to ``d + 1`` periods: the inputs of ticks ``k+1 .. k+d`` are the ones
  the edge already holds, and are pinned. Counting too few is the harmful error (the edge then
  applies old inputs where the law planned new ones); counting too many only delays the law's
  first free input. So ``d`` is a high quantile (:data:`COMMITTED_QUANTILE`) of the recent round
  trips in whole periods, not the last one (:class:`TickQuantile`, in the worker).
* **Horizon** ``N_eff = N_design + ceil(p99 round trip / Ts)``. With ``d`` rows pinned, only
  ``N - d`` rows are free; the extra rows give the law back its design horizon
  (:class:`HorizonSizer`, in the front, which rebuilds the node when it changes: rarely).

Pure: ticks, nanoseconds and ``now_ns`` in, numbers out; no clock, no I/O.
"""

from __future__ import annotations

import math
from collections import deque

#: Quantile of the recent round trips (whole periods) taken as the committed count.
COMMITTED_QUANTILE = 0.95
#: Round trips (samples) the committed count is taken over: about 1 s at 50 Hz.
COMMITTED_WINDOW = 64
#: Quantile of the round trips (whole periods, rounded up) that sizes the horizon.
HORIZON_QUANTILE = 0.99
#: How long delays are measured before the horizon is sized the first time.
HORIZON_SETTLE_S = 1.0
#: The sliding window the horizon's quantile is taken over.
HORIZON_WINDOW_S = 10.0
#: How long the quantile must stay above the allowance before the horizon grows.
HORIZON_GROW_AFTER_S = 2.0
#: How long the quantile must stay below the allowance before the horizon shrinks.
HORIZON_SHRINK_AFTER_S = 60.0


class TickQuantile:
    """Quantiles of the last ``window`` round trips counted in whole periods.

    A histogram over ``0 .. max_ticks`` beside the ring of values, so adding costs O(1) and a
    quantile O(``max_ticks``), whatever the window.

    Parameters
    ----------
    window
        Values kept (the oldest leaves when a new one comes).
    max_ticks
        Values above are counted as ``max_ticks`` (the caller's bound on what it can use).
    """

    __slots__ = ("_counts", "_max", "_ring")

    def __init__(self, window: int, max_ticks: int) -> None:
        if window < 1 or max_ticks < 0:
            raise ValueError(f"need window >= 1 and max_ticks >= 0, got {window}, {max_ticks}")
        self._ring: deque[int] = deque(maxlen=window)
        self._counts = [0] * (max_ticks + 1)
        self._max = max_ticks

    def __len__(self) -> int:
        return len(self._ring)

    def add(self, ticks: int) -> None:
        """One round trip of ``ticks`` periods (negative counts as 0)."""
        value = min(max(ticks, 0), self._max)
        ring = self._ring
        if len(ring) == ring.maxlen:
            self._counts[ring[0]] -= 1
        ring.append(value)
        self._counts[value] += 1

    def quantile(self, q: float) -> int:
        """The smallest value that at least a fraction ``q`` of those kept do not exceed.

        Raises
        ------
        ValueError
            If nothing was added yet.
        """
        n = len(self._ring)
        if n == 0:
            raise ValueError("no round trip measured yet")
        need = max(1, math.ceil(q * n - 1e-9))
        seen = 0
        for value, count in enumerate(self._counts):
            seen += count
            if seen >= need:
                return value
        return self._max


def ticks_up(delay_ns: int, period_ns: int) -> int:
    """Whole periods a round trip of ``delay_ns`` spans, rounded up: ``ceil(delay / Ts)``."""
    return -(-delay_ns // period_ns)


class HorizonSizer:
    """One delay-aware node's horizon, from the round trips it measured, with hysteresis.

    The horizon is sized once, :data:`HORIZON_SETTLE_S` after the first measured delay (early
    in the bootstrap, before the window is full, when rebuilding the node costs nothing but
    the collected samples' reload). Afterwards it grows when the quantile over the last
    :data:`HORIZON_WINDOW_S` has stayed above the allowance for :data:`HORIZON_GROW_AFTER_S`,
    and shrinks to the quantile only after it has stayed below for
    :data:`HORIZON_SHRINK_AFTER_S`: a brief burst of delay does not rebuild the node twice.

    Parameters
    ----------
    design
        ``N_design``, the configured horizon.
    period_ns
        ``Ts``.
    max_extra
        Most rows added (the caller bounds it by what the node's window allows too).
    """

    __slots__ = (
        "_above_since",
        "_below_since",
        "_first_ns",
        "_period_ns",
        "_ticks",
        "design",
        "extra",
        "max_extra",
        "reason",
        "sized",
    )  # fmt: skip

    def __init__(self, design: int, period_ns: int, max_extra: int) -> None:
        if design < 1 or period_ns < 1 or max_extra < 0:
            raise ValueError(
                f"need design >= 1, period_ns >= 1, max_extra >= 0; got "
                f"{design}, {period_ns}, {max_extra}"
            )
        self.design = design
        self.max_extra = max_extra
        self._period_ns = period_ns
        window = max(1, round(HORIZON_WINDOW_S * 1e9 / period_ns))
        self._ticks = TickQuantile(window, max_extra)
        self._first_ns: int | None = None
        self._above_since: int | None = None
        self._below_since: int | None = None
        #: Rows added to the design horizon now.
        self.extra = 0
        #: Whether the first sizing happened.
        self.sized = False
        #: Why the horizon is what it is (``dpccs-ctl status``).
        self.reason = "design horizon: no round trip measured yet"

    @property
    def horizon(self) -> int:
        """``N_eff = N_design + extra``."""
        return self.design + self.extra

    @property
    def allowance_ticks(self) -> int | None:
        """The quantile of the round trips now, in periods rounded up (None: none yet)."""
        return self._ticks.quantile(HORIZON_QUANTILE) if len(self._ticks) else None

    def observe(self, delay_ns: int, now_ns: int) -> int | None:
        """One measured round trip at ``now_ns``; the new horizon if it changes now, else None."""
        if delay_ns < 0:
            return None
        self._ticks.add(ticks_up(delay_ns, self._period_ns))
        if self._first_ns is None:
            self._first_ns = now_ns
        p = self._ticks.quantile(HORIZON_QUANTILE)
        if not self.sized:
            if now_ns - self._first_ns < HORIZON_SETTLE_S * 1e9:
                return None
            self.sized = True
            return self._set(p, "sized after the first second of round trips")
        if p > self.extra:
            self._below_since = None
            if self._above_since is None:
                self._above_since = now_ns
            elif now_ns - self._above_since >= HORIZON_GROW_AFTER_S * 1e9:
                return self._set(p, f"grew: above the allowance for {HORIZON_GROW_AFTER_S:g} s")
        elif p < self.extra:
            self._above_since = None
            if self._below_since is None:
                self._below_since = now_ns
            elif now_ns - self._below_since >= HORIZON_SHRINK_AFTER_S * 1e9:
                return self._set(p, f"shrank: below the allowance for {HORIZON_SHRINK_AFTER_S:g} s")
        else:
            self._above_since = self._below_since = None
        return None

    def _set(self, p: int, why: str) -> int | None:
        self._above_since = self._below_since = None
        capped = " (capped)" if p >= self.max_extra else ""
        ms = p * self._period_ns / 1e6
        self.reason = (
            f"N = {self.design} + {p}: p99 round trip <= {p} periods ({ms:g} ms){capped}; {why}"
        )
        if p == self.extra:
            return None
        self.extra = p
        return self.horizon
