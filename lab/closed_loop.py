"""Closed loops in one process: the real edge and pool cores, simulated plants and links.

The experiments' sweeps need hundreds of node-minutes; as real processes they
would take hours on two cores. Here every piece of the control path is the
product's own pure class, driven by a simulated clock:

* the edge: :func:`edge_daemon.daemon.build_core` from an ``edge.toml`` loaded by
  :func:`common.config.load_edge_config` (session, compensator, guard, fallback
  PID: exactly the daemon's core);
* the pool: :class:`cloud_pool.front.FrontCore` (authentication, bind table,
  replay window, routing) and :class:`cloud_pool.pool.WorkerCore` (the fleet, DDPC)
  from a ``cloud.toml`` loaded by :func:`common.config.load_cloud_config`;
* the world: :class:`lab.plant.BallBeam` per node and one
  :class:`lab.wan.impairments.Impairment` per direction (the relay's own model).

A case may also make the pool deliberately wrong (:data:`lab.fake_cloud.WRONG_KINDS`):
the worker's answers for that node are rewritten between worker and front, so
the edge receives authenticated sequences in mode DDPC that would run the ball
into an end, and only its safety guard stands between them and the plant.

Time advances tick by tick. Inside a tick every datagram is delivered at its
own arrival time; datagrams that reach the pool within one millisecond share one
worker cycle, as they would in the pool's batches. The plant holds ``u(k)``
from tick ``k`` to ``k + 1``. What the real processes add (scheduling jitter,
the serial link's round trip, the kernel) is what a few real-process points of
each experiment check.
"""

from __future__ import annotations

import heapq
import logging
import math
import random
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cloud_pool.front import FrontCore
from cloud_pool.ipc import Event, batch, decode_to_front, pack_event, pack_result
from cloud_pool.pool import WorkerCore
from common.compensator import CompensatorPolicy
from common.config import load_cloud_config, load_edge_config
from common.protocol import Mode, NetTuple
from edge_daemon.core import EdgeCore
from edge_daemon.daemon import build_core
from lab.fake_cloud import WRONG_KINDS
from lab.harness import TomlTable, write_cloud_toml, write_edge_toml, write_key
from lab.plant import BallBeam, BallBeamParams
from lab.wan.impairments import Impairment, Link

FloatArray = npt.NDArray[np.float64]

_NS = 1_000_000_000
#: Arrivals at the pool within this much of each other share one worker cycle.
CYCLE_NS = 1_000_000
#: How long a worker cycle takes on the simulated clock, unless told otherwise.
CLOUD_COMPUTE_S = 0.001
_CLOUD = NetTuple("198.51.100.1", 5000)
_EDGE_HOST = "192.0.2.1"
_EDGE_PORT0 = 40000


@dataclass(frozen=True, slots=True)
class LoopCase:
    """One closed loop: a plant, the link to the pool, the node's settings and a plan.

    Attributes
    ----------
    label
        Names the case in tables.
    plant
        The simulated ball-beam (noise, start, servo, ball).
    uplink, downlink
        The two directions of the WAN.
    node
        ``[[nodes]]`` keys of cloud.toml beyond id, key and limits (``horizon``,
        ``lambda``, ...); the product's defaults apply to the rest.
    edge
        Tables of edge.toml beyond the generated ones (``{"guard": {...}}``).
    policy
        The edge's compensator policy.
    reference_m
        Reference from the start.
    steps
        ``(at_s, r)``: the operator sets the reference to ``r`` at ``at_s``.
    pid_only
        The operator holds the node on PID from the start (``set-mode pid``).
    seed
        Seeds the link's draws.
    u_limit_rad
        Symmetric actuator limit, edge and cloud.
    wrong
        One of :data:`lab.fake_cloud.WRONG_KINDS`: every answer of the pool to this
        node is rewritten that way (``sign-flip``: the pool's own sequence negated;
        ``saturate-high`` / ``-low``: the limit throughout), in mode DDPC.
    """

    label: str
    plant: BallBeamParams
    uplink: Link = field(default_factory=Link)
    downlink: Link = field(default_factory=Link)
    node: TomlTable = field(default_factory=dict)
    edge: Mapping[str, TomlTable] = field(default_factory=dict)
    policy: CompensatorPolicy = CompensatorPolicy.ALIGNED
    reference_m: float = 0.2
    steps: tuple[tuple[float, float], ...] = ()
    pid_only: bool = False
    seed: int = 0
    u_limit_rad: float = 0.7
    wrong: str | None = None

    def __post_init__(self) -> None:
        if self.wrong is not None and self.wrong not in WRONG_KINDS:
            raise ValueError(f"wrong must be one of {', '.join(WRONG_KINDS)}, got {self.wrong!r}")


