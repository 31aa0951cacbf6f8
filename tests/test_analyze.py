"""Delay and control metrics on known signals, and ``dpccs-analyze`` on a synthetic
recording whose delays the fake edges noted down independently."""

from __future__ import annotations

import json
import math
import random
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

from common.compensator import delay_unit
from common.delay import BadStamps, DelayEstimator, ExchangeStamps
from common.protocol import Mode, Source
from telemetry.analyze import Recording, analyze, format_report, main
from telemetry.metrics import (
    OffsetFilter,
    change_points,
    counter_increase,
    delay_stats,
    delay_units,
    step_metrics,
    tau_histogram,
)
from telemetry.records import ExchangeRecord
from telemetry.sink import SinkConfig, TelemetrySink

MS = 1_000_000
TS_S = 0.02
TS = 20 * MS

# --- metrics on known signals ------------------------------------------------------------


def test_first_order_step() -> None:
    """y = 1 - exp(-t/T): rise 10-90 % = T ln 9, 2 % settling = T ln 50, IAE = T, ISE = T/2."""
    tc = 0.5
    t = np.linspace(0.0, 20 * tc, 200_001)
    m = step_metrics(t, 1.0 - np.exp(-t / tc), 1.0)
    assert m.rise_time_s == pytest.approx(tc * math.log(9), rel=1e-6)
    assert m.settling_time_s == pytest.approx(tc * math.log(50), rel=1e-6)
    assert m.overshoot_pct == 0.0
    assert m.iae == pytest.approx(tc, rel=1e-6)
    assert m.ise == pytest.approx(tc / 2, rel=1e-6)
    assert m.steady_state_error == pytest.approx(0.0, abs=1e-3)
    assert (m.y0, m.target) == (0.0, 1.0)


def test_first_order_step_downwards_and_offset() -> None:
    """The same figures for a step from 0.3 down to 0.1, ending 0.01 short (a steady error)."""
    tc = 0.2
    t = np.linspace(0.0, 30 * tc, 300_001)
    y = 0.11 + (0.3 - 0.11) * np.exp(-t / tc)
    m = step_metrics(t, y, 0.1)
    # 10 % and 90 % of the 0.2 step are reached when the decay has 0.19 - 0.02 and 0.19 - 0.18 left.
    t10 = -tc * math.log((0.19 - 0.02) / 0.19)
    t90 = -tc * math.log((0.19 - 0.18) / 0.19)
    assert m.rise_time_s == pytest.approx(t90 - t10, rel=1e-5)
    assert m.settling_time_s is None  # 0.01 off is outside the 2 % band (0.004)
    assert m.steady_state_error == pytest.approx(-0.01, abs=1e-6)


def test_second_order_overshoot_and_settling() -> None:
    zeta, wn = 0.5, 2.0
    wd = wn * math.sqrt(1 - zeta**2)
    t = np.linspace(0.0, 30.0, 600_001)
    env = np.exp(-zeta * wn * t)
    y = 1 - env * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))
    m = step_metrics(t, y, 1.0)
    assert m.overshoot_pct == pytest.approx(
        100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)), rel=1e-6
    )
    last_out = t[np.flatnonzero(np.abs(1 - y) > 0.02)[-1]]
    assert m.settling_time_s == pytest.approx(last_out, abs=1e-4)


def test_zero_step_and_short_segments() -> None:
    m = step_metrics([0.0, 0.02, 0.04], [0.2, 0.21, 0.2], 0.2)
    assert (m.rise_time_s, m.overshoot_pct, m.settling_time_s) == (None, None, None)
    assert m.iae == pytest.approx(0.02 * 0.01)
    one = step_metrics([0.0], [0.0], 1.0)
    assert (one.iae, one.ise, one.steady_state_error) == (0.0, 0.0, 1.0)
    with pytest.raises(ValueError):
        step_metrics([], [], 1.0)


def test_delay_stats_match_numpy() -> None:
    d = np.random.default_rng(5).gamma(3.0, 4.0, 10_001)
    s = delay_stats(d)
    assert s is not None
    assert (s.n, s.max_ms, s.min_ms) == (d.size, d.max(), d.min())
    assert s.mean_ms == pytest.approx(d.mean())
    assert s.p99_ms == np.percentile(d, 99)
    assert delay_stats([]) is None


def test_counters_histograms_and_change_points() -> None:
    k = [0, 10, 20, 30]
    losses = [2, 5, 1, 4]  # the edge restarted between k=10 and k=20
    assert counter_increase(k, losses, 0, 30) == 3 + 1 + 3
    assert counter_increase(k, losses, 10, 20) == 1
    assert counter_increase(k, losses, -5, 0) == 2
    assert tau_histogram([1, 0, 1, 3]) == {0: 1, 1: 2, 3: 1}
    assert change_points([0.2, 0.2, 0.3, 0.3, 0.2]).tolist() == [2, 4]


