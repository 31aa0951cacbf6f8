"""WAN and NAT emulation model: per-direction impairments, a NAPT, named profiles (sans-I/O).

Nothing here touches a socket or reads a clock: every method that needs the time
takes ``now`` (seconds on any monotonic clock), and every random draw comes from
a :class:`random.Random` the caller seeds, so a run is reproducible packet for
packet. The asyncio relay that puts this model between real UDP sockets is
:mod:`edge_daemon.wan` (``dpccs-wan``); ``docs/wan.md`` is the user's guide.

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

NAPT (:class:`Napt`), in RFC 4787 terms: *endpoint-independent mapping* (one
mapped port per internal ``(host, port)``, whatever the destination),
*address-dependent filtering* (an inbound packet is let in only from a remote
host the flow has sent to, from any port of that host), a mapped port drawn at
random from a range (like nftables ``masquerade to :20000-29999 random``), and
expiry after an idle time refreshed by traffic in either direction (as Linux
conntrack does). A forced :meth:`Napt.rebind` drops a mapping, as ``conntrack
-F`` does, and the next outbound packet gets a different port.

Profiles (:data:`PROFILES`, :func:`load_profiles`): the figures of every profile
are **round-trip** network delays, edge to cloud to edge, split **half per
direction**; loss rates are per packet and per direction. See ``docs/wan.md``
for the table and the reasoning.
"""

from __future__ import annotations

import math
import os
import random
import tomllib
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from statistics import NormalDist
from typing import NoReturn, TypeVar

from common.config import ConfigError
from common.protocol import NetTuple

#: Untruncated quantile a :class:`JitterDelay`'s ``max_s`` is fitted to; the rest is redrawn.
TAIL_QUANTILE = 0.999
#: Bin width of the delay histogram behind :class:`DelaySummary` quantiles (ms).
HISTOGRAM_BIN_MS = 0.1
#: A packet held behind the one ahead of it leaves this much later, never at the same
#: instant: event loops do not promise to run timers due at one instant in order.
FIFO_GAP_S = 1e-6
#: Default idle time after which a NAPT mapping expires: Linux's
#: ``nf_conntrack_udp_timeout_stream`` and the floor of RFC 4787 REQ-5.
IDLE_TIMEOUT_S = 120.0
#: Default range of mapped ports (the real-NAT suite's masquerade range).
PORT_RANGE = (20000, 29999)

_T = TypeVar("_T")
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


@dataclass(frozen=True, slots=True)
class Profile:
    """A named pair of directions.

    Parameters
    ----------
    name
        Registry name (``--profile``).
    description
        One line for ``dpccs-wan --list-profiles`` and the docs.
    uplink
        Edge to cloud.
    downlink
        Cloud to edge.
    """

    name: str
    description: str
    uplink: Link
    downlink: Link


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


# --- NAPT ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PortMapping:
    """One NAPT mapping: an internal tuple and the public tuple it goes out as."""

    internal: NetTuple
    mapped: NetTuple


@dataclass(frozen=True, slots=True)
class NaptStats:
    """NAPT counters.

    Attributes
    ----------
    active
        Mappings in the table now (expired ones not yet swept included).
    created
        Mappings made.
    expired
        Mappings removed after the idle timeout.
    rebound
        Mappings removed by :meth:`Napt.rebind` / :meth:`Napt.rebind_all`.
    inbound_unknown
        Inbound packets dropped: no live mapping on that port.
    inbound_filtered
        Inbound packets dropped: from a host the flow never sent to.
    exhausted
        Outbound packets dropped: every port of the range taken.
    port_conflicts
        Mapped ports the caller could not use (see :meth:`Napt.port_unavailable`).
    """

    active: int
    created: int
    expired: int
    rebound: int
    inbound_unknown: int
    inbound_filtered: int
    exhausted: int
    port_conflicts: int


