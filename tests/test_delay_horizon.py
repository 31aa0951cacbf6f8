"""The horizon sized from a node's round trips, the round-trip quantile, the policy check."""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import pytest
from test_pool_core import MS, Rig

from cloud_pool.ipc import Configure, decode_to_worker
from cloud_pool.round_trip import HorizonSizer, TickQuantile, ticks_up
from common.protocol import Mode, NetTuple, PolicyCode, RejectReason, Sample, Source
from common.session import Bound, EdgeSession, Rejected

TS = 20_000_000
S = 1_000_000_000


def test_tick_quantile_slides_and_clips() -> None:
    q = TickQuantile(window=4, max_ticks=5)
    with pytest.raises(ValueError, match="no round trip"):
        q.quantile(0.5)
    for t in (1, 9, 2, -3):  # 9 counts as 5, -3 as 0
        q.add(t)
    assert (q.quantile(0.25), q.quantile(0.5), q.quantile(0.95), q.quantile(1.0)) == (0, 1, 5, 5)
    q.add(1)  # the 1 of the first add leaves, another comes
    assert q.quantile(1.0) == 5 and len(q) == 4
    assert ticks_up(TS, TS) == 1 and ticks_up(TS + 1, TS) == 2 and ticks_up(0, TS) == 0


def _feed(sizer: HorizonSizer, delay_ns: int, start_ns: int, seconds: float) -> list[int]:
    """One delay per period for ``seconds``; the horizons the sizer changed to."""
    changes = []
    for i in range(round(seconds * S / TS)):
        new = sizer.observe(delay_ns, start_ns + i * TS)
        if new is not None:
            changes.append(new)
    return changes


def test_the_horizon_is_sized_once_after_a_second_then_kept_through_a_burst() -> None:
    sizer = HorizonSizer(20, TS, max_extra=12)
    assert _feed(sizer, int(3.3 * TS), 0, 0.98) == []  # still measuring
    assert sizer.horizon == 20 and "no round trip" in sizer.reason
    assert _feed(sizer, int(3.3 * TS), int(0.98 * S), 0.1) == [24]  # N + ceil(3.3)
    assert "20 + 4" in sizer.reason and "first second" in sizer.reason
    # A burst of long round trips below 1 % of the 10 s window leaves the p99 where it was.
    assert _feed(sizer, int(3.3 * TS), int(1.08 * S), 10.0) == []  # the window fills
    assert _feed(sizer, int(7.5 * TS), int(11.08 * S), 0.08) == []
    assert _feed(sizer, int(3.3 * TS), int(11.16 * S), 20.0) == []
    assert sizer.horizon == 24


def test_the_horizon_grows_after_two_seconds_above_and_shrinks_after_a_minute_below() -> None:
    sizer = HorizonSizer(20, TS, max_extra=12)
    _feed(sizer, int(2.5 * TS), 0, 1.1)
    assert sizer.horizon == 23
    grew = _feed(sizer, int(6.2 * TS), int(1.1 * S), 3.0)
    assert grew == [27] and "grew" in sizer.reason
    # Back to short round trips: the 10 s window forgets the long ones, then 60 s of quiet.
    assert _feed(sizer, int(2.5 * TS), int(4.1 * S), 60.0) == []
    assert _feed(sizer, int(2.5 * TS), int(64.1 * S), 20.0) == [23]
    assert "shrank" in sizer.reason


def test_the_extra_rows_are_capped() -> None:
    sizer = HorizonSizer(20, TS, max_extra=5)
    assert _feed(sizer, 30 * TS, 0, 1.1) == [25]
    assert "(capped)" in sizer.reason
    assert HorizonSizer(20, TS, max_extra=0).observe(30 * TS, 0) is None


# --- the front ---------------------------------------------------------------------------


def _delay_aware(rig: Rig, node_id: int, **changes: object) -> None:
    config = next(n for n in rig.config.nodes if n.id == node_id)
    rig.front.set_config(node_id, dataclasses.replace(config, delay_aware=True, **changes))


def _configures(rig: Rig) -> list[Configure]:
    out = []
    for _, data in rig.front.flush():
        out += [r for r in decode_to_worker(data)[1] if isinstance(r, Configure)]
    return out


