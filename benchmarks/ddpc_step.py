"""Per-step cost of DDPC: reference path, fast path, batched fast path.

A *step* is what the cloud does per received sample: push one sample ``(u(k), y(k))``, bring
the predictor up to date, and compute ``u_f`` (eq. 17). Three paths are timed on the same noisy
closed-loop SISO data (a random stable 4th-order plant under P control with dither):

* reference: ``DdpcController(method="reference", ridge=0)``, eq. (15) by least squares on
  freshly built Hankel matrices every step (what the paper does);
* fast: ``DdpcController()``, Gram rank-2 update + one Cholesky (the default);
* batched: ``BatchedDdpc(B)`` for B in ``--plants``; its time per step is divided by B.

Usage::

    python benchmarks/ddpc_step.py            # full run, a table on stdout
    python benchmarks/ddpc_step.py --quick    # fewer steps, for a smoke test
    python benchmarks/ddpc_step.py --json > out.json
    python benchmarks/ddpc_step.py --sizes 10x100,30x400 --plants 1,1000

Timing is wall clock (``time.perf_counter_ns``) per step with the garbage collector off, after a
few warm-up steps; median and 99th percentile are reported in microseconds. The machine's load
matters (OpenBLAS threads are slowed badly by other busy processes): the JSON records the load
average and the ``OPENBLAS_NUM_THREADS`` / ``OMP_NUM_THREADS`` in force; set them yourself.

JSON keys (``--json`` prints one object):

``machine``
    ``python``, ``numpy``, ``scipy``, ``cpus``, ``load_avg`` (1, 5, 15 min, before the run),
    ``env`` (the thread variables above, ``null`` when unset).
``args``
    The options used (``quick``, ``sizes``, ``plants``).
``results``
    One object per ``(N, j)`` with keys ``N``, ``j``, ``m``, ``p`` (always 1, 1);
    ``reference``, ``fast``: ``{"median_us", "p99_us", "steps"}`` per step;
    ``speedup_fast_vs_reference``: median reference / median fast, same run;
    ``batched_gated``: the same with the excitation gate of the shipped nodes
    (:mod:`cloud_pool.ddpc.selection`), plus ``ratio_to_ungated`` (median, same run);
    ``batched``: ``{"<B>": {"median_us", "p99_us", "steps", "state_mib"}}`` where the times are
    per plant-step (batched step time / B) and ``state_mib`` is the memory of the B Gram matrices,
    ``B (2N(m+p))^2`` floats, the dominant state;
    ``factor_floor_us``: ``{"median_us", "p99_us", "steps"}`` of one LAPACK ``potrf`` of an
    ``(n_c + 1)``-square SPD matrix, ``n_c = 2N(m+p)``: the ``O(n^3)`` part every step of the
    fast and batched paths must do, measured in the same run. The batched path cannot go below
    it per plant-step on one core, so ``batched / factor_floor`` says how much is overhead;
    a per-step time below the floor needs an ``O(n^2)`` factor up/downdate in compiled code;
    ``targets``: ``{"fast_20x_reference": bool, "batched_10us_at_1000": bool | null}`` (checked
    only where the issue sets them, ``(30, 400)``; ``null`` elsewhere or when B=1000 not run).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import scipy
from scipy.linalg import lapack

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cloud_pool.ddpc.batched import BatchedDdpc
from cloud_pool.ddpc.controller import DdpcController
from common import defaults
from lab.lti import closed_loop_data, random_stable_lti

SIZES = ((10, 100), (20, 200), (30, 400), (50, 500))
PLANTS = (1, 10, 100, 1000)
REFERENCE = 0.5


def loop_data(n_samples: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Noisy closed-loop data of the first random plant from ``seed`` whose loop is stable."""
    for s in range(seed, seed + 50):
        rng = np.random.default_rng(s)
        try:
            return closed_loop_data(random_stable_lti(4, 1, 1, rng), n_samples, rng, noise=0.02)
        except ValueError:
            continue
    raise RuntimeError("no stable loop found")


