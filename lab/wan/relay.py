"""``dpccs-wan``: a user-space NAPT router with WAN impairment, as a UDP relay.

For machines without netem or root: edges send to the relay's *inside* address
instead of the cloud, and the relay behaves like the NAT router and the
Internet between them::

    edge 127.0.0.1:5000 --> inside 127.0.0.1:40000   [NAPT + impairment]
                            outside 127.0.0.2:2xxxx --> cloud 127.0.0.1:47000

* Each distinct edge source tuple is one internal flow. It leaves from its own
  outside socket, bound on ``outside_host`` to the mapped port the
  :class:`~lab.wan.napt.Napt` drew from the port range, so the cloud sees the
  mapped tuple, never the internal one. Replies to a mapped port are passed
  back to the internal tuple from the inside socket.
* The path is edge -> NAT -> WAN -> cloud: an uplink packet is translated when
  it arrives and delayed after, so a packet in flight at a rebinding still
  reaches the cloud from the old mapped port (the old socket lingers for
  :data:`RETIRED_LINGER_S`). A downlink packet is delayed first and filtered
  by the NAT on delivery, so replies in flight to a mapping that has since
  expired or been rebound are dropped and counted, as a real NAT drops them.
* Each flow has its own pair of :class:`~lab.wan.impairments.Impairment` (one path per
  edge, like the paper's single plant), seeded from ``seed`` and the order in
  which the flows appeared; outages count from the relay's start and hit every
  flow at once.
* Deliveries are scheduled on the event loop and checked against
  :func:`time.monotonic` when they fire; one that fires early (uvloop's timers
  have millisecond resolution) is put back, so no packet is ever delivered
  sooner than its emulated delay.

:class:`WanRelay` is the library form (``async with WanRelay(...) as relay``);
:func:`main` is the CLI, which reads control lines on stdin::

    rebind | rebind HOST:PORT | outage SECONDS | stats | quit

answered on stdout with ``ok <word> ...``, ``stats {json}`` or ``error <text>``.
Stdlib only (uvloop when installed), like the edge side it stands beside.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import ipaddress
import json
import math
import os
import random
import signal
import socket
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TextIO

from common.config import ConfigError
from common.protocol import NetTuple
from lab.wan.impairments import Impairment, LinkStats, combined_stats
from lab.wan.napt import IDLE_TIMEOUT_S, PORT_RANGE, Napt, NaptStats
from lab.wan.profiles import PROFILES, Profile, get_profile, load_profiles

#: How long the socket of an ended mapping stays open: it delivers the uplink
#: packets still in flight and lets the NAT count (and drop) late replies to it.
RETIRED_LINGER_S = 2.0
_MAX_DATAGRAM = 65535
# Datagrams read per readiness callback, so one busy socket cannot starve the others.
_RECV_BATCH = 64
# A mapped port already bound by another process is skipped; give up after this many.
_BIND_ATTEMPTS = 8
_READ_CHUNK = 4096


@dataclass(frozen=True, slots=True)
class FlowStats:
    """One internal flow: its tuples as ``host:port`` text and its two directions."""

    internal: str
    mapped: str | None  # None while it has no mapping (expired, rebound, not yet resent)
    uplink: LinkStats
    downlink: LinkStats


@dataclass(frozen=True, slots=True)
class RelayStats:
    """Everything the relay counted.

    Attributes
    ----------
    profile
        Name of the profile applied.
    uptime_s
        Seconds since :meth:`WanRelay.start`.
    uplink, downlink
        Every flow's direction added together.
    napt
        The NAT's counters.
    flows
        Per internal flow, in order of appearance.
    send_errors
        Datagrams the OS refused to send (full buffer, unreachable).
    """

    profile: str
    uptime_s: float
    uplink: LinkStats
    downlink: LinkStats
    napt: NaptStats
    flows: tuple[FlowStats, ...]
    send_errors: int


class _Outside:
    """The socket of one mapped port."""

    __slots__ = ("closed", "flow", "in_flight", "linger_until", "port", "retired", "sock")

    def __init__(self, sock: socket.socket, port: int, flow: _Flow) -> None:
        self.sock = sock
        self.port = port
        self.flow = flow
        self.in_flight = 0  # uplink packets scheduled to leave from it
        self.retired = False
        self.linger_until = math.inf
        self.closed = False


class _Flow:
    """One internal flow: its path (two impairments) and its current outside socket."""

    __slots__ = ("down", "internal", "outside", "up")

    def __init__(self, internal: NetTuple, up: Impairment, down: Impairment) -> None:
        self.internal = internal
        self.up = up
        self.down = down
        self.outside: _Outside | None = None


def _family(host: str) -> socket.AddressFamily:
    return socket.AF_INET6 if ipaddress.ip_address(host).version == 6 else socket.AF_INET


class WanRelay:
    """A NAPT router plus WAN impairment between edges and one cloud address.

    Parameters
    ----------
    inside
        Address the edges send to (numeric host; port 0 picks a free one, see
        :attr:`inside_address`).
    cloud
        Where every flow is forwarded (numeric host).
    outside_host
        The router's public address: the host of every mapped tuple. Any
        127.x.y.z works on Linux loopback, so ``127.0.0.2`` makes the mapped
        tuple differ from the internal one in host as well as port.
    profile
        Impairment of both directions.
    seed
        Seed of every random draw (ports, delays, losses).
    port_range
        Inclusive range of mapped ports.
    idle_timeout
        A mapping idle this long (s) expires.
    outages
        Extra blackouts ``(start_s, length_s)`` after start, both directions.
    """

    def __init__(
        self,
        inside: NetTuple,
        cloud: NetTuple,
        outside_host: str,
        profile: Profile,
        *,
        seed: int = 0,
        port_range: tuple[int, int] = PORT_RANGE,
        idle_timeout: float = IDLE_TIMEOUT_S,
        outages: Sequence[tuple[float, float]] = (),
    ) -> None:
        if _family(outside_host) != _family(cloud.host):
            raise ValueError(f"outside host {outside_host} and cloud {cloud} differ in IP version")
        self.profile = profile
        self._inside_request = inside
        self._cloud = cloud
        self._outside_host = outside_host
        self._seed = seed
        self._napt = Napt(outside_host, port_range, idle_timeout, random.Random(f"{seed}:napt"))
        self._sweep_interval = min(1.0, idle_timeout / 4)
        self._relative_outages = list(outages)
        # Not loop.time(): uvloop's is a cached millisecond clock, too coarse to hold
        # delays of a few ms to their lower bound.
        self._clock: Callable[[], float] = time.monotonic
        self._epoch = math.nan
        self._outages: list[tuple[float, float]] = []  # absolute, for flows yet to appear
        self._flows: dict[NetTuple, _Flow] = {}
        self._outside: set[_Outside] = set()
        self._inside: socket.socket | None = None
        self._inside_address: NetTuple | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sweeper: asyncio.TimerHandle | None = None
        self._send_errors = 0

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> NetTuple:
        """Bind the inside socket and start relaying (needs a running event loop).

        Returns
        -------
        NetTuple
            The inside address edges must send to.

        Raises
        ------
        OSError
            If the inside address cannot be bound.
        """
        self._loop = asyncio.get_running_loop()
        sock = socket.socket(_family(self._inside_request.host), socket.SOCK_DGRAM)
        try:
            sock.bind((self._inside_request.host, self._inside_request.port))
        except OSError:
            sock.close()
            raise
        sock.setblocking(False)
        self._inside = sock
        host, port = sock.getsockname()[:2]
        self._inside_address = NetTuple(host, port)
        self._epoch = self._clock()
        self._outages = [(self._epoch + at, length) for at, length in self._relative_outages]
        self._loop.add_reader(sock.fileno(), self._inside_readable)
        self._sweeper = self._loop.call_later(self._sweep_interval, self._sweep)
        return self._inside_address

    def close(self) -> None:
        """Stop relaying and close every socket; packets still in flight are dropped."""
        if self._loop is None:
            return
        if self._sweeper is not None:
            self._sweeper.cancel()
        for outside in list(self._outside):
            self._close_outside(outside)
        if self._inside is not None:
            self._loop.remove_reader(self._inside.fileno())
            self._inside.close()
            self._inside = None

    async def __aenter__(self) -> WanRelay:
        self.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ---------------------------------------------------------------- control hook

    @property
    def inside_address(self) -> NetTuple:
        """The address edges send to (after :meth:`start`)."""
        if self._inside_address is None:
            raise RuntimeError("the relay is not started")
        return self._inside_address

    def rebind(self, internal: NetTuple | None = None) -> int:
        """Force a new mapping for one flow, or for all (``None``), as ``conntrack -F`` does.

        The next packet of each flow leaves from a new mapped port; replies to
        the old one are dropped by the NAT from now on.

        Returns
        -------
        int
            How many mappings were dropped.
        """
        napt = self._napt
        count = napt.rebind_all() if internal is None else int(napt.rebind(internal))
        self._reap()
        return count

    def outage(self, seconds: float) -> None:
        """Black out both directions of every flow from now for ``seconds``."""
        now = self._clock()
        self._outages.append((now, seconds))
        for flow in self._flows.values():
            flow.up.add_outage(now, seconds)
            flow.down.add_outage(now, seconds)

    def mappings(self) -> dict[NetTuple, NetTuple]:
        """Internal tuple to mapped tuple, for every mapping in the NAT's table."""
        return {m.internal: m.mapped for m in self._napt.mappings()}

    def stats(self) -> RelayStats:
        """Counters so far."""
        flows = list(self._flows.values())
        mapped = self.mappings()
        return RelayStats(
            profile=self.profile.name,
            uptime_s=self._clock() - self._epoch if self._loop is not None else 0.0,
            uplink=combined_stats(f.up for f in flows),
            downlink=combined_stats(f.down for f in flows),
            napt=self._napt.stats(),
            flows=tuple(
                FlowStats(
                    str(f.internal),
                    str(mapped[f.internal]) if f.internal in mapped else None,
                    f.up.stats(),
                    f.down.stats(),
                )
                for f in flows
            ),
            send_errors=self._send_errors,
        )

    # ------------------------------------------------------------------ uplink

    def _inside_readable(self) -> None:
        assert self._inside is not None
        for _ in range(_RECV_BATCH):
            try:
                data, addr = self._inside.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue  # an ICMP error queued on the socket; nothing was received
            self._uplink(data, NetTuple(addr[0], addr[1]), self._clock())

    def _uplink(self, data: bytes, internal: NetTuple, now: float) -> None:
        flow = self._flows.get(internal)
        if flow is None:
            flow = self._new_flow(internal)
        outside = self._outside_of(flow, now)
        if outside is None:
            return  # port range exhausted: counted by the NAT
        for at, packet in flow.up.submit(data, now):
            outside.in_flight += 1
            self._at(at, self._deliver_up, outside, packet)

    def _new_flow(self, internal: NetTuple) -> _Flow:
        n = len(self._flows)
        # String seeds hash deterministically, so flow n's path is the same on every run.
        up = Impairment(self.profile.uplink, random.Random(f"{self._seed}:{n}:up"), self._epoch)
        down = Impairment(
            self.profile.downlink, random.Random(f"{self._seed}:{n}:down"), self._epoch
        )
        for start, length in self._outages:
            up.add_outage(start, length)
            down.add_outage(start, length)
        flow = _Flow(internal, up, down)
        self._flows[internal] = flow
        return flow

    def _outside_of(self, flow: _Flow, now: float) -> _Outside | None:
        assert self._loop is not None
        for _ in range(_BIND_ATTEMPTS):
            mapping = self._napt.outbound(flow.internal, self._cloud, now)
            self._reap()  # the mapping may have just expired and been replaced
            if mapping is None:
                return None
            if flow.outside is not None and flow.outside.port == mapping.mapped.port:
                return flow.outside
            sock = socket.socket(_family(self._outside_host), socket.SOCK_DGRAM)
            try:
                sock.bind((self._outside_host, mapping.mapped.port))
            except OSError:
                # Someone else (or a lingering socket of ours) holds the port.
                sock.close()
                self._napt.port_unavailable(flow.internal)
                self._reap()
                continue
            sock.setblocking(False)
            outside = _Outside(sock, mapping.mapped.port, flow)
            self._outside.add(outside)
            self._loop.add_reader(sock.fileno(), self._outside_readable, outside)
            flow.outside = outside
            return outside
        return None

    def _deliver_up(self, outside: _Outside, packet: bytes) -> None:
        outside.in_flight -= 1
        if not outside.closed:
            try:
                outside.sock.sendto(packet, (self._cloud.host, self._cloud.port))
            except OSError:
                self._send_errors += 1
            self._close_if_done(outside)

    # ---------------------------------------------------------------- downlink

    def _outside_readable(self, outside: _Outside) -> None:
        for _ in range(_RECV_BATCH):
            try:
                data, addr = outside.sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            remote = NetTuple(addr[0], addr[1])
            for at, packet in outside.flow.down.submit(data, self._clock()):
                self._at(at, self._deliver_down, outside.port, remote, packet)

    def _deliver_down(self, port: int, remote: NetTuple, packet: bytes) -> None:
        internal = self._napt.inbound(port, remote, self._clock())
        self._reap()
        if internal is None or self._inside is None:
            return
        try:
            self._inside.sendto(packet, (internal.host, internal.port))
        except OSError:
            self._send_errors += 1

    # ---------------------------------------------------------------- plumbing

    def _at(self, when: float, callback: Callable[..., None], *args: object) -> None:
        assert self._loop is not None
        delay = when - self._clock()
        if delay > 0.0:
            self._loop.call_later(delay, self._fire, when, callback, args)
        else:
            callback(*args)

    def _fire(self, when: float, callback: Callable[..., None], args: tuple[object, ...]) -> None:
        if self._inside is None:
            return  # closed meanwhile
        self._at(when, callback, *args)  # delivers now unless the timer fired early

    def _sweep(self) -> None:
        assert self._loop is not None
        self._napt.expire(self._clock())
        self._reap()
        self._sweeper = self._loop.call_later(self._sweep_interval, self._sweep)

    def _reap(self) -> None:
        """Retire the sockets of the mappings the NAT has dropped."""
        assert self._loop is not None
        for mapping in self._napt.take_ended():
            flow = self._flows.get(mapping.internal)
            outside = flow.outside if flow is not None else None
            if flow is None or outside is None or outside.port != mapping.mapped.port:
                continue  # a mapping whose port was never bound
            flow.outside = None
            outside.retired = True
            outside.linger_until = self._clock() + RETIRED_LINGER_S
            self._loop.call_later(RETIRED_LINGER_S, self._close_if_done, outside)

    def _close_if_done(self, outside: _Outside) -> None:
        if outside.retired and outside.in_flight == 0 and self._clock() >= outside.linger_until:
            self._close_outside(outside)

    def _close_outside(self, outside: _Outside) -> None:
        if outside.closed:
            return
        assert self._loop is not None
        outside.closed = True
        self._loop.remove_reader(outside.sock.fileno())
        outside.sock.close()
        self._outside.discard(outside)


