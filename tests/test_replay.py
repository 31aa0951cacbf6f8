"""Replay window and send counter: table-driven cases plus a model check."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.defaults import REPLAY_WINDOW
from common.replay import COUNTER_MAX, EPOCH_MAX, ReplayWindow, SendCounter

W = 1024
TOP = COUNTER_MAX
E = 7 << 32  # a counter epoch, as a restarted sender would use

# (name, counters fed to accept() first, counter probed, expected verdict)
CASES: list[tuple[str, list[int], int, bool]] = [
    ("first counter", [], 1, True),
    ("zero is never valid", [], 0, False),
    ("zero after traffic", [5], 0, False),
    ("next in order", [1, 2, 3], 4, True),
    ("repeat of top", [1, 2, 3], 3, False),
    ("repeat inside window", [1, 2, 3], 2, False),
    ("reordered, unseen, inside window", [1, 3], 2, True),
    ("left edge (top - width + 1) unseen", [W + 10], 11, True),
    ("beyond left edge (top - width)", [W + 10], 10, False),
    ("far beyond left edge", [10 * W], 1, False),
    ("far right jump", [1], 1 + 10**12, True),
    ("old after far right jump", [1, 1 + 10**12], 2, False),
    ("inside window after far right jump", [1, 10**12], 10**12 - 5, True),
    ("jump of exactly the width", [5], 5 + W, True),
    ("slot reused after jump of width is fresh", [5, 5 + W], 5 + W - (W - 1), True),
    ("bit cleared by jump not resurrected", [100, 100 + 64], 100, False),
    # top = 1034 puts the window [11, 1034] across 17 words: a ring one word
    # short would clear word 0 on the way and accept 20 again.
    ("left edge survives an advance across the ring", [20, 1034], 20, False),
    ("word boundary 63/64", [63], 64, True),
    ("word boundary repeat", [63, 64], 63, False),
    ("new epoch is newer", [E - 2**31], E + 1, True),
    ("old epoch after new", [E + 1], E - 2**31, False),
    ("top of range accepted", [TOP - 5], TOP, True),
    ("top of range once", [TOP - 5, TOP], TOP, False),
    ("unseen below top of range", [TOP - 5, TOP], TOP - 3, True),
    ("left edge at top of range", [TOP], TOP - W + 1, True),
    ("beyond left edge at top of range", [TOP], TOP - W, False),
]


@pytest.mark.parametrize(("name", "history", "probe", "expected"), CASES, ids=[c[0] for c in CASES])
def test_window_table(name: str, history: list[int], probe: int, expected: bool) -> None:
    window = ReplayWindow(W)
    for counter in history:
        window.accept(counter)
    top_before = window.top
    assert window.check(probe) is expected
    assert window.check(probe) is expected, "check() must not change state"
    assert window.top == top_before
    assert window.accept(probe) is expected
    assert window.accept(probe) is False, "a counter is accepted at most once"
    assert window.top == (max(top_before, probe) if expected else top_before)


def test_check_does_not_record() -> None:
    window = ReplayWindow(W)
    assert window.check(10)
    assert window.top == 0
    assert window.accept(10)
    assert not window.check(10)


def test_default_width_is_the_configured_default() -> None:
    assert ReplayWindow().width == REPLAY_WINDOW >= 1024


@pytest.mark.parametrize("bad", [-1, COUNTER_MAX + 1])
def test_counter_outside_64_bits_is_our_bug(bad: int) -> None:
    window = ReplayWindow(W)
    window.accept(5)
    with pytest.raises(ValueError):
        window.check(bad)
    with pytest.raises(ValueError):
        window.accept(bad)


def test_width_must_be_positive() -> None:
    with pytest.raises(ValueError):
        ReplayWindow(0)


@settings(max_examples=300, deadline=None)
@given(
    width=st.integers(1, 300),
    data=st.data(),
)
def test_window_matches_model(width: int, data: st.DataObject) -> None:
    """Against a set model: accept iff 0 < c, unseen, and top - c < width.

    Counters come from a small range (a few widths) so that repeats, left-edge
    probes and advances across the whole ring are all frequent.
    """
    counters = data.draw(st.lists(st.integers(0, 4 * width + 130), min_size=1, max_size=300))
    window = ReplayWindow(width)
    seen: set[int] = set()
    top = 0
    for counter in counters:
        expected = counter > 0 and counter not in seen and top - counter < width
        assert window.check(counter) is expected
        assert window.accept(counter) is expected
        if expected:
            seen.add(counter)
            top = max(top, counter)
        assert window.top == top


def test_send_counter_starts_at_one_and_increases() -> None:
    counter = SendCounter(0)
    assert [counter.next() for _ in range(3)] == [1, 2, 3]
    assert counter.last == 3


def test_send_counter_epoch_is_the_high_32_bits() -> None:
    assert SendCounter(1_700_000_000).next() == (1_700_000_000 << 32) + 1


def test_restarted_sender_is_newer_for_the_old_window() -> None:
    before = SendCounter(1_700_000_000)
    window = ReplayWindow(W)
    for _ in range(5000):
        assert window.accept(before.next())
    after = SendCounter(1_700_000_001)  # restarted one second later
    assert window.accept(after.next())


def test_send_counter_never_wraps() -> None:
    counter = SendCounter(EPOCH_MAX)
    counter._last = COUNTER_MAX - 1  # fast-forward to the end of the range
    assert counter.next() == COUNTER_MAX
    with pytest.raises(OverflowError):
        counter.next()
    assert counter.last == COUNTER_MAX


@pytest.mark.parametrize("bad", [-1, EPOCH_MAX + 1])
def test_epoch_out_of_range(bad: int) -> None:
    with pytest.raises(ValueError):
        SendCounter(bad)
