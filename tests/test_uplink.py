"""The edge's cloud socket on real UDP: arrival stamps, errors, truncation, no queueing."""

from __future__ import annotations

import re
import socket
import time
from collections.abc import Iterator

import pytest

from common.protocol import NetTuple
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
    for i in range(RECEIVE_BATCH + 3):
        cloud.sendto(i.to_bytes(2, "big"), address)
    batch = _receive(uplink)
    assert [int.from_bytes(data, "big") for data, _ in batch] == list(range(RECEIVE_BATCH - 1))
    assert uplink.counters.truncated == 1
    rest = _receive(uplink)  # the next tick takes the rest
    assert [int.from_bytes(data, "big") for data, _ in rest] == list(
        range(RECEIVE_BATCH - 1, RECEIVE_BATCH + 3)
    )
    uplink.close()


def test_setup_failures_are_one_line_errors(cloud: socket.socket) -> None:
    unresolvable = re.escape("cannot resolve cloud.host 'no-such-host.invalid'")
    with pytest.raises(UplinkError, match=unresolvable):
        Uplink(LOCAL, "no-such-host.invalid", 1)
    taken = cloud.getsockname()
    with pytest.raises(UplinkError, match=re.escape(f"cannot bind local 127.0.0.1:{taken[1]}")):
        Uplink(NetTuple(*taken), "127.0.0.1", 9)
