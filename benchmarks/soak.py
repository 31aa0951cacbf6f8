"""Soak: the pool with its recording on, then off, under the same load, in one run.

Each half starts a real pool (``dpccs-cloud serve``, ``--workers`` workers) and
``--nodes`` fake edges at 50 Hz in their own process (``dpccs-fake-edge``, the
real edge logic on simulated plants) for ``--minutes``; the first half records to
an ``.rrd`` (``--rrd``), the second does not. Every ``--every`` seconds it reads
the pool's front process RSS (``/proc/<pid>/status``) and the machine's load
average. At the end of each half: the edges' own figures (cloud time ``t2 - t1``
p50/p99/max per node, late sequences, fallbacks to the local PID), the pool's
status (late, skipped, kernel drops), and the recording's size per node-hour.
The RSS slope and growth are taken after the first 5 minutes (the acceptance's),
or over the second half of a shorter run.

Not a test: nothing is asserted. The issue's acceptance (60 min, 40 nodes) is
``--minutes 60 --nodes 40``; run it on a quiet machine.

``--json`` prints one object (also written to ``benchmarks/out/soak-<time>.json``)::

    {"nodes", "minutes", "workers", "halves": [{"recording": true|false,
      "rss_mb": [[t_s, rss_mb, load_1min], ...],
      "rss_slope_mb_per_min_after_5min", "rss_growth_mb_after_5min",
      "cloud_ms_p50", "cloud_ms_p99", "cloud_ms_max" (medians over nodes),
      "late_per_node" (median), "fallbacks" (sum), "pool_late", "pool_skipped",
      "kernel_drops", "rrd_bytes", "rrd_segments", "rrd_mb_per_node_hour"}, ...],
     "loadavg_end"}
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from pool_capacity import write_config

from cloud_pool import ctl
from lab.harness import Processes, console_script, free_port

OUT = Path(__file__).resolve().parent / "out"
WARMUP_S = 10.0  # edges bind and bootstrap before the half's clock starts
RSS_AFTER_S = 300.0  # the acceptance's "after the first 5 minutes"


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def _slope(points: list[tuple[float, float]]) -> float | None:
    """Least-squares slope (MB per minute) of (t_s, MB) points."""
    if len(points) < 2:
        return None
    ts = [t / 60 for t, _ in points]
    ys = [y for _, y in points]
    return round(statistics.linear_regression(ts, ys).slope, 3)


def _median(values: list[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return round(statistics.median(present), 4) if present else None


async def _half(
    directory: Path, nodes: int, minutes: float, workers: int, every: float, record: bool
) -> dict[str, Any]:
    port = free_port()
    config = write_config(directory, nodes, 20, 100, 0.01, port, workers)
    rrd = directory / "soak.rrd"
    procs = Processes(directory, announce=False)
    try:
        pool_args = ["serve", "--config", str(config)] + (["--rrd", str(rrd)] if record else [])
        pool = await procs.start("pool", [console_script("dpccs-cloud"), *pool_args])
        await pool.wait_line(lambda line: "serving" in line, "serving")
        duration = WARMUP_S + minutes * 60
        edges = await procs.start(
            "edges",
            [console_script("dpccs-fake-edge"), "--config", str(config),
             "--duration", str(duration), "--json"],
        )  # fmt: skip
        loop = asyncio.get_running_loop()
        start = loop.time() + WARMUP_S
        await asyncio.sleep(WARMUP_S)
        series: list[tuple[float, float, float]] = []
        while edges.process.returncode is None:
            t = loop.time() - start
            series.append((round(t, 1), round(_rss_mb(pool.pid), 2), os.getloadavg()[0]))
            print(f"  {'on ' if record else 'off'} t={t:6.0f} s rss={series[-1][1]:7.1f} MB "
                  f"load={series[-1][2]:.2f}", file=sys.stderr, flush=True)  # fmt: skip
            if t >= minutes * 60:
                break
            with contextlib.suppress(TimeoutError):  # the edges' end, or the next reading
                await asyncio.wait_for(asyncio.shield(edges.process.wait()), every)
        await edges.process.wait()
        status = ctl.request(directory / "cloud.sock", {"cmd": "status"})["result"]
        summary = json.loads(await edges.wait_line(lambda line: line.startswith("{"), "summary"))
    finally:
        await procs.stop_all()
    per_node = summary["nodes"]
    files = sorted(directory.glob("soak*.rrd")) if record else []
    size = sum(f.stat().st_size for f in files)
    late_rss = [(t, mb) for t, mb, _ in series if t >= min(RSS_AFTER_S, minutes * 30)]
    return {
        "recording": record,
        "rss_mb": series,
        "rss_slope_mb_per_min_after_5min": _slope(late_rss),
        "rss_growth_mb_after_5min": round(late_rss[-1][1] - late_rss[0][1], 2)
        if late_rss
        else None,
        "cloud_ms_p50": _median([n["cloud_ms_p50"] for n in per_node]),
        "cloud_ms_p99": _median([n["cloud_ms_p99"] for n in per_node]),
        "cloud_ms_max": _median([n["cloud_ms_max"] for n in per_node]),
        "late_per_node": _median([n["late"] for n in per_node]),
        "fallbacks": sum(n["fallback_entries"] for n in per_node),
        "pool_late": sum(n["late"] for n in status["nodes"]),
        "pool_skipped": sum(n["skipped"] for n in status["nodes"]),
        "kernel_drops": status["drops"].get("kernel_overflow", 0),
        "rrd_bytes": size,
        "rrd_segments": len(files),
        "rrd_mb_per_node_hour": round(size / 1e6 / (nodes * minutes / 60), 2) if record else None,
    }


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    parser = argparse.ArgumentParser(
        description="Soak the pool with its recording on, then off: RSS over time, "
        "cloud time, late sequences, fallbacks, recording size.",
        epilog="example: python benchmarks/soak.py --minutes 60 --nodes 40 --json",
    )
    parser.add_argument("--minutes", type=float, default=10.0, help="length of each half")
    parser.add_argument("--nodes", type=int, default=40, help="fake edges at 50 Hz")
    parser.add_argument("--workers", type=int, default=1, help="pool worker processes")
    parser.add_argument("--every", type=float, default=30.0, help="seconds between RSS readings")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    halves = []
    for record in (True, False):
        with tempfile.TemporaryDirectory(prefix="dpccs-soak-") as tmp:
            halves.append(
                asyncio.run(
                    _half(Path(tmp), args.nodes, args.minutes, args.workers, args.every, record)
                )
            )
    result = {
        "nodes": args.nodes,
        "minutes": args.minutes,
        "workers": args.workers,
        "halves": halves,
        "loadavg_end": os.getloadavg(),
    }
    OUT.mkdir(exist_ok=True)
    out = OUT / f"soak-{time.strftime('%Y%m%dT%H%M%S')}.json"
    out.write_text(json.dumps(result, indent=1))
    if args.json:
        print(json.dumps(result))
    else:
        for h in halves:
            print(f"recording {'on ' if h['recording'] else 'off'}: rss "
                  f"{h['rss_mb'][0][1] if h['rss_mb'] else '-'} -> "
                  f"{h['rss_mb'][-1][1] if h['rss_mb'] else '-'} MB "
                  f"(slope after 5 min {h['rss_slope_mb_per_min_after_5min']} MB/min), cloud "
                  f"p50/p99/max {h['cloud_ms_p50']}/{h['cloud_ms_p99']}/{h['cloud_ms_max']} ms, "
                  f"late/node {h['late_per_node']}, fallbacks {h['fallbacks']}, kernel drops "
                  f"{h['kernel_drops']}, rrd {h['rrd_mb_per_node_hour']} MB/node-hour")  # fmt: skip
        print(f"written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
