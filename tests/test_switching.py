"""Algorithm 2's "Preparing information": PID bootstrap, excitation check, bumpless switch,
then online DDPC, in-process closed loops at Ts = 0.02 s (no network, no delay).

``pytest tests/test_switching.py -s -k figures`` prints the measured closed-loop figures.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pytest

from cloud_pool.switching import (
    PRBS_PERIOD,
    ControlOutput,
    ExcitationInsufficient,
    RejectReason,
    SampleGap,
    SampleRejected,
    Switched,
    SwitchingController,
    SwitchingParams,
    SwitchReason,
    SwitchRefused,
    prbs,
)
from common.pid import Pid, PidParams
from common.plant import BallBeam, BallBeamParams, LtiPlant, Plant, StateSpace, discretise_zoh
from common.protocol import Mode

TS = 0.02
LIMIT = BallBeamParams().servo_angle_limit
BALL_PID = (PidParams(u_min=-LIMIT, u_max=LIMIT),)

#: Tuned for the ball-beam, noise-free (see the module docstring of cloud_pool.switching and
#: the report): a 0.4 s horizon, lambda in SI units (m, rad), a tiny relative ridge.
NOISE_FREE = SwitchingParams(
    horizon=20,
    columns=100,
    lam=1e-4,
    ridge=1e-10,
    pid=BALL_PID,
    bootstrap_dither=0.01,
    ddpc_dither=0.002,
)
#: With sensor noise: longer window (averaging) and horizon, a larger lambda (less gain on
#: the noise) and a larger dither (a better signal-to-noise ratio in the window).
NOISY = SwitchingParams(
    horizon=30,
    columns=500,
    lam=1e-3,
    ridge=1e-8,
    pid=BALL_PID,
    bootstrap_dither=0.02,
    ddpc_dither=0.02,
)


# --------------------------------------------------------------------------- closed loop


@dataclass
class Trace:
    """One closed-loop run: per tick k, the true outputs, applied inputs and references."""

    y: list[tuple[float, ...]] = field(default_factory=list)
    u: list[tuple[float, ...]] = field(default_factory=list)
    r: list[tuple[float, ...]] = field(default_factory=list)
    modes: list[Mode] = field(default_factory=list)
    events: list[object] = field(default_factory=list)
    switch_k: int | None = None

    def channel(self, name: str, i: int = 0) -> np.ndarray:
        return np.array([row[i] for row in getattr(self, name)])


def run_loop(
    controller: SwitchingController,
    plant: Plant,
    seconds: float,
    references: Sequence[tuple[float, float | Sequence[float]]] = (),
    truth: object = None,
) -> Trace:
    """Edge and cloud in one loop: at tick k read y(k), apply u(k) from the answer to k-1."""
    trace = Trace()
    u: tuple[float, ...] = (0.0,) * plant.n_inputs
    changes = sorted(references, key=lambda item: item[0])
    for k in range(round(seconds / TS)):
        for t, r in changes:
            if math.isclose(k * TS, t):
                controller.set_reference(r)
        out = controller.step(k, u, plant.output())
        assert isinstance(out, ControlOutput)
        plant.step(u, TS)
        trace.y.append((plant.true_position,) if isinstance(plant, BallBeam) else plant.output())
        trace.u.append(u)
        trace.r.append(controller.status.reference)
        trace.modes.append(out.mode)
        for event in out.events:
            trace.events.append(event)
            if isinstance(event, Switched) and event.mode is Mode.DDPC and trace.switch_k is None:
                trace.switch_k = k
        u = out.sequence[0]
    return trace


@dataclass(frozen=True)
class StepFigures:
    """Response to a reference step at tick ``k0`` (true position)."""

    overshoot: float  # fraction of the step size
    settling_s: float  # from the step to the last exit from the band
    band: float  # m
    steady_error: float  # mean |r - y| over the last second (m)


def step_figures(y: np.ndarray, k0: int, k1: int, r0: float, r1: float, band: float) -> StepFigures:
    seg = y[k0:k1]
    step = r1 - r0
    peak = seg.max() if step > 0 else seg.min()
    outside = np.flatnonzero(np.abs(seg - r1) > band)
    return StepFigures(
        overshoot=max(0.0, (peak - r1) / step),
        settling_s=(outside[-1] + 1) * TS if outside.size else 0.0,
        band=band,
        steady_error=float(np.mean(np.abs(seg[-50:] - r1))),
    )


def ball_run(
    params: SwitchingParams, plant: BallBeamParams, seconds: float, step_at: float, r1: float
) -> tuple[Trace, BallBeam]:
    ball = BallBeam(plant)
    controller = SwitchingController(params, reference=0.2)
    trace = run_loop(controller, ball, seconds, [(step_at, r1)])
    return trace, ball


# --------------------------------------------------------------------------- PRBS and params


def test_prbs15_is_a_maximal_length_sequence() -> None:
    bits = [prbs(t, seed=0) for t in range(PRBS_PERIOD)]
    assert set(bits) == {-1.0, 1.0}
    assert bits.count(1.0) == 2**14  # a maximal-length sequence has one more 1 than 0
    assert prbs(PRBS_PERIOD + 5, 0) == prbs(5, 0)
    # Two-valued autocorrelation: N at lag 0, -1 at every other lag (checked on a few lags).
    a = np.array(bits)
    for lag in (1, 2, 7, 100, 12345):
        assert float(a @ np.roll(a, lag)) == -1.0
    assert [prbs(t, 1) for t in range(50)] != bits[:50]
    assert [prbs(t, 0, channel=1) for t in range(50)] != bits[:50]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"pid": ()},
        {"horizon": 0},
        {"blend_samples": -1},
        {"bootstrap_dither": -0.1},
        {"ddpc_dither": math.nan},
        {"sample_period": 0.0},
        {"recheck_every": 0},
    ],
)
def test_bad_params_are_rejected(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        SwitchingParams(**kwargs)  # type: ignore[arg-type]


def test_mimo_needs_one_pid_per_output() -> None:
    with pytest.raises(ValueError, match="p == m"):
        SwitchingController(SwitchingParams(pid=BALL_PID), n_outputs=2)
    with pytest.raises(ValueError, match="2 finite"):
        SwitchingController(SwitchingParams(pid=BALL_PID * 2), reference=(0.1, 0.2, 0.3))


# --------------------------------------------------------------------------- bootstrap


SMALL = SwitchingParams(horizon=4, columns=20, lam=1e-3, pid=BALL_PID)


def test_bootstrap_answers_with_the_pid_held_over_the_horizon() -> None:
    controller = SwitchingController(SMALL, reference=0.2)
    reference_pid = Pid(BALL_PID[0])
    for k, y in enumerate((0.1, 0.11, 0.13, 0.16)):
        out = controller.step(k, (0.0,), (y,))
        assert isinstance(out, ControlOutput)
        expected = reference_pid.update(0.2, y, TS)
        assert out.mode is Mode.PID and out.k == k
        assert out.sequence == ((expected,),) * 4


def test_stale_misshapen_and_non_finite_samples_are_dropped() -> None:
    controller = SwitchingController(SMALL)
    assert isinstance(controller.step(5, (0.0,), (0.1,)), ControlOutput)
    assert controller.step(5, (0.0,), (0.1,)) == SampleRejected(5, RejectReason.STALE)
    assert controller.step(3, (0.0,), (0.1,)) == SampleRejected(3, RejectReason.STALE)
    assert controller.step(6, (0.0, 1.0), (0.1,)) == SampleRejected(6, RejectReason.SHAPE)
    assert controller.step(6, (math.nan,), (0.1,)) == SampleRejected(6, RejectReason.NOT_FINITE)
    assert controller.status.samples == 1
    assert isinstance(controller.step(6, (0.0,), (0.1,)), ControlOutput)


def _excite(
    controller: SwitchingController, n: int, *, start: int = 0, seed: int = 1
) -> list[ControlOutput]:
    """Feed n samples of a noise-free LTI plant driven by a random input."""
    rng = np.random.default_rng(seed)
    plant = LtiPlant([[0.9, 0.2], [0.0, 0.7]], [[0.0], [1.0]], [[1.0, 0.0]], ts=TS)
    outs = []
    for k in range(start, start + n):
        u = (float(rng.normal()),)
        out = controller.step(k, u, plant.output())
        assert isinstance(out, ControlOutput)
        outs.append(out)
        plant.step(u, TS)
    return outs


def test_switches_automatically_once_the_window_is_full_and_exciting() -> None:
    controller = SwitchingController(SMALL)
    needed = 2 * 4 + 20 - 1
    outs = _excite(controller, needed + 3)
    assert all(o.mode is Mode.PID and not o.events for o in outs[: needed - 1])
    switch = outs[needed - 1]
    assert switch.mode is Mode.DDPC
    (event,) = switch.events
    assert isinstance(event, Switched)
    assert (event.k, event.mode, event.reason) == (needed - 1, Mode.DDPC, SwitchReason.AUTO)
    assert event.excitation is not None and event.excitation.sufficient
    assert all(o.mode is Mode.DDPC for o in outs[needed:])
    assert controller.status.samples == controller.status.needed == needed


def test_insufficient_excitation_is_reported_instead_of_switching() -> None:
    params = SwitchingParams(horizon=4, columns=20, lam=1e-3, pid=BALL_PID, recheck_every=5)
    controller = SwitchingController(params, reference=0.2)
    # Ball at rest at the reference, no dither: the PID's input is 0 throughout.
    reports = []
    for k in range(40):
        out = controller.step(k, (0.0,), (0.2,))
        assert isinstance(out, ControlOutput) and out.mode is Mode.PID
        reports += [(k, e) for e in out.events]
    assert [k for k, _ in reports] == [26, 31, 36]  # first when full, then every 5 samples
    assert all(isinstance(e, ExcitationInsufficient) for _, e in reports)
    event = reports[0][1]
    assert isinstance(event, ExcitationInsufficient)
    assert not event.report.sufficient and "not persistently exciting" in event.report.reason
    refused = controller.set_mode(Mode.DDPC)
    assert isinstance(refused, ExcitationInsufficient)
    assert controller.mode is Mode.PID


def test_dither_makes_the_same_quiet_loop_exciting() -> None:
    params = SwitchingParams(horizon=4, columns=20, lam=1e-3, pid=BALL_PID, bootstrap_dither=0.01)
    controller = SwitchingController(params, reference=0.2)
    ball = BallBeam(BallBeamParams(initial_position=0.2))
    trace = run_loop(controller, ball, 1.0)
    assert trace.switch_k == 26
    u = trace.channel("u")
    assert 0.005 < float(np.max(np.abs(u[:26]))) < 0.03


def test_manual_switching() -> None:
    controller = SwitchingController(SMALL)
    assert controller.set_mode(Mode.DDPC) == SwitchRefused(samples=0, needed=27)
    _excite(controller, 10)
    assert controller.set_mode(Mode.DDPC) == SwitchRefused(samples=10, needed=27)
    # Choosing PID by hand disarms the automatic switch...
    assert controller.set_mode(Mode.PID) is None
    assert not controller.status.auto_switch
    outs = _excite(controller, 40, start=10)
    assert all(o.mode is Mode.PID and not o.events for o in outs)
    # ...until DDPC is chosen, which then happens at once.
    event = controller.set_mode(Mode.DDPC)
    assert isinstance(event, Switched) and event.reason is SwitchReason.MANUAL
    assert event.k == 49 and controller.mode is Mode.DDPC
    back = controller.set_mode(Mode.PID, k=50)
    assert back == Switched(50, Mode.PID, SwitchReason.MANUAL, None)
    with pytest.raises(ValueError, match="PID or DDPC"):
        controller.set_mode(Mode.FALLBACK)


def test_committed_inputs_are_repeated_and_the_rest_optimised() -> None:
    controller = SwitchingController(SMALL)
    _excite(controller, 30)
    assert controller.mode is Mode.DDPC
    out = controller.step(30, (0.1,), (0.05,), committed=[[0.3], [-0.2]])
    assert isinstance(out, ControlOutput)
    assert out.sequence[:2] == ((0.3,), (-0.2,))


# --------------------------------------------------------------------------- lost samples


def test_short_gaps_are_filled_from_the_sent_sequence() -> None:
    controller = SwitchingController(SMALL)
    first = controller.step(0, (0.0,), (0.10,))
    assert isinstance(first, ControlOutput)
    out = controller.step(3, (0.0,), (0.16,))
    assert isinstance(out, ControlOutput)
    assert out.events == (SampleGap(first=1, last=2, filled=True),)
    u, y = controller.ddpc.window.samples()
    assert controller.status.samples == 4
    np.testing.assert_allclose(y[:, 0], [0.10, 0.12, 0.14, 0.16])
    np.testing.assert_allclose(u[1:3, 0], [first.sequence[0][0], first.sequence[1][0]])


def test_long_gaps_restart_the_bootstrap_bumplessly() -> None:
    controller = SwitchingController(SMALL)
    _excite(controller, 30)
    assert controller.mode is Mode.DDPC
    assert isinstance(controller.step(30, (0.25,), (0.2,)), ControlOutput)
    out = controller.step(41, (0.25,), (0.2,))
    assert isinstance(out, ControlOutput)
    assert out.events == (SampleGap(first=31, last=40, filled=False),)
    assert out.mode is Mode.PID and controller.status.samples == 1
    # The PID took over from the applied input: at the reference and at rest (y as before
    # the gap), its answer is that input.
    assert out.sequence[0][0] == pytest.approx(0.25)


# --------------------------------------------------------------------------- bumpless


def _largest_step_after_switch(blend: int) -> tuple[float, float]:
    params = SwitchingParams(
        horizon=20,
        columns=100,
        lam=1e-4,
        ridge=1e-10,
        pid=BALL_PID,
        bootstrap_dither=0.01,
        blend_samples=blend,
    )
    trace, _ = ball_run(params, BallBeamParams(initial_position=0.1), 4.0, 10.0, 0.2)
    assert trace.switch_k is not None
    u = trace.channel("u")
    before = float(np.max(np.abs(np.diff(u[trace.switch_k - 30 : trace.switch_k + 1]))))
    after = float(np.max(np.abs(np.diff(u[trace.switch_k : trace.switch_k + 40]))))
    return before, after


def test_switch_to_ddpc_is_bumpless() -> None:
    # The dither alone moves u by 0.02 rad a tick. Switching at once, DDPC's first input
    # differs from the PID's by ~0.75 rad; the 25-tick blend keeps steps near 0.06 rad.
    before, blended = _largest_step_after_switch(25)
    _, abrupt = _largest_step_after_switch(0)
    assert before <= 0.03
    assert abrupt > 0.5
    assert blended < 0.1


def test_fallback_to_pid_is_bumpless() -> None:
    controller = SwitchingController(NOISE_FREE, reference=0.2)
    ball = BallBeam(BallBeamParams(initial_position=0.1))
    trace = run_loop(controller, ball, 5.0)
    assert controller.mode is Mode.DDPC
    u_last = trace.u[-1][0]
    out = controller.step(250, (u_last,), ball.output())
    assert isinstance(out, ControlOutput)
    controller.set_mode(Mode.PID)
    ball.step((u_last,), TS)
    after = controller.step(251, out.sequence[0], ball.output())
    assert isinstance(after, ControlOutput) and after.mode is Mode.PID
    assert abs(after.sequence[0][0] - out.sequence[0][0]) < 0.02


# --------------------------------------------------------------------------- ball-beam


def test_figures_noise_free_switch_hold_and_step() -> None:
    trace, ball = ball_run(NOISE_FREE, BallBeamParams(initial_position=0.1), 30.0, 15.0, 0.25)
    needed = 2 * 20 + 100 - 1
    assert trace.switch_k == needed - 1  # as soon as 2N + j - 1 samples exist
    y = trace.channel("y")
    k_step = round(15.0 / TS)
    hold = float(np.max(np.abs(y[trace.switch_k + 100 : k_step] - 0.2)))
    fig = step_figures(y, k_step, len(y), 0.2, 0.25, band=0.001)
    print(
        f"\nnoise-free N=20 j=100 lam=1e-4: switch at k={trace.switch_k} "
        f"(t={trace.switch_k * TS:.2f} s), hold |y-r| <= {hold * 1000:.3f} mm from 2 s after; "
        f"0.20->0.25 m step: overshoot {fig.overshoot:.1%}, settling (+-1 mm) "
        f"{fig.settling_s:.2f} s, steady error {fig.steady_error * 1000:.3f} mm"
    )
    assert hold < 0.005
    assert fig.overshoot < 0.15
    assert fig.settling_s < 2.0
    assert fig.steady_error < 2e-4
    assert ball.end_stop_hits == 0


def test_figures_pid_alone_for_comparison() -> None:
    params = SwitchingParams(pid=BALL_PID, auto_switch=False)
    trace, _ = ball_run(params, BallBeamParams(initial_position=0.1), 30.0, 15.0, 0.25)
    assert all(mode is Mode.PID for mode in trace.modes)
    y = trace.channel("y")
    first = step_figures(y, 0, round(15.0 / TS), 0.1, 0.2, band=0.002)
    second = step_figures(y, round(15.0 / TS), len(y), 0.2, 0.25, band=0.001)
    print(
        f"\nPID (9, 3, 7.5) alone: 0.10->0.20 m overshoot {first.overshoot:.1%}, settling "
        f"(+-2 mm) {first.settling_s:.2f} s; 0.20->0.25 m overshoot {second.overshoot:.1%}, "
        f"settling (+-1 mm) {second.settling_s:.2f} s, steady error "
        f"{second.steady_error * 1000:.3f} mm"
    )
    assert first.steady_error < 2e-3 and second.steady_error < 1e-3


def test_papers_lambda_is_far_too_lazy_in_si_units() -> None:
    # lambda = 0.1 on rad^2 against m^2 errors: the optimum barely moves the beam, the
    # closed loop's slowest pole sits within 1e-4 of z = 1 and the ball drifts.
    params = SwitchingParams(horizon=10, columns=100, lam=0.1, pid=BALL_PID, bootstrap_dither=0.01)
    trace, _ = ball_run(params, BallBeamParams(initial_position=0.1), 15.0, 100.0, 0.2)
    y = trace.channel("y")
    assert trace.switch_k is not None
    assert float(np.max(np.abs(y[-100:] - 0.2))) > 0.005


@pytest.mark.parametrize(("noise", "seed"), [(5e-4, 0), (5e-4, 1), (1e-3, 2)])
def test_figures_with_sensor_noise_stays_stable(noise: float, seed: int) -> None:
    plant = BallBeamParams(initial_position=0.1, noise_std=noise, seed=seed)
    params = dataclasses.replace(NOISY, dither_seed=seed)
    trace, ball = ball_run(params, plant, 45.0, 25.0, 0.25)
    needed = 2 * 30 + 500 - 1
    assert trace.switch_k == needed - 1
    y = trace.channel("y")
    k_step = round(25.0 / TS)
    hold = float(np.max(np.abs(y[trace.switch_k + 150 : k_step] - 0.2)))
    fig = step_figures(y, k_step, len(y), 0.2, 0.25, band=0.005)
    tail = float(np.max(np.abs(y[-250:] - 0.25)))
    print(
        f"\nnoise {noise * 1000:.1f} mm (seed {seed}), N=30 j=500 lam=1e-3: hold |y-r| <= "
        f"{hold * 1000:.2f} mm; step overshoot {fig.overshoot:.1%}, settling (+-5 mm) "
        f"{fig.settling_s:.2f} s, last 5 s |y-r| <= {tail * 1000:.2f} mm"
    )
    assert ball.end_stop_hits == 0
    assert hold < 0.005 and tail < 0.005


# --------------------------------------------------------------------------- MIMO


def _two_masses() -> LtiPlant:
    """Two coupled mass-spring-dampers, both forces acting on both masses (n = 4, m = p = 2)."""
    k1, c1, k2, c2, kc = 4.0, 2.0, 6.0, 3.0, 1.0
    model = StateSpace(
        a=(
            (0.0, 1.0, 0.0, 0.0),
            (-(k1 + kc), -c1, kc, 0.0),
            (0.0, 0.0, 0.0, 1.0),
            (kc, 0.0, -(k2 + kc), -c2),
        ),
        b=((0.0, 0.0), (1.0, 0.3), (0.0, 0.0), (0.2, 1.0)),
        c=((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0)),
        d=((0.0, 0.0), (0.0, 0.0)),
    )
    return LtiPlant.from_state_space(discretise_zoh(model, TS))


def test_figures_mimo_plant_reaches_both_references() -> None:
    # The steady inputs are not zero here (springs), so the paper's lambda |u|^2 would
    # leave an offset (1-2 % at lambda = 1e-4); penalising increments only removes it.
    pid = (PidParams(kp=2.0, ki=4.0, kd=0.0, u_min=-20.0, u_max=20.0),) * 2
    params = SwitchingParams(
        horizon=15,
        columns=150,
        lam=0.0,
        increment_penalty=1e-3,
        pid=pid,
        bootstrap_dither=0.05,
        ddpc_dither=0.01,
    )
    controller = SwitchingController(params, reference=(0.2, -0.1))
    trace = run_loop(controller, _two_masses(), 30.0, [(15.0, (0.2, 0.1))])
    assert trace.switch_k == 2 * 15 + 150 - 2
    k_step = round(15.0 / TS)
    y0, y1 = trace.channel("y", 0), trace.channel("y", 1)
    held = max(
        float(np.max(np.abs(y0[k_step - 100 : k_step] - 0.2))),
        float(np.max(np.abs(y1[k_step - 100 : k_step] + 0.1))),
    )
    fig = step_figures(y1, k_step, len(y1), -0.1, 0.1, band=0.004)
    coupling = float(np.max(np.abs(y0[k_step:] - 0.2)))
    final = max(float(np.max(np.abs(y0[-100:] - 0.2))), float(np.max(np.abs(y1[-100:] - 0.1))))
    print(
        f"\nMIMO 2x2 (N=15 j=150 mu=1e-3): before the step |y-r| <= {held * 1000:.2f} mm; "
        f"output 1 -0.1->0.1: overshoot {fig.overshoot:.1%}, settling (+-2 %) "
        f"{fig.settling_s:.2f} s; output 0 disturbed by {coupling * 1000:.1f} mm; "
        f"last 2 s |y-r| <= {final * 1000:.2f} mm"
    )
    assert held < 0.004 and final < 0.004
    assert fig.settling_s < 3.0
