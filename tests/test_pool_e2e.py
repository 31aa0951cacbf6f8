"""The cloud pool end to end: real UDP on loopback, real worker processes, fake edges.

One pool (``dpccs-cloud serve``, two workers, bind lifetime 3 s) serves the whole
module; each test drives its own nodes with :class:`FakeEdgeFleet` in this
process, so the tests do not disturb each other. Every assertion is on what the
fake edges recorded (ticks, modes, sources) or on the pool's own counters, never
on wall-clock durations: timeouts only stop a test that would otherwise hang.

Loop under test: ball-beam at 50 Hz, N = 20, j = 100 (2N + j - 1 = 139 samples =
2.8 s of PID), lambda = 0.01, 0.01 rad PRBS dither during the bootstrap.
"""

from __future__ import annotations

import asyncio
import json
import os
import random
import signal
import socket
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pool_config import Pool, in_ddpc, poll, serve_pool, write_config

from common.protocol import Direction, Mode, NetTuple, Source, TagKey, seal
from common.protocol import Sample as SampleMsg
from lab.fake_edge import FakeEdgeFleet, NodeRecord, quantile
from lab.harness import console_script

LIFETIME_S = 3.0
HORIZON = 20
REFERENCES = {n: round(0.15 + 0.005 * n, 4) for n in range(2, 22)}  # the twenty
NODES = list(range(1, 41))


@pytest.fixture(scope="module")
def pool(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Pool]:
    tmp = tmp_path_factory.mktemp("pool")
    path = write_config(tmp, NODES, lifetime_s=LIFETIME_S, horizon=HORIZON, references=REFERENCES)
    with serve_pool(path, "--log-level", "INFO") as served:
        yield served


def run(coro: Any) -> Any:
    return asyncio.run(coro)


def tracking_error(rec: NodeRecord, reference: float, ticks: int) -> float:
    return max(abs(y - reference) for y in rec.y[-ticks:])


def switch_tick(rec: NodeRecord) -> int:
    return next(rec.k[i] for i in range(len(rec.k)) if rec.mode[i] == Mode.DDPC)


def test_one_node_bootstraps_switches_and_holds(pool: Pool) -> None:
    async def scenario() -> FakeEdgeFleet:
        fleet = pool.fleet([1])
        await fleet.start()
        await fleet.wait_until(lambda: in_ddpc(fleet, [1], 50), timeout=30)
        await fleet.wait_until(lambda: fleet.nodes[1].k >= 450, timeout=30)
        await fleet.stop()
        return fleet

    fleet = run(scenario())
    rec = fleet.nodes[1].record
    k_switch = switch_tick(rec)
    needed = 2 * HORIZON + 100 - 1
    # The cloud answered in PID until the window held 2N + j - 1 samples, then in DDPC.
    first_ddpc = next(rec.control_k[i] for i in range(len(rec.control_k))
                      if rec.control_mode[i] == Mode.DDPC)  # fmt: skip
    assert rec.first_sample_k is not None
    assert first_ddpc - rec.first_sample_k == needed - 1
    assert rec.fresh_modes_since(k_switch) == {Mode.DDPC}
    assert tracking_error(rec, 0.2, 50) < 0.01, "DDPC does not hold r = 0.2 m"
    assert pool.node(1)["collected"] == needed


def test_twenty_nodes_each_hold_their_own_reference(pool: Pool) -> None:
    ids = list(REFERENCES)

    async def scenario() -> FakeEdgeFleet:
        fleet = pool.fleet(ids)
        await fleet.start()
        await fleet.wait_until(lambda: in_ddpc(fleet, ids, 50), timeout=40)
        await fleet.wait_until(lambda: min(fleet.nodes[i].k for i in ids) >= 450, timeout=40)
        await fleet.stop()
        return fleet

    fleet = run(scenario())
    errors = {i: tracking_error(fleet.nodes[i].record, REFERENCES[i], 50) for i in ids}
    assert max(errors.values()) < 0.01, errors
    for i in ids:
        rec = fleet.nodes[i].record
        assert rec.fresh_modes_since(switch_tick(rec)) == {Mode.DDPC}
        # The bootstrap's transient from 0.1 m is normal operation: the guard stays out.
        assert Mode.GUARD not in {Mode(m) for m in rec.mode}, f"node {i}"


