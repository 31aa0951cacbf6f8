"""Front <-> worker records: packed ``struct`` batches over a pipe, and the front's outbox.

Pure and sans-I/O: bytes in, typed records out. The shell sends one batch per
``Connection.send_bytes`` (multiprocess frames it with a 4-byte length), so the
hot path costs one ``struct.pack`` per record and one write per batch, no pickle.

Batch layouts (all integers big-endian)
---------------------------------------
Front to worker::

    seq u32 | record | record | ...

Worker to front::

    ack u32 | record | record | ...

``ack`` is the ``seq`` of the newest front batch the worker has fully handled;
it returns the outbox credit of every batch up to it (:class:`Outbox`).

Each record starts with its type byte; its layout is fixed by the type.

====  =================  =====================================================================
type  record             fields after the type byte
====  =================  =====================================================================
1     SAMPLE             node u32, k u64, t_edge_send_ns u64, u f64, y f64, delay_ns i64 (-1:
                         none), t_recv_ns u64, n u8 (0..8), then ``n`` f64: the inputs the
                         edge applied before u, newest first (the SAMPLE's ``applied``)
2     CONFIGURE          node u32, :class:`NodeParams` (fixed 144 bytes), mode u8 (0 PID, 1
                         DDPC: the mode to resume in when the history fills the window), count
                         u32, then ``count`` times k u64, u f64, y f64 (oldest first)
3     SET_REFERENCE      node u32, r f64
4     SET_MODE           node u32, mode u8 (0 PID: hold PID; 1 DDPC: switch when ready)
5     FORGET             node u32 (retention expired: drop the data, keep the parameters)
33    RESULT             node u32, k u64, t_edge_send_ns u64, t_recv_ns u64, t_done_ns u64,
                         compute_ns u32, skipped u32, collected u32, mode u8, n u16, then
                         ``n`` f64 (the sequence for ticks k+1 .. k+n)
34    EVENT              node u32, k u64, kind u8 (:class:`EventKind`), mode u8, value f64
====  =================  =====================================================================

Decoding raises :class:`IpcError` (the one error type) on anything malformed:
the other end is our own process, so a bad batch means a bug or a dying peer,
and the caller treats the worker as broken rather than guessing.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass
from typing import Any, NamedTuple

from common.config import NodeConfig
from common.errors import DpccsError
from common.protocol import APPLIED_HISTORY, MAX_HORIZON, Mode

_U32 = struct.Struct("!I")
_SAMPLE = struct.Struct("!BIQQddqQB")
_APPLIED = [struct.Struct(f"!{n}d") for n in range(APPLIED_HISTORY + 1)]
_CONFIGURE_HEAD = struct.Struct("!BI")
_PARAMS = struct.Struct("!QHIddBdddddddddBIIIddId")
_CONFIGURE_TAIL = struct.Struct("!BI")
_HISTORY_ROW = struct.Struct("!Qdd")
_SET_REFERENCE = struct.Struct("!BId")
_SET_MODE = struct.Struct("!BIB")
_FORGET = struct.Struct("!BI")
_RESULT_HEAD = struct.Struct("!BIQQQQIIIBH")
_EVENT = struct.Struct("!BIQBBd")

#: Most history rows one CONFIGURE may carry (bounds a decoder's allocation).
MAX_HISTORY = 1 << 20


class IpcError(DpccsError, ValueError):
    """A batch that does not follow the layouts above."""


class RecordType(enum.IntEnum):
    """The type byte of a record."""

    SAMPLE = 1
    CONFIGURE = 2
    SET_REFERENCE = 3
    SET_MODE = 4
    FORGET = 5
    RESULT = 33
    EVENT = 34


class EventKind(enum.IntEnum):
    """What an EVENT record reports (``value`` is the kind's figure)."""

    SWITCHED_AUTO = 1  # enough exciting data: PID -> DDPC (value: condition number)
    SWITCHED_MANUAL = 2  # set_mode took effect (value: 0)
    RESTORED = 3  # CONFIGURE with history rebuilt the node (value: samples loaded)
    EXCITATION_LOW = 4  # window full but not exciting enough to switch (value: innovation)
    SWITCH_REFUSED = 5  # set_mode DDPC before the window is full (value: samples held)
    GAP_FILLED = 6  # lost samples interpolated (value: samples filled)
    GAP_RESTART = 7  # too many lost samples: bootstrap restarted (value: samples lost)
    REJECTED = 8  # sample refused by the controller (stale or non-finite; value: 0)
    FAILED = 9  # the numerics raised; the node restarted its bootstrap (value: 0)
    UNKNOWN_NODE = 10  # a record for a node the worker does not host (value: 0)
    GAP_RESUME = 11  # too many lost samples in DDPC: new window, old predictor kept (value: lost)
    RESUMED = 12  # N new samples after a long gap: DDPC again on the kept predictor (value: 0)


@dataclass(frozen=True, slots=True)
class NodeParams:
    """What a worker needs to run one node's controller (a :class:`NodeConfig` subset).

    The pool serves single-input single-output plants: ``NodeConfig`` has one
    pair of input limits.
    """

    sample_period_ns: int
    horizon: int
    columns: int
    lam: float
    increment_penalty: float
    delay_aware: bool
    pid_kp: float
    pid_ki: float
    pid_kd: float
    pid_derivative_filter_n: float
    u_min: float
    u_max: float
    reference: float
    dither: float  # PRBS amplitude during the PID bootstrap (rad)
    ddpc_dither: float  # PRBS amplitude during DDPC (rad)
    auto_switch: bool  # False after an operator's set-mode pid
    blend_samples: int  # Algorithm 2's switch (cloud_pool.switching.SwitchParams)
    recheck_every: int
    max_gap: int
    min_innovation: float
    ridge: float  # relative ridge of the DDPC least squares (cloud_pool.ddpc.predictor)
    gate_max_age: int  # samples a gated column may stay (cloud_pool.ddpc.selection); 0: no gate
    prefilter_hz: float  # low-pass on y before the DDPC window (cloud_pool.ddpc.prefilter); 0: off

    @classmethod
    def from_config(cls, node: NodeConfig, *, auto_switch: bool = True) -> NodeParams:
        """The worker's view of a configured node."""
        return cls(
            sample_period_ns=node.sample_period_ns,
            horizon=node.horizon,
            columns=node.columns,
            lam=node.lam,
            increment_penalty=node.increment_penalty,
            delay_aware=node.delay_aware,
            pid_kp=node.pid_kp,
            pid_ki=node.pid_ki,
            pid_kd=node.pid_kd,
            pid_derivative_filter_n=node.pid_derivative_filter_n,
            u_min=node.u_min_rad,
            u_max=node.u_max_rad,
            reference=node.reference_m,
            dither=node.dither_rad,
            ddpc_dither=node.ddpc_dither_rad,
            auto_switch=auto_switch,
            blend_samples=node.blend_samples,
            recheck_every=node.recheck_every,
            max_gap=node.max_gap,
            min_innovation=node.min_innovation,
            ridge=node.ridge,
            gate_max_age=(
                max(1, round(node.column_max_age_s / node.sample_period_s))
                if node.column_gate
                else 0
            ),
            prefilter_hz=node.prefilter_hz,
        )

    @property
    def window(self) -> int:
        """Samples the DDPC window holds, ``2N + j - 1``."""
        return 2 * self.horizon + self.columns - 1

    def pack(self) -> bytes:
        return _PARAMS.pack(
            self.sample_period_ns,
            self.horizon,
            self.columns,
            self.lam,
            self.increment_penalty,
            int(self.delay_aware),
            self.pid_kp,
            self.pid_ki,
            self.pid_kd,
            self.pid_derivative_filter_n,
            self.u_min,
            self.u_max,
            self.reference,
            self.dither,
            self.ddpc_dither,
            int(self.auto_switch),
            self.blend_samples,
            self.recheck_every,
            self.max_gap,
            self.min_innovation,
            self.ridge,
            self.gate_max_age,
            self.prefilter_hz,
        )

    @classmethod
    def unpack_from(cls, raw: bytes | memoryview, offset: int) -> NodeParams:
        (
            period,
            horizon,
            columns,
            lam,
            mu,
            aware,
            kp,
            ki,
            kd,
            fn,
            u_min,
            u_max,
            r,
            dither,
            ddpc_dither,
            auto,
            blend,
            recheck,
            max_gap,
            min_innovation,
            ridge,
            gate_max_age,
            prefilter_hz,
        ) = _PARAMS.unpack_from(raw, offset)
        floats = (lam, mu, kp, ki, kd, fn, u_min, u_max, r, dither, ddpc_dither, prefilter_hz)
        switch = (min_innovation, ridge)
        if not all(math.isfinite(v) for v in floats + switch) or not 1 <= horizon <= MAX_HORIZON:
            raise IpcError("CONFIGURE holds a non-finite value or a bad horizon")
        bad_switch = recheck == 0 or min_innovation < 0.0 or not ridge > 0.0 or prefilter_hz < 0
        if period == 0 or columns == 0 or aware > 1 or auto > 1 or not u_min < u_max or bad_switch:
            raise IpcError("CONFIGURE holds an out-of-range parameter")
        return cls(
            period, horizon, columns, lam, mu, bool(aware), kp, ki, kd, fn, u_min, u_max, r, dither,
            ddpc_dither, bool(auto), blend, recheck, max_gap, min_innovation, ridge, gate_max_age,
            prefilter_hz,
        )  # fmt: skip


# --- records -------------------------------------------------------------------------


class SampleRecord(NamedTuple):
    """One uplink sample on its way to the worker that owns the node."""

    node_id: int
    k: int
    t_edge_send_ns: int
    u: float
    y: float
    delay_ns: int  # the edge's last measured total delay, -1 if none yet
    t_recv_ns: int  # front clock at receipt (the cloud's t1)
    applied: tuple[float, ...] = ()  # u(k-1), u(k-2), ... as the edge applied them


class HistoryRow(NamedTuple):
    """One sample of a node's history, as the front keeps it."""

    k: int
    u: float
    y: float


class Configure(NamedTuple):
    """Create or rebuild a node's controller, optionally from its history."""

    node_id: int
    params: NodeParams
    mode: Mode  # the mode to resume in once the history fills the window
    history: tuple[HistoryRow, ...]


class SetReference(NamedTuple):
    node_id: int
    reference: float


class SetMode(NamedTuple):
    node_id: int
    mode: Mode


class Forget(NamedTuple):
    node_id: int


class Result(NamedTuple):
    """A worker's answer to one sample."""

    node_id: int
    k: int
    t_edge_send_ns: int
    t_recv_ns: int
    t_done_ns: int
    compute_ns: int  # this node's share of the step that computed it
    skipped: int  # samples of this node the worker dropped for newer ones since its last result
    collected: int  # samples in the node's DDPC window
    mode: Mode
    values: tuple[float, ...]


class Event(NamedTuple):
    """Something a node's controller did that the front logs or counts."""

    node_id: int
    k: int
    kind: EventKind
    mode: Mode
    value: float


Command = Configure | SetReference | SetMode | Forget
ToWorker = SampleRecord | Command
ToFront = Result | Event


def _mode(value: int) -> Mode:
    if value not in (Mode.PID, Mode.DDPC):
        raise IpcError(f"mode {value} is neither PID nor DDPC")
    return Mode(value)


# --- encoding ------------------------------------------------------------------------


def pack_sample(rec: SampleRecord) -> bytes:
    """The SAMPLE record (the hot path: one pack, no validation beyond struct's)."""
    *head, applied = rec
    n = len(applied)
    return _SAMPLE.pack(RecordType.SAMPLE, *head, n) + _APPLIED[n].pack(*applied)


def pack_command(cmd: Command) -> bytes:
    """A command record."""
    if isinstance(cmd, Configure):
        if len(cmd.history) > MAX_HISTORY:
            raise ValueError(f"history of {len(cmd.history)} rows exceeds {MAX_HISTORY}")
        parts = [
            _CONFIGURE_HEAD.pack(RecordType.CONFIGURE, cmd.node_id),
            cmd.params.pack(),
            _CONFIGURE_TAIL.pack(_mode(cmd.mode), len(cmd.history)),
        ]
        parts.extend(_HISTORY_ROW.pack(*row) for row in cmd.history)
        return b"".join(parts)
    if isinstance(cmd, SetReference):
        return _SET_REFERENCE.pack(RecordType.SET_REFERENCE, cmd.node_id, cmd.reference)
    if isinstance(cmd, SetMode):
        return _SET_MODE.pack(RecordType.SET_MODE, cmd.node_id, _mode(cmd.mode))
    return _FORGET.pack(RecordType.FORGET, cmd.node_id)


def pack_result(res: Result) -> bytes:
    """The RESULT record."""
    head = _RESULT_HEAD.pack(
        RecordType.RESULT,
        res.node_id,
        res.k,
        res.t_edge_send_ns,
        res.t_recv_ns,
        res.t_done_ns,
        min(res.compute_ns, 0xFFFF_FFFF),
        min(res.skipped, 0xFFFF_FFFF),
        min(res.collected, 0xFFFF_FFFF),
        res.mode,
        len(res.values),
    )
    return head + struct.pack(f"!{len(res.values)}d", *res.values)


def pack_event(ev: Event) -> bytes:
    """The EVENT record."""
    return _EVENT.pack(RecordType.EVENT, ev.node_id, ev.k, ev.kind, ev.mode, ev.value)


def batch(head: int, records: list[bytes]) -> bytes:
    """One batch: the u32 header (``seq`` or ``ack``) and the records."""
    return _U32.pack(head) + b"".join(records)


# --- decoding ------------------------------------------------------------------------


def _unpack(layout: struct.Struct, raw: bytes, offset: int) -> tuple[Any, ...]:
    if offset + layout.size > len(raw):
        raise IpcError(f"record truncated at byte {offset}")
    return layout.unpack_from(raw, offset)


def _head(raw: bytes) -> int:
    if len(raw) < _U32.size:
        raise IpcError("batch shorter than its header")
    (value,) = _U32.unpack_from(raw, 0)
    return int(value)


def decode_to_worker(raw: bytes) -> tuple[int, list[ToWorker]]:
    """Decode a front-to-worker batch into ``(seq, records)``.

    Raises
    ------
    IpcError
        On a truncated batch, an unknown type or an out-of-range field.
    """
    seq = _head(raw)
    out: list[ToWorker] = []
    pos = _U32.size
    end = len(raw)
    while pos < end:
        kind = raw[pos]
        if kind == RecordType.SAMPLE:
            _, node, k, t_send, u, y, delay, t_recv, n = _unpack(_SAMPLE, raw, pos)
            pos += _SAMPLE.size
            if n > APPLIED_HISTORY:
                raise IpcError(f"SAMPLE carries {n} applied inputs, at most {APPLIED_HISTORY}")
            applied = _unpack(_APPLIED[n], raw, pos)
            pos += _APPLIED[n].size
            out.append(SampleRecord(node, k, t_send, u, y, delay, t_recv, applied))
        elif kind == RecordType.CONFIGURE:
            _, node = _unpack(_CONFIGURE_HEAD, raw, pos)
            pos += _CONFIGURE_HEAD.size
            if pos + _PARAMS.size > end:
                raise IpcError("CONFIGURE truncated")
            params = NodeParams.unpack_from(raw, pos)
            pos += _PARAMS.size
            mode, count = _unpack(_CONFIGURE_TAIL, raw, pos)
            pos += _CONFIGURE_TAIL.size
            if count > MAX_HISTORY or pos + count * _HISTORY_ROW.size > end:
                raise IpcError("CONFIGURE history truncated")
            rows = tuple(
                HistoryRow._make(row)
                for row in _HISTORY_ROW.iter_unpack(raw[pos : pos + count * _HISTORY_ROW.size])
            )
            pos += count * _HISTORY_ROW.size
            out.append(Configure(node, params, _mode(mode), rows))
        elif kind == RecordType.SET_REFERENCE:
            _, node, r = _unpack(_SET_REFERENCE, raw, pos)
            if not math.isfinite(r):
                raise IpcError("SET_REFERENCE is not finite")
            out.append(SetReference(node, r))
            pos += _SET_REFERENCE.size
        elif kind == RecordType.SET_MODE:
            _, node, mode = _unpack(_SET_MODE, raw, pos)
            out.append(SetMode(node, _mode(mode)))
            pos += _SET_MODE.size
        elif kind == RecordType.FORGET:
            _, node = _unpack(_FORGET, raw, pos)
            out.append(Forget(node))
            pos += _FORGET.size
        else:
            raise IpcError(f"unknown record type {kind} at byte {pos}")
    return seq, out


def decode_to_front(raw: bytes) -> tuple[int, list[ToFront]]:
    """Decode a worker-to-front batch into ``(ack, records)``.

    Raises
    ------
    IpcError
        On a truncated batch, an unknown type or an out-of-range field.
    """
    ack = _head(raw)
    out: list[ToFront] = []
    pos = _U32.size
    end = len(raw)
    while pos < end:
        kind = raw[pos]
        if kind == RecordType.RESULT:
            (_, node, k, t_send, t_recv, t_done, compute, skipped, collected, mode, n) = _unpack(
                _RESULT_HEAD, raw, pos
            )
            pos += _RESULT_HEAD.size
            if not 1 <= n <= MAX_HORIZON or pos + 8 * n > end:
                raise IpcError("RESULT sequence truncated or too long")
            values = struct.unpack_from(f"!{n}d", raw, pos)
            pos += 8 * n
            out.append(
                Result(
                    node, k, t_send, t_recv, t_done, compute, skipped, collected, _mode(mode),
                    values,
                )
            )  # fmt: skip
        elif kind == RecordType.EVENT:
            _, node, k, ev_kind, mode, value = _unpack(_EVENT, raw, pos)
            if ev_kind not in EventKind._value2member_map_:
                raise IpcError(f"unknown event kind {ev_kind}")
            out.append(Event(node, k, EventKind(ev_kind), _mode(mode), value))
            pos += _EVENT.size
        else:
            raise IpcError(f"unknown record type {kind} at byte {pos}")
    return ack, out


# --- the front's outbox --------------------------------------------------------------


class Outbox:
    """The front's queue towards one worker: pending samples, ordered commands, credit.

    The front must never block on a worker's pipe (a slow worker would stall every node). So
    it starts a batch only while the bytes and batches the worker has not yet acknowledged
    stay under ``max_bytes`` and ``max_batches``, well inside the socket pair's buffer.
    Commands are limited to the room left; a batch's samples are not (every waiting one
    goes), so after a long stall one batch can exceed ``max_bytes``, bounded by
    ``max_per_node`` samples per node. Meanwhile samples wait here. Every sample is kept
    (the worker needs each one's data: the Hankel window must hold consecutive samples) but
    at most ``max_per_node`` per node: older ones could not even fit the node's window, so
    the oldest is dropped and counted (:attr:`dropped`). Which samples get an answer is the
    worker's choice (the newest per node). Commands keep their order and go before the
    samples of the same batch.

    Parameters
    ----------
    max_bytes
        Unacknowledged bytes allowed in the pipe.
    max_batches
        Unacknowledged batches allowed in the pipe (each costs kernel overhead).
    max_per_node
        Samples kept per node while there is no credit.
    max_commands
        Pending commands beyond which :meth:`command` refuses more.
    """

    def __init__(
        self,
        *,
        max_bytes: int = 96 * 1024,
        max_batches: int = 32,
        max_per_node: int = 256,
        max_commands: int = 65536,
    ) -> None:
        if min(max_bytes, max_batches, max_per_node, max_commands) < 1:
            raise ValueError("outbox limits must be positive")
        self._max_bytes = max_bytes
        self._max_batches = max_batches
        self._max_per_node = max_per_node
        self._max_commands = max_commands
        self._samples: dict[int, list[bytes]] = {}
        self._n_samples = 0
        self._commands: list[bytes] = []
        self._inflight: dict[int, int] = {}  # seq -> bytes, in seq order
        self._inflight_bytes = 0
        self._seq = 0
        #: Samples dropped because their node already had ``max_per_node`` waiting.
        self.dropped = 0

    @property
    def pending_samples(self) -> int:
        """Samples waiting."""
        return self._n_samples

    @property
    def pending_commands(self) -> int:
        """Commands waiting."""
        return len(self._commands)

    @property
    def inflight_bytes(self) -> int:
        """Bytes written but not yet acknowledged."""
        return self._inflight_bytes

    def sample(self, node_id: int, record: bytes) -> bool:
        """Queue a node's sample; False if the node's oldest waiting sample was dropped for it."""
        queue = self._samples.get(node_id)
        if queue is None:
            self._samples[node_id] = [record]
            self._n_samples += 1
            return True
        queue.append(record)
        if len(queue) > self._max_per_node:
            del queue[0]
            self.dropped += 1
            return False
        self._n_samples += 1
        return True

    def drop_samples(self, node_id: int) -> int:
        """Forget a node's waiting samples (its controller is being rebuilt); how many."""
        queue = self._samples.pop(node_id, None)
        n = 0 if queue is None else len(queue)
        self._n_samples -= n
        return n

    def command(self, record: bytes) -> None:
        """Queue a command.

        Raises
        ------
        OverflowError
            If ``max_commands`` are already pending.
        """
        if len(self._commands) >= self._max_commands:
            raise OverflowError(f"{self._max_commands} commands already pending for this worker")
        self._commands.append(record)

    def has_credit(self) -> bool:
        """Whether a batch may be written now."""
        return self._inflight_bytes < self._max_bytes and len(self._inflight) < self._max_batches

    def take(self) -> bytes | None:
        """The next batch to write, or None if nothing is pending or there is no credit.

        Commands come first, as many as fit the byte credit (at least one, so a
        command larger than the credit still goes when the pipe is empty); the
        samples follow once no command is left, so a node's CONFIGURE always
        precedes its samples.
        """
        if not (self._samples or self._commands) or not self.has_credit():
            return None
        room = self._max_bytes - self._inflight_bytes
        records: list[bytes] = []
        size = 0
        n_cmd = 0
        for cmd in self._commands:
            if records and size + len(cmd) > room:
                break
            records.append(cmd)
            size += len(cmd)
            n_cmd += 1
        del self._commands[:n_cmd]
        if not self._commands:
            for queue in self._samples.values():
                records.extend(queue)
            self._samples.clear()
            self._n_samples = 0
        self._seq = (self._seq + 1) & 0xFFFF_FFFF
        out = batch(self._seq, records)
        self._inflight[self._seq] = len(out)
        self._inflight_bytes += len(out)
        return out

    def ack(self, seq: int) -> None:
        """The worker has handled every batch up to ``seq``; their credit returns."""
        if seq not in self._inflight:
            return  # a duplicate, or an ack of a batch from before reset()
        for s in list(self._inflight):
            self._inflight_bytes -= self._inflight.pop(s)
            if s == seq:
                break

    def reset(self) -> int:
        """The worker died: forget everything in flight and pending; returns samples lost."""
        lost = self._n_samples
        self._samples.clear()
        self._n_samples = 0
        self._commands.clear()
        self._inflight.clear()
        self._inflight_bytes = 0
        return lost
