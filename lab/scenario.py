"""A run of the whole system on this machine: what to run, running it, its figures.

Shared by ``dpccs demo`` (:mod:`lab.demo`) and ``dpccs experiment``
(:mod:`lab.experiment`): a :class:`RunPlan` names the simulated plants, the
delay profile each talks through and what happens to it; :func:`run_plan`
starts a cloud pool (``dpccs-cloud``), one WAN + NAT emulator per profile
(``dpccs-wan``) and, per plant, a fake servo drive on a real pseudo-terminal
(``dpccs-fake-drive``) and an edge daemon (``dpccs-edge``), plays the plan
through the operator socket and stops everything in the order a deployment
would; :func:`read_back` computes every node's figures from the pool's
recording. The processes and files are the run harness's (:mod:`lab.harness`).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import math
import shutil
import signal
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cloud_pool import ctl
from common import defaults
from common.compensator import CompensatorPolicy
from lab.harness import (
    STOP_TIMEOUT_S,
    Child,
    Processes,
    RunError,
    TomlTable,
    console_script,
    free_port,
    write_cloud_toml,
    write_edge_toml,
    write_key,
)
from lab.plant import BallBeam, load_plant
from telemetry import layout
from telemetry.analyze import NodeReport, Recording, Report, analyze
from telemetry.metrics import DelayStats, change_points, step_metrics

#: The final error is the mean of |y - r| over this last stretch of the run.
FINAL_WINDOW_S = 5.0
#: A ball closer than this to either end of the beam has hit (or all but hit) its stop.
END_MARGIN_M = 0.001
#: DDPC settings of every node: the product's defaults (common/defaults.py says why), so
#: the demo and the experiments run what a user gets from an empty [[nodes]] table.
HORIZON_N = defaults.HORIZON_N
COLUMNS_J = defaults.WINDOW_J
LAMBDA = defaults.LAMBDA
DITHER_RAD = defaults.BOOTSTRAP_DITHER_RAD
DDPC_DITHER_RAD = defaults.DDPC_DITHER_RAD
#: Input limits, inside the fake drive's 45-degree servo stop.
U_LIMIT_RAD = 0.7

#: The pool's control socket and the ptys' links need short paths (AF_UNIX: 108 bytes).
_WORK_PREFIX = "dpccs-demo-"
#: How often the operator socket is polled (a reference change "at the switch" waits
#: for it); progress is reported every PROGRESS_S.
_POLL_S = 0.1
_PROGRESS_S = 1.0
#: A node the pool has not heard from for this long is shown as silent.
_SILENT_S = 0.5
#: The pool flushes the recording when it stops: give it longer.
_POOL_STOP_TIMEOUT_S = 30.0

#: Signals to the run that end it the way a dying child does.
_INTERRUPTS = (signal.SIGINT, signal.SIGTERM)

#: Exit statuses of ``dpccs`` (:mod:`lab.demo` says when each is given).
EXIT_OK = 0
EXIT_PROCESS = 1
EXIT_USAGE = 2
EXIT_CHECK = 3


# --- what to run ----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class NodePlan:
    """One simulated plant of a run and what happens to it.

    Attributes
    ----------
    node_id
        Its id in cloud.toml and edge.toml.
    label
        The condition it stands for (shown in tables).
    profile
        Delay profile of the WAN emulator it talks through.
    policy
        The edge's compensator policy.
    reference_m
        Its reference from the start.
    reference_steps
        ``(at_s, r)``: set the reference to ``r`` at ``at_s`` seconds into the run.
    step_at_switch_m
        Set the reference to this value as soon as the pool reports DDPC.
    delay_aware
        cloud.toml ``delay_aware`` (the delay-aware DDPC variant).
    pid_only
        Keep the node on its bootstrap PID (``dpccs-ctl set-mode NODE pid``).
    tuning
        cloud.toml ``[[nodes]]`` keys in place of the demo's DDPC settings
        (:data:`HORIZON_N`, :data:`COLUMNS_J`, :data:`LAMBDA`, the dithers): every
        key it leaves out keeps the product's default (:mod:`lab.tunings`).
        ``None``: the demo's settings.
    """

    node_id: int
    label: str
    profile: str
    policy: CompensatorPolicy
    reference_m: float
    reference_steps: tuple[tuple[float, float], ...] = ()
    step_at_switch_m: float | None = None
    delay_aware: bool = False
    pid_only: bool = False
    tuning: TomlTable | None = None


@dataclass(frozen=True, slots=True)
class RunPlan:
    """A run: its nodes, how long, the seeds, the plant and where things go.

    ``profile_file`` is a TOML file of delay profiles (docs/wan.md) the emulators
    read besides the built-in ones: a node's ``profile`` may name one of its profiles.
    """

    nodes: tuple[NodePlan, ...]
    duration_s: float
    seed: int
    plant_config: Path | None
    out_dir: Path
    connect_url: str | None = None
    profile_file: Path | None = None


# --- configuration files ----------------------------------------------------------------


def _key_path(work: Path, node: NodePlan) -> Path:
    return work / f"node-{node.node_id}.key"


def _demo_tuning(node: NodePlan) -> TomlTable:
    return {
        "horizon": HORIZON_N,
        "columns": COLUMNS_J,
        "lambda": LAMBDA,
        # The paper's plain PID has no excitation; the others need it to switch.
        "dither_rad": 0.0 if node.pid_only else DITHER_RAD,
        "ddpc_dither_rad": 0.0 if node.pid_only else DDPC_DITHER_RAD,
    }


def _cloud_toml(plan: RunPlan, work: Path, port: int) -> Path:
    nodes: list[TomlTable] = [
        {
            "id": node.node_id,
            "key_id": node.node_id,
            "key_file": _key_path(work, node),
            "delay_aware": node.delay_aware,
            "u_min_rad": -U_LIMIT_RAD,
            "u_max_rad": U_LIMIT_RAD,
            "reference_m": node.reference_m,
            **(_demo_tuning(node) if node.tuning is None else node.tuning),
        }
        for node in plan.nodes
    ]
    # No recording in the file: the pool gets --rrd on its command line.
    return write_cloud_toml(
        work / "cloud.toml", port=port, control_socket=work / "cloud.sock", nodes=nodes
    )


def _edge_toml(node: NodePlan, work: Path, relay: tuple[str, int]) -> Path:
    return write_edge_toml(
        work / f"edge-{node.node_id}.toml",
        node_id=node.node_id,
        key_id=node.node_id,
        key_file=_key_path(work, node),
        cloud=relay,
        serial_port=work / f"drive-{node.node_id}",
        tables={
            "local": {"host": "127.0.0.1"},
            "actuator": {"min_rad": -U_LIMIT_RAD, "max_rad": U_LIMIT_RAD},
            "compensator": {"policy": node.policy.value},
            "fallback": {"reference_m": node.reference_m},
            "session": {
                "hello_retry_s": 0.2,
                "hello_retry_max_s": 1.0,
                "counter_file": work / f"counter-{node.node_id}",
            },
        },
    )


# --- the run ----------------------------------------------------------------------------


@dataclass
class RunResult:
    """What a finished run left besides the recording.

    Attributes
    ----------
    status
        The pool's last ``status`` before the stop (tuples, modes, counters).
    wan
        Each emulator's exit summary (``dpccs-wan``), by profile.
    edge_stats
        Each edge daemon's exit ``stats`` object (docs/edge.md), by node id.
    """

    status: dict[str, Any]
    wan: dict[str, dict[str, Any]] = field(default_factory=dict)
    edge_stats: dict[int, dict[str, Any]] = field(default_factory=dict)


def _last_json(child: Child, prefix: str) -> dict[str, Any] | None:
    """The JSON object of the child's last output line containing ``prefix``."""
    for line in reversed(child.lines):
        at = line.find(prefix)
        if at >= 0:
            value = json.loads(line[at + len(prefix) :])
            return value if isinstance(value, dict) else None
    return None