class _Entry:
    __slots__ = ("last_seen", "mapping", "remotes")

    def __init__(self, mapping: PortMapping, now: float) -> None:
        self.mapping = mapping
        self.last_seen = now
        self.remotes: set[str] = set()


class Napt:
    """A NAPT: endpoint-independent mapping, address-dependent filtering, random ports.

    Parameters
    ----------
    public_host
        The router's outside address, the host of every mapped tuple.
    port_range
        Inclusive range mapped ports are drawn from.
    idle_timeout
        A mapping with no packet either way for this long (s) expires.
    rng
        Source of the port draws.

    Notes
    -----
    Removed mappings (expired, rebound, unusable) are queued for
    :meth:`take_ended`, so the caller can release whatever it holds for them
    (the relay closes the mapped port's socket).
    """

    def __init__(
        self,
        public_host: str,
        port_range: tuple[int, int] = PORT_RANGE,
        idle_timeout: float = IDLE_TIMEOUT_S,
        rng: random.Random | None = None,
    ) -> None:
        lo, hi = port_range
        if not 1 <= lo <= hi <= 0xFFFF:
            raise ValueError(f"port range must satisfy 1 <= low <= high <= 65535, got {lo}-{hi}")
        if not (math.isfinite(idle_timeout) and idle_timeout > 0.0):
            raise ValueError(f"idle_timeout must be > 0 s, got {idle_timeout!r}")
        self.public_host = public_host
        self.port_range = (lo, hi)
        self.idle_timeout = idle_timeout
        self._rng = rng if rng is not None else random.Random()
        self._by_internal: dict[NetTuple, _Entry] = {}
        self._by_port: dict[int, _Entry] = {}
        # The port each flow last had, avoided for its next mapping so that a forced
        # rebinding is always visible as a new tuple (a real NAT may, rarely, reuse it).
        self._previous: dict[NetTuple, int] = {}
        self._ended: list[PortMapping] = []
        self._created = 0
        self._expired = 0
        self._rebound = 0
        self._inbound_unknown = 0
        self._inbound_filtered = 0
        self._exhausted = 0
        self._port_conflicts = 0

    def outbound(self, internal: NetTuple, remote: NetTuple, now: float) -> PortMapping | None:
        """Translate a packet from ``internal`` to ``remote``: find or make its mapping.

        Returns
        -------
        PortMapping or None
            The mapping the packet leaves by; ``None`` (counted) if the port
            range is exhausted and the packet must be dropped.
        """
        entry = self._by_internal.get(internal)
        if entry is not None and now - entry.last_seen >= self.idle_timeout:
            self._remove(entry)
            self._expired += 1
            entry = None
        if entry is None:
            port = self._free_port(self._previous.pop(internal, None))
            if port is None:
                self._exhausted += 1
                return None
            entry = _Entry(PortMapping(internal, NetTuple(self.public_host, port)), now)
            self._by_internal[internal] = entry
            self._by_port[port] = entry
            self._created += 1
        entry.last_seen = now
        entry.remotes.add(remote.host)
        return entry.mapping

    def inbound(self, mapped_port: int, remote: NetTuple, now: float) -> NetTuple | None:
        """Translate a packet from ``remote`` to a mapped port.

        Returns
        -------
        NetTuple or None
            The internal tuple to deliver to; ``None`` (counted) if no live
            mapping has that port or the flow never sent to ``remote``'s host.
        """
        entry = self._by_port.get(mapped_port)
        if entry is not None and now - entry.last_seen >= self.idle_timeout:
            self._remove(entry)
            self._expired += 1
            entry = None
        if entry is None:
            self._inbound_unknown += 1
            return None
        if remote.host not in entry.remotes:
            self._inbound_filtered += 1
            return None
        entry.last_seen = now
        return entry.mapping.internal

    def expire(self, now: float) -> None:
        """Remove every mapping idle for the timeout (queued for :meth:`take_ended`)."""
        for entry in [e for e in self._by_port.values() if now - e.last_seen >= self.idle_timeout]:
            self._remove(entry)
            self._expired += 1

    def rebind(self, internal: NetTuple) -> bool:
        """Drop the mapping of ``internal``; its next packet gets a new port.

        Returns
        -------
        bool
            Whether the flow had a mapping.
        """
        entry = self._by_internal.get(internal)
        if entry is None:
            return False
        self._remove(entry)
        self._rebound += 1
        return True

    def rebind_all(self) -> int:
        """Drop every mapping (``conntrack -F``); returns how many there were."""
        internals = list(self._by_internal)
        for internal in internals:
            self.rebind(internal)
        return len(internals)

    def port_unavailable(self, internal: NetTuple) -> None:
        """Drop a mapping just made whose port the caller cannot use (e.g. bound elsewhere)."""
        entry = self._by_internal.get(internal)
        if entry is not None:
            self._remove(entry)
            self._port_conflicts += 1

    def mapping(self, internal: NetTuple) -> PortMapping | None:
        """The mapping of ``internal`` in the table, if any (expiry not checked)."""
        entry = self._by_internal.get(internal)
        return entry.mapping if entry is not None else None

    def mappings(self) -> list[PortMapping]:
        """Every mapping in the table."""
        return [entry.mapping for entry in self._by_internal.values()]

    def take_ended(self) -> list[PortMapping]:
        """Mappings removed since the last call, oldest first."""
        ended, self._ended = self._ended, []
        return ended

    def stats(self) -> NaptStats:
        """The counters so far."""
        return NaptStats(
            active=len(self._by_internal),
            created=self._created,
            expired=self._expired,
            rebound=self._rebound,
            inbound_unknown=self._inbound_unknown,
            inbound_filtered=self._inbound_filtered,
            exhausted=self._exhausted,
            port_conflicts=self._port_conflicts,
        )

    def _remove(self, entry: _Entry) -> None:
        mapping = entry.mapping
        del self._by_internal[mapping.internal]
        del self._by_port[mapping.mapped.port]
        self._previous[mapping.internal] = mapping.mapped.port
        self._ended.append(mapping)

    def _free_port(self, avoid: int | None) -> int | None:
        lo, hi = self.port_range
        taken = self._by_port
        # Random probes are O(1) while the range is mostly free; the scan below
        # only runs when it is nearly full.
        for _ in range(32):
            port = self._rng.randint(lo, hi)
            if port not in taken and port != avoid:
                return port
        free = [p for p in range(lo, hi + 1) if p not in taken and p != avoid]
        return self._rng.choice(free) if free else None


