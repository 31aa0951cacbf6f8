"""The edge daemon: one plant's RS232 loop, delay compensation and cloud link on one event loop.

This module is the I/O shell; the decisions are made by sans-I/O parts:
:class:`~edge_daemon.core.EdgeCore` (session, compensator, fallback PID),
:class:`~edge_daemon.sampling.DriveSampler` (the tick's exchange with the
drive) and :class:`~edge_daemon.ticker.TickSchedule` (which tick is due, its
lateness, skipped ticks). The adapters are
:class:`~edge_daemon.timer.PeriodicTimer` (the tick's wake-up),
:class:`~edge_daemon.drive.DriveLink` (the serial port),
:class:`~edge_daemon.uplink.Uplink` (the cloud's UDP socket) and
:class:`~common.notify.Notifier` (sd_notify).

Per tick, all in the timer's callback (``docs/edge.md`` has the whole story)::

    timer ─▶ watchdog ping, reopen the port if due, read what the port holds,
             session timers, PING(2k) ─▶ drive, wait for REPORT(2k) (serial.timeout_s)
    answer ─▶ read the cloud's datagrams ─▶ EdgeCore.tick(k, y)
           ─▶ COMMAND(2k+1, u) ─▶ sample(s) to the cloud

The event loop watches only the timer and the signals: the drive's answer is
awaited inside the tick, and the cloud's datagrams are read at the tick with
the kernel's arrival stamps, so a tick costs two wake-ups, not four.

Signals: SIGTERM and SIGINT stop (the configured safe angle, then SAFE, to the
drive; GOODBYE to the cloud; ``STOPPING=1``; exit 0); SIGUSR1 logs a
``stats {json}`` line; SIGUSR2 blocks the loop for ``diagnostic_stall_s`` when
that is set (a diagnostic, to watch the systemd watchdog fire), and is ignored
otherwise.

Nothing raised inside a callback stops the loop: it is logged and counted in
``loop_errors`` (the stats), so a bug costs a tick, not the plant.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import dataclasses
import gc
import json
import logging
import math
import signal
import time
from collections.abc import Callable
from pathlib import Path

from common.compensator import Compensator
from common.config import ConfigError, EdgeConfig, changed_keys
from common.epoch import EpochFileError, advance_epoch_file
from common.errors import DpccsError
from common.guard import SafetyGuard
from common.notify import Notifier
from common.pid import Pid
from common.protocol import Mode, NetTuple, RejectReason, Source
from common.session import Bound, EdgeSession, Rejected
from edge_daemon.core import EdgeCore, TickResult
from edge_daemon.drive import DriveLink, LinkChange, LinkState, SerialConfig
from edge_daemon.drive_protocol import Frame, Report, Status
from edge_daemon.eventloop import resolve
from edge_daemon.sampling import DriveSampler, Histogram, ReadingKind
from edge_daemon.ticker import Tick, TickSchedule
from edge_daemon.timer import PeriodicTimer
from edge_daemon.uplink import Uplink, UplinkError

_log = logging.getLogger("dpccs.edge")
#: Stats lines go out whatever the log level (they are asked for: SIGUSR1, exit).
stats_log = logging.getLogger("dpccs.edge.stats")

#: HELLO's software field (at most 16 bytes).
SOFTWARE = "dpccs-edge"
#: STATUS= lines at most this often.
STATUS_INTERVAL_S = 1.0
#: At stop, how long to wait for the drive to confirm the SAFE.
SAFE_CONFIRM_S = 0.25
#: Warn once if the drive has not answered this long after start.
DRIVE_SILENT_WARNING_S = 5.0
#: Mode-switch log lines per minute; the rest are counted (samples carry every switch).
SWITCH_LOG_PER_MINUTE = 20
#: Drive status bits worth a log line when they change (SAFE comes and goes by design).
_END_STOP = int(Status.END_STOP)
_NOTABLE_STATUS = (
    Status.END_STOP,
    Status.SERVO_FAULT,
    Status.STALLED,
    Status.CMD_TIMEOUT,
    Status.CLAMPED,
)


#: Tables of the configuration that SIGHUP applies live; other changes need a restart.
LIVE_TABLES = frozenset({"fallback"})


class StartupError(DpccsError):
    """The daemon cannot start; the message is one line naming what and why."""


def counter_epoch(path: Path | None, wall_s: float) -> int:
    """The uplink counter epoch of this run (high 32 bits of every counter).

    Without ``path``: the wall clock at start, in whole seconds. With ``path``
    (``session.counter_file``): ``max(stored + 1, wall clock)``, written through
    before the first packet (:func:`common.epoch.advance_epoch_file`), so it
    grows across restarts even on a board whose clock starts at 1970 after
    every power cut.

    Raises
    ------
    StartupError
        The file cannot be read or written, or holds something else than an
        epoch; the message names the file and the key.
    """
    try:
        return advance_epoch_file(path, wall_s, "session.counter_file")
    except EpochFileError as exc:
        raise StartupError(str(exc)) from None


def build_core(config: EdgeConfig, cloud: NetTuple, internal: NetTuple, epoch: int) -> EdgeCore:
    """The plant's :class:`EdgeCore` as the configuration describes it."""
    limits = config.actuator.limits()
    session = EdgeSession(
        node_id=config.node_id,
        key_id=config.key_id,
        key=config.key_file.secret,
        cloud=cloud,
        internal=internal,
        sample_period_us=config.sample_period_ns // 1000,
        counter_epoch=epoch,
        software=SOFTWARE,
        policy=config.compensator.policy.code,
        hello_interval_s=config.session.hello_interval_s,
        retry_s=config.session.hello_retry_s,
        retry_max_s=config.session.hello_retry_max_s,
    )
    compensator = Compensator(
        config.sample_period_ns, limits, config.compensator.policy, config.silence_limit_ns
    )
    guard = config.guard.params()
    return EdgeCore(
        session=session,
        compensator=compensator,
        fallback=Pid(config.fallback.params(limits)),
        reference=config.fallback.reference_m,
        sample_period_ns=config.sample_period_ns,
        guard=None if guard is None else SafetyGuard(guard, limits, config.sample_period_s),
    )


