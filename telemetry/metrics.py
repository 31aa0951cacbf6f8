"""Pure delay and control metrics on numpy arrays (no Rerun), shared by analysis and demo.

Conventions: times in seconds, delays in milliseconds, each function takes
arrays already sorted by time and returns plain floats (``None`` where a figure
is undefined, e.g. the rise time of a zero step).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Settling band of :func:`step_metrics`, as a fraction of the step.
SETTLING_BAND = 0.02
#: Fraction of a segment, at its end, averaged for the steady-state error.
STEADY_STATE_TAIL = 0.1


@dataclass(frozen=True, slots=True)
class DelayStats:
    """Summary of a set of delays, the columns of the paper's delay table (ms)."""

    n: int
    max_ms: float
    min_ms: float
    mean_ms: float
    p99_ms: float


def delay_stats(delays_ms: npt.ArrayLike) -> DelayStats | None:
    """Max, min, mean and 99th percentile (linear interpolation) of ``delays_ms``.

    Returns
    -------
    DelayStats or None
        ``None`` if there is no delay at all.
    """
    d = np.asarray(delays_ms, dtype=np.float64)
    if d.size == 0:
        return None
    return DelayStats(
        n=int(d.size),
        max_ms=float(d.max()),
        min_ms=float(d.min()),
        mean_ms=float(d.mean()),
        p99_ms=float(np.percentile(d, 99)),
    )


def counter_increase(k: npt.ArrayLike, values: npt.ArrayLike, k_start: int, k_end: int) -> int:
    """How much a cumulative counter grew over ``(k_start, k_end]``.

    The counter is known at rows ``k`` (sorted); between rows it holds its last
    value. A decrease means the counter restarted from zero (an edge restart),
    so the new value counts in full.

    Parameters
    ----------
    k, values
        Rows of the counter.
    k_start, k_end
        The interval, in samples.
    """
    kk = np.asarray(k, dtype=np.int64)
    vv = np.asarray(values, dtype=np.int64)
    # Value in force at k_start (0 before the first row), then every row up to k_end.
    before = vv[kk <= k_start]
    inside = vv[(kk > k_start) & (kk <= k_end)]
    series = np.concatenate([before[-1:] if before.size else np.zeros(1, np.int64), inside])
    steps = np.diff(series)
    steps = np.where(steps < 0, series[1:], steps)
    return int(steps.sum())


def tau_histogram(tau: npt.ArrayLike) -> dict[int, int]:
    """Occurrences of each delay unit ``tau``, in increasing ``tau``."""
    values, counts = np.unique(np.asarray(tau, dtype=np.int64), return_counts=True)
    return {int(v): int(c) for v, c in zip(values, counts, strict=True)}


def change_points(values: npt.ArrayLike) -> IntArray:
    """Indices ``i >= 1`` where ``values[i] != values[i - 1]`` (e.g. reference changes)."""
    v = np.asarray(values)
    return np.flatnonzero(v[1:] != v[:-1]).astype(np.int64) + 1


def delay_units(delay_ns: IntArray, sample_period_ns: int) -> IntArray:
    """The paper's ``tau`` for each delay, as :func:`common.compensator.delay_unit` rounds it."""
    return (2 * delay_ns + sample_period_ns) // (2 * sample_period_ns)


@dataclass(frozen=True, slots=True)
class DelaySplit:
    """Uplink/downlink split of a batch of exchanges (integer ns, one entry per exchange).

    ``valid`` is ``False`` where the stamps were impossible (refused, as
    :class:`common.delay.DelayEstimator` refuses them); the other arrays hold 0 there.
    """

    uplink_ns: IntArray
    downlink_ns: IntArray
    offset_est_ns: IntArray
    valid: npt.NDArray[np.bool_]


_NEVER_BEST = np.iinfo(np.int64).max


