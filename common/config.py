"""Configuration files of the edge daemon and the cloud pool (TOML, stdlib only).

The schema is the dataclasses below, read by the schema engine
(:mod:`common.schema`): each TOML key is a dataclass field whose metadata holds
a field spec (type, allowed range, meaning), so every key is checked the same
way:

* an unknown key, a wrong type, an out-of-range value or a missing required
  key raises one :class:`ConfigError` naming the file, the dotted key
  (``nodes[2].horizon``, array indices counted from 0 in file order) and what
  is allowed;
* paths are relative to the directory of the configuration file;
* secrets live in key files (see :func:`load_key`), read when the
  configuration is loaded so a bad key stops the daemon at start;
* a running node's settings change through :meth:`NodeConfig.with_changes`,
  checked by the same specs and rules as the file.

:func:`reference_markdown` renders the same specs as the key reference of
``docs/configuration.md`` (a test keeps the two identical).
"""

from __future__ import annotations

import math
import os
import stat
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from common import defaults
from common.compensator import ActuatorLimits, CompensatorPolicy
from common.guard import GuardParams
from common.pid import PidParams
from common.protocol import MAX_HORIZON, check_horizon
from common.schema import (
    Address,
    Bool,
    EnumOf,
    FilePath,
    Float,
    Host,
    Int,
    OneOf,
    Source,
    Spec,
    Str,
    Table,
    Tables,
    Url,
    apply_changes,
    build,
    join,
    keys_of,
    load_toml,
    meta,
    reference_rows,
    toml_name,
)

# Raised by every loader and checker here; it lives with the engine that raises it.
from common.schema import ConfigError as ConfigError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

_D = TypeVar("_D", bound="DataclassInstance")

#: Shortest accepted key, 16 bytes (128 bits). RFC 2104 advises at least the hash
#: length (32 bytes for SHA-256); the examples and docs make 32-byte keys.
MIN_KEY_BYTES = 16
#: Longest accepted key; HMAC hashes longer keys down anyway.
MAX_KEY_BYTES = 64
CONTROL_SOCKET = Path(defaults.CONTROL_SOCKET)

#: Keys of a node that :meth:`NodeConfig.with_changes` refuses: they identify the
#: node or must match its edge's.
FIXED_NODE_KEYS = frozenset({"id", "key_id", "key_file", "sample_period_s"})

_U32 = 0xFFFF_FFFF
_MAX_KEY_FILE = 4096


# --- key files -------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class KeyFile:
    """A per-node key and the file it came from (the secret never appears in repr)."""

    path: Path
    secret: bytes = field(repr=False)


def load_key(path: str | os.PathLike[str]) -> bytes:
    """Read a per-node key file.

    The file holds the key as hexadecimal text (whitespace and line breaks are
    ignored), at least :data:`MIN_KEY_BYTES` and at most :data:`MAX_KEY_BYTES`
    bytes, e.g. made with ``openssl rand -hex 32 > node1.key``. Hex rather than
    raw bytes so a trailing newline cannot silently become part of the key and
    the file survives copy and paste. The file must be a regular file that
    neither group nor others can access (``chmod 600``), as ssh demands of
    private keys; the mode is checked on the opened file itself.

    Raises
    ------
    ConfigError
        Naming the key file and the problem.
    """
    try:
        # Non-blocking so that a FIFO in its place cannot hang the start.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as err:
        raise ConfigError(path, "", f"cannot open key file: {err.strerror}") from None
    try:
        info = os.fstat(fd)  # the opened file itself: no race with a rename
        if not stat.S_ISREG(info.st_mode):
            raise ConfigError(path, "", "key file is not a regular file")
        if info.st_mode & 0o077:
            raise ConfigError(
                path,
                "",
                f"key file mode {stat.S_IMODE(info.st_mode):04o} lets group or others "
                "access it; allowed: no group/other bits (chmod 600)",
            )
        raw = b""
        while len(raw) <= _MAX_KEY_FILE:
            chunk = os.read(fd, _MAX_KEY_FILE + 1 - len(raw))
            if not chunk:
                break
            raw += chunk
    finally:
        os.close(fd)
    if len(raw) > _MAX_KEY_FILE:
        raise ConfigError(path, "", f"key file larger than {_MAX_KEY_FILE} bytes")
    text = b"".join(raw.split())
    try:
        secret = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        raise ConfigError(
            path, "", "key file must hold the key as hexadecimal digits (even count)"
        ) from None
    if not MIN_KEY_BYTES <= len(secret) <= MAX_KEY_BYTES:
        raise ConfigError(
            path,
            "",
            f"key is {len(secret)} bytes; allowed {MIN_KEY_BYTES}..{MAX_KEY_BYTES} bytes "
            f"({2 * MIN_KEY_BYTES}..{2 * MAX_KEY_BYTES} hex digits)",
        )
    return secret


