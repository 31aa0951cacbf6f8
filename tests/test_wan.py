"""The WAN and NAT emulator: the pure model on a fake clock, then the relay on real UDP.

Statistical checks use tolerances of several standard errors computed from the
model's own parameters, with fixed seeds, so they are both meaningful and
deterministic. The real-UDP tests synchronise on replies and acknowledgements;
timeouts only bound a wait, and the only timing assertion is a lower bound that
the emulated delay implies.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import json
import math
import random
import signal
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import ConfigError
from common.protocol import NetTuple
from lab.wan.impairments import (
    Bernoulli,
    DelayHistogram,
    FixedDelay,
    GilbertElliott,
    Impairment,
    JitterDelay,
    Link,
    Outage,
    PeriodicOutage,
    Reorder,
    TraceDelay,
    UniformDelay,
)
from lab.wan.napt import Napt
from lab.wan.profiles import (
    PAPER_LOSS_RANGE,
    PAPER_TABLE,
    PROFILES,
    get_profile,
    load_profile,
    load_profiles,
)
from lab.wan.relay import WanRelay

REPO = Path(__file__).resolve().parents[1]
# Tolerance in standard errors: a false alarm is below 1e-6 per check.
Z = 5.0
N_DELAYS = 20_000
WAIT_S = 5.0  # bound on any single wait for a packet or a line


def no_loss(link: Link) -> Link:
    return dataclasses.replace(link, loss=Bernoulli(0.0))


def delays_of(link: Link, n: int, seed: int, spacing: float = 1.0) -> list[float]:
    """One-way delays of ``n`` packets, spaced wider than any delay (FIFO never holds one)."""
    imp = Impairment(link, random.Random(seed))
    out: list[float] = []
    for i in range(n):
        now = i * spacing
        out.extend(at - now for at, _ in imp.submit(b"x", now))
    return out


def loss_runs(lost: list[bool]) -> list[int]:
    runs, current = [], 0
    for flag in lost:
        if flag:
            current += 1
        elif current:
            runs.append(current)
            current = 0
    return runs


# --- profiles -----------------------------------------------------------------------

# The paper's Table "Internet delay test", copied by hand (seconds): region, hour, max, min, mean.
TABLE = [
    ("beijing", 8, 0.0255, 0.0055, 0.0062),
    ("guangzhou", 8, 0.0235, 0.0185, 0.0218),
    ("beijing", 11, 0.0235, 0.0075, 0.0149),
    ("guangzhou", 11, 0.0255, 0.0190, 0.0234),
    ("beijing", 14, 0.0460, 0.0025, 0.0054),
    ("guangzhou", 14, 0.0375, 0.0185, 0.0209),
    ("beijing", 17, 0.0620, 0.0025, 0.0211),
    ("guangzhou", 17, 0.0700, 0.0175, 0.0225),
]
PAPER_NAMES = [f"paper-{region}-{hour}h" for region, hour, *_ in TABLE]


@pytest.mark.parametrize(("region", "hour", "max_s", "min_s", "mean_s"), TABLE)
def test_every_paper_row_is_a_profile_with_the_tables_numbers_split_half_per_direction(
    region: str, hour: int, max_s: float, min_s: float, mean_s: float
) -> None:
    profile = PROFILES[f"paper-{region}-{hour}h"]
    for link in (profile.uplink, profile.downlink):
        assert isinstance(link.delay, JitterDelay)
        assert link.delay.min_s == pytest.approx(min_s / 2)
        assert link.delay.mean_s == pytest.approx(mean_s / 2)
        assert link.delay.max_s == pytest.approx(max_s / 2)
        assert isinstance(link.loss, Bernoulli)
        assert PAPER_LOSS_RANGE[0] <= link.loss.rate <= PAPER_LOSS_RANGE[1]
    assert {(r.region, r.hour, r.max_s, r.min_s, r.mean_s) for r in PAPER_TABLE} == set(TABLE)


def test_the_other_named_profiles_exist_with_their_parameters() -> None:
    lossy = PROFILES["lossy"].uplink.loss
    assert isinstance(lossy, GilbertElliott)
    assert lossy.rate == pytest.approx(0.05)
    assert 1 / lossy.p_bad_good == pytest.approx(3.0)
    slow = PROFILES["slow"]
    assert slow.uplink.delay.mean_s + slow.downlink.delay.mean_s == pytest.approx(0.100)
    assert slow.uplink.delay.min_s + slow.downlink.delay.min_s == pytest.approx(0.070)
    assert slow.uplink.delay.max_s + slow.downlink.delay.max_s == pytest.approx(0.130)
    assert PROFILES["outage"].uplink.outages == (Outage(20.0, 5.0),)
    assert PROFILES["outage"].downlink.outages == (Outage(20.0, 5.0),)
    assert PROFILES["clean"].uplink == Link()
    assert all(name == p.name for name, p in PROFILES.items())


# --- delay ------------------------------------------------------------------------


@pytest.mark.parametrize("name", [*PAPER_NAMES, "slow"])
def test_applied_delays_match_the_profile_statistically(name: str) -> None:
    profile = PROFILES[name]
    round_trip_mean = 0.0
    for seed, link in enumerate((profile.uplink, profile.downlink)):
        delays = delays_of(no_loss(link), N_DELAYS, seed)
        assert len(delays) == N_DELAYS
        stderr = statistics.stdev(delays) / math.sqrt(N_DELAYS)
        assert statistics.fmean(delays) == pytest.approx(link.delay.mean_s, abs=Z * stderr)
        assert min(delays) >= link.delay.min_s
        assert max(delays) <= link.delay.max_s
        round_trip_mean += statistics.fmean(delays)
    if name.startswith("paper-"):
        row = next(r for r in PAPER_TABLE if r.profile_name == name)
        assert round_trip_mean == pytest.approx(row.mean_s, rel=0.02)


def test_jitter_delay_reaches_its_max_region_and_is_right_skewed() -> None:
    """The fitted tail is real: the largest of 20k draws lies near max, the median below mean."""
    delay = PROFILES["paper-beijing-17h"].uplink.delay
    assert isinstance(delay, JitterDelay)
    delays = delays_of(Link(delay=delay), N_DELAYS, seed=3)
    assert max(delays) > delay.min_s + 0.7 * (delay.max_s - delay.min_s)
    assert statistics.median(delays) < delay.mean_s


def test_jitter_delay_refuses_figures_it_cannot_fit() -> None:
    with pytest.raises(ValueError, match="min_s < mean_s < max_s"):
        JitterDelay(0.010, 0.005, 0.020)
    with pytest.raises(ValueError, match="too small"):
        JitterDelay(0.0, 0.00001, 1.0)


def test_trace_delay_replays_in_order_or_resamples_its_distribution() -> None:
    trace = (0.001, 0.005, 0.002)
    assert delays_of(Link(delay=TraceDelay(trace, replay=True)), 6, seed=0) == pytest.approx(
        [*trace, *trace]
    )
    drawn = delays_of(Link(delay=TraceDelay(trace)), N_DELAYS, seed=0)
    assert {round(d, 9) for d in drawn} <= set(trace)  # up to now + d - now rounding
    stderr = statistics.pstdev(trace) / math.sqrt(N_DELAYS)
    assert statistics.fmean(drawn) == pytest.approx(statistics.fmean(trace), abs=Z * stderr)


def test_preserve_order_keeps_fifo_under_jitter_and_turning_it_off_reorders() -> None:
    jitter = Link(delay=UniformDelay(0.0, 0.050))
    for preserve, expect_sorted in ((True, True), (False, False)):
        imp = Impairment(dataclasses.replace(jitter, preserve_order=preserve), random.Random(1))
        times = [imp.submit(b"x", i * 0.001)[0][0] for i in range(1000)]
        assert (times == sorted(times)) is expect_sorted


# --- loss -------------------------------------------------------------------------


def test_bernoulli_loss_rate_is_within_binomial_tolerance() -> None:
    n, rate = 200_000, PROFILES["paper-beijing-17h"].uplink.loss.rate
    imp = Impairment(Link(loss=Bernoulli(rate)), random.Random(5))
    lost = sum(not imp.submit(b"x", float(i)) for i in range(n))
    assert imp.lost == lost
    assert lost / n == pytest.approx(rate, abs=Z * math.sqrt(rate * (1 - rate) / n))


def test_gilbert_elliott_has_its_rate_and_mean_burst_length() -> None:
    loss = PROFILES["lossy"].uplink.loss
    assert isinstance(loss, GilbertElliott)
    n = 400_000
    imp = Impairment(Link(loss=loss), random.Random(6))
    lost = [not imp.submit(b"x", float(i)) for i in range(n)]
    # Correlated losses: the binomial variance grows by (1 + lam) / (1 - lam),
    # lam = 1 - p_gb - p_bg being the chain's second eigenvalue.
    lam = 1 - loss.p_good_bad - loss.p_bad_good
    sd = math.sqrt(loss.rate * (1 - loss.rate) / n * (1 + lam) / (1 - lam))
    assert sum(lost) / n == pytest.approx(0.05, abs=Z * sd)
    runs = loss_runs(lost)
    # Runs are geometric with mean 1/p_bg: standard deviation sqrt(1 - p_bg) / p_bg.
    burst_sd = math.sqrt(1 - loss.p_bad_good) / loss.p_bad_good
    assert statistics.fmean(runs) == pytest.approx(3.0, abs=Z * burst_sd / math.sqrt(len(runs)))


def test_bernoulli_losses_are_not_bursty() -> None:
    imp = Impairment(Link(loss=Bernoulli(0.05)), random.Random(7))
    runs = loss_runs([not imp.submit(b"x", float(i)) for i in range(200_000)])
    assert statistics.fmean(runs) == pytest.approx(1 / 0.95, abs=0.02)


def test_gilbert_elliott_from_rate_refuses_impossible_pairs() -> None:
    with pytest.raises(ValueError, match="mean_burst"):
        GilbertElliott.from_rate(0.05, 0.5)
    with pytest.raises(ValueError, match="p_good_bad > 1"):
        GilbertElliott.from_rate(0.9, 1.0)


# --- outages, reordering, duplication ----------------------------------------------


def test_outage_drops_everything_inside_the_window_and_nothing_outside() -> None:
    link = no_loss(PROFILES["outage"].uplink)
    epoch = 1000.0
    imp = Impairment(link, random.Random(8), epoch=epoch)
    for i in range(4000):  # every 10 ms for 40 s
        t = i * 0.010
        delivered = bool(imp.submit(b"x", epoch + t))
        assert delivered is not (20.0 <= t < 25.0), t
    assert imp.blackout == 500
    assert imp.lost == 0


def test_periodic_and_runtime_outages() -> None:
    link = Link(periodic_outage=PeriodicOutage(period_s=10.0, length_s=1.0, first_s=5.0))
    imp = Impairment(link, random.Random(9))
    times = [x / 10 for x in range(400)]
    dropped = [t for t in times if not imp.submit(b"x", t)]
    assert dropped == [t for t in times if t >= 5.0 and (t - 5.0) % 10.0 < 1.0]
    assert len(dropped) == 40  # 4 windows of 10 packets
    imp.add_outage(100.0, 2.0)
    assert imp.in_outage(101.9) and not imp.in_outage(102.0)
    with pytest.raises(ValueError, match="always down"):
        PeriodicOutage(period_s=1.0, length_s=1.0)


def test_reordering_and_duplication_fractions() -> None:
    n, reorder, duplicate = 100_000, 0.02, 0.01
    link = Link(delay=FixedDelay(0.005), reorder=Reorder(reorder, 0.050), duplicate=duplicate)
    imp = Impairment(link, random.Random(10))
    deliveries: list[tuple[float, int]] = []
    for i in range(n):
        deliveries.extend((at, i) for at, _ in imp.submit(i.to_bytes(4, "big"), i * 0.001))
    for count, fraction in ((imp.reordered, reorder), (imp.duplicated, duplicate)):
        assert count / n == pytest.approx(fraction, abs=Z * math.sqrt(fraction / n))
    assert imp.delivered == n + imp.duplicated == len(deliveries)
    # Held-back packets really are overtaken: in delivery order they come after later ones.
    order = [i for _, i in sorted(deliveries)]
    overtaken = sum(1 for a, b in itertools.pairwise(order) if a > b)
    assert overtaken >= imp.reordered * 0.9


def test_delay_histogram_summary() -> None:
    hist = DelayHistogram()
    for ms in range(1, 101):
        hist.add(ms / 1000)
    s = hist.summary()
    assert s.count == 100
    assert (s.min_ms, s.mean_ms, s.max_ms) == pytest.approx((1.0, 50.5, 100.0))
    assert (s.p50_ms, s.p99_ms) == (50.0, 99.0)
    assert DelayHistogram().summary().mean_ms is None


# --- NAPT -------------------------------------------------------------------------

CLOUD = NetTuple("198.51.100.7", 47000)


def internal(i: int) -> NetTuple:
    return NetTuple("10.0.0.2", 5000 + i)


def test_napt_gives_each_flow_a_distinct_port_in_range() -> None:
    napt = Napt("203.0.113.1", (20000, 20999), rng=random.Random(11))
    mapped = [napt.outbound(internal(i), CLOUD, 0.0) for i in range(500)]
    ports = [m.mapped.port for m in mapped if m is not None]
    assert len(set(ports)) == 500
    assert all(20000 <= p <= 20999 for p in ports)
    assert {m.mapped.host for m in mapped if m is not None} == {"203.0.113.1"}
    # Endpoint-independent: the same flow to another destination keeps its mapping.
    again = napt.outbound(internal(0), NetTuple("192.0.2.9", 1), 1.0)
    assert again == mapped[0]


def test_napt_mapping_expires_after_idle_time_and_inbound_to_it_is_dropped() -> None:
    napt = Napt("203.0.113.1", idle_timeout=30.0, rng=random.Random(12))
    first = napt.outbound(internal(0), CLOUD, 0.0)
    assert first is not None
    port = first.mapped.port
    assert napt.inbound(port, CLOUD, 29.0) == internal(0)  # inbound refreshes, like conntrack
    assert napt.inbound(port, CLOUD, 58.9) == internal(0)
    assert napt.inbound(port, CLOUD, 88.9) is None
    stats = napt.stats()
    assert (stats.expired, stats.inbound_unknown, stats.active) == (1, 1, 0)
    assert napt.take_ended() == [first]
    second = napt.outbound(internal(0), CLOUD, 89.0)
    assert second is not None and second.mapped.port != port


def test_napt_sweep_expires_idle_mappings_only() -> None:
    napt = Napt("203.0.113.1", idle_timeout=10.0, rng=random.Random(13))
    napt.outbound(internal(0), CLOUD, 0.0)
    busy = napt.outbound(internal(1), CLOUD, 5.0)
    napt.expire(12.0)
    assert [m.internal for m in napt.take_ended()] == [internal(0)]
    assert napt.mappings() == [busy]


def test_forced_rebinding_gives_a_new_port_and_drops_the_old_one() -> None:
    napt = Napt("203.0.113.1", (20000, 20001), rng=random.Random(14))
    for _ in range(20):  # with two ports the new one can only be the other one
        old = napt.outbound(internal(0), CLOUD, 0.0)
        assert old is not None and napt.rebind(internal(0))
        assert napt.inbound(old.mapped.port, CLOUD, 0.0) is None
        new = napt.outbound(internal(0), CLOUD, 0.0)
        assert new is not None and new.mapped.port != old.mapped.port
        assert napt.rebind_all() == 1
    assert napt.stats().rebound == 40
    assert not napt.rebind(internal(9))


def test_napt_filters_inbound_by_the_remote_host_the_flow_sent_to() -> None:
    napt = Napt("203.0.113.1", rng=random.Random(15))
    m = napt.outbound(internal(0), CLOUD, 0.0)
    assert m is not None
    assert napt.inbound(m.mapped.port, NetTuple("192.0.2.66", CLOUD.port), 0.0) is None
    assert napt.stats().inbound_filtered == 1
    # Address-dependent, not address-and-port-dependent: another port of that host is let in.
    assert napt.inbound(m.mapped.port, NetTuple(CLOUD.host, 9), 0.0) == internal(0)


def test_napt_counts_exhaustion() -> None:
    napt = Napt("203.0.113.1", (20000, 20001), rng=random.Random(16))
    assert napt.outbound(internal(0), CLOUD, 0.0) is not None
    assert napt.outbound(internal(1), CLOUD, 0.0) is not None
    assert napt.outbound(internal(2), CLOUD, 0.0) is None
    assert napt.stats().exhausted == 1


@settings(max_examples=50, deadline=None)
@given(
    st.lists(
        st.tuples(st.sampled_from(["out", "rebind", "expire"]), st.integers(0, 7)),
        max_size=60,
    )
)
def test_napt_never_maps_two_flows_to_one_port(ops: list[tuple[str, int]]) -> None:
    napt = Napt("203.0.113.1", (20000, 20009), idle_timeout=5.0, rng=random.Random(17))
    for step, (op, flow) in enumerate(ops):
        if op == "out":
            napt.outbound(internal(flow), CLOUD, float(step))
        elif op == "rebind":
            napt.rebind(internal(flow))
        else:
            napt.expire(float(step))
        ports = [m.mapped.port for m in napt.mappings()]
        assert len(ports) == len(set(ports))
        assert all(20000 <= p <= 20009 for p in ports)


# --- TOML profiles ------------------------------------------------------------------


def write(tmp_path: Path, text: str, name: str = "wan.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_profiles_load_from_toml_with_base_and_per_direction_overrides(tmp_path: Path) -> None:
    (tmp_path / "trace.txt").write_text("# one-way delays, ms\n3\n4.5\n\n6 # tail\n")
    path = write(
        tmp_path,
        """
