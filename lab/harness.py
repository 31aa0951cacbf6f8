"""The run harness: child processes, configuration and key files, free ports.

One place for what the demo, the experiments, the tests and the benchmarks all do
to put the real system together on this machine:

* :class:`Processes` / :class:`Child`: start console scripts (:func:`console_script`)
  each in its own process group, read and log their output, wait for a line,
  notice a death, and stop them (SIGTERM, then SIGKILL of the group) so that
  nothing is ever left running.
* :func:`write_key`: a node key file as the daemons read it (hex, mode 0600).
* :func:`write_toml`, :func:`write_cloud_toml`, :func:`write_edge_toml`:
  ``cloud.toml`` and ``edge.toml`` from tables of values (docs/configuration.md
  has the keys), so no caller writes TOML as text.
* :func:`free_port`: a port nobody listens on now.

Stdlib only, like the daemons it starts.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import json
import os
import secrets
import signal
import socket
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from common.errors import DpccsError

#: How long a child may take to say it is ready, and to exit after SIGTERM.
READY_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 10.0
#: How long the rest of a process group may outlive its leader, and how often to look.
_GROUP_GRACE_S = 2.0
_GROUP_POLL_S = 0.02
#: prctl option: signal a child gets when its parent dies (so it cannot be orphaned).
_PR_SET_PDEATHSIG = 1

#: Bytes of a generated node key (HMAC-SHA256: a 32-byte key is the hash's size).
KEY_BYTES = 32


class RunError(DpccsError, RuntimeError):
    """The run cannot go on: a child died or did not start (the message says which)."""


class Interrupted(RunError):
    """SIGINT or SIGTERM to the run itself: it was stopped on purpose."""


# --- children ---------------------------------------------------------------------------


def console_script(name: str) -> str:
    """A console script of this installation (next to the running interpreter)."""
    path = Path(sys.executable).parent / name
    if not path.exists():
        raise RunError(f"{path} not found: install the project (make install)")
    return str(path)


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the run dies, even by SIGKILL."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def _exit_text(status: int) -> str:
    if status < 0:
        return f"killed by {signal.Signals(-status).name}"
    return f"exit status {status}"


class Child:
    """A started process: its output lines (also written to a log file) and its end.

    Parameters
    ----------
    name
        How messages call it (``pool``, ``edge-2`` ...).
    process
        The running process, leader of its own process group.
    log_path
        Where its stdout and stderr lines go.
    """

    def __init__(self, name: str, process: asyncio.subprocess.Process, log_path: Path) -> None:
        self.name = name
        self.process = process
        self.lines: list[str] = []
        self.stopping = False
        self._log = log_path.open("w", encoding="utf-8")
        self._changed = asyncio.Event()
        self._pumps = [
            asyncio.create_task(self._pump(stream, tag))
            for stream, tag in ((process.stdout, "out"), (process.stderr, "err"))
            if stream is not None
        ]

    @property
    def pid(self) -> int:
        """Process id, also its process group id."""
        return self.process.pid

    async def _pump(self, stream: asyncio.StreamReader, tag: str) -> None:
        async for raw in stream:
            text = raw.decode(errors="replace").rstrip("\n")
            self._log.write(f"{tag}: {text}\n")
            self._log.flush()
            self.lines.append(text)
            self._changed.set()

    async def wait_line(self, match: Callable[[str], bool], what: str) -> str:
        """The first output line ``match`` accepts, waiting for it.

        Raises
        ------
        RunError
            If the process exits or :data:`READY_TIMEOUT_S` passes first.
        """
        loop = asyncio.get_running_loop()
        deadline = loop.time() + READY_TIMEOUT_S
        seen = 0
        while True:
            for line in self.lines[seen:]:
                if match(line):
                    return line
            seen = len(self.lines)
            if self.process.returncode is not None:
                raise RunError(
                    f"{self.name} (pid {self.pid}) {_exit_text(self.process.returncode)} "
                    f"before {what}; last lines:\n  " + "\n  ".join(self.lines[-5:])
                )
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise RunError(f"{self.name} (pid {self.pid}): no {what} in {READY_TIMEOUT_S} s")
            self._changed.clear()
            waiters = {
                asyncio.ensure_future(self._changed.wait()),
                asyncio.ensure_future(self.process.wait()),
            }
            _, pending = await asyncio.wait(
                waiters, timeout=remaining, return_when=asyncio.FIRST_COMPLETED
            )
            for task in pending:
                task.cancel()

    async def close_log(self) -> None:
        """Let the output pumps finish (the pipes close at exit), then close the log."""
        # A grandchild that inherited a pipe could keep it open: do not wait for ever.
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(asyncio.gather(*self._pumps), 2.0)
        for task in self._pumps:
            task.cancel()
        self._log.close()


class Processes:
    """Every process of a run: started in its own group, watched, stopped in order.

    Parameters
    ----------
    log_dir
        Where each child's log goes (``<name>.log``).
    """

    def __init__(self, log_dir: Path, *, announce: bool = True) -> None:
        self.log_dir = log_dir
        self.announce = announce
        self.children: list[Child] = []
        #: Problems while stopping: a non-zero exit, a SIGKILL needed, a straggler.
        self.stop_problems: list[str] = []
        self.died = asyncio.Event()
        #: The signal that interrupted the run, if one did.
        self.interrupted: str | None = None
        self._watchers: list[asyncio.Task[None]] = []

    async def start(self, name: str, argv: Sequence[str]) -> Child:
        """Start ``argv`` as ``name``; its output is read and logged from now on."""
        process = await asyncio.create_subprocess_exec(
            *argv,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
            start_new_session=True,  # its own process group: killpg reaches its children
            preexec_fn=_die_with_parent,
        )
        child = Child(name, process, self.log_dir / f"{name}.log")
        self.children.append(child)
        self._watchers.append(asyncio.create_task(self._watch(child)))
        if self.announce:
            print(f"started {name}: pid {child.pid}", flush=True)
        return child

    async def _watch(self, child: Child) -> None:
        await child.process.wait()
        if not child.stopping:
            self.died.set()

    def dead(self) -> list[Child]:
        """Children that exited on their own (not stopped by the harness)."""
        return [c for c in self.children if c.process.returncode is not None and not c.stopping]

    def interrupt(self, signum: int) -> None:
        """A signal to the run: end it as a dying child would (everything is stopped)."""
        self.interrupted = signal.Signals(signum).name
        self.died.set()

    def check_alive(self) -> None:
        """Raise :class:`RunError` naming every child that died on its own, or the signal."""
        dead = self.dead()
        if dead:
            raise RunError(
                "; ".join(
                    f"{c.name} (pid {c.pid}) {_exit_text(c.process.returncode or 0)}" for c in dead
                )
            )
        if self.interrupted is not None:
            raise Interrupted(f"interrupted by {self.interrupted}")

    async def stop(self, children: Sequence[Child], timeout: float) -> None:
        """SIGTERM each child, wait up to ``timeout`` s, SIGKILL its group if it is still there."""

        async def one(child: Child) -> None:
            if not child.stopping and child.process.returncode is not None:
                status = child.process.returncode
                self.stop_problems.append(f"{child.name} (pid {child.pid}) {_exit_text(status)}")
            child.stopping = True
            if child.process.returncode is None:
                # The leader only: the pool stops its own workers (a SIGTERM to the
                # group would reach them first and the pool would restart them).
                with contextlib.suppress(ProcessLookupError):
                    os.kill(child.pid, signal.SIGTERM)
                try:
                    await asyncio.wait_for(child.process.wait(), timeout)
                except TimeoutError:
                    self.stop_problems.append(
                        f"{child.name} (pid {child.pid}) still running {timeout:g} s after "
                        "SIGTERM: killed"
                    )
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(child.pid, signal.SIGKILL)
                    await child.process.wait()
                else:
                    status = await child.process.wait()  # at once: it has exited
                    if status != 0:
                        self.stop_problems.append(
                            f"{child.name} (pid {child.pid}) {_exit_text(status)} when stopped"
                        )
            await self._empty_group(child)
            await child.close_log()

        await asyncio.gather(*(one(c) for c in children))

    async def _empty_group(self, child: Child) -> None:
        """Wait for the rest of a stopped child's group to exit; SIGKILL what does not.

        The pool's helpers (forkserver, resource tracker) exit a moment after the
        pool itself; anything still there after :data:`_GROUP_GRACE_S` was left
        behind, and is killed and reported.
        """
        if await _group_gone(child.pid, _GROUP_GRACE_S):
            return
        left = [f"{pid} ({_command(pid)})" for pid in leftover_processes([child.pid])]
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.pid, signal.SIGKILL)
        if left:
            self.stop_problems.append(f"{child.name} left {', '.join(left)} running: killed")
        if not await _group_gone(child.pid, _GROUP_GRACE_S):
            self.stop_problems.append(f"{child.name}'s process group survives SIGKILL")

    async def stop_all(self) -> None:
        """Stop every child still running, newest first; nothing of theirs is left."""
        await self.stop([c for c in reversed(self.children)], STOP_TIMEOUT_S)
        for task in self._watchers:
            task.cancel()


async def _group_gone(pgid: int, within: float) -> bool:
    """Whether process group ``pgid`` empties within ``within`` s (polled from /proc)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + within
    while leftover_processes([pgid]):
        if loop.time() >= deadline:
            return False
        await asyncio.sleep(_GROUP_POLL_S)  # /proc offers nothing to wait on
    return True


