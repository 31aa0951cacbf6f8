"""The pool's telemetry end to end: a real pool, real UDP on loopback, three fake edges.

The oracle is what the fake edges recorded themselves (:class:`NodeRecord`: per tick
``y``, ``u``, mode, source, the held sequence's ``tau`` and the tick's jitter; per
control sequence received its ``k``, the total delay the edge measured, the cloud
time its stamps carry and its ``late`` flag), never the pool's own figures, which
are only compared with it. The recording is read back with the project's one reader,
:class:`telemetry.analyze.Recording` (Rerun's ``RrdReader``).

* The ``recorded`` fixture: one pool (two workers) writes an ``.rrd`` while three
  nodes bootstrap into DDPC. Halfway, both workers are stopped (SIGSTOP) while the
  edges keep sending, then the edges fall silent for two ticks and the workers
  resume: each worker answers only the newest sample of each node (the older ones
  are *skipped*) and that answer is *late*, so every entity of
  :mod:`telemetry.layout` has rows to check. Four tests check the recording.
* :func:`test_an_unreachable_viewer_leaves_the_loop_alone`: two pools run the same
  three nodes side by side, one without telemetry (the baseline) and one streaming
  to a gRPC endpoint nobody listens on. No wall-clock asserts: the modes, the
  samples left unanswered or answered late (no more than the baseline's, within the
  noise of two pools on two shared cores) and the sink's drop count for that output
  (in the pool's exit summary). Checked by hand to fail when ``submit()`` blocks
  the control path once for half a second.
* :func:`test_the_tap_submits_a_nodes_records_in_k_order_and_flushes_unanswered_ones`:
  the front's :class:`TelemetryTap` alone, sans I/O.

Loop: ball-beam at 50 Hz, N = 20, j = 100 (2N + j - 1 = 139 samples = 2.8 s of
PID), lambda = 0.01, 0.01 rad PRBS dither, as in ``test_pool_e2e``.
"""

from __future__ import annotations

import asyncio
import functools
import itertools
import json
import os
import signal
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from pool_config import Pool, in_ddpc, serve_pool, status_line, write_config

from cloud_pool.front import TelemetryTap
from common.compensator import delay_unit
from common.protocol import Control, Mode, Sample, Source
from lab.fake_edge import FakeEdgeFleet, NodeRecord
from lab.harness import free_port
from telemetry import layout
from telemetry.analyze import Recording
from telemetry.records import ExchangeRecord, Record

IDS = [1, 2, 3]
HORIZON = 20
TS_NS = 20_000_000
REFERENCES = {1: 0.18, 2: 0.2, 3: 0.22}
#: The wire carries microseconds (``Sample.delay_us``, ``jitter_us``): figures the pool
#: derives from them may be this far below the edge's nanoseconds.
US = 1000
#: Float rounding of a nanosecond figure logged in milliseconds.
EPS_NS = 1e-3


def truncated(ns: int, ms: float) -> bool:
    """``ms`` is ``ns`` cut to whole microseconds, as the wire carries it, in milliseconds."""
    return -EPS_NS <= ns - ms * 1e6 < US + EPS_NS


@dataclass
class Served:
    """What one pool run leaves behind, per node and for the pool."""

    fleet: FakeEdgeFleet
    sent: dict[int, npt.NDArray[np.int64]]  # ks of the samples each edge sent, in order
    status: dict[str, Any]  # the pool's status once it had every sample
    summary: dict[str, Any] | None  # the sink's final counters (exit summary), if any

    def node(self, node_id: int) -> dict[str, Any]:
        return status_line(self.status, node_id)


