"""The fake servo drive on a real pseudo-terminal, and the serial adapter against it.

Synchronisation is by events: the printed path, ``ok`` acknowledgements on the
drive's stdout, frames and link changes awaited with a timeout. Timeouts only
bound a wait; no test asserts on how long something took.
"""

from __future__ import annotations

import csv
import json
import math
import os
import queue
import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import serial

from edge_daemon.drive import Backoff, DriveLink, LinkChange, LinkState, SerialConfig
from edge_daemon.drive_protocol import (
    Command,
    Frame,
    FrameParser,
    Ping,
    Report,
    RoundTrip,
    Safe,
    Status,
    encode,
)
from lab.fake_drive import AppliedCommand, FakeDriveCore, Faults, main
from lab.plant import BallBeam, BallBeamParams

REPO = Path(__file__).resolve().parents[1]
WAIT = 5.0  # upper bound of any wait for an event; never reached when things work


class FakeDrive:
    """A ``dpccs-fake-drive`` subprocess: its printed path, control lines and summary."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()
        self.path = self.lines.get(timeout=WAIT)

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def control(self, line: str) -> None:
        """Send a control line and wait until the drive acknowledges it."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        while True:
            reply = self.lines.get(timeout=WAIT)
            if reply.startswith(("ok ", "error ")):
                assert reply == f"ok {line.split()[0]}"
                return

    def finish(self) -> dict[str, object]:
        """Quit, wait for exit 0, return the exit summary."""
        self.control("quit")
        _, err = self.proc.communicate(timeout=WAIT)
        assert self.proc.returncode == 0, err
        return summary(err)


def summary(stderr: str) -> dict[str, object]:
    (line,) = [ln for ln in stderr.splitlines() if ln.startswith("summary ")]
    result: dict[str, object] = json.loads(line.removeprefix("summary "))
    return result


