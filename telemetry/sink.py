"""The telemetry sink: typed records in, Rerun chunks out, never on the control path.

Data flow::

    submit(record)  ──▶ bounded deque (drop oldest, counted)            [caller's thread, ~1 µs]
    logger thread   ──▶ every flush interval: drain, group per node,
                        build one Rerun chunk per entity (send_columns
                        layout: scalars as columns, ``k`` and ``time``)
    output threads  ──▶ one RecordingStream per sink (.rrd file, gRPC
                        client, gRPC server), each fed through its own
                        bounded queue of batches (drop oldest, counted)

Why threads and not a process: a record crosses a thread boundary for the
price of a deque append, while a process boundary would cost a pickle and a
pipe write per record, several times the whole telemetry budget. The logger's
Python work holds the GIL for a few µs per record; Rerun's encoding and I/O
run in Rust threads outside it.

Why one stream and thread per output: Rerun blocks the sending thread once an
unreachable gRPC endpoint's buffer fills (rerun-io/rerun#12620), and a stream
with several sinks stalls all of them. With one stream per output a viewer that
is down costs only its own queue's batches; the ``.rrd`` file stays complete
and ``submit()`` never waits.

Streams are created inside the output threads, in the process that uses them;
a sink inherited over ``fork`` refuses records (an inherited stream silently
drops data). In a multi-process pool each process makes its own sink from
:meth:`SinkConfig.for_process`: same recording id and time origin, its own
``.rrd`` file; the viewer and ``dpccs-analyze`` merge the files.
"""

from __future__ import annotations

import argparse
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
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TypeVar

import numpy as np
import numpy.typing as npt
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

_State = TypeVar("_State", Mode, Source)
_Key = TypeVar("_Key", str, int)

#: Rerun application id of every DPCCS recording.
APPLICATION_ID = "dpccs"
#: Default capacity of the record queue: about 13 s of 100 nodes at 50 Hz.
DEFAULT_CAPACITY = 65_536
#: Bounds of the adaptive batching interval (``flush_interval_s=None``): the
#: logger waits ``ADAPTIVE_S_PER_NODE`` per node, within these bounds. Rerun's
#: cost is mostly per chunk (one per entity per node per batch), so a few nodes
#: get a snappy live view and 100 nodes stay near 5 % of a core
#: (benchmarks/telemetry_cost.py).
ADAPTIVE_INTERVAL_S = (0.5, 2.0)
ADAPTIVE_S_PER_NODE = 0.02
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
#: ``delay/offset`` gets a row when the estimate moved this much since its last row.
OFFSET_DEADBAND_NS = 100_000

