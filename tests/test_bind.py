"""Cloud-side bind table, limiter and front endpoint, on a fake clock."""

from __future__ import annotations

import random
from collections import Counter

import pytest

from common.bind import (
    BindCreated,
    BindEvicted,
    BindExpired,
    BindMoved,
    BindRenewed,
    BindTable,
    CloudEndpoint,
    Dropped,
    Event,
    GoodbyeReceived,
    HelloReceived,
    KeepaliveReceived,
    RebindRequired,
    SampleReceived,
    SourceLimiter,
    TokenBucket,
)
from common.defaults import BIND_LIFETIME_S, UNAUTH_BURST, UNAUTH_LIMITER_SLOTS, UNAUTH_RATE_PER_S
from common.protocol import (
    BindReply,
    Control,
    Direction,
    DropReason,
    Goodbye,
    Hello,
    Keepalive,
    Message,
    Mode,
    NetTuple,
    Packet,
    Reject,
    RejectReason,
    Sample,
    Source,
    TagKey,
    open_datagram,
    seal,
)
from common.replay import SendCounter

CLOUD_EPOCH = 500
NODES = (1, 2, 3, 4)
KEYS = {1000 + n: (n, bytes([n]) * 32) for n in NODES}
INTERNAL = NetTuple("192.168.1.10", 40000)


def at(port: int, host: str = "203.0.113.7") -> NetTuple:
    return NetTuple(host, port)


class FakeEdge:
    """Just enough of an edge to seal uplink packets."""

    def __init__(self, node_id: int, epoch: int = 1) -> None:
        self.node_id = node_id
        self.key_id = 1000 + node_id
        self.key = TagKey(KEYS[self.key_id][1])
        self.counter = SendCounter(epoch)
        self.k = 0

    def seal(self, msg: Message) -> bytes:
        return seal(
            msg,
            key_id=self.key_id,
            counter=self.counter.next(),
            key=self.key,
            direction=Direction.UP,
        )

    def hello(self, node_id: int | None = None) -> bytes:
        return self.seal(Hello(node_id or self.node_id, INTERNAL, 20_000, "test"))

    def sample(self) -> bytes:
        self.k += 1
        return self.seal(
            Sample(self.k, self.k * 20_000_000, 0.1, 0.2, -1, -1, 0, 0, -1, Mode.PID, Source.NONE)
        )

    def open(self, datagram: bytes) -> Packet:
        opened = open_datagram(datagram, {self.key_id: self.key}, Direction.DOWN)
        assert isinstance(opened, Packet), opened
        return opened


def endpoint(**kwargs: object) -> CloudEndpoint:
    return CloudEndpoint(KEYS, counter_epoch=CLOUD_EPOCH, **kwargs)  # type: ignore[arg-type]


def kinds(events: list[Event]) -> list[type]:
    return [type(e) for e in events]


def bound(ep: CloudEndpoint, edge: FakeEdge, source: NetTuple, now: float = 0.0) -> None:
    events = ep.receive(edge.hello(), source, now)
    assert kinds(events) == [BindCreated, HelloReceived]


# --- token bucket and limiter ---------------------------------------------------------

BUCKET_CASES = [
    # (name, [(now, expected take result), ...]) for rate 10/s, burst 3
    ("burst then empty", [(0.0, True), (0.0, True), (0.0, True), (0.0, False)]),
    ("refills at the rate", [(0.0, True)] * 3 + [(0.05, False), (0.1, True), (0.1, False)]),
    (
        "refill capped at burst",
        [(0.0, True), (100.0, True), (100.0, True), (100.0, True), (100.0, False)],
    ),
    ("clock going back adds nothing", [(1.0, True)] * 3 + [(0.0, False), (1.0, False)]),
]


@pytest.mark.parametrize(("name", "steps"), BUCKET_CASES, ids=[c[0] for c in BUCKET_CASES])
def test_token_bucket(name: str, steps: list[tuple[float, bool]]) -> None:
    bucket = TokenBucket(rate=10.0, burst=3.0)
    assert [bucket.take(now) for now, _ in steps] == [ok for _, ok in steps]