def _sent(fleet: FakeEdgeFleet, node_id: int, silent: range) -> npt.NDArray[np.int64]:
    """The ticks whose sample left the edge: bound (from the first sample), not silenced."""
    rec = fleet.nodes[node_id].record
    assert rec.first_sample_k is not None
    ks = np.array(rec.k, dtype=np.int64)
    sent = ks[(ks >= rec.first_sample_k) & ~np.isin(ks, np.asarray(silent))]
    core = fleet.nodes[node_id].core
    assert core is not None
    # The core built a sample at every bound tick; the silenced ones never left.
    silenced = int(np.isin(ks, np.asarray(silent)).sum())
    assert sent.size == core.counters.samples_sent - silenced, f"node {node_id} was unbound"
    return sent


async def _received_all(pool: Pool, sent: dict[int, npt.NDArray[np.int64]]) -> dict[str, Any]:
    """The pool's status once it counts every sample the edges sent (loopback loses none)."""
    want = {i: int(ks.size) for i, ks in sent.items()}
    async with asyncio.timeout(10):
        while True:
            status = await asyncio.to_thread(pool.status)
            got = {n["node"]: n["samples"] for n in status["nodes"]}
            if got == want:
                return status
            await asyncio.sleep(0.05)  # polling the pool's counters, not a synchronisation


def _edge_counters(served: Served, node_id: int) -> dict[str, Any]:
    """A fake edge's own counters (for failure messages)."""
    core = served.fleet.nodes[node_id].core
    assert core is not None
    drops = {r.value: n for r, n in core.counters.drops.items() if n}
    return {"core": core.counters, "drops": drops, "compensator": core.compensator.counters}


def _exit_summary(log: str) -> dict[str, Any]:
    prefix = "dpccs-cloud: telemetry summary "
    (line,) = [line for line in log.splitlines() if line.startswith(prefix)]
    summary = json.loads(line[len(prefix) :])
    assert isinstance(summary, dict)
    return summary


# --- 1. the recording against the edges' own records -----------------------------------------


async def _bootstrap_stall_and_hold(pool: Pool) -> tuple[FakeEdgeFleet, dict[int, range]]:
    fleet = pool.fleet(IDS)
    await fleet.start()
    await fleet.wait_until(lambda: in_ddpc(fleet, IDS, 25), timeout=30)
    workers = [w["pid"] for w in (await asyncio.to_thread(pool.status))["workers"]]
    at_stop = {i: fleet.nodes[i].k for i in IDS}
    for pid in workers:
        os.kill(pid, signal.SIGSTOP)
    try:
        # Three samples per node pile up in the stopped workers' pipes ...
        await fleet.wait_until(lambda: all(fleet.nodes[i].k >= at_stop[i] + 3 for i in IDS), 5)
        quiet_from = {i: fleet.nodes[i].k for i in IDS}
        for i in IDS:
            fleet.pause(i)
        # ... and the newest of them ages two periods: its answer will be late.
        await fleet.wait_until(lambda: all(fleet.nodes[i].k >= quiet_from[i] + 2 for i in IDS), 5)
    finally:
        for pid in workers:
            os.kill(pid, signal.SIGCONT)
    silent = {i: range(quiet_from[i] + 1, fleet.nodes[i].k + 1) for i in IDS}
    for i in IDS:
        fleet.pause(i, False)
    # Two silent ticks are a gap the worker fills: DDPC goes on (max_gap is 5).
    await fleet.wait_until(lambda: in_ddpc(fleet, IDS, 50), timeout=30)
    await fleet.stop()
    return fleet, silent


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Served, Recording]:
    tmp = tmp_path_factory.mktemp("recorded")
    rrd = tmp / "run.rrd"
    config = write_config(tmp, IDS, lifetime_s=3.0, horizon=HORIZON, references=REFERENCES)

    async def scenario(pool: Pool) -> Served:
        fleet, silent = await _bootstrap_stall_and_hold(pool)
        sent = {i: _sent(fleet, i, silent[i]) for i in IDS}
        return Served(fleet, sent, await _received_all(pool, sent), None)

    with serve_pool(config, "--rrd", str(rrd), "--log-level", "INFO") as pool:
        served = asyncio.run(scenario(pool))
        served.summary = _exit_summary(pool.stop())
    return served, Recording([rrd])