def test_the_front_sizes_a_delay_aware_nodes_horizon_and_rebuilds_it(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1, 2])  # N = 20, j = 100: at most 20 + 13 by columns / 3
    _delay_aware(rig, 1)
    rig.edge(1)
    _configures(rig)
    for k in range(60):  # 1.2 s of 3.3-period round trips
        s = Sample(k, rig.now, 0.0, 0.1, int(3.3 * 20_000), -1, 0, 0, -1, Mode.PID, Source.NONE)
        rig.up(1, [rig.edges[1].sample(s, rig.now / 1e9)])
        rig.now += 20 * MS
    rebuilt = _configures(rig)
    assert [(c.node_id, c.params.horizon) for c in rebuilt] == [(1, 24)]
    # Rebuilt from the samples so far, minus the one whose delay resized it (it follows).
    assert len(rebuilt[0].history) == 50
    st = rig.front.node_status(rig.front.nodes[1], rig.now)
    assert (st["N"], st["N_design"], st["horizon_changes"]) == (24, 20, 1)
    assert "p99 round trip" in st["horizon_reason"]
    # The history has room for the largest horizon, so a node grown in DDPC stays in DDPC.
    assert rig.front.nodes[1].history.size == 2 * (20 + 12) + 100 - 1
    other = rig.front.node_status(rig.front.nodes[2], rig.now)
    assert (other["N"], other["horizon_reason"]) == (20, "design horizon: not delay-aware")


def test_delay_horizon_off_keeps_the_design_horizon(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1])
    _delay_aware(rig, 1, delay_horizon=False)
    assert rig.front.nodes[1].sizer is None
    st = rig.front.node_status(rig.front.nodes[1], rig.now)
    assert st["horizon_reason"] == "design horizon: delay_horizon is off"


_EPOCHS = itertools.count(4)  # each new edge process a newer counter epoch


def _edge(rig: Rig, node_id: int, policy: PolicyCode) -> EdgeSession:
    """A (re)started edge of ``policy`` at the node's tuple, after its HELLO was answered."""
    if node_id not in rig.edges:
        rig.edge(node_id)  # the rig's bookkeeping for the tuple; replaced below
    node = next(n for n in rig.config.nodes if n.id == node_id)
    other = EdgeSession(
        node_id=node_id, key_id=node.key_id, key=node.key_file.secret, cloud=NetTuple(
            "127.0.0.1", 47000), internal=NetTuple("192.168.1.2", 5000),
        sample_period_us=20_000, counter_epoch=next(_EPOCHS), policy=policy,
    )  # fmt: skip
    rig.edges[node_id] = other
    rig.received[node_id] = []
    rig.up(node_id, other.start(rig.now / 1e9))
    return other


def test_a_delay_aware_node_refuses_an_edge_that_is_not_aligned(tmp_path: Path) -> None:
    rig = Rig(tmp_path, [1, 2])
    _delay_aware(rig, 1)
    for policy in (PolicyCode.PAPER, PolicyCode.OFF):
        session = _edge(rig, 1, policy)
        assert [e.reason for e in rig.received[1] if isinstance(e, Rejected)] == [
            RejectReason.POLICY_MISMATCH
        ]
        assert not session.bound and 1 not in rig.front.endpoint.table
    st = rig.front.node_status(rig.front.nodes[1], rig.now)
    assert st["policy_rejects"] == 2 and st["edge_policy"] == "off"
    # Not delay-aware: any policy binds; the aligned edge binds a delay-aware node.
    _edge(rig, 2, PolicyCode.PAPER)
    assert any(isinstance(e, Bound) for e in rig.received[2])
    _edge(rig, 1, PolicyCode.ALIGNED)
    assert any(isinstance(e, Bound) for e in rig.received[1])


def test_the_operator_cannot_make_a_paper_edges_node_delay_aware(tmp_path: Path) -> None:
    from cloud_pool.front import CommandError

    rig = Rig(tmp_path, [2])
    _edge(rig, 2, PolicyCode.PAPER)
    with pytest.raises(CommandError, match=r"aligned compensator policy.*paper"):
        _delay_aware(rig, 2)
    assert not rig.front.nodes[2].config.delay_aware
