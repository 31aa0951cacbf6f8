"""Wire codec: round trips, authentication, malformed input, fuzzing, and the doc's examples.

The layout constants below are the specification as ``docs/protocol.md`` states
it, written out independently of the codec so that a change to either shows up.

Run ``python tests/test_protocol.py`` to print the annotated hex dumps that
``docs/protocol.md`` carries (the test :func:`test_doc_hex_dumps_match_the_code`
fails when they differ).
"""

from __future__ import annotations

import ast
import functools
import hmac
import random
import re
import struct
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.protocol import (
    APPLIED_HISTORY,
    HEADER_LEN,
    MAX_DATAGRAM,
    MAX_HORIZON,
    TAG_LEN,
    BindReply,
    Control,
    Direction,
    Drop,
    DropReason,
    Goodbye,
    Hello,
    Keepalive,
    Message,
    Mode,
    MsgType,
    NetTuple,
    Packet,
    PolicyCode,
    Reject,
    RejectReason,
    Sample,
    Source,
    TagKey,
    check_horizon,
    open_datagram,
    peek_key_id,
    seal,
)

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"

UP, DOWN = Direction.UP, Direction.DOWN
KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
TAG_KEY = TagKey(KEY)
KEY_ID = 7

# --- the specification, as docs/protocol.md states it ---------------------------------

HEADER = struct.Struct("!2sBBBBIQH")
VERSION = 3
PAYLOAD_LEN: dict[type, int] = {
    Hello: 43,
    BindReply: 36,
    Sample: 127,
    Keepalive: 8,
    Goodbye: 1,
    Reject: 2,
}
CONTROL_HEAD_LEN = 44
ALLOWED: dict[type, frozenset[Direction]] = {
    Hello: frozenset({UP}),
    BindReply: frozenset({DOWN}),
    Sample: frozenset({UP}),
    Control: frozenset({DOWN}),
    Keepalive: frozenset({UP, DOWN}),
    Goodbye: frozenset({UP, DOWN}),
    Reject: frozenset({DOWN}),
}


def payload_len(msg: Message) -> int:
    if isinstance(msg, Control):
        return CONTROL_HEAD_LEN + 8 * len(msg.values)
    return PAYLOAD_LEN[type(msg)]


def sign(msg_type: int, direction: int, payload: bytes, *, counter: int = 1) -> bytes:
    """Build and authenticate a datagram by hand (key KEY, id KEY_ID), bypassing the encoder."""
    header = HEADER.pack(b"DP", VERSION, msg_type, direction, 0, KEY_ID, counter, len(payload))
    return header + payload + hmac.new(KEY, header + payload, "sha256").digest()[:16]


def keys(mapping: Mapping[int, bytes] | None = None) -> Mapping[int, TagKey]:
    """A read-only key table, so that any write by the decoder would raise."""
    secrets = mapping if mapping is not None else {KEY_ID: KEY}
    return MappingProxyType({key_id: TagKey(secret) for key_id, secret in secrets.items()})


# --- strategies -----------------------------------------------------------------------

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFF_FFFF)
u64 = st.integers(0, 0xFFFF_FFFF_FFFF_FFFF)
i32 = st.integers(-(2**31), 2**31 - 1)
finite = st.floats(allow_nan=False, allow_infinity=False)

ipv4 = st.ip_addresses(v=4).map(str)
# IPv4-mapped IPv6 is how IPv4 travels, so it decodes as IPv4: not a distinct IPv6 tuple.
ipv6 = st.ip_addresses(v=6).filter(lambda a: a.ipv4_mapped is None).map(str)
net_tuples = st.builds(NetTuple, host=ipv4 | ipv6, port=u16)
software = st.text(
    alphabet=st.characters(codec="utf-8", exclude_characters="\x00"), max_size=16
).filter(lambda s: len(s.encode()) <= 16)

hellos = st.builds(
    Hello,
    node_id=u32,
    internal=net_tuples,
    sample_period_us=st.integers(1, 0xFFFF_FFFF),
    software=software,
    policy=st.sampled_from(PolicyCode),
)
bind_replies = st.builds(
    BindReply,
    mapped=net_tuples,
    lifetime_s=u16,
    horizon=st.integers(1, MAX_HORIZON),
    columns=u16,
    sample_period_us=st.integers(1, 0xFFFF_FFFF),
    lam=st.floats(min_value=0.0, allow_nan=False, allow_infinity=False),
)
I64_MAX = 2**63 - 1


def answered_ks(k: int) -> st.SearchStrategy[int]:
    """-1 or 0..k (an i64 on the wire, so capped below 2**63 for the largest k)."""
    return st.just(-1) | st.just(min(k, I64_MAX)) | st.integers(0, min(k, I64_MAX))


samples = u64.flatmap(
    lambda k: st.builds(
        Sample,
        k=st.just(k),
        t_send_ns=u64,
        u=finite,
        y=finite,
        delay_us=i32,
        tau=i32,
        losses=u32,
        jitter_us=i32,
        serial_rtt_us=i32,
        mode=st.sampled_from(Mode),
        source=st.sampled_from(Source),
        answered_k=answered_ks(k),
        applied=st.lists(finite, max_size=8).map(tuple),
    )
)


def control_values(n: int) -> st.SearchStrategy[tuple[float, ...]]:
    return st.lists(finite, min_size=n, max_size=n).map(tuple)


controls = st.builds(
    Control,
    k=u64,
    t_edge_send_ns=u64,
    t_cloud_recv_ns=u64,
    t_cloud_send_ns=u64,
    mode=st.sampled_from(Mode),
    late=st.booleans(),
    reference=finite,
    # Draw N first so that every horizon 1..MAX_HORIZON is equally likely.
    values=st.integers(1, MAX_HORIZON).flatmap(control_values),
)
keepalives = st.builds(Keepalive, t_send_ns=u64)
goodbyes = st.builds(Goodbye, reason=u8)
rejects = st.builds(Reject, reason=st.sampled_from(RejectReason))
messages = hellos | bind_replies | samples | controls | keepalives | goodbyes | rejects


