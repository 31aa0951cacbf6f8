"""Impairment of one direction of an emulated WAN path (sans-I/O).

Nothing here touches a socket or reads a clock: every method that needs the time
takes ``now`` (seconds on any monotonic clock), and every random draw comes from
a :class:`random.Random` the caller seeds, so a run is reproducible packet for
packet. :mod:`lab.wan` says how this module, :mod:`lab.wan.napt`,
:mod:`lab.wan.profiles` and the relay (:mod:`lab.wan.relay`, ``dpccs-wan``) fit
together; ``docs/wan.md`` is the user's guide.

Impairment of one direction (:class:`Impairment`, configured by a :class:`Link`),
applied to each submitted packet in this order:

1. **Outage**: a packet submitted inside a blackout window is dropped (counted
   as ``blackout``). Windows are fixed (:class:`Outage`), periodic
   (:class:`PeriodicOutage`) or added at run time (:meth:`Impairment.add_outage`).
   A window is judged by submission time: packets already in flight when it
   opens are still delivered, as on a link whose far side goes dark.
2. **Loss**: independent (:class:`Bernoulli`) or bursty (:class:`GilbertElliott`,
   a two-state Markov chain stepped once per packet that reaches this stage).
3. **Delay**: drawn from a distribution fitted to a profile's min/mean/max
   (:class:`JitterDelay`), uniform (:class:`UniformDelay`), fixed
   (:class:`FixedDelay`) or an empirical trace (:class:`TraceDelay`).
4. **Order**: with ``preserve_order`` (the default) a packet is never delivered
   before the one submitted ahead of it, because a single queueing path is
   FIFO; jitter then shows up as delay, not as reordering. Reordering is
   explicit instead: a :class:`Reorder` fraction of packets is held back by an
   extra delay and lets later packets overtake it.
5. **Duplication**: a fraction of packets is delivered twice, back to back.
"""

from __future__ import annotations

import math
import random
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from statistics import NormalDist

#: Untruncated quantile a :class:`JitterDelay`'s ``max_s`` is fitted to; the rest is redrawn.
TAIL_QUANTILE = 0.999
#: Bin width of the delay histogram behind :class:`DelaySummary` quantiles (ms).
HISTOGRAM_BIN_MS = 0.1
#: A packet held behind the one ahead of it leaves this much later, never at the same
#: instant: event loops do not promise to run timers due at one instant in order.
FIFO_GAP_S = 1e-6

_STANDARD_NORMAL = NormalDist()
# Bisection steps of the lognormal fit: the bracket (0, z) shrinks below 1e-15.
_FIT_STEPS = 60


def _check_delay(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f"{name} must be a finite delay >= 0 s, got {value!r}")