def time_steps(step: Callable[[int], object], first: int, steps: int, warmup: int) -> np.ndarray:
    """Run ``step(k)`` for ``k = first ..``; return the timed durations in microseconds."""
    for k in range(first, first + warmup):
        step(k)
    out = np.empty(steps)
    gc.disable()
    try:
        for i in range(steps):
            k = first + warmup + i
            t0 = time.perf_counter_ns()
            step(k)
            out[i] = (time.perf_counter_ns() - t0) / 1e3
    finally:
        gc.enable()
    return out


def summary(us: np.ndarray, scale: float = 1.0) -> dict[str, float | int]:
    return {
        "median_us": float(np.median(us)) / scale,
        "p99_us": float(np.percentile(us, 99)) / scale,
        "steps": int(us.size),
    }


def bench_single(method: str, n: int, j: int, u: np.ndarray, y: np.ndarray, steps: int) -> dict:
    ridge = 0.0 if method == "reference" else 1e-8
    ctrl = DdpcController(n, j, method=method, ridge=ridge)  # type: ignore[arg-type]
    first = 2 * n + j - 1
    for k in range(first):
        ctrl.push(u[k], y[k])

    def step(k: int) -> None:
        ctrl.push(u[k], y[k])
        ctrl.compute(REFERENCE)

    return summary(time_steps(step, first, steps, warmup=3))


def bench_batched(
    n: int, j: int, b: int, u: np.ndarray, y: np.ndarray, steps: int, gate: int | None = None
) -> dict:
    ctrl = BatchedDdpc(b, n, j, gate_max_age=gate)
    # Plant i sees the data shifted by i samples, so the B problems differ.
    shift = np.arange(b) % 97
    first = 2 * n + j - 1
    for k in range(first):
        ctrl.push(u[k + shift, 0], y[k + shift, 0])

    def step(k: int) -> None:
        ctrl.push(u[k + shift, 0], y[k + shift, 0])
        ctrl.compute(REFERENCE)

    out = summary(time_steps(step, first, steps, warmup=2), scale=b)
    n_c = 4 * n
    out["state_mib"] = b * n_c * n_c * 8 / 2**20
    return out


def bench_factor_floor(n: int, j: int, calls: int) -> dict:
    """One ``potrf`` of an ``(n_c + 1)``-square SPD matrix, the size the fast path factorises.

    Its cost does not depend on the values, so a random Gram matrix of ``j`` columns stands in.
    """
    n_c = 4 * n
    z = np.random.default_rng(n).standard_normal((n_c + 1, j))
    spd = z @ z.T + np.eye(n_c + 1)
    work = np.empty_like(spd, order="F")

    def step(_: int) -> None:
        work[...] = spd
        lapack.dpotrf(work, lower=0, overwrite_a=1, clean=0)

    return summary(time_steps(step, 0, calls, warmup=5))


#: The shipped gate's column age in samples (longer than any run here).
GATE_MAX_AGE = round(defaults.DDPC_COLUMN_MAX_AGE_S / defaults.SAMPLE_PERIOD_S)


