"""Cloud-edge compensator (paper Section 3.2), a pure state machine on the edge.

Time alignment (fixed for the project)
--------------------------------------
At tick ``k`` the edge reads ``y(k)``, chooses and applies ``u(k)``, then sends
``Sample(k, u(k), y(k))``. The cloud answers with ``Control(k, values)`` whose
element ``i`` is meant for tick ``k + 1 + i`` (``k0 = k + 1``). All times are
integer nanoseconds on the edge's monotonic clock, passed in by the caller.

Policies (what element is applied at tick ``n``)
------------------------------------------------
``ALIGNED`` (default)
    Exact sample alignment: element ``n - (k + 1)``, i.e. the value the cloud
    computed for tick ``n``. Needs no clock and no delay estimate.
``PAPER``
    The paper's rule: ``tau = [t_delay / Ts]`` with ``t_delay`` = edge receive
    time minus the echoed edge send time (same clock, no sync), rounded to the
    nearest integer with halves rounded up (exact integer arithmetic). The
    paper's sequence starts at ``u(k|k)``, the value for the sample's own tick,
    and it picks ``u(k - t_delay + tau*Ts | k - t_delay)``: the value meant for
    the sample tick plus ``tau`` periods. Ours starts one tick later, so the
    same value is our element ``tau - 1``. For ``tau = 0`` the paper's choice
    is the value for the sample tick itself, which our edge had already decided
    before sending; the earliest value still in the future is element 0, so the
    index is ``max(tau - 1, 0)``. That element is used at the first tick after
    receipt; on later ticks without news the walk goes on (``+1`` per tick).
    It never leads ``ALIGNED``; it lags it by one tick when ``t_delay >= Ts``
    and the fraction of a period in ``t_delay / Ts`` is below one half (e.g.
    ``t_delay = 1.3 Ts``: paper element 0, aligned element 1), assuming the
    edge sends within the first half of its tick.
``OFF``
    No delay compensation: element 0 at the first tick after receipt, then the
    same walk through losses ("the actuator would use the predictive control
    sequence of the last period"). Note this is already one tick ahead of the
    paper's uncompensated run, whose element 0 was meant for the sample tick.

Whatever the policy, a sequence is used only if it answers a newer sample than
the sequence held (stale, duplicate and out-of-order ones are ignored and
counted), past its end the result is ``EXHAUSTED`` and when the cloud has been
silent longer than the silence limit (default: the held sequence's length times
``Ts``) the result is ``NONE``; in both cases the edge falls back to its local
controller. Every output goes through :meth:`ActuatorLimits.clamp`, the one
place where actuator limits are enforced; the edge passes its fallback
controller's output through the same method.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from common.protocol import Control, Mode, PolicyCode, Source


class CompensatorPolicy(enum.Enum):
    """Which element of the newest sequence is applied (see the module docstring)."""

    ALIGNED = "aligned"
    PAPER = "paper"
    OFF = "off"

    @property
    def code(self) -> PolicyCode:
        """The policy as the HELLO carries it to the cloud."""
        return PolicyCode[self.name]


@dataclass(frozen=True, slots=True)
class ActuatorLimits:
    """Limits of the actuator (the servo's gear angle, rad).

    Parameters
    ----------
    u_min, u_max
        Position limits, finite, ``u_min < u_max``.
    safe
        The command applied when there is no usable value (NaN, nothing
        received); inside ``[u_min, u_max]``.
    max_rate
        Largest change per second (rad/s), ``inf`` for no rate limit.
    """

    u_min: float
    u_max: float
    safe: float
    max_rate: float = math.inf

    def __post_init__(self) -> None:
        if not (math.isfinite(self.u_min) and math.isfinite(self.u_max)):
            raise ValueError("actuator limits must be finite")
        if not self.u_min < self.u_max:
            raise ValueError(f"u_min {self.u_min} must be below u_max {self.u_max}")
        if not self.u_min <= self.safe <= self.u_max:
            raise ValueError(f"safe value {self.safe} outside [{self.u_min}, {self.u_max}]")
        if not self.max_rate > 0:  # also refuses NaN
            raise ValueError(f"max_rate {self.max_rate} must be positive")

    def clamp(self, u: float, previous: float | None = None, dt_s: float | None = None) -> float:
        """Return the command that may be written to the actuator.

        NaN becomes :attr:`safe` (an infinity is clamped like any large value).
        With ``previous`` (the command applied last) and ``dt_s`` given, the
        change is first limited to ``max_rate * dt_s``; the position limits are
        applied last so they hold whatever ``previous`` was.
        """
        # Comparisons rather than min/max calls: up to two clamps a tick. Equal to
        # min(max(u, lo), hi) for every float, signed zeros and a NaN bound included.
        if math.isnan(u):
            u = self.safe
        if previous is not None and dt_s is not None and math.isfinite(previous):
            step = self.max_rate * dt_s
            if u < previous - step:
                u = previous - step
            elif u > previous + step:
                u = previous + step
        if u < self.u_min:
            return self.u_min
        if u > self.u_max:
            return self.u_max
        return u


class OfferStatus(enum.Enum):
    """What :meth:`Compensator.offer` did with a control sequence."""

    ACCEPTED = "accepted"  # newer than the held one: it is now the newest
    STALE = "stale"  # answers an older sample than the held one (reordered)
    DUPLICATE = "duplicate"  # answers the same sample as the held one
    INVALID = "invalid"  # impossible stamps: echo from the future, unsent sample


@dataclass(frozen=True, slots=True)
class OfferResult:
    """Outcome of offering one control sequence.

    ``delay_ns`` (edge receive minus echoed edge send) and the paper's ``tau``
    are measured for every valid offer, ignored ones included; ``None`` when
    the offer is ``INVALID``.
    """

    status: OfferStatus
    delay_ns: int | None
    tau: int | None


@dataclass(frozen=True, slots=True)
class Choice:
    """The compensator's decision for one tick.

    Attributes
    ----------
    k
        The tick.
    u
        The command to apply, already clamped. For ``EXHAUSTED`` and ``NONE``
        it is the safe value: the edge's fallback controller normally replaces
        it (and must clamp its own output with the same limits).
    source
        ``FRESH`` (first use of a sequence received since the last tick),
        ``CONTINUED`` (walking along it through losses), ``EXHAUSTED`` (past
        its end) or ``NONE`` (nothing received yet, or the cloud is silent).
    index
        Element of the held sequence used, or that would be needed when
        ``EXHAUSTED``/silent; ``None`` if no sequence is held.
    tau
        The paper's delay unit of the held sequence (reported for every policy).
    delay_ns
        Total delay of the held sequence on the edge's clock.
    age_ticks
        ``k`` minus the sample index the held sequence answers (1 at best).
    mode
        The held sequence's mode.
    silent
        The cloud has been silent longer than the silence limit.
    clamped
        ``u`` differs from the value taken from the sequence.
    """

    k: int
    u: float
    source: Source
    index: int | None
    tau: int | None
    delay_ns: int | None
    age_ticks: int | None
    mode: Mode | None
    silent: bool
    clamped: bool


@dataclass(frozen=True, slots=True)
class CompensatorCounters:
    """Cumulative counts since the compensator was created."""

    fresh: int = 0  # ticks served by a newly received sequence
    continued: int = 0  # ticks served by walking along the held sequence
    exhausted: int = 0  # ticks past the end of the held sequence
    silent: int = 0  # ticks refused because the cloud was silent too long
    stale_ignored: int = 0  # offers ignored as stale or duplicate
    invalid_ignored: int = 0  # offers ignored for impossible stamps
    superseded: int = 0  # accepted sequences replaced before their first use
    losses: int = 0  # ticks without a fresh sequence (once one was received)


@dataclass(frozen=True, slots=True)
class _Held:
    control: Control
    received_ns: int
    delay_ns: int
    tau: int


def delay_unit(delay_ns: int, sample_period_ns: int) -> int:
    """The paper's ``tau = [t_delay / Ts]``: nearest integer, halves rounded up.

    Integer arithmetic, so ``delay = 1.5 Ts`` gives exactly 2 (``round`` would
    give banker's rounding on an inexact float).
    """
    return (2 * delay_ns + sample_period_ns) // (2 * sample_period_ns)


class Compensator:
    """Picks the applied input from the newest control sequence.

    Parameters
    ----------
    sample_period_ns
        Ts in nanoseconds.
    limits
        Actuator limits every output is clamped to.
    policy
        Element selection rule (default ``ALIGNED``).
    silence_limit_ns
        Cloud silence (time since the held sequence was received) beyond which
        :meth:`choose` reports ``NONE``; ``None`` means the held sequence's
        length times Ts.

    Notes
    -----
    ``now_ns`` is the edge's monotonic clock in integer nanoseconds and must
    not go backwards across calls; ticks passed to :meth:`choose` must
    increase. Breaking either is a caller bug and raises :class:`ValueError`.
    """

    def __init__(
        self,
        sample_period_ns: int,
        limits: ActuatorLimits,
        policy: CompensatorPolicy = CompensatorPolicy.ALIGNED,
        silence_limit_ns: int | None = None,
    ) -> None:
        if sample_period_ns <= 0:
            raise ValueError(f"sample period must be positive, got {sample_period_ns} ns")
        if silence_limit_ns is not None and silence_limit_ns <= 0:
            raise ValueError(f"silence limit must be positive, got {silence_limit_ns} ns")
        self.sample_period_ns = sample_period_ns
        self._period_s = sample_period_ns / 1e9
        self.limits = limits
        self.policy = policy
        self.silence_limit_ns = silence_limit_ns
        self._held: _Held | None = None
        self._unused = False  # the held sequence has not been used at a tick yet
        self._first_tick = 0  # tick of the held sequence's first use
        self._first_index = 0  # element used at that tick (PAPER and OFF walk from it)
        self._last_k: int | None = None
        self._last_now: int | None = None
        self._counts = dict.fromkeys(CompensatorCounters.__dataclass_fields__, 0)

    @property
    def counters(self) -> CompensatorCounters:
        """A snapshot of the counters."""
        return CompensatorCounters(**self._counts)

    @property
    def losses(self) -> int:
        """:attr:`CompensatorCounters.losses` without the snapshot (read every tick)."""
        return self._counts["losses"]

    @property
    def held(self) -> Control | None:
        """The newest accepted sequence, if any."""
        return None if self._held is None else self._held.control

    def _advance_clock(self, now_ns: int) -> None:
        if self._last_now is not None and now_ns < self._last_now:
            raise ValueError(f"clock went backwards: {now_ns} < {self._last_now} ns")
        self._last_now = now_ns

    def offer(self, control: Control, now_ns: int) -> OfferResult:
        """Offer a received (authenticated, decoded) control sequence.

        It becomes the held sequence only if it answers a newer sample than the
        held one. One answering a sample not sent yet, or echoing a send time
        later than ``now_ns``, cannot be genuine and is ignored as ``INVALID``.
        """
        self._advance_clock(now_ns)
        delay_ns = now_ns - control.t_edge_send_ns
        if delay_ns < 0 or (self._last_k is not None and control.k > self._last_k):
            self._counts["invalid_ignored"] += 1
            return OfferResult(OfferStatus.INVALID, None, None)
        tau = delay_unit(delay_ns, self.sample_period_ns)
        if self._held is not None and control.k <= self._held.control.k:
            self._counts["stale_ignored"] += 1
            duplicate = control.k == self._held.control.k
            return OfferResult(
                OfferStatus.DUPLICATE if duplicate else OfferStatus.STALE, delay_ns, tau
            )
        if self._unused:
            self._counts["superseded"] += 1
        self._held = _Held(control, now_ns, delay_ns, tau)
        self._unused = True
        return OfferResult(OfferStatus.ACCEPTED, delay_ns, tau)

    def silence_ns(self, now_ns: int) -> int | None:
        """Time since the held sequence was received, ``None`` if none ever was."""
        return None if self._held is None else now_ns - self._held.received_ns

    def is_silent(self, now_ns: int) -> bool:
        """Whether the cloud has been silent longer than the limit (or never spoke)."""
        if self._held is None:
            return True
        limit = self.silence_limit_ns
        if limit is None:
            limit = len(self._held.control.values) * self.sample_period_ns
        return now_ns - self._held.received_ns > limit

    def _element_index(self, k: int, held: _Held, fresh: bool) -> int:
        if self.policy is CompensatorPolicy.ALIGNED:
            return k - (held.control.k + 1)
        if fresh:
            self._first_tick = k
            paper = max(held.tau - 1, 0)
            self._first_index = paper if self.policy is CompensatorPolicy.PAPER else 0
        return self._first_index + (k - self._first_tick)

    def choose(self, k: int, now_ns: int, previous_u: float | None = None) -> Choice:
        """Decide the input for tick ``k``.

        Parameters
        ----------
        k
            The tick, strictly increasing across calls.
        now_ns
            Edge monotonic clock.
        previous_u
            The command actually applied at the previous tick, whatever
            produced it; enables the rate limit of :class:`ActuatorLimits`.
        """
        if self._last_k is not None and k <= self._last_k:
            raise ValueError(f"tick {k} does not follow tick {self._last_k}")
        self._advance_clock(now_ns)
        self._last_k = k
        held = self._held
        if held is not None and held.control.k >= k:
            # Offered before the first tick and answering a sample not sent yet.
            self._counts["invalid_ignored"] += 1
            self._held = held = None
            self._unused = False
        fresh = self._unused
        self._unused = False
        limits = self.limits
        if held is None:
            safe = limits.clamp(limits.safe, previous_u, self._period_s)
            return Choice(k, safe, Source.NONE, None, None, None, None, None, True, False)
        counts = self._counts
        if not fresh:
            counts["losses"] += 1

        index = self._element_index(k, held, fresh)
        values = held.control.values
        silent = self.is_silent(now_ns)
        if silent or index >= len(values):
            if silent:
                counts["silent"] += 1
                source = Source.NONE
            else:
                counts["exhausted"] += 1
                source = Source.EXHAUSTED
            u, clamped = limits.clamp(limits.safe, previous_u, self._period_s), False
        else:
            if fresh:
                counts["fresh"] += 1
                source = Source.FRESH
            else:
                counts["continued"] += 1
                source = Source.CONTINUED
            raw = values[index]
            u = limits.clamp(raw, previous_u, self._period_s)
            clamped = u != raw
        return Choice(
            k,
            u,
            source,
            index,
            held.tau,
            held.delay_ns,
            k - held.control.k,
            held.control.mode,
            silent,
            clamped,
        )