def _check_fraction(name: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {value!r}")


# --- delay distributions ------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FixedDelay:
    """The same delay for every packet.

    Parameters
    ----------
    seconds
        The delay (s).
    """

    seconds: float = 0.0

    def __post_init__(self) -> None:
        _check_delay("seconds", self.seconds)

    @property
    def min_s(self) -> float:
        """Smallest delay drawn (s)."""
        return self.seconds

    @property
    def mean_s(self) -> float:
        """Expected delay (s)."""
        return self.seconds

    @property
    def max_s(self) -> float:
        """Largest delay drawn (s)."""
        return self.seconds

    def sample(self, rng: random.Random, index: int) -> float:
        """The delay of packet ``index`` (s)."""
        return self.seconds


@dataclass(frozen=True, slots=True)
class UniformDelay:
    """A delay uniform on ``[low_s, high_s]``, netem's default jitter shape.

    Parameters
    ----------
    low_s, high_s
        Bounds (s), ``low_s <= high_s``.
    """

    low_s: float
    high_s: float

    def __post_init__(self) -> None:
        _check_delay("low_s", self.low_s)
        _check_delay("high_s", self.high_s)
        if self.low_s > self.high_s:
            raise ValueError(f"low_s {self.low_s} must not exceed high_s {self.high_s}")

    @property
    def min_s(self) -> float:
        """Smallest delay drawn (s)."""
        return self.low_s

    @property
    def mean_s(self) -> float:
        """Expected delay (s)."""
        return (self.low_s + self.high_s) / 2

    @property
    def max_s(self) -> float:
        """Largest delay drawn (s)."""
        return self.high_s

    def sample(self, rng: random.Random, index: int) -> float:
        """The delay of packet ``index`` (s)."""
        return rng.uniform(self.low_s, self.high_s)


@dataclass(frozen=True, slots=True)
class JitterDelay:
    """A shifted lognormal delay fitted to a measured min, mean and max, truncated at max.

    ``delay = min_s + X`` with ``X`` lognormal(``mu``, ``sigma``). The two
    parameters are fitted so that (i) ``max_s - min_s`` is the ``tail_quantile``
    point of the untruncated ``X`` and (ii) the mean *after truncation* is
    exactly ``mean_s``; draws above ``max_s`` are redrawn, so every delay lies in
    ``[min_s, max_s]``. Why lognormal: network delay is a floor (propagation)
    plus a right-skewed queueing part, and its quantiles only need
    :class:`statistics.NormalDist`, so the fit stays in the standard library.
    Why a quantile for max: a measured max is the largest of finitely many
    samples, not a hard bound of the process; 0.999 puts it where a few
    thousand probes would see it.

    Parameters
    ----------
    min_s, mean_s, max_s
        Measured figures (s), ``0 <= min_s < mean_s < max_s``.
    tail_quantile
        Untruncated quantile ``max_s`` stands for, in ``(0.5, 1)``.

    Raises
    ------
    ValueError
        If the figures are out of order or the mean is so close to the min
        that no lognormal with this tail fits (``(mean - min) / (max - min)``
        below about 0.004 for the default quantile).
    """

    min_s: float
    mean_s: float
    max_s: float
    tail_quantile: float = TAIL_QUANTILE
    mu: float = field(init=False)
    sigma: float = field(init=False)

    def __post_init__(self) -> None:
        for name in ("min_s", "mean_s", "max_s"):
            _check_delay(name, getattr(self, name))
        if not self.min_s < self.mean_s < self.max_s:
            raise ValueError(
                f"need min_s < mean_s < max_s, got {self.min_s}, {self.mean_s}, {self.max_s}"
            )
        if not 0.5 < self.tail_quantile < 1.0:
            raise ValueError(f"tail_quantile must be in (0.5, 1), got {self.tail_quantile}")
        mu, sigma = _fit_truncated_lognormal(
            self.mean_s - self.min_s, self.max_s - self.min_s, self.tail_quantile
        )
        object.__setattr__(self, "mu", mu)
        object.__setattr__(self, "sigma", sigma)

    def sample(self, rng: random.Random, index: int) -> float:
        """The delay of packet ``index`` (s)."""
        span = self.max_s - self.min_s
        while True:
            excess = rng.lognormvariate(self.mu, self.sigma)
            if excess <= span:
                return self.min_s + excess


def _fit_truncated_lognormal(mean: float, top: float, quantile: float) -> tuple[float, float]:
    """``(mu, sigma)`` of a lognormal with ``top`` at ``quantile`` and mean ``mean`` below ``top``.

    Pinning the quantile gives ``mu = ln(top) - sigma z``; the truncated mean is
    then ``top exp(sigma^2/2 - sigma z) Phi(z - sigma) / quantile``, which falls
    strictly from ``top`` to a small fraction of it as ``sigma`` goes from 0 to
    ``z`` (its log-derivative ``sigma - z - phi/Phi`` is negative there), so a
    bisection on ``sigma`` finds the one solution.
    """
    z = _STANDARD_NORMAL.inv_cdf(quantile)

    def truncated_mean(sigma: float) -> float:
        return top * math.exp(sigma * sigma / 2 - sigma * z) * _STANDARD_NORMAL.cdf(z - sigma)

    scale = quantile  # truncated_mean(s) / quantile is the mean; compare without dividing
    if not truncated_mean(z) < mean * scale:
        floor = truncated_mean(z) / scale / top
        raise ValueError(
            f"mean - min ({mean:g} s) is too small against max - min ({top:g} s): "
            f"their ratio must exceed {floor:.4f} for a lognormal with max at the "
            f"{quantile:g} quantile"
        )
    lo, hi = 0.0, z
    for _ in range(_FIT_STEPS):
        mid = (lo + hi) / 2
        if truncated_mean(mid) > mean * scale:
            lo = mid
        else:
            hi = mid
    sigma = (lo + hi) / 2
    return math.log(top) - sigma * z, sigma


@dataclass(frozen=True, slots=True)
class TraceDelay:
    """Delays from a recorded trace: drawn at random from it, or replayed in order.

    Parameters
    ----------
    delays_s
        The recorded one-way delays (s), at least one.
    replay
        ``True``: packet ``i`` gets ``delays_s[i % len]`` (the trace's own
        correlation is kept); ``False``: independent draws from the trace's
        empirical distribution.
    """

    delays_s: tuple[float, ...]
    replay: bool = False

    def __post_init__(self) -> None:
        if not self.delays_s:
            raise ValueError("a delay trace needs at least one delay")
        for i, value in enumerate(self.delays_s):
            _check_delay(f"delays_s[{i}]", value)

    @property
    def min_s(self) -> float:
        """Smallest delay drawn (s)."""
        return min(self.delays_s)

    @property
    def mean_s(self) -> float:
        """Expected delay (s)."""
        return math.fsum(self.delays_s) / len(self.delays_s)

    @property
    def max_s(self) -> float:
        """Largest delay drawn (s)."""
        return max(self.delays_s)

    def sample(self, rng: random.Random, index: int) -> float:
        """The delay of packet ``index`` (s)."""
        if self.replay:
            return self.delays_s[index % len(self.delays_s)]
        return rng.choice(self.delays_s)


Delay = FixedDelay | UniformDelay | JitterDelay | TraceDelay


# --- loss, reordering, outages --------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Bernoulli:
    """Independent loss: each packet is lost with probability ``rate``."""

    rate: float = 0.0

    def __post_init__(self) -> None:
        _check_fraction("rate", self.rate)


@dataclass(frozen=True, slots=True)
class GilbertElliott:
    """Bursty loss: a good and a bad state, each with its own loss probability.

    The chain moves once per packet (good to bad with ``p_good_bad``, bad to
    good with ``p_bad_good``), then the packet is lost with the new state's
    probability. With the defaults (never lose in good, always in bad) this is
    Gilbert's model: losses come in runs of mean length ``1 / p_bad_good``.

    Parameters
    ----------
    p_good_bad, p_bad_good
        Transition probabilities per packet; ``p_bad_good > 0``.
    loss_good, loss_bad
        Loss probability in each state.
    """

    p_good_bad: float
    p_bad_good: float
    loss_good: float = 0.0
    loss_bad: float = 1.0

    def __post_init__(self) -> None:
        for name in ("p_good_bad", "p_bad_good", "loss_good", "loss_bad"):
            _check_fraction(name, getattr(self, name))
        if self.p_bad_good == 0.0:
            raise ValueError("p_bad_good must be > 0, or the chain never leaves the bad state")

    @classmethod
    def from_rate(cls, rate: float, mean_burst: float) -> GilbertElliott:
        """Gilbert's model with a given mean loss rate and mean loss-burst length.

        Parameters
        ----------
        rate
            Long-run fraction of packets lost, in ``[0, 1)``.
        mean_burst
            Mean length of a run of consecutive losses (packets), ``>= 1``.

        Raises
        ------
        ValueError
            If the pair is out of range or needs a transition probability above 1.
        """
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"rate must be in [0, 1), got {rate!r}")
        if not (math.isfinite(mean_burst) and mean_burst >= 1.0):
            raise ValueError(f"mean_burst must be >= 1 packet, got {mean_burst!r}")
        p_bad_good = 1.0 / mean_burst
        # Stationary P(bad) = p_gb / (p_gb + p_bg) must equal the rate.
        p_good_bad = rate * p_bad_good / (1.0 - rate)
        if p_good_bad > 1.0:
            raise ValueError(f"rate {rate} with mean_burst {mean_burst} needs p_good_bad > 1")
        return cls(p_good_bad, p_bad_good)

    @property
    def bad_fraction(self) -> float:
        """Long-run fraction of packets that find the chain in the bad state."""
        return self.p_good_bad / (self.p_good_bad + self.p_bad_good)

    @property
    def rate(self) -> float:
        """Long-run fraction of packets lost."""
        bad = self.bad_fraction
        return (1.0 - bad) * self.loss_good + bad * self.loss_bad


