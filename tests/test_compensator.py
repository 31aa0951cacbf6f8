"""The cloud-edge compensator: policies, ordering, walking, exhaustion, limits, silence.

Times are integer nanoseconds. Tick n starts at ``n * TS``; the edge sends the
sample of tick k ``SEND_AFTER`` later (after the drive round trip). Unless a test
says otherwise, element i of a sequence answering sample k holds ``k + 1 + i``,
the tick it is meant for, so ``u`` tells which tick's value was applied.
"""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.compensator import (
    ActuatorLimits,
    Compensator,
    CompensatorPolicy,
    OfferStatus,
    delay_unit,
)
from common.protocol import Control, Mode, Source

MS = 1_000_000
TS = 20 * MS
SEND_AFTER = 1 * MS
WIDE = ActuatorLimits(u_min=-1e6, u_max=1e6, safe=0.0)


def sent(k: int) -> int:
    return k * TS + SEND_AFTER


def tick(n: int) -> int:
    return n * TS


def seq(k: int, n_values: int = 10, mode: Mode = Mode.DDPC) -> Control:
    """A sequence answering sample k whose element i is k + 1 + i."""
    return Control(
        k=k,
        t_edge_send_ns=sent(k),
        t_cloud_recv_ns=5,
        t_cloud_send_ns=6,
        mode=mode,
        late=False,
        reference=0.2,
        values=tuple(float(k + 1 + i) for i in range(n_values)),
    )


def make(
    policy: CompensatorPolicy = CompensatorPolicy.ALIGNED,
    limits: ActuatorLimits = WIDE,
    silence_limit_ns: int | None = None,
) -> Compensator:
    return Compensator(TS, limits, policy, silence_limit_ns)


def run_to(comp: Compensator, first: int, last: int) -> None:
    """Tick through first..last without news."""
    for n in range(first, last + 1):
        comp.choose(n, tick(n))


# --- the paper's delay unit -----------------------------------------------------------


@pytest.mark.parametrize(
    ("delay_ms", "tau"),
    [
        (0, 0),
        (9.999999, 0),
        (10, 1),  # exactly half a period rounds up
        (19, 1),
        (20, 1),  # an integer is kept
        (29.999999, 1),
        (30, 2),
        (50, 3),
        (70, 4),  # the paper's worst measured delay
    ],
)
def test_delay_unit_rounds_to_nearest_with_halves_up(delay_ms: float, tau: int) -> None:
    assert delay_unit(round(delay_ms * MS), TS) == tau


# --- which element each policy applies ---------------------------------------------------

# (policy, delay after the send in ms, expected element index at the first tick after receipt)
# Sample k = 100 is sent at tick(100) + 1 ms, so the first tick after receipt is 101 for
# delays below 19 ms, 102 below 39 ms, 103 below 59 ms.
ELEMENT_CASES = [
    (CompensatorPolicy.ALIGNED, 6, 0),
    (CompensatorPolicy.ALIGNED, 18, 0),
    (CompensatorPolicy.ALIGNED, 23, 1),
    (CompensatorPolicy.ALIGNED, 35, 1),
    (CompensatorPolicy.ALIGNED, 45, 2),
    # PAPER: index max(tau - 1, 0), the value meant for tick k + tau.
    (CompensatorPolicy.PAPER, 6, 0),  # tau 0: the value for tick k was already applied
    (CompensatorPolicy.PAPER, 18, 0),  # tau 1
    (CompensatorPolicy.PAPER, 23, 0),  # tau 1: one tick behind ALIGNED
    (CompensatorPolicy.PAPER, 35, 1),  # tau 2
    (CompensatorPolicy.PAPER, 45, 1),  # tau 2: one behind
    (CompensatorPolicy.PAPER, 55, 2),  # tau 3
    (CompensatorPolicy.PAPER, 210, 10),  # tau 11 > N = 10: exhausted at once
    (CompensatorPolicy.OFF, 6, 0),
    (CompensatorPolicy.OFF, 45, 0),
    (CompensatorPolicy.OFF, 210, 0),
]


@pytest.mark.parametrize(("policy", "delay_ms", "index"), ELEMENT_CASES)
def test_element_at_first_tick_after_receipt_then_walk(
    policy: CompensatorPolicy, delay_ms: int, index: int
) -> None:
    comp = make(policy)
    received = sent(100) + delay_ms * MS
    first = received // TS + 1
    run_to(comp, 100, first - 1)  # ticks before the answer arrives
    result = comp.offer(seq(100), received)
    assert result.status is OfferStatus.ACCEPTED
    assert result.delay_ns == delay_ms * MS
    assert result.tau == delay_unit(delay_ms * MS, TS)
    for walked in range(3):
        choice = comp.choose(first + walked, tick(first + walked))
        assert choice.index == index + walked
        assert choice.tau == result.tau
        assert choice.delay_ns == delay_ms * MS
        if index + walked < 10:
            assert choice.source is (Source.FRESH if walked == 0 else Source.CONTINUED)
            assert choice.u == seq(100).values[index + walked]
        else:
            assert choice.source is Source.EXHAUSTED


