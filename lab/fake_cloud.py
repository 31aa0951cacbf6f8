"""``python -m lab.fake_cloud``: a stand-in cloud for bring-up and tests (stdlib only).

It speaks the real protocol on one UDP socket through
:class:`common.bind.CloudEndpoint`: it binds every edge that authenticates,
answers HELLOs with a bind reply, asks a node it has no bind for to HELLO
again, and answers every sample with a control sequence, after an optional
delay. What the sequence holds is a function of the sample (:data:`Answer`):

* tests pass one that encodes the tick each element is meant for, so the angle
  the drive receives names the element the edge applied;
* the command line runs a PID with the edge's fallback gains on each sample
  and answers with its output held over the horizon (mode PID, as the cloud's
  bootstrap), so a board on the bench is controlled through the network;
* ``--wrong`` makes it a deliberately wrong cloud (:func:`wrong_answer`: the
  PID's sign flipped, or the actuator limit held), to prove the edge's safety
  guard on the bench: the ball must never reach an end.

It computes no DDPC: that is ``cloud_pool``, which needs numpy.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import cast

from common.bind import (
    CloudEndpoint,
    GoodbyeReceived,
    HelloReceived,
    RebindRequired,
    SampleReceived,
)
from common.config import ConfigError, load_edge_config
from common.defaults import HORIZON_N, LAMBDA, REFERENCE_M, WINDOW_J
from common.pid import Pid
from common.protocol import Control, Mode, NetTuple, RejectReason, Sample

#: The values of the control sequence answering a sample.
Answer = Callable[[Sample], Sequence[float]]
#: Called with the node id, the sample and the cloud's receive time (monotonic s).
SampleHook = Callable[[int, Sample, float], None]


class FakeCloud(asyncio.DatagramProtocol):
    """A cloud that answers each sample with ``answer(sample)`` after ``delay_s``.

    Parameters
    ----------
    keys
        Key id -> (node id, key), as :class:`~common.bind.CloudEndpoint` takes them.
    answer
        The sequence for a sample; ``horizon`` values.
    delay_s
        Added before each answer leaves (the injected cloud and network delay).
    horizon
        N announced in the bind reply.
    mode
        Mode stamped on every control sequence.
    reference
        Reference stamped on every control sequence (the edge's fallback holds it);
        :attr:`reference` may be changed while it runs, as ``set-reference`` does.
    on_sample
        Called for every authenticated sample, answered or not.
    on_answer
        Called for every answer sent, with the sample's ``k`` and the monotonic
        times (ns) just before and just after it was handed to the socket: the
        edge's measured delay of that answer must fall between them.
    """

    def __init__(
        self,
        keys: Mapping[int, tuple[int, bytes]],
        answer: Answer,
        *,
        delay_s: float = 0.0,
        horizon: int = HORIZON_N,
        mode: Mode = Mode.DDPC,
        reference: float = REFERENCE_M,
        on_sample: SampleHook | None = None,
        on_answer: Callable[[int, int, int], None] | None = None,
    ) -> None:
        self.endpoint = CloudEndpoint(keys, counter_epoch=int(time.time()))
        self._answer = answer
        self.delay_s = delay_s
        self._horizon = horizon
        self._mode = mode
        self.reference = reference
        self._on_sample = on_sample
        self._on_answer = on_answer
        self._transport: asyncio.DatagramTransport | None = None
        #: While False the cloud is silent: nothing is answered (``on_sample`` still sees samples).
        self.answering = True
        self.binds = 0
        self.goodbyes = 0
        self.answers = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # asyncio's datagram transport does not derive from DatagramTransport.
        self._transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str | int, ...]) -> None:
        now = time.monotonic()
        source = NetTuple(str(addr[0]), int(addr[1]))
        for event in self.endpoint.receive(data, source, now):
            if isinstance(event, HelloReceived) and self.answering:
                self.binds += 1
                reply = self.endpoint.reply_bind(
                    event.node_id,
                    now,
                    horizon=self._horizon,
                    columns=WINDOW_J,
                    sample_period_us=event.hello.sample_period_us,
                    lam=LAMBDA,
                )
                self._send(reply)
            elif isinstance(event, SampleReceived):
                sample = event.packet.message
                assert isinstance(sample, Sample)
                if self._on_sample is not None:
                    self._on_sample(event.node_id, sample, now)
                if self.answering:
                    received_ns = time.monotonic_ns()
                    loop = asyncio.get_running_loop()
                    loop.call_later(self.delay_s, self._reply, event.node_id, sample, received_ns)
            elif isinstance(event, RebindRequired) and self.answering:
                self._send((self.endpoint.reject(event.node_id, RejectReason.UNKNOWN_NODE), source))
            elif isinstance(event, GoodbyeReceived):
                self.goodbyes += 1

    def _reply(self, node_id: int, sample: Sample, received_ns: int) -> None:
        values = tuple(self._answer(sample))
        control = Control(
            sample.k,
            sample.t_send_ns,
            received_ns,
            time.monotonic_ns(),
            self._mode,
            False,
            self.reference,
            values,
        )
        self.answers += 1
        before = time.monotonic_ns()
        self._send(self.endpoint.send(node_id, control, time.monotonic()))
        if self._on_answer is not None:
            self._on_answer(sample.k, before, time.monotonic_ns())

    def _send(self, out: tuple[bytes, NetTuple] | None) -> None:
        if out is not None and self._transport is not None:
            datagram, to = out
            self._transport.sendto(datagram, (to.host, to.port))


class PidAnswer:
    """A PID on each sample, its output held over the horizon (lost samples stretch ``dt``).

    Parameters
    ----------
    pid
        The controller (its limits bound the answers).
    reference
        Ball position it holds (m).
    sample_period_s
        Ts.
    horizon
        Length of each answer.
    """

    def __init__(self, pid: Pid, reference: float, sample_period_s: float, horizon: int) -> None:
        self._pid = pid
        self._reference = reference
        self._ts = sample_period_s
        self._horizon = horizon
        self._last_k: int | None = None

    def __call__(self, sample: Sample) -> Sequence[float]:
        ticks = 1 if self._last_k is None else max(sample.k - self._last_k, 1)
        self._last_k = sample.k
        return (self._pid.update(self._reference, sample.y, ticks * self._ts),) * self._horizon


#: The deliberately wrong clouds of :func:`wrong_answer`.
WRONG_KINDS = ("sign-flip", "saturate-high", "saturate-low")


def wrong_answer(kind: str, pid: PidAnswer, u_min: float, u_max: float, horizon: int) -> Answer:
    """A cloud that would run the ball into an end, for testing the edge's guard.

    Parameters
    ----------
    kind
        ``"sign-flip"``: the PID's output negated (positive feedback);
        ``"saturate-high"`` / ``"saturate-low"``: ``u_max`` / ``u_min`` throughout.
    pid
        The correct answer whose sign is flipped.
    u_min, u_max
        The actuator's limits.
    horizon
        Length of each answer.

    Raises
    ------
    ValueError
        ``kind`` is not one of :data:`WRONG_KINDS`.
    """
    if kind == "sign-flip":
        return lambda sample: tuple(-u for u in pid(sample))
    if kind == "saturate-high":
        return lambda sample: (u_max,) * horizon
    if kind == "saturate-low":
        return lambda sample: (u_min,) * horizon
    raise ValueError(f"wrong cloud must be one of {', '.join(WRONG_KINDS)}, got {kind!r}")


async def _serve(host: str, port: int, cloud: FakeCloud) -> None:
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(lambda: cloud, local_addr=(host, port))
    stop = asyncio.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    print(f"fake cloud on {host}:{port}", flush=True)
    try:
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), 5.0)
            print(
                f"binds {cloud.binds}, answers {cloud.answers}, goodbyes {cloud.goodbyes}",
                flush=True,
            )
    finally:
        transport.close()


def main(argv: Sequence[str] | None = None) -> int:
    """Serve the node of an edge configuration with a PID in the cloud, until SIGINT/SIGTERM."""
    parser = argparse.ArgumentParser(
        prog="python -m lab.fake_cloud",
        description="Stand-in cloud for one edge: binds it and answers every sample with a "
        "PID output (the edge's fallback gains) held over the horizon, after --delay-ms. "
        "Node id, key and UDP port come from the edge's own configuration file.",
    )
    parser.add_argument("--config", type=Path, required=True, help="the edge's TOML file")
    parser.add_argument("--listen", default="127.0.0.1", help="address to listen on")
    parser.add_argument("--delay-ms", type=float, default=0.0, help="delay added to each answer")
    parser.add_argument(
        "--wrong",
        choices=WRONG_KINDS,
        help="answer deliberately wrong, to test the edge's safety guard: the PID's sign "
        "flipped, or the actuator's upper or lower limit held (mode DDPC)",
    )
    args = parser.parse_args(argv)
    try:
        config = load_edge_config(args.config)
    except ConfigError as exc:
        print(f"fake_cloud: error: {exc}", file=sys.stderr)
        return 2
    limits = config.actuator.limits()
    answer = PidAnswer(
        Pid(config.fallback.params(limits)),
        config.fallback.reference_m,
        config.sample_period_s,
        HORIZON_N,
    )
    keys = {config.key_id: (config.node_id, config.key_file.secret)}
    mode = Mode.PID
    served: Answer = answer
    if args.wrong is not None:
        served = wrong_answer(args.wrong, answer, limits.u_min, limits.u_max, HORIZON_N)
        mode = Mode.DDPC
    cloud = FakeCloud(
        keys,
        served,
        delay_s=args.delay_ms / 1000,
        mode=mode,
        reference=config.fallback.reference_m,
    )
    asyncio.run(_serve(args.listen, config.cloud.port, cloud))
    return 0


if __name__ == "__main__":
    sys.exit(main())