def _request(sock: Path, payload: dict[str, Any]) -> Any:
    answer = ctl.request(sock, payload)
    if not answer.get("ok"):
        raise RunError(f"pool refused {payload}: {answer.get('error')}")
    return answer.get("result")


def _progress_line(elapsed: float, status: dict[str, Any]) -> str:
    cells = []
    for n in status.get("nodes", []):
        y, r = n.get("y"), n.get("reference")
        err = "   -   " if y is None or r is None else f"{abs(y - r) * 1e3:5.1f}mm"
        age = n.get("last_sample_age_s")
        # Nothing arrives during an outage: the mode shown would be the last one heard.
        mode = "silent" if age is not None and age > _SILENT_S else n["edge_mode"]
        cells.append(f"n{n['node']} {mode:<8} {err}")
    return f"{elapsed:6.1f} s | " + " | ".join(cells)


async def _relay(procs: Processes, name: str, argv: list[str]) -> tuple[Child, tuple[str, int]]:
    child = await procs.start(name, argv)
    line = await child.wait_line(lambda s: s.startswith("inside "), "'inside HOST:PORT' line")
    host, _, port = line.split()[1].rpartition(":")
    return child, (host, int(port))


#: Called about once a second with the seconds since the plants started and the
#: pool's status (``dpccs-ctl status --json``).
Progress = Callable[[float, dict[str, Any]], None]