def run(args: argparse.Namespace) -> dict:
    results = []
    for n, j in args.sizes:
        ref_steps = max(10, (8 if args.quick else 40) * 10_000 // (j * n))
        fast_steps = 100 if args.quick else 1000
        u, y = loop_data(2 * n + j + max(ref_steps, fast_steps) + 200, seed=n * 1000 + j)
        res: dict = {"N": n, "j": j, "m": 1, "p": 1}
        res["reference"] = bench_single("reference", n, j, u, y, ref_steps)
        res["fast"] = bench_single("fast", n, j, u, y, fast_steps)
        res["speedup_fast_vs_reference"] = res["reference"]["median_us"] / res["fast"]["median_us"]
        res["factor_floor_us"] = bench_factor_floor(n, j, fast_steps)
        res["batched"] = {}
        for b in args.plants:
            work = b * (4 * n) ** 3  # ~ flops of one batched step, to bound the run time
            steps = int(
                np.clip((2e9 if args.quick else 2e10) / work, 5, 200 if args.quick else 500)
            )
            res["batched"][str(b)] = bench_batched(n, j, b, u, y, steps)
            # The shipped nodes' excitation gate (cloud_pool.ddpc.selection), same data.
            gated = bench_batched(n, j, b, u, y, steps, gate=GATE_MAX_AGE)
            gated["ratio_to_ungated"] = gated["median_us"] / res["batched"][str(b)]["median_us"]
            res["batched_gated"] = {**res.get("batched_gated", {}), str(b): gated}
            print(f"  done N={n} j={j} B={b}", file=sys.stderr)
        at_target = (n, j) == (30, 400)
        big = res["batched"].get("1000")
        res["targets"] = {
            "fast_20x_reference": res["speedup_fast_vs_reference"] >= 20 if at_target else None,
            "batched_10us_at_1000": (big["median_us"] <= 10) if at_target and big else None,
        }
        results.append(res)
    return {
        "machine": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "cpus": os.cpu_count(),
            "load_avg": list(os.getloadavg()),
            "env": {v: os.environ.get(v) for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")},
        },
        "args": {"quick": args.quick, "sizes": args.sizes, "plants": args.plants},
        "results": results,
    }


def table(report: dict) -> str:
    lines = [
        f"load avg {report['machine']['load_avg']}, env {report['machine']['env']}",
        "per step, microseconds: median / p99   (batched: per plant-step)",
        f"{'N':>3} {'j':>4} {'reference':>17} {'fast':>15} {'speedup':>8} {'potrf':>6}"
        "  batched by plants B (x potrf floor)",
    ]
    for r in report["results"]:
        floor = r["factor_floor_us"]["median_us"]
        bat = "  ".join(
            f"B={b}: {v['median_us']:.1f}/{v['p99_us']:.1f} ({v['median_us'] / floor:.1f}x,"
            f" {v['state_mib']:.0f} MiB)"
            for b, v in r["batched"].items()
        )
        gated = "  ".join(
            f"B={b}: {v['median_us']:.1f}/{v['p99_us']:.1f} ({v['ratio_to_ungated']:.2f}x ungated)"
            for b, v in r.get("batched_gated", {}).items()
        )
        ref, fast = r["reference"], r["fast"]
        lines.append(
            f"{r['N']:>3} {r['j']:>4} {ref['median_us']:>8.0f}/{ref['p99_us']:<8.0f}"
            f" {fast['median_us']:>7.1f}/{fast['p99_us']:<7.1f}"
            f" {r['speedup_fast_vs_reference']:>7.1f}x {floor:>6.1f}  {bat}"
        )
        if gated:
            lines.append(f"{'':>9} gated (the shipped nodes): {gated}")
    for r in report["results"]:
        for name, ok in r["targets"].items():
            if ok is not None:
                lines.append(f"target {name} at N={r['N']} j={r['j']}: {'met' if ok else 'MISSED'}")
    return "\n".join(lines)


def parse_pairs(text: str) -> list[tuple[int, int]]:
    pairs = []
    for item in text.split(","):
        n, _, j = item.partition("x")
        pairs.append((int(n), int(j)))
    return pairs


def main() -> None:
    parser = argparse.ArgumentParser(
        description="Time one DDPC step (push + predictor + u_f) on the reference path, the "
        "fast path and the batched path. See the module docstring for the JSON keys.",
    )
    parser.add_argument("--quick", action="store_true", help="fewer steps (smoke test, ~1 min)")
    parser.add_argument("--json", action="store_true", help="print one JSON object, not a table")
    parser.add_argument(
        "--sizes",
        type=parse_pairs,
        default=list(SIZES),
        help="comma-separated NxJ pairs (default 10x100,20x200,30x400,50x500)",
    )
    parser.add_argument(
        "--plants",
        type=lambda s: [int(b) for b in s.split(",")],
        default=list(PLANTS),
        help="comma-separated batch sizes B (default 1,10,100,1000)",
    )
    args = parser.parse_args()
    report = run(args)
    print(json.dumps(report, indent=2) if args.json else table(report))


if __name__ == "__main__":
    main()
