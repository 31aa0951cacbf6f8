"""The cloud pool behind a real Linux NAT (nftables masquerade, conntrack), in namespaces.

Topology (``tests/netns.py``, ``docs/real-nat.md``)::

    dpccs-edge-<id>                          dpccs-nat-<id>              dpccs-cloud-<id>
    fake edge 10.77.1.2:e ─▶ dpccs-wan ─▶ 10.77.1.1 │ masquerade │ 10.77.2.1 ─▶ pool 10.77.2.2:47000
              (internal)     delay only,             to :20000-29999 random
                             leaves from             numgen loss 3 ‰ each way
                             10.77.1.2:31xxx

``dpccs-wan`` is itself a NAPT: whatever sits behind it sees *its* outside tuple. It
therefore runs on the inside of the kernel NAT (in the edge namespace), where its
translation is just one more hop of the private network, and the cloud sees only the
kernel NAT's mapping. Its ports (31000-31999) and the masquerade's (20000-29999) are
disjoint, so a mapped tuple in 20000-29999 on 10.77.2.1 can only be the kernel's; and
every mapped tuple the pool reports is also checked against the NAT's conntrack table.

One namespace set, pool (one worker, bind lifetime 130 s) and relay serve the module;
each test runs its own fake edge node (simulated ball-beam, real protocol, real UDP) in
a thread that entered the edge namespace. Assertions are on what the node recorded,
the pool's ``dpccs-ctl status`` and the NAT's conntrack table; waits are on events or
polls with deadlines, which only stop a test that would otherwise hang.

Loop: 50 Hz, N = 20, j = 100 (2N + j - 1 = 139 samples of PID bootstrap), lambda = 0.01.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import subprocess
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any, NoReturn, TypeVar

import netns
import pytest
from netns import (
    CLOUD_ADDR,
    EDGE_ADDR,
    MASQUERADE_PORTS,
    NAT_OUTSIDE_ADDR,
    ConntrackEntry,
    NetnsUnavailable,
    Process,
    Topology,
)
from pool_config import poll, pool_status, status_line, write_config

from common.config import CloudConfig, load_cloud_config
from common.protocol import Mode, NetTuple, Source
from lab.fake_edge import FakeEdgeFleet, FakeNodeSpec
from lab.harness import console_script
from lab.plant import BallBeamParams

pytestmark = pytest.mark.netns


HORIZON = 20
COLUMNS = 100
TS = 0.02
CLOUD_PORT = 47000
#: Loss of the NAT's forward chain, each direction: within the paper's 0.2-0.6 %.
LOSS_PER_MILLE = 3
#: dpccs-wan's own mapped ports: disjoint from the masquerade's, so the two never mix.
RELAY_PORTS = (31000, 31999)
#: Idle timeout of the NAT's UDP mappings in the expiry test (s).
UDP_TIMEOUT_S = 2
PLANT = BallBeamParams(substep=0.005)
NODES = [1, 2, 3, 4]
#: The paper's evening Beijing delays, without their loss: loss is the nft rule's job.
PROFILE_TOML = """\
[profile.realnat-delay]
base = "paper-beijing-17h"
description = "paper-beijing-17h delays only (loss: the NAT's nft rule)"
loss = { rate = 0.0 }
"""


T = TypeVar("T")


def _ci() -> bool:
    return os.environ.get("CI", "") not in ("", "0", "false")


def _cannot_run(reason: str) -> NoReturn:
    """Skip with the reason; in CI (root, tools installed by .ci/run) that is a failure."""
    if _ci():
        pytest.fail(f"real-NAT suite must run in CI but cannot: {reason}")
    pytest.skip(f"real-NAT suite: {reason}")


def _tuple(text: str) -> NetTuple:
    host, _, port = text.rpartition(":")
    return NetTuple(host.strip("[]"), int(port))


@dataclasses.dataclass
class Lab:
    """The running namespaces, pool and relay."""

    topo: Topology
    config: CloudConfig
    pool: Process
    relay: Process
    relay_inside: NetTuple

    @property
    def control_socket(self) -> Path:
        return self.config.pool.control_socket

    def status(self) -> dict[str, Any]:
        return pool_status(self.control_socket)

    def node(self, node_id: int) -> dict[str, Any]:
        return status_line(self.status(), node_id)

    def ctl_cli_status(self) -> dict[str, Any]:
        """``dpccs-ctl status --json`` as an operator runs it."""
        out = subprocess.run(
            [console_script("dpccs-ctl"), "--socket", str(self.control_socket), "status", "--json"],
            capture_output=True,
            text=True,
            timeout=20,
            check=True,
        ).stdout
        result = json.loads(out)
        assert isinstance(result, dict)
        return result

    def relay_stats(self) -> dict[str, Any]:
        """The relay's ``stats`` answer."""
        start = len(self.relay.stdout)
        self.relay.send("stats")
        line = self.relay.wait_line(lambda s: s.startswith("stats "), 10, start=start)
        stats = json.loads(line.removeprefix("stats "))
        assert isinstance(stats, dict)
        return stats

    def relay_mapped(self, internal: NetTuple) -> NetTuple:
        """Where the relay sends ``internal``'s flow from (the kernel NAT's inside view)."""
        (flow,) = [f for f in self.relay_stats()["flows"] if f["internal"] == str(internal)]
        assert flow["mapped"] is not None, flow
        return _tuple(flow["mapped"])

    def fleet(self, ids: list[int]) -> FakeEdgeFleet:
        """Fake edges of ``ids`` on the edge's address, sending to the relay."""
        by_id = {n.id: n for n in self.config.nodes}
        specs = [
            FakeNodeSpec.from_config(by_id[i], dataclasses.replace(PLANT, seed=i)) for i in ids
        ]
        return FakeEdgeFleet(specs, self.relay_inside, local_host=EDGE_ADDR)

    def run_edge(self, scenario: Callable[[], Awaitable[T]]) -> T:
        """Run ``scenario()`` on an event loop in a thread inside the edge namespace."""

        async def main() -> T:
            return await scenario()

        return self.topo.run_in(self.topo.edge, lambda: asyncio.run(main()))


