"""The in-process closed loop (lab.closed_loop): the product's cores, a simulated plant and link.

Nothing is mocked: the edge core is built from a real edge.toml, the pool's front
and worker cores from a real cloud.toml; only the clock, the plant and the link
are simulated. Runs are a few simulated seconds (a few hundred node-ticks).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.protocol import Mode
from lab.closed_loop import LoopCase, ddpc_at, run_loops, step_figures, step_figures_of
from lab.plant import BallBeamParams
from lab.tunings import DEMO, PID_ONLY, resolve, window_full_s
from lab.wan.impairments import FixedDelay, Link
from lab.wan.profiles import PROFILES

FAST = {"substep": 0.005}


def test_a_pid_only_loop_settles_at_its_reference() -> None:
    case = LoopCase(
        "pid",
        BallBeamParams(initial_position=0.1, **FAST),
        node=PID_ONLY.node,
        pid_only=True,
        reference_m=0.2,
    )
    (trace,) = run_loops([case], 15.0)
    last = trace.t >= 13.0
    assert np.max(np.abs(trace.y_true[last] - 0.2)) < 0.002
    # It moved there (10 cm) under the cloud's PID, never in DDPC.
    assert trace.y_true[0] == pytest.approx(0.1)
    assert trace.first_ddpc_s is None
    assert set(trace.mode[trace.t > 1.0].tolist()) == {Mode.PID.value}
    assert trace.end_contacts == 0


def test_a_fixed_delay_link_shows_in_the_edges_measured_delay() -> None:
    one_way = Link(delay=FixedDelay(0.03))
    case = LoopCase("delay", BallBeamParams(**FAST), uplink=one_way, downlink=one_way)
    (trace,) = run_loops([case], 3.0, cloud_compute_s=0.001)
    measured = trace.delay_ms[np.isfinite(trace.delay_ms)]
    assert measured.size > 100
    # 30 ms up, the pool's 1 ms cycle, 30 ms down: the edge's send-to-receipt time.
    assert np.all(np.abs(measured - 61.0) < 1e-6)


def test_a_run_is_deterministic_for_its_seeds() -> None:
    noisy = BallBeamParams(noise_std=0.001, quantisation=0.0005, seed=3, **FAST)
    profile = PROFILES["lossy"]
    cases = [
        LoopCase(
            "a",
            noisy,
            uplink=profile.uplink,
            downlink=profile.downlink,
            node=DEMO.node,
            steps=((4.0, 0.25),),
            seed=7,
        )
    ]
    first, second = run_loops(cases, 6.0), run_loops(cases, 6.0)
    for name in ("y", "y_true", "u", "r", "mode", "delay_ms"):
        a, b = getattr(first[0], name), getattr(second[0], name)
        assert np.array_equal(a, b, equal_nan=name == "delay_ms"), name
    # ... and a different link seed gives a different run (the draws do matter).
    (other,) = run_loops([dataclasses.replace(cases[0], seed=8)], 6.0)
    assert not np.array_equal(other.u, first[0].u)


def test_a_wrong_cloud_reaches_the_end_without_the_guard_and_not_with_it() -> None:
    plant = BallBeamParams(initial_position=0.2, **FAST)
    guarded = LoopCase("wrong", plant, node=DEMO.node, wrong="saturate-high")
    bare = dataclasses.replace(guarded, edge={"guard": {"enabled": False}})
    with_guard, without = run_loops([guarded, bare], 8.0)
    assert without.end_contacts > 0  # the rewritten answers are wrong indeed
    assert with_guard.end_contacts == 0
    assert with_guard.guard_entries > 0
    assert with_guard.closest_to_end_m > 0.005


def test_an_unknown_wrong_cloud_is_refused() -> None:
    with pytest.raises(ValueError, match="sign-flip"):
        LoopCase("x", BallBeamParams(), wrong="upside-down")


def test_step_figures_of_a_known_response() -> None:
    t = np.arange(0.0, 10.0, 0.02)
    r = np.where(t >= 2.0, 0.25, 0.2)
    # First order towards 0.25 from t = 2 with a 0.5 s time constant, a 1 cm overshoot bump.
    y = np.where(t >= 2.0, 0.25 - 0.05 * np.exp(-(t - 2.0) / 0.5), 0.2)
    y = y + np.where((t > 8.0) & (t < 8.5), 0.01, 0.0)
    fig = step_figures_of(t, y, r, 2.0)
    assert fig.iae_mm_s == pytest.approx(50 * 0.5 + 10 * 0.5, rel=0.05)
    assert fig.overshoot_mm == pytest.approx(10.0, abs=0.1)
    assert fig.settle_s == pytest.approx(6.5, abs=0.03)  # the bump ends at 8.5 s
    assert fig.final_mm == pytest.approx(0.0, abs=1e-3)
    with pytest.raises(ValueError, match="no step"):
        step_figures_of(t, y, r, 20.0)


def test_ddpc_at_reads_the_mode_of_the_steps_tick() -> None:
    case = LoopCase("d", BallBeamParams(initial_position=0.1, **FAST), node=DEMO.node)
    (trace,) = run_loops([case], window_full_s(resolve(DEMO)) + 3.0)
    assert trace.first_ddpc_s is not None
    assert not ddpc_at(trace, trace.first_ddpc_s - 0.02)
    assert ddpc_at(trace, trace.first_ddpc_s)
    assert step_figures(dataclasses.replace(trace), 1.0).iae_mm_s >= 0.0
