"""Telemetry sink: synthetic records of three nodes go through the sink into an
``.rrd`` file and are read back with Rerun's own reader (``rerun.chunk.RrdReader``),
entity by entity, against figures computed here independently from the records.

The expected uplink/downlink split comes from :class:`common.delay.DelayEstimator`
(the scalar reference), not from the sink's vectorised filter.
"""

from __future__ import annotations

import argparse
import multiprocessing
import random
import socket
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from common.compensator import delay_unit
from common.delay import DelayEstimator, DelayFigures, ExchangeStamps
from common.protocol import Control, Mode, Sample, Source
from lab.harness import free_port
from telemetry import layout
from telemetry.records import (
    BindEvent,
    BindKind,
    ExchangeRecord,
    ModeSwitch,
    PoolStats,
    Record,
)
from telemetry.sink import OFFSET_DEADBAND_NS, SinkConfig, TelemetrySink, add_arguments
from telemetry.sink import config_from_args as sink_config_from_args

MS = 1_000_000
TS = 20 * MS
#: Cloud clock minus edge clock (two monotonic clocks with unrelated epochs).
CLOUD_AHEAD = 40_000 * MS
#: Pool time of tick 0 (the pool clock is the cloud clock here).
T_START = 5_000 * MS
HORIZON = 5
TICKS = 120
NODES = (1, 2, 3)


def exchanges(node: int, rng: random.Random) -> list[ExchangeRecord]:
    """One node's run: PID then DDPC at k=60, periodic losses, skips, late answers,
    some exchanges without the edge's receive stamp, node 3 in fallback for a while."""
    out = []
    losses = 0
    last_total: int | None = None
    for k in range(TICKS):
        t0 = 1_000 * MS + k * TS
        lost = k % 17 == 5
        losses += lost
        skipped = k % 29 == 7
        fallback = node == 3 and 100 <= k < 106
        mode = Mode.FALLBACK if fallback else (Mode.PID if k < 60 else Mode.DDPC)
        source = Source.NONE if fallback else (Source.CONTINUED if lost else Source.FRESH)
        up, cloud, down = (rng.randint(2 * MS, 12 * MS) for _ in range(3))
        t1 = t0 + up + CLOUD_AHEAD
        t2 = None if skipped else t1 + cloud
        t3 = None if t2 is None or k % 11 == 3 else t2 - CLOUD_AHEAD + down
        out.append(
            ExchangeRecord(
                node_id=node,
                k=k,
                t_ns=T_START + k * TS + up,
                y=0.2 * (1 - np.exp(-k / 30)) + 0.001 * node,
                r=0.2 if k < 90 else 0.25,
                u=0.01 * rng.random(),
                mode=mode,
                source=source,
                u_f=() if skipped else tuple(rng.random() for _ in range(HORIZON)),
                t_edge_send_ns=t0,
                t_cloud_recv_ns=t1,
                t_cloud_send_ns=t2,
                t_edge_recv_ns=t3,
                compute_ns=None if k % 13 == 0 else rng.randint(100_000, 900_000),
                delay_ns=last_total,
                applied_index=-1 if fallback else k % 3,
                losses=losses,
                jitter_ns=rng.randint(0, 300_000),
                serial_rtt_ns=None if k == 0 else rng.randint(800_000, 1_200_000),
                skipped=skipped,
                late=k % 31 == 9,
            )
        )
        if t2 is not None:
            last_total = up + cloud + down
    return out


def events(node: int) -> list[Record]:
    out: list[Record] = [
        ModeSwitch(node, 60, T_START + 60 * TS, Mode.PID, Mode.DDPC, "2N+j samples"),
        BindEvent(node, T_START, BindKind.CREATED, "10.0.0.2:4000", f"192.0.2.1:{5000 + node}"),
    ]
    if node == 2:
        out.append(
            BindEvent(
                node,
                T_START + 80 * TS,
                BindKind.MOVED,
                "10.0.0.2:4000",
                "192.0.2.1:6002",
                previous="192.0.2.1:5002",
            )
        )
    return out


