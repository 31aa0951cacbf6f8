"""Delay accounting from the four time stamps of one exchange (sans-I/O).

One exchange is the uplink sample of tick k and the control sequence that
answers it::

    t0  edge sends the sample         (edge monotonic clock)
    t1  cloud receives it             (cloud clock)
    t2  cloud sends the sequence      (cloud clock)
    t3  edge receives the sequence    (edge monotonic clock)

Every figure is an ``int`` of nanoseconds.

* ``total = t3 - t0``: the paper's ``t_delay``, on the edge's own clock, so no
  clock synchronisation is needed (the paper assumes synchronised clocks).
* ``cloud = t2 - t1``: the cloud's compute time, exact (one clock).
* ``round_trip = total - cloud``: time on the network, both ways. Each
  difference is taken on one clock, so the clocks' offset cancels; only their
  rate difference remains (tens of ppm: nanoseconds on a millisecond figure).
* ``offset = ((t1 - t0) + (t2 - t3)) / 2``: cloud clock minus edge clock, as
  NTP computes it (RFC 5905, section 8). It is exact **only if the path is
  symmetric**: an uplink longer than the downlink by ``a`` biases it by ``a/2``,
  and its error is bounded by ``round_trip / 2`` whatever the asymmetry.
* ``uplink = t1 - t0 - offset_est`` and ``downlink = t3 - t2 + offset_est``,
  with the smoothed offset ``offset_est``; they add up to ``round_trip``. With
  this exchange's own offset they would always be exactly half each, which says
  nothing, hence the smoothing. The split is therefore only as good as the
  symmetric-path assumption behind the offset.

Smoothing: :class:`DelayEstimator` uses NTP's clock filter idea, the offset of
the exchange with the smallest round trip among the last ``window`` exchanges.
Queueing only ever adds delay, and it adds it to one direction at a time, so
the fastest exchange is the one least disturbed by queueing and has the
tightest error bound (``round_trip / 2``). An EWMA of raw offsets would instead
average the queueing asymmetry in: one 70 ms spike on the uplink moves a raw
offset by 35 ms and an EWMA with gain 1/8 by about 4 ms. The window is finite
(rather than an all-time minimum) so the estimate follows the drift between
two free-running clocks and path changes; drift of 100 ppm costs at most
``100e-6 * window * Ts`` (0.13 ms for 64 exchanges at 20 ms).
"""

from __future__ import annotations

import enum
from collections import deque
from dataclasses import dataclass

from common.defaults import OFFSET_FILTER_WINDOW
from common.protocol import Control


class StampProblem(enum.Enum):
    """Why the stamps of an exchange cannot be genuine."""

    NEGATIVE_TOTAL = "negative_total"  # edge receive before edge send
    NEGATIVE_CLOUD = "negative_cloud"  # cloud send before cloud receive
    CLOUD_EXCEEDS_TOTAL = "cloud_exceeds_total"  # compute longer than the whole exchange


@dataclass(frozen=True, slots=True)
class ExchangeStamps:
    """The four stamps of one exchange, integer nanoseconds.

    ``edge_*`` are on the edge's monotonic clock, ``cloud_*`` on the cloud's.
    """

    edge_send_ns: int
    cloud_recv_ns: int
    cloud_send_ns: int
    edge_recv_ns: int

    @classmethod
    def from_control(cls, control: Control, edge_recv_ns: int) -> ExchangeStamps:
        """The stamps of the exchange a received control sequence closes."""
        return cls(
            control.t_edge_send_ns, control.t_cloud_recv_ns, control.t_cloud_send_ns, edge_recv_ns
        )

    @property
    def total_ns(self) -> int:
        """Edge send to edge receive, the paper's ``t_delay``."""
        return self.edge_recv_ns - self.edge_send_ns

    @property
    def cloud_ns(self) -> int:
        """Cloud receive to cloud send: compute time."""
        return self.cloud_send_ns - self.cloud_recv_ns

    @property
    def round_trip_ns(self) -> int:
        """Network time, both directions together."""
        return self.total_ns - self.cloud_ns

    @property
    def offset_ns(self) -> int:
        """Cloud clock minus edge clock, symmetric-path estimate (floored to 1 ns)."""
        return (
            (self.cloud_recv_ns - self.edge_send_ns) + (self.cloud_send_ns - self.edge_recv_ns)
        ) // 2

    def problem(self) -> StampProblem | None:
        """Why these stamps are impossible, or ``None`` if they are plausible."""
        if self.total_ns < 0:
            return StampProblem.NEGATIVE_TOTAL
        if self.cloud_ns < 0:
            return StampProblem.NEGATIVE_CLOUD
        if self.round_trip_ns < 0:
            return StampProblem.CLOUD_EXCEEDS_TOTAL
        return None


@dataclass(frozen=True, slots=True)
class DelayFigures:
    """Figures of one exchange, all integer nanoseconds.

    ``uplink_ns`` and ``downlink_ns`` use the smoothed offset and are limited
    to ``[0, round_trip_ns]`` (a negative share only means the offset estimate
    is off by more than this exchange's asymmetry); they always sum to
    ``round_trip_ns``. ``offset_bound_ns`` is half the round trip of the
    exchange the smoothed offset came from: its error bound under any
    asymmetry.
    """

    total_ns: int
    cloud_ns: int
    round_trip_ns: int
    offset_ns: int
    offset_est_ns: int
    offset_bound_ns: int
    uplink_ns: int
    downlink_ns: int


@dataclass(frozen=True, slots=True)
class BadStamps:
    """An exchange refused by :meth:`DelayEstimator.update` (counted, not raised)."""

    problem: StampProblem


class DelayEstimator:
    """Per-exchange delay figures with a min-round-trip offset filter.

    Parameters
    ----------
    window
        How many recent exchanges the offset filter considers.
    """

    def __init__(self, window: int = OFFSET_FILTER_WINDOW) -> None:
        if window < 1:
            raise ValueError(f"window must be at least 1, got {window}")
        self.window = window
        self.accepted = 0
        self.refused = 0
        # Sliding-window minimum: (sequence number, round trip, offset) with
        # round trips strictly increasing from the left, so the left end is the
        # window's fastest exchange (the newest one on ties).
        self._candidates: deque[tuple[int, int, int]] = deque()

    def reset(self) -> None:
        """Forget the offset history (e.g. the cloud moved to another host)."""
        self._candidates.clear()

    @property
    def offset_ns(self) -> int | None:
        """The smoothed offset (cloud minus edge), ``None`` before any exchange."""
        return self._candidates[0][2] if self._candidates else None

    def update(self, stamps: ExchangeStamps) -> DelayFigures | BadStamps:
        """Account one exchange; impossible stamps are refused and counted."""
        problem = stamps.problem()
        if problem is not None:
            self.refused += 1
            return BadStamps(problem)
        seq = self.accepted
        self.accepted += 1
        rtt = stamps.round_trip_ns
        offset = stamps.offset_ns
        candidates = self._candidates
        while candidates and candidates[-1][1] >= rtt:
            candidates.pop()
        candidates.append((seq, rtt, offset))
        while candidates[0][0] <= seq - self.window:
            candidates.popleft()
        _, best_rtt, est = candidates[0]
        uplink = min(max(stamps.cloud_recv_ns - stamps.edge_send_ns - est, 0), rtt)
        return DelayFigures(
            total_ns=stamps.total_ns,
            cloud_ns=stamps.cloud_ns,
            round_trip_ns=rtt,
            offset_ns=offset,
            offset_est_ns=est,
            offset_bound_ns=best_rtt // 2,
            uplink_ns=uplink,
            downlink_ns=rtt - uplink,
        )
