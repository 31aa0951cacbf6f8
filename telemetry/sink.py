"""The telemetry sink: typed records in, Rerun chunks out, never on the control path.

Data flow::

    submit(record)  ──▶ bounded deque (drop oldest, counted)         [caller's thread, ~0.5 µs]
    logger thread   ──▶ every 0.1 s: drain, exchanges into numpy columns;
                        every flush interval: sort by node and k, derive
                        delays and changes for the whole batch, build one
                        Rerun chunk per entity per node from slices of
                        batch-wide Arrow arrays (``k`` and ``time`` timelines)
    output threads  ──▶ one RecordingStream per sink (.rrd file, gRPC
                        client, gRPC server), each fed through its own
                        bounded queue of batches (drop oldest, counted)

Why threads and not a process: a record crosses a thread boundary for the
price of a deque append, while a process boundary would cost a pickle and a
pipe write per record, several times the whole telemetry budget. The logger's
Python work holds the GIL for about 5 µs per record, in bursts; Rerun's
encoding and I/O (about 3 µs per record) run in Rust threads outside it
(figures of ``benchmarks/telemetry_cost.py`` in ``docs/telemetry.md``).

Why one stream and thread per output: Rerun blocks the sending thread once an
unreachable gRPC endpoint's buffer fills (rerun-io/rerun#12620), and a stream
with several sinks stalls all of them. With one stream per output a viewer that
is down costs only its own queue's batches; the ``.rrd`` file stays complete
and ``submit()`` never waits.

A recording's disk can fill or hang: the sink waits at most ``open_timeout_s``
for the file to open (a hung disk then only costs the file's own queue, like a
viewer that is down); after each batch the file output has Rerun flush it, so a
failed write is seen, counted (``write_errors``) and logged once; and before each
batch it checks the file system's free space, and when that falls under
``disk_reserve_bytes`` plus room for the footer, it ends the recording there, a
valid ``.rrd`` with its footer, and counts what follows as dropped.

Streams are created inside the output threads, in the process that uses them;
a sink inherited over ``fork`` refuses records (an inherited stream silently
drops data). In a multi-process pool each process makes its own sink from
:meth:`SinkConfig.for_process`: same recording id and time origin, its own
``.rrd`` file; the viewer and ``dpccs-analyze`` merge the files.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import itertools
import logging
import operator
import os
import socket
import threading
import time
import uuid
import weakref
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import Chunk

from common import defaults
from common.defaults import OFFSET_FILTER_WINDOW
from common.protocol import Mode, Source
from telemetry import layout
from telemetry.metrics import OffsetFilter, delay_units
from telemetry.records import (
    BindEvent,
    BindKind,
    ExchangeRecord,
    ModeSwitch,
    PoolStats,
    Record,
)

log = logging.getLogger(__name__)

_Key = TypeVar("_Key", str, int)

#: Rerun application id of every DPCCS recording.
APPLICATION_ID = "dpccs"
#: Default capacity of the record queue: about 13 s of 100 nodes at 50 Hz.
DEFAULT_CAPACITY = 65_536
#: Bounds of the adaptive batching interval (``flush_interval_s=None``): the
#: logger waits ``ADAPTIVE_S_PER_NODE`` per node, within these bounds. Rerun's
#: cost is mostly per chunk (one per entity per node per batch), so a few nodes
#: get a snappy live view and 100 nodes stay under 5 % of a core
#: (benchmarks/telemetry_cost.py).
ADAPTIVE_INTERVAL_S = (0.5, 2.0)
ADAPTIVE_S_PER_NODE = 0.02
#: The batching interval when the only output is a file (``flush_interval_s=None``):
#: nobody watches a file live, and each chunk costs about 1.7 kB of its own (Arrow
#: schema, column metadata) besides its rows. Half-second chunks made recordings
#: twice what ``rerun rrd optimize`` makes of them; 10 s chunks (500 rows at 50 Hz)
#: are within 5 % of it, and cost a twentieth of the chunks' CPU. What waits meanwhile
#: is numpy columns, about 300 B per record (12 MB for 40 nodes at 50 Hz), and the
#: record queue's capacity still ends a batch early.
FILE_INTERVAL_S = 10.0
#: How often the logger takes the queued records and turns exchanges into numpy
#: columns, between batches. Records that die this young never reach the garbage
#: collector's oldest generation: 2 s of 100 nodes' records waiting in the queue
#: cost a full collection every few seconds, a fifth of telemetry's CPU.
DRAIN_INTERVAL_S = 0.1
#: Batches an output may hold while its stream is blocked.
OUTPUT_BACKLOG = 64
#: After each batch, how long a gRPC client output waits for Rerun to confirm that
#: everything so far reached the viewer. Rerun itself never says it lost data: to
#: an endpoint that is down it buffers, and drops that buffer on disconnect.
DELIVERY_CHECK_S = 0.2
#: The same check once more before disconnecting (what fails it is counted dropped).
FINAL_DELIVERY_CHECK_S = 1.0
#: After a failed check the next waits this long, doubling up to the maximum: each
#: timed-out flush stays queued inside Rerun and logs an error when it gives up.
DELIVERY_BACKOFF_S = (1.0, 60.0)
#: How long the sink waits for its file output to open (a hung disk must not hang the pool).
OPEN_TIMEOUT_S = 5.0
#: Free space a recording's file system keeps: below it (plus room for the footer)
#: the recording ends, complete, and later batches are dropped (counted).
DISK_RESERVE_BYTES = 1 << 20
#: Footer (manifest) bytes kept free per chunk written: Rerun 0.41 writes about 2 kB
#: per chunk of ours at close (a column summary per component), 70 B for a bare one.
FOOTER_BYTES_PER_CHUNK = 3072
#: Chunks a recording file holds before the sink ends it (footer written) and goes on
#: in the next, ``run.1.rrd``, ``run.2.rrd`` …: Rerun keeps every chunk's footer entry
#: in memory until the file is closed, about 0.6 kB a chunk, so one endless file is
#: endless memory (40 nodes at half-second batches: 11 MB a minute). 8192 chunks keep
#: it under 5 MB: a segment is 10 s batches of 40 nodes for about 5 minutes, or 3
#: nodes' for an hour.
SEGMENT_CHUNKS = 8192
#: ``delay/offset`` gets a row when the estimate moved this much since its last row.
OFFSET_DEADBAND_NS = 100_000

_NS_PER_MS = 1e6
_SCALARS = rr.Scalars.descriptor_scalars()
_STATE = rr.StateChange.descriptor_state()

# Live sinks, so that a fork can disarm the copies the child inherits.
_LIVE_SINKS: weakref.WeakSet[TelemetrySink] = weakref.WeakSet()


def _disarm_after_fork() -> None:
    for sink in list(_LIVE_SINKS):
        sink._forked = True


os.register_at_fork(after_in_child=_disarm_after_fork)


@dataclass(frozen=True, slots=True)
class SinkConfig:
    """Where a run's telemetry goes. Make one per run with :meth:`new` and share it.

    Attributes
    ----------
    recording_id
        One id for the whole run, shared by every process's sink.
    time_origin_ns
        Pool clock (``time.monotonic_ns``) at the run's start; the ``time``
        timeline is ``t_ns - time_origin_ns``. Shared like the recording id.
    rrd_path
        Write a recording here (overwritten).
    connect_url
        Stream to a viewer's gRPC endpoint (``rerun+http://host:9876/proxy``).
    serve
        Host a gRPC server that viewers connect to.
    serve_host, serve_port
        Where that server listens (loopback unless told otherwise).
    serve_memory_limit
        How much the server buffers for late viewers (Rerun syntax, e.g. ``"1GiB"``).
    capacity
        Records the queue holds before dropping the oldest; also the most the
        logger holds before it logs a batch early.
    flush_interval_s
        How often the logger logs a batch; ``None``: every
        :data:`FILE_INTERVAL_S` when the only output is the file, else adapted to
        the number of nodes for a live view (0.5 s for up to 25 nodes, up to 2 s
        at 100).
    drain_interval_s
        How often the logger takes the queued records, between batches.
    sample_period_s
        The loop's Ts, for ``tau`` and stored in the recording for the analysis.
    name
        Labels this sink's own counters under ``/pool/telemetry/<name>``.
    node_ids
        Nodes known at start, for the first blueprint (others are added as they appear).
    close_timeout_s
        How long :meth:`TelemetrySink.close` waits for each thread.
    open_timeout_s
        How long the constructor waits for the file output to open; a file that
        takes longer (a hung disk) is not awaited: its batches queue meanwhile.
    disk_reserve_bytes
        Free space the recording leaves on its file system: once less would be
        left (with room for the footer and the next batch), the recording ends
        there, complete. 0 turns the check off.
    segment_chunks
        Chunks per recording file: then the file is ended (footer written) and
        the recording goes on in ``<stem>.1<suffix>``, ``<stem>.2<suffix>`` …,
        each starting with the static data, so that Rerun's memory for the
        footer stays bounded. 0: one file, however long.
    """

    recording_id: str
    time_origin_ns: int
    rrd_path: Path | None = None
    connect_url: str | None = None
    serve: bool = False
    serve_host: str = "127.0.0.1"
    serve_port: int = 9876
    serve_memory_limit: str = "1GiB"
    capacity: int = DEFAULT_CAPACITY
    flush_interval_s: float | None = None
    drain_interval_s: float = DRAIN_INTERVAL_S
    sample_period_s: float = defaults.SAMPLE_PERIOD_S
    name: str = "pool"
    node_ids: tuple[int, ...] = ()
    close_timeout_s: float = 15.0
    open_timeout_s: float = OPEN_TIMEOUT_S
    disk_reserve_bytes: int = DISK_RESERVE_BYTES
    segment_chunks: int = SEGMENT_CHUNKS

    @classmethod
    def new(cls, **options: object) -> SinkConfig:
        """A configuration with a fresh recording id and the time origin set to now."""
        return cls(
            recording_id=str(uuid.uuid4()),
            time_origin_ns=time.monotonic_ns(),
            **options,  # type: ignore[arg-type]
        )

    def for_process(self, label: str) -> SinkConfig:
        """The configuration of one more process of the same run.

        Same recording id and time origin; the ``.rrd`` path gets ``.<label>``
        before its suffix; no server (one process serves); counters under ``label``.
        """
        path = self.rrd_path
        if path is not None:
            path = path.with_name(f"{path.stem}.{label}{path.suffix}")
        return replace(self, rrd_path=path, serve=False, name=label)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``--rerun-*`` options to a command line (pool, demo, benchmarks)."""
    group = parser.add_argument_group("telemetry (Rerun)")
    group.add_argument(
        "--rerun-save", metavar="PATH", type=Path, help="write the run to a .rrd recording"
    )
    group.add_argument(
        "--rerun-connect",
        metavar="URL",
        help="stream live to a viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    group.add_argument(
        "--rerun-serve",
        action="store_true",
        help="serve the run over gRPC for viewers to connect to (see --rerun-serve-host/port)",
    )
    group.add_argument(
        "--rerun-serve-host",
        default="127.0.0.1",
        metavar="HOST",
        help="address --rerun-serve listens on (default: %(default)s, loopback only)",
    )
    group.add_argument(
        "--rerun-serve-port", type=int, default=9876, metavar="PORT", help="(default: %(default)s)"
    )
    group.add_argument(
        "--rerun-recording-id",
        metavar="ID",
        help="recording id to log to (default: a new one; pass the same to join a run)",
    )