class OffsetFilter:
    """Vectorised :class:`common.delay.DelayEstimator`: one per node, for batches of many nodes.

    Same figures exchange for exchange as one estimator per node: the smoothed
    offset is the symmetric-path offset of the exchange with the smallest
    network round trip among the node's last ``window`` accepted ones (the
    newest on ties), and the uplink share is clamped to ``[0, round_trip]``.
    Each node's last ``window - 1`` accepted exchanges are carried from one
    batch to the next.

    Parameters
    ----------
    window
        Exchanges the filter looks back over.
    """

    def __init__(self, window: int) -> None:
        if window < 1:
            raise ValueError(f"window must be at least 1, got {window}")
        self.window = window
        # Per node, the round trips and offsets of its last window - 1 accepted
        # exchanges, padded at the front with round trips that never win.
        self._empty = (
            np.full(window - 1, _NEVER_BEST, dtype=np.int64),
            np.zeros(window - 1, dtype=np.int64),
        )
        self._history: dict[int, tuple[IntArray, IntArray]] = {}

    def update(
        self, nodes: IntArray, t0: IntArray, t1: IntArray, t2: IntArray, t3: IntArray
    ) -> DelaySplit:
        """Account a batch of exchanges: the node of each and its four stamps.

        Parameters
        ----------
        nodes
            Node of each exchange. Each node's exchanges are contiguous and
            oldest first (sort by node, then sample index).
        t0, t1, t2, t3
            The stamps of each exchange.

        Raises
        ------
        ValueError
            If a node's exchanges are not contiguous.
        """
        total = t3 - t0
        cloud = t2 - t1
        rtt = total - cloud
        valid = (total >= 0) & (cloud >= 0) & (rtt >= 0)
        offset = ((t1 - t0) + (t2 - t3)) // 2
        up = np.zeros(t0.size, dtype=np.int64)
        est_all = np.zeros(t0.size, dtype=np.int64)
        accepted = np.flatnonzero(valid)
        if accepted.size:
            est_all[accepted] = est = self._estimates(
                nodes[accepted], rtt[accepted], offset[accepted]
            )
            up[accepted] = np.clip((t1 - t0)[accepted] - est, 0, rtt[accepted])
        down = np.where(valid, rtt - up, 0)
        return DelaySplit(up, down, est_all, valid)

    def _estimates(self, nodes: IntArray, rtt: IntArray, offset: IntArray) -> IntArray:
        """The smoothed offset of each accepted exchange; carries each node's history."""
        h = self.window - 1
        bounds = [0, *(np.flatnonzero(np.diff(nodes)) + 1).tolist(), nodes.size]
        segments = [(int(nodes[a]), a, b) for a, b in itertools.pairwise(bounds)]
        if len({node for node, _, _ in segments}) != len(segments):
            raise ValueError("each node's exchanges must be contiguous")
        # One array of all nodes: each node's history, then its new exchanges. The
        # window ending at accepted exchange i (of segment j) starts at i + h * j.
        rtt_parts: list[IntArray] = []
        off_parts: list[IntArray] = []
        for node, a, b in segments:
            hist_rtt, hist_off = self._history.get(node, self._empty)
            rtt_parts += (hist_rtt, rtt[a:b])
            off_parts += (hist_off, offset[a:b])
        all_rtt = np.concatenate(rtt_parts)
        all_off = np.concatenate(off_parts)
        lengths = np.diff(bounds)
        starts = np.arange(nodes.size) + h * np.repeat(np.arange(len(segments)), lengths)
        # The window ending at exchange p is, reversed, the one starting at L - 1 - p in
        # the reversed array: its first minimum is the newest of the window's equal minima.
        newest_first = np.lib.stride_tricks.sliding_window_view(all_rtt[::-1].copy(), h + 1)
        best = h - np.argmin(newest_first[all_rtt.size - 1 - h - starts], axis=1)
        for j, (node, _, b) in enumerate(segments):
            end = h * (j + 1) + b  # one past the node's newest exchange
            self._history[node] = (all_rtt[end - h : end].copy(), all_off[end - h : end].copy())
        estimates: IntArray = all_off[starts + best]
        return estimates