def test_kill_9_worker_nodes_get_sequences_within_1_s_and_stay_ddpc(pool: Pool) -> None:
    ids = list(range(22, 30))

    async def scenario() -> tuple[FakeEdgeFleet, list[int], dict[int, int], dict[str, Any]]:
        fleet = pool.fleet(ids)
        await fleet.start()
        await fleet.wait_until(lambda: in_ddpc(fleet, ids, 30), timeout=30)
        before = await asyncio.to_thread(pool.status)
        victim = before["workers"][0]
        affected = [i for i in ids if i in victim["nodes"]]
        at_kill = {i: fleet.nodes[i].k for i in ids}
        os.kill(victim["pid"], signal.SIGKILL)
        # 3 s of ticks after the kill: the gap, the restart, and the DDPC that follows.
        await fleet.wait_until(
            lambda: all(fleet.nodes[i].k >= at_kill[i] + 150 for i in ids), timeout=30
        )
        after = await asyncio.to_thread(pool.status)
        await fleet.stop()
        return fleet, affected, at_kill, after

    fleet, affected, at_kill, after = run(scenario())
    assert affected, "the killed worker hosted none of this test's nodes"
    assert after["workers"][0]["alive"] and after["workers"][0]["restarts"] >= 1
    for i in affected:
        rec = fleet.nodes[i].record
        # 50 ticks at 50 Hz = 1 s: the longest run without a fresh sequence.
        assert rec.longest_stale_run(at_kill[i]) <= 50, f"node {i}"
        assert rec.fresh_modes_since(at_kill[i]) == {Mode.DDPC}, f"node {i} fell back to PID"
        line = next(n for n in after["nodes"] if n["node"] == i)
        assert line["restores"] >= 1 and line["mode"] == "DDPC"
    for i in set(ids) - set(affected):
        assert fleet.nodes[i].record.longest_stale_run(at_kill[i]) <= 10


def test_nat_rebinding_keeps_ddpc_and_its_data(pool: Pool) -> None:
    ids = [30, 31]

    async def scenario() -> tuple[FakeEdgeFleet, int, NetTuple, dict[str, Any], dict[str, Any]]:
        fleet = pool.fleet(ids)
        await fleet.start()
        await fleet.wait_until(lambda: in_ddpc(fleet, ids, 30), timeout=30)
        before = await asyncio.to_thread(pool.node, 30)
        new = await fleet.rebind(30)
        k_rebind = fleet.nodes[30].k
        await fleet.run_ticks(30, 100, timeout=20)
        after = await asyncio.to_thread(pool.node, 30)
        await fleet.stop()
        return fleet, k_rebind, new, before, after

    fleet, k_rebind, new, before, after = run(scenario())
    rec = fleet.nodes[30].record
    assert before["mapped"] != str(new) and after["mapped"] == str(new)
    assert after["worker"] == before["worker"]
    assert rec.longest_stale_run(k_rebind) <= 3
    assert rec.fresh_modes_since(k_rebind) == {Mode.DDPC}
    assert after["collected"] == after["needed"]
    assert (after["restores"], after["gap_restarts"], after["gap_resumes"]) == (0, 0, 0)
    assert pool.status()["binds_moved"] >= 1


def _kernel_drops(port: int) -> int:
    """Datagrams the kernel dropped on the pool's UDP socket (full receive buffer)."""
    total = 0
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        fields = line.split()
        if int(fields[1].split(":")[1], 16) == port:
            total += int(fields[-1])
    return total


def _unauthenticated(pool: Pool, rng: random.Random, n: int, bound_key_id: int) -> list[bytes]:
    """Garbage of every kind: random, truncated, unknown key, known key with a bad tag."""
    node = pool.config.nodes[0]
    sample = SampleMsg(1, 1, 0.0, 0.1, -1, -1, 0, 0, -1, Mode.PID, Source.NONE)
    forged = seal(
        sample, key_id=node.key_id, counter=1, key=TagKey(b"x" * 32), direction=Direction.UP
    )
    unknown = seal(sample, key_id=999_999, counter=1, key=TagKey(b"y" * 32), direction=Direction.UP)
    kinds = [
        lambda: rng.randbytes(rng.randrange(0, 300)),
        lambda: forged[: rng.randrange(0, len(forged))],
        lambda: unknown,
        lambda: forged[:-1] + bytes([forged[-1] ^ 1]),
        lambda: seal(sample, key_id=bound_key_id, counter=rng.randrange(2, 2**40),
                     key=TagKey(b"z" * 32), direction=Direction.UP),
    ]  # fmt: skip
    return [kinds[i % len(kinds)]() for i in range(n)]


