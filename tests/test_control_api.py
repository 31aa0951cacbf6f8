"""The operator endpoint (cloud_pool.control_api) and its client (dpccs-ctl)."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import stat
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

from cloud_pool import ctl
from cloud_pool.control_api import CommandHandler, ControlServer
from cloud_pool.front import CommandError
from common.config import NodeConfig


class FakeOperator:
    def __init__(self) -> None:
        self.calls: list[tuple[str, object, object]] = []
        self.stopped = False

    def status(self) -> dict[str, Any]:
        return {"nodes": [], "workers": [], "drops": {}, "binds": 0, "draining": False}

    def set_reference(self, node: object, value: object) -> float:
        if node != 1:
            raise CommandError(f"no node {node}")
        self.calls.append(("ref", node, value))
        assert isinstance(value, float)
        return value

    def set_mode(self, node: object, mode: object) -> str:
        self.calls.append(("mode", node, mode))
        return str(mode)

    def set_params(self, node: object, params: Mapping[str, object]) -> dict[str, Any]:
        self.calls.append(("params", node, dict(params)))
        return {"node": node, "params": dict(params)}

    def drain(self) -> int:
        return 3

    def request_stop(self) -> None:
        self.stopped = True


@pytest.mark.parametrize(
    ("line", "error"),
    [
        (b"not json", "not JSON"),
        (b"[1, 2]", "JSON object"),
        (b'{"cmd": 5}', "JSON object"),
        (b'{"cmd": "reboot"}', "unknown command 'reboot'"),
        (b'{"cmd": "set-reference", "node": 2, "value": 0.1}', "no node 2"),
        (b'{"cmd": "set-params", "node": 1, "params": 5}', "params"),
        (b"\xff\xfe", "not JSON"),
    ],
)
def test_bad_requests_get_an_error_not_a_crash(line: bytes, error: str) -> None:
    answer = CommandHandler(FakeOperator()).handle(line)
    assert answer["ok"] is False and error in answer["error"]


def test_commands_reach_the_operator() -> None:
    op = FakeOperator()
    h = CommandHandler(op)
    assert h.handle(b'{"cmd": "set-reference", "node": 1, "value": 0.25}') == {
        "ok": True,
        "result": {"node": 1, "reference": 0.25},
    }
    assert h.handle(b'{"cmd": "drain"}')["result"] == {"draining": True, "binds": 3}
    assert h.handle(b'{"cmd": "stop"}')["result"] == {"stopping": True} and op.stopped


def test_settable_keys_exclude_identity() -> None:
    keys = NodeConfig.settable_keys()
    assert "lambda" in keys and "horizon" in keys and "pid_kp" in keys
    assert not {"id", "key_id", "key_file", "sample_period_s"} & set(keys)


def test_ctl_parses_assignments_as_toml_literals() -> None:
    payload = ctl._payload(
        ctl._parser().parse_args(
            ["set-params", "3", "lambda=0.05", "delay_aware=true", "horizon=15"]
        )
    )
    assert payload == {
        "cmd": "set-params",
        "node": 3,
        "params": {"lambda": 0.05, "delay_aware": True, "horizon": 15},
    }
    with pytest.raises(ValueError, match="KEY=VALUE"):
        ctl._parse_assignment("lambda")
    with pytest.raises(ValueError, match="TOML"):
        ctl._parse_assignment("lambda=fast")


def test_ctl_without_a_pool_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert ctl.main(["--socket", str(tmp_path / "absent.sock"), "status"]) == ctl.EXIT_USAGE
    err = capsys.readouterr().err
    assert "no control socket" in err and "dpccs-cloud running" in err
    assert err.count("\n") == 1  # one line, no traceback


def test_ctl_help_lists_the_commands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        ctl.main(["--help"])
    out = capsys.readouterr().out
    for cmd in ("status", "set-reference", "set-mode", "set-params", "drain", "stop"):
        assert cmd in out


def _serve(tmp_path: Path, op: FakeOperator, action: Any, idle_timeout_s: float = 30.0) -> Any:
    async def run() -> Any:
        server = ControlServer(tmp_path / "run" / "ctl.sock", op, lambda: None, idle_timeout_s)
        await server.start()
        try:
            return await asyncio.to_thread(action, server.path)
        finally:
            await server.close()

    return asyncio.run(run())


def test_server_socket_is_owner_only_and_serves_ctl(tmp_path: Path) -> None:
    op = FakeOperator()

    def action(path: Path) -> tuple[int, int, int, dict[str, Any]]:
        mode = stat.S_IMODE(os.stat(path).st_mode)
        parent = stat.S_IMODE(os.stat(path.parent).st_mode)
        rc = ctl.main(["--socket", str(path), "set-reference", "1", "0.3"])
        answer = ctl.request(path, {"cmd": "status"})
        return mode, parent, rc, answer

    mode, parent, rc, answer = _serve(tmp_path, op, action)
    assert mode == 0o600 and parent == 0o700
    assert rc == ctl.EXIT_OK and op.calls == [("ref", 1, 0.3)]
    assert answer["ok"] and answer["result"]["binds"] == 0
    assert not (tmp_path / "run" / "ctl.sock").exists()  # removed on close


def test_server_keeps_a_connection_through_bad_lines(tmp_path: Path) -> None:
    def action(path: Path) -> list[dict[str, Any]]:
        with socket.socket(socket.AF_UNIX) as sock:
            sock.connect(str(path))
            sock.sendall(b"garbage\n\n" + b'{"cmd": "drain"}\n')
            data = b""
            while data.count(b"\n") < 2:
                data += sock.recv(4096)
        return [json.loads(line) for line in data.splitlines()]

    answers = _serve(tmp_path, FakeOperator(), action)
    assert [a["ok"] for a in answers] == [False, True]


def test_refused_command_exits_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = _serve(
        tmp_path,
        FakeOperator(),
        lambda path: ctl.main(["--socket", str(path), "set-reference", "7", "0.3"]),
    )
    assert rc == ctl.EXIT_REFUSED
    assert "set-reference refused: no node 7" in capsys.readouterr().err


def test_stale_socket_is_replaced_but_a_live_one_is_not(tmp_path: Path) -> None:
    path = tmp_path / "run" / "ctl.sock"
    path.parent.mkdir()
    stale = socket.socket(socket.AF_UNIX)
    stale.bind(str(path))
    stale.close()  # a socket file nobody listens on: left by a killed pool
    assert _serve(tmp_path, FakeOperator(), lambda p: p.exists())

    async def twice() -> None:
        first = ControlServer(path, FakeOperator(), lambda: None)
        await first.start()
        try:
            with pytest.raises(OSError, match="already listens"):
                await ControlServer(path, FakeOperator(), lambda: None).start()
        finally:
            await first.close()

    asyncio.run(twice())
    path.write_text("not a socket")
    with pytest.raises(OSError, match="not a socket"):
        asyncio.run(ControlServer(path, FakeOperator(), lambda: None).start())


def _lines(sock: socket.socket, count: int) -> list[dict[str, Any]]:
    """Read ``count`` response lines (or until the server closes)."""
    data = b""
    while data.count(b"\n") < count:
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    return [json.loads(line) for line in data.splitlines()]


def test_deep_and_oversized_requests_get_an_error_and_no_traceback(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    deep = b"[" * 30_000 + b"]" * 30_000 + b"\n"  # 60 kB: under the size limit

    def action(path: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        with socket.socket(socket.AF_UNIX) as sock:
            sock.settimeout(10)
            sock.connect(str(path))
            sock.sendall(deep + b'{"cmd": "drain"}\n')
            nested = _lines(sock, 2)
        with socket.socket(socket.AF_UNIX) as sock:
            sock.settimeout(10)
            sock.connect(str(path))
            sock.sendall(b"x" * (200 * 1024) + b"\n")
            oversized = _lines(sock, 1)
        return nested, oversized

    with caplog.at_level("DEBUG"):
        nested, oversized = _serve(tmp_path, FakeOperator(), action)
    assert nested[0] == {"ok": False, "error": "request nested deeper than 32 levels"}
    assert nested[1]["ok"], "the connection stays usable"
    assert oversized == [{"ok": False, "error": "request line too long"}]
    assert not [r for r in caplog.records if r.exc_info], "no traceback logged"


def test_idle_clients_are_cut_so_a_seventeenth_is_served(tmp_path: Path) -> None:
    from cloud_pool.control_api import MAX_CLIENTS

    def action(path: Path) -> tuple[list[dict[str, Any]], list[list[dict[str, Any]]]]:
        idle = []
        for _ in range(MAX_CLIENTS):
            sock = socket.socket(socket.AF_UNIX)
            sock.settimeout(20)
            sock.connect(str(path))
            sock.sendall(b'{"cmd": "sta')  # a request begun and never finished
            idle.append(sock)
        try:
            with socket.socket(socket.AF_UNIX) as late:
                late.settimeout(20)  # a guard only: served after one idle timeout
                late.connect(str(path))
                late.sendall(b'{"cmd": "status"}\n')
                answer = _lines(late, 1)
            cut = [_lines(sock, 1) for sock in idle]
        finally:
            for sock in idle:
                sock.close()
        return answer, cut

    answer, cut = _serve(tmp_path, FakeOperator(), action, idle_timeout_s=0.5)
    assert answer[0]["ok"] and answer[0]["result"]["binds"] == 0
    assert cut == [[{"ok": False, "error": "idle timeout"}]] * MAX_CLIENTS
