"""``dpccs``: the end-to-end demo and the paper's experiments, on real processes.

``dpccs demo`` starts a cloud pool (``dpccs-cloud``), one WAN + NAT emulator
(``dpccs-wan``) and, per simulated plant, a fake servo drive on a real
pseudo-terminal (``dpccs-fake-drive``) and an edge daemon (``dpccs-edge``)
that talks real UDP to the pool through the emulator. It then plays the
paper's scenario: PID bootstrap, the automatic switch to DDPC once 2N + j
samples exist, and a reference change, every plant with its own reference.
While it runs it prints one progress line per second; at the end a table per
node, and it writes ``recording.rrd`` (the pool's Rerun recording),
``summary.json`` (figures computed from that recording read back) and PNG plots.

``dpccs experiment paper`` runs Section 5 of the paper the same way, one node
per condition in one pool, and writes ``results.md`` with figures.

Exit status: 0 when the run completed and every check passed; 1 when a process
failed to start or died (named with its exit status); 2 for a wrong command
line; 3 when the run completed but a check failed (a node never reached DDPC,
left it, missed the final-error target, or a ball hit an end stop). Nothing
started is left running: each child leads its own process group, gets SIGTERM,
then SIGKILL, and whatever is left in its group is killed, whatever happens.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ctypes
import dataclasses
import json
import math
import os
import shutil
import signal
import socket
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cloud_pool import ctl
from common import defaults
from common.compensator import CompensatorPolicy
from common.plant import BallBeam, load_plant
from common.wan import PROFILES
from telemetry import layout
from telemetry.analyze import NodeReport, Recording, Report, analyze, write_plots
from telemetry.metrics import DelayStats, change_points, step_metrics

#: Plants the demo runs, its length and its delay profile (``make demo``).
DEFAULT_NODES = 3
DEFAULT_DURATION_S = 60.0
DEFAULT_PROFILE = "paper-beijing-17h"
#: The reference change comes at this fraction of the run: the plants then have
#: the rest of it to settle before the final-error window.
REFERENCE_CHANGE_AT = 0.6
#: The final error is the mean of |y - r| over this last stretch of the run.
FINAL_WINDOW_S = 5.0
#: What the demo checks the final error against (the issue's acceptance).
FINAL_ERROR_LIMIT_M = 0.005
#: A ball closer than this to either end of the beam has hit (or all but hit) its stop.
END_MARGIN_M = 0.001
#: Least share of the last stretch a node must spend in DDPC. Not 100 %: over a
#: lossy link the pool bridges a long gap with N samples of PID before it resumes
#: DDPC on the kept predictor, and a run may end inside such a bridge.
DDPC_SHARE_LIMIT = 0.5
#: The references: node i starts at FIRST[i % 3] and changes to SECOND[i % 3]
#: (5 cm steps), inside the 0.4 m beam with room for the transients.
FIRST_REFERENCES_M = (0.20, 0.25, 0.15)
SECOND_REFERENCES_M = (0.25, 0.20, 0.20)

#: DDPC settings of every node (cloud.toml [[nodes]]): the project's N and j,
#: 2N + j - 1 = 139 samples, 2.8 s of PID at Ts = 20 ms. lambda weighs u (rad)
#: against y (m); 1e-3 (the default is 1e-4) settles a 5 cm step in about 3 s with
#: less input activity (docs/demo.md, "Why these settings").
HORIZON_N = defaults.HORIZON_N
COLUMNS_J = defaults.WINDOW_J
LAMBDA = 1e-3
#: PRBS excitation added by the pool during the PID bootstrap (rad): without it
#: closed-loop data do not determine Lu and the pool refuses to switch.
DITHER_RAD = 0.01
#: PRBS excitation added by the pool during DDPC (rad): at rest the sliding window
#: otherwise loses the excitation that determines Lu within seconds, and a later
#: reference step then often starts the wrong way, by centimetres (docs/demo.md).
DDPC_DITHER_RAD = 0.005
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
#: How long a child may take to say it is ready, and to exit after SIGTERM.
_READY_TIMEOUT_S = 30.0
_STOP_TIMEOUT_S = 10.0
#: How long the rest of a process group may outlive its leader, and how often to look.
_GROUP_GRACE_S = 2.0
_GROUP_POLL_S = 0.02
#: The pool flushes the recording when it stops: give it longer.
_POOL_STOP_TIMEOUT_S = 30.0
#: prctl option: signal a child gets when the demo dies (so it cannot be orphaned).
_PR_SET_PDEATHSIG = 1

#: Signals to the demo that end the run the way a dying child does.
_INTERRUPTS = (signal.SIGINT, signal.SIGTERM)

EXIT_OK = 0
EXIT_PROCESS = 1
EXIT_USAGE = 2
EXIT_CHECK = 3


class DemoError(RuntimeError):
    """The run cannot go on: a child died or did not start (the message says which)."""


class Interrupted(DemoError):
    """SIGINT or SIGTERM to the demo itself: the run was stopped on purpose."""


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


@dataclass(frozen=True, slots=True)
class RunPlan:
    """A run: its nodes, how long, the seeds, the plant and where things go."""

    nodes: tuple[NodePlan, ...]
    duration_s: float
    seed: int
    plant_config: Path | None
    out_dir: Path
    connect_url: str | None = None


# --- children ---------------------------------------------------------------------------


def _bin(name: str) -> str:
    """A console script of this installation (next to the running interpreter)."""
    path = Path(sys.executable).parent / name
    if not path.exists():
        raise DemoError(f"{path} not found: install the project (make install)")
    return str(path)


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the demo dies, even by SIGKILL."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def _exit_text(status: int) -> str:
    if status < 0:
        return f"killed by {signal.Signals(-status).name}"
    return f"exit status {status}"


class Child:
    """A started process: its output lines (also written to a log file) and its end.

    Parameters
    ----------
    name
        How messages call it (``pool``, ``edge-2`` ...).
    process
        The running process, leader of its own process group.
    log_path
        Where its stdout and stderr lines go.
    """

    def __init__(self, name: str, process: asyncio.subprocess.Process, log_path: Path) -> None:
        self.name = name
        self.process = process
        self.lines: list[str] = []
        self.stopping = False
        self._log = log_path.open("w", encoding="utf-8")
        self._changed = asyncio.Event()
        self._pumps = [
            asyncio.create_task(self._pump(stream, tag))
            for stream, tag in ((process.stdout, "out"), (process.stderr, "err"))
            if stream is not None
        ]

    @property
    def pid(self) -> int:
        """Process id, also its process group id."""
        return self.process.pid

    async def _pump(self, stream: asyncio.StreamReader, tag: str) -> None:
        async for raw in stream:
            text = raw.decode(errors="replace").rstrip("\n")
            self._log.write(f"{tag}: {text}\n")
            self._log.flush()
            self.lines.append(text)
            self._changed.set()

    async def wait_line(self, match: Callable[[str], bool], what: str) -> str:
        """The first output line ``match`` accepts, waiting for it.

        Raises
        ------
        DemoError
            If the process exits or :data:`_READY_TIMEOUT_S` passes first.
        """
        loop = asyncio.get_running_loop()
        deadline = loop.time() + _READY_TIMEOUT_S
        seen = 0
        while True:
            for line in self.lines[seen:]:
                if match(line):
                    return line
            seen = len(self.lines)
            if self.process.returncode is not None:
                raise DemoError(
                    f"{self.name} (pid {self.pid}) {_exit_text(self.process.returncode)} "
                    f"before {what}; last lines:\n  " + "\n  ".join(self.lines[-5:])
                )
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise DemoError(f"{self.name} (pid {self.pid}): no {what} in {_READY_TIMEOUT_S} s")
            self._changed.clear()
            waiters = {
                asyncio.ensure_future(self._changed.wait()),
                asyncio.ensure_future(self.process.wait()),
            }
            _, pending = await asyncio.wait(
                waiters, timeout=remaining, return_when=asyncio.FIRST_COMPLETED
            )
            for task in pending:
                task.cancel()

    async def close_log(self) -> None:
        """Let the output pumps finish (the pipes close at exit), then close the log."""
        # A grandchild that inherited a pipe could keep it open: do not wait for ever.
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(asyncio.gather(*self._pumps), 2.0)
        for task in self._pumps:
            task.cancel()
        self._log.close()


class Processes:
    """Every process of a run: started in its own group, watched, stopped in order.

    Parameters
    ----------
    log_dir
        Where each child's log goes (``<name>.log``).
    """

    def __init__(self, log_dir: Path, *, announce: bool = True) -> None:
        self.log_dir = log_dir
        self.announce = announce
        self.children: list[Child] = []
        #: Problems while stopping: a non-zero exit, a SIGKILL needed, a straggler.
        self.stop_problems: list[str] = []
        self.died = asyncio.Event()
        #: The signal that interrupted the run, if one did.
        self.interrupted: str | None = None
        self._watchers: list[asyncio.Task[None]] = []

    async def start(self, name: str, argv: Sequence[str]) -> Child:
        """Start ``argv`` as ``name``; its output is read and logged from now on."""
        process = await asyncio.create_subprocess_exec(
            *argv,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
            start_new_session=True,  # its own process group: killpg reaches its children
            preexec_fn=_die_with_parent,
        )
        child = Child(name, process, self.log_dir / f"{name}.log")
        self.children.append(child)
        self._watchers.append(asyncio.create_task(self._watch(child)))
        if self.announce:
            print(f"started {name}: pid {child.pid}", flush=True)
        return child

    async def _watch(self, child: Child) -> None:
        await child.process.wait()
        if not child.stopping:
            self.died.set()

    def dead(self) -> list[Child]:
        """Children that exited on their own (not stopped by the demo)."""
        return [c for c in self.children if c.process.returncode is not None and not c.stopping]

    def interrupt(self, signum: int) -> None:
        """A signal to the demo: end the run as a dying child would (everything is stopped)."""
        self.interrupted = signal.Signals(signum).name
        self.died.set()

    def check_alive(self) -> None:
        """Raise :class:`DemoError` naming every child that died on its own, or the signal."""
        dead = self.dead()
        if dead:
            raise DemoError(
                "; ".join(
                    f"{c.name} (pid {c.pid}) {_exit_text(c.process.returncode or 0)}" for c in dead
                )
            )
        if self.interrupted is not None:
            raise Interrupted(f"interrupted by {self.interrupted}")

    async def stop(self, children: Sequence[Child], timeout: float) -> None:
        """SIGTERM each child, wait up to ``timeout`` s, SIGKILL its group if it is still there."""

        async def one(child: Child) -> None:
            if not child.stopping and child.process.returncode is not None:
                status = child.process.returncode
                self.stop_problems.append(f"{child.name} (pid {child.pid}) {_exit_text(status)}")
            child.stopping = True
            if child.process.returncode is None:
                # The leader only: the pool stops its own workers (a SIGTERM to the
                # group would reach them first and the pool would restart them).
                with contextlib.suppress(ProcessLookupError):
                    os.kill(child.pid, signal.SIGTERM)
                try:
                    await asyncio.wait_for(child.process.wait(), timeout)
                except TimeoutError:
                    self.stop_problems.append(
                        f"{child.name} (pid {child.pid}) still running {timeout:g} s after "
                        "SIGTERM: killed"
                    )
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(child.pid, signal.SIGKILL)
                    await child.process.wait()
                else:
                    status = await child.process.wait()  # at once: it has exited
                    if status != 0:
                        self.stop_problems.append(
                            f"{child.name} (pid {child.pid}) {_exit_text(status)} when stopped"
                        )
            await self._empty_group(child)
            await child.close_log()

        await asyncio.gather(*(one(c) for c in children))

    async def _empty_group(self, child: Child) -> None:
        """Wait for the rest of a stopped child's group to exit; SIGKILL what does not.

        The pool's helpers (forkserver, resource tracker) exit a moment after the
        pool itself; anything still there after :data:`_GROUP_GRACE_S` was left
        behind, and is killed and reported.
        """
        if await _group_gone(child.pid, _GROUP_GRACE_S):
            return
        left = [f"{pid} ({_command(pid)})" for pid in leftover_processes([child.pid])]
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.pid, signal.SIGKILL)
        if left:
            self.stop_problems.append(f"{child.name} left {', '.join(left)} running: killed")
        if not await _group_gone(child.pid, _GROUP_GRACE_S):
            self.stop_problems.append(f"{child.name}'s process group survives SIGKILL")

    async def stop_all(self) -> None:
        """Stop every child still running, newest first; nothing of theirs is left."""
        await self.stop([c for c in reversed(self.children)], _STOP_TIMEOUT_S)
        for task in self._watchers:
            task.cancel()


async def _group_gone(pgid: int, within: float) -> bool:
    """Whether process group ``pgid`` empties within ``within`` s (polled from /proc)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + within
    while leftover_processes([pgid]):
        if loop.time() >= deadline:
            return False
        await asyncio.sleep(_GROUP_POLL_S)  # /proc offers nothing to wait on
    return True


