"""The Simplex safety guard: its stopping condition, hysteresis, noise, and the closed loop.

The closed-loop tests run the real EdgeCore, the real CloudEndpoint over an
in-memory link and the nonlinear ball-beam (``tests/wrong_cloud.py``) under a
deliberately wrong cloud; without the guard the same runs hit an end.
"""

from __future__ import annotations

import itertools
import math
import random

import pytest
from wrong_cloud import (
    LIMIT,
    REFERENCE,
    TS,
    random_sequences,
    run_wrong_cloud,
    saturated,
    sign_flipped,
)

from common.guard import CONFIDENCE_Z, GuardParams, SafetyGuard, stopping_distance
from common.pid import Pid, PidParams
from common.protocol import Mode

NOISELESS = GuardParams(position_noise_m=0.0)


def feed(guard: SafetyGuard, positions: list[float], k0: int = 0) -> list[bool]:
    return [guard.update(k0 + i, y).engaged for i, y in enumerate(positions)]


def ramp(y0: float, v: float, n: int) -> list[float]:
    return [y0 + v * TS * i for i in range(n)]


# --- stopping distance ------------------------------------------------------------------


def test_stopping_distance_is_braking_alone_without_delays() -> None:
    assert stopping_distance(0.3, 0.0, 0.0, 0.5) == pytest.approx(0.3**2 / (2 * 0.5))


def test_stopping_distance_of_a_ball_moving_away_is_that_of_one_at_rest() -> None:
    assert stopping_distance(-0.2, 0.1, 0.16, 0.55) == stopping_distance(0.0, 0.1, 0.16, 0.55)


def test_stopping_distance_matches_a_simulated_worst_case() -> None:
    """Dead time at +a, a linear ramp to -a, braking: integrated numerically."""
    v0, dead, turn, a = 0.2, 0.13, 0.16, 0.55
    x, v, t, h = 0.0, v0, 0.0, 1e-5
    while v > 0.0:
        acc = a if t < dead else (a * (1 - 2 * (t - dead) / turn) if t < dead + turn else -a)
        v += acc * h
        x += v * h
        t += h
    assert stopping_distance(v0, dead, turn, a) == pytest.approx(x, rel=1e-3)


# --- the trip boundary ------------------------------------------------------------------


def boundary_speed(guard_params: GuardParams, distance: float) -> float:
    """The speed towards the high end at which a ball ``distance`` from it just trips."""
    n = guard_params.window
    age = (n - 1) / 2 * TS
    lo, hi = 0.0, 5.0
    for _ in range(60):
        v = (lo + hi) / 2
        d = stopping_distance(
            v, age + guard_params.reaction_time_s, guard_params.turn_time_s,
            guard_params.deceleration_m_s2,
        )  # fmt: skip
        lo, hi = (v, hi) if d < distance - guard_params.margin_m else (lo, v)
    return lo


@pytest.mark.parametrize("distance", [0.08, 0.15, 0.25])
def test_trips_just_beyond_the_stopping_boundary_and_not_before(distance: float) -> None:
    v_edge = boundary_speed(NOISELESS, distance)
    n = NOISELESS.window
    high = NOISELESS.high_end_m
    # The fitted position is the window's mean: place it `distance` from the end.
    for v, expect in ((v_edge * 0.98, False), (v_edge * 1.02, True)):
        mean = high - distance
        ys = [mean + v * TS * (i - (n - 1) / 2) for i in range(n)]
        guard = SafetyGuard(NOISELESS, TS)
        assert feed(guard, ys)[-1] is expect, (v, v_edge)


def test_mirror_image_at_the_low_end() -> None:
    v_edge = boundary_speed(NOISELESS, 0.15)
    n = NOISELESS.window
    for v, expect in ((v_edge * 0.98, False), (v_edge * 1.02, True)):
        ys = [0.15 - v * TS * (i - (n - 1) / 2) for i in range(n)]
        assert feed(SafetyGuard(NOISELESS, TS), ys)[-1] is expect


