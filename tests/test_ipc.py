"""The front <-> worker records and the front's outbox (cloud_pool.ipc)."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pool_config import NODE_PARAMS

from cloud_pool.ipc import (
    Configure,
    Event,
    EventKind,
    Forget,
    HistoryRow,
    IpcError,
    Outbox,
    Result,
    SampleRecord,
    SetMode,
    SetReference,
    batch,
    decode_to_front,
    decode_to_worker,
    pack_command,
    pack_event,
    pack_result,
    pack_sample,
)
from common.protocol import APPLIED_HISTORY, MAX_HORIZON, Mode

u64 = st.integers(0, 2**64 - 1)
u32 = st.integers(0, 2**32 - 1)
finite = st.floats(allow_nan=False, allow_infinity=False)
modes = st.sampled_from([Mode.PID, Mode.DDPC])

# Every float distinct, so a round trip that swapped two fields would show.
PARAMS = dataclasses.replace(NODE_PARAMS, ddpc_dither=0.005)

samples = st.builds(
    SampleRecord,
    u32,
    u64,
    u64,
    finite,
    finite,
    st.integers(-1, 2**63 - 1),
    u64,
    st.lists(finite, max_size=APPLIED_HISTORY).map(tuple),
)
history = st.lists(st.builds(HistoryRow, u64, finite, finite), max_size=30).map(tuple)
commands = st.one_of(
    st.builds(Configure, u32, st.just(PARAMS), modes, history),
    st.builds(SetReference, u32, finite),
    st.builds(SetMode, u32, modes),
    st.builds(Forget, u32),
)
results = st.builds(
    Result,
    u32,
    u64,
    u64,
    u64,
    u64,
    u32,
    u32,
    u32,
    modes,
    st.lists(finite, min_size=1, max_size=MAX_HORIZON).map(tuple),
)
events = st.builds(Event, u32, u64, st.sampled_from(list(EventKind)), modes, finite)


@given(u32, st.lists(st.one_of(samples, commands), max_size=20))
def test_to_worker_round_trip(seq: int, records: list[SampleRecord | Configure]) -> None:
    raw = batch(
        seq,
        [pack_sample(r) if isinstance(r, SampleRecord) else pack_command(r) for r in records],
    )
    assert decode_to_worker(raw) == (seq, records)


@given(u32, st.lists(st.one_of(results, events), max_size=20))
def test_to_front_round_trip(ack: int, records: list[Result | Event]) -> None:
    raw = batch(ack, [pack_result(r) if isinstance(r, Result) else pack_event(r) for r in records])
    assert decode_to_front(raw) == (ack, records)


@given(st.binary(max_size=300))
def test_garbage_raises_only_ipc_error(raw: bytes) -> None:
    for decode in (decode_to_worker, decode_to_front):
        with contextlib.suppress(IpcError):
            decode(raw)


def test_every_truncation_of_a_batch_is_refused() -> None:
    recs = [
        pack_command(Configure(7, PARAMS, Mode.DDPC, (HistoryRow(1, 0.1, 0.2),))),
        pack_sample(SampleRecord(7, 5, 1, 0.1, 0.2, -1, 3)),
    ]
    raw = batch(9, recs)
    for cut in range(len(raw)):
        if cut in (4, 4 + len(recs[0])):
            continue  # a batch ending between records is a valid (shorter) batch
        with pytest.raises(IpcError):
            decode_to_worker(raw[:cut])


def test_configure_with_out_of_range_params_is_refused() -> None:
    good = pack_command(Configure(1, PARAMS, Mode.PID, ()))
    lam_at = 1 + 4 + struct.calcsize("!QHI")  # type, node, then period, horizon, columns
    nan_lam = good[:lam_at] + struct.pack("!d", math.nan) + good[lam_at + 8 :]
    with pytest.raises(IpcError, match="non-finite"):
        decode_to_worker(batch(1, [nan_lam]))
    limits = dataclasses.replace(PARAMS, u_min=0.9)
    with pytest.raises(IpcError, match="out-of-range"):
        decode_to_worker(batch(1, [pack_command(Configure(1, limits, Mode.PID, ()))]))


def test_unknown_mode_in_result_is_refused() -> None:
    raw = bytearray(batch(0, [pack_result(Result(1, 2, 3, 4, 5, 6, 0, 0, Mode.DDPC, (0.5,)))]))
    raw[4 + struct.calcsize("!BIQQQQIII")] = Mode.FALLBACK  # the mode byte
    with pytest.raises(IpcError, match="mode"):
        decode_to_front(bytes(raw))


def test_params_from_config_window() -> None:
    assert PARAMS.window == 2 * 10 + 100 - 1
    assert math.isclose(PARAMS.lam, 0.1)


# --- outbox ------------------------------------------------------------------------------


def _seq(raw: bytes) -> int:
    return decode_to_worker(raw)[0]


def test_outbox_sends_commands_before_samples_and_every_sample() -> None:
    box = Outbox()
    box.sample(1, pack_sample(SampleRecord(1, 10, 0, 0.0, 0.0, -1, 0)))
    box.sample(1, pack_sample(SampleRecord(1, 11, 0, 0.0, 0.0, -1, 0)))
    box.command(pack_command(SetReference(1, 0.3)))
    raw = box.take()
    assert raw is not None
    _, records = decode_to_worker(raw)
    assert isinstance(records[0], SetReference)
    assert [r.k for r in records[1:] if isinstance(r, SampleRecord)] == [10, 11]
    assert box.take() is None  # nothing left


def _one(box: Outbox, node: int) -> None:
    box.sample(node, pack_sample(SampleRecord(node, 1, 0, 0.0, 0.0, -1, 0)))


def test_outbox_batch_credit() -> None:
    box = Outbox(max_bytes=10_000, max_batches=2)
    assert box.take() is None  # nothing pending
    _one(box, 1)
    a = box.take()
    _one(box, 2)
    b = box.take()
    assert a is not None and b is not None
    _one(box, 3)
    assert box.take() is None  # two batches in flight: no credit
    box.ack(_seq(a))
    c = box.take()
    assert c is not None and [r.node_id for r in decode_to_worker(c)[1]] == [3]


def test_outbox_byte_credit() -> None:
    box = Outbox(max_bytes=100, max_batches=10)
    for node in range(3):
        _one(box, node)
    a = box.take()
    assert a is not None and len(a) == 4 + 3 * 54  # a SAMPLE without applied inputs: 54 bytes
    _one(box, 7)
    assert box.take() is None  # 166 bytes in flight >= 100
    box.ack(_seq(a))
    assert box.take() is not None


def test_outbox_ack_releases_everything_up_to_seq() -> None:
    box = Outbox(max_bytes=10_000, max_batches=3)
    seqs = []
    for k in range(3):
        box.sample(k, pack_sample(SampleRecord(k, k, 0, 0.0, 0.0, -1, 0)))
        raw = box.take()
        assert raw is not None
        seqs.append(_seq(raw))
    assert not box.has_credit()
    box.ack(seqs[1])
    assert box.has_credit()
    assert box.inflight_bytes == 4 + 54
    box.ack(seqs[1])  # duplicate: harmless
    box.ack(12345)  # never sent: ignored
    assert box.inflight_bytes == 4 + 54


def test_outbox_bounds_samples_per_node() -> None:
    box = Outbox(max_bytes=1, max_batches=1, max_per_node=3)
    box.sample(0, pack_sample(SampleRecord(0, 0, 0, 0.0, 0.0, -1, 0)))
    assert box.take() is not None  # the credit is now used up
    for k in range(1, 11):
        box.sample(5, pack_sample(SampleRecord(5, k, 0, 0.0, 0.0, -1, 0)))
    assert box.pending_samples == 3
    assert box.dropped == 7


def test_outbox_large_command_goes_alone_when_pipe_is_empty() -> None:
    rows = tuple(HistoryRow(k, 0.0, 0.0) for k in range(1000))
    big = pack_command(Configure(1, PARAMS, Mode.DDPC, rows))
    box = Outbox(max_bytes=1000)
    box.command(big)
    box.command(pack_command(SetReference(1, 0.1)))
    box.sample(1, pack_sample(SampleRecord(1, 1, 0, 0.0, 0.0, -1, 0)))
    first = box.take()
    assert first is not None
    assert [type(r) for r in decode_to_worker(first)[1]] == [Configure]
    assert box.take() is None  # over credit until acknowledged
    box.ack(_seq(first))
    second = box.take()
    assert second is not None
    assert [type(r) for r in decode_to_worker(second)[1]] == [SetReference, SampleRecord]


def test_outbox_reset_forgets_everything() -> None:
    box = Outbox(max_commands=2)
    box.command(b"x")
    box.command(b"y")
    with pytest.raises(OverflowError):
        box.command(b"z")
    box.sample(1, b"s")
    assert box.reset() == 1
    assert box.pending_commands == 0 and box.pending_samples == 0 and box.inflight_bytes == 0
    assert box.take() is None


def test_sample_record_carries_the_applied_inputs() -> None:
    """Each applied input costs 8 bytes; a count above the protocol's is a broken batch."""
    rec = SampleRecord(3, 9, 1, 0.1, 0.2, 40_000_000, 5, (0.5, -0.25, 0.125))
    raw = pack_sample(rec)
    assert len(raw) == 54 + 3 * 8
    assert decode_to_worker(struct.pack("!I", 1) + raw) == (1, [rec])
    bad = bytearray(pack_sample(rec._replace(applied=(0.0,) * APPLIED_HISTORY)))
    bad[53] = APPLIED_HISTORY + 1  # the count byte
    with pytest.raises(IpcError, match="applied"):
        decode_to_worker(struct.pack("!I", 1) + bytes(bad) + bytes(8))
