"""Plant simulators: the nonlinear ball-beam, its linearisation, the LTI plant, plant files."""

from __future__ import annotations

import math
import re
import statistics
from pathlib import Path

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from common.schema import ConfigError
from lab.plant import (
    BallBeam,
    BallBeamParams,
    EndStop,
    LtiPlant,
    Plant,
    StateSpace,
    discretise_zoh,
    linearised_state_space,
    load_plant,
    paper_state_space,
    plant_from_mapping,
)

TS = 0.02


def _hold(plant: BallBeam, u: float, seconds: float) -> None:
    for _ in range(round(seconds / TS)):
        plant.step((u,), TS)


# --------------------------------------------------------------------------- parameters


def test_defaults_are_the_papers_table() -> None:
    p = BallBeamParams()
    assert (p.beam_length, p.gear_radius, p.ball_radius) == (0.4, 0.04, 0.015)
    assert (p.ball_inertia, p.ball_mass, p.gravity) == (9.9e-6, 0.11, 9.81)
    # Eq. (21) by hand: 0.11 * 0.04 * 9.81 / (0.4 * (9.9e-6 / 0.015**2 + 0.11)).
    assert p.acceleration_gain == pytest.approx(0.043164 / (0.4 * 0.154), rel=1e-12)


@pytest.mark.parametrize(
    ("key", "value", "allowed"),
    [
        ("beam_length", 0.0, "number in (0, 10]"),
        ("servo_damping", -0.1, "number in (0, 10]"),
        ("noise_std", -1e-3, "number in [0, 1]"),
        ("servo_angle_limit", 2.0, "number in (0, 1.5708]"),
        ("seed", 1.5, "integer in [0, 9223372036854775807]"),
        ("initial_position", 0.5, "at most beam_length = 0.4"),
        ("gear_radius", 0.5, "below beam_length = 0.4"),
        ("ball_mass", math.nan, "number in (0, 100]"),
    ],
)
def test_params_are_range_checked(key: str, value: float, allowed: str) -> None:
    # The schema engine's words, as for every configuration file.
    with pytest.raises(
        ConfigError, match=f"^BallBeamParams: {key}: got .*; allowed: {re.escape(allowed)}$"
    ):
        BallBeamParams(**{key: value})  # type: ignore[arg-type]


# --------------------------------------------------------------------------- ball-beam dynamics


def test_positive_gear_angle_moves_the_ball_towards_positive_y() -> None:
    plant = BallBeam(BallBeamParams(initial_position=0.2))
    _hold(plant, 0.1, 0.5)
    assert plant.true_position > 0.2
    assert plant.velocity > 0.0
    plant.reset()
    _hold(plant, -0.1, 0.5)
    assert plant.true_position < 0.2


def _linear_mismatch(amplitude: float) -> tuple[float, float]:
    """Worst |y_nonlinear - y_linear| and worst |y - y0| over 1 s of a 1.5 Hz command."""
    params = BallBeamParams(initial_position=0.2)
    plant = BallBeam(params)
    model = LtiPlant.from_state_space(
        discretise_zoh(linearised_state_space(params), TS), x0=(0.2, 0.0, 0.0, 0.0)
    )
    mismatch = motion = 0.0
    for k in range(50):
        u = amplitude * math.sin(2 * math.pi * 1.5 * k * TS)
        plant.step((u,), TS)
        model.step((u,), TS)
        assert plant.gear_angle == pytest.approx(model.state[2], rel=1e-6, abs=1e-12)
        mismatch = max(mismatch, abs(plant.output()[0] - model.output()[0]))
        motion = max(motion, abs(plant.output()[0] - 0.2))
    return mismatch, motion


def test_small_angles_match_the_linearised_model() -> None:
    mismatch, motion = _linear_mismatch(0.002)
    assert mismatch < 1e-3 * motion
    # What remains is the nonlinearity (alpha'^2 and sin): it shrinks with the square
    # of the amplitude, whereas a wrong gain or sign in either model would shrink linearly.
    big_mismatch, big_motion = _linear_mismatch(0.02)
    assert big_motion == pytest.approx(10 * motion, rel=0.02)
    assert big_mismatch == pytest.approx(100 * mismatch, rel=0.02)


