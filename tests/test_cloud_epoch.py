"""The pool's downlink counter epoch, persisted (``pool.counter_file``): edges keep
accepting a pool restarted within the same second or after its clock stepped back."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import pytest
from pool_config import serve_pool, write_config

from common.config import load_cloud_config
from common.epoch import EpochFileError, advance_epoch_file, next_epoch
from common.protocol import Direction, Keepalive, Mode, NetTuple, Sample, Source, TagKey, seal
from common.replay import EPOCH_SHIFT
from common.session import Bound, CloudGoodbye, ControlReceived, Dropped, EdgeSession


def test_next_epoch_grows_whatever_the_clock_does() -> None:
    assert next_epoch(None, 1_700_000_000.9) == 1_700_000_000
    assert next_epoch(1_700_000_000, 1_700_000_000.2) == 1_700_000_001  # the same second
    assert next_epoch(1_700_000_005, 1_700_000_000.0) == 1_700_000_006  # the clock went back
    assert next_epoch(1_700_000_000, 1_800_000_000.0) == 1_800_000_000


def test_epoch_file_errors_name_the_key(tmp_path: Path) -> None:
    path = tmp_path / "counter"
    path.write_text("garbage")
    with pytest.raises(EpochFileError, match=r"pool\.counter_file: holds 'garbage'"):
        advance_epoch_file(path, 1.0, "pool.counter_file")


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


def test_a_pool_restarted_after_a_clock_step_and_quickly_is_accepted(tmp_path: Path) -> None:
    path = write_config(tmp_path, [1], workers=1)
    counter = tmp_path / "cloud-counter"
    path.write_text(path.read_text().replace("[pool]\n", f'[pool]\ncounter_file = "{counter}"\n'))
    edge = Edge(path)
    try:
        # The previous pool ran while the clock was 5 s ahead: its epoch is stored, and
        # the edge has seen its counters (a KEEPALIVE of it).
        ahead = int(time.time()) + 5
        counter.write_text(f"{ahead}\n")
        keepalive = seal(
            Keepalive(0),
            key_id=edge.node.key_id,
            counter=(ahead << EPOCH_SHIFT) + 7,
            key=TagKey(edge.node.key_file.secret),
            direction=Direction.DOWN,
        )
        assert not [e for e in edge.hear(keepalive) if isinstance(e, Dropped)]
        epochs = []
        for _ in range(3):  # the clock stepped back, then two quick restarts
            with serve_pool(path) as pool:
                # Samples sent before the worker is up are not answered.
                deadline = time.monotonic() + 30
                while not pool.workers_alive():
                    assert time.monotonic() < deadline, pool.status()
                    time.sleep(0.05)
                hello_events, controls = edge.bind_and_exchange(5)
            assert [type(e) for e in edge.goodbye()] == [CloudGoodbye]
            epochs.append(int(counter.read_text()))
            assert [type(e) for e in hello_events] == [Bound], hello_events
            assert controls == 5
        assert epochs == [ahead + 1, ahead + 2, ahead + 3]
    finally:
        edge.close()
