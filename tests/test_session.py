"""An EdgeSession and a CloudEndpoint over a fake in-memory link with a fake NAT."""

from __future__ import annotations

import hmac
import struct
from collections import deque
from collections.abc import Sequence
from typing import TypeVar

import pytest

from common.bind import (
    BindCreated,
    BindMoved,
    CloudEndpoint,
    GoodbyeReceived,
    HelloReceived,
    RebindRequired,
    SampleReceived,
)
from common.bind import Dropped as CloudDropped
from common.bind import Event as CloudEvent
from common.defaults import HELLO_INTERVAL_S, HELLO_RETRY_MAX_S, HELLO_RETRY_S
from common.protocol import (
    Control,
    Direction,
    DropReason,
    Goodbye,
    Hello,
    Mode,
    MsgType,
    NetTuple,
    Packet,
    RejectReason,
    Sample,
    Source,
    TagKey,
    open_datagram,
)
from common.session import (
    Bound,
    CloudGoodbye,
    ControlReceived,
    Dropped,
    EdgeSession,
    Event,
    Rejected,
)

NODE, KEY_ID, KEY = 7, 70, bytes(range(32))
CLOUD = NetTuple("198.51.100.1", 9000)
INTERNAL = NetTuple("192.168.1.10", 40000)
EDGE_EPOCH, CLOUD_EPOCH = 1_700_000_000, 1_700_000_100


class Nat:
    """A port-restricted NAT: one mapping at a time; packets to a dead mapping are lost."""

    def __init__(self, host: str = "203.0.113.7", port: int = 50000) -> None:
        self.host, self.port = host, port

    @property
    def mapped(self) -> NetTuple:
        return NetTuple(self.host, self.port)

    def rebind(self) -> None:
        self.port += 1


class Link:
    """Edge <-> NAT <-> cloud, delivered in order, with a minimal cloud front that answers."""

    def __init__(self, edge: EdgeSession, nat: Nat | None = None, cloud_epoch: int = CLOUD_EPOCH):
        self.edge = edge
        self.nat = nat or Nat()
        self.cloud = new_cloud(cloud_epoch)
        self.up = self.down = True
        self.cloud_events: list[CloudEvent] = []
        self.edge_events: list[Event] = []
        self.delivered_down: list[bytes] = []
        self.hellos_sent: list[float] = []
        self._queue: deque[tuple[bool, bytes, NetTuple]] = deque()

    def edge_sends(self, datagrams: list[bytes], now: float) -> None:
        for d in datagrams:
            self._queue.append((True, d, CLOUD))
        self.flush(now)

    def tick(self, k: int, now: float) -> None:
        """The daemon's tick: timers first, then one sample."""
        self.edge_sends(self.edge.poll(now), now)
        self.edge_sends([self.edge.sample(make_sample(k, now), now)], now)

    def advance(self, until: float) -> None:
        """Fire the edge's timers up to ``until`` (no samples)."""
        while (t := self.edge.next_timer()) is not None and t <= until:
            self.edge_sends(self.edge.poll(t), t)

    def flush(self, now: float) -> None:
        while self._queue:
            up, datagram, to = self._queue.popleft()
            if up:
                if is_hello(datagram):
                    self.hellos_sent.append(now)
                if self.up:
                    self._cloud_receives(datagram, now)
            elif self.down and to == self.nat.mapped:
                self.delivered_down.append(datagram)
                self.edge_events += self.edge.receive(datagram, CLOUD, now)
                for d in self.edge.poll(now):  # sans-I/O: timers may be due after input
                    self._queue.append((True, d, CLOUD))

    def _cloud_receives(self, datagram: bytes, now: float) -> None:
        for ev in self.cloud.receive(datagram, self.nat.mapped, now):
            self.cloud_events.append(ev)
            if isinstance(ev, HelloReceived):
                out = self.cloud.reply_bind(
                    ev.node_id, now, horizon=10, columns=100, sample_period_us=20_000, lam=0.1
                )
                assert out is not None
                self._queue.append((False, *out))
            elif isinstance(ev, SampleReceived):
                assert isinstance(ev.packet.message, Sample)
                out = self.cloud.send(ev.node_id, answer(ev.packet.message), now)
                assert out is not None
                self._queue.append((False, *out))
            elif isinstance(ev, RebindRequired):
                reject = self.cloud.reject(ev.node_id, RejectReason.UNKNOWN_NODE)
                self._queue.append((False, reject, ev.source))