def _rows(rec: Recording, node: int, leaf: str) -> tuple[npt.NDArray[np.int64], list[Any]]:
    """An entity's ``k`` and each row's values, sorted by ``k``; every ``k`` once."""
    series = rec.get(layout.node_path(node, leaf))
    assert series is not None, f"node {node}: no {leaf}"
    assert series.k is not None, f"node {node}: {leaf} has no k timeline"
    assert np.unique(series.k).size == series.k.size, f"node {node}: {leaf} repeats a k"
    values = [series.values[a:b] for a, b in itertools.pairwise(series.offsets.tolist())]
    return series.k, values


def _lane(rec: Recording, node: int, leaf: str, at: npt.NDArray[np.int64]) -> list[Any]:
    """A sparse entity's value at each ``k`` of ``at``: its last row at or before it."""
    k, values = _rows(rec, node, leaf)
    index = np.searchsorted(k, at, side="right") - 1
    assert (index >= 0).all(), f"node {node}: {leaf} starts after the first sample"
    return [values[i][0] for i in index.tolist()]


def _losses(rec: NodeRecord) -> dict[int, int]:
    """The edge's loss counter after each tick: ticks without a fresh sequence once one came."""
    out: dict[int, int] = {}
    count = 0
    started = False
    for k, source in zip(rec.k, rec.source, strict=True):
        if source == Source.FRESH:
            started = True
        elif started:
            count += 1
        out[k] = count
    return out


def test_every_entity_has_a_row_per_sample_the_pool_received(
    recorded: tuple[Served, Recording],
) -> None:
    served, rec = recorded
    leaves = (*layout.DENSE_LEAVES, *layout.POINT_LEAVES, *layout.STATE_LEAVES)
    for i in IDS:
        missing = [
            leaf
            for leaf in (*leaves, *layout.TEXT_LEAVES)
            if rec.get(layout.node_path(i, leaf)) is None
        ]
        assert not missing, f"node {i}: {missing}"
        sent = served.sent[i]
        assert served.node(i)["samples"] == sent.size
        for leaf in layout.DENSE_LEAVES:
            k, _ = _rows(rec, i, leaf)
            np.testing.assert_array_equal(k, sent, err_msg=f"node {i}: {leaf}")
    for path in (layout.POOL_NODES_SERVED, layout.POOL_PACKETS_IN, layout.POOL_PACKETS_OUT,
                 layout.POOL_WORKER_RESTARTS, layout.pool_worker_load_path(0),
                 layout.pool_worker_load_path(1), layout.telemetry_stat_path("pool", "logged"),
                 ):  # fmt: skip
        assert rec.get(path) is not None, path
    served_nodes = rec.get(layout.POOL_NODES_SERVED)
    assert served_nodes is not None and max(served_nodes.values) == len(IDS)
    summary = served.summary
    assert summary is not None
    assert summary["submitted"] == summary["logged"] >= sum(s.size for s in served.sent.values())
    assert (summary["dropped"], summary["errors"], summary["bad_stamps"]) == (0, 0, 0)
    assert summary["outputs"]["file"]["records_dropped"] == 0


