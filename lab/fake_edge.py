"""``dpccs-fake-edge``: simulated edge nodes that speak the real protocol, for tests and load.

Each fake node is what an edge daemon is, minus the serial port: an
:class:`edge_daemon.core.EdgeCore` (session, compensator, fallback PID, exactly the
daemon's logic) driving a :class:`lab.plant.BallBeam` simulated in-process, on
its own UDP socket (a distinct source port is a distinct tuple, as distinct
plants behind NATs are). Hundreds run in one asyncio process:

* one kernel timer (:class:`edge_daemon.timer.PeriodicTimer`, 1 ms) wakes the
  scheduler, which ticks every node whose absolute deadline ``start + k Ts`` has
  come (:class:`edge_daemon.ticker.TickSchedule`: a late wake-up skips ticks
  rather than bunching them); start times are spread over one period so the
  nodes do not all send in the same millisecond;
* at tick ``k`` the plant is advanced to ``k Ts`` holding the last input, ``y(k)``
  is read, the core chooses ``u(k)``, and the sample goes up;
* :meth:`FakeEdgeFleet.rebind` moves a node to a new socket (new source port),
  which is what a NAT rebinding looks like from the cloud.

Every node records what it saw: per tick the mode, source, ``y`` and ``u``; per
accepted control sequence its total delay, cloud time and lateness
(:class:`NodeRecord`); :meth:`FakeEdgeFleet.summary` condenses them
(:class:`NodeSummary`, JSON via :func:`dataclasses.asdict`).
"""

from __future__ import annotations

import argparse
import array
import asyncio
import dataclasses
import heapq
import json
import math
import resource
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, cast

from common.compensator import ActuatorLimits, Compensator
from common.config import CloudConfig, ConfigError, NodeConfig, load_cloud_config
from common.guard import GuardParams, SafetyGuard
from common.pid import Pid, PidParams
from common.protocol import Mode, NetTuple, PolicyCode, Source
from common.session import Bound, EdgeSession
from edge_daemon.core import EdgeCore
from edge_daemon.ticker import TickSchedule
from edge_daemon.timer import PeriodicTimer
from lab.plant import BallBeam, BallBeamParams

#: Scheduler resolution: nodes are ticked within this much of their deadline.
SCHEDULER_NS = 1_000_000
#: Datagrams kept per node for :meth:`FakeEdgeFleet.captured` (replay tests).
CAPTURE = 4096

_MODE_NAMES = tuple(m.name for m in Mode)
_last_epoch = 0


def _counter_epoch() -> int:
    """Wall-clock seconds, strictly increasing within this process (see common.replay)."""
    global _last_epoch
    _last_epoch = max(int(time.time()), _last_epoch + 1)
    return _last_epoch


@dataclasses.dataclass(frozen=True, slots=True)
class FakeNodeSpec:
    """One fake edge node: identity, plant and loop settings."""

    node_id: int
    key_id: int
    key: bytes = dataclasses.field(repr=False)
    sample_period_ns: int
    reference: float
    u_min: float
    u_max: float
    fallback_gains: tuple[float, float, float, float] = (9.0, 3.0, 7.5, 10.0)
    plant: BallBeamParams = dataclasses.field(default_factory=BallBeamParams)
    #: The edge's safety guard (the paper's ball-beam by default); None runs without one.
    guard: GuardParams | None = dataclasses.field(default_factory=GuardParams)

    @classmethod
    def from_config(cls, node: NodeConfig, plant: BallBeamParams) -> FakeNodeSpec:
        """The fake edge of a node in a cloud configuration (same key, period, limits)."""
        return cls(
            node_id=node.id,
            key_id=node.key_id,
            key=node.key_file.secret,
            sample_period_ns=node.sample_period_ns,
            reference=node.reference_m,
            u_min=node.u_min_rad,
            u_max=node.u_max_rad,
            fallback_gains=(node.pid_kp, node.pid_ki, node.pid_kd, node.pid_derivative_filter_n),
            plant=plant,
        )


