"""The Simplex safety guard: its switching rule, the gear and ball models, hysteresis, noise,
and the closed loop.

The closed-loop tests run the real EdgeCore, the real CloudEndpoint over an
in-memory link and the nonlinear ball-beam (``tests/wrong_cloud.py``) under a
deliberately wrong cloud (without the guard the same runs hit an end) and under a
correct one (the guard must stay out of the way, where the conservative rule it
replaced took over).
"""

from __future__ import annotations

import itertools
import math
import random
from collections.abc import Callable

import pytest
from wrong_cloud import (
    DEFAULT_GUARD,
    LIMIT,
    REFERENCE,
    TS,
    Run,
    correct_pid,
    random_sequences,
    run_wrong_cloud,
    saturated,
    sign_flipped,
)

from common.compensator import ActuatorLimits
from common.guard import (
    CONFIDENCE_Z,
    GearPath,
    GuardParams,
    SafetyGuard,
    farthest_advance,
    gear_path,
)
from common.pid import Pid, PidParams
from common.protocol import Mode

NOISELESS = GuardParams(position_noise_m=0.0)
LIMITS = ActuatorLimits(-LIMIT, LIMIT, 0.0)
GAIN = NOISELESS.acceleration_per_rad
#: Ticks of history before a unit test's judged tick: the gear's start (unknown) is long gone.
SETTLE = 30


def guard(params: GuardParams = NOISELESS, limits: ActuatorLimits = LIMITS) -> SafetyGuard:
    return SafetyGuard(params, limits, TS)


def feed(g: SafetyGuard, positions: list[float], k0: int = 0, command: float = 0.0) -> list[bool]:
    """Each position judged with ``command`` proposed and applied before."""
    return [g.update(k0 + i, y, command, command).engaged for i, y in enumerate(positions)]


def trips(
    g: SafetyGuard, positions: list[float], command: float = 0.0, proposed: float | None = None
) -> bool:
    """Whether the last position is judged unsafe (``proposed`` there, ``command`` before)."""
    verdicts = [g.update(k, y, command, command) for k, y in enumerate(positions[:-1])]
    last = g.update(
        len(verdicts), positions[-1], command if proposed is None else proposed, command
    )
    return last.clearance < g.params.margin_m


def ramp(y0: float, v: float, n: int) -> list[float]:
    return [y0 + v * TS * i for i in range(n)]


def window_ramp(mean: float, v: float, n: int) -> list[float]:
    """``n`` samples at velocity ``v`` whose last ``window`` have their mean at ``mean``."""
    w = NOISELESS.window
    return [mean + v * TS * (i - (n - 1) + (w - 1) / 2) for i in range(n)]


# --- the models ---------------------------------------------------------------------------


def test_the_gear_slews_at_its_rate_and_holds() -> None:
    path = gear_path(0.5, [(0.0, 0.5), (0.1, -LIMIT)], 10.0)
    assert path == [(0.0, 0.5), (0.1, 0.5), pytest.approx((0.1 + (0.5 + LIMIT) / 10, -LIMIT))]


def test_a_turn_cut_short_continues_from_where_the_gear_is() -> None:
    path = gear_path(0.0, [(0.0, LIMIT), (0.05, -LIMIT)], 10.0)
    assert path == [
        (0.0, 0.0),
        (0.05, pytest.approx(0.5)),
        pytest.approx((0.05 + (0.5 + LIMIT) / 10, -LIMIT)),
    ]


def test_an_infinitely_fast_gear_jumps() -> None:
    path = gear_path(0.2, [(0.0, 0.2), (0.1, -0.3)], math.inf)
    assert path == [(0.0, 0.2), (0.1, 0.2), (0.1, -0.3)]


