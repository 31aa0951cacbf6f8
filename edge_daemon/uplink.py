"""The cloud link's UDP socket: connected, read once a tick, every datagram stamped by the kernel.

The daemon does not watch this socket. A CONTROL arriving between two ticks
would wake the daemon on its own, at a random phase of the period and with
cold caches (on the development VM that is about a quarter of the daemon's
CPU), only for the compensator to use it at the next tick anyway. Instead the
tick reads everything that arrived (:meth:`Uplink.receive`) just before it
chooses ``u(k)``, so no CONTROL that arrived in time is missed.

What the compensator needs from a CONTROL besides its content is *when it
arrived*: the delay it measures (the ``paper`` policy's tau, the samples'
``delay_us``, the STATUS line) is arrival time minus the echoed send time. The
kernel stamps every datagram as it is received and counts what the full queue
dropped (:mod:`common.kernel_rx`, shared with the pool); the arrival is kept
within ``[since_ns, now_ns]``, ``since_ns`` being the previous read. A datagram
without a stamp (counted in ``unstamped``) is taken as arrived at ``now_ns``.

The socket is connected, so the kernel drops datagrams from anyone but the
cloud (whatever is read is the cloud's) and reports ICMP errors (the cloud
down) on the next read or send; both are counted (``errors``). Nothing is
ever queued: a sample the socket's buffer cannot take is dropped and counted
(``dropped``), since one queued behind others would reach the cloud stale.
"""

from __future__ import annotations

import ipaddress
import select
import socket
from dataclasses import dataclass
from typing import NamedTuple

from common.errors import DpccsError
from common.kernel_rx import ANCILLARY_BYTES, KernelReceive
from common.protocol import NetTuple

#: Largest datagram read whole from the cloud (the protocol's are at most 1200 bytes).
RECEIVE_BYTES = 4096
#: Datagrams read per tick at most: a flood cannot hold the tick up for longer than
#: this. Above what the socket's default receive buffer holds (about 300 small
#: datagrams), so every tick empties it: the cloud's answer is never left queued
#: behind a flood (the session drops the flood before any HMAC), and what the
#: buffer cannot take the kernel drops and counts (``kernel_drops``).
RECEIVE_BATCH = 512
_MSG_TRUNC = int(socket.MSG_TRUNC)  # a plain int: IntFlag's & runs in Python


class UplinkError(DpccsError):
    """The socket cannot be set up; the message is one line naming what and why."""


class Datagram(NamedTuple):
    """One datagram from the cloud and its arrival on the caller's monotonic clock."""

    data: bytes
    arrival_ns: int


@dataclass(slots=True)
class UplinkCounters:
    """What the socket saw (the daemon's ``udp`` stats)."""

    sent: int = 0
    received: int = 0
    errors: int = 0  # ICMP errors (port unreachable: cloud down) and failed sends
    dropped: int = 0  # not sent: the socket's buffer was full (nothing is queued)
    unstamped: int = 0  # received without the kernel's timestamp (taken as arrived at the read)
    truncated: int = 0  # longer than RECEIVE_BYTES: not from our cloud, dropped
    kernel_drops: int = 0  # dropped by the kernel, the receive buffer full (as of the last read)


