"""Wire protocol between edge daemons and the cloud pool (sans-I/O).

Every datagram is::

    header (20 bytes) | payload (type-specific, fixed layout) | tag (16 bytes)

all integers big-endian. The tag is the first 16 bytes of
HMAC-SHA256(key, header || payload), compared with :func:`hmac.compare_digest`.
``docs/protocol.md`` documents every byte. Keys travel as :class:`TagKey`, keyed
once per secret.

Decoding never raises: :func:`open_datagram` returns either a :class:`Packet`
or a :class:`Drop` carrying a :class:`DropReason`. Encoding a message that
violates the protocol (NaN, a horizon that does not fit) is a bug on our side
and raises :class:`ValueError`.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import ipaddress
import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

MAGIC = b"DP"
#: Bumped with every layout change, so that an older peer is dropped as BAD_VERSION
#: rather than misread (2: CONTROL carries the reference; 3: a SAMPLE's mode may be
#: GUARD, HELLO carries the edge's compensator policy, SAMPLE the inputs applied before
#: u(k); see ``docs/protocol.md``).
VERSION = 3
#: Inputs applied before u(k) that a SAMPLE carries (u(k-1) .. u(k-APPLIED_HISTORY)): the
#: cloud fills lost samples with them, so a gap of up to this many samples is filled exactly.
APPLIED_HISTORY = 8
#: No datagram is larger than this (keeps clear of IPv6's 1280-byte minimum MTU).
MAX_DATAGRAM = 1200
TAG_LEN = 16

_HEADER = struct.Struct("!2sBBBBIQH")
HEADER_LEN = _HEADER.size  # 20


class MsgType(enum.IntEnum):
    """Message type byte."""

    HELLO = 1
    BIND_REPLY = 2
    SAMPLE = 3
    CONTROL = 4
    KEEPALIVE = 5
    GOODBYE = 6
    REJECT = 7


class Direction(enum.IntEnum):
    """Which way a packet travels; authenticated, so a packet cannot be reflected."""

    UP = 0  # edge -> cloud
    DOWN = 1  # cloud -> edge


class Mode(enum.IntEnum):
    """Who is in control of a plant."""

    PID = 0  # cloud bootstrap PID (collecting the first 2N+j samples)
    DDPC = 1  # cloud data-driven predictive control
    FALLBACK = 2  # the edge's local safe controller
    HOLD = 3  # nothing yet: the edge holds the safe command
    GUARD = 4  # the edge's safety guard overrode the cloud: its local PID holds the plant


class Source(enum.IntEnum):
    """Where the edge's applied input came from at a tick."""

    FRESH = 0  # element of a sequence that arrived since the last tick
    CONTINUED = 1  # walking along the newest sequence through losses
    EXHAUSTED = 2  # past the end of the newest sequence
    NONE = 3  # no sequence applied (fallback or hold)


class RejectReason(enum.IntEnum):
    """Why the cloud refuses an authenticated HELLO or sample."""

    UNKNOWN_NODE = 1
    BAD_PARAMS = 2
    DRAINING = 3
    OVERLOADED = 4
    #: The node is configured delay-aware at the pool but its edge's compensator is not
    #: ALIGNED: the committed rows would not be the inputs the edge applies.
    POLICY_MISMATCH = 5


class PolicyCode(enum.IntEnum):
    """The edge's compensator policy as a HELLO carries it (``common.compensator``)."""

    ALIGNED = 0
    PAPER = 1
    OFF = 2


class DropReason(enum.Enum):
    """Why an incoming datagram was dropped (each one is counted)."""

    TRUNCATED = "truncated"
    OVERSIZED = "oversized"
    BAD_MAGIC = "bad_magic"
    BAD_VERSION = "bad_version"
    BAD_TYPE = "bad_type"
    BAD_DIRECTION = "bad_direction"
    BAD_LENGTH = "bad_length"
    UNKNOWN_KEY = "unknown_key"
    BAD_TAG = "bad_tag"
    OUT_OF_RANGE = "out_of_range"
    REPLAYED = "replayed"
    STALE = "stale"
    UNBOUND = "unbound"
    WRONG_PEER = "wrong_peer"
    RATE_LIMITED = "rate_limited"


