"""The edge's cloud socket on real UDP: arrival stamps, errors, truncation, no queueing."""

from __future__ import annotations

import random
import re
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from common.defaults import DOWNLINK_VERIFY_BURST, DOWNLINK_VERIFY_RATE_PER_S
from common.protocol import (
    Control,
    Direction,
    DropReason,
    Keepalive,
    Mode,
    NetTuple,
    Sample,
    Source,
    TagKey,
    seal,
)
from common.replay import SendCounter
from common.session import ControlReceived, EdgeSession
from edge_daemon.uplink import RECEIVE_BATCH, RECEIVE_BYTES, Uplink, UplinkError

LOCAL = NetTuple("127.0.0.1", 0)
WAIT = 5.0  # upper bound of a wait for an event; never reached when things work


@pytest.fixture
def cloud() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    yield sock
    sock.close()


def _uplink(cloud: socket.socket) -> Uplink:
    return Uplink(LOCAL, "127.0.0.1", cloud.getsockname()[1])


def _receive(uplink: Uplink, since_ns: int = 0) -> list[tuple[bytes, int]]:
    datagrams, error = uplink.receive(time.monotonic_ns(), time.time_ns(), since_ns)
    assert error is None
    return [(d.data, d.arrival_ns) for d in datagrams]


def _await_stamping(uplink: Uplink, cloud: socket.socket) -> None:
    """Wait until the kernel stamps on receipt (see :mod:`edge_daemon.uplink`).

    The kernel turns its receive stamps on in deferred work after the first socket
    asks for them; until then a datagram is stamped when it is read. A probe that
    waits 10 ms before its read shows which one is in force.
    """
    address = (uplink.local.host, uplink.local.port)
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        cloud.sendto(b"probe", address)
        time.sleep(0.01)  # the probe's age: what tells a receipt stamp from a read stamp
        read_at = time.monotonic_ns()
        if any(read_at - arrival >= 5_000_000 for _, arrival in _receive(uplink)):
            return
    raise AssertionError(f"the kernel did not stamp on receipt within {WAIT} s")


def test_a_datagram_read_later_keeps_its_arrival_time(cloud: socket.socket) -> None:
    uplink = _uplink(cloud)
    assert uplink.stamped  # Linux >= 5.1 stamps with SO_TIMESTAMPNS_NEW
    _await_stamping(uplink, cloud)
    received = uplink.counters.received
    address = (uplink.local.host, uplink.local.port)
    before = time.monotonic_ns()
    cloud.sendto(b"first", address)  # on loopback, queued at the edge before sendto returns
    after = time.monotonic_ns()
    # The tick reads it later: the wait is what is being measured, not a synchronisation.
    time.sleep(0.05)
    cloud.sendto(b"second", address)
    read_at = time.monotonic_ns()
    (first, t1), (second, t2) = _receive(uplink)
    assert (first, second) == (b"first", b"second")
    # The kernel's stamp, not the read: within the send call, give or take the
    # conversion from the realtime clock (well under a millisecond).
    assert before - 1_000_000 <= t1 <= after + 1_000_000
    assert read_at - t1 >= 40_000_000
    assert t1 < t2 <= read_at
    assert uplink.counters.received == received + 2 and uplink.counters.unstamped == 0
    assert _receive(uplink) == []  # drained: nothing is read twice
    uplink.close()


def test_a_realtime_clock_step_cannot_put_an_arrival_outside_the_read_window(
    cloud: socket.socket,
) -> None:
    uplink = _uplink(cloud)
    address = (uplink.local.host, uplink.local.port)
    since = time.monotonic_ns()
    cloud.sendto(b"stepped forward", address)
    now = time.monotonic_ns()
    # The realtime clock jumped 10 s ahead after the arrival: the age looks like 10 s.
    datagrams, _ = uplink.receive(now, time.time_ns() + 10 * 10**9, since)
    assert [d.arrival_ns for d in datagrams] == [since]
    cloud.sendto(b"stepped back", address)
    now = time.monotonic_ns()
    # ... or 10 s back: the stamp looks like the future.
    datagrams, _ = uplink.receive(now, time.time_ns() - 10 * 10**9, since)
    assert [d.arrival_ns for d in datagrams] == [now]
    uplink.close()


def test_the_cloud_down_is_an_error_counted_not_raised(cloud: socket.socket) -> None:
    port = cloud.getsockname()[1]
    cloud.close()  # nobody listens: the kernel answers ICMP port unreachable
    uplink = Uplink(LOCAL, "127.0.0.1", port)
    assert uplink.send([b"sample"]) is None  # the send itself goes out
    datagrams, error = uplink.receive(time.monotonic_ns(), time.time_ns(), 0)
    assert datagrams == [] and isinstance(error, ConnectionRefusedError)
    assert uplink.counters.errors == 1 and uplink.counters.sent == 1
    uplink.close()