def new_cloud(epoch: int = CLOUD_EPOCH, lifetime_s: float = 130.0) -> CloudEndpoint:
    return CloudEndpoint({KEY_ID: (NODE, KEY)}, counter_epoch=epoch, lifetime_s=lifetime_s)


def new_edge(epoch: int = EDGE_EPOCH, internal: NetTuple = INTERNAL) -> EdgeSession:
    return EdgeSession(
        node_id=NODE,
        key_id=KEY_ID,
        key=KEY,
        cloud=CLOUD,
        internal=internal,
        sample_period_us=20_000,
        counter_epoch=epoch,
        software="dpccs-test",
    )


def make_sample(k: int, now: float) -> Sample:
    return Sample(k, int(now * 1e9), 0.01, 0.2, -1, -1, 0, 0, -1, Mode.PID, Source.NONE)


def answer(s: Sample, k: int | None = None) -> Control:
    return Control(
        k if k is not None else s.k, s.t_send_ns, 1, 2, Mode.PID, False, 0.2, (0.5,) * 10
    )


def is_hello(datagram: bytes) -> bool:
    opened = open_datagram(datagram, {KEY_ID: TagKey(KEY)}, Direction.UP)
    return isinstance(opened, Packet) and isinstance(opened.message, Hello)


T = TypeVar("T")


def of(events: Sequence[object], kind: type[T]) -> list[T]:
    return [e for e in events if isinstance(e, kind)]


def bound_link(nat: Nat | None = None) -> Link:
    link = Link(new_edge(), nat)
    link.edge_sends(link.edge.start(0.0), 0.0)
    assert link.edge.bound
    return link


# --- bind ---------------------------------------------------------------------------


def test_bind_records_mapped_and_internal_tuples() -> None:
    link = bound_link()
    [bound] = of(link.edge_events, Bound)
    assert bound.mapped == link.nat.mapped == link.edge.mapped
    assert bound.internal == INTERNAL == link.edge.internal
    assert bound.nat_detected and link.edge.nat_detected
    assert bound.params.lifetime_s == 130 and bound.params.horizon == 10
    assert link.cloud.table.node_at(link.nat.mapped) == NODE
    info = link.cloud.table.get(NODE)
    assert info is not None and info.internal == INTERNAL
    assert link.edge.next_timer() == HELLO_INTERVAL_S  # no retry pending once bound


def test_no_nat_is_detected_as_such() -> None:
    link = bound_link(Nat(INTERNAL.host, INTERNAL.port))
    assert link.edge.nat_detected is False


def test_periodic_hello_every_60_s_keeps_the_bind() -> None:
    link = bound_link()
    link.advance(300.0)
    assert link.hellos_sent == [0.0, 60.0, 120.0, 180.0, 240.0, 300.0]
    assert link.cloud.poll(300.0) == []
    assert link.cloud.table.node_at(link.nat.mapped) == NODE


def test_refresh_stays_inside_a_shorter_bind_lifetime() -> None:
    link = Link(new_edge())
    link.cloud = new_cloud(lifetime_s=30.0)
    link.edge_sends(link.edge.start(0.0), 0.0)
    assert link.edge.next_timer() == 15.0
    link.advance(100.0)
    assert link.cloud.table.node_at(link.nat.mapped) == NODE


# --- samples up, control down --------------------------------------------------------