[profile.evening-bursty]
base = "paper-beijing-17h"
description = "evening, bursty"
loss = { rate = 0.02, mean_burst = 4 }
periodic_outage = { period_s = 60, length_s = 1, first_s = 30 }

[profile.evening-bursty.downlink]
reorder = { fraction = 0.01, extra_ms = 30 }
duplicate = 0.001

[profile.traced]
base = "evening-bursty"
delay = { trace_file = "trace.txt", replay = true }
outages = [{ start_s = 5, length_s = 2 }]
preserve_order = false

[profile.flat]
delay = { low_ms = 10, high_ms = 20 }
loss = { p_good_bad = 0.01, p_bad_good = 0.5, loss_bad = 0.8 }
""",
    )
    profiles = load_profiles(path)
    assert list(profiles) == ["evening-bursty", "traced", "flat"]
    bursty = profiles["evening-bursty"]
    assert bursty.uplink.delay == PROFILES["paper-beijing-17h"].uplink.delay
    assert bursty.uplink.loss == GilbertElliott.from_rate(0.02, 4.0)
    assert bursty.uplink.reorder == Reorder() and bursty.downlink.reorder == Reorder(0.01, 0.030)
    assert bursty.downlink.duplicate == 0.001 and bursty.uplink.duplicate == 0.0
    assert bursty.uplink.periodic_outage == PeriodicOutage(60.0, 1.0, 30.0)
    traced = profiles["traced"]
    assert traced.uplink.delay == TraceDelay((0.003, 0.0045, 0.006), replay=True)
    assert traced.downlink.reorder == Reorder(0.01, 0.030)  # inherited from its base
    assert traced.uplink.outages == (Outage(5.0, 2.0),) and not traced.uplink.preserve_order
    assert profiles["flat"].uplink.delay == UniformDelay(0.010, 0.020)
    assert profiles["flat"].downlink.loss == GilbertElliott(0.01, 0.5, 0.0, 0.8)
    assert load_profile(path, "flat") == profiles["flat"]
    assert get_profile("traced", path) == traced
    assert get_profile("clean", path) == PROFILES["clean"]


@pytest.mark.parametrize(
    ("body", "key", "problem"),
    [
        ("[profile.x]\nloss = { rate = 1.5 }", "profile.x.loss.rate", "[0, 1]"),
        (
            "[profile.x]\ndelay = { min_ms = 9, mean_ms = 5, max_ms = 20 }",
            "profile.x.delay",
            "min_s",
        ),
        ("[profile.x]\ndelay = { fixed_ms = 5, low_ms = 1 }", "profile.x.delay", "exactly one"),
        (
            "[profile.x]\ndelay = { fixed_ms = -1 }",
            "profile.x.delay.fixed_ms",
            "got integer -1; allowed: number in [0, inf)",
        ),
        ("[profile.x]\njitter = 3", "profile.x.jitter", "unknown key"),
        ("[profile.x.uplink]\nbase = 'clean'", "profile.x.uplink.base", "unknown key"),
        (
            "[profile.x]\nbase = 'nowhere'",
            "profile.x.base",
            "got string 'nowhere'; allowed: one of \"paper-beijing-8h\"",
        ),
        (
            "[profile.x]\nreorder = { fraction = 0.1 }",
            "profile.x.reorder.extra_ms",
            "required key missing",
        ),
        ("[profile.x]\nduplicate = 'yes'", "profile.x.duplicate", "number"),
        (
            "[profile.x]\noutages = [{ start_s = 1 }]",
            "profile.x.outages[0].length_s",
            "required key missing",
        ),
        (
            "[profile.x]\nperiodic_outage = { period_s = 1, length_s = 2 }",
            "profile.x.periodic_outage",
            "always down",
        ),
        ("[profile.x]\ndelay = { trace_file = 'missing.txt' }", "profile.x.delay.trace_file", ""),
        ("[profile.x]\nloss = { rate = 0.5, mean_burst = 0.5 }", "profile.x.loss.mean_burst", ""),
        ("[profiles.x]\n", "profiles", "unknown key"),
    ],
)
def test_toml_errors_name_file_key_and_range(
    tmp_path: Path, body: str, key: str, problem: str
) -> None:
    path = write(tmp_path, body)
    with pytest.raises(ConfigError) as caught:
        load_profiles(path)
    assert caught.value.file == str(path)
    assert caught.value.key == key
    assert problem in caught.value.problem
    assert str(path) in str(caught.value)


def test_toml_file_level_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_profiles(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_profiles(write(tmp_path, "[profile.x\n"))
    with pytest.raises(ConfigError, match="defines no profile"):
        load_profiles(write(tmp_path, "# nothing\n"))
    two = write(tmp_path, "[profile.a]\n[profile.b]\n")
    with pytest.raises(ConfigError, match="name one"):
        load_profile(two)
    with pytest.raises(ValueError, match=r"known: .*clean"):
        get_profile("nonesuch", two)


# --- the relay on real UDP ----------------------------------------------------------


def loop_runners() -> list[Any]:
    runners: list[Any] = [pytest.param(asyncio.run, id="asyncio")]
    try:
        import uvloop
    except ImportError:  # pragma: no cover - the dev venv has it
        return runners
    return [*runners, pytest.param(uvloop.run, id="uvloop")]


class Echo:
    """A stand-in cloud: echoes every datagram and records where it came from."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sources: list[NetTuple] = []
        self._loop = loop
        loop.add_reader(self.sock.fileno(), self._readable)

    @property
    def address(self) -> NetTuple:
        host, port = self.sock.getsockname()
        return NetTuple(host, port)

    def _readable(self) -> None:
        data, addr = self.sock.recvfrom(65535)
        self.sources.append(NetTuple(addr[0], addr[1]))
        self.sock.sendto(data, addr)

    def close(self) -> None:
        self._loop.remove_reader(self.sock.fileno())
        self.sock.close()