def _reference_nonlinear(
    params: BallBeamParams, commands: list[float], *, centrifugal: bool
) -> list[float]:
    """Eq. (19) plus the linear servo, integrated independently by scipy (no limits hit)."""
    k_eff = params.ball_inertia / params.ball_radius**2 + params.ball_mass
    ratio = params.gear_radius / params.beam_length
    wn, zeta = params.servo_natural_frequency, params.servo_damping

    def rhs(_t: float, s: np.ndarray, cmd: float) -> list[float]:
        gamma, gamma_dot, theta, theta_dot = s
        alpha, alpha_dot = theta * ratio, theta_dot * ratio
        spin = params.ball_mass * gamma * alpha_dot**2 if centrifugal else 0.0
        gamma_ddot = (spin - params.ball_mass * params.gravity * math.sin(alpha)) / k_eff
        theta_ddot = wn * wn * (cmd - theta) - 2 * zeta * wn * theta_dot
        return [gamma_dot, gamma_ddot, theta_dot, theta_ddot]

    state = np.array([params.beam_length - params.initial_position, 0.0, 0.0, 0.0])
    ys = []
    for cmd in commands:
        sol = scipy.integrate.solve_ivp(
            rhs, (0.0, TS), state, args=(cmd,), rtol=1e-11, atol=1e-13, method="DOP853"
        )
        state = sol.y[:, -1]
        ys.append(params.beam_length - state[0])
    return ys


def test_large_motion_matches_eq_19_with_the_centrifugal_term() -> None:
    # A fast +-0.3 rad, 3 Hz gear oscillation: beam angle rate up to ~0.6 rad/s, within
    # the servo's rate limit (10 rad/s) and angle limit, so eq. (19) is all there is.
    params = BallBeamParams(initial_position=0.3)
    commands = [0.3 * math.sin(2 * math.pi * 3 * k * TS) for k in range(50)]
    plant = BallBeam(params)
    ys = []
    for cmd in commands:
        plant.step((cmd,), TS)
        ys.append(plant.true_position)
        assert not plant.servo.rate_limited and not plant.servo.angle_limited
    full = _reference_nonlinear(params, commands, centrifugal=True)
    without = _reference_nonlinear(params, commands, centrifugal=False)
    error = max(abs(a - b) for a, b in zip(ys, full, strict=True))
    effect = max(abs(a - b) for a, b in zip(full, without, strict=True))
    assert error < 1e-8
    # Dropping the alpha'^2 term would be caught: its effect dwarfs the error.
    assert effect > 100 * error


def test_servo_tracks_a_small_step_like_a_second_order_loop() -> None:
    params = BallBeamParams()
    plant = BallBeam(params)
    wn, zeta = params.servo_natural_frequency, params.servo_damping
    angles = []
    for _ in range(20):
        plant.step((0.1,), TS)
        angles.append(plant.gear_angle)
    # Peak overshoot of a zeta = 0.8 second-order step: exp(-pi zeta / sqrt(1 - zeta^2)).
    overshoot = math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert max(angles) == pytest.approx(0.1 * (1 + overshoot), rel=0.02)
    assert angles[-1] == pytest.approx(0.1, rel=1e-3)
    assert not plant.servo.rate_limited  # 0.1 rad peaks near 2 rad/s
    assert wn == 40.0