def _command(pid: int) -> str:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return "gone"
    return raw.replace(b"\0", b" ").decode(errors="replace").strip()[:80]


def leftover_processes(groups: Sequence[int]) -> list[int]:
    """Live (not zombie) processes in any of the process ``groups``, from ``/proc``."""
    wanted = set(groups)
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue  # gone meanwhile
        # The command name (field 2) may hold spaces and parentheses: split after it.
        state, _ppid, pgrp = stat.rsplit(")", 1)[1].split()[:3]
        if int(pgrp) in wanted and state != "Z":
            found.append(int(entry.name))
    return found


# --- configuration and key files --------------------------------------------------------

#: A value of a generated TOML file; a path is written as its string.
TomlValue = bool | int | float | str | Path
#: One ``[table]`` (or one element of an ``[[array]]``) of a generated TOML file.
TomlTable = Mapping[str, TomlValue]
#: A generated TOML file: top-level values, tables, and arrays of tables, in that order.
TomlDocument = Mapping[str, TomlValue | TomlTable | Sequence[TomlTable]]


def free_port(kind: socket.SocketKind = socket.SOCK_DGRAM, host: str = "127.0.0.1") -> int:
    """A port on ``host`` nobody listens on now (the kernel's pick), UDP unless told TCP.

    Notes
    -----
    The socket is closed again: another process may take the port before the
    caller binds it. Right for a port that must be free or refused (a pool's
    listen port, a viewer nobody runs), never for one two parties race for.
    """
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def write_key(path: Path, secret: bytes | None = None, *, mode: int = 0o600) -> bytes:
    """Write a node key file (hex, one line) readable by its owner only; the secret.

    Parameters
    ----------
    path
        The file; its directory is made if missing.
    secret
        The key; ``None`` draws :data:`KEY_BYTES` random bytes.
    mode
        File mode (the daemons refuse a key others can read: a test may want that).
    """
    secret = secrets.token_bytes(KEY_BYTES) if secret is None else secret
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(secret.hex() + "\n")
    path.chmod(mode)
    return secret


