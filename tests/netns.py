"""Network namespaces joined by veth pairs, with a real Linux NAT in the middle.

:class:`Topology` is a context manager that builds, for one test run::

    dpccs-edge-<id>                 dpccs-nat-<id>                     dpccs-cloud-<id>
    eth0 10.77.1.2/24 ── veth ── lan0 10.77.1.1/24                     eth0 10.77.2.2/24
    default via 10.77.1.1             wan0 10.77.2.1/24 ── veth ────── (no default route)
                                      ip_forward = 1
                                      nft: masquerade to :20000-29999 random on wan0,
                                           numgen random mod 1000 < N drop (forward)

The addresses exist only inside these namespaces (the root namespace never sees
them), and the cloud namespace has no route to the inside subnet: the only way a
cloud reply reaches the edge is through a mapping of the NAT, as on the Internet.
``<id>`` is ``<pid of the building process>-<4 hex digits>``, so parallel runs do
not clash, and a run that died without tearing down (SIGKILL, power cut) is
recognised by its dead pid and swept by the next one.

Everything is torn down on exit, also when the body raised: the processes
started with :meth:`Topology.spawn` (each in its own process group, terminated
then killed), whatever else still runs inside the namespaces, then the
namespaces (and with them the veth pairs and the NAT's state).

Needs root, ``ip`` (iproute2), ``nft`` (nftables), ``conntrack``
(conntrack-tools); :func:`unavailable_reason` says what is missing. Linux only.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import re
import secrets
import shutil
import signal
import subprocess
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, TypeVar

from common.protocol import NetTuple

T = TypeVar("T")

#: The edge's address (its only interface, towards the NAT).
EDGE_ADDR = "10.77.1.2"
#: The NAT's inside (LAN) address: the edge's gateway.
NAT_INSIDE_ADDR = "10.77.1.1"
#: The NAT's outside (public) address: the host of every mapped tuple.
NAT_OUTSIDE_ADDR = "10.77.2.1"
#: The cloud's address.
CLOUD_ADDR = "10.77.2.2"
PREFIX_LEN = 24
#: Ports the masquerade draws mapped ports from (``random``: uniformly, per new flow).
MASQUERADE_PORTS = (20000, 29999)

#: Interface names inside the namespaces. Each veth end is created directly in its
#: namespace, so the names never meet in the root namespace and parallel runs can share them.
EDGE_IF = "eth0"
NAT_LAN_IF = "lan0"
NAT_WAN_IF = "wan0"
CLOUD_IF = "eth0"

#: Programs the build and the NAT helpers run. No ``sysctl``: procps is not on every
#: minimal image, and ``/proc/sys/net`` shows the values of the reading thread's namespace.
TOOLS = ("ip", "nft", "conntrack")
NFT_TABLE = "dpccs_nat"
_NS_RE = re.compile(r"^dpccs-(edge|nat|cloud)-(\d+)-[0-9a-f]{4}$")
_CLONE_NEWNET = 0x40000000
_CMD_TIMEOUT_S = 15.0
_UDP_TIMEOUT_KEYS = (
    "net.netfilter.nf_conntrack_udp_timeout",
    "net.netfilter.nf_conntrack_udp_timeout_stream",
)


class NetnsUnavailable(RuntimeError):
    """This machine cannot build the topology (not root, a tool or kernel feature missing)."""


def unavailable_reason() -> str | None:
    """Why :class:`Topology` cannot be built here, or None if it probably can.

    Checks what can be checked without changing anything; kernel features (network
    namespaces, nf_tables NAT, conntrack) show only when :class:`Topology` builds, which
    then raises :class:`NetnsUnavailable`.
    """
    if not os.path.exists("/proc/self/ns/net"):
        return "no network namespaces (/proc/self/ns/net missing: not Linux?)"
    if os.geteuid() != 0:
        return "needs root (ip netns, nft, conntrack)"
    missing = [tool for tool in TOOLS if shutil.which(tool) is None]
    if missing:
        return f"missing tools: {', '.join(missing)} (apt-get install iproute2 nftables conntrack)"
    return None


# --- conntrack -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ConntrackEntry:
    """One flow of the NAT's connection tracking table.

    ``original_*`` is the flow as the first packet went (inside → outside: the
    pre-NAT tuple); ``reply_*`` is what the answer must look like, so after a
    source NAT ``reply_dst`` is the mapped tuple the far end sees.
    """

    protocol: str
    original_src: NetTuple
    original_dst: NetTuple
    reply_src: NetTuple
    reply_dst: NetTuple

    @property
    def mapped(self) -> NetTuple:
        """The tuple the outside sees for this flow."""
        return self.reply_dst


_ENTRY_RE = re.compile(
    r"^(?P<proto>\w+)\s+\d+\s+\d+\s+"
    r"src=(?P<osrc>\S+) dst=(?P<odst>\S+) sport=(?P<osport>\d+) dport=(?P<odport>\d+)"
    r".*?src=(?P<rsrc>\S+) dst=(?P<rdst>\S+) sport=(?P<rsport>\d+) dport=(?P<rdport>\d+)"
)


def parse_conntrack(text: str) -> list[ConntrackEntry]:
    """The entries of ``conntrack -L`` output (default format; other lines ignored)."""
    entries = []
    for line in text.splitlines():
        m = _ENTRY_RE.match(line.strip())
        if m is None:
            continue
        entries.append(
            ConntrackEntry(
                protocol=m["proto"],
                original_src=NetTuple(m["osrc"], int(m["osport"])),
                original_dst=NetTuple(m["odst"], int(m["odport"])),
                reply_src=NetTuple(m["rsrc"], int(m["rsport"])),
                reply_dst=NetTuple(m["rdst"], int(m["rdport"])),
            )
        )
    return entries


# --- processes -----------------------------------------------------------------------------


class Process:
    """A child process with its output collected by reader threads.

    Started in its own session (so in its own process group), which lets
    :meth:`stop` end it together with any children it forked (the pool's
    workers), by its group id only.
    """

    def __init__(self, name: str, argv: Sequence[str], env: Mapping[str, str] | None) -> None:
        self.name = name
        self.argv = list(argv)
        self.popen = subprocess.Popen(
            self.argv,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
            env=None if env is None else dict(env),
            start_new_session=True,
        )
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self._changed = threading.Condition()
        self._readers = [
            threading.Thread(target=self._read, args=(stream, lines), daemon=True)
            for stream, lines in (
                (self.popen.stdout, self.stdout),
                (self.popen.stderr, self.stderr),
            )
        ]
        for reader in self._readers:
            reader.start()

    def _read(self, stream: IO[str], lines: list[str]) -> None:
        for line in iter(stream.readline, ""):
            with self._changed:
                lines.append(line.rstrip("\n"))
                self._changed.notify_all()
        with self._changed:  # EOF: wake waiters so that they see the exit
            self._changed.notify_all()

    def wait_line(
        self,
        predicate: Callable[[str], bool],
        timeout: float,
        *,
        stream: str = "stdout",
        start: int = 0,
    ) -> str:
        """The first line from index ``start`` on ``stream`` that satisfies ``predicate``.

        Raises
        ------
        TimeoutError
            None came within ``timeout`` seconds, or the process ended first.
        """
        lines = self.stdout if stream == "stdout" else self.stderr
        deadline = time.monotonic() + timeout
        with self._changed:
            i = start
            while True:
                while i < len(lines):
                    if predicate(lines[i]):
                        return lines[i]
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0 or (self.popen.poll() is not None and i >= len(lines)):
                    raise TimeoutError(
                        f"{self.name}: no matching line on {stream} "
                        f"(exit status {self.popen.poll()}):\n{self.output()}"
                    )
                self._changed.wait(min(left, 0.2))

    def send(self, line: str) -> None:
        """Write one line to the process's stdin."""
        assert self.popen.stdin is not None
        self.popen.stdin.write(line + "\n")
        self.popen.stdin.flush()

    def output(self) -> str:
        """Everything it printed so far (for failure messages)."""
        with self._changed:
            out = "\n".join(self.stdout[-50:])
            err = "\n".join(self.stderr[-50:])
        return f"--- {self.name} stdout ---\n{out}\n--- {self.name} stderr ---\n{err}"

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM to the process, SIGKILL to its group after ``timeout``; its exit status.

        The SIGTERM goes to the leader only, so that a pool shuts its workers down in
        order instead of all of them dying at once; the group's SIGKILL is the net.
        """
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.popen.pid, signal.SIGKILL)
                self.popen.wait(timeout)
        # Workers of a group leader that exited on its own may linger: end them too.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.popen.pid, signal.SIGKILL)
        for reader in self._readers:
            reader.join(timeout)
        if self.popen.stdin is not None:
            with contextlib.suppress(OSError):
                self.popen.stdin.close()
        return self.popen.returncode


# --- namespaces ------------------------------------------------------------------------------


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["ip", *args], capture_output=True, text=True, timeout=_CMD_TIMEOUT_S, check=check
    )


def list_namespaces() -> list[str]:
    """Names of the named network namespaces (``ip netns list``)."""
    out = _ip("netns", "list").stdout
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _delete_namespace(name: str) -> None:
    """Kill what runs inside ``name`` (only this suite starts processes there), then delete it.

    A namespace lives on, unnamed, while a process is still in it, so the
    processes go first.
    """
    pids = _ip("netns", "pids", name, check=False).stdout.split()
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, ValueError):
            os.kill(int(pid), signal.SIGKILL)
    _ip("netns", "del", name, check=False)


def sweep_stale() -> list[str]:
    """Delete the ``dpccs-*-<pid>-xxxx`` namespaces whose building process is gone.

    Namespaces of live runs (parallel tests) are left alone. Returns the names deleted.
    """
    swept = []
    for name in list_namespaces():
        m = _NS_RE.match(name)
        if m is None or _pid_alive(int(m[2])):
            continue
        _delete_namespace(name)
        swept.append(name)
    return swept


def _proc_sys(key: str) -> Path:
    """``/proc/sys`` file of a dotted sysctl key.

    Under ``/proc/sys/net`` the kernel shows the network namespace of the thread that
    opens the file, so reading or writing from a thread in a namespace (see
    :meth:`Topology.run_in`) reaches that namespace's value.
    """
    return Path("/proc/sys", *key.split("."))


def _enter_namespace(name: str) -> None:
    """Move the calling thread (only it) into the named network namespace."""
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(f"/run/netns/{name}", os.O_RDONLY | os.O_CLOEXEC)
    try:
        if libc.setns(fd, _CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"setns({name}): {os.strerror(err)}")
    finally:
        os.close(fd)


class Topology:
    """Edge, NAT and cloud namespaces with a real NAT between them; a context manager.

    Parameters
    ----------
    loss_per_mille
        Packets dropped by the NAT's forward chain, per thousand, in each direction
        (``numgen random mod 1000 < N drop``; 0: no rule). :meth:`set_loss` changes it.

    Raises
    ------
    NetnsUnavailable
        On entry, if the machine cannot build it (the reason is the message).
    """

    def __init__(self, loss_per_mille: int = 0) -> None:
        if not 0 <= loss_per_mille <= 1000:
            raise ValueError(f"loss_per_mille must be in [0, 1000], got {loss_per_mille}")
        self.loss_per_mille = loss_per_mille
        self.id = f"{os.getpid()}-{secrets.token_hex(2)}"
        self.edge = f"dpccs-edge-{self.id}"
        self.nat = f"dpccs-nat-{self.id}"
        self.cloud = f"dpccs-cloud-{self.id}"
        self.swept: list[str] = []
        self._processes: list[Process] = []
        self._built: list[str] = []

    @property
    def namespaces(self) -> tuple[str, str, str]:
        """Edge, NAT and cloud namespace names."""
        return self.edge, self.nat, self.cloud

    # --- life cycle ----------------------------------------------------------------------

    def __enter__(self) -> Topology:
        reason = unavailable_reason()
        if reason is not None:
            raise NetnsUnavailable(reason)
        self.swept = sweep_stale()
        try:
            self._build()
        except (OSError, subprocess.SubprocessError) as err:
            self.close()
            detail = err.stderr.strip() if isinstance(err, subprocess.CalledProcessError) else ""
            raise NetnsUnavailable(f"cannot build the namespaces: {err} {detail}".strip()) from err
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _build(self) -> None:
        for name in self.namespaces:
            _ip("netns", "add", name)
            self._built.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        # Each end is created inside its namespace: no name ever exists in the root one.
        _ip("link", "add", EDGE_IF, "netns", self.edge, "type", "veth",
            "peer", "name", NAT_LAN_IF, "netns", self.nat)  # fmt: skip
        _ip("link", "add", NAT_WAN_IF, "netns", self.nat, "type", "veth",
            "peer", "name", CLOUD_IF, "netns", self.cloud)  # fmt: skip
        for ns, dev, addr in (
            (self.edge, EDGE_IF, EDGE_ADDR),
            (self.nat, NAT_LAN_IF, NAT_INSIDE_ADDR),
            (self.nat, NAT_WAN_IF, NAT_OUTSIDE_ADDR),
            (self.cloud, CLOUD_IF, CLOUD_ADDR),
        ):
            _ip("-n", ns, "addr", "add", f"{addr}/{PREFIX_LEN}", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
        # The edge reaches everything through the NAT; the cloud gets no route to the
        # inside at all, so only the NAT's reverse translation can bring a reply back.
        _ip("-n", self.edge, "route", "add", "default", "via", NAT_INSIDE_ADDR)
        self.set_sysctl(self.nat, "net.ipv4.ip_forward", 1)
        low, high = MASQUERADE_PORTS
        ruleset = f"""