@st.composite
def sealed(draw: st.DrawFn) -> tuple[bytes, Packet, bytes]:
    """A valid datagram, the packet it must open to, and its key."""
    msg = draw(messages)
    direction = draw(st.sampled_from(sorted(ALLOWED[type(msg)])))
    key = draw(st.binary(min_size=32, max_size=32))
    key_id, counter = draw(u32), draw(u64)
    datagram = seal(msg, key_id=key_id, counter=counter, key=TagKey(key), direction=direction)
    return datagram, Packet(key_id, counter, direction, msg), key


def example_messages() -> list[tuple[Message, Direction]]:
    """One fixed message of every type (in an allowed direction), Control at both extremes."""
    return [
        (Hello(42, NetTuple("192.168.1.20", 40000), 20_000, "dpccs 0.1.0", PolicyCode.PAPER), UP),
        (BindReply(NetTuple("2001:db8::7", 61000), 130, 10, 100, 20_000, 0.1), DOWN),
        (
            Sample(
                1000,
                5 * 10**9,
                0.25,
                0.1875,
                18_500,
                1,
                3,
                -120,
                2400,
                Mode.DDPC,
                Source.FRESH,
                999,
                (0.25, 0.125),
            ),
            UP,
        ),
        (Control(1000, 5 * 10**9, 7, 8, Mode.DDPC, False, 0.2, (0.5,)), DOWN),
        (Control(2**64 - 1, 0, 1, 2, Mode.PID, True, 0.2, tuple(range(MAX_HORIZON))), DOWN),
        (Keepalive(123), UP),
        (Keepalive(456), DOWN),
        (Goodbye(0), UP),
        (Reject(RejectReason.DRAINING), DOWN),
    ]


def example_datagrams() -> list[tuple[bytes, Direction]]:
    return [
        (seal(m, key_id=KEY_ID, counter=99, key=TAG_KEY, direction=d), d)
        for m, d in example_messages()
    ]


def example_ids() -> list[str]:
    return [f"{type(m).__name__}-{d.name}-{payload_len(m)}" for m, d in example_messages()]


# --- round trips ----------------------------------------------------------------------


@settings(max_examples=600, deadline=None)
@given(sealed())
def test_round_trip_every_message(case: tuple[bytes, Packet, bytes]) -> None:
    datagram, expected, key = case
    table = keys({expected.key_id: key})
    assert open_datagram(datagram, table, expected.direction) == expected
    assert peek_key_id(datagram) == expected.key_id
    assert len(datagram) == HEADER_LEN + payload_len(expected.message) + TAG_LEN
    assert len(datagram) <= MAX_DATAGRAM


def test_control_round_trip_at_every_horizon() -> None:
    rng = random.Random(141)
    extremes = [0.0, -0.0, 5e-324, -1.7976931348623157e308, 1.0]
    for n in range(1, MAX_HORIZON + 1):
        values = tuple(extremes[:n]) + tuple(rng.uniform(-1e6, 1e6) for _ in range(n - 5))
        msg = Control(n, 2, 3, 4, Mode.DDPC, n % 2 == 0, 0.2, values[:n])
        datagram = seal(msg, key_id=KEY_ID, counter=n, key=TAG_KEY, direction=DOWN)
        assert len(datagram) == HEADER_LEN + CONTROL_HEAD_LEN + 8 * n + TAG_LEN
        assert open_datagram(datagram, keys(), DOWN) == Packet(KEY_ID, n, DOWN, msg)


@pytest.mark.parametrize(
    "host", ["0.0.0.0", "255.255.255.255", "10.0.0.1", "::", "::1", "fe80::1", "2001:db8::ff"]
)
def test_net_tuple_round_trip_ipv4_and_ipv6(host: str) -> None:
    t = NetTuple(host, 65535)
    assert len(t.pack()) == 18
    assert NetTuple.unpack(t.pack()) == t


def test_ipv4_travels_as_ipv4_mapped_ipv6() -> None:
    assert NetTuple("192.0.2.1", 0x1234).pack() == bytes(10) + b"\xff\xff\xc0\x00\x02\x01\x12\x34"


def test_wire_layout_is_the_documented_one() -> None:
    """The bytes of one Sample and one Hello, built field by field from the doc's tables."""
    msg = Sample(1, 2, 0.5, -1.5, -1, 3, 4, -5, 6, Mode.FALLBACK, Source.EXHAUSTED, 1, (0.5, -2.0))
    payload = struct.pack(
        "!QQddiiIiiBBqB8d", 1, 2, 0.5, -1.5, -1, 3, 4, -5, 6, 2, 2, 1, 2, 0.5, -2.0, *[0.0] * 6
    )
    assert len(payload) == PAYLOAD_LEN[Sample]
    assert seal(msg, key_id=KEY_ID, counter=9, key=TAG_KEY, direction=UP) == sign(
        3, 0, payload, counter=9
    )
    hello = Hello(3, NetTuple("10.0.0.1", 5000), 20_000, "v", PolicyCode.OFF)
    payload = struct.pack("!I18sI16sB", 3, NetTuple("10.0.0.1", 5000).pack(), 20_000, b"v", 2)
    assert len(payload) == PAYLOAD_LEN[Hello]
    assert seal(hello, key_id=KEY_ID, counter=9, key=TAG_KEY, direction=UP) == sign(
        1, 0, payload, counter=9
    )


def test_sample_answered_k_and_applied_default_to_none_yet() -> None:
    """Added last with defaults, so positional constructions of the 11 older fields stay valid."""
    msg = Sample(1, 2, 0.0, 0.0, -1, -1, 0, 0, -1, Mode.HOLD, Source.NONE)
    assert (msg.answered_k, msg.applied) == (-1, ())
    assert Sample.__match_args__[-2:] == ("answered_k", "applied")
    payload = seal(msg, key_id=KEY_ID, counter=1, key=TAG_KEY, direction=UP)[HEADER_LEN:-TAG_LEN]
    assert payload[54:62] == b"\xff" * 8  # -1 as a big-endian i64, at payload offset 54
    assert payload[62:] == bytes(1 + 8 * APPLIED_HISTORY)  # no inputs applied, padding zero


def test_hello_policy_defaults_to_aligned() -> None:
    assert Hello(1, NetTuple("10.0.0.1", 1), 20_000, "v").policy is PolicyCode.ALIGNED


