"""Delay accounting from the four stamps of an exchange, and the offset filter.

Exchanges are built from "true" figures: the cloud clock reads the edge clock
plus ``OFFSET``; uplink, compute and downlink times are chosen per exchange.
"""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.delay import (
    BadStamps,
    DelayEstimator,
    DelayFigures,
    ExchangeStamps,
    StampProblem,
)
from common.protocol import Control, Mode

MS = 1_000_000
#: Cloud clock minus edge clock: the two monotonic clocks have unrelated epochs.
OFFSET = 123_456_789_012_345


def exchange(t0: int, up: int, cloud: int, down: int, offset: int = OFFSET) -> ExchangeStamps:
    t1 = t0 + up + offset
    t2 = t1 + cloud
    return ExchangeStamps(t0, t1, t2, t2 - offset + down)


def figures(estimator: DelayEstimator, stamps: ExchangeStamps) -> DelayFigures:
    result = estimator.update(stamps)
    assert isinstance(result, DelayFigures)
    return result


def test_figures_of_one_exchange() -> None:
    stamps = exchange(5_000 * MS, up=7 * MS, cloud=2 * MS, down=3 * MS)
    assert stamps.total_ns == 12 * MS
    assert stamps.cloud_ns == 2 * MS
    assert stamps.round_trip_ns == 10 * MS
    # Asymmetry of 4 ms biases the symmetric-path offset by half of it.
    assert stamps.offset_ns == OFFSET + 2 * MS


def test_symmetric_path_gives_the_exact_offset_and_shares() -> None:
    est = DelayEstimator()
    fig = figures(est, exchange(0, up=6 * MS, cloud=1 * MS, down=6 * MS))
    assert fig.offset_ns == fig.offset_est_ns == OFFSET
    assert (fig.uplink_ns, fig.downlink_ns) == (6 * MS, 6 * MS)
    assert fig.offset_bound_ns == 6 * MS


def test_offset_is_floored_to_a_nanosecond() -> None:
    stamps = exchange(0, up=3, cloud=0, down=0, offset=0)  # true split 3 / 0
    assert stamps.offset_ns == 1  # (3 + (-0)) // 2 with sum 3 -> 1


def test_from_control_takes_the_echoed_and_cloud_stamps() -> None:
    control = Control(7, 100, 200, 250, Mode.DDPC, False, 0.2, (0.0,))
    assert ExchangeStamps.from_control(control, 400) == ExchangeStamps(100, 200, 250, 400)


