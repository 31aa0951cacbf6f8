"""Write cloud pool configurations (with their key files) and run pools for the pool's tests."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import signal
import subprocess
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from cloud_pool import ctl
from cloud_pool.ipc import NodeParams
from common.config import CloudConfig, load_cloud_config
from common.protocol import Mode, NetTuple, Source
from lab.fake_edge import FakeEdgeFleet, FakeNodeSpec
from lab.harness import TomlTable, console_script, free_port, write_cloud_toml, write_key
from lab.plant import BallBeamParams

#: Node parameters for the sans-I/O worker tests (test_ipc, test_fleet); vary with
#: dataclasses.replace.
NODE_PARAMS = NodeParams(
    sample_period_ns=20_000_000,
    horizon=10,
    columns=100,
    lam=0.1,
    increment_penalty=0.0,
    delay_aware=False,
    pid_kp=9.0,
    pid_ki=3.0,
    pid_kd=7.5,
    pid_derivative_filter_n=10.0,
    u_min=-0.8,
    u_max=0.8,
    reference=0.2,
    dither=0.01,
    ddpc_dither=0.0,
    auto_switch=True,
    blend_samples=25,
    recheck_every=25,
    max_gap=5,
    min_innovation=1e-3,
    ridge=1e-8,
    # The paper's sliding window, unfiltered: tests that compare with an oracle need it.
    gate_max_age=0,
    prefilter_hz=0.0,
)


def write_config(
    directory: Path,
    node_ids: list[int],
    *,
    port: int | None = None,
    workers: int = 2,
    lifetime_s: float = 130.0,
    retention_s: float = 3600.0,
    horizon: int = 20,
    columns: int = 100,
    lam: float = 0.01,
    dither: float = 0.01,
    ddpc_dither: float = 0.0,
    delay_aware: bool = False,
    references: dict[int, float] | None = None,
) -> Path:
    """A cloud.toml in ``directory`` serving ``node_ids`` on loopback; its path.

    Key ids are node id + 1000 so that a mix-up of the two shows. The defaults
    are the loop the issue's tests run: N = 20, j = 100 (2N + j - 1 = 139
    samples, 2.8 s of PID at 50 Hz), lambda = 0.01, a 0.01 rad PRBS dither.
    A key file already in ``directory/keys`` is kept (a rewritten config serves
    the same nodes).
    """
    refs = references or {}
    nodes: list[TomlTable] = []
    for node in node_ids:
        key = directory / "keys" / f"node-{node}.key"
        if not key.exists():
            write_key(key)
        nodes.append(
            {
                "id": node,
                "key_id": node + 1000,
                "key_file": key,
                "horizon": horizon,
                "columns": columns,
                "lambda": lam,
                "dither_rad": dither,
                "ddpc_dither_rad": ddpc_dither,
                # The loop these tests were designed on: the paper's sliding window, y
                # unfiltered (the shipped gate and prefilter are tested in-process and by
                # the demo and the experiments).
                "column_gate": False,
                "prefilter_hz": 0.0,
                # The product's default is on; the tests opt in where they test it.
                "delay_aware": delay_aware,
                "u_min_rad": -0.8,
                "u_max_rad": 0.8,
                "reference_m": refs.get(node, 0.2),
            }
        )
    return write_cloud_toml(
        directory / "cloud.toml",
        port=free_port() if port is None else port,
        control_socket=directory / "run" / "cloud.sock",
        nodes=nodes,
        pool={"workers": workers, "silent_node_retention_s": retention_s},
        bind={"lifetime_s": lifetime_s},
    )


# --- a running pool ---------------------------------------------------------------------------


T = TypeVar("T")


async def poll(fetch: Callable[[], T], until: Callable[[T], bool], timeout: float, what: str) -> T:
    """Call ``fetch`` (in a thread: it blocks) every 0.1 s until ``until`` holds.

    Raises
    ------
    AssertionError
        Not within ``timeout`` seconds, with the last value fetched.
    """
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while True:
        value = await asyncio.to_thread(fetch)
        if until(value):
            return value
        if loop.time() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}; last: {value}")
        await asyncio.sleep(0.1)


def pool_status(control_socket: Path) -> dict[str, Any]:
    """``dpccs-ctl status --json``, through the library call the CLI makes."""
    answer = ctl.request(control_socket, {"cmd": "status"})
    assert answer["ok"], answer
    result = answer["result"]
    assert isinstance(result, dict)
    return result


def status_line(status: dict[str, Any], node_id: int) -> dict[str, Any]:
    """One node's line of a status (exactly one must exist)."""
    (line,) = [n for n in status["nodes"] if n["node"] == node_id]
    assert isinstance(line, dict)
    return line


