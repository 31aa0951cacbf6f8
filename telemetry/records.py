"""Typed telemetry records: what the cloud pool hands to :class:`telemetry.sink.TelemetrySink`.

The records are built on the control path, so this module imports only the
standard library and :mod:`common` (no Rerun, no numpy): a worker process can
build them without loading anything heavy, and they pickle cheaply if a pool
prefers to ship them to one telemetry process. The rare ones are frozen
dataclasses; :class:`ExchangeRecord`, one per node and sample, is a typed
``NamedTuple``: as immutable, but built four times faster (one tuple instead of
21 frozen-attribute stores) and turned into columns by the sink with one
``zip(*records)``.

Clocks and units
----------------
Every time is an ``int`` of nanoseconds. ``t_ns`` is the pool's clock (the
``time`` timeline; the sink subtracts its ``time_origin_ns``); ``t_edge_*`` are
the edge's monotonic clock; ``t_cloud_*`` the cloud's. Signals (``y``, ``r``,
``u``, ``u_f``) are in the plant's units (m, rad).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

from common.protocol import Control, Mode, Sample, Source


class ExchangeRecord(NamedTuple):
    """One sample of one node and the control sequence that answered it.

    A ``NamedTuple`` (see the module docstring): change a field with
    ``record._replace(field=value)``.

    Attributes
    ----------
    node_id
        The plant's node id.
    k
        Sample index (the ``k`` timeline).
    t_ns
        Pool clock when the sample arrived (the ``time`` timeline).
    y, r, u
        Measured output, reference, applied input of tick ``k``.
    mode
        Who controlled the plant at tick ``k``, as the edge reports it.
    source
        Where the edge's ``u(k)`` came from (fresh, continued, exhausted, none).
    u_f
        The predicted sequence sent down for this sample; empty if none was sent.
    t_edge_send_ns
        Edge clock when the sample left (``t0``, echoed in the control).
    t_cloud_recv_ns, t_cloud_send_ns
        Cloud clock when the sample arrived and when the answer left (``t1``,
        ``t2``); ``t_cloud_send_ns`` is ``None`` when nothing was sent.
    t_edge_recv_ns
        Edge clock when the answer arrived (``t3``), when the pool knows it.
        With all four stamps the sink splits the delay into uplink and downlink.
    compute_ns
        Worker time spent computing ``u_f`` (``None`` if not measured).
    delay_ns
        The edge's last measured total delay (``Sample.delay_us``), ``None`` if
        it has none yet. It is a new measurement when ``source`` is ``FRESH``.
    applied_index
        Element of the held sequence applied at tick ``k`` (``Sample.tau``),
        ``-1`` if none.
    losses
        The edge's cumulative count of ticks without a fresh sequence.
    jitter_ns
        This tick's lateness against its deadline on the edge.
    serial_rtt_ns
        The edge's last drive round trip, ``None`` if none yet.
    skipped
        The pool did not compute an answer for this sample (e.g. a newer one
        was already queued).
    late
        The answer was computed too late to be applied in full (``Control.late``).
    """

    node_id: int
    k: int
    t_ns: int
    y: float
    r: float
    u: float
    mode: Mode
    source: Source
    u_f: tuple[float, ...]
    t_edge_send_ns: int
    t_cloud_recv_ns: int
    t_cloud_send_ns: int | None = None
    t_edge_recv_ns: int | None = None
    compute_ns: int | None = None
    delay_ns: int | None = None
    applied_index: int = -1
    losses: int = 0
    jitter_ns: int = 0
    serial_rtt_ns: int | None = None
    skipped: bool = False
    late: bool = False

    @classmethod
    def from_messages(
        cls,
        node_id: int,
        sample: Sample,
        control: Control | None,
        *,
        t_ns: int,
        r: float,
        t_cloud_recv_ns: int,
        compute_ns: int | None = None,
        t_edge_recv_ns: int | None = None,
        skipped: bool = False,
    ) -> ExchangeRecord:
        """Build the record of one exchange from the wire messages.

        Parameters
        ----------
        node_id
            The node the sample came from.
        sample
            The uplink sample as decoded.
        control
            The answer sent down, or ``None`` if none was (``skipped`` or dropped).
        t_ns
            Pool clock for the ``time`` timeline (usually ``t_cloud_recv_ns``).
        r
            The reference the worker used for this sample.
        t_cloud_recv_ns
            Cloud clock when the sample arrived (needed even without a control).
        compute_ns
            Worker compute time, if measured.
        t_edge_recv_ns
            ``t3`` of this exchange, if known.
        skipped
            The worker skipped this sample.

        Returns
        -------
        ExchangeRecord
            The record, with the edge's microsecond figures converted to ns and
            its ``-1`` sentinels to ``None``.
        """
        # Positional: the pool builds one per sample, and keywords would double the cost.
        u_f: tuple[float, ...] = ()
        t_cloud_send_ns: int | None = None
        late = False
        if control is not None:
            u_f, t_cloud_send_ns, late = control.values, control.t_cloud_send_ns, control.late
        return cls(
            node_id,
            sample.k,
            t_ns,
            sample.y,
            r,
            sample.u,
            sample.mode,
            sample.source,
            u_f,
            sample.t_send_ns,
            t_cloud_recv_ns,
            t_cloud_send_ns,
            t_edge_recv_ns,
            compute_ns,
            sample.delay_us * 1000 if sample.delay_us >= 0 else None,
            sample.tau,
            sample.losses,
            sample.jitter_us * 1000,
            sample.serial_rtt_us * 1000 if sample.serial_rtt_us >= 0 else None,
            skipped,
            late,
        )


@dataclass(frozen=True, slots=True)
class ModeSwitch:
    """The pool switched a node's controller (e.g. PID to DDPC once 2N+j samples exist).

    Attributes
    ----------
    node_id, k, t_ns
        Node, sample index and pool time of the switch.
    old, new
        The modes before and after.
    reason
        Short human-readable cause ("2N+j samples collected", "worker restarted").
    """

    node_id: int
    k: int
    t_ns: int
    old: Mode
    new: Mode
    reason: str = ""


class BindKind(enum.Enum):
    """What happened to a node's bind (the NAT-mapped tuple it is reached at)."""

    CREATED = "created"
    RENEWED = "renewed"
    MOVED = "moved"  # rebound to a new mapped tuple; the controller stays
    EXPIRED = "expired"