@dataclass(frozen=True, slots=True)
class LoopTrace:
    """What one loop did, per tick ``k`` at ``t = k Ts``."""

    case: LoopCase
    t: FloatArray
    y: FloatArray  # measured (noise, quantisation)
    y_true: FloatArray  # the ball's true position
    u: FloatArray  # applied
    r: FloatArray  # the reference the edge knew
    mode: npt.NDArray[np.int8]  # common.protocol.Mode values
    delay_ms: FloatArray  # the edge's last measured round trip (NaN before the first)
    end_contacts: int
    closest_to_end_m: float
    first_ddpc_s: float | None
    guard_entries: int
    fallback_entries: int


@dataclass(frozen=True, slots=True)
class StepFigures:
    """Figures of a reference step, from the true position.

    ``settle_s`` is the last time outside a band of ``max(2 % of the step, 2 sigma)``
    around the new reference (``inf`` when still outside at the end); ``final_mm`` the
    mean absolute error over the last second.
    """

    iae_mm_s: float
    ise_mm2_s: float
    overshoot_mm: float
    settle_s: float
    final_mm: float
    largest_deviation_mm: float


class _Loop:
    def __init__(self, case: LoopCase, node_id: int, core: EdgeCore, ts_ns: int) -> None:
        self.case = case
        self.node_id = node_id
        self.core = core
        self.ts_ns = ts_ns
        self.source = NetTuple(_EDGE_HOST, _EDGE_PORT0 + node_id)
        self.plant = BallBeam(case.plant)
        rng = random.Random(case.seed * 1_000_003 + node_id)
        self.up = Impairment(case.uplink, random.Random(rng.getrandbits(64)))
        self.down = Impairment(case.downlink, random.Random(rng.getrandbits(64)))
        self.u = 0.0
        self.rows: list[tuple[float, float, float, float, float, int, float]] = []
        self.first_ddpc_s: float | None = None
        self.closest = float("inf")
        self.steps = sorted(case.steps)


def quiet_pool_log() -> None:
    """Keep the pool's per-event log lines (guard take-overs, switches) off stderr.

    In-process, hundreds of loops share one process and the experiments count
    those events themselves; errors still show.
    """
    logging.getLogger("cloud_pool").setLevel(logging.ERROR)


def _write_configs(cases: Sequence[LoopCase], work: Path, ts_s: float) -> tuple[Path, list[Path]]:
    nodes: list[TomlTable] = []
    edges: list[Path] = []
    for i, case in enumerate(cases, start=1):
        key = work / f"node-{i}.key"
        write_key(key)
        nodes.append(
            {
                "id": i,
                "key_id": i,
                "key_file": key,
                "sample_period_s": ts_s,
                "u_min_rad": -case.u_limit_rad,
                "u_max_rad": case.u_limit_rad,
                "reference_m": case.reference_m,
                **case.node,
            }
        )
        tables: dict[str, TomlTable] = {
            "actuator": {"min_rad": -case.u_limit_rad, "max_rad": case.u_limit_rad},
            "compensator": {"policy": case.policy.value},
            "fallback": {"reference_m": case.reference_m},
        }
        for name, table in case.edge.items():
            tables[name] = {**tables.get(name, {}), **table}
        edges.append(
            write_edge_toml(
                work / f"edge-{i}.toml",
                node_id=i,
                key_id=i,
                key_file=key,
                cloud=(_CLOUD.host, _CLOUD.port),
                serial_port="/dev/null",
                top={"sample_period_s": ts_s},
                tables=tables,
            )
        )
    cloud = write_cloud_toml(
        work / "cloud.toml", port=_CLOUD.port, control_socket=work / "cloud.sock", nodes=nodes
    )
    return cloud, edges