class Uplink:
    """A UDP socket bound to ``local`` and connected to the cloud, non-blocking.

    Parameters
    ----------
    local
        Numeric host and port to bind (port 0: any).
    cloud_host, cloud_port
        The cloud; a name is resolved once, here, for ``local``'s address family.

    Raises
    ------
    UplinkError
        The name does not resolve, the bind or the connect fails.
    """

    def __init__(self, local: NetTuple, cloud_host: str, cloud_port: int) -> None:
        ipv6 = ipaddress.ip_address(local.host).version == 6
        family = socket.AF_INET6 if ipv6 else socket.AF_INET
        # An ASCII name goes as bytes: a str is encoded with the IDNA codec, whose import
        # (stringprep, unicodedata) would stay resident for this one call.
        host: str | bytes = cloud_host.encode("ascii") if cloud_host.isascii() else cloud_host
        try:
            infos = socket.getaddrinfo(host, cloud_port, family, socket.SOCK_DGRAM)
        except OSError as exc:
            raise UplinkError(
                f"cannot resolve cloud.host {cloud_host!r} to an {'IPv6' if ipv6 else 'IPv4'} "
                f"address (local.host is {local.host}): {exc}"
            ) from None
        remote = infos[0][4]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            try:
                sock.bind((local.host, local.port))
            except OSError as exc:
                raise UplinkError(
                    f"cannot bind local {local.host}:{local.port}: {exc.strerror}"
                ) from None
            try:
                # Connected: the kernel drops datagrams from anyone else, and send needs no address.
                sock.connect(remote)
            except OSError as exc:
                raise UplinkError(
                    f"cannot reach cloud {cloud_host} ({remote[0]}) port {cloud_port}: "
                    f"{exc.strerror}"
                ) from None
        except BaseException:
            sock.close()
            raise
        self._sock = sock
        self._kernel = KernelReceive(sock)
        # Asked before each read: an empty socket then costs no BlockingIOError.
        self._ready = select.poll()
        self._ready.register(sock.fileno(), select.POLLIN)
        name, peer = sock.getsockname(), sock.getpeername()
        #: Our end as the kernel bound it, and the cloud's resolved address.
        self.local = NetTuple(name[0], name[1])
        self.cloud = NetTuple(peer[0], peer[1])
        self.counters = UplinkCounters()

    @property
    def stamped(self) -> bool:
        """Whether the kernel stamps received datagrams (False: arrival taken at the read)."""
        return self._kernel.stamped

    def receive(
        self, now_ns: int, wall_ns: int, since_ns: int
    ) -> tuple[list[Datagram], OSError | None]:
        """Every datagram waiting (at most :data:`RECEIVE_BATCH`), oldest first.

        Parameters
        ----------
        now_ns
            Monotonic clock, read just before the call.
        wall_ns
            ``time.time_ns()``, read with ``now_ns``: the kernel's stamps are on that clock.
        since_ns
            Nothing waiting arrived before this (the previous read); arrivals are
            kept within ``[since_ns, now_ns]``.

        Returns
        -------
        datagrams, error
            The datagrams with their arrival times, and the last ICMP error the
            reads reported (every one is counted in ``errors``).
        """
        out: list[Datagram] = []
        error: OSError | None = None
        sock, kernel, counters, ready = self._sock, self._kernel, self.counters, self._ready
        for _ in range(RECEIVE_BATCH):
            if not ready.poll(0):  # nothing waiting (an ICMP error shows as POLLERR)
                break
            try:
                data, ancillary, flags, _ = sock.recvmsg(RECEIVE_BYTES, ANCILLARY_BYTES)
            except BlockingIOError:
                break
            except OSError as exc:  # a connected UDP socket reports ICMP errors here
                counters.errors += 1
                error = exc
                continue
            if flags & _MSG_TRUNC:
                counters.truncated += 1
                continue
            counters.received += 1
            arrival = kernel.arrival(ancillary, now_ns, wall_ns, since_ns)
            if arrival < 0:
                counters.unstamped += 1
                arrival = now_ns
            out.append(Datagram(data, arrival))
        counters.kernel_drops = kernel.kernel_drops
        return out, error

    def send(self, datagrams: list[bytes]) -> OSError | None:
        """Send each datagram now, never waiting; the last OS error, if any (all are counted)."""
        error: OSError | None = None
        sock, counters = self._sock, self.counters
        for datagram in datagrams:
            try:
                sock.send(datagram)
            except BlockingIOError:
                counters.dropped += 1  # a sample queued behind others would arrive stale
            except OSError as exc:
                counters.errors += 1
                error = exc
            else:
                counters.sent += 1
        return error

    def close(self) -> None:
        """Release the socket (idempotent)."""
        self._sock.close()