def simulated_advance(v: float, t0: float, path: GearPath, h: float = 1e-5) -> float:
    """Euler integration of the ball along the path's linear interpolation."""

    def angle(t: float) -> float:
        for (ta, tha), (tb, thb) in itertools.pairwise(path):
            if ta <= t < tb:
                return tha + (thb - tha) * (t - ta) / (tb - ta)
        return path[-1][1]

    x = best = 0.0
    t = t0
    while t < path[-1][0] or v > 0.0:
        v += GAIN * angle(t) * h
        x += v * h
        t += h
        best = max(best, x)
    return best


@pytest.mark.parametrize(
    ("v", "t0"), [(0.2, 0.0), (0.2, 0.07), (-0.1, 0.0), (0.35, 0.21), (0.0, 0.0)]
)
def test_the_advance_is_the_exact_integral_along_the_path(v: float, t0: float) -> None:
    path = gear_path(0.6, [(0.0, 0.6), (0.05, 0.2), (0.12, -0.3), (0.2, -LIMIT)], 10.0)
    assert farthest_advance(v, t0, path, GAIN) == pytest.approx(
        simulated_advance(v, t0, path), abs=2e-6
    )


def test_braking_alone_is_v_squared_over_2a_and_moving_away_advances_nothing() -> None:
    path: GearPath = [(0.0, -LIMIT)]
    a = GAIN * LIMIT
    assert farthest_advance(0.3, 0.0, path, GAIN) == pytest.approx(0.3**2 / (2 * a))
    assert farthest_advance(-0.3, 0.0, path, GAIN) == 0.0
    assert farthest_advance(0.1, 0.0, [(0.0, 0.0)], GAIN) == math.inf


# --- the switching rule: the trip boundary --------------------------------------------------


def boundary_speed(distance: float, params: GuardParams = NOISELESS) -> float:
    """Speed towards an end at which a ball ``distance`` from it (window mean) just trips.

    Independent of the guard's code: the gear level, the proposed command level, braking
    commanded at the next tick, acting ``reaction_time_s`` later, the gear turning to the
    limit at ``gear_rate_rad_s``, then full braking; the estimate is (n - 1)/2 ticks old.
    """
    a = params.acceleration_per_rad * LIMIT
    coast = (params.window - 1) / 2 * TS + TS + params.reaction_time_s
    turn = LIMIT / params.gear_rate_rad_s

    def stop(v: float) -> float:
        v2 = v - a * turn / 2
        return v * coast + v * turn - a * turn**2 / 6 + v2 * v2 / (2 * a)

    lo, hi = 0.05, 5.0
    for _ in range(60):
        v = (lo + hi) / 2
        lo, hi = (v, hi) if stop(v) < distance - params.margin_m else (lo, v)
    return lo


@pytest.mark.parametrize("distance", [0.08, 0.15, 0.25])
def test_trips_just_beyond_the_stopping_boundary_and_not_before(distance: float) -> None:
    v_edge = boundary_speed(distance)
    for v, expect in ((v_edge * 0.98, False), (v_edge * 1.02, True)):
        ys = window_ramp(NOISELESS.high_end_m - distance, v, SETTLE)
        assert trips(guard(), ys) is expect, (v, v_edge)


def test_mirror_image_at_the_low_end() -> None:
    v_edge = boundary_speed(0.15)
    for v, expect in ((v_edge * 0.98, False), (v_edge * 1.02, True)):
        assert trips(guard(), window_ramp(0.15, -v, SETTLE)) is expect


def test_the_proposed_command_decides() -> None:
    """The one-step look-ahead: a ball that may coast a tick may not be pushed for one."""
    v = boundary_speed(0.15) * 0.98
    ys = window_ramp(0.25, v, SETTLE)
    results = {proposed: trips(guard(), ys, proposed=proposed) for proposed in (-LIMIT, 0.0, LIMIT)}
    assert results == {-LIMIT: False, 0.0: False, LIMIT: True}