def config_from_args(args: argparse.Namespace, **options: object) -> SinkConfig | None:
    """The :class:`SinkConfig` the ``--rerun-*`` options ask for, ``None`` if no sink is.

    Parameters
    ----------
    args
        Parsed options from a parser given :func:`add_arguments`.
    **options
        Further :class:`SinkConfig` fields (``node_ids``, ``sample_period_s`` …).
    """
    if args.rerun_save is None and args.rerun_connect is None and not args.rerun_serve:
        return None
    config = SinkConfig.new(
        rrd_path=args.rerun_save,
        connect_url=args.rerun_connect,
        serve=args.rerun_serve,
        serve_host=args.rerun_serve_host,
        serve_port=args.rerun_serve_port,
        **options,
    )
    if args.rerun_recording_id is not None:
        config = replace(config, recording_id=args.rerun_recording_id)
    return config


def segment_path(path: Path, segment: int) -> Path:
    """The file of a recording's ``segment`` (0: ``path`` itself, then ``<stem>.<n><suffix>``)."""
    return path if segment == 0 else path.with_name(f"{path.stem}.{segment}{path.suffix}")


def _attach_file(path: Path, stream: rr.RecordingStream, bp: rrb.Blueprint) -> None:
    # Opened here first, without the GIL, and held until Rerun has it open: Rerun
    # opens the file holding the GIL, so a hung disk (or a pipe nobody reads) would
    # stop the whole process.
    held = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        stream.set_sinks(rr.FileSink(path), default_blueprint=bp)
    finally:
        os.close(held)


def _check_port_free(host: str, port: int) -> None:
    """Raise ``OSError`` if ``host:port`` is taken: Rerun's server only logs that."""
    family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    with socket.socket(family, kind, proto) as probe:
        probe.bind(address)


@dataclass(frozen=True, slots=True)
class OutputStats:
    """Counters of one output (one Rerun stream).

    Attributes
    ----------
    batches_sent
        Batches handed to Rerun.
    batches_dropped, records_dropped
        Lost on the way: pushed out of the output's full backlog while its stream
        was blocked, or (gRPC client) handed to Rerun but still undelivered when
        the sink closed, which Rerun then discards.
    records_pending
        gRPC client only: records handed to Rerun whose delivery the viewer has not
        confirmed yet (all of them while the endpoint is down); 0 once it does.
    write_errors
        File only: batches not written because a write failed or the recording
        ended for lack of disk space (also counted in the drops).
    error
        File only: why the recording ended early (``None`` while it is written).
    segments
        File only: files of the recording begun so far (see ``segment_chunks``).
    """

    batches_sent: int
    batches_dropped: int
    records_dropped: int
    records_pending: int = 0
    write_errors: int = 0
    error: str | None = None
    segments: int = 0