class NodeRecord:
    """What one fake node saw, appended as it runs (compact arrays)."""

    def __init__(self) -> None:
        self.k = array.array("q")
        self.mode = array.array("b")
        self.source = array.array("b")
        self.y = array.array("d")
        self.u = array.array("d")
        self.jitter_ns = array.array("q")
        self.tau = array.array("b")  # the paper's tau of the held sequence, -1 if none
        # One entry per accepted control sequence.
        self.control_k = array.array("q")
        self.control_mode = array.array("b")
        self.delay_ns = array.array("q")
        self.cloud_ns = array.array("q")
        self.late = array.array("b")
        self.first_sample_k: int | None = None  # the first tick whose sample went up
        self.rebinds: list[tuple[int, int]] = []  # (tick, new local port)
        self.mapped: list[str] = []  # mapped tuples the cloud reported, in order
        self.rejects = 0

    def ticks_since(self, k0: int) -> range:
        """Indices of the ticks from tick ``k0`` on."""
        k = self.k
        lo = 0
        hi = len(k)
        while lo < hi:  # bisect on the increasing tick array
            mid = (lo + hi) // 2
            if k[mid] < k0:
                lo = mid + 1
            else:
                hi = mid
        return range(lo, len(k))

    def longest_stale_run(self, k0: int = 0) -> int:
        """Longest run of consecutive ticks (from ``k0``) without a fresh sequence."""
        best = run = 0
        fresh = Source.FRESH
        for i in self.ticks_since(k0):
            if self.source[i] == fresh:
                run = 0
            else:
                run += 1
                best = max(best, run)
        return best

    def fresh_modes_since(self, k0: int) -> set[Mode]:
        """Modes of the sequences applied fresh from tick ``k0`` on."""
        return {Mode(self.mode[i]) for i in self.ticks_since(k0) if self.source[i] == Source.FRESH}


@dataclasses.dataclass(frozen=True, slots=True)
class NodeSummary:
    """One fake node's run, condensed."""

    node_id: int
    ticks: int
    skipped_ticks: int
    mode_ticks: dict[str, int]
    tau_ticks: dict[str, int]  # ticks per tau of the held sequence ("-1": none held)
    fresh_ticks: int
    fallback_entries: int
    longest_stale_run: int
    controls: int
    late: int
    rejects: int
    rebinds: int
    mapped: list[str]
    delay_ms_p50: float | None
    delay_ms_p99: float | None
    cloud_ms_p50: float | None
    cloud_ms_p99: float | None
    cloud_ms_max: float | None
    jitter_ms_p99: float | None
    final_y: float | None
    final_mode: str


def quantile(values: Sequence[float] | array.array[Any], q: float) -> float | None:
    """The ``q``-quantile (nearest rank) of ``values``, None if empty."""
    if not len(values):
        return None
    ordered = sorted(values)
    return float(ordered[min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))])


def _ms(ns: float | None) -> float | None:
    return None if ns is None else round(ns / 1e6, 4)


class _Socket(asyncio.DatagramProtocol):
    def __init__(self, node: FakeNode) -> None:
        self.node = node
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # uvloop's UDP transport does not subclass asyncio.DatagramTransport.
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        if self.node.socket is self:  # a rebound node ignores its old socket
            self.node.receive(data, NetTuple(addr[0], addr[1]), time.monotonic_ns())

    def error_received(self, exc: Exception) -> None:
        self.node.icmp_errors += 1  # the cloud's port is closed (pool down): keep trying