def _start_pool(topo: Topology, tmp: Path) -> tuple[CloudConfig, Process]:
    path = write_config(tmp, NODES, port=CLOUD_PORT, workers=1, horizon=HORIZON, columns=COLUMNS)
    # pool_config writes a loopback pool; this one listens on the cloud's own address.
    text = path.read_text()
    assert text.count('host = "127.0.0.1"') == 1, text
    path.write_text(text.replace('host = "127.0.0.1"', f'host = "{CLOUD_ADDR}"'))
    config = load_cloud_config(path)
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}  # 2 shared cores: no BLAS threads
    pool = topo.spawn(
        topo.cloud,
        [console_script("dpccs-cloud"), "serve", "--config", str(path), "--log-level", "INFO"],
        name="dpccs-cloud",
        env=env,
    )
    pool.wait_line(lambda s: "serving" in s, 60, stream="stderr")  # it says when it serves
    return config, pool


def _start_relay(topo: Topology, tmp: Path) -> tuple[Process, NetTuple]:
    profiles = tmp / "wan.toml"
    profiles.write_text(PROFILE_TOML)
    relay = topo.spawn(
        topo.edge,
        [
            console_script("dpccs-wan"),
            "--inside", f"{EDGE_ADDR}:0",
            "--cloud", f"{CLOUD_ADDR}:{CLOUD_PORT}",
            "--outside-host", EDGE_ADDR,
            "--port-range", f"{RELAY_PORTS[0]}-{RELAY_PORTS[1]}",
            "--profile-file", str(profiles),
            "--profile", "realnat-delay",
            "--seed", "1",
        ],
        name="dpccs-wan",
    )  # fmt: skip
    line = relay.wait_line(lambda s: s.startswith("inside "), 30)
    return relay, _tuple(line.removeprefix("inside "))


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    reason = netns.unavailable_reason()
    if reason is not None:
        _cannot_run(reason)
    tmp = tmp_path_factory.mktemp("realnat")
    topo = Topology(loss_per_mille=LOSS_PER_MILLE)
    try:
        topo.__enter__()  # cleans up after itself if the build fails
    except NetnsUnavailable as err:
        _cannot_run(str(err))
    try:  # from here on, everything is torn down whatever happens
        config, pool = _start_pool(topo, tmp)
        relay, inside = _start_relay(topo, tmp)
        yield Lab(topo, config, pool, relay, inside)
        pool_status = pool.stop()
        pool_output = pool.output()
    finally:
        topo.close()
    assert pool_status == 0, pool_output
    assert "Traceback" not in pool_output, pool_output


# --- helpers ---------------------------------------------------------------------------------