@contextmanager
def fake_drive(tmp_path: Path, *args: str) -> Iterator[FakeDrive]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "lab.fake_drive", "--link", str(tmp_path / "tty"), *args],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        yield FakeDrive(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


class Client:
    """A plain pyserial client with the protocol parser: what the daemon will do, minus asyncio."""

    def __init__(self, path: str) -> None:
        self.port = serial.Serial(path, 115200, timeout=0.5)
        self.parser = FrameParser()

    def close(self) -> None:
        self.port.close()

    def ask(self, frame: Frame, wait: float = WAIT) -> Report | None:
        """Send ``frame``; return its REPORT, or None once its answer was dropped or is torn.

        A torn answer leaves a partial frame that nothing completes until the next
        answer; a quiet line with a partial frame buffered is taken as that.
        """
        self.port.write(encode(frame))
        dropped = self.parser.stats.dropped
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            self.port.timeout = 0.05 if self.parser.stats.buffered else 0.5
            data = self.port.read(1)
            if not data:
                if self.parser.stats.buffered:
                    return None
                continue
            got = self.parser.feed(data + self.port.read(self.port.in_waiting))
            if got:
                (report,) = got
                assert isinstance(report, Report) and report.seq == frame.seq
                return report
            if self.parser.stats.dropped > dropped:
                return None
        return None


# --- the drive firmware, sans-I/O (deterministic, no pty) -----------------------------


def core(**kwargs: Any) -> FakeDriveCore:
    return FakeDriveCore(BallBeam(), 100.0, baud=0, **kwargs)


def reply(drive: FakeDriveCore, frame: Frame, now: float) -> list[Frame]:
    drive.receive(encode(frame), now)
    return FrameParser().feed(drive.take_output(now))


def test_core_holds_safe_angle_follows_commands_and_times_out() -> None:
    applied: list[AppliedCommand] = []
    drive = core(command_timeout=0.2, on_applied=applied.append)
    (first,) = reply(drive, Ping(1), 100.0)
    assert isinstance(first, Report) and first.status == Status.SAFE and first.seq == 1
    (answer,) = reply(drive, Command(2, 0.3), 100.01)
    assert isinstance(answer, Report) and answer.status == Status(0)
    assert drive.next_deadline() <= 100.21
    drive.advance(100.2099)
    assert drive.status == Status(0)
    drive.advance(100.2101)
    assert drive.status == Status.SAFE | Status.CMD_TIMEOUT
    assert drive.counters.timeouts == 1
    reply(drive, Safe(3), 100.3)
    assert [(a.kind, a.seq, a.angle_urad) for a in applied] == [
        ("command", 2, 300_000),
        ("safe", 3, 0),
    ]


def test_core_clamps_beyond_the_servo_limit_and_says_so() -> None:
    drive = core()
    (answer,) = reply(drive, Command(1, 1.5), 100.0)
    assert isinstance(answer, Report) and answer.status == Status.CLAMPED


def test_core_emulates_the_line_rate() -> None:
    drive = FakeDriveCore(BallBeam(), 0.0, baud=115200)
    drive.receive(encode(Command(1, 0.0)), 0.0)
    # 14 bytes in, 20 bytes out, 10 bits each at 115200 baud.
    due = 34 * 10 / 115200
    assert drive.take_output(due - 1e-6) == b""
    assert drive.next_deadline() == pytest.approx(due)
    assert len(drive.take_output(due)) == 20


def test_core_is_mute_while_stalled() -> None:
    drive = core()
    drive.stall(0.5, 100.0)
    assert reply(drive, Ping(1), 100.4) == []
    assert drive.counters.muted_bytes == len(encode(Ping(1)))
    assert len(reply(drive, Ping(2), 100.5)) == 1


def test_core_injects_the_faults_it_is_told() -> None:
    drive = core(faults=Faults(bad_crc_fraction=1.0))
    parser = FrameParser()
    for seq in range(5):
        drive.receive(encode(Ping(seq)), 100.0 + seq * 0.01)
    assert parser.feed(drive.take_output(101.0)) == []
    assert parser.stats.bad_crc == 5 and drive.counters.corrupted == 5
    with pytest.raises(ValueError):
        Faults(bad_crc_fraction=0.6, torn_fraction=0.5)


def test_core_runs_the_plant_on_the_given_clock() -> None:
    # 1 s of real time at a 45 deg tilt: the ball rolls from 0.1 m towards y = L.
    drive = core()
    reply(drive, Command(1, math.radians(45)), 100.0)
    for k in range(1, 51):
        reply(drive, Command(1 + k, math.radians(45)), 100.0 + 0.02 * k)
    assert drive.plant.true_position > 0.2


# --- the drive on a pty ------------------------------------------------------------------


def test_answers_on_the_printed_path(tmp_path: Path) -> None:
    with fake_drive(tmp_path) as drive:
        assert drive.path == str(tmp_path / "tty")
        assert os.readlink(drive.path).startswith("/dev/pts/")
        client = Client(drive.path)
        rtt = RoundTrip()
        rtt.sent(1, time.monotonic())
        first = client.ask(Ping(1))
        assert first is not None and first.status & Status.SAFE
        assert first.position_m == pytest.approx(BallBeamParams().initial_position)
        assert (rtt.answered(1, time.monotonic()) or 0.0) > 0.0
        following = client.ask(Command(2, 0.1))
        assert following is not None and not following.status & Status.SAFE
        held = client.ask(Safe(3))
        assert held is not None and held.status & Status.SAFE
        client.close()
        result = drive.finish()
    assert result["commands"] == 1 and result["pings"] == 1 and result["safes"] == 1
    assert not (tmp_path / "tty").exists(), "the link must not outlive the drive"


def test_tilting_moves_the_ball_to_the_end_stop_and_back(tmp_path: Path) -> None:
    limit = BallBeamParams().servo_angle_limit
    length = BallBeamParams().beam_length
    with fake_drive(tmp_path) as drive:
        client = Client(drive.path)
        seq, reports = 0, list[Report]()
        # Tilt fully towards the far end, one command per 20 ms tick as the daemon would.
        while not reports or not reports[-1].status & Status.END_STOP:
            seq += 1
            report = client.ask(Command(seq, limit))
            assert report is not None and seq < 250, "the ball never reached the end stop"
            reports.append(report)
            time.sleep(0.02)  # the tick, not a synchronisation
        # Once the servo has swung over (the beam's spin-up briefly flings the ball the
        # other way: the centrifugal term of eq. 19), the ball only rolls outwards.
        positions = [r.position_m for r in reports[10:]]
        assert positions == sorted(positions), "a positive gear angle rolls the ball outwards"
        assert positions[-1] == pytest.approx(length, abs=1e-6)
        assert reports[-1].angle_rad == pytest.approx(limit, abs=1e-3), "the servo tracked"
        # Tilt back: the ball leaves the stop and rolls towards the lever end.
        while reports[-1].position_m > length - 0.02:
            seq += 1
            report = client.ask(Command(seq, -limit))
            assert report is not None and seq < 500, "the ball never came back"
            reports.append(report)
            time.sleep(0.02)
        assert not reports[-1].status & Status.END_STOP
        client.close()
        drive.finish()


def test_command_log_records_exactly_what_was_applied(tmp_path: Path) -> None:
    log = tmp_path / "commands.csv"
    rng = random.Random(5)
    sent = [(1000 + k, rng.randint(-700_000, 700_000)) for k in range(40)]
    with fake_drive(tmp_path, "--log-commands", str(log)) as drive:
        client = Client(drive.path)
        for seq, micro in sent:
            assert client.ask(Command(seq, micro / 1e6)) is not None
        assert client.ask(Ping(2000)) is not None
        assert client.ask(Safe(2001)) is not None
        client.close()
        drive.finish()
    with log.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["kind"], int(r["seq"]), int(r["angle_urad"])) for r in rows] == [
        *(("command", seq, micro) for seq, micro in sent),
        ("safe", 2001, 0),
    ]
    times = [float(r["t_s"]) for r in rows]
    assert times == sorted(times)