async def exchange(
    loop: asyncio.AbstractEventLoop, client: socket.socket, to: NetTuple, payload: bytes
) -> float:
    """Send ``payload`` to ``to`` and await its echo; the round trip in seconds."""
    t0 = time.monotonic()
    client.sendto(payload, (to.host, to.port))  # never blocks: UDP on loopback
    reply = await asyncio.wait_for(loop.sock_recv(client, 65535), WAIT_S)
    rtt = time.monotonic() - t0
    assert reply == payload
    return rtt


@pytest.mark.parametrize("run", loop_runners())
def test_relay_maps_delays_and_rebinds_real_udp(
    run: Callable[[Coroutine[Any, Any, None]], None],
) -> None:
    base = PROFILES["paper-guangzhou-8h"]
    # Loss off, so that every exchange is answered; the delays are the profile's.
    profile = dataclasses.replace(
        base, uplink=no_loss(base.uplink), downlink=no_loss(base.downlink)
    )
    floor = profile.uplink.delay.min_s + profile.downlink.delay.min_s

    async def scenario() -> None:
        loop = asyncio.get_running_loop()
        echo = Echo(loop)
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.bind(("127.0.0.1", 0))
        client.setblocking(False)
        me = NetTuple(*client.getsockname())
        try:
            async with WanRelay(
                NetTuple("127.0.0.1", 0), echo.address, "127.0.0.2", profile, seed=1
            ) as relay:
                inside = relay.inside_address
                rtts = [await exchange(loop, client, inside, b"%d" % i) for i in range(10)]
                # A lower bound only: the relay holds each packet at least the profile's
                # minimum delay; a slow machine can lengthen a round trip, never shorten it.
                assert min(rtts) >= floor
                first = echo.sources[-1]
                assert first != me and first.host == "127.0.0.2"
                assert 20000 <= first.port <= 29999
                assert set(echo.sources) == {first}
                assert relay.mappings() == {me: first}

                assert relay.rebind() == 1
                # The cloud still answers the old mapping: the NAT must drop that. Its
                # drop is delivered before the next echo (same flow, FIFO downlink).
                echo.sock.sendto(b"late", (first.host, first.port))
                await exchange(loop, client, inside, b"after")
                second = echo.sources[-1]
                assert second != first and second.host == "127.0.0.2"
                assert relay.mappings() == {me: second}

                stats = relay.stats()
                assert stats.napt.inbound_unknown == 1
                assert (stats.napt.created, stats.napt.rebound) == (2, 1)
                assert stats.uplink.sent == stats.uplink.delivered == 11
                assert stats.downlink.sent == 12 and stats.downlink.delivered == 12
                # The delays the relay's model drew for its packets (not measured time):
                # none may fall below the profile's floor.
                assert stats.uplink.delay.min_ms is not None
                assert stats.uplink.delay.min_ms >= profile.uplink.delay.min_s * 1000
                (flow,) = stats.flows
                assert (flow.internal, flow.mapped) == (str(me), str(second))
                json.dumps(dataclasses.asdict(stats))  # the CLI's JSON form
        finally:
            client.close()
            echo.close()

    run(scenario())


