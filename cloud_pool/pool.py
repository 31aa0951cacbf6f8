"""The worker processes: which node lives where, and what a worker does with a batch.

Three parts:

* :class:`Assignment` (pure): node id -> worker index, balanced and fixed for the
  pool's life. It follows the node, never its network tuple, so a NAT rebinding
  moves the tuple and leaves the controller where it is.
* :class:`WorkerCore` (pure, clock passed in): decodes the front's batches,
  applies commands, steps a :class:`~cloud_pool.fleet.Fleet` with every sample
  that arrived (all of them go into the windows; only the newest of each node is
  answered) and encodes the answers.
* :func:`worker_main` and :class:`WorkerProcess`: the process around the core.
  Workers are forked from a ``multiprocess`` fork server that has already
  imported numpy and scipy, so a restart after a crash takes milliseconds and
  the child inherits nothing of the front (no event loop, no UDP socket).

A worker's loop: block until a batch arrives, drain every batch that is ready,
handle them in one cycle, write one answer batch (which acknowledges the newest
batch drained, returning the front's credit; see :class:`~cloud_pool.ipc.Outbox`).
A worker never waits for more samples than are there: under load, whatever arrived
during a step makes the next batch (the load batches itself), and a light load gets
the shortest cloud time.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import socket
import sys
from collections.abc import Callable, Mapping
from typing import Any

from cloud_pool.fleet import Fleet, GroupKey
from cloud_pool.ipc import (
    Configure,
    Event,
    Forget,
    IpcError,
    Result,
    SampleRecord,
    SetMode,
    SetReference,
    batch,
    decode_to_worker,
    pack_event,
    pack_result,
)

#: Batches a worker drains before computing (the front's credit allows fewer anyway).
MAX_DRAIN = 256
#: Socket buffer asked for on each end of a worker pipe (the kernel may grant less).
PIPE_BUFFER = 4 << 20
#: Exit status of a worker that received a batch it could not decode.
EXIT_BAD_BATCH = 3

# Numerical libraries must not start a thread pool per worker: with one worker per
# core, extra BLAS threads only contend (and cost milliseconds of jitter per call).
_SINGLE_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


class Assignment:
    """Which worker process hosts each node.

    Nodes are sorted by their batch group (same ``N``, ``j``, ``lambda``, ``mu``)
    and id, then dealt round-robin, so every worker gets a share of every group
    (each group's batches stay large) and the counts differ by at most one.

    Parameters
    ----------
    groups
        Node id -> its batch group.
    workers
        Number of worker processes, at least 1.
    """

    def __init__(self, groups: Mapping[int, GroupKey], workers: int) -> None:
        if workers < 1:
            raise ValueError(f"need at least one worker, got {workers}")
        self._workers = workers
        order = sorted(groups, key=lambda node: (groups[node], node))
        self._of = {node: i % workers for i, node in enumerate(order)}
        self._nodes: list[list[int]] = [[] for _ in range(workers)]
        for node in sorted(self._of):
            self._nodes[self._of[node]].append(node)

    @property
    def workers(self) -> int:
        """Number of worker processes."""
        return self._workers

    def worker_of(self, node_id: int) -> int:
        """The worker hosting ``node_id``.

        Raises
        ------
        KeyError
            For a node the pool does not serve.
        """
        return self._of[node_id]

    def nodes_of(self, worker: int) -> list[int]:
        """The nodes a worker hosts, by id."""
        return list(self._nodes[worker])


class WorkerCore:
    """One worker's logic, sans-I/O.

    A cycle is :meth:`take` for each batch drained, then :meth:`step`, which
    steps the fleet once with every sample taken: a batched DDPC step costs a
    fixed ~0.14 ms plus ~20 µs per due node (warm; 2-3 times that running
    cold), so the samples of a cycle share the fixed part.

    Parameters
    ----------
    clock
        Monotonic clock in integer nanoseconds, the front's clock
        (``time.monotonic_ns`` is system-wide, so both processes share it).
    """

    def __init__(self, clock: Callable[[], int]) -> None:
        self._clock = clock
        self.fleet = Fleet()
        self._ack = 0
        self._events: list[Event] = []
        self._samples: list[SampleRecord] = []

    def take(self, raw: bytes) -> None:
        """Decode one batch from the front: commands applied now, samples kept for :meth:`step`.

        Raises
        ------
        IpcError
            If the batch does not decode (the caller exits: the stream is lost).
        """
        fleet = self.fleet
        events = self._events
        seq, records = decode_to_worker(raw)
        self._ack = seq
        configures: list[Configure] = []
        for rec in records:
            if type(rec) is SampleRecord:
                self._samples.append(rec)
                continue
            if configures and not isinstance(rec, Configure):
                events += fleet.configure(configures)
                configures = []
            if isinstance(rec, Configure):
                configures.append(rec)
            elif isinstance(rec, SetReference):
                events += fleet.set_reference(rec.node_id, rec.reference)
            elif isinstance(rec, SetMode):
                events += fleet.set_mode(rec.node_id, rec.mode)
            elif isinstance(rec, Forget):
                events += fleet.forget(rec.node_id)
        if configures:
            events += fleet.configure(configures)

    def step(self) -> bytes:
        """Compute the answers to the samples taken; the batch to write back."""
        out: list[bytes] = [pack_event(ev) for ev in self._events]
        self._events = []
        samples, self._samples = self._samples, []
        if samples:
            t_start = self._clock()
            answers, step_events = self.fleet.step(samples)
            t_done = self._clock()
            out += [pack_event(ev) for ev in step_events]
            share = (t_done - t_start) // max(1, len(answers))
            for ans in answers:
                s = ans.sample
                out.append(
                    pack_result(
                        Result(
                            ans.node_id,
                            s.k,
                            s.t_edge_send_ns,
                            s.t_recv_ns,
                            t_done,
                            share,
                            ans.skipped,
                            ans.collected,
                            ans.mode,
                            ans.values,
                        )
                    )
                )
        return batch(self._ack, out)

    def handle(self, batches: list[bytes]) -> bytes:
        """:meth:`take` each batch, then :meth:`step`: one cycle."""
        for raw in batches:
            self.take(raw)
        return self.step()


def _grow_buffers(fd: int) -> int:
    """Ask for :data:`PIPE_BUFFER` on a pipe end; return the send buffer granted."""
    sock = socket.socket(fileno=os.dup(fd))
    try:
        for opt in (socket.SO_SNDBUF, socket.SO_RCVBUF):
            # The kernel's ceiling may refuse; the credit adapts to what was granted.
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, opt, PIPE_BUFFER)
        return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF))
    finally:
        sock.close()


def worker_main(conn: Any, index: int) -> None:
    """Entry point of a worker process: serve the front until its pipe closes.

    Parameters
    ----------
    conn
        This worker's end of the duplex pipe (a ``multiprocess`` Connection).
    index
        The worker's index, for its process title and error messages.
    """
    import time

    # Ctrl-C in a terminal signals the whole process group; the front decides when
    # workers end (it closes their pipes), so a worker ignores SIGINT.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _grow_buffers(conn.fileno())
    core = WorkerCore(time.monotonic_ns)
    # Is another batch waiting? One poll object on the pipe's descriptor: Connection.poll
    # builds a selector per call, which cost about a tenth of a cycle. The Connection
    # reads whole messages from the descriptor and buffers nothing, so the answers agree.
    waiting = select.poll()
    waiting.register(conn.fileno(), select.POLLIN)
    while True:
        try:
            core.take(conn.recv_bytes())
            drained = 1
            while drained < MAX_DRAIN and waiting.poll(0):
                core.take(conn.recv_bytes())
                drained += 1
            out = core.step()
        except (EOFError, OSError):
            return  # the front closed the pipe (shutdown) or died
        except IpcError as err:
            print(f"dpccs worker {index}: undecodable batch from the front: {err}", file=sys.stderr)
            sys.exit(EXIT_BAD_BATCH)
        try:
            conn.send_bytes(out)
        except OSError:
            return


def spawn_context() -> Any:
    """The ``multiprocess`` fork-server context, its server preloading the numerics.

    Sets single-threaded BLAS in the environment first: the fork server and every
    worker inherit it before numpy is imported. The fork server also imports the
    main module once (its ``if __name__ == "__main__"`` guard keeps it inert), so
    a forked worker does not re-import it, and a restart stays fast.
    """
    import multiprocess

    for name in _SINGLE_THREAD_ENV:
        os.environ.setdefault(name, "1")
    ctx = multiprocess.get_context("forkserver")
    ctx.set_forkserver_preload(["__main__", "cloud_pool.pool"])
    return ctx


class WorkerProcess:
    """One running worker process and the front's end of its pipe.

    Parameters
    ----------
    ctx
        From :func:`spawn_context`.
    index
        Worker index (its nodes come from :class:`Assignment`).
    """

    def __init__(self, ctx: Any, index: int) -> None:
        self.index = index
        parent, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(
            target=worker_main, args=(child, index), name=f"dpccs-worker-{index}", daemon=True
        )
        self._proc.start()
        child.close()  # else the front would never see EOF when the worker dies
        self.conn = parent
        #: The pipe's file descriptor on the front's side (valid until :meth:`close`).
        self.fd: int = parent.fileno()
        #: Send buffer the kernel granted on the front's end (sizes the outbox credit).
        self.send_buffer = _grow_buffers(parent.fileno())

    @property
    def pid(self) -> int:
        """The worker's process id."""
        pid = self._proc.pid
        assert isinstance(pid, int)
        return pid

    @property
    def sentinel(self) -> int:
        """A file descriptor that becomes readable when the process ends."""
        sentinel = self._proc.sentinel
        assert isinstance(sentinel, int)
        return sentinel

    @property
    def exitcode(self) -> int | None:
        """Exit status once ended (negative: killed by that signal), else None."""
        code = self._proc.exitcode
        return code if code is None else int(code)

    def kill(self) -> None:
        """SIGKILL the process (it sent garbage or will not exit)."""
        self._proc.kill()

    def close(self, timeout: float = 5.0) -> int | None:
        """Close the pipe (the worker exits on EOF), wait, kill if it lingers; its status."""
        if not self.conn.closed:
            self.conn.close()
        self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout)
        return self.exitcode