def test_samples_up_and_control_down() -> None:
    link = bound_link()
    for k in range(1, 51):
        link.tick(k, 0.02 * k)
    samples = [e.packet.message for e in of(link.cloud_events, SampleReceived)]
    assert [s.k for s in of(samples, Sample)] == list(range(1, 51))
    controls = of(link.edge_events, ControlReceived)
    assert [c.control.k for c in controls] == list(range(1, 51))
    counters = [c.counter for c in controls]
    assert counters == sorted(counters) and counters[0] > CLOUD_EPOCH << 32
    assert link.hellos_sent == [0.0]
    assert sum(link.edge.drops.values()) == 0


# --- HELLO retry with backoff --------------------------------------------------------


def test_hello_retry_backs_off_while_the_link_is_down_and_resets_after() -> None:
    link = Link(new_edge())
    link.up = False
    link.edge_sends(link.edge.start(0.0), 0.0)
    link.advance(40.0)
    assert HELLO_RETRY_S == 1.0 and HELLO_RETRY_MAX_S == 8.0
    assert link.hellos_sent == [0.0, 1.0, 3.0, 7.0, 15.0, 23.0, 31.0, 39.0]
    assert not link.edge.bound
    link.up = True
    link.advance(47.0)
    assert link.hellos_sent[-1] == 47.0
    assert link.edge.params is not None  # bound now
    # Bound: the backoff is reset and only the periodic HELLO is pending.
    assert link.edge.next_timer() == 47.0 + HELLO_INTERVAL_S


def test_silence_after_samples_triggers_a_hello_after_one_second() -> None:
    link = bound_link()
    link.tick(1, 0.02)
    link.up = link.down = False  # the cloud vanishes
    for k in range(2, 200):
        link.tick(k, 0.02 * k)
    # The first unanswered sample was sent at 0.04; retries back off from there.
    assert link.hellos_sent == [0.0, pytest.approx(1.04, abs=0.021), pytest.approx(3.04, abs=0.021)]


def test_lost_hello_reply_is_retried_after_one_second() -> None:
    link = Link(new_edge())
    link.down = False
    link.edge_sends(link.edge.start(0.0), 0.0)
    assert link.edge.next_timer() == 1.0
    link.down = True
    link.advance(1.0)
    assert link.hellos_sent == [0.0, 1.0] and link.edge.bound


# --- NAT rebinding --------------------------------------------------------------------


def test_nat_rebinding_moves_the_bind_and_control_follows() -> None:
    link = bound_link()
    link.tick(1, 0.02)
    old = link.nat.mapped
    link.nat.rebind()
    link.tick(2, 0.04)
    assert of(link.cloud_events, BindMoved) == [BindMoved(NODE, old, link.nat.mapped)]
    assert [c.control.k for c in of(link.edge_events, ControlReceived)] == [1, 2]
    assert link.cloud.table.node_at(old) is None
    # The next periodic HELLO tells the edge its new mapped tuple.
    link.advance(60.0)
    assert link.edge.mapped == link.nat.mapped != old


# --- what the edge drops ---------------------------------------------------------------


def downlink_control(link: Link, k: int = 1) -> bytes:
    link.down = False  # capture the cloud's answer instead of delivering it
    link.tick(k, 0.02 * k)
    link.down = True
    assert link.cloud_events and isinstance(link.cloud_events[-1], SampleReceived)
    out = link.cloud.send(NODE, answer(make_sample(k, 0.02 * k)), 0.02 * k)
    assert out is not None
    return out[0]


def test_reply_from_another_tuple_is_a_wrong_peer_drop() -> None:
    link = bound_link()
    datagram = downlink_control(link)
    impostor = NetTuple(CLOUD.host, CLOUD.port + 1)
    assert link.edge.receive(datagram, impostor, 0.03) == [Dropped(DropReason.WRONG_PEER)]
    assert link.edge.drops[DropReason.WRONG_PEER] == 1
    # Nothing changed: the same datagram from the cloud is still fresh.
    [event] = link.edge.receive(datagram, CLOUD, 0.03)
    assert isinstance(event, ControlReceived) and event.control.k == 1