def test_limiter_is_fixed_and_bounds_work_over_any_number_of_sources() -> None:
    limiter = SourceLimiter()
    allowed = sum(
        limiter.allow(at(p, f"10.0.{p % 250}.{p // 250 % 250}"), 0.0) for p in range(100_000)
    )
    assert limiter.slots == UNAUTH_LIMITER_SLOTS
    # An LRU of buckets would let all 100 000 fresh sources through.
    assert allowed <= UNAUTH_LIMITER_SLOTS * UNAUTH_BURST


def test_limiter_limits_one_source() -> None:
    limiter = SourceLimiter(slots=8, rate=1.0, burst=2.0)
    source = at(1)
    assert [limiter.allow(source, 0.0) for _ in range(3)] == [True, True, False]
    assert limiter.allow(source, 1.0)


# --- bind table alone -----------------------------------------------------------------


def test_table_expires_at_lifetime_not_before() -> None:
    table = BindTable()
    table.create(1, at(1), INTERNAL, 5, now=0.0)
    assert table.next_expiry == BIND_LIFETIME_S == 130.0
    assert table.expire(129.9) == []
    assert table.node_at(at(1)) == 1
    assert table.expire(130.0) == [BindExpired(1, at(1))]
    assert len(table) == 0 and table.node_at(at(1)) is None and table.get(1) is None


def test_table_renewal_pushes_expiry() -> None:
    table = BindTable(lifetime=130.0)
    table.create(1, at(1), INTERNAL, 5, now=0.0)
    table.renew(1, 6, now=100.0)
    assert table.expire(130.0) == []
    assert table.expire(229.9) == []
    assert table.expire(230.0) == [BindExpired(1, at(1))]


def test_table_lifetime_is_configurable() -> None:
    table = BindTable(lifetime=10.0)
    table.create(1, at(1), INTERNAL, 5, now=0.0)
    assert table.expire(9.99) == []
    assert len(table.expire(10.0)) == 1


def test_table_lru_eviction() -> None:
    table = BindTable(max_binds=3)
    for n in (1, 2, 3):
        table.create(n, at(n), INTERNAL, 1, now=float(n))
    table.renew(1, 2, now=4.0)  # 2 is now the least recently used
    events = table.create(4, at(4), INTERNAL, 1, now=5.0)
    assert events == [BindEvicted(2, at(2), None), BindCreated(4, at(4), INTERNAL)]
    assert len(table) == 3 and 2 not in table and table.node_at(at(2)) is None
    assert table.evicted == 1


def test_table_move_needs_a_newer_counter() -> None:
    table = BindTable()
    table.create(1, at(1), INTERNAL, 10, now=0.0)
    assert table.move(1, at(2), 10, now=1.0) == []
    assert table.node_at(at(1)) == 1
    assert table.move(1, at(2), 11, now=1.0) == [BindMoved(1, at(1), at(2))]
    assert table.node_at(at(1)) is None and table.node_at(at(2)) == 1
    info = table.get(1)
    assert info is not None and info.mapped == at(2) and info.last_counter == 11


def test_table_move_displaces_the_previous_owner_of_the_tuple() -> None:
    table = BindTable()
    table.create(1, at(1), INTERNAL, 10, now=0.0)
    table.create(2, at(2), INTERNAL, 10, now=0.0)
    assert table.move(2, at(1), 11, now=1.0) == [
        BindEvicted(1, at(1), 2),
        BindMoved(2, at(2), at(1)),
    ]
    assert len(table) == 1 and table.node_at(at(1)) == 2


def test_table_create_twice_is_our_bug() -> None:
    table = BindTable()
    table.create(1, at(1), INTERNAL, 10, now=0.0)
    with pytest.raises(ValueError):
        table.create(1, at(2), INTERNAL, 11, now=0.0)