@dataclass(frozen=True, slots=True)
class SinkStats:
    """Counters of a sink.

    Attributes
    ----------
    submitted
        Records passed to :meth:`TelemetrySink.submit`.
    dropped
        Records the full queue pushed out (the oldest ones).
    logged
        Records turned into Rerun rows and handed to the outputs.
    batches
        Logger cycles that logged something.
    bad_stamps
        Exchanges whose four stamps were impossible (no uplink/downlink logged).
    errors
        Records the logger could not turn into rows (unknown type, bad values).
    outputs
        Per output name (``file``, ``connect``, ``serve``), its own counters.
    """

    submitted: int
    dropped: int
    logged: int
    batches: int
    bad_stamps: int
    errors: int
    outputs: Mapping[str, OutputStats] = field(default_factory=dict)


_Item = list[Chunk] | rrb.Blueprint


class _Output:
    """One Rerun stream and the thread that feeds it.

    The stream is created in the thread; :meth:`put` never blocks: when the
    thread is stuck in Rerun, the oldest queued batch is dropped and counted.
    A gRPC client output also asks Rerun after each batch whether everything
    reached the viewer, and counts what never did as dropped when it closes.
    """

    def __init__(
        self,
        name: str,
        attach: Callable[[rr.RecordingStream, rrb.Blueprint], None],
        config: SinkConfig,
        blueprint: rrb.Blueprint,
        static: list[Chunk],
    ) -> None:
        self.name = name
        self._attach = attach
        self._config = config
        self._blueprint = blueprint
        self._static = static
        self._queue: deque[tuple[_Item, int]] = deque()
        self._cond = threading.Condition()
        self._stopping = False
        self._stream: rr.RecordingStream | None = None
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self.batches_sent = 0
        self.batches_dropped = 0
        self.records_dropped = 0
        # Handed to Rerun but not confirmed delivered (gRPC client only).
        self._checks_delivery = name == "connect"
        self.batches_pending = 0
        self.records_pending = 0
        self._next_check = 0.0  # time.monotonic() of the next delivery check
        self._backoff = DELIVERY_BACKOFF_S[0]
        # The file output's health: why it stopped writing, and what its footer needs.
        self._records_file = name == "file" and config.rrd_path is not None
        self.write_errors = 0
        self.lost: str | None = None
        self._path = config.rrd_path  # the current segment's file
        self._segment = 0
        self._chunks_written = 0  # into the current segment
        self._largest_batch = 0  # bytes the file grew by at most per batch
        self._size = 0
        # The static chunks logged so far by entity (the newest each), which start
        # every next segment, so that each file is complete on its own.
        self._statics: dict[str, Chunk] = {}
        self._thread = threading.Thread(target=self._run, name=f"telemetry-{name}", daemon=True)
        self._thread.start()

    def put(self, item: _Item, records: int) -> None:
        with self._cond:
            if len(self._queue) >= OUTPUT_BACKLOG:
                _, lost = self._queue.popleft()
                self.batches_dropped += 1
                self.records_dropped += lost
            self._queue.append((item, records))
            self._cond.notify()

    def stats(self) -> OutputStats:
        with self._cond:
            return OutputStats(
                self.batches_sent,
                self.batches_dropped,
                self.records_dropped,
                self.records_pending,
                self.write_errors,
                self.lost,
                self._segment + 1 if self._records_file else 0,
            )

    def _run(self) -> None:
        try:
            stream = rr.RecordingStream(APPLICATION_ID, recording_id=self._config.recording_id)
            self._attach(stream, self._blueprint)
            rr.send_chunks(self._static, recording=stream)
        except Exception as exc:  # reported to the constructor, which raises it
            self.error = exc
            self.ready.set()
            return
        self._stream = stream
        self.ready.set()
        while True:
            with self._cond:
                while not self._queue and not self._stopping:
                    self._cond.wait()
                if not self._queue:
                    break
                item, records = self._queue.popleft()
                stopping = self._stopping
            if self._records_file:
                if not self._write_file(item):
                    with self._cond:
                        self.write_errors += 1
                        self.batches_dropped += 1
                        self.records_dropped += records
                    continue
            elif isinstance(item, rrb.Blueprint):
                stream.send_blueprint(item, make_active=True, make_default=True)
            else:
                rr.send_chunks(item, recording=stream)
            # While closing, the final check decides for the whole rest at once.
            delivered = None
            if self._checks_delivery and not stopping and time.monotonic() >= self._next_check:
                delivered = self._delivered(stream, DELIVERY_CHECK_S)
                if delivered:
                    self._backoff = DELIVERY_BACKOFF_S[0]
                else:
                    self._next_check = time.monotonic() + self._backoff
                    self._backoff = min(2 * self._backoff, DELIVERY_BACKOFF_S[1])
            with self._cond:
                self.batches_sent += 1
                self._account(delivered, records)
        self._finish(self._stream)

    @staticmethod
    def _delivered(stream: rr.RecordingStream, timeout_s: float) -> bool:
        """Whether Rerun delivered everything sent so far within ``timeout_s``."""
        try:
            stream.flush(timeout_sec=timeout_s)
        except Exception:  # Rerun raises a bare RuntimeError on timeout
            return False
        return True

    def _account(self, delivered: bool | None, records: int) -> None:
        """Book one batch as pending, or everything as delivered (call with ``_cond`` held)."""
        if not self._checks_delivery:
            return
        if delivered:
            self.batches_pending = self.records_pending = 0
        else:
            self.batches_pending += 1
            self.records_pending += records

    def _write_file(self, item: _Item) -> bool:
        """Write one item to the recording and flush it; ``False`` if it was not written.

        Before writing: if the segment is full, go on in the next; if the file
        system would be left with less than the reserve, end the recording here
        (its footer written). After: a failed flush means Rerun's writer gave up;
        the file then ends where it broke.
        """
        if self.lost is not None:
            return False
        chunks = 0 if isinstance(item, rrb.Blueprint) else len(item)
        limit = self._config.segment_chunks
        full = 0 < limit < self._chunks_written + chunks and self._chunks_written > 0
        if full and not self._next_segment():
            return False
        stream, path = self._stream, self._path
        assert stream is not None and path is not None
        if self._config.disk_reserve_bytes > 0:
            try:
                fs = os.statvfs(path.parent)
            except OSError as exc:
                self._lose(stream, f"cannot check free space: {exc}")
                return False
            free = fs.f_bavail * fs.f_frsize
            footer = FOOTER_BYTES_PER_CHUNK * (self._chunks_written + chunks)
            need = self._config.disk_reserve_bytes + footer + 2 * self._largest_batch
            if free < need:
                self._lose(stream, f"disk nearly full: {free} bytes free, {need} kept in reserve")
                return False
        try:
            if isinstance(item, rrb.Blueprint):
                stream.send_blueprint(item, make_active=True, make_default=True)
                self._blueprint = item
            else:
                rr.send_chunks(item, recording=stream)
                self._statics.update((c.entity_path, c) for c in item if c.is_static)
            stream.flush()
        except Exception as exc:  # Rerun raises a bare RuntimeError when its writer died
            self._lose(None, f"write failed: {exc}")
            return False
        self._chunks_written += chunks
        try:
            size = os.stat(path).st_size
        except OSError:  # not a regular file's size (a pipe), or it was removed
            size = self._size
        self._largest_batch = max(self._largest_batch, size - self._size)
        self._size = size
        return True

    def _next_segment(self) -> bool:
        """End the segment (footer written), open the next with the static data; ``False``: lost."""
        old, path = self._stream, self._path
        assert old is not None and self._config.rrd_path is not None
        try:
            old.flush()
            old.disconnect()  # the footer goes in here, and Rerun forgets its entries
        except Exception as exc:  # Rerun raises a bare RuntimeError when its writer died
            self._lose(None, f"closing segment {path} failed: {exc}")
            return False
        following = segment_path(self._config.rrd_path, self._segment + 1)
        try:
            stream = rr.RecordingStream(APPLICATION_ID, recording_id=self._config.recording_id)
            _attach_file(following, stream, self._blueprint)
            rr.send_chunks([*self._static, *self._statics.values()], recording=stream)
        except Exception as exc:  # a bad path, the disk: as when the first file fails
            with self._cond:
                self._path = following
            self._lose(None, f"cannot open the next segment: {exc}")
            return False
        with self._cond:
            self._stream, self._path = stream, following
            self._segment += 1
        self._chunks_written = self._size = 0
        log.info("telemetry: recording goes on in %s (segment %d)", following, self._segment)
        return True

    def _lose(self, stream: rr.RecordingStream | None, why: str) -> None:
        """Stop writing the recording, once: log why; end it with its footer if ``stream``."""
        if stream is not None:
            try:
                stream.disconnect()  # the footer goes in here
            except Exception as exc:  # the footer did not fit after all
                why += f"; closing it failed too: {exc}"
        with self._cond:
            self.lost = why
        ending = "the file is complete up to here" if stream is not None else "its end is cut"
        log.error(
            "telemetry: recording %s stopped (%s); %s; later batches are dropped (counted "
            "in the telemetry status as write_errors)",
            self._path,
            why,
            ending,
        )

    def _finish(self, stream: rr.RecordingStream) -> None:
        if self._records_file:
            if self.lost is None:
                try:
                    stream.flush()
                except Exception as exc:  # the writer died on the last batch
                    self._lose(None, f"write failed: {exc}")
            if self.lost is not None:
                with contextlib.suppress(Exception):
                    stream.disconnect()  # already ended, or broken: release it
                return
        delivered = (
            self._delivered(stream, FINAL_DELIVERY_CHECK_S) if self._checks_delivery else True
        )
        # For gRPC, disconnect() is the bounded way out: it waits at most ~5 s for
        # an endpoint that is down, whereas flush() can wait forever. What Rerun
        # still holds then is discarded: count it as dropped.
        stream.disconnect()
        with self._cond:
            if not delivered:
                self.batches_dropped += self.batches_pending
                self.records_dropped += self.records_pending
            self.batches_pending = self.records_pending = 0

    def close(self, timeout_s: float) -> bool:
        """Let the thread send what is queued, close the stream; ``True`` if it finished."""
        with self._cond:
            self._stopping = True
            self._cond.notify()
        self._thread.join(timeout_s)
        # A file stuck on a hung disk would hang disconnect() too: leave its thread.
        if self._thread.is_alive() and self._stream is not None and not self._records_file:
            # Stuck inside Rerun on an unreachable endpoint: disconnecting drops
            # its pending data and unblocks the thread.
            self._stream.disconnect()
            self._thread.join(timeout_s)
        return not self._thread.is_alive()