# --------------------------------------------------------------------------- CLI


def _endpoint(text: str) -> NetTuple:
    """``HOST:PORT`` or ``[V6HOST]:PORT``, the host resolved to a numeric address."""
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    host = host.removeprefix("[").removesuffix("]")
    try:
        port = int(port_text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"port must be a number, got {text!r}") from None
    if not 0 <= port <= 0xFFFF:
        raise argparse.ArgumentTypeError(f"port must be in 0..65535, got {text!r}")
    return NetTuple(_numeric_host(host), port)


def _numeric_host(text: str) -> str:
    try:
        infos = socket.getaddrinfo(text, None, type=socket.SOCK_DGRAM)
    except socket.gaierror as err:
        raise argparse.ArgumentTypeError(f"cannot resolve {text!r}: {err.strerror}") from None
    return str(infos[0][4][0])


def _port_range(text: str) -> tuple[int, int]:
    lo, sep, hi = text.partition("-")
    try:
        pair = (int(lo), int(hi))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LOW-HIGH, got {text!r}") from None
    if not (sep and 1 <= pair[0] <= pair[1] <= 0xFFFF):
        raise argparse.ArgumentTypeError(f"need 1 <= LOW <= HIGH <= 65535, got {text!r}")
    return pair


def _seconds(text: str) -> float:
    value = float(text)
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a number of seconds > 0, got {text}")
    return value