def in_ddpc(fleet: FakeEdgeFleet, node_id: int, ticks: int) -> bool:
    """The node's last ``ticks`` ticks were all under DDPC, at least half of them fresh.

    Not all fresh: with the round trip above Ts (the profile's mean is 21 ms) some ticks
    have no new sequence yet and the edge applies the next element of the newest one
    (``CONTINUED``, still a DDPC tick), which is how the compensator is meant to work.
    """
    rec = fleet.nodes[node_id].record
    n = len(rec.k)
    if n < ticks:
        return False
    window = range(n - ticks, n)
    fresh = sum(1 for i in window if rec.source[i] == Source.FRESH)
    return fresh * 2 >= ticks and all(rec.mode[i] == Mode.DDPC for i in window)


def nat_entry(entries: list[ConntrackEntry], inside: NetTuple) -> ConntrackEntry | None:
    """The NAT's entry for the flow from ``inside`` to the pool, if any."""
    pool = NetTuple(CLOUD_ADDR, CLOUD_PORT)
    found = [e for e in entries if e.original_src == inside and e.original_dst == pool]
    assert len(found) <= 1, found
    return found[0] if found else None


def assert_nat_mapped(mapped: NetTuple) -> None:
    """``mapped`` is a masquerade mapping: the NAT's outside address, a port of its range."""
    low, high = MASQUERADE_PORTS
    assert mapped.host == NAT_OUTSIDE_ADDR and low <= mapped.port <= high, mapped


# --- tests -----------------------------------------------------------------------------------


def test_cloud_sees_the_nat_mapped_tuple_not_the_internal_one(lab: Lab) -> None:
    """(1) The bind is keyed by the kernel NAT's mapping of the flow."""
    node_id = 1

    async def scenario() -> tuple[NetTuple, list[str], dict[str, Any], dict[str, Any], NetTuple]:
        fleet = lab.fleet([node_id])
        await fleet.start()
        try:
            node = fleet.nodes[node_id]
            await fleet.wait_until(lambda: bool(node.record.mapped), timeout=20)  # BIND_REPLY
            line = await poll(lambda: lab.node(node_id), lambda n: n["bound"], 10, "the bind")
            cli = await asyncio.to_thread(lab.ctl_cli_status)
            relay_out = await asyncio.to_thread(lab.relay_mapped, node.local)
            return node.local, list(node.record.mapped), line, cli, relay_out
        finally:
            await fleet.stop()

    internal, told, line, cli, relay_out = lab.run_edge(scenario)
    mapped = _tuple(line["mapped"])
    (cli_line,) = [n for n in cli["nodes"] if n["node"] == node_id]
    assert cli_line["mapped"] == line["mapped"]  # the operator's CLI shows the same
    assert line["internal"] == str(internal) == cli_line["internal"]
    assert internal.host == EDGE_ADDR
    assert mapped != internal
    assert_nat_mapped(mapped)
    # The edge learnt the same mapped tuple from its BIND_REPLY (as STUN would tell it).
    assert told[0] == str(mapped), told
    # The kernel made that mapping: its conntrack entry for the relay's flow says so.
    assert RELAY_PORTS[0] <= relay_out.port <= RELAY_PORTS[1] and relay_out.host == EDGE_ADDR
    entries = lab.topo.conntrack_entries()
    entry = nat_entry(entries, relay_out)
    assert entry is not None and entry.mapped == mapped, entries


def test_bind_through_the_real_nat_and_the_node_reaches_ddpc(lab: Lab) -> None:
    """(2) HELLO, BIND_REPLY, PID bootstrap and the switch to DDPC, all through the NAT."""
    node_id = 2
    (reference,) = [n.reference_m for n in lab.config.nodes if n.id == node_id]

    async def scenario() -> tuple[FakeEdgeFleet, dict[str, Any]]:
        fleet = lab.fleet([node_id])
        await fleet.start()
        try:
            await fleet.wait_until(lambda: in_ddpc(fleet, node_id, 50), timeout=40)
            await fleet.run_ticks(node_id, 150, timeout=20)  # settle on DDPC for 3 s
            line = await asyncio.to_thread(lab.node, node_id)
            return fleet, line
        finally:
            await fleet.stop()

    fleet, line = lab.run_edge(scenario)
    rec = fleet.nodes[node_id].record
    summary = fleet.nodes[node_id].summary()
    assert_nat_mapped(_tuple(line["mapped"]))
    assert line["mode"] == "DDPC" and line["collected"] == line["needed"], line
    assert line["switches"] >= 1 and line["gap_restarts"] == 0, line
    k_switch = next(rec.k[i] for i in range(len(rec.k)) if rec.mode[i] == Mode.DDPC)
    assert rec.fresh_modes_since(k_switch) == {Mode.DDPC}
    assert summary.fallback_entries == 0, summary
    error = max(abs(y - reference) for y in rec.y[-50:])
    assert error < 0.01, f"DDPC does not hold r = {reference} m through the NAT: {error}"
    # The delay is on the path: every round trip has at least the profile's floor
    # (2 x 1.25 ms); the measured median is well above it.
    assert summary.delay_ms_p50 is not None and summary.delay_ms_p50 > 2.5, summary
    stats = lab.relay_stats()
    assert stats["uplink"]["delay"]["count"] > 0 and stats["downlink"]["delay"]["count"] > 0


