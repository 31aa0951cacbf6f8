"""Drive protocol: CRC, byte layout, round trips, and a parser that survives any byte stream."""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge_daemon.drive_protocol import (
    ANGLE_LIMIT_URAD,
    MAX_FRAME_LEN,
    MAX_PAYLOAD,
    POSITION_LIMIT_UM,
    SEQ_MODULUS,
    SYNC,
    Command,
    Frame,
    FrameParser,
    FrameType,
    ParserStats,
    Ping,
    Report,
    RoundTrip,
    Safe,
    Status,
    crc16_ccitt_false,
    encode,
)

# --- strategies --------------------------------------------------------------------

seqs = st.integers(0, SEQ_MODULUS - 1)
# Values on the wire are integers of micro-units, so generate those: round trips are exact.
angles = st.integers(-ANGLE_LIMIT_URAD, ANGLE_LIMIT_URAD).map(lambda u: u / 1e6)
positions = st.integers(-POSITION_LIMIT_UM, POSITION_LIMIT_UM).map(lambda u: u / 1e6)
statuses = st.integers(0, 0xFFFF).map(Status)
frames: st.SearchStrategy[Frame] = st.one_of(
    st.builds(Command, seqs, angles),
    st.builds(Ping, seqs),
    st.builds(Safe, seqs),
    st.builds(Report, seqs, positions, angles, statuses),
)
# Line noise that cannot contain a sync word, so no frame can hide in it.
noise = st.binary(max_size=40).map(lambda b: b.replace(b"\xa5", b"\x00"))


def raw_frame(kind: int, payload: bytes) -> bytes:
    """A frame with a correct CRC around any TYPE and payload."""
    body = bytes((len(payload), kind)) + payload
    return SYNC + body + crc16_ccitt_false(body).to_bytes(2, "little")


def accounted(stats: ParserStats) -> bool:
    return stats.bytes_in == stats.bytes_framed + stats.bytes_discarded + stats.buffered


# --- CRC and layout ----------------------------------------------------------------


def test_crc_check_value() -> None:
    # The catalogued check value of CRC-16/CCITT-FALSE (a.k.a. CRC-16/IBM-3740).
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc16_ccitt_false(b"") == 0xFFFF