def test_signals_and_applied_elements_match_the_edges(recorded: tuple[Served, Recording]) -> None:
    served, rec = recorded
    for i in IDS:
        edge = served.fleet.nodes[i].record
        at = {k: j for j, k in enumerate(edge.k)}
        sent = served.sent[i]
        k, output = _rows(rec, i, layout.OUTPUT)
        assert [list(v) for v in output] == [[edge.y[at[kk]], REFERENCES[i]] for kk in sent]
        k, inputs = _rows(rec, i, layout.INPUT)
        by_k = dict(zip(k.tolist(), inputs, strict=True))
        assert [v[0] for v in inputs] == [edge.u[at[kk]] for kk in sent]
        received = set(edge.control_k)
        for kk in received:  # every sequence the edge got is in the recording, all of it
            assert np.isfinite(by_k[kk][1:]).sum() == HORIZON, (i, kk)
        # The element applied: the edge's own u at tick k is element applied_index of
        # the sequence it held, the one answering sample k - 1 - applied_index (the
        # compensator aligns element 0 with the tick after the sample).
        _, taus = _rows(rec, i, layout.TAU)
        checked = 0
        for kk, (_, applied) in zip(sent.tolist(), taus, strict=True):
            if np.isnan(applied):
                assert edge.source[at[kk]] in (Source.NONE, Source.EXHAUSTED), (i, kk)
                continue
            held = kk - 1 - int(applied)
            assert held in received, (i, kk, held)
            assert edge.u[at[kk]] == by_k[held][1 + int(applied)], (i, kk)
            checked += 1
        assert checked >= 0.9 * sent.size
        # The stall made the edges walk along their sequences: elements past the first.
        assert max(v[1] for v in taus if not np.isnan(v[1])) >= 2


def test_delays_and_tau_match_what_the_edges_measured(recorded: tuple[Served, Recording]) -> None:
    served, rec = recorded
    for i in IDS:
        edge = served.fleet.nodes[i].record
        at = {k: j for j, k in enumerate(edge.k)}
        got = {k: j for j, k in enumerate(edge.control_k)}  # sequence k -> its entry
        sent = served.sent[i]
        _, delays = _rows(rec, i, layout.DELAY)
        _, taus = _rows(rec, i, layout.TAU)
        split = 0
        for kk, (total, up, cloud, down), (tau, applied) in zip(
            sent.tolist(), delays, taus, strict=True
        ):
            if kk in got:  # this sample's own exchange
                assert abs(cloud * 1e6 - edge.cloud_ns[got[kk]]) < EPS_NS, (i, kk)
                if not np.isnan(up):  # the edge's t3 came back (answered_k == k)
                    round_trip = (up + cloud + down) * 1e6
                    assert truncated(edge.delay_ns[got[kk]], round_trip / 1e6), (i, kk)
                    split += 1
            elif kk < edge.control_k[-1]:  # (answers after the edges closed do not count)
                assert np.isnan(cloud) and np.isnan(up), (i, kk, _edge_counters(served, i))
            fresh = edge.source[at[kk]] == Source.FRESH
            assert np.isnan(total) != fresh and np.isnan(tau) != fresh, (i, kk)
            if fresh:
                # Sample k reports the delay measured on the sequence it applies fresh,
                # the one answering sample k - 1 - applied (answered_k, one sample late).
                measured = edge.delay_ns[got[kk - 1 - int(applied)]]
                assert truncated(measured, total), (i, kk)
                assert tau == edge.tau[at[kk]] == delay_unit(measured, TS_NS), (i, kk)
        # Nearly every exchange is split: only a sequence that came after the next tick
        # (the late ones) is reported one sample later than its answered_k.
        assert split >= 0.9 * len(got), (i, split, len(got))
        # Same clock on both sides (one machine): the offset estimate is the path's
        # asymmetry, never more than half the round trip of the exchange it came from.
        _, offsets = _rows(rec, i, layout.DELAY_OFFSET)
        bound_ms = max(d - c for d, c in zip(edge.delay_ns, edge.cloud_ns, strict=True)) / 2e6
        assert max(abs(v[0]) for v in offsets) <= bound_ms + US / 1e6