def print_progress(elapsed: float, status: dict[str, Any]) -> None:
    """The demo's progress: one line per call, each node's mode and |y - r|."""
    print(_progress_line(elapsed, status), flush=True)


def relay_argv(plan: RunPlan, profile: str, index: int, cloud_port: int) -> list[str]:
    """The command line of the run's ``index``-th emulator, the one for ``profile``.

    Each emulator is its own NAT with its own public address (127.0.0.2 + index)
    and its own seed.
    """
    argv = [console_script("dpccs-wan"), "--inside", "127.0.0.1:0"]
    argv += ["--cloud", f"127.0.0.1:{cloud_port}", "--outside-host", f"127.0.0.{2 + index}"]
    argv += ["--profile", profile, "--seed", str(plan.seed + index)]
    if plan.profile_file is not None:
        argv += ["--profile-file", str(plan.profile_file)]
    return argv


async def _scenario(
    plan: RunPlan, procs: Processes, work: Path, progress: Progress | None
) -> RunResult:
    loop = asyncio.get_running_loop()
    port = free_port()
    for node in plan.nodes:
        write_key(_key_path(work, node))
    sock = work / "cloud.sock"
    pool_argv = [
        console_script("dpccs-cloud"),
        "serve",
        "--config",
        str(_cloud_toml(plan, work, port)),
    ]
    pool_argv += ["--rrd", str(plan.out_dir / "recording.rrd"), "--log-level", "INFO"]
    if plan.connect_url is not None:
        pool_argv += ["--rerun-connect", plan.connect_url]
    pool = await procs.start("pool", pool_argv)
    await pool.wait_line(lambda s: "serving" in s, "'serving' line")
    for node in plan.nodes:
        if node.pid_only:
            await asyncio.to_thread(
                _request, sock, {"cmd": "set-mode", "node": node.node_id, "mode": "pid"}
            )

    # One emulator per profile, each its own NAT with its own public address.
    relays: dict[str, tuple[Child, tuple[str, int]]] = {}
    for i, profile in enumerate(sorted({n.profile for n in plan.nodes})):
        argv = relay_argv(plan, profile, i, port)
        relays[profile] = await _relay(procs, f"wan-{profile}", argv)

    for node in plan.nodes:
        argv = [console_script("dpccs-fake-drive"), "--link", str(work / f"drive-{node.node_id}")]
        argv += ["--seed", str(plan.seed * 1000 + node.node_id)]
        if plan.plant_config is not None:
            argv += ["--plant-config", str(plan.plant_config)]
        drive = await procs.start(f"drive-{node.node_id}", argv)
        await drive.wait_line(lambda s: s.startswith("/"), "pty path")
    for node in plan.nodes:
        config = _edge_toml(node, work, relays[node.profile][1])
        await procs.start(
            f"edge-{node.node_id}", [console_script("dpccs-edge"), "--config", str(config)]
        )

    steps = sorted((at, n.node_id, r) for n in plan.nodes for at, r in n.reference_steps)
    at_switch = {n.node_id: n.step_at_switch_m for n in plan.nodes if n.step_at_switch_m}
    t0 = loop.time()
    next_progress = 0.0
    status: dict[str, Any] = {}
    while True:
        procs.check_alive()
        elapsed = loop.time() - t0
        if elapsed >= plan.duration_s:
            break
        try:
            status = await asyncio.to_thread(_request, sock, {"cmd": "status"})
        except (OSError, ValueError) as err:
            # A dead pool shows on its socket before its exit is reaped: wait for that,
            # so the error names the death rather than the socket.
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(pool.process.wait(), STOP_TIMEOUT_S)
            procs.check_alive()
            raise RunError(f"control socket {sock}: {err}") from err
        for n in status["nodes"]:
            target = at_switch.get(n["node"])
            if target is not None and n["mode"] == "DDPC":
                await asyncio.to_thread(
                    _request, sock, {"cmd": "set-reference", "node": n["node"], "value": target}
                )
                del at_switch[n["node"]]
        while steps and steps[0][0] <= elapsed:
            _, node_id, r = steps.pop(0)
            await asyncio.to_thread(
                _request, sock, {"cmd": "set-reference", "node": node_id, "value": r}
            )
        if progress is not None and elapsed >= next_progress:
            progress(elapsed, status)
            next_progress += _PROGRESS_S
        # Wake at the next poll, or at once when a child dies.
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(procs.died.wait(), _POLL_S)

    result = RunResult(await asyncio.to_thread(_request, sock, {"cmd": "status"}))
    # Stop the way a deployment would: edges (GOODBYE), drives, emulators, the pool last
    # so that it records everything and flushes the recording.
    by_kind = {
        kind: [c for c in procs.children if c.name.startswith(kind)]
        for kind in ("edge-", "drive-", "wan-", "pool")
    }
    await procs.stop(by_kind["edge-"], STOP_TIMEOUT_S)
    for child in by_kind["edge-"]:
        stats = _last_json(child, " stats ")
        if stats is not None:
            result.edge_stats[int(child.name.removeprefix("edge-"))] = stats
    await procs.stop(by_kind["drive-"], STOP_TIMEOUT_S)
    await procs.stop(by_kind["wan-"], STOP_TIMEOUT_S)
    for profile, (child, _) in relays.items():
        summary = _last_json(child, "summary ")
        if summary is not None:
            result.wan[profile] = summary
    await procs.stop(by_kind["pool"], _POOL_STOP_TIMEOUT_S)
    return result


