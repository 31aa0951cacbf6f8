"""Cloud side of the bind algorithm (the paper's Algorithm 3, made trustworthy).

Three layers, each pure and sans-I/O (``now`` is float seconds on the caller's
monotonic clock, never read here):

* :class:`SourceLimiter` (a :class:`~common.ratelimit.TokenBucket` per hashed
  source) bounds how much *unauthenticated* traffic is even authenticated.
* :class:`BindTable` maps the NAT-mapped tuple to the node and back. Only the
  front's authenticated path calls it, so unauthenticated traffic cannot
  allocate in it.
* :class:`CloudEndpoint` composes both with the codec and one replay window per
  node uplink: datagrams in, typed events out, and sealed datagrams for the
  downlink addressed to the node's current mapped tuple.

``docs/session.md`` describes the bind lifecycle as a whole.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass

from common.defaults import (
    BIND_LIFETIME_S,
    BIND_TABLE_MAX,
    REPLAY_WINDOW,
    UNAUTH_BURST,
    UNAUTH_LIMITER_SLOTS,
    UNAUTH_RATE_PER_S,
)
from common.protocol import (
    BindReply,
    Direction,
    Drop,
    DropReason,
    Goodbye,
    Hello,
    Message,
    NetTuple,
    Packet,
    Reject,
    RejectReason,
    Sample,
    TagKey,
    open_datagram,
    peek_key_id,
    seal,
)
from common.ratelimit import TokenBucket
from common.replay import ReplayWindow, SendCounter

# --- unauthenticated-traffic limiter ---------------------------------------------


class SourceLimiter:
    """Per-source token buckets in a fixed array, indexed by a hash of the tuple.

    Why a fixed hashed array and not an LRU map of buckets: a flood of spoofed
    random tuples would give every new tuple a fresh, full bucket in an LRU (the
    flood evicts its own history), so an LRU bounds memory but not work. A fixed
    array bounds both: memory is ``slots`` buckets from the start, and however
    many tuples a flood uses, at most ``slots * (burst + rate * t)`` packets
    reach the HMAC in ``t`` seconds. The price is that a legitimate unbound
    source sharing a slot with a flooder is limited with it. The index uses
    Python's ``hash`` of the tuple, which for the host string is SipHash keyed
    per process (``PYTHONHASHSEED``), so a remote sender cannot aim at a slot.

    Parameters
    ----------
    slots
        Number of buckets.
    rate, burst
        Each bucket's rate (per second) and capacity.
    """

    __slots__ = ("_buckets",)

    def __init__(
        self,
        slots: int = UNAUTH_LIMITER_SLOTS,
        rate: float = UNAUTH_RATE_PER_S,
        burst: float = UNAUTH_BURST,
    ) -> None:
        if slots < 1:
            raise ValueError(f"limiter needs at least one slot, got {slots}")
        self._buckets = tuple(TokenBucket(rate, burst) for _ in range(slots))

    @property
    def slots(self) -> int:
        """Number of buckets (fixed for the limiter's life)."""
        return len(self._buckets)

    def allow(self, source: NetTuple, now: float) -> bool:
        """Spend one token from ``source``'s bucket; False if it is empty."""
        return self._buckets[hash(source) % len(self._buckets)].take(now)


# --- bind table ------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BindCreated:
    """An authenticated HELLO from a node without a bind created one."""

    node_id: int
    mapped: NetTuple
    internal: NetTuple


@dataclass(frozen=True, slots=True)
class BindRenewed:
    """An authenticated HELLO refreshed the bind at its tuple.

    Other packets renew silently (counted in :attr:`BindTable.renewals`): one
    event per 50 Hz sample would swamp telemetry with nothing new.
    """

    node_id: int
    mapped: NetTuple
    internal: NetTuple


@dataclass(frozen=True, slots=True)
class BindMoved:
    """A newer authenticated packet came from a new tuple (NAT rebinding)."""

    node_id: int
    old: NetTuple
    new: NetTuple


@dataclass(frozen=True, slots=True)
class BindExpired:
    """No authenticated packet for the bind lifetime."""

    node_id: int
    mapped: NetTuple


@dataclass(frozen=True, slots=True)
class BindEvicted:
    """A bind was dropped to make room.

    ``displaced_by`` is None for an LRU eviction (the table was full), or the
    node that now authenticates from this mapped tuple (the NAT gave the port to
    another node).
    """

    node_id: int
    mapped: NetTuple
    displaced_by: int | None


BindEvent = BindCreated | BindRenewed | BindMoved | BindExpired | BindEvicted


@dataclass(frozen=True, slots=True)
class BindInfo:
    """A snapshot of one bind."""

    node_id: int
    mapped: NetTuple
    internal: NetTuple
    created: float
    renewed: float
    last_counter: int  # highest counter accepted while bound


@dataclass(slots=True)
class _Bind:
    # Mutable on purpose: renewed at 50 Hz per node, and a frozen copy per
    # packet is exactly the allocation the hot path avoids.
    node_id: int
    mapped: NetTuple
    internal: NetTuple
    created: float
    renewed: float
    last_counter: int


class BindTable:
    """Bounded map NAT-mapped tuple <-> node, expiring idle binds.

    The table trusts its caller: every mutating call stands for an
    authenticated packet (the :class:`CloudEndpoint` guarantees that).
    Binds are kept in renewal order, so the least recently used bind is both
    the first to expire and the LRU eviction victim; :meth:`expire` is O(1)
    amortised.

    Parameters
    ----------
    lifetime
        Seconds after the last authenticated packet at which a bind expires.
    max_binds
        Most binds kept; creating one more evicts the least recently renewed.
    """

    __slots__ = (
        "_binds",
        "_by_tuple",
        "_lifetime",
        "_max",
        "_next_expiry",
        "created",
        "evicted",
        "expired",
        "moved",
        "renewals",
    )

    def __init__(self, lifetime: float = BIND_LIFETIME_S, max_binds: int = BIND_TABLE_MAX) -> None:
        if not lifetime > 0:
            raise ValueError(f"bind lifetime must be > 0 s, got {lifetime}")
        if max_binds < 1:
            raise ValueError(f"bind table needs room for one bind, got {max_binds}")
        self._lifetime = lifetime
        self._max = max_binds
        self._binds: OrderedDict[int, _Bind] = OrderedDict()
        self._by_tuple: dict[NetTuple, int] = {}
        # A lower bound on every bind's expiry time (renewals only push
        # expiries later), so the hot path tests one float.
        self._next_expiry = float("inf")
        self.created = 0
        self.renewals = 0
        self.moved = 0
        self.expired = 0
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._binds)

    def __contains__(self, node_id: object) -> bool:
        return node_id in self._binds

    @property
    def lifetime(self) -> float:
        """Bind lifetime in seconds."""
        return self._lifetime

    @property
    def next_expiry(self) -> float:
        """Time at or before which the next bind may expire (inf if empty)."""
        return self._next_expiry

    def node_at(self, mapped: NetTuple) -> int | None:
        """The node bound at ``mapped``, if any (expiry is :meth:`expire`'s job)."""
        return self._by_tuple.get(mapped)

    def get(self, node_id: int) -> BindInfo | None:
        """A snapshot of ``node_id``'s bind, or None."""
        b = self._binds.get(node_id)
        if b is None:
            return None
        return BindInfo(b.node_id, b.mapped, b.internal, b.created, b.renewed, b.last_counter)

    def mapped_of(self, node_id: int, now: float) -> NetTuple | None:
        """Where to send to ``node_id`` at ``now``: its mapped tuple if the bind is live."""
        b = self._binds.get(node_id)
        if b is None or now >= b.renewed + self._lifetime:
            return None
        return b.mapped

    def create(
        self, node_id: int, mapped: NetTuple, internal: NetTuple, counter: int, now: float
    ) -> list[BindEvent]:
        """Bind ``node_id`` at ``mapped`` (an authenticated HELLO from an unbound node).

        Returns
        -------
        list
            An eviction of the node previously at ``mapped`` and/or of the LRU
            bind if the table was full, then :class:`BindCreated`.
        """
        if node_id in self._binds:
            raise ValueError(f"node {node_id} is already bound; move or renew it")
        events: list[BindEvent] = []
        occupant = self._by_tuple.get(mapped)
        if occupant is not None:
            self._drop(occupant)
            events.append(BindEvicted(occupant, mapped, node_id))
        if len(self._binds) >= self._max:
            victim, old = self._binds.popitem(last=False)
            del self._by_tuple[old.mapped]
            self.evicted += 1
            events.append(BindEvicted(victim, old.mapped, None))
        self._binds[node_id] = _Bind(node_id, mapped, internal, now, now, counter)
        self._by_tuple[mapped] = node_id
        self._next_expiry = min(self._next_expiry, now + self._lifetime)
        self.created += 1
        events.append(BindCreated(node_id, mapped, internal))
        return events

    def renew(self, node_id: int, counter: int, now: float) -> None:
        """An authenticated packet of ``node_id`` came from its bound tuple."""
        b = self._binds[node_id]
        b.renewed = now
        if counter > b.last_counter:
            b.last_counter = counter
        self._binds.move_to_end(node_id)
        self.renewals += 1

    def rehello(self, node_id: int, internal: NetTuple, counter: int, now: float) -> BindRenewed:
        """An authenticated HELLO of ``node_id`` came from its bound tuple."""
        self.renew(node_id, counter, now)
        b = self._binds[node_id]
        b.internal = internal
        return BindRenewed(node_id, b.mapped, internal)

    def move(
        self,
        node_id: int,
        new: NetTuple,
        counter: int,
        now: float,
        internal: NetTuple | None = None,
    ) -> list[BindEvent]:
        """Move ``node_id``'s bind to ``new`` if ``counter`` is newer than its last.

        The old tuple is forgotten, so it stops being accepted. ``internal`` is
        set when the moving packet is a HELLO.

        Returns
        -------
        list
            Empty if refused (the counter is not newer); else an eviction of a
            node previously at ``new`` if any, then :class:`BindMoved`.
        """
        b = self._binds[node_id]
        if counter <= b.last_counter:
            return []
        events: list[BindEvent] = []
        occupant = self._by_tuple.get(new)
        if occupant is not None:
            self._drop(occupant)
            events.append(BindEvicted(occupant, new, node_id))
        old = b.mapped
        del self._by_tuple[old]
        self._by_tuple[new] = node_id
        b.mapped = new
        if internal is not None:
            b.internal = internal
        self.renew(node_id, counter, now)
        self.moved += 1
        events.append(BindMoved(node_id, old, new))
        return events

    def remove(self, node_id: int) -> BindInfo | None:
        """Drop ``node_id``'s bind (the edge said goodbye); its last snapshot or None."""
        info = self.get(node_id)
        if info is not None:
            self._drop(node_id)
        return info

    def expire(self, now: float) -> list[BindExpired]:
        """Remove every bind idle for at least the lifetime at ``now``."""
        expired: list[BindExpired] = []
        binds = self._binds
        while binds:
            node_id, b = next(iter(binds.items()))
            if now < b.renewed + self._lifetime:
                self._next_expiry = b.renewed + self._lifetime
                return expired
            binds.popitem(last=False)
            del self._by_tuple[b.mapped]
            self.expired += 1
            expired.append(BindExpired(node_id, b.mapped))
        self._next_expiry = float("inf")
        return expired

    def _drop(self, node_id: int) -> None:
        b = self._binds.pop(node_id)
        del self._by_tuple[b.mapped]