# --- endpoint: bind lifecycle ---------------------------------------------------------


def test_hello_binds_and_the_reply_carries_the_observed_tuple() -> None:
    ep, edge = endpoint(), FakeEdge(1)
    events = ep.receive(edge.hello(), at(5000), 0.0)
    assert events[0] == BindCreated(1, at(5000), INTERNAL)
    assert isinstance(events[1], HelloReceived) and events[1].hello.internal == INTERNAL
    out = ep.reply_bind(1, 0.0, horizon=10, columns=100, sample_period_us=20_000, lam=0.1)
    assert out is not None
    datagram, to = out
    assert to == at(5000)
    reply = edge.open(datagram)
    assert reply.message == BindReply(at(5000), 130, 10, 100, 20_000, 0.1)
    assert reply.counter == (CLOUD_EPOCH << 32) + 1


def test_samples_from_the_bound_tuple_are_delivered() -> None:
    ep, edge = endpoint(), FakeEdge(1)
    bound(ep, edge, at(5000))
    events = ep.receive(edge.sample(), at(5000), 0.02)
    assert kinds(events) == [SampleReceived]
    assert isinstance(events[0], SampleReceived)
    assert events[0].node_id == 1 and isinstance(events[0].packet.message, Sample)
    assert ep.table.renewals == 1


def test_endpoint_expiry_at_130_s_and_not_at_129_9() -> None:
    ep, edge = endpoint(), FakeEdge(1)
    bound(ep, edge, at(5000), now=0.0)
    assert ep.next_timer() == 130.0
    assert ep.poll(129.9) == []
    assert ep.send(1, Keepalive(0), 129.9) is not None
    assert ep.poll(130.0) == [BindExpired(1, at(5000))]
    assert ep.send(1, Keepalive(0), 130.0) is None
    assert ep.next_timer() is None


def test_a_packet_exactly_at_expiry_finds_no_bind() -> None:
    ep, edge = endpoint(), FakeEdge(1)
    bound(ep, edge, at(5000), now=0.0)
    events = ep.receive(edge.sample(), at(5000), 130.0)
    assert events == [BindExpired(1, at(5000)), RebindRequired(1, at(5000))]
    assert ep.drops[DropReason.UNBOUND] == 1


def test_traffic_renews_the_bind() -> None:
    ep, edge = endpoint(), FakeEdge(1)
    bound(ep, edge, at(5000), now=0.0)
    for i in range(1, 101):  # one sample every 10 s for 1000 s
        now = 10.0 * i
        assert kinds(ep.receive(edge.sample(), at(5000), now)) == [SampleReceived]
        assert ep.poll(now) == []
    assert ep.table.node_at(at(5000)) == 1
    assert ep.poll(1000.0 + 129.9) == []
    assert ep.poll(1000.0 + 130.0) == [BindExpired(1, at(5000))]


def test_hello_at_the_bound_tuple_renews_and_is_answered() -> None:
    ep, edge = endpoint(), FakeEdge(1)
    bound(ep, edge, at(5000), now=0.0)
    events = ep.receive(edge.hello(), at(5000), 60.0)
    assert kinds(events) == [BindRenewed, HelloReceived]
    assert ep.poll(189.9) == []


def test_keepalive_renews() -> None:
    ep, edge = endpoint(), FakeEdge(1)
    bound(ep, edge, at(5000), now=0.0)
    assert kinds(ep.receive(edge.seal(Keepalive(1)), at(5000), 100.0)) == [KeepaliveReceived]
    assert ep.poll(130.0) == []


def test_expired_node_must_hello_again_and_old_packets_stay_refused() -> None:
    ep, edge = endpoint(), FakeEdge(1)
    old_hello = edge.hello()
    ep.receive(old_hello, at(5000), 0.0)
    ep.poll(130.0)
    # The replay window outlives the bind: the old HELLO cannot recreate it.
    assert ep.receive(old_hello, at(6666), 131.0) == [Dropped(DropReason.REPLAYED, at(6666), 1001)]
    assert len(ep.table) == 0
    assert kinds(ep.receive(edge.hello(), at(5000), 131.0)) == [BindCreated, HelloReceived]


