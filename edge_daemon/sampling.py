"""What each tick measures and asks the drive: the serial side of the loop, sans-I/O.

Every tick ``k`` is one exchange with the drive (``docs/edge.md``, "The tick")::

    deadline ──▶ PING(2k)           (SAFE(2k) while holding, see below)
             ◀── REPORT(2k)         y(k), actual gear angle, status, sampled on arrival
    u(k) = EdgeCore.tick(k, y(k))
             ──▶ COMMAND(2k+1, u)   then the sample goes to the cloud
             ◀── REPORT(2k+1)       read at the next tick, kept as the newest measurement

Asking first and commanding on the answer keeps ``y(k)`` a fresh sample of
tick ``k`` (about 3 ms old at 115200 baud) rather than the answer to the
previous tick's COMMAND, 20 ms old. Sequence numbers ``2k`` and ``2k + 1``
(modulo 2**32) tie both frames to their tick, so :class:`RoundTrip` can match
the answers and the drive's log maps back to ticks (``k = seq // 2``).

The wait for REPORT(2k) is bounded by ``serial.timeout_s``. If it does not come
(a bad CRC, a torn frame, a stalled drive, a pulled cable) the tick reuses the
newest measurement, for at most :data:`STALE_LIMIT_TICKS` ticks in a row. After
that the daemon *holds*: it commands SAFE, asks with SAFE instead of PING, and
sends no samples built on a stale ``y`` to the cloud, until a REPORT answers a
tick's request again. The daemon starts out holding (no measurement yet).

Nothing here reads a clock or touches a descriptor: frames and ``now`` in,
frames and readings out.
"""

from __future__ import annotations

import enum
from array import array
from dataclasses import dataclass

from edge_daemon.drive_protocol import SEQ_MODULUS, Command, Ping, Report, RoundTrip, Safe

#: Consecutive ticks a measurement may be reused before the daemon holds (60 ms at 50 Hz).
STALE_LIMIT_TICKS = 3


class ReadingKind(enum.Enum):
    """Where a tick's ``y`` came from."""

    FRESH = "fresh"  # the answer to this tick's request
    REUSED = "reused"  # the newest earlier measurement, within the staleness limit
    HOLD = "hold"  # nothing usable: command SAFE, send no sample


@dataclass(frozen=True, slots=True)
class Reading:
    """The measurement a tick uses (``report`` is None when holding)."""

    kind: ReadingKind
    report: Report | None
    #: Consecutive ticks without a fresh answer, this one included (0 when FRESH).
    misses: int
    #: This tick began a hold (the previous one still had a usable ``y``).
    entered_hold: bool
    #: This tick ended a hold (or is the first measurement since start).
    left_hold: bool


class Histogram:
    """Durations in fixed-width bins: bounded memory, quantiles to one bin width.

    Parameters
    ----------
    bin_s
        Bin width (s).
    limit_s
        Upper edge of the last regular bin; longer durations share one overflow
        bin, whose quantile is the exact maximum.
    """

    def __init__(self, bin_s: float = 10e-6, limit_s: float = 0.05) -> None:
        if not 0 < bin_s < limit_s:
            raise ValueError("need 0 < bin_s < limit_s")
        self._bin = bin_s
        self._bins = array("Q", bytes(8 * (round(limit_s / bin_s) + 1)))
        self._overflow = len(self._bins) - 1
        self.count = 0
        self.max = 0.0

    def add(self, seconds: float) -> None:
        """Count one duration (negative ones count as 0)."""
        # Comparisons, not min/max calls: three durations a tick.
        if seconds < 0.0:
            seconds = 0.0
        index = int(seconds / self._bin)
        self._bins[index if index < self._overflow else self._overflow] += 1
        self.count += 1
        if seconds > self.max:
            self.max = seconds

    def quantile(self, q: float) -> float | None:
        """Upper edge of the bin holding the ``q``-quantile (at most the maximum); None if empty."""
        if not self.count:
            return None
        rank = max(1, round(q * self.count))
        seen = 0
        for index, n in enumerate(self._bins):
            seen += n
            if seen >= rank:
                if index == self._overflow:
                    return self.max
                return min((index + 1) * self._bin, self.max)
        return self.max  # not reached: the bins sum to count

    def summary_us(self) -> dict[str, int | None]:
        """``count``, ``p50_us``, ``p99_us`` and ``max_us`` (integers, None if empty)."""

        def us(x: float | None) -> int | None:
            return None if x is None else round(x * 1e6)

        return {
            "count": self.count,
            "p50_us": us(self.quantile(0.5)),
            "p99_us": us(self.quantile(0.99)),
            "max_us": us(self.max) if self.count else None,
        }