def test_oversized_datagrams_are_dropped_and_a_flood_is_read_in_batches(
    cloud: socket.socket,
) -> None:
    uplink = _uplink(cloud)
    address = (uplink.local.host, uplink.local.port)
    cloud.sendto(bytes(RECEIVE_BYTES + 1), address)
    sent = RECEIVE_BATCH + 3
    for i in range(sent):
        cloud.sendto(i.to_bytes(2, "big"), address)
    batch = _receive(uplink)
    assert len(batch) <= RECEIVE_BATCH - 1 and uplink.counters.truncated == 1
    rest = _receive(uplink)  # the next tick takes the rest
    got = [int.from_bytes(data, "big") for data, _ in batch + rest]
    assert got == sorted(got) and len(set(got)) == len(got)
    # What the socket's buffer could not take, the kernel dropped and counted; the
    # count rides on the next datagram it queues.
    cloud.sendto(b"after", address)
    assert [data for data, _ in _receive(uplink)] == [b"after"]
    assert len(got) + uplink.counters.kernel_drops == sent
    uplink.close()


def test_setup_failures_are_one_line_errors(cloud: socket.socket) -> None:
    unresolvable = re.escape("cannot resolve cloud.host 'no-such-host.invalid'")
    with pytest.raises(UplinkError, match=unresolvable):
        Uplink(LOCAL, "no-such-host.invalid", 1)
    taken = cloud.getsockname()
    with pytest.raises(UplinkError, match=re.escape(f"cannot bind local 127.0.0.1:{taken[1]}")):
        Uplink(NetTuple(*taken), "127.0.0.1", 9)


def _no_ports() -> int:
    """The kernel's count of UDP datagrams no socket took (this network namespace)."""
    lines = Path("/proc/net/snmp").read_text().splitlines()
    header, values = [line.split() for line in lines if line.startswith("Udp:")]
    return int(values[header.index("NoPorts")])


def test_datagrams_from_other_sources_are_dropped_by_the_kernel(cloud: socket.socket) -> None:
    uplink = _uplink(cloud)
    address = (uplink.local.host, uplink.local.port)
    before = _no_ports()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as spoofer:
        spoofer.bind(("127.0.0.1", 0))  # the cloud's host, another port
        for _ in range(100):
            spoofer.sendto(b"x" * 64, address)
    cloud.sendto(b"cloud", address)  # queued after all of them
    assert [data for data, _ in _receive(uplink)] == [b"cloud"]
    assert uplink.counters.received == 1
    assert _no_ports() - before >= 100  # counted by the kernel, not by us
    uplink.close()


def test_a_flood_from_the_clouds_own_address_cannot_starve_its_answers(
    cloud: socket.socket,
) -> None:
    """6 kpps (120 a tick at 50 Hz) of forged datagrams from the cloud's tuple:
    each tick still gets its own CONTROL, and the HMACs spent on the flood are capped."""
    uplink = _uplink(cloud)
    address = (uplink.local.host, uplink.local.port)
    key = bytes(range(32))
    session = EdgeSession(
        node_id=1,
        key_id=1,
        key=key,
        cloud=uplink.cloud,
        internal=uplink.local,
        sample_period_us=20_000,
        counter_epoch=1,
    )
    session.start(0.0)
    honest, forger = TagKey(key), TagKey(bytes(32))
    counter = SendCounter(5)
    rng = random.Random(1)
    ticks, flood = 100, 120

    def forged(i: int) -> bytes:
        # Fresh-looking counters above the cloud's; a CONTROL with a guessed echo, or a
        # KEEPALIVE (no echo to check), both with a tag under another key.
        msg: Control | Keepalive = (
            Control(rng.randrange(1 << 32), rng.randrange(1 << 62), 0, 0, Mode.DDPC, False, 0.2,
                    (0.0,) * 5)
            if i % 2
            else Keepalive(0)
        )  # fmt: skip
        return seal(msg, key_id=1, counter=(9 << 32) + i, key=forger, direction=Direction.DOWN)

    junk = [forged(i) for i in range(ticks * flood)]
    answered_in_tick = 0
    since = 0
    for k in range(ticks):
        now = k * 0.02
        t_send = 1_000_000_000 + k
        sample = Sample(k, t_send, 0.0, 0.0, -1, -1, 0, 0, -1, Mode.DDPC, Source.FRESH)
        session.sample(sample, now)
        answer = seal(
            Control(k, t_send, 0, 0, Mode.DDPC, False, 0.2, (0.1,) * 5),
            key_id=1,
            counter=counter.next(),
            key=honest,
            direction=Direction.DOWN,
        )
        burst = junk[k * flood : (k + 1) * flood]
        burst.insert(rng.randrange(flood), answer)
        for datagram in burst:
            cloud.sendto(datagram, address)
        datagrams, error = uplink.receive(time.monotonic_ns(), time.time_ns(), since)
        assert error is None
        for d in datagrams:
            since = max(since, d.arrival_ns)
            for event in session.receive(d.data, uplink.cloud, now + 0.01):
                if isinstance(event, ControlReceived) and event.control.k == k:
                    answered_in_tick += 1
    assert answered_in_tick == ticks, (answered_in_tick, session.drops, uplink.counters)
    drops = session.drops
    # Every forged CONTROL was dropped before its HMAC (its echo answers no sample of
    # ours); the KEEPALIVEs spent at most the bucket's tokens on HMACs.
    assert drops[DropReason.STALE] == ticks * flood // 2
    tokens = DOWNLINK_VERIFY_BURST + DOWNLINK_VERIFY_RATE_PER_S * ticks * 0.02
    assert drops[DropReason.BAD_TAG] <= tokens
    assert drops[DropReason.BAD_TAG] + drops[DropReason.RATE_LIMITED] == ticks * flood // 2
    uplink.close()