# --- the CLI ------------------------------------------------------------------------


def test_cli_prints_ready_line_relays_obeys_stdin_and_stops_on_sigterm(tmp_path: Path) -> None:
    cloud = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cloud.bind(("127.0.0.1", 0))
    cloud.settimeout(WAIT_S)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    client.settimeout(WAIT_S)
    stats_file = tmp_path / "stats.json"
    cmd = [
        sys.executable,
        "-m",
        "lab.wan.relay",
        "--cloud",
        f"127.0.0.1:{cloud.getsockname()[1]}",
        "--profile",
        "clean",
        "--port-range",
        "30000-30099",
        "--json-stats",
        str(stats_file),
    ]
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdin is not None and proc.stdout is not None
    try:
        ready = proc.stdout.readline().split()
        assert ready[0] == "inside", ready
        host, _, port = ready[1].rpartition(":")

        def through() -> NetTuple:
            """One packet edge -> relay -> cloud and back; the tuple the cloud saw."""
            client.sendto(b"ping", (host, int(port)))
            data, source = cloud.recvfrom(100)
            cloud.sendto(data, source)
            assert client.recvfrom(100)[0] == b"ping"
            return NetTuple(source[0], source[1])

        first = through()
        assert first.host == "127.0.0.2" and 30000 <= first.port <= 30099
        for line, answer in (("rebind", "ok rebind 1"), ("outage 0", "ok outage 0")):
            proc.stdin.write(line + "\n")
            proc.stdin.flush()
            assert proc.stdout.readline().strip() == answer
        assert through() != first
        proc.stdin.write("stats\n")
        proc.stdin.flush()
        word, _, body = proc.stdout.readline().partition(" ")
        assert word == "stats" and json.loads(body)["uplink"]["sent"] == 2
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=WAIT_S)
        assert proc.returncode == 0, err
        summary = next(line for line in err.splitlines() if line.startswith("summary "))
        assert json.loads(summary.removeprefix("summary "))["napt"]["rebound"] == 1
        assert json.loads(stats_file.read_text())["profile"] == "clean"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        cloud.close()
        client.close()


def test_cli_reports_a_bad_profile_file_with_file_and_key(tmp_path: Path) -> None:
    path = write(tmp_path, "[profile.x]\nloss = { rate = 2 }\n")
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "lab.wan.relay",
            "--cloud",
            "127.0.0.1:1",
            "--profile-file",
            str(path),
            "--profile",
            "x",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2
    assert f"{path}: profile.x.loss.rate: got integer 2; allowed: number in [0, 1]" in done.stderr