def test_replayed_downlink_is_dropped() -> None:
    link = bound_link()
    datagram = downlink_control(link)
    assert isinstance(link.edge.receive(datagram, CLOUD, 0.03)[0], ControlReceived)
    assert link.edge.receive(datagram, CLOUD, 0.04) == [Dropped(DropReason.REPLAYED)]
    assert link.edge.drops[DropReason.REPLAYED] == 1


def test_forged_downlink_is_dropped() -> None:
    link = bound_link()
    datagram = bytearray(downlink_control(link))
    datagram[-1] ^= 1
    assert link.edge.receive(bytes(datagram), CLOUD, 0.03) == [Dropped(DropReason.BAD_TAG)]


def test_control_answering_no_sample_of_ours_is_stale() -> None:
    link = bound_link()
    link.tick(1, 0.02)
    wrong_k = link.cloud.send(NODE, answer(make_sample(1, 0.02), k=999), 0.03)
    wrong_t = link.cloud.send(NODE, answer(make_sample(1, 0.5)), 0.03)
    assert wrong_k is not None and wrong_t is not None
    for datagram, _ in (wrong_k, wrong_t):
        assert link.edge.receive(datagram, CLOUD, 0.03) == [Dropped(DropReason.STALE)]


# --- a peer still speaking version 1 ---------------------------------------------------

# Version 1 as its codec sealed it (header and tag as now; CONTROL's head had no reference).
V1_HEADER = struct.Struct("!2sBBBBIQH")
V1_HELLO = struct.Struct("!I18sI16s")
V1_SAMPLE = struct.Struct("!QQddiiIiiBBq")
V1_CONTROL_HEAD = struct.Struct("!QQQQBBH")


def seal_v1(msg_type: MsgType, direction: Direction, payload: bytes, counter: int) -> bytes:
    """A datagram of a version 1 peer holding the right key: authentic, only older."""
    header = V1_HEADER.pack(b"DP", 1, msg_type, direction, 0, KEY_ID, counter, len(payload))
    return header + payload + hmac.new(KEY, header + payload, "sha256").digest()[:16]


def v1_sample(k: int, now: float, counter: int) -> bytes:
    s = make_sample(k, now)
    payload = V1_SAMPLE.pack(s.k, s.t_send_ns, s.u, s.y, -1, -1, 0, 0, -1, s.mode, s.source, -1)
    return seal_v1(MsgType.SAMPLE, Direction.UP, payload, counter)


def test_a_version_1_cloud_is_a_counted_bad_version_drop_at_the_edge() -> None:
    link = bound_link()
    current = downlink_control(link)  # the edge's sample 1 and today's answer to it
    sample = make_sample(1, 0.02)
    # An old cloud's answer to the same sample: echoes right, a fresh counter, tag valid.
    head = V1_CONTROL_HEAD.pack(sample.k, sample.t_send_ns, 1, 2, Mode.PID, 0, 10)
    old = seal_v1(MsgType.CONTROL, Direction.DOWN, head + struct.pack("!10d", *(0.5,) * 10), 2**63)
    assert link.edge.receive(old, CLOUD, 0.03) == [Dropped(DropReason.BAD_VERSION)]
    assert link.edge.drops[DropReason.BAD_VERSION] == 1
    assert sum(link.edge.drops.values()) == 1
    # Nothing moved: today's answer is still taken.
    [event] = link.edge.receive(current, CLOUD, 0.03)
    assert isinstance(event, ControlReceived) and event.control.k == 1


