"""``dpccs-cloud serve`` and SIGHUP: reload, never death (a real pool process)."""

from __future__ import annotations

import signal
import time
from pathlib import Path

from edge_session import Edge
from pool_config import Pool, serve_pool, write_config

from cloud_pool.control_api import plan_reload
from common.config import load_cloud_config
from common.session import Bound


def _logged(pool: Pool, text: str, timeout: float = 30.0) -> str:
    """The first line of the pool's stderr containing ``text`` (it comes asynchronously)."""
    deadline = time.monotonic() + timeout
    while True:
        lines = [line for line in "".join(pool.log).splitlines() if text in line]
        if lines:
            return lines[0]
        assert pool.process.poll() is None, f"the pool exited: {pool.process.returncode}"
        assert time.monotonic() < deadline, f"no line with {text!r}: {''.join(pool.log)}"
        time.sleep(0.05)


def test_sighup_applies_node_keys_reports_the_rest_and_survives_a_broken_file(
    tmp_path: Path,
) -> None:
    path = write_config(tmp_path, [1, 2], workers=1, lam=0.01)
    good = path.read_text()
    edge = Edge(path)
    try:
        with serve_pool(path) as pool:
            deadline = time.monotonic() + 30
            while not pool.workers_alive():
                assert time.monotonic() < deadline
                time.sleep(0.05)
            hello, controls = edge.bind_and_exchange(3)
            assert [type(e) for e in hello] == [Bound] and controls == 3

            changed = good.replace("lifetime_s = 130.0", "lifetime_s = 120.0")
            first, second = changed.split("lambda = 0.01", 1)  # node 1's lambda only
            path.write_text(first + "lambda = 0.05" + second)
            pool.process.send_signal(signal.SIGHUP)
            applied = _logged(pool, "reload: applied")
            assert applied.endswith("reload: applied nodes[id=1].lambda"), applied
            fixed = _logged(pool, "reload: not applied")
            assert fixed.endswith("restart to change: bind.lifetime_s"), fixed
            assert pool.node(1)["lambda"] == 0.05 and pool.node(2)["lambda"] == 0.01

            path.write_text("[listen\n")
            pool.process.send_signal(signal.SIGHUP)
            refused = _logged(pool, "keeping the running configuration")
            assert str(path) in refused
            assert pool.node(1)["lambda"] == 0.05
            # Still answering: the bound edge's samples get their CONTROLs.
            _, controls = edge.bind_and_exchange(3)
            assert controls == 3
            log = pool.stop()
        assert "Traceback" not in log
    finally:
        edge.close()


def test_reload_plan_keeps_a_nodes_fixed_keys_and_names_added_nodes(tmp_path: Path) -> None:
    path = write_config(tmp_path, [1], horizon=20)
    running = load_cloud_config(path)
    node = path.read_text().split("[[nodes]]\n", 1)[1]
    text = path.read_text().replace("horizon = 20", "horizon = 15")
    text = text.replace("[[nodes]]\nid = 1\n", "[[nodes]]\nid = 1\nsample_period_s = 0.01\n")
    text += "[[nodes]]\n" + node.replace("id = 1\n", "id = 3\n").replace("1001", "1003")
    path.write_text(text)
    new = load_cloud_config(path)
    plan = plan_reload(running, {n.id: n for n in running.nodes}, new)
    assert plan.applied == ("nodes[id=1].horizon",)
    assert plan.not_applied == ("nodes[id=3] (added)", "nodes[id=1].sample_period_s")
    assert plan.nodes[1].horizon == 15 and plan.nodes[1].sample_period_s == 0.02
