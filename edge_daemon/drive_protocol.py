"""Framed binary protocol between the edge daemon and the servo drive (sans-I/O).

Every frame on the RS232 line is::

    0xA5 0x5A | LEN (1) | TYPE (1) | PAYLOAD (LEN bytes) | CRC-16 (2)

with every multi-byte field little-endian. The CRC is CRC-16/CCITT-FALSE over
LEN, TYPE and PAYLOAD (not the sync word). Angles travel as int32 micro-radians
and positions as int32 micrometres: a drive MCU without an FPU handles them
natively, and fixed point cannot carry NaN or Inf, so the only bad values the
decoder must reject are absurd magnitudes. ``docs/drive-protocol.md`` documents
every byte.

Two error kinds, kept apart at this boundary: encoding a frame that violates the
protocol (an angle beyond the limit, a sequence number that does not fit) is a
bug on our side and raises :class:`ValueError`; bytes from the line that do not
form a valid frame are the other side's problem and are skipped and counted by
:class:`FrameParser`, which never raises.

Nothing here reads a clock or touches a file descriptor: bytes and ``now`` go
in, frames and bytes come out.
"""

from __future__ import annotations

import enum
import struct
from binascii import crc_hqx
from collections import OrderedDict
from dataclasses import dataclass
from typing import Final

SYNC: Final = b"\xa5\x5a"
#: Sync word, LEN and TYPE.
HEADER_LEN: Final = 4
CRC_LEN: Final = 2
#: Largest LEN a parser waits for; room for future frame types, small enough that a
#: false sync word in line noise holds the parser for at most 38 bytes.
MAX_PAYLOAD: Final = 32
MAX_FRAME_LEN: Final = HEADER_LEN + MAX_PAYLOAD + CRC_LEN

#: Sequence numbers are unsigned 32-bit and wrap; at 50 Hz that is 2.7 years.
SEQ_MODULUS: Final = 1 << 32

#: Largest gear angle magnitude either side may put on the line (pi rad, in micro-radians).
ANGLE_LIMIT_URAD: Final = 3_141_593
#: Largest ball position magnitude a drive may report (10 m, in micrometres).
POSITION_LIMIT_UM: Final = 10_000_000
_MICRO: Final = 1e6


class FrameType(enum.IntEnum):
    """TYPE byte. The high bit is set on frames the drive sends."""

    COMMAND = 0x01
    PING = 0x02
    SAFE = 0x03
    REPORT = 0x81


class Status(enum.IntFlag):
    """Status bits of a :class:`Report` (reserved bits are kept, not rejected)."""

    END_STOP = 0x0001  # the ball rests against an end stop of the beam
    SERVO_FAULT = 0x0002  # the servo amplifier faulted and does not follow commands
    STALLED = 0x0004  # the servo does not reach the commanded angle (blocked)
    SAFE = 0x0008  # the drive holds its safe angle (power-up, SAFE frame or timeout)
    CMD_TIMEOUT = 0x0010  # the drive's command watchdog fired; latched until a COMMAND
    CLAMPED = 0x0020  # the last command exceeded the drive's own range and was clamped


@dataclass(frozen=True, slots=True)
class Command:
    """Edge -> drive: move the gear to ``angle_rad`` (quantised to 1 µrad on the line)."""

    seq: int
    angle_rad: float


@dataclass(frozen=True, slots=True)
class Ping:
    """Edge -> drive: answer with a :class:`Report` without changing the command."""

    seq: int


@dataclass(frozen=True, slots=True)
class Safe:
    """Edge -> drive: move to the drive's safe angle and hold it until the next COMMAND."""

    seq: int


@dataclass(frozen=True, slots=True)
class Report:
    """Drive -> edge: the answer to the COMMAND, PING or SAFE whose ``seq`` it echoes."""

    seq: int
    position_m: float  # measured ball position, quantised to 1 µm
    angle_rad: float  # actual gear angle, quantised to 1 µrad
    status: Status


Frame = Command | Ping | Safe | Report