def _command(pid: int) -> str:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return "gone"
    return raw.replace(b"\0", b" ").decode(errors="replace").strip()[:80]


def leftover_processes(groups: Sequence[int]) -> list[int]:
    """Live (not zombie) processes in any of the process ``groups``, from ``/proc``."""
    wanted = set(groups)
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue  # gone meanwhile
        # The command name (field 2) may hold spaces and parentheses: split after it.
        state, _ppid, pgrp = stat.rsplit(")", 1)[1].split()[:3]
        if int(pgrp) in wanted and state != "Z":
            found.append(int(entry.name))
    return found


# --- configuration files ----------------------------------------------------------------


def _free_udp_port() -> int:
    """A UDP port nobody listens on now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _write_key(path: Path) -> None:
    path.write_text(os.urandom(32).hex() + "\n")
    path.chmod(0o600)


def _cloud_toml(plan: RunPlan, work: Path, port: int) -> Path:
    lines = [
        "[listen]",
        'host = "127.0.0.1"',
        f"port = {port}",
        "[pool]",
        f'control_socket = "{work / "cloud.sock"}"',
        "[telemetry]",
        'recording = ""',  # --rrd on the command line
    ]
    for node in plan.nodes:
        lines += [
            "[[nodes]]",
            f"id = {node.node_id}",
            f"key_id = {node.node_id}",
            f'key_file = "{work / f"node-{node.node_id}.key"}"',
            f"horizon = {HORIZON_N}",
            f"columns = {COLUMNS_J}",
            f"lambda = {LAMBDA}",
            # The paper's plain PID has no excitation; the others need it to switch.
            f"dither_rad = {0.0 if node.pid_only else DITHER_RAD}",
            f"ddpc_dither_rad = {0.0 if node.pid_only else DDPC_DITHER_RAD}",
            f"delay_aware = {'true' if node.delay_aware else 'false'}",
            f"u_min_rad = {-U_LIMIT_RAD}",
            f"u_max_rad = {U_LIMIT_RAD}",
            f"reference_m = {node.reference_m}",
        ]
    path = work / "cloud.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _edge_toml(node: NodePlan, work: Path, relay: tuple[str, int]) -> Path:
    path = work / f"edge-{node.node_id}.toml"
    path.write_text(
        f"""node_id = {node.node_id}