def test_timing_losses_modes_and_sources_match_the_edges(
    recorded: tuple[Served, Recording],
) -> None:
    served, rec = recorded
    for i in IDS:
        edge = served.fleet.nodes[i].record
        at = {k: j for j, k in enumerate(edge.k)}
        sent = served.sent[i]
        got = set(edge.control_k)
        _, timing = _rows(rec, i, layout.TIMING)
        for kk, (jitter, serial_rtt, compute) in zip(sent.tolist(), timing, strict=True):
            assert truncated(edge.jitter_ns[at[kk]], jitter), (i, kk)
            assert np.isnan(serial_rtt)  # a fake edge has no drive
            assert kk not in got or compute >= 0, (i, kk)  # the worker timed what it answered
        losses = _losses(edge)
        assert _lane(rec, i, layout.LOSSES, sent) == [float(losses[kk]) for kk in sent]
        assert losses[int(sent[-1])] > 0
        modes = _lane(rec, i, layout.MODE, sent)
        assert modes == [Mode(edge.mode[at[kk]]).name for kk in sent]
        assert {"PID", "DDPC"} <= set(modes)
        sources = _lane(rec, i, layout.SOURCE, sent)
        assert sources == [Source(edge.source[at[kk]]).name for kk in sent]


def test_skipped_late_events_and_binds(recorded: tuple[Served, Recording]) -> None:
    served, rec = recorded
    for i in IDS:
        edge = served.fleet.nodes[i].record
        line = served.node(i)
        got = list(edge.control_k)
        # Answers after the edges closed reached no edge: the oracle ends at the last one.
        last = got[-1]
        late = [k for k, flag in zip(got, edge.late, strict=True) if flag]
        k_late, _ = _rows(rec, i, layout.LATE)
        assert [k for k in k_late.tolist() if k <= last] == late, f"node {i}: vs {late}"
        assert late and line["late"] == k_late.size
        # Skipped: sent, never answered.
        unanswered = [k for k in served.sent[i].tolist() if k < last and k not in set(got)]
        k_skipped, _ = _rows(rec, i, layout.SKIPPED)
        assert [k for k in k_skipped.tolist() if k < last] == unanswered, f"node {i}"
        # The pool's count: skipped by a worker, or never routed to one (none alive yet).
        assert unanswered and line["skipped"] + line["unrouted"] == k_skipped.size

        k_events, texts = _rows(rec, i, layout.EVENTS)
        first_ddpc = next(k for k, m in zip(got, edge.control_mode, strict=True) if m == Mode.DDPC)
        assert k_events.tolist() == [first_ddpc]
        assert list(texts[0]) == ["PID → DDPC: 2N+j samples collected"]

        bind = rec.get(layout.node_path(i, layout.BIND))
        assert bind is not None
        tuple_ = str(served.fleet.nodes[i].local)  # loopback: internal = mapped
        binds = bind.strings()
        assert binds[0] == f"created: internal {tuple_}, mapped {tuple_}"
        assert all(t == f"renewed: internal {tuple_}, mapped {tuple_}" for t in binds[1:])


# --- 2. a viewer that is down ----------------------------------------------------------------


def _attached(telemetry: dict[str, Any] | None) -> bool:
    """No sink, or every output has handed a batch to Rerun."""
    return telemetry is None or all(o["batches_sent"] > 0 for o in telemetry["outputs"].values())


async def _workers_up(pools: list[Pool]) -> None:
    """Until every worker runs: before that a pool keeps samples without answering them."""
    async with asyncio.timeout(20):
        for pool in pools:
            while not await asyncio.to_thread(pool.workers_alive):
                await asyncio.sleep(0.05)  # polling the pool's status, not a synchronisation