def bitwise_crc(data: bytes) -> int:
    """CRC-16/CCITT-FALSE bit by bit, as docs/drive-protocol.md gives it in C."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


@given(st.binary(max_size=64), st.binary(max_size=64))
def test_crc_matches_the_bitwise_definition_and_chains(a: bytes, b: bytes) -> None:
    assert crc16_ccitt_false(a + b) == bitwise_crc(a + b)
    assert crc16_ccitt_false(b, crc16_ccitt_false(a)) == crc16_ccitt_false(a + b)


@pytest.mark.parametrize(
    ("frame", "wire"),
    [
        # The worked examples of docs/drive-protocol.md, byte for byte.
        (Command(1, 0.1), "a5 5a 08 01 01 00 00 00 a0 86 01 00 3f 57"),
        (Ping(2), "a5 5a 04 02 02 00 00 00 5a a1"),
        (Safe(3), "a5 5a 04 03 03 00 00 00 bf 7d"),
        (
            Report(4, 0.2, -0.05, Status.END_STOP | Status.SAFE),
            "a5 5a 0e 81 04 00 00 00 40 0d 03 00 b0 3c ff ff 09 00 12 1a",
        ),
    ],
)
def test_byte_layout_is_pinned(frame: Frame, wire: str) -> None:
    assert encode(frame).hex(" ") == wire
    assert FrameParser().feed(bytes.fromhex(wire)) == [frame]


@given(frames)
def test_round_trip(frame: Frame) -> None:
    data = encode(frame)
    assert len(data) <= MAX_FRAME_LEN
    parser = FrameParser()
    assert parser.feed(data) == [frame]
    assert parser.stats.frames == 1 and parser.stats.dropped == 0


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_encode_quantises_or_rejects_angles(angle: float) -> None:
    if abs(angle * 1e6) < ANGLE_LIMIT_URAD + 0.5:
        (decoded,) = FrameParser().feed(encode(Command(0, angle)))
        assert isinstance(decoded, Command)
        assert abs(decoded.angle_rad - angle) <= 0.5e-6 + 1e-12
    else:
        with pytest.raises(ValueError, match="angle"):
            encode(Command(0, angle))


@pytest.mark.parametrize(
    "frame",
    [
        Command(-1, 0.0),
        Ping(SEQ_MODULUS),
        Report(0, math.nan, 0.0, Status(0)),
        Report(0, 10.000001, 0.0, Status(0)),
        Report(0, 0.0, math.inf, Status(0)),
        Report(0, 0.0, 0.0, Status(0x10000)),
    ],
)
def test_encoding_a_bad_frame_is_our_bug(frame: Frame) -> None:
    with pytest.raises(ValueError):
        encode(frame)


@dataclass(frozen=True)
class _Beacon:
    """Has a sequence number, is no frame."""

    seq: int


def test_encoding_something_else_than_a_frame_is_a_type_error() -> None:
    with pytest.raises(TypeError, match="not a drive frame"):
        encode(_Beacon(0))  # type: ignore[arg-type]


# --- drops that pass the CRC ---------------------------------------------------------


def test_out_of_range_values_are_dropped_and_counted() -> None:
    parser = FrameParser()
    too_far = raw_frame(FrameType.REPORT, struct.pack("<IiiH", 1, POSITION_LIMIT_UM + 1, 0, 0))
    too_steep = raw_frame(FrameType.COMMAND, struct.pack("<Ii", 2, -ANGLE_LIMIT_URAD - 1))
    good = encode(Ping(3))
    assert parser.feed(too_far + too_steep + good) == [Ping(3)]
    stats = parser.stats
    assert stats.out_of_range == 2 and stats.resyncs == 0 and accounted(stats)


def test_unknown_type_and_bad_length_are_counted() -> None:
    parser = FrameParser()
    unknown = raw_frame(0x42, b"\x00\x01")
    short_ping = raw_frame(FrameType.PING, b"\x00\x00\x00")
    assert parser.feed(unknown + short_ping + encode(Safe(9))) == [Safe(9)]
    assert parser.stats.unknown_type == 1 and parser.stats.bad_length == 1


def test_oversized_length_is_skipped_and_the_next_frame_found() -> None:
    parser = FrameParser()
    oversized = SYNC + bytes((MAX_PAYLOAD + 1, FrameType.PING)) + b"\x00" * 8
    assert parser.feed(oversized + encode(Ping(5))) == [Ping(5)]
    assert parser.stats.oversized == 1 and parser.stats.resyncs == 1


# --- torn frames and resynchronisation -------------------------------------------------


@pytest.mark.parametrize("cut", range(3, len(encode(Report(1, 0.1, 0.1, Status(0))))))
def test_torn_frame_is_counted_and_the_next_one_delivered(cut: int) -> None:
    torn = encode(Report(1, 0.1, 0.1, Status(0)))[:cut]
    nxt = Report(2, 0.2, 0.2, Status.END_STOP)
    parser = FrameParser()
    assert parser.feed(torn + encode(nxt)) == [nxt]
    assert parser.stats.torn == 1 and parser.stats.bad_crc == 0
    assert parser.stats.buffered == 0 and accounted(parser.stats)


def test_torn_long_frame_does_not_delay_a_short_one() -> None:
    # 6 bytes of a 20-byte REPORT, then a 10-byte PING: the PING completes before the
    # REPORT's claimed end, and must come out now, not after the next frame arrives.
    parser = FrameParser()
    assert parser.feed(encode(Report(1, 0.0, 0.0, Status(0)))[:6] + encode(Ping(7))) == [Ping(7)]
    assert parser.stats.torn == 1


def test_bad_crc_is_counted() -> None:
    data = bytearray(encode(Command(1, 0.25)))
    data[-1] ^= 0x01
    parser = FrameParser()
    assert parser.feed(bytes(data) + encode(Command(2, 0.5))) == [Command(2, 0.5)]
    assert parser.stats.bad_crc == 1 and parser.stats.torn == 0 and parser.stats.resyncs == 1


def test_one_burst_of_garbage_is_one_resync_in_any_chunking() -> None:
    parser = FrameParser()
    for byte in b"line noise \x00\xff":
        assert parser.feed(bytes((byte,))) == []
    assert parser.feed(encode(Ping(1))) == [Ping(1)]
    assert parser.stats.resyncs == 1 and parser.stats.bytes_discarded == 13


def test_reset_counts_a_partial_frame_as_torn() -> None:
    parser = FrameParser()
    assert parser.feed(encode(Ping(1))[:5]) == []
    parser.reset()
    assert parser.stats.torn == 1 and parser.stats.buffered == 0
    assert parser.feed(encode(Ping(2))) == [Ping(2)]


@given(st.lists(st.tuples(noise, frames), max_size=8), noise, st.data())
def test_frames_in_noise_are_all_recovered_in_any_chunking(
    stream: list[tuple[bytes, Frame]], tail: bytes, data: st.DataObject
) -> None:
    wire = b"".join(junk + encode(frame) for junk, frame in stream) + tail
    cuts = sorted(data.draw(st.lists(st.integers(0, len(wire)), max_size=10)))
    parser = FrameParser()
    got: list[Frame] = []
    for start, end in zip([0, *cuts], [*cuts, len(wire)], strict=True):
        got += parser.feed(wire[start:end])
        assert parser.stats.buffered < MAX_FRAME_LEN
    assert got == [frame for _, frame in stream]
    assert parser.stats.dropped == 0 and accounted(parser.stats)


@given(st.lists(frames, min_size=1, max_size=6), st.data())
def test_a_mutated_frame_costs_only_itself(stream: list[Frame], data: st.DataObject) -> None:
    encoded = [encode(frame) for frame in stream]
    victim = data.draw(st.integers(0, len(stream) - 1))
    position = data.draw(st.integers(0, len(encoded[victim]) - 1))
    flip = data.draw(st.integers(1, 255))
    mutated = bytearray(encoded[victim])
    mutated[position] ^= flip
    encoded[victim] = bytes(mutated)
    parser = FrameParser()
    assert parser.feed(b"".join(encoded)) == stream[:victim] + stream[victim + 1 :]
    assert accounted(parser.stats)


@settings(max_examples=300)
@given(st.lists(st.binary(max_size=64), max_size=10))
def test_parser_never_raises_on_any_bytes(chunks: list[bytes]) -> None:
    parser = FrameParser()
    for chunk in chunks:
        parser.feed(chunk)
        assert parser.stats.buffered < MAX_FRAME_LEN
    assert accounted(parser.stats)


@given(st.lists(st.one_of(frames.map(encode), st.binary(max_size=30)), max_size=12))
def test_parser_survives_frames_spliced_with_garbage(pieces: list[bytes]) -> None:
    # Garbage here may contain sync words and false headers; the parser must still
    # never raise, never hold more than one frame, and account for every byte.
    parser = FrameParser()
    got = parser.feed(b"".join(pieces))
    stats = parser.stats
    assert stats.frames == len(got) and stats.buffered < MAX_FRAME_LEN and accounted(stats)


# --- serial round trip ---------------------------------------------------------------


def test_round_trip_matches_echoes_and_counts_lost_answers() -> None:
    rtt = RoundTrip(capacity=4)
    for seq, at in ((1, 10.0), (2, 10.02), (3, 10.04)):
        rtt.sent(seq, at)
    # Answers come in order: the answer to 3 means 1 and 2 lost theirs.
    assert rtt.answered(3, 10.043) == pytest.approx(0.003)
    assert rtt.lost == 2
    assert rtt.answered(2, 10.05) is None and rtt.unmatched == 1
    for seq in range(10, 16):
        rtt.sent(seq, 11.0)
    assert rtt.lost == 4  # capacity 4: the two oldest of six were forgotten
    assert rtt.answered(12, 11.001) == pytest.approx(0.001)