def test_servo_angle_and_rate_limits_hold() -> None:
    params = BallBeamParams(initial_position=0.2)
    plant = BallBeam(params)
    rates, angles, rate_flags = [], [], []
    for k in range(40):
        cmd = 3.0 if (k // 10) % 2 == 0 else -3.0  # far beyond 45 deg
        plant.step((cmd,), TS)
        s = plant.servo
        rates.append(abs(s.rate))
        angles.append(abs(s.angle))
        rate_flags.append(s.rate_limited)
        assert s.command == cmd and s.angle_limited
    assert max(angles) <= params.servo_angle_limit
    assert max(angles) == pytest.approx(params.servo_angle_limit)
    assert max(rates) <= params.servo_rate_limit
    assert any(rate_flags)
    # Rate limited: 45 deg takes at least limit / rate = 79 ms.
    plant.reset()
    plant.step((3.0,), 0.06)
    assert plant.gear_angle <= params.servo_rate_limit * 0.06 + 1e-12


@pytest.mark.parametrize(
    ("u", "stop", "where"), [(0.3, EndStop.HIGH, 0.4), (-0.3, EndStop.LOW, 0.0)]
)
def test_end_stops_hold_the_ball(u: float, stop: EndStop, where: float) -> None:
    plant = BallBeam(BallBeamParams(initial_position=0.2))
    assert plant.end_stop is EndStop.NONE
    _hold(plant, u, 3.0)
    assert plant.end_stop is stop
    assert plant.true_position == where
    assert plant.velocity == 0.0
    assert plant.end_stop_hits == 1
    _hold(plant, u, 1.0)  # keeps pushing into the stop: stays, no new impact
    assert plant.true_position == where and plant.end_stop_hits == 1
    _hold(plant, -u, 1.0)  # tilting back releases it
    assert plant.end_stop is EndStop.NONE
    assert 0.0 < plant.true_position < 0.4


def test_reset_restores_the_initial_state() -> None:
    plant = BallBeam(BallBeamParams(initial_position=0.05))
    _hold(plant, -0.5, 2.0)
    plant.reset()
    assert plant.true_position == 0.05 and plant.velocity == 0.0
    assert plant.gear_angle == 0.0 and plant.end_stop_hits == 0
    assert plant.output() == (0.05,)


def test_level_beam_is_an_equilibrium_anywhere() -> None:
    plant = BallBeam(BallBeamParams(initial_position=0.37))
    _hold(plant, 0.0, 5.0)
    assert plant.true_position == 0.37


def test_sensor_noise_is_gaussian_seeded_and_idempotent() -> None:
    plant = BallBeam(BallBeamParams(initial_position=0.2, noise_std=1e-3, seed=7))
    samples = []
    for _ in range(4000):
        plant.step((0.0,), TS)
        assert plant.output() == plant.output()
        samples.append(plant.output()[0])
    assert statistics.fmean(samples) == pytest.approx(0.2, abs=1e-4)  # 4 sigma of the mean
    assert statistics.stdev(samples) == pytest.approx(1e-3, rel=0.05)
    plant.reset()
    again = []
    for _ in range(10):
        plant.step((0.0,), TS)
        again.append(plant.output()[0])
    assert again == samples[:10]
    other = BallBeam(BallBeamParams(initial_position=0.2, noise_std=1e-3, seed=8))
    other.step((0.0,), TS)
    assert other.output()[0] != samples[0]


def test_noise_free_by_default() -> None:
    plant = BallBeam(BallBeamParams(initial_position=0.2))
    _hold(plant, 0.05, 0.3)
    assert plant.output() == (plant.true_position,)


def test_quantisation_rounds_to_the_step() -> None:
    q = 0.001
    plant = BallBeam(BallBeamParams(initial_position=0.1, quantisation=q))
    seen = set()
    for _ in range(100):
        plant.step((0.1,), TS)
        y = plant.output()[0]
        assert abs(y - plant.true_position) <= q / 2 + 1e-12
        assert y / q == pytest.approx(round(y / q), abs=1e-9)
        seen.add(y)
    assert len(seen) > 10


@pytest.mark.parametrize(
    ("u", "dt"), [((0.1, 0.2), TS), ((math.nan,), TS), ((0.1,), 0.0), ((0.1,), math.inf), ((), TS)]
)
def test_ball_beam_rejects_bad_steps(u: tuple[float, ...], dt: float) -> None:
    with pytest.raises(ValueError):
        BallBeam().step(u, dt)


def test_both_plants_satisfy_the_protocol() -> None:
    assert isinstance(BallBeam(), Plant)
    assert isinstance(LtiPlant([[1.0]], [[1.0]], [[1.0]], ts=TS), Plant)


# --------------------------------------------------------------------------- linear models


def test_paper_state_space_is_as_printed() -> None:
    k = BallBeamParams().acceleration_gain
    ss = paper_state_space()
    assert ss.a[1] == (0.0, 0.0, -k, 0.0)
    assert ss.a[0] == (0.0, 1.0, 0.0, 0.0) and ss.a[2] == (0.0, 0.0, 0.0, 1.0)
    assert ss.a[3] == (0.0,) * 4  # x4' = u: the paper's u is theta''
    assert ss.b == ((0.0,), (0.0,), (0.0,), (1.0,))
    assert ss.c == ((1.0, 0.0, 0.0, 0.0),) and ss.ts is None


@pytest.mark.parametrize("ts", [0.001, 0.02, 0.5])
def test_zoh_matches_scipy(ts: float) -> None:
    model = linearised_state_space()
    d = discretise_zoh(model, ts)
    n = len(model.a)
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n] = model.a
    aug[:n, n:] = model.b
    phi = scipy.linalg.expm(aug * ts)
    np.testing.assert_allclose(d.a, phi[:n, :n], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(d.b, phi[:n, n:], rtol=1e-12, atol=1e-12)
    assert d.ts == ts


def test_zoh_of_a_random_mimo_model_matches_scipy() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(3, 3)) * 5, rng.normal(size=(3, 2))
    model = StateSpace(
        a=tuple(map(tuple, a)), b=tuple(map(tuple, b)), c=((1.0, 0.0, 0.0),), d=((0.0, 0.0),)
    )
    d = discretise_zoh(model, 0.3)
    aug = np.zeros((5, 5))
    aug[:3, :3], aug[:3, 3:] = a, b
    phi = scipy.linalg.expm(aug * 0.3)
    np.testing.assert_allclose(d.a, phi[:3, :3], rtol=1e-10)
    np.testing.assert_allclose(d.b, phi[:3, 3:], rtol=1e-10)
    with pytest.raises(ValueError, match="already discrete"):
        discretise_zoh(d, 0.3)