def test_flood_of_unauthenticated_and_replayed_datagrams_changes_nothing(pool: Pool) -> None:
    ids = [32, 33]
    key_33 = next(n.key_id for n in pool.config.nodes if n.id == 33)
    garbage = _unauthenticated(pool, random.Random(4), 50_000, key_33)

    async def scenario() -> tuple[FakeEdgeFleet, int, int, dict[str, int], dict[str, int], int]:
        fleet = pool.fleet(ids)
        await fleet.start()
        await fleet.wait_until(lambda: in_ddpc(fleet, ids, 30), timeout=30)
        captured = fleet.captured(32)
        replays = [captured[i % len(captured)] for i in range(10_000)]
        before = (await asyncio.to_thread(pool.status))["drops"]
        kernel_before = _kernel_drops(pool.cloud.port)
        k0 = fleet.nodes[32].k
        flood = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        flood.setblocking(False)
        dest = (pool.cloud.host, pool.cloud.port)
        # 25 unauthenticated + 5 replayed every millisecond: 60,000 in 2 s, paced so the
        # pool's socket buffer never overflows (the kernel would drop them uncounted).
        for step in range(2000):
            for data in garbage[step * 25 : (step + 1) * 25]:
                flood.sendto(data, dest)
            fleet.send_raw(32, replays[step * 5 : (step + 1) * 5])
            await asyncio.sleep(0.001)
        flood.close()
        k1 = fleet.nodes[32].k

        def counted(drops: dict[str, int]) -> bool:  # by the pool, or lost in the kernel
            seen = sum(drops[r] - before[r] for r in drops)
            return seen + _kernel_drops(pool.cloud.port) - kernel_before >= 60_000

        after = await poll(lambda: pool.status()["drops"], counted, 20, "the flood's drops")
        kernel = _kernel_drops(pool.cloud.port) - kernel_before
        await fleet.stop()
        return fleet, k0, k1, before, after, kernel

    fleet, k0, k1, before, after, kernel = run(scenario())
    delta = {r: after[r] - before[r] for r in after}
    assert kernel == 0, f"the kernel dropped {kernel} datagrams: the test flooded too fast"
    assert delta["replayed"] == 10_000, delta
    assert sum(delta.values()) - delta["replayed"] == 50_000, delta
    for i in ids:
        rec = fleet.nodes[i].record
        assert rec.fresh_modes_since(k0) == {Mode.DDPC}
        # Never without a usable sequence: the edge walked along its last one at worst.
        assert rec.longest_stale_run(k0) < HORIZON
        assert sum(rec.source[i] == Source.FRESH for i in rec.ticks_since(k0)) >= 0.95 * (k1 - k0)
        n = len(rec.control_k)
        before = [rec.delay_ns[j] for j in range(n) if k0 - 100 <= rec.control_k[j] < k0]
        during = [rec.delay_ns[j] for j in range(n) if k0 <= rec.control_k[j] <= k1]
        assert len(during) >= 0.95 * (k1 - k0)
        # The edges' delays: close to before the flood and nine in ten well inside one
        # sample period. This process floods and runs the edges on 2 shared cores, so the
        # margin is a quarter period, not a timing benchmark (benchmarks/ has those).
        p50_before, p50_during = quantile(before, 0.5), quantile(during, 0.5)
        assert p50_before is not None and p50_during is not None
        assert p50_during <= p50_before + 5_000_000, (p50_before, p50_during)
        assert (quantile(during, 0.9) or 0) < 10_000_000


def _ctl(pool: Pool, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [console_script("dpccs-ctl"), "--socket", str(pool.socket), *args],
        capture_output=True,
        text=True,
        timeout=30,
    )