class _NodeState:
    """What the logger remembers about a node between batches (``-1``: nothing yet)."""

    __slots__ = ("horizon", "losses", "mode", "offset", "source", "styled")

    def __init__(self) -> None:
        self.offset: int | None = None  # last logged clock offset estimate
        self.mode = -1  # last logged values, as ints
        self.source = -1
        self.losses = -1
        self.styled = False
        self.horizon = -1  # length of u_f named in the legend


_MODE_NAMES = np.array([m.name for m in Mode])
_SOURCE_NAMES = np.array([s.name for s in Source])


#: Fields of :class:`ExchangeRecord` by how they become columns; the rest, ``u_f``
#: apart, are integers (enums included).
_FLOAT_FIELDS = ("y", "r", "u")
_FLAG_FIELDS = ("skipped", "late")
_OPTIONAL_FIELDS = ("t_cloud_send_ns", "t_edge_recv_ns", "compute_ns", "delay_ns", "serial_rtt_ns")
_INT_FIELDS = tuple(
    name
    for name in ExchangeRecord._fields
    if name not in (*_FLOAT_FIELDS, *_FLAG_FIELDS, *_OPTIONAL_FIELDS, "u_f")
)
_PRESENT = "?"  # suffix of an optional field's presence mask
_U_F_LENGTH = "u_f#"  # name of the column of u_f lengths; "u_f" holds them all, end to end

_Columns = dict[str, npt.NDArray[Any]]


def _exchange_columns(recs: list[ExchangeRecord]) -> _Columns:
    """Exchange records as numpy columns in arrival order, named after the fields.

    The logger does this every ``drain_interval_s``, long before it logs
    the batch, so that the records die young.
    """
    raw = dict(zip(ExchangeRecord._fields, zip(*recs, strict=True), strict=True))
    n = len(recs)
    cols: _Columns = {name: np.fromiter(raw[name], dtype=np.int64, count=n) for name in _INT_FIELDS}
    for name, kind in (("mode", Mode), ("source", Source)):
        if not set(np.unique(cols[name]).tolist()) <= set(kind):
            raise ValueError(f"{name} out of range")
    cols.update((name, np.array(raw[name], dtype=np.float64)) for name in _FLOAT_FIELDS)
    cols.update((name, np.array(raw[name], dtype=np.bool_)) for name in _FLAG_FIELDS)
    for name in _OPTIONAL_FIELDS:
        cols[name], cols[name + _PRESENT] = _optional_int(raw[name])
    u_f: tuple[tuple[float, ...], ...] = raw["u_f"]
    lengths = np.fromiter(map(len, u_f), dtype=np.int64, count=n)
    cols[_U_F_LENGTH] = lengths
    cols["u_f"] = np.fromiter(
        itertools.chain.from_iterable(u_f), dtype=np.float64, count=int(lengths.sum())
    )
    return cols


@dataclass(slots=True)
class _Pending:
    """What the logger took from the queue and has not logged yet."""

    records: int = 0
    exchanges: list[_Columns] = field(default_factory=list)
    switches: dict[int, list[ModeSwitch]] = field(default_factory=dict)
    binds: dict[int, list[BindEvent]] = field(default_factory=dict)
    pool: list[PoolStats] = field(default_factory=list)