# --- key file spec ---------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Key(Spec):
    """A key file path; the key is read and checked with :func:`load_key`."""

    def describe(self) -> str:
        return "path of a key file (hex, mode 0600)"

    def parse(self, value: object, source: Source, key: str) -> object:
        if not isinstance(value, str) or value == "":
            raise self.wrong(value, source, key)
        path = FilePath().parse(value, source, key)
        assert isinstance(path, Path)
        try:
            return KeyFile(path, load_key(path))
        except ConfigError as err:
            raise source.error(key, f"{err.file}: {err.problem}") from None


def _check_order(lo_key: str, lo: float, hi_key: str, hi: float) -> Iterator[tuple[str, str]]:
    if not lo < hi:
        yield hi_key, f"got {hi:g}; allowed: greater than {lo_key} = {lo:g}"


def _check_kd_needs_kp(prefix: str, kp: float, kd: float) -> Iterator[tuple[str, str]]:
    if kd > 0 and kp == 0:
        yield (
            f"{prefix}kd",
            f"got {kd:g} with {prefix}kp = 0 (filter time Kd/(Kp·N) undefined); "
            f"allowed: {prefix}kd = 0 or {prefix}kp > 0",
        )


def _ns(seconds: float) -> int:
    return round(seconds * 1e9)


# --- shared pieces -------------------------------------------------------------------

_PORT = Int(1, 65535)
_ID = Int(0, _U32)
_PERIOD = Float(0.001, 10.0)
_GAIN = Float(0.0, 1e6)  # non-negative, as common.pid.PidParams requires
_ANGLE = Float(-math.pi, math.pi, text="number in [-π, π]")
_DITHER = Float(0.0, math.pi, text="number in [0, π]")
_FILTER_N = Float(0.0, 1000.0, lo_open=True)
_REFERENCE = Float()


# --- edge ------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class CloudEndpoint:
    """``[cloud]``: where the cloud pool listens."""

    host: str = field(
        metadata=meta(Host(), "Cloud pool address or host name (resolved once at start).")
    )
    port: int = field(metadata=meta(_PORT, "Cloud pool UDP port."))