@dataclass(frozen=True, slots=True)
class NetTuple:
    """A network tuple (host, port), as the paper defines it."""

    host: str
    port: int

    def __str__(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"

    def pack(self) -> bytes:
        """18 bytes: the address as IPv6 (IPv4-mapped for IPv4), then the port."""
        addr = ipaddress.ip_address(self.host)
        if isinstance(addr, ipaddress.IPv4Address):
            addr = ipaddress.IPv6Address(b"\x00" * 10 + b"\xff\xff" + addr.packed)
        if not 0 <= self.port <= 0xFFFF:
            raise ValueError(f"port {self.port} out of range 0..65535")
        return addr.packed + struct.pack("!H", self.port)

    @classmethod
    def unpack(cls, raw: bytes) -> NetTuple:
        addr = ipaddress.IPv6Address(raw[:16])
        mapped = addr.ipv4_mapped
        host = str(mapped) if mapped is not None else str(addr)
        (port,) = struct.unpack("!H", raw[16:18])
        return cls(host, port)


# --- messages -----------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Hello:
    """Bind request from the edge (Algorithm 3, step 1)."""

    node_id: int
    internal: NetTuple  # the edge's own (pre-NAT) tuple
    sample_period_us: int
    software: str  # at most 16 bytes of UTF-8
    #: Which element of a sequence the edge applies (the cloud refuses delay-aware DDPC
    #: unless it is ALIGNED).
    policy: PolicyCode = PolicyCode.ALIGNED


@dataclass(frozen=True, slots=True)
class BindReply:
    """Bind acknowledgement: the mapped tuple the cloud observed, as STUN does."""

    mapped: NetTuple
    lifetime_s: int
    horizon: int  # N
    columns: int  # j
    sample_period_us: int
    lam: float


@dataclass(frozen=True, slots=True)
class Sample:
    """Uplink sample of tick k, with the edge's own figures for telemetry."""

    k: int
    t_send_ns: int  # edge monotonic clock
    u: float  # input applied at tick k
    y: float  # output measured at tick k, before u(k) acted
    delay_us: int  # last measured total delay, -1 if none yet
    tau: int  # element index applied at tick k, -1 if none
    losses: int  # cumulative ticks without a fresh sequence
    jitter_us: int  # this tick's lateness against its deadline
    serial_rtt_us: int  # last drive round trip, -1 if none
    mode: Mode
    source: Source
    #: Index k of the sample whose CONTROL reply ``delay_us`` was measured on,
    #: -1 if none yet (then 0 <= answered_k <= k): with that sample's
    #: ``t_send_ns`` and the cloud stamps of that CONTROL it gives all four stamps.
    answered_k: int = -1
    #: Inputs applied before this tick, newest first: ``applied[i]`` is u(k-1-i); at most
    #: :data:`APPLIED_HISTORY`, fewer at the start (ticks before the first are not sent).
    applied: tuple[float, ...] = ()


@dataclass(frozen=True, slots=True)
class Control:
    """Downlink control sequence u_f for ticks k0 .. k0+N-1 where k0 = k + 1."""

    k: int  # echo of the sample index this answers
    t_edge_send_ns: int  # echo of Sample.t_send_ns
    t_cloud_recv_ns: int  # cloud clock
    t_cloud_send_ns: int  # cloud clock
    mode: Mode
    late: bool  # computed after it could still be applied in full
    #: The cloud's reference for the node when it computed this sequence; the edge's
    #: fallback controller holds the newest one received (an operator may change it).
    reference: float
    values: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class Keepalive:
    t_send_ns: int


@dataclass(frozen=True, slots=True)
class Goodbye:
    reason: int = 0


@dataclass(frozen=True, slots=True)
class Reject:
    reason: RejectReason


Message = Hello | BindReply | Sample | Control | Keepalive | Goodbye | Reject


@dataclass(frozen=True, slots=True)
class Packet:
    """An authenticated, well-formed datagram."""

    key_id: int
    counter: int
    direction: Direction
    message: Message


@dataclass(frozen=True, slots=True)
class Drop:
    """A datagram that was refused; ``key_id`` is set once the header parsed."""

    reason: DropReason
    key_id: int | None = None


# --- payload layouts ------------------------------------------------------------

_HELLO = struct.Struct("!I18sI16sB")
_BIND_REPLY = struct.Struct("!18sHHHId")
_SAMPLE = struct.Struct(f"!QQddiiIiiBBqB{APPLIED_HISTORY}d")
_NO_APPLIED = (0.0,) * APPLIED_HISTORY
_CONTROL_HEAD = struct.Struct("!QQQQBBHd")
_KEEPALIVE = struct.Struct("!Q")
_GOODBYE = struct.Struct("!B")
_REJECT = struct.Struct("!H")

#: Largest horizon N whose control datagram fits in :data:`MAX_DATAGRAM`.
MAX_HORIZON = (MAX_DATAGRAM - HEADER_LEN - _CONTROL_HEAD.size - TAG_LEN) // 8

_TYPE_OF: dict[type, MsgType] = {
    Hello: MsgType.HELLO,
    BindReply: MsgType.BIND_REPLY,
    Sample: MsgType.SAMPLE,
    Control: MsgType.CONTROL,
    Keepalive: MsgType.KEEPALIVE,
    Goodbye: MsgType.GOODBYE,
    Reject: MsgType.REJECT,
}
# Which directions each type may travel.
_ALLOWED: dict[MsgType, frozenset[Direction]] = {
    MsgType.HELLO: frozenset({Direction.UP}),
    MsgType.BIND_REPLY: frozenset({Direction.DOWN}),
    MsgType.SAMPLE: frozenset({Direction.UP}),
    MsgType.CONTROL: frozenset({Direction.DOWN}),
    MsgType.KEEPALIVE: frozenset({Direction.UP, Direction.DOWN}),
    MsgType.GOODBYE: frozenset({Direction.UP, Direction.DOWN}),
    MsgType.REJECT: frozenset({Direction.DOWN}),
}

# Plain-int lookups for the decoder's hot path: an enum call costs more than the
# rest of a sample's parsing.
_MSG_TYPES: dict[int, MsgType] = {int(t): t for t in MsgType}
_DIRECTIONS: dict[int, Direction] = {int(d): d for d in Direction}
_MODES: dict[int, Mode] = {int(m): m for m in Mode}
_SOURCES: dict[int, Source] = {int(s): s for s in Source}
_REJECT_REASONS: dict[int, RejectReason] = {int(r): r for r in RejectReason}
_POLICIES: dict[int, PolicyCode] = {int(p): p for p in PolicyCode}
_ALLOWED_INT: dict[int, frozenset[int]] = {
    int(t): frozenset(int(d) for d in ds) for t, ds in _ALLOWED.items()
}
_FIXED_LEN: dict[int, int] = {
    MsgType.HELLO: _HELLO.size,
    MsgType.BIND_REPLY: _BIND_REPLY.size,
    MsgType.SAMPLE: _SAMPLE.size,
    MsgType.KEEPALIVE: _KEEPALIVE.size,
    MsgType.GOODBYE: _GOODBYE.size,
    MsgType.REJECT: _REJECT.size,
}

_CONTROL_TYPE = int(MsgType.CONTROL)

_U32 = 0xFFFF_FFFF
_U64 = 0xFFFF_FFFF_FFFF_FFFF


class _BadPayload(Exception):
    """Internal: a payload that parsed structurally but holds bad values."""

    def __init__(self, reason: DropReason) -> None:
        super().__init__(reason.value)
        self.reason = reason


def check_horizon(horizon: int) -> None:
    """Refuse a horizon whose control datagram would not fit.

    Raises
    ------
    ValueError
        If ``horizon`` is outside ``1 .. MAX_HORIZON``.
    """
    if not 1 <= horizon <= MAX_HORIZON:
        raise ValueError(
            f"horizon N={horizon} does not fit one datagram: allowed 1..{MAX_HORIZON} "
            f"({MAX_DATAGRAM}-byte limit, 8 bytes per element)"
        )


def _finite(values: Iterable[float]) -> bool:
    # map over the C function: no generator frame per value (this runs twice per datagram).
    return all(map(math.isfinite, values))


def _answered_k_ok(k: int, answered_k: int) -> bool:
    """A SAMPLE's ``answered_k``: -1 (no reply measured yet) or an index 0..k."""
    return answered_k == -1 or 0 <= answered_k <= k


def _encode_payload(msg: Message) -> bytes:
    # The two per-tick types first: each case is an isinstance test.
    match msg:
        case Sample():
            if not (math.isfinite(msg.u) and math.isfinite(msg.y)):
                raise ValueError("u and y must be finite")
            if not _answered_k_ok(msg.k, msg.answered_k):
                raise ValueError(f"answered_k={msg.answered_k} must be -1 or 0..k (k={msg.k})")
            applied = msg.applied
            n_applied = len(applied)
            if n_applied > APPLIED_HISTORY or not _finite(applied):
                raise ValueError(f"applied: at most {APPLIED_HISTORY} finite inputs, got {applied}")
            return _SAMPLE.pack(
                msg.k,
                msg.t_send_ns,
                msg.u,
                msg.y,
                msg.delay_us,
                msg.tau,
                msg.losses,
                msg.jitter_us,
                msg.serial_rtt_us,
                msg.mode,
                msg.source,
                msg.answered_k,
                n_applied,
                *applied,
                *_NO_APPLIED[n_applied:],
            )
        case Control():
            check_horizon(len(msg.values))
            if not (math.isfinite(msg.reference) and _finite(msg.values)):
                raise ValueError("control values and reference must be finite")
            head = _CONTROL_HEAD.pack(
                msg.k,
                msg.t_edge_send_ns,
                msg.t_cloud_recv_ns,
                msg.t_cloud_send_ns,
                msg.mode,
                int(msg.late),
                len(msg.values),
                msg.reference,
            )
            return head + struct.pack(f"!{len(msg.values)}d", *msg.values)
        case Hello():
            software = msg.software.encode()
            # NUL is the padding: a name holding one would not come back intact.
            if len(software) > 16 or b"\x00" in software:
                raise ValueError("software version must be at most 16 bytes of UTF-8, no NUL")
            if msg.sample_period_us == 0:
                raise ValueError("sample period must be positive")
            return _HELLO.pack(
                msg.node_id, msg.internal.pack(), msg.sample_period_us, software, msg.policy
            )
        case BindReply():
            check_horizon(msg.horizon)
            if not (math.isfinite(msg.lam) and msg.lam >= 0):
                raise ValueError("lambda must be finite and non-negative")
            if msg.sample_period_us == 0:
                raise ValueError("sample period must be positive")
            return _BIND_REPLY.pack(
                msg.mapped.pack(),
                msg.lifetime_s,
                msg.horizon,
                msg.columns,
                msg.sample_period_us,
                msg.lam,
            )
        case Keepalive():
            return _KEEPALIVE.pack(msg.t_send_ns)
        case Goodbye():
            return _GOODBYE.pack(msg.reason)
        case Reject():
            return _REJECT.pack(msg.reason)
    raise TypeError(f"not a protocol message: {msg!r}")


def _decode_payload(msg_type: int, payload: bytes) -> Message:
    """Decode a payload whose length was already checked by the caller."""
    # The two per-tick types first: the rest is rare.
    if msg_type == MsgType.SAMPLE:
        fields = _SAMPLE.unpack(payload)
        k, t_send, u, y, delay, tau, losses, jitter, rtt, mode, source, answered, n = fields[:13]
        mode_m = _MODES.get(mode)
        source_m = _SOURCES.get(source)
        if mode_m is None or source_m is None or not (math.isfinite(u) and math.isfinite(y)):
            raise _BadPayload(DropReason.OUT_OF_RANGE)
        if not _answered_k_ok(k, answered) or n > APPLIED_HISTORY:
            raise _BadPayload(DropReason.OUT_OF_RANGE)
        applied = fields[13 : 13 + n]
        if not _finite(applied):
            raise _BadPayload(DropReason.OUT_OF_RANGE)
        return Sample(
            k, t_send, u, y, delay, tau, losses, jitter, rtt, mode_m, source_m, answered, applied
        )
    if msg_type == MsgType.CONTROL:
        k, t_send, t_recv, t_out, mode, late, horizon, ref = _CONTROL_HEAD.unpack_from(payload)
        mode_m = _MODES.get(mode)
        if not 1 <= horizon <= MAX_HORIZON or late > 1 or mode_m is None or not math.isfinite(ref):
            raise _BadPayload(DropReason.OUT_OF_RANGE)
        if len(payload) != _CONTROL_HEAD.size + 8 * horizon:
            raise _BadPayload(DropReason.BAD_LENGTH)
        values = struct.unpack_from(f"!{horizon}d", payload, _CONTROL_HEAD.size)
        if not _finite(values):
            raise _BadPayload(DropReason.OUT_OF_RANGE)
        return Control(k, t_send, t_recv, t_out, mode_m, bool(late), ref, values)
    if msg_type == MsgType.HELLO:
        node_id, internal, period, software, policy = _HELLO.unpack(payload)
        policy_m = _POLICIES.get(policy)
        if period == 0 or policy_m is None:
            raise _BadPayload(DropReason.OUT_OF_RANGE)
        raw_name = software.rstrip(b"\x00")
        if b"\x00" in raw_name:
            raise _BadPayload(DropReason.OUT_OF_RANGE)
        try:
            name = raw_name.decode()
        except UnicodeDecodeError:
            raise _BadPayload(DropReason.OUT_OF_RANGE) from None
        return Hello(node_id, NetTuple.unpack(internal), period, name, policy_m)
    if msg_type == MsgType.BIND_REPLY:
        mapped, lifetime, horizon, columns, period, lam = _BIND_REPLY.unpack(payload)
        if not (math.isfinite(lam) and lam >= 0 and 1 <= horizon <= MAX_HORIZON and period > 0):
            raise _BadPayload(DropReason.OUT_OF_RANGE)
        return BindReply(NetTuple.unpack(mapped), lifetime, horizon, columns, period, lam)
    if msg_type == MsgType.KEEPALIVE:
        return Keepalive(*_KEEPALIVE.unpack(payload))
    if msg_type == MsgType.GOODBYE:
        return Goodbye(*_GOODBYE.unpack(payload))
    (reason,) = _REJECT.unpack(payload)
    reason_m = _REJECT_REASONS.get(reason)
    if reason_m is None:
        raise _BadPayload(DropReason.OUT_OF_RANGE)
    return Reject(reason_m)


#: SHA-256's block size, to which RFC 2104 pads the key.
_SHA256_BLOCK = 64
_IPAD = bytes(b ^ 0x36 for b in range(256))
_OPAD = bytes(b ^ 0x5C for b in range(256))


class TagKey:
    """A per-node secret, keyed for HMAC-SHA256 (RFC 2104) once: make one per secret.

    The inner and outer hash states absorb the padded key here; each :meth:`tag`
    copies them, so a datagram costs four hash calls and no key setup (a fresh
    :func:`hmac.digest` pads the key and, without OpenSSL, builds the HMAC in
    Python every time). Works on hashlib's SHA-256 whichever backs it, OpenSSL or
    the interpreter's own. The secret is not kept, and ``repr`` shows none of it.

    Parameters
    ----------
    secret
        The key, any length (longer than 64 bytes is hashed first, as RFC 2104 says).
    """

    __slots__ = ("_inner", "_outer")

    def __init__(self, secret: bytes) -> None:
        if len(secret) > _SHA256_BLOCK:
            secret = hashlib.sha256(secret).digest()
        padded = secret.ljust(_SHA256_BLOCK, b"\x00")
        self._inner = hashlib.sha256(padded.translate(_IPAD))
        self._outer = hashlib.sha256(padded.translate(_OPAD))

    def tag(self, signed: bytes) -> bytes:
        """The first :data:`TAG_LEN` bytes of HMAC-SHA256(secret, ``signed``)."""
        inner = self._inner.copy()
        inner.update(signed)
        outer = self._outer.copy()
        outer.update(inner.digest())
        return outer.digest()[:TAG_LEN]


def seal(msg: Message, *, key_id: int, counter: int, key: TagKey, direction: Direction) -> bytes:
    """Encode and authenticate one message.

    Parameters
    ----------
    msg
        The message.
    key_id
        Identifies the per-node key (32-bit).
    counter
        This direction's packet counter (64-bit, strictly increasing per sender).
    key
        The per-node secret, keyed.
    direction
        Which way the packet travels; must be allowed for the message type.

    Returns
    -------
    bytes
        The datagram, at most :data:`MAX_DATAGRAM` bytes.

    Raises
    ------
    ValueError
        If the message or a header field violates the protocol (NaN or Inf, a
        horizon outside ``1 .. MAX_HORIZON``, a field outside its wire range, a
        direction the type may not travel).
    TypeError
        If ``msg`` is not a protocol message.
    """
    msg_type = _TYPE_OF.get(type(msg))
    if msg_type is None:
        raise TypeError(f"not a protocol message: {msg!r}")
    if direction not in _ALLOWED[msg_type]:
        raise ValueError(f"{msg_type.name} cannot travel {direction.name}")
    if not (0 <= key_id <= _U32 and 0 <= counter <= _U64):
        raise ValueError("key_id or counter out of range")
    try:
        payload = _encode_payload(msg)
    except struct.error as exc:
        # A field outside its wire range (e.g. a negative k) is our bug: one error type.
        raise ValueError(f"{msg_type.name} field out of range: {exc}") from exc
    header = _HEADER.pack(MAGIC, VERSION, msg_type, direction, 0, key_id, counter, len(payload))
    signed = header + payload
    return signed + key.tag(signed)


def _check_header(datagram: bytes) -> tuple[int, int, int, int, int] | Drop:
    """Structure checks without crypto: (type, direction, key id, counter, length) or a Drop."""
    size = len(datagram)
    if size > MAX_DATAGRAM:
        return Drop(DropReason.OVERSIZED)
    if size < HEADER_LEN + TAG_LEN:
        return Drop(DropReason.TRUNCATED)
    magic, version, msg_type, direction, _reserved, key_id, counter, length = _HEADER.unpack_from(
        datagram
    )
    if magic != MAGIC:
        return Drop(DropReason.BAD_MAGIC)
    if version != VERSION:
        return Drop(DropReason.BAD_VERSION, key_id)
    allowed = _ALLOWED_INT.get(msg_type)
    if allowed is None:
        return Drop(DropReason.BAD_TYPE, key_id)
    if direction not in allowed:
        return Drop(DropReason.BAD_DIRECTION, key_id)
    if HEADER_LEN + length + TAG_LEN != size:
        return Drop(DropReason.BAD_LENGTH, key_id)
    if msg_type == _CONTROL_TYPE:
        values_len = length - _CONTROL_HEAD.size
        if values_len < 8 or values_len % 8:
            return Drop(DropReason.BAD_LENGTH, key_id)
    elif length != _FIXED_LEN[msg_type]:
        return Drop(DropReason.BAD_LENGTH, key_id)
    return msg_type, direction, key_id, counter, length


def peek_key_id(datagram: bytes) -> int | Drop:
    """Check a datagram's structure (no auth) and return its key id.

    This is the cheap part done before any HMAC, so that garbage is dropped
    without cost and the caller can rate-limit before authenticating.
    """
    checked = _check_header(datagram)
    return checked if isinstance(checked, Drop) else checked[2]


def peek_header(datagram: bytes) -> tuple[int, int, int, int] | Drop:
    """Check a datagram's structure (no auth): its (type, direction, key id, counter).

    The cheap part done before any HMAC, so that a receiver can drop garbage,
    replays and (for a CONTROL) answers to no sample of its own for free.
    """
    checked = _check_header(datagram)
    return checked if isinstance(checked, Drop) else checked[:4]


def peek_control_echo(datagram: bytes) -> tuple[int, int]:
    """The echoed ``(k, t_edge_send_ns)`` of a CONTROL, unauthenticated.

    Call only on a datagram :func:`peek_header` found to be a CONTROL.
    """
    k, t_send = _CONTROL_ECHO.unpack_from(datagram, HEADER_LEN)
    return k, t_send


_CONTROL_ECHO = struct.Struct("!QQ")  # the first two fields of _CONTROL_HEAD


def open_datagram(datagram: bytes, keys: Mapping[int, TagKey], expect: Direction) -> Packet | Drop:
    """Parse and authenticate a datagram. Never raises.

    Parameters
    ----------
    datagram
        Raw bytes as received.
    keys
        Key id to keyed secret.
    expect
        The direction this receiver accepts (edges accept DOWN, the cloud UP).

    Returns
    -------
    Packet or Drop
        The authenticated message, or why it was dropped. Replay is not checked
        here: that is the receiver's :class:`common.replay.ReplayWindow`.
    """
    checked = _check_header(datagram)
    if isinstance(checked, Drop):
        return checked
    msg_type, direction, key_id, counter, length = checked
    if direction != expect:
        return Drop(DropReason.BAD_DIRECTION, key_id)
    key = keys.get(key_id)
    if key is None:
        return Drop(DropReason.UNKNOWN_KEY, key_id)
    end = HEADER_LEN + length
    if not hmac.compare_digest(key.tag(datagram[:end]), datagram[end:]):
        return Drop(DropReason.BAD_TAG, key_id)
    try:
        message = _decode_payload(msg_type, datagram[HEADER_LEN:end])
    except _BadPayload as bad:
        return Drop(bad.reason, key_id)
    return Packet(key_id, counter, _DIRECTIONS[direction], message)