_NS_PER_MS = 1e6
_SCALARS = rr.Scalars.descriptor_scalars()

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
        Records the queue holds before dropping the oldest.
    flush_interval_s
        How often the logger drains the queue and logs a batch; ``None`` adapts
        it to the number of nodes (0.5 s for up to 25 nodes, up to 2 s at 100).
    sample_period_s
        The loop's Ts, for ``tau`` and stored in the recording for the analysis.
    name
        Labels this sink's own counters under ``/pool/telemetry/<name>``.
    node_ids
        Nodes known at start, for the first blueprint (others are added as they appear).
    close_timeout_s
        How long :meth:`TelemetrySink.close` waits for each thread.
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
    sample_period_s: float = defaults.SAMPLE_PERIOD_S
    name: str = "pool"
    node_ids: tuple[int, ...] = ()
    close_timeout_s: float = 15.0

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
    """

    batches_sent: int
    batches_dropped: int
    records_dropped: int
    records_pending: int = 0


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
                self.batches_sent, self.batches_dropped, self.records_dropped, self.records_pending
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
            if isinstance(item, rrb.Blueprint):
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
        self._finish(stream)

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

    def _finish(self, stream: rr.RecordingStream) -> None:
        if self.name == "file":
            stream.flush()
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
        if self._thread.is_alive() and self._stream is not None:
            # Stuck inside Rerun on an unreachable endpoint: disconnecting drops
            # its pending data and unblocks the thread.
            self._stream.disconnect()
            self._thread.join(timeout_s)
        return not self._thread.is_alive()


class _NodeState:
    """What the logger remembers about a node between batches."""

    __slots__ = ("horizon", "losses", "mode", "offset", "offsets", "source", "styled")

    def __init__(self) -> None:
        self.offsets = OffsetFilter(OFFSET_FILTER_WINDOW)
        self.offset: int | None = None  # last logged clock offset estimate
        self.mode: Mode | None = None
        self.source: Source | None = None
        self.losses: int | None = None
        self.styled = False
        self.horizon = -1  # length of u_f named in the legend


_EXCHANGE_FIELDS = (
    "node_id",
    "k",
    "t_ns",
    "y",
    "r",
    "u",
    "mode",
    "source",
    "u_f",
    "t_edge_send_ns",
    "t_cloud_recv_ns",
    "t_cloud_send_ns",
    "t_edge_recv_ns",
    "compute_ns",
    "delay_ns",
    "applied_index",
    "losses",
    "jitter_ns",
    "serial_rtt_ns",
    "skipped",
    "late",
)
_exchange_fields = operator.attrgetter(*_EXCHANGE_FIELDS)


class _ExchangeArrays:
    """A batch of exchange records as arrays, sorted by node then ``k``.

    Everything that needs no per-node history is computed here once for the
    whole batch (numpy's per-call overhead dominates on one node's few dozen
    rows); :meth:`TelemetrySink._node_chunks` slices it per node.
    """

    def __init__(self, recs: list[ExchangeRecord], sample_period_ns: int) -> None:
        raw = dict(
            zip(_EXCHANGE_FIELDS, zip(*map(_exchange_fields, recs), strict=True), strict=True)
        )
        n = len(recs)
        node = np.array(raw["node_id"], dtype=np.int64)
        k = np.array(raw["k"], dtype=np.int64)
        order = np.lexsort((k, node))

        def ints(name: str) -> npt.NDArray[np.int64]:
            return np.array(raw[name], dtype=np.int64)[order]

        def floats(name: str) -> npt.NDArray[np.float64]:
            return np.array(raw[name], dtype=np.float64)[order]

        def optional(name: str) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
            values, present = _optional_int(raw[name])
            return values[order], present[order]

        self.node = node[order]
        self.k = k[order]
        self.t_ns = ints("t_ns")
        self.mode, self.source = ints("mode"), ints("source")
        self.losses = ints("losses")
        self.skipped = np.array(raw["skipped"], dtype=np.bool_)[order]
        self.late = np.array(raw["late"], dtype=np.bool_)[order]

        self.output = np.stack([floats("y"), floats("r")], axis=1)

        u_f: tuple[tuple[float, ...], ...] = raw["u_f"]
        self.uf_len = np.fromiter(map(len, u_f), dtype=np.int64, count=n)[order]
        width = int(self.uf_len.max())
        self.input = np.full((n, 1 + width), np.nan)
        self.input[:, 0] = floats("u")
        if (self.uf_len == width).all():  # every sample answered with the same horizon
            self.input[:, 1:] = np.array(u_f, dtype=np.float64).reshape(n, width)[order]
        else:
            for row, i in enumerate(order):
                self.input[row, 1 : 1 + len(u_f[i])] = u_f[i]

        # Stamps for the uplink/downlink split, which needs each node's history.
        self.t0, self.t1 = ints("t_edge_send_ns"), ints("t_cloud_recv_ns")
        self.t2, answered = optional("t_cloud_send_ns")
        self.t3, has_t3 = optional("t_edge_recv_ns")
        self.stamped = answered & has_t3

        delay, has_delay = optional("delay_ns")
        fresh = has_delay & (self.source == Source.FRESH)
        self.delay = np.full((n, 4), np.nan)  # total, uplink, cloud, downlink
        self.delay[fresh, 0] = _ms(delay[fresh])
        self.delay[answered, 2] = _ms(self.t2[answered] - self.t1[answered])

        applied = ints("applied_index")
        self.tau = np.full((n, 2), np.nan)  # tau, applied_index
        self.tau[fresh, 0] = delay_units(delay[fresh], sample_period_ns)
        self.tau[:, 1] = np.where(applied >= 0, applied, np.nan)

        rtt, has_rtt = optional("serial_rtt_ns")
        compute, has_compute = optional("compute_ns")
        self.timing = np.empty((n, 3))  # jitter, serial_rtt, compute
        self.timing[:, 0] = _ms(ints("jitter_ns"))
        self.timing[:, 1] = np.where(has_rtt, _ms(rtt), np.nan)
        self.timing[:, 2] = np.where(has_compute, _ms(compute), np.nan)

        # Change flags within the batch; each node's first row is compared by the caller.
        self.mode_changed = _changed(self.mode)
        self.source_changed = _changed(self.source)
        self.losses_changed = _changed(self.losses)

    def nodes(self) -> Iterator[tuple[int, slice]]:
        """Each node and its rows."""
        starts = np.flatnonzero(np.diff(self.node)) + 1
        bounds = [0, *starts.tolist(), self.node.size]
        for a, b in itertools.pairwise(bounds):
            yield int(self.node[a]), slice(a, b)


def _changed(values: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
    """``values[i] != values[i - 1]``; the first entry is left ``True``."""
    out = np.ones(values.size, dtype=np.bool_)
    out[1:] = values[1:] != values[:-1]
    return out


def _optional_int(
    values: Sequence[int | None],
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Values with ``None`` as 0, and the mask of those present."""
    if None not in values:  # the common case, kept cheap
        return np.array(values, dtype=np.int64), np.ones(len(values), dtype=np.bool_)
    present = np.array([v is not None for v in values], dtype=np.bool_)
    return np.array([0 if v is None else v for v in values], dtype=np.int64), present