def test_the_noise_widens_the_margin_by_its_standard_errors() -> None:
    """A ball that just passes noise-free trips once the sensor is declared noisy."""
    v = boundary_speed(NOISELESS, 0.15) * 0.98
    n = NOISELESS.window
    ys = [0.25 + v * TS * (i - (n - 1) / 2) for i in range(n)]
    assert not feed(SafetyGuard(NOISELESS, TS), ys)[-1]
    assert feed(SafetyGuard(GuardParams(position_noise_m=0.001), TS), ys)[-1]
    assert CONFIDENCE_Z == 3.0


def test_a_ball_at_rest_in_the_middle_never_trips_and_one_at_an_end_does() -> None:
    assert not any(feed(SafetyGuard(GuardParams(), TS), [0.2] * 200))
    assert all(feed(SafetyGuard(GuardParams(), TS), [0.005] * 20))


# --- hysteresis and hold ------------------------------------------------------------------


def test_holds_for_the_minimum_time_after_the_last_unsafe_tick() -> None:
    params = GuardParams(position_noise_m=0.0, hold_s=0.5)
    guard = SafetyGuard(params, TS)
    fast = ramp(0.25, 0.4, 8)  # runs at the high end
    assert feed(guard, fast)[-1]
    # The ball is back at rest in the middle at once (the fit sees it rush back for a
    # window's worth of ticks, unsafe towards the low end); then it is still held for hold_s.
    verdicts = [guard.update(len(fast) + i, 0.2) for i in range(60)]
    last_unsafe = max(i for i, v in enumerate(verdicts) if v.clearance < params.margin_m)
    released = next(i for i, v in enumerate(verdicts) if not v.engaged)
    assert released - last_unsafe == round(0.5 / TS)
    assert verdicts[released].released and not any(v.entered for v in verdicts)
    assert guard.entries == 1


def test_does_not_release_between_the_trip_and_the_release_margin() -> None:
    params = GuardParams(position_noise_m=0.0, hold_s=0.0)
    guard = SafetyGuard(params, TS)
    assert feed(guard, [0.395] * 10)[-1]  # inside the trip margin
    # At rest 40 mm from the end: clear of the trip margin, not of the release margin.
    assert all(feed(guard, [0.36] * 50, k0=10))
    assert not feed(guard, [0.30] * 20, k0=60)[-1]


def test_noisy_position_near_the_boundary_does_not_chatter() -> None:
    """1 mm noise, 0.5 mm quantisation, a ball creeping along the trip line: few entries."""
    params = GuardParams()
    rng = random.Random(3)
    guard = SafetyGuard(params, TS)
    # Find the rest position where it trips noise-free, and sit on it with noise.
    edge = next(
        y / 1000
        for y in range(300, 400)
        if feed(SafetyGuard(GuardParams(position_noise_m=0.001), TS), [y / 1000] * 10)[-1]
    )
    ys = [0.0005 * round((edge + rng.gauss(0.0, 0.001)) / 0.0005) for _ in range(3000)]
    engaged = feed(guard, ys)
    switches = sum(a != b for a, b in itertools.pairwise(engaged))
    assert any(engaged)
    assert switches <= 2  # trips, then stays: the release margin is far away
    assert guard.entries == 1


def test_the_estimate_follows_a_noisy_ramp() -> None:
    rng = random.Random(7)
    guard = SafetyGuard(GuardParams(), TS)
    v = 0.1
    verdict = None
    for k in range(30):
        verdict = guard.update(k, 0.1 + v * TS * k + rng.gauss(0.0, 0.001))
    assert verdict is not None
    # Standard error 7.7 mm/s at 1 mm and 8 samples; 4 sigma.
    assert verdict.velocity == pytest.approx(v, abs=0.031)


