"""The edge daemon as a process: a fake drive on a real pty, a fake cloud over real UDP.

Every scenario runs ``python -m edge_daemon.cli`` as a subprocess against
``dpccs-fake-drive`` (a subprocess behind a pseudo-terminal, which logs every
COMMAND and SAFE it applies) and a :class:`~lab.fake_cloud.FakeCloud`
on 127.0.0.1 in the test's own event loop. The cloud answers sample ``k`` with
a sequence whose element ``i`` is :func:`angle_urad` of tick ``k + 1 + i``,
after an injected 30 ms, so the angle the drive receives for tick ``n``
(``seq = 2n + 1``) names the element the daemon applied.

Synchronisation is by events: lines on the processes' pipes, samples arriving
at the cloud, datagrams on a fake ``NOTIFY_SOCKET``. ``WAIT`` only bounds a
wait; apart from the 1 s stop of the acceptance criteria, no assert is on how
long something took, only on lower bounds a blocked loop guarantees.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import pytest

from common.pid import Pid, PidParams
from common.protocol import Mode, Sample, Source
from edge_daemon.daemon import StartupError, counter_epoch
from edge_daemon.drive_protocol import SEQ_MODULUS, Ping, Report, Safe, Status
from edge_daemon.sampling import STALE_LIMIT_TICKS, DriveSampler, Histogram, ReadingKind
from lab.fake_cloud import WRONG_KINDS, FakeCloud, PidAnswer, wrong_answer
from lab.harness import TomlTable, write_edge_toml, write_key

REPO = Path(__file__).resolve().parents[1]
KEY = bytes(range(32))
TS = 0.02
HORIZON = 10
CLOUD_DELAY_S = 0.03
SILENCE_S = 0.4
WAIT = 15.0  # upper bound of any wait for an event; never reached when things work
HEAVY = {"numpy", "scipy", "rerun", "matplotlib"}
CLOUD_CONTROL = (Source.FRESH, Source.CONTINUED)


def angle_urad(tick: int) -> int:
    """The angle (µrad) the fake cloud computes for ``tick``: a ±200 µrad ramp, period 401."""
    return tick % 401 - 200


def answer(sample: Sample) -> tuple[float, ...]:
    return tuple(angle_urad(sample.k + 1 + i) * 1e-6 for i in range(HORIZON))


class Lines:
    """Lines of a subprocess pipe, collected as they come; they wake :meth:`Rig.until`."""

    def __init__(self, stream: asyncio.StreamReader, progress: asyncio.Event) -> None:
        self.lines: list[str] = []
        self._progress = progress
        self.task = asyncio.create_task(self._pump(stream))

    async def _pump(self, stream: asyncio.StreamReader) -> None:
        async for raw in stream:
            self.lines.append(raw.decode(errors="replace").rstrip("\n"))
            self._progress.set()


class Rig:
    """Fake cloud, fake drive and the daemon, wired through a generated configuration."""

    def __init__(
        self,
        tmp: Path,
        *,
        serial: TomlTable | None = None,
        compensator: TomlTable | None = None,
        daemon_args: tuple[str, ...] = (),
        python_flags: tuple[str, ...] = (),
        watchdog_usec: int | None = None,
        cloud_answer: Callable[[Sample], Sequence[float]] = answer,
        drive_args: tuple[str, ...] = (),
    ) -> None:
        self.tmp = tmp
        self._drive_args = drive_args
        self._serial = serial or {}
        self._compensator = compensator or {}
        self._daemon_args = daemon_args
        self._python_flags = python_flags
        self._watchdog_usec = watchdog_usec
        self.progress = asyncio.Event()
        self.samples: list[Sample] = []
        self.answered: set[int] = set()
        #: k -> monotonic ns just before and just after the cloud sent its answer.
        self.answer_sent: dict[int, tuple[int, int]] = {}
        self.notes: list[tuple[float, str]] = []
        self.cloud = FakeCloud(
            {1: (1, KEY)},
            cloud_answer,
            delay_s=CLOUD_DELAY_S,
            horizon=HORIZON,
            on_sample=self._sample,
            on_answer=lambda k, before, after: self.answer_sent.__setitem__(k, (before, after)),
        )
        self.csv = tmp / "commands.csv"
        self.daemon: asyncio.subprocess.Process | None = None
        self.stopped: set[str] = set()  # processes the test stopped itself
        self.drive: asyncio.subprocess.Process | None = None

    def _sample(self, node_id: int, sample: Sample, now: float) -> None:
        self.samples.append(sample)
        if self.cloud.answering:
            self.answered.add(sample.k)
        self.progress.set()

    async def until(self, cond: Callable[[], object], what: str, timeout: float = WAIT) -> None:
        """Wait until ``cond()`` holds, re-checking whenever anything arrives."""
        deadline = time.monotonic() + timeout
        while not cond():
            self.progress.clear()
            for name, proc in (("daemon", self.daemon), ("drive", self.drive)):
                if proc is not None and proc.returncode is not None and name not in self.stopped:
                    raise AssertionError(f"{name} exited ({proc.returncode}) before {what}")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"timed out waiting for {what}")
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.progress.wait(), min(remaining, 0.5))

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: self.cloud, local_addr=("127.0.0.1", 0)
        )
        port = self._transport.get_extra_info("sockname")[1]
        # AF_UNIX paths are short (108 bytes): pytest's tmp_path may not fit.
        self._notify_dir = tempfile.mkdtemp(prefix="dpccs-n", dir="/tmp")
        self.notify_path = os.path.join(self._notify_dir, "notify")
        self._notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._notify.bind(self.notify_path)
        self._notify.setblocking(False)
        loop.add_reader(self._notify.fileno(), self._notified)

        link = self.tmp / "tty"
        self.drive = await asyncio.create_subprocess_exec(
            *(sys.executable, "-m", "lab.fake_drive", "--link", str(link)),
            *("--log-commands", str(self.csv), "--seed", "1", *self._drive_args),
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        assert self.drive.stdout is not None and self.drive.stderr is not None
        self.drive_out = Lines(self.drive.stdout, self.progress)
        self.drive_err = Lines(self.drive.stderr, self.progress)
        write_key(self.tmp / "node.key", KEY)
        config = write_edge_toml(
            self.tmp / "edge.toml",
            node_id=1,
            key_id=1,
            key_file="node.key",
            cloud=("127.0.0.1", port),
            serial_port=link,
            top={"sample_period_s": TS},
            tables={
                "local": {"host": "127.0.0.1"},
                "serial": {"timeout_s": 0.008, **self._serial},
                "actuator": {"min_rad": -0.7, "max_rad": 0.7},
                "compensator": {"policy": "aligned", **self._compensator},
                "fallback": {"reference_m": 0.2},
                "session": {
                    "hello_retry_s": 0.2,
                    "hello_retry_max_s": 1.0,
                    "counter_file": self.tmp / "counter",
                },
            },
        )
        env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
        env["NOTIFY_SOCKET"] = self.notify_path
        if self._watchdog_usec is not None:
            env["WATCHDOG_USEC"] = str(self._watchdog_usec)
        await self.until(lambda: bool(self.drive_out.lines), "the drive's path")
        self.daemon = await asyncio.create_subprocess_exec(
            *(sys.executable, *self._python_flags, "-m", "edge_daemon.cli"),
            *("--config", str(config), *self._daemon_args),
            cwd=REPO,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        assert self.daemon.stderr is not None
        self.log = Lines(self.daemon.stderr, self.progress)

    def _notified(self) -> None:
        with contextlib.suppress(BlockingIOError):
            while True:
                self.notes.append((time.monotonic(), self._notify.recv(4096).decode()))
                self.progress.set()

    def noted(self, prefix: str, after: int = 0) -> list[int]:
        """Indices of notify datagrams, from ``after`` on, with a line starting with ``prefix``."""
        return [
            i
            for i, (_, text) in enumerate(self.notes)
            if i >= after and any(line.startswith(prefix) for line in text.split("\n"))
        ]

    def cloud_samples(self, after_k: int = -1) -> list[Sample]:
        return [s for s in self.samples if s.k > after_k and s.source in CLOUD_CONTROL]

    async def control_drive(self, line: str) -> int:
        """Send a control line to the drive; returns the index of its ``ok`` line."""
        assert self.drive is not None and self.drive.stdin is not None
        start = len(self.drive_out.lines)
        self.drive.stdin.write(line.encode() + b"\n")
        await self.drive.stdin.drain()
        word = line.split()[0]
        await self.until(
            lambda: f"ok {word}" in self.drive_out.lines[start:], f"the drive's 'ok {word}'"
        )
        return self.drive_out.lines.index(f"ok {word}", start)

    async def stop_daemon(self) -> tuple[int, float]:
        """SIGTERM the daemon; its exit status and how long it took to exit."""
        assert self.daemon is not None
        began = time.monotonic()
        self.stopped.add("daemon")
        self.daemon.send_signal(signal.SIGTERM)
        try:
            status = await asyncio.wait_for(self.daemon.wait(), WAIT)
        finally:
            took = time.monotonic() - began
        await self.log.task
        return status, took

    def stats(self) -> dict[str, object]:
        """The daemon's last ``stats {json}`` line."""
        (*_, line) = [ln for ln in self.log.lines if " stats {" in ln]
        result: dict[str, object] = json.loads(line[line.index("{") :])
        return result

    async def finish_drive(self) -> list[dict[str, str]]:
        """Quit the drive; the commands it applied (rows of its CSV log)."""
        assert self.drive is not None
        self.stopped.add("drive")
        await self.control_drive("quit")
        assert await asyncio.wait_for(self.drive.wait(), WAIT) == 0
        with self.csv.open() as handle:
            return list(csv.DictReader(handle))

    async def __aenter__(self) -> Rig:
        try:
            await self.start()
        except BaseException:
            await self.close()
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        for proc in (self.daemon, self.drive):
            if proc is not None and proc.returncode is None:
                proc.kill()
                await proc.wait()
        if hasattr(self, "_transport"):
            self._transport.close()
        if hasattr(self, "_notify"):
            asyncio.get_running_loop().remove_reader(self._notify.fileno())
            self._notify.close()
            os.unlink(self.notify_path)
            os.rmdir(self._notify_dir)