class FakeNode:
    """One simulated edge: plant, :class:`EdgeCore`, socket, record."""

    def __init__(self, spec: FakeNodeSpec, cloud: NetTuple, local_host: str) -> None:
        self.spec = spec
        self.cloud = cloud
        self.local_host = local_host
        self.plant = BallBeam(spec.plant)
        self.record = NodeRecord()
        self.socket: _Socket | None = None
        self.core: EdgeCore | None = None
        self.schedule: TickSchedule | None = None
        self.captured: deque[bytes] = deque(maxlen=CAPTURE)
        self.paused = False
        self.icmp_errors = 0
        self._k_plant = 0
        self._u = 0.0
        self._held_k = -1

    @property
    def k(self) -> int:
        """The last tick served (-1 before the first)."""
        return self.record.k[-1] if len(self.record.k) else -1

    async def open(self, loop: asyncio.AbstractEventLoop) -> None:
        """A new socket on a kernel-chosen port (first start, or a NAT rebinding)."""
        old = self.socket
        _, proto = await loop.create_datagram_endpoint(
            lambda: _Socket(self), local_addr=(self.local_host, 0)
        )
        self.socket = proto
        if old is not None and old.transport is not None:
            old.transport.close()

    @property
    def local(self) -> NetTuple:
        """This node's own tuple now."""
        assert self.socket is not None and self.socket.transport is not None
        host, port = self.socket.transport.get_extra_info("sockname")[:2]
        return NetTuple(str(host), int(port))

    def start(self, start_ns: int) -> None:
        spec = self.spec
        limits = ActuatorLimits(spec.u_min, spec.u_max, 0.0)
        kp, ki, kd, fn = spec.fallback_gains
        session = EdgeSession(
            node_id=spec.node_id,
            key_id=spec.key_id,
            key=spec.key,
            cloud=self.cloud,
            internal=self.local,
            sample_period_us=spec.sample_period_ns // 1000,
            counter_epoch=_counter_epoch(),
            software="dpccs-fake-edge",
            policy=PolicyCode.ALIGNED,  # the Compensator below keeps its default, ALIGNED
        )
        self.core = EdgeCore(
            session=session,
            compensator=Compensator(spec.sample_period_ns, limits),
            fallback=Pid(PidParams(kp, ki, kd, fn, spec.u_min, spec.u_max)),
            reference=spec.reference,
            sample_period_ns=spec.sample_period_ns,
            guard=None
            if spec.guard is None
            else SafetyGuard(spec.guard, limits, spec.sample_period_ns / 1e9),
        )
        self.schedule = TickSchedule(spec.sample_period_ns / 1e9, start_ns / 1e9)
        self._send(self.core.start(start_ns))

    def _send(self, datagrams: Iterable[bytes]) -> None:
        sock = self.socket
        if sock is None or sock.transport is None or self.paused:
            return
        dest = (self.cloud.host, self.cloud.port)
        for data in datagrams:
            self.captured.append(data)
            sock.transport.sendto(data, dest)

    def send_raw(self, datagrams: Iterable[bytes]) -> int:
        """Send arbitrary bytes from this node's current socket (replay tests)."""
        sock = self.socket
        if sock is None or sock.transport is None:
            return 0
        n = 0
        for data in datagrams:
            sock.transport.sendto(data, (self.cloud.host, self.cloud.port))
            n += 1
        return n

    def next_deadline_ns(self) -> int:
        assert self.schedule is not None
        return int(self.schedule.next_deadline * 1e9)

    def tick(self, now_ns: int) -> bool:
        """Serve the tick that is due at ``now_ns``, if any; whether one was."""
        assert self.schedule is not None and self.core is not None
        tick = self.schedule.wake(now_ns / 1e9)
        if tick is None:
            return False
        k = tick.k
        ts = self.spec.sample_period_ns / 1e9
        if k > self._k_plant:
            self.plant.step([self._u], (k - self._k_plant) * ts)
            self._k_plant = k
        y = self.plant.output()[0]
        result = self.core.tick(k, y, now_ns, jitter_ns=int(tick.lateness * 1e9))
        self._u = result.u
        rec = self.record
        rec.k.append(k)
        rec.mode.append(result.mode)
        rec.source.append(result.choice.source)
        rec.y.append(y)
        rec.u.append(result.u)
        rec.jitter_ns.append(int(tick.lateness * 1e9))
        tau = result.choice.tau
        rec.tau.append(-1 if tau is None else min(tau, 127))
        if result.datagrams and rec.first_sample_k is None:
            rec.first_sample_k = k
        self._send(result.datagrams)
        self._send(self.core.poll(now_ns))
        return True

    def receive(self, data: bytes, source: NetTuple, now_ns: int) -> None:
        core = self.core
        if core is None:
            return
        for event in core.receive(data, source, now_ns):
            if isinstance(event, Bound):
                self.record.mapped.append(str(event.mapped))
            else:
                self.record.rejects += 1
        held = core.compensator.held
        if held is not None and held.k != self._held_k:
            self._held_k = held.k
            rec = self.record
            rec.control_k.append(held.k)
            rec.control_mode.append(held.mode)
            rec.delay_ns.append(now_ns - held.t_edge_send_ns)
            rec.cloud_ns.append(held.t_cloud_send_ns - held.t_cloud_recv_ns)
            rec.late.append(int(held.late))
        self._send(core.poll(now_ns))

    def goodbye(self) -> None:
        if self.core is not None:
            self._send([self.core.goodbye()])

    def close(self) -> None:
        if self.socket is not None and self.socket.transport is not None:
            self.socket.transport.close()

    def summary(self) -> NodeSummary:
        rec = self.record
        modes: dict[str, int] = {}
        for m in rec.mode:
            modes[_MODE_NAMES[m]] = modes.get(_MODE_NAMES[m], 0) + 1
        taus: dict[str, int] = {}
        for t in rec.tau:
            taus[str(t)] = taus.get(str(t), 0) + 1
        core = self.core
        return NodeSummary(
            node_id=self.spec.node_id,
            ticks=len(rec.k),
            skipped_ticks=0 if self.schedule is None else self.schedule.skipped,
            mode_ticks=modes,
            tau_ticks=taus,
            fresh_ticks=sum(1 for s in rec.source if s == Source.FRESH),
            fallback_entries=0 if core is None else core.counters.fallback_entries,
            longest_stale_run=rec.longest_stale_run(),
            controls=len(rec.control_k),
            late=sum(rec.late),
            rejects=rec.rejects,
            rebinds=len(rec.rebinds),
            mapped=list(dict.fromkeys(rec.mapped)),
            delay_ms_p50=_ms(quantile(rec.delay_ns, 0.5)),
            delay_ms_p99=_ms(quantile(rec.delay_ns, 0.99)),
            cloud_ms_p50=_ms(quantile(rec.cloud_ns, 0.5)),
            cloud_ms_p99=_ms(quantile(rec.cloud_ns, 0.99)),
            cloud_ms_max=_ms(max(rec.cloud_ns)) if len(rec.cloud_ns) else None,
            jitter_ms_p99=_ms(quantile(rec.jitter_ns, 0.99)),
            final_y=rec.y[-1] if len(rec.y) else None,
            final_mode=_MODE_NAMES[rec.mode[-1]] if len(rec.mode) else Mode.HOLD.name,
        )


