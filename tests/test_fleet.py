"""The batched Algorithm 2 of a worker (cloud_pool.fleet), held to the independent oracle."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pool_config import NODE_PARAMS
from switching_oracle import OracleController, OracleParams

from cloud_pool import fleet as fleet_module
from cloud_pool.fleet import Answer, Fleet, clean_history
from cloud_pool.ipc import Configure, Event, EventKind, HistoryRow, NodeParams, SampleRecord
from common.pid import PidParams
from common.protocol import Mode
from lab.plant import BallBeam, BallBeamParams

PARAMS = dataclasses.replace(NODE_PARAMS, columns=40, lam=0.01)
WINDOW = PARAMS.window  # 59 samples
PLANT = BallBeamParams(substep=0.005)


class Loop:
    """Closed loops of ball-beams around one fleet (no network: u(k+1) = answer[0])."""

    def __init__(self, fleet: Fleet, ids: list[int]) -> None:
        self.fleet = fleet
        self.plants = {i: BallBeam(PLANT) for i in ids}
        self.u = dict.fromkeys(ids, 0.0)
        self.k = 0
        self.events: list[Event] = []
        self.answers: dict[int, list[Answer]] = {i: [] for i in ids}

    def sample(self, node: int) -> SampleRecord:
        y = self.plants[node].output()[0]
        return SampleRecord(node, self.k, self.k, self.u[node], y, -1, 0)

    def advance(self, answers: list[Answer]) -> None:
        for a in answers:
            self.u[a.node_id] = a.values[0]
            self.answers[a.node_id].append(a)
        for node, plant in self.plants.items():
            plant.step([self.u[node]], 0.02)
        self.k += 1

    def run(self, ticks: int, ids: list[int] | None = None) -> list[Answer]:
        out: list[Answer] = []
        for _ in range(ticks):
            send = list(self.plants) if ids is None else ids
            answers, events = self.fleet.step([self.sample(n) for n in send])
            self.events += events
            out += answers
            self.advance(answers)
        return out


def _fleet(*ids: int, params: NodeParams = PARAMS) -> Fleet:
    f = Fleet()
    f.configure([Configure(i, dataclasses.replace(params, reference=0.2 + 0.01 * i), Mode.PID, ())
                 for i in ids])  # fmt: skip
    return f


@pytest.mark.parametrize("ddpc_dither", [0.0, 0.005])
def test_matches_the_independent_oracle(ddpc_dither: float) -> None:
    ids = [0, 1, 2]
    params = dataclasses.replace(PARAMS, ddpc_dither=ddpc_dither)
    fleet = _fleet(*ids, params=params)
    oracles = {
        i: OracleController(
            OracleParams(
                horizon=PARAMS.horizon,
                columns=PARAMS.columns,
                lam=PARAMS.lam,
                pid=(PidParams(9.0, 3.0, 7.5, 10.0, -0.8, 0.8),),
                dither=params.dither,
                ddpc_dither=params.ddpc_dither,
                dither_seed=i,
            ),
            reference=0.2 + 0.01 * i,
        )
        for i in ids
    }
    loop = Loop(fleet, ids)
    worst = 0.0
    for _ in range(300):
        samples = [loop.sample(i) for i in ids]
        answers, events = fleet.step(samples)
        loop.events += events
        for a, s in zip(answers, samples, strict=True):
            mode, sequence = oracles[a.node_id].step(s.k, (s.u,), (s.y,))
            assert mode is a.mode, f"node {a.node_id} tick {s.k}"
            worst = max(worst, float(np.max(np.abs(sequence[:, 0] - a.values))))
        loop.advance(answers)
    switched = [e for e in loop.events if e.kind is EventKind.SWITCHED_AUTO]
    assert len(switched) == 3 and all(e.k == WINDOW - 1 for e in switched)
    assert worst < 1e-6


def _to_ddpc(ids: list[int], ticks: int = WINDOW + PARAMS.blend_samples + 40) -> Loop:
    loop = Loop(_fleet(*ids), ids)
    loop.run(ticks)
    for i in ids:
        assert loop.fleet.mode(i) is Mode.DDPC
    return loop


def test_skipped_samples_still_enter_the_window() -> None:
    a = _to_ddpc([5])
    b = Loop(_fleet(5), [5])
    b.run(a.k)  # same plant, same answers: b is a's twin
    assert b.answers[5][-1].values == pytest.approx(a.answers[5][-1].values, abs=1e-9)
    s1 = a.sample(5)
    a.plants[5].step([a.u[5]], 0.02)
    a.k += 1
    s2 = a.sample(5)
    together, _ = a.fleet.step([s1, s2])  # the worker fell behind: both arrive at once
    assert [(x.sample.k, x.skipped) for x in together] == [(s2.k, 1)]
    assert together[0].collected == WINDOW
    b.fleet.step([s1])
    alone, _ = b.fleet.step([s2])
    assert together[0].values == pytest.approx(alone[0].values, abs=1e-9)


def test_short_gap_is_filled_and_ddpc_continues() -> None:
    loop = _to_ddpc([1])
    loop.run(3, ids=[])  # three samples lost on the way up
    answers = loop.run(5)
    assert [e.kind for e in loop.events[-3:] if e.node_id == 1][-1] is EventKind.GAP_FILLED
    assert all(a.mode is Mode.DDPC for a in answers)
    assert answers[-1].collected == WINDOW


def test_long_gap_in_ddpc_resumes_on_the_kept_predictor() -> None:
    loop = _to_ddpc([1])
    loop.run(PARAMS.max_gap + 20, ids=[])  # the edge went silent
    before = len(loop.events)
    answers = loop.run(WINDOW + 5)
    kinds = [e.kind for e in loop.events[before:]]
    assert kinds[0] is EventKind.GAP_RESUME
    assert EventKind.RESUMED in kinds and EventKind.GAP_RESTART not in kinds
    modes = [a.mode for a in answers]
    # PID only until a new past vector w_p exists (N samples), DDPC from then on.
    assert modes[: PARAMS.horizon - 1] == [Mode.PID] * (PARAMS.horizon - 1)
    assert modes[PARAMS.horizon :] == [Mode.DDPC] * (len(modes) - PARAMS.horizon)
    assert answers[-1].collected == WINDOW
    # This loop is not settled (y swings a few cm about r = 0.21): the ball stays on the
    # beam with room to spare, bridge and resume included.
    assert all(0.1 < a.sample.y < 0.3 for a in answers)


def _resuming() -> Loop:
    """A node in DDPC, silent for a long gap, back for N + 2 samples: DDPC on the kept predictor."""
    loop = _to_ddpc([1])
    loop.run(PARAMS.max_gap + 20, ids=[])
    loop.run(PARAMS.horizon + 2)
    assert loop.answers[1][-1].mode is Mode.DDPC and loop.fleet.collected(1) < WINDOW
    return loop


def test_pid_by_hand_while_resuming_stays_pid() -> None:
    loop = _resuming()
    loop.fleet.set_mode(1, Mode.PID)
    before = len(loop.events)
    answers = loop.run(WINDOW + 5)
    assert {a.mode for a in answers} == {Mode.PID}
    assert EventKind.RESUMED not in [e.kind for e in loop.events[before:]]


def test_a_failing_resume_falls_back_to_pid_until_the_window_is_full(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    loop = _resuming()

    def failing(*args: object, **kwargs: object) -> np.ndarray:
        raise np.linalg.LinAlgError("singular")

    monkeypatch.setattr(fleet_module, "control_law", failing)
    answers = loop.run(3)
    assert [a.mode for a in answers] == [Mode.PID] * 3
    assert loop.fleet.mode(1) is Mode.PID
    assert EventKind.FAILED in [e.kind for e in loop.events[-3:]]


def test_long_gap_in_bootstrap_restarts_it() -> None:
    loop = Loop(_fleet(1), [1])
    loop.run(20)
    loop.run(PARAMS.max_gap + 1, ids=[])
    answers = loop.run(3)
    assert loop.events[-1].kind is EventKind.GAP_RESTART
    assert answers[-1].collected == 3


def test_restore_from_history_resumes_ddpc_at_once() -> None:
    loop = _to_ddpc([3])
    history = tuple(HistoryRow(a.sample.k, a.sample.u, a.sample.y) for a in loop.answers[3])
    restored = Fleet()
    events = restored.configure(
        [Configure(3, dataclasses.replace(PARAMS, reference=0.23), Mode.DDPC, history)]
    )
    assert [(e.kind, e.mode, e.value) for e in events] == [
        (EventKind.RESTORED, Mode.DDPC, float(WINDOW))
    ]
    nxt = loop.sample(3)
    original, _ = loop.fleet.step([nxt])
    again, _ = restored.step([nxt])
    assert again[0].mode is Mode.DDPC and again[0].collected == WINDOW
    assert again[0].values == pytest.approx(original[0].values, abs=1e-7)


def test_restore_after_a_long_gap_keeps_only_what_follows_it() -> None:
    rows = [HistoryRow(k, 0.0, 0.1) for k in range(50)]
    after = 50 + PARAMS.max_gap + 1  # one sample more lost than a gap that is filled
    rows += [HistoryRow(k, 0.0, 0.1) for k in range(after, after + 30)]
    f = Fleet()
    events = f.configure([Configure(1, PARAMS, Mode.DDPC, tuple(rows))])
    assert events[0].mode is Mode.PID and events[0].value == 30.0
    assert f.collected(1) == 30


def test_clean_history() -> None:
    rows = [HistoryRow(3, 1.0, 10.0), HistoryRow(1, 0.0, 0.0), HistoryRow(3, 1.0, 10.0)]
    rows.append(HistoryRow(4, float("nan"), 0.0))
    assert clean_history(rows, 10, max_gap=5) == [(0.0, 0.0), (0.5, 5.0), (1.0, 10.0)]
    assert clean_history(rows, 2, max_gap=5) == [(0.5, 5.0), (1.0, 10.0)]
    # The node's own max_gap decides: a one-sample gap is too long for max_gap = 0.
    assert clean_history(rows, 10, max_gap=0) == [(1.0, 10.0)]


def test_manual_modes() -> None:
    loop = Loop(_fleet(1), [1])
    loop.run(10)
    assert loop.fleet.set_mode(1, Mode.DDPC)[0].kind is EventKind.SWITCH_REFUSED
    loop.fleet.set_mode(1, Mode.PID)  # hold PID: no automatic switch
    answers = loop.run(WINDOW + 10)
    assert {a.mode for a in answers} == {Mode.PID}
    events = loop.fleet.set_mode(1, Mode.DDPC)
    assert events[0].kind is EventKind.SWITCHED_MANUAL and events[0].mode is Mode.DDPC
    assert loop.run(1)[0].mode is Mode.DDPC
    assert loop.fleet.set_mode(1, Mode.PID)[0].kind is EventKind.SWITCHED_MANUAL
    assert loop.run(1)[0].mode is Mode.PID


def test_bad_and_unknown_samples_are_counted() -> None:
    f = _fleet(1)
    f.step([SampleRecord(1, 5, 0, 0.0, 0.1, -1, 0)])
    answers, events = f.step(
        [
            SampleRecord(1, 5, 0, 0.0, 0.1, -1, 0),  # duplicate
            SampleRecord(1, 4, 0, 0.0, 0.1, -1, 0),  # reordered
            SampleRecord(1, 6, 0, float("nan"), 0.1, -1, 0),
            SampleRecord(99, 1, 0, 0.0, 0.1, -1, 0),
        ]
    )
    assert answers == []
    assert f.stale == 2 and f.unknown == 1
    assert {e.kind for e in events} == {EventKind.REJECTED, EventKind.UNKNOWN_NODE}
    assert f.set_reference(42, 0.1)[0].kind is EventKind.UNKNOWN_NODE


def test_nodes_with_other_weights_get_their_own_batch() -> None:
    f = Fleet()
    f.configure(
        [
            Configure(1, PARAMS, Mode.PID, ()),
            Configure(2, dataclasses.replace(PARAMS, lam=0.5), Mode.PID, ()),
        ]
    )
    loop = Loop(f, [1, 2])
    loop.run(WINDOW + 30)
    assert f.mode(1) is Mode.DDPC and f.mode(2) is Mode.DDPC
    assert f._nodes[1].block is not f._nodes[2].block


def test_a_failing_node_does_not_take_its_batch_down(monkeypatch: pytest.MonkeyPatch) -> None:
    loop = _to_ddpc([1, 2])
    real = Fleet._compute

    def flaky(block, items, committed):  # type: ignore[no-untyped-def]
        if any(node.node_id == 2 for node, _, _ in items):
            raise np.linalg.LinAlgError("not positive definite")
        return real(block, items, committed)

    monkeypatch.setattr(Fleet, "_compute", staticmethod(flaky))
    answers = loop.run(1)
    by_node = {a.node_id: a for a in answers}
    assert by_node[1].mode is Mode.DDPC and by_node[2].mode is Mode.PID
    assert [e.kind for e in loop.events if e.node_id == 2][-1] is EventKind.FAILED
    assert fleet_module.Fleet.collected(loop.fleet, 2) == 0


@pytest.mark.parametrize("ddpc_dither", [0.0, 0.01])
def test_delay_aware_repeats_committed_inputs(ddpc_dither: float) -> None:
    # Committed inputs go back as sent: the dither in them is not added a second time.
    params = dataclasses.replace(PARAMS, delay_aware=True, ddpc_dither=ddpc_dither)
    f = Fleet()
    f.configure([Configure(1, params, Mode.PID, ())])
    loop = Loop(f, [1])
    loop.run(WINDOW + PARAMS.blend_samples + 5)
    prev = loop.answers[1][-1]
    s = loop.sample(1)
    delayed = s._replace(delay_ns=2 * PARAMS.sample_period_ns + 1)  # two ticks committed
    answers, _ = f.step([delayed])
    assert answers[0].values[:2] == pytest.approx(prev.values[1:3])


def test_a_long_gap_in_a_step_barely_moves_the_ball_off_its_path() -> None:
    # The PID that bridges a long gap must take over with the ball's velocity in its
    # derivative: restarted at zero, the derivative builds up to -Kd v within a few
    # samples and brakes the moving ball hard (16 mm off the gap-free path here, 9 mm
    # with the velocity carried over).
    def path(gap: bool) -> np.ndarray:
        loop = _to_ddpc([1])
        loop.fleet.set_reference(1, 0.25)
        loop.run(8)  # the ball is moving
        lost = PARAMS.max_gap + 5
        loop.run(lost, ids=[] if gap else None)
        loop.run(60)
        if gap:
            assert EventKind.GAP_RESUME in [e.kind for e in loop.events]
        return np.array([a.sample.y for a in loop.answers[1][-60:]])

    assert np.max(np.abs(path(gap=True) - path(gap=False))) < 0.012


def test_a_short_gap_is_filled_with_the_inputs_the_edge_applied() -> None:
    # The edge's own figures win over the plan: its guard or fallback may have overridden
    # the sequence. Ticks older than what the sample carries take the planned input.
    loop = _to_ddpc([1])
    sent = loop.answers[1][-1]
    loop.run(3, ids=[])  # three samples lost on the way up
    rec = loop.sample(1)._replace(applied=(0.03, 0.02))  # u(k-1), u(k-2): not what was sent
    loop.fleet.step([rec])
    node = loop.fleet._nodes[1]
    lost = [u for u, _ in list(node.recent)[-4:-1]]  # oldest first: ticks k-3, k-2, k-1
    assert lost == [sent.values[0], 0.02, 0.03]


# --- a real sensor ------------------------------------------------------------------------------

#: The shipped DDPC settings (common/defaults.py) and the paper's plain method (j = 100, the
#: window slides on every sample, y unfiltered), with the tests' PID and limits.
SHIPPED = dataclasses.replace(
    NODE_PARAMS, horizon=20, columns=400, lam=1e-3, ddpc_dither=0.005, gate_max_age=30_000,
    prefilter_hz=8.0,
)  # fmt: skip
PAPER = dataclasses.replace(SHIPPED, columns=100, gate_max_age=0, prefilter_hz=0.0)


def _noisy_step(params: NodeParams, seed: int) -> tuple[float, float]:
    """Overshoot and IAE (mm, mm s) of a 5 cm step after 20 s at rest, on a 1 mm sensor."""
    fleet = Fleet()
    fleet.configure([Configure(1, params, Mode.PID, ())])
    plant = BallBeam(
        BallBeamParams(
            substep=0.005, initial_position=0.05, noise_std=0.001, quantisation=0.0005, seed=seed
        )
    )
    u, k_step, errors = 0.0, 1500, []
    for k in range(2000):
        if k == k_step:
            fleet.set_reference(1, 0.25)
        answers, _ = fleet.step([SampleRecord(1, k, k, u, plant.output()[0], -1, 0)])
        u = answers[0].values[0]
        plant.step([u], 0.02)
        if k >= k_step:
            errors.append(plant.true_position - 0.25)
    e = np.array(errors)
    return float(e.max()) * 1e3, float(np.abs(e).sum() * 0.02) * 1e3


def test_on_a_noisy_sensor_the_gated_filtered_window_keeps_the_step_clean() -> None:
    """1 mm of noise, 0.5 mm ADC, a 15 cm start: the shipped DDPC steps cleanly, the plain
    window of the paper overshoots by centimetres on the same plants (measured: 38-48 mm)."""
    shipped = [_noisy_step(SHIPPED, seed) for seed in (0, 1, 2)]
    paper = [_noisy_step(PAPER, seed) for seed in (0, 1, 2)]
    assert all(overshoot <= 25.0 for overshoot, _ in shipped), shipped
    assert max(overshoot for overshoot, _ in paper) > 25.0, paper
    assert max(iae for _, iae in shipped) < min(iae for _, iae in paper), (shipped, paper)