def test_bad_crc_and_torn_reports_are_counted_and_the_parser_recovers(tmp_path: Path) -> None:
    pings = 120
    args = ("--bad-crc", "0.15", "--torn", "0.15", "--seed", "11", "--emulate-baud", "0")
    with fake_drive(tmp_path, *args) as drive:
        client = Client(drive.path)
        answered = [seq for seq in range(pings) if client.ask(Ping(seq)) is not None]
        client.parser.reset()  # the last answer may be a torn frame nothing completes
        client.close()
        result = drive.finish()
    stats = client.parser.stats
    assert stats.bad_crc > 0 and stats.torn > 0
    assert len(answered) == stats.frames == result["reports"]
    # Every ping got one answer: intact, or dropped and counted. (A corrupted CRC that
    # happens to contain a sync word is counted as torn, hence the sum.)
    assert stats.frames + stats.bad_crc + stats.torn == pings
    assert stats.bad_crc + stats.torn == result["corrupted"] + result["torn"]  # type: ignore[operator]


def test_a_stalled_drive_is_silent_then_answers_again(tmp_path: Path) -> None:
    with fake_drive(tmp_path) as drive:
        client = Client(drive.path)
        assert client.ask(Ping(1)) is not None
        drive.control("stall 0.8")
        assert client.ask(Ping(2), wait=0.2) is None
        seq = 3
        while client.ask(Ping(seq), wait=0.1) is None:
            seq += 1
            assert seq < 100, "the drive never came back from the stall"
        client.close()
        result = drive.finish()
    assert result["muted_bytes"] > 0  # type: ignore[operator]


def test_duration_and_sigterm_end_the_drive_cleanly(tmp_path: Path) -> None:
    with fake_drive(tmp_path, "--duration", "0.3") as drive:
        assert drive.proc.wait(timeout=WAIT) == 0
    with fake_drive(tmp_path) as drive:
        drive.proc.send_signal(signal.SIGTERM)
        _, err = drive.proc.communicate(timeout=WAIT)
        assert drive.proc.returncode == 0 and "summary" in err
    assert not (tmp_path / "tty").exists()


def test_cli_refuses_to_replace_a_real_file_and_a_non_ball_beam_plant(tmp_path: Path) -> None:
    real = tmp_path / "ttyS0"
    real.write_text("not a symlink")
    with pytest.raises(SystemExit) as exc:
        main(["--link", str(real)])
    assert exc.value.code == 2 and real.read_text() == "not a symlink"
    lti = tmp_path / "lti.toml"
    lti.write_text('kind = "lti"\nA = [[1.0]]\nB = [[1.0]]\nC = [[1.0]]\nTs = 0.02\n')
    with pytest.raises(SystemExit) as exc:
        main(["--plant-config", str(lti)])
    assert exc.value.code == 2


# --- the serial adapter ------------------------------------------------------------------


def test_backoff_doubles_up_to_its_maximum_and_resets() -> None:
    b = Backoff(initial=0.1, maximum=0.5)
    assert b.due(0.0)
    assert b.failed(0.0) == pytest.approx(0.1) == b.next_attempt
    assert not b.due(0.09) and b.due(0.1)
    assert b.failed(0.1) == pytest.approx(0.3)
    assert b.failed(0.3) == pytest.approx(0.7)
    assert b.failed(0.7) == pytest.approx(1.2)  # capped at 0.5
    assert b.failed(1.2) == pytest.approx(1.7)
    b.succeeded()
    assert b.due(1.2) and b.failures == 0
    assert b.failed(2.0) == pytest.approx(2.1)


