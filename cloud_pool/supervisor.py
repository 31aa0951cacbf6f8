"""The supervisor: notice a dead worker, restart it, and give its nodes their data back.

A worker can die at any moment, even by SIGKILL, so nothing it holds is the only
copy of anything that matters. The front keeps, per node, the last ``2N + j - 1``
samples it received (:class:`History`, the DDPC window's worth) together with the
node's parameters, reference and last reported mode. When a worker dies:

1. Death is noticed twice over, whichever comes first: the process sentinel
   becomes readable (the fork server reports the exit) or the pipe reaches EOF.
2. The front's outbox towards it is reset (in-flight samples are gone; the edges
   keep walking along their last sequence, then their local fallback holds the
   plant) and the samples that keep arriving go into the histories only.
3. After :class:`RestartPolicy`'s delay (none, unless the worker keeps dying young)
   a new process is forked and receives one CONFIGURE per node carrying that
   history and mode: the node's window is full again, so it resumes DDPC at once
   instead of collecting 2N + j samples under PID again.

:class:`History` and :class:`RestartPolicy` are pure; :class:`Supervisor` is the
asyncio glue around the processes.
"""

from __future__ import annotations

import asyncio
import logging
import os
from collections import deque
from collections.abc import Callable
from typing import Any

from cloud_pool.ipc import HistoryRow
from cloud_pool.pool import WorkerProcess

log = logging.getLogger(__name__)


class History:
    """The front's copy of a node's newest samples, enough to refill its DDPC window.

    Parameters
    ----------
    size
        Samples kept: the node's ``2N + j - 1``.
    """

    __slots__ = ("_rows",)

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"history size must be positive, got {size}")
        self._rows: deque[HistoryRow] = deque(maxlen=size)

    def __len__(self) -> int:
        return len(self._rows)

    @property
    def size(self) -> int:
        """Samples kept at most."""
        maxlen = self._rows.maxlen
        assert maxlen is not None
        return maxlen

    @property
    def last_k(self) -> int | None:
        """Index of the newest sample kept."""
        return self._rows[-1].k if self._rows else None

    def append(self, k: int, u: float, y: float) -> None:
        """Record a received sample (in arrival order; the worker sorts out reordering)."""
        self._rows.append(HistoryRow(k, u, y))

    def rows(self) -> tuple[HistoryRow, ...]:
        """The samples kept, oldest first."""
        return tuple(self._rows)

    def resize(self, size: int) -> None:
        """Keep ``size`` samples from now on (the node's N or j changed)."""
        if size < 1:
            raise ValueError(f"history size must be positive, got {size}")
        self._rows = deque(self._rows, maxlen=size)

    def clear(self) -> None:
        """Forget everything (the node's data retention ran out)."""
        self._rows.clear()


class RestartPolicy:
    """How long to wait before restarting a dead worker.

    A worker that ran at least ``stable_s`` is restarted at once: a crash of a
    long-running worker is an accident and every tick of delay is a tick its
    nodes spend without the cloud. A worker that keeps dying young (a bug that
    kills it at start, a node whose data crash it) is restarted after a delay
    that doubles from ``first_s`` up to ``max_s``, so a crash loop cannot eat
    the front's core.

    Parameters
    ----------
    stable_s
        Uptime after which a death counts as an accident.
    first_s, max_s
        First and largest delay of a crash loop (s).
    """

    def __init__(self, *, stable_s: float = 10.0, first_s: float = 0.1, max_s: float = 5.0) -> None:
        if not (stable_s >= 0 and 0 < first_s <= max_s):
            raise ValueError("need stable_s >= 0 and 0 < first_s <= max_s")
        self._stable = stable_s
        self._first = first_s
        self._max = max_s
        self._quick: dict[int, int] = {}

    def delay(self, worker: int, started: float, died: float) -> float:
        """Seconds to wait before restarting ``worker``, which ran from ``started`` to ``died``."""
        if died - started >= self._stable:
            self._quick[worker] = 0
            return 0.0
        n = self._quick.get(worker, 0) + 1
        self._quick[worker] = n
        return float(min(self._max, self._first * 2 ** (n - 1)))