@dataclass(frozen=True, slots=True)
class StepMetrics:
    """Control figures of one segment that starts at a reference change or mode switch.

    Attributes
    ----------
    y0, target
        Output at the start and the reference the segment steps to.
    rise_time_s
        10 % to 90 % of the step, ``None`` for a zero step or if 90 % is never reached.
    overshoot_pct
        Largest excursion past the target, in % of the step (0 if none; ``None``
        for a zero step).
    settling_time_s
        From the segment start until the error stays within 2 % of the step;
        ``None`` for a zero step or if it has not settled by the segment's end.
    iae, ise
        Integral of ``|r - y|`` and ``(r - y)**2`` over the segment (trapezoid).
    steady_state_error
        Mean of ``r - y`` over the last 10 % of the segment.
    """

    y0: float
    target: float
    rise_time_s: float | None
    overshoot_pct: float | None
    settling_time_s: float | None
    iae: float
    ise: float
    steady_state_error: float


def _first_at_or_above(t: FloatArray, x: FloatArray, level: float) -> float | None:
    """Time ``x`` first reaches ``level``, interpolated linearly between samples."""
    above = np.flatnonzero(x >= level)
    if above.size == 0:
        return None
    i = int(above[0])
    if i == 0:
        return float(t[0])
    frac = (level - x[i - 1]) / (x[i] - x[i - 1])
    return float(t[i - 1] + frac * (t[i] - t[i - 1]))


def step_metrics(
    t_s: npt.ArrayLike,
    y: npt.ArrayLike,
    target: float,
    *,
    y0: float | None = None,
    band: float = SETTLING_BAND,
    tail: float = STEADY_STATE_TAIL,
) -> StepMetrics:
    """Rise time, overshoot, settling time, IAE, ISE and steady-state error of a step.

    Parameters
    ----------
    t_s
        Sample times of the segment (seconds, increasing); the first is the
        moment of the reference change or switch.
    y
        Output at those times.
    target
        The reference during the segment.
    y0
        Where the step starts; defaults to ``y[0]``.
    band
        Settling band as a fraction of ``|target - y0|``.
    tail
        Fraction of the segment, at its end, averaged for the steady-state error.

    Returns
    -------
    StepMetrics
        The figures; times are relative to ``t_s[0]``.

    Raises
    ------
    ValueError
        If the segment is empty or ``t_s`` and ``y`` differ in length.
    """
    t = np.asarray(t_s, dtype=np.float64)
    yy = np.asarray(y, dtype=np.float64)
    if t.size == 0 or t.shape != yy.shape:
        raise ValueError(f"need equal, non-empty t and y, got {t.shape} and {yy.shape}")
    start = float(yy[0]) if y0 is None else float(y0)
    t = t - t[0]
    err = target - yy
    iae = float(np.trapezoid(np.abs(err), t)) if t.size > 1 else 0.0
    ise = float(np.trapezoid(err**2, t)) if t.size > 1 else 0.0
    n_tail = max(1, int(np.ceil(tail * t.size)))
    sse = float(err[-n_tail:].mean())
    step = target - start
    if step == 0.0:
        return StepMetrics(start, target, None, None, None, iae, ise, sse)

    progress = (yy - start) / step
    t10 = _first_at_or_above(t, progress, 0.1)
    t90 = _first_at_or_above(t, progress, 0.9)
    rise = t90 - t10 if t10 is not None and t90 is not None else None
    overshoot = max(0.0, float(progress.max()) - 1.0) * 100.0

    outside = np.abs(err) - band * abs(step)
    out_idx = np.flatnonzero(outside > 0)
    settling: float | None
    if out_idx.size == 0:
        settling = 0.0
    elif out_idx[-1] == t.size - 1:
        settling = None
    else:
        i = int(out_idx[-1])
        # Interpolate where |e| re-enters the band between the last sample outside and the next.
        frac = outside[i] / (outside[i] - outside[i + 1])
        settling = float(t[i] + frac * (t[i + 1] - t[i]))
    return StepMetrics(start, target, rise, overshoot, settling, iae, ise, sse)