# --- profiles -----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PaperRow:
    """One row of the paper's Table "Internet delay test" (figures in seconds, as printed)."""

    region: str
    hour: int  # start of the measuring window, local time
    window: str
    max_s: float
    min_s: float
    mean_s: float

    @property
    def profile_name(self) -> str:
        """Name of the profile built from this row."""
        return f"paper-{self.region}-{self.hour}h"


#: The paper's Table "Internet delay test", row by row.
PAPER_TABLE: tuple[PaperRow, ...] = (
    PaperRow("beijing", 8, "8:00-10:00", 0.0255, 0.0055, 0.0062),
    PaperRow("guangzhou", 8, "8:00-10:00", 0.0235, 0.0185, 0.0218),
    PaperRow("beijing", 11, "11:00-13:00", 0.0235, 0.0075, 0.0149),
    PaperRow("guangzhou", 11, "11:00-13:00", 0.0255, 0.0190, 0.0234),
    PaperRow("beijing", 14, "14:00-16:00", 0.0460, 0.0025, 0.0054),
    PaperRow("guangzhou", 14, "14:00-16:00", 0.0375, 0.0185, 0.0209),
    PaperRow("beijing", 17, "17:00-19:00", 0.0620, 0.0025, 0.0211),
    PaperRow("guangzhou", 17, "17:00-19:00", 0.0700, 0.0175, 0.0225),
)