def commands_by_tick(rows: list[dict[str, str]]) -> dict[int, int]:
    """Tick -> angle (µrad) of every COMMAND the drive applied (COMMAND seq = 2k + 1)."""
    return {int(r["seq"]) // 2: int(r["angle_urad"]) for r in rows if r["kind"] == "command"}


def assert_prescribed_elements(samples: list[Sample], applied: dict[int, int]) -> None:
    """Under cloud control the drive got, at each tick k, the element computed for tick k."""
    for s in samples:
        if s.source in CLOUD_CONTROL:
            assert s.mode is Mode.DDPC
            assert applied[s.k] == angle_urad(s.k), f"tick {s.k}: element {s.tau}"
            assert round(s.u * 1e6) == angle_urad(s.k)


def assert_delays_are_arrival_times(r: Rig) -> None:
    """The delay in each sample is the answer's *arrival* minus its sample's send time.

    The daemon reads the cloud's datagrams only at its ticks, up to a period after
    they arrived; the kernel's receive stamp must stand in for the arrival. Edge and
    cloud share this machine's monotonic clock, so the arrival lies between the
    moments just before and just after the cloud handed the answer to its socket
    (loopback queues it at the edge within the send), give or take the stamp's
    conversion from the realtime clock (well under the 1 ms allowed).
    """
    sent_at = {s.k: s.t_send_ns for s in r.samples}
    checked = 0
    for s in r.samples:
        # The first half second is left out: the kernel turns its receive stamps on in
        # deferred work after the daemon's socket asks (edge_daemon.uplink).
        if s.delay_us < 0 or s.answered_k not in r.answer_sent or s.answered_k < 25:
            continue
        before, after = r.answer_sent[s.answered_k]
        t_send = sent_at[s.answered_k]
        low, high = (before - t_send) // 1000 - 1000, (after - t_send) // 1000 + 1000
        assert low <= s.delay_us <= high, f"tick {s.k}: delay {s.delay_us} µs not in {low}..{high}"
        checked += 1
    assert checked >= 100


# --- acceptance: element by element, stop, footprint --------------------------------------


@pytest.mark.parametrize("event_loop", ["uvloop", "asyncio"])
def test_applies_the_prescribed_element_each_tick_and_stops_safe(
    tmp_path: Path, event_loop: str
) -> None:
    async def scenario() -> None:
        async with Rig(
            tmp_path,
            python_flags=("-X", "importtime"),
            daemon_args=("--event-loop", event_loop),
        ) as r:
            await r.until(lambda: len(r.cloud_samples()) >= 150, "150 ticks under cloud control")
            await r.until(lambda: r.noted("STATUS=DDPC bound"), "a STATUS line")
            assert r.daemon is not None
            mapped = Path(f"/proc/{r.daemon.pid}/maps").read_text()
            status, took = await r.stop_daemon()
            assert status == 0
            assert took < 1.0, f"exit took {took:.3f} s"
            rows = await r.finish_drive()

        ready = r.noted("READY=1")
        assert len(ready) == 1 and "STATUS=" in r.notes[ready[0]][1]
        assert r.noted("STOPPING=1", after=ready[0])
        applied = commands_by_tick(rows)
        cloud = r.cloud_samples()
        assert len(cloud) >= 150
        assert_prescribed_elements(r.samples, applied)
        # The 30 ms answer normally lands after the next tick decided, so the value for a
        # tick is element 1 or later: the alignment is doing work (element 0 is right too
        # when a tick decides late, as on a loaded machine; the check above covers both).
        assert sum(s.tau >= 1 for s in cloud) > len(cloud) / 2
        assert_delays_are_arrival_times(r)
        # SIGTERM: the configured safe angle, then SAFE, are the last frames the drive
        # applied, and the cloud heard goodbye.
        assert (rows[-2]["kind"], rows[-2]["angle_urad"]) == ("command", "0")
        assert (rows[-1]["kind"], rows[-1]["angle_urad"]) == ("safe", "0")
        assert r.cloud.goodbyes == 1
        stats = r.stats()
        assert stats["safe_confirmed"] is True and stats["loop_errors"] == 0
        assert stats["loop"] == event_loop
        # Footprint: every module the daemon imported in its whole life, none heavy.
        imported = {
            line.split("|")[2].strip() for line in r.log.lines if line.startswith("import time:")
        }
        assert {"edge_daemon.daemon", "common.compensator", "serial"} <= imported
        assert not {name.split(".")[0] for name in imported} & HEAVY
        # Start-up helpers that would stay resident: argparse's terminal sizing (shutil,
        # which maps bz2 and lzma), the IDNA codec for resolving the cloud's name.
        assert not {"shutil", "encodings.idna"} & imported
        # On asyncio's loop OpenSSL stays out of the process; the samples above were
        # authenticated all the same, against the cloud's OpenSSL HMAC.
        assert ("libcrypto" in mapped) is (event_loop == "uvloop")

    asyncio.run(scenario())


def test_cloud_silence_falls_back_within_the_limit_and_returns(tmp_path: Path) -> None:
    async def scenario() -> None:
        # A silence limit beyond the sequence's length: its end decides, to the tick.
        async with Rig(tmp_path, compensator={"silence_limit_s": SILENCE_S}) as r:
            await r.until(lambda: len(r.cloud_samples()) >= 50, "cloud control")
            r.cloud.answering = False
            silent_from = max(s.k for s in r.samples)
            await r.until(
                lambda: sum(s.mode is Mode.FALLBACK for s in r.samples if s.k > silent_from) >= 100,
                "100 ticks of fallback",
            )
            r.cloud.answering = True
            resumed = max(s.k for s in r.samples)
            await r.until(lambda: len(r.cloud_samples(resumed)) >= 50, "cloud control again")
            assert (await r.stop_daemon())[0] == 0
            rows = await r.finish_drive()

        last = max(k for k in r.answered if k <= resumed)
        # The last sequence covers ticks last+1 .. last+N: still cloud control. The fallback
        # takes over right after its end, well within the silence limit (0.4 s, 20 ticks).
        # (A tick may lack its sample: a drive answering late on a loaded machine holds it.)
        covered = [s for s in r.samples if last < s.k <= last + HORIZON]
        assert covered and all(s.source in CLOUD_CONTROL for s in covered)
        silent = [s for s in r.samples if last + HORIZON < s.k <= resumed]
        assert len(silent) >= 100 and all(s.mode is Mode.FALLBACK for s in silent)
        if silent[0].k == last + HORIZON + 1:
            assert silent[0].source is Source.EXHAUSTED
        # The fallback PID keeps the ball on the beam (0 .. 0.4 m), away from both end stops.
        assert all(0.01 < s.y < 0.39 for s in r.samples)
        stats = r.stats()
        drive = stats["drive"]
        assert isinstance(drive, dict) and drive["end_stop_reports"] == 0
        edge = stats["edge"]
        assert isinstance(edge, dict) and edge["fallback_entries"] == 1
        # Back under cloud control, element by element again.
        assert r.cloud_samples(resumed)
        assert_prescribed_elements(r.samples, commands_by_tick(rows))

    asyncio.run(scenario())


# --- acceptance: a deliberately wrong cloud ------------------------------------------------

NOISY_PLANT = """
kind = "ball_beam"
noise_std = 0.001
quantisation = 0.0005
seed = 3
initial_position = 0.15
"""


@pytest.mark.parametrize("kind", WRONG_KINDS)
def test_a_wrong_cloud_is_overridden_by_the_guard_and_no_end_is_reached(
    tmp_path: Path, kind: str
) -> None:
    """The real daemon, the fake drive with a 1 mm sensor, a cloud answering wrong over UDP."""

    async def scenario() -> None:
        plant = tmp_path / "plant.toml"
        plant.write_text(NOISY_PLANT)
        pid = PidAnswer(Pid(PidParams(u_min=-0.7, u_max=0.7)), 0.2, TS, HORIZON)
        wrong = wrong_answer(kind, pid, -0.7, 0.7, HORIZON)
        rig = Rig(tmp_path, cloud_answer=wrong, drive_args=("--plant-config", str(plant)))
        async with rig as r:

            def entries() -> int:
                modes = [s.mode for s in sorted(r.samples, key=lambda s: s.k)]
                return sum(
                    a is not Mode.GUARD and b is Mode.GUARD for a, b in itertools.pairwise(modes)
                )

            # Three times the cloud runs the ball at an end and the guard takes it back.
            await r.until(lambda: entries() >= 3, "three guard entries")
            await r.until(lambda: r.noted("STATUS=GUARD"), "a GUARD status line")
            assert (await r.stop_daemon())[0] == 0
            await r.finish_drive()

        stats = r.stats()
        drive = stats["drive"]
        assert isinstance(drive, dict) and drive["end_stop_reports"] == 0
        edge = stats["edge"]
        assert isinstance(edge, dict) and edge["guard_entries"] >= 3 and edge["guard_ticks"] > 0
        # The cloud was in charge between the guard's holds, and the sensor never read an end.
        assert any(s.mode is Mode.DDPC and s.source in CLOUD_CONTROL for s in r.samples)
        assert all(0.0 < s.y < 0.4 for s in r.samples)

    asyncio.run(scenario())


# --- acceptance: serial faults -----------------------------------------------------------


def test_serial_faults_are_counted_resynchronised_and_reconnected(tmp_path: Path) -> None:
    async def scenario() -> None:
        async with Rig(tmp_path) as r:
            await r.until(lambda: len(r.samples) >= 25, "the first samples")
            for fault in ("bad-crc", "torn"):
                await r.control_drive(f"{fault} 0.3")
                goal = len(r.samples) + 50
                await r.until(lambda: len(r.samples) >= goal, f"50 samples with {fault}")  # noqa: B023
                await r.control_drive(f"{fault} 0")
            await r.control_drive("unplug 0.5")
            await r.until(
                lambda: any(ln.startswith("replugged") for ln in r.drive_out.lines), "replug"
            )
            count = len(r.samples)
            await r.until(lambda: len(r.samples) >= count + 25, "samples after the replug")
            assert (await r.stop_daemon())[0] == 0
            rows = await r.finish_drive()

        stats = r.stats()
        drive, measured = stats["drive"], stats["measurements"]
        assert isinstance(drive, dict) and isinstance(measured, dict)
        parser = drive["parser"]
        assert parser["bad_crc"] >= 1 and parser["torn"] >= 1 and parser["resyncs"] >= 2
        assert drive["disconnects"] >= 1 and drive["connects"] >= 2
        assert drive["state"] == "connected"
        # Lost answers: y reused for a few ticks, then held (SAFE, no samples) while unplugged.
        assert measured["reused"] >= 1 and measured["holds"] >= 1
        assert measured["held"] >= STALE_LIMIT_TICKS
        # The loop kept its period through all of it.
        ticks, skipped, last_k = stats["ticks"], stats["skipped"], stats["last_k"]
        assert isinstance(ticks, int) and isinstance(skipped, int) and isinstance(last_k, int)
        assert ticks + skipped == last_k + 1
        assert skipped <= max(3, ticks // 20)  # a blocked loop would skip far more
        disconnected = stats["ticks_disconnected"]
        assert isinstance(disconnected, int) and disconnected >= 10  # 0.5 s unplugged: 25
        assert stats["loop_errors"] == 0
        # While unplugged no sample went up: none is built on a y older than a few ticks.
        ks = sorted(s.k for s in r.samples)
        assert max(b - a for a, b in itertools.pairwise(ks)) >= 20
        # Nothing unsafe on reconnection: the first frame the replugged drive applied is SAFE.
        times = [float(row["t_s"]) for row in rows]
        gap = max(range(1, len(rows)), key=lambda i: times[i] - times[i - 1])
        assert times[gap] - times[gap - 1] >= 0.4
        assert rows[gap]["kind"] == "safe"
        assert any(row["kind"] == "command" for row in rows[gap:]), "control resumed"

    asyncio.run(scenario())


# --- acceptance: systemd notifications ---------------------------------------------------


def test_ready_status_and_watchdog_and_a_stalled_loop_stops_the_pings(tmp_path: Path) -> None:
    watchdog_s = 0.4
    stall_s = 1.0

    async def scenario() -> None:
        async with Rig(
            tmp_path,
            watchdog_usec=int(watchdog_s * 1e6),
            daemon_args=("--diagnostic-stall", str(stall_s)),
        ) as r:
            await r.until(lambda: r.noted("READY=1"), "READY=1")
            ready = r.noted("READY=1")[0]
            await r.until(lambda: len(r.noted("WATCHDOG=1", ready)) >= 3, "watchdog pings")
            await r.until(lambda: r.noted("STATUS=DDPC bound"), "a STATUS line")
            assert r.daemon is not None
            r.daemon.send_signal(signal.SIGUSR2)
            await r.until(lambda: r.noted("STATUS=diagnostic stall"), "the stall")
            stall = r.noted("STATUS=diagnostic stall")[0]
            await r.until(lambda: len(r.noted("WATCHDOG=1", stall)) >= 2, "pings again")
            assert (await r.stop_daemon())[0] == 0
            await r.finish_drive()

        # READY only once the drive answered (its round trip is known) and HELLO went out.
        assert "drive ok, rtt" in r.notes[r.noted("READY=1")[0]][1]
        assert "drive ok" in r.notes[r.noted("STATUS=DDPC bound")[0]][1]
        # The blocked loop sent no ping for longer than WATCHDOG_USEC: systemd would restart it.
        resumed = r.noted("WATCHDOG=1", stall)[0]
        assert r.notes[resumed][0] - r.notes[stall][0] > watchdog_s
        stats = r.stats()
        skipped = stats["skipped"]
        assert isinstance(skipped, int) and skipped >= 0.8 * stall_s / TS

    asyncio.run(scenario())


# --- the command line ----------------------------------------------------------------------


def test_keeping_openssl_out_leaves_a_correct_hmac_and_asyncio() -> None:
    # In a process of its own: the effect is process-wide.
    script = """
import sys
from edge_daemon.eventloop import keep_openssl_out
assert keep_openssl_out()
import asyncio, hashlib, hmac
assert asyncio.run(asyncio.sleep(0, "ok")) == "ok"
# RFC 4231, test case 2.
tag = hmac.digest(b"Jefe", b"what do ya want for nothing?", "sha256").hex()
assert tag == "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843", tag
# The protocol's keyed HMAC on the interpreter's own SHA-256: the same tags.
from common.protocol import TagKey
assert sys.modules["_hashlib"] is None
assert TagKey(b"Jefe").tag(b"what do ya want for nothing?").hex() == tag[:32]
key = TagKey(bytes(range(100)))
for n in (0, 1, 63, 64, 65, 1200):
    data = bytes(range(256)) * 5
    assert key.tag(data[:n]) == hmac.new(bytes(range(100)), data[:n], "sha256").digest()[:16]
try:
    import ssl
except ImportError:
    pass
else:
    raise AssertionError("ssl imported")
assert not keep_openssl_out()  # already applied: nothing more to do
"""
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=WAIT
    )
    assert done.returncode == 0, done.stderr


def test_keeping_openssl_out_is_refused_once_it_is_loaded() -> None:
    done = subprocess.run(
        [
            sys.executable,
            "-c",
            "import hmac\nfrom edge_daemon.eventloop import keep_openssl_out\n"
            "assert not keep_openssl_out()\nimport ssl",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=WAIT,
    )
    assert done.returncode == 0, done.stderr


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "edge_daemon.cli", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=WAIT,
    )


def _config(tmp_path: Path, tables: Mapping[str, TomlTable] | None = None) -> Path:
    """A minimal edge.toml (no drive or cloud behind it); ``tables`` adds keys."""
    write_key(tmp_path / "node.key", KEY)
    extra = dict(tables or {})
    actuator = {"min_rad": -0.7, "max_rad": 0.7, **extra.pop("actuator", {})}
    return write_edge_toml(
        tmp_path / "edge.toml",
        node_id=1,
        key_id=1,
        key_file="node.key",
        cloud=("127.0.0.1", 47000),
        serial_port="/dev/ttyUSB0",
        tables={"actuator": actuator, **extra},
    )


def test_check_validates_and_summarises_the_configuration(tmp_path: Path) -> None:
    done = _cli("--config", str(_config(tmp_path)), "--check")
    assert done.returncode == 0, done.stderr
    assert "OK: node 1 (key 1) -> cloud 127.0.0.1:47000" in done.stdout
    assert "/dev/ttyUSB0 at 115200 8N1" in done.stdout


def test_a_bad_configuration_is_one_line_and_exit_2(tmp_path: Path) -> None:
    path = _config(tmp_path, {"actuator": {"safe_rad": 0.9}})
    for args in (("--check",), ()):
        done = _cli("--config", str(path), *args)
        assert done.returncode == 2
        (line,) = done.stderr.splitlines()
        assert line.startswith("dpccs-edge: error: ") and "actuator.safe_rad" in line
        assert str(path) in line
    done = _cli("--config", str(_config(tmp_path).with_name("missing.toml")))
    assert done.returncode == 2 and "missing.toml" in done.stderr
    assert "Traceback" not in done.stderr


def test_help_explains_the_options() -> None:
    done = _cli("--help")
    assert done.returncode == 0
    for option in ("--config", "--log-level", "--check", "--diagnostic-stall", "SIGUSR1"):
        assert option in done.stdout


def test_a_startup_failure_is_one_line_and_exit_1(tmp_path: Path) -> None:
    path = _config(tmp_path, {"session": {"counter_file": tmp_path / "no" / "dir" / "c"}})
    done = _cli("--config", str(path))
    assert done.returncode == 1
    (line,) = done.stderr.splitlines()
    assert "cannot start" in line and "session.counter_file" in line and "Traceback" not in line


# --- pure parts ---------------------------------------------------------------------------


def report(seq: int, y: float = 0.2, angle: float = 0.01) -> Report:
    return Report(seq, y, angle, Status(0))


def test_sampler_asks_reuses_then_holds_and_recovers() -> None:
    sampler = DriveSampler()
    # Start-up: no measurement yet, so the request is a SAFE and the tick holds.
    assert sampler.request(0) == Safe(0)
    first = sampler.close()
    assert first.kind is ReadingKind.HOLD and not first.entered_hold
    # The drive answers: fresh, and the hold (start-up) ends.
    assert sampler.request(1) == Safe(2)
    sampler.sent(2, 1.0)
    assert sampler.report(report(2, y=0.11), 1.003)
    fresh = sampler.close()
    assert fresh.kind is ReadingKind.FRESH and fresh.left_hold and fresh.report is not None
    assert fresh.report.position_m == 0.11 and sampler.last_rtt == pytest.approx(0.003)
    assert sampler.command(1, 0.05).seq == 3
    # Answers lost: the newest y is reused for STALE_LIMIT_TICKS ticks, then the daemon holds.
    kinds = []
    for k in range(2, 3 + STALE_LIMIT_TICKS):
        assert sampler.request(k) == Ping(2 * k)
        kinds.append(sampler.close())
    assert [r.kind for r in kinds[:-1]] == [ReadingKind.REUSED] * STALE_LIMIT_TICKS
    assert kinds[-1].kind is ReadingKind.HOLD and kinds[-1].entered_hold
    k = 3 + STALE_LIMIT_TICKS
    assert isinstance(sampler.request(k), Safe)  # still holding
    # A late answer to an old tick does not end the hold; the answer to this tick does.
    assert not sampler.report(report(4), 2.0)
    assert sampler.counters.late_reports == 1
    assert sampler.report(report(2 * k), 2.001)
    back = sampler.close()
    assert back.kind is ReadingKind.FRESH and back.left_hold and not sampler.holding
    assert sampler.counters.holds == 1 and sampler.counters.reused == STALE_LIMIT_TICKS


def test_sampler_sequence_numbers_wrap() -> None:
    sampler = DriveSampler()
    k = SEQ_MODULUS // 2
    assert sampler.request(k).seq == 0
    assert sampler.command(k, 0.0).seq == 1
    assert sampler.safe(k - 1).seq == SEQ_MODULUS - 1


def test_histogram_quantiles_to_one_bin() -> None:
    h = Histogram(bin_s=1e-5, limit_s=1e-3)
    assert h.quantile(0.5) is None and h.summary_us()["max_us"] is None
    for us in range(1, 101):  # 1 .. 100 µs
        h.add(us * 1e-6)
    h.add(0.5)  # beyond the last bin: only the maximum knows it
    summary = h.summary_us()
    assert summary["count"] == 101
    assert 50 <= (summary["p50_us"] or 0) <= 60
    assert 100 <= (summary["p99_us"] or 0) <= 110
    assert summary["max_us"] == 500_000
    assert h.quantile(1.0) == 0.5


def test_counter_epoch_grows_across_restarts(tmp_path: Path) -> None:
    path = tmp_path / "counter"
    assert counter_epoch(None, 1_700_000_000.7) == 1_700_000_000
    assert counter_epoch(path, 1_700_000_000.0) == 1_700_000_000
    assert path.read_text() == "1700000000\n"
    # A board whose clock restarts at 1970: the stored epoch still grows.
    assert counter_epoch(path, 10.0) == 1_700_000_001
    assert counter_epoch(path, 1_800_000_000.0) == 1_800_000_000
    assert not list(tmp_path.glob(".*tmp")), "the temporary file is renamed into place"
    path.write_text("garbage")
    with pytest.raises(StartupError, match=r"session\.counter_file: holds 'garbage'"):
        counter_epoch(path, 1.0)
    with pytest.raises(StartupError, match="cannot write"):
        counter_epoch(tmp_path / "missing" / "counter", 1.0)


def test_sighup_reloads_live_keys_reports_the_rest_and_keeps_a_broken_file_out(
    tmp_path: Path,
) -> None:
    async def scenario() -> None:
        async with Rig(tmp_path) as r:
            assert r.daemon is not None
            await r.until(lambda: len(r.cloud_samples()) >= 25, "25 ticks under cloud control")
            config = r.tmp / "edge.toml"
            good = config.read_text()
            changed = good.replace("[fallback]\n", "[fallback]\nkp = 8.0\n").replace(
                "hello_retry_s = 0.2", "hello_retry_s = 0.3"
            )
            config.write_text(changed)
            r.daemon.send_signal(signal.SIGHUP)
            await r.until(lambda: any("reload: applied" in ln for ln in r.log.lines), "reload")
            (applied,) = [ln for ln in r.log.lines if "reload: applied" in ln]
            assert applied.endswith("reload: applied fallback.kp")
            (fixed,) = [ln for ln in r.log.lines if "reload: not applied" in ln]
            assert fixed.endswith("restart to change: session.hello_retry_s")

            config.write_text(changed + "garbage =\n")
            r.daemon.send_signal(signal.SIGHUP)
            await r.until(lambda: any("keeping the running" in ln for ln in r.log.lines), "refusal")
            (refused,) = [ln for ln in r.log.lines if "keeping the running" in ln]
            assert str(config) in refused and "Traceback" not in "\n".join(r.log.lines)
            # Still controlling: new ticks under cloud control after both reloads.
            last = r.samples[-1].k
            await r.until(lambda: len(r.cloud_samples(last)) >= 25, "25 more ticks")
            status, _ = await r.stop_daemon()
            assert status == 0
            rows = await r.finish_drive()
        assert rows[-1]["kind"] == "safe" and r.cloud.goodbyes == 1

    asyncio.run(scenario())
