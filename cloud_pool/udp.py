"""The pool's UDP socket: every datagram with the kernel's arrival stamp, kernel drops counted.

The front's receive time of a sample is its ``t1`` (echoed to the edge in the
CONTROL) and the start of the time the cloud held it (``late`` when that exceeds
Ts). Stamped at the read, a sample that waited in the socket's queue (behind a
flood, or while the front's loop was busy) would look as if it had just arrived:
2 s of a 200 kpps flood raised an honest node's delay p99 from 5 to 116 ms with
``late`` still 0, and the kernel's 47k-73k drops appeared nowhere. So the socket
reads the kernel's receive stamp of each datagram and the queue's drop count
(:mod:`common.kernel_rx`, as the edge's uplink does).

Arrivals are kept non-decreasing (``since_ns`` is the previous datagram's): the
queue is first in, first out, and the bind table's rate limits want time not to
run back. A send the socket's buffer cannot take is dropped and counted: a
CONTROL queued behind others would reach its edge stale anyway.
"""

from __future__ import annotations

import contextlib
import socket
from dataclasses import dataclass

from common.kernel_rx import ANCILLARY_BYTES, KernelReceive
from common.protocol import NetTuple

#: Largest UDP payload: datagrams are read whole, so that the endpoint sees (and
#: counts) an oversize one as it is.
_DATAGRAM_MAX = 65_535
#: Datagrams read per readiness of the socket at most: the loop then serves the
#: workers' pipes and timers before reading on, whatever arrives.
RECEIVE_BATCH = 256


@dataclass(slots=True)
class SocketCounters:
    """What the pool's socket saw (``socket`` in ``dpccs-ctl status --json``).

    Attributes
    ----------
    received
        Datagrams read.
    kernel_drops
        Datagrams the kernel dropped before the front could read them, the
        receive buffer full (a flood, or the front too slow).
    unstamped
        Datagrams read without the kernel's stamp (taken as arrived at the read).
    send_dropped
        Datagrams not sent: the send buffer was full.
    errors
        Failed reads and sends (ICMP errors the kernel reports, unreachable edges).
    """

    received: int = 0
    kernel_drops: int = 0
    unstamped: int = 0
    send_dropped: int = 0
    errors: int = 0


class PoolSocket:
    """The pool's non-blocking UDP socket, bound to ``listen``.

    Parameters
    ----------
    listen
        Numeric host and port to bind.
    buffer_bytes
        Receive and send buffer asked for (the kernel caps it at ``rmem_max`` and
        ``wmem_max``).
    start_ns
        Monotonic clock now: no datagram read later arrived before it.

    Raises
    ------
    OSError
        The bind fails.
    """

    def __init__(self, listen: NetTuple, buffer_bytes: int, start_ns: int) -> None:
        family = socket.AF_INET6 if ":" in listen.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, opt, buffer_bytes)
            sock.bind((listen.host, listen.port))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self._kernel = KernelReceive(sock)
        self._buffer = bytearray(_DATAGRAM_MAX)
        self._since_ns = start_ns
        self.counters = SocketCounters()

    def fileno(self) -> int:
        """The socket's descriptor (for the event loop's reader)."""
        return self._sock.fileno()

    @property
    def address(self) -> NetTuple:
        """The bound address."""
        name = self._sock.getsockname()
        return NetTuple(str(name[0]), int(name[1]))

    @property
    def stamped(self) -> bool:
        """Whether the kernel stamps received datagrams."""
        return self._kernel.stamped

    def receive(self, now_ns: int, wall_ns: int) -> list[tuple[bytes, NetTuple, int]]:
        """The datagrams waiting (at most :data:`RECEIVE_BATCH`), oldest first, with arrivals.

        Parameters
        ----------
        now_ns
            Monotonic clock, read just before the call.
        wall_ns
            ``time.time_ns()``, read with ``now_ns``.

        Returns
        -------
        list of (data, source, arrival_ns)
            Arrivals on the monotonic clock, non-decreasing, at most ``now_ns``.
        """
        out: list[tuple[bytes, NetTuple, int]] = []
        sock, kernel, counters, buffer = self._sock, self._kernel, self.counters, self._buffer
        since = min(self._since_ns, now_ns)
        for _ in range(RECEIVE_BATCH):
            try:
                size, ancillary, _, addr = sock.recvmsg_into([buffer], ANCILLARY_BYTES)
            except BlockingIOError:
                break
            except OSError:  # an ICMP error the kernel queued on the socket
                counters.errors += 1
                continue
            arrival = kernel.arrival(ancillary, now_ns, wall_ns, since)
            if arrival < 0:
                counters.unstamped += 1
                arrival = max(since, now_ns)
            since = arrival
            out.append((bytes(buffer[:size]), NetTuple(addr[0], addr[1]), arrival))
        counters.received += len(out)
        counters.kernel_drops = kernel.kernel_drops
        self._since_ns = since
        return out

    def send(self, data: bytes, dest: NetTuple) -> None:
        """Send one datagram now, never waiting (a full buffer drops it, counted)."""
        try:
            self._sock.sendto(data, (dest.host, dest.port))
        except BlockingIOError:
            self.counters.send_dropped += 1
        except OSError:
            self.counters.errors += 1

    def close(self) -> None:
        """Release the socket (idempotent)."""
        self._sock.close()