async def run_plan(
    plan: RunPlan, *, progress: Progress | None = print_progress, announce: bool = True
) -> RunResult:
    """Start everything, play the plan, stop everything; what the run left.

    ``progress`` is called about once a second; ``announce`` prints each
    child's name and pid as it starts.

    Raises
    ------
    RunError
        A child did not start, died, or did not stop cleanly; nothing is left running.
    """
    plan.out_dir.mkdir(parents=True, exist_ok=True)
    logs = plan.out_dir / "logs"
    logs.mkdir(exist_ok=True)
    (plan.out_dir / "recording.rrd").unlink(missing_ok=True)
    work = Path(tempfile.mkdtemp(prefix=_WORK_PREFIX, dir="/tmp"))
    procs = Processes(logs, announce=announce)
    loop = asyncio.get_running_loop()
    for signum in _INTERRUPTS:
        loop.add_signal_handler(signum, procs.interrupt, signum)
    try:
        result = await _scenario(plan, procs, work, progress)
        procs.check_alive()
    finally:
        for signum in _INTERRUPTS:
            loop.remove_signal_handler(signum)
        # Shielded: a cancellation must not cut the clean-up short.
        await asyncio.shield(procs.stop_all())
        shutil.rmtree(work, ignore_errors=True)
    if procs.stop_problems:
        raise RunError("; ".join(procs.stop_problems))
    return result