def _at_for(text: str) -> tuple[float, float]:
    try:
        at, _, length = text.partition(":")
        pair = (float(at), float(length))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected AT:FOR in seconds, got {text!r}") from None
    if not all(v >= 0 and math.isfinite(v) for v in pair):
        raise argparse.ArgumentTypeError(f"AT and FOR must be >= 0, got {text!r}")
    return pair


_EPILOG = """\
examples:
  # the cloud listens on 127.0.0.1:47000 (examples/cloud.toml); point the edges'
  # [cloud] address at 127.0.0.1:40000 instead
  dpccs-wan --inside 127.0.0.1:40000 --cloud 127.0.0.1:47000 --profile paper-beijing-17h

  # 5 % bursty loss, reproducible, stats in a file when stopped (Ctrl-C or SIGTERM)
  dpccs-wan --inside 127.0.0.1:40000 --cloud 127.0.0.1:47000 --profile lossy \\
      --seed 7 --json-stats wan-stats.json

  # your own profile (see docs/wan.md), with an extra 3 s blackout at t = 10 s
  dpccs-wan --inside 127.0.0.1:0 --cloud 127.0.0.1:47000 --profile-file my.toml \\
      --profile my-link --outage 10:3

output: the first stdout line is 'inside HOST:PORT' (where edges must send) once the
relay is ready. stdin takes one command per line, answered on stdout:
  rebind              new mapped port for every flow (like conntrack -F)
  rebind HOST:PORT    new mapped port for the flow from that internal tuple
  outage SECONDS      black out both directions from now
  stats               print 'stats {json}'
  quit                stop
On exit (--duration, quit, SIGTERM, SIGINT) 'summary {json}' goes to stderr.
"""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dpccs-wan",
        description="User-space NAT router and WAN emulator for UDP. Edges send to the "
        "inside address; each edge (source HOST:PORT) is forwarded to the cloud from its own "
        "mapped port on the outside host, with the profile's delay, jitter, loss and outages "
        "applied in each direction. Needs neither root nor netem.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--inside",
        type=_endpoint,
        default=NetTuple("127.0.0.1", 0),
        metavar="HOST:PORT",
        help="address edges send to (port 0: any free port, printed) [127.0.0.1:0]",
    )
    p.add_argument(
        "--cloud", type=_endpoint, metavar="HOST:PORT", help="the cloud's address (required)"
    )
    p.add_argument(
        "--outside-host",
        type=_numeric_host,
        default="127.0.0.2",
        metavar="HOST",
        help="the NAT's public address, host of the mapped tuples [127.0.0.2]",
    )
    p.add_argument(
        "--profile",
        default="paper-beijing-17h",
        metavar="NAME",
        help="impairment profile, built in or from --profile-file (--list-profiles) "
        "[paper-beijing-17h]",
    )
    p.add_argument("--profile-file", type=Path, metavar="FILE", help="TOML file of profiles")
    p.add_argument("--list-profiles", action="store_true", help="list the profiles and exit")
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw [0]")
    p.add_argument(
        "--port-range",
        type=_port_range,
        default=PORT_RANGE,
        metavar="LOW-HIGH",
        help=f"mapped ports are drawn from this range [{PORT_RANGE[0]}-{PORT_RANGE[1]}]",
    )
    p.add_argument(
        "--idle-timeout",
        type=_seconds,
        default=IDLE_TIMEOUT_S,
        metavar="S",
        help=f"a mapping with no traffic for S seconds expires [{IDLE_TIMEOUT_S:g}]",
    )
    p.add_argument(
        "--outage",
        type=_at_for,
        action="append",
        default=[],
        metavar="AT:FOR",
        help="black out both directions for FOR s from AT s after start (repeatable)",
    )
    p.add_argument("--duration", type=_seconds, metavar="S", help="stop after S seconds")
    p.add_argument(
        "--json-stats", type=Path, metavar="FILE", help="write the final stats here as JSON"
    )
    return p


