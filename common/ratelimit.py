"""A token bucket: how both daemons bound the work unauthenticated traffic can cause.

The pool keeps one per hashed source (:class:`common.bind.SourceLimiter`); the
edge one for the downlink datagrams it authenticates beyond its own samples'
answers (:class:`common.session.EdgeSession`).
"""

from __future__ import annotations


class TokenBucket:
    """A token bucket; starts full.

    Parameters
    ----------
    rate
        Tokens added per second.
    burst
        Capacity.
    """

    __slots__ = ("_stamp", "_tokens", "burst", "rate")

    def __init__(self, rate: float, burst: float) -> None:
        if not (rate >= 0 and burst >= 1):
            raise ValueError(f"token bucket needs rate >= 0 and burst >= 1, got {rate}, {burst}")
        self.rate = rate
        self.burst = burst
        self._tokens = burst
        self._stamp: float | None = None

    def take(self, now: float, cost: float = 1.0) -> bool:
        """Spend ``cost`` tokens if there are enough.

        ``now`` going backwards adds nothing (it does not refund either).
        """
        if self._stamp is not None and now > self._stamp:
            self._tokens = min(self.burst, self._tokens + (now - self._stamp) * self.rate)
        if self._stamp is None or now > self._stamp:
            self._stamp = now
        if self._tokens >= cost:
            self._tokens -= cost
            return True
        return False