@pytest.mark.parametrize("tau", [1, 2, 3, 4])
def test_paper_tau_is_the_value_meant_for_sample_tick_plus_tau(tau: int) -> None:
    """Pins the index convention: paper's tau-th element is our element tau - 1."""
    comp = make(CompensatorPolicy.PAPER)
    delay = tau * TS  # exact multiple: tau is unambiguous
    n = (sent(100) + delay) // TS + 1
    run_to(comp, 100, n - 1)
    comp.offer(seq(100), sent(100) + delay)
    choice = comp.choose(n, tick(n))
    assert choice.tau == tau
    assert choice.index == tau - 1
    assert choice.u == 100 + tau  # element i holds its tick, k + 1 + i


def test_aligned_applies_the_value_for_the_current_tick_whatever_the_delay() -> None:
    comp = make()
    run_to(comp, 100, 104)
    comp.offer(seq(100), tick(104) + 3 * MS)  # 4 ticks late
    for n in range(105, 111):
        assert comp.choose(n, tick(n)).u == n


# --- ordering: stale, duplicate, out of order ------------------------------------------


@pytest.mark.parametrize("policy", list(CompensatorPolicy))
def test_a_sequence_arriving_after_a_newer_one_is_ignored(policy: CompensatorPolicy) -> None:
    comp = make(policy)
    comp.choose(100, tick(100))
    comp.choose(101, tick(101))
    assert comp.offer(seq(101), tick(101) + 8 * MS).status is OfferStatus.ACCEPTED
    late = comp.offer(seq(100, mode=Mode.PID), tick(101) + 9 * MS)  # overtaken on the way
    assert late.status is OfferStatus.STALE
    assert late.delay_ns == tick(101) + 9 * MS - sent(100)  # measured even when ignored
    assert comp.held == seq(101)
    choice = comp.choose(102, tick(102))
    assert choice.source is Source.FRESH
    assert choice.mode is Mode.DDPC  # from sequence 101, not the PID one
    assert choice.age_ticks == 1
    assert comp.counters.stale_ignored == 1


def test_duplicate_is_ignored_and_does_not_restart_the_walk() -> None:
    comp = make(CompensatorPolicy.OFF)
    comp.choose(100, tick(100))
    comp.offer(seq(100), sent(100) + 5 * MS)
    assert comp.choose(101, tick(101)).index == 0
    dup = comp.offer(seq(100), tick(101) + 5 * MS)
    assert dup.status is OfferStatus.DUPLICATE
    choice = comp.choose(102, tick(102))
    assert (choice.index, choice.source) == (1, Source.CONTINUED)
    assert comp.counters.stale_ignored == 1


def test_reordered_burst_keeps_only_the_newest() -> None:
    comp = make()
    run_to(comp, 100, 105)
    now = tick(105) + 2 * MS
    statuses = [comp.offer(seq(k), now).status for k in (103, 101, 105, 104, 105, 102)]
    assert statuses == [
        OfferStatus.ACCEPTED,
        OfferStatus.STALE,
        OfferStatus.ACCEPTED,
        OfferStatus.STALE,
        OfferStatus.DUPLICATE,
        OfferStatus.STALE,
    ]
    assert comp.counters.superseded == 1  # 103 never reached a tick
    assert comp.choose(106, tick(106)).u == 106


# --- walking through losses and exhaustion ------------------------------------------------


@pytest.mark.parametrize("policy", list(CompensatorPolicy))
def test_walks_through_losses_then_exhausts_then_recovers(policy: CompensatorPolicy) -> None:
    limits = ActuatorLimits(u_min=-1e6, u_max=1e6, safe=-7.0)
    comp = make(policy, limits, silence_limit_ns=10 * TS)  # silence out of the way
    comp.choose(100, tick(100))
    comp.offer(seq(100, n_values=3), sent(100) + 5 * MS)
    sources = [comp.choose(n, tick(n)).source for n in range(101, 106)]
    assert sources == [
        Source.FRESH,
        Source.CONTINUED,
        Source.CONTINUED,
        Source.EXHAUSTED,
        Source.EXHAUSTED,
    ]
    exhausted = comp.choose(106, tick(106))
    assert (exhausted.u, exhausted.index) == (-7.0, 5)
    comp.offer(seq(106, n_values=3), tick(106) + 5 * MS)
    back = comp.choose(107, tick(107))
    assert (back.source, back.u) == (Source.FRESH, 107.0)
    counts = comp.counters
    assert (counts.fresh, counts.continued, counts.exhausted, counts.losses) == (2, 2, 3, 5)


