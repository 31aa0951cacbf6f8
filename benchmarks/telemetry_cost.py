"""CPU cost of telemetry per node-sample, and recording size per node-hour.

Feeds synthetic exchange records for ``--nodes`` nodes at ``--rate`` Hz, paced
in real time (the sink batches by wall-clock interval, so an unpaced feed
would make batches larger and the cost look smaller than it is), through a
:class:`telemetry.sink.TelemetrySink` into an ``.rrd`` file.

CPU is process CPU time (``time.process_time``: every thread, Rerun's Rust
threads included). The run is done twice with the same paced loop: once
building the records and throwing them away (baseline), once submitting them
to the sink; telemetry's cost is the difference, so building records (which
the pool does anyway) and the pacing loop are not counted. The recording size
per node-hour is extrapolated linearly from the measured run.

``--json`` prints one object with these keys:

``nodes``, ``rate_hz``, ``seconds``, ``flush_interval_s``
    The load and the sink's batching interval (``null``: adaptive).
``samples``
    Node-samples submitted in the measured run.
``cpu_baseline_s``, ``cpu_sink_s``
    Process CPU time of the baseline run and of the run with the sink
    (including ``close()``, excluding opening the sink).
``cpu_setup_s``
    Process CPU time to open the sink (threads, blueprint), once per run.
``cpu_per_sample_us``
    ``(cpu_sink_s - cpu_baseline_s) / samples``, µs.
``core_fraction``
    Telemetry's share of one core: CPU difference over the run's wall time.
``target_core_fraction``
    The target (0.05) and ``meets_target`` whether ``core_fraction`` is below it.
``submit_us``
    Mean caller-thread time of one ``submit()`` (the control-path cost), µs.
``record_build_us``
    Caller-thread time to build one :class:`~telemetry.records.ExchangeRecord`
    from ready values, µs (the pool pays it, not the sink).
``record_from_messages_us``
    The same with :meth:`~telemetry.records.ExchangeRecord.from_messages` from a
    decoded ``Sample`` and ``Control``, as the pool builds them, µs.
``dropped``, ``logged``, ``batches``
    The sink's counters at the end.
``rrd_bytes``
    Size of the recording written.
``rrd_bytes_per_node_hour``
    ``rrd_bytes / (nodes * seconds / 3600)``, extrapolated.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from common.protocol import Control, Mode, Sample, Source
from telemetry.records import ExchangeRecord
from telemetry.sink import SinkConfig, TelemetrySink

TARGET_CORE_FRACTION = 0.05
HORIZON = 10


def _records(
    nodes: int, rate_hz: float, rng: random.Random
) -> Callable[[int, int], list[ExchangeRecord]]:
    """A factory of the records of tick ``k`` for every node, with plausible figures."""
    period_ns = round(1e9 / rate_hz)
    losses = [0] * nodes

    def tick(k: int, now_ns: int) -> list[ExchangeRecord]:
        out = []
        for node in range(nodes):
            lost = rng.random() < 0.005
            losses[node] += lost
            # A floor plus exponential queueing per direction: mean total about 15 ms,
            # within the paper's measured 6-23 ms.
            up = 3_000_000 + round(rng.expovariate(1 / 4_000_000))
            down = 3_000_000 + round(rng.expovariate(1 / 4_000_000))
            compute = rng.randint(200_000, 900_000)
            t0 = k * period_ns
            t1 = t0 + 40_000_000_000 + up  # the cloud clock is 40 s ahead
            t2 = t1 + compute
            y = 0.2 + 0.01 * rng.random()
            out.append(
                ExchangeRecord(
                    node_id=node,
                    k=k,
                    t_ns=now_ns,
                    y=y,
                    r=0.2,
                    u=0.1 * rng.random(),
                    mode=Mode.DDPC,
                    source=Source.CONTINUED if lost else Source.FRESH,
                    u_f=tuple(rng.random() for _ in range(HORIZON)),
                    t_edge_send_ns=t0,
                    t_cloud_recv_ns=t1,
                    t_cloud_send_ns=t2,
                    t_edge_recv_ns=t0 + up + compute + down,
                    compute_ns=compute,
                    delay_ns=up + compute + down,
                    applied_index=1,
                    losses=losses[node],
                    jitter_ns=rng.randint(0, 200_000),
                    serial_rtt_ns=rng.randint(800_000, 1_200_000),
                )
            )
        return out

    return tick


def _paced_run(
    nodes: int, rate_hz: float, seconds: float, submit: Callable[[ExchangeRecord], None] | None
) -> tuple[float, float, int, float]:
    """Run the paced loop; returns (process CPU s, wall s, samples, caller's submit CPU s)."""
    make = _records(nodes, rate_hz, random.Random(1))
    period = 1.0 / rate_hz
    ticks = round(seconds * rate_hz)
    submit_s = 0.0
    cpu0 = time.process_time()
    wall0 = time.monotonic()
    for k in range(ticks):
        recs = make(k, time.monotonic_ns())
        if submit is not None:
            s0 = time.thread_time()
            for rec in recs:
                submit(rec)
            submit_s += time.thread_time() - s0
        delay = wall0 + (k + 1) * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return time.process_time() - cpu0, time.monotonic() - wall0, ticks * nodes, submit_s


def _record_build_us(n: int = 20_000) -> float:
    """Caller-thread time to build one ExchangeRecord from ready values (the pool's cost)."""
    u_f = tuple(0.1 * i for i in range(HORIZON))
    t0 = time.thread_time()
    for k in range(n):
        ExchangeRecord(
            node_id=1,
            k=k,
            t_ns=k,
            y=0.2,
            r=0.2,
            u=0.1,
            mode=Mode.DDPC,
            source=Source.FRESH,
            u_f=u_f,
            t_edge_send_ns=k,
            t_cloud_recv_ns=k,
            t_cloud_send_ns=k,
            t_edge_recv_ns=k,
            compute_ns=1,
            delay_ns=1,
            applied_index=1,
            losses=0,
            jitter_ns=1,
            serial_rtt_ns=1,
        )
    return (time.thread_time() - t0) / n * 1e6


def _record_from_messages_us(n: int = 20_000) -> float:
    """Caller-thread time of ``ExchangeRecord.from_messages`` (what the pool calls)."""
    sample = Sample(7, 123, 0.1, 0.2, 9_000, 2, 3, 40, 1_000, Mode.DDPC, Source.FRESH)
    control = Control(
        7, 123, 456, 789, Mode.DDPC, False, 0.2, tuple(0.1 * i for i in range(HORIZON))
    )
    t0 = time.thread_time()
    for k in range(n):
        ExchangeRecord.from_messages(
            1, sample, control, t_ns=k, r=0.2, t_cloud_recv_ns=k, compute_ns=300_000
        )
    return (time.thread_time() - t0) / n * 1e6


@dataclass(frozen=True)
class Figures:
    """The measured figures; the keys of ``--json`` (see the module docstring)."""

    nodes: int
    rate_hz: float
    seconds: float
    flush_interval_s: float | None
    samples: int
    cpu_baseline_s: float
    cpu_sink_s: float
    cpu_setup_s: float
    cpu_per_sample_us: float
    core_fraction: float
    target_core_fraction: float
    meets_target: bool
    submit_us: float
    record_build_us: float
    record_from_messages_us: float
    dropped: int
    logged: int
    batches: int
    rrd_bytes: int
    rrd_bytes_per_node_hour: int


def measure(nodes: int, rate_hz: float, seconds: float, flush_interval_s: float | None) -> Figures:
    """Run the baseline and the sink run and return their figures."""
    cpu_base, _, _, _ = _paced_run(nodes, rate_hz, seconds, None)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cost.rrd"
        config = SinkConfig.new(
            rrd_path=path, flush_interval_s=flush_interval_s, node_ids=tuple(range(nodes))
        )
        cpu0 = time.process_time()
        sink = TelemetrySink(config)
        cpu_setup = time.process_time() - cpu0
        # The loop, every batch and the final close() with its flush count.
        cpu_run, wall, samples, submit_s = _paced_run(nodes, rate_hz, seconds, sink.submit)
        cpu1 = time.process_time()
        stats = sink.close()
        cpu_sink = cpu_run + time.process_time() - cpu1
        size = path.stat().st_size
    cost = cpu_sink - cpu_base
    return Figures(
        nodes=nodes,
        rate_hz=rate_hz,
        seconds=seconds,
        flush_interval_s=flush_interval_s,
        samples=samples,
        cpu_baseline_s=round(cpu_base, 4),
        cpu_sink_s=round(cpu_sink, 4),
        cpu_setup_s=round(cpu_setup, 4),
        cpu_per_sample_us=round(cost / samples * 1e6, 3),
        core_fraction=round(cost / wall, 4),
        target_core_fraction=TARGET_CORE_FRACTION,
        meets_target=cost / wall < TARGET_CORE_FRACTION,
        submit_us=round(submit_s / samples * 1e6, 3),
        record_build_us=round(_record_build_us(), 3),
        record_from_messages_us=round(_record_from_messages_us(), 3),
        dropped=stats.dropped,
        logged=stats.logged,
        batches=stats.batches,
        rrd_bytes=size,
        rrd_bytes_per_node_hour=round(size / (nodes * seconds / 3600)),
    )


def main(argv: list[str] | None = None) -> int:
    """Entry point; prints the figures (``--json``: one object)."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--nodes", type=int, default=100, help="simulated nodes (default: 100)")
    parser.add_argument("--rate", type=float, default=50.0, help="samples per second per node")
    parser.add_argument("--seconds", type=float, default=30.0, help="length of each run")
    parser.add_argument(
        "--flush-interval",
        type=float,
        default=None,
        help="sink batching interval in seconds (default: the sink's adaptive one)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    fig = measure(args.nodes, args.rate, args.seconds, args.flush_interval)
    if args.json:
        print(json.dumps(asdict(fig)))
        return 0
    verdict = "met" if fig.meets_target else "NOT met"
    interval = "adaptive" if fig.flush_interval_s is None else f"{fig.flush_interval_s:g} s"
    print(
        f"{fig.nodes} nodes x {fig.rate_hz:g} Hz for {fig.seconds:g} s ({fig.samples} "
        f"node-samples), sink batching {interval}, into an .rrd"
    )
    print(f"  telemetry CPU per node-sample: {fig.cpu_per_sample_us:.2f} us")
    print(
        f"  share of one core: {100 * fig.core_fraction:.2f} % "
        f"(target < {100 * TARGET_CORE_FRACTION:g} %: {verdict})"
    )
    print(
        f"  opening the sink (blueprint, threads): {fig.cpu_setup_s:.3f} s CPU, not counted above"
    )
    print(f"  submit() on the caller's thread: {fig.submit_us:.2f} us per record")
    print(
        f"  building one ExchangeRecord: {fig.record_build_us:.2f} us from values, "
        f"{fig.record_from_messages_us:.2f} us from the messages (the pool's cost)"
    )
    print(f"  dropped {fig.dropped}, logged {fig.logged} records in {fig.batches} batches")
    print(
        f"  recording: {fig.rrd_bytes} bytes for this run, "
        f"{fig.rrd_bytes_per_node_hour / 1e6:.1f} MB per node-hour (extrapolated linearly)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