class EdgeDaemon:
    """One plant's daemon: call :meth:`run` on an event loop.

    Parameters
    ----------
    config
        The loaded configuration.
    notifier
        The service manager's socket; from the environment by default.
    diagnostic_stall_s
        If > 0, SIGUSR2 blocks the loop this long (a diagnostic: the watchdog
        pings stop, so systemd restarts the service).
    reload_config
        Loads the configuration file again, for SIGHUP (:meth:`reload`); ``None``:
        SIGHUP only logs that there is nothing to reload.
    """

    def __init__(
        self,
        config: EdgeConfig,
        *,
        notifier: Notifier | None = None,
        diagnostic_stall_s: float = 0.0,
        reload_config: Callable[[], EdgeConfig] | None = None,
    ) -> None:
        self._config = config
        self._reload_config = reload_config
        self._notifier = notifier if notifier is not None else Notifier()
        self._stall_s = diagnostic_stall_s
        self._period_s = config.sample_period_ns / 1e9
        self._limits = config.actuator.limits()
        self._sampler = DriveSampler()
        self._jitter = Histogram()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._core: EdgeCore | None = None
        self._link: DriveLink | None = None
        self._uplink: Uplink | None = None
        self._schedule: TickSchedule | None = None
        self._timer: PeriodicTimer | None = None
        self._stop: asyncio.Future[str] | None = None
        self._stop_at: float | None = None
        self._answered = False  # the open tick's request has its REPORT
        self._last_core_ns = 0  # the newest time given to the core: its clock never goes back
        self._started_at = 0.0
        self._last_k = -1
        self._ticks = 0
        self._ticks_disconnected = 0
        self._ready = False
        self._warned_silent_drive = False
        self._last_ping = -math.inf
        self._pings = 0
        self._last_status = -math.inf
        self._drive_status = 0  # bits of the last REPORT, as int (IntFlag arithmetic is slow)
        self._end_stop_reports = 0
        self._unexpected_frames = 0
        self._mapped: NetTuple | None = None
        self._udp_error_logged = False
        self._switch_log_window = -math.inf
        self._switch_logs = 0
        self._switches_unlogged = 0
        self._loop_errors = 0
        self._safe_seq: int | None = None
        self._safe_confirmed = False
        self._shutdown_s: float | None = None

    # ------------------------------------------------------------------ life cycle

    async def run(self) -> int:
        """Start, control until SIGTERM/SIGINT, stop safely; returns the exit status (0).

        Raises
        ------
        StartupError
            The socket, the counter file or the timer could not be set up.
        """
        loop = asyncio.get_running_loop()
        self._loop = loop
        loop.set_exception_handler(self._on_loop_exception)
        self._stop = loop.create_future()
        try:
            self._start(loop)
            reason = await self._stop
            self._shutdown(reason)
        finally:
            self._release()
        return 0

    def _start(self, loop: asyncio.AbstractEventLoop) -> None:
        config = self._config
        try:
            self._uplink = uplink = Uplink(
                NetTuple(config.local.host, config.local.port), config.cloud.host, config.cloud.port
            )
        except UplinkError as exc:
            raise StartupError(str(exc)) from None
        cloud, internal = uplink.cloud, uplink.local
        if not uplink.stamped:
            _log.warning(
                "the kernel does not stamp received datagrams: delays are measured at the tick"
            )
        epoch = counter_epoch(config.session.counter_file, time.time())
        self._core = core = build_core(config, cloud, internal, epoch)
        serial_cfg = config.serial
        self._link = DriveLink(
            SerialConfig(
                port=serial_cfg.port,
                baudrate=serial_cfg.baudrate,
                bytesize=serial_cfg.bytesize,
                parity=serial_cfg.parity,
                stopbits=serial_cfg.stopbits,
                rtscts=serial_cfg.rtscts,
                xonxoff=serial_cfg.xonxoff,
                exclusive=serial_cfg.exclusive,
            ),
            self._on_frame,
            self._on_link_change,
        )
        self._last_core_ns = time.monotonic_ns()
        self._send_udp(core.start(self._last_core_ns))
        # The first tick one period from now: the port opens at that tick.
        start_ns = time.monotonic_ns() + config.sample_period_ns
        self._started_at = start_ns / 1e9
        self._schedule = TickSchedule(self._period_s, self._started_at)
        try:
            self._timer = PeriodicTimer(loop, start_ns, config.sample_period_ns, self._on_timer)
        except OSError as exc:
            raise StartupError(f"cannot create the tick timer: {exc}") from None
        for signum in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(signum, self.request_stop, signal.Signals(signum).name)
        loop.add_signal_handler(signal.SIGUSR1, self._dump_stats)
        loop.add_signal_handler(signal.SIGUSR2, self._diagnostic_stall)
        loop.add_signal_handler(signal.SIGHUP, self.reload)
        _log.info(
            "started: node %d, cloud %s:%d (%s) from %s, drive %s, Ts %g ms, policy %s, "
            "counter epoch %d, %s loop",
            config.node_id,
            config.cloud.host,
            config.cloud.port,
            cloud.host,
            internal,
            serial_cfg.port,
            self._period_s * 1e3,
            config.compensator.policy.value,
            epoch,
            _loop_name(loop),
        )
        self._notifier.status(f"starting: HELLO sent, waiting for the drive on {serial_cfg.port}")
        _settle_memory()

    def reload(self) -> None:
        """SIGHUP: read the configuration file again and apply what can change live.

        Live: the :data:`LIVE_TABLES` (the fallback PID's gains and reference: a
        new PID takes over the old one's integral). Any other key that changed is
        named in one log line and waits for a restart; a file that does not load
        is reported and the running configuration kept.
        """
        if self._reload_config is None:
            _log.warning("reload: no configuration file to read again")
            return
        try:
            new = self._reload_config()
        except ConfigError as exc:
            _log.error("reload: %s; keeping the running configuration", exc)
            return
        changed = changed_keys(self._config, new)
        live = [k for k in changed if k.partition(".")[0] in LIVE_TABLES]
        fixed = [k for k in changed if k not in live]
        core = self._core
        if live and core is not None:
            pid = Pid(new.fallback.params(self._limits))
            pid.reset_to(core.fallback.integral)
            core.fallback = pid
            core.reference = new.fallback.reference_m
            self._config = dataclasses.replace(self._config, fallback=new.fallback)
        if fixed:
            _log.warning("reload: not applied, restart to change: %s", ", ".join(fixed))
        _log.info("reload: applied %s", ", ".join(live) or "nothing (no live key changed)")

    def request_stop(self, reason: str = "stop requested") -> None:
        """Begin the safe stop (SIGTERM, SIGINT); a second request is ignored."""
        if self._stop is not None and not self._stop.done():
            self._stop_at = time.monotonic()
            self._stop.set_result(reason)

    def _shutdown(self, reason: str) -> None:
        began = self._stop_at if self._stop_at is not None else time.monotonic()
        _log.info("%s: commanding the safe angle, saying goodbye", reason)
        # No tick may follow the SAFE with a COMMAND.
        if self._timer is not None:
            self._timer.close()
            self._timer = None
        link = self._link
        if link is not None:
            # The configured safe angle at once, then SAFE: the drive holds its safe
            # position (the same angle on a rig set up right) with no command watchdog
            # to wait for.
            after = self._last_k + 1
            self._send_frame(self._sampler.command(after, self._limits.safe))
            frame = self._sampler.safe(after + 1)
            if self._send_frame(frame):
                self._safe_seq = frame.seq
        if self._core is not None:
            self._send_udp([self._core.goodbye()])
        self._notifier.stopping(f"stopping ({reason}): safe angle commanded, goodbye sent")
        if link is not None and self._safe_seq is not None:
            # Nothing else is left to do: the loop may wait here for the drive's answer.
            link.wait_for(lambda: self._safe_confirmed, time.monotonic() + SAFE_CONFIRM_S)
        if self._safe_confirmed:
            _log.info("drive confirmed the safe angle")
        else:
            _log.warning("drive did not confirm the SAFE; its own command watchdog levels the beam")
        self._shutdown_s = time.monotonic() - began
        stats = self.stats()
        stats["safe_confirmed"] = self._safe_confirmed
        stats_log.info("stats %s", json.dumps(stats, sort_keys=True))

    def _release(self) -> None:
        if self._timer is not None:
            self._timer.close()
            self._timer = None
        if self._link is not None:
            self._link.close()
        if self._uplink is not None:
            self._uplink.close()
            self._uplink = None
        self._notifier.close()

    # ------------------------------------------------------------------ the tick

    def _on_timer(self) -> None:
        try:
            schedule, link = self._schedule, self._link
            assert schedule is not None and link is not None
            # The kernel says a deadline passed; a float rounding must not make it "not yet".
            now = max(time.monotonic(), schedule.next_deadline)
            tick = schedule.wake(now)
            if tick is None:
                return
            self._ticks += 1
            self._last_k = tick.k
            self._jitter.add(tick.lateness)
            self._watchdog(now)
            if link.poll(now) is LinkState.DISCONNECTED:
                self._ticks_disconnected += 1
            else:
                link.wait(0)  # what came since the last tick: the COMMAND's REPORT, late answers
            self._poll_session(time.monotonic_ns())
            self._answered = False
            if self._send_frame(self._sampler.request(tick.k)):
                # The loop has nothing else to do meanwhile: the tick waits for the answer.
                link.wait_for(lambda: self._answered, now + self._config.serial.timeout_s)
            self._finish(tick)
            self._status(now)
        except Exception:
            self._internal_error("tick")

    def _finish(self, tick: Tick) -> None:
        """Close the tick: decide u(k) on its measurement and send it out."""
        core = self._core
        assert core is not None
        reading = self._sampler.close()
        self._receive_uplink()
        if reading.kind is ReadingKind.HOLD:
            if reading.entered_hold:
                _log.warning(
                    "drive: no answer for %d ticks: SAFE commanded, samples paused",
                    reading.misses,
                )
                self._send_frame(self._sampler.safe(tick.k))
            elif (
                not self._ready
                and not self._warned_silent_drive
                and time.monotonic() - self._started_at > DRIVE_SILENT_WARNING_S
            ):
                self._warned_silent_drive = True
                _log.warning(
                    "drive: no answer on %s yet (port %s)",
                    self._config.serial.port,
                    "open" if self._link_connected() else "closed",
                )
            return
        report = reading.report
        assert report is not None
        if reading.left_hold:
            # Take over from what the gear actually does, derivative restarted on the new y:
            # the first command after a hold continues from there.
            core.fallback.track(
                self._limits.clamp(report.angle_rad), core.reference, report.position_m
            )
            if self._ready:
                _log.info("drive: answering again")
            else:
                self._mark_ready()
        rtt = self._sampler.last_rtt
        self._last_core_ns = now_ns = max(time.monotonic_ns(), self._last_core_ns)
        result = core.tick(
            tick.k,
            report.position_m,
            now_ns,
            jitter_ns=round(tick.lateness * 1e9),
            serial_rtt_ns=None if rtt is None else round(rtt * 1e9),
        )
        self._send_frame(self._sampler.command(tick.k, result.u))
        self._send_udp(result.datagrams)
        if result.switch is not None:
            self._log_switch(result)

    def _mark_ready(self) -> None:
        self._ready = True
        assert self._core is not None
        _log.info("ready: the drive answers on %s, HELLO sent", self._config.serial.port)
        self._notifier.ready(self.status_text())

    # ------------------------------------------------------------------ drive

    def _link_connected(self) -> bool:
        return self._link is not None and self._link.state is LinkState.CONNECTED

    def _send_frame(self, frame: Frame) -> bool:
        assert self._link is not None
        if not self._link.send(frame):
            return False
        self._sampler.sent(frame.seq, time.monotonic())
        return True

    def _on_frame(self, frame: Frame, at: float) -> None:
        try:
            if not isinstance(frame, Report):
                self._unexpected_frames += 1
                return
            if self._sampler.report(frame, at):
                self._answered = True
            self._note_status(frame.status)
            if frame.seq == self._safe_seq:
                self._safe_confirmed = True
        except Exception:
            self._internal_error("drive frame")

    def _note_status(self, status: Status) -> None:
        bits = int(status)
        if bits & _END_STOP:
            self._end_stop_reports += 1
        changed = bits ^ self._drive_status
        self._drive_status = bits
        if not changed:
            return
        for bit in _NOTABLE_STATUS:
            if changed & bit:
                if bits & bit:
                    _log.warning("drive reports %s", bit.name)
                else:
                    _log.info("drive: %s cleared", bit.name)

    def _on_link_change(self, change: LinkChange) -> None:
        if change.state is LinkState.CONNECTED:
            _log.info("drive: %s", change.reason)
        else:
            _log.warning("drive: %s; reopening with backoff, commanding nothing", change.reason)

    # ------------------------------------------------------------------ cloud

    def _receive_uplink(self) -> None:
        """Feed the core every datagram that arrived since the last tick, at its arrival time."""
        uplink, core = self._uplink, self._core
        assert uplink is not None and core is not None
        now_ns = time.monotonic_ns()
        datagrams, error = uplink.receive(now_ns, time.time_ns(), self._last_core_ns)
        if error is not None:
            self._on_udp_error(error)
        if not datagrams:
            return
        self._udp_error_logged = False
        cloud = uplink.cloud  # connected: whatever arrives is the cloud's
        for datagram in datagrams:
            self._last_core_ns = max(datagram.arrival_ns, self._last_core_ns)
            for event in core.receive(datagram.data, cloud, self._last_core_ns):
                if isinstance(event, Bound):
                    if event.mapped != self._mapped:
                        self._mapped = event.mapped
                        nat = " (behind a NAT)" if event.nat_detected else ""
                        _log.info("bound: the cloud sees us at %s%s", event.mapped, nat)
                elif isinstance(event, Rejected):
                    self._mapped = None
                    if event.reason is RejectReason.POLICY_MISMATCH:
                        # Not a network matter: only a configuration change ends it.
                        _log.error(
                            "cloud rejected us: POLICY_MISMATCH: the pool runs this node "
                            'delay-aware, which needs [compensator] policy = "aligned" here '
                            "(ours: %s); the local PID keeps the plant, HELLO retries go on",
                            core.compensator.policy.value,
                        )
                    else:
                        _log.warning("cloud rejected us: %s", event.reason.name)

    def _on_udp_error(self, exc: OSError) -> None:
        if not self._udp_error_logged:
            self._udp_error_logged = True
            _log.warning("cloud socket: %s (logged once until the cloud answers)", exc)

    def _send_udp(self, datagrams: list[bytes]) -> None:
        assert self._uplink is not None
        error = self._uplink.send(datagrams)
        if error is not None:
            self._on_udp_error(error)

    def _poll_session(self, now_ns: int) -> None:
        core = self._core
        assert core is not None
        due = core.next_timer_ns()
        if due is not None and now_ns >= due:
            self._send_udp(core.poll(now_ns))

    # ------------------------------------------------------------------ reporting

    def _watchdog(self, now: float) -> None:
        interval = self._notifier.watchdog_interval_s
        # A quarter of WATCHDOG_USEC: two pings may be lost before systemd gives up.
        if interval is not None and now - self._last_ping >= interval / 4:
            self._last_ping = now
            self._pings += 1
            self._notifier.watchdog()

    def _status(self, now: float) -> None:
        if self._ready and now - self._last_status >= STATUS_INTERVAL_S:
            self._last_status = now
            self._notifier.status(self.status_text())

    def status_text(self) -> str:
        """The STATUS= line: who controls the plant, the cloud link, the drive."""
        assert self._core is not None
        if not self._link_connected():
            drive = "drive disconnected, reconnecting"
        elif self._sampler.holding:
            drive = f"drive silent {self._sampler.misses} ticks, holding safe"
        else:
            rtt = self._sampler.last_rtt
            drive = "drive ok" + ("" if rtt is None else f", rtt {rtt * 1e3:.1f} ms")
        return f"{self._core.status_line()}; {drive}"

    def _log_switch(self, result: TickResult) -> None:
        switch = result.switch
        assert switch is not None
        now = time.monotonic()
        if now - self._switch_log_window >= 60.0:
            self._switch_log_window, self._switch_logs = now, 0
        if self._switch_logs >= SWITCH_LOG_PER_MINUTE:
            self._switches_unlogged += 1
            return
        self._switch_logs += 1
        why = ""
        if switch.new is Mode.GUARD:
            why = " (safety guard: the ball could not be stopped before an end)"
        elif switch.new is Mode.FALLBACK:
            source = result.choice.source
            why = " (sequence exhausted)" if source is Source.EXHAUSTED else " (cloud silent)"
            if switch.old is Mode.HOLD:
                why = " (waiting for the cloud)"
        unlogged = f" [{self._switches_unlogged} switches not logged]"
        _log.info(
            "control: %s -> %s at k=%d%s%s",
            switch.old.name,
            switch.new.name,
            switch.k,
            why,
            unlogged if self._switches_unlogged else "",
        )
        self._switches_unlogged = 0

    def stats(self) -> dict[str, object]:
        """Every counter of the run, as one JSON-ready dict (``docs/edge.md`` lists the keys)."""
        now = time.monotonic()
        schedule = self._schedule
        out: dict[str, object] = {
            "loop": _loop_name(self._loop),
            "period_s": self._period_s,
            "elapsed_s": round(now - self._started_at, 6) if schedule is not None else 0.0,
            "ticks": self._ticks,
            "skipped": schedule.skipped if schedule is not None else 0,
            "last_k": self._last_k,
            "ticks_disconnected": self._ticks_disconnected,
            "jitter": self._jitter.summary_us(),
            "serial_rtt": self._sampler.rtt.summary_us(),
            "measurements": {
                **dataclasses.asdict(self._sampler.counters),
                "answers_lost": self._sampler.roundtrip.lost,
                "answers_unmatched": self._sampler.roundtrip.unmatched,
            },
            "udp": dataclasses.asdict(self._uplink.counters) if self._uplink is not None else {},
            "watchdog_pings": self._pings,
            "notify_failures": self._notifier.failures,
            "ready": self._ready,
            "loop_errors": self._loop_errors,
            "shutdown_s": self._shutdown_s,
        }
        if self._link is not None:
            out["drive"] = {
                "state": self._link.state.value,
                **dataclasses.asdict(self._link.stats),
                "parser": dataclasses.asdict(self._link.parser_stats),
                "end_stop_reports": self._end_stop_reports,
                "unexpected_frames": self._unexpected_frames,
            }
        if self._core is not None:
            counters = self._core.counters
            out["edge"] = {
                "mode": self._core.mode.name,
                "bound": self._core.session.bound,
                "ticks": counters.ticks,
                "samples_sent": counters.samples_sent,
                "controls_accepted": counters.controls_accepted,
                "controls_ignored": counters.controls_ignored,
                "fallback_entries": counters.fallback_entries,
                "fallback_ticks": counters.fallback_ticks,
                "guard_entries": counters.guard_entries,
                "guard_ticks": counters.guard_ticks,
                "rejects": counters.rejects,
                "drops": {r.value: n for r, n in counters.drops.items() if n},
            }
            out["compensator"] = dataclasses.asdict(self._core.compensator.counters)
        return out

    def _dump_stats(self) -> None:
        try:
            stats_log.info("stats %s", json.dumps(self.stats(), sort_keys=True))
        except Exception:
            self._internal_error("stats")

    def _diagnostic_stall(self) -> None:
        if self._stall_s <= 0:
            _log.info("SIGUSR2 ignored (no --diagnostic-stall)")
            return
        _log.warning("diagnostic stall: blocking the loop for %g s (SIGUSR2)", self._stall_s)
        self._notifier.status(f"diagnostic stall: loop blocked for {self._stall_s:g} s")
        time.sleep(self._stall_s)  # the point: nothing runs, no watchdog ping

    # ------------------------------------------------------------------ plumbing

    def _internal_error(self, where: str) -> None:
        """Called from ``except Exception`` in every callback: a bug costs a tick, not the plant."""
        self._loop_errors += 1
        # Logged in full at first, then rarely: the loop keeps its period either way.
        if self._loop_errors <= 5 or self._loop_errors % 1000 == 0:
            _log.exception("internal error in %s (#%d); loop goes on", where, self._loop_errors)

    def _on_loop_exception(
        self, loop: asyncio.AbstractEventLoop, context: dict[str, object]
    ) -> None:
        self._loop_errors += 1
        _log.error("event loop: %s", context.get("message", context))