def pool_stats() -> list[PoolStats]:
    return [
        PoolStats(T_START + i * 1000 * MS, 3, 100 * i, 90 * i, drops, i, {0: 0.1 * i, 1: 0.2})
        for i, drops in enumerate([{"bad_tag": 0}, {"bad_tag": 1}, {"bad_tag": 1, "replayed": 4}])
    ]


@dataclass
class Rows:
    """An entity's rows as read back: index columns and each row's values."""

    k: list[int] = field(default_factory=list)
    t: list[int] = field(default_factory=list)
    values: list[list[Any]] = field(default_factory=list)


def read_back(path: Path) -> tuple[dict[str, Rows], dict[str, dict[str, Any]]]:
    """Temporal rows per entity (sorted by k, else time) and static components, via RrdReader."""
    rows: dict[str, Rows] = {}
    static: dict[str, dict[str, Any]] = {}
    reader = RrdReader(path)
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        data = [n for n in batch.schema.names if n not in ("rerun.controls.RowId", "k", "time")]
        if chunk.is_static:
            static.setdefault(chunk.entity_path, {}).update(
                {n: batch.column(n).to_pylist()[-1] for n in data}
            )
            continue
        component = next(
            n for n in data if n in ("Scalars:scalars", "StateChange:state", "TextLog:text")
        )
        entry = rows.setdefault(chunk.entity_path, Rows())
        n_rows = batch.num_rows
        entry.k += batch.column("k").to_pylist() if "k" in batch.schema.names else [-1] * n_rows
        entry.t += batch.column("time").cast("int64").to_pylist()
        entry.values += batch.column(component).to_pylist()
    for entry in rows.values():
        order = sorted(range(len(entry.t)), key=lambda i: (entry.k[i], entry.t[i]))
        entry.k = [entry.k[i] for i in order]
        entry.t = [entry.t[i] for i in order]
        entry.values = [entry.values[i] for i in order]
    return rows, static


def nan_equal(actual: list[list[Any]], expected: list[list[float]]) -> None:
    a = np.array([[np.nan if v is None else v for v in row] for row in actual], dtype=float)
    np.testing.assert_array_equal(a, np.array(expected, dtype=float))