def test_goodbye_removes_the_bind() -> None:
    ep, edge = endpoint(), FakeEdge(1)
    bound(ep, edge, at(5000))
    assert ep.receive(edge.seal(Goodbye(3)), at(5000), 1.0) == [GoodbyeReceived(1, at(5000), 3)]
    assert len(ep.table) == 0
    # A goodbye of an unbound node is counted, not answered.
    events = ep.receive(edge.seal(Goodbye(3)), at(5000), 2.0)
    assert events == [Dropped(DropReason.UNBOUND, at(5000), 1001)]


# --- endpoint: NAT rebinding ----------------------------------------------------------


def test_nat_rebinding_moves_the_tuple_and_keeps_the_node() -> None:
    ep, edge = endpoint(), FakeEdge(1)
    bound(ep, edge, at(5000))
    in_flight = edge.sample()  # sent from the old port, arrives late
    events = ep.receive(edge.sample(), at(5001), 1.0)
    assert events[0] == BindMoved(1, at(5000), at(5001))
    assert isinstance(events[1], SampleReceived) and events[1].node_id == 1
    assert ep.table.node_at(at(5001)) == 1 and ep.table.node_at(at(5000)) is None
    # Replies go to the tuple the edge sends from now.
    out = ep.send(1, Keepalive(0), 1.0)
    assert out is not None and out[1] == at(5001)
    # The old tuple stops being accepted.
    assert ep.receive(in_flight, at(5000), 1.1) == [Dropped(DropReason.STALE, at(5000), 1001)]
    info = ep.table.get(1)
    assert info is not None and info.mapped == at(5001) and info.internal == INTERNAL


def test_replayed_old_packet_from_a_new_tuple_does_not_move_the_bind() -> None:
    ep, edge = endpoint(), FakeEdge(1)
    hello = edge.hello()
    ep.receive(hello, at(5000), 0.0)
    seen = edge.sample()
    assert kinds(ep.receive(seen, at(5000), 0.02)) == [SampleReceived]
    captured = edge.sample()  # an attacker captured it; the cloud never got it
    assert kinds(ep.receive(edge.sample(), at(5000), 0.06)) == [SampleReceived]
    attacker = at(9999, "198.18.0.66")
    assert ep.receive(seen, attacker, 0.1) == [Dropped(DropReason.REPLAYED, attacker, 1001)]
    assert ep.receive(hello, attacker, 0.1) == [Dropped(DropReason.REPLAYED, attacker, 1001)]
    assert ep.receive(captured, attacker, 0.1) == [Dropped(DropReason.STALE, attacker, 1001)]
    assert ep.table.node_at(at(5000)) == 1 and ep.table.node_at(attacker) is None
    assert ep.table.moved == 0


def test_reordered_packet_from_the_bound_tuple_is_still_delivered() -> None:
    ep, edge = endpoint(), FakeEdge(1)
    bound(ep, edge, at(5000))
    late, early = edge.sample(), edge.sample()
    assert kinds(ep.receive(early, at(5000), 0.02)) == [SampleReceived]
    assert kinds(ep.receive(late, at(5000), 0.03)) == [SampleReceived]
    assert kinds(ep.receive(late, at(5000), 0.04)) == [Dropped]


def test_nat_giving_a_port_to_another_node_displaces_the_old_owner() -> None:
    ep, one, two = endpoint(), FakeEdge(1), FakeEdge(2)
    bound(ep, one, at(5000))
    bound(ep, two, at(5002))
    events = ep.receive(two.sample(), at(5000), 1.0)
    assert events[:2] == [BindEvicted(1, at(5000), 2), BindMoved(2, at(5002), at(5000))]
    assert ep.table.node_at(at(5000)) == 2 and 1 not in ep.table


