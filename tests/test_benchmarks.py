"""Each benchmark runs end to end at a tiny size and prints the JSON its docstring documents.

Figures are not checked (speed is measured, never asserted); what is checked is that the
scripts still run against the current code and emit the keys their users read.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


def run_json(script: str, *args: str, timeout: float = 120.0) -> dict[str, object]:
    proc = subprocess.run(
        [sys.executable, str(BENCHMARKS / script), *args, "--json"],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out: dict[str, object] = json.loads(proc.stdout.strip().splitlines()[-1])
    return out


def test_ddpc_step_runs() -> None:
    proc = subprocess.run(
        [sys.executable, str(BENCHMARKS / "ddpc_step.py"), "--quick", "--sizes", "4x16",
         "--plants", "1,3", "--json"],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads(proc.stdout)
    (res,) = report["results"]
    assert (res["N"], res["j"]) == (4, 16)
    assert set(res["batched"]) == {"1", "3"}
    assert res["factor_floor_us"]["median_us"] > 0
    assert res["speedup_fast_vs_reference"] > 0


def test_telemetry_cost_runs() -> None:
    fig = run_json("telemetry_cost.py", "--nodes", "2", "--seconds", "1")
    assert fig["nodes"] == 2
    assert fig["dropped"] == 0
    assert fig["logged"] == fig["samples"]
    assert float(fig["rrd_bytes"]) > 0  # type: ignore[arg-type]


def test_edge_footprint_runs() -> None:
    result = run_json(
        "edge_footprint.py", "--duration", "2", "--event-loop", "asyncio", "--floor-s", "1"
    )
    assert result["loop"] == "asyncio"
    assert len(result["cpu_windows"]) == 3  # type: ignore[arg-type]
    assert float(result["floor_cpu_percent"]) > 0  # type: ignore[arg-type]
    assert float(result["rss_kib"]) > 0  # type: ignore[arg-type]
    assert float(result["ticks"]) > 0  # type: ignore[arg-type]


@pytest.mark.timeout(120)
def test_pool_capacity_runs() -> None:
    result = run_json("pool_capacity.py", "--nodes", "2", "--warmup", "4", "--measure", "1")
    (point,) = result["points"]  # type: ignore[misc]
    assert point["nodes"] == 2
    assert point["controls"] > 0  # the fake edges were answered
    assert "capacity" in result