class _ExchangeBatch:
    """A batch of exchanges as numpy columns, sorted by node then ``k``.

    Everything that needs no per-node history is computed here once for the
    whole batch: numpy's per-call cost dominates on one node's few dozen rows.

    Parameters
    ----------
    blocks
        Columns of the batch's exchanges (:func:`_exchange_columns`), oldest first.
    sample_period_ns
        The loop's Ts, for ``tau``.
    """

    def __init__(self, blocks: list[_Columns], sample_period_ns: int) -> None:
        raw = blocks[0]
        if len(blocks) > 1:
            raw = {name: np.concatenate([b[name] for b in blocks]) for name in raw}
        node = raw["node_id"]
        n = node.size
        order = np.lexsort((raw["k"], node))

        def ordered(name: str) -> npt.NDArray[Any]:
            return raw[name][order]

        def optional(name: str) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
            return ordered(name), ordered(name + _PRESENT)

        self.node = node[order]
        self.k = ordered("k")
        self.t_ns = ordered("t_ns")
        self.mode, self.source = ordered("mode"), ordered("source")
        self.losses = ordered("losses")
        self.skipped, self.late = ordered("skipped"), ordered("late")
        starts = np.flatnonzero(np.diff(self.node)) + 1
        #: Row bounds of each node: node ``node_ids[j]`` has rows ``bounds[j]:bounds[j + 1]``.
        self.bounds = np.array([0, *starts.tolist(), n], dtype=np.int64)
        self.node_ids: list[int] = self.node[self.bounds[:-1]].tolist()

        self.output = np.stack([ordered("y"), ordered("r")], axis=1)

        # u and u_f, NaN-padded to the batch's longest u_f; each node's chunk is cut to
        # its own longest (``horizon``).
        lengths = raw[_U_F_LENGTH]
        width = int(lengths.max())
        padded = np.full((n, 1 + width), np.nan)
        padded[:, 0] = raw["u"]
        padded[:, 1:][np.arange(width) < lengths[:, None]] = raw["u_f"]
        self.input = padded[order]
        self.horizon: list[int] = np.maximum.reduceat(lengths[order], self.bounds[:-1]).tolist()

        # Stamps for the uplink/downlink split, which needs each node's history.
        self.t0, self.t1 = ordered("t_edge_send_ns"), ordered("t_cloud_recv_ns")
        self.t2, answered = optional("t_cloud_send_ns")
        self.t3, has_t3 = optional("t_edge_recv_ns")
        self.stamped = answered & has_t3

        delay, has_delay = optional("delay_ns")
        fresh = has_delay & (self.source == Source.FRESH)
        self.delay = np.full((n, 4), np.nan)  # total, uplink, cloud, downlink
        self.delay[fresh, 0] = _ms(delay[fresh])
        self.delay[answered, 2] = _ms(self.t2[answered] - self.t1[answered])

        applied = ordered("applied_index")
        self.tau = np.full((n, 2), np.nan)  # tau, applied_index
        self.tau[fresh, 0] = delay_units(delay[fresh], sample_period_ns)
        self.tau[:, 1] = np.where(applied >= 0, applied, np.nan)

        rtt, has_rtt = optional("serial_rtt_ns")
        compute, has_compute = optional("compute_ns")
        self.timing = np.empty((n, 3))  # jitter, serial_rtt, compute
        self.timing[:, 0] = _ms(ordered("jitter_ns"))
        self.timing[:, 1] = np.where(has_rtt, _ms(rtt), np.nan)
        self.timing[:, 2] = np.where(has_compute, _ms(compute), np.nan)

    def input_lists(self) -> pa.Array:
        """``input`` as Arrow lists: each node's rows cut to ``1 + horizon`` values."""
        width = self.input.shape[1]
        if all(1 + h == width for h in self.horizon):
            return _lists(pa.array(self.input.reshape(-1)), width)
        spans = itertools.pairwise(self.bounds.tolist())
        pieces = [
            self.input[a:b, : 1 + h].reshape(-1)
            for (a, b), h in zip(spans, self.horizon, strict=True)
        ]
        widths = np.repeat(1 + np.array(self.horizon), np.diff(self.bounds))
        return _lists(pa.array(np.concatenate(pieces)), widths)

    def changed(self, values: npt.NDArray[np.int64], last: list[int]) -> npt.NDArray[np.bool_]:
        """Rows whose value differs from the row before; a node's first row from ``last[j]``."""
        before = np.empty_like(values)
        before[1:] = values[:-1]
        before[self.bounds[:-1]] = last
        out: npt.NDArray[np.bool_] = values != before
        return out

    def last(self, values: npt.NDArray[np.int64]) -> list[int]:
        """Each node's value in its newest row."""
        out: list[int] = values[self.bounds[1:] - 1].tolist()
        return out