async def _run_side_by_side(pools: list[Pool]) -> list[Served]:
    # Both pools start from the same state: the first's workers are older otherwise.
    await _workers_up(pools)
    fleets = [pool.fleet(IDS) for pool in pools]
    for fleet in fleets:
        await fleet.start()
    for fleet in fleets:
        await fleet.wait_until(functools.partial(in_ddpc, fleet, IDS, 25), timeout=30)
    # Two more seconds of DDPC, counted in the baseline's ticks.
    ref = fleets[0].nodes[IDS[0]]
    target = ref.k + 100
    await fleets[0].wait_until(lambda: ref.k >= target, timeout=20)
    # Rerun tries ~5 s to attach to an endpoint that is down before it takes data:
    # the loop must also run while Rerun holds (and retries) what it was handed.
    async with asyncio.timeout(20):
        for pool in pools:
            while not _attached((await asyncio.to_thread(pool.status))["telemetry"]):
                await asyncio.sleep(0.05)  # polling the pool's counters, not a synchronisation
    target = ref.k + 50
    await fleets[0].wait_until(lambda: ref.k >= target, timeout=20)
    for fleet in fleets:
        await fleet.stop()
    out = []
    for pool, fleet in zip(pools, fleets, strict=True):
        sent = {i: _sent(fleet, i, range(0)) for i in IDS}
        out.append(Served(fleet, sent, await _received_all(pool, sent), None))
    return out


#: Ticks at the start of a run left out of the comparison: a pool's first samples wait
#: for its worker's first step, and two pools starting at once leave up to ~15 of them
#: unanswered, with or without telemetry.
WARM_UP_TICKS = 25
#: How far the viewer-down pool may fall behind the baseline, as a share of the samples.
#: Both pools and all six fake edges share two loaded cores: a stall that hits one pool
#: and not the other costs it 15 samples per 100 ms (seen: 13 more either way). A
#: control path waiting on the dead endpoint would cost seconds' worth (Rerun tries
#: for 5 s to attach) and drive the edges to their fallback.
SLACK = 0.05
#: Ticks off DDPC after the switch the viewer-down pool may have beyond the baseline's:
#: when the test process itself is starved the fake edges skip ticks, the gap restarts
#: the bootstrap in both pools, and the two recover a few ticks apart. One bootstrap
#: more in the viewer-down pool alone is 2N + j = 139 ticks.
OFF_DDPC_SLACK = 50


@dataclass(frozen=True)
class Misses:
    """How a run's loop fared, by the edges' own records (the warm-up ticks left out)."""

    samples: int  # sent by the edges
    unanswered: int  # no sequence answered them (answers in flight at the end aside)
    late: int  # sequences flagged late
    off_ddpc: int  # ticks after the first DDPC tick under anything else

    @classmethod
    def of(cls, served: Served) -> Misses:
        samples = unanswered = late = off = 0
        for i in IDS:
            rec = served.fleet.nodes[i].record
            got = set(rec.control_k)
            last = max(got)
            window = [k for k in served.sent[i].tolist() if WARM_UP_TICKS <= k < last]
            samples += served.sent[i].size
            unanswered += sum(1 for k in window if k not in got)
            late += sum(1 for k, flag in zip(rec.control_k, rec.late, strict=True)
                        if flag and k >= WARM_UP_TICKS)  # fmt: skip
            switch = next(j for j, m in enumerate(rec.mode) if m == Mode.DDPC)
            off += sum(1 for m in rec.mode[switch:] if m != Mode.DDPC)
        return cls(samples, unanswered, late, off)


