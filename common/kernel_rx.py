"""A UDP socket's kernel receive stamps and drop count, for the edge's uplink and the pool.

Both daemons need *when* a datagram arrived, not when their loop got round to
reading it: a datagram that waited in the socket's queue (behind a flood, or
while the loop was busy) must be seen as waiting. The kernel stamps every
datagram as it is received (``SO_TIMESTAMPNS_NEW``, Linux 5.1 and later;
``SO_TIMESTAMPNS_OLD`` before), on ``CLOCK_REALTIME``. The stamp's age on that
clock, taken at the read, is subtracted from the caller's monotonic ``now``: the
arrival on the monotonic clock, to within the realtime clock's slew over the wait
(NTP slews at most 500 ppm: under 10 µs in 20 ms). A realtime clock step between
arrival and read would make the age meaningless, so the arrival is kept within
``[since_ns, now_ns]``, the caller's promise that nothing read now arrived before
``since_ns``. A datagram without a stamp is the caller's to count and take as
arrived at ``now_ns``. The kernel turns its receive stamps on in deferred work
after the first socket on the machine asks for them: a datagram received in that
moment is stamped when it is read, which looks the same as one that has just
arrived (only the first ones after start, if any).

``SO_RXQ_OVFL`` has the kernel send, with each datagram, how many the socket's
full receive queue dropped so far: a flood that overflows the buffer is counted,
not invisible.
"""

from __future__ import annotations

import contextlib
import socket
import struct

# Python's socket module names neither option. The values are asm-generic's (x86,
# ARM, RISC-V, PowerPC, s390: every architecture Debian runs on a small board).
_SO_TIMESTAMPNS_NEW = 64  # struct __kernel_timespec: two int64, whatever the word size
_SO_TIMESTAMPNS_OLD = 35  # struct timespec: two C longs
_STAMP_FORMATS = {
    _SO_TIMESTAMPNS_NEW: struct.Struct("=qq"),
    _SO_TIMESTAMPNS_OLD: struct.Struct("@ll"),  # native: a C long is the word size
}
_SO_RXQ_OVFL = 40  # the receive queue's drop count, with each datagram (uint32)
_OVERFLOW = struct.Struct("=I")
_NS = 1_000_000_000
_SOL_SOCKET = socket.SOL_SOCKET

#: Ancillary buffer ``recvmsg`` needs for the stamp and the drop count.
ANCILLARY_BYTES = socket.CMSG_SPACE(16) + socket.CMSG_SPACE(_OVERFLOW.size)


class KernelReceive:
    """Turns a socket's receive stamps and drop count on, and reads them off each datagram.

    Parameters
    ----------
    sock
        A UDP socket; its options are set here.
    """

    __slots__ = ("_kind", "_stamp", "kernel_drops")

    def __init__(self, sock: socket.socket) -> None:
        self._kind = -1
        self._stamp: struct.Struct | None = None
        for option in (_SO_TIMESTAMPNS_NEW, _SO_TIMESTAMPNS_OLD):
            try:
                sock.setsockopt(socket.SOL_SOCKET, option, 1)
            except OSError:
                continue
            self._kind, self._stamp = option, _STAMP_FORMATS[option]
            break
        with contextlib.suppress(OSError):  # Linux 2.6.33 and later
            sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
        #: Datagrams the kernel dropped, the receive queue full (as of the last datagram read).
        self.kernel_drops = 0

    @property
    def stamped(self) -> bool:
        """Whether the kernel stamps received datagrams (False: the caller takes the read time)."""
        return self._stamp is not None

    def arrival(
        self, ancillary: list[tuple[int, int, bytes]], now_ns: int, wall_ns: int, since_ns: int
    ) -> int:
        """The datagram's arrival on the monotonic clock, ``-1`` if it has no stamp.

        Also takes the drop count the datagram carries into :attr:`kernel_drops`.

        Parameters
        ----------
        ancillary
            ``recvmsg``'s ancillary data of the datagram.
        now_ns
            Monotonic clock, read just before the read.
        wall_ns
            ``time.time_ns()``, read with ``now_ns``: the kernel's stamps are on that clock.
        since_ns
            Nothing read now arrived before this; the arrival is kept within
            ``[since_ns, now_ns]``.
        """
        arrival = -1
        for level, kind, payload in ancillary:
            if level != _SOL_SOCKET:
                continue
            if kind == self._kind:
                assert self._stamp is not None
                seconds, nanoseconds = self._stamp.unpack_from(payload)
                age = wall_ns - (seconds * _NS + nanoseconds)
                arrival = max(since_ns, now_ns - max(age, 0))
            elif kind == _SO_RXQ_OVFL:
                # The socket's drops before this datagram was queued (sent only once
                # there was one).
                (self.kernel_drops,) = _OVERFLOW.unpack_from(payload)
        return arrival