def _optional_int(
    values: Sequence[int | None],
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Values with ``None`` as 0, and the mask of those present."""
    if None not in values:  # the common case, kept cheap
        return np.array(values, dtype=np.int64), np.ones(len(values), dtype=np.bool_)
    present = np.array([v is not None for v in values], dtype=np.bool_)
    return np.array([0 if v is None else v for v in values], dtype=np.int64), present


def _ms(ns: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
    return ns / _NS_PER_MS


class _Timeline:
    """An index column over a ready Arrow array (a :class:`rerun.TimeColumnLike`)."""

    __slots__ = ("array", "name")

    def __init__(self, name: str, array: pa.Array) -> None:
        self.name = name
        self.array = array

    def timeline_name(self) -> str:
        return self.name

    def as_arrow_array(self) -> pa.Array:
        return self.array


class _Lists(rr.ComponentColumn):
    """A component column over a ready Arrow list array (one list per row).

    Rerun asks a column for its descriptor and its Arrow array only (the
    ``ComponentBatchLike`` interface); ``ComponentColumn`` itself would rebuild
    the list array from offsets on every call, so its ``__init__`` is not used.
    """

    def __init__(self, descriptor: rr.ComponentDescriptor, array: pa.Array) -> None:
        self.descriptor = descriptor
        self._array = array

    def component_descriptor(self) -> rr.ComponentDescriptor:
        return self.descriptor

    def as_arrow_array(self) -> pa.Array:
        return self._array


def _lists(values: pa.Array, widths: npt.NDArray[np.int64] | int) -> pa.Array:
    """``values`` cut into one list per row, ``widths`` long (one width for all rows, or each's)."""
    if isinstance(widths, int):
        offsets = np.arange(0, len(values) + 1, widths, dtype=np.int32)
    else:
        offsets = np.zeros(widths.size + 1, dtype=np.int32)
        np.cumsum(widths, out=offsets[1:])
    return pa.ListArray.from_arrays(pa.array(offsets), values)


class _Rows:
    """Rows of a batch grouped by node (or of one entity), as Arrow index columns.

    Component data is turned into Arrow once for all the rows; a node's chunk
    takes slices, which cost a fraction of building arrays per node.

    Parameters
    ----------
    bounds
        Row bounds of each group: group ``j`` has rows ``bounds[j]:bounds[j + 1]``.
    time_ns
        The ``time`` timeline of each row (ns since the run's origin).
    k
        The ``k`` timeline of each row, or ``None`` for rows on ``time`` only.
    """

    def __init__(
        self,
        bounds: npt.NDArray[np.int64],
        time_ns: npt.NDArray[np.int64],
        k: npt.NDArray[np.int64] | None,
    ) -> None:
        self.bounds = bounds
        self._time_ns = time_ns
        self._k = k
        time_col = pa.array(time_ns.view("timedelta64[ns]"))
        self._index = [(layout.TIMELINE_TIME, time_col)]
        if k is not None:
            self._index.append((layout.TIMELINE_K, pa.array(k)))

    @classmethod
    def one_group(
        cls, time_ns: npt.NDArray[np.int64], k: npt.NDArray[np.int64] | None = None
    ) -> _Rows:
        """Rows of one entity."""
        return cls(np.array([0, time_ns.size], dtype=np.int64), time_ns, k)

    def subset(self, mask: npt.NDArray[np.bool_]) -> _Rows:
        """The rows where ``mask`` is set, grouped as before."""
        rows = np.flatnonzero(mask)
        bounds = np.searchsorted(rows, self.bounds)
        return _Rows(bounds, self._time_ns[rows], None if self._k is None else self._k[rows])

    def chunks(
        self, paths: Sequence[str], columns: Sequence[tuple[rr.ComponentDescriptor, pa.Array]]
    ) -> list[Chunk]:
        """One chunk per non-empty group: ``paths[j]`` gets the group's rows of ``columns``.

        Each column is an Arrow array of one list per row (of all the rows).
        """
        out = []
        for path, (a, b) in zip(paths, itertools.pairwise(self.bounds.tolist()), strict=True):
            if b > a:
                index = [_Timeline(name, col.slice(a, b - a)) for name, col in self._index]
                data = [_Lists(descriptor, col.slice(a, b - a)) for descriptor, col in columns]
                out.append(Chunk.from_columns(path, index, data))
        return out

    def scalars(self, paths: Sequence[str], values: npt.NDArray[np.float64]) -> list[Chunk]:
        """``values`` (a row each, one column per instance) as vector ``Scalars``."""
        width = 1 if values.ndim == 1 else values.shape[1]
        return self.chunks(paths, [(_SCALARS, _lists(pa.array(values.reshape(-1)), width))])

    def texts(self, path: str, texts: list[str], levels: list[str]) -> list[Chunk]:
        """A ``TextLog`` row per row of the one group."""
        columns = rr.TextLog.columns(text=texts, level=levels)
        return self.chunks(
            [path], [(c.component_descriptor(), c.as_arrow_array()) for c in columns]
        )


#: Static styling, the same under every node: legend names of the vector entities
#: (``input`` apart, see :func:`_input_names`), sparse ones drawn as points.
_STYLES = [
    *(
        (leaf, rr.SeriesLines.columns(names=list(names)).partition([len(names)]))
        for leaf, names in layout.INSTANCES.items()
        if leaf != layout.INPUT
    ),
    *((leaf, rr.SeriesPoints.columns(markers=["circle"])) for leaf in layout.POINT_LEAVES),
]


def _styles(node_id: int) -> list[Chunk]:
    """The static styling chunks of a node."""
    return [
        Chunk.from_columns(layout.node_path(node_id, leaf), [], columns)
        for leaf, columns in _STYLES
    ]


@functools.cache
def _input_name_columns(horizon: int) -> rr.ComponentColumnList:
    names = [*layout.INSTANCES[layout.INPUT], *(f"u_f[{i}]" for i in range(horizon))]
    return rr.SeriesLines.columns(names=names).partition([len(names)])


def _input_names(node_id: int, horizon: int) -> Chunk:
    """Static legend names of ``input``: ``u`` and the ``horizon`` elements of ``u_f``."""
    return Chunk.from_columns(
        layout.node_path(node_id, layout.INPUT), [], _input_name_columns(horizon)
    )


class TelemetrySink:
    """Bounded, never-blocking hand-off of telemetry records to Rerun.

    Parameters
    ----------
    config
        Where the run's telemetry goes; at least one of ``rrd_path``,
        ``connect_url``, ``serve``.

    Raises
    ------
    ValueError
        If the configuration names no output.
    OSError
        If the server's port is taken.
    Exception
        Whatever Rerun raised while opening an output (bad path, malformed URL).

    Examples
    --------
    >>> config = SinkConfig.new(rrd_path=Path("run.rrd"), node_ids=(1, 2))  # doctest: +SKIP
    >>> with TelemetrySink(config) as sink:  # doctest: +SKIP
    ...     sink.submit(record)
    """

    def __init__(self, config: SinkConfig) -> None:
        if config.capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {config.capacity}")
        attachers = self._attachers(config)
        if not attachers:
            raise ValueError("no telemetry output: give rrd_path, connect_url or serve")
        self._config = config
        self._capacity = config.capacity
        self._queue: deque[Record] = deque(maxlen=config.capacity)
        self._lock = threading.Lock()
        self._forked = False
        self._closed = False
        self._submitted = 0
        self._dropped = 0
        self._logged = 0
        self._batches = 0
        self._bad_stamps = 0
        self._errors = 0
        self._nodes: dict[int, _NodeState] = {}
        self._offsets = OffsetFilter(OFFSET_FILTER_WINDOW)
        self._blueprint_nodes = list(dict.fromkeys(config.node_ids))
        self._period_ns = round(config.sample_period_s * 1e9)
        self._stop = threading.Event()
        self._wake = threading.Event()
        # flush(): requests counted in, cycles that served them counted out.
        self._cycle = threading.Condition()
        self._flush_requested = 0
        self._flush_served = 0

        static = [
            Chunk.from_columns(
                layout.POOL_CONFIG,
                [],
                rr.AnyValues.columns(sample_period_s=[config.sample_period_s]),
            )
        ]
        blueprint = layout.default_blueprint(self._blueprint_nodes)
        self._outputs = [
            _Output(name, attach, config, blueprint, static) for name, attach in attachers.items()
        ]
        # Attaching to a viewer that is down takes Rerun ~5 s; that output's
        # batches queue meanwhile, so only the outputs that can fail are awaited.
        for out in self._outputs:
            if out.name != "connect" and not out.ready.wait(config.open_timeout_s):
                log.error(
                    "telemetry: %s output not open after %g s (a hung disk?); not waiting "
                    "for it: its batches queue meanwhile, the oldest dropped (counted)",
                    out.name,
                    config.open_timeout_s,
                )
        errors = [out.error for out in self._outputs if out.error is not None]
        if errors:
            for out in self._outputs:
                out.close(config.close_timeout_s)
            raise errors[0]
        self._logger = threading.Thread(target=self._run, name="telemetry-logger", daemon=True)
        self._logger.start()
        _LIVE_SINKS.add(self)

    @staticmethod
    def _attachers(
        config: SinkConfig,
    ) -> dict[str, Callable[[rr.RecordingStream, rrb.Blueprint], None]]:
        out: dict[str, Callable[[rr.RecordingStream, rrb.Blueprint], None]] = {}
        if config.rrd_path is not None:
            out["file"] = functools.partial(_attach_file, config.rrd_path)
        if config.connect_url is not None:
            # Built here so that a malformed URL raises in the constructor.
            grpc = rr.GrpcSink(config.connect_url)

            def to_viewer(stream: rr.RecordingStream, bp: rrb.Blueprint) -> None:
                stream.set_sinks(grpc, default_blueprint=bp)

            out["connect"] = to_viewer
        if config.serve:
            _check_port_free(config.serve_host, config.serve_port)

            def serve(stream: rr.RecordingStream, bp: rrb.Blueprint) -> None:
                server = rr.GrpcServerSink(
                    bind_ip=config.serve_host,
                    port=config.serve_port,
                    server_memory_limit=config.serve_memory_limit,
                )
                stream.set_sinks(server, default_blueprint=bp)

            out["serve"] = serve
        return out

    @property
    def serve_url(self) -> str | None:
        """The URL viewers connect to when serving (``rerun+http://…/proxy``), else ``None``."""
        if not self._config.serve:
            return None
        return f"rerun+http://{self._config.serve_host}:{self._config.serve_port}/proxy"

    # --- the control-path side ---------------------------------------------------

    def submit(self, record: Record) -> None:
        """Queue one record; never blocks. When full, the oldest record is dropped.

        Raises
        ------
        RuntimeError
            In a child process that inherited this sink over ``fork`` (make one
            per process), or after :meth:`close`.
        """
        if self._forked or self._closed:
            raise RuntimeError(
                "TelemetrySink used after close() or in a forked child; create one per process"
            )
        with self._lock:
            if len(self._queue) == self._capacity:
                self._dropped += 1
            self._queue.append(record)
            self._submitted += 1

    def stats(self) -> SinkStats:
        """A snapshot of the counters."""
        with self._lock:
            return SinkStats(
                submitted=self._submitted,
                dropped=self._dropped,
                logged=self._logged,
                batches=self._batches,
                bad_stamps=self._bad_stamps,
                errors=self._errors,
                outputs={out.name: out.stats() for out in self._outputs},
            )

    def flush(self, timeout_s: float | None = None) -> bool:
        """Log everything submitted so far now, without waiting for the interval.

        Returns once those records are built into chunks and queued to every
        output (Rerun writes them asynchronously; :meth:`close` waits for that).

        Parameters
        ----------
        timeout_s
            Wait at most this long; ``None`` waits until done.

        Returns
        -------
        bool
            ``False`` if the timeout expired first.
        """
        if self._closed:  # close() already logged everything
            return True
        with self._cycle:
            self._flush_requested += 1
            mine = self._flush_requested
        self._wake.set()
        with self._cycle:
            return self._cycle.wait_for(lambda: self._flush_served >= mine, timeout_s)

    def close(self) -> SinkStats:
        """Log what is queued, flush and disconnect every output; idempotent.

        Returns even if an output's endpoint is unreachable: Rerun then drops
        that output's pending data after its own ~5 s connection timeout (twice
        that if the sink is closed while Rerun is still trying to attach).

        Returns
        -------
        SinkStats
            The final counters.
        """
        if not self._closed:
            self._closed = True
            self._stop.set()
            self._wake.set()
            self._logger.join(self._config.close_timeout_s)
            for out in self._outputs:
                if not out.close(self._config.close_timeout_s):
                    log.warning("telemetry output %s did not finish closing", out.name)
            _LIVE_SINKS.discard(self)
        return self.stats()

    def __enter__(self) -> TelemetrySink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the logger thread ---------------------------------------------------------

    def _run(self) -> None:
        pending = _Pending()
        next_batch = time.monotonic() + self._interval()
        while True:
            drain = self._config.drain_interval_s
            self._wake.wait(max(0.0, min(drain, next_batch - time.monotonic())))
            self._wake.clear()
            stopping = self._stop.is_set()
            with self._cycle:
                requested = self._flush_requested
            with self._lock:
                drained = self._queue
                self._queue = deque(maxlen=self._capacity)
            if drained:
                self._take(drained, pending)
            due = time.monotonic() >= next_batch or pending.records >= self._capacity
            if not due and requested == self._flush_served and not stopping:
                continue
            if pending.records:
                try:
                    self._log_batch(pending)
                except Exception:  # never let one bad batch end telemetry
                    log.exception("telemetry batch of %d records failed", pending.records)
                    with self._lock:
                        self._errors += pending.records
                pending = _Pending()
            # The next interval starts once this batch is logged.
            next_batch = time.monotonic() + self._interval()
            with self._cycle:
                self._flush_served = requested
                self._cycle.notify_all()
            if stopping:
                return

    @property
    def batch_interval_s(self) -> float:
        """How long the logger waits between batches now (each batch makes one chunk per entity)."""
        return self._interval()

    def _interval(self) -> float:
        if self._config.flush_interval_s is not None:
            return self._config.flush_interval_s
        if self._config.connect_url is None and not self._config.serve:
            return FILE_INTERVAL_S
        low, high = ADAPTIVE_INTERVAL_S
        return min(max(ADAPTIVE_S_PER_NODE * len(self._nodes), low), high)

    def _take(self, drained: deque[Record], pending: _Pending) -> None:
        """Sort drained records into ``pending``; exchanges become columns right away."""
        exchanges: list[ExchangeRecord] = []
        errors = 0
        for rec in drained:
            if type(rec) is ExchangeRecord:
                exchanges.append(rec)
            elif type(rec) is ModeSwitch:
                pending.switches.setdefault(rec.node_id, []).append(rec)
            elif type(rec) is BindEvent:
                pending.binds.setdefault(rec.node_id, []).append(rec)
            elif type(rec) is PoolStats:
                pending.pool.append(rec)
            else:
                errors += 1
        pending.records += len(drained) - errors - len(exchanges)
        if exchanges:
            try:
                pending.exchanges.append(_exchange_columns(exchanges))
            except Exception:  # a record with values of the wrong type
                log.exception("telemetry: %d exchange records failed", len(exchanges))
                errors += len(exchanges)
            else:
                pending.records += len(exchanges)
        if errors:
            with self._lock:
                self._errors += errors

    def _log_batch(self, pending: _Pending) -> None:
        seen = [
            *(n for block in pending.exchanges for n in dict.fromkeys(block["node_id"].tolist())),
            *pending.switches,
            *pending.binds,
        ]
        new_nodes = [n for n in dict.fromkeys(seen) if n not in self._nodes]
        for node in new_nodes:
            self._nodes[node] = _NodeState()
        chunks: list[Chunk] = []
        if pending.exchanges:
            chunks += self._exchange_chunks(pending.exchanges)
        for node, events in pending.switches.items():
            chunks += self._switch_chunks(node, events)
        for node, bind_events in pending.binds.items():
            chunks += self._bind_chunks(node, bind_events)
        if pending.pool:
            chunks += self._pool_chunks(pending.pool)
        with self._lock:
            self._logged += pending.records
            self._batches += 1
            stats = (self._submitted, self._dropped, self._logged)
        chunks += self._own_stats_chunks(stats)
        grown = [n for n in new_nodes if n not in self._blueprint_nodes]
        for out in self._outputs:
            if grown:
                out.put(layout.default_blueprint([*self._blueprint_nodes, *grown]), 0)
            out.put(chunks, pending.records)
        self._blueprint_nodes += grown

    def _time(self, t_ns: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
        return t_ns - self._config.time_origin_ns

    def _exchange_chunks(self, blocks: list[_Columns]) -> list[Chunk]:
        """Chunks of a batch of exchanges of any nodes: one per entity per node."""
        b = _ExchangeBatch(blocks, self._period_ns)
        states = [self._nodes[node] for node in b.node_ids]
        chunks: list[Chunk] = []
        for node, state, horizon in zip(b.node_ids, states, b.horizon, strict=True):
            if not state.styled:
                chunks += _styles(node)
                state.styled = True
            if horizon != state.horizon:
                chunks.append(_input_names(node, horizon))
                state.horizon = horizon

        def paths(leaf: str) -> list[str]:
            return [layout.node_path(node, leaf) for node in b.node_ids]

        rows = _Rows(b.bounds, self._time(b.t_ns), b.k)
        offset = self._split(b, states)
        chunks += rows.scalars(paths(layout.OUTPUT), b.output)
        chunks += rows.chunks(paths(layout.INPUT), [(_SCALARS, b.input_lists())])
        chunks += rows.scalars(paths(layout.DELAY), b.delay)
        chunks += rows.scalars(paths(layout.TAU), b.tau)
        chunks += rows.scalars(paths(layout.TIMING), b.timing)
        if offset is not None:
            moved, estimate_ms = offset
            chunks += rows.subset(moved).scalars(paths(layout.DELAY_OFFSET), estimate_ms)

        losses = b.changed(b.losses, [s.losses for s in states])
        if losses.any():
            counts = b.losses[losses].astype(np.float64)
            chunks += rows.subset(losses).scalars(paths(layout.LOSSES), counts)
        for leaf, flagged in ((layout.SKIPPED, b.skipped), (layout.LATE, b.late)):
            if flagged.any():
                ones = np.ones(np.count_nonzero(flagged))
                chunks += rows.subset(flagged).scalars(paths(leaf), ones)
        lanes = (
            (layout.MODE, b.mode, _MODE_NAMES, [s.mode for s in states]),
            (layout.SOURCE, b.source, _SOURCE_NAMES, [s.source for s in states]),
        )
        for leaf, values, names, last in lanes:
            changed = b.changed(values, last)
            if changed.any():
                states_col = _lists(pa.array(names[values[changed]]), 1)
                chunks += rows.subset(changed).chunks(paths(leaf), [(_STATE, states_col)])
        news = zip(b.last(b.mode), b.last(b.source), b.last(b.losses), strict=True)
        for state, (mode, source, count) in zip(states, news, strict=True):
            state.mode, state.source, state.losses = mode, source, count
        return chunks

    def _split(
        self, b: _ExchangeBatch, states: list[_NodeState]
    ) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.float64]] | None:
        """Fill uplink/downlink of ``b.delay``; the rows where the offset estimate moved.

        Returns
        -------
        tuple or None
            The rows that get a ``delay/offset`` row and their estimates (ms), or
            ``None`` if none does.
        """
        stamped = np.flatnonzero(b.stamped)
        if not stamped.size:
            return None
        t0, t1, t2, t3 = (a[stamped] for a in (b.t0, b.t1, b.t2, b.t3))
        split = self._offsets.update(b.node[stamped], t0, t1, t2, t3)
        where = stamped[split.valid]
        b.delay[where, 1] = _ms(split.uplink_ns[split.valid])
        b.delay[where, 3] = _ms(split.downlink_ns[split.valid])
        bad = int(stamped.size - where.size)
        if bad:
            with self._lock:
                self._bad_stamps += bad
        # Log the estimate where it moved by OFFSET_DEADBAND_NS since the node's last
        # row logged (a loop, but over the few rows where it changed at all).
        est = split.offset_est_ns[split.valid]
        nodes = b.node[where]
        moves = np.ones(est.size, dtype=np.bool_)
        moves[1:] = (est[1:] != est[:-1]) | (nodes[1:] != nodes[:-1])
        last = {node: s.offset for node, s in zip(b.node_ids, states, strict=True)}
        logged: list[int] = []
        candidates = zip(
            np.flatnonzero(moves).tolist(), nodes[moves].tolist(), est[moves].tolist(), strict=True
        )
        for i, node, value in candidates:
            previous = last[node]
            if previous is None or abs(value - previous) >= OFFSET_DEADBAND_NS:
                last[node] = value
                logged.append(i)
        for node, s in zip(b.node_ids, states, strict=True):
            s.offset = last[node]
        if not logged:
            return None
        moved = np.zeros(b.node.size, dtype=np.bool_)
        moved[where[logged]] = True
        return moved, _ms(est[logged])

    def _switch_chunks(self, node: int, events: list[ModeSwitch]) -> list[Chunk]:
        events.sort(key=operator.attrgetter("k"))
        k = np.array([e.k for e in events], dtype=np.int64)
        rows = _Rows.one_group(self._time(np.array([e.t_ns for e in events], dtype=np.int64)), k)
        texts = [
            f"{e.old.name} → {e.new.name}" + (f": {e.reason}" if e.reason else "") for e in events
        ]
        # The edge's guard overriding the cloud is a warning: the cloud's sequence was unsafe.
        levels = ["WARN" if e.new is Mode.GUARD else "INFO" for e in events]
        return rows.texts(layout.node_path(node, layout.EVENTS), texts, levels)

    def _bind_chunks(self, node: int, events: list[BindEvent]) -> list[Chunk]:
        rows = _Rows.one_group(self._time(np.array([e.t_ns for e in events], dtype=np.int64)))
        texts = []
        for e in events:
            text = f"{e.kind.value}: internal {e.internal}, mapped {e.mapped}"
            if e.previous is not None:
                text += f" (was {e.previous})"
            texts.append(text)
        levels = ["WARN" if e.kind is BindKind.EXPIRED else "INFO" for e in events]
        return rows.texts(layout.node_path(node, layout.BIND), texts, levels)

    def _pool_chunks(self, stats: list[PoolStats]) -> list[Chunk]:
        stats.sort(key=operator.attrgetter("t_ns"))
        rows = _Rows.one_group(self._time(np.array([s.t_ns for s in stats], dtype=np.int64)))
        chunks: list[Chunk] = []

        def series(path: str, values: Iterable[float]) -> None:
            chunks.extend(
                rows.scalars([path], np.fromiter(values, dtype=np.float64, count=len(stats)))
            )

        series(layout.POOL_NODES_SERVED, (s.nodes_served for s in stats))
        series(layout.POOL_PACKETS_IN, (s.packets_in for s in stats))
        series(layout.POOL_PACKETS_OUT, (s.packets_out for s in stats))
        series(layout.POOL_WORKER_RESTARTS, (s.worker_restarts for s in stats))
        chunks += self._keyed_series(rows, stats, lambda s: s.drops, layout.pool_drop_path)
        chunks += self._keyed_series(
            rows, stats, lambda s: s.worker_load, layout.pool_worker_load_path
        )
        return chunks

    @staticmethod
    def _keyed_series(
        rows: _Rows,
        stats: list[PoolStats],
        get: Callable[[PoolStats], Mapping[_Key, float]],
        path: Callable[[_Key], str],
    ) -> list[Chunk]:
        """One entity per key; rows where the snapshot has that key."""
        chunks: list[Chunk] = []
        keys = dict.fromkeys(key for s in stats for key in get(s))
        for key in keys:
            present = np.fromiter((key in get(s) for s in stats), dtype=np.bool_)
            values = np.fromiter((get(s)[key] for s in stats if key in get(s)), dtype=np.float64)
            chunks += rows.subset(present).scalars([path(key)], values)
        return chunks

    def _own_stats_chunks(self, stats: tuple[int, int, int]) -> list[Chunk]:
        rows = _Rows.one_group(self._time(np.array([time.monotonic_ns()], dtype=np.int64)))
        chunks: list[Chunk] = []
        for name, value in zip(("submitted", "dropped", "logged"), stats, strict=True):
            path = layout.telemetry_stat_path(self._config.name, name)
            chunks += rows.scalars([path], np.array([value], dtype=np.float64))
        return chunks