def _settle_memory() -> None:
    """Once started: keep the start-up objects out of the collector's way, return freed heap."""
    gc.collect()
    gc.freeze()  # full collections no longer walk every object the imports created
    with contextlib.suppress(OSError, AttributeError):  # malloc_trim is glibc's
        ctypes.CDLL(None).malloc_trim(0)


def _loop_name(loop: asyncio.AbstractEventLoop | None) -> str:
    if loop is None:
        return "none"
    return "uvloop" if type(loop).__module__.startswith("uvloop") else "asyncio"


def run(
    config: EdgeConfig,
    *,
    event_loop: str = "auto",
    diagnostic_stall_s: float = 0.0,
    reload_config: Callable[[], EdgeConfig] | None = None,
) -> int:
    """Run the daemon on the chosen event loop until it stops; the exit status.

    ``event_loop`` is one of :data:`~edge_daemon.eventloop.EVENT_LOOPS`; ``auto``
    takes uvloop when it is installed, else asyncio's own loop (less memory, see
    :mod:`edge_daemon.eventloop`).

    Raises
    ------
    StartupError
        As :meth:`EdgeDaemon.run`, or ``uvloop`` asked for and not installed.
    """
    factory: Callable[[], asyncio.AbstractEventLoop] | None = None
    if resolve(event_loop) == "uvloop":
        try:
            import uvloop
        except ImportError:
            raise StartupError("uvloop is not installed (pip install uvloop)") from None
        factory = uvloop.new_event_loop
    daemon = EdgeDaemon(config, diagnostic_stall_s=diagnostic_stall_s, reload_config=reload_config)
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(daemon.run())
