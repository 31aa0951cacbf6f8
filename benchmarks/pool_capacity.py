"""How many 50 Hz edge nodes one cloud pool serves on this machine.

For each node count ``n`` in ``--nodes`` (ascending) the script starts a real pool
(``dpccs-cloud serve``, its own UDP socket and worker processes) and a load
generator process running ``n`` fake edge nodes (:class:`lab.fake_edge.FakeEdgeFleet`:
real protocol, one UDP socket per node, a ball-beam simulated per node), lets every
node bootstrap and switch to DDPC (``--warmup``), then measures for ``--measure``
seconds. A count *passes* when, over the measurement window:

* p99 of the cloud time ``t2 - t1`` (the front's stamps in each CONTROL: datagram
  read from the socket to sequence handed back to it) is below 2 ms, and
* late, skipped and unanswered samples together are below 0.1 % of the samples sent
  (late: ``t2 - t1 > Ts``; skipped: the worker answered a newer sample of the node
  instead, or the front dropped it; unanswered: no CONTROL reached the edge).

The load generator shares the machine. By default the pool is pinned to the first
half of the CPUs this process may use and the load generator to the rest
(``os.sched_setaffinity`` before ``exec``; the pool's workers and fork server inherit
it), so the two never compete for a core and the pool's capacity is that of its
cores (on two CPUs: the front and its one worker share CPU 0, the load generator has
CPU 1); ``--no-pin`` lets the kernel schedule everything anywhere. Either way the CPU
time of each side over the window is read from ``/proc`` and reported (``pool_cores``,
``load_cores``): a count the load generator could not keep up with (tick lateness p99
above half a sample period, or more than 0.1 % of its ticks skipped) is reported as
``load_generator_saturated`` instead of pass or fail, because the pool was then not
offered the load; its CPU share says how close it came to its core. Other processes
on the machine are not accounted for: the load average before each point is printed
with it. The sweep stops at the first count that fails or saturates the load
generator (``--all``: it goes on, and the capacity is still the last pass before the
first count that did not pass).

Usage::

    python benchmarks/pool_capacity.py                       # the default sweep, a table
    python benchmarks/pool_capacity.py --nodes 100,200 --json
    python benchmarks/pool_capacity.py --no-pin --measure 20

JSON keys (``--json`` prints one object):

``config``
    ``N``, ``j``, ``lambda``, ``sample_period_s``, ``warmup_s``, ``measure_s``,
    ``pool_cpus``, ``load_cpus`` (lists, or null with ``--no-pin``), ``workers``,
    ``cpus`` (this process's affinity), ``load_avg`` (before the run), ``plant_substep_s``,
    ``accounting`` (one sentence: where the load generator ran and how it is counted),
    ``wakeup_cpu_us`` (``same_cpu``, ``cross_cpu``: CPU time one process spends per
    wake-up by another, measured by a ping-pong over a socket pair before the sweep; with
    the default pinning every datagram in and every CONTROL out can be a cross-CPU
    wake-up, which on a virtual machine can cost more than the front's own logic).
``points``
    One object per node count: ``nodes``; ``verdict`` (``"pass"``, ``"fail"``,
    ``"load_generator_saturated"``, ``"error"``); ``samples`` and ``controls`` in the
    window; ``cloud_ms`` ``{p50, p99, p999, max}``; ``rtt_ms`` ``{p50, p99}`` (edge send to
    edge receive, loopback both ways plus the load generator's own latency);
    ``late``, ``skipped`` (worker skips + front drops), ``unanswered``, ``bad_ratio``
    ((late + skipped + unanswered) / samples); ``ddpc_fraction`` (ticks applying a fresh
    DDPC sequence); ``pool_cores`` (split into ``front_cores`` and ``worker_cores``,
    the latter including the fork server) and ``load_cores`` (CPU seconds per second of
    the window); ``pool_us_per_sample`` (pool CPU per sample served, split into
    ``front_us_per_sample`` and ``worker_us_per_sample``); ``worker_cycles_per_s`` and
    ``samples_per_cycle`` (how often the workers stepped, and how many answers a step
    carried on average: the fixed cost of a batched step is shared by them);
    ``load_jitter_ms_p99`` and ``load_skipped_ticks`` (the load generator's own tick
    lateness and misses); ``load_avg`` (1-minute load average before the point);
    ``error`` (a message, for the verdict ``"error"``).
``capacity``
    The largest node count that passed (0 if none), and ``limited_by``: ``"pool"`` (the
    next count failed), ``"load_generator"`` (the next count saturated it), or
    ``"sweep"`` (every count passed).
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cloud_pool import ctl
from common.config import load_cloud_config
from common.protocol import Mode, NetTuple, Source
from lab.fake_edge import FakeEdgeFleet, FakeNodeSpec, quantile
from lab.harness import TomlTable, console_script, free_port, write_cloud_toml, write_key
from lab.plant import BallBeamParams

PERIOD_S = 0.02
CLOUD_P99_LIMIT_MS = 2.0
BAD_RATIO_LIMIT = 0.001


def write_config(directory: Path, n: int, horizon: int, columns: int, lam: float, port: int,
                 workers: int) -> Path:  # fmt: skip
    """A cloud.toml for ``n`` nodes (ids 1..n) with fresh keys; its path."""
    nodes: list[TomlTable] = []
    for node in range(1, n + 1):
        key = directory / "keys" / f"{node}.key"
        write_key(key)
        nodes.append({
            "id": node, "key_id": node, "key_file": key, "horizon": horizon,
            "columns": columns, "lambda": lam, "dither_rad": 0.01, "u_min_rad": -0.8,
            "u_max_rad": 0.8, "reference_m": 0.15 + 0.1 * (node % 10) / 10,
        })  # fmt: skip
    return write_cloud_toml(
        directory / "cloud.toml", port=port, control_socket=directory / "cloud.sock",
        nodes=nodes, pool={"workers": workers},
    )  # fmt: skip


def _cpu_seconds(root: int) -> tuple[float, float]:
    """User + system CPU seconds of ``root`` itself and of all its descendants (from /proc)."""
    parents: dict[int, int] = {}
    times: dict[int, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        pid = int(entry.name)
        parents[pid] = int(fields[1])
        times[pid] = (int(fields[11]) + int(fields[12])) / tick
    below = 0.0
    for pid, t in times.items():
        p = parents.get(pid, 0)
        while p > 1:
            if p == root:
                below += t
                break
            p = parents.get(p, 0)
    return times.get(root, 0.0), below


# --- the load generator (run as a child process of this script) -----------------------------


async def _generate(config_path: Path, n: int, warmup: float, measure: float, substep: float
                    ) -> dict[str, Any]:  # fmt: skip
    config = load_cloud_config(config_path)
    plant = BallBeamParams(substep=substep)
    specs = [FakeNodeSpec.from_config(node, dataclasses.replace(plant, seed=node.id))
             for node in config.nodes[:n]]  # fmt: skip
    fleet = FakeEdgeFleet(specs, NetTuple("127.0.0.1", config.listen.port))
    await fleet.start()
    await asyncio.sleep(warmup)
    marks = {i: (len(node.record.k), len(node.record.control_k), node.schedule.skipped)
             for i, node in fleet.nodes.items() if node.schedule is not None}  # fmt: skip
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    print("warm", flush=True)
    await asyncio.sleep(measure)
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    print("done", flush=True)
    samples = controls = late = ddpc = skipped = 0
    cloud: list[int] = []
    rtt: list[int] = []
    jitter: list[int] = []
    for i, node in fleet.nodes.items():
        rec = node.record
        t0, c0, s0 = marks[i]
        samples += len(rec.k) - t0
        controls += len(rec.control_k) - c0
        cloud += rec.cloud_ns[c0:]
        rtt += rec.delay_ns[c0:]
        late += sum(rec.late[c0:])
        jitter += rec.jitter_ns[t0:]
        ddpc += sum(1 for j in range(t0, len(rec.k))
                    if rec.source[j] == Source.FRESH and rec.mode[j] == Mode.DDPC)  # fmt: skip
        assert node.schedule is not None
        skipped += node.schedule.skipped - s0
    await fleet.stop()

    def ms(values: list[int], q: float) -> float | None:
        v = quantile(values, q)
        return None if v is None else round(v / 1e6, 4)

    used = (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime)
    return {
        "samples": samples,
        "controls": controls,
        "late": late,
        "ddpc_fraction": round(ddpc / max(1, samples), 5),
        "cloud_ms": {
            "p50": ms(cloud, 0.5),
            "p99": ms(cloud, 0.99),
            "p999": ms(cloud, 0.999),
            "max": ms(cloud, 1.0),
        },
        "rtt_ms": {"p50": ms(rtt, 0.5), "p99": ms(rtt, 0.99)},
        "load_cores": round(used / measure, 3),
        "load_jitter_ms_p99": ms(jitter, 0.99),
        "load_skipped_ticks": skipped,
    }


def _load_generator_main(argv: list[str]) -> int:
    config, n, warmup, measure, substep = argv
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, int(n) + 256), hard))
    try:
        import uvloop

        result = uvloop.run(_generate(Path(config), int(n), float(warmup), float(measure),
                                      float(substep)))  # fmt: skip
    except ImportError:
        result = asyncio.run(_generate(Path(config), int(n), float(warmup), float(measure),
                                       float(substep)))  # fmt: skip
    print(json.dumps(result), flush=True)
    return 0


# --- the machine's wake-up cost --------------------------------------------------------------


def wakeup_cpu_us(cpu_a: int, cpu_b: int, rounds: int = 5000) -> float:
    """CPU µs this process spends per round trip of one byte with a forked peer.

    This process runs on ``cpu_a`` meanwhile (its affinity is restored after), the
    peer on ``cpu_b``. Each round trip is one wake-up of each side, so this is what a
    wake-up costs the woken process, syscalls included.
    """
    import socket

    a, b = socket.socketpair()
    peer = os.fork()
    if peer == 0:  # the peer: echo
        os.sched_setaffinity(0, [cpu_b])
        for _ in range(rounds):
            b.recv(1)
            b.send(b"x")
        os._exit(0)
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, [cpu_a])
    try:
        t0 = time.process_time()
        for _ in range(rounds):
            a.send(b"x")
            a.recv(1)
        return round((time.process_time() - t0) / rounds * 1e6, 1)
    finally:
        os.sched_setaffinity(0, before)
        os.waitpid(peer, 0)
        a.close()
        b.close()


# --- one measurement point -----------------------------------------------------------------


def _pinned(cpus: list[int] | None) -> Any:
    if cpus is None:
        return None
    return lambda: os.sched_setaffinity(0, cpus)


def _status_totals(sock: Path) -> dict[str, int]:
    status = ctl.request(sock, {"cmd": "status"})["result"]
    nodes = status["nodes"]
    totals = {key: sum(n[key] for n in nodes) for key in ("skipped", "dropped", "late", "unsent")}
    for key in ("cycles", "results"):
        totals[key] = sum(w[key] for w in status["workers"])
    return totals


def run_point(n: int, args: argparse.Namespace, pool_cpus: list[int] | None,
              load_cpus: list[int] | None, workers: int) -> dict[str, Any]:  # fmt: skip
    """Measure one node count; a point of the ``points`` list."""
    load_avg = round(os.getloadavg()[0], 2)
    with tempfile.TemporaryDirectory(prefix="dpccs-capacity-") as tmp:
        path = write_config(Path(tmp), n, args.horizon, args.columns, args.lam, free_port(),
                            workers)  # fmt: skip
        sock = Path(tmp) / "cloud.sock"
        pool = subprocess.Popen(
            [console_script("dpccs-cloud"), "serve", "--config", str(path)],
            stderr=subprocess.PIPE, text=True, preexec_fn=_pinned(pool_cpus),
        )  # fmt: skip
        assert pool.stderr is not None
        line = pool.stderr.readline()
        if "serving" not in line:
            pool.kill()
            return {"nodes": n, "verdict": "error", "error": line.strip(), "load_avg": load_avg}
        load = subprocess.Popen(
            [sys.executable, __file__, "--load-generator", str(path), str(n), str(args.warmup),
             str(args.measure), str(args.substep)],
            stdout=subprocess.PIPE, text=True, preexec_fn=_pinned(load_cpus),
        )  # fmt: skip
        assert load.stdout is not None
        # A stuck load generator must not hang the sweep: past its time it is killed and
        # the point is reported as an error.
        watchdog = threading.Timer(args.warmup + args.measure + 60, load.kill)
        watchdog.start()
        try:
            assert load.stdout.readline().strip() == "warm"
            pool_cpu0, t0, before = _cpu_seconds(pool.pid), time.monotonic(), _status_totals(sock)
            assert load.stdout.readline().strip() == "done"
            pool_cpu1, t1, after = _cpu_seconds(pool.pid), time.monotonic(), _status_totals(sock)
            figures = json.loads(load.stdout.readline())
            load.wait(timeout=60)
        except (AssertionError, ValueError, OSError, subprocess.TimeoutExpired) as err:
            load.kill()
            pool.kill()
            return {"nodes": n, "verdict": "error", "error": f"load generator: {err!r}",
                    "load_avg": load_avg}  # fmt: skip
        finally:
            watchdog.cancel()
            pool.send_signal(signal.SIGTERM)
            pool.wait(timeout=60)
    delta = {k: after[k] - before[k] for k in after}
    samples = figures["samples"]
    skipped = delta["skipped"] + delta["dropped"]
    unanswered = max(0, samples - figures["controls"] - skipped)
    bad = figures["late"] + skipped + unanswered
    front_s = pool_cpu1[0] - pool_cpu0[0]
    workers_s = pool_cpu1[1] - pool_cpu0[1]
    span = t1 - t0
    pool_cores = (front_s + workers_s) / span

    def per_sample(cpu_s: float) -> float:
        return round(1e6 * cpu_s / max(1, samples), 1)

    point: dict[str, Any] = {
        "nodes": n,
        "load_avg": load_avg,
        **figures,
        "skipped": skipped,
        "unanswered": unanswered,
        "bad_ratio": round(bad / max(1, samples), 6),
        "pool_cores": round(pool_cores, 3),
        "front_cores": round(front_s / span, 3),
        "worker_cores": round(workers_s / span, 3),
        "pool_us_per_sample": per_sample(front_s + workers_s),
        "front_us_per_sample": per_sample(front_s),
        "worker_us_per_sample": per_sample(workers_s),
        "worker_cycles_per_s": round(delta["cycles"] / span, 1),
        "samples_per_cycle": round(delta["results"] / max(1, delta["cycles"]), 2),
    }
    # The load generator fell behind its own schedule: the pool was not offered the load.
    saturated = figures["load_skipped_ticks"] > BAD_RATIO_LIMIT * samples or (
        (figures["load_jitter_ms_p99"] or 0) > PERIOD_S * 1000 / 2
    )
    p99 = figures["cloud_ms"]["p99"]
    ok = p99 is not None and p99 < CLOUD_P99_LIMIT_MS and point["bad_ratio"] < BAD_RATIO_LIMIT
    point["verdict"] = "pass" if ok else ("load_generator_saturated" if saturated else "fail")
    return point


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--nodes", default="50,100,150,200,250,300,400,500,700,1000",
                        help="node counts to try, ascending (default: %(default)s)")  # fmt: skip
    parser.add_argument("--horizon", type=int, default=10, help="N (default: %(default)s)")
    parser.add_argument("--columns", type=int, default=100, help="j (default: %(default)s)")
    parser.add_argument("--lam", type=float, default=0.1, help="lambda (default: %(default)s)")
    parser.add_argument(
        "--warmup", type=float, default=6.0, metavar="S",
        help="bootstrap and switch before measuring (default: %(default)s)",
    )  # fmt: skip
    parser.add_argument(
        "--measure", type=float, default=10.0, metavar="S",
        help="measurement window (default: %(default)s)",
    )  # fmt: skip
    parser.add_argument(
        "--substep", type=float, default=0.01, metavar="S",
        help="plant RK4 step of the load generator (default: %(default)s)",
    )  # fmt: skip
    parser.add_argument("--workers", type=int, help="pool workers (default: one per pool CPU)")
    parser.add_argument("--no-pin", action="store_true", help="do not pin pool and load apart")
    parser.add_argument("--all", action="store_true", help="do not stop at the first failure")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--load-generator", nargs=5, help=argparse.SUPPRESS)
    return parser


def main() -> int:
    args = _parser().parse_args()
    if args.load_generator:
        return _load_generator_main(args.load_generator)
    cpus = sorted(os.sched_getaffinity(0))
    if args.no_pin or len(cpus) < 2:
        pool_cpus = load_cpus = None
        workers = args.workers or len(cpus)
    else:
        half = len(cpus) // 2
        pool_cpus, load_cpus = cpus[:half], cpus[half:]
        workers = args.workers or len(pool_cpus)
    if pool_cpus is None:
        accounting = (
            "not pinned: pool and load generator (one process) share all CPUs; "
            "each side's CPU time is reported"
        )
    else:
        accounting = (
            f"pool (front, {workers} worker(s), fork server) pinned to CPUs {pool_cpus}, the "
            f"load generator (one process) to CPUs {load_cpus}; each side's CPU time is "
            "reported, a point it could not keep up with is load_generator_saturated; "
            "other processes on the machine are not accounted for (see load_avg)"
        )
    config = {
        "N": args.horizon, "j": args.columns, "lambda": args.lam, "sample_period_s": PERIOD_S,
        "warmup_s": args.warmup, "measure_s": args.measure, "pool_cpus": pool_cpus,
        "load_cpus": load_cpus, "workers": workers, "cpus": cpus,
        "load_avg": [round(x, 2) for x in os.getloadavg()], "plant_substep_s": args.substep,
        "accounting": accounting,
        "wakeup_cpu_us": {
            "same_cpu": wakeup_cpu_us(cpus[0], cpus[0]),
            "cross_cpu": wakeup_cpu_us(cpus[0], cpus[-1]) if len(cpus) > 1 else None,
        },
    }  # fmt: skip
    if not args.json:
        print(f"accounting: {accounting}", flush=True)
        print(f"wake-up cost (CPU us per wake-up): {config['wakeup_cpu_us']}", flush=True)
    points: list[dict[str, Any]] = []
    for n in sorted(int(x) for x in args.nodes.split(",")):
        point = run_point(n, args, pool_cpus, load_cpus, min(workers, n))
        points.append(point)
        if not args.json:
            print(_row(point), flush=True)
        if point["verdict"] != "pass" and not args.all:
            break
    capacity, limited_by = 0, "sweep"
    for point in points:
        if point["verdict"] != "pass":
            saturated = point["verdict"] == "load_generator_saturated"
            limited_by = "load_generator" if saturated else "pool"
            break
        capacity = point["nodes"]
    result = {"config": config, "points": points,
              "capacity": {"nodes": capacity, "limited_by": limited_by}}  # fmt: skip
    if args.json:
        print(json.dumps(result))
    else:
        print(f"capacity: {capacity} nodes at 50 Hz (limited by {limited_by}); config {config}")
    return 0


def _row(p: dict[str, Any]) -> str:
    if p["verdict"] == "error":
        return f"{p['nodes']:>5} nodes: error: {p.get('error')}"
    c = p["cloud_ms"]
    return (
        f"{p['nodes']:>5} nodes: {p['verdict']:<24} cloud p50/p99/max {c['p50']}/{c['p99']}/"
        f"{c['max']} ms, bad {p['bad_ratio']:.4%} (late {p['late']}, skipped {p['skipped']}, "
        f"unanswered {p['unanswered']}), DDPC {p['ddpc_fraction']:.1%}, pool {p['pool_cores']} "
        f"cores (front {p['front_cores']}, workers {p['worker_cores']}; "
        f"{p['pool_us_per_sample']} us/sample = {p['front_us_per_sample']} + "
        f"{p['worker_us_per_sample']}; {p['worker_cycles_per_s']} worker cycles/s, "
        f"{p['samples_per_cycle']} samples/cycle), load generator {p['load_cores']} cores "
        f"(jitter p99 {p['load_jitter_ms_p99']} ms, skipped ticks {p['load_skipped_ticks']}), "
        f"load avg {p['load_avg']}"
    )


if __name__ == "__main__":
    sys.exit(main())
