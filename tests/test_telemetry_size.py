"""A recording is no larger than 1.2x what ``rerun rrd optimize`` makes of it, and split
into files before Rerun's memory for its footer grows large.

Rerun pays about 1.7 kB per chunk besides the rows, and the sink makes one chunk
per entity per node per batch: the batching interval decides the file's size. Three
nodes' minute at 50 Hz is fed through a file-only sink, batched where its own logger
would batch it (every :attr:`TelemetrySink.batch_interval_s` of the records' time),
and compared, by Rerun's own tools, with its optimized copy.
"""

from __future__ import annotations

import random
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

from common.protocol import Mode, Source
from telemetry import layout
from telemetry.records import ExchangeRecord
from telemetry.sink import SinkConfig, TelemetrySink, segment_path

NODES = 3
RATE_HZ = 50
SECONDS = 60
HORIZON = 10
TS = 1_000_000_000 // RATE_HZ


def _rerun() -> str:
    found = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if found is None:
        pytest.fail("no 'rerun' command next to the interpreter: the rerun-sdk install is broken")
    return found


def _exchange(node: int, k: int, rng: random.Random) -> ExchangeRecord:
    up, cloud, down = (rng.randint(2_000_000, 12_000_000) for _ in range(3))
    t0 = k * TS
    return ExchangeRecord(
        node_id=node,
        k=k,
        t_ns=t0 + up,
        y=0.2 + 0.01 * rng.random(),
        r=0.2,
        u=0.1 * rng.random(),
        mode=Mode.DDPC,
        source=Source.FRESH,
        u_f=tuple(rng.random() for _ in range(HORIZON)),
        t_edge_send_ns=t0,
        t_cloud_recv_ns=t0 + up,
        t_cloud_send_ns=t0 + up + cloud,
        t_edge_recv_ns=t0 + up + cloud + down,
        compute_ns=cloud,
        delay_ns=up + cloud + down,
        applied_index=1,
        losses=k // 500,
        jitter_ns=rng.randint(0, 200_000),
        serial_rtt_ns=rng.randint(800_000, 1_200_000),
    )


def _chunks(path: Path) -> int:
    return sum(1 for _ in RrdReader(path).stream())


def test_recording_is_within_1_2x_of_its_optimized_size(tmp_path: Path) -> None:
    path = tmp_path / "run.rrd"
    rng = random.Random(7)
    sink = TelemetrySink(SinkConfig.new(rrd_path=path, node_ids=tuple(range(NODES))))
    try:
        per_batch = max(1, round(sink.batch_interval_s * RATE_HZ))
        for k in range(SECONDS * RATE_HZ):
            for node in range(NODES):
                sink.submit(_exchange(node, k, rng))
            if (k + 1) % per_batch == 0:
                assert sink.flush(timeout_s=60)
    finally:
        stats = sink.close()
    assert stats.logged == NODES * SECONDS * RATE_HZ
    assert stats.dropped == 0

    optimized = tmp_path / "optimized.rrd"
    with optimized.open("wb") as out:
        subprocess.run(
            [_rerun(), "rrd", "optimize", str(path)],
            stdout=out,
            stderr=subprocess.PIPE,
            check=True,
            timeout=120,
        )
    size, best = path.stat().st_size, optimized.stat().st_size
    assert _chunks(path) >= _chunks(optimized)  # the optimized copy is the reference
    assert size <= 1.2 * best, (size, best, _chunks(path), _chunks(optimized))


def test_a_long_recording_goes_on_in_segments_each_complete(tmp_path: Path) -> None:
    # Rerun keeps a footer entry per chunk in memory until the file closes: a
    # recording ends a file every segment_chunks chunks and goes on in the next.
    path = tmp_path / "run.rrd"
    rng = random.Random(8)
    config = SinkConfig.new(rrd_path=path, node_ids=tuple(range(NODES)), segment_chunks=40)
    sink = TelemetrySink(config)
    ticks = 10 * RATE_HZ
    try:
        for k in range(ticks):
            for node in range(NODES):
                sink.submit(_exchange(node, k, rng))
            if (k + 1) % RATE_HZ == 0:  # a batch a second: about 20 chunks each
                assert sink.flush(timeout_s=60)
    finally:
        stats = sink.close()
    found = set(tmp_path.glob("run*.rrd"))
    files = [segment_path(path, i) for i in range(len(found))]
    assert set(files) == found
    assert stats.outputs["file"].segments == len(files) >= 4
    assert stats.outputs["file"].write_errors == 0 and stats.outputs["file"].records_dropped == 0
    outputs: dict[str, list[int]] = {}
    for file in files:
        # Each file ends with its footer and starts with the static data.
        verified = subprocess.run(
            [_rerun(), "rrd", "verify", str(file)], capture_output=True, text=True, timeout=120
        )
        assert verified.returncode == 0, verified.stderr
        chunks = list(RrdReader(file).stream())
        assert len(chunks) <= 40 + 20  # one batch may still start a segment at the limit
        static = {c.entity_path for c in chunks if c.is_static}
        assert layout.POOL_CONFIG in static
        assert layout.node_path(0, layout.INPUT) in static  # the legend names
        for c in chunks:
            if c.entity_path.endswith("/" + layout.OUTPUT) and not c.is_static:
                outputs.setdefault(c.entity_path, []).extend(
                    c.to_record_batch().column("k").to_pylist()
                )
    # Together the files hold every row once.
    assert {p: sorted(ks) for p, ks in outputs.items()} == {
        layout.node_path(n, layout.OUTPUT): list(range(ticks)) for n in range(NODES)
    }