class _Control:
    """Control lines on stdin, answers on stdout."""

    def __init__(self, relay: WanRelay, stop: asyncio.Event, out: TextIO) -> None:
        self._relay = relay
        self._stop = stop
        self._out = out
        self._buffer = b""

    def readable(self, fd: int, loop: asyncio.AbstractEventLoop) -> None:
        chunk = os.read(fd, _READ_CHUNK)
        if not chunk:
            loop.remove_reader(fd)  # stdin closed: keep relaying until a signal
            return
        self._buffer += chunk
        *lines, self._buffer = self._buffer.split(b"\n")
        for raw in lines:
            words = raw.decode("utf-8", "replace").split()
            if words:
                self._say(self.command(words))

    def command(self, words: list[str]) -> str:
        word, args = words[0], words[1:]
        if word == "quit" and not args:
            self._stop.set()
            return "ok quit"
        if word == "stats" and not args:
            return f"stats {json.dumps(dataclasses.asdict(self._relay.stats()))}"
        if word == "rebind" and len(args) <= 1:
            try:
                target = _endpoint(args[0]) if args else None
            except argparse.ArgumentTypeError as err:
                return f"error {err}"
            return f"ok rebind {self._relay.rebind(target)}"
        if word == "outage" and len(args) == 1:
            try:
                seconds = float(args[0])
            except ValueError:
                seconds = math.nan
            if not (seconds >= 0 and math.isfinite(seconds)):
                return f"error outage needs a number of seconds >= 0, got {args[0]!r}"
            self._relay.outage(seconds)
            return f"ok outage {seconds:g}"
        return (
            "error expected 'rebind [HOST:PORT]', 'outage SECONDS', 'stats' or 'quit', "
            f"got {' '.join(words)!r}"
        )

    def _say(self, line: str) -> None:
        with contextlib.suppress(OSError):  # the reader may be gone; keep relaying
            print(line, file=self._out, flush=True)