# --- figures from the recording ---------------------------------------------------------


@dataclass(frozen=True, slots=True)
class NodeSummary:
    """One node's figures, as ``summary.json`` holds them (docs/demo.md explains each).

    Times are seconds since the node's first sample reached the pool. The step
    figures (``iae``, ``ise``, ``overshoot_m``, ``settling_time_s``) cover the
    last reference change to the end of the run (without a change: the switch
    to the end). ``loss_rate`` is the recording's ticks without a fresh
    sequence (late ones count); ``packet_loss`` is what the WAN emulator dropped.
    """

    node_id: int
    label: str
    profile: str
    compensator: str
    delay_aware: bool
    internal_tuple: str | None
    mapped_tuple: str | None
    emulator_mapped_tuple: str | None
    references_m: list[float]
    reference_changes_at_s: list[float]
    switched_to_ddpc_at_s: float | None
    mode_at_end: str | None
    ddpc_share_after_switch: float | None
    ddpc_share_last_5s: float | None
    final_abs_error_m: float | None
    iae: float | None
    ise: float | None
    overshoot_m: float | None
    settling_time_s: float | None
    delay_ms: dict[str, float] | None
    loss_rate: float | None
    packet_loss: dict[str, float] | None
    tau_histogram: dict[str, int]
    fallback_count: int
    end_stop_reports: int | None
    end_margin_m: float | None
    drive_holds: int | None


#: Modes in which the edge applies the cloud's sequences.
_CLOUD_MODES = ("PID", "DDPC")


def _modes(rec: Recording, node_id: int) -> list[tuple[int, str]]:
    series = rec.get(layout.node_path(node_id, layout.MODE))
    if series is None or series.k is None:
        return []
    return list(zip(series.k.tolist(), series.strings(), strict=True))


def _flow(result: RunResult, profile: str, internal: str | None) -> dict[str, Any] | None:
    """The emulator's record of the flow from ``internal`` (the node's edge)."""
    flows = result.wan.get(profile, {}).get("flows", [])
    return next((f for f in flows if f["internal"] == internal), None)


def _delay_dict(delay: DelayStats) -> dict[str, float]:
    return {
        "mean": delay.mean_ms,
        "min": delay.min_ms,
        "max": delay.max_ms,
        "p99": delay.p99_ms,
        "n": float(delay.n),
    }


def _dropped(direction: dict[str, Any]) -> float:
    sent = direction["sent"]
    return (direction["lost"] + direction["blackout"]) / sent if sent else 0.0