def ms(ns: int | None) -> float:
    return np.nan if ns is None else ns / 1e6


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Run the three nodes through one sink; two batches (a flush halfway) test state carry."""
    path = tmp_path_factory.mktemp("telemetry") / "run.rrd"
    config = SinkConfig(
        recording_id="3f0c3a9e-6d3c-4a43-9c53-0f6b4f9c2a11",
        time_origin_ns=T_START,
        rrd_path=path,
        flush_interval_s=3600.0,  # only flush() and close() log: the batches are known
        node_ids=NODES,
    )
    rng = random.Random(7)
    per_node = {n: exchanges(n, rng) for n in NODES}
    sink = TelemetrySink(config)
    for half in (slice(0, 50), slice(50, TICKS)):
        for n in NODES:
            for rec in per_node[n][half]:
                sink.submit(rec)
        if half.start == 0:
            for n in NODES:
                for ev in events(n):
                    sink.submit(ev)
            for st in pool_stats():
                sink.submit(st)
            assert sink.flush(timeout_s=60)
    stats = sink.close()
    rows, static = read_back(path)
    return {
        "path": path,
        "config": config,
        "stats": stats,
        "rows": rows,
        "static": static,
        "per_node": per_node,
    }


def test_counters_add_up(recording: dict[str, Any]) -> None:
    stats = recording["stats"]
    total = 3 * TICKS + sum(len(events(n)) for n in NODES) + len(pool_stats())
    assert (stats.submitted, stats.logged, stats.dropped, stats.errors) == (total, total, 0, 0)
    assert stats.batches == 2
    assert stats.bad_stamps == 0
    assert stats.outputs["file"].batches_dropped == 0


def test_every_node_entity_is_present(recording: dict[str, Any]) -> None:
    rows = recording["rows"]
    for node in NODES:
        leaves = {
            *layout.DENSE_LEAVES,
            *layout.POINT_LEAVES,
            *layout.STATE_LEAVES,
            *layout.TEXT_LEAVES,
        }
        missing = [leaf for leaf in leaves if layout.node_path(node, leaf) not in rows]
        assert not missing, f"node {node}: {missing}"


def test_signals_and_timelines(recording: dict[str, Any]) -> None:
    rows = recording["rows"]
    for node, recs in recording["per_node"].items():
        out = rows[layout.node_path(node, layout.OUTPUT)]
        assert out.k == [r.k for r in recs]
        assert out.t == [r.t_ns - T_START for r in recs]
        nan_equal(out.values, [[r.y, r.r] for r in recs])
        inp = rows[layout.node_path(node, layout.INPUT)]
        width = max(len(r.u_f) for r in recs)
        nan_equal(inp.values, [[r.u, *r.u_f, *[np.nan] * (width - len(r.u_f))] for r in recs])


def test_delays_tau_and_timing(recording: dict[str, Any]) -> None:
    rows = recording["rows"]
    for node, recs in recording["per_node"].items():
        estimator = DelayEstimator()
        want_delay, want_offset = [], []
        last_offset: int | None = None
        for r in recs:
            fresh = r.source is Source.FRESH and r.delay_ns is not None
            up = down = np.nan
            if r.t_cloud_send_ns is not None and r.t_edge_recv_ns is not None:
                stamps = ExchangeStamps(
                    r.t_edge_send_ns, r.t_cloud_recv_ns, r.t_cloud_send_ns, r.t_edge_recv_ns
                )
                fig = estimator.update(stamps)
                assert isinstance(fig, DelayFigures)
                up, down = ms(fig.uplink_ns), ms(fig.downlink_ns)
                if last_offset is None or abs(fig.offset_est_ns - last_offset) >= (
                    OFFSET_DEADBAND_NS
                ):
                    last_offset = fig.offset_est_ns
                    want_offset.append((r.k, ms(fig.offset_est_ns)))
            cloud = (
                np.nan if r.t_cloud_send_ns is None else ms(r.t_cloud_send_ns - r.t_cloud_recv_ns)
            )
            want_delay.append([ms(r.delay_ns) if fresh else np.nan, up, cloud, down])
        nan_equal(rows[layout.node_path(node, layout.DELAY)].values, want_delay)
        offset = rows[layout.node_path(node, layout.DELAY_OFFSET)]
        assert list(zip(offset.k, [v[0] for v in offset.values], strict=True)) == want_offset

        want_tau = [
            [
                delay_unit(r.delay_ns, TS)
                if r.source is Source.FRESH and r.delay_ns is not None
                else np.nan,
                r.applied_index if r.applied_index >= 0 else np.nan,
            ]
            for r in recs
        ]
        nan_equal(rows[layout.node_path(node, layout.TAU)].values, want_tau)
        want_timing = [[ms(r.jitter_ns), ms(r.serial_rtt_ns), ms(r.compute_ns)] for r in recs]
        nan_equal(rows[layout.node_path(node, layout.TIMING)].values, want_timing)


def changes(recs: list[ExchangeRecord], values: list[Any]) -> list[tuple[int, Any]]:
    """(k, value) at the first record and wherever the value changed."""
    return [
        (r.k, v)
        for i, (r, v) in enumerate(zip(recs, values, strict=True))
        if i == 0 or v != values[i - 1]
    ]


def first_values(rows: dict[str, Rows], node: int, leaf: str) -> list[tuple[int, Any]]:
    entity = rows[layout.node_path(node, leaf)]
    return [(k, v[0]) for k, v in zip(entity.k, entity.values, strict=True)]


def test_sparse_counters_and_states(recording: dict[str, Any]) -> None:
    rows = recording["rows"]
    for node, recs in recording["per_node"].items():
        got = [first_values(rows, node, leaf) for leaf in (layout.LOSSES, layout.MODE)]
        assert got[0] == changes(recs, [float(r.losses) for r in recs])
        assert got[1] == changes(recs, [r.mode.name for r in recs])
        assert first_values(rows, node, layout.SOURCE) == changes(
            recs, [r.source.name for r in recs]
        )
        assert first_values(rows, node, layout.SKIPPED) == [(r.k, 1.0) for r in recs if r.skipped]
        assert first_values(rows, node, layout.LATE) == [(r.k, 1.0) for r in recs if r.late]


def test_events_binds_and_pool(recording: dict[str, Any]) -> None:
    rows = recording["rows"]
    for node in NODES:
        ev = rows[layout.node_path(node, layout.EVENTS)]
        assert ev.k == [60]
        assert ev.values == [["PID → DDPC: 2N+j samples"]]
        bind = rows[layout.node_path(node, layout.BIND)]
        assert len(bind.values) == (2 if node == 2 else 1)
        assert bind.values[0][0].startswith(
            f"created: internal 10.0.0.2:4000, mapped 192.0.2.1:{5000 + node}"
        )
    moved = rows[layout.node_path(2, layout.BIND)]
    assert moved.values[1] == [
        "moved: internal 10.0.0.2:4000, mapped 192.0.2.1:6002 (was 192.0.2.1:5002)"
    ]
    assert moved.t[1] == 80 * TS

    snaps = pool_stats()
    assert [v[0] for v in rows[layout.POOL_PACKETS_IN].values] == [s.packets_in for s in snaps]
    assert [v[0] for v in rows[layout.POOL_NODES_SERVED].values] == [3.0, 3.0, 3.0]
    assert len(rows[layout.pool_drop_path("bad_tag")].values) == 3
    assert [v[0] for v in rows[layout.pool_drop_path("replayed")].values] == [4.0]
    assert [v[0] for v in rows[layout.pool_worker_load_path(0)].values] == [0.0, 0.1, 0.2]
    assert layout.telemetry_stat_path("pool", "dropped") in rows


def test_static_config_names_and_blueprint(recording: dict[str, Any]) -> None:
    static = recording["static"]
    assert static[layout.POOL_CONFIG]["sample_period_s"] == [0.02]
    assert static[layout.node_path(1, layout.DELAY)]["SeriesLines:names"] == list(
        layout.INSTANCES[layout.DELAY]
    )
    names = static[layout.node_path(1, layout.INPUT)]["SeriesLines:names"]
    assert names == ["u", *(f"u_f[{i}]" for i in range(HORIZON))]
    reader = RrdReader(recording["path"])
    assert [s.recording_id for s in reader.recordings()] == [recording["config"].recording_id]
    assert reader.blueprints(), "the default blueprint travels in the file"


def _views(item: Any) -> list[Any]:
    """Every view under a blueprint container, depth first."""
    if isinstance(item, rrb.Container):
        return [view for child in item.contents for view in _views(child)]
    return [item]


def test_blueprint_queries_name_existing_entities() -> None:
    """Rerun's query expressions know one wildcard, a trailing ``/**``: any other
    ``*`` matches nothing and leaves its view empty (seen in the web viewer)."""
    views = _views(layout.default_blueprint([1, 2]).root_container)
    for view in views:
        contents = view.contents
        expressions = [contents] if isinstance(contents, str) else list(contents or [])
        for expr in expressions:
            assert "*" not in expr.removesuffix("/**"), (view.name, expr)
    (delays,) = [v for v in views if v.name == "delays, all nodes (ms)"]
    assert list(delays.contents) == [layout.node_path(n, layout.DELAY) for n in (1, 2)]


def test_each_node_gets_its_own_horizon_in_a_batch(tmp_path: Path) -> None:
    """One batch of three nodes with different horizons (node 3 never answered):
    each node's ``input`` rows are ``u`` and its own longest ``u_f``, named so."""
    path = tmp_path / "horizons.rrd"
    sink = TelemetrySink(SinkConfig.new(rrd_path=path, flush_interval_s=3600.0))
    rng = random.Random(5)
    horizons = {1: HORIZON, 2: 2, 3: 0}
    per_node = {
        n: [r._replace(u_f=r.u_f[: horizons[n]]) for r in exchanges(n, rng)[:30]] for n in NODES
    }
    for k in range(30):
        for n in NODES:
            sink.submit(per_node[n][k])
    assert sink.close().logged == 90
    rows, static = read_back(path)
    for n, recs in per_node.items():
        width = horizons[n]
        inp = rows[layout.node_path(n, layout.INPUT)]
        nan_equal(inp.values, [[r.u, *r.u_f, *[np.nan] * (width - len(r.u_f))] for r in recs])
        names = static[layout.node_path(n, layout.INPUT)]["SeriesLines:names"]
        assert names == ["u", *(f"u_f[{i}]" for i in range(width))]


