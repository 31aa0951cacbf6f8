"""Algorithm 2's "Preparing information": the switch policy (cloud_pool.switching) alone, and
in the fleet (PID bootstrap, excitation check, bumpless switch, online DDPC) in in-process closed
loops at Ts = 0.02 s (no network, no delay).

``pytest tests/test_switching.py -s -k figures`` prints the measured closed-loop figures.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from pool_config import NODE_PARAMS, write_config
from switching_oracle import OracleController, OracleParams

from cloud_pool.ddpc.excitation import ExcitationReport
from cloud_pool.fleet import Answer, Fleet
from cloud_pool.ipc import Configure, Event, EventKind, NodeParams, SampleRecord
from cloud_pool.switching import PRBS_PERIOD, GapAction, SwitchParams, SwitchPolicy, prbs
from common.config import load_cloud_config
from common.pid import Pid, PidParams
from common.protocol import Mode
from lab.plant import BallBeam, BallBeamParams, LtiPlant, Plant, StateSpace, discretise_zoh

TS = 0.02
LIMIT = BallBeamParams().servo_angle_limit
BALL_PID = PidParams(u_min=-LIMIT, u_max=LIMIT)
BALL = dataclasses.replace(
    NODE_PARAMS, u_min=-LIMIT, u_max=LIMIT, reference=0.2, dither=0.0, ddpc_dither=0.0
)

#: Tuned for the ball-beam, noise-free: a 0.4 s horizon, lambda in SI units (m, rad), a tiny
#: relative ridge (at the default 1e-8 the step below overshoots 70 %: at rest the window's
#: energy is the constant 0.2 m, and the relative ridge then damps the deviations' directions).
NOISE_FREE = dataclasses.replace(
    BALL, horizon=20, columns=100, lam=1e-4, ridge=1e-10, dither=0.01, ddpc_dither=0.002
)
#: With sensor noise: longer window (averaging) and horizon, a larger lambda (less gain on
#: the noise) and a larger dither (a better signal-to-noise ratio in the window).
NOISY = dataclasses.replace(BALL, horizon=30, columns=500, lam=1e-3, dither=0.02, ddpc_dither=0.02)
SMALL = dataclasses.replace(BALL, horizon=4, columns=20, lam=1e-3)


# --------------------------------------------------------------------------- closed loop


@dataclass
class Trace:
    """One closed-loop run of one node: per tick k, the true output, applied input, mode."""

    y: list[float] = field(default_factory=list)
    u: list[float] = field(default_factory=list)
    modes: list[Mode] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    answers: list[Answer] = field(default_factory=list)

    @property
    def switch_k(self) -> int | None:
        """The sample whose answer was the first in DDPC."""
        for e in self.events:
            if (
                e.kind in (EventKind.SWITCHED_AUTO, EventKind.SWITCHED_MANUAL)
                and e.mode is Mode.DDPC
            ):
                return e.k
        return None

    def channel(self, name: str) -> np.ndarray:
        return np.array(getattr(self, name))


def run_loop(
    fleet: Fleet,
    plant: BallBeam,
    seconds: float,
    references: Sequence[tuple[float, float]] = (),
    *,
    node: int = 0,
    start: int = 0,
    u0: float = 0.0,
    trace: Trace | None = None,
) -> Trace:
    """Edge and cloud in one loop: at tick k read y(k), apply u(k) from the answer to k-1."""
    trace = Trace() if trace is None else trace
    u = u0
    for k in range(start, start + round(seconds / TS)):
        for t, r in references:
            if math.isclose(k * TS, t):
                fleet.set_reference(node, r)
        answers, events = fleet.step([SampleRecord(node, k, k, u, plant.output()[0], -1, 0)])
        plant.step([u], TS)
        trace.y.append(plant.true_position)
        trace.u.append(u)
        trace.events += events
        (answer,) = answers
        trace.answers.append(answer)
        trace.modes.append(answer.mode)
        u = answer.values[0]
    return trace


def fleet_of(params: NodeParams, node: int = 0) -> Fleet:
    fleet = Fleet()
    fleet.configure([Configure(node, params, Mode.PID, ())])
    return fleet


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
    params: NodeParams, plant: BallBeamParams, seconds: float, step_at: float, r1: float
) -> tuple[Trace, BallBeam]:
    ball = BallBeam(plant)
    trace = run_loop(fleet_of(params), ball, seconds, [(step_at, r1)])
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
    [{"blend_samples": -1}, {"recheck_every": 0}, {"max_gap": -1}, {"min_innovation": math.nan}],
)
def test_bad_switch_params_are_rejected(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        SwitchParams(**kwargs)  # type: ignore[arg-type]


def test_switch_settings_are_per_node_from_the_config_file(tmp_path: Path) -> None:
    path = write_config(tmp_path, [1])
    # The last [[nodes]] table is node 1's: these keys are its own.
    keys = "blend_samples = 7\nrecheck_every = 3\nmax_gap = 0\nmin_innovation = 0.25\n"
    path.write_text(path.read_text() + keys + "ridge = 1e-10\n")
    params = NodeParams.from_config(load_cloud_config(path).nodes[0])
    assert SwitchParams.of(params) == SwitchParams(7, 3, 0, 0.25)
    assert params.ridge == 1e-10
    # ...through the front's CONFIGURE record to the worker's fleet.
    assert NodeParams.unpack_from(params.pack(), 0) == params


# --------------------------------------------------------------------------- the policy alone


def _report(sufficient: bool) -> ExcitationReport:
    return ExcitationReport(sufficient, 10, 12, 42.0, 8, 8, 0.5 if sufficient else 1e-6, "test")


def test_policy_checks_when_due_and_rechecks_every_recheck_every() -> None:
    policy = SwitchPolicy(3, SwitchParams(blend_samples=0, recheck_every=4))
    assert not policy.check_due(0, window_full=False)
    assert policy.check_due(0, window_full=True)
    low = policy.checked(10, _report(False))
    assert low == Event(3, 10, EventKind.EXCITATION_LOW, Mode.PID, 1e-6)
    assert [k for k in range(10, 20) if policy.check_due(k, window_full=True)] == list(
        range(14, 20)
    )
    switched = policy.checked(14, _report(True))
    assert switched == Event(3, 14, EventKind.SWITCHED_AUTO, Mode.DDPC, 42.0)
    assert policy.mode is Mode.DDPC and not policy.blending
    assert policy.blend_weights(3) is None  # blend_samples = 0: DDPC at once
    assert not policy.check_due(15, window_full=True)


def test_policy_blend_ramps_over_blend_samples_ticks() -> None:
    policy = SwitchPolicy(0, SwitchParams(blend_samples=4))
    policy.checked(0, _report(True))
    ramps = [policy.blend_weights(3) for _ in range(5)]
    assert ramps[:4] == [[0.25, 0.5, 0.75], [0.5, 0.75, 1.0], [0.75, 1.0, 1.0], [1.0, 1.0, 1.0]]
    assert ramps[4] is None and not policy.blending


def test_policy_manual_modes() -> None:
    policy = SwitchPolicy(1, SwitchParams())
    checks: list[int] = []

    def check() -> ExcitationReport:
        checks.append(1)
        return _report(len(checks) > 1)

    assert policy.request(5, Mode.DDPC, samples=3, needed=10, check=check) == [
        Event(1, 5, EventKind.SWITCH_REFUSED, Mode.PID, 3.0)
    ]
    assert checks == []  # no check while the window is not full
    (low,) = policy.request(6, Mode.DDPC, samples=10, needed=10, check=check)
    assert low.kind is EventKind.EXCITATION_LOW and policy.mode is Mode.PID
    # PID by hand disarms the automatic switch...
    assert policy.request(7, Mode.PID, samples=10, needed=10, check=check) == []
    assert not policy.auto and not policy.check_due(8, window_full=True)
    # ...until DDPC is chosen, which then happens at once (with a blend).
    (on,) = policy.request(8, Mode.DDPC, samples=10, needed=10, check=check)
    assert on == Event(1, 8, EventKind.SWITCHED_MANUAL, Mode.DDPC, 42.0)
    assert policy.auto and policy.blending
    assert policy.request(9, Mode.DDPC, samples=10, needed=10, check=check) == []
    (off,) = policy.request(9, Mode.PID, samples=10, needed=10, check=check)
    assert off == Event(1, 9, EventKind.SWITCHED_MANUAL, Mode.PID, 0.0)


def test_policy_gaps_fill_restart_and_resume() -> None:
    policy = SwitchPolicy(2, SwitchParams(max_gap=3))
    assert policy.gap(3, can_fill=True) is GapAction.FILL
    assert policy.gap(3, can_fill=False) is GapAction.RESTART  # nothing sent to fill with
    assert policy.gap(4, can_fill=True) is GapAction.RESTART
    assert policy.filled(9, 3) == Event(2, 9, EventKind.GAP_FILLED, Mode.PID, 3.0)
    policy.checked(10, _report(True))
    assert policy.gap(4, can_fill=True) is GapAction.SNAPSHOT  # in DDPC: keep its predictor
    kept = (np.eye(2), np.ones((2, 1)))
    assert policy.restarted(20, 4, kept) == Event(2, 20, EventKind.GAP_RESUME, Mode.PID, 4.0)
    assert policy.mode is Mode.PID and policy.kept is kept
    assert policy.gap(9, can_fill=True) is GapAction.KEEP  # a second long gap keeps it
    assert policy.resumed(25) == [Event(2, 25, EventKind.RESUMED, Mode.DDPC, 0.0)]
    assert policy.resumed(26) == []
    policy.refilled()
    assert policy.kept is None and policy.mode is Mode.DDPC
    assert policy.restarted(40, 9, None) == Event(2, 40, EventKind.GAP_RESTART, Mode.PID, 9.0)
    policy.restore(Mode.DDPC, window_full=False)
    assert policy.mode is Mode.PID
    policy.restore(Mode.DDPC, window_full=True)
    assert policy.mode is Mode.DDPC and not policy.blending  # restored: no new blend
    assert policy.failed(50) == Event(2, 50, EventKind.FAILED, Mode.PID, 0.0)
    assert policy.mode is Mode.PID


# --------------------------------------------------------------------------- in the fleet


def _lti_loop(fleet: Fleet, n: int, *, start: int = 0, seed: int = 1) -> list[Answer]:
    """Feed n samples of a noise-free LTI plant driven by a random input."""
    rng = np.random.default_rng(seed)
    plant: Plant = LtiPlant([[0.9, 0.2], [0.0, 0.7]], [[0.0], [1.0]], [[1.0, 0.0]], ts=TS)
    out = []
    for k in range(start, start + n):
        u = float(np.clip(rng.normal(), -0.5, 0.5))
        answers, _ = fleet.step([SampleRecord(0, k, k, u, plant.output()[0], -1, 0)])
        out += answers
        plant.step([u], TS)
    return out


def test_bootstrap_answers_with_the_pid_held_over_the_horizon() -> None:
    fleet = fleet_of(SMALL)
    reference_pid = Pid(BALL_PID)
    for k, y in enumerate((0.1, 0.11, 0.13, 0.16)):
        (answer,), _ = fleet.step([SampleRecord(0, k, k, 0.0, y, -1, 0)])
        expected = reference_pid.update(0.2, y, TS)
        assert answer.mode is Mode.PID and answer.sample.k == k
        assert answer.values == (expected,) * 4


def test_switches_automatically_once_the_window_is_full_and_exciting() -> None:
    fleet = fleet_of(SMALL)
    needed = 2 * 4 + 20 - 1
    events: list[Event] = []
    modes = []
    rng = np.random.default_rng(1)
    plant = LtiPlant([[0.9, 0.2], [0.0, 0.7]], [[0.0], [1.0]], [[1.0, 0.0]], ts=TS)
    for k in range(needed + 3):
        u = float(np.clip(rng.normal(), -0.5, 0.5))
        (answer,), ev = fleet.step([SampleRecord(0, k, k, u, plant.output()[0], -1, 0)])
        events += ev
        modes.append(answer.mode)
        plant.step([u], TS)
    assert modes[: needed - 1] == [Mode.PID] * (needed - 1)
    assert modes[needed - 1 :] == [Mode.DDPC] * 4
    (event,) = events
    assert (event.k, event.kind, event.mode) == (needed - 1, EventKind.SWITCHED_AUTO, Mode.DDPC)
    assert fleet.collected(0) == needed


def test_insufficient_excitation_is_reported_instead_of_switching() -> None:
    # The node's own recheck_every (5 here, 25 by default) spaces the checks.
    fleet = fleet_of(dataclasses.replace(SMALL, recheck_every=5))
    # Ball at rest at the reference, no dither: the PID's input is 0 throughout.
    events: list[Event] = []
    for k in range(40):
        (answer,), ev = fleet.step([SampleRecord(0, k, k, 0.0, 0.2, -1, 0)])
        assert answer.mode is Mode.PID
        events += ev
    assert [e.k for e in events] == [26, 31, 36]  # first when full, then every 5 samples
    assert all(e.kind is EventKind.EXCITATION_LOW and e.value < 1e-3 for e in events)
    (refused,) = fleet.set_mode(0, Mode.DDPC)
    assert refused.kind is EventKind.EXCITATION_LOW and fleet.mode(0) is Mode.PID


def test_a_nodes_min_innovation_decides_the_switch() -> None:
    # Inputs that are almost a function of the past ones (u(k) = 0.5 u(k-1) + 1e-7 e(k)):
    # full rank, but Uf is barely excited beyond Wp. The node's threshold decides.
    kinds = {}
    for min_innovation in (1e-3, 0.0):
        fleet = fleet_of(dataclasses.replace(SMALL, min_innovation=min_innovation))
        rng = np.random.default_rng(4)
        u, events = 1.0, []
        for k in range(30):
            _, ev = fleet.step([SampleRecord(0, k, k, u, 0.2, -1, 0)])
            events += ev
            u = 0.5 * u + 1e-7 * float(rng.normal())
        kinds[min_innovation] = [(e.k, e.kind) for e in events]
    assert kinds[1e-3] == [(26, EventKind.EXCITATION_LOW)]
    assert kinds[0.0] == [(26, EventKind.SWITCHED_AUTO)]


def test_dither_makes_the_same_quiet_loop_exciting() -> None:
    params = dataclasses.replace(SMALL, dither=0.01)
    trace = run_loop(fleet_of(params), BallBeam(BallBeamParams(initial_position=0.2)), 1.0)
    assert trace.switch_k == 26
    u = trace.channel("u")
    assert 0.005 < float(np.max(np.abs(u[:26]))) < 0.03


def test_manual_switching_in_the_fleet() -> None:
    fleet = fleet_of(SMALL)
    (refused,) = fleet.set_mode(0, Mode.DDPC)
    assert (refused.kind, refused.value) == (EventKind.SWITCH_REFUSED, 0.0)
    _lti_loop(fleet, 10)
    (refused,) = fleet.set_mode(0, Mode.DDPC)
    assert (refused.kind, refused.value) == (EventKind.SWITCH_REFUSED, 10.0)
    # Choosing PID by hand disarms the automatic switch...
    assert fleet.set_mode(0, Mode.PID) == []
    answers = _lti_loop(fleet, 40, start=10)
    assert all(a.mode is Mode.PID for a in answers)
    # ...until DDPC is chosen, which then happens at once.
    (event,) = fleet.set_mode(0, Mode.DDPC)
    assert (event.k, event.kind, event.mode) == (49, EventKind.SWITCHED_MANUAL, Mode.DDPC)
    assert fleet.mode(0) is Mode.DDPC
    (back,) = fleet.set_mode(0, Mode.PID)
    assert (back.kind, back.mode) == (EventKind.SWITCHED_MANUAL, Mode.PID)


def test_long_gaps_in_the_bootstrap_restart_it_bumplessly() -> None:
    fleet = fleet_of(SMALL)
    _lti_loop(fleet, 20)
    fleet.step([SampleRecord(0, 20, 20, 0.25, 0.2, -1, 0)])
    (answer,), events = fleet.step([SampleRecord(0, 31, 31, 0.25, 0.2, -1, 0)])
    assert [(e.kind, e.value) for e in events] == [(EventKind.GAP_RESTART, 10.0)]
    assert answer.mode is Mode.PID and fleet.collected(0) == 1
    # The PID took over from the applied input: at the reference and at rest (y as before
    # the gap), its answer is that input.
    assert answer.values[0] == pytest.approx(0.25)


def test_a_nodes_max_gap_decides_filling() -> None:
    for max_gap, kind in ((2, EventKind.GAP_FILLED), (1, EventKind.GAP_RESTART)):
        fleet = fleet_of(dataclasses.replace(SMALL, max_gap=max_gap))
        fleet.step([SampleRecord(0, 0, 0, 0.0, 0.1, -1, 0)])
        _, events = fleet.step([SampleRecord(0, 3, 3, 0.0, 0.16, -1, 0)])
        assert [e.kind for e in events] == [kind]
        assert fleet.collected(0) == (4 if kind is EventKind.GAP_FILLED else 1)


# --------------------------------------------------------------------------- bumpless


def _largest_step_after_switch(blend: int) -> tuple[float, float]:
    params = dataclasses.replace(NOISE_FREE, ddpc_dither=0.0, blend_samples=blend)
    trace, _ = ball_run(params, BallBeamParams(initial_position=0.1), 4.0, 10.0, 0.2)
    k = trace.switch_k
    assert k is not None
    u = trace.channel("u")
    # u[k + 1] is the first input applied from the answer in DDPC.
    before = float(np.max(np.abs(np.diff(u[k - 30 : k + 1]))))
    after = float(np.max(np.abs(np.diff(u[k : k + 40]))))
    return before, after


def test_switch_to_ddpc_is_bumpless() -> None:
    # The dither alone moves u by 0.02 rad a tick. Switching at once (the node's
    # blend_samples = 0), DDPC's first input differs from the PID's by far more; the
    # default 25-tick blend keeps the steps small.
    before, blended = _largest_step_after_switch(25)
    _, abrupt = _largest_step_after_switch(0)
    print(f"\nlargest input step: before {before:.3f}, blended {blended:.3f}, abrupt {abrupt:.3f}")
    assert before <= 0.03
    assert abrupt > 0.3
    assert blended < 0.1


def test_fallback_to_pid_is_bumpless() -> None:
    fleet = fleet_of(NOISE_FREE)
    ball = BallBeam(BallBeamParams(initial_position=0.1))
    trace = run_loop(fleet, ball, 5.0)
    assert fleet.mode(0) is Mode.DDPC
    last = trace.answers[-1].values[0]
    fleet.set_mode(0, Mode.PID)
    after = run_loop(fleet, ball, TS, start=250, u0=last)
    assert after.modes == [Mode.PID]
    assert abs(after.answers[0].values[0] - last) < 0.02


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
    params = dataclasses.replace(BALL, auto_switch=False)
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
    params = dataclasses.replace(BALL, horizon=10, columns=100, lam=0.1, dither=0.01)
    trace, _ = ball_run(params, BallBeamParams(initial_position=0.1), 15.0, 100.0, 0.2)
    y = trace.channel("y")
    assert trace.switch_k is not None
    assert float(np.max(np.abs(y[-100:] - 0.2))) > 0.005


@pytest.mark.parametrize(("noise", "seed"), [(5e-4, 0), (5e-4, 1), (1e-3, 2)])
def test_figures_with_sensor_noise_stays_stable(noise: float, seed: int) -> None:
    plant = BallBeamParams(initial_position=0.1, noise_std=noise, seed=seed)
    ball = BallBeam(plant)
    # The node id is the dither's phase: one per seed.
    trace = run_loop(fleet_of(NOISY, node=seed), ball, 45.0, [(25.0, 0.25)], node=seed)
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
    # The pool is SISO, so this MIMO closed loop of DdpcController runs on the oracle's
    # Algorithm 2 (tests/switching_oracle.py, decentralised PID bootstrap). The steady inputs
    # are not zero here (springs), so the paper's lambda |u|^2 would leave an offset (1-2 % at
    # lambda = 1e-4); penalising increments only removes it.
    pid = (PidParams(kp=2.0, ki=4.0, kd=0.0, u_min=-20.0, u_max=20.0),) * 2
    params = OracleParams(
        horizon=15, columns=150, lam=0.0, increment_penalty=1e-3, pid=pid, dither=0.05,
        ddpc_dither=0.01,
    )  # fmt: skip
    controller = OracleController(params, reference=(0.2, -0.1))
    plant = _two_masses()
    u = np.zeros(2)
    ys = []
    for k in range(round(30.0 / TS)):
        if k == round(15.0 / TS):
            controller.r = np.array([0.2, 0.1])
        _, seq = controller.step(k, u, plant.output())
        plant.step(tuple(u), TS)
        ys.append(plant.output())
        u = seq[0]
    assert controller.switched_at == 2 * 15 + 150 - 2
    k_step = round(15.0 / TS)
    y0, y1 = np.array(ys)[:, 0], np.array(ys)[:, 1]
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
