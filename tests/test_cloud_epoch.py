"""The pool's downlink counter epoch, persisted (``pool.counter_file``): edges keep
accepting a pool restarted within the same second or after its clock stepped back."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from edge_session import Edge
from pool_config import serve_pool, write_config

from common.epoch import EpochFileError, advance_epoch_file, next_epoch
from common.protocol import Direction, Keepalive, TagKey, seal
from common.replay import EPOCH_SHIFT
from common.session import Bound, CloudGoodbye, Dropped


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


def test_a_pool_restarted_after_a_clock_step_and_quickly_is_accepted(tmp_path: Path) -> None:
    path = write_config(tmp_path, [1], workers=1)
    counter = tmp_path / "cloud-counter"
    path.write_text(path.read_text().replace("[pool]\n", f'[pool]\ncounter_file = "{counter}"\n'))
    edge = Edge(path)
    try:
        # The previous pool ran while the clock was an hour ahead (then it stepped back):
        # its epoch is stored, and the edge has seen its counters (a KEEPALIVE of it).
        ahead = int(time.time()) + 3600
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
                assert [type(e) for e in hello_events] == [Bound], hello_events
                assert controls == 5
            assert [type(e) for e in edge.goodbye()] == [CloudGoodbye]
            epochs.append(int(counter.read_text()))
        assert epochs == [ahead + 1, ahead + 2, ahead + 3]
    finally:
        edge.close()