def test_a_version_1_edge_is_a_counted_bad_version_drop_at_the_cloud() -> None:
    link = bound_link()
    cloud, bound = link.cloud, link.nat.mapped
    elsewhere = NetTuple("203.0.113.99", 40000)
    software = b"dpccs 0.1.0".ljust(16, b"\x00")
    hello = V1_HELLO.pack(NODE, INTERNAL.pack(), 20_000, software)
    top = (EDGE_EPOCH + 1) << 32  # above every counter the bound edge has sent
    old = [
        (seal_v1(MsgType.HELLO, Direction.UP, hello, top + 1), elsewhere),  # an old edge's bind
        (v1_sample(1, 0.02, top + 2), bound),  # a downgraded edge on the bound tuple
        (v1_sample(2, 0.04, top + 3), elsewhere),  # ... after a NAT rebinding
    ]
    for datagram, source in old:
        assert cloud.receive(datagram, source, 0.05) == [
            CloudDropped(DropReason.BAD_VERSION, source, KEY_ID)
        ]
    assert cloud.drops[DropReason.BAD_VERSION] == 3
    assert sum(cloud.drops.values()) == 3
    # The bind stayed where it was and today's edge is still served.
    assert cloud.table.node_at(bound) == NODE and cloud.table.node_at(elsewhere) is None
    link.tick(3, 0.06)
    assert [c.control.k for c in of(link.edge_events, ControlReceived)] == [3]


# --- a peer still speaking version 2 (before Mode.GUARD) ---------------------------------

V2_CONTROL_HEAD = struct.Struct("!QQQQBBHd")


def seal_v2(msg_type: MsgType, direction: Direction, payload: bytes, counter: int) -> bytes:
    """A version 2 datagram: today's layouts under the older version byte."""
    header = V1_HEADER.pack(b"DP", 2, msg_type, direction, 0, KEY_ID, counter, len(payload))
    return header + payload + hmac.new(KEY, header + payload, "sha256").digest()[:16]


def test_a_version_2_cloud_is_a_counted_bad_version_drop_at_the_edge() -> None:
    link = bound_link()
    current = downlink_control(link)
    sample = make_sample(1, 0.02)
    head = V2_CONTROL_HEAD.pack(sample.k, sample.t_send_ns, 1, 2, Mode.PID, 0, 10, 0.2)
    old = seal_v2(MsgType.CONTROL, Direction.DOWN, head + struct.pack("!10d", *(0.5,) * 10), 2**63)
    assert link.edge.receive(old, CLOUD, 0.03) == [Dropped(DropReason.BAD_VERSION)]
    assert link.edge.drops[DropReason.BAD_VERSION] == 1
    [event] = link.edge.receive(current, CLOUD, 0.03)
    assert isinstance(event, ControlReceived) and event.control.k == 1


def test_a_version_2_edge_is_a_counted_bad_version_drop_at_the_cloud() -> None:
    link = bound_link()
    cloud, bound = link.cloud, link.nat.mapped
    top = (EDGE_EPOCH + 1) << 32
    s = make_sample(1, 0.02)
    # A version 2 edge's sample in a mode both versions know: only the version byte differs.
    payload = V1_SAMPLE.pack(s.k, s.t_send_ns, s.u, s.y, -1, -1, 0, 0, -1, s.mode, s.source, -1)
    datagram = seal_v2(MsgType.SAMPLE, Direction.UP, payload, top + 1)
    assert cloud.receive(datagram, bound, 0.05) == [
        CloudDropped(DropReason.BAD_VERSION, bound, KEY_ID)
    ]
    assert cloud.drops[DropReason.BAD_VERSION] == 1
    assert sum(cloud.drops.values()) == 1
    link.tick(3, 0.06)
    assert [c.control.k for c in of(link.edge_events, ControlReceived)] == [3]


# --- restarts and goodbyes -------------------------------------------------------------


def test_cloud_restart_rejects_and_the_edge_rebinds_at_once() -> None:
    link = bound_link()
    link.tick(1, 1.5)
    link.cloud = new_cloud(CLOUD_EPOCH + 60)  # restarted: no binds, newer downlink epoch
    link.tick(2, 1.52)
    # Sample 2 is rejected; the edge HELLOs at once (its last HELLO was 1.52 s ago).
    assert [type(e) for e in link.cloud_events[-3:]] == [
        RebindRequired,
        BindCreated,
        HelloReceived,
    ]
    assert of(link.edge_events, Rejected) == [Rejected(RejectReason.UNKNOWN_NODE)]
    assert link.hellos_sent == [0.0, 1.52]
    assert link.edge.bound and link.cloud.table.node_at(link.nat.mapped) == NODE
    link.tick(3, 1.54)
    assert of(link.edge_events, ControlReceived)[-1] == ControlReceived(
        answer(make_sample(3, 1.54)),
        ((CLOUD_EPOCH + 60) << 32) + 3,  # reject, reply, control
    )