# --------------------------------------------------------------------------- LTI plant


def test_lti_plant_steps_a_known_mimo_system() -> None:
    a = [[0.5, 0.1], [0.0, 0.9]]
    b = [[1.0, 0.0], [0.5, 2.0]]
    c = [[1.0, 0.0], [1.0, 1.0]]
    d = [[0.0, 0.3], [0.0, 0.0]]
    plant = LtiPlant(a, b, c, d, ts=0.1, x0=[1.0, -1.0])
    assert (plant.n_inputs, plant.n_outputs) == (2, 2)
    assert plant.output() == pytest.approx((1.0, 0.0))  # no input held yet
    rng = np.random.default_rng(0)
    x = np.array([1.0, -1.0])
    for _ in range(20):
        u = rng.normal(size=2)
        plant.step(tuple(u), 0.1)
        x = np.array(a) @ x + np.array(b) @ u
        np.testing.assert_allclose(plant.state, x, rtol=1e-12)
        # The feedthrough acts on the input still on the hold.
        np.testing.assert_allclose(plant.output(), np.array(c) @ x + np.array(d) @ u, rtol=1e-12)
    plant.reset()
    assert plant.state == (1.0, -1.0)


def test_lti_plant_insists_on_its_period_and_input_size() -> None:
    plant = LtiPlant([[1.0]], [[0.5]], [[2.0]], ts=TS)
    with pytest.raises(ValueError, match="period"):
        plant.step((1.0,), 0.01)
    with pytest.raises(ValueError, match="1 finite"):
        plant.step((1.0, 2.0), TS)
    with pytest.raises(ValueError, match="1 finite"):
        plant.step((math.inf,), TS)
    plant.step((1.0,), TS)
    assert plant.output() == (1.0,)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"a": [[1.0, 0.0]], "b": [[1.0]], "c": [[1.0]]}, "'A' must be square"),
        (
            {"a": [[1.0]], "b": [[1.0], [2.0]], "c": [[1.0]]},
            "'B' must be n x m = 1 x any, got 2 x 1",
        ),
        ({"a": [[1.0]], "b": [[1.0]], "c": [[1.0, 2.0]]}, "'C' must be p x n = any x 1"),
        (
            {"a": [[1.0]], "b": [[1.0]], "c": [[1.0]], "d": [[1.0, 1.0]]},
            "'D' must be p x m = 1 x 1",
        ),
        ({"a": [[math.nan]], "b": [[1.0]], "c": [[1.0]]}, "'A' entries"),
        ({"a": [], "b": [[1.0]], "c": [[1.0]]}, "'A' must be a non-empty"),
        (
            {"a": [[1.0]], "b": [[1.0]], "c": [[1.0]], "ts": 0.0},
            r"^LtiPlant: Ts: got number 0.0; allowed: number in \(0, 3600\]$",
        ),
    ],
)
def test_lti_plant_validates_its_matrices(kwargs: dict[str, object], message: str) -> None:
    kwargs = {"ts": TS, **kwargs}
    with pytest.raises(ValueError, match=message):
        LtiPlant(**kwargs)  # type: ignore[arg-type]


