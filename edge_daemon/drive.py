"""Thin pyserial adapter between the edge daemon's tick and the servo drive.

pyserial opens and configures the port (termios, exclusive lock); the data path
is ``os.read``/``os.write`` on its non-blocking file descriptor, and waiting is
``poll(2)`` on it, done by the tick itself (:meth:`DriveLink.wait_for`): the tick
asks the drive, waits at most ``serial.timeout_s`` for the answer and commands
on it, all in one callback of the event loop. The port is not watched by the
loop between ticks, since nothing waits for what arrives then (the COMMAND's
REPORT is read at the next tick): each tick costs the daemon two wake-ups, the
tick's and the answer's, instead of one per frame. The loop is held up for at
most the reply deadline, which the configuration keeps below the period.

A read is only made when ``poll`` says the port is readable: with pyserial's
``timeout=0`` (``VMIN = VTIME = 0``) an empty port reads as zero bytes, which
is also how a vanished device reads. A vanished port (cable or USB adapter
pulled, pty closed) shows up as ``EIO``, a hang-up or end-of-file on read, or
an error on write; it becomes :attr:`LinkState.DISCONNECTED`, never an
exception. The daemon calls :meth:`DriveLink.poll` every tick, which reopens
the port on the schedule of a :class:`Backoff`, a pure state machine driven by
``now``.

A drive that stops answering while its port stays open (a stall) is not a
disconnection; the daemon sees it as reports that stop arriving.
"""

from __future__ import annotations

import contextlib
import enum
import math
import os
import select
import time
from collections.abc import Callable
from dataclasses import dataclass

import serial

from edge_daemon.drive_protocol import Frame, FrameParser, ParserStats, encode

_PARITIES = {"N": serial.PARITY_NONE, "E": serial.PARITY_EVEN, "O": serial.PARITY_ODD}
_READ_CHUNK = 4096
_READABLE = select.POLLIN | select.POLLPRI


@dataclass(frozen=True, slots=True)
class SerialConfig:
    """How to open the drive's port (defaults: 115200 8N1, no flow control, exclusive).

    Raises
    ------
    ValueError
        A setting no UART supports; the message names it.
    """

    port: str
    baudrate: int = 115200
    bytesize: int = 8
    parity: str = "N"
    stopbits: int = 1
    rtscts: bool = False
    xonxoff: bool = False
    # An flock on the port, so a second daemon started by mistake cannot interleave frames.
    exclusive: bool = True

    def __post_init__(self) -> None:
        if not self.port:
            raise ValueError("port must be a device path")
        if not 50 <= self.baudrate <= 4_000_000:
            raise ValueError(f"baudrate must be in 50..4000000, got {self.baudrate!r}")
        if self.bytesize not in (5, 6, 7, 8):
            raise ValueError(f"bytesize must be 5, 6, 7 or 8, got {self.bytesize!r}")
        if self.parity not in _PARITIES:
            raise ValueError(f"parity must be one of N, E, O, got {self.parity!r}")
        if self.stopbits not in (1, 2):
            raise ValueError(f"stopbits must be 1 or 2, got {self.stopbits!r}")


class Backoff:
    """Reconnect schedule: exponential from ``initial`` up to ``maximum`` (pure, takes ``now``).

    Parameters
    ----------
    initial
        Delay after the first failure (s).
    maximum
        Largest delay (s).
    factor
        Growth of the delay per consecutive failure.
    """

    def __init__(self, initial: float = 0.1, maximum: float = 2.0, factor: float = 2.0) -> None:
        if not (0 < initial <= maximum and math.isfinite(maximum) and factor >= 1):
            raise ValueError("need 0 < initial <= maximum < inf and factor >= 1")
        self._initial = initial
        self._maximum = maximum
        self._factor = factor
        self._delay = initial
        self._next = -math.inf
        #: Failures since the last :meth:`succeeded`.
        self.failures = 0

    @property
    def next_attempt(self) -> float:
        """Earliest time of the next attempt (``-inf``: now)."""
        return self._next

    def due(self, now: float) -> bool:
        """Whether an attempt may be made at ``now``."""
        return now >= self._next

    def failed(self, now: float) -> float:
        """Record a failure at ``now``; returns the time of the next attempt."""
        self.failures += 1
        self._next = now + self._delay
        self._delay = min(self._delay * self._factor, self._maximum)
        return self._next

    def succeeded(self) -> None:
        """Record a healthy connection: the next failure waits ``initial`` again."""
        self.failures = 0
        self._delay = self._initial
        self._next = -math.inf