key_id = {node.node_id}
key_file = "{work / f"node-{node.node_id}.key"}"
[cloud]
host = "{relay[0]}"
port = {relay[1]}
[local]
host = "127.0.0.1"
[serial]
port = "{work / f"drive-{node.node_id}"}"
[actuator]
min_rad = {-U_LIMIT_RAD}
max_rad = {U_LIMIT_RAD}
[compensator]
policy = "{node.policy.value}"
[fallback]
reference_m = {node.reference_m}
[session]
hello_retry_s = 0.2
hello_retry_max_s = 1.0
counter_file = "{work / f"counter-{node.node_id}"}"
"""
    )
    return path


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
        raise DemoError(f"pool refused {payload}: {answer.get('error')}")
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


async def _scenario(
    plan: RunPlan, procs: Processes, work: Path, progress: Progress | None
) -> RunResult:
    loop = asyncio.get_running_loop()
    port = _free_udp_port()
    for node in plan.nodes:
        _write_key(work / f"node-{node.node_id}.key")
    sock = work / "cloud.sock"
    pool_argv = [_bin("dpccs-cloud"), "serve", "--config", str(_cloud_toml(plan, work, port))]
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
        argv = [_bin("dpccs-wan"), "--inside", "127.0.0.1:0", "--cloud", f"127.0.0.1:{port}"]
        argv += ["--outside-host", f"127.0.0.{2 + i}", "--profile", profile]
        argv += ["--seed", str(plan.seed + i)]
        relays[profile] = await _relay(procs, f"wan-{profile}", argv)

    for node in plan.nodes:
        argv = [_bin("dpccs-fake-drive"), "--link", str(work / f"drive-{node.node_id}")]
        argv += ["--seed", str(plan.seed * 1000 + node.node_id)]
        if plan.plant_config is not None:
            argv += ["--plant-config", str(plan.plant_config)]
        drive = await procs.start(f"drive-{node.node_id}", argv)
        await drive.wait_line(lambda s: s.startswith("/"), "pty path")
    for node in plan.nodes:
        config = _edge_toml(node, work, relays[node.profile][1])
        await procs.start(f"edge-{node.node_id}", [_bin("dpccs-edge"), "--config", str(config)])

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
                await asyncio.wait_for(pool.process.wait(), _STOP_TIMEOUT_S)
            procs.check_alive()
            raise DemoError(f"control socket {sock}: {err}") from err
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
    await procs.stop(by_kind["edge-"], _STOP_TIMEOUT_S)
    for child in by_kind["edge-"]:
        stats = _last_json(child, " stats ")
        if stats is not None:
            result.edge_stats[int(child.name.removeprefix("edge-"))] = stats
    await procs.stop(by_kind["drive-"], _STOP_TIMEOUT_S)
    await procs.stop(by_kind["wan-"], _STOP_TIMEOUT_S)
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
    DemoError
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
        raise DemoError("; ".join(procs.stop_problems))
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
    DemoError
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
            raise DemoError(f"node {node.node_id} has no samples in the recording")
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


# --- dpccs demo -------------------------------------------------------------------------


def demo_plan(args: argparse.Namespace) -> RunPlan:
    """The nodes of ``dpccs demo``: own references, one change at 60 % of the run."""
    nodes = []
    change_at = round(REFERENCE_CHANGE_AT * args.duration, 1)
    for i in range(args.nodes):
        nodes.append(
            NodePlan(
                node_id=i + 1,
                label="demo",
                profile=args.profile,
                policy=CompensatorPolicy(args.compensator),
                reference_m=FIRST_REFERENCES_M[i % 3],
                reference_steps=((change_at, SECOND_REFERENCES_M[i % 3]),),
            )
        )
    return RunPlan(tuple(nodes), args.duration, args.seed, args.plant_config, args.out)


def _fmt(value: float | None, spec: str, scale: float = 1.0) -> str:
    return "-" if value is None else format(value * scale, spec)


def _text(value: int | None) -> str:
    return "-" if value is None else str(value)


def summary_table(summaries: Sequence[NodeSummary]) -> str:
    """The end-of-run tables: the network as each node saw it, then its control."""
    lines = [
        "network (delay: total, as the edge measured it; loss: ticks without a fresh "
        "sequence / packets the emulator dropped up, down)",
        f"{'node':>4} {'internal (edge)':>21} {'mapped (pool sees)':>21} "
        f"{'delay mean/p99/max ms':>22} {'loss %':>6} {'pkt up/down %':>13}",
    ]
    for s in summaries:
        d, p = s.delay_ms, s.packet_loss
        delay = "-" if d is None else f"{d['mean']:.1f}/{d['p99']:.1f}/{d['max']:.1f}"
        packets = "-" if p is None else f"{p['uplink'] * 100:.2f}/{p['downlink'] * 100:.2f}"
        lines.append(
            f"{s.node_id:>4} {s.internal_tuple or '-':>21} {s.mapped_tuple or '-':>21} "
            f"{delay:>22} {_fmt(s.loss_rate, '.1f', 100):>6} {packets:>13}"
        )
    lines += [
        "",
        "control (step figures from the last reference change to the end; 2 % settling band)",
        f"{'node':>4} {'r m':>11} {'DDPC at':>8} {'DDPC %':>6} {'|y-r| 5 s':>10} {'IAE':>7} "
        f"{'ISE':>8} {'OS mm':>6} {'settle':>7} {'fallb.':>6} {'end mm':>6} {'holds':>5}",
    ]
    for s in summaries:
        refs = " > ".join(f"{r:g}" for r in s.references_m) or "-"
        lines.append(
            f"{s.node_id:>4} {refs:>11} {_fmt(s.switched_to_ddpc_at_s, '.2f'):>7}s "
            f"{_fmt(s.ddpc_share_after_switch, '.1f', 100):>6} "
            f"{_fmt(s.final_abs_error_m, '.2f', 1e3):>8}mm "
            f"{_fmt(s.iae, '.4f'):>7} {_fmt(s.ise, '.5f'):>8} "
            f"{_fmt(s.overshoot_m, '.1f', 1e3):>6} {_fmt(s.settling_time_s, '.2f'):>6}s "
            f"{s.fallback_count:>6} {_fmt(s.end_margin_m, '.1f', 1e3):>6} "
            f"{_text(s.drive_holds):>5}"
        )
    return "\n".join(lines)


def demo_checks(summaries: Sequence[NodeSummary]) -> list[str]:
    """What failed of the demo's acceptance, one line each (empty: all passed)."""
    failed = []
    for s in summaries:
        name = f"node {s.node_id}"
        share = s.ddpc_share_last_5s
        if s.switched_to_ddpc_at_s is None:
            failed.append(f"{name} never switched to DDPC")
        elif share is None or share < DDPC_SHARE_LIMIT:
            failed.append(
                f"{name} was in DDPC for {_fmt(share, '.0f', 100)} % of the last "
                f"{FINAL_WINDOW_S:g} s, not at least {DDPC_SHARE_LIMIT * 100:g} %"
            )
        if s.final_abs_error_m is None or s.final_abs_error_m >= FINAL_ERROR_LIMIT_M:
            failed.append(
                f"{name}: final |y - r| {_fmt(s.final_abs_error_m, '.4f')} m, "
                f"not below {FINAL_ERROR_LIMIT_M} m"
            )
        if s.mapped_tuple is None or s.mapped_tuple == s.internal_tuple:
            failed.append(f"{name}: the pool did not see a NAT-mapped tuple")
        elif s.mapped_tuple != s.emulator_mapped_tuple:
            failed.append(
                f"{name}: the pool saw {s.mapped_tuple}, the emulator mapped "
                f"{s.emulator_mapped_tuple}"
            )
        if s.end_stop_reports or (s.end_margin_m is not None and s.end_margin_m < END_MARGIN_M):
            failed.append(
                f"{name}: the ball reached an end of the beam (closest "
                f"{_fmt(s.end_margin_m, '.1f', 1e3)} mm, {s.end_stop_reports} end-stop reports)"
            )
    return failed