Loss = Bernoulli | GilbertElliott


@dataclass(frozen=True, slots=True)
class Reorder:
    """A fraction of packets held back by an extra delay, so later ones overtake them.

    Parameters
    ----------
    fraction
        Share of packets held back.
    extra_s
        Delay added to each of them (s); it reorders only packets that follow
        within ``extra_s``.
    """

    fraction: float = 0.0
    extra_s: float = 0.0

    def __post_init__(self) -> None:
        _check_fraction("fraction", self.fraction)
        _check_delay("extra_s", self.extra_s)


@dataclass(frozen=True, slots=True)
class Outage:
    """A blackout from ``start_s`` for ``length_s``, seconds after the impairment's epoch."""

    start_s: float
    length_s: float

    def __post_init__(self) -> None:
        _check_delay("start_s", self.start_s)
        _check_delay("length_s", self.length_s)


@dataclass(frozen=True, slots=True)
class PeriodicOutage:
    """A blackout of ``length_s`` every ``period_s``, the first at ``first_s`` after the epoch."""

    period_s: float
    length_s: float
    first_s: float = 0.0

    def __post_init__(self) -> None:
        _check_delay("length_s", self.length_s)
        _check_delay("first_s", self.first_s)
        if not (math.isfinite(self.period_s) and self.length_s < self.period_s):
            raise ValueError(
                f"need length_s < period_s (else the link is always down), "
                f"got {self.length_s} and {self.period_s}"
            )