def test_losses_count_ticks_without_a_fresh_sequence_once_one_arrived() -> None:
    comp = make()
    run_to(comp, 1, 5)  # nothing yet: start-up, not losses
    assert comp.counters.losses == 0
    comp.offer(seq(5), sent(5) + 5 * MS)
    comp.choose(6, tick(6))
    run_to(comp, 7, 9)
    assert comp.counters.losses == 3


def test_before_any_sequence_the_safe_value_is_held() -> None:
    comp = make(limits=ActuatorLimits(u_min=-1.0, u_max=1.0, safe=0.25))
    choice = comp.choose(1, tick(1))
    assert (choice.source, choice.u, choice.index, choice.mode) == (Source.NONE, 0.25, None, None)
    assert choice.silent


# --- limits --------------------------------------------------------------------------------

LIMITS = ActuatorLimits(u_min=-0.5, u_max=0.8, safe=0.1, max_rate=10.0)


@pytest.mark.parametrize(
    ("u", "previous", "dt", "out"),
    [
        (0.3, None, None, 0.3),
        (0.9, None, None, 0.8),
        (-0.6, None, None, -0.5),
        (math.nan, None, None, 0.1),  # NaN maps to the safe value, not to a bound
        (math.inf, None, None, 0.8),
        (-math.inf, None, None, -0.5),
        (0.6, 0.0, 0.02, 0.2),  # 10 rad/s over 20 ms: at most 0.2 per tick
        (-0.6, 0.0, 0.02, -0.2),
        (0.1, 0.0, 0.02, 0.1),
        (0.0, 0.79, 1.0, 0.0),  # a long step is within the rate limit
        (0.8, 5.0, 0.02, 0.8),  # previous outside the limits: the position limit still holds
        (math.nan, 0.0, 0.02, 0.1),
        (0.7, math.nan, 0.02, 0.7),  # an unusable previous value disables the rate limit
        (0.3, 0.0, None, 0.3),  # rate limit needs both previous and dt
    ],
)
def test_clamp(u: float, previous: float | None, dt: float | None, out: float) -> None:
    assert LIMITS.clamp(u, previous, dt) == pytest.approx(out)


def _clamp_by_min_max(
    limits: ActuatorLimits, u: float, previous: float | None, dt: float | None
) -> float:
    """The clamp as min/max calls: what ActuatorLimits.clamp's comparisons must equal."""
    if math.isnan(u):
        u = limits.safe
    if previous is not None and dt is not None and math.isfinite(previous):
        step = limits.max_rate * dt
        u = min(max(u, previous - step), previous + step)
    return min(max(u, limits.u_min), limits.u_max)


@settings(max_examples=500, deadline=None)
@given(
    st.floats(),
    st.none() | st.floats(),
    st.none() | st.floats(min_value=0.0),
    st.sampled_from([LIMITS, ActuatorLimits(-0.0, 1.0, 0.0), ActuatorLimits(-1.0, 0.0, -0.0)]),
)
def test_clamp_equals_min_max_bit_for_bit(
    u: float, previous: float | None, dt: float | None, limits: ActuatorLimits
) -> None:
    # Signed zeros, infinities, NaN and an infinite or NaN rate step (inf * 0) included.
    for lim in (limits, ActuatorLimits(limits.u_min, limits.u_max, limits.safe)):
        got, want = lim.clamp(u, previous, dt), _clamp_by_min_max(lim, u, previous, dt)
        assert struct.pack("<d", got) == struct.pack("<d", want), (got, want)


@pytest.mark.parametrize(
    ("u_min", "u_max", "safe", "max_rate"),
    [
        (1.0, 1.0, 1.0, 1.0),
        (1.0, -1.0, 0.0, 1.0),
        (-1.0, 1.0, 2.0, 1.0),
        (-math.inf, 1.0, 0.0, 1.0),
        (-1.0, 1.0, 0.0, 0.0),
        (-1.0, 1.0, 0.0, math.nan),
    ],
)
def test_bad_limits_are_a_caller_bug(
    u_min: float, u_max: float, safe: float, max_rate: float
) -> None:
    with pytest.raises(ValueError):
        ActuatorLimits(u_min, u_max, safe, max_rate)