#: The plant the pool tests' fake edges simulate (a 5 ms RK4 step: cheap, still accurate).
PLANT = BallBeamParams(substep=0.005)


@dataclasses.dataclass
class Pool:
    """A ``dpccs-cloud serve`` process and how to reach it."""

    config: CloudConfig
    config_path: Path
    socket: Path
    cloud: NetTuple
    process: subprocess.Popen[str]
    #: Everything the pool wrote to stderr so far (a thread drains the pipe: a full
    #: pipe would block the pool's logging, and with it the pool).
    log: list[str]
    _drain: threading.Thread

    def status(self) -> dict[str, Any]:
        """``dpccs-ctl status`` as JSON."""
        return pool_status(self.socket)

    def node(self, node_id: int) -> dict[str, Any]:
        """One node's line of the status."""
        return status_line(self.status(), node_id)

    def workers_alive(self) -> bool:
        """Whether every worker process is up (samples sent before are not answered)."""
        return all(w["alive"] for w in self.status()["workers"])

    def fleet(self, ids: list[int]) -> FakeEdgeFleet:
        """Fake edges for these configured nodes (plant seeded by node id)."""
        by_id = {n.id: n for n in self.config.nodes}
        specs = [
            FakeNodeSpec.from_config(by_id[i], dataclasses.replace(PLANT, seed=i)) for i in ids
        ]
        return FakeEdgeFleet(specs, self.cloud)

    def stop(self, timeout: float = 30.0) -> str:
        """SIGTERM, wait for a clean exit (status 0, no traceback); what it wrote after start."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        status = self.process.wait(timeout=timeout)
        self._drain.join(timeout)
        rest = "".join(self.log)
        assert status == 0, rest
        assert "Traceback" not in rest, rest
        return rest


@contextlib.contextmanager
def serve_pool(config_path: Path, *args: str) -> Iterator[Pool]:
    """Run ``dpccs-cloud serve --config config_path *args`` until the block ends.

    Returns once the pool says it serves (no guessing with sleeps); stops it with
    SIGTERM at the end unless the block did (:meth:`Pool.stop`).
    """
    config = load_cloud_config(config_path)
    proc = subprocess.Popen(
        [console_script("dpccs-cloud"), "serve", "--config", str(config_path), *args],
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    started: list[str] = []
    for line in proc.stderr:
        started.append(line)
        if "serving" in line:
            break
    else:
        proc.wait(timeout=30)
        raise AssertionError("pool did not start:\n" + "".join(started))
    log: list[str] = []
    drain = threading.Thread(target=lambda: log.extend(proc.stderr or ()), daemon=True)
    drain.start()
    pool = Pool(
        config,
        config_path,
        config.pool.control_socket,
        NetTuple("127.0.0.1", config.listen.port),
        proc,
        log,
        drain,
    )
    try:
        yield pool
    except BaseException:
        # The block's own failure is the one to report: just end the pool.
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
        raise
    if proc.poll() is None:
        pool.stop()


def in_ddpc(fleet: FakeEdgeFleet, ids: list[int], fresh: int) -> bool:
    """Each node's last ``fresh`` ticks applied fresh DDPC sequences."""
    for i in ids:
        rec = fleet.nodes[i].record
        n = len(rec.k)
        if n < fresh:
            return False
        for j in range(n - fresh, n):
            if rec.source[j] != Source.FRESH or rec.mode[j] != Mode.DDPC:
                return False
    return True