def test_delay_units_round_like_the_compensator() -> None:
    delays = np.array([0, 1, TS // 2 - 1, TS // 2, TS // 2 + 1, 3 * TS // 2, 7 * TS + 3])
    assert delay_units(delays, TS).tolist() == [delay_unit(int(d), TS) for d in delays]


def test_offset_filter_equals_the_scalar_estimator() -> None:
    """Three nodes' exchanges in batches cut anywhere (a node may be absent from one):
    each node's figures are those of its own scalar estimator."""
    rng = np.random.default_rng(11)
    nodes = (4, 1, 9)
    n = 300
    for window in (1, 4, 64):
        stamps = {}
        for node in nodes:
            t0 = np.cumsum(rng.integers(1, 5, n)) * MS
            up, cloud, down = (rng.integers(0, 6, n) * 100_000 for _ in range(3))
            t1 = t0 + up + node * MS + rng.integers(-2, 3, n)
            t2 = t1 + cloud
            t3 = t0 + up + cloud + down
            t3 = np.where(rng.random(n) < 0.05, t0 - 1, t3)  # impossible stamps, refused
            stamps[node] = (t0, t1, t2, t3)
        vectorised = OffsetFilter(window)
        got: dict[int, list[tuple[bool, int, int, int]]] = {node: [] for node in nodes}
        cuts = {4: [0, 1, 50, 51, 170, n], 1: [0, 0, 60, 61, 200, n], 9: [0, 2, 2, 130, 131, n]}
        for batch in range(5):
            rows = [(node, *cuts[node][batch : batch + 2]) for node in nodes]
            node_col = np.concatenate([np.full(b - a, node) for node, a, b in rows])
            split = vectorised.update(
                node_col,
                *(np.concatenate([stamps[node][i][a:b] for node, a, b in rows]) for i in range(4)),
            )
            figures = zip(
                node_col.tolist(),
                split.valid.tolist(),
                split.uplink_ns.tolist(),
                split.downlink_ns.tolist(),
                split.offset_est_ns.tolist(),
                strict=True,
            )
            for node, *fig in figures:
                got[node].append(tuple(fig))  # type: ignore[arg-type]
        for node in nodes:
            reference = DelayEstimator(window)
            assert len(got[node]) == n
            for i in range(n):
                want = reference.update(ExchangeStamps(*(int(a[i]) for a in stamps[node])))
                if isinstance(want, BadStamps):
                    assert not got[node][i][0]
                    continue
                assert got[node][i] == (True, want.uplink_ns, want.downlink_ns, want.offset_est_ns)
    with pytest.raises(ValueError, match="contiguous"):
        one = np.zeros(3, dtype=np.int64)
        OffsetFilter(4).update(np.array([1, 2, 1]), one, one, one, one)


# --- dpccs-analyze on a synthetic recording --------------------------------------------

TICKS = 500  # 10 s
SWITCH_K = 150
STEP_K = 300
TAU_S = 0.5  # the fake plant's first-order time constant


def fake_edge(node: int, seed: int) -> tuple[list[ExchangeRecord], list[int], list[int]]:
    """A node whose y is a first-order response to r; returns its records and, as the
    edge itself noted them, the delays it measured (ns) and the tick of each."""
    rng = random.Random(seed)
    recs = []
    measured: list[int] = []
    measured_at: list[int] = []
    losses = 0
    last: int | None = None
    y = 0.0
    for k in range(TICKS):
        r = 0.2 if k < STEP_K else 0.3
        lost = rng.random() < 0.03
        losses += lost
        fresh = not lost and last is not None
        if fresh:
            assert last is not None
            measured.append(last)
            measured_at.append(k)
        recs.append(
            ExchangeRecord(
                node_id=node,
                k=k,
                t_ns=k * TS,
                y=y,
                r=r,
                u=0.0,
                mode=Mode.PID if k < SWITCH_K else Mode.DDPC,
                source=Source.FRESH if fresh else Source.CONTINUED,
                u_f=(0.0,) * 4,
                t_edge_send_ns=k * TS,
                t_cloud_recv_ns=k * TS + 3 * MS,
                t_cloud_send_ns=k * TS + 4 * MS,
                delay_ns=last if fresh else None,
                losses=losses,
            )
        )
        last = rng.randint(4 * MS, 70 * MS)
        y = r + (y - r) * math.exp(-TS_S / TAU_S)
    return recs, measured, measured_at


@dataclass(frozen=True)
class Run:
    """The recording files of one synthetic run and, per node, what its fake edge noted."""

    paths: list[Path]
    edges: dict[int, tuple[list[ExchangeRecord], list[int], list[int]]]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    path = tmp_path_factory.mktemp("analyze") / "run.rrd"
    base = replace(SinkConfig.new(rrd_path=path, flush_interval_s=3600.0), time_origin_ns=0)
    edges = {node: fake_edge(node, node) for node in (1, 2)}
    # Two processes of one run, one node each: the analysis merges their files.
    paths = []
    for node, (recs, _, _) in edges.items():
        config = base.for_process(f"w{node}")
        with TelemetrySink(config) as sink:
            for rec in recs:
                sink.submit(rec)
        assert config.rrd_path is not None
        paths.append(config.rrd_path)
    return Run(paths, edges)


def test_delay_table_matches_what_the_edges_measured(run: Run) -> None:
    report = analyze(Recording(run.paths))
    edges = run.edges
    assert [n.node_id for n in report.nodes] == [1, 2]
    everything = []
    for node in report.nodes:
        recs, measured, _ = edges[node.node_id]
        want = np.array(measured) / 1e6
        everything.append(want)
        assert node.delay is not None
        assert node.delay.n == want.size
        assert node.delay.max_ms == want.max()
        assert node.delay.min_ms == want.min()
        assert node.delay.mean_ms == pytest.approx(want.mean(), rel=1e-12)
        assert node.delay.p99_ms == pytest.approx(np.percentile(want, 99), rel=1e-12)
        assert node.loss_rate == pytest.approx((recs[-1].losses - recs[0].losses) / (TICKS - 1))
        assert node.tau_histogram == dict(
            sorted(tau_histogram([delay_unit(d, TS) for d in measured]).items())
        )
        assert node.samples == TICKS
    assert report.delay_all is not None
    assert report.delay_all.n == sum(w.size for w in everything)
    assert report.sample_period_s == TS_S
    assert report.period_s is None  # 10 s is not long


def test_periods_group_the_table(run: Run) -> None:
    report = analyze(Recording(run.paths), period_s=2.0)
    edges = run.edges
    for node in report.nodes:
        _, measured, at = edges[node.node_id]
        assert len(node.periods) == 5
        for i, row in enumerate(node.periods):
            want = [
                d / 1e6 for d, k in zip(measured, at, strict=True) if i * 100 <= k < i * 100 + 100
            ]
            assert row.delay is not None
            assert (row.delay.n, row.delay.max_ms) == (len(want), max(want))
            assert row.start_s == pytest.approx(2.0 * i)


def test_segments_at_reference_change_and_switch(run: Run) -> None:
    report = analyze(Recording(run.paths))
    segs = report.nodes[0].segments
    assert [(s.k, s.events, s.mode) for s in segs] == [
        (0, ["start"], "PID"),
        (SWITCH_K, ["mode → DDPC"], "DDPC"),
        (STEP_K, ["r → 0.3"], "DDPC"),
    ]
    step = segs[2].metrics
    # Sampled first order: crossings are interpolated between 20 ms samples.
    assert step.rise_time_s == pytest.approx(TAU_S * math.log(9), abs=TS_S / 4)
    assert step.settling_time_s == pytest.approx(TAU_S * math.log(50), abs=TS_S / 4)
    assert step.overshoot_pct == 0.0
    assert step.y0 == pytest.approx(0.2, abs=1e-4)
    assert step.target == 0.3
    switch = segs[1].metrics
    assert (switch.rise_time_s, switch.overshoot_pct, switch.settling_time_s) == (None, None, None)
    assert switch.iae > 0


def test_command_line(run: Run, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    paths = [str(p) for p in run.paths]
    assert main([*paths, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [n["node_id"] for n in out["nodes"]] == [1, 2]
    assert set(out["nodes"][0]["delay"]) == {"n", "max_ms", "min_ms", "mean_ms", "p99_ms"}
    assert out["nodes"][0]["segments"][1]["metrics"]["rise_time_s"] is None

    assert main([*paths, "--plots", str(tmp_path / "fig")]) == 0
    text = capsys.readouterr().out
    assert "p99" in text and "tau histogram" in text
    assert sorted(p.name for p in (tmp_path / "fig").iterdir()) == [
        "delays.png",
        "node-1.png",
        "node-2.png",
    ]
    assert main([str(tmp_path / "missing.rrd")]) == 2
    with pytest.raises(SystemExit) as help_exit:
        main(["--help"])
    assert help_exit.value.code == 0


def test_files_of_different_runs_are_refused(run: Run, tmp_path: Path) -> None:
    other = tmp_path / "other.rrd"
    with TelemetrySink(SinkConfig.new(rrd_path=other, flush_interval_s=3600.0)) as sink:
        sink.submit(fake_edge(3, 3)[0][0])
    first = run.paths[0]
    with pytest.raises(ValueError, match="2 recordings"):
        Recording([first, other])
    assert main([str(first), str(other)]) == 1


def test_text_report_lists_every_node(run: Run) -> None:
    text = format_report(analyze(Recording(run.paths)))
    assert text.count("mode → DDPC") == 2