def test_from_state_space_needs_a_discrete_model() -> None:
    with pytest.raises(ValueError, match="continuous"):
        LtiPlant.from_state_space(linearised_state_space())


# --------------------------------------------------------------------------- plant files


def test_ball_beam_file_overrides_parameters(tmp_path: Path) -> None:
    path = tmp_path / "bb.toml"
    path.write_text(
        'kind = "ball_beam"\nnoise_std = 0.0005\nseed = 3\ninitial_position = 0.25\n'
        "servo_natural_frequency = 60\n"
    )
    plant = load_plant(path)
    assert isinstance(plant, BallBeam)
    assert plant.params == BallBeamParams(
        noise_std=0.0005, seed=3, initial_position=0.25, servo_natural_frequency=60
    )
    assert plant.params.beam_length == 0.4


def test_lti_file_builds_a_mimo_plant(tmp_path: Path) -> None:
    path = tmp_path / "lti.toml"
    path.write_text(
        'kind = "lti"\nTs = 0.02\nA = [[0.9, 0.0], [0.0, 0.8]]\nB = [[1.0, 0.0], [0.0, 1.0]]\n'
        "C = [[1.0, 0.0], [0.0, 1.0]]\nx0 = [1.0, 2.0]\n"
    )
    plant = load_plant(path)
    assert isinstance(plant, LtiPlant)
    assert (plant.n_inputs, plant.n_outputs, plant.ts) == (2, 2, 0.02)
    plant.step((0.0, 1.0), 0.02)
    assert plant.output() == pytest.approx((0.9, 2.6))


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ('kind = "ball_beam"\nnoise = 0.1\n', r"noise: unknown key; allowed keys: .*noise_std"),
        (
            'kind = "ball_beam"\nnoise_std = "small"\n',
            r"noise_std: got string 'small'; allowed: number in \[0, 1\]",
        ),
        ('kind = "ball_beam"\nnoise_std = true\n', r"noise_std: got boolean True; allowed: number"),
        (
            'kind = "ball_beam"\nbeam_length = 20.0\n',
            r"beam_length: got number 20.0; allowed: number in \(0, 10\]",
        ),
        ('kind = "ball_beam"\nbeam_length = 0.03\n', r"gear_radius: .*below beam_length = 0.03"),
        ('kind = "ball_beam"\nseed = 1.5\n', r"seed: got number 1.5; allowed: integer"),
        (
            'kind = "pendulum"\n',
            r"kind: got string 'pendulum'; allowed: one of \"ball_beam\", \"lti\"",
        ),
        ("noise_std = 0.1\n", r"kind: required key missing; allowed: one of"),
        ('kind = "lti"\nTs = 0.02\nA = [[1.0]]\nB = [[1.0]]\n', r"C: required key missing"),
        (
            'kind = "lti"\nTs = 0.02\nA = [[1.0]]\nB = [[1.0]]\nC = [[1.0]]\nE = 1\n',
            "E: unknown key",
        ),
        (
            'kind = "lti"\nTs = -1\nA = [[1.0]]\nB = [[1.0]]\nC = [[1.0]]\n',
            r"Ts: got integer -1; allowed: number in \(0, 3600\]",
        ),
        ('kind = "lti"\nTs = 1\nA = [[1.0]]\nB = [["x"]]\nC = [[1.0]]\n', r"'B' entries"),
        (
            'kind = "lti"\nTs = 1\nA = [[1.0]]\nB = [[1.0]]\nC = [[1.0]]\nx0 = 3\n',
            r"'x0' must be a list of n = 1",
        ),
        (
            'kind = "lti"\nTs = 1\nA = [[1.0]]\nB = [[1.0]]\nC = [[1.0]]\nx0 = [1, 2]\n',
            r"'x0' must be a list of n = 1 numbers",
        ),
        ("kind = = 3\n", "not valid TOML"),
    ],
)
def test_bad_plant_files_are_rejected_naming_file_and_key(
    tmp_path: Path, text: str, pattern: str
) -> None:
    path = tmp_path / "plant.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=pattern) as info:
        load_plant(path)
    assert str(info.value).startswith(f"{path}: ")


def test_mapping_errors_name_the_source() -> None:
    with pytest.raises(
        ConfigError, match=r"^site-7: gravity: got number -9.81; allowed: number in"
    ):
        plant_from_mapping({"kind": "ball_beam", "gravity": -9.81}, source="site-7")
