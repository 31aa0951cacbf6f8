"""In-process closed loop of the real parts: EdgeCore on a ball-beam, CloudEndpoint and a Fleet.

The edge is the daemon's :class:`~edge_daemon.core.EdgeCore` (aligned compensator, fallback
PID); the cloud is the real :class:`~common.bind.CloudEndpoint` and the worker's
:class:`~cloud_pool.fleet.Fleet`, the SAMPLEs reaching it as the front builds its records
(``applied`` included). Only the network is replaced: a round trip of ``delay(k)`` periods
for sample ``k`` (its CONTROL arrives that long after the sample was sent) and a loss rule
for the uplink. Nothing else is mocked.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field

from cloud_pool.fleet import Answer, Fleet
from cloud_pool.ipc import Configure, Event, NodeParams, SampleRecord
from common.bind import CloudEndpoint, HelloReceived, SampleReceived
from common.compensator import ActuatorLimits, Compensator
from common.pid import Pid, PidParams
from common.protocol import Control, Mode, NetTuple, Sample
from common.session import EdgeSession
from edge_daemon.core import EdgeCore
from lab.plant import BallBeam, BallBeamParams

KEY = bytes(range(32))
CLOUD = NetTuple("203.0.113.1", 47000)
INTERNAL = NetTuple("192.168.1.20", 5000)
NODE = 1


@dataclass
class Tick:
    """What one tick of the loop saw."""

    k: int
    y: float
    u: float
    mode: Mode  # the edge's
    index: int | None  # element of the newest sequence applied, None if none


@dataclass
class EdgeFleetLoop:
    """One node's closed loop; :meth:`run` advances it."""

    params: NodeParams
    delay: Callable[[int], float] = lambda k: 0.3  # round trip of sample k, in periods
    lost: Callable[[int], bool] = lambda k: False  # sample k lost on the way up
    plant: BallBeam = field(default_factory=lambda: BallBeam(BallBeamParams(substep=0.005)))
    ticks: list[Tick] = field(default_factory=list)
    answers: list[Answer] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)

    def __post_init__(self) -> None:
        p = self.params
        self.ts_ns = p.sample_period_ns
        limits = ActuatorLimits(p.u_min, p.u_max, 0.0)
        session = EdgeSession(
            node_id=NODE,
            key_id=NODE,
            key=KEY,
            cloud=CLOUD,
            internal=INTERNAL,
            sample_period_us=self.ts_ns // 1000,
            counter_epoch=0,
        )
        pid = Pid(
            PidParams(p.pid_kp, p.pid_ki, p.pid_kd, p.pid_derivative_filter_n, p.u_min, p.u_max)
        )
        self.core = EdgeCore(
            session=session,
            compensator=Compensator(self.ts_ns, limits),
            fallback=pid,
            reference=p.reference,
            sample_period_ns=self.ts_ns,
        )
        self.cloud = CloudEndpoint({NODE: (NODE, KEY)}, counter_epoch=0)
        self.fleet = Fleet()
        self.fleet.configure([Configure(NODE, p, Mode.PID, ())])
        self._down: list[tuple[int, int, bytes]] = []  # (arrival ns, order, datagram)
        self._order = 0
        self._up = self.core.start(0)
        self.k = 0

    def _send_down(self, datagram: bytes, arrival_ns: int) -> None:
        self._order += 1
        heapq.heappush(self._down, (arrival_ns, self._order, datagram))

    def run(self, ticks: int) -> None:
        """``ticks`` sample periods."""
        for _ in range(ticks):
            k, ts = self.k, self.ts_ns
            now_ns = k * ts
            while self._down and self._down[0][0] <= now_ns:
                arrival, _, datagram = heapq.heappop(self._down)
                self.core.receive(datagram, CLOUD, arrival)
            y = self.plant.output()[0]
            result = self.core.tick(k, y, now_ns)
            self.ticks.append(Tick(k, y, result.u, result.mode, result.choice.index))
            self.plant.step([result.u], ts / 1e9)
            samples = [] if self.lost(k) else result.datagrams
            for datagram in [*self._up, *samples, *self.core.poll(now_ns)]:
                self._cloud(datagram, now_ns)
            self._up = []
            self.k += 1

    def _cloud(self, datagram: bytes, now_ns: int) -> None:
        now = now_ns / 1e9
        for ev in self.cloud.receive(datagram, INTERNAL, now):
            if isinstance(ev, HelloReceived):
                p = self.params
                reply = self.cloud.reply_bind(
                    NODE, now, horizon=p.horizon, columns=p.columns,
                    sample_period_us=self.ts_ns // 1000, lam=p.lam,
                )  # fmt: skip
                if reply is not None:
                    self._send_down(reply[0], now_ns + 1)
            elif isinstance(ev, SampleReceived):
                s = ev.packet.message
                assert isinstance(s, Sample)
                delay_ns = s.delay_us * 1000 if s.delay_us >= 0 else -1
                rec = SampleRecord(NODE, s.k, s.t_send_ns, s.u, s.y, delay_ns, now_ns, s.applied)
                answers, events = self.fleet.step([rec])
                self.events += events
                for a in answers:
                    self.answers.append(a)
                    control = Control(
                        s.k, s.t_send_ns, now_ns, now_ns, a.mode, False,
                        self.params.reference, a.values,
                    )  # fmt: skip
                    out = self.cloud.send(NODE, control, now)
                    if out is not None:
                        arrival = s.t_send_ns + math.floor(self.delay(s.k) * self.ts_ns)
                        self._send_down(out[0], arrival)