def test_conntrack_flush_moves_the_bind_and_ddpc_goes_on(lab: Lab) -> None:
    """(3) ``conntrack -F``: a new mapping, the bind follows, the node never leaves DDPC.

    Asserted from the node's own records, from the tick before the flush on: every
    tick applies a DDPC sequence (fresh, or walking along the newest one through the
    replies lost with the old mapping), so no tick is in the cloud's PID or the edge's
    fallback; no run without a fresh sequence reaches N ticks (the sequence never ran
    out); every fresh sequence is DDPC. The pool moved the bind, kept the window
    (no restore, no restart, no resume) and stays in DDPC.
    """
    node_id = 3

    async def scenario() -> tuple[
        FakeEdgeFleet, int, dict[str, Any], dict[str, Any], NetTuple, NetTuple, int, int
    ]:
        fleet = lab.fleet([node_id])
        await fleet.start()
        try:
            node = fleet.nodes[node_id]
            await fleet.wait_until(lambda: in_ddpc(fleet, node_id, 30), timeout=40)
            before = await asyncio.to_thread(lab.status)
            relay_before = await asyncio.to_thread(lab.relay_mapped, node.local)
            k_flush = node.k  # the tick before: the window checked starts no later
            await asyncio.to_thread(lab.topo.conntrack_flush)
            old = next(n["mapped"] for n in before["nodes"] if n["node"] == node_id)
            await poll(
                lambda: lab.node(node_id), lambda n: n["mapped"] != old, 10, "the bind to move"
            )
            await fleet.run_ticks(node_id, 150, timeout=20)
            after = await asyncio.to_thread(lab.status)
            relay_after = await asyncio.to_thread(lab.relay_mapped, node.local)
            entries = await asyncio.to_thread(lab.topo.conntrack_entries)
            entry = nat_entry(entries, relay_after)
            assert entry is not None, entries
            assert node.core is not None
            return (fleet, k_flush, before, after, relay_before, relay_after,
                    node.core.counters.fallback_entries, entry.mapped.port)  # fmt: skip
        finally:
            await fleet.stop()

    fleet, k_flush, before, after, relay_before, relay_after, fallbacks, port = lab.run_edge(
        scenario
    )
    rec = fleet.nodes[node_id].record
    old = next(n for n in before["nodes"] if n["node"] == node_id)
    new = next(n for n in after["nodes"] if n["node"] == node_id)
    # A new mapping of the kernel NAT, for the same flow from the relay (which did nothing).
    assert relay_after == relay_before
    assert new["mapped"] != old["mapped"]
    assert_nat_mapped(_tuple(new["mapped"]))
    assert _tuple(new["mapped"]).port == port  # conntrack's new entry is what the pool sees
    assert new["internal"] == old["internal"]
    assert after["binds_moved"] > before["binds_moved"]
    # The controller did not move: same worker, full window, nothing rebuilt.
    assert new["worker"] == old["worker"] and new["mode"] == "DDPC"
    assert new["collected"] == new["needed"]
    for key in ("restores", "gap_restarts", "gap_resumes"):
        assert new[key] == old[key], (key, old, new)
    # The node's own records, from the tick before the flush on.
    ticks = rec.ticks_since(k_flush)
    modes = {Mode(rec.mode[i]) for i in ticks}
    assert modes == {Mode.DDPC}, f"ticks after the flush in {modes}"
    assert rec.longest_stale_run(k_flush) < HORIZON
    assert rec.fresh_modes_since(k_flush) == {Mode.DDPC}
    assert fallbacks == 0