class LinkState(enum.Enum):
    """Whether the port is open."""

    CONNECTED = "connected"
    DISCONNECTED = "disconnected"


@dataclass(frozen=True, slots=True)
class LinkChange:
    """A transition of the link, with the reason a person can read."""

    state: LinkState
    at: float  # clock of the link
    reason: str


@dataclass(frozen=True, slots=True)
class LinkStats:
    """Counters of a :class:`DriveLink` (the parser's are in :attr:`DriveLink.parser_stats`)."""

    connects: int
    disconnects: int
    open_failures: int
    frames_sent: int
    bytes_sent: int
    #: Frames not sent: the port was closed, or its output buffer still held the last one.
    frames_not_sent: int
    bytes_received: int


class DriveLink:
    """The drive's serial port: frames out, frames in (while waiting), link changes.

    Starts disconnected; the first :meth:`poll` opens the port.

    Parameters
    ----------
    config
        Port settings.
    on_frame
        Called with each received frame and its receive time on ``clock``.
    on_change
        Called on every :class:`LinkChange`.
    clock
        Monotonic clock, in seconds, used to stamp frames and link changes.
    backoff
        Reconnect schedule; ``Backoff()`` by default.
    """

    def __init__(
        self,
        config: SerialConfig,
        on_frame: Callable[[Frame, float], None],
        on_change: Callable[[LinkChange], None],
        *,
        clock: Callable[[], float] = time.monotonic,
        backoff: Backoff | None = None,
    ) -> None:
        self.config = config
        self._on_frame = on_frame
        self._on_change = on_change
        self._clock = clock
        self.backoff = backoff if backoff is not None else Backoff()
        self._parser = FrameParser()
        self._port: serial.Serial | None = None
        self._fd = -1
        self._poller = select.poll()
        self._unsent = b""
        self._healthy = False
        self._connects = 0
        self._disconnects = 0
        self._open_failures = 0
        self._frames_sent = 0
        self._bytes_sent = 0
        self._frames_not_sent = 0
        self._bytes_received = 0

    @property
    def state(self) -> LinkState:
        """Whether the port is open now."""
        return LinkState.CONNECTED if self._port is not None else LinkState.DISCONNECTED

    @property
    def stats(self) -> LinkStats:
        """A snapshot of the link's counters."""
        return LinkStats(
            connects=self._connects,
            disconnects=self._disconnects,
            open_failures=self._open_failures,
            frames_sent=self._frames_sent,
            bytes_sent=self._bytes_sent,
            frames_not_sent=self._frames_not_sent,
            bytes_received=self._bytes_received,
        )

    @property
    def parser_stats(self) -> ParserStats:
        """Counters of the frame parser (bad CRC, torn, resyncs ...), over all connections."""
        return self._parser.stats

    def poll(self, now: float) -> LinkState:
        """Reopen the port if it is closed and the backoff allows it; call once per tick.

        Opening a serial device is a few non-blocking syscalls (pyserial opens with
        ``O_NONBLOCK``), so it fits inside a tick.
        """
        if self._port is None and self.backoff.due(now):
            self._open(now)
        return self.state

    def send(self, frame: Frame) -> bool:
        """Write one frame without blocking.

        Returns
        -------
        bool
            True if the whole frame went to the kernel (or is being flushed after
            a partial write); False if it was not sent, because the port is
            closed or still flushing the previous frame. A stale command is worth
            less than the next tick's, so nothing is queued.
        """
        data = encode(frame)
        if self._unsent and self._port is not None:
            self._write(self._unsent, new_frame=False)  # the rest of the previous frame first
        if self._port is None or self._unsent:
            self._frames_not_sent += 1
            return False
        return self._write(data)

    def wait_for(self, done: Callable[[], bool], deadline: float) -> None:
        """Read the port until ``done()`` holds, the port closes or ``deadline`` passes.

        ``deadline`` is on this link's clock; ``done`` is checked after every read
        (the frames reach ``on_frame`` first).
        """
        while not done() and self._port is not None:
            remaining = deadline - self._clock()
            if remaining <= 0:
                return
            self.wait(remaining)

    def wait(self, timeout_s: float) -> None:
        """Wait at most ``timeout_s`` for the port, then read and parse what it has.

        Returns after the first readiness (a frame may still be incomplete: call
        again with what is left of the deadline), after ``timeout_s`` with nothing
        read, or at once when the port is closed. ``0`` reads what is waiting
        without waiting. ``poll(2)`` counts in whole milliseconds, so a wait may
        end up to 1 ms after ``timeout_s``. Frames go to ``on_frame``, stamped
        with the time they were read; a half-written frame is finished here when
        the port takes it.
        """
        if self._port is None:
            return
        try:
            events = self._poller.poll(max(0, math.ceil(timeout_s * 1000)))
        except OSError as exc:
            self._lost(f"poll failed: {exc}")
            return
        for _, mask in events:
            if mask & select.POLLOUT and self._unsent:
                self._write(self._unsent, new_frame=False)
            if self._port is not None and mask & ~select.POLLOUT:
                self._read()  # readable, or a hang-up / error that the read reports

    def close(self) -> None:
        """Close the port for good (no :class:`LinkChange` is reported)."""
        self._release()

    # ----------------------------------------------------------------- internals

    def _open(self, now: float) -> None:
        cfg = self.config
        port: serial.Serial | None = None
        try:
            port = serial.Serial(
                cfg.port,
                baudrate=cfg.baudrate,
                bytesize=cfg.bytesize,
                parity=_PARITIES[cfg.parity],
                stopbits=cfg.stopbits,
                rtscts=cfg.rtscts,
                xonxoff=cfg.xonxoff,
                exclusive=cfg.exclusive,
                timeout=0,
                write_timeout=0,
            )
            # Bytes queued before we opened belong to nobody's frame.
            port.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            if port is not None:
                with contextlib.suppress(serial.SerialException, OSError):
                    port.close()
            self._open_failures += 1
            self.backoff.failed(now)
            # Only the first failure of a run is news; the rest would flood the log.
            if self.backoff.failures == 1:
                self._on_change(LinkChange(LinkState.DISCONNECTED, now, f"open failed: {exc}"))
            return
        self._port = port
        self._fd = port.fileno()
        self._healthy = False
        self._parser.reset()
        self._poller.register(self._fd, _READABLE)
        self._connects += 1
        self._on_change(LinkChange(LinkState.CONNECTED, now, f"opened {cfg.port}"))

    def _read(self) -> None:
        try:
            data = os.read(self._fd, _READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._lost(f"read failed: {exc}")
            return
        if not data:
            self._lost("end of file on read (device gone)")
            return
        self._bytes_received += len(data)
        now = self._clock()
        for frame in self._parser.feed(data):
            if not self._healthy:
                # The port opened and a drive answered: reset the backoff only now, so
                # a port that opens and dies at once keeps backing off.
                self._healthy = True
                self.backoff.succeeded()
            self._on_frame(frame, now)
            if self._port is None:  # on_frame closed the link
                return

    def _write(self, data: bytes, *, new_frame: bool = True) -> bool:
        try:
            written = os.write(self._fd, data)
        except (BlockingIOError, InterruptedError):
            written = 0
        except OSError as exc:
            self._lost(f"write failed: {exc}")
            return False
        if new_frame:
            self._frames_sent += 1
        self._bytes_sent += written
        self._unsent = data[written:]
        # A whole new frame leaves the watch as it was (send() writes one only when
        # nothing was pending); a part written, or a remainder flushed, changes it.
        if self._unsent or not new_frame:
            # Finish the frame when the kernel has room (wait() watches for it): half a
            # frame on the line would be a torn frame for the drive.
            self._poller.modify(self._fd, _READABLE | (select.POLLOUT if self._unsent else 0))
        return True

    def _lost(self, reason: str) -> None:
        self._release()
        self._disconnects += 1
        now = self._clock()
        self.backoff.failed(now)
        self._on_change(LinkChange(LinkState.DISCONNECTED, now, reason))

    def _release(self) -> None:
        if self._port is None:
            return
        with contextlib.suppress(KeyError):
            self._poller.unregister(self._fd)
        # Closing a vanished device can fail; the descriptor is gone either way.
        with contextlib.suppress(serial.SerialException, OSError):
            self._port.close()
        self._port = None
        self._fd = -1
        self._unsent = b""