@pytest.mark.parametrize("msg_type", list(ALLOWED))
@pytest.mark.parametrize("direction", list(Direction))
def test_seal_enforces_the_direction_table(msg_type: type, direction: Direction) -> None:
    msg = next(m for m, _ in example_messages() if type(m) is msg_type)
    if direction in ALLOWED[msg_type]:
        seal(msg, key_id=KEY_ID, counter=1, key=TAG_KEY, direction=direction)
    else:
        with pytest.raises(ValueError, match="cannot travel"):
            seal(msg, key_id=KEY_ID, counter=1, key=TAG_KEY, direction=direction)


# --- authentication and header checks ------------------------------------------------


# RFC 4231 test cases 2 (a short key) and 6 (a key longer than the block, hashed first).
RFC_4231 = [
    (
        b"Jefe",
        b"what do ya want for nothing?",
        "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843",
    ),
    (
        b"\xaa" * 131,
        b"Test Using Larger Than Block-Size Key - Hash Key First",
        "60e431591ee0b67f0d8a26aacbf5b77f8e0bc6213728c5140546040f0ee37f54",
    ),
]


@pytest.mark.parametrize(("secret", "data", "hmac_sha256"), RFC_4231)
def test_tag_key_gives_the_rfc_4231_tags(secret: bytes, data: bytes, hmac_sha256: str) -> None:
    assert TagKey(secret).tag(data).hex() == hmac_sha256[: 2 * TAG_LEN]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200), st.lists(st.binary(max_size=MAX_DATAGRAM), min_size=1, max_size=4))
def test_tag_key_matches_hmac_for_any_key_and_message(secret: bytes, messages: list[bytes]) -> None:
    key = TagKey(secret)
    # Several messages on one key: tagging must leave the keyed states as they were.
    for data in messages:
        assert key.tag(data) == hmac.new(secret, data, "sha256").digest()[:TAG_LEN]


def test_tag_key_does_not_show_its_secret() -> None:
    secret = bytes(range(0x41, 0x61))
    assert secret.hex() not in repr(TagKey(secret)) and "ABC" not in repr(TagKey(secret))


@settings(max_examples=200, deadline=None)
@given(sealed(), st.binary(min_size=32, max_size=32))
def test_wrong_key_is_bad_tag(case: tuple[bytes, Packet, bytes], other: bytes) -> None:
    datagram, expected, key = case
    if other == key:
        other = bytes(b ^ 1 for b in key)
    assert open_datagram(datagram, keys({expected.key_id: other}), expected.direction) == Drop(
        DropReason.BAD_TAG, expected.key_id
    )


@settings(max_examples=200, deadline=None)
@given(sealed())
def test_other_key_id_is_unknown_key(case: tuple[bytes, Packet, bytes]) -> None:
    datagram, expected, key = case
    table = keys({(expected.key_id + 1) % 2**32: key})
    assert open_datagram(datagram, table, expected.direction) == Drop(
        DropReason.UNKNOWN_KEY, expected.key_id
    )


@settings(max_examples=200, deadline=None)
@given(sealed())
def test_wrong_expected_direction_is_bad_direction(case: tuple[bytes, Packet, bytes]) -> None:
    datagram, expected, key = case
    other = DOWN if expected.direction is UP else UP
    assert open_datagram(datagram, keys({expected.key_id: key}), other) == Drop(
        DropReason.BAD_DIRECTION, expected.key_id
    )


def test_reserved_byte_is_authenticated_but_not_interpreted() -> None:
    original = sign(MsgType.KEEPALIVE, UP, struct.pack("!Q", 5))
    signed = bytearray(original[:-TAG_LEN])
    signed[5] = 1
    old_tag = bytes(signed) + original[-TAG_LEN:]
    assert open_datagram(old_tag, keys(), UP) == Drop(DropReason.BAD_TAG, KEY_ID)
    new_tag = bytes(signed) + hmac.new(KEY, signed, "sha256").digest()[:TAG_LEN]
    assert open_datagram(new_tag, keys(), UP) == Packet(KEY_ID, 1, UP, Keepalive(5))


def test_reflected_keepalive_does_not_authenticate() -> None:
    """Rewriting the direction byte of an edge's keepalive does not make it the cloud's."""
    up = bytearray(seal(Keepalive(1), key_id=KEY_ID, counter=3, key=TAG_KEY, direction=UP))
    up[4] = DOWN
    assert open_datagram(bytes(up), keys(), DOWN) == Drop(DropReason.BAD_TAG, KEY_ID)


