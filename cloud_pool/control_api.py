"""The operator endpoint: JSON lines over a Unix socket only the pool's user can open.

Protocol: one request per line, one response per line, any number per connection.
Requests are JSON objects with a ``cmd``:

==========================================================  ==========================
request                                                     ``result`` on success
==========================================================  ==========================
``{"cmd": "status"}``                                       pool and per-node figures
``{"cmd": "set-reference", "node": 3, "value": 0.25}``      ``{"node": 3, "reference": 0.25}``
``{"cmd": "set-mode", "node": 3, "mode": "pid"}``           ``{"node": 3, "mode": "pid"}``
``{"cmd": "set-params", "node": 3, "params": {"lambda": 0.05}}``  the node's new settings
``{"cmd": "drain"}``                                        ``{"draining": true, "binds": n}``
``{"cmd": "stop"}``                                         ``{"stopping": true}``
==========================================================  ==========================

Responses are ``{"ok": true, "result": ...}`` or ``{"ok": false, "error": "..."}``.
A bad request (not JSON, unknown command, wrong argument, a parameter out of
range) gets an error response and the connection stays usable; nothing an
operator sends can stop the pool except ``stop``.

``set-params`` and ``set-reference`` go through
:meth:`common.config.NodeConfig.with_changes`: each key is checked exactly as
the configuration file does (the same field specs and cross-key rules), so a
value the config file would refuse is refused here with the same message.

Limits: a request line is at most :data:`MAX_LINE` bytes and JSON nested at most
:data:`MAX_DEPTH` deep (deeper gets an error response, not a traceback); at most
:data:`MAX_CLIENTS` connections are served at once, and one that leaves a request
unfinished (or sends none) for ``idle_timeout_s`` (:data:`IDLE_TIMEOUT_S`) gets an
``idle timeout`` error line and is closed, so idle clients cannot lock others out
(one that finds every slot taken waits up to twice that, then gets ``busy``).

Access: the socket file is created with mode 0600 inside a directory the pool
owns, and each connection's peer credentials (``SO_PEERCRED``) must be the pool's
own user or root.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import os
import socket
import stat
import struct
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol

from common.config import FIXED_NODE_KEYS, CloudConfig, ConfigError, NodeConfig, changed_keys
from common.schema import keys_of

log = logging.getLogger(__name__)

#: Longest request line accepted (bytes).
MAX_LINE = 64 * 1024
#: Connections served at once; more wait (at most one idle timeout) for a slot.
MAX_CLIENTS = 16
#: Seconds a connection may take to send a whole request line before it is closed.
IDLE_TIMEOUT_S = 30.0
#: Deepest JSON nesting of a request: json's recursive decoder would otherwise
#: raise RecursionError (about 1,000 levels), and no command needs more than 3.
MAX_DEPTH = 32

_PEERCRED = struct.Struct("3i")  # pid, uid, gid


class Operator(Protocol):
    """What the endpoint drives (the running :class:`cloud_pool.front.Front`)."""

    def status(self) -> dict[str, Any]: ...

    def set_reference(self, node: object, value: object) -> float: ...

    def set_mode(self, node: object, mode: object) -> str: ...

    def set_params(self, node: object, params: Mapping[str, object]) -> dict[str, Any]: ...

    def drain(self) -> int: ...

    def request_stop(self) -> None: ...


@dataclasses.dataclass(frozen=True, slots=True)
class ReloadPlan:
    """What a reload (SIGHUP) of the pool's configuration file does.

    Attributes
    ----------
    nodes
        Node id to its new configuration, for the nodes whose settable keys changed.
    applied
        Those keys, as ``nodes[id=N].key``.
    not_applied
        Changed keys that need a restart: every key outside ``[[nodes]]``, a
        node's :data:`~common.config.FIXED_NODE_KEYS`, and nodes added or removed.
    """

    nodes: Mapping[int, NodeConfig]
    applied: tuple[str, ...]
    not_applied: tuple[str, ...]


def plan_reload(
    running: CloudConfig, nodes: Mapping[int, NodeConfig], new: CloudConfig
) -> ReloadPlan:
    """Compare a reloaded file with the running pool (pure).

    Parameters
    ----------
    running
        The configuration the pool started with (its tables outside ``[[nodes]]``).
    nodes
        Each node's running configuration (``set-params`` changes included: the
        file wins for every key it changes back).
    new
        The configuration file as it reads now.
    """
    not_applied = [key for key in changed_keys(running, new) if key != "nodes"]
    new_nodes = {n.id: n for n in new.nodes}
    not_applied += [f"nodes[id={i}] (removed)" for i in sorted(nodes.keys() - new_nodes.keys())]
    not_applied += [f"nodes[id={i}] (added)" for i in sorted(new_nodes.keys() - nodes.keys())]
    apply: dict[int, NodeConfig] = {}
    applied: list[str] = []
    for node_id in sorted(nodes.keys() & new_nodes.keys()):
        old = nodes[node_id]
        keys = changed_keys(old, new_nodes[node_id])
        fixed = [k for k in keys if k in FIXED_NODE_KEYS]
        live = [k for k in keys if k not in FIXED_NODE_KEYS]
        not_applied += [f"nodes[id={node_id}].{k}" for k in fixed]
        if live:
            names = keys_of(NodeConfig)
            kept = {names[k].name: getattr(old, names[k].name) for k in fixed}
            apply[node_id] = dataclasses.replace(new_nodes[node_id], **kept)
            applied += [f"nodes[id={node_id}].{k}" for k in live]
    return ReloadPlan(apply, tuple(applied), tuple(not_applied))


class CommandHandler:
    """Requests in, responses out (sans-I/O).

    Parameters
    ----------
    operator
        What the commands act on.
    """

    def __init__(self, operator: Operator) -> None:
        self._op = operator

    def handle(self, line: bytes) -> dict[str, Any]:
        """One request line; its response object. Never raises on bad input."""
        if _nesting(line) > MAX_DEPTH:
            return {"ok": False, "error": f"request nested deeper than {MAX_DEPTH} levels"}
        try:
            request = json.loads(line)
        except (UnicodeDecodeError, ValueError) as err:
            return {"ok": False, "error": f"request is not JSON: {err}"}
        if not isinstance(request, dict) or not isinstance(request.get("cmd"), str):
            return {"ok": False, "error": 'request must be a JSON object with a "cmd" string'}
        cmd = request["cmd"]
        handler = self._commands().get(cmd)
        if handler is None:
            known = ", ".join(sorted(self._commands()))
            return {"ok": False, "error": f"unknown command {cmd!r}; commands: {known}"}
        try:
            return {"ok": True, "result": handler(request)}
        except ConfigError as err:
            where = f"{err.key}: " if err.key else ""
            return {"ok": False, "error": f"{where}{err.problem}"}
        except (ValueError, KeyError, TypeError, OverflowError) as err:
            return {"ok": False, "error": str(err) or type(err).__name__}
        except Exception as err:  # a bug of ours: answer and log it, keep serving
            log.exception("control command %r failed", cmd)
            return {"ok": False, "error": f"internal error: {err!r}"}

    def _commands(self) -> dict[str, Callable[[dict[str, Any]], Any]]:
        return {
            "status": lambda _: self._op.status(),
            "set-reference": self._set_reference,
            "set-mode": self._set_mode,
            "set-params": self._set_params,
            "drain": lambda _: {"draining": True, "binds": self._op.drain()},
            "stop": self._stop,
        }

    def _set_reference(self, req: dict[str, Any]) -> dict[str, Any]:
        node = req.get("node")
        return {"node": node, "reference": self._op.set_reference(node, req.get("value"))}

    def _set_mode(self, req: dict[str, Any]) -> dict[str, Any]:
        node = req.get("node")
        return {"node": node, "mode": self._op.set_mode(node, req.get("mode"))}

    def _set_params(self, req: dict[str, Any]) -> dict[str, Any]:
        params = req.get("params")
        if not isinstance(params, dict):
            raise ValueError('"params" must be an object of key: value')
        return self._op.set_params(req.get("node"), params)

    def _stop(self, _: dict[str, Any]) -> dict[str, Any]:
        self._op.request_stop()
        return {"stopping": True}


def _nesting(line: bytes) -> int:
    """Upper bound of the JSON nesting depth of ``line``, without parsing it.

    Brackets inside strings count too, which can only over-estimate: a request
    that needs them that deep is refused, which no command does.
    """
    depth = deepest = 0
    for byte in line.translate(None, _NOT_BRACKETS):
        if byte in _OPENING:
            depth += 1
            deepest = max(deepest, depth)
        else:
            depth -= 1
    return deepest


_OPENING = b"[{"
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")


def _peer_allowed(sock: socket.socket) -> bool:
    """Whether the connecting process runs as our user (or root)."""
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _PEERCRED.size)
    except OSError:
        return False
    _, uid, _ = _PEERCRED.unpack(raw)
    return uid in (0, os.getuid())


class ControlServer:
    """The Unix socket server of :class:`CommandHandler`.

    Parameters
    ----------
    path
        Where the socket lives; its directory is created (mode 0700) if missing.
    operator
        What the commands act on.
    after_command
        Called after every command (the front flushes queued worker commands).
    idle_timeout_s
        How long a connection may take over a request line before it is closed;
        one that finds every slot taken waits twice that for a free one, then
        gets a ``busy`` error.
    """

    def __init__(
        self,
        path: Path,
        operator: Operator,
        after_command: Callable[[], None],
        idle_timeout_s: float = IDLE_TIMEOUT_S,
    ) -> None:
        self.path = path
        self._handler = CommandHandler(operator)
        self._after = after_command
        self._idle_timeout_s = idle_timeout_s
        self._server: asyncio.base_events.Server | None = None
        self._slots = asyncio.Semaphore(MAX_CLIENTS)

    def _claim_path(self) -> None:
        """Refuse to start over another pool's live socket; clear a stale one."""
        parent = self.path.parent
        if not parent.exists():
            parent.mkdir(mode=0o700, parents=True)
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise OSError(f"{self.path} exists and is not a socket; refusing to replace it")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(os.fspath(self.path))
        except OSError:
            os.unlink(self.path)  # nobody listens: left over from a killed pool
            return
        finally:
            probe.close()
        raise OSError(f"another pool already listens on {self.path}")

    async def start(self) -> None:
        """Create the socket (mode 0600) and serve.

        Raises
        ------
        OSError
            The path cannot be used (another pool on it, not a socket, no permission).
        """
        self._claim_path()
        old = os.umask(0o177)  # the socket is born 0600: no window with wider access
        try:
            self._server = await asyncio.start_unix_server(
                self._client, path=os.fspath(self.path), limit=MAX_LINE
            )
        finally:
            os.umask(old)
        os.chmod(self.path, 0o600)

    async def close(self) -> None:
        """Stop serving and remove the socket file."""
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._server.wait_closed(), 1.0)
            self._server = None
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        sock = writer.get_extra_info("socket")
        try:
            if sock is None or not _peer_allowed(sock):
                writer.write(b'{"ok": false, "error": "permission denied"}\n')
                await writer.drain()
                return
            try:
                # Twice the idle timeout: by then every slot held when we came has
                # either served a request or been cut.
                await asyncio.wait_for(self._slots.acquire(), 2 * self._idle_timeout_s)
            except TimeoutError:
                writer.write(b'{"ok": false, "error": "busy: too many operator connections"}\n')
                await writer.drain()
                return
            try:
                await self._serve(reader, writer)
            finally:
                self._slots.release()
        except (ConnectionError, asyncio.IncompleteReadError):
            pass  # the client went away
        finally:
            writer.close()
            with contextlib.suppress(ConnectionError):
                await writer.wait_closed()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while True:
            try:
                line = await asyncio.wait_for(reader.readline(), self._idle_timeout_s)
            except TimeoutError:
                writer.write(b'{"ok": false, "error": "idle timeout"}\n')
                await writer.drain()
                return
            except (asyncio.LimitOverrunError, ValueError):
                writer.write(b'{"ok": false, "error": "request line too long"}\n')
                await writer.drain()
                return
            if not line:
                return
            if not line.strip():
                continue
            response = self._handler.handle(line)
            self._after()
            writer.write(json.dumps(response).encode() + b"\n")
            await writer.drain()