@dataclass(frozen=True, slots=True)
class Link:
    """Impairment of one direction. The defaults impair nothing.

    Parameters
    ----------
    delay
        One-way delay distribution.
    loss
        Loss model.
    reorder
        Packets held back so that later ones overtake them.
    duplicate
        Fraction of packets delivered twice.
    outages
        Blackout windows, relative to the epoch.
    periodic_outage
        A repeating blackout, or ``None``.
    preserve_order
        Never deliver a packet before one submitted earlier (except the
        :class:`Reorder` ones): a single path is FIFO.
    """

    delay: Delay = FixedDelay()
    loss: Loss = Bernoulli()
    reorder: Reorder = Reorder()
    duplicate: float = 0.0
    outages: tuple[Outage, ...] = ()
    periodic_outage: PeriodicOutage | None = None
    preserve_order: bool = True

    def __post_init__(self) -> None:
        _check_fraction("duplicate", self.duplicate)


# --- statistics ---------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class DelaySummary:
    """Applied one-way delays (ms); the figures are ``None`` before the first packet.

    ``count``, ``min_ms``, ``mean_ms`` and ``max_ms`` are exact; ``p50_ms`` and
    ``p99_ms`` are read from :data:`HISTOGRAM_BIN_MS` bins.
    """

    count: int
    min_ms: float | None
    mean_ms: float | None
    p50_ms: float | None
    p99_ms: float | None
    max_ms: float | None


class DelayHistogram:
    """Delays seen so far: exact moments and extremes, binned quantiles.

    Memory is bounded by the delay range over the bin width (not by the number
    of packets), so a relay can run for days.
    """

    def __init__(self) -> None:
        self.count = 0
        self._sum = 0.0
        self._min = math.inf
        self._max = -math.inf
        self._bins: Counter[int] = Counter()

    def add(self, seconds: float) -> None:
        """Record one delay (s)."""
        self.count += 1
        self._sum += seconds
        self._min = min(self._min, seconds)
        self._max = max(self._max, seconds)
        self._bins[round(seconds * 1000.0 / HISTOGRAM_BIN_MS)] += 1

    def merge(self, other: DelayHistogram) -> None:
        """Add every delay recorded by ``other``."""
        self.count += other.count
        self._sum += other._sum
        self._min = min(self._min, other._min)
        self._max = max(self._max, other._max)
        self._bins.update(other._bins)

    def _quantile_ms(self, q: float) -> float:
        rank = max(1, math.ceil(q * self.count))
        seen = 0
        for index in sorted(self._bins):
            seen += self._bins[index]
            if seen >= rank:
                return round(index * HISTOGRAM_BIN_MS, 6)
        raise AssertionError("rank beyond the count")  # pragma: no cover - counts agree

    def summary(self) -> DelaySummary:
        """The figures so far."""
        if self.count == 0:
            return DelaySummary(0, None, None, None, None, None)
        return DelaySummary(
            count=self.count,
            min_ms=self._min * 1000.0,
            mean_ms=self._sum / self.count * 1000.0,
            p50_ms=self._quantile_ms(0.5),
            p99_ms=self._quantile_ms(0.99),
            max_ms=self._max * 1000.0,
        )