def test_non_finite_measurements_are_skipped() -> None:
    guard = SafetyGuard(GuardParams(), TS)
    feed(guard, [0.2] * 10)
    verdict = guard.update(10, math.nan)
    assert not verdict.engaged and verdict.position == pytest.approx(0.2)


def test_params_are_checked() -> None:
    with pytest.raises(ValueError, match="release_margin_m"):
        GuardParams(margin_m=0.05, release_margin_m=0.05)
    with pytest.raises(ValueError, match="window"):
        GuardParams(window=2)
    with pytest.raises(ValueError, match="low_end_m"):
        GuardParams(low_end_m=0.4, high_end_m=0.0)
    with pytest.raises(ValueError, match="deceleration"):
        GuardParams(deceleration_m_s2=0.0)


# --- the take-over -----------------------------------------------------------------------


def test_takeover_brakes_at_once_and_the_derivative_is_warm() -> None:
    """The PID's integral is emptied on entry: it held the wrong input; P and D brake."""
    run = run_wrong_cloud(saturated(1.0), initial=0.2, ticks=200)
    first = run.modes.index(Mode.GUARD)
    assert run.modes[first - 1] is Mode.DDPC and run.u[first - 1] == LIMIT
    # The ball runs towards the high end: the first guard command already brakes fully.
    assert run.u[first] == -LIMIT


def test_restart_integral_keeps_the_derivative() -> None:
    pid = Pid(PidParams(u_min=-LIMIT, u_max=LIMIT))
    for k in range(20):
        pid.track(0.7, REFERENCE, 0.2 + 0.005 * k, TS)
    pid.restart_integral()
    assert pid.integral == 0.0
    # Velocity 0.25 m/s: the derivative term alone is about -Kd v = -1.9: saturated braking.
    assert pid.update(REFERENCE, 0.2 + 0.005 * 20, TS) == -LIMIT


# --- closed loop: a deliberately wrong cloud ----------------------------------------------

WRONG = {
    "sign-flipped": sign_flipped,
    "saturated-high": lambda: saturated(1.0),
    "saturated-low": lambda: saturated(-1.0),
    "random": lambda: random_sequences(11),
}
SENSORS = {"noise-free": (0.0, 0.0), "1mm": (0.001, 0.0005), "2mm": (0.002, 0.0005)}


@pytest.mark.parametrize("sensor", SENSORS)
@pytest.mark.parametrize("initial", [0.03, 0.12, 0.21, 0.37])
@pytest.mark.parametrize("cloud", WRONG)
def test_a_wrong_cloud_never_runs_the_ball_into_an_end(
    cloud: str, initial: float, sensor: str
) -> None:
    noise, quantisation = SENSORS[sensor]
    run = run_wrong_cloud(
        WRONG[cloud](), initial=initial, noise=noise, quantisation=quantisation, seed=5
    )
    assert run.end_contacts == 0
    assert run.closest_m > 0.005
    assert run.guard_entries >= 1  # the guard did the work, not luck
    assert Mode.DDPC in run.modes  # and the cloud was handed back the plant


@pytest.mark.parametrize("cloud", WRONG)
def test_without_the_guard_the_same_clouds_hit_an_end(cloud: str) -> None:
    run = run_wrong_cloud(
        WRONG[cloud](), initial=0.21, noise=0.001, quantisation=0.0005, seed=5, guard=None
    )
    assert run.end_contacts >= 1
    assert run.guard_entries == 0


def test_a_correct_cloud_is_left_alone() -> None:
    """The bootstrap PID from 15 cm off the reference, 1 mm noise: no guard entry."""
    for initial in (0.05, 0.35):
        pid = Pid(PidParams(u_min=-LIMIT, u_max=LIMIT))
        run = run_wrong_cloud(
            lambda s, pid=pid: (pid.update(REFERENCE, s.y, TS),) * 20,
            initial=initial,
            noise=0.001,
            quantisation=0.0005,
            seed=5,
        )
        assert run.end_contacts == 0
        assert run.guard_entries == 0
