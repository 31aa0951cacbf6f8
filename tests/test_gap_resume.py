"""Delay-aware DDPC and lost samples in a closed loop of the real edge core and fleet."""

from __future__ import annotations

import dataclasses
import itertools
import random

import numpy as np
from edge_fleet_loop import EdgeFleetLoop
from pool_config import NODE_PARAMS

from cloud_pool.ipc import EventKind
from common.protocol import Mode

#: The shipped horizon N = 20 (the gap of 20 lost samples is as long as a sequence).
PARAMS = dataclasses.replace(NODE_PARAMS, horizon=20, columns=100, lam=0.01)
WINDOW = PARAMS.window


def _in_ddpc(loop: EdgeFleetLoop) -> None:
    loop.run(WINDOW + PARAMS.blend_samples + 60)
    assert loop.fleet.mode(1) is Mode.DDPC


def test_a_gap_of_20_samples_resumes_ddpc_without_a_pid_bootstrap() -> None:
    gap: set[int] = set()
    loop = EdgeFleetLoop(PARAMS, lost=lambda k: k in gap)
    _in_ddpc(loop)
    first = loop.k
    gap.update(range(first, first + 20))  # 20 consecutive samples lost on the way up
    loop.run(20)
    before_answers, before_events = len(loop.answers), len(loop.events)
    loop.run(WINDOW + 20)
    answers = loop.answers[before_answers:]
    kinds = [e.kind for e in loop.events[before_events:]]
    assert answers[0].sample.k == first + 20
    assert kinds[:2] == [EventKind.GAP_RESUME, EventKind.RESUMED]
    assert EventKind.GAP_RESTART not in kinds and EventKind.FAILED not in kinds
    # Every answer after the gap is DDPC: no PID bridge, no bootstrap, and the fresh window
    # fills behind them.
    assert [a.mode for a in answers] == [Mode.DDPC] * len(answers)
    assert answers[-1].collected == WINDOW
    # The ball stays near its reference through the gap and the resume.
    y = np.array([t.y for t in loop.ticks[first - 10 :]])
    assert np.max(np.abs(y - PARAMS.reference)) < 0.01


def _pinned(prev: tuple[float, ...], prev_k: int, values: tuple[float, ...], k: int) -> int:
    """How many leading values repeat what the previous answer sent for the same ticks."""
    d = 0
    while d < len(values) and 0 <= k + d - prev_k < len(prev) and values[d] == prev[k + d - prev_k]:
        d += 1
    return d


def test_the_committed_count_covers_a_jittered_round_trip() -> None:
    """Round trips of 1.2-3.8 periods, drawn per sample: the edge applies row floor(delay).

    The rows before it were applied from the previous sequence; when the answer pinned fewer
    (the old rule took the last measured round trip, often a short one), the law's first free
    inputs were never applied. A high quantile of the recent round trips pins enough.
    """
    rng = random.Random(7)
    delays = [1.2 + 2.6 * rng.random() for _ in range(4000)]
    params = dataclasses.replace(PARAMS, delay_aware=True)
    loop = EdgeFleetLoop(params, delay=lambda k: delays[k])
    _in_ddpc(loop)
    start = len(loop.answers)
    loop.run(500)
    short = 0
    answers = loop.answers[start - 1 :]
    for prev, a in itertools.pairwise(answers):
        pinned = _pinned(prev.values, prev.sample.k, a.values, a.sample.k)
        short += pinned < int(delays[a.sample.k])
    assert all(a.mode is Mode.DDPC for a in answers)
    assert short / (len(answers) - 1) < 0.05
    y = np.array([t.y for t in loop.ticks[-500:]])
    assert np.max(np.abs(y - params.reference)) < 0.02