table ip {NFT_TABLE} {{
    chain postrouting {{
        type nat hook postrouting priority srcnat; policy accept;
        oifname "{NAT_WAN_IF}" meta l4proto {{ tcp, udp }} masquerade to :{low}-{high} random
    }}
    chain forward {{
        type filter hook forward priority filter; policy accept;
        iifname "{NAT_WAN_IF}" ct state != {{ established, related }} counter drop
    }}
    chain loss {{
        type filter hook forward priority filter - 1; policy accept;
    }}
}}
"""
        self.exec(self.nat, "nft", "-f", "-", input=ruleset)
        self.set_loss(self.loss_per_mille)
        # The conntrack sysctls exist once the NAT table pulled nf_conntrack in: check now,
        # so that a kernel without it fails the build, not a test later.
        self.udp_timeouts()

    def close(self) -> None:
        """Stop every spawned process, then delete the namespaces. Idempotent, never raises."""
        problems = []
        for proc in reversed(self._processes):
            try:
                proc.stop()
            except Exception as err:  # teardown goes on whatever one process does
                problems.append(f"{proc.name}: {err!r}")
        self._processes.clear()
        for name in reversed(self._built):
            try:
                _delete_namespace(name)
            except Exception as err:
                problems.append(f"{name}: {err!r}")
        self._built.clear()
        left = set(self.namespaces) & set(list_namespaces())
        if left or problems:
            warnings.warn(f"netns teardown: left {sorted(left)}; {problems}", stacklevel=2)

    # --- commands ------------------------------------------------------------------------

    def exec(
        self, ns: str, *argv: str, input: str | None = None, check: bool = True
    ) -> subprocess.CompletedProcess[str]:
        """Run a command to completion inside namespace ``ns``."""
        return subprocess.run(
            ["ip", "netns", "exec", ns, *argv],
            input=input,
            capture_output=True,
            text=True,
            timeout=_CMD_TIMEOUT_S,
            check=check,
        )

    def spawn(
        self, ns: str, argv: Sequence[str], *, name: str, env: Mapping[str, str] | None = None
    ) -> Process:
        """Start a long-running process inside ``ns``; it is stopped at teardown."""
        proc = Process(name, ["ip", "netns", "exec", ns, *argv], env)
        self._processes.append(proc)
        return proc

    def run_in(self, ns: str, fn: Callable[[], T]) -> T:
        """Call ``fn()`` in a new thread that lives in namespace ``ns``; its result.

        Network namespaces are per thread, so this process's other threads stay
        where they are; sockets ``fn`` opens belong to ``ns`` for good, and threads
        and processes it starts inherit ``ns``. Exceptions propagate.
        """
        result: list[T] = []
        error: list[BaseException] = []

        def target() -> None:
            try:
                _enter_namespace(ns)
                result.append(fn())
            except BaseException as err:  # handed to the caller's thread
                error.append(err)

        thread = threading.Thread(target=target, name=f"in-{ns}", daemon=True)
        thread.start()
        thread.join()
        if error:
            raise error[0]
        return result[0]

    # --- the NAT -------------------------------------------------------------------------

    def set_loss(self, per_mille: int) -> None:
        """Drop ``per_mille`` of every thousand forwarded UDP packets, each direction."""
        if not 0 <= per_mille <= 1000:
            raise ValueError(f"per_mille must be in [0, 1000], got {per_mille}")
        self.exec(self.nat, "nft", "flush", "chain", "ip", NFT_TABLE, "loss")
        if per_mille:
            self.exec(self.nat, "nft", "add", "rule", "ip", NFT_TABLE, "loss",
                      "meta", "l4proto", "udp", "numgen", "random", "mod", "1000",
                      "<", str(per_mille), "counter", "drop")  # fmt: skip
        self.loss_per_mille = per_mille

    def loss_drops(self) -> int:
        """Packets the loss rule dropped so far (0 without the rule)."""
        out = self.exec(self.nat, "nft", "list", "chain", "ip", NFT_TABLE, "loss").stdout
        m = re.search(r"counter packets (\d+)", out)
        return 0 if m is None else int(m[1])

    def conntrack_entries(self, protocol: str = "udp") -> list[ConntrackEntry]:
        """The NAT's connection tracking table (``conntrack -L -p PROTO``)."""
        out = self.exec(self.nat, "conntrack", "-L", "-p", protocol).stdout
        return parse_conntrack(out)

    def conntrack_flush(self) -> None:
        """Forget every mapping of the NAT (``conntrack -F``): flows get new ports."""
        self.exec(self.nat, "conntrack", "-F")

    def sysctl(self, ns: str, key: str) -> str:
        """The value of sysctl ``key`` (dotted) inside namespace ``ns``."""
        path = _proc_sys(key)
        return self.run_in(ns, lambda: path.read_text().strip())

    def set_sysctl(self, ns: str, key: str, value: object) -> None:
        """Set sysctl ``key`` (dotted) inside namespace ``ns`` only."""
        path = _proc_sys(key)
        self.run_in(ns, lambda: path.write_text(f"{value}\n"))

    def udp_timeouts(self) -> tuple[int, int]:
        """The NAT's ``nf_conntrack_udp_timeout`` and ``..._udp_timeout_stream`` (s)."""
        unreplied, stream = (int(self.sysctl(self.nat, key)) for key in _UDP_TIMEOUT_KEYS)
        return unreplied, stream

    def set_udp_timeouts(self, unreplied_s: int, stream_s: int) -> None:
        """Set both UDP conntrack timeouts inside the NAT namespace only."""
        self.set_sysctl(self.nat, _UDP_TIMEOUT_KEYS[0], unreplied_s)
        self.set_sysctl(self.nat, _UDP_TIMEOUT_KEYS[1], stream_s)

    @contextlib.contextmanager
    def udp_timeout(self, seconds: int) -> Iterator[None]:
        """Idle UDP mappings expire after ``seconds`` inside this block.

        Both sysctls are shortened: ``nf_conntrack_udp_timeout`` covers a flow seen
        one way only, but a flow with replies that stays active for more than 2 s
        becomes a *stream* (ASSURED) and lives ``nf_conntrack_udp_timeout_stream``
        (120 s) instead, which is what a 50 Hz control loop is.
        """
        old = self.udp_timeouts()
        self.set_udp_timeouts(seconds, seconds)
        try:
            yield
        finally:
            self.set_udp_timeouts(*old)
