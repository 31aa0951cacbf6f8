"""A NAPT (network address and port translation) for the WAN emulator (sans-I/O).

In RFC 4787 terms: *endpoint-independent mapping* (one mapped port per internal
``(host, port)``, whatever the destination), *address-dependent filtering* (an
inbound packet is let in only from a remote host the flow has sent to, from any
port of that host), a mapped port drawn at random from a range (like nftables
``masquerade to :20000-29999 random``), and expiry after an idle time refreshed
by traffic in either direction (as Linux conntrack does). A forced
:meth:`Napt.rebind` drops a mapping, as ``conntrack -F`` does, and the next
outbound packet gets a different port.

Like the rest of :mod:`lab.wan`, nothing here reads a clock: every call takes ``now``.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from common.protocol import NetTuple

#: Default idle time after which a NAPT mapping expires: Linux's
#: ``nf_conntrack_udp_timeout_stream`` and the floor of RFC 4787 REQ-5.
IDLE_TIMEOUT_S = 120.0
#: Default range of mapped ports (the real-NAT suite's masquerade range).
PORT_RANGE = (20000, 29999)


@dataclass(frozen=True, slots=True)
class PortMapping:
    """One NAPT mapping: an internal tuple and the public tuple it goes out as."""

    internal: NetTuple
    mapped: NetTuple


@dataclass(frozen=True, slots=True)
class NaptStats:
    """NAPT counters.

    Attributes
    ----------
    active
        Mappings in the table now (expired ones not yet swept included).
    created
        Mappings made.
    expired
        Mappings removed after the idle timeout.
    rebound
        Mappings removed by :meth:`Napt.rebind` / :meth:`Napt.rebind_all`.
    inbound_unknown
        Inbound packets dropped: no live mapping on that port.
    inbound_filtered
        Inbound packets dropped: from a host the flow never sent to.
    exhausted
        Outbound packets dropped: every port of the range taken.
    port_conflicts
        Mapped ports the caller could not use (see :meth:`Napt.port_unavailable`).
    """

    active: int
    created: int
    expired: int
    rebound: int
    inbound_unknown: int
    inbound_filtered: int
    exhausted: int
    port_conflicts: int


class _Entry:
    __slots__ = ("last_seen", "mapping", "remotes")

    def __init__(self, mapping: PortMapping, now: float) -> None:
        self.mapping = mapping
        self.last_seen = now
        self.remotes: set[str] = set()


class Napt:
    """A NAPT: endpoint-independent mapping, address-dependent filtering, random ports.

    Parameters
    ----------
    public_host
        The router's outside address, the host of every mapped tuple.
    port_range
        Inclusive range mapped ports are drawn from.
    idle_timeout
        A mapping with no packet either way for this long (s) expires.
    rng
        Source of the port draws.

    Notes
    -----
    Removed mappings (expired, rebound, unusable) are queued for
    :meth:`take_ended`, so the caller can release whatever it holds for them
    (the relay closes the mapped port's socket).
    """

    def __init__(
        self,
        public_host: str,
        port_range: tuple[int, int] = PORT_RANGE,
        idle_timeout: float = IDLE_TIMEOUT_S,
        rng: random.Random | None = None,
    ) -> None:
        lo, hi = port_range
        if not 1 <= lo <= hi <= 0xFFFF:
            raise ValueError(f"port range must satisfy 1 <= low <= high <= 65535, got {lo}-{hi}")
        if not (math.isfinite(idle_timeout) and idle_timeout > 0.0):
            raise ValueError(f"idle_timeout must be > 0 s, got {idle_timeout!r}")
        self.public_host = public_host
        self.port_range = (lo, hi)
        self.idle_timeout = idle_timeout
        self._rng = rng if rng is not None else random.Random()
        self._by_internal: dict[NetTuple, _Entry] = {}
        self._by_port: dict[int, _Entry] = {}
        # The port each flow last had, avoided for its next mapping so that a forced
        # rebinding is always visible as a new tuple (a real NAT may, rarely, reuse it).
        self._previous: dict[NetTuple, int] = {}
        self._ended: list[PortMapping] = []
        self._created = 0
        self._expired = 0
        self._rebound = 0
        self._inbound_unknown = 0
        self._inbound_filtered = 0
        self._exhausted = 0
        self._port_conflicts = 0

    def outbound(self, internal: NetTuple, remote: NetTuple, now: float) -> PortMapping | None:
        """Translate a packet from ``internal`` to ``remote``: find or make its mapping.

        Returns
        -------
        PortMapping or None
            The mapping the packet leaves by; ``None`` (counted) if the port
            range is exhausted and the packet must be dropped.
        """
        entry = self._by_internal.get(internal)
        if entry is not None and now - entry.last_seen >= self.idle_timeout:
            self._remove(entry)
            self._expired += 1
            entry = None
        if entry is None:
            port = self._free_port(self._previous.pop(internal, None))
            if port is None:
                self._exhausted += 1
                return None
            entry = _Entry(PortMapping(internal, NetTuple(self.public_host, port)), now)
            self._by_internal[internal] = entry
            self._by_port[port] = entry
            self._created += 1
        entry.last_seen = now
        entry.remotes.add(remote.host)
        return entry.mapping

    def inbound(self, mapped_port: int, remote: NetTuple, now: float) -> NetTuple | None:
        """Translate a packet from ``remote`` to a mapped port.

        Returns
        -------
        NetTuple or None
            The internal tuple to deliver to; ``None`` (counted) if no live
            mapping has that port or the flow never sent to ``remote``'s host.
        """
        entry = self._by_port.get(mapped_port)
        if entry is not None and now - entry.last_seen >= self.idle_timeout:
            self._remove(entry)
            self._expired += 1
            entry = None
        if entry is None:
            self._inbound_unknown += 1
            return None
        if remote.host not in entry.remotes:
            self._inbound_filtered += 1
            return None
        entry.last_seen = now
        return entry.mapping.internal

    def expire(self, now: float) -> None:
        """Remove every mapping idle for the timeout (queued for :meth:`take_ended`)."""
        for entry in [e for e in self._by_port.values() if now - e.last_seen >= self.idle_timeout]:
            self._remove(entry)
            self._expired += 1

    def rebind(self, internal: NetTuple) -> bool:
        """Drop the mapping of ``internal``; its next packet gets a new port.

        Returns
        -------
        bool
            Whether the flow had a mapping.
        """
        entry = self._by_internal.get(internal)
        if entry is None:
            return False
        self._remove(entry)
        self._rebound += 1
        return True

    def rebind_all(self) -> int:
        """Drop every mapping (``conntrack -F``); returns how many there were."""
        internals = list(self._by_internal)
        for internal in internals:
            self.rebind(internal)
        return len(internals)

    def port_unavailable(self, internal: NetTuple) -> None:
        """Drop a mapping just made whose port the caller cannot use (e.g. bound elsewhere)."""
        entry = self._by_internal.get(internal)
        if entry is not None:
            self._remove(entry)
            self._port_conflicts += 1

    def mapping(self, internal: NetTuple) -> PortMapping | None:
        """The mapping of ``internal`` in the table, if any (expiry not checked)."""
        entry = self._by_internal.get(internal)
        return entry.mapping if entry is not None else None

    def mappings(self) -> list[PortMapping]:
        """Every mapping in the table."""
        return [entry.mapping for entry in self._by_internal.values()]

    def take_ended(self) -> list[PortMapping]:
        """Mappings removed since the last call, oldest first."""
        ended, self._ended = self._ended, []
        return ended

    def stats(self) -> NaptStats:
        """The counters so far."""
        return NaptStats(
            active=len(self._by_internal),
            created=self._created,
            expired=self._expired,
            rebound=self._rebound,
            inbound_unknown=self._inbound_unknown,
            inbound_filtered=self._inbound_filtered,
            exhausted=self._exhausted,
            port_conflicts=self._port_conflicts,
        )

    def _remove(self, entry: _Entry) -> None:
        mapping = entry.mapping
        del self._by_internal[mapping.internal]
        del self._by_port[mapping.mapped.port]
        self._previous[mapping.internal] = mapping.mapped.port
        self._ended.append(mapping)

    def _free_port(self, avoid: int | None) -> int | None:
        lo, hi = self.port_range
        taken = self._by_port
        # Random probes are O(1) while the range is mostly free; the scan below
        # only runs when it is nearly full.
        for _ in range(32):
            port = self._rng.randint(lo, hi)
            if port not in taken and port != avoid:
                return port
        free = [p for p in range(lo, hi + 1) if p not in taken and p != avoid]
        return self._rng.choice(free) if free else None