def test_records_with_values_out_of_range_are_counted(tmp_path: Path) -> None:
    path = tmp_path / "bad-values.rrd"
    sink = TelemetrySink(SinkConfig.new(rrd_path=path, flush_interval_s=3600.0))
    good = exchanges(1, random.Random(6))
    sink.submit(good[0]._replace(mode=7))  # type: ignore[arg-type]
    assert sink.flush(timeout_s=60)
    sink.submit(good[1]._replace(y="high"))  # type: ignore[arg-type]
    assert sink.flush(timeout_s=60)
    for rec in good[2:10]:
        sink.submit(rec)
    stats = sink.close()
    assert (stats.errors, stats.logged) == (2, 8)
    rows, _ = read_back(path)
    assert rows[layout.node_path(1, layout.OUTPUT)].k == list(range(2, 10))


def test_queue_drops_the_oldest_and_counts(tmp_path: Path) -> None:
    path = tmp_path / "drops.rrd"
    # Records are taken from the queue only when a batch is logged.
    config = SinkConfig.new(
        rrd_path=path, capacity=10, flush_interval_s=3600.0, drain_interval_s=3600.0
    )
    sink = TelemetrySink(config)
    for rec in exchanges(1, random.Random(1))[:25]:
        sink.submit(rec)
    before = sink.stats()
    assert (before.submitted, before.dropped, before.logged) == (25, 15, 0)
    after = sink.close()
    assert (after.logged, after.dropped) == (10, 15)
    rows, _ = read_back(path)
    assert rows[layout.node_path(1, layout.OUTPUT)].k == list(range(15, 25))


