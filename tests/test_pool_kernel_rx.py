"""The pool sees queueing and floods: kernel arrival stamps and kernel drops, on real UDP.

First the socket adapter (``cloud_pool/udp.py``) alone on loopback, read as if
its loop had been blocked (the read's clocks are passed in: no sleeping), then a
real pool (``dpccs-cloud serve``) stopped with SIGSTOP while an honest edge keeps
sending and a flood fills its socket: after SIGCONT the samples that waited are
``late`` (their ``t1`` is their arrival, not the read) and the kernel's drops are
in ``dpccs-ctl status``.
"""

from __future__ import annotations

import asyncio
import signal
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pool_config import poll, serve_pool, status_line, write_config

from cloud_pool.udp import PoolSocket
from common.protocol import NetTuple

LOOPBACK = NetTuple("127.0.0.1", 0)
WAIT = 5.0  # upper bound of a wait for an event; never reached when things work
HELD_NS = 10 * 10**9  # how long the "blocked loop" held the datagram before reading it


@pytest.fixture
def peer() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    yield sock
    sock.close()


def _address(pool_socket: PoolSocket) -> tuple[str, int]:
    bound = pool_socket.address
    return bound.host, bound.port


def _await_stamping(pool_socket: PoolSocket, peer: socket.socket) -> None:
    """Wait until the kernel stamps on receipt (see :mod:`common.kernel_rx`).

    A probe read as if 10 s later shows which stamp is in force: a receipt stamp
    then looks 10 s old, a read stamp fresh.
    """
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        peer.sendto(b"probe", _address(pool_socket))
        now = time.monotonic_ns() + HELD_NS
        got = pool_socket.receive(now, time.time_ns() + HELD_NS)
        if any(now - arrival >= HELD_NS // 2 for _, _, arrival in got):
            return
    raise AssertionError(f"the kernel did not stamp on receipt within {WAIT} s")


def test_a_datagram_held_while_the_loop_is_blocked_keeps_its_arrival(
    peer: socket.socket,
) -> None:
    pool_socket = PoolSocket(LOOPBACK, 1 << 20, time.monotonic_ns())
    assert pool_socket.stamped
    _await_stamping(pool_socket, peer)
    before = time.monotonic_ns()
    peer.sendto(b"held", _address(pool_socket))  # on loopback, queued before sendto returns
    after = time.monotonic_ns()
    oversize = bytes(5000)
    peer.sendto(oversize, _address(pool_socket))
    # The loop gets round to the socket HELD_NS later (both clocks moved on).
    now = after + HELD_NS
    (held, source, t1), (big, _, t2) = pool_socket.receive(now, time.time_ns() + HELD_NS)
    assert held == b"held" and source == NetTuple(*peer.getsockname())
    # The kernel's stamp, give or take the conversion from the realtime clock.
    assert before - 1_000_000 <= t1 <= after + 1_000_000
    assert big == oversize  # read whole: the endpoint sees and counts it as it is
    assert t1 <= t2 <= now
    assert pool_socket.counters.unstamped == 0
    assert pool_socket.receive(now, time.time_ns() + HELD_NS) == []
    pool_socket.close()


def test_a_burst_over_the_receive_buffer_is_counted_as_kernel_drops(
    peer: socket.socket,
) -> None:
    pool_socket = PoolSocket(LOOPBACK, 4096, time.monotonic_ns())  # the kernel's smallest
    address = _address(pool_socket)
    sent = 2000
    for i in range(sent):
        peer.sendto(i.to_bytes(4, "big") + bytes(196), address)
    got: list[int] = []
    while batch := pool_socket.receive(time.monotonic_ns(), time.time_ns()):
        got += [int.from_bytes(data[:4], "big") for data, _, _ in batch]
    assert got == sorted(got) and len(got) < sent
    # The count rides on the next datagram the kernel queues.
    peer.sendto(b"after", address)
    assert [d for d, _, _ in pool_socket.receive(time.monotonic_ns(), time.time_ns())] == [b"after"]
    assert len(got) + pool_socket.counters.kernel_drops == sent
    pool_socket.close()


def test_a_stopped_pool_counts_a_queued_sample_late_and_a_flood_as_kernel_drops(
    tmp_path: Path,
) -> None:
    path = write_config(tmp_path, [1], workers=1)
    with serve_pool(path) as pool:

        async def scenario() -> tuple[int, int, int]:
            fleet = pool.fleet([1])
            await fleet.start()
            try:
                # Answered: the pool serves the node.
                await poll(
                    lambda: status_line(pool.status(), 1),
                    lambda line: line["samples"] >= 50,
                    30,
                    "50 samples served",
                )
                before = pool.status()
                late_before = status_line(before, 1)["late"]
                assert before["drops"]["kernel_overflow"] == 0
                pool.process.send_signal(signal.SIGSTOP)  # the front's loop blocked
                try:
                    # One more sample waits in the socket's queue, the newest the pool
                    # will have (the worker answers a node's newest sample, skips older).
                    await fleet.run_ticks(1, 1, timeout=WAIT)
                    fleet.pause(1)
                    # A flood fills the rest of the queue, and then some.
                    flood = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    for _ in range(20_000):
                        flood.sendto(bytes(1000), (pool.cloud.host, pool.cloud.port))
                    flood.close()
                    # The sample is held over two more periods: late however fast the
                    # pool is once it runs again.
                    await fleet.run_ticks(1, 2, timeout=WAIT)
                finally:
                    pool.process.send_signal(signal.SIGCONT)
                fleet.pause(1, paused=False)
                after = await poll(
                    pool.status,
                    lambda s: (
                        s["drops"]["kernel_overflow"] > 0
                        and status_line(s, 1)["late"] >= late_before + 1
                    ),
                    30,
                    "kernel drops and late samples",
                )
                return late_before, status_line(after, 1)["late"], after["drops"]["kernel_overflow"]
            finally:
                await fleet.stop()

        late_before, late_after, kernel = asyncio.run(scenario())
    assert late_after >= late_before + 1
    assert kernel > 0