# --- the front's state machine -----------------------------------------------------


@dataclass(frozen=True, slots=True)
class HelloReceived:
    """An authenticated HELLO; answer it with :meth:`CloudEndpoint.reply_bind`."""

    node_id: int
    source: NetTuple
    hello: Hello
    counter: int


@dataclass(frozen=True, slots=True)
class SampleReceived:
    """An authenticated, fresh sample from the node's bound tuple."""

    node_id: int
    source: NetTuple
    packet: Packet


@dataclass(frozen=True, slots=True)
class KeepaliveReceived:
    """An authenticated keepalive (it renewed the bind)."""

    node_id: int
    source: NetTuple
    packet: Packet


@dataclass(frozen=True, slots=True)
class GoodbyeReceived:
    """The edge said goodbye; its bind is gone."""

    node_id: int
    source: NetTuple
    reason: int


@dataclass(frozen=True, slots=True)
class RebindRequired:
    """An authenticated packet of a node that has no bind (cloud restart, expiry).

    Counted as an ``UNBOUND`` drop. Answer it with :meth:`CloudEndpoint.reject`
    (reason ``UNKNOWN_NODE``) so that the edge sends a HELLO at once.
    """

    node_id: int
    source: NetTuple


@dataclass(frozen=True, slots=True)
class Dropped:
    """A datagram refused (also counted in :attr:`CloudEndpoint.drops`)."""

    reason: DropReason
    source: NetTuple
    key_id: int | None


