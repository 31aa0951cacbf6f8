"""EdgeCore against the real CloudEndpoint over an in-memory link with delay.

The fake cloud answers each sample k with a sequence whose element i holds the
tick it is meant for (k + 1 + i), so the value the edge applies names the
element the compensator chose.
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass, field

import pytest

from common.bind import CloudEndpoint, HelloReceived, SampleReceived
from common.compensator import ActuatorLimits, Compensator, CompensatorPolicy
from common.pid import Pid, PidParams
from common.protocol import APPLIED_HISTORY, Control, Mode, NetTuple, RejectReason, Sample, Source
from common.session import Bound, EdgeSession, Rejected
from edge_daemon.core import EdgeCore

TS_NS = 20_000_000
KEY = bytes(range(32))
CLOUD = NetTuple("203.0.113.1", 47000)
INTERNAL = NetTuple("192.168.1.20", 5000)
MAPPED = NetTuple("198.51.100.7", 23456)  # what the "NAT" shows the cloud
HORIZON = 10


def make_core(policy: CompensatorPolicy = CompensatorPolicy.ALIGNED) -> EdgeCore:
    limits = ActuatorLimits(u_min=-1e6, u_max=1e6, safe=0.0)
    session = EdgeSession(
        node_id=1,
        key_id=1,
        key=KEY,
        cloud=CLOUD,
        internal=INTERNAL,
        sample_period_us=TS_NS // 1000,
        counter_epoch=0,
    )
    return EdgeCore(
        session=session,
        compensator=Compensator(TS_NS, limits, policy),
        fallback=Pid(PidParams(u_min=-1e6, u_max=1e6)),
        reference=0.2,
        sample_period_ns=TS_NS,
    )


@dataclass
class Link:
    """Edge and cloud joined by a link delaying each direction by whole ticks plus a bit."""

    core: EdgeCore
    up_ticks: int = 0
    down_ticks: int = 0
    cloud_up: bool = True
    deliver_frac: float = 0.6  # where in the tick replies reach the edge
    reference: float = 0.2  # the cloud's reference, carried in every CONTROL
    cloud: CloudEndpoint = field(
        default_factory=lambda: CloudEndpoint({1: (1, KEY)}, counter_epoch=0)
    )
    to_cloud: deque[tuple[int, bytes]] = field(default_factory=deque)
    to_edge: deque[tuple[int, bytes]] = field(default_factory=deque)
    samples: list[Sample] = field(default_factory=list)

    def now_ns(self, tick: int, frac: float = 0.0) -> int:
        return int((tick + frac) * TS_NS)

    def send_up(self, tick: int, datagrams: list[bytes]) -> None:
        for d in datagrams:
            self.to_cloud.append((tick + self.up_ticks, d))

    def run_cloud(self, tick: int) -> None:
        now = self.now_ns(tick, 0.3) / 1e9
        while self.to_cloud and self.to_cloud[0][0] <= tick:
            _, d = self.to_cloud.popleft()
            if not self.cloud_up:
                continue
            for ev in self.cloud.receive(d, MAPPED, now):
                if isinstance(ev, HelloReceived):
                    out = self.cloud.reply_bind(
                        1, now, horizon=HORIZON, columns=100, sample_period_us=20_000, lam=0.1
                    )
                elif isinstance(ev, SampleReceived):
                    s = ev.packet.message
                    assert isinstance(s, Sample)
                    self.samples.append(s)
                    values = tuple(float(s.k + 1 + i) for i in range(HORIZON))
                    control = Control(
                        s.k, s.t_send_ns, int(now * 1e9), int(now * 1e9), Mode.DDPC, False,
                        self.reference, values,
                    )  # fmt: skip
                    out = self.cloud.send(1, control, now)
                else:
                    continue
                if out is not None:
                    self.to_edge.append((tick + self.down_ticks, out[0]))

    def deliver(self, tick: int) -> list[object]:
        events: list[object] = []
        while self.to_edge and self.to_edge[0][0] <= tick:
            _, d = self.to_edge.popleft()
            events += self.core.receive(d, CLOUD, self.now_ns(tick, self.deliver_frac))
        return events

    def run(self, ticks: range) -> list[tuple[int, float, Mode, Source]]:
        applied = []
        for k in ticks:
            if k == ticks.start and k == 0:
                self.send_up(0, self.core.start(self.now_ns(0)))
            result = self.core.tick(k, 0.2, self.now_ns(k, 0.01))
            applied.append((k, result.u, result.mode, result.choice.source))
            self.send_up(k, result.datagrams + self.core.poll(self.now_ns(k, 0.02)))
            self.run_cloud(k)
            self.deliver(k)
        return applied


@pytest.mark.parametrize("delay_ticks", [0, 1, 2, 3])
def test_aligned_policy_applies_the_element_meant_for_each_tick(delay_ticks: int) -> None:
    core = make_core()
    link = Link(core, up_ticks=delay_ticks // 2, down_ticks=delay_ticks - delay_ticks // 2)
    applied = link.run(range(60))
    ddpc = [(k, u) for k, u, mode, _ in applied if mode is Mode.DDPC]
    assert len(ddpc) > 40
    # The element the cloud computed for tick k holds the value k.
    assert all(u == float(k) for k, u in ddpc)
    assert core.session.mapped == MAPPED and core.session.nat_detected


def test_paper_policy_uses_tau_minus_one_from_first_use() -> None:
    core = make_core(CompensatorPolicy.PAPER)
    link = Link(core, up_ticks=1, down_ticks=1, deliver_frac=0.35)
    applied = link.run(range(40))
    # The reply to sample k reaches the edge at tick k+2 + 0.35 Ts after a send at
    # k + 0.01 Ts: delay 2.34 Ts, tau = 2, element tau-1 = 1 (the value for tick k+2),
    # first used at tick k+3: the paper's rounding lags exact alignment by one tick.
    steady = [(k, u) for k, u, mode, _ in applied[10:]]
    assert all(u == float(k - 1) for k, u in steady)
    aligned = Link(make_core(), up_ticks=1, down_ticks=1, deliver_frac=0.35).run(range(40))
    assert all(u == float(k) for k, u, _, _ in aligned[10:])


def test_samples_carry_the_applied_element_and_the_measured_delay() -> None:
    core = make_core()
    link = Link(core, up_ticks=1, down_ticks=0)
    link.run(range(30))
    late = [s for s in link.samples if s.k >= 10]
    assert late
    for s in late:
        assert s.mode is Mode.DDPC and s.source is Source.FRESH
        assert s.u == float(s.k)
        # Sample k-1 was answered at tick k (uplink one tick) at 0.6 Ts: delay 1.59 Ts,
        # measured on the edge's clock and reported with the k it belongs to.
        assert s.answered_k == s.k - 2
        assert s.delay_us == int(1.59 * TS_NS) // 1000
        assert s.tau == 1  # index k - (k-2) - 1


def test_silence_falls_back_then_returns_to_the_cloud() -> None:
    core = make_core()
    link = Link(core)
    link.run(range(0, 30))
    assert core.mode is Mode.DDPC
    link.cloud_up = False
    silent = link.run(range(30, 60))
    # The answer to sample 29 (ticks 30..29+N) is used fresh at 30, walked, then exhausted.
    walked = [k for k, _, mode, src in silent if src is Source.CONTINUED]
    assert walked == list(range(31, 30 + HORIZON))
    fallback = [k for k, _, mode, _ in silent if mode is Mode.FALLBACK]
    assert fallback and fallback[0] == 30 + HORIZON
    assert core.counters.fallback_entries == 1
    link.cloud_up = True
    back = link.run(range(60, 90))
    assert back[-1][2] is Mode.DDPC
    assert all(u == float(k) for k, u, mode, _ in back if mode is Mode.DDPC)


def test_fallback_takeover_is_bumpless() -> None:
    core = make_core()
    link = Link(core)
    applied = link.run(range(0, 30))
    last_cloud_u = applied[-1][1]
    link.cloud_up = False
    silent = link.run(range(30, 50))
    first_fb = next(i for i, a in enumerate(silent) if a[2] is Mode.FALLBACK)
    before = silent[first_fb - 1][1]
    # y and r are constant, so the PID output continues from the last applied value.
    assert silent[first_fb][1] == pytest.approx(before, abs=1e-9)
    assert last_cloud_u != 0.0


def test_fallback_holds_the_reference_the_cloud_sent_last() -> None:
    core = make_core()  # configured with r = 0.2, and the plant sits at y = 0.2
    link = Link(core, reference=0.3)  # the operator moved the cloud's reference
    link.run(range(0, 30))
    assert core.reference == 0.3
    link.cloud_up = False
    silent = link.run(range(30, 60))
    fallback = [u for _, u, mode, _ in silent if mode is Mode.FALLBACK]
    # r - y = 0.1 > 0: the fallback PID's integral pushes u up tick after tick (with the
    # configured r = 0.2 it would hold u still).
    assert len(fallback) > 10
    assert all(b > a for a, b in itertools.pairwise(fallback))


def test_no_samples_before_the_bind_and_bound_event_reported() -> None:
    core = make_core()
    first = core.tick(0, 0.1, 0)
    assert first.datagrams == [] and first.mode is Mode.FALLBACK
    hello = core.start(1)
    assert len(hello) == 1
    cloud = CloudEndpoint({1: (1, KEY)}, counter_epoch=0)
    events = cloud.receive(hello[0], MAPPED, 0.001)
    assert any(isinstance(ev, HelloReceived) for ev in events)
    out = cloud.reply_bind(1, 0.001, horizon=10, columns=100, sample_period_us=20_000, lam=0.1)
    assert out is not None
    notable = core.receive(out[0], CLOUD, 2_000_000)
    assert any(isinstance(e, Bound) and e.mapped == MAPPED for e in notable)
    assert len(core.tick(1, 0.1, TS_NS).datagrams) == 1


def test_bad_datagrams_are_counted_not_raised() -> None:
    core = make_core()
    core.start(0)
    assert core.receive(b"\x00" * 40, CLOUD, 1) == []
    assert core.receive(b"junk", NetTuple("10.9.9.9", 1), 2) == []
    assert sum(core.counters.drops.values()) == 2


def test_samples_carry_the_inputs_applied_at_the_previous_ticks() -> None:
    core = make_core()
    link = Link(core)
    applied = {k: u for k, u, _, _ in link.run(range(30))}
    by_k = {s.k: s for s in link.samples}
    for k in range(12, 30):
        assert by_k[k].applied == tuple(applied[k - 1 - i] for i in range(APPLIED_HISTORY))
    first = min(by_k)
    assert len(by_k[first].applied) == min(first, APPLIED_HISTORY)
    # A skipped tick: the inputs before it are not the ticks right before the next one.
    link.run(range(31, 33))
    skipped, after = link.samples[-2:]
    assert (skipped.k, skipped.applied, after.applied) == (31, (), (skipped.u,))


def test_a_policy_mismatch_reject_leaves_the_plant_to_the_fallback() -> None:
    core = make_core(CompensatorPolicy.PAPER)
    link = Link(core)
    link.run(range(10))
    assert core.mode is Mode.DDPC
    reject = link.cloud.reject(1, RejectReason.POLICY_MISMATCH)
    events = core.receive(reject, CLOUD, link.now_ns(10))
    assert [e.reason for e in events if isinstance(e, Rejected)] == [RejectReason.POLICY_MISMATCH]
    assert not core.session.bound and core.counters.rejects == 1
    # No samples while unbound; the held sequence runs out and the fallback PID takes over.
    results = [core.tick(k, 0.2, link.now_ns(k, 0.01)) for k in range(10, 10 + 2 * HORIZON)]
    assert all(not r.datagrams for r in results)
    assert results[-1].mode is Mode.FALLBACK