def node_summary(
    rec: Recording,
    report: NodeReport,
    plan: NodePlan,
    result: RunResult,
    ts: float,
    beam_length: float,
) -> NodeSummary:
    """A node's figures from the recording, its tuples from the pool and the emulator."""
    nodes = result.status.get("nodes", [])
    line: dict[str, Any] = next((n for n in nodes if n["node"] == plan.node_id), {})
    internal = line.get("internal")
    flow = _flow(result, plan.profile, internal)
    edge = result.edge_stats.get(plan.node_id, {})
    modes = _modes(rec, plan.node_id)
    switched_k = next((k for k, name in modes if name == "DDPC"), None)
    first_cloud = next((i for i, (_, name) in enumerate(modes) if name in _CLOUD_MODES), 0)
    delay = report.delay
    summary = NodeSummary(
        node_id=plan.node_id,
        label=plan.label,
        profile=plan.profile,
        compensator=plan.policy.value,
        delay_aware=plan.delay_aware,
        internal_tuple=internal,
        mapped_tuple=line.get("mapped"),
        emulator_mapped_tuple=None if flow is None else flow["mapped"],
        references_m=[],
        reference_changes_at_s=[],
        switched_to_ddpc_at_s=None,
        mode_at_end=modes[-1][1] if modes else None,
        ddpc_share_after_switch=None,
        ddpc_share_last_5s=None,
        final_abs_error_m=None,
        iae=None,
        ise=None,
        overshoot_m=None,
        settling_time_s=None,
        delay_ms=None if delay is None else _delay_dict(delay),
        loss_rate=report.loss_rate,
        packet_loss=None
        if flow is None
        else {"uplink": _dropped(flow["uplink"]), "downlink": _dropped(flow["downlink"])},
        tau_histogram={str(tau): n for tau, n in report.tau_histogram.items()},
        # The edge starts in FALLBACK until the cloud answers: count only later ones.
        fallback_count=sum(1 for _, name in modes[first_cloud:] if name == "FALLBACK"),
        end_stop_reports=edge.get("drive", {}).get("end_stop_reports"),
        end_margin_m=None,
        drive_holds=edge.get("measurements", {}).get("holds"),
    )
    y, r = rec.quantity(plan.node_id, "y"), rec.quantity(plan.node_id, "r")
    if y is None or r is None or y.k is None or r.k is None or y.k.size == 0:
        return summary
    # y and r are two instances of the same rows; intersect in case a row lacks one.
    k, iy, ir = np.intersect1d(y.k, r.k, return_indices=True)
    yv, rv = y.values[iy], r.values[ir]
    k0 = int(k[0])
    t = (k - k0) * ts
    changes = change_points(rv)
    start = int(changes[-1]) if changes.size else 0
    if not changes.size and switched_k is not None:
        start = int(np.searchsorted(k, switched_k))
    step = step_metrics(t[start:], yv[start:], float(rv[-1]))
    size = abs(step.target - step.y0)
    final = t >= t[-1] - FINAL_WINDOW_S
    # The mode lane holds changes only: each sample's mode is the last change at or before it.
    in_ddpc = np.zeros(k.size, dtype=bool)
    if modes:
        mode_k = np.array([mk for mk, _ in modes])
        ddpc = np.array([name == "DDPC" for _, name in modes])
        at = np.searchsorted(mode_k, k, side="right") - 1
        in_ddpc = np.where(at >= 0, ddpc[np.maximum(at, 0)], False)
    after = k >= switched_k if switched_k is not None else np.zeros(k.size, dtype=bool)
    return dataclasses.replace(
        summary,
        ddpc_share_after_switch=float(in_ddpc[after].mean()) if after.any() else None,
        ddpc_share_last_5s=float(in_ddpc[final].mean()),
        # The drive flags END_STOP only while the ball rests there at a report: a brief
        # touch shows here instead, as a margin near zero.
        end_margin_m=float(min(yv.min(), beam_length - yv.max())),
        references_m=[float(rv[0])] + [float(rv[i]) for i in changes],
        reference_changes_at_s=[round(float(t[i]), 3) for i in changes],
        switched_to_ddpc_at_s=None if switched_k is None else round((switched_k - k0) * ts, 3),
        final_abs_error_m=float(np.mean(np.abs(yv[final] - rv[final]))),
        iae=step.iae,
        ise=step.ise,
        overshoot_m=None if step.overshoot_pct is None else step.overshoot_pct / 100 * size,
        settling_time_s=step.settling_time_s,
    )


def read_back(plan: RunPlan, result: RunResult) -> tuple[Report, Recording, list[NodeSummary]]:
    """The recording of a finished run, its analysis and every node's summary.

    Raises
    ------
    RunError
        A node has no samples in the recording.
    """
    rec = Recording([plan.out_dir / "recording.rrd"])
    report = analyze(rec)
    plant = load_plant(plan.plant_config) if plan.plant_config is not None else BallBeam()
    length = plant.params.beam_length if isinstance(plant, BallBeam) else math.inf
    reports = {n.node_id: n for n in report.nodes}
    summaries = []
    for node in plan.nodes:
        node_report = reports.get(node.node_id)
        if node_report is None:
            raise RunError(f"node {node.node_id} has no samples in the recording")
        ts = report.sample_period_s
        summaries.append(node_summary(rec, node_report, node, result, ts, length))
    return report, rec, summaries


def jsonable(obj: Any) -> Any:
    """NaN and infinities as ``null``, as JSON has none."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