Event = (
    HelloReceived
    | SampleReceived
    | KeepaliveReceived
    | GoodbyeReceived
    | RebindRequired
    | Dropped
    | BindEvent
)


class _Node:
    """Per-node state that outlives binds: the replay window must survive expiry."""

    __slots__ = ("downlink", "key_id", "node_id", "window")

    def __init__(self, node_id: int, key_id: int, window: int, epoch: int) -> None:
        self.node_id = node_id
        self.key_id = key_id  # the key the node used last; the downlink uses it too
        self.window = ReplayWindow(window)
        self.downlink = SendCounter(epoch)


class CloudEndpoint:
    """The cloud front's sans-I/O state machine: one instance per UDP socket.

    Order of work in :meth:`receive`, cheapest first: structure check (no
    crypto); for a source with no bind, key id known and the source's token
    bucket (bound sources skip the bucket); HMAC; the node's uplink replay
    window; the bind table. Nothing before the HMAC changes state except the
    token bucket.

    Parameters
    ----------
    keys
        Key id -> (node id, secret). A node may have several key ids (rotation).
    counter_epoch
        Epoch of every downlink counter (see :mod:`common.replay`); must grow
        across restarts of the cloud, e.g. wall-clock seconds at start, or the
        edges would drop the restarted cloud's packets as replays.
    lifetime_s
        Bind lifetime (at most 65535 s, as the bind reply carries it in 16 bits).
    max_binds
        Bind table bound.
    replay_window
        Width of each node's uplink replay window.
    limiter
        Limiter for unbound sources; one with the defaults if None.
    """

    __slots__ = ("_by_key", "_drops", "_limiter", "_nodes", "_secrets", "_table")

    def __init__(
        self,
        keys: Mapping[int, tuple[int, bytes]],
        *,
        counter_epoch: int,
        lifetime_s: float = BIND_LIFETIME_S,
        max_binds: int = BIND_TABLE_MAX,
        replay_window: int = REPLAY_WINDOW,
        limiter: SourceLimiter | None = None,
    ) -> None:
        if not 1 <= lifetime_s <= 0xFFFF:
            raise ValueError(f"bind lifetime {lifetime_s} s outside 1..65535")
        self._table = BindTable(lifetime_s, max_binds)
        self._limiter = limiter if limiter is not None else SourceLimiter()
        self._secrets: dict[int, TagKey] = {}
        self._by_key: dict[int, _Node] = {}
        self._nodes: dict[int, _Node] = {}
        for key_id, (node_id, secret) in keys.items():
            if not 0 <= key_id <= 0xFFFF_FFFF:
                raise ValueError(f"key id {key_id} is not 32-bit")
            if len(secret) < 16:
                raise ValueError(f"key {key_id} is shorter than 16 bytes")
            node = self._nodes.get(node_id)
            if node is None:
                node = _Node(node_id, key_id, replay_window, counter_epoch)
                self._nodes[node_id] = node
            self._secrets[key_id] = TagKey(secret)
            self._by_key[key_id] = node
        self._drops = dict.fromkeys(DropReason, 0)

    @property
    def table(self) -> BindTable:
        """The bind table (read it; only this endpoint changes it)."""
        return self._table

    @property
    def limiter(self) -> SourceLimiter:
        """The limiter applied to unbound sources."""
        return self._limiter

    @property
    def drops(self) -> Mapping[DropReason, int]:
        """Datagrams dropped so far, per reason."""
        return self._drops

    def next_timer(self) -> float | None:
        """When :meth:`poll` next has work (a bind may expire), or None."""
        t = self._table.next_expiry
        return None if t == float("inf") else t

    def poll(self, now: float) -> list[Event]:
        """Expire idle binds."""
        return list(self._table.expire(now))

    def receive(self, datagram: bytes, source: NetTuple, now: float) -> list[Event]:
        """Process one datagram from ``source``. Never raises on bad input.

        Returns
        -------
        list
            Any binds that expired by ``now``, then the events of this datagram.
        """
        table = self._table
        events: list[Event] = list(table.expire(now)) if now >= table.next_expiry else []
        bound = table.node_at(source)
        if bound is None:
            peeked = peek_key_id(datagram)
            if isinstance(peeked, Drop):
                return self._drop(events, peeked.reason, source, peeked.key_id)
            if peeked not in self._secrets:
                return self._drop(events, DropReason.UNKNOWN_KEY, source, peeked)
            if not self._limiter.allow(source, now):
                return self._drop(events, DropReason.RATE_LIMITED, source, peeked)
        opened = open_datagram(datagram, self._secrets, Direction.UP)
        if isinstance(opened, Drop):
            return self._drop(events, opened.reason, source, opened.key_id)
        node = self._by_key[opened.key_id]
        node_id = node.node_id
        msg = opened.message
        if type(msg) is Hello and msg.node_id != node_id:
            # The key holder claims another node's id: authentic but inconsistent.
            return self._drop(events, DropReason.OUT_OF_RANGE, source, opened.key_id)
        counter = opened.counter
        if bound == node_id:
            if not node.window.accept(counter):
                return self._drop(events, DropReason.REPLAYED, source, opened.key_id)
            node.key_id = opened.key_id
            if type(msg) is Sample:  # the hot path: 50 Hz per node
                table.renew(node_id, counter, now)
                events.append(SampleReceived(node_id, source, opened))
                return events
            if type(msg) is Hello:
                events.append(table.rehello(node_id, msg.internal, counter, now))
                events.append(HelloReceived(node_id, source, msg, counter))
                return events
            return self._deliver_other(events, node_id, opened, source, now)
        return self._off_bind(events, node, opened, source, now)

    def _off_bind(
        self, events: list[Event], node: _Node, opened: Packet, source: NetTuple, now: float
    ) -> list[Event]:
        """An authenticated packet from a tuple that is not the node's bind."""
        node_id = node.node_id
        window = node.window
        counter = opened.counter
        msg = opened.message
        has_bind = node_id in self._table
        if has_bind or type(msg) is Hello:
            # Creating or moving a bind takes a counter newer than any accepted:
            # an old packet replayed from elsewhere must not steal the bind.
            if counter <= window.top:
                reason = DropReason.STALE if window.check(counter) else DropReason.REPLAYED
                return self._drop(events, reason, source, opened.key_id)
            window.accept(counter)
            node.key_id = opened.key_id
            if type(msg) is Hello:
                if has_bind:
                    events.extend(self._table.move(node_id, source, counter, now, msg.internal))
                else:
                    events.extend(self._table.create(node_id, source, msg.internal, counter, now))
                events.append(HelloReceived(node_id, source, msg, counter))
                return events
            if type(msg) is Goodbye:
                return self._deliver_other(events, node_id, opened, source, now)
            events.extend(self._table.move(node_id, source, counter, now))
            if type(msg) is Sample:
                events.append(SampleReceived(node_id, source, opened))
            else:
                events.append(KeepaliveReceived(node_id, source, opened))
            return events
        if not window.accept(counter):
            return self._drop(events, DropReason.REPLAYED, source, opened.key_id)
        node.key_id = opened.key_id
        self._drops[DropReason.UNBOUND] += 1
        if type(msg) is Goodbye:
            # Nothing to close, and answering a goodbye would only invite a loop.
            events.append(Dropped(DropReason.UNBOUND, source, opened.key_id))
        else:
            events.append(RebindRequired(node_id, source))
        return events

    def _deliver_other(
        self, events: list[Event], node_id: int, opened: Packet, source: NetTuple, now: float
    ) -> list[Event]:
        """A keepalive from the bound tuple, or a goodbye from it or newer than any accepted."""
        msg = opened.message
        if type(msg) is Goodbye:
            self._table.remove(node_id)
            events.append(GoodbyeReceived(node_id, source, msg.reason))
        else:
            self._table.renew(node_id, opened.counter, now)
            events.append(KeepaliveReceived(node_id, source, opened))
        return events

    def _drop(
        self, events: list[Event], reason: DropReason, source: NetTuple, key_id: int | None
    ) -> list[Event]:
        self._drops[reason] += 1
        events.append(Dropped(reason, source, key_id))
        return events

    def _node(self, node_id: int) -> _Node:
        node = self._nodes.get(node_id)
        if node is None:
            raise ValueError(f"no key for node {node_id}")
        return node

    def _seal(self, node: _Node, message: Message) -> bytes:
        return seal(
            message,
            key_id=node.key_id,
            counter=node.downlink.next(),
            key=self._secrets[node.key_id],
            direction=Direction.DOWN,
        )

    def send(self, node_id: int, message: Message, now: float) -> tuple[bytes, NetTuple] | None:
        """Seal ``message`` for ``node_id`` and address it to its current mapped tuple.

        Returns
        -------
        tuple or None
            The datagram and where to send it, or None if the node has no live
            bind at ``now`` (it expired, moved out or never came: nothing to do,
            the edge will HELLO again).

        Raises
        ------
        ValueError
            For a node without a key or a message that cannot travel down.
        """
        node = self._node(node_id)
        mapped = self._table.mapped_of(node_id, now)
        if mapped is None:
            return None
        return self._seal(node, message), mapped

    def reply_bind(
        self,
        node_id: int,
        now: float,
        *,
        horizon: int,
        columns: int,
        sample_period_us: int,
        lam: float,
    ) -> tuple[bytes, NetTuple] | None:
        """Answer a HELLO with the mapped tuple the cloud observed (as STUN does),
        the bind lifetime and the session parameters. None as in :meth:`send`."""
        node = self._node(node_id)
        mapped = self._table.mapped_of(node_id, now)
        if mapped is None:
            return None
        lifetime = int(self._table.lifetime)
        reply = BindReply(mapped, lifetime, horizon, columns, sample_period_us, lam)
        return self._seal(node, reply), mapped

    def reject(self, node_id: int, reason: RejectReason) -> bytes:
        """An authenticated reject for ``node_id``.

        Authenticated on purpose: an unauthenticated reject could be spoofed by
        anyone to make edges re-bind at will. Send it to the source of the
        :class:`RebindRequired` that asked for it. That cannot be turned into a
        reflector: each reject answers one authenticated packet never seen
        before (the replay window refuses repeats), and a reject is smaller than
        any uplink packet.
        """
        return self._seal(self._node(node_id), Reject(reason))