_U32 = struct.Struct("<I")
_COMMAND = struct.Struct("<Ii")
_REPORT = struct.Struct("<IiiH")
_PAYLOAD_LEN: Final[dict[FrameType, int]] = {
    FrameType.COMMAND: _COMMAND.size,
    FrameType.PING: _U32.size,
    FrameType.SAFE: _U32.size,
    FrameType.REPORT: _REPORT.size,
}
assert max(_PAYLOAD_LEN.values()) <= MAX_PAYLOAD
#: LEN and TYPE of each frame type, built once (the CRC covers them with the payload).
_COMMAND_HEAD: Final = bytes((_COMMAND.size, FrameType.COMMAND))
_PING_HEAD: Final = bytes((_U32.size, FrameType.PING))
_SAFE_HEAD: Final = bytes((_U32.size, FrameType.SAFE))
_REPORT_HEAD: Final = bytes((_REPORT.size, FrameType.REPORT))
_CRC: Final = struct.Struct("<H")


# --- CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xorout) -----


def crc16_ccitt_false(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of ``data``; its check value for ``b"123456789"`` is 0x29B1.

    ``binascii.crc_hqx`` is this polynomial, unreflected, with the running value
    as its seed: seeded 0xFFFF it is CCITT-FALSE, in C (four CRCs per tick).

    Parameters
    ----------
    data
        Bytes to checksum.
    crc
        Running value, to continue a CRC over several pieces.

    Returns
    -------
    int
        The 16-bit CRC.
    """
    return crc_hqx(data, crc)


# --- encoding (our side: violations raise) ----------------------------------------


def _to_micro(value: float, limit: int, what: str) -> int:
    scaled = value * _MICRO
    # Written so that NaN fails too; anything below limit + 0.5 rounds to at most limit.
    if not abs(scaled) < limit + 0.5:
        raise ValueError(f"{what} {value!r} outside ±{limit / _MICRO:g}")
    return round(scaled)


def encode(frame: Frame) -> bytes:
    """Encode one frame, sync word to CRC.

    Parameters
    ----------
    frame
        The frame to send.

    Returns
    -------
    bytes
        The bytes to write to the line.

    Raises
    ------
    ValueError
        If a field does not fit the protocol (sequence number outside u32, angle or
        position non-finite or beyond ``ANGLE_LIMIT_URAD`` / ``POSITION_LIMIT_UM``,
        status beyond 16 bits). Callers clamp before encoding, so this is a bug.
    TypeError
        If ``frame`` is not a frame.
    """
    seq = frame.seq
    if not 0 <= seq < SEQ_MODULUS:
        raise ValueError(f"sequence number {seq} outside 0..2**32-1 (wrap it with SEQ_MODULUS)")
    if type(frame) is Command:
        angle = _to_micro(frame.angle_rad, ANGLE_LIMIT_URAD, "angle")
        body = _COMMAND_HEAD + _COMMAND.pack(seq, angle)
    elif type(frame) is Ping:
        body = _PING_HEAD + _U32.pack(seq)
    elif type(frame) is Safe:
        body = _SAFE_HEAD + _U32.pack(seq)
    elif type(frame) is Report:
        status = frame.status
        if not 0 <= status <= 0xFFFF:
            raise ValueError(f"status {status!r} does not fit 16 bits")
        body = _REPORT_HEAD + _REPORT.pack(
            seq,
            _to_micro(frame.position_m, POSITION_LIMIT_UM, "position"),
            _to_micro(frame.angle_rad, ANGLE_LIMIT_URAD, "angle"),
            int(status),
        )
    else:
        raise TypeError(f"not a drive frame: {frame!r}")
    return SYNC + body + _CRC.pack(crc_hqx(body, 0xFFFF))  # crc16_ccitt_false


# --- decoding (their side: violations are counted) --------------------------------


class DropReason(enum.Enum):
    """Why bytes from the line did not become a frame (each one is counted)."""

    BAD_CRC = "bad_crc"  # a complete frame whose CRC does not match
    TORN = "torn"  # a frame cut short: a new sync word starts inside it
    OVERSIZED = "oversized"  # LEN beyond MAX_PAYLOAD
    BAD_LENGTH = "bad_length"  # CRC valid, but LEN wrong for the TYPE
    UNKNOWN_TYPE = "unknown_type"  # CRC valid, TYPE not defined here
    OUT_OF_RANGE = "out_of_range"  # CRC valid, a value beyond its protocol limit


@dataclass(frozen=True, slots=True)
class ParserStats:
    """Counters of a :class:`FrameParser`.

    ``bytes_in == bytes_framed + bytes_discarded + buffered`` always holds.
    """

    frames: int
    bad_crc: int
    torn: int
    oversized: int
    bad_length: int
    unknown_type: int
    out_of_range: int
    resyncs: int  # times alignment was lost and the parser hunted for a sync word
    bytes_in: int
    bytes_framed: int
    bytes_discarded: int
    buffered: int

    @property
    def dropped(self) -> int:
        """Frames (or frame-like byte runs) dropped for any reason."""
        return (
            self.bad_crc
            + self.torn
            + self.oversized
            + self.bad_length
            + self.unknown_type
            + self.out_of_range
        )


#: TYPE byte to frame type: a dict lookup, cheaper per frame than the enum's constructor.
_FRAME_TYPES: Final[dict[int, FrameType]] = {kind.value: kind for kind in FrameType}
#: Status words made of defined bits, built once (IntFlag's constructor is slow per frame);
#: a word with reserved bits set is built as it comes, so the table stays 64 entries.
_STATUSES: Final = tuple(Status(bits) for bits in range(1 << len(Status)))
_STATUS_WORDS: Final = len(_STATUSES)


#: The TYPE and LEN of the one frame the edge receives, as ints for the decoder's first test.
_REPORT_KIND: Final = int(FrameType.REPORT)
_REPORT_LEN: Final = _REPORT.size


def _decode_payload(kind: int, buf: bytearray, length: int) -> Frame | DropReason:
    """Decode the payload of the CRC-valid frame at the start of ``buf``."""
    if kind == _REPORT_KIND and length == _REPORT_LEN:  # first: two a tick
        seq, position, angle, bits = _REPORT.unpack_from(buf, HEADER_LEN)
        if not (
            -POSITION_LIMIT_UM <= position <= POSITION_LIMIT_UM
            and -ANGLE_LIMIT_URAD <= angle <= ANGLE_LIMIT_URAD
        ):
            return DropReason.OUT_OF_RANGE
        status = _STATUSES[bits] if bits < _STATUS_WORDS else Status(bits)
        return Report(seq, position / _MICRO, angle / _MICRO, status)
    frame_type = _FRAME_TYPES.get(kind)
    if frame_type is None:
        return DropReason.UNKNOWN_TYPE
    if length != _PAYLOAD_LEN[frame_type]:
        return DropReason.BAD_LENGTH  # a REPORT of the right length was decoded above
    if frame_type is FrameType.COMMAND:
        seq, angle = _COMMAND.unpack_from(buf, HEADER_LEN)
        if abs(angle) > ANGLE_LIMIT_URAD:
            return DropReason.OUT_OF_RANGE
        return Command(seq, angle / _MICRO)
    (seq,) = _U32.unpack_from(buf, HEADER_LEN)
    return Ping(seq) if frame_type is FrameType.PING else Safe(seq)


def _crc_ok(buf: bytearray, start: int, span: int) -> bool:
    end = start + span
    received = buf[end - 2] | (buf[end - 1] << 8)
    return crc_hqx(buf[start + 2 : end - 2], 0xFFFF) == received


class FrameParser:
    """Incremental frame parser: feed it whatever the line delivered, get whole frames.

    It skips bad-CRC, torn, oversized and undecodable frames, counts each kind,
    and resynchronises on the next sync word. Between calls it holds at most
    ``MAX_FRAME_LEN - 1`` bytes. It never raises on any input.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._counts = dict.fromkeys(DropReason, 0)
        self._frames = 0
        self._resyncs = 0
        self._bytes_in = 0
        self._bytes_framed = 0
        self._bytes_discarded = 0
        # True from the moment alignment is lost until the next good frame, so one
        # burst of garbage counts as one resync however many pieces it is skipped in.
        self._hunting = False

    @property
    def stats(self) -> ParserStats:
        """A snapshot of the counters."""
        c = self._counts
        return ParserStats(
            frames=self._frames,
            bad_crc=c[DropReason.BAD_CRC],
            torn=c[DropReason.TORN],
            oversized=c[DropReason.OVERSIZED],
            bad_length=c[DropReason.BAD_LENGTH],
            unknown_type=c[DropReason.UNKNOWN_TYPE],
            out_of_range=c[DropReason.OUT_OF_RANGE],
            resyncs=self._resyncs,
            bytes_in=self._bytes_in,
            bytes_framed=self._bytes_framed,
            bytes_discarded=self._bytes_discarded,
            buffered=len(self._buf),
        )

    def reset(self) -> None:
        """Forget buffered bytes, e.g. after the port was reopened.

        A partial frame left in the buffer can never be completed by bytes from a
        new connection, so it is counted as torn.
        """
        if self._buf.startswith(SYNC):
            self._counts[DropReason.TORN] += 1
        self._discard(len(self._buf))
        self._hunting = False

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Consume bytes from the line.

        Parameters
        ----------
        data
            Any bytes, in any chunking.

        Returns
        -------
        list of Frame
            The frames completed by ``data``, in line order.
        """
        buf = self._buf
        buf += data
        self._bytes_in += len(data)
        frames: list[Frame] = []
        while buf:  # the usual chunk is whole frames: it ends here, with no search
            start = buf.find(SYNC)
            if start < 0:
                # Keep a trailing first sync byte: its partner may be in the next chunk.
                keep = 1 if buf[-1:] == SYNC[:1] else 0
                self._skip(len(buf) - keep)
                return frames
            if start:
                self._skip(start)
            if len(buf) < HEADER_LEN:
                return frames
            length = buf[2]
            if length > MAX_PAYLOAD:
                self._drop(DropReason.OVERSIZED)
                continue
            span = HEADER_LEN + length + CRC_LEN
            if len(buf) < span:
                inner = self._complete_frame_after(1)
                if inner is None:
                    return frames
                # A good frame already sits inside the claimed span: the first one
                # was torn (or a false sync), and waiting would delay the good one.
                self._counts[DropReason.TORN] += 1
                self._lose_alignment()
                self._discard(inner)
                continue
            if not _crc_ok(buf, 0, span):
                # A sync word inside the span (even one starting on its last byte)
                # means a new frame began before this one ended.
                torn = buf.find(SYNC, 2, span + 1) >= 0
                self._drop(DropReason.TORN if torn else DropReason.BAD_CRC)
                continue
            decoded = _decode_payload(buf[3], buf, length)
            if isinstance(decoded, DropReason):
                # The CRC held, so alignment is fine: skip the whole frame.
                self._counts[decoded] += 1
                self._discard(span)
                continue
            frames.append(decoded)
            self._frames += 1
            self._bytes_framed += span
            del buf[:span]
            self._hunting = False
        return frames

    def _complete_frame_after(self, offset: int) -> int | None:
        """Start of the first complete, CRC-valid frame at or after ``offset``."""
        buf = self._buf
        start = buf.find(SYNC, offset)
        while start >= 0:
            if len(buf) - start >= HEADER_LEN and buf[start + 2] <= MAX_PAYLOAD:
                span = HEADER_LEN + buf[start + 2] + CRC_LEN
                if len(buf) - start >= span and _crc_ok(buf, start, span):
                    return start
            start = buf.find(SYNC, start + 1)
        return None

    def _drop(self, reason: DropReason) -> None:
        # Only the first byte goes: LEN may be the corrupted byte, so a good frame
        # can start anywhere after this sync word.
        self._counts[reason] += 1
        self._lose_alignment()
        self._discard(1)

    def _skip(self, count: int) -> None:
        if count:
            self._lose_alignment()
            self._discard(count)

    def _lose_alignment(self) -> None:
        if not self._hunting:
            self._hunting = True
            self._resyncs += 1

    def _discard(self, count: int) -> None:
        del self._buf[:count]
        self._bytes_discarded += count


# --- serial round trip ------------------------------------------------------------


class RoundTrip:
    """Matches REPORT echoes to the frames sent, to measure the serial round trip.

    A drive answers in order, so when a REPORT echoes ``seq`` every frame sent
    before ``seq`` that is still outstanding lost its answer.

    Parameters
    ----------
    capacity
        Most outstanding frames remembered; beyond it the oldest counts as lost.
    """

    def __init__(self, capacity: int = 64) -> None:
        if capacity < 1:
            raise ValueError("capacity must be at least 1")
        self._capacity = capacity
        self._sent: OrderedDict[int, float] = OrderedDict()
        self.lost = 0
        self.unmatched = 0

    def sent(self, seq: int, now: float) -> None:
        """Record that the frame ``seq`` left at ``now``."""
        self._sent[seq] = now
        self._sent.move_to_end(seq)
        if len(self._sent) > self._capacity:
            self._sent.popitem(last=False)
            self.lost += 1

    def answered(self, seq: int, now: float) -> float | None:
        """Round trip of ``seq`` in seconds, or ``None`` if it was not outstanding."""
        if seq not in self._sent:
            self.unmatched += 1
            return None
        # The dict is in sending order: everything in front of seq was sent earlier.
        while True:
            oldest, sent_at = self._sent.popitem(last=False)
            if oldest == seq:
                return now - sent_at
            self.lost += 1