def _viewer(out_dir: Path) -> str | None:
    """Spawn a Rerun viewer for the live run if there is a display; its URL, else None."""
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    recording = out_dir / "recording.rrd"
    if rerun is None:
        print(f"viewer: no 'rerun' command here; after the run open {recording} with it")
        return None
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print(f"viewer: no display; after the run: {rerun} {recording}")
        return None
    # Left running for the user on purpose: it is their window, not part of the run.
    viewer = os.spawnv(os.P_NOWAIT, rerun, [rerun])
    print(f"viewer: started {rerun} (pid {viewer}); it stays open after the run")
    return "rerun+http://127.0.0.1:9876/proxy"


def run_demo(args: argparse.Namespace) -> int:
    """``dpccs demo``; returns the exit status."""
    plan = demo_plan(args)
    if args.viewer:
        plan = dataclasses.replace(plan, connect_url=_viewer(args.out))
    print(
        f"dpccs demo: {args.nodes} plants, {args.duration:g} s, profile {args.profile}, "
        f"compensator {args.compensator}, seed {args.seed}; output in {args.out}/"
    )
    for node in plan.nodes:
        ((at, r),) = node.reference_steps
        print(f"  node {node.node_id}: r = {node.reference_m} m, then {r} m at {at:g} s")
    try:
        result = asyncio.run(run_plan(plan))
    except DemoError as err:
        print(f"dpccs demo: error: {err}", file=sys.stderr)
        print(f"dpccs demo: logs of every process in {args.out / 'logs'}/", file=sys.stderr)
        return EXIT_PROCESS
    report, rec, summaries = read_back(plan, result)
    plots = write_plots(report, rec, args.out)
    summary = {
        "profile": args.profile,
        "duration_s": args.duration,
        "recording": str(args.out / "recording.rrd"),
        "compensator": args.compensator,
        "seed": args.seed,
        "plots": [str(p) for p in plots],
        "nodes": [dataclasses.asdict(s) for s in summaries],
        # Per-flow figures are in each node's packet_loss and tuples.
        "wan": {p: {k: v for k, v in w.items() if k != "flows"} for p, w in result.wan.items()},
    }
    (args.out / "summary.json").write_text(json.dumps(jsonable(summary), indent=2) + "\n")
    print()
    print(summary_table(summaries))
    print(
        f"\nwrote {args.out / 'recording.rrd'}, {args.out / 'summary.json'}, "
        f"{', '.join(p.name for p in plots)}"
    )
    failed = demo_checks(summaries)
    for line in failed:
        print(f"check failed: {line}", file=sys.stderr)
    if not failed:
        print(
            f"all checks passed: every node switched to DDPC and ran in DDPC through the last "
            f"{FINAL_WINDOW_S:g} s, final |y - r| < {FINAL_ERROR_LIMIT_M * 1e3:g} mm, no ball "
            "reached an end of the beam, the pool saw NAT-mapped tuples"
        )
    return EXIT_CHECK if failed else EXIT_OK