class FakeEdgeFleet:
    """Many fake edge nodes in one asyncio loop.

    Parameters
    ----------
    specs
        The nodes.
    cloud
        The pool's UDP tuple.
    local_host
        Address the nodes' sockets bind to.
    spread
        Spread the nodes' start times over one sample period (else all tick together).
    """

    def __init__(
        self,
        specs: Sequence[FakeNodeSpec],
        cloud: NetTuple,
        *,
        local_host: str = "127.0.0.1",
        spread: bool = True,
    ) -> None:
        if len({s.node_id for s in specs}) != len(specs):
            raise ValueError("fake node ids must be distinct")
        self.nodes = {s.node_id: FakeNode(s, cloud, local_host) for s in specs}
        self._spread = spread
        self._heap: list[tuple[int, int]] = []
        self._timer: PeriodicTimer | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._waiters: list[tuple[Callable[[], bool], asyncio.Future[None]]] = []
        self.started_ns = 0

    async def start(self) -> None:
        """Open every socket, send the HELLOs, start ticking."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        for node in self.nodes.values():
            await node.open(loop)
        now = time.monotonic_ns()
        self.started_ns = now
        n = len(self.nodes)
        for i, node in enumerate(self.nodes.values()):
            period = node.spec.sample_period_ns
            offset = (i * period) // n if self._spread else 0
            node.start(now + SCHEDULER_NS + offset)
            heapq.heappush(self._heap, (node.next_deadline_ns(), node.spec.node_id))
        self._timer = PeriodicTimer(loop, now + SCHEDULER_NS, SCHEDULER_NS, self._wake)

    def _wake(self) -> None:
        now = time.monotonic_ns()
        heap = self._heap
        nodes = self.nodes
        ticked = False
        while heap and heap[0][0] <= now:
            _, node_id = heapq.heappop(heap)
            node = nodes[node_id]
            ticked = node.tick(now) or ticked
            deadline = node.next_deadline_ns()
            if deadline <= now:
                # The schedule (float seconds) and this heap (int ns) may disagree by
                # a rounding step at the boundary: retry at the next wake-up, not now.
                deadline = now + 1
            heapq.heappush(heap, (deadline, node_id))
        if ticked and self._waiters:
            self._check_waiters()

    def _check_waiters(self) -> None:
        still = []
        for predicate, future in self._waiters:
            if future.done():
                continue
            try:
                if predicate():
                    future.set_result(None)
                    continue
            except Exception as err:  # a broken predicate fails its waiter, not the loop
                future.set_exception(err)
                continue
            still.append((predicate, future))
        self._waiters = still

    async def wait_until(self, predicate: Callable[[], bool], timeout: float) -> None:
        """Return once ``predicate()`` holds after a round of ticks.

        Raises
        ------
        TimeoutError
            If it does not within ``timeout`` seconds (a safety net, not a clock).
        """
        if predicate():
            return
        assert self._loop is not None
        future: asyncio.Future[None] = self._loop.create_future()
        self._waiters.append((predicate, future))
        await asyncio.wait_for(future, timeout)

    async def run_ticks(self, node_id: int, ticks: int, timeout: float) -> None:
        """Return once ``node_id`` has served ``ticks`` more ticks."""
        node = self.nodes[node_id]
        target = node.k + ticks
        await self.wait_until(lambda: node.k >= target, timeout)

    async def rebind(self, node_id: int) -> NetTuple:
        """Move a node to a new socket (new source port): a NAT rebinding."""
        node = self.nodes[node_id]
        assert self._loop is not None
        await node.open(self._loop)
        node.record.rebinds.append((node.k, node.local.port))
        return node.local

    def send_raw(self, node_id: int, datagrams: Iterable[bytes]) -> int:
        """Send bytes from a node's socket (e.g. replays of its own datagrams)."""
        return self.nodes[node_id].send_raw(datagrams)

    def captured(self, node_id: int) -> list[bytes]:
        """The datagrams a node sent lately (newest last)."""
        return list(self.nodes[node_id].captured)

    def pause(self, node_id: int, paused: bool = True) -> None:
        """Silence (or revive) a node's uplink: it keeps ticking, nothing it sends leaves."""
        self.nodes[node_id].paused = paused

    async def stop(self) -> None:
        """Goodbye from every node, then close the sockets."""
        if self._timer is not None:
            self._timer.close()
            self._timer = None
        for node in self.nodes.values():
            node.goodbye()
        await asyncio.sleep(0)  # let the transports write the goodbyes
        for node in self.nodes.values():
            node.close()
        for _, future in self._waiters:
            future.cancel()
        self._waiters = []

    def summary(self) -> list[NodeSummary]:
        """Every node's summary, by id."""
        return [self.nodes[n].summary() for n in sorted(self.nodes)]