@dataclass(slots=True)
class SamplerCounters:
    """Ticks by the kind of measurement they used, and REPORTs by what they answered."""

    fresh: int = 0
    reused: int = 0
    held: int = 0
    holds: int = 0  # holds entered (start-up not counted)
    reports: int = 0
    late_reports: int = 0  # answered a request whose tick had already closed


class DriveSampler:
    """The drive side of each tick: which request to send, which ``y`` to use.

    Call :meth:`request` at the tick's deadline, :meth:`sent` for each frame
    that went to the port, :meth:`report` for each REPORT received, and
    :meth:`close` when the answer came or the wait timed out.

    Parameters
    ----------
    stale_limit
        Consecutive ticks a measurement may be reused before holding.
    """

    def __init__(self, stale_limit: int = STALE_LIMIT_TICKS) -> None:
        if stale_limit < 0:
            raise ValueError(f"stale limit must be >= 0 ticks, got {stale_limit}")
        self._stale_limit = stale_limit
        self.roundtrip = RoundTrip()
        #: Serial round trips of the ticks' requests (PING or SAFE to its REPORT).
        self.rtt = Histogram()
        self.last_rtt: float | None = None
        #: The newest REPORT, whatever it answered.
        self.latest: Report | None = None
        self.counters = SamplerCounters()
        self._open: int | None = None
        self._answer: Report | None = None
        self._misses = 0
        self._holding = True

    @property
    def holding(self) -> bool:
        """Whether the daemon has no usable measurement (SAFE commanded, no samples sent)."""
        return self._holding

    @property
    def misses(self) -> int:
        """Consecutive closed ticks without a fresh answer."""
        return self._misses

    def request(self, k: int) -> Ping | Safe:
        """Open tick ``k``: the frame asking for ``y(k)``."""
        seq = (2 * k) % SEQ_MODULUS
        self._open = seq
        self._answer = None
        return Safe(seq) if self._holding else Ping(seq)

    def command(self, k: int, u: float) -> Command:
        """The COMMAND of tick ``k`` (``u`` already clamped by the caller)."""
        return Command((2 * k + 1) % SEQ_MODULUS, u)

    def safe(self, k: int) -> Safe:
        """A SAFE in the COMMAND's place of tick ``k`` (entering a hold, shutting down)."""
        return Safe((2 * k + 1) % SEQ_MODULUS)

    def sent(self, seq: int, now: float) -> None:
        """The frame ``seq`` went to the port at ``now``."""
        self.roundtrip.sent(seq, now)

    def report(self, report: Report, now: float) -> bool:
        """Take a REPORT received at ``now``; True if it answers the open tick's request."""
        self.counters.reports += 1
        rtt = self.roundtrip.answered(report.seq, now)
        self.latest = report
        if report.seq == self._open and self._answer is None:
            # Only the request's answer is awaited, so only its arrival time is exact;
            # the COMMAND's REPORT is read when the next tick looks.
            if rtt is not None:
                self.last_rtt = rtt
                self.rtt.add(rtt)
            self._answer = report
            return True
        if report.seq % 2 == 0 and report.seq != self._open:
            self.counters.late_reports += 1
        return False

    def close(self) -> Reading:
        """End the open tick's wait: the measurement it uses."""
        answer, self._open, self._answer = self._answer, None, None
        if answer is not None:
            left = self._holding
            self._holding = False
            self._misses = 0
            self.counters.fresh += 1
            return Reading(ReadingKind.FRESH, answer, 0, entered_hold=False, left_hold=left)
        self._misses += 1
        usable = self.latest is not None and self._misses <= self._stale_limit
        if not self._holding and usable:
            self.counters.reused += 1
            return Reading(
                ReadingKind.REUSED, self.latest, self._misses, entered_hold=False, left_hold=False
            )
        entered = not self._holding
        self._holding = True
        self.counters.held += 1
        self.counters.holds += entered
        return Reading(ReadingKind.HOLD, None, self._misses, entered_hold=entered, left_hold=False)