def flips(datagram: bytes) -> Iterator[tuple[int, bytes]]:
    for bit in range(8 * len(datagram)):
        mutated = bytearray(datagram)
        mutated[bit // 8] ^= 1 << (bit % 8)
        yield bit, bytes(mutated)


@pytest.mark.parametrize(("datagram", "direction"), example_datagrams(), ids=example_ids())
def test_every_single_bit_flip_is_dropped(datagram: bytes, direction: Direction) -> None:
    # Key id 6 is one bit away from 7: a flip there must fail the tag, not pass as node 6.
    table = keys({KEY_ID: KEY, KEY_ID ^ 1: OTHER_KEY})
    for bit, mutated in flips(datagram):
        result = open_datagram(mutated, table, direction)
        assert isinstance(result, Drop), f"bit {bit} flipped and still accepted: {result}"
        byte = bit // 8
        if byte in (5, *range(10, 18)) or byte >= HEADER_LEN:
            # Reserved, counter, payload and tag are covered by the tag alone.
            assert result.reason is DropReason.BAD_TAG, (bit, result)


@settings(max_examples=100, deadline=None)
@given(sealed(), st.data())
def test_bit_flips_of_random_messages_are_dropped(
    case: tuple[bytes, Packet, bytes], data: st.DataObject
) -> None:
    datagram, expected, key = case
    bits = data.draw(st.lists(st.integers(0, 8 * len(datagram) - 1), min_size=1, max_size=20))
    table = keys({expected.key_id: key})
    for bit in bits:
        mutated = bytearray(datagram)
        mutated[bit // 8] ^= 1 << (bit % 8)
        assert isinstance(open_datagram(bytes(mutated), table, expected.direction), Drop)


@pytest.mark.parametrize(("datagram", "direction"), example_datagrams(), ids=example_ids())
def test_truncation_at_every_length_is_dropped(datagram: bytes, direction: Direction) -> None:
    for n in range(len(datagram)):
        result = open_datagram(datagram[:n], keys(), direction)
        expected = DropReason.TRUNCATED if n < HEADER_LEN + TAG_LEN else DropReason.BAD_LENGTH
        assert isinstance(result, Drop) and result.reason is expected, (n, result)
        assert peek_key_id(datagram[:n]) == result


@pytest.mark.parametrize(("datagram", "direction"), example_datagrams(), ids=example_ids())
def test_trailing_bytes_are_bad_length(datagram: bytes, direction: Direction) -> None:
    for extra in (b"\x00", bytes(TAG_LEN)):
        result = open_datagram(datagram + extra, keys(), direction)
        assert isinstance(result, Drop)
        expected = DropReason.OVERSIZED if len(datagram + extra) > MAX_DATAGRAM else None
        assert result.reason is (expected or DropReason.BAD_LENGTH)


def test_oversized_is_dropped_before_anything_else() -> None:
    big = sign(MsgType.CONTROL, DOWN, bytes(CONTROL_HEAD_LEN + 8 * (MAX_HORIZON + 1)))
    assert len(big) == MAX_DATAGRAM + 8
    assert open_datagram(big, keys(), DOWN) == Drop(DropReason.OVERSIZED)
    assert open_datagram(bytes(MAX_DATAGRAM + 1), keys(), DOWN) == Drop(DropReason.OVERSIZED)
    assert peek_key_id(bytes(65_507)) == Drop(DropReason.OVERSIZED)


@pytest.mark.parametrize(
    ("offset", "value", "reason"),
    [
        (0, 0x58, DropReason.BAD_MAGIC),
        (2, VERSION - 1, DropReason.BAD_VERSION),
        (2, VERSION + 1, DropReason.BAD_VERSION),
        (2, 0, DropReason.BAD_VERSION),
        (3, 0, DropReason.BAD_TYPE),
        (3, 8, DropReason.BAD_TYPE),
        (4, 2, DropReason.BAD_DIRECTION),
        (4, UP, DropReason.BAD_DIRECTION),  # a CONTROL may not travel up
    ],
)
def test_header_checks(offset: int, value: int, reason: DropReason) -> None:
    datagram = bytearray(sign(MsgType.CONTROL, DOWN, bytes(CONTROL_HEAD_LEN + 8)))
    datagram[offset] = value
    key_id = None if reason is DropReason.BAD_MAGIC else KEY_ID
    assert open_datagram(bytes(datagram), keys(), DOWN) == Drop(reason, key_id)
    assert peek_key_id(bytes(datagram)) == Drop(reason, key_id)


@pytest.mark.parametrize(
    ("msg_type", "length"),
    [
        (MsgType.HELLO, 41),
        (MsgType.SAMPLE, 54),  # the layout before answered_k
        (MsgType.SAMPLE, 62),  # the layout before applied
        (MsgType.SAMPLE, 128),
        (MsgType.HELLO, 42),  # the layout before policy
        (MsgType.KEEPALIVE, 0),
        (MsgType.CONTROL, CONTROL_HEAD_LEN),  # N = 0
        (MsgType.CONTROL, CONTROL_HEAD_LEN + 7),  # not whole float64s
    ],
)
def test_payload_size_wrong_for_its_type_is_bad_length(msg_type: MsgType, length: int) -> None:
    direction = DOWN if msg_type is MsgType.CONTROL else UP
    assert open_datagram(sign(msg_type, direction, bytes(length)), keys(), direction) == Drop(
        DropReason.BAD_LENGTH, KEY_ID
    )


# --- authenticated but out of range ----------------------------------------------------

NAN, INF = float("nan"), float("inf")
PEER = NetTuple("10.0.0.1", 5000).pack()


def control_payload(
    values: tuple[float, ...],
    *,
    n: int | None = None,
    mode: int = 1,
    late: int = 0,
    ref: float = 0.2,
) -> bytes:
    head = struct.pack("!QQQQBBHd", 1, 2, 3, 4, mode, late, len(values) if n is None else n, ref)
    return head + struct.pack(f"!{len(values)}d", *values)


def sample_payload(
    u: float = 0.0,
    y: float = 0.0,
    mode: int = 1,
    source: int = 0,
    *,
    k: int = 1,
    answered: int = -1,
    applied: tuple[float, ...] = (),
    n_applied: int | None = None,
) -> bytes:
    n = len(applied) if n_applied is None else n_applied
    padded = (*applied, *[0.0] * (APPLIED_HISTORY - len(applied)))
    return struct.pack(
        "!QQddiiIiiBBqB8d", k, 2, u, y, -1, -1, 0, 0, -1, mode, source, answered, n, *padded
    )


def bind_payload(horizon: int = 10, period: int = 20_000, lam: float = 0.1) -> bytes:
    return struct.pack("!18sHHHId", PEER, 130, horizon, 100, period, lam)


def hello_payload(period: int = 20_000, name: bytes = b"x", policy: int = 0) -> bytes:
    return struct.pack("!I18sI16sB", 1, PEER, period, name, policy)


OOR, BAD_LENGTH = DropReason.OUT_OF_RANGE, DropReason.BAD_LENGTH
CRAFTED: dict[str, tuple[MsgType, bytes, DropReason]] = {
    "control-nan": (MsgType.CONTROL, control_payload((0.0, NAN)), OOR),
    "control-inf": (MsgType.CONTROL, control_payload((INF,)), OOR),
    "control-minus-inf": (MsgType.CONTROL, control_payload((1.0, -INF, 2.0)), OOR),
    "control-horizon-0": (MsgType.CONTROL, control_payload((1.0,), n=0), OOR),
    "control-horizon-above-max": (MsgType.CONTROL, control_payload((1.0,), n=MAX_HORIZON + 1), OOR),
    "control-horizon-65535": (MsgType.CONTROL, control_payload((1.0,), n=0xFFFF), OOR),
    "control-horizon-not-length": (MsgType.CONTROL, control_payload((1.0, 2.0), n=1), BAD_LENGTH),
    "control-mode": (MsgType.CONTROL, control_payload((1.0,), mode=5), OOR),
    "control-late": (MsgType.CONTROL, control_payload((1.0,), late=2), OOR),
    "sample-u-nan": (MsgType.SAMPLE, sample_payload(u=NAN), OOR),
    "sample-y-inf": (MsgType.SAMPLE, sample_payload(y=-INF), OOR),
    "sample-mode": (MsgType.SAMPLE, sample_payload(mode=5), OOR),
    "sample-source": (MsgType.SAMPLE, sample_payload(source=4), OOR),
    "sample-answered-k-minus-2": (MsgType.SAMPLE, sample_payload(answered=-2), OOR),
    "sample-answered-k-i64-min": (MsgType.SAMPLE, sample_payload(answered=-(2**63)), OOR),
    "sample-answered-k-above-k": (MsgType.SAMPLE, sample_payload(k=5, answered=6), OOR),
    "sample-answered-k-i64-max": (MsgType.SAMPLE, sample_payload(k=0, answered=I64_MAX), OOR),
    "sample-applied-count-9": (MsgType.SAMPLE, sample_payload(n_applied=9), OOR),
    "sample-applied-count-255": (MsgType.SAMPLE, sample_payload(n_applied=255), OOR),
    "sample-applied-nan": (MsgType.SAMPLE, sample_payload(applied=(0.1, NAN)), OOR),
    "sample-applied-inf": (MsgType.SAMPLE, sample_payload(applied=(INF,)), OOR),
    "bind-horizon-0": (MsgType.BIND_REPLY, bind_payload(horizon=0), OOR),
    "bind-horizon-above-max": (MsgType.BIND_REPLY, bind_payload(horizon=MAX_HORIZON + 1), OOR),
    "bind-period-0": (MsgType.BIND_REPLY, bind_payload(period=0), OOR),
    "bind-lambda-nan": (MsgType.BIND_REPLY, bind_payload(lam=NAN), OOR),
    "bind-lambda-negative": (MsgType.BIND_REPLY, bind_payload(lam=-1.0), OOR),
    "hello-period-0": (MsgType.HELLO, hello_payload(period=0), OOR),
    "hello-name-not-utf8": (MsgType.HELLO, hello_payload(name=b"\xff\xfe"), OOR),
    "hello-name-inner-nul": (MsgType.HELLO, hello_payload(name=b"a\x00b"), OOR),
    "hello-policy-3": (MsgType.HELLO, hello_payload(policy=3), OOR),
    "hello-policy-255": (MsgType.HELLO, hello_payload(policy=255), OOR),
    "reject-reason-0": (MsgType.REJECT, struct.pack("!H", 0), OOR),
    "reject-reason-6": (MsgType.REJECT, struct.pack("!H", 6), OOR),
    "reject-reason-999": (MsgType.REJECT, struct.pack("!H", 999), OOR),
}


@pytest.mark.parametrize(("msg_type", "payload", "reason"), CRAFTED.values(), ids=CRAFTED.keys())
def test_authenticated_but_out_of_range_is_dropped(
    msg_type: MsgType, payload: bytes, reason: DropReason
) -> None:
    direction = UP if msg_type in (MsgType.HELLO, MsgType.SAMPLE) else DOWN
    datagram = sign(msg_type, direction, payload)
    assert open_datagram(datagram, keys(), direction) == Drop(reason, KEY_ID)


def test_hand_signed_valid_payloads_are_accepted() -> None:
    """The crafting helpers are right: unaltered, they produce accepted packets."""
    for msg_type, direction, payload in [
        (MsgType.CONTROL, DOWN, control_payload((1.0, -2.0))),
        (MsgType.SAMPLE, UP, sample_payload()),
        (MsgType.SAMPLE, UP, sample_payload(k=0, answered=0)),
        (MsgType.SAMPLE, UP, sample_payload(k=5, answered=5)),
        (MsgType.SAMPLE, UP, sample_payload(k=2**64 - 1, answered=I64_MAX)),
        (MsgType.SAMPLE, UP, sample_payload(applied=(0.5,) * APPLIED_HISTORY)),
        (MsgType.SAMPLE, UP, sample_payload(applied=(0.5,), n_applied=0)),  # padding ignored
        (MsgType.HELLO, UP, hello_payload(policy=2)),
        (MsgType.REJECT, DOWN, struct.pack("!H", 5)),
        (MsgType.BIND_REPLY, DOWN, bind_payload()),
        (MsgType.HELLO, UP, hello_payload()),
    ]:
        assert isinstance(
            open_datagram(sign(msg_type, direction, payload), keys(), direction), Packet
        )


# --- encode side: our own bugs raise ---------------------------------------------------


def test_horizon_limit_is_140_and_the_largest_control_fits() -> None:
    assert MAX_HORIZON == (MAX_DATAGRAM - HEADER_LEN - CONTROL_HEAD_LEN - TAG_LEN) // 8 == 140
    largest = Control(0, 0, 0, 0, Mode.DDPC, False, 0.2, (1.0,) * MAX_HORIZON)
    assert len(seal(largest, key_id=1, counter=1, key=TAG_KEY, direction=DOWN)) <= MAX_DATAGRAM
    assert HEADER_LEN + CONTROL_HEAD_LEN + 8 * (MAX_HORIZON + 1) + TAG_LEN > MAX_DATAGRAM
    too_big = Control(0, 0, 0, 0, Mode.DDPC, False, 0.2, (1.0,) * (MAX_HORIZON + 1))
    with pytest.raises(ValueError, match=rf"1\.\.{MAX_HORIZON}\b"):
        seal(too_big, key_id=1, counter=1, key=TAG_KEY, direction=DOWN)


@pytest.mark.parametrize("horizon", [0, -1, MAX_HORIZON + 1, 1000])
def test_check_horizon_names_the_limit(horizon: int) -> None:
    with pytest.raises(ValueError, match=rf"N={horizon}\b.*1\.\.140\b.*1200"):
        check_horizon(horizon)


@pytest.mark.parametrize("horizon", [1, MAX_HORIZON])
def test_check_horizon_accepts_the_range(horizon: int) -> None:
    check_horizon(horizon)


CTRL = Control(1, 2, 3, 4, Mode.DDPC, False, 0.2, (1.0,))


@pytest.mark.parametrize(
    ("msg", "direction", "match"),
    [
        (Control(1, 2, 3, 4, Mode.DDPC, False, 0.2, (1.0, NAN)), DOWN, "finite"),
        (Control(1, 2, 3, 4, Mode.DDPC, False, 0.2, (INF,)), DOWN, "finite"),
        (Control(1, 2, 3, 4, Mode.DDPC, False, 0.2, ()), DOWN, "N=0"),
        (Control(-1, 2, 3, 4, Mode.DDPC, False, 0.2, (1.0,)), DOWN, "out of range"),
        (Sample(1, 2, NAN, 0.0, -1, -1, 0, 0, -1, Mode.HOLD, Source.NONE), UP, "finite"),
        (Sample(1, 2, 0.0, -INF, -1, -1, 0, 0, -1, Mode.HOLD, Source.NONE), UP, "finite"),
        (Sample(1, 2, 0.0, 0.0, 2**31, -1, 0, 0, -1, Mode.HOLD, Source.NONE), UP, "out of range"),
        (Sample(1, 2, 0.0, 0.0, -1, -1, 0, 0, -1, Mode.HOLD, Source.NONE, -2), UP, "answered_k"),
        (Sample(1, 2, 0.0, 0.0, -1, -1, 0, 0, -1, Mode.HOLD, Source.NONE, 2), UP, "answered_k"),
        (Sample(0, 2, 0.0, 0.0, -1, -1, 0, 0, -1, Mode.HOLD, Source.NONE, 1), UP, "answered_k"),
        (
            Sample(2**64 - 1, 0, 0.0, 0.0, -1, -1, 0, 0, -1, Mode.HOLD, Source.NONE, 2**63),
            UP,
            "out of range",
        ),
        (
            Sample(1, 2, 0.0, 0.0, -1, -1, 0, 0, -1, Mode.HOLD, Source.NONE, -1, (0.0,) * 9),
            UP,
            "applied",
        ),
        (
            Sample(1, 2, 0.0, 0.0, -1, -1, 0, 0, -1, Mode.HOLD, Source.NONE, -1, (NAN,)),
            UP,
            "applied",
        ),
        (BindReply(NetTuple("10.0.0.1", 1), 130, MAX_HORIZON + 1, 100, 20_000, 0.1), DOWN, "140"),
        (BindReply(NetTuple("10.0.0.1", 1), 130, 10, 100, 20_000, NAN), DOWN, "lambda"),
        (BindReply(NetTuple("10.0.0.1", 1), 130, 10, 100, 20_000, -0.5), DOWN, "lambda"),
        (BindReply(NetTuple("10.0.0.1", 1), 130, 10, 100, 0, 0.1), DOWN, "period"),
        (Hello(1, NetTuple("10.0.0.1", 1), 0, "v"), UP, "period"),
        (Hello(1, NetTuple("10.0.0.1", 1), 20_000, "x" * 17), UP, "16 bytes"),
        (Hello(1, NetTuple("10.0.0.1", 1), 20_000, "v\x00"), UP, "NUL"),
        (Hello(1, NetTuple("10.0.0.1", 70_000), 20_000, "v"), UP, "port"),
        (Hello(1, NetTuple("example.org", 1), 20_000, "v"), UP, "example.org"),
        (Goodbye(256), UP, "out of range"),
    ],
)
def test_encoding_an_invalid_message_raises_value_error(
    msg: Message, direction: Direction, match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        seal(msg, key_id=KEY_ID, counter=1, key=TAG_KEY, direction=direction)


@pytest.mark.parametrize(("key_id", "counter"), [(-1, 0), (2**32, 0), (0, -1), (0, 2**64)])
def test_header_fields_out_of_range_raise(key_id: int, counter: int) -> None:
    with pytest.raises(ValueError, match="key_id or counter"):
        seal(CTRL, key_id=key_id, counter=counter, key=TAG_KEY, direction=DOWN)


def test_sealing_a_non_message_is_a_type_error() -> None:
    with pytest.raises(TypeError, match="not a protocol message"):
        seal(object(), key_id=KEY_ID, counter=1, key=TAG_KEY, direction=UP)  # type: ignore[arg-type]


# --- fuzzing: every decoder returns a typed result and never raises ---------------------


def check_never_raises(datagram: bytes, table: Mapping[int, bytes]) -> Packet | Drop:
    """Feed one input to both decoders; return what open_datagram said for UP or DOWN."""
    peeked = peek_key_id(datagram)
    assert isinstance(peeked, Drop) or type(peeked) is int
    results = [open_datagram(datagram, table, d) for d in Direction]
    for result in results:
        assert isinstance(result, Packet | Drop)
    # The direction byte decides; at most one expectation can accept.
    accepted = [r for r in results if isinstance(r, Packet)]
    assert len(accepted) <= 1
    return accepted[0] if accepted else results[0]


FUZZ_KEYS = {KEY_ID: KEY, 0: OTHER_KEY}


@settings(max_examples=2000, deadline=None)
@given(st.binary(max_size=MAX_DATAGRAM + 100))
def test_fuzz_random_bytes(datagram: bytes) -> None:
    table = keys(FUZZ_KEYS)
    before = dict(table)
    assert isinstance(check_never_raises(datagram, table), Drop)
    assert dict(table) == before


@settings(max_examples=2000, deadline=None)
@given(
    st.builds(
        HEADER.pack,
        st.sampled_from([b"DP", b"DQ"]),
        st.sampled_from([VERSION, VERSION, VERSION, 0, VERSION - 1, VERSION + 1]),
        u8,
        u8,
        u8,
        st.sampled_from([KEY_ID, 0, 1]),
        u64,
        u16,
    ),
    st.binary(max_size=MAX_DATAGRAM),
)
def test_fuzz_plausible_header_random_rest(header: bytes, rest: bytes) -> None:
    table = keys(FUZZ_KEYS)
    before = dict(table)
    assert isinstance(check_never_raises(header + rest, table), Drop)
    assert dict(table) == before


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    """A valid datagram put through a few random edits."""
    datagram = bytearray(draw(sealed())[0])
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate", "extend"]))
        at = draw(st.integers(0, max(len(datagram) - 1, 0)))
        if op == "flip" and datagram:
            datagram[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and datagram:
            datagram[at] = draw(u8)
        elif op == "insert":
            datagram[at:at] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del datagram[at : at + draw(st.integers(1, 8))]
        elif op == "truncate":
            del datagram[at:]
        else:
            datagram += draw(st.binary(min_size=1, max_size=64))
    return bytes(datagram)


@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated())
def test_fuzz_mutated_valid_datagrams(datagram: bytes) -> None:
    # The keys of sealed() are random, so none of these can authenticate here.
    table = keys(FUZZ_KEYS)
    before = dict(table)
    assert isinstance(check_never_raises(datagram, table), Drop)
    assert dict(table) == before


@settings(max_examples=2000, deadline=None)
@given(
    msg_type=st.sampled_from(MsgType),
    direction=st.sampled_from(Direction),
    payload=st.one_of(
        st.binary(max_size=64),
        st.integers(0, MAX_HORIZON + 2).flatmap(
            lambda n: st.binary(
                min_size=CONTROL_HEAD_LEN + 8 * n, max_size=CONTROL_HEAD_LEN + 8 * n
            )
        ),
        st.sampled_from(sorted(set(PAYLOAD_LEN.values()))).flatmap(
            lambda n: st.binary(min_size=n, max_size=n)
        ),
    ),
)
def test_fuzz_authenticated_random_payloads(
    msg_type: MsgType, direction: Direction, payload: bytes
) -> None:
    """Past the tag, the payload decoders see arbitrary content: typed result, never a raise.

    Whatever is accepted is canonical: it re-encodes to the very same bytes, so no
    two different datagrams carry the same message.
    """
    table = keys(FUZZ_KEYS)
    before = dict(table)
    datagram = sign(msg_type, direction, payload)
    result = check_never_raises(datagram, table)
    if isinstance(result, Packet):
        assert result.counter == 1 and result.key_id == KEY_ID
        assert (
            seal(result.message, key_id=KEY_ID, counter=1, key=TAG_KEY, direction=direction)
            == datagram
        )
    assert dict(table) == before


def test_fuzz_seeded_cheap_mutations() -> None:
    """~100k deterministic mutations of valid datagrams: never raises, never forges."""
    rng = random.Random(20240613)
    bases = [d for d, _ in example_datagrams()]
    originals = set(bases)
    table = keys({KEY_ID: KEY, KEY_ID ^ 1: OTHER_KEY})
    before = dict(table)
    accepted = 0
    for _ in range(100_000):
        datagram = bytearray(rng.choice(bases))
        op = rng.randrange(6)
        at = rng.randrange(len(datagram))
        if op == 0:
            datagram[at] ^= 1 << rng.randrange(8)
        elif op == 1:
            datagram[at] = rng.randrange(256)
        elif op == 2:
            del datagram[at:]
        elif op == 3:
            datagram[at:at] = rng.randbytes(rng.randrange(1, 9))
        elif op == 4:
            del datagram[at : at + rng.randrange(1, 9)]
        else:  # splice: this header, another datagram's body
            datagram[HEADER_LEN:] = rng.choice(bases)[HEADER_LEN:]
        mutated_bytes = bytes(datagram)
        peeked = peek_key_id(mutated_bytes)
        assert isinstance(peeked, Drop) or type(peeked) is int
        for direction in Direction:
            result = open_datagram(mutated_bytes, table, direction)
            if isinstance(result, Packet):
                assert mutated_bytes in originals
                accepted += 1
            else:
                assert type(result) is Drop and isinstance(result.reason, DropReason)
    assert dict(table) == before
    # Some mutations are no-ops (a byte set to its own value, a splice with itself).
    assert 0 < accepted < 20_000


def test_open_datagram_is_stateless() -> None:
    """Same input, same output, whatever was decoded in between."""
    datagram, direction = example_datagrams()[2]
    first = open_datagram(datagram, keys(), direction)
    for other, d in example_datagrams():
        open_datagram(other, keys(), d)
        open_datagram(other[:-1], keys(), d)
    assert open_datagram(datagram, keys(), direction) == first
    assert isinstance(first, Packet)


# --- docs/protocol.md: the hex dumps and the minimal peer ------------------------------

_ENUMS: dict[str, Callable[[int], Any]] = {
    "type": MsgType,
    "direction": Direction,
    "mode": Mode,
    "source": Source,
}
_FIELDS: dict[int, tuple[tuple[str, str], ...]] = {
    MsgType.SAMPLE: (
        ("k", "Q"),
        ("t_send_ns", "Q"),
        ("u", "d"),
        ("y", "d"),
        ("delay_us", "i"),
        ("tau", "i"),
        ("losses", "I"),
        ("jitter_us", "i"),
        ("serial_rtt_us", "i"),
        ("mode", "B"),
        ("source", "B"),
        ("answered_k", "q"),
        ("applied_n", "B"),
        *((f"applied[{i}]", "d") for i in range(APPLIED_HISTORY)),
    ),
    MsgType.CONTROL: (
        ("k", "Q"),
        ("t_edge_send_ns", "Q"),
        ("t_cloud_recv_ns", "Q"),
        ("t_cloud_send_ns", "Q"),
        ("mode", "B"),
        ("late", "B"),
        ("horizon", "H"),
        ("reference", "d"),
    ),
}
_HEADER_FIELDS = (
    ("magic", "2s"),
    ("version", "B"),
    ("type", "B"),
    ("direction", "B"),
    ("reserved", "B"),
    ("key_id", "I"),
    ("counter", "Q"),
    ("length", "H"),
)


def render_dump(datagram: bytes) -> str:
    """Annotated hex dump, one field a line, values read back from the bytes."""
    msg_type = datagram[3]
    fields = [(name, code, "") for name, code in (*_HEADER_FIELDS, *_FIELDS[msg_type])]
    if msg_type == MsgType.CONTROL:
        (n,) = struct.unpack_from("!H", datagram, HEADER_LEN + CONTROL_HEAD_LEN - 10)
        fields += [(f"u_f[{i}]", "d", f"  for tick k+{1 + i}") for i in range(n)]
    lines = ["offset  bytes                    field = value"]
    offset = 0
    for name, code, note in fields:
        size = struct.calcsize("!" + code)
        (value,) = struct.unpack_from("!" + code, datagram, offset)
        shown = value.decode() if isinstance(value, bytes) else repr(value)
        if name in _ENUMS:
            shown += f" ({_ENUMS[name](value).name})"
        raw = datagram[offset : offset + size].hex(" ")
        lines.append(f"{offset:6d}  {raw:<23}  {name} = {shown}{note}")
        offset += size
    tag = datagram[offset:]
    assert len(tag) == TAG_LEN
    covered = f"HMAC-SHA256(key, bytes 0..{offset - 1})"
    lines.append(f"{offset:6d}  {tag[:8].hex(' '):<23}  tag = {covered}")
    lines.append(f"{offset + 8:6d}  {tag[8:].hex(' '):<23}        first 16 bytes")
    return "\n".join(lines)


def doc_block(marker: str) -> str:
    """The fenced block that follows ``<!-- marker -->`` in docs/protocol.md."""
    text = DOC.read_text(encoding="utf-8")
    found = re.search(rf"<!-- {re.escape(marker)} -->\n```[a-z]*\n(.*?)\n```", text, re.DOTALL)
    assert found is not None, f"docs/protocol.md has no block marked {marker!r}"
    return found.group(1)


def doc_inputs() -> dict[str, Any]:
    namespace: dict[str, Any] = {}
    exec(doc_block("dump-inputs"), namespace)
    return namespace


def test_doc_hex_dumps_match_the_code() -> None:
    inputs = doc_inputs()
    for name, direction in (("sample", UP), ("control", DOWN)):
        datagram = inputs[name]
        assert isinstance(open_datagram(datagram, keys({KEY_ID: inputs["KEY"]}), direction), Packet)
        assert doc_block(f"dump:{name}") == render_dump(datagram), (
            f"docs/protocol.md dump:{name} is stale; regenerate: python tests/test_protocol.py"
        )


@functools.cache
def doc_peer() -> dict[str, Any]:
    source = doc_block("peer-example")
    tree = ast.parse(source)
    assert not any(isinstance(node, ast.ImportFrom) for node in ast.walk(tree))
    imported = {
        a.name for node in ast.walk(tree) if isinstance(node, ast.Import) for a in node.names
    }
    assert imported <= {"hmac", "struct"}, imported
    assert len(source.splitlines()) <= 35
    namespace: dict[str, Any] = {}
    exec(source, namespace)
    return namespace


def test_doc_peer_interoperates_with_the_codec() -> None:
    peer = doc_peer()
    up = peer["seal_sample"](KEY, KEY_ID, 17, 1000, 5 * 10**9, 0.25, 0.1875)
    opened = open_datagram(up, keys(), UP)
    assert opened == Packet(
        KEY_ID,
        17,
        UP,
        Sample(1000, 5 * 10**9, 0.25, 0.1875, -1, -1, 0, 0, -1, Mode.HOLD, Source.NONE),
    )
    msg = Control(1000, 5 * 10**9, 6, 7, Mode.DDPC, True, 0.2, (0.5, -0.25, 1.0))
    down = seal(msg, key_id=KEY_ID, counter=18, key=TAG_KEY, direction=DOWN)
    assert peer["open_control"](KEY, KEY_ID, down) == (18, 1000, 0.2, (0.5, -0.25, 1.0))
    assert peer["open_control"](OTHER_KEY, KEY_ID, down) is None
    assert peer["open_control"](KEY, KEY_ID + 1, down) is None
    assert peer["open_control"](KEY, KEY_ID, down[:-1]) is None


@st.composite
def signed_controls(draw: st.DrawFn) -> bytes:
    """Authenticated CONTROL-typed datagrams with arbitrary head fields and values."""
    values = draw(st.lists(st.floats() | st.sampled_from([NAN, INF]), max_size=MAX_HORIZON + 1))
    horizon = draw(st.just(len(values)) | u16)  # usually right, sometimes not
    reference = draw(st.floats() | st.sampled_from([NAN, INF]))
    head = struct.pack(
        "!QQQQBBHd", *draw(st.tuples(u64, u64, u64, u64, u8, u8)), horizon, reference
    )
    direction = draw(st.sampled_from(Direction))
    return sign(MsgType.CONTROL, direction, head + struct.pack(f"!{len(values)}d", *values))


@settings(max_examples=500, deadline=None)
@given(signed_controls())
def test_doc_peer_accepts_exactly_what_the_codec_accepts(datagram: bytes) -> None:
    codec = open_datagram(datagram, keys(), DOWN)
    peer = doc_peer()["open_control"](KEY, KEY_ID, datagram)
    if isinstance(codec, Packet):
        assert isinstance(codec.message, Control)
        message = codec.message
        assert peer == (codec.counter, message.k, message.reference, message.values)
    else:
        assert peer is None, codec


TYPE_NAMES: dict[str, type] = {
    "HELLO": Hello,
    "BIND_REPLY": BindReply,
    "SAMPLE": Sample,
    "CONTROL": Control,
    "KEEPALIVE": Keepalive,
    "GOODBYE": Goodbye,
    "REJECT": Reject,
}


def test_doc_type_table_matches_the_code() -> None:
    """Section 4's table: type byte, directions and payload length of every message."""
    rows = re.findall(
        r"^\| (\d) +\| ([A-Z_]+) +\| (UP|DOWN|UP or DOWN)(?: only)? +\| ([^|]+?) +\|",
        DOC.read_text(encoding="utf-8"),
        re.MULTILINE,
    )
    assert sorted(name for _, name, _, _ in rows) == sorted(TYPE_NAMES)
    for value, name, way, size in rows:
        cls = TYPE_NAMES[name]
        assert MsgType[name] == int(value)
        assert frozenset(Direction[w] for w in way.split(" or ")) == ALLOWED[cls]
        expected = f"44 + 8·N, N = 1..{MAX_HORIZON}" if cls is Control else str(PAYLOAD_LEN[cls])
        assert size == expected
    # The messages really use those type bytes.
    for msg, direction in example_messages():
        datagram = seal(msg, key_id=KEY_ID, counter=1, key=TAG_KEY, direction=direction)
        assert MsgType(datagram[3]).name in TYPE_NAMES
        assert TYPE_NAMES[MsgType(datagram[3]).name] is type(msg)


def test_doc_states_the_numbers() -> None:
    text = DOC.read_text(encoding="utf-8")
    for fact in (f"MAX_HORIZON = {MAX_HORIZON}", f"{MAX_DATAGRAM} bytes", "k+1+i"):
        assert fact in text, fact


if __name__ == "__main__":
    for name, datagram in sorted(doc_inputs().items()):
        if name in ("sample", "control"):
            print(f"<!-- dump:{name} -->\n```text\n{render_dump(datagram)}\n```\n")