def test_mapping_expiry_new_mapping_and_ddpc_resumes(lab: Lab) -> None:
    """(4) The NAT forgets an idle mapping; the node's next packets get a new one.

    The UDP conntrack timeouts of the NAT namespace are cut to 2 s and the node pauses
    its uplink (it keeps ticking: after N ticks along its last sequence it is on its
    local fallback, which is what a silent link means) until the NAT's entry is gone.
    On resume the same socket sends again, through the same relay mapping, and the
    kernel draws a new port. Asserted: the pool moved the bind (it never expired: 130 s)
    to the new mapping, kept the node's DDPC data and resumed DDPC on the kept predictor
    (``gap_resumes`` + 1, no restart): at most N + 2 PID sequences answer samples sent
    after the resume, not a 2N + j bootstrap, then only DDPC ones.
    """
    node_id = 4

    async def scenario() -> tuple[
        FakeEdgeFleet, dict[str, Any], dict[str, Any], NetTuple, NetTuple, int, int, int, int
    ]:
        fleet = lab.fleet([node_id])
        await fleet.start()
        try:
            node = fleet.nodes[node_id]
            await fleet.wait_until(lambda: in_ddpc(fleet, node_id, 30), timeout=40)
            before = await asyncio.to_thread(lab.status)
            relay_before = await asyncio.to_thread(lab.relay_mapped, node.local)
            old = next(n["mapped"] for n in before["nodes"] if n["node"] == node_id)
            fleet.pause(node_id)
            k_pause = node.k
            await poll(
                lab.topo.conntrack_entries,
                lambda es: nat_entry(es, relay_before) is None,
                15,
                "the NAT's mapping to expire",
            )
            k_expired = node.k
            fleet.pause(node_id, False)
            k_back = node.k
            line = await poll(
                lambda: lab.node(node_id), lambda n: n["mapped"] != old, 10, "the bind to move"
            )
            await fleet.wait_until(lambda: in_ddpc(fleet, node_id, 50), timeout=20)
            after = await asyncio.to_thread(lab.status)
            relay_after = await asyncio.to_thread(lab.relay_mapped, node.local)
            entries = await asyncio.to_thread(lab.topo.conntrack_entries)
            entry = nat_entry(entries, relay_after)
            assert entry is not None and str(entry.mapped) == line["mapped"], (entries, line)
            return (fleet, before, after, relay_before, relay_after,
                    k_pause, k_expired, k_back, entry.mapped.port)  # fmt: skip
        finally:
            await fleet.stop()

    with lab.topo.udp_timeout(UDP_TIMEOUT_S):
        fleet, before, after, relay_before, relay_after, k_pause, k_expired, k_back, port = (
            lab.run_edge(scenario)
        )
    rec = fleet.nodes[node_id].record
    old = next(n for n in before["nodes"] if n["node"] == node_id)
    new = next(n for n in after["nodes"] if n["node"] == node_id)
    # The entry went by idling (it lived about its timeout after the last packet), not at once.
    assert (k_expired - k_pause) * TS >= UDP_TIMEOUT_S / 2
    assert k_back >= k_expired
    # Same flow from the relay, new kernel mapping, and the pool followed it.
    assert relay_after == relay_before
    assert new["mapped"] != old["mapped"] and _tuple(new["mapped"]).port == port
    assert_nat_mapped(_tuple(new["mapped"]))
    assert after["binds_moved"] > before["binds_moved"]
    assert after["binds_expired"] == before["binds_expired"]
    # The pool kept the DDPC data: a resume on the kept predictor, no new bootstrap.
    assert new["gap_resumes"] == old["gap_resumes"] + 1, (old, new)
    assert new["gap_restarts"] == old["gap_restarts"] and new["restores"] == old["restores"]
    assert new["mode"] == "DDPC"
    # Sequences that answered samples sent after the resume: PID while the N samples of
    # a new past vector arrive (fewer if some were lost), then DDPC.
    answers = [Mode(rec.control_mode[i]) for i in range(len(rec.control_k))
               if rec.control_k[i] >= k_back]  # fmt: skip
    pid_answers = answers.count(Mode.PID)
    assert pid_answers <= HORIZON + 2, pid_answers
    first_ddpc = answers.index(Mode.DDPC)
    assert Mode.PID not in answers[first_ddpc:], "back to PID after resuming DDPC"
    assert Mode.DDPC in rec.fresh_modes_since(k_back)
