"""``dpccs-fake-drive``: the ball-beam simulator behind a pseudo-terminal, as a servo drive.

It opens a pty, puts it in raw mode, prints the path a client should open (one
line on stdout, flushed), and then behaves like the drive firmware of
``docs/drive-protocol.md``: it answers every COMMAND, PING and SAFE with a
REPORT, holds the commanded gear angle, and advances the nonlinear ball-beam of
:mod:`lab.plant` in real time, locked to the monotonic clock.

A pty cannot be re-created at the same ``/dev/pts/N`` path, so to emulate an
unplugged cable the drive points a stable symlink (``--link``) at its pty,
removes the symlink and closes the pty on unplug, and points it at a fresh pty
on replug; the client opens the symlink, exactly as a daemon opens
``/dev/serial/by-id/...`` for a USB adapter that is pulled and put back.

Faults come from CLI flags (``--bad-crc``, ``--torn``, ``--stall AT:FOR``,
``--unplug AT:FOR``) or, at run time, from lines on stdin::

    bad-crc FRACTION | torn FRACTION | stall SECONDS | unplug SECONDS | quit

each acknowledged on stdout with ``ok <word>`` once in effect (``error <text>``
if not understood), so a test can synchronise on it. Faults, scheduled or not,
are announced as ``stalled <s>``, ``unplugged <s>`` and ``replugged <pty path>``.
At exit a ``summary {json}`` line with every counter goes to stderr.

The firmware logic (:class:`FakeDriveCore`) is sans-I/O; :class:`PtyRunner`
is the select loop around it. Stdlib only: the drive is light enough to run
next to the daemon it is testing.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import random
import select
import signal
import sys
import time
import tty
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType as _StackFrame
from typing import TextIO

from edge_daemon.drive_protocol import (
    HEADER_LEN,
    POSITION_LIMIT_UM,
    Command,
    FrameParser,
    Ping,
    Report,
    Safe,
    Status,
    encode,
)
from lab.plant import BallBeam, EndStop, load_plant

#: Bits per byte on an 8N1 line: start, 8 data, stop.
_BITS_PER_BYTE = 10
_READ_CHUNK = 4096


@dataclass(frozen=True, slots=True)
class AppliedCommand:
    """A COMMAND or SAFE the drive applied (a line of ``--log-commands``)."""

    t: float  # drive clock: seconds since the drive started
    kind: str  # "command" or "safe"
    seq: int
    angle_urad: int  # the commanded angle as received, or the safe angle


@dataclass(frozen=True, slots=True)
class Faults:
    """Fractions of REPORTs sent with a corrupted CRC, or cut short (the rest never sent).

    Raises
    ------
    ValueError
        A fraction outside [0, 1], or the two summing above 1.
    """

    bad_crc_fraction: float = 0.0
    torn_fraction: float = 0.0

    def __post_init__(self) -> None:
        for name in ("bad_crc_fraction", "torn_fraction"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value!r}")
        if self.bad_crc_fraction + self.torn_fraction > 1.0:
            raise ValueError("bad_crc_fraction + torn_fraction must not exceed 1")


@dataclass(slots=True)
class DriveCounters:
    """What the drive saw and did; printed as the exit summary."""

    commands: int = 0
    safes: int = 0
    pings: int = 0
    unexpected: int = 0  # REPORT frames received: an edge never sends them
    reports: int = 0  # sent intact
    corrupted: int = 0  # sent with a bad CRC
    torn: int = 0  # sent cut short
    muted_bytes: int = 0  # received while stalled and ignored
    timeouts: int = 0  # the command watchdog moved the gear to the safe angle
    tx_dropped: int = 0  # bytes the pty would not take (client not reading)
    unplugs: int = 0


class FakeDriveCore:
    """Drive firmware, sans-I/O: bytes and ``now`` in, bytes out; the plant runs on ``now``.

    The drive powers up holding ``safe_angle`` (status SAFE). A COMMAND sets the
    gear set-point; SAFE returns to ``safe_angle`` until the next COMMAND; if no
    COMMAND arrives for ``command_timeout`` s while following commands, the
    watchdog returns to ``safe_angle`` and latches CMD_TIMEOUT. Each frame is
    answered with a REPORT of the sensor and gear at its arrival, its status
    taken after the frame was applied.

    During a stall the firmware is frozen: input is ignored, nothing is sent,
    the watchdog does not run, the servo holds its last set-point and the ball
    keeps rolling.

    Parameters
    ----------
    plant
        The simulated ball-beam; the core owns its time from here on.
    now
        Monotonic time of power-up.
    safe_angle
        Gear angle of the safe position (rad), within the servo's limit.
    command_timeout
        Watchdog period (s); 0 disables it.
    step_period
        Longest plant integration step between wake-ups (s); the plant is also
        integrated exactly to each frame's arrival.
    baud
        Line rate to emulate (8N1): a REPORT leaves when the request and the
        report would have crossed a real line at this rate; 0 answers at once.
    faults
        Report corruption fractions; changeable later through :attr:`faults`.
    rng
        Randomness of the fault injection.
    on_applied
        Called with every COMMAND and SAFE applied.

    Raises
    ------
    ValueError
        A parameter out of range.
    """

    def __init__(
        self,
        plant: BallBeam,
        now: float,
        *,
        safe_angle: float = 0.0,
        command_timeout: float = 0.5,
        step_period: float = 0.005,
        baud: int = 115200,
        faults: Faults | None = None,
        rng: random.Random | None = None,
        on_applied: Callable[[AppliedCommand], None] | None = None,
    ) -> None:
        limit = plant.params.servo_angle_limit
        if not abs(safe_angle) <= limit:
            raise ValueError(f"safe angle {safe_angle!r} outside the servo's ±{limit:g} rad")
        if not (command_timeout >= 0 and math.isfinite(command_timeout)):
            raise ValueError(f"command timeout must be >= 0 s, got {command_timeout!r}")
        if not 1e-4 <= step_period <= 0.1:
            raise ValueError(f"step period must be in [0.0001, 0.1] s, got {step_period!r}")
        if baud < 0:
            raise ValueError(f"baud must be >= 0, got {baud!r}")
        self.plant = plant
        self.start = now
        self.safe_angle = safe_angle
        self.command_timeout = command_timeout
        self.step_period = step_period
        self._byte_time = _BITS_PER_BYTE / baud if baud else 0.0
        self.faults = faults if faults is not None else Faults()
        self._rng = rng if rng is not None else random.Random()
        self._on_applied = on_applied
        self.counters = DriveCounters()
        self.parser = FrameParser()
        self._t = now  # plant time
        self._setpoint = safe_angle
        self._safe = True
        self._timed_out = False
        self._clamped = False
        self._last_command_at = now
        self._stalled_until = -math.inf
        self._outbox: list[tuple[float, bytes]] = []
        self._line_free_at = -math.inf

    # ----------------------------------------------------------------- events in

    def receive(self, data: bytes, now: float) -> None:
        """Bytes from the line at ``now``; replies become due in :meth:`take_output`."""
        if now < self._stalled_until:
            self.counters.muted_bytes += len(data)
            return
        self.advance(now)
        for frame in self.parser.feed(data):
            match frame:
                case Command(seq=seq, angle_rad=angle):
                    self.counters.commands += 1
                    self._setpoint = angle
                    self._clamped = abs(angle) > self.plant.params.servo_angle_limit
                    self._safe = self._timed_out = False
                    self._last_command_at = now
                    self._log(now, "command", seq, angle)
                case Safe(seq=seq):
                    self.counters.safes += 1
                    self._hold_safe()
                    self._log(now, "safe", seq, self.safe_angle)
                case Ping():
                    self.counters.pings += 1
                case Report():
                    self.counters.unexpected += 1
                    continue
            self._answer(frame.seq, len(encode(frame)), now)

    def advance(self, now: float) -> None:
        """Integrate the plant up to ``now`` and run the watchdog."""
        if self.command_timeout and not self._safe and now >= self._stalled_until:
            # A frozen firmware runs no watchdog; after a stall it fires at once if overdue.
            due = max(self._last_command_at + self.command_timeout, self._stalled_until)
            if now >= due:
                self._integrate(due)
                self.counters.timeouts += 1
                self._hold_safe()
                self._timed_out = True
        self._integrate(now)

    def stall(self, duration: float, now: float) -> None:
        """Freeze the firmware for ``duration`` s from ``now``."""
        self.advance(now)
        self._stalled_until = now + duration
        # Replies still in the UART when the firmware hangs do not come out either.
        self._outbox.clear()

    def line_reset(self) -> None:
        """The cable was re-plugged: half-received frames and unsent replies are gone."""
        self.parser.reset()
        self._outbox.clear()

    # ----------------------------------------------------------------- events out

    def next_deadline(self) -> float:
        """When :meth:`advance` or :meth:`take_output` next has something to do."""
        deadline = self._t + self.step_period
        if self.command_timeout and not self._safe:
            overdue = max(self._last_command_at + self.command_timeout, self._stalled_until)
            deadline = min(deadline, overdue)
        if self._outbox:
            deadline = min(deadline, self._outbox[0][0])
        return deadline

    def take_output(self, now: float) -> bytes:
        """Bytes whose time on the emulated line has come."""
        out = bytearray()
        while self._outbox and self._outbox[0][0] <= now:
            out += self._outbox.pop(0)[1]
        return bytes(out)

    @property
    def status(self) -> Status:
        """Status bits a REPORT sent now would carry."""
        status = Status(0)
        if self.plant.end_stop is not EndStop.NONE:
            status |= Status.END_STOP
        if self._safe:
            status |= Status.SAFE
        if self._timed_out:
            status |= Status.CMD_TIMEOUT
        if self._clamped:
            status |= Status.CLAMPED
        return status

    # ----------------------------------------------------------------- internals

    def _integrate(self, to: float) -> None:
        while self._t < to:
            step_end = min(self._t + self.step_period, to)
            self.plant.step((self._setpoint,), step_end - self._t)
            self._t = step_end

    def _hold_safe(self) -> None:
        self._setpoint = self.safe_angle
        self._safe = True
        self._clamped = False

    def _log(self, now: float, kind: str, seq: int, angle: float) -> None:
        if self._on_applied is not None:
            self._on_applied(AppliedCommand(now - self.start, kind, seq, round(angle * 1e6)))

    def _answer(self, seq: int, request_len: int, now: float) -> None:
        # A sensor has a range: clamp to what the protocol can carry rather than fail.
        position_limit = POSITION_LIMIT_UM / 1e6
        position = min(max(self.plant.output()[0], -position_limit), position_limit)
        data = encode(Report(seq, position, self.plant.gear_angle, self.status))
        draw = self._rng.random()
        if draw < self.faults.bad_crc_fraction:
            self.counters.corrupted += 1
            crc = int.from_bytes(data[-2:], "little") ^ self._rng.randrange(1, 1 << 16)
            data = data[:-2] + crc.to_bytes(2, "little")
        elif draw < self.faults.bad_crc_fraction + self.faults.torn_fraction:
            # Cut after the header at the earliest, so the receiver knows a frame began.
            self.counters.torn += 1
            data = data[: self._rng.randrange(HEADER_LEN, len(data))]
        else:
            self.counters.reports += 1
        # The request crossed the line before the drive saw it; the report then
        # waits for the line to be free and takes its own time on it.
        leaves = max(now + request_len * self._byte_time, self._line_free_at)
        self._line_free_at = leaves + len(data) * self._byte_time
        self._outbox.append((self._line_free_at, data))


class PtyRunner:
    """The select loop: a pty for the line, stdin for control, timers for the core.

    Parameters
    ----------
    core
        The drive firmware.
    link
        Stable symlink to re-point at each new pty; required for a client to
        find the drive again after an unplug.
    out
        Where the device path, acknowledgements and replug lines go.
    clock
        Monotonic clock (s), the same one ``core`` was started on.
    """

    def __init__(
        self,
        core: FakeDriveCore,
        link: Path | None,
        out: TextIO,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.core = core
        self.link = link
        self._out = out
        self._clock = clock
        self._master = -1
        self._slave = -1
        self._pty_path = ""
        self._replug_at = math.inf
        self._schedule: list[tuple[float, str, float]] = []
        self._control: int | None = None
        self._control_buf = b""
        self.stopped = False

    @property
    def plugged(self) -> bool:
        """Whether a pty is open."""
        return self._master >= 0

    def plug(self) -> str:
        """Open a fresh pty (and point the link at it); returns the path a client opens."""
        master, slave = os.openpty()
        try:
            # Raw before anyone can open it: no echo of our reports back to us, no line
            # editing. We keep the slave open too, so reading the master never fails
            # with EIO while no client has the port open.
            tty.setraw(slave)
            os.set_blocking(master, False)
            pty_path = os.ttyname(slave)
            if self.link is not None:
                temporary = self.link.with_name(f".{self.link.name}.{os.getpid()}")
                with contextlib.suppress(FileNotFoundError):
                    temporary.unlink()
                temporary.symlink_to(pty_path)
                # Atomic: a client opening the link finds the old pty or the new one.
                temporary.replace(self.link)
        except OSError:
            os.close(master)
            os.close(slave)
            raise
        self._master, self._slave, self._pty_path = master, slave, pty_path
        return pty_path if self.link is None else str(self.link)

    def unplug(self, duration: float, now: float) -> None:
        """Pull the cable now and put it back after ``duration`` s."""
        assert self.plugged, "unplug while unplugged"
        self.core.counters.unplugs += 1
        self._release()
        self._replug_at = now + duration

    def schedule(self, at: float, action: str, duration: float) -> None:
        """Run ``action`` ("stall" or "unplug") for ``duration`` s at ``at``."""
        assert action in ("stall", "unplug"), action
        self._schedule.append((at, action, duration))
        self._schedule.sort()

    def watch_control(self, fd: int) -> None:
        """Read control lines from ``fd`` (stdin) until it closes."""
        self._control = fd

    def stop(self) -> None:
        """Make :meth:`run` return at its next wake-up."""
        self.stopped = True

    def run(self, until: float = math.inf) -> None:
        """Serve the line until ``until`` (monotonic), :meth:`stop`, or ``quit`` on stdin."""
        core = self.core
        while not self.stopped:
            now = self._clock()
            if now >= until:
                break
            self._timers(now)
            core.advance(now)
            self._send(core.take_output(now))
            wake = min(until, core.next_deadline(), self._replug_at)
            if self._schedule:
                wake = min(wake, self._schedule[0][0])
            fds = [fd for fd in (self._master, self._control) if fd is not None and fd >= 0]
            ready, _, _ = select.select(fds, [], [], max(0.0, wake - self._clock()))
            now = self._clock()
            if self._master in ready:
                self._read_line(now)
            if self._control is not None and self._control in ready:
                self._read_control(now)

    def close(self) -> None:
        """Release the pty and remove the link."""
        self._release()

    # ----------------------------------------------------------------- internals

    def _timers(self, now: float) -> None:
        if now >= self._replug_at:
            try:
                self.plug()
            except OSError as exc:
                # Out of ptys, or the link's directory vanished: try again shortly.
                self._replug_at = now + 0.1
                self._say(f"error replug failed: {exc}")
            else:
                self._replug_at = math.inf
                self.core.line_reset()
                self._say(f"replugged {self._pty_path}")
        while self._schedule and self._schedule[0][0] <= now:
            _, action, duration = self._schedule.pop(0)
            self._act(action, duration, now)

    def _act(self, action: str, duration: float, now: float) -> None:
        if action == "stall":
            self.core.stall(duration, now)
            self._say(f"stalled {duration:g}")
        elif self.plugged:
            self.unplug(duration, now)
            self._say(f"unplugged {duration:g}")

    def _read_line(self, now: float) -> None:
        try:
            data = os.read(self._master, _READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            # EIO: no client has the pty open; we hold the slave open, so only a race
            # with our own unplug gets here. Nothing was received.
            return
        self.core.receive(data, now)
        self._send(self.core.take_output(now))

    def _send(self, data: bytes) -> None:
        if not data:
            return
        if not self.plugged:
            self.core.counters.tx_dropped += len(data)
            return
        try:
            written = os.write(self._master, data)
        except (BlockingIOError, InterruptedError):
            written = 0
        except OSError:
            written = 0
        # Like a UART with nobody listening: what does not fit is lost.
        self.core.counters.tx_dropped += len(data) - written

    def _read_control(self, now: float) -> None:
        assert self._control is not None
        chunk = os.read(self._control, _READ_CHUNK)
        if not chunk:
            self._control = None
            return
        self._control_buf += chunk
        *lines, self._control_buf = self._control_buf.split(b"\n")
        for raw in lines:
            self._say(self._command(raw.decode("utf-8", "replace").split(), now))

    def _command(self, words: list[str], now: float) -> str:
        if words == ["quit"]:
            self.stop()
            return "ok quit"
        if len(words) != 2:
            return f"error expected '<word> <number>' or 'quit', got {' '.join(words)!r}"
        word, arg = words
        try:
            value = float(arg)
            if word == "bad-crc":
                self.core.faults = dataclasses.replace(self.core.faults, bad_crc_fraction=value)
            elif word == "torn":
                self.core.faults = dataclasses.replace(self.core.faults, torn_fraction=value)
            elif word in ("stall", "unplug"):
                if not (value >= 0 and math.isfinite(value)):
                    raise ValueError(f"duration must be >= 0 s, got {arg}")
                self._act(word, value, now)
            else:
                return f"error unknown control word {word!r}"
        except ValueError as exc:
            return f"error {exc}"
        return f"ok {word}"

    def _say(self, line: str) -> None:
        # The reader may have gone away; the drive keeps serving the line regardless.
        with contextlib.suppress(OSError):
            print(line, file=self._out, flush=True)

    def _release(self) -> None:
        if not self.plugged:
            return
        if self.link is not None and self.link.is_symlink():
            with contextlib.suppress(OSError):
                if os.readlink(self.link) == self._pty_path:
                    self.link.unlink()
        os.close(self._master)
        os.close(self._slave)
        self._master = self._slave = -1


# --------------------------------------------------------------------------- CLI


def _fraction(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return value


def _seconds(text: str) -> float:
    value = float(text)
    if not (value >= 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a number of seconds >= 0, got {text}")
    return value


def _at_for(text: str) -> tuple[float, float]:
    try:
        at, _, duration = text.partition(":")
        pair = (float(at), float(duration))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected AT:FOR in seconds, got {text!r}") from None
    if not all(v >= 0 and math.isfinite(v) for v in pair):
        raise argparse.ArgumentTypeError(f"AT and FOR must be >= 0, got {text!r}")
    return pair


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dpccs-fake-drive",
        description="Ball-beam servo drive on a pseudo-terminal, speaking docs/drive-protocol.md. "
        "Prints the path to open, then reads control lines on stdin "
        "(bad-crc F | torn F | stall S | unplug S | quit).",
    )
    p.add_argument("--link", type=Path, help="stable symlink to the pty, re-pointed on replug")
    p.add_argument("--plant-config", type=Path, help="TOML plant file (kind = 'ball_beam')")
    p.add_argument("--duration", type=_seconds, help="exit after this many seconds")
    p.add_argument("--log-commands", type=Path, help="CSV of every COMMAND/SAFE applied")
    p.add_argument("--safe-angle", type=float, default=0.0, help="safe gear angle (rad)")
    p.add_argument(
        "--command-timeout",
        type=_seconds,
        default=0.5,
        help="go to the safe angle after this long without a COMMAND (s, 0 = never)",
    )
    p.add_argument(
        "--step-period", type=float, default=0.005, help="longest plant integration step (s)"
    )
    p.add_argument(
        "--emulate-baud",
        type=int,
        default=115200,
        help="delay each REPORT by the time request and report take on a line this fast "
        "(8N1; 0 = answer at once)",
    )
    p.add_argument(
        "--bad-crc", type=_fraction, default=0.0, help="fraction of REPORTs with bad CRC"
    )
    p.add_argument("--torn", type=_fraction, default=0.0, help="fraction of REPORTs cut short")
    p.add_argument(
        "--stall",
        type=_at_for,
        action="append",
        default=[],
        metavar="AT:FOR",
        help="no answers for FOR s from AT s after start (repeatable)",
    )
    p.add_argument(
        "--unplug",
        type=_at_for,
        action="append",
        default=[],
        metavar="AT:FOR",
        help="pull the cable at AT s for FOR s (repeatable; needs --link to be found again)",
    )
    p.add_argument("--seed", type=int, help="seed of the fault injection")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the fake drive; returns the exit status (0 on --duration, quit, SIGTERM, SIGINT)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.link is not None and args.link.exists() and not args.link.is_symlink():
        parser.error(f"--link {args.link} exists and is not a symlink; refusing to replace it")
    try:
        plant = load_plant(args.plant_config) if args.plant_config else BallBeam()
    except (OSError, ValueError) as exc:
        parser.error(str(exc))
    if not isinstance(plant, BallBeam):
        parser.error(
            f"{args.plant_config}: the fake drive simulates a ball-beam (kind = 'ball_beam')"
        )

    log: TextIO | None = None
    if args.log_commands is not None:
        log = args.log_commands.open("w", encoding="utf-8", buffering=1)
        log.write("t_s,kind,seq,angle_urad\n")

    def record(cmd: AppliedCommand) -> None:
        assert log is not None
        log.write(f"{cmd.t:.6f},{cmd.kind},{cmd.seq},{cmd.angle_urad}\n")

    start = time.monotonic()
    try:
        core = FakeDriveCore(
            plant,
            start,
            safe_angle=args.safe_angle,
            command_timeout=args.command_timeout,
            step_period=args.step_period,
            baud=args.emulate_baud,
            faults=Faults(args.bad_crc, args.torn),
            rng=random.Random(args.seed),
            on_applied=record if log is not None else None,
        )
    except ValueError as exc:
        parser.error(str(exc))
    runner = PtyRunner(core, args.link, sys.stdout)
    for at, duration in args.stall:
        runner.schedule(start + at, "stall", duration)
    for at, duration in args.unplug:
        runner.schedule(start + at, "unplug", duration)

    def on_signal(signum: int, frame: _StackFrame | None) -> None:
        runner.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        path = runner.plug()
    except OSError as exc:
        parser.error(f"cannot open a pty or create --link: {exc}")
    try:
        print(path, flush=True)
        runner.watch_control(sys.stdin.fileno())
        runner.run(start + args.duration if args.duration is not None else math.inf)
    finally:
        runner.close()
        if log is not None:
            log.close()
        summary = dataclasses.asdict(core.counters)
        summary["parser"] = dataclasses.asdict(core.parser.stats)
        print(f"summary {json.dumps(summary)}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