@dataclass(frozen=True, slots=True)
class BindEvent:
    """A bind-table event of one node, logged on the ``time`` timeline only.

    Attributes
    ----------
    node_id, t_ns
        Node and pool time of the event.
    kind
        Created, renewed, moved or expired.
    internal
        The edge's own (pre-NAT) tuple, as ``str(NetTuple)``.
    mapped
        The mapped tuple the cloud sees (the new one for ``MOVED``).
    previous
        The mapped tuple before a ``MOVED``; ``None`` otherwise.
    """

    node_id: int
    t_ns: int
    kind: BindKind
    internal: str
    mapped: str
    previous: str | None = None


@dataclass(frozen=True, slots=True)
class PoolStats:
    """Pool-wide counters at one moment (cumulative unless the name says otherwise).

    Attributes
    ----------
    t_ns
        Pool time of the snapshot.
    nodes_served
        Nodes currently bound and controlled (a level, not a count).
    packets_in, packets_out
        Datagrams received and sent by the front.
    drops
        Dropped datagrams by reason (:class:`common.protocol.DropReason` values
        and any pool-level reasons).
    worker_restarts
        Workers restarted by the supervisor.
    worker_load
        Per worker index, the fraction of the last interval it spent computing
        (0..1, a level).
    """

    t_ns: int
    nodes_served: int
    packets_in: int
    packets_out: int
    drops: Mapping[str, int]
    worker_restarts: int
    worker_load: Mapping[int, float]


#: Everything :meth:`telemetry.sink.TelemetrySink.submit` accepts.
Record = ExchangeRecord | ModeSwitch | BindEvent | PoolStats
