"""The pool's UDP front: one socket, the bind table, routing to workers, replies out.

:class:`FrontCore` is the front's logic, sans-I/O (bytes and ``now_ns`` in,
datagrams and worker batches out); :class:`Front` is the asyncio shell around it
(uvloop when importable): one UDP socket, the worker pipes through the
:class:`~cloud_pool.supervisor.Supervisor`, timers, telemetry and the operator API.

Path of one sample::

    datagram ──▶ PoolSocket: the kernel's arrival stamp is t_recv (cloud_pool/udp.py)
             ──▶ CloudEndpoint.receive (structure, rate limit, HMAC, replay, bind)
             ──▶ SampleReceived: history.append, Outbox[worker of node].sample
    flush    ──▶ one batch per worker and loop iteration (credit permitting)
    worker   ──▶ RESULT (node, k, mode, values, t_recv, t_done)
             ──▶ Control(k, t0 echo, t1 = t_recv, t2 = now, late) sealed by the
                 endpoint, sent from the same socket to the node's *current*
                 mapped tuple, so the NAT's mapping passes it and a rebinding
                 that happened meanwhile is followed.

Late: a sequence is *late* when the cloud held its sample for more than one
sample period, ``t2 - t1 > Ts``. Its first element is for tick ``k + 1``, which
starts ``Ts`` after the edge sent sample ``k``, so even over a zero-delay network
that element arrives after its tick: the sequence cannot be applied in full. It is
still sent (the later elements are useful to an edge walking along it), flagged
``late`` in the CONTROL and counted.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from cloud_pool.control_api import ReloadPlan, plan_reload
from cloud_pool.fleet import group_key
from cloud_pool.ipc import (
    Configure,
    Event,
    EventKind,
    Forget,
    IpcError,
    NodeParams,
    Outbox,
    Result,
    SampleRecord,
    SetMode,
    SetReference,
    decode_to_front,
    pack_command,
    pack_sample,
)
from cloud_pool.pool import Assignment
from cloud_pool.round_trip import HorizonSizer
from cloud_pool.supervisor import History, Supervisor
from cloud_pool.udp import PoolSocket
from common.bind import (
    BindCreated,
    BindEvicted,
    BindExpired,
    BindMoved,
    BindRenewed,
    CloudEndpoint,
    GoodbyeReceived,
    HelloReceived,
    RebindRequired,
    SampleReceived,
    SourceLimiter,
)
from common.config import CloudConfig, NodeConfig
from common.epoch import advance_epoch_file
from common.errors import DpccsError
from common.protocol import (
    MAX_HORIZON,
    Control,
    Goodbye,
    Mode,
    NetTuple,
    PolicyCode,
    RejectReason,
    Sample,
)
from telemetry.records import BindEvent, BindKind, ExchangeRecord, ModeSwitch, PoolStats

if TYPE_CHECKING:
    from telemetry.sink import TelemetrySink

log = logging.getLogger(__name__)

#: Socket buffer asked for on the UDP socket: 1000 nodes' bursts at 50 Hz fit easily.
UDP_BUFFER = 4 << 20
#: Samples per node kept for telemetry until their answer comes (older ones: skipped).
TELEMETRY_PENDING = 64
#: Period of the housekeeping timer (bind expiry, data retention, pool statistics).
HOUSEKEEPING_S = 0.25
#: Period of pool statistics records in telemetry.
POOL_STATS_S = 1.0

Datagram = tuple[bytes, NetTuple]


class CommandError(DpccsError, ValueError):
    """An operator command that cannot be carried out (the message says why)."""


@dataclasses.dataclass(slots=True)
class NodeStats:
    """What the front counts per node (``dpccs-ctl status``)."""

    samples: int = 0  # authenticated samples received
    answered: int = 0  # control sequences sent
    skipped: int = 0  # samples the worker pushed as data but did not answer
    dropped: int = 0  # samples the front dropped: a window's worth already waiting
    unrouted: int = 0  # samples that arrived while their worker was dead (history only)
    late: int = 0  # sequences sent late (t2 - t1 > Ts)
    unsent: int = 0  # answers with no live bind to send them to
    stale: int = 0  # answers older than one already sent
    last_k: int = -1
    last_sample_ns: int | None = None
    edge_delay_us: int = -1  # the edge's last measured total delay
    edge_losses: int = 0  # the edge's cumulative ticks without a fresh sequence
    edge_mode: Mode = Mode.HOLD
    edge_y: float | None = None  # the edge's last measured output (status display)
    cloud_ns: int | None = None  # last t2 - t1
    compute_ns: int | None = None  # last worker compute share
    collected: int = 0  # samples in the worker's DDPC window
    switches: int = 0
    guard_entries: int = 0  # the edge's safety guard overrode the cloud (docs/edge.md)
    guard_ticks: int = 0  # samples the edge sent in mode GUARD
    restores: int = 0
    gaps_filled: int = 0
    gap_restarts: int = 0  # long gaps that restarted the bootstrap
    gap_resumes: int = 0  # long gaps in DDPC: resumed on the kept predictor
    horizon_changes: int = 0  # the delay-sized horizon rebuilt the node
    policy_rejects: int = 0  # HELLOs refused: delay-aware here, the edge not ALIGNED
    failures: int = 0
    excitation_low: int = 0


def extra_rows_allowed(config: NodeConfig) -> int:
    """Most rows the delay-sized horizon may add: the node's key, ``columns / 3``, the datagram."""
    room = min(config.columns // 3, MAX_HORIZON) - config.horizon
    return max(0, min(config.delay_horizon_max_extra, room))


def horizon_sizer(config: NodeConfig) -> HorizonSizer | None:
    """The node's :class:`HorizonSizer`, None unless it is delay-aware with ``delay_horizon``."""
    if not (config.delay_aware and config.delay_horizon):
        return None
    return HorizonSizer(config.horizon, config.sample_period_ns, extra_rows_allowed(config))


class NodeState:
    """One configured node as the front sees it.

    ``config`` is the operator's (``horizon`` is ``N_design``); ``params`` what the worker
    runs, its horizon grown by the :class:`HorizonSizer` of a delay-aware node.
    """

    __slots__ = (
        "answered_k",
        "auto",
        "config",
        "edge_policy",
        "forgotten",
        "history",
        "mode",
        "node_id",
        "params",
        "period_ns",
        "sizer",
        "stats",
        "worker",
    )

    def __init__(self, config: NodeConfig, worker: int) -> None:
        self.node_id = config.id
        self.config = config
        self.worker = worker
        self.auto = True
        self.sizer = horizon_sizer(config)
        self.params = self._effective()
        self.period_ns = self.params.sample_period_ns
        self.history = History(self._history_size())
        self.mode = Mode.PID  # as the worker last reported it
        self.stats = NodeStats()
        self.answered_k = -1
        self.forgotten = False
        #: The compensator policy of the edge's last HELLO (None: not heard yet).
        self.edge_policy: PolicyCode | None = None

    def _effective(self) -> NodeParams:
        params = NodeParams.from_config(self.config, auto_switch=self.auto)
        if self.sizer is None or not self.sizer.extra:
            return params
        return dataclasses.replace(params, horizon=self.sizer.horizon)

    def _history_size(self) -> int:
        # Room for the largest horizon the sizer may choose: a node grown while in DDPC
        # is rebuilt from a full window and goes on in DDPC.
        extra = 0 if self.sizer is None else self.sizer.max_extra
        return self.params.window + 2 * (self.config.horizon + extra - self.params.horizon)

    def reconfigure(self, config: NodeConfig) -> None:
        old, self.config = self.config, config
        if self.sizer is None or (old.horizon, old.sample_period_ns, extra_rows_allowed(old)) != (
            config.horizon, config.sample_period_ns, extra_rows_allowed(config)
        ) or not (config.delay_aware and config.delay_horizon):  # fmt: skip
            self.sizer = horizon_sizer(config)
        self.params = self._effective()
        self.period_ns = self.params.sample_period_ns
        size = self._history_size()
        if self.history.size != size:
            self.history.resize(size)

    def horizon_reason(self) -> str:
        """Why the node's horizon is what it is (``dpccs-ctl status``)."""
        if self.sizer is not None:
            return self.sizer.reason
        if self.config.delay_aware:
            return "design horizon: delay_horizon is off"
        return "design horizon: not delay-aware"

    def configure_command(self) -> Configure:
        """Rebuild this node on its worker from the front's copy of its data."""
        params = dataclasses.replace(self.params, auto_switch=self.auto)
        return Configure(self.node_id, params, self.mode, self.history.rows())


class TelemetryTap:
    """The front's exchanges as telemetry records, with all four stamps when the edge tells.

    A sample's record is complete once its answer is known: the CONTROL sent
    (``t2``), or that the worker answered a newer sample instead (``skipped``).
    The edge's own receive time ``t3`` comes later, in a following sample
    (``answered_k`` names the exchange its ``delay_us`` was measured on:
    ``t3 = t0 + delay``), so answered records wait for it, a few per node at
    most, and the uplink/downlink split can be drawn.

    A node's records are submitted in ``k`` order: complete records queue behind
    any that still wait for their ``t3``. The sink logs mode, source and losses
    where they change from one record to the next, so a record submitted after
    a newer one (in a later batch) would draw those lanes wrong.

    Parameters
    ----------
    sink
        Where the records go (``submit`` never blocks).
    """

    def __init__(self, sink: TelemetrySink) -> None:
        self._sink = sink
        self._pending: dict[int, OrderedDict[int, tuple[Sample, int, float]]] = {}
        # Per node, records in k order not submitted yet: answered ones waiting for
        # their t3, and complete ones queued behind those.
        self._answered: dict[int, OrderedDict[int, ExchangeRecord]] = {}

    def sample(self, node_id: int, sample: Sample, t_recv_ns: int, reference: float) -> None:
        """A sample arrived (``reference`` is the one its answer is computed for)."""
        answered = self._answered.get(node_id)
        if answered and sample.answered_k >= 0:
            while answered and next(iter(answered)) <= sample.answered_k:
                k, rec = answered.popitem(last=False)
                sent = rec.t_cloud_send_ns is not None
                if k == sample.answered_k and sample.delay_us >= 0 and sent:
                    t3 = rec.t_edge_send_ns + sample.delay_us * 1000
                    rec = rec._replace(t_edge_recv_ns=t3)
                self._sink.submit(rec)
        pending = self._pending.setdefault(node_id, OrderedDict())
        pending[sample.k] = (sample, t_recv_ns, reference)
        if len(pending) > TELEMETRY_PENDING:
            _, (old, t_recv, r) = pending.popitem(last=False)
            self._emit(node_id, self._record(node_id, old, None, t_recv, r, None, skipped=True))

    def answer(self, node_id: int, k: int, control: Control | None, compute_ns: int) -> None:
        """The worker answered sample ``k`` (``control`` is None if nothing could be sent)."""
        pending = self._pending.get(node_id)
        if not pending:
            return
        while pending and next(iter(pending)) <= k:
            kk, (sample, t_recv, r) = pending.popitem(last=False)
            if kk < k:
                skipped = self._record(node_id, sample, None, t_recv, r, None, skipped=True)
                self._emit(node_id, skipped)
                continue
            rec = self._record(node_id, sample, control, t_recv, r, compute_ns)
            if control is None:
                self._emit(node_id, rec)
            else:
                self._wait(node_id, rec)

    def _emit(self, node_id: int, rec: ExchangeRecord) -> None:
        """Submit a complete record now, or behind the node's records still waiting."""
        if self._answered.get(node_id):
            self._wait(node_id, rec)
        else:
            self._sink.submit(rec)

    def _wait(self, node_id: int, rec: ExchangeRecord) -> None:
        answered = self._answered.setdefault(node_id, OrderedDict())
        answered[rec.k] = rec
        if len(answered) > TELEMETRY_PENDING:
            self._sink.submit(answered.popitem(last=False)[1])

    def flush(self) -> None:
        """Submit whatever still waits (shutdown), unanswered samples included."""
        for node_id in dict.fromkeys([*self._answered, *self._pending]):
            for rec in self._answered.get(node_id, {}).values():
                self._sink.submit(rec)
            # Samples whose answer had not come yet (newer than any answered one):
            # recorded without an answer rather than lost.
            for sample, t_recv, r in self._pending.get(node_id, {}).values():
                self._sink.submit(self._record(node_id, sample, None, t_recv, r, None))
        self._answered.clear()
        self._pending.clear()

    @staticmethod
    def _record(
        node_id: int,
        sample: Sample,
        control: Control | None,
        t_recv_ns: int,
        reference: float,
        compute_ns: int | None,
        *,
        skipped: bool = False,
    ) -> ExchangeRecord:
        return ExchangeRecord.from_messages(
            node_id,
            sample,
            control,
            t_ns=t_recv_ns,
            r=reference,
            t_cloud_recv_ns=t_recv_ns,
            compute_ns=compute_ns,
            skipped=skipped,
        )


class FrontCore:
    """The front's state machine.

    Parameters
    ----------
    config
        The pool's configuration (nodes, bind table, limits).
    workers
        Worker processes the nodes are spread over.
    counter_epoch
        Downlink counter epoch (:mod:`common.epoch`): it must grow across restarts
        of the pool or the edges would drop the new counters as replays.
    telemetry
        Where records go, or None.
    """

    def __init__(
        self,
        config: CloudConfig,
        *,
        workers: int,
        counter_epoch: int,
        telemetry: TelemetrySink | None = None,
    ) -> None:
        self.config = config
        b = config.bind
        self.endpoint = CloudEndpoint(
            {n.key_id: (n.id, n.key_file.secret) for n in config.nodes},
            counter_epoch=counter_epoch,
            lifetime_s=b.lifetime_s,
            max_binds=b.max_binds,
            limiter=SourceLimiter(rate=b.unauth_rate_per_s, burst=b.unauth_burst),
        )
        self.assignment = Assignment(
            {n.id: group_key(NodeParams.from_config(n)) for n in config.nodes}, workers
        )
        self.nodes = {n.id: NodeState(n, self.assignment.worker_of(n.id)) for n in config.nodes}
        # A node's waiting samples beyond its window could not even fit the window.
        self._max_per_node = max(node.params.window for node in self.nodes.values())
        self.outboxes = [Outbox(max_per_node=self._max_per_node) for _ in range(workers)]
        self._dropped_before = 0  # drops counted by outboxes since replaced
        self.alive = [False] * workers
        self.draining = False
        self.telemetry = telemetry
        self.tap = None if telemetry is None else TelemetryTap(telemetry)
        self._dirty: set[int] = set()
        self._next_stats_ns = 0
        self._stats_from_ns = 0
        self._busy_ns = [0] * workers  # compute time reported by each worker since the last stats
        #: Answer batches received per worker (one per worker cycle) and the results they held.
        self.worker_cycles = [0] * workers
        self.worker_results = [0] * workers
        #: Datagrams received and sent.
        self.packets_in = 0
        self.packets_out = 0
        #: Worker records about nodes the front does not know (a worker bug).
        self.unknown_records = 0
        #: Answers whose CONTROL could not be sealed (non-finite values: a worker bug).
        self.bad_answers = 0
        #: Datagrams the kernel dropped before the front read them (the socket's
        #: receive buffer full), as the socket last reported; the shell sets it.
        self.kernel_drops = 0

    # --- workers ---------------------------------------------------------------------

    def set_credit(self, worker: int, send_buffer: int) -> None:
        """Size a worker's outbox credit from its pipe's send buffer (a quarter of it).

        A quarter leaves room for the kernel's per-write overhead, which a Unix
        socket charges to the same buffer. Call before :meth:`worker_started`.
        """
        limit = max(16 * 1024, min(send_buffer // 4, 1 << 20))
        self._dropped_before += self.outboxes[worker].dropped
        self.outboxes[worker] = Outbox(max_bytes=limit, max_per_node=self._max_per_node)

    def worker_started(self, worker: int) -> None:
        """A (re)started worker: configure its nodes from the front's copies."""
        self.alive[worker] = True
        outbox = self.outboxes[worker]
        for node_id in self.assignment.nodes_of(worker):
            outbox.command(pack_command(self.nodes[node_id].configure_command()))
        self._dirty.add(worker)

    def worker_died(self, worker: int) -> int:
        """A worker is gone: drop what was queued for it; returns the samples lost."""
        self.alive[worker] = False
        return self.outboxes[worker].reset()

    @property
    def has_pending(self) -> bool:
        """Whether :meth:`flush` has batches to hand out."""
        return bool(self._dirty)

    def flush(self) -> list[tuple[int, bytes]]:
        """Batches to write now, per worker (credit permitting)."""
        out: list[tuple[int, bytes]] = []
        for worker in self._dirty:
            if not self.alive[worker]:
                continue
            outbox = self.outboxes[worker]
            while (data := outbox.take()) is not None:
                out.append((worker, data))
        self._dirty.clear()
        return out

    # --- the network ---------------------------------------------------------------

    def receive(self, datagram: bytes, source: NetTuple, now_ns: int) -> list[Datagram]:
        """One datagram from ``source``; the datagrams to send in reply right away."""
        self.packets_in += 1
        events = self.endpoint.receive(datagram, source, now_ns / 1e9)
        if len(events) == 1 and type(events[0]) is SampleReceived:
            self._sample(events[0], now_ns)  # the hot path: nothing to send yet
            return []
        out: list[Datagram] = []
        created: set[int] = set()
        moved: set[int] = set()
        hellos: set[int] = set()
        for ev in events:
            t = type(ev)
            if t is SampleReceived:
                assert isinstance(ev, SampleReceived)
                self._sample(ev, now_ns)
            elif t is HelloReceived:
                assert isinstance(ev, HelloReceived)
                hellos.add(ev.node_id)
                out += self._hello(ev, now_ns, ev.node_id in created)
            elif t is RebindRequired:
                assert isinstance(ev, RebindRequired)
                out.append((self.endpoint.reject(ev.node_id, RejectReason.UNKNOWN_NODE), ev.source))
            elif t is BindCreated:
                assert isinstance(ev, BindCreated)
                created.add(ev.node_id)
                self._bind_event(ev.node_id, now_ns, BindKind.CREATED, ev.internal, ev.mapped)
            elif t is BindMoved:
                assert isinstance(ev, BindMoved)
                info = self.endpoint.table.get(ev.node_id)
                internal = info.internal if info is not None else ev.new
                self._bind_event(ev.node_id, now_ns, BindKind.MOVED, internal, ev.new, ev.old)
                moved.add(ev.node_id)
            elif t is BindRenewed:
                assert isinstance(ev, BindRenewed)
                self._bind_event(ev.node_id, now_ns, BindKind.RENEWED, ev.internal, ev.mapped)
            elif t is BindExpired or t is BindEvicted:
                assert isinstance(ev, BindExpired | BindEvicted)
                self._bind_event(ev.node_id, now_ns, BindKind.EXPIRED, ev.mapped, ev.mapped)
            elif t is GoodbyeReceived:
                assert isinstance(ev, GoodbyeReceived)
                log.info("node %d said goodbye (reason %d)", ev.node_id, ev.reason)
        # Tell a node whose NAT mapping moved what we see now (as STUN does), so
        # its mapped tuple is right before its next HELLO, up to 60 s later.
        for node_id in moved - hellos:
            reply = self._bind_reply(node_id, now_ns)
            if reply is not None:
                out.append(reply)
        self.packets_out += len(out)
        return out

    def _hello(self, ev: HelloReceived, now_ns: int, created: bool) -> list[Datagram]:
        node = self.nodes[ev.node_id]
        node.edge_policy = ev.hello.policy
        if node.config.delay_aware and ev.hello.policy is not PolicyCode.ALIGNED:
            return [self._refuse_policy(node, ev)]
        if created and self.draining:
            # Draining: bound nodes stay served, none is added.
            self.endpoint.table.remove(ev.node_id)
            return [(self.endpoint.reject(ev.node_id, RejectReason.DRAINING), ev.source)]
        reply = self._bind_reply(ev.node_id, now_ns)
        return [] if reply is None else [reply]

    def _refuse_policy(self, node: NodeState, ev: HelloReceived) -> Datagram:
        """Delay-aware DDPC pins inputs the edge applies only under ALIGNED: no bind, a REJECT."""
        self.endpoint.table.remove(node.node_id)
        st = node.stats
        st.policy_rejects += 1
        if st.policy_rejects <= 3 or st.policy_rejects % 100 == 0:
            log.warning(
                "node %d: refused (POLICY_MISMATCH, #%d): delay_aware = true here, but its edge "
                "runs compensator policy %s; delay-aware DDPC needs \"aligned\" at the edge "
                "(or set delay_aware = false for this node)",
                node.node_id, st.policy_rejects, ev.hello.policy.name.lower(),
            )  # fmt: skip
        return (self.endpoint.reject(node.node_id, RejectReason.POLICY_MISMATCH), ev.source)

    def _bind_reply(self, node_id: int, now_ns: int) -> Datagram | None:
        node = self.nodes[node_id]
        return self.endpoint.reply_bind(
            node_id,
            now_ns / 1e9,
            horizon=node.params.horizon,
            columns=node.params.columns,
            sample_period_us=node.period_ns // 1000,
            lam=node.params.lam,
        )

    def _sample(self, ev: SampleReceived, now_ns: int) -> None:
        node = self.nodes[ev.node_id]
        s = ev.packet.message
        assert type(s) is Sample
        sizer = node.sizer
        if (
            sizer is not None
            and s.delay_us >= 0
            and sizer.observe(s.delay_us * 1000, now_ns) is not None
        ):
            # Before this sample enters the history: the rebuilt node answers it.
            self._resize_horizon(node)
        node.history.append(s.k, s.u, s.y)
        node.forgotten = False
        st = node.stats
        st.samples += 1
        st.last_k = s.k
        st.last_sample_ns = now_ns
        st.edge_delay_us = s.delay_us
        st.edge_losses = s.losses
        if (s.mode is Mode.GUARD) != (st.edge_mode is Mode.GUARD):
            self._guard_switch(node, s, now_ns)
        st.guard_ticks += s.mode is Mode.GUARD
        st.edge_mode = s.mode
        st.edge_y = s.y
        if self.tap is not None:
            self.tap.sample(ev.node_id, s, now_ns, node.params.reference)
        worker = node.worker
        if not self.alive[worker]:
            st.unrouted += 1  # the history has it; the restarted worker gets it from there
            return
        delay_ns = s.delay_us * 1000 if s.delay_us >= 0 else -1
        record = SampleRecord(ev.node_id, s.k, s.t_send_ns, s.u, s.y, delay_ns, now_ns, s.applied)
        if not self.outboxes[worker].sample(ev.node_id, pack_sample(record)):
            st.dropped += 1
        self._dirty.add(worker)

    def _resize_horizon(self, node: NodeState) -> None:
        """The node's delay-sized horizon changed: its worker rebuilds it from the history."""
        node.reconfigure(node.config)
        node.stats.horizon_changes += 1
        log.info("node %d: horizon N = %d (%s)", node.node_id, node.params.horizon,
                 node.horizon_reason())  # fmt: skip
        if self.alive[node.worker]:
            self.outboxes[node.worker].drop_samples(node.node_id)
        self._command(node, pack_command(node.configure_command()))

    def _guard_switch(self, node: NodeState, s: Sample, now_ns: int) -> None:
        """The edge's guard took the plant from the cloud's sequences, or gave it back."""
        st = node.stats
        if s.mode is Mode.GUARD:
            st.guard_entries += 1
            reason = "edge safety guard: the ball could not be stopped under the cloud's sequence"
            if st.guard_entries <= 5 or st.guard_entries % 100 == 0:
                log.warning("node %d: edge guard took over at k=%d (%s before; #%d)",
                            node.node_id, s.k, st.edge_mode.name, st.guard_entries)  # fmt: skip
        else:
            reason = "edge safety guard handed back"
        if self.telemetry is not None:
            self.telemetry.submit(
                ModeSwitch(node.node_id, s.k, now_ns, st.edge_mode, s.mode, reason)
            )

    def on_worker_batch(self, worker: int, raw: bytes, now_ns: int) -> list[Datagram]:
        """A batch from a worker; the CONTROL datagrams to send.

        Raises
        ------
        cloud_pool.ipc.IpcError
            If the batch does not decode (the caller kills that worker).
        """
        ack, records = decode_to_front(raw)
        self.outboxes[worker].ack(ack)
        self._dirty.add(worker)
        out: list[Datagram] = []
        results = 0
        for rec in records:
            node = self.nodes.get(rec.node_id)
            if node is None:
                self.unknown_records += 1
                continue
            if type(rec) is Result:
                results += 1
                sent = self._answer(node, rec, now_ns)
                if sent is not None:
                    out.append(sent)
            else:
                assert isinstance(rec, Event)
                self._event(node, rec, now_ns)
        self.worker_cycles[worker] += 1
        self.worker_results[worker] += results
        self.packets_out += len(out)
        return out

    def _answer(self, node: NodeState, rec: Result, now_ns: int) -> Datagram | None:
        st = node.stats
        node.mode = rec.mode
        st.collected = rec.collected
        st.skipped += rec.skipped
        st.compute_ns = rec.compute_ns
        if rec.k <= node.answered_k:
            st.stale += 1  # answered already (a restarted worker's first answers)
            return None
        node.answered_k = rec.k
        late = now_ns - rec.t_recv_ns > node.period_ns
        control = Control(
            rec.k,
            rec.t_edge_send_ns,
            rec.t_recv_ns,
            now_ns,
            rec.mode,
            late,
            node.params.reference,
            rec.values,
        )
        try:
            sent = self.endpoint.send(node.node_id, control, now_ns / 1e9)
        except ValueError:
            self.bad_answers += 1
            return None
        self._busy_ns[node.worker] += rec.compute_ns
        if self.tap is not None:
            sent_control = control if sent is not None else None
            self.tap.answer(node.node_id, rec.k, sent_control, rec.compute_ns)
        if sent is None:
            st.unsent += 1
            return None
        st.answered += 1
        st.late += late
        st.cloud_ns = now_ns - rec.t_recv_ns
        return sent

    def _event(self, node: NodeState, ev: Event, now_ns: int) -> None:
        st = node.stats
        kind = ev.kind
        if kind in (EventKind.SWITCHED_AUTO, EventKind.SWITCHED_MANUAL):
            st.switches += 1
            old = node.mode
            node.mode = ev.mode
            log.info("node %d: %s -> %s at k=%d (%s)", node.node_id, old.name, ev.mode.name,
                     ev.k, kind.name.lower())  # fmt: skip
            if self.telemetry is not None:
                reason = "2N+j samples collected" if kind is EventKind.SWITCHED_AUTO else "operator"
                self.telemetry.submit(ModeSwitch(node.node_id, ev.k, now_ns, old, ev.mode, reason))
        elif kind is EventKind.RESTORED:
            st.restores += 1
            node.mode = ev.mode
        elif kind is EventKind.GAP_FILLED:
            st.gaps_filled += 1
        elif kind in (EventKind.GAP_RESTART, EventKind.GAP_RESUME):
            st.gap_restarts += kind is EventKind.GAP_RESTART
            st.gap_resumes += kind is EventKind.GAP_RESUME
            node.mode = Mode.PID
        elif kind is EventKind.RESUMED:
            node.mode = Mode.DDPC
        elif kind is EventKind.FAILED:
            st.failures += 1
            node.mode = Mode.PID
            log.warning("node %d: DDPC numerics failed at k=%d; bootstrap restarted",
                        node.node_id, ev.k)  # fmt: skip
        elif kind is EventKind.EXCITATION_LOW:
            st.excitation_low += 1
        elif kind is EventKind.UNKNOWN_NODE:
            self.unknown_records += 1

    # --- telemetry -----------------------------------------------------------------

    def _bind_event(
        self,
        node_id: int,
        now_ns: int,
        kind: BindKind,
        internal: NetTuple,
        mapped: NetTuple,
        previous: NetTuple | None = None,
    ) -> None:
        if kind is not BindKind.RENEWED:
            log.info("node %d: bind %s at %s", node_id, kind.value, mapped)
        if self.telemetry is not None:
            prev = None if previous is None else str(previous)
            self.telemetry.submit(
                BindEvent(node_id, now_ns, kind, str(internal), str(mapped), prev)
            )

    # --- timers --------------------------------------------------------------------

    def poll(self, now_ns: int, worker_restarts: int = 0) -> None:
        """Housekeeping: expire binds, forget data past retention, pool statistics."""
        for ev in self.endpoint.poll(now_ns / 1e9):
            if isinstance(ev, BindExpired):
                self._bind_event(ev.node_id, now_ns, BindKind.EXPIRED, ev.mapped, ev.mapped)
        retention_ns = int(self.config.pool.silent_node_retention_s * 1e9)
        for node in self.nodes.values():
            last = node.stats.last_sample_ns
            if node.forgotten or last is None or now_ns - last < retention_ns:
                continue
            if node.node_id in self.endpoint.table:
                continue  # still bound (keepalives): not silent
            node.forgotten = True
            node.history.clear()
            node.mode = Mode.PID
            node.answered_k = -1
            log.info("node %d: silent for %.0f s, its DDPC data are dropped", node.node_id,
                     (now_ns - last) / 1e9)  # fmt: skip
            if self.alive[node.worker]:
                self.outboxes[node.worker].command(pack_command(Forget(node.node_id)))
                self._dirty.add(node.worker)
        if self.telemetry is not None and now_ns >= self._next_stats_ns:
            span = max(1, now_ns - self._stats_from_ns)
            load = {w: round(min(1.0, busy / span), 4) for w, busy in enumerate(self._busy_ns)}
            self._busy_ns = [0] * len(self._busy_ns)
            self._stats_from_ns = now_ns
            self._next_stats_ns = now_ns + int(POOL_STATS_S * 1e9)
            self.telemetry.submit(
                PoolStats(
                    t_ns=now_ns,
                    nodes_served=len(self.endpoint.table),
                    packets_in=self.packets_in,
                    packets_out=self.packets_out,
                    drops={reason: n for reason, n in self._drops().items() if n},
                    worker_restarts=worker_restarts,
                    worker_load=load,
                )
            )

    def _drops(self) -> dict[str, int]:
        """Dropped datagrams by reason: the endpoint's, and the kernel's (``kernel_overflow``)."""
        drops = {r.value: n for r, n in self.endpoint.drops.items()}
        drops["kernel_overflow"] = self.kernel_drops
        return drops

    def goodbyes(self, now_ns: int) -> list[Datagram]:
        """A GOODBYE to every bound node (shutdown)."""
        out: list[Datagram] = []
        for node_id in self.nodes:
            sent = self.endpoint.send(node_id, Goodbye(0), now_ns / 1e9)
            if sent is not None:
                out.append(sent)
        self.packets_out += len(out)
        return out

    # --- operator ------------------------------------------------------------------

    def node(self, node_id: object) -> NodeState:
        """The node with this id.

        Raises
        ------
        CommandError
            Not an integer, or no such node.
        """
        if isinstance(node_id, bool) or not isinstance(node_id, int):
            raise CommandError(f"node must be an integer id, got {node_id!r}")
        node = self.nodes.get(node_id)
        if node is None:
            known = ", ".join(str(n) for n in sorted(self.nodes))
            raise CommandError(f"no node {node_id}; configured nodes: {known}")
        return node

    def _command(self, node: NodeState, record: bytes) -> None:
        if self.alive[node.worker]:
            self.outboxes[node.worker].command(record)
            self._dirty.add(node.worker)
        # A dead worker's restart configures the node from the front's state anyway.

    def set_reference(self, node_id: object, value: object) -> float:
        """Change a node's reference; returns the value in use.

        Raises
        ------
        CommandError
            No such node.
        ConfigError
            ``value`` is not one the config file accepts for ``reference_m``.
        """
        node = self.node(node_id)
        node.reconfigure(node.config.with_changes({"reference_m": value}, origin="set-reference"))
        r = node.config.reference_m
        self._command(node, pack_command(SetReference(node.node_id, r)))
        return r

    def set_mode(self, node_id: object, mode: object) -> str:
        """``pid``: hold the node in PID; ``ddpc``: switch to DDPC as soon as it is ready."""
        node = self.node(node_id)
        if mode not in ("pid", "ddpc"):
            raise CommandError(f"mode must be 'pid' or 'ddpc', got {mode!r}")
        node.auto = mode == "ddpc"
        node.params = dataclasses.replace(node.params, auto_switch=node.auto)
        self._command(
            node, pack_command(SetMode(node.node_id, Mode.DDPC if node.auto else Mode.PID))
        )
        return str(mode)

    def set_config(self, node_id: object, config: NodeConfig) -> None:
        """Replace a node's (validated) configuration: the worker rebuilds it from its data."""
        node = self.node(node_id)
        if config.id != node.node_id or config.key_id != node.config.key_id:
            raise CommandError("a node's id and key cannot change at run time")
        policy = node.edge_policy
        if config.delay_aware and policy is not None and policy is not PolicyCode.ALIGNED:
            raise CommandError(
                f"delay_aware needs the aligned compensator policy at the edge; node "
                f"{node.node_id}'s edge runs {policy.name.lower()}"
            )
        node.reconfigure(config)
        if self.alive[node.worker]:
            self.outboxes[node.worker].drop_samples(node.node_id)
        self._command(node, pack_command(node.configure_command()))

    def drain(self) -> int:
        """Stop taking new binds (bound nodes stay served); returns how many are bound."""
        self.draining = True
        return len(self.endpoint.table)

    def node_status(self, node: NodeState, now_ns: int) -> dict[str, Any]:
        """One node's line of ``dpccs-ctl status``, JSON-ready."""
        now = now_ns / 1e9
        info = self.endpoint.table.get(node.node_id)
        st = node.stats
        p = node.params

        def ms(ns: int | None) -> float | None:
            return None if ns is None else round(ns / 1e6, 3)

        return {
            "node": node.node_id,
            "worker": node.worker,
            "bound": info is not None,
            "mapped": None if info is None else str(info.mapped),
            "internal": None if info is None else str(info.internal),
            "bind_age_s": None if info is None else round(now - info.created, 3),
            "bind_idle_s": None if info is None else round(now - info.renewed, 3),
            "mode": node.mode.name,
            "edge_mode": st.edge_mode.name,
            "y": st.edge_y,
            "auto_switch": node.auto,
            "reference": p.reference,
            "N": p.horizon,
            "N_design": node.config.horizon,
            "horizon_reason": node.horizon_reason(),
            "horizon_changes": st.horizon_changes,
            "edge_policy": None if node.edge_policy is None else node.edge_policy.name.lower(),
            "policy_rejects": st.policy_rejects,
            "j": p.columns,
            "lambda": p.lam,
            "collected": st.collected,
            "needed": p.window,
            "samples": st.samples,
            "answered": st.answered,
            "skipped": st.skipped,
            "dropped": st.dropped,
            "unrouted": st.unrouted,
            "late": st.late,
            "unsent": st.unsent,
            "last_k": st.last_k,
            "edge_delay_ms": None if st.edge_delay_us < 0 else st.edge_delay_us / 1000,
            "cloud_ms": ms(st.cloud_ns),
            "compute_ms": ms(st.compute_ns),
            "edge_losses": st.edge_losses,
            "loss_ratio": round(st.edge_losses / max(1, st.samples), 6),
            "last_sample_age_s": None
            if st.last_sample_ns is None
            else round((now_ns - st.last_sample_ns) / 1e9, 3),
            "switches": st.switches,
            "guard_entries": st.guard_entries,
            "guard_ticks": st.guard_ticks,
            "restores": st.restores,
            "gaps_filled": st.gaps_filled,
            "gap_restarts": st.gap_restarts,
            "gap_resumes": st.gap_resumes,
            "failures": st.failures,
        }

    def status(self, now_ns: int) -> dict[str, Any]:
        """Pool-wide and per-node figures, JSON-ready."""
        return {
            "draining": self.draining,
            "binds": len(self.endpoint.table),
            "binds_moved": self.endpoint.table.moved,
            "binds_expired": self.endpoint.table.expired,
            "packets_in": self.packets_in,
            "packets_out": self.packets_out,
            "drops": self._drops(),
            "front_dropped": self._dropped_before + sum(o.dropped for o in self.outboxes),
            "unknown_records": self.unknown_records,
            "bad_answers": self.bad_answers,
            # The sink's own counters: records dropped on the way to each output.
            "telemetry": None
            if self.telemetry is None
            else dataclasses.asdict(self.telemetry.stats()),
            "nodes": [self.node_status(self.nodes[n], now_ns) for n in sorted(self.nodes)],
        }


# --- the asyncio shell ---------------------------------------------------------------------


class Front:
    """The running front: UDP socket, supervisor, timers, telemetry.

    Parameters
    ----------
    config
        The pool's configuration.
    workers
        Worker processes.
    telemetry
        Where records go, or None.
    clock
        Monotonic clock, integer nanoseconds (shared with the workers: system-wide).
    wall
        Wall clock in seconds (the downlink counter epoch, with ``pool.counter_file``).
    stamp_clock
        The clock the kernel stamps received datagrams on (``CLOCK_REALTIME``, ns),
        read with ``clock`` to turn a stamp into an arrival on ``clock``.

    Raises
    ------
    EpochFileError
        ``pool.counter_file`` cannot be read or written.
    """

    def __init__(
        self,
        config: CloudConfig,
        *,
        workers: int,
        telemetry: TelemetrySink | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
        wall: Callable[[], float] = time.time,
        stamp_clock: Callable[[], int] = time.time_ns,
    ) -> None:
        self.config = config
        epoch = advance_epoch_file(config.pool.counter_file, wall(), "pool.counter_file")
        self.core = FrontCore(config, workers=workers, counter_epoch=epoch, telemetry=telemetry)
        self._clock = clock
        self._stamp_clock = stamp_clock
        self._socket: PoolSocket | None = None
        self._supervisor: Supervisor | None = None
        self._flush_scheduled = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._timer: asyncio.TimerHandle | None = None
        self.started_ns = clock()
        self.stopped = asyncio.Event()
        #: Worker batches that did not decode (that worker was killed).
        self.bad_batches = 0

    @property
    def supervisor(self) -> Supervisor:
        """The worker processes' supervisor (after :meth:`start`)."""
        assert self._supervisor is not None, "Front.start() first"
        return self._supervisor

    @property
    def address(self) -> tuple[str, int]:
        """The UDP socket's bound address."""
        assert self._socket is not None
        bound = self._socket.address
        return bound.host, bound.port

    async def start(self, ctx: Any) -> None:
        """Start the workers, then open the socket (so no sample arrives unrouted)."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._supervisor = Supervisor(
            loop,
            ctx,
            self.core.assignment.workers,
            on_batch=self._on_batch,
            on_started=self._on_started,
            on_died=self._on_died,
            clock=lambda: self._clock() / 1e9,
        )
        self._supervisor.start()
        try:
            listen = self.config.listen
            sock = PoolSocket(NetTuple(listen.host, listen.port), UDP_BUFFER, self._clock())
        except OSError:
            self._supervisor.close()
            raise
        self._socket = sock
        loop.add_reader(sock.fileno(), self._readable)
        self._timer = loop.call_later(HOUSEKEEPING_S, self._housekeeping)

    # callbacks from the supervisor

    def _on_started(self, worker: int) -> None:
        buffer = self.supervisor.send_buffer(worker)
        if buffer is not None:
            self.core.set_credit(worker, buffer)
        self.core.worker_started(worker)
        self._schedule_flush()

    def _on_died(self, worker: int, status: int | None) -> None:
        lost = self.core.worker_died(worker)
        log.warning("worker %d lost %d queued samples; restarting it", worker, lost)

    def _on_batch(self, worker: int, raw: bytes) -> None:
        try:
            out = self.core.on_worker_batch(worker, raw, self._clock())
        except IpcError as err:
            self.bad_batches += 1
            log.error("worker %d sent an undecodable batch (%s); killing it", worker, err)
            self.supervisor.kill(worker)
            return
        self._send(out)
        self._schedule_flush()

    # the socket

    def _readable(self) -> None:
        """Datagrams waiting on the UDP socket, each received at its kernel arrival stamp."""
        sock = self._socket
        assert sock is not None
        core = self.core
        for data, source, arrival_ns in sock.receive(self._clock(), self._stamp_clock()):
            out = core.receive(data, source, arrival_ns)
            if out:
                self._send(out)
        core.kernel_drops = sock.counters.kernel_drops
        if core.has_pending:
            self._schedule_flush()

    def _send(self, out: list[Datagram]) -> None:
        sock = self._socket
        if sock is None:
            return
        for data, dest in out:
            sock.send(data, dest)

    def _schedule_flush(self) -> None:
        if not self._flush_scheduled and self._loop is not None:
            self._flush_scheduled = True
            self._loop.call_soon(self._flush)

    def _flush(self) -> None:
        self._flush_scheduled = False
        for worker, data in self.core.flush():
            self.supervisor.write(worker, data)

    def _housekeeping(self) -> None:
        assert self._loop is not None
        restarts = sum(self._supervisor.restarts) if self._supervisor is not None else 0
        self.core.poll(self._clock(), restarts)
        self._schedule_flush()
        self._timer = self._loop.call_later(HOUSEKEEPING_S, self._housekeeping)

    # the operator

    def status(self) -> dict[str, Any]:
        """``dpccs-ctl status``: the core's figures plus the processes'."""
        out = self.core.status(self._clock())
        sup = self.supervisor
        out["uptime_s"] = round((self._clock() - self.started_ns) / 1e9, 3)
        out["listen"] = "{}:{}".format(*self.address) if self._socket is not None else None
        out["workers"] = [
            {
                "index": i,
                "pid": sup.pid(i),
                "alive": sup.alive(i),
                "restarts": sup.restarts[i],
                "last_exit": sup.last_exit[i],
                "cycles": self.core.worker_cycles[i],
                "results": self.core.worker_results[i],
                "nodes": self.core.assignment.nodes_of(i),
            }
            for i in range(sup.workers)
        ]
        out["bad_batches"] = self.bad_batches
        out["socket"] = None if self._socket is None else dataclasses.asdict(self._socket.counters)
        return out

    def set_reference(self, node: object, value: object) -> float:
        """``dpccs-ctl set-reference``."""
        return self.core.set_reference(node, value)

    def set_mode(self, node: object, mode: object) -> str:
        """``dpccs-ctl set-mode``."""
        return self.core.set_mode(node, mode)

    def set_params(self, node: object, params: Mapping[str, object]) -> dict[str, Any]:
        """``dpccs-ctl set-params``: checked as the config file is, then the node is rebuilt."""
        state = self.core.node(node)
        updated = state.config.with_changes(params, origin="set-params")
        self.core.set_config(state.node_id, updated)
        return {"node": state.node_id, "params": updated.settings()}

    def reload(self, new: CloudConfig) -> ReloadPlan:
        """SIGHUP: apply a reloaded file's node settings (:func:`plan_reload`); the plan."""
        running = {node_id: node.config for node_id, node in self.core.nodes.items()}
        plan = plan_reload(self.config, running, new)
        for node_id, config in plan.nodes.items():
            self.core.set_config(node_id, config)
        if plan.nodes:
            self.schedule_flush()
        return plan

    def drain(self) -> int:
        """``dpccs-ctl drain``: no new binds; returns how many nodes stay bound."""
        return self.core.drain()

    def request_stop(self) -> None:
        """Begin a clean shutdown (SIGTERM, SIGINT, ``dpccs-ctl stop``)."""
        self.stopped.set()

    def schedule_flush(self) -> None:
        """Write queued commands soon (after an operator command)."""
        self._schedule_flush()

    async def shutdown(self) -> None:
        """Goodbye to every bound edge, then workers joined and the socket closed."""
        if self._timer is not None:
            self._timer.cancel()
        self._send(self.core.goodbyes(self._clock()))
        if self.core.tap is not None:
            self.core.tap.flush()
        # Let the transport write the goodbyes before the socket closes.
        await asyncio.sleep(0)
        if self._supervisor is not None:
            self._supervisor.close()
        if self._socket is not None:
            if self._loop is not None:
                self._loop.remove_reader(self._socket.fileno())
            self._socket.close()