# --- endpoint: unbound and unauthenticated traffic -----------------------------------


def test_authenticated_packet_of_an_unbound_node_asks_for_a_hello() -> None:
    ep, edge = endpoint(), FakeEdge(1)  # e.g. the cloud just restarted
    events = ep.receive(edge.sample(), at(5000), 0.0)
    assert events == [RebindRequired(1, at(5000))]
    assert len(ep.table) == 0 and ep.drops[DropReason.UNBOUND] == 1
    reject = edge.open(ep.reject(1, RejectReason.UNKNOWN_NODE))
    assert reject.message == Reject(RejectReason.UNKNOWN_NODE)
    assert reject.direction is Direction.DOWN


def test_hello_claiming_another_nodes_id_is_dropped() -> None:
    ep, edge = endpoint(), FakeEdge(1)
    events = ep.receive(edge.hello(node_id=2), at(5000), 0.0)
    assert events == [Dropped(DropReason.OUT_OF_RANGE, at(5000), 1001)]
    assert len(ep.table) == 0


def test_unauthenticated_packets_never_allocate_a_bind() -> None:
    ep, edge = endpoint(), FakeEdge(1)
    forged = bytearray(edge.hello())
    forged[-1] ^= 1
    assert ep.receive(bytes(forged), at(5000), 0.0) == [Dropped(DropReason.BAD_TAG, at(5000), 1001)]
    assert ep.receive(b"\x00" * 5, at(5000), 0.0) == [Dropped(DropReason.TRUNCATED, at(5000), None)]
    stranger = seal(
        Hello(9, INTERNAL, 20_000, ""),
        key_id=77,
        counter=1,
        key=TagKey(b"k" * 32),
        direction=Direction.UP,
    )
    assert ep.receive(stranger, at(5000), 0.0) == [Dropped(DropReason.UNKNOWN_KEY, at(5000), 77)]
    assert len(ep.table) == 0 and ep.table.created == 0


def test_unbound_sources_are_rate_limited_and_bound_ones_are_not() -> None:
    ep, edge = endpoint(), FakeEdge(1)
    forged = bytearray(FakeEdge(2).hello())
    forged[-1] ^= 1
    results = Counter(type(e) for _ in range(100) for e in ep.receive(bytes(forged), at(1), 0.0))
    assert ep.drops[DropReason.BAD_TAG] == UNAUTH_BURST
    assert ep.drops[DropReason.RATE_LIMITED] == 100 - UNAUTH_BURST
    assert results == Counter({Dropped: 100})
    bound(ep, edge, at(5000))
    delivered = sum(
        isinstance(e, SampleReceived)
        for _ in range(1000)
        for e in ep.receive(edge.sample(), at(5000), 0.0)
    )
    assert delivered == 1000