def test_compensator_output_is_clamped_and_nan_becomes_safe() -> None:
    comp = make(limits=ActuatorLimits(u_min=-0.5, u_max=0.5, safe=0.05))
    comp.choose(100, tick(100))
    values = (0.9, math.nan, -3.0, 0.2)
    control = Control(100, sent(100), 0, 0, Mode.DDPC, False, 0.2, values)
    comp.offer(control, sent(100) + 5 * MS)
    choices = [comp.choose(n, tick(n)) for n in range(101, 105)]
    assert [c.u for c in choices] == [0.5, 0.05, -0.5, 0.2]
    assert [c.clamped for c in choices] == [True, True, True, False]


def test_rate_limit_uses_the_previously_applied_command() -> None:
    limits = ActuatorLimits(u_min=-1.0, u_max=1.0, safe=0.0, max_rate=5.0)
    comp = make(limits=limits)
    comp.choose(100, tick(100))
    control = Control(100, sent(100), 0, 0, Mode.DDPC, False, 0.2, (1.0, 1.0))
    comp.offer(control, sent(100) + 5 * MS)
    choice = comp.choose(101, tick(101), previous_u=0.3)
    assert choice.u == pytest.approx(0.4)  # 5 rad/s * 20 ms
    assert choice.clamped


# --- silence -------------------------------------------------------------------------------


def test_default_silence_limit_is_sequence_length_times_ts() -> None:
    comp = make(CompensatorPolicy.OFF)
    received = sent(100) + 5 * MS
    run_to(comp, 100, 100)
    comp.offer(seq(100, n_values=10), received)
    assert not comp.is_silent(received + 10 * TS)
    assert comp.is_silent(received + 10 * TS + 1)
    assert comp.silence_ns(received + 3) == 3
    run_to(comp, 101, 110)  # elements 0..9 within the limit
    assert comp.counters.silent == 0
    choice = comp.choose(111, tick(111))  # 10 Ts + 14 ms after receipt
    assert (choice.silent, choice.source, choice.u) == (True, Source.NONE, 0.0)
    assert comp.counters.silent == 1


def test_configured_silence_limit_overrides_the_default() -> None:
    comp = make(silence_limit_ns=3 * TS)
    comp.choose(100, tick(100))
    comp.offer(seq(100), sent(100) + 5 * MS)
    choices = [comp.choose(n, tick(n)) for n in range(101, 106)]
    assert [c.source for c in choices] == [
        Source.FRESH,
        Source.CONTINUED,
        Source.CONTINUED,
        Source.NONE,  # tick 104 is 3 Ts + 14 ms after receipt
        Source.NONE,
    ]
    assert [c.index for c in choices] == [0, 1, 2, 3, 4]  # silent, not exhausted
    assert [c.silent for c in choices] == [False, False, False, True, True]


def test_silent_before_anything_was_received() -> None:
    comp = make()
    assert comp.is_silent(0)
    assert comp.silence_ns(0) is None


# --- impossible input and caller bugs ---------------------------------------------------------


def test_echo_from_the_future_is_invalid() -> None:
    comp = make()
    comp.choose(100, tick(100))
    result = comp.offer(seq(100), sent(100) - 1)
    assert (result.status, result.delay_ns, result.tau) == (OfferStatus.INVALID, None, None)
    assert comp.held is None
    assert comp.counters.invalid_ignored == 1


def test_answer_to_a_sample_not_sent_yet_is_invalid() -> None:
    comp = make()
    comp.choose(100, tick(100))
    assert comp.offer(seq(101), tick(101) - 1).status is OfferStatus.INVALID
    assert comp.held is None


def test_answer_to_a_future_tick_offered_before_the_first_tick_is_dropped_at_the_tick() -> None:
    comp = make()
    assert comp.offer(seq(100), sent(100) + MS).status is OfferStatus.ACCEPTED
    choice = comp.choose(100, tick(100) + 2 * MS)
    assert choice.source is Source.NONE
    assert comp.held is None
    assert comp.counters.invalid_ignored == 1


def test_ticks_must_increase() -> None:
    comp = make()
    comp.choose(5, tick(5))
    with pytest.raises(ValueError):
        comp.choose(5, tick(6))


def test_clock_must_not_go_backwards() -> None:
    comp = make()
    comp.choose(5, tick(5))
    with pytest.raises(ValueError):
        comp.offer(seq(4), tick(5) - 1)


def test_skipped_tick_keeps_the_walk_on_schedule() -> None:
    comp = make(CompensatorPolicy.OFF)
    comp.choose(100, tick(100))
    comp.offer(seq(100), sent(100) + 5 * MS)
    assert comp.choose(101, tick(101)).index == 0
    assert comp.choose(103, tick(103)).index == 2  # tick 102 overran: its element is skipped