def test_dpccs_ctl_status_set_reference_and_set_params(pool: Pool) -> None:
    ids = [34, 35]

    async def scenario() -> tuple[FakeEdgeFleet, int, list[subprocess.CompletedProcess[str]]]:
        fleet = pool.fleet(ids)
        await fleet.start()
        await fleet.wait_until(lambda: in_ddpc(fleet, ids, 30), timeout=30)
        done = [
            await asyncio.to_thread(_ctl, pool, "status"),
            await asyncio.to_thread(_ctl, pool, "status", "--json"),
            await asyncio.to_thread(_ctl, pool, "set-reference", "34", "0.22"),
            await asyncio.to_thread(_ctl, pool, "set-params", "35", "lambda=0.02"),
            await asyncio.to_thread(_ctl, pool, "set-reference", "999", "0.3"),
            await asyncio.to_thread(_ctl, pool, "set-params", "35", "lambda=-1"),
        ]
        k_set = fleet.nodes[34].k
        await fleet.run_ticks(34, 300, timeout=30)
        await fleet.stop()
        return fleet, k_set, done

    fleet, k_set, (status, status_json, set_ref, set_params, bad_node, bad_value) = run(scenario())
    assert status.returncode == 0, status.stderr
    line_34 = next(line for line in status.stdout.splitlines() if line.split()[:1] == ["34"])
    assert "DDPC" in line_34 and str(fleet.nodes[34].local.port) in line_34
    nodes = {n["node"]: n for n in json.loads(status_json.stdout)["nodes"]}
    assert nodes[34]["mapped"] == str(fleet.nodes[34].local) and nodes[34]["bound"]
    assert nodes[34]["mode"] == "DDPC" and nodes[34]["N"] == HORIZON
    assert set_ref.returncode == 0 and set_params.returncode == 0
    assert bad_node.returncode == 1 and "no node 999" in bad_node.stderr
    assert (
        bad_value.returncode == 1
        and "lambda: got integer -1; allowed: number in [0, 1000000]" in bad_value.stderr
    )
    rec = fleet.nodes[34].record
    assert tracking_error(rec, 0.22, 50) < 0.01, "node 34 did not follow its new reference"
    assert rec.fresh_modes_since(k_set) == {Mode.DDPC}
    line_35 = pool.node(35)
    assert line_35["lambda"] == 0.02
    # set-params rebuilt node 35 from the front's copy of its data: still DDPC, no bootstrap.
    rec35 = fleet.nodes[35].record
    assert rec35.fresh_modes_since(k_set) == {Mode.DDPC}


def test_bind_expires_after_lifetime_is_renewed_by_traffic_and_a_return_resumes_ddpc(
    pool: Pool,
) -> None:
    node = 36

    async def poll_status(predicate: Any, timeout: float) -> dict[str, Any]:
        return await poll(lambda: pool.node(node), predicate, timeout, f"node {node}'s status")

    async def scenario() -> tuple[
        FakeEdgeFleet, dict[str, Any], dict[str, Any], dict[str, Any], int, int, int, int
    ]:
        fleet = pool.fleet([node])
        await fleet.start()
        await fleet.wait_until(lambda: in_ddpc(fleet, [node], 30), timeout=30)
        renewed = await poll_status(lambda n: (n["bind_age_s"] or 0) > LIFETIME_S, 10)
        expired_before = (await asyncio.to_thread(pool.status))["binds_expired"]
        fleet.pause(node)  # the edge goes silent: no samples, no HELLO
        k_pause = fleet.nodes[node].k
        gone = await poll_status(lambda n: not n["bound"], 15)
        k_gone = fleet.nodes[node].k
        fleet.pause(node, False)
        k_back = fleet.nodes[node].k
        await fleet.wait_until(lambda: in_ddpc(fleet, [node], 50), timeout=20)
        expired = (await asyncio.to_thread(pool.status))["binds_expired"] - expired_before
        back = await asyncio.to_thread(pool.node, node)
        await fleet.stop()
        return fleet, renewed, gone, back, k_pause, k_gone, k_back, expired

    fleet, renewed, gone, line, k_pause, k_gone, k_back, expired = run(scenario())
    rec = fleet.nodes[node].record
    assert renewed["bound"] and renewed["bind_idle_s"] < LIFETIME_S  # older than a lifetime
    assert (k_gone - k_pause) * 0.02 >= LIFETIME_S  # it lived its lifetime after the last packet
    assert not gone["bound"] and expired == 1
    assert line["bound"] and line["gap_resumes"] == 1 and line["gap_restarts"] == 0
    # The return resumed DDPC on the kept predictor: PID for N samples, not 2N + j.
    pid_fresh = sum(1 for i in rec.ticks_since(k_back)
                    if rec.source[i] == Source.FRESH and rec.mode[i] == Mode.PID)  # fmt: skip
    assert pid_fresh <= HORIZON + 2