def test_the_applied_commands_decide() -> None:
    """A gear still turned towards the end accelerates the ball; one turned away brakes it."""
    v = boundary_speed(0.15) * 0.9
    ys = window_ramp(0.25, v, SETTLE)
    assert not trips(guard(), ys, command=-LIMIT)
    assert not trips(guard(), ys, command=0.0)
    assert trips(guard(), ys, command=LIMIT)


def test_the_gear_is_unknown_at_the_start_and_over_skipped_ticks() -> None:
    """At rest 15 mm from the end: safe with the gear level, not if it may be anywhere."""
    y = NOISELESS.high_end_m - 0.015
    g = guard()
    assert g.update(0, y, 0.0, None).engaged  # where the gear was before the first command
    settled = guard()
    verdicts = [settled.update(k, y, 0.0, 0.0) for k in range(SETTLE)]
    assert verdicts[-1].clearance > NOISELESS.margin_m
    # Ticks 30-34 were skipped: the drive may have held, or levelled, or anything between.
    assert settled.update(SETTLE + 5, y, 0.0, 0.0).clearance < NOISELESS.margin_m


def test_a_slower_gear_trips_earlier() -> None:
    v = boundary_speed(0.15) * 0.98
    ys = window_ramp(0.25, v, SETTLE)
    assert not trips(guard(), ys)
    assert trips(guard(GuardParams(position_noise_m=0.0, gear_rate_rad_s=3.0)), ys)


def test_the_actuator_rate_limit_slows_the_braking() -> None:
    v = boundary_speed(0.15) * 0.98
    ys = window_ramp(0.25, v, SETTLE)
    slow = ActuatorLimits(-LIMIT, LIMIT, 0.0, max_rate=3.0)
    assert trips(guard(limits=slow), ys)


def test_the_noise_widens_the_margin_by_its_standard_errors() -> None:
    """A ball that just passes noise-free trips once the sensor is declared noisy."""
    v = boundary_speed(0.15) * 0.98
    ys = window_ramp(0.25, v, SETTLE)
    assert not trips(guard(), ys)
    assert trips(guard(GuardParams(position_noise_m=0.001)), ys)
    assert CONFIDENCE_Z == 3.0


def test_a_ball_at_rest_in_the_middle_never_trips_and_one_at_an_end_does() -> None:
    assert not any(feed(guard(GuardParams()), [0.2] * 200))
    assert all(feed(guard(GuardParams()), [0.005] * 20))


def test_a_ball_at_rest_near_an_end_is_left_alone_while_the_gear_pushes_it_away() -> None:
    """The conservative rule tripped 34 mm from an end whatever the gear did."""
    g = guard(GuardParams())
    verdicts = [g.update(k, 0.025, LIMIT, LIMIT) for k in range(SETTLE)]
    assert not verdicts[-1].engaged and verdicts[-1].clearance > 0.012


# --- hysteresis and hold ------------------------------------------------------------------


def test_holds_for_the_minimum_time_after_the_last_unsafe_tick() -> None:
    params = GuardParams(position_noise_m=0.0, hold_s=0.5)
    g = guard(params)
    fast = ramp(0.25, 0.4, 8)  # runs at the high end
    assert feed(g, fast)[-1]
    # The ball is back at rest in the middle at once (the fit sees it rush back for a
    # window's worth of ticks, unsafe towards the low end); then it is still held for hold_s.
    verdicts = [g.update(len(fast) + i, 0.2, 0.0, 0.0) for i in range(60)]
    last_unsafe = max(i for i, v in enumerate(verdicts) if v.clearance < params.margin_m)
    released = next(i for i, v in enumerate(verdicts) if not v.engaged)
    assert released - last_unsafe == round(0.5 / TS)
    assert verdicts[released].released and not any(v.entered for v in verdicts)
    assert g.entries == 1


def test_does_not_release_between_the_trip_and_the_release_margin() -> None:
    g = guard(GuardParams(position_noise_m=0.0, hold_s=0.0))
    assert feed(g, [0.395] * 10)[-1]  # inside the trip margin
    # At rest 40 mm from the end: clear of the trip margin, not of the release margin.
    assert all(feed(g, [0.36] * 50, k0=10))
    assert not feed(g, [0.30] * 20, k0=60)[-1]


