"""Absolute-deadline tick schedule: no drift, late wake-ups skip, not bunch."""

import pytest

from edge_daemon.ticker import TickSchedule


def test_deadlines_do_not_accumulate_error() -> None:
    s = TickSchedule(0.02, start=1000.0)
    # 180,000 ticks = one hour at 50 Hz, each served 0.3 ms late.
    for _ in range(180_000):
        tick = s.wake(s.next_deadline + 0.0003)
        assert tick is not None
    assert tick.k == 179_999
    # Absolute: deadline is start + k*Ts, not a sum of 180,000 periods.
    assert tick.deadline == 1000.0 + 179_999 * 0.02
    assert tick.lateness == pytest.approx(0.0003, abs=1e-9)
    assert s.skipped == 0


def test_not_due_returns_none() -> None:
    s = TickSchedule(0.02, start=5.0)
    assert s.wake(4.999) is None
    first = s.wake(5.0)
    assert first is not None and first.k == 0 and first.lateness == 0.0
    assert s.wake(5.019) is None


def test_late_wake_skips_missed_ticks() -> None:
    s = TickSchedule(0.02, start=0.0)
    assert s.wake(0.0) is not None
    tick = s.wake(0.105)  # ticks 1..5 were due; serve 5, skip 1..4
    assert tick is not None
    assert (tick.k, tick.skipped) == (5, 4)
    assert tick.lateness == pytest.approx(0.005)
    assert s.skipped == 4
    nxt = s.wake(0.12)
    assert nxt is not None and nxt.k == 6 and nxt.skipped == 0


@pytest.mark.parametrize("period", [0.0, -0.02, float("nan"), float("inf")])
def test_bad_period_rejected(period: float) -> None:
    with pytest.raises(ValueError, match="period"):
        TickSchedule(period, start=0.0)