#: The paper's range of packet loss rates, over all its measurements.
PAPER_LOSS_RANGE = (0.002, 0.006)


def paper_loss_rate(row: PaperRow) -> float:
    """Per-packet loss rate given to a paper row, within :data:`PAPER_LOSS_RANGE`.

    The paper reports only the range 0.2-0.6 % for all rows together. Loss and
    delay spread both grow with queueing, so the rate is interpolated linearly
    in the row's spread (max - min) between the narrowest row (0.2 %) and the
    widest (0.6 %), rounded to 0.05 %.
    """
    spreads = [r.max_s - r.min_s for r in PAPER_TABLE]
    lo, hi = PAPER_LOSS_RANGE
    where = (row.max_s - row.min_s - min(spreads)) / (max(spreads) - min(spreads))
    return round((lo + (hi - lo) * where) * 2000) / 2000


def _paper_link(row: PaperRow) -> Link:
    # The table's figures are round trips; each direction gets half of each.
    return Link(
        delay=JitterDelay(row.min_s / 2, row.mean_s / 2, row.max_s / 2),
        loss=Bernoulli(paper_loss_rate(row)),
    )


def _builtin_profiles() -> dict[str, Profile]:
    profiles: dict[str, Profile] = {}
    for row in PAPER_TABLE:
        link = _paper_link(row)
        profiles[row.profile_name] = Profile(
            row.profile_name,
            f"paper, cloud in {row.region.capitalize()}, {row.window}: round trip "
            f"min {row.min_s * 1e3:g} / mean {row.mean_s * 1e3:g} / max {row.max_s * 1e3:g} ms, "
            f"loss {paper_loss_rate(row) * 100:g} %",
            link,
            link,
        )
    evening = _paper_link(next(r for r in PAPER_TABLE if r.profile_name == "paper-beijing-17h"))
    lossy = replace(evening, loss=GilbertElliott.from_rate(0.05, 3.0))
    outage = replace(evening, outages=(Outage(20.0, 5.0),))
    slow = Link(delay=UniformDelay(0.035, 0.065))
    for profile in (
        Profile(
            "lossy",
            "paper-beijing-17h delays, 5 % bursty loss each way (Gilbert, mean burst 3)",
            lossy,
            lossy,
        ),
        Profile(
            "slow", "round trip 100 ms +- 30 ms (35-65 ms uniform each way), no loss", slow, slow
        ),
        Profile(
            "outage",
            "paper-beijing-17h, plus a 5 s blackout both ways starting 20 s after start",
            outage,
            outage,
        ),
        Profile("clean", "no delay, no loss: the relay only translates addresses", Link(), Link()),
    ):
        profiles[profile.name] = profile
    return profiles


#: Every built-in profile by name.
PROFILES: dict[str, Profile] = _builtin_profiles()


# --- profiles from TOML -------------------------------------------------------------

_LINK_KEYS = (
    "delay",
    "loss",
    "reorder",
    "duplicate",
    "outages",
    "periodic_outage",
    "preserve_order",
)
_PROFILE_KEYS = ("base", "description", "uplink", "downlink", *_LINK_KEYS)
# Each delay form is told apart by the one key only it has.
_DELAY_FORMS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # marker: (required keys, optional keys)
    "fixed_ms": (("fixed_ms",), ()),
    "low_ms": (("low_ms", "high_ms"), ()),
    "min_ms": (("min_ms", "mean_ms", "max_ms"), ("tail_quantile",)),
    "trace_ms": (("trace_ms",), ("replay",)),
    "trace_file": (("trace_file",), ("replay",)),
}