# --- command line ---------------------------------------------------------------------------


def parse_ids(text: str) -> list[int]:
    """``"1,3,5-9"`` -> ``[1, 3, 5, 6, 7, 8, 9]``."""
    out: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        if sep:
            out.extend(range(int(lo), int(hi) + 1))
        else:
            out.append(int(lo))
    return out


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dpccs-fake-edge",
        description="Simulated ball-beam edge nodes speaking the real protocol to a cloud pool. "
        "Keys, periods and limits come from the pool's own configuration file.",
    )
    parser.add_argument("--config", required=True, type=Path, metavar="FILE", help="cloud.toml")
    parser.add_argument("--nodes", metavar="IDS", help="node ids, e.g. 1,3,5-9 (default: all)")
    parser.add_argument(
        "--cloud", metavar="HOST:PORT", help="pool address (default: [listen] of the config)"
    )
    parser.add_argument("--duration", type=float, default=10.0, metavar="S", help="run time")
    parser.add_argument(
        "--rebind-at", type=float, metavar="S", help="move every node to a new source port then"
    )
    parser.add_argument(
        "--substep", type=float, default=0.001, metavar="S", help="plant RK4 step (s)"
    )
    parser.add_argument("--noise", type=float, default=0.0, metavar="M", help="sensor noise (m)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def _cloud_tuple(config: CloudConfig, text: str | None) -> NetTuple:
    if text is not None:
        host, _, port = text.rpartition(":")
        return NetTuple(host.strip("[]"), int(port))
    host = config.listen.host
    if host in ("0.0.0.0", "::"):
        host = "127.0.0.1" if host == "0.0.0.0" else "::1"
    return NetTuple(host, config.listen.port)


async def _run(fleet: FakeEdgeFleet, duration: float, rebind_at: float | None) -> None:
    await fleet.start()
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    if rebind_at is not None and rebind_at < duration:
        await asyncio.sleep(rebind_at)
        for node_id in fleet.nodes:
            await fleet.rebind(node_id)
    await asyncio.sleep(max(0.0, duration - (loop.time() - t0)))
    await fleet.stop()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``dpccs-fake-edge``; returns the exit status."""
    args = _parser().parse_args(argv)
    try:
        config = load_cloud_config(args.config)
    except ConfigError as err:
        print(f"dpccs-fake-edge: error: {err}", file=sys.stderr)
        return 2
    by_id = {n.id: n for n in config.nodes}
    try:
        ids = parse_ids(args.nodes) if args.nodes else sorted(by_id)
        cloud = _cloud_tuple(config, args.cloud)
        plant = BallBeamParams(substep=args.substep, noise_std=args.noise)
    except ValueError as err:
        print(f"dpccs-fake-edge: error: {err}", file=sys.stderr)
        return 2
    unknown = [i for i in ids if i not in by_id]
    if unknown:
        print(f"dpccs-fake-edge: error: nodes {unknown} are not in {args.config}", file=sys.stderr)
        return 2
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < len(ids) + 64:  # one socket per node
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, len(ids) + 256), hard))
    specs = [FakeNodeSpec.from_config(by_id[i], dataclasses.replace(plant, seed=i)) for i in ids]
    fleet = FakeEdgeFleet(specs, cloud)
    try:  # only the import: an ImportError from inside the run must not start it again
        import uvloop
    except ImportError:
        asyncio.run(_run(fleet, args.duration, args.rebind_at))
    else:
        uvloop.run(_run(fleet, args.duration, args.rebind_at))
    summaries = fleet.summary()
    if args.json:
        print(json.dumps({"nodes": [dataclasses.asdict(s) for s in summaries]}))
    else:
        for s in summaries:
            print(
                f"node {s.node_id}: {s.ticks} ticks {s.mode_ticks}, fresh {s.fresh_ticks}, "
                f"longest stale run {s.longest_stale_run}, delay p50/p99 {s.delay_ms_p50}/"
                f"{s.delay_ms_p99} ms, cloud p99 {s.cloud_ms_p99} ms, late {s.late}, "
                f"final y {s.final_y}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
