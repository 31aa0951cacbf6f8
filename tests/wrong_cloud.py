"""In-process closed loop for the guard: EdgeCore, the ball-beam and a deliberately wrong cloud.

The cloud is the real :class:`~common.bind.CloudEndpoint` over an in-memory link
(one tick each way at most: the reply to sample k is applied from tick k + 1).
Its sequences are a function of the sample (:data:`WrongAnswer`): a correct PID
with the sign flipped, saturated at one limit, or random. Nothing is mocked but
the network.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from common.bind import CloudEndpoint, HelloReceived, SampleReceived
from common.compensator import ActuatorLimits, Compensator
from common.guard import GuardParams, SafetyGuard
from common.pid import Pid, PidParams
from common.protocol import Control, Mode, NetTuple, Sample
from common.session import EdgeSession
from edge_daemon.core import EdgeCore
from lab.plant import BallBeam, BallBeamParams

TS_NS = 20_000_000
TS = TS_NS / 1e9
KEY = bytes(range(32))
CLOUD = NetTuple("203.0.113.1", 47000)
INTERNAL = NetTuple("192.168.1.20", 5000)
HORIZON = 20
LIMIT = math.radians(45.0)
REFERENCE = 0.2

#: The guard as edge.toml's defaults make it.
DEFAULT_GUARD = GuardParams()

#: The values of the cloud's sequence answering a sample.
WrongAnswer = Callable[[Sample], Sequence[float]]


def correct_pid(reference: Callable[[int], float] = lambda k: REFERENCE) -> WrongAnswer:
    """A right cloud: the bootstrap PID, its reference ``reference(k)`` (a step, say)."""
    pid = Pid(PidParams(u_min=-LIMIT, u_max=LIMIT))
    return lambda s: (pid.update(reference(s.k), s.y, TS),) * HORIZON


def sign_flipped() -> WrongAnswer:
    """The bootstrap PID with its sign flipped: positive feedback, off the beam."""
    pid = Pid(PidParams(u_min=-LIMIT, u_max=LIMIT))

    def answer(s: Sample) -> Sequence[float]:
        return (-pid.update(REFERENCE, s.y, TS),) * HORIZON

    return answer


def saturated(sign: float) -> WrongAnswer:
    """The angle limit, always the same way: the ball runs to one end."""
    return lambda s: (sign * LIMIT,) * HORIZON


def random_sequences(seed: int) -> WrongAnswer:
    """Each sequence a random constant within twice the limits (held for 0.2-1 s)."""
    rng = random.Random(seed)
    state = {"left": 0, "u": 0.0}

    def answer(s: Sample) -> Sequence[float]:
        if state["left"] <= 0:
            state["left"] = rng.randint(10, 50)
            state["u"] = rng.uniform(-2 * LIMIT, 2 * LIMIT)
        state["left"] -= 1
        return (state["u"],) * HORIZON

    return answer


@dataclass
class Run:
    """What a closed-loop run saw."""

    end_contacts: int
    closest_m: float  # nearest approach of the true ball position to an end
    guard_entries: int
    guard_ticks: int
    modes: list[Mode] = field(default_factory=list)
    u: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)  # as measured
    position: list[float] = field(default_factory=list)  # true


def run_wrong_cloud(
    answer: WrongAnswer,
    *,
    initial: float,
    noise: float = 0.0,
    quantisation: float = 0.0,
    seed: int = 0,
    ticks: int = 1500,
    guard: GuardParams | None = DEFAULT_GUARD,
    servo_rate: float = 10.0,
    servo_wn: float = 40.0,
    reference: Callable[[int], float] = lambda k: REFERENCE,
) -> Run:
    """``ticks`` ticks of the ball-beam under ``answer``; ``guard=None`` runs without one.

    ``reference(k)`` is the reference the cloud's sequences carry (the edge's fallback
    follows it); ``servo_rate`` and ``servo_wn`` are the plant's servo.
    """
    plant = BallBeam(
        BallBeamParams(
            noise_std=noise,
            quantisation=quantisation,
            seed=seed,
            initial_position=initial,
            servo_rate_limit=servo_rate,
            servo_natural_frequency=servo_wn,
        )
    )
    limits = ActuatorLimits(-LIMIT, LIMIT, 0.0)
    session = EdgeSession(
        node_id=1,
        key_id=1,
        key=KEY,
        cloud=CLOUD,
        internal=INTERNAL,
        sample_period_us=TS_NS // 1000,
        counter_epoch=0,
    )
    core = EdgeCore(
        session=session,
        compensator=Compensator(TS_NS, limits),
        fallback=Pid(PidParams(u_min=-LIMIT, u_max=LIMIT)),
        reference=REFERENCE,
        sample_period_ns=TS_NS,
        guard=None if guard is None else SafetyGuard(guard, limits, TS),
    )
    cloud = CloudEndpoint({1: (1, KEY)}, counter_epoch=0)
    to_edge: list[bytes] = []
    closest = math.inf
    run = Run(0, math.inf, 0, 0)
    up = core.start(0)
    for k in range(ticks):
        now_ns = k * TS_NS
        for d in to_edge:
            core.receive(d, CLOUD, now_ns + TS_NS // 2 - TS_NS)
        to_edge.clear()
        measured = plant.output()[0]
        result = core.tick(k, measured, now_ns + 1000)
        run.modes.append(result.mode)
        run.u.append(result.u)
        run.y.append(measured)
        run.position.append(plant.true_position)
        plant.step([result.u], TS)
        y = plant.true_position
        closest = min(closest, y, plant.params.beam_length - y)
        up += result.datagrams + core.poll(now_ns + 2000)
        now = (now_ns + TS_NS // 2) / 1e9
        for d in up:
            for ev in cloud.receive(d, INTERNAL, now):
                out = None
                if isinstance(ev, HelloReceived):
                    out = cloud.reply_bind(
                        1, now, horizon=HORIZON, columns=100, sample_period_us=20_000, lam=0.1
                    )
                elif isinstance(ev, SampleReceived):
                    s = ev.packet.message
                    assert isinstance(s, Sample)
                    control = Control(
                        s.k, s.t_send_ns, 0, 0, Mode.DDPC, False, reference(s.k), tuple(answer(s))
                    )
                    out = cloud.send(1, control, now)
                if out is not None:
                    to_edge.append(out[0])
        up = []
    run.end_contacts = plant.end_stop_hits
    run.closest_m = closest
    run.guard_entries = core.counters.guard_entries
    run.guard_ticks = core.counters.guard_ticks
    return run