class _Reader:
    """Type- and range-checked reads from one TOML file; every error names file and key."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, key: str, problem: str) -> NoReturn:
        raise ConfigError(self.path, key, problem)

    def table(self, value: object, key: str) -> dict[str, object]:
        if not isinstance(value, dict):
            self.fail(key, f"must be a table, got {type(value).__name__}")
        return value

    def keys(
        self,
        table: dict[str, object],
        key: str,
        required: tuple[str, ...],
        optional: tuple[str, ...] = (),
    ) -> None:
        allowed = required + optional
        for name in table:
            if name not in allowed:
                self.fail(_join(key, name), f"unknown key; allowed here: {', '.join(allowed)}")
        for name in required:
            if name not in table:
                self.fail(key, f"missing key {name!r}")

    def number(
        self,
        value: object,
        key: str,
        *,
        lo: float = 0.0,
        hi: float = math.inf,
        lo_open: bool = False,
        hi_open: bool = False,
    ) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(key, f"must be a number, got {type(value).__name__}")
        number = float(value)
        above = number > lo if lo_open else number >= lo
        below = number < hi if hi_open else number <= hi
        if not (math.isfinite(number) and above and below):
            interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
            self.fail(key, f"must be in {interval}, got {value!r}")
        return number

    def ms(self, table: dict[str, object], name: str, key: str) -> float:
        """A delay in ms, returned in seconds."""
        return self.number(table[name], _join(key, name)) / 1000

    def fraction(self, table: dict[str, object], name: str, key: str) -> float:
        return self.number(table[name], _join(key, name), hi=1.0)

    def seconds(self, table: dict[str, object], name: str, key: str) -> float:
        return self.number(table[name], _join(key, name))

    def boolean(self, value: object, key: str) -> bool:
        if not isinstance(value, bool):
            self.fail(key, f"must be true or false, got {value!r}")
        return value

    def build(self, key: str, make: Callable[..., _T], *args: object, **kwargs: object) -> _T:
        # The dataclasses check relations between fields (min < mean < max, ...);
        # re-raise their message under the key of the offending table.
        try:
            return make(*args, **kwargs)
        except ValueError as err:
            self.fail(key, str(err))


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def _read_delay(r: _Reader, value: object, key: str) -> Delay:
    table = r.table(value, key)
    markers = [m for m in _DELAY_FORMS if m in table]
    if len(markers) != 1:
        forms = "; ".join(" + ".join(req) for req, _ in _DELAY_FORMS.values())
        r.fail(key, f"give exactly one form of delay: {forms}")
    r.keys(table, key, *_DELAY_FORMS[markers[0]])
    if "fixed_ms" in table:
        return FixedDelay(r.ms(table, "fixed_ms", key))
    if "low_ms" in table:
        return r.build(key, UniformDelay, r.ms(table, "low_ms", key), r.ms(table, "high_ms", key))
    if "min_ms" in table:
        figures = [r.ms(table, name, key) for name in ("min_ms", "mean_ms", "max_ms")]
        tail = TAIL_QUANTILE
        if "tail_quantile" in table:
            tail = r.number(
                table["tail_quantile"],
                _join(key, "tail_quantile"),
                lo=0.5,
                hi=1.0,
                lo_open=True,
                hi_open=True,
            )
        return r.build(key, JitterDelay, *figures, tail)
    replay = r.boolean(table["replay"], _join(key, "replay")) if "replay" in table else False
    if "trace_ms" in table:
        trace = table["trace_ms"]
        where = _join(key, "trace_ms")
        if not isinstance(trace, list) or not trace:
            r.fail(where, "must be a non-empty array of delays in ms")
        delays = [r.number(v, f"{where}[{i}]") / 1000 for i, v in enumerate(trace)]
        return TraceDelay(tuple(delays), replay)
    return TraceDelay(_read_trace_file(r, table["trace_file"], _join(key, "trace_file")), replay)


def _read_trace_file(r: _Reader, value: object, key: str) -> tuple[float, ...]:
    if not isinstance(value, str):
        r.fail(key, f"must be a path string, got {type(value).__name__}")
    # Relative to the profile file, as every path in this project's TOML files.
    path = r.path.parent / value
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as err:
        r.fail(key, f"cannot read {path}: {err.strerror}")
    delays = []
    for number, line in enumerate(lines, start=1):
        text = line.partition("#")[0].strip()
        if not text:
            continue
        try:
            delay_ms = float(text)
        except ValueError:
            r.fail(key, f"{path}:{number}: expected one delay in ms per line, got {text!r}")
        if not (math.isfinite(delay_ms) and delay_ms >= 0.0):
            r.fail(key, f"{path}:{number}: delay must be >= 0 ms, got {text!r}")
        delays.append(delay_ms / 1000)
    if not delays:
        r.fail(key, f"{path} holds no delays")
    return tuple(delays)


def _read_loss(r: _Reader, value: object, key: str) -> Loss:
    table = r.table(value, key)
    if "p_good_bad" in table or "p_bad_good" in table:
        r.keys(table, key, ("p_good_bad", "p_bad_good"), ("loss_good", "loss_bad"))
        figures = {name: r.fraction(table, name, key) for name in table}
        return r.build(key, GilbertElliott, **figures)
    r.keys(table, key, ("rate",), ("mean_burst",))
    if "mean_burst" not in table:
        return Bernoulli(r.fraction(table, "rate", key))
    rate = r.number(table["rate"], _join(key, "rate"), hi=1.0, hi_open=True)
    burst = r.number(table["mean_burst"], _join(key, "mean_burst"), lo=1.0)
    return r.build(key, GilbertElliott.from_rate, rate, burst)


def _read_outages(r: _Reader, value: object, key: str) -> tuple[Outage, ...]:
    if not isinstance(value, list):
        r.fail(key, "must be an array of tables { start_s = ..., length_s = ... }")
    outages = []
    for i, item in enumerate(value):
        where = f"{key}[{i}]"
        table = r.table(item, where)
        r.keys(table, where, ("start_s", "length_s"))
        outages.append(
            Outage(r.seconds(table, "start_s", where), r.seconds(table, "length_s", where))
        )
    return tuple(outages)


def _read_periodic(r: _Reader, value: object, key: str) -> PeriodicOutage:
    table = r.table(value, key)
    r.keys(table, key, ("period_s", "length_s"), ("first_s",))
    period = r.number(table["period_s"], _join(key, "period_s"), lo_open=True)
    length = r.seconds(table, "length_s", key)
    first = r.seconds(table, "first_s", key) if "first_s" in table else 0.0
    return r.build(key, PeriodicOutage, period, length, first)


def _read_reorder(r: _Reader, value: object, key: str) -> Reorder:
    table = r.table(value, key)
    r.keys(table, key, ("fraction", "extra_ms"))
    return Reorder(r.fraction(table, "fraction", key), r.ms(table, "extra_ms", key))


def _read_link(r: _Reader, link: Link, table: dict[str, object], key: str) -> Link:
    """``link`` with the keys of ``table`` that describe a direction replaced."""

    def has(name: str) -> bool:
        return name in table

    return Link(
        delay=_read_delay(r, table["delay"], _join(key, "delay")) if has("delay") else link.delay,
        loss=_read_loss(r, table["loss"], _join(key, "loss")) if has("loss") else link.loss,
        reorder=(
            _read_reorder(r, table["reorder"], _join(key, "reorder"))
            if has("reorder")
            else link.reorder
        ),
        duplicate=r.fraction(table, "duplicate", key) if has("duplicate") else link.duplicate,
        outages=(
            _read_outages(r, table["outages"], _join(key, "outages"))
            if has("outages")
            else link.outages
        ),
        periodic_outage=(
            _read_periodic(r, table["periodic_outage"], _join(key, "periodic_outage"))
            if has("periodic_outage")
            else link.periodic_outage
        ),
        preserve_order=(
            r.boolean(table["preserve_order"], _join(key, "preserve_order"))
            if has("preserve_order")
            else link.preserve_order
        ),
    )


def _read_profile(r: _Reader, name: str, value: object, known: dict[str, Profile]) -> Profile:
    key = f"profile.{name}"
    table = r.table(value, key)
    r.keys(table, key, (), _PROFILE_KEYS)
    base = Profile(name, "", Link(), Link())
    if "base" in table:
        base_name = table["base"]
        if not isinstance(base_name, str) or base_name not in known:
            r.fail(f"{key}.base", f"unknown profile {base_name!r}; known: {', '.join(known)}")
        base = known[base_name]
    description = table.get("description", base.description)
    if not isinstance(description, str):
        r.fail(f"{key}.description", "must be a string")
    # Keys directly in the profile's table apply to both directions, then the
    # direction's own table overrides them.
    links = {}
    for direction, base_link in (("uplink", base.uplink), ("downlink", base.downlink)):
        link = _read_link(r, base_link, table, key)
        if direction in table:
            where = f"{key}.{direction}"
            sub = r.table(table[direction], where)
            r.keys(sub, where, (), _LINK_KEYS)
            link = _read_link(r, link, sub, where)
        links[direction] = link
    return Profile(name, description, links["uplink"], links["downlink"])


def load_profiles(path: str | os.PathLike[str]) -> dict[str, Profile]:
    """Read the profiles a TOML file defines.

    Each ``[profile.NAME]`` table defines one profile (see ``docs/wan.md`` for
    the keys). ``base = "OTHER"`` starts it from a built-in profile or one
    defined earlier in the same file; keys directly in the table apply to both
    directions, keys in ``[profile.NAME.uplink]`` / ``[profile.NAME.downlink]``
    to one. Figures are one-way, in ms (``*_ms``) or s (``*_s``).

    Returns
    -------
    dict of str to Profile
        The file's profiles in file order.

    Raises
    ------
    ConfigError
        Naming the file, the dotted key and what is allowed.
    """
    r = _Reader(Path(path))
    try:
        with open(path, "rb") as handle:
            data = tomllib.load(handle)
    except OSError as err:
        r.fail("", f"cannot read: {err.strerror}")
    except tomllib.TOMLDecodeError as err:
        r.fail("", f"not valid TOML: {err}")
    r.keys(data, "", (), ("profile",))
    tables = r.table(data.get("profile", {}), "profile")
    if not tables:
        r.fail("", "defines no profile; add a [profile.NAME] table")
    known = dict(PROFILES)
    defined: dict[str, Profile] = {}
    for name, value in tables.items():
        defined[name] = known[name] = _read_profile(r, name, value, known)
    return defined


def load_profile(path: str | os.PathLike[str], name: str | None = None) -> Profile:
    """Read one profile from a TOML file: ``name``, or the file's only one.

    Raises
    ------
    ConfigError
        If the file is invalid, lacks ``name``, or holds several profiles and
        no ``name`` was given.
    """
    defined = load_profiles(path)
    if name is None:
        if len(defined) != 1:
            names = ", ".join(defined)
            raise ConfigError(path, "profile", f"holds {len(defined)} profiles; name one: {names}")
        return next(iter(defined.values()))
    if name not in defined:
        raise ConfigError(path, "profile", f"no profile {name!r}; defined: {', '.join(defined)}")
    return defined[name]


def get_profile(name: str, path: str | os.PathLike[str] | None = None) -> Profile:
    """The profile called ``name``: from the file if it defines one, else built in.

    Raises
    ------
    ConfigError
        If the file is invalid.
    ValueError
        If no profile has that name (the message lists the known ones).
    """
    profiles = dict(PROFILES)
    if path is not None:
        profiles.update(load_profiles(path))
    if name not in profiles:
        raise ValueError(f"unknown profile {name!r}; known: {', '.join(profiles)}")
    return profiles[name]