class Supervisor:
    """Starts the worker processes, reads their answers, restarts them when they die.

    Parameters
    ----------
    loop
        The front's event loop.
    ctx
        A ``multiprocess`` context (:func:`cloud_pool.pool.spawn_context`).
    workers
        How many worker processes.
    on_batch
        Called with ``(worker, raw)`` for every batch a worker writes.
    on_started
        Called with the worker index once a (re)started worker can take batches.
    on_died
        Called with ``(worker, exit status or None)`` when a worker is found dead.
    clock
        Monotonic seconds (for the restart policy).
    policy
        When to restart; :class:`RestartPolicy` defaults if None.
    """

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        ctx: Any,
        workers: int,
        *,
        on_batch: Callable[[int, bytes], None],
        on_started: Callable[[int], None],
        on_died: Callable[[int, int | None], None],
        clock: Callable[[], float],
        policy: RestartPolicy | None = None,
    ) -> None:
        if workers < 1:
            raise ValueError(f"need at least one worker, got {workers}")
        self._loop = loop
        self._ctx = ctx
        self._on_batch = on_batch
        self._on_started = on_started
        self._on_died = on_died
        self._clock = clock
        self._policy = policy if policy is not None else RestartPolicy()
        self._procs: list[WorkerProcess | None] = [None] * workers
        self._started_at = [0.0] * workers
        self._pending: dict[int, asyncio.TimerHandle] = {}
        self._closing = False
        #: Workers restarted after a death, per index.
        self.restarts = [0] * workers
        #: Last exit status of each worker (None while it has not died).
        self.last_exit: list[int | None] = [None] * workers

    @property
    def workers(self) -> int:
        """Number of worker slots."""
        return len(self._procs)

    def start(self) -> None:
        """Start every worker (the first start also boots the fork server)."""
        for index in range(len(self._procs)):
            self._start(index)

    def pid(self, index: int) -> int | None:
        """Process id of a live worker, None while it is dead or restarting."""
        proc = self._procs[index]
        return None if proc is None else proc.pid

    def alive(self, index: int) -> bool:
        """Whether the worker can take batches."""
        return self._procs[index] is not None

    def send_buffer(self, index: int) -> int | None:
        """The kernel's send buffer on the front's end of a live worker's pipe."""
        proc = self._procs[index]
        return None if proc is None else proc.send_buffer

    def write(self, index: int, data: bytes) -> bool:
        """Write a batch to a worker; False (and the worker is handled as dead) on failure."""
        proc = self._procs[index]
        if proc is None:
            return False
        try:
            proc.conn.send_bytes(data)
        except OSError:
            self._dead(index)
            return False
        return True

    def kill(self, index: int) -> None:
        """Treat a worker as broken (it sent garbage): kill it; the restart follows."""
        proc = self._procs[index]
        if proc is not None:
            proc.kill()
            self._dead(index)

    def _start(self, index: int) -> None:
        self._pending.pop(index, None)
        if self._closing:
            return
        try:
            proc = WorkerProcess(self._ctx, index)
        except OSError as err:
            log.error("worker %d did not start: %s", index, err)
            self._schedule(index, self._clock())
            return
        self._procs[index] = proc
        self._started_at[index] = self._clock()
        self._loop.add_reader(proc.fd, self._readable, index)
        self._loop.add_reader(proc.sentinel, self._ended, index)
        # uvloop (libuv) makes a watched descriptor non-blocking; the Connection's framing
        # needs blocking I/O (a large batch is read in several pieces). Reads happen only
        # once the fd is readable and writes start inside the outbox credit (a batch after
        # a long stall can exceed it: see Outbox), so a write blocks at most while the
        # worker drains what it was sent.
        os.set_blocking(proc.fd, True)
        os.set_blocking(proc.sentinel, True)
        log.info("worker %d started (pid %d)", index, proc.pid)
        self._on_started(index)

    def _readable(self, index: int) -> None:
        # One batch per wake-up: the descriptor is level-triggered, so the loop calls
        # again at once if more is waiting, without a poll() syscall per batch here.
        proc = self._procs[index]
        if proc is None:
            return
        try:
            raw = proc.conn.recv_bytes()
        except (EOFError, OSError):
            self._dead(index)
            return
        self._on_batch(index, raw)

    def _ended(self, index: int) -> None:
        self._dead(index)

    def _dead(self, index: int) -> None:
        proc = self._procs[index]
        if proc is None:
            return
        self._procs[index] = None
        self._unwatch(proc)
        # The process has ended or is ending (EOF, sentinel); a lingering one is killed.
        status = proc.close(timeout=0.5)
        self.last_exit[index] = status
        if self._closing:
            return
        log.warning("worker %d (pid %d) died with status %s", index, proc.pid, status)
        self._on_died(index, status)
        self._schedule(index, self._started_at[index])

    def _unwatch(self, proc: WorkerProcess) -> None:
        for fd in (proc.fd, proc.sentinel):
            self._loop.remove_reader(fd)

    def _schedule(self, index: int, started: float) -> None:
        delay = self._policy.delay(index, started, self._clock())
        self.restarts[index] += 1
        self._pending[index] = self._loop.call_later(delay, self._start, index)

    def close(self, timeout: float = 5.0) -> list[int | None]:
        """Stop restarting; close every pipe (workers exit on EOF) and join them."""
        self._closing = True
        for handle in self._pending.values():
            handle.cancel()
        self._pending.clear()
        statuses: list[int | None] = []
        for index, proc in enumerate(self._procs):
            if proc is None:
                statuses.append(self.last_exit[index])
                continue
            self._unwatch(proc)
            self._procs[index] = None
            statuses.append(proc.close(timeout))
        return statuses
