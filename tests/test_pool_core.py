"""The pool's pure parts: assignment, worker core, history, restart policy, the front's core.

The front and worker cores are wired here without sockets or processes: an
:class:`EdgeSession` talks to :class:`FrontCore`, whose batches go to a
:class:`WorkerCore` and back, all on a fake clock.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from pool_config import write_config

from cloud_pool.front import CommandError, FrontCore
from cloud_pool.ipc import (
    Configure,
    EventKind,
    Forget,
    IpcError,
    Result,
    SampleRecord,
    batch,
    decode_to_front,
    decode_to_worker,
    pack_command,
    pack_result,
    pack_sample,
)
from cloud_pool.pool import Assignment, WorkerCore
from cloud_pool.supervisor import History, RestartPolicy
from common.config import ConfigError, load_cloud_config
from common.protocol import (
    Direction,
    Goodbye,
    Mode,
    NetTuple,
    Packet,
    RejectReason,
    Sample,
    Source,
    TagKey,
    open_datagram,
)
from common.session import Bound, ControlReceived, EdgeSession, Rejected

MS = 1_000_000
CLOUD = NetTuple("127.0.0.1", 47000)
EDGE = NetTuple("10.0.0.7", 40000)


def test_assignment_is_balanced_stable_and_by_node() -> None:
    groups = {n: (10, 100, 0.1, 0.0) for n in range(7)} | {n: (20, 100, 0.1, 0.0) for n in (7, 8)}
    a = Assignment(groups, 3)
    counts = [len(a.nodes_of(w)) for w in range(3)]
    assert sorted(counts) == [3, 3, 3]
    # Each group is spread over the workers: its batches stay large on every worker.
    assert len({a.worker_of(7), a.worker_of(8)}) == 2
    assert Assignment(groups, 3).worker_of(5) == a.worker_of(5)
    with pytest.raises(KeyError):
        a.worker_of(99)
    with pytest.raises(ValueError):
        Assignment(groups, 0)


def test_history_keeps_the_newest_window() -> None:
    h = History(3)
    for k in range(5):
        h.append(k, float(k), -float(k))
    assert [r.k for r in h.rows()] == [2, 3, 4] and h.last_k == 4
    h.resize(5)
    h.append(5, 5.0, -5.0)
    assert [r.k for r in h.rows()] == [2, 3, 4, 5]
    h.clear()
    assert len(h) == 0 and h.last_k is None
    with pytest.raises(ValueError):
        History(0)


def test_restart_policy_backs_off_only_for_young_deaths() -> None:
    p = RestartPolicy(stable_s=10.0, first_s=0.1, max_s=0.5)
    assert p.delay(0, started=0.0, died=100.0) == 0.0
    assert [p.delay(0, 100.0, 101.0) for _ in range(4)] == [0.1, 0.2, 0.4, 0.5]
    assert p.delay(1, 0.0, 1.0) == 0.1  # per worker
    assert p.delay(0, 0.0, 50.0) == 0.0  # a long run resets the backoff
    assert p.delay(0, 50.0, 51.0) == 0.1


# --- front + worker, sans-I/O ----------------------------------------------------------


class Rig:
    """One FrontCore, one WorkerCore per worker, and edge sessions, on a fake clock."""

    def __init__(self, tmp_path: Path, nodes: list[int], **config: object) -> None:
        self.config = load_cloud_config(write_config(tmp_path, nodes, **config))  # type: ignore[arg-type]
        self.now = 1_000 * MS
        self.front = FrontCore(self.config, workers=2, counter_epoch=7)
        self.workers = [WorkerCore(lambda: self.now) for _ in range(2)]
        for w in range(2):
            self.front.worker_started(w)
        self.edges: dict[int, EdgeSession] = {}
        self.tuples: dict[int, NetTuple] = {}
        self.received: dict[int, list[object]] = {}

    def edge(self, node_id: int) -> EdgeSession:
        node = next(n for n in self.config.nodes if n.id == node_id)
        source = NetTuple("10.0.0.7", 40000 + node_id)
        session = EdgeSession(
            node_id=node_id,
            key_id=node.key_id,
            key=node.key_file.secret,
            cloud=CLOUD,
            internal=NetTuple("192.168.1.2", 5000),
            sample_period_us=20_000,
            counter_epoch=3,
        )
        self.edges[node_id] = session
        self.tuples[node_id] = source
        self.received[node_id] = []
        self.up(node_id, session.start(self.now / 1e9))
        return session

    def up(self, node_id: int, datagrams: list[bytes], source: NetTuple | None = None) -> None:
        for d in datagrams:
            out = self.front.receive(d, source or self.tuples[node_id], self.now)
            self.down(out)

    def down(self, out: list[tuple[bytes, NetTuple]]) -> None:
        for data, dest in out:
            for node_id, t in self.tuples.items():
                if t == dest:
                    events = self.edges[node_id].receive(data, CLOUD, self.now / 1e9)
                    self.received[node_id] += events

    def cycle(self, worker_delay_ns: int = MS) -> None:
        """Flush the front, let each worker handle its batches, deliver the answers."""
        pending: dict[int, list[bytes]] = {}
        for w, data in self.front.flush():
            pending.setdefault(w, []).append(data)
        self.now += worker_delay_ns
        for w, batches in pending.items():
            answer = self.workers[w].handle(batches)
            self.down(self.front.on_worker_batch(w, answer, self.now))

    def sample(self, node_id: int, k: int, y: float = 0.1, u: float = 0.0) -> None:
        s = Sample(k, self.now, u, y, -1, -1, 0, 0, -1, Mode.PID, Source.NONE)
        self.up(node_id, [self.edges[node_id].sample(s, self.now / 1e9)])


def test_hello_sample_control_round_trip(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1, 2])
    rig.edge(1)
    bound = [e for e in rig.received[1] if isinstance(e, Bound)]
    assert bound and bound[0].params.horizon == 20 and bound[0].mapped == rig.tuples[1]
    rig.cycle()  # the initial CONFIGUREs reach the workers
    for k in range(3):
        rig.sample(1, k, y=0.1 + 0.01 * k)
        rig.cycle()
        rig.now += 20 * MS - MS
    controls = [e.control for e in rig.received[1] if isinstance(e, ControlReceived)]
    assert [c.k for c in controls] == [0, 1, 2]
    assert all(c.mode is Mode.PID and not c.late and len(c.values) == 20 for c in controls)
    assert controls[0].t_cloud_send_ns - controls[0].t_cloud_recv_ns == MS
    st = rig.front.node_status(rig.front.nodes[1], rig.now)
    assert st["samples"] == 3 and st["answered"] == 3 and st["collected"] == 3
    assert st["mapped"] == str(rig.tuples[1]) and st["internal"] == "192.168.1.2:5000"


def test_controls_carry_the_reference_in_force(tmp_path: Path) -> None:
    # The edge's fallback holds the reference of the newest CONTROL: it must follow
    # set-reference, not stay at the configured one.
    rig = Rig(tmp_path, [1])
    rig.edge(1)
    rig.cycle()
    configured = rig.config.nodes[0].reference_m
    for k, r in enumerate((None, configured + 0.05)):
        if r is not None:
            rig.front.set_reference(1, r)
        rig.sample(1, k)
        rig.cycle()
        rig.now += 20 * MS - MS
    controls = [e.control for e in rig.received[1] if isinstance(e, ControlReceived)]
    assert [c.reference for c in controls] == [configured, configured + 0.05]


def test_an_answer_held_longer_than_ts_is_sent_marked_late(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1])
    rig.edge(1)
    rig.cycle()
    rig.sample(1, 0)
    rig.cycle(worker_delay_ns=21 * MS)
    controls = [e.control for e in rig.received[1] if isinstance(e, ControlReceived)]
    assert len(controls) == 1 and controls[0].late
    assert rig.front.nodes[1].stats.late == 1


def test_samples_reach_the_worker_owning_the_node(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1, 2, 3, 4])
    owner = {n: rig.front.assignment.worker_of(n) for n in (1, 2, 3, 4)}
    assert set(owner.values()) == {0, 1}
    for n in owner:
        rig.edge(n)
    rig.cycle()
    for n in owner:
        rig.sample(n, 0)
    batches = rig.front.flush()
    for w, data in batches:
        nodes = {r.node_id for r in decode_to_worker(data)[1] if isinstance(r, SampleRecord)}
        assert nodes == {n for n, o in owner.items() if o == w}


def test_nat_rebinding_moves_the_tuple_not_the_controller(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1])
    rig.edge(1)
    rig.cycle()
    rig.sample(1, 0)
    rig.cycle()
    worker = rig.front.nodes[1].worker
    rig.tuples[1] = NetTuple("10.0.0.7", 50123)  # the NAT picked a new port
    rig.sample(1, 1)
    rig.cycle()
    controls = [e.control for e in rig.received[1] if isinstance(e, ControlReceived)]
    assert [c.k for c in controls] == [0, 1]  # the answer found the new tuple
    # The edge is told its new mapping at once, not at its next HELLO.
    binds = [e for e in rig.received[1] if isinstance(e, Bound)]
    assert binds[-1].mapped == NetTuple("10.0.0.7", 50123)
    assert rig.front.nodes[1].worker == worker
    assert rig.front.status(rig.now)["binds_moved"] == 1
    assert rig.workers[worker].fleet.collected(1) == 2  # same data


def test_worker_restart_restores_history_mode_and_reference(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1])
    rig.edge(1)
    rig.cycle()
    for k in range(5):
        rig.sample(1, k)
        rig.cycle()
    rig.front.set_reference(1, 0.3)
    w = rig.front.nodes[1].worker
    rig.front.nodes[1].mode = Mode.DDPC  # as if the worker had reported DDPC
    assert rig.front.worker_died(w) == 0
    rig.sample(1, 5)  # arrives while the worker is down: history only
    assert rig.front.nodes[1].stats.unrouted == 1
    assert rig.front.flush() == []
    rig.front.worker_started(w)
    (data,) = [d for ww, d in rig.front.flush() if ww == w]
    (cmd,) = decode_to_worker(data)[1]
    assert isinstance(cmd, Configure)
    assert [r.k for r in cmd.history] == [0, 1, 2, 3, 4, 5]
    assert cmd.mode is Mode.DDPC and cmd.params.reference == 0.3


def test_unbound_node_is_asked_to_hello_and_draining_refuses_new_binds(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1, 2], lifetime_s=2.0)
    session = rig.edge(1)
    rig.now += 3_000 * MS
    rig.front.poll(rig.now)  # the bind expired
    rig.sample(1, 0)
    assert any(isinstance(e, Rejected) and e.reason is RejectReason.UNKNOWN_NODE
               for e in rig.received[1])  # fmt: skip
    assert rig.front.drain() == 0
    rig.up(1, session.poll(rig.now / 1e9 + 10))
    rejects = [e.reason for e in rig.received[1] if isinstance(e, Rejected)]
    assert rejects[-1] is RejectReason.DRAINING
    assert 1 not in rig.front.endpoint.table


def test_garbage_is_dropped_and_counted(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1])
    for junk in (b"", b"DP", b"x" * 2000, b"DP\x01\x03" + bytes(60)):
        assert rig.front.receive(junk, EDGE, rig.now) == []
    drops = rig.front.status(rig.now)["drops"]
    assert sum(drops.values()) == 4
    assert rig.front.packets_in == 4


def test_undecodable_worker_batch_raises_ipc_error(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1])
    with pytest.raises(IpcError):
        rig.front.on_worker_batch(0, b"\x00\x00\x00\x01\x63", rig.now)


def test_answers_for_an_unknown_node_or_stale_k_are_not_sent(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1])
    rig.edge(1)
    res = Result(77, 1, 0, rig.now, rig.now, 0, 0, 0, Mode.PID, (0.0,))
    assert rig.front.on_worker_batch(0, batch(0, [pack_result(res)]), rig.now) == []
    assert rig.front.unknown_records == 1
    rig.front.nodes[1].answered_k = 5
    res = Result(1, 5, 0, rig.now, rig.now, 0, 0, 0, Mode.PID, (0.0,))
    assert rig.front.on_worker_batch(0, batch(0, [pack_result(res)]), rig.now) == []
    assert rig.front.nodes[1].stats.stale == 1


def test_silent_node_data_are_forgotten_after_retention(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1], lifetime_s=1.0, retention_s=5.0)
    rig.edge(1)
    rig.cycle()
    rig.sample(1, 0)
    rig.cycle()
    rig.now += 2_000 * MS
    rig.front.poll(rig.now)
    assert rig.front.flush() == []  # bind expired, retention not yet over
    rig.now += 4_000 * MS
    rig.front.poll(rig.now)
    ((_, data),) = rig.front.flush()
    assert decode_to_worker(data)[1] == [Forget(1)]
    assert len(rig.front.nodes[1].history) == 0


def test_operator_commands_validate(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1])
    with pytest.raises(CommandError, match="no node 9"):
        rig.front.set_reference(9, 0.1)
    # The reference is checked by the config file's own spec (one message for both).
    with pytest.raises(
        ConfigError,
        match=r"^set-reference: reference_m: got string 'high'; allowed: finite number$",
    ):
        rig.front.set_reference(1, "high")
    with pytest.raises(ConfigError, match="reference_m: got number inf; allowed: finite number"):
        rig.front.set_reference(1, float("inf"))
    assert rig.front.set_reference(1, 1) == 1.0  # an integer is a number, as in the file
    assert rig.front.nodes[1].config.reference_m == 1.0
    with pytest.raises(CommandError, match="'pid' or 'ddpc'"):
        rig.front.set_mode(1, "fast")
    node = rig.front.nodes[1]
    with pytest.raises(
        ConfigError, match=r"lambda: got number -1.0; allowed: number in \[0, 1000000\]"
    ):
        node.config.with_changes({"lambda": -1.0}, origin="set-params")
    with pytest.raises(ConfigError, match=r"columns.*3·horizon"):
        node.config.with_changes({"horizon": 40}, origin="set-params")
    with pytest.raises(ConfigError, match="cannot change"):
        node.config.with_changes({"key_id": 5}, origin="set-params")
    with pytest.raises(ConfigError, match="unknown key"):
        node.config.with_changes({"gain": 5}, origin="set-params")
    updated = node.config.with_changes({"lambda": 0.05, "horizon": 25}, origin="set-params")
    rig.front.set_config(1, updated)
    assert node.params.lam == 0.05 and node.history.size == 2 * 25 + 100 - 1


def test_worker_core_handles_commands_then_samples(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1])
    params = rig.front.nodes[1].params
    core = WorkerCore(lambda: 5)
    raw = batch(
        9,
        [
            pack_command(Configure(1, params, Mode.PID, ())),
            pack_sample(SampleRecord(1, 0, 11, 0.0, 0.1, -1, 4)),
            pack_sample(SampleRecord(1, 1, 12, 0.0, 0.1, -1, 4)),
        ],
    )
    ack, records = decode_to_front(core.handle([raw]))
    assert ack == 9
    (res,) = [r for r in records if isinstance(r, Result)]
    assert (res.k, res.skipped, res.collected, res.t_edge_send_ns) == (1, 1, 2, 12)
    ack, records = decode_to_front(core.handle([batch(10, [pack_sample(
        SampleRecord(5, 0, 0, 0.0, 0.0, -1, 0))])]))  # fmt: skip
    assert ack == 10 and [r.kind for r in records] == [EventKind.UNKNOWN_NODE]  # type: ignore[union-attr]


def test_shutdown_says_goodbye_to_bound_nodes_only(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1, 2])
    rig.edge(1)
    out = rig.front.goodbyes(rig.now)
    assert len(out) == 1 and out[0][1] == rig.tuples[1]
    node = rig.config.nodes[0]
    opened = open_datagram(out[0][0], {node.key_id: TagKey(node.key_file.secret)}, Direction.DOWN)
    assert isinstance(opened, Packet) and isinstance(opened.message, Goodbye)


def test_a_worker_steps_once_per_cycle_with_every_sample_taken(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1, 2])
    core = WorkerCore(lambda: 5)
    core.take(batch(1, [pack_command(Configure(n, rig.front.nodes[n].params, Mode.PID, ()))
                        for n in (1, 2)]))  # fmt: skip
    # Two batches drained in one cycle, node 1 twice: one step, one answer per node.
    core.take(batch(2, [pack_sample(SampleRecord(1, 0, 0, 0.0, 0.1, -1, 0)),
                        pack_sample(SampleRecord(2, 0, 0, 0.0, 0.1, -1, 0))]))  # fmt: skip
    core.take(batch(3, [pack_sample(SampleRecord(1, 1, 0, 0.0, 0.1, -1, 0))]))
    ack, records = decode_to_front(core.step())
    results = {r.node_id: r for r in records if isinstance(r, Result)}
    assert ack == 3 and sorted(results) == [1, 2]
    assert results[1].k == 1 and results[1].skipped == 1 and results[1].collected == 2


class ListSink:
    def __init__(self) -> None:
        self.records: list[object] = []

    def submit(self, record: object) -> None:
        self.records.append(record)


def test_telemetry_records_carry_the_fourth_stamp_from_the_next_sample() -> None:
    from cloud_pool.front import TelemetryTap
    from common.protocol import Control
    from telemetry.records import ExchangeRecord

    sink = ListSink()
    tap = TelemetryTap(sink)  # type: ignore[arg-type]

    def sample(k: int, answered: int = -1, delay_us: int = -1) -> Sample:
        return Sample(k, 1000 * k, 0.0, 0.1, delay_us, -1, 0, 0, -1, Mode.DDPC, Source.FRESH,
                      answered)  # fmt: skip

    for k in (1, 2, 3):
        tap.sample(7, sample(k), t_recv_ns=1000 * k + 100, reference=0.2)
    control = Control(3, 3000, 3100, 3200, Mode.DDPC, False, 0.2, (0.1,))
    tap.answer(7, 3, control, compute_ns=50)  # 1 and 2 were skipped by the worker
    assert [(r.k, r.skipped) for r in sink.records] == [(1, True), (2, True)]  # type: ignore[attr-defined]
    tap.sample(7, sample(4, answered=3, delay_us=5), t_recv_ns=4100, reference=0.2)
    rec = sink.records[-1]
    assert isinstance(rec, ExchangeRecord) and rec.k == 3 and not rec.skipped
    assert (rec.t_edge_send_ns, rec.t_cloud_recv_ns, rec.t_cloud_send_ns, rec.t_edge_recv_ns) == (
        3000,
        3100,
        3200,
        8000,
    )
    assert rec.compute_ns == 50 and rec.u_f == (0.1,)
    tap.answer(7, 4, None, compute_ns=10)  # nothing could be sent: recorded at once
    assert sink.records[-1].k == 4 and sink.records[-1].t_cloud_send_ns is None  # type: ignore[attr-defined]


def test_guard_samples_are_counted_per_node_in_the_status(tmp_path: Path) -> None:
    """The edge's SAMPLE in mode GUARD: one entry per take-over, every such sample a tick."""
    rig = Rig(tmp_path, [1])
    rig.edge(1)
    rig.cycle()
    modes = [Mode.PID] * 3 + [Mode.GUARD] * 4 + [Mode.DDPC] * 2 + [Mode.GUARD] * 2 + [Mode.DDPC]
    for k, mode in enumerate(modes):
        s = Sample(k, rig.now, 0.0, 0.39, -1, -1, 0, 0, -1, mode, Source.NONE)
        rig.up(1, [rig.edges[1].sample(s, rig.now / 1e9)])
        rig.cycle()
        rig.now += 20 * MS - MS
    st = rig.front.node_status(rig.front.nodes[1], rig.now)
    assert st["guard_entries"] == 2 and st["guard_ticks"] == 6
    assert st["samples"] == len(modes) and st["edge_mode"] == "DDPC"