@pytest.mark.timeout(120)
def test_an_unreachable_viewer_leaves_the_loop_alone(tmp_path: Path) -> None:
    url = f"rerun+http://127.0.0.1:{free_port(socket.SOCK_STREAM)}/proxy"
    configs = []
    for name in ("baseline", "down"):
        (tmp_path / name).mkdir()
        configs.append(
            write_config(tmp_path / name, IDS, workers=1, horizon=HORIZON, references=REFERENCES)
        )
    with serve_pool(configs[0]) as base, serve_pool(configs[1], "--rerun-connect", url) as down:
        baseline, streamed = asyncio.run(_run_side_by_side([base, down]))
        during = streamed.status["telemetry"]
        streamed.summary = _exit_summary(down.stop())
        assert baseline.status["telemetry"] is None

    for served in (baseline, streamed):  # every node reached DDPC
        assert all(Mode.DDPC in served.fleet.nodes[i].record.mode for i in IDS)
    cloud = [[s.cloud_ms_p50 for s in served.fleet.summary()] for served in (baseline, streamed)]
    print(f"cloud time p50 per node (ms), baseline {cloud[0]}, viewer down {cloud[1]}")
    # Stayed in DDPC, every sample answered in time: no worse than the baseline, which
    # ran the same nodes at the same time from the same event loop.
    with_viewer, without = Misses.of(streamed), Misses.of(baseline)
    print(f"viewer down {with_viewer}\nbaseline    {without}")
    allowed = SLACK * without.samples
    assert with_viewer.off_ddpc <= without.off_ddpc + OFF_DDPC_SLACK, (with_viewer, without)
    assert with_viewer.unanswered <= without.unanswered + allowed, (with_viewer, without)
    assert with_viewer.late <= without.late + allowed, (with_viewer, without)

    # Every exchange reached the sink, none reached the viewer, and the sink says so.
    summary = streamed.summary
    assert summary is not None
    samples = sum(s.size for s in streamed.sent.values())
    # While running: handed to Rerun, unconfirmed; at the end: counted as dropped.
    assert during is not None and set(during["outputs"]) == {"connect"}
    assert during["outputs"]["connect"]["records_pending"] > 0, during
    assert during["outputs"]["connect"]["records_dropped"] == 0, during
    assert summary["dropped"] == 0 and summary["submitted"] == summary["logged"] >= samples
    connect = summary["outputs"]["connect"]
    assert connect["records_dropped"] == summary["logged"], connect
    assert connect["records_pending"] == 0


# --- the tap's order, sans I/O ------------------------------------------------------------------


class _ListSink:
    def __init__(self) -> None:
        self.records: list[Record] = []

    def submit(self, record: Record) -> None:
        self.records.append(record)


def _sample(k: int, answered_k: int, delay_us: int = 1500) -> Sample:
    return Sample(k, k * TS_NS, 0.01, 0.2, delay_us, 0, 0, 0, -1, Mode.DDPC, Source.FRESH,
                  answered_k)  # fmt: skip


def _control(k: int) -> Control:
    return Control(
        k, k * TS_NS, k * TS_NS + 100, k * TS_NS + 200, Mode.DDPC, False, 0.2, (0.0,) * 3
    )


def test_the_tap_submits_a_nodes_records_in_k_order_and_flushes_unanswered_ones() -> None:
    """An answer whose t3 is still due, then a stall: the skipped records queue behind it."""
    sink = _ListSink()
    tap = TelemetryTap(sink)  # type: ignore[arg-type]
    tap.sample(1, _sample(10, 8), 0, 0.2)
    tap.answer(1, 10, _control(10), 1000)  # waits for the edge's t3 of exchange 10
    for k in (11, 12, 13):  # the edge got no answer yet: answered_k stays 9
        tap.sample(1, _sample(k, 9), 0, 0.2)
    tap.answer(1, 13, _control(13), 1000)  # 11 and 12 skipped
    assert sink.records == []  # nothing may overtake exchange 10
    tap.sample(1, _sample(14, 10), 0, 0.2)  # t3 of 10 arrives
    tap.sample(1, _sample(15, 13), 0, 0.2)
    tap.flush()  # 14 and 15 never answered: recorded without an answer
    recs = [r for r in sink.records if isinstance(r, ExchangeRecord)]
    assert [r.k for r in recs] == [10, 11, 12, 13, 14, 15]
    assert [r.skipped for r in recs] == [False, True, True, False, False, False]
    assert recs[0].t_edge_recv_ns == 10 * TS_NS + 1500 * 1000
    assert recs[3].t_edge_recv_ns == 13 * TS_NS + 1500 * 1000
    assert [r.t_cloud_send_ns is None for r in recs] == [False, True, True, False, True, True]