def test_missing_port_is_a_state_not_an_exception(tmp_path: Path) -> None:
    changes: list[LinkChange] = []
    link = DriveLink(
        SerialConfig(str(tmp_path / "nothing")),
        lambda frame, at: None,
        changes.append,
        backoff=Backoff(0.1, 1.0),
    )
    assert link.poll(10.0) is LinkState.DISCONNECTED
    assert link.poll(10.05) is LinkState.DISCONNECTED  # not due: no attempt
    assert link.poll(10.1) is LinkState.DISCONNECTED
    assert link.stats.open_failures == 2
    assert link.send(Command(1, 0.0)) is False and link.stats.frames_not_sent == 1
    link.wait(0.5)  # returns at once: nothing to wait on
    # Only the first failure of a run is reported.
    assert [(c.state, c.reason.startswith("open failed")) for c in changes] == [
        (LinkState.DISCONNECTED, True)
    ]


def test_link_counts_faults_survives_unplug_and_reconnects(tmp_path: Path) -> None:
    with fake_drive(tmp_path, "--command-timeout", "0.2", "--seed", "3") as drive:
        _link_scenario(drive)
        result = drive.finish()
    assert result["unplugs"] == 1 and result["timeouts"] == 1


def _link_scenario(drive: FakeDrive) -> None:
    frames: list[Frame] = []
    changes: list[LinkChange] = []
    link = DriveLink(
        SerialConfig(drive.path),
        lambda frame, at: frames.append(frame),
        changes.append,
        backoff=Backoff(0.05, 0.2),
    )
    seq = 0

    def ask(frame: Frame) -> Report:
        """Send ``frame`` and wait (as the daemon's tick does) for the REPORT echoing it."""
        assert link.send(frame)

        def echoed() -> list[Report]:
            return [f for f in frames if isinstance(f, Report) and f.seq == frame.seq]

        link.wait_for(lambda: bool(echoed()), time.monotonic() + WAIT)
        answers = echoed()
        assert answers, f"no REPORT echoing {frame.seq} within {WAIT} s"
        frames.clear()
        return answers[0]

    def wait_change() -> LinkChange:
        deadline = time.monotonic() + WAIT
        while not changes and time.monotonic() < deadline:
            link.wait(0.02)  # the tick: reads, and sees a vanished port
            link.poll(time.monotonic())
        return changes.pop(0)

    assert link.poll(time.monotonic()) is LinkState.CONNECTED
    assert changes.pop(0).state is LinkState.CONNECTED
    assert ask(Ping(0)).status & Status.SAFE

    # Bad CRCs: every tick commands; some answers are dropped and counted, none raise.
    drive.control("bad-crc 0.5")
    for _ in range(40):
        seq += 1
        assert link.send(Command(seq, 0.05))
        link.wait(0.01)  # the tick's wait
    drive.control("bad-crc 0")
    seq += 1
    assert ask(Command(seq, 0.05)).seq == seq
    assert link.parser_stats.bad_crc > 0 and link.parser_stats.frames > 1

    # Unplug: a typed disconnection, then reconnection with backoff on the stable link.
    drive.control("unplug 0.5")
    lost = wait_change()
    assert lost.state is LinkState.DISCONNECTED and link.state is LinkState.DISCONNECTED
    while link.poll(time.monotonic()) is LinkState.DISCONNECTED:
        seq += 1
        assert not link.send(Command(seq, 0.05))  # refused while disconnected, never raises
        link.wait(0.02)  # returns at once while disconnected
        time.sleep(0.02)  # the tick
    assert changes.pop(0).state is LinkState.CONNECTED
    # Nobody commanded the drive while unplugged, so its watchdog went safe.
    frames.clear()
    seq += 1
    assert ask(Ping(seq)).status == Status.SAFE | Status.CMD_TIMEOUT
    seq += 1
    assert not ask(Command(seq, 0.0)).status & Status.SAFE

    stats = link.stats
    assert stats.connects == 2 and stats.disconnects == 1 and stats.open_failures >= 1
    assert stats.frames_not_sent >= 1
    link.close()
