"""``dpccs-cloud serve``: start-up refusals, clean SIGTERM; ``dpccs-fake-edge`` against it."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pool_config import write_config

from common.config import load_cloud_config
from common.protocol import NetTuple
from common.session import Bound, CloudGoodbye, EdgeSession
from lab.harness import console_script


def _serve(config: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [console_script("dpccs-cloud"), "serve", "--config", str(config), *extra],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda t: t.replace("horizon = 20", "horizon = 0"), "nodes[0].horizon"),
        (lambda t: t.replace("columns = 100", "columns = 30"), "nodes[0].columns"),
        (lambda t: t.replace("[bind]", "[bind]\nlifetime = 5"), "bind.lifetime"),
        (lambda t: t + "[[nodes]]\nid = 1\n", "nodes[1]"),
    ],
)
def test_config_errors_are_refused_in_one_line(tmp_path: Path, edit: object, expected: str) -> None:
    path = write_config(tmp_path, [1])
    path.write_text(edit(path.read_text()))  # type: ignore[operator]
    done = _serve(path)
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr
    assert str(path) in done.stderr and expected in done.stderr


def test_missing_config_and_bad_workers(tmp_path: Path) -> None:
    done = _serve(tmp_path / "absent.toml")
    assert done.returncode == 2 and "cannot read" in done.stderr
    path = write_config(tmp_path, [1])
    done = _serve(path, "--workers", "0")
    assert done.returncode == 2 and "--workers 0" in done.stderr


def test_a_key_file_readable_by_others_is_refused(tmp_path: Path) -> None:
    path = write_config(tmp_path, [1])
    (tmp_path / "keys" / "node-1.key").chmod(0o644)
    done = _serve(path)
    assert done.returncode == 2 and "chmod 600" in done.stderr


@pytest.fixture
def running(tmp_path: Path) -> Iterator[tuple[Path, subprocess.Popen[str]]]:
    path = write_config(tmp_path, [1, 2], workers=1)
    proc = subprocess.Popen(
        [console_script("dpccs-cloud"), "serve", "--config", str(path)],
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    line = proc.stderr.readline()
    assert "serving 2 nodes" in line, line
    yield path, proc
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def test_port_in_use_is_refused(
    running: tuple[Path, subprocess.Popen[str]], tmp_path: Path
) -> None:
    path, _ = running
    other = tmp_path / "other"
    other.mkdir()
    port = load_cloud_config(path).listen.port
    done = _serve(write_config(other, [1], port=port))
    assert done.returncode == 2 and "cannot listen" in done.stderr


def test_sigterm_says_goodbye_to_bound_edges_and_exits_0(
    running: tuple[Path, subprocess.Popen[str]],
) -> None:
    path, proc = running
    config = load_cloud_config(path)
    node = config.nodes[0]
    cloud = NetTuple("127.0.0.1", config.listen.port)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(10)
        session = EdgeSession(
            node_id=node.id,
            key_id=node.key_id,
            key=node.key_file.secret,
            cloud=cloud,
            internal=NetTuple(*sock.getsockname()),
            sample_period_us=20_000,
            counter_epoch=int(time.time()),
        )
        for data in session.start(time.monotonic()):
            sock.sendto(data, (cloud.host, cloud.port))

        def next_events() -> list[object]:
            data, addr = sock.recvfrom(2048)
            return list(session.receive(data, NetTuple(*addr), time.monotonic()))

        assert any(isinstance(e, Bound) for e in next_events())
        proc.send_signal(signal.SIGTERM)
        assert any(isinstance(e, CloudGoodbye) for e in next_events())
    assert proc.wait(timeout=30) == 0
    assert proc.stderr is not None and "Traceback" not in proc.stderr.read()
    assert not config.pool.control_socket.exists()


def test_fake_edge_command_reports_json(running: tuple[Path, subprocess.Popen[str]]) -> None:
    path, _ = running
    done = subprocess.run(
        [console_script("dpccs-fake-edge"), "--config", str(path), "--nodes", "1-2", "--duration",
         "1.5", "--rebind-at", "0.7", "--substep", "0.005", "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    nodes = json.loads(done.stdout)["nodes"]
    assert [n["node_id"] for n in nodes] == [1, 2]
    for n in nodes:
        assert n["ticks"] >= 50 and n["controls"] >= 0.8 * n["ticks"] - 10
        # One rebinding, and the pool told the edge its new mapped tuple at once.
        assert n["rebinds"] == 1 and len(n["mapped"]) == 2
        assert n["mode_ticks"].get("PID", 0) > 0


def test_telemetry_recording_is_flushed_on_sigterm(tmp_path: Path) -> None:
    path = write_config(tmp_path, [1], workers=1)
    rrd = tmp_path / "run.rrd"
    proc = subprocess.Popen(
        [console_script("dpccs-cloud"), "serve", "--config", str(path), "--rrd", str(rrd)],
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    assert "serving 1 nodes" in proc.stderr.readline()
    done = subprocess.run(
        [console_script("dpccs-fake-edge"), "--config", str(path), "--duration", "1.0",
         "--substep", "0.005", "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 0
    assert rrd.stat().st_size > 1000  # exchanges, bind events and pool statistics
