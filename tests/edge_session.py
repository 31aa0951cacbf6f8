"""An edge session on a real UDP socket, driven step by step by a pool test."""

from __future__ import annotations

import socket
import time
from pathlib import Path

from common.config import load_cloud_config
from common.protocol import Mode, NetTuple, Sample, Source
from common.session import ControlReceived, EdgeSession


class Edge:
    """An edge session on a real UDP socket, driven by hand."""

    def __init__(self, config_path: Path) -> None:
        config = load_cloud_config(config_path)
        node = config.nodes[0]
        self.node = node
        self.cloud = NetTuple("127.0.0.1", config.listen.port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(10)
        self.session = EdgeSession(
            node_id=node.id,
            key_id=node.key_id,
            key=node.key_file.secret,
            cloud=self.cloud,
            internal=NetTuple(*self.sock.getsockname()),
            sample_period_us=20_000,
            counter_epoch=int(time.time()),
        )
        self.k = 0
        for data in self.session.start(time.monotonic()):
            self._send(data)

    def _send(self, data: bytes) -> None:
        self.sock.sendto(data, (self.cloud.host, self.cloud.port))

    def _events(self) -> list[object]:
        data, addr = self.sock.recvfrom(4096)
        return list(self.session.receive(data, NetTuple(*addr), time.monotonic()))

    def hear(self, datagram: bytes) -> list[object]:
        """What the session makes of a datagram from the cloud's tuple."""
        return list(self.session.receive(datagram, self.cloud, time.monotonic()))

    def bind_and_exchange(self, samples: int) -> tuple[list[object], int]:
        """HELLO until the pool's answer; then ``samples`` samples. (HELLO events, controls)."""
        for data in self.session.poll(float("inf")):  # a HELLO now, whatever the timers say
            self._send(data)
        hello_events = self._events()
        controls = 0
        for _ in range(samples):
            sample = Sample(
                self.k, time.monotonic_ns(), 0.0, 0.0, -1, -1, 0, 0, -1, Mode.PID, Source.NONE
            )
            self.k += 1
            self._send(self.session.sample(sample, time.monotonic()))
            controls += sum(isinstance(e, ControlReceived) for e in self._events())
        return hello_events, controls

    def goodbye(self) -> list[object]:
        """The stopped pool's GOODBYE, which it sends every bound edge."""
        return self._events()

    def close(self) -> None:
        self.sock.close()