def test_cloud_restart_without_a_newer_epoch_is_refused_by_the_edge() -> None:
    link = bound_link()
    for k in range(1, 5):
        link.tick(k, 0.02 * k)
    link.cloud = new_cloud(CLOUD_EPOCH)  # same epoch: its counters restart below the old ones
    link.tick(5, 0.1)
    assert link.edge.drops[DropReason.REPLAYED] > 0
    assert not of(link.edge_events, Rejected)


def test_unknown_node_reject_cuts_the_backoff_short() -> None:
    link = Link(new_edge())
    link.up = False  # the cloud is down at first
    link.edge_sends(link.edge.start(0.0), 0.0)
    link.advance(7.0)
    assert link.hellos_sent == [0.0, 1.0, 3.0, 7.0]  # next retry not before 15 s
    link.up = True
    link.tick(1, 8.0)  # the cloud answers the sample with a reject: HELLO at once
    assert link.hellos_sent == [0.0, 1.0, 3.0, 7.0, 8.0]
    assert link.edge.bound


def test_rejects_do_not_cause_a_hello_storm() -> None:
    link = bound_link()
    link.cloud = new_cloud(CLOUD_EPOCH + 60)  # restarted right after our HELLO at 0
    for k in range(1, 60):
        link.tick(k, 0.02 * k)
    # 49 samples rejected before 1 s, yet one HELLO, retry_s after the last one.
    assert len(of(link.edge_events, Rejected)) == 49
    assert link.hellos_sent == [0.0, pytest.approx(1.0, abs=0.021)]
    assert link.edge.bound


def test_edge_restart_with_a_newer_epoch_takes_over_the_bind() -> None:
    link = bound_link()
    link.tick(1, 0.02)
    old = link.nat.mapped
    link.edge = new_edge(EDGE_EPOCH + 30)
    link.nat.rebind()  # the new process got a new local port, so a new mapping
    link.edge_sends(link.edge.start(30.0), 30.0)
    assert BindMoved(NODE, old, link.nat.mapped) in link.cloud_events
    assert link.edge.bound


def test_edge_goodbye_closes_the_bind_and_the_timers() -> None:
    link = bound_link()
    link.edge_sends([link.edge.goodbye()], 1.0)
    assert isinstance(link.cloud_events[-1], GoodbyeReceived)
    assert len(link.cloud.table) == 0
    assert link.edge.next_timer() is None and link.edge.poll(100.0) == []
    with pytest.raises(ValueError):
        link.edge.sample(make_sample(1, 1.0), 1.0)


def test_cloud_goodbye_unbinds_and_hellos_continue() -> None:
    link = bound_link()
    out = link.cloud.send(NODE, Goodbye(2), 5.0)
    assert out is not None
    assert link.edge.receive(out[0], CLOUD, 5.0) == [CloudGoodbye(2)]
    assert not link.edge.bound
    assert link.edge.next_timer() == 5.0
    link.advance(5.0)
    assert link.hellos_sent[-1] == 5.0 and link.edge.bound


def test_a_late_control_does_not_cancel_the_pending_hello() -> None:
    link = bound_link()
    late = downlink_control(link, k=20)  # answers the sample of 0.4 s, delivered late
    bye = link.cloud.send(NODE, Goodbye(0), 0.5)
    assert bye is not None
    link.edge.receive(bye[0], CLOUD, 0.5)
    assert link.edge.next_timer() == 1.0  # retry_s after the HELLO at 0
    assert of(link.edge.receive(late, CLOUD, 0.6), ControlReceived)
    assert not link.edge.bound and link.edge.next_timer() == 1.0


def test_start_twice_is_our_bug() -> None:
    edge = new_edge()
    edge.start(0.0)
    with pytest.raises(ValueError):
        edge.start(1.0)