def run_loops(
    cases: Sequence[LoopCase],
    duration_s: float,
    *,
    sample_period_s: float = 0.02,
    cloud_compute_s: float = CLOUD_COMPUTE_S,
    progress: Callable[[float], None] | None = None,
) -> list[LoopTrace]:
    """Run every case as one node of one pool, side by side, for ``duration_s``.

    Parameters
    ----------
    cases
        The loops; node ids are their positions from 1.
    duration_s
        Simulated time.
    sample_period_s
        ``Ts`` of every node.
    cloud_compute_s
        Time a worker cycle takes on the simulated clock (its answers leave then).
    progress
        Called with the simulated time about once a simulated second.
    """
    if not cases:
        return []
    ts_ns = round(sample_period_s * _NS)
    compute_ns = round(cloud_compute_s * _NS)
    with tempfile.TemporaryDirectory(prefix="dpccs-loop-") as tmp:
        cloud_path, edge_paths = _write_configs(cases, Path(tmp), sample_period_s)
        config = load_cloud_config(cloud_path)
        loops = [
            _Loop(
                case,
                i,
                build_core(
                    load_edge_config(path), _CLOUD, NetTuple(_EDGE_HOST, _EDGE_PORT0 + i), 1
                ),
                ts_ns,
            )
            for i, (case, path) in enumerate(zip(cases, edge_paths, strict=True), start=1)
        ]
    clock = [0]
    front = FrontCore(config, workers=1, counter_epoch=1)
    worker = WorkerCore(lambda: clock[0])
    front.set_credit(0, 1 << 24)
    front.worker_started(0)
    by_port = {loop.source.port: loop for loop in loops}
    wrong = {
        loop.node_id: (loop.case.wrong, loop.case.u_limit_rad)
        for loop in loops
        if loop.case.wrong is not None
    }
    queue: list[tuple[int, int, bool, int, bytes]] = []  # (t, seq, to_pool, node, data)
    seq = 0

    def post(t_ns: int, to_pool: bool, loop: _Loop, datagrams: Sequence[bytes]) -> None:
        nonlocal seq
        link = loop.up if to_pool else loop.down
        for data in datagrams:
            for at_s, packet in link.submit(data, t_ns / _NS):
                seq += 1
                heapq.heappush(queue, (round(at_s * _NS), seq, to_pool, loop.node_id, packet))

    def cycle(t_ns: int) -> None:
        raws = [raw for _, raw in front.flush()]
        if not raws:
            return
        clock[0] = t_ns
        answers = worker.handle(raws)
        if wrong:
            answers = _falsify(answers, wrong)
        done = t_ns + compute_ns
        for data, dest in front.on_worker_batch(0, answers, done):
            loop = by_port.get(dest.port)
            if loop is not None:
                post(done, False, loop, [data])

    def deliver(until_ns: int) -> None:
        while queue and queue[0][0] <= until_ns:
            slot_end = (queue[0][0] // CYCLE_NS + 1) * CYCLE_NS
            to_pool_now = False
            t = queue[0][0]
            while queue and queue[0][0] < slot_end and queue[0][0] <= until_ns:
                t, _, to_pool, node_id, data = heapq.heappop(queue)
                loop = loops[node_id - 1]
                if to_pool:
                    to_pool_now = True
                    for reply, _dest in front.receive(data, loop.source, t):
                        post(t, False, loop, [reply])
                else:
                    loop.core.receive(data, _CLOUD, t)
            if to_pool_now:
                cycle(t)

    for loop in loops:
        if loop.case.pid_only:
            front.set_mode(loop.node_id, "pid")
        post(0, True, loop, loop.core.start(0))
    ticks = round(duration_s * _NS / ts_ns)
    dt = ts_ns / _NS
    for k in range(ticks):
        now = k * ts_ns
        deliver(now)
        t_s = now / _NS
        for loop in loops:
            while loop.steps and loop.steps[0][0] <= t_s + 1e-9:
                front.set_reference(loop.node_id, loop.steps.pop(0)[1])
            y = loop.plant.output()[0]
            result = loop.core.tick(k, y, now)
            loop.u = result.u
            if loop.first_ddpc_s is None and result.mode is Mode.DDPC:
                loop.first_ddpc_s = t_s
            y_true = loop.plant.true_position
            length = loop.case.plant.beam_length
            loop.closest = min(loop.closest, y_true, length - y_true)
            delay = loop.core.last_delay_ns
            loop.rows.append(
                (
                    t_s,
                    y,
                    y_true,
                    result.u,
                    loop.core.reference,
                    result.mode.value,
                    math.nan if delay is None else delay / 1e6,
                )
            )
            post(now, True, loop, result.datagrams + loop.core.poll(now))
        front.poll(now)
        deliver(now + ts_ns - 1)
        for loop in loops:
            loop.plant.step([loop.u], dt)
        if progress is not None and k % round(_NS / ts_ns) == 0:
            progress(t_s)
    return [_trace(loop) for loop in loops]


def _falsify(raw: bytes, wrong: Mapping[int, tuple[str, float]]) -> bytes:
    """The worker's batch with the answers of the ``wrong`` nodes rewritten.

    ``wrong`` maps a node id to its kind and actuator limit. Events pass unchanged.
    """
    ack, records = decode_to_front(raw)
    out = []
    for rec in records:
        if isinstance(rec, Event):
            out.append(pack_event(rec))
            continue
        if rec.node_id not in wrong:
            out.append(pack_result(rec))
            continue
        kind, limit = wrong[rec.node_id]
        if kind == "sign-flip":
            values = tuple(-u for u in rec.values)
        else:
            values = (limit if kind == "saturate-high" else -limit,) * len(rec.values)
        out.append(pack_result(rec._replace(mode=Mode.DDPC, values=values)))
    return batch(ack, out)


def _trace(loop: _Loop) -> LoopTrace:
    cols = np.array(loop.rows).T
    counters = loop.core.counters
    return LoopTrace(
        case=loop.case,
        t=cols[0],
        y=cols[1],
        y_true=cols[2],
        u=cols[3],
        r=cols[4],
        mode=cols[5].astype(np.int8),
        delay_ms=cols[6],
        end_contacts=loop.plant.end_stop_hits,
        closest_to_end_m=loop.closest,
        first_ddpc_s=loop.first_ddpc_s,
        guard_entries=counters.guard_entries,
        fallback_entries=counters.fallback_entries,
    )


def ddpc_at(trace: LoopTrace, at_s: float) -> bool:
    """Whether the edge applied DDPC at the tick of ``at_s``."""
    k = min(int(np.searchsorted(trace.t, at_s - 1e-9)), len(trace.t) - 1)
    return bool(trace.mode[k] == Mode.DDPC.value)


def step_figures(trace: LoopTrace, at_s: float, noise_std_m: float = 0.0) -> StepFigures:
    """Figures of the reference step at ``at_s``, from the ball's true position."""
    return step_figures_of(trace.t, trace.y_true, trace.r, at_s, noise_std_m)


def step_figures_of(
    t: FloatArray, y: FloatArray, r: FloatArray, at_s: float, noise_std_m: float = 0.0
) -> StepFigures:
    """Figures of the reference step at ``at_s`` (to the reference in force after it).

    Parameters
    ----------
    t, y, r
        Time (s), position (m) and reference (m) on common, evenly spaced samples.
    at_s
        When the reference changed.
    noise_std_m
        The sensor's noise: the settling band is at least twice it.

    Raises
    ------
    ValueError
        No sample before or none after ``at_s``.
    """
    after = t >= at_s - 1e-9
    if not after.any() or after.all():
        raise ValueError(f"no step at {at_s} s inside the trace")
    r_new = float(r[after][-1])
    r_old = float(r[~after][-1])
    t_after = t[after] - at_s
    e = y[after] - r_new
    dt = float(t[1] - t[0])
    direction = 1.0 if r_new >= r_old else -1.0
    band = max(0.02 * abs(r_new - r_old), 2.0 * noise_std_m)
    outside = np.flatnonzero(np.abs(e) > band)
    if len(outside) == 0:
        settle = 0.0
    elif outside[-1] == len(e) - 1:
        settle = float("inf")
    else:
        settle = float(t_after[outside[-1] + 1])
    last_second = max(1, round(1.0 / dt))
    return StepFigures(
        iae_mm_s=float(np.sum(np.abs(e)) * dt * 1e3),
        ise_mm2_s=float(np.sum(e**2) * dt * 1e6),
        overshoot_mm=max(0.0, float(np.max(direction * e))) * 1e3,
        settle_s=settle,
        final_mm=float(np.mean(np.abs(e[-last_second:]))) * 1e3,
        largest_deviation_mm=float(np.max(np.abs(e))) * 1e3,
    )