def test_flood_of_100k_unauthenticated_packets_from_random_tuples() -> None:
    rng = random.Random(2024)
    ep = endpoint()
    edges = {n: FakeEdge(n) for n in (1, 2, 3)}
    homes = {n: at(5000 + n, "192.0.2.1") for n in edges}
    captured: list[bytes] = []
    for n, edge in edges.items():
        hello = edge.hello()
        captured.append(hello)
        bound(ep, edge, homes[n])
        for _ in range(3):
            sample = edge.sample()
            captured.append(sample)
            assert kinds(ep.receive(sample, homes[n], 0.0)) == [SampleReceived]
    forged = []
    for edge in edges.values():
        bad = bytearray(edge.sample())
        bad[-3] ^= 0x40
        forged.append(bytes(bad))
    unknown = seal(
        Keepalive(0), key_id=4242, counter=1, key=TagKey(b"x" * 32), direction=Direction.UP
    )
    table_before = {n: ep.table.get(n) for n in edges}
    slots_before = ep.limiter.slots

    duration, flood = 1.0, 100_000
    dt = duration / flood
    next_tick, delivered, expected = 0.02, 0, 0
    for i in range(flood):
        now = 0.02 + i * dt
        if now >= next_tick:  # the served nodes keep their 50 Hz going through the flood
            for n, edge in edges.items():
                expected += 1
                events = ep.receive(edge.sample(), homes[n], now)
                delivered += kinds(events) == [SampleReceived]
            next_tick += 0.02
        kind = i % 4
        if kind == 0:
            datagram = rng.randbytes(rng.randrange(0, 1300))
        elif kind == 1:
            datagram = forged[i % len(forged)]
        elif kind == 2:
            datagram = captured[i % len(captured)]
        else:
            datagram = unknown
        source = NetTuple(
            f"10.{rng.randrange(256)}.{rng.randrange(256)}.{rng.randrange(256)}",
            rng.randrange(1, 65536),
        )
        events = ep.receive(datagram, source, now)
        assert len(events) == 1 and isinstance(events[0], Dropped), events

    assert delivered == expected > 0
    assert len(ep.table) == 3
    for n in edges:
        after = ep.table.get(n)
        before = table_before[n]
        assert after is not None and before is not None
        assert after.mapped == before.mapped == homes[n]
        assert ep.table.node_at(homes[n]) == n
    assert ep.table.created == 3 and ep.table.moved == 0
    assert ep.limiter.slots == slots_before
    assert sum(ep.drops.values()) == flood
    # Every flood packet that reached the HMAC passed a token bucket first.
    hmac_checked = sum(ep.drops[r] for r in (DropReason.BAD_TAG, DropReason.REPLAYED))
    assert ep.drops[DropReason.RATE_LIMITED] > 0
    assert hmac_checked <= slots_before * (UNAUTH_BURST + UNAUTH_RATE_PER_S * duration)


def test_lru_eviction_through_the_endpoint() -> None:
    ep = endpoint(max_binds=2)
    edges = [FakeEdge(n) for n in (1, 2, 3)]
    for i, edge in enumerate(edges[:2]):
        bound(ep, edge, at(5000 + i), now=float(i))
    ep.receive(edges[0].sample(), at(5000), 2.0)  # node 2 becomes the LRU
    events = ep.receive(edges[2].hello(), at(5002), 3.0)
    assert events[:2] == [BindEvicted(2, at(5001), None), BindCreated(3, at(5002), INTERNAL)]
    assert len(ep.table) == 2
    assert ep.receive(edges[1].sample(), at(5001), 4.0) == [RebindRequired(2, at(5001))]


# --- endpoint: downlink ---------------------------------------------------------------


def test_send_seals_with_a_per_node_downlink_counter() -> None:
    ep, one, two = endpoint(), FakeEdge(1), FakeEdge(2)
    bound(ep, one, at(5001))
    bound(ep, two, at(5002))
    control = Control(1, 2, 3, 4, Mode.DDPC, False, 0.2, (0.5,) * 10)
    counters = []
    for _ in range(3):
        out = ep.send(1, control, 0.5)
        assert out is not None and out[1] == at(5001)
        opened = one.open(out[0])
        assert opened.message == control
        counters.append(opened.counter)
    out = ep.send(2, control, 0.5)
    assert out is not None
    assert two.open(out[0]).counter == (CLOUD_EPOCH << 32) + 1
    assert counters == [(CLOUD_EPOCH << 32) + i for i in (1, 2, 3)]


def test_send_to_an_unbound_node_is_none_and_to_an_unknown_one_a_bug() -> None:
    ep = endpoint()
    assert ep.send(1, Keepalive(0), 0.0) is None
    with pytest.raises(ValueError):
        ep.send(99, Keepalive(0), 0.0)
    bound(ep, FakeEdge(1), at(1))
    with pytest.raises(ValueError):  # a sample cannot travel down
        ep.send(1, Sample(1, 1, 0.0, 0.0, 0, 0, 0, 0, 0, Mode.PID, Source.NONE), 0.0)