def test_min_round_trip_filter_recovers_the_offset_through_queueing() -> None:
    """Queueing on the uplink biases raw offsets; the fastest exchange does not."""
    est = DelayEstimator(window=8)
    queueing_ms = [30, 12, 0, 45, 20, 8]  # uplink queueing; the third exchange is clean
    results = [
        figures(est, exchange(i * 20 * MS, up=(5 + q) * MS, cloud=MS, down=5 * MS))
        for i, q in enumerate(queueing_ms)
    ]
    raw = [r.offset_ns - OFFSET for r in results]
    assert raw == [q * MS // 2 for q in queueing_ms]
    assert [r.offset_est_ns - OFFSET for r in results] == [15 * MS, 6 * MS, 0, 0, 0, 0]
    # With the exact offset, every later exchange's shares are its true ones.
    for q, r in zip(queueing_ms[2:], results[2:], strict=True):
        assert (r.uplink_ns, r.downlink_ns) == ((5 + q) * MS, 5 * MS)
    assert est.offset_ns == OFFSET


def test_best_exchange_leaves_the_window_so_drift_is_followed() -> None:
    est = DelayEstimator(window=4)
    figures(est, exchange(0, up=5 * MS, cloud=0, down=5 * MS))  # fastest, offset OFFSET
    later = OFFSET + 3 * MS  # the clocks drifted apart
    ests = [
        figures(est, exchange(i * MS, up=6 * MS, cloud=0, down=6 * MS, offset=later)).offset_est_ns
        for i in range(1, 6)
    ]
    assert ests == [OFFSET, OFFSET, OFFSET, later, later]


def test_ties_prefer_the_newer_exchange() -> None:
    est = DelayEstimator(window=8)
    figures(est, exchange(0, up=5 * MS, cloud=0, down=5 * MS))
    newer = OFFSET + MS
    fig = figures(est, exchange(MS, up=5 * MS, cloud=0, down=5 * MS, offset=newer))
    assert fig.offset_est_ns == newer


@pytest.mark.parametrize(
    ("clock_step", "uplink", "downlink"),
    [
        (-2 * MS, 0, 3 * MS),  # raw uplink share -2 ms: limited to 0
        (5 * MS, 3 * MS, 0),  # raw uplink share 5 ms > round trip: limited to it
    ],
)
def test_shares_are_limited_to_the_round_trip(clock_step: int, uplink: int, downlink: int) -> None:
    est = DelayEstimator()
    figures(est, exchange(0, up=MS, cloud=0, down=MS))  # fastest: estimate stays OFFSET
    # The cloud clock stepped: the estimate is now wrong by more than the round trip.
    fig = figures(est, exchange(MS, up=0, cloud=0, down=3 * MS, offset=OFFSET + clock_step))
    assert fig.offset_est_ns == OFFSET
    assert (fig.uplink_ns, fig.downlink_ns) == (uplink, downlink)


@pytest.mark.parametrize(
    ("stamps", "problem"),
    [
        (ExchangeStamps(100, 0, 10, 99), StampProblem.NEGATIVE_TOTAL),
        (ExchangeStamps(100, 50, 40, 200), StampProblem.NEGATIVE_CLOUD),
        (ExchangeStamps(100, 0, 150, 200), StampProblem.CLOUD_EXCEEDS_TOTAL),
    ],
)
def test_impossible_stamps_are_refused_without_changing_state(
    stamps: ExchangeStamps, problem: StampProblem
) -> None:
    est = DelayEstimator()
    figures(est, exchange(0, up=5 * MS, cloud=MS, down=5 * MS))
    assert est.update(stamps) == BadStamps(problem)
    assert (est.accepted, est.refused, est.offset_ns) == (1, 1, OFFSET)


def test_reset_forgets_the_offset() -> None:
    est = DelayEstimator()
    figures(est, exchange(0, up=5 * MS, cloud=MS, down=5 * MS))
    est.reset()
    assert est.offset_ns is None
    fig = figures(est, exchange(MS, up=9 * MS, cloud=MS, down=9 * MS, offset=7))
    assert fig.offset_est_ns == 7


def test_window_must_hold_an_exchange() -> None:
    with pytest.raises(ValueError):
        DelayEstimator(window=0)


_NS = st.integers(min_value=0, max_value=10**12)


@given(
    st.lists(
        st.tuples(_NS, _NS, _NS, st.integers(min_value=-(2**62), max_value=2**62)),
        min_size=1,
        max_size=40,
    ),
    st.integers(min_value=1, max_value=16),
)
def test_invariants_hold_for_any_plausible_exchange(
    legs: list[tuple[int, int, int, int]], window: int
) -> None:
    est = DelayEstimator(window=window)
    history: list[ExchangeStamps] = []
    for i, (up, cloud, down, offset) in enumerate(legs):
        stamps = exchange(i * 10**9, up, cloud, down, offset)
        history.append(stamps)
        fig = figures(est, stamps)
        assert fig.total_ns == up + cloud + down
        assert fig.cloud_ns == cloud
        assert fig.round_trip_ns == up + down
        assert 0 <= fig.uplink_ns <= fig.round_trip_ns
        assert fig.uplink_ns + fig.downlink_ns == fig.round_trip_ns
        # The estimate is the offset of the fastest of the last `window` exchanges.
        recent = history[-window:]
        fastest = min(s.round_trip_ns for s in recent)
        newest_fastest = [s for s in recent if s.round_trip_ns == fastest][-1]
        assert fig.offset_est_ns == newest_fastest.offset_ns
        assert fig.offset_bound_ns == fastest // 2