@dataclass(frozen=True, slots=True)
class LinkStats:
    """Counters of one direction.

    Attributes
    ----------
    sent
        Packets submitted.
    delivered
        Copies scheduled for delivery (duplicates included).
    lost
        Dropped by the loss model.
    blackout
        Dropped because an outage was on.
    duplicated
        Packets delivered twice.
    reordered
        Packets held back by the :class:`Reorder` extra delay.
    delay
        Delays applied to the packets delivered (one entry per packet, not per copy).
    """

    sent: int
    delivered: int
    lost: int
    blackout: int
    duplicated: int
    reordered: int
    delay: DelaySummary


# --- the impairment ----------------------------------------------------------------


class Impairment:
    """One direction of an emulated WAN path.

    Parameters
    ----------
    link
        What to apply.
    rng
        Source of every random draw (seed it for a reproducible run).
    epoch
        Clock reading that the link's outage times count from.
    """

    def __init__(self, link: Link, rng: random.Random, epoch: float = 0.0) -> None:
        self.link = link
        self.epoch = epoch
        self._rng = rng
        self._windows = [(epoch + o.start_s, epoch + o.start_s + o.length_s) for o in link.outages]
        loss = link.loss
        # Start the chain in its stationary distribution, not always in the good state,
        # so a short run has the long-run loss rate in expectation.
        self._bad = isinstance(loss, GilbertElliott) and rng.random() < loss.bad_fraction
        self._last_in_order = -math.inf
        self.sent = 0
        self.delivered = 0
        self.lost = 0
        self.blackout = 0
        self.duplicated = 0
        self.reordered = 0
        self.delays = DelayHistogram()

    def add_outage(self, start: float, length: float) -> None:
        """Black the direction out from clock reading ``start`` for ``length`` s."""
        _check_delay("length", length)
        self._windows.append((start, start + length))

    def in_outage(self, now: float) -> bool:
        """Whether a packet submitted at ``now`` falls in a blackout window."""
        if any(start <= now < end for start, end in self._windows):
            return True
        periodic = self.link.periodic_outage
        if periodic is None:
            return False
        since_first = now - self.epoch - periodic.first_s
        return since_first >= 0.0 and since_first % periodic.period_s < periodic.length_s

    def submit(self, packet: bytes, now: float) -> list[tuple[float, bytes]]:
        """Pass one packet through the direction.

        Parameters
        ----------
        packet
            The datagram.
        now
            Clock reading at which it entered the path.

        Returns
        -------
        list of (float, bytes)
            ``(deliver_at, packet)`` per copy to deliver, in delivery order:
            empty if dropped, two entries if duplicated.
        """
        index = self.sent
        self.sent += 1
        if self.in_outage(now):
            self.blackout += 1
            return []
        if self._lose():
            self.lost += 1
            return []
        link = self.link
        rng = self._rng
        deliver_at = now + link.delay.sample(rng, index)
        if link.reorder.fraction > 0.0 and rng.random() < link.reorder.fraction:
            # Held back outside the FIFO chain, so packets behind it are not held too.
            self.reordered += 1
            deliver_at += link.reorder.extra_s
        elif link.preserve_order:
            deliver_at = max(deliver_at, self._last_in_order + FIFO_GAP_S)
            self._last_in_order = deliver_at
        self.delays.add(deliver_at - now)
        copies = [(deliver_at, packet)]
        if link.duplicate > 0.0 and rng.random() < link.duplicate:
            self.duplicated += 1
            copies.append((deliver_at, packet))
        self.delivered += len(copies)
        return copies

    def _lose(self) -> bool:
        loss = self.link.loss
        rng = self._rng
        if isinstance(loss, Bernoulli):
            return loss.rate > 0.0 and rng.random() < loss.rate
        if self._bad:
            self._bad = rng.random() >= loss.p_bad_good
        else:
            self._bad = rng.random() < loss.p_good_bad
        return rng.random() < (loss.loss_bad if self._bad else loss.loss_good)

    def stats(self) -> LinkStats:
        """The counters so far."""
        return combined_stats((self,))


def combined_stats(impairments: Iterable[Impairment]) -> LinkStats:
    """Counters of several impairments (e.g. every flow's uplink) added together."""
    delays = DelayHistogram()
    totals = [0] * 6
    for imp in impairments:
        for i, value in enumerate(
            (imp.sent, imp.delivered, imp.lost, imp.blackout, imp.duplicated, imp.reordered)
        ):
            totals[i] += value
        delays.merge(imp.delays)
    sent, delivered, lost, blackout, duplicated, reordered = totals
    return LinkStats(sent, delivered, lost, blackout, duplicated, reordered, delays.summary())