def test_noisy_position_near_the_boundary_does_not_chatter() -> None:
    """1 mm noise, 0.5 mm quantisation, a ball sitting on the trip line: one entry."""
    params = GuardParams()

    def clearance_at(y: float) -> float:
        g = guard(params)
        return [g.update(k, y, 0.0, 0.0) for k in range(SETTLE)][-1].clearance

    edge = next(y / 1000 for y in range(300, 400) if clearance_at(y / 1000) < params.margin_m)
    rng = random.Random(3)
    g = guard(params)
    ys = [0.0005 * round((edge + rng.gauss(0.0, 0.001)) / 0.0005) for _ in range(3000)]
    engaged = feed(g, ys)
    switches = sum(a != b for a, b in itertools.pairwise(engaged))
    assert any(engaged)
    assert switches <= 2  # trips, then stays: the release margin is far away
    assert g.entries == 1


def test_the_estimate_follows_a_noisy_ramp() -> None:
    rng = random.Random(7)
    g = guard(GuardParams())
    v = 0.1
    verdict = None
    for k in range(30):
        verdict = g.update(k, 0.1 + v * TS * k + rng.gauss(0.0, 0.001), 0.0, 0.0)
    assert verdict is not None
    # Standard error 7.7 mm/s at 1 mm and 8 samples; 4 sigma.
    assert verdict.velocity == pytest.approx(v, abs=0.031)


# --- bad input ------------------------------------------------------------------------------


def test_non_finite_measurements_are_skipped_and_stale_ones_forgotten() -> None:
    g = guard(GuardParams())
    feed(g, [0.2] * 10)
    verdict = g.update(10, math.nan, 0.0, 0.0)
    assert not verdict.engaged and verdict.position == pytest.approx(0.2)
    verdicts = [g.update(k, math.nan, 0.0, math.nan) for k in range(11, 40)]
    assert math.isnan(verdicts[-1].position) and not verdicts[-1].engaged