@pytest.mark.timeout(90)
def test_unreachable_viewer_blocks_nothing(tmp_path: Path) -> None:
    """gRPC to a port nobody listens on: submit() returns, drops are counted, the
    file still gets every logged record and close() returns (after Rerun's own
    ~5 s tries to attach to the dead endpoint and to let go of it)."""
    path = tmp_path / "down.rrd"
    url = f"rerun+http://127.0.0.1:{free_port(socket.SOCK_STREAM)}/proxy"
    config = SinkConfig.new(
        rrd_path=path,
        connect_url=url,
        capacity=40,
        flush_interval_s=3600.0,
        drain_interval_s=3600.0,
    )
    sink = TelemetrySink(config)
    recs = exchanges(1, random.Random(2))
    for rec in recs[:100]:
        sink.submit(rec)
    assert sink.flush(timeout_s=60)
    for rec in recs[100:]:
        sink.submit(rec)
    stats = sink.close()
    assert stats.submitted == TICKS
    assert stats.dropped == 60  # the first 100 overflowed the 40-record queue
    assert stats.logged == TICKS - 60
    assert set(stats.outputs) == {"file", "connect"}
    # Rerun took every batch and never delivered one: all counted dropped at close.
    connect = stats.outputs["connect"]
    assert (connect.records_dropped, connect.records_pending) == (stats.logged, 0)
    assert stats.outputs["file"].records_dropped == 0
    rows, _ = read_back(path)
    assert rows[layout.node_path(1, layout.OUTPUT)].k == list(range(60, TICKS))


@pytest.mark.timeout(90)
def test_a_live_viewer_confirms_delivery(tmp_path: Path) -> None:
    """gRPC to a server that is up (another sink serving): nothing pending, nothing dropped."""
    port = free_port(socket.SOCK_STREAM)
    server = TelemetrySink(SinkConfig.new(serve=True, serve_port=port, flush_interval_s=3600.0))
    try:
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        client = TelemetrySink(SinkConfig.new(connect_url=url, flush_interval_s=3600.0))
        for rec in exchanges(1, random.Random(3)):
            client.submit(rec)
        assert client.flush(timeout_s=60)
        stats = client.close()
    finally:
        server.close()
    connect = stats.outputs["connect"]
    assert stats.logged == TICKS and connect.batches_sent >= 1
    assert (connect.batches_dropped, connect.records_dropped, connect.records_pending) == (0, 0, 0)