# --- command line -----------------------------------------------------------------------


def _positive(text: str) -> float:
    value = float(text)
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _count(text: str) -> int:
    value = int(text)
    if not 1 <= value <= 50:
        raise argparse.ArgumentTypeError(f"must be 1..50, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``dpccs``."""
    parser = argparse.ArgumentParser(
        prog="dpccs",
        description="Run the whole DPCCS system on this machine: a cloud pool, simulated "
        "ball-beam plants behind edge daemons, and a WAN + NAT emulator between them.",
        epilog="Start with 'dpccs demo' (what 'make demo' runs). docs/demo.md explains the "
        "output; docs/experiments.md the paper's experiments.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    demo = sub.add_parser(
        "demo",
        help="the paper's scenario on K plants, with progress, a table and plots",
        description="Start a cloud pool, K simulated ball-beams (fake drive on a pty + edge "
        "daemon each) and a WAN + NAT emulator, and run the paper's scenario: PID bootstrap, "
        "switch to DDPC once 2N + j samples exist, a reference change at 60 % of the run. "
        "Writes DIR/recording.rrd, DIR/summary.json, DIR/node-<id>.png, DIR/delays.png and "
        "DIR/logs/. Exit status: 0 all checks passed; 1 a process failed; 3 a check failed.",
        epilog="examples:\n"
        "  dpccs demo                              3 plants, 60 s, Beijing 17:00 delays\n"
        "  dpccs demo --profile lossy --nodes 2    5 % bursty loss\n"
        "  dpccs demo --profile outage             a 5 s blackout 20 s in\n"
        "  dpccs demo --compensator off            apply element 0 whatever the delay\n"
        "  dpccs demo --viewer                     watch it live in the Rerun viewer",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    demo.add_argument(
        "--nodes", type=_count, default=DEFAULT_NODES, metavar="K", help="plants (default: 3)"
    )
    demo.add_argument(
        "--duration",
        type=_positive,
        default=DEFAULT_DURATION_S,
        metavar="S",
        help="seconds of control after the plants start (default: 60)",
    )
    demo.add_argument(
        "--profile",
        default=DEFAULT_PROFILE,
        choices=sorted(PROFILES),
        metavar="NAME",
        help="WAN delay/loss profile (default: %(default)s; 'dpccs-wan --list-profiles' "
        "describes each: " + ", ".join(sorted(PROFILES)) + ")",
    )
    demo.add_argument(
        "--plant-config",
        type=Path,
        metavar="FILE",
        help="plant file for every simulated plant (docs/plant.md; default: the paper's ball-beam)",
    )
    demo.add_argument(
        "--compensator",
        default=CompensatorPolicy.ALIGNED.value,
        choices=[p.value for p in CompensatorPolicy],
        help="edge compensator policy (default: %(default)s; 'paper' is tau = [delay/Ts])",
    )
    demo.add_argument(
        "--out",
        type=Path,
        default=Path("demo-out"),
        metavar="DIR",
        help="output directory (default: demo-out/)",
    )
    demo.add_argument(
        "--viewer",
        action="store_true",
        help="open the Rerun viewer and stream the run to it (or say how to open the "
        "recording when there is no display)",
    )
    demo.add_argument(
        "--seed", type=int, default=1, metavar="N", help="seed of the WAN emulator (default: 1)"
    )
    experiment = sub.add_parser(
        "experiment",
        help="reproduce the paper's experiments and write results.md",
        description="Reproduce an experiment of the paper on this machine.",
    )
    which = experiment.add_subparsers(dest="experiment", required=True, metavar="EXPERIMENT")
    paper = which.add_parser(
        "paper",
        help="Section 5: PID, DDPC without and with the compensator, switching",
        description="Reproduce Section 5 of the paper with the simulator in place of the lab's "
        "ball-beam: (a) PID (9.0, 3.0, 7.5) to 0.2 m over the cloud; (b) DDPC without the "
        "compensator; (c) with it (policies paper and aligned, plain and delay-aware DDPC); "
        "(d) a reference change at the switch; each under two of the paper's delay profiles "
        "and the lossy, slow and outage ones, over several seeds, plus the paper's delay "
        "table from one node per paper profile. One pool per batch runs every condition at "
        "once. Writes DIR/results.md (every number from this run), DIR/results.json, "
        "DIR/fig-*.png and DIR/runs/<batch>/ (recording and logs). A batch takes its "
        "duration plus about 4 s; the defaults run 18 batches (about 14 minutes).",
        epilog="examples:\n"
        "  dpccs experiment paper --quick          one seed, 20 s, one profile: a smoke run\n"
        "  dpccs experiment paper                  3 seeds x 6 batches of 40 s (~14 min)\n"
        "  dpccs experiment paper --seeds 5 --out exp5/",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    paper.add_argument(
        "--out",
        type=Path,
        default=Path("experiment-out"),
        metavar="DIR",
        help="output directory (default: experiment-out/)",
    )
    paper.add_argument(
        "--seeds", type=_count, metavar="N", help="seeds 1..N (default: 3; 1 with --quick)"
    )
    paper.add_argument(
        "--duration",
        type=_positive,
        metavar="S",
        help="seconds per batch (default: 40; 20 with --quick)",
    )
    paper.add_argument(
        "--quick",
        action="store_true",
        help="a short smoke run: one seed, 20 s, only paper-beijing-17h besides the delay table",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``dpccs``; returns the exit status."""
    args = build_parser().parse_args(argv)
    if args.command == "experiment":
        # Imported here: the experiment module builds on this one.
        from cloud_pool.experiment import run_experiment

        return run_experiment(args)
    if args.plant_config is not None and not args.plant_config.is_file():
        print(f"dpccs demo: error: no plant file {args.plant_config}", file=sys.stderr)
        return EXIT_USAGE
    return run_demo(args)


if __name__ == "__main__":
    # `python -m cloud_pool.demo` (make demo) without arguments is the demo.
    sys.exit(main(sys.argv[1:] or ["demo"]))