def test_bad_calls_are_refused() -> None:
    g = guard()
    g.update(5, 0.2, 0.0, None)
    with pytest.raises(ValueError, match="does not follow"):
        g.update(5, 0.2, 0.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        g.update(6, 0.2, math.nan, 0.0)
    with pytest.raises(ValueError, match="either side of 0"):
        SafetyGuard(NOISELESS, ActuatorLimits(0.0, 0.8, 0.0), TS)


def test_params_are_checked() -> None:
    with pytest.raises(ValueError, match="release_margin_m"):
        GuardParams(margin_m=0.05, release_margin_m=0.05)
    with pytest.raises(ValueError, match="window"):
        GuardParams(window=2)
    with pytest.raises(ValueError, match="low_end_m"):
        GuardParams(low_end_m=0.4, high_end_m=0.0)
    for name in ("deceleration_m_s2", "deceleration_angle_rad", "gear_rate_rad_s"):
        with pytest.raises(ValueError, match=name):
            GuardParams(**{name: 0.0})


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


#: A servo half as fast, with a rate limit of 3 rad/s, and the guard told so: the lag
#: 2 zeta/wn = 0.08 s plus the drive's round trip, the gear's rate.
SLOW_GUARD = GuardParams(reaction_time_s=0.085, gear_rate_rad_s=3.0)


@pytest.mark.parametrize("cloud", WRONG)
def test_a_wrong_cloud_on_a_slow_rate_limited_servo(cloud: str) -> None:
    def on_slow_servo(guard: GuardParams | None) -> Run:
        return run_wrong_cloud(
            WRONG[cloud](), initial=0.21, noise=0.001, quantisation=0.0005, seed=5,
            guard=guard, servo_wn=20.0, servo_rate=3.0,
        )  # fmt: skip

    run = on_slow_servo(SLOW_GUARD)
    assert run.end_contacts == 0 and run.closest_m > 0.005
    assert run.guard_entries >= 1 and Mode.DDPC in run.modes
    if cloud == "saturated-high":
        assert on_slow_servo(None).end_contacts >= 1


# --- closed loop: a correct cloud is left alone --------------------------------------------

#: The conservative rule this guard replaced: the ball accelerating towards the end at
#: a_max over the estimate's age and a 60 ms reaction whatever was commanded, then the
#: gear's full 0.16 s turn, then braking (tested here only to show the cases below
#: would have failed with it).
OLD_REACTION_S, OLD_TURN_S = 0.06, 0.16


def old_rule_trips(ys: list[float], params: GuardParams = DEFAULT_GUARD) -> int:
    """Ticks of a run's measurements at which the conservative rule would have tripped."""
    a, n, z, sigma = params.deceleration_m_s2, params.window, CONFIDENCE_Z, params.position_noise_m

    def stop(v: float, dead: float) -> float:
        v = max(v, 0.0)
        v1 = v + a * dead
        t = OLD_TURN_S
        return v * dead + a * dead**2 / 2 + v1 * t + a * t**2 / 6 + v1 * v1 / (2 * a)

    trips = 0
    for k in range(len(ys)):
        if k + 1 < n:
            p, v, sp, sv, age = ys[k], 0.0, sigma, 0.0, 0.0
        else:
            w = ys[k + 1 - n : k + 1]
            tm, ym = (n - 1) / 2, sum(w) / n
            sxx = sum((i - tm) ** 2 for i in range(n))
            v = sum((i - tm) * (y - ym) for i, y in enumerate(w)) / sxx / TS
            p, sp, sv, age = ym, sigma / math.sqrt(n), sigma / math.sqrt(sxx) / TS, tm * TS
        dead = age + OLD_REACTION_S
        high = params.high_end_m - (p + z * sp + stop(v + z * sv, dead))
        low = p - z * sp - stop(-v + z * sv, dead) - params.low_end_m
        trips += min(high, low) < params.margin_m
    return trips


def step_at(k_step: int, before: float, after: float) -> Callable[[int], float]:
    return lambda k: before if k < k_step else after


#: (initial position, reference before, reference after the step at tick 100, seed): from
#: rest 15 cm off the reference (five noise seeds: the conservative rule's trips there
#: depend on the noise), and 5 and 15 cm steps.
NORMAL = [
    *((f"0.05 to 0.2, seed {seed}", 0.05, REFERENCE, REFERENCE, seed) for seed in range(5)),
    *((f"0.35 to 0.2, seed {seed}", 0.35, REFERENCE, REFERENCE, seed) for seed in range(5)),
    ("step 0.2 to 0.25", 0.2, 0.2, 0.25, 5),
    ("step 0.25 to 0.2", 0.25, 0.25, 0.2, 5),
    ("step 0.2 to 0.35", 0.2, 0.2, 0.35, 5),
    ("step 0.1 to 0.25", 0.1, 0.1, 0.25, 5),
]


@pytest.mark.parametrize("sensor", SENSORS)
def test_a_correct_cloud_is_left_alone_where_the_conservative_rule_took_over(
    sensor: str,
) -> None:
    """The bootstrap PID from 15 cm off its reference, and 5 and 15 cm steps: no entry."""
    noise, quantisation = SENSORS[sensor]
    old = {}
    for name, initial, before, after, seed in NORMAL:
        reference = step_at(100, before, after)
        run = run_wrong_cloud(
            correct_pid(reference),
            initial=initial,
            noise=noise,
            quantisation=quantisation,
            seed=seed,
            ticks=400,
            reference=reference,
        )
        assert run.end_contacts == 0, name
        assert run.guard_entries == 0, name
        assert abs(run.position[-1] - after) < 0.01, name  # the loop did its job
        old[name] = old_rule_trips(run.y)
    assert any(old.values()), old