@dataclass(frozen=True, slots=True, kw_only=True)
class LocalBind:
    """``[local]``: the edge's own UDP socket."""

    host: str = field(
        default="0.0.0.0",
        metadata=meta(Address(), 'Local address to bind; "0.0.0.0" or "::" = any.'),
    )
    port: int = field(
        default=0, metadata=meta(Int(0, 65535), "Local UDP port; 0 = any (chosen by the kernel).")
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class SerialConfig:
    """``[serial]``: the RS232 link to the servo drive.

    The fields match ``edge_daemon.drive.SerialConfig`` (pyserial's parameters),
    so every accepted file opens there; ``timeout_s`` is the tick's reply deadline.
    """

    port: str = field(metadata=meta(Str(), "Serial device of the drive, e.g. /dev/ttyUSB0."))
    baudrate: int = field(
        default=115200,
        metadata=meta(
            OneOf((9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)),
            "Line speed (bit/s).",
        ),
    )
    bytesize: int = field(default=8, metadata=meta(OneOf((5, 6, 7, 8)), "Data bits per character."))
    parity: str = field(
        default="N", metadata=meta(OneOf(("N", "E", "O")), "Parity: none, even, odd.")
    )
    stopbits: int = field(default=1, metadata=meta(OneOf((1, 2)), "Stop bits."))
    rtscts: bool = field(default=False, metadata=meta(Bool(), "RTS/CTS hardware flow control."))
    xonxoff: bool = field(default=False, metadata=meta(Bool(), "XON/XOFF software flow control."))
    exclusive: bool = field(
        default=True,
        metadata=meta(Bool(), "Lock the port (flock) so a second daemon cannot interleave frames."),
    )
    timeout_s: float = field(
        default=defaults.SERIAL_TIMEOUT_S,
        metadata=meta(
            Float(0.0, 1.0, lo_open=True),
            "Longest wait for the drive's reply within a tick; below sample_period_s.",
        ),
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class ActuatorConfig:
    """``[actuator]``: limits every command written to the drive is clamped to."""

    min_rad: float = field(metadata=meta(_ANGLE, "Lowest gear angle (rad)."))
    max_rad: float = field(metadata=meta(_ANGLE, "Highest gear angle (rad); above min_rad."))
    safe_rad: float = field(
        default=0.0,
        metadata=meta(_ANGLE, "Command when nothing usable is available (NaN, no sequence yet)."),
    )
    max_rate_rad_s: float = field(
        default=math.inf,
        metadata=meta(
            Float(0.0, math.inf, lo_open=True, allow_inf=True),
            "Largest command change per second (rad/s); inf = no rate limit.",
        ),
    )

    def limits(self) -> ActuatorLimits:
        """The compensator's limits object."""
        return ActuatorLimits(self.min_rad, self.max_rad, self.safe_rad, self.max_rate_rad_s)

    def _check(self) -> Iterator[tuple[str, str]]:
        yield from _check_order("min_rad", self.min_rad, "max_rad", self.max_rad)
        if not self.min_rad <= self.safe_rad <= self.max_rad:
            yield (
                "safe_rad",
                f"got {self.safe_rad:g}; allowed: [min_rad, max_rad] = "
                f"[{self.min_rad:g}, {self.max_rad:g}]",
            )


@dataclass(frozen=True, slots=True, kw_only=True)
class CompensatorConfig:
    """``[compensator]``: how the applied input is picked from the cloud's sequence."""

    policy: CompensatorPolicy = field(
        default=CompensatorPolicy.ALIGNED,
        metadata=meta(
            EnumOf(CompensatorPolicy),
            '"aligned": element for the current tick; "paper": tau = [delay/Ts] (Section 3.2); '
            '"off": element 0. All walk along the sequence through losses.',
        ),
    )
    silence_limit_s: float | None = field(
        default=None,
        metadata=meta(
            Float(0.0, 60.0, lo_open=True),
            "Cloud silence after which the edge falls back; omit for the sequence length × Ts. "
            "At least sample_period_s.",
        ),
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class FallbackConfig:
    """``[fallback]``: the edge's local PID, used when the cloud cannot be."""

    kp: float = field(default=defaults.PID_KP, metadata=meta(_GAIN, "Proportional gain."))
    ki: float = field(default=defaults.PID_KI, metadata=meta(_GAIN, "Integral gain."))
    kd: float = field(default=defaults.PID_KD, metadata=meta(_GAIN, "Derivative gain."))
    derivative_filter_n: float = field(
        default=defaults.PID_DERIVATIVE_FILTER_N,
        metadata=meta(_FILTER_N, "Derivative filter N in Kd·s/(1 + s·Kd/(Kp·N))."),
    )
    reference_m: float = field(
        default=defaults.REFERENCE_M,
        metadata=meta(
            _REFERENCE,
            "Ball position the fallback holds (m) until the first control sequence brings "
            "the cloud's reference.",
        ),
    )

    def params(self, limits: ActuatorLimits) -> PidParams:
        """The fallback PID's parameters, saturating at the actuator limits."""
        return PidParams(
            self.kp, self.ki, self.kd, self.derivative_filter_n, limits.u_min, limits.u_max
        )

    def _check(self) -> Iterator[tuple[str, str]]:
        yield from _check_kd_needs_kp("", self.kp, self.kd)


@dataclass(frozen=True, slots=True, kw_only=True)
class GuardConfig:
    """``[guard]``: the Simplex safety guard (``docs/edge.md``); defaults: the paper's ball-beam."""

    enabled: bool = field(
        default=True,
        metadata=meta(Bool(), "Run the guard; false only for experiments without it."),
    )
    low_end_m: float = field(
        default=defaults.GUARD_LOW_END_M,
        metadata=meta(Float(), "Position of the low end stop as the sensor reads it (m)."),
    )
    high_end_m: float = field(
        default=defaults.GUARD_HIGH_END_M,
        metadata=meta(Float(), "Position of the high end stop (m); above low_end_m."),
    )
    margin_m: float = field(
        default=defaults.GUARD_MARGIN_M,
        metadata=meta(
            Float(0.0, 10.0), "Closest the worst-case stopping point may come to an end (m)."
        ),
    )
    release_margin_m: float = field(
        default=defaults.GUARD_RELEASE_MARGIN_M,
        metadata=meta(
            Float(0.0, 10.0, lo_open=True),
            "The same distance needed to hand back to the cloud (m); above margin_m.",
        ),
    )
    deceleration_m_s2: float = field(
        default=defaults.GUARD_DECELERATION_M_S2,
        metadata=meta(
            Float(0.0, 100.0, lo_open=True),
            "Acceleration the beam gives the ball at the gear angle deceleration_angle_rad "
            "(m/s²): m/(m + J_b/R²)·g·sin(d/L·θ); proportionally less at smaller angles.",
        ),
    )
    deceleration_angle_rad: float = field(
        default=defaults.GUARD_DECELERATION_ANGLE_RAD,
        metadata=meta(
            Float(0.0, math.pi / 2, lo_open=True),
            "That gear angle (rad); the braking angles are [actuator]'s min_rad and max_rad.",
        ),
    )
    reaction_time_s: float = field(
        default=defaults.GUARD_REACTION_TIME_S,
        metadata=meta(
            Float(0.0, 10.0),
            "Lag from reading y until the gear follows that tick's command: the drive's "
            "round trip and the servo's lag 2ζ/ωn (s).",
        ),
    )
    gear_rate_rad_s: float = field(
        default=defaults.GUARD_GEAR_RATE_RAD_S,
        metadata=meta(
            Float(0.0, 1000.0, lo_open=True),
            "Fastest the gear turns, the servo's rate limit (rad/s); [actuator] "
            "max_rate_rad_s, when lower, slows the braking command too.",
        ),
    )
    position_noise_m: float = field(
        default=defaults.GUARD_POSITION_NOISE_M,
        metadata=meta(
            Float(0.0, 1.0),
            "Standard deviation of the position sensor, quantisation included (m).",
        ),
    )
    window: int = field(
        default=defaults.GUARD_WINDOW,
        metadata=meta(Int(3, 1000), "Samples of the least-squares velocity estimate."),
    )
    hold_s: float = field(
        default=defaults.GUARD_HOLD_S,
        metadata=meta(
            Float(0.0, 600.0),
            "Least time the local PID keeps the plant after the last unsafe tick (s).",
        ),
    )

    def params(self) -> GuardParams | None:
        """The guard's parameters; ``None`` when it is disabled."""
        if not self.enabled:
            return None
        return GuardParams(
            low_end_m=self.low_end_m,
            high_end_m=self.high_end_m,
            margin_m=self.margin_m,
            release_margin_m=self.release_margin_m,
            deceleration_m_s2=self.deceleration_m_s2,
            deceleration_angle_rad=self.deceleration_angle_rad,
            reaction_time_s=self.reaction_time_s,
            gear_rate_rad_s=self.gear_rate_rad_s,
            position_noise_m=self.position_noise_m,
            window=self.window,
            hold_s=self.hold_s,
        )

    def _check(self) -> Iterator[tuple[str, str]]:
        yield from _check_order("low_end_m", self.low_end_m, "high_end_m", self.high_end_m)
        if self.release_margin_m <= self.margin_m:
            yield (
                "release_margin_m",
                f"got {self.release_margin_m:g}; allowed: above margin_m = {self.margin_m:g}",
            )
        elif 2 * self.release_margin_m >= self.high_end_m - self.low_end_m:
            yield (
                "release_margin_m",
                f"got {self.release_margin_m:g}; allowed: below half the beam, "
                f"(high_end_m - low_end_m)/2 = {(self.high_end_m - self.low_end_m) / 2:g}",
            )


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionConfig:
    """``[session]``: bind keeping with the cloud."""

    hello_interval_s: float = field(
        default=defaults.HELLO_INTERVAL_S,
        metadata=meta(
            Float(1.0, 120.0),
            "HELLO period; inside the cloud's bind lifetime and the 2-minute NAT floor.",
        ),
    )
    hello_retry_s: float = field(
        default=defaults.HELLO_RETRY_S,
        metadata=meta(
            Float(0.01, 60.0), "HELLO again when no reply came for this long (doubled per retry)."
        ),
    )
    hello_retry_max_s: float = field(
        default=defaults.HELLO_RETRY_MAX_S,
        metadata=meta(
            Float(0.01, 600.0), "Upper bound of the HELLO retry backoff; at least hello_retry_s."
        ),
    )
    counter_file: Path | None = field(
        default=None,
        metadata=meta(
            FilePath(optional=True),
            "Where the uplink counter epoch is persisted so counters keep increasing "
            'across restarts (replay window); "" = not persisted.',
        ),
    )

    def _check(self) -> Iterator[tuple[str, str]]:
        if self.hello_retry_max_s < self.hello_retry_s:
            yield (
                "hello_retry_max_s",
                f"got {self.hello_retry_max_s:g}; allowed: at least hello_retry_s = "
                f"{self.hello_retry_s:g}",
            )


@dataclass(frozen=True, slots=True, kw_only=True)
class EdgeConfig:
    """The edge daemon's configuration file."""

    node_id: int = field(metadata=meta(_ID, "This plant's node id, as the cloud's [[nodes]] id."))
    key_id: int = field(
        metadata=meta(_ID, "Id of this node's key, as the cloud's [[nodes]] key_id.")
    )
    key_file: KeyFile = field(metadata=meta(_Key(), "File with this node's key (hex, mode 0600)."))
    sample_period_s: float = field(
        default=defaults.SAMPLE_PERIOD_S, metadata=meta(_PERIOD, "Sample period Ts (s).")
    )
    cloud: CloudEndpoint = field(metadata=meta(Table(CloudEndpoint), "The cloud pool."))
    local: LocalBind = field(metadata=meta(Table(LocalBind), "Local socket."))
    serial: SerialConfig = field(metadata=meta(Table(SerialConfig), "Drive link."))
    actuator: ActuatorConfig = field(metadata=meta(Table(ActuatorConfig), "Actuator limits."))
    compensator: CompensatorConfig = field(metadata=meta(Table(CompensatorConfig), "Compensator."))
    fallback: FallbackConfig = field(metadata=meta(Table(FallbackConfig), "Local fallback PID."))
    guard: GuardConfig = field(metadata=meta(Table(GuardConfig), "Safety guard."))
    session: SessionConfig = field(metadata=meta(Table(SessionConfig), "Session timers."))

    @property
    def sample_period_ns(self) -> int:
        """Ts in integer nanoseconds."""
        return _ns(self.sample_period_s)

    @property
    def silence_limit_ns(self) -> int | None:
        """The compensator's silence limit in nanoseconds (``None``: sequence length × Ts)."""
        limit = self.compensator.silence_limit_s
        return None if limit is None else _ns(limit)

    def _check(self) -> Iterator[tuple[str, str]]:
        if self.serial.timeout_s >= self.sample_period_s:
            yield (
                "serial.timeout_s",
                f"got {self.serial.timeout_s:g} s; allowed: below sample_period_s = "
                f"{self.sample_period_s:g} s",
            )
        limit = self.compensator.silence_limit_s
        if limit is not None and limit < self.sample_period_s:
            yield (
                "compensator.silence_limit_s",
                f"got {limit:g} s; allowed: at least sample_period_s = {self.sample_period_s:g} s",
            )
        if self.guard.enabled and not self.actuator.min_rad < 0.0 < self.actuator.max_rad:
            # The guard brakes at the actuator's limits: both ways only if 0 lies between.
            yield (
                "guard.enabled",
                f"got true with [actuator] [{self.actuator.min_rad:g}, "
                f"{self.actuator.max_rad:g}] rad; allowed: min_rad < 0 < max_rad, or false",
            )


# --- cloud -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class ListenConfig:
    """``[listen]``: the pool's one UDP socket."""

    host: str = field(
        default="0.0.0.0", metadata=meta(Address(), 'Address to bind; "0.0.0.0" or "::" = any.')
    )
    port: int = field(metadata=meta(_PORT, "UDP port the edges send to."))


@dataclass(frozen=True, slots=True, kw_only=True)
class PoolConfig:
    """``[pool]``: worker processes and operator access."""

    workers: int = field(
        default=0, metadata=meta(Int(0, 1024), "Worker processes; 0 = one per CPU.")
    )
    silent_node_retention_s: float = field(
        default=defaults.SILENT_NODE_RETENTION_S,
        metadata=meta(
            Float(0.0, 7 * 86400.0), "How long a node's data is kept after its bind expired."
        ),
    )
    control_socket: Path = field(
        default=CONTROL_SOCKET, metadata=meta(FilePath(), "Unix socket of the operator API.")
    )
    counter_file: Path | None = field(
        default=None,
        metadata=meta(
            FilePath(optional=True),
            "Where the downlink counter epoch is persisted so counters keep increasing "
            'across restarts and clock steps (the edges\' replay windows); "" = not persisted.',
        ),
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class BindConfig:
    """``[bind]``: the bind table (paper Algorithm 3) and unauthenticated traffic."""

    lifetime_s: float = field(
        default=defaults.BIND_LIFETIME_S,
        metadata=meta(
            Float(1.0, 3600.0), "A bind expires this long after the last authenticated packet."
        ),
    )
    max_binds: int = field(
        default=defaults.BIND_TABLE_MAX,
        metadata=meta(Int(1, 1_000_000), "Most binds kept (least recently used evicted)."),
    )
    unauth_rate_per_s: float = field(
        default=defaults.UNAUTH_RATE_PER_S,
        metadata=meta(
            Float(0.0, 1e6, lo_open=True),
            "Unauthenticated packets checked per second per source tuple.",
        ),
    )
    unauth_burst: float = field(
        default=defaults.UNAUTH_BURST,
        metadata=meta(Float(1.0, 1e6), "Burst of that token bucket (packets)."),
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class TelemetryConfig:
    """``[telemetry]``: where Rerun data goes."""

    recording: Path | None = field(
        default=None,
        metadata=meta(FilePath(optional=True), 'Write an .rrd recording here; "" = no recording.'),
    )
    connect_url: str | None = field(
        default=None,
        metadata=meta(Url(), 'Stream to a running Rerun viewer at this URL; "" = do not connect.'),
    )
    serve: bool = field(
        default=False,
        metadata=meta(Bool(), "Serve the recording to viewers (Rerun's web/gRPC server)."),
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class NodeConfig:
    """``[[nodes]]``: one plant the pool controls."""

    id: int = field(metadata=meta(_ID, "Node id, as the edge's node_id; unique."))
    key_id: int = field(metadata=meta(_ID, "Key id the node signs with; unique."))
    key_file: KeyFile = field(metadata=meta(_Key(), "File with the node's key (hex, mode 0600)."))
    sample_period_s: float = field(
        default=defaults.SAMPLE_PERIOD_S,
        metadata=meta(_PERIOD, "Sample period Ts (s), as the edge's."),
    )
    horizon: int = field(
        default=defaults.HORIZON_N,
        metadata=meta(
            Int(1, MAX_HORIZON, check=check_horizon),
            "Prediction horizon N (block rows); the control datagram must fit 1200 bytes.",
        ),
    )
    columns: int = field(
        default=defaults.WINDOW_J,
        metadata=meta(
            Int(1, 100_000),
            "Hankel columns j; at least 3·horizon so [Wp; Uf] can have full row rank.",
        ),
    )
    lam: float = field(
        default=defaults.LAMBDA,
        metadata=meta(Float(0.0, 1e6), "Input weight lambda of the cost.", toml="lambda"),
    )
    increment_penalty: float = field(
        default=0.0,
        metadata=meta(Float(0.0, 1e6), "Weight on input increments Δu (0 = the paper's cost)."),
    )
    delay_aware: bool = field(
        default=defaults.DDPC_DELAY_AWARE,
        metadata=meta(
            Bool(),
            "Delay-aware DDPC: the inputs the edge has committed during the round trip are "
            "pinned in the sequence (beyond the paper; needs the edge's aligned policy).",
        ),
    )
    delay_horizon: bool = field(
        default=True,
        metadata=meta(
            Bool(),
            "With delay_aware: horizon = horizon + ceil(p99 round trip / Ts), from the "
            "node's measured delays (docs/cloud.md); false keeps horizon.",
        ),
    )
    delay_horizon_max_extra: int = field(
        default=defaults.DELAY_HORIZON_MAX_EXTRA,
        metadata=meta(
            Int(0, MAX_HORIZON),
            "Most rows delay_horizon adds; also bounded by columns / 3 and the datagram.",
        ),
    )
    pid_kp: float = field(
        default=defaults.PID_KP, metadata=meta(_GAIN, "Bootstrap PID proportional gain.")
    )
    pid_ki: float = field(
        default=defaults.PID_KI, metadata=meta(_GAIN, "Bootstrap PID integral gain.")
    )
    pid_kd: float = field(
        default=defaults.PID_KD, metadata=meta(_GAIN, "Bootstrap PID derivative gain.")
    )
    pid_derivative_filter_n: float = field(
        default=defaults.PID_DERIVATIVE_FILTER_N,
        metadata=meta(_FILTER_N, "Bootstrap PID derivative filter N."),
    )
    u_min_rad: float = field(
        metadata=meta(_ANGLE, "Lowest input the controller may ask for (rad).")
    )
    u_max_rad: float = field(metadata=meta(_ANGLE, "Highest input (rad); above u_min_rad."))
    reference_m: float = field(
        default=defaults.REFERENCE_M,
        metadata=meta(_REFERENCE, "Reference r for the ball position (m)."),
    )
    dither_rad: float = field(
        default=defaults.BOOTSTRAP_DITHER_RAD,
        metadata=meta(
            _DITHER,
            "Amplitude of the excitation added during PID bootstrap (rad); "
            "below half of u_max_rad − u_min_rad.",
        ),
    )
    ddpc_dither_rad: float = field(
        default=defaults.DDPC_DITHER_RAD,
        metadata=meta(
            _DITHER,
            "Amplitude of the excitation added during DDPC (rad), so the sliding window "
            "stays exciting at rest; below half of u_max_rad − u_min_rad.",
        ),
    )
    ridge: float = field(
        default=defaults.DDPC_RIDGE,
        metadata=meta(
            Float(0.0, 1.0, lo_open=True),
            "Relative ridge of the DDPC least squares, rho = ridge · trace(Z Zᵀ) / rows(Z).",
        ),
    )
    column_gate: bool = field(
        default=defaults.DDPC_COLUMN_GATE,
        metadata=meta(
            Bool(),
            "Excitation-gated data: the predictor keeps the j columns that carry information "
            "(transients) rather than the last j; false is the paper's sliding window.",
        ),
    )
    column_max_age_s: float = field(
        default=defaults.DDPC_COLUMN_MAX_AGE_S,
        metadata=meta(
            Float(0.0, 1e6, lo_open=True),
            "With column_gate: no column is kept longer than this (s), informative or not.",
        ),
    )
    prefilter_hz: float = field(
        default=defaults.DDPC_PREFILTER_HZ,
        metadata=meta(
            Float(0.0, math.inf),
            "Cut-off of the low-pass on y before the DDPC window, w_p and the bootstrap PID "
            "(Hz; 0: off); "
            "below the Nyquist frequency 1 / (2 sample_period_s).",
        ),
    )
    blend_samples: int = field(
        default=defaults.SWITCH_BLEND_SAMPLES,
        metadata=meta(
            Int(0, 10_000),
            "Ticks over which the input moves from the PID's to DDPC's (0: at once).",
        ),
    )
    recheck_every: int = field(
        default=defaults.SWITCH_RECHECK_EVERY,
        metadata=meta(
            Int(1, 100_000), "Samples between excitation checks while the data are not exciting."
        ),
    )
    max_gap: int = field(
        default=defaults.SWITCH_MAX_GAP,
        metadata=meta(
            Int(0, 1000),
            "Longest run of lost samples filled in; a longer one restarts the bootstrap "
            "(or, in DDPC, resumes on the kept predictor).",
        ),
    )
    min_innovation: float = field(
        default=defaults.DDPC_MIN_INNOVATION,
        metadata=meta(
            Float(0.0, 1.0),
            "Least excitation of Uf beyond Wp (relative to σmax of [Wp; Uf]) to switch to DDPC.",
        ),
    )

    @property
    def sample_period_ns(self) -> int:
        """Ts in integer nanoseconds."""
        return _ns(self.sample_period_s)

    def with_changes(self, changes: Mapping[str, object], *, origin: str) -> NodeConfig:
        """This node's configuration with ``changes`` applied, checked as the file is.

        Parameters
        ----------
        changes
            Config-file key names (``lambda``, ``horizon``, ``reference_m`` ...) and
            TOML values; not the keys of :data:`FIXED_NODE_KEYS`.
        origin
            What the changes come from (``set-params``), named in errors as the
            file is for a file.

        Returns
        -------
        NodeConfig
            A new configuration; this one is not changed.

        Raises
        ------
        ConfigError
            Naming ``origin``, the key and what is allowed (the same spec and the same
            rules across keys as the file's); nothing is applied then.
        """
        if not changes:
            raise ConfigError(origin, "", "no key=value given")
        return apply_changes(self, changes, Source(Path(origin)), fixed=FIXED_NODE_KEYS)

    @staticmethod
    def settable_keys() -> list[str]:
        """The keys :meth:`with_changes` accepts (the config file's names), sorted."""
        return sorted(set(keys_of(NodeConfig)) - FIXED_NODE_KEYS)

    def settings(self) -> dict[str, Any]:
        """The settable keys (config-file names) and their values."""
        fields_by_key = keys_of(NodeConfig)
        return {key: getattr(self, fields_by_key[key].name) for key in self.settable_keys()}

    def pid_params(self) -> PidParams:
        """The bootstrap PID's parameters, saturating at the input limits."""
        return PidParams(
            self.pid_kp,
            self.pid_ki,
            self.pid_kd,
            self.pid_derivative_filter_n,
            self.u_min_rad,
            self.u_max_rad,
        )

    def _check(self) -> Iterator[tuple[str, str]]:
        yield from _check_kd_needs_kp("pid_", self.pid_kp, self.pid_kd)
        if self.columns < 3 * self.horizon:
            yield (
                "columns",
                f"got {self.columns}; allowed: at least 3·horizon = {3 * self.horizon} "
                "([Wp; Uf] has 3N rows and needs at least as many columns)",
            )
        yield from _check_order("u_min_rad", self.u_min_rad, "u_max_rad", self.u_max_rad)
        nyquist = 0.5 / self.sample_period_s
        if self.prefilter_hz >= nyquist:
            yield (
                "prefilter_hz",
                f"got {self.prefilter_hz:g}; allowed: 0 (off) or below the Nyquist frequency "
                f"1 / (2 sample_period_s) = {nyquist:g} Hz",
            )
        for name in ("dither_rad", "ddpc_dither_rad"):
            amplitude = getattr(self, name)
            if amplitude >= (self.u_max_rad - self.u_min_rad) / 2:
                yield (
                    name,
                    f"got {amplitude:g}; allowed: below half the input range "
                    f"(u_max_rad − u_min_rad) / 2 = {(self.u_max_rad - self.u_min_rad) / 2:g}",
                )


@dataclass(frozen=True, slots=True, kw_only=True)
class CloudConfig:
    """The cloud pool's configuration file."""

    listen: ListenConfig = field(metadata=meta(Table(ListenConfig), "UDP socket."))
    pool: PoolConfig = field(metadata=meta(Table(PoolConfig), "Workers and operator API."))
    bind: BindConfig = field(metadata=meta(Table(BindConfig), "Bind table."))
    telemetry: TelemetryConfig = field(metadata=meta(Table(TelemetryConfig), "Rerun output."))
    nodes: tuple[NodeConfig, ...] = field(
        metadata=meta(Tables(NodeConfig), "The plants, one table each.")
    )

    def _check(self) -> Iterator[tuple[str, str]]:
        for attr in ("id", "key_id"):
            first: dict[int, int] = {}
            for i, node in enumerate(self.nodes):
                value = getattr(node, attr)
                if value in first:
                    yield (
                        f"nodes[{i}].{attr}",
                        f"got {value}, as nodes[{first[value]}].{attr}; allowed: unique values",
                    )
                first.setdefault(value, i)
        if len(self.nodes) > self.bind.max_binds:
            yield (
                "nodes",
                f"got {len(self.nodes)} nodes; allowed: at most bind.max_binds = "
                f"{self.bind.max_binds}",
            )


# --- loading ---------------------------------------------------------------------------


def _load(path: str | os.PathLike[str], cls: type[_D]) -> _D:
    source, data = load_toml(path)
    return build(cls, data, source)


def load_edge_config(path: str | os.PathLike[str]) -> EdgeConfig:
    """Load and check an edge daemon configuration (and read its key file).

    Raises
    ------
    ConfigError
        On any unusable key or value, naming file, dotted key and what is allowed.
    """
    return _load(path, EdgeConfig)


def load_cloud_config(path: str | os.PathLike[str]) -> CloudConfig:
    """Load and check a cloud pool configuration (and read every node's key file).

    Raises
    ------
    ConfigError
        On any unusable key or value, naming file, dotted key and what is allowed.
    """
    return _load(path, CloudConfig)


# --- reference documentation -------------------------------------------------------------


def changed_keys(old: DataclassInstance, new: DataclassInstance, where: str = "") -> list[str]:
    """The keys whose values differ between two configurations of one kind, dotted.

    What a reload (SIGHUP) compares: each daemon then applies the keys it can
    change live and names the rest in its log. A list of tables (``[[nodes]]``)
    is one key here; the pool compares its nodes itself, by id.

    Parameters
    ----------
    old, new
        Two configurations (or tables) of the same class.
    where
        Prefix of the keys (the table's own key).
    """
    out: list[str] = []
    for f in fields(old):
        if "spec" not in f.metadata:
            continue
        before, after = getattr(old, f.name), getattr(new, f.name)
        if before == after:
            continue
        key = join(where, toml_name(f))
        if is_dataclass(before) and not isinstance(before, type) and type(before) is type(after):
            out += changed_keys(before, after, key)
        else:
            out.append(key)
    return out


def reference_markdown() -> str:
    """The key reference of both files as Markdown (``docs/configuration.md``)."""
    out: list[str] = []
    for title, cls in (("Edge daemon", EdgeConfig), ("Cloud pool", CloudConfig)):
        out.append(f"### {title}\n")
        for where, rows in reference_rows(cls):
            if not rows:
                continue
            if where.endswith("[]"):
                heading = f"`[[{where[:-2]}]]`"
            else:
                heading = f"`[{where}]`" if where else "top level"
            out.append(f"#### {heading}\n")
            out.append("| key | type and range | default | meaning |")
            out.append("|---|---|---|---|")
            out.extend(rows)
            out.append("")
    return "\n".join(out).rstrip() + "\n"