@functools.lru_cache(maxsize=64)
def _offsets(rows: int, width: int) -> npt.NDArray[np.int32]:
    """List offsets of ``rows`` rows of ``width`` values (the same few shapes recur)."""
    offsets = np.arange(0, rows * width + 1, width, dtype=np.int32)
    offsets.flags.writeable = False  # shared between calls
    return offsets


def _ms(ns: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
    return ns / _NS_PER_MS


class _Columns:
    """Builds one node's (or the pool's) chunks over a shared pair of timelines."""

    def __init__(self, k: npt.NDArray[np.int64] | None, t_ns: npt.NDArray[np.int64]) -> None:
        self._k = k
        self._t = t_ns
        self._all = self._indexes(None)
        self.chunks: list[Chunk] = []

    def _indexes(self, mask: npt.NDArray[np.bool_] | None) -> list[rr.TimeColumn]:
        t = self._t if mask is None else self._t[mask]
        cols = [rr.TimeColumn(layout.TIMELINE_TIME, duration=t.view("timedelta64[ns]"))]
        if self._k is not None:
            k = self._k if mask is None else self._k[mask]
            cols.append(rr.TimeColumn(layout.TIMELINE_K, sequence=k))
        return cols

    def _rows(self, mask: npt.NDArray[np.bool_] | None) -> list[rr.TimeColumn] | None:
        if mask is None or mask.all():
            return self._all
        if not mask.any():
            return None
        return self._indexes(mask)

    def scalars(
        self,
        path: str,
        values: npt.NDArray[np.float64],
        mask: npt.NDArray[np.bool_] | None = None,
    ) -> None:
        indexes = self._rows(mask)
        if indexes is None:
            return
        data = values if mask is None else values[mask]
        column = rr.ComponentColumn(_SCALARS, rr.components.ScalarBatch(data))
        self.chunks.append(Chunk.from_columns(path, indexes, [column]))

    def matrix(self, path: str, values: npt.NDArray[np.float64]) -> None:
        """One row per sample, one instance per column of ``values`` (NaN: not carried)."""
        offsets = _offsets(*values.shape)
        batch = rr.components.ScalarBatch(values.reshape(-1))
        column = rr.ComponentColumn(_SCALARS, batch, offsets=offsets)
        self.chunks.append(Chunk.from_columns(path, self._all, [column]))

    def states(self, path: str, states: list[str], mask: npt.NDArray[np.bool_]) -> None:
        indexes = self._rows(mask)
        if indexes is not None:
            self.chunks.append(
                Chunk.from_columns(path, indexes, rr.StateChange.columns(state=states))
            )

    def texts(
        self, path: str, texts: list[str], levels: list[str], mask: npt.NDArray[np.bool_] | None
    ) -> None:
        indexes = self._rows(mask)
        if indexes is not None:
            self.chunks.append(
                Chunk.from_columns(path, indexes, rr.TextLog.columns(text=texts, level=levels))
            )


def _styles(node_id: int) -> list[Chunk]:
    """Static styling of a node: legend names of the vector entities, sparse ones as points."""
    chunks = [
        Chunk.from_columns(
            layout.node_path(node_id, leaf),
            [],
            rr.SeriesLines.columns(names=list(names)).partition([len(names)]),
        )
        for leaf, names in layout.INSTANCES.items()
        if leaf != layout.INPUT
    ]
    chunks += [
        Chunk.from_columns(
            layout.node_path(node_id, leaf), [], rr.SeriesPoints.columns(markers=["circle"])
        )
        for leaf in layout.POINT_LEAVES
    ]
    return chunks


def _input_names(node_id: int, horizon: int) -> Chunk:
    """Static legend names of ``input``: ``u`` and the ``horizon`` elements of ``u_f``."""
    names = [*layout.INSTANCES[layout.INPUT], *(f"u_f[{i}]" for i in range(horizon))]
    return Chunk.from_columns(
        layout.node_path(node_id, layout.INPUT),
        [],
        rr.SeriesLines.columns(names=names).partition([len(names)]),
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
            if out.name != "connect":
                out.ready.wait()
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
            path = config.rrd_path

            def to_file(stream: rr.RecordingStream, bp: rrb.Blueprint) -> None:
                stream.set_sinks(rr.FileSink(path), default_blueprint=bp)

            out["file"] = to_file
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
        while True:
            self._wake.wait(self._interval())
            self._wake.clear()
            stopping = self._stop.is_set()
            with self._cycle:
                requested = self._flush_requested
            with self._lock:
                batch = self._queue
                self._queue = deque(maxlen=self._capacity)
            if batch:
                try:
                    self._log_batch(batch)
                except Exception:  # never let one bad batch end telemetry
                    log.exception("telemetry batch of %d records failed", len(batch))
                    with self._lock:
                        self._errors += len(batch)
            with self._cycle:
                self._flush_served = requested
                self._cycle.notify_all()
            if stopping:
                return

    def _interval(self) -> float:
        if self._config.flush_interval_s is not None:
            return self._config.flush_interval_s
        low, high = ADAPTIVE_INTERVAL_S
        return min(max(ADAPTIVE_S_PER_NODE * len(self._nodes), low), high)

    def _log_batch(self, batch: Iterable[Record]) -> None:
        exchanges: list[ExchangeRecord] = []
        switches: dict[int, list[ModeSwitch]] = {}
        binds: dict[int, list[BindEvent]] = {}
        pool: list[PoolStats] = []
        errors = 0
        for rec in batch:
            if type(rec) is ExchangeRecord:
                exchanges.append(rec)
            elif type(rec) is ModeSwitch:
                switches.setdefault(rec.node_id, []).append(rec)
            elif type(rec) is BindEvent:
                binds.setdefault(rec.node_id, []).append(rec)
            elif type(rec) is PoolStats:
                pool.append(rec)
            else:
                errors += 1
        chunks: list[Chunk] = []
        seen = dict.fromkeys(itertools.chain((r.node_id for r in exchanges), switches, binds))
        new_nodes = [n for n in seen if n not in self._nodes]
        for node in new_nodes:
            self._nodes[node] = _NodeState()
        if exchanges:
            chunks += self._exchange_chunks(exchanges)
        for node, events in switches.items():
            chunks += self._switch_chunks(node, events)
        for node, bind_events in binds.items():
            chunks += self._bind_chunks(node, bind_events)
        if pool:
            chunks += self._pool_chunks(pool)
        logged = len(exchanges) + len(pool)
        logged += sum(len(group) for by_node in (switches, binds) for group in by_node.values())
        with self._lock:
            self._logged += logged
            self._batches += 1
            self._errors += errors
            stats = (self._submitted, self._dropped, self._logged)
        chunks += self._own_stats_chunks(stats)
        grown = [n for n in new_nodes if n not in self._blueprint_nodes]
        for out in self._outputs:
            if grown:
                out.put(layout.default_blueprint([*self._blueprint_nodes, *grown]), 0)
            out.put(chunks, logged)
        self._blueprint_nodes += grown

    def _time(self, t_ns: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
        return t_ns - self._config.time_origin_ns

    def _exchange_chunks(self, recs: list[ExchangeRecord]) -> list[Chunk]:
        """Chunks of a batch of exchanges of any nodes."""
        f = _ExchangeArrays(recs, self._period_ns)
        chunks: list[Chunk] = []
        for node, rows in f.nodes():
            chunks += self._node_chunks(node, f, rows)
        return chunks

    def _node_chunks(self, node: int, f: _ExchangeArrays, rows: slice) -> list[Chunk]:
        state = self._nodes[node]
        cols = _Columns(f.k[rows], self._time(f.t_ns[rows]))

        def path(leaf: str) -> str:
            return layout.node_path(node, leaf)

        horizon = int(f.uf_len[rows].max())
        delay = f.delay[rows]
        stamped = f.stamped[rows]
        if stamped.any():
            delay = delay.copy()
            self._split(state, delay, f, rows, stamped, cols, path(layout.DELAY_OFFSET))
        cols.matrix(path(layout.OUTPUT), f.output[rows])
        cols.matrix(path(layout.INPUT), f.input[rows, : 1 + horizon])
        cols.matrix(path(layout.DELAY), delay)
        cols.matrix(path(layout.TAU), f.tau[rows])
        cols.matrix(path(layout.TIMING), f.timing[rows])

        losses = f.losses[rows]
        changed = f.losses_changed[rows].copy()
        changed[0] = state.losses is None or losses[0] != state.losses
        cols.scalars(path(layout.LOSSES), losses.astype(np.float64), changed)
        state.losses = int(losses[-1])
        ones = np.ones(losses.size, dtype=np.float64)
        cols.scalars(path(layout.SKIPPED), ones, f.skipped[rows])
        cols.scalars(path(layout.LATE), ones, f.late[rows])
        state.mode = self._state_lane(
            cols, path(layout.MODE), Mode, f.mode[rows], f.mode_changed[rows], state.mode
        )
        state.source = self._state_lane(
            cols, path(layout.SOURCE), Source, f.source[rows], f.source_changed[rows], state.source
        )

        styling: list[Chunk] = []
        if not state.styled:
            styling += _styles(node)
            state.styled = True
        if horizon != state.horizon:
            styling.append(_input_names(node, horizon))
            state.horizon = horizon
        return styling + cols.chunks

    def _split(
        self,
        state: _NodeState,
        delay: npt.NDArray[np.float64],
        f: _ExchangeArrays,
        rows: slice,
        stamped: npt.NDArray[np.bool_],
        cols: _Columns,
        offset_path: str,
    ) -> None:
        """Fill uplink/downlink of ``delay`` from the offset filter; log the offset's moves."""
        t0, t1, t2, t3 = (a[rows][stamped] for a in (f.t0, f.t1, f.t2, f.t3))
        split = state.offsets.update(t0, t1, t2, t3)
        where = np.flatnonzero(stamped)[split.valid]
        delay[where, 1] = _ms(split.uplink_ns[split.valid])
        delay[where, 3] = _ms(split.downlink_ns[split.valid])
        bad = int(split.valid.size - where.size)
        if bad:
            with self._lock:
                self._bad_stamps += bad
        # Log the estimate where it moved by OFFSET_DEADBAND_NS since the last row
        # logged (a loop, but over the few rows where it changed at all).
        est = split.offset_est_ns[split.valid]
        moves = np.flatnonzero(_changed(est))
        logged: list[int] = []
        last = state.offset
        for i in moves.tolist():
            if last is None or abs(int(est[i]) - last) >= OFFSET_DEADBAND_NS:
                last = int(est[i])
                logged.append(i)
        state.offset = last
        if logged:
            mask = np.zeros(delay.shape[0], dtype=np.bool_)
            mask[where[logged]] = True
            values = np.zeros(delay.shape[0], dtype=np.float64)
            values[where[logged]] = _ms(est[logged])
            cols.scalars(offset_path, values, mask)

    @staticmethod
    def _state_lane(
        cols: _Columns,
        path: str,
        kind: type[_State],
        values: npt.NDArray[np.int64],
        changed_in_batch: npt.NDArray[np.bool_],
        last: _State | None,
    ) -> _State:
        """Log a StateChange where ``values`` differ from the one before; return the last."""
        first_changed = last is None or values[0] != last
        if first_changed or changed_in_batch[1:].any():
            changed = changed_in_batch.copy()
            changed[0] = first_changed
            cols.states(path, [kind(v).name for v in values[changed]], changed)
        return kind(values[-1])

    def _switch_chunks(self, node: int, events: list[ModeSwitch]) -> list[Chunk]:
        events.sort(key=operator.attrgetter("k"))
        k = np.array([e.k for e in events], dtype=np.int64)
        cols = _Columns(k, self._time(np.array([e.t_ns for e in events], dtype=np.int64)))
        texts = [
            f"{e.old.name} → {e.new.name}" + (f": {e.reason}" if e.reason else "") for e in events
        ]
        cols.texts(layout.node_path(node, layout.EVENTS), texts, ["INFO"] * len(events), None)
        return cols.chunks

    def _bind_chunks(self, node: int, events: list[BindEvent]) -> list[Chunk]:
        cols = _Columns(None, self._time(np.array([e.t_ns for e in events], dtype=np.int64)))
        texts = []
        for e in events:
            text = f"{e.kind.value}: internal {e.internal}, mapped {e.mapped}"
            if e.previous is not None:
                text += f" (was {e.previous})"
            texts.append(text)
        levels = ["WARN" if e.kind is BindKind.EXPIRED else "INFO" for e in events]
        cols.texts(layout.node_path(node, layout.BIND), texts, levels, None)
        return cols.chunks

    def _pool_chunks(self, stats: list[PoolStats]) -> list[Chunk]:
        stats.sort(key=operator.attrgetter("t_ns"))
        cols = _Columns(None, self._time(np.array([s.t_ns for s in stats], dtype=np.int64)))

        def series(path: str, values: Iterable[float]) -> None:
            cols.scalars(path, np.fromiter(values, dtype=np.float64, count=len(stats)))

        series(layout.POOL_NODES_SERVED, (s.nodes_served for s in stats))
        series(layout.POOL_PACKETS_IN, (s.packets_in for s in stats))
        series(layout.POOL_PACKETS_OUT, (s.packets_out for s in stats))
        series(layout.POOL_WORKER_RESTARTS, (s.worker_restarts for s in stats))
        self._keyed_series(cols, stats, lambda s: s.drops, layout.pool_drop_path)
        self._keyed_series(cols, stats, lambda s: s.worker_load, layout.pool_worker_load_path)
        return cols.chunks

    @staticmethod
    def _keyed_series(
        cols: _Columns,
        stats: list[PoolStats],
        get: Callable[[PoolStats], Mapping[_Key, float]],
        path: Callable[[_Key], str],
    ) -> None:
        """One entity per key; rows where the snapshot has that key."""
        keys = dict.fromkeys(key for s in stats for key in get(s))
        for key in keys:
            present = np.fromiter((key in get(s) for s in stats), dtype=np.bool_)
            values = np.fromiter((get(s).get(key, 0.0) for s in stats), dtype=np.float64)
            cols.scalars(path(key), values, present)

    def _own_stats_chunks(self, stats: tuple[int, int, int]) -> list[Chunk]:
        cols = _Columns(None, self._time(np.array([time.monotonic_ns()], dtype=np.int64)))
        for name, value in zip(("submitted", "dropped", "logged"), stats, strict=True):
            path = layout.telemetry_stat_path(self._config.name, name)
            cols.scalars(path, np.array([value], dtype=np.float64))
        return cols.chunks