def test_serve_binds_loopback(tmp_path: Path) -> None:
    port = free_port(socket.SOCK_STREAM)
    sink = TelemetrySink(SinkConfig.new(serve=True, serve_port=port, flush_interval_s=3600.0))
    try:
        assert sink.serve_url == f"rerun+http://127.0.0.1:{port}/proxy"
        with socket.create_connection(("127.0.0.1", port), timeout=10):
            pass  # a viewer could connect
    finally:
        sink.close()


def test_serve_on_a_taken_port_raises() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(OSError):
            TelemetrySink(SinkConfig.new(serve=True, serve_port=port))


def test_malformed_viewer_url_raises() -> None:
    with pytest.raises(RuntimeError, match="invalid endpoint"):
        TelemetrySink(SinkConfig.new(connect_url="http://127.0.0.1:9876"))


def _submit_in_child(sink: TelemetrySink, record: ExchangeRecord) -> None:
    try:
        sink.submit(record)
    except RuntimeError:
        sys.exit(0)
    sys.exit(1)


def test_a_forked_child_refuses_records(tmp_path: Path) -> None:
    sink = TelemetrySink(SinkConfig.new(rrd_path=tmp_path / "fork.rrd", flush_interval_s=3600.0))
    try:
        rec = exchanges(1, random.Random(3))[0]
        child = multiprocessing.get_context("fork").Process(
            target=_submit_in_child, args=(sink, rec)
        )
        child.start()
        child.join(60)
        assert child.exitcode == 0, "the inherited sink must refuse, not drop silently"
        sink.submit(rec)  # the parent's sink still works
    finally:
        assert sink.close().logged == 1


def test_unknown_records_are_counted_and_closed_sink_refuses(tmp_path: Path) -> None:
    sink = TelemetrySink(SinkConfig.new(rrd_path=tmp_path / "bad.rrd", flush_interval_s=3600.0))
    sink.submit("not a record")  # type: ignore[arg-type]
    sink.submit(exchanges(1, random.Random(4))[0])
    stats = sink.close()
    assert (stats.errors, stats.logged) == (1, 1)
    with pytest.raises(RuntimeError):
        sink.submit(exchanges(1, random.Random(4))[0])


def test_no_output_is_an_error() -> None:
    with pytest.raises(ValueError, match="no telemetry output"):
        TelemetrySink(SinkConfig.new())


def test_records_module_stays_light() -> None:
    code = (
        "import sys, telemetry.records\n"
        "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('rerun', 'numpy'))\n"
        "print(heavy)\n"
        "sys.exit(1 if heavy else 0)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stdout + done.stderr


def test_record_from_messages_converts_units() -> None:
    sample = Sample(7, 123, 0.1, 0.2, 9_000, 2, 3, 40, -1, Mode.DDPC, Source.FRESH)
    control = Control(7, 123, 456, 789, Mode.DDPC, True, 0.2, (0.5, 0.6))
    rec = ExchangeRecord.from_messages(
        4, sample, control, t_ns=456, r=0.2, t_cloud_recv_ns=456, compute_ns=300
    )
    assert (rec.delay_ns, rec.jitter_ns, rec.serial_rtt_ns) == (9_000_000, 40_000, None)
    assert (rec.applied_index, rec.losses, rec.t_cloud_send_ns, rec.late) == (2, 3, 789, True)
    assert rec.u_f == (0.5, 0.6)
    unanswered = ExchangeRecord.from_messages(
        4, sample, None, t_ns=456, r=0.2, t_cloud_recv_ns=456, skipped=True
    )
    assert (unanswered.u_f, unanswered.t_cloud_send_ns, unanswered.skipped) == ((), None, True)


def test_command_line_options_and_processes(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert sink_config_from_args(parser.parse_args([])) is None
    args = parser.parse_args(
        ["--rerun-save", str(tmp_path / "run.rrd"), "--rerun-serve", "--rerun-recording-id", "abc"]
    )
    config = sink_config_from_args(args, node_ids=(1, 2))
    assert config is not None
    assert (config.recording_id, config.serve, config.serve_host) == ("abc", True, "127.0.0.1")
    assert config.node_ids == (1, 2)
    worker = config.for_process("worker3")
    assert worker.rrd_path == tmp_path / "run.worker3.rrd"
    assert (worker.recording_id, worker.time_origin_ns, worker.serve, worker.name) == (
        "abc",
        config.time_origin_ns,
        False,
        "worker3",
    )
