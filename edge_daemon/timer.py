"""The tick's wake-up: a periodic kernel timer (Linux ``timerfd``) read by the event loop.

Why not ``loop.call_at``: uvloop keeps libuv's millisecond clock, so its timers
fire up to a millisecond early or late before any load, and asyncio's own loop
rounds every epoll timeout up to a whole millisecond. Measured at 50 Hz on the
development machine: ``call_at`` lateness p50 0.55 ms (uvloop) and 0.8 ms
(asyncio), p99 1.3 to 2.9 ms; this timer p50 about 0.07 ms.

A timerfd armed with an absolute ``CLOCK_MONOTONIC`` start and an interval
expires at exactly ``start + n * period``: the kernel adds the interval to the
previous expiry, not to the wake-up, so the tick does not drift. The loop
watches the descriptor with ``add_reader`` like any other (asyncio and uvloop
alike) and nothing spins. A loop that was held up past several expiries gets
one callback; which ticks it missed is told by the clock
(:class:`~edge_daemon.ticker.TickSchedule`), so the expiry count the read
returns is not passed on.

``os.timerfd_create`` only arrives in Python 3.13; on 3.11 libc is called
through ``ctypes`` (stdlib).
"""

from __future__ import annotations

import asyncio
import ctypes
import os
import time
from collections.abc import Callable

_NS = 1_000_000_000
_TFD_TIMER_ABSTIME = 1


class _Timespec(ctypes.Structure):
    _fields_ = (("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long))


class _Itimerspec(ctypes.Structure):
    _fields_ = (("it_interval", _Timespec), ("it_value", _Timespec))


def _timespec(ns: int) -> _Timespec:
    return _Timespec(ns // _NS, ns % _NS)


class PeriodicTimer:
    """Calls ``callback()`` on the loop at ``start_ns + n * period_ns``.

    Parameters
    ----------
    loop
        The event loop whose thread runs the callback.
    start_ns
        First expiry, ``time.monotonic_ns()`` scale (CLOCK_MONOTONIC).
    period_ns
        Interval between expiries, > 0.
    callback
        Called once per wake-up (once for several expiries if the loop was held up).

    Raises
    ------
    OSError
        The kernel refused the timer (not Linux, or out of descriptors).
    """

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        start_ns: int,
        period_ns: int,
        callback: Callable[[], None],
    ) -> None:
        if period_ns <= 0:
            raise ValueError(f"period must be positive, got {period_ns} ns")
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            create, settime = libc.timerfd_create, libc.timerfd_settime
        except (OSError, AttributeError) as exc:
            raise OSError(f"no timerfd in this C library (Linux only): {exc}") from None
        fd = create(time.CLOCK_MONOTONIC, os.O_NONBLOCK | os.O_CLOEXEC)
        if fd < 0:
            errno = ctypes.get_errno()
            raise OSError(errno, f"timerfd_create: {os.strerror(errno)}")
        spec = _Itimerspec(_timespec(period_ns), _timespec(start_ns))
        if settime(fd, _TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
            errno = ctypes.get_errno()
            os.close(fd)
            raise OSError(errno, f"timerfd_settime: {os.strerror(errno)}")
        self._fd = fd
        self._loop = loop
        self._callback = callback
        loop.add_reader(fd, self._readable)

    def _readable(self) -> None:
        try:
            os.read(self._fd, 8)  # the expiry count, which re-arms the descriptor
        except BlockingIOError:  # another reader got there first; nothing expired
            return
        self._callback()

    def close(self) -> None:
        """Stop and release the timer (idempotent)."""
        if self._fd < 0:
            return
        self._loop.remove_reader(self._fd)
        os.close(self._fd)
        self._fd = -1
