"""The shared PID: parallel form, filtered derivative on measurement, anti-windup, bumpless
transfer, and the paper's gains closing the loop on the nonlinear ball-beam."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from common import defaults
from common.pid import Pid, PidParams
from lab.plant import BallBeam, BallBeamParams

TS = defaults.SAMPLE_PERIOD_S


def test_defaults_are_the_papers_gains() -> None:
    p = PidParams()
    assert (p.kp, p.ki, p.kd) == (9.0, 3.0, 7.5)
    assert p.derivative_filter_n == defaults.PID_DERIVATIVE_FILTER_N
    assert p.filter_time == pytest.approx(7.5 / (9.0 * 10.0))


def test_proportional_and_integral_terms() -> None:
    pid = Pid(PidParams(kp=2.0, ki=0.5, kd=0.0))
    # u = Kp e + Ki * sum(e dt) over the previous samples (forward Euler).
    assert pid.update(1.0, 0.0, 0.1) == pytest.approx(2.0)
    assert pid.update(1.0, 0.0, 0.1) == pytest.approx(2.0 + 0.05)
    assert pid.update(1.0, 0.0, 0.1) == pytest.approx(2.0 + 0.10)
    assert pid.integral == pytest.approx(0.15)


def test_reference_step_gives_no_derivative_kick() -> None:
    pid = Pid(PidParams(ki=0.0))
    pid.update(0.0, 0.1, TS)
    before = pid.update(0.0, 0.1, TS)
    after = pid.update(0.2, 0.1, TS)  # r jumps, y does not move
    assert after - before == pytest.approx(9.0 * 0.2)


def test_filtered_derivative_converges_to_minus_kd_times_the_rate() -> None:
    params = PidParams(kp=1.0, ki=0.0, kd=2.0, derivative_filter_n=5.0)
    pid = Pid(params)
    rate, outputs = 0.3, []
    for k in range(1000):  # 50 Tf
        y = rate * k * TS
        outputs.append(pid.update(y, y, TS))  # e = 0: only the derivative acts
    assert outputs[0] == 0.0  # no previous sample: no derivative yet
    assert outputs[-1] == pytest.approx(-2.0 * rate, rel=1e-9)
    # First-order lag of time constant Tf: after one sample, dt/(Tf+dt) of the final value.
    tf = params.filter_time
    assert outputs[1] == pytest.approx(-2.0 * rate * TS / (tf + TS), rel=1e-9)


def test_output_limits_and_conditional_integration() -> None:
    pid = Pid(PidParams(kp=1.0, ki=1.0, kd=0.0, u_min=-0.5, u_max=0.5))
    for _ in range(500):  # 10 s at a large positive error: saturated high
        assert pid.update(2.0, 0.0, TS) == 0.5
    # The integral did not wind up while saturated...
    assert pid.integral == 0.0
    # ...so the output leaves the limit as soon as the error changes sign.
    assert pid.update(0.0, 0.1, TS) == pytest.approx(-0.1)


def test_integration_continues_when_the_error_unwinds_the_saturation() -> None:
    pid = Pid(PidParams(kp=1.0, ki=1.0, kd=0.0, u_min=-1.0, u_max=1.0))
    pid.track(1.0, 0.0, 0.5)  # integral 1.5: saturated high at e = 0
    pid.update(0.0, -0.5, TS)  # 0.5 + 1.5 = 2 > 1 with e > 0: frozen
    assert pid.integral == pytest.approx(1.5)
    pid.update(0.0, 0.4, TS)  # -0.4 + 1.5 = 1.1 > 1 but e < 0 unwinds it: integrates
    assert pid.integral == pytest.approx(1.5 - 0.4 * TS)
    pid.update(0.0, 3.0, TS)  # -3 + 1.5 saturates low with e < 0: frozen
    assert pid.integral == pytest.approx(1.5 - 0.4 * TS)


def test_track_without_dt_makes_the_next_update_return_the_applied_input() -> None:
    pid = Pid()
    for k in range(50):
        pid.update(0.2, 0.1 + 0.001 * k, TS)
    pid.track(0.37, 0.2, 0.15)
    assert pid.update(0.2, 0.15, TS) == pytest.approx(0.37, abs=1e-12)


def test_track_every_sample_keeps_the_derivative_warm() -> None:
    # While someone else drives the ball at a steady 0.1 m/s, the tracking PID's filter
    # converges to -Kd * 0.1; taking over then continues from the applied input.
    pid = Pid()
    u_applied = 0.05
    y = 0.0
    for _ in range(100):
        y += 0.1 * TS
        pid.track(u_applied, 0.2, y, TS)
    y += 0.1 * TS
    u = pid.update(0.2, y, TS)
    # One sample of a running PID: only the change of Kp e (and Ki e dt) separates them.
    assert u == pytest.approx(u_applied - 9.0 * 0.1 * TS, abs=1e-9)


def test_peek_is_the_next_update_and_changes_nothing() -> None:
    pid = Pid(PidParams(u_min=-0.8, u_max=0.8))
    for i in range(30):
        y = 0.1 + 0.004 * i
        before = pid.integral
        peeked = [pid.peek(0.2, y, TS) for _ in range(3)]
        assert pid.integral == before
        assert peeked == [pid.update(0.2, y, TS)] * 3
    with pytest.raises(ValueError, match="finite"):
        pid.peek(0.2, math.nan, TS)


def test_reset_to_starts_from_the_given_input() -> None:
    pid = Pid()
    for _ in range(20):
        pid.update(0.2, 0.0, TS)
    pid.reset_to(-0.1)
    assert pid.update(0.3, 0.3, TS) == pytest.approx(-0.1)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"kp": -1.0},
        {"ki": math.nan},
        {"kd": 1.0, "kp": 0.0},
        {"derivative_filter_n": 0.0},
        {"u_min": 1.0, "u_max": 1.0},
        {"u_min": math.nan},
    ],
)
def test_bad_params_are_rejected(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        PidParams(**kwargs)


@pytest.mark.parametrize(("r", "y", "dt"), [(0.0, 0.0, 0.0), (0.0, 0.0, -TS), (math.nan, 0.0, TS)])
def test_update_rejects_bad_samples(r: float, y: float, dt: float) -> None:
    with pytest.raises(ValueError):
        Pid().update(r, y, dt)


# --------------------------------------------------------------------------- closed loop


@dataclass(frozen=True)
class StepFigures:
    """Step response figures of the true ball position."""

    overshoot: float  # fraction of the step
    settling_s: float  # last exit from the +-2 % band
    final_error: float  # |r - y| at the end (m)
    end_stop_hits: int


def run_pid(params: BallBeamParams, seconds: float = 25.0, r: float = 0.2) -> StepFigures:
    """The paper's PID (9.0, 3.0, 7.5) on the nonlinear ball-beam, limits at the servo's."""
    plant = BallBeam(params)
    limit = params.servo_angle_limit
    pid = Pid(PidParams(u_min=-limit, u_max=limit))
    step = r - params.initial_position
    trace = []
    for _ in range(round(seconds / TS)):
        u = pid.update(r, plant.output()[0], TS)
        plant.step((u,), TS)
        trace.append(plant.true_position)
    peak = max(trace) if step > 0 else min(trace)
    outside = [i for i, y in enumerate(trace) if abs(y - r) > 0.02 * abs(step)]
    return StepFigures(
        overshoot=(peak - r) / step,
        settling_s=(outside[-1] + 1) * TS if outside else 0.0,
        final_error=abs(trace[-1] - r),
        end_stop_hits=plant.end_stop_hits,
    )


@pytest.mark.parametrize("start", [0.0, 0.1, 0.35])
def test_papers_pid_brings_the_ball_to_0_2_m(start: float) -> None:
    figures = run_pid(BallBeamParams(initial_position=start))
    # Measured (noise-free): 12-14 % overshoot, 2 % settling 8.0-8.1 s, no stop hit.
    assert figures.final_error < 1e-4
    assert figures.overshoot < 0.2
    assert figures.settling_s < 9.0
    assert figures.end_stop_hits == 0


def test_papers_pid_with_sensor_noise_stays_near_the_reference() -> None:
    figures = run_pid(BallBeamParams(initial_position=0.1, noise_std=1e-3, seed=5))
    assert figures.final_error < 5e-3
    assert figures.end_stop_hits == 0
