"""Edge side of the bind algorithm: the sans-I/O session with the cloud.

The daemon owns the socket and the clock; it feeds :class:`EdgeSession` with
datagrams and ``now`` (float seconds, the edge's monotonic clock) and sends what
comes back, all to the one cloud tuple. After :meth:`EdgeSession.receive` or
at :meth:`EdgeSession.next_timer`, call :meth:`EdgeSession.poll` for the
datagrams that are due. ``docs/session.md`` describes the timers.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from common.defaults import (
    DOWNLINK_VERIFY_BURST,
    DOWNLINK_VERIFY_RATE_PER_S,
    HELLO_INTERVAL_S,
    HELLO_RETRY_MAX_S,
    HELLO_RETRY_S,
    REPLAY_WINDOW,
)
from common.protocol import (
    BindReply,
    Control,
    Direction,
    Drop,
    DropReason,
    Goodbye,
    Hello,
    Keepalive,
    MsgType,
    NetTuple,
    PolicyCode,
    Reject,
    RejectReason,
    Sample,
    TagKey,
    open_datagram,
    peek_control_echo,
    peek_header,
    seal,
)
from common.ratelimit import TokenBucket
from common.replay import ReplayWindow, SendCounter

_NEVER = float("inf")
_DOWN = int(Direction.DOWN)
_CONTROL = int(MsgType.CONTROL)
#: CONTROLs echoing one sample that are authenticated at most: the cloud sends
#: one (a copy of it is a replay, dropped before the HMAC); the second try keeps
#: one forgery that copied the echo from locking the cloud's answer out.
ECHO_TRIES = 2


@dataclass(frozen=True, slots=True)
class Bound:
    """The cloud acknowledged a HELLO."""

    mapped: NetTuple  # the tuple the cloud saw us at
    internal: NetTuple  # our own tuple, as sent in the HELLO
    params: BindReply

    @property
    def nat_detected(self) -> bool:
        """Whether a NAT sits between us and the cloud."""
        return self.mapped != self.internal


@dataclass(frozen=True, slots=True)
class ControlReceived:
    """An authenticated, fresh control sequence answering one of our samples."""

    control: Control
    counter: int


@dataclass(frozen=True, slots=True)
class Rejected:
    """The cloud refused us; a HELLO follows (at once for ``UNKNOWN_NODE``)."""

    reason: RejectReason


@dataclass(frozen=True, slots=True)
class CloudGoodbye:
    """The cloud is going away; HELLOs continue with backoff."""

    reason: int


@dataclass(frozen=True, slots=True)
class Dropped:
    """A datagram refused (also counted in :attr:`EdgeSession.drops`)."""

    reason: DropReason


Event = Bound | ControlReceived | Rejected | CloudGoodbye | Dropped


class EdgeSession:
    """One edge node's session with the cloud.

    Timers: a HELLO at :meth:`start`; again every ``hello_interval_s`` (or half
    the bind lifetime the cloud announced, if shorter); and whenever nothing
    authenticated came back for ``retry_s`` after we sent a HELLO or a sample,
    doubling up to ``retry_max_s`` while the silence lasts. Any authenticated
    reply while bound resets the backoff.

    Parameters
    ----------
    node_id, key_id, key
        Our identity and per-node secret.
    cloud
        The cloud tuple we send to; replies from anywhere else are dropped
        (``WRONG_PEER``).
    internal
        Our own (pre-NAT) tuple, sent in the HELLO.
    sample_period_us
        Ts, sent in the HELLO.
    counter_epoch
        High 32 bits of the uplink counter (see :mod:`common.replay`): pass a
        value that grows across restarts of the daemon, such as wall-clock
        seconds at start, so that the cloud's replay window accepts the new
        process.
    software
        Our version string, at most 16 bytes of UTF-8.
    policy
        Our compensator policy, sent in the HELLO (the cloud refuses delay-aware DDPC
        for an edge that is not ALIGNED: ``REJECT(POLICY_MISMATCH)``).
    hello_interval_s, retry_s, retry_max_s
        The timers above.
    replay_window
        Width of the downlink replay window.
    echo_window
        How many recent samples a control sequence may answer: a control must
        echo the ``k`` and send time of one of them, so a sequence replayed
        from an earlier process or answering a long-gone sample is dropped
        (``STALE``).
    verify_rate_per_s, verify_burst
        Token bucket of the datagrams other than CONTROLs that are authenticated;
        beyond it they are dropped (``RATE_LIMITED``) before the HMAC.

    Before any HMAC, a datagram must pass the cheap checks: its header, our key
    id, a counter the replay window would take and, for a CONTROL, the echo of
    one of our recent samples (a time in nanoseconds nobody off the path can
    guess) that has not used its :data:`ECHO_TRIES` yet. Other types spend a
    token. A flood from the cloud's own address, however fast, thus costs at
    most ``ECHO_TRIES`` HMACs per sample sent plus the bucket's rate, and
    cannot push the cloud's answers out: they are never queued behind it.
    """

    __slots__ = (
        "_backoff",
        "_closed",
        "_cloud",
        "_counter",
        "_drops",
        "_echo_k",
        "_echo_t",
        "_hello_interval",
        "_hello_msg",
        "_internal",
        "_key",
        "_key_id",
        "_keys",
        "_last_heard",
        "_last_hello",
        "_mapped",
        "_params",
        "_refresh_at",
        "_refresh_interval",
        "_retry",
        "_retry_at",
        "_retry_max",
        "_started",
        "_tries",
        "_verify",
        "_window",
    )

    def __init__(
        self,
        *,
        node_id: int,
        key_id: int,
        key: bytes,
        cloud: NetTuple,
        internal: NetTuple,
        sample_period_us: int,
        counter_epoch: int,
        software: str = "",
        policy: PolicyCode = PolicyCode.ALIGNED,
        hello_interval_s: float = HELLO_INTERVAL_S,
        retry_s: float = HELLO_RETRY_S,
        retry_max_s: float = HELLO_RETRY_MAX_S,
        replay_window: int = REPLAY_WINDOW,
        echo_window: int = REPLAY_WINDOW,
        verify_rate_per_s: float = DOWNLINK_VERIFY_RATE_PER_S,
        verify_burst: float = DOWNLINK_VERIFY_BURST,
    ) -> None:
        if not (hello_interval_s > 0 and 0 < retry_s <= retry_max_s):
            raise ValueError(
                f"need hello_interval_s > 0 and 0 < retry_s <= retry_max_s, got "
                f"{hello_interval_s}, {retry_s}, {retry_max_s}"
            )
        if echo_window < 1:
            raise ValueError(f"echo window must be >= 1, got {echo_window}")
        self._hello_msg = Hello(node_id, internal, sample_period_us, software, policy)
        self._key_id = key_id
        self._key = TagKey(key)
        # Seal once now so that a bad identity or tuple fails here, not at the first timer.
        seal(self._hello_msg, key_id=key_id, counter=1, key=self._key, direction=Direction.UP)
        self._keys: Mapping[int, TagKey] = {key_id: self._key}
        self._cloud = cloud
        self._internal = internal
        self._counter = SendCounter(counter_epoch)
        self._window = ReplayWindow(replay_window)
        self._echo_k = [-1] * echo_window
        self._echo_t = [0] * echo_window
        self._tries = [0] * echo_window  # HMACs spent on CONTROLs echoing each sample
        self._verify = TokenBucket(verify_rate_per_s, verify_burst)
        self._hello_interval = hello_interval_s
        self._refresh_interval = hello_interval_s
        self._retry = retry_s
        self._retry_max = retry_max_s
        self._backoff = retry_s
        self._retry_at: float | None = None
        self._refresh_at = float("inf")
        self._last_hello = float("-inf")
        self._last_heard: float | None = None
        self._mapped: NetTuple | None = None
        self._params: BindReply | None = None
        self._started = False
        self._closed = False
        self._drops = dict.fromkeys(DropReason, 0)

    # --- state ---------------------------------------------------------------------

    @property
    def bound(self) -> bool:
        """Whether the cloud's last word was a bind reply (not a reject or goodbye)."""
        return self._params is not None

    @property
    def internal(self) -> NetTuple:
        """Our own tuple."""
        return self._internal

    @property
    def mapped(self) -> NetTuple | None:
        """The tuple the cloud last saw us at (None before the first bind reply)."""
        return self._mapped

    @property
    def nat_detected(self) -> bool | None:
        """Whether the cloud sees another tuple than ours (None before a bind reply)."""
        return None if self._mapped is None else self._mapped != self._internal

    @property
    def params(self) -> BindReply | None:
        """The current bind's parameters, None while unbound."""
        return self._params

    @property
    def last_heard(self) -> float | None:
        """When the last authenticated, fresh datagram from the cloud arrived."""
        return self._last_heard

    @property
    def drops(self) -> Mapping[DropReason, int]:
        """Datagrams dropped so far, per reason."""
        return self._drops

    # --- output ---------------------------------------------------------------------

    def _seal(self, msg: Hello | Sample | Goodbye) -> bytes:
        return seal(
            msg,
            key_id=self._key_id,
            counter=self._counter.next(),
            key=self._key,
            direction=Direction.UP,
        )

    def _hello(self, now: float) -> bytes:
        self._last_hello = now
        self._refresh_at = now + self._refresh_interval
        return self._seal(self._hello_msg)

    def start(self, now: float) -> list[bytes]:
        """Begin: the first HELLO."""
        if self._started:
            raise ValueError("session already started")
        self._started = True
        self._retry_at = now + self._backoff
        return [self._hello(now)]

    def next_timer(self) -> float | None:
        """When :meth:`poll` next has something to send, or None."""
        if not self._started or self._closed:
            return None
        # Asked after every tick and datagram: plain comparisons, no property or min call.
        retry = self._retry_at
        due = self._refresh_at if self._params is not None else _NEVER
        if retry is not None and retry < due:
            return retry
        return None if due == _NEVER else due

    def poll(self, now: float) -> list[bytes]:
        """The datagrams whose timers are due at ``now`` (at most one HELLO)."""
        if not self._started or self._closed:
            return []
        if self._retry_at is not None and now >= self._retry_at:
            hello = self._hello(now)
            self._backoff = min(self._backoff * 2, self._retry_max)
            self._retry_at = now + self._backoff
            return [hello]
        if self.bound and now >= self._refresh_at:
            hello = self._hello(now)
            if self._retry_at is None:
                self._retry_at = now + self._backoff
            return [hello]
        return []

    def sample(self, msg: Sample, now: float) -> bytes:
        """Seal one uplink sample; it arms the no-reply timer."""
        if not self._started or self._closed:
            raise ValueError("sample() needs a started, open session")
        slot = msg.k % len(self._echo_k)
        self._echo_k[slot] = msg.k
        self._echo_t[slot] = msg.t_send_ns
        self._tries[slot] = 0
        if self._retry_at is None:
            self._retry_at = now + self._backoff
        return self._seal(msg)

    def goodbye(self, reason: int = 0) -> bytes:
        """Seal a goodbye and close the session: no timers any more."""
        self._closed = True
        return self._seal(Goodbye(reason))

    # --- input ----------------------------------------------------------------------

    def receive(self, datagram: bytes, source: NetTuple, now: float) -> list[Event]:
        """Process one datagram. Never raises on bad input."""
        # The daemon passes the tuple it was given for its connected socket: identity first.
        if source is not self._cloud and source != self._cloud:
            return self._drop(DropReason.WRONG_PEER)
        # The cheap checks, before any HMAC (see the class's notes).
        head = peek_header(datagram)
        if isinstance(head, Drop):
            return self._drop(head.reason)
        msg_type, direction, key_id, counter = head
        if direction != _DOWN:
            return self._drop(DropReason.BAD_DIRECTION)
        if key_id != self._key_id:
            return self._drop(DropReason.UNKNOWN_KEY)
        if not self._window.check(counter):
            return self._drop(DropReason.REPLAYED)
        if msg_type == _CONTROL:
            k, t_send = peek_control_echo(datagram)
            slot = k % len(self._echo_k)
            if self._echo_k[slot] != k or self._echo_t[slot] != t_send:
                return self._drop(DropReason.STALE)
            if self._tries[slot] >= ECHO_TRIES:
                return self._drop(DropReason.RATE_LIMITED)
            self._tries[slot] += 1
        elif not self._verify.take(now):
            return self._drop(DropReason.RATE_LIMITED)
        opened = open_datagram(datagram, self._keys, Direction.DOWN)
        if isinstance(opened, Drop):
            return self._drop(opened.reason)
        if not self._window.accept(opened.counter):
            return self._drop(DropReason.REPLAYED)
        msg = opened.message
        if type(msg) is Control:  # its echo was checked before the HMAC
            self._heard(now)
            return [ControlReceived(msg, opened.counter)]
        if type(msg) is BindReply:
            self._params = msg
            self._mapped = msg.mapped
            # Re-HELLO well inside the bind lifetime the cloud actually uses.
            half = msg.lifetime_s / 2
            self._refresh_interval = (
                min(self._hello_interval, half) if half > 0 else self._hello_interval
            )
            self._refresh_at = self._last_hello + self._refresh_interval
            self._heard(now)
            return [Bound(msg.mapped, self._internal, msg)]
        if type(msg) is Keepalive:
            self._heard(now)
            return []
        self._last_heard = now
        self._params = None
        if type(msg) is Reject:
            if msg.reason is RejectReason.UNKNOWN_NODE:
                # The cloud is up but lost our bind: HELLO at once, yet at most
                # once per retry_s however many samples it rejects meanwhile.
                self._backoff = self._retry
            self._retry_at = max(now, self._last_hello + self._backoff)
            return [Rejected(msg.reason)]
        assert type(msg) is Goodbye, msg  # open_datagram(DOWN) yields nothing else
        self._retry_at = max(now, self._last_hello + self._backoff)
        return [CloudGoodbye(msg.reason)]

    def _heard(self, now: float) -> None:
        self._last_heard = now
        if self.bound:
            self._retry_at = None
            self._backoff = self._retry

    def _drop(self, reason: DropReason) -> list[Event]:
        self._drops[reason] += 1
        return [Dropped(reason)]