async def _serve(relay: WanRelay, duration: float | None) -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(signum, stop.set)
    async with relay:
        print(f"inside {relay.inside_address}", flush=True)
        control = _Control(relay, stop, sys.stdout)
        stdin = sys.stdin.fileno()
        try:
            loop.add_reader(stdin, control.readable, stdin, loop)
        except (OSError, ValueError):
            stdin = -1  # a regular file or no stdin at all: no control channel
        try:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), duration)
        finally:
            if stdin >= 0:
                loop.remove_reader(stdin)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``dpccs-wan``; returns the exit status (0 after a clean stop)."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        if args.list_profiles:
            listed = dict(PROFILES)
            if args.profile_file is not None:
                listed.update(load_profiles(args.profile_file))
            for name, known in listed.items():
                print(f"{name:20} {known.description}")
            return 0
        profile = get_profile(args.profile, args.profile_file)
    except (ConfigError, ValueError) as err:
        parser.error(str(err))
    if args.cloud is None:
        parser.error("--cloud HOST:PORT is required")
    try:
        relay = WanRelay(
            args.inside,
            args.cloud,
            args.outside_host,
            profile,
            seed=args.seed,
            port_range=args.port_range,
            idle_timeout=args.idle_timeout,
            outages=args.outage,
        )
    except ValueError as err:
        parser.error(str(err))
    try:
        import uvloop
    except ImportError:
        run = asyncio.run
    else:
        run = uvloop.run
    try:
        run(_serve(relay, args.duration))
    except OSError as err:
        print(f"dpccs-wan: error: cannot bind {args.inside}: {err.strerror}", file=sys.stderr)
        return 1
    summary = json.dumps(dataclasses.asdict(relay.stats()))
    if args.json_stats is not None:
        args.json_stats.write_text(summary + "\n", encoding="utf-8")
    print(f"summary {summary}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