def _toml_value(value: TomlValue) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    # A JSON string of a path or a name is a TOML basic string.
    return json.dumps(str(value))


def _toml_lines(table: TomlTable) -> list[str]:
    return [f"{key} = {_toml_value(value)}" for key, value in table.items()]


def toml_text(document: TomlDocument) -> str:
    """``document`` as TOML text: top-level values first, then tables and arrays of tables."""
    top: dict[str, TomlValue] = {}
    lines: list[str] = []
    for name, value in document.items():
        if isinstance(value, Mapping):
            lines += [f"[{name}]", *_toml_lines(value)]
        elif isinstance(value, bool | int | float | str | Path):
            top[name] = value
        else:
            for item in value:
                lines += [f"[[{name}]]", *_toml_lines(item)]
    return "\n".join([*_toml_lines(top), *lines]) + "\n"


def write_toml(path: Path, document: TomlDocument) -> Path:
    """Write ``document`` (see :func:`toml_text`) to ``path``; the path."""
    path.write_text(toml_text(document))
    return path


def write_cloud_toml(
    path: Path,
    *,
    port: int,
    control_socket: Path,
    nodes: Sequence[TomlTable],
    pool: TomlTable | None = None,
    bind: TomlTable | None = None,
    host: str = "127.0.0.1",
) -> Path:
    """A ``cloud.toml`` serving ``nodes`` (each a ``[[nodes]]`` table) on ``host:port``.

    The recording is off (``recording = ""``): a run that wants one passes ``--rrd``.
    ``pool`` and ``bind`` add keys to those tables (e.g. ``workers``, ``lifetime_s``).
    """
    document: dict[str, TomlTable | Sequence[TomlTable]] = {
        "listen": {"host": host, "port": port},
        "pool": {**(pool or {}), "control_socket": control_socket},
        **({} if bind is None else {"bind": bind}),
        "telemetry": {"recording": ""},
        "nodes": list(nodes),
    }
    return write_toml(path, document)


def write_edge_toml(
    path: Path,
    *,
    node_id: int,
    key_id: int,
    key_file: Path | str,
    cloud: tuple[str, int],
    serial_port: Path | str,
    top: TomlTable | None = None,
    tables: Mapping[str, TomlTable] | None = None,
) -> Path:
    """An ``edge.toml`` for one node talking to ``cloud`` through ``serial_port``.

    ``top`` adds top-level keys (``sample_period_s``); ``tables`` adds tables or
    keys to them (``[actuator]``, ``[session]``, more of ``[serial]`` ...).
    """
    extra = dict(tables or {})
    document: dict[str, TomlValue | TomlTable] = {
        "node_id": node_id,
        "key_id": key_id,
        "key_file": key_file,
        **(top or {}),
        "cloud": {"host": cloud[0], "port": cloud[1]},
        "serial": {"port": serial_port, **extra.pop("serial", {})},
        **extra,
    }
    return write_toml(path, document)
