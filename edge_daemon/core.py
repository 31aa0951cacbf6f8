"""The edge's control logic for one plant, sans-I/O.

:class:`EdgeCore` composes the pieces from :mod:`common`: the
:class:`~common.session.EdgeSession` (bind, renewal, authentication), the
:class:`~common.compensator.Compensator` (which element of the newest control
sequence to apply) and the local fallback :class:`~common.pid.Pid`. It owns no
socket, port or clock: the daemon (serial port + UDP) and the fake edge nodes
(simulated plant + UDP) both drive it, so they behave identically.

Per tick ``k`` (the caller has just read ``y(k)`` from the drive)::

    choice = compensator.choose(k)            # element of the newest sequence
    proposed = choice.u if FRESH/CONTINUED else the fallback PID's next output (clamped)
    verdict = guard.update(k, y, proposed, u(k-1))   # stoppable if proposed is applied now?
    if verdict.engaged:            u = fallback PID   (mode GUARD, whatever the cloud sent)
    elif choice is FRESH/CONTINUED: u = choice.u   (mode of that sequence)
    else:                          u = fallback PID   (mode FALLBACK)
    u = limits.clamp(u)                       # whatever produced it
    Sample(k, now, u, y, edge figures) -> cloud

The :class:`~common.guard.SafetyGuard` (Simplex) has priority over the
compensator: it judges the command about to be applied, and while it is engaged
the cloud's sequences are received and held but not applied, and every SAMPLE
says GUARD, so the cloud knows which of its sequences were overridden.

The fallback PID tracks every applied input, so taking over from the cloud is
bumpless; handing back is immediate (the cloud's DDPC anchors on the inputs it
received). Its reference is the one the newest accepted CONTROL carries (the
operator may have changed the cloud's since the edge started); the configured
one only until the first CONTROL arrives. Times are integer nanoseconds of the
edge's monotonic clock.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from common.compensator import Choice, Compensator, OfferStatus
from common.guard import GuardVerdict, SafetyGuard
from common.pid import Pid
from common.protocol import APPLIED_HISTORY, DropReason, Mode, NetTuple, Sample, Source
from common.session import Bound, CloudGoodbye, ControlReceived, Dropped, EdgeSession, Rejected

_NS = 1_000_000_000
_I32_MAX = 2**31 - 1
_U32_MAX = 2**32 - 1


def _us(ns: int | None, *, signed: bool = True) -> int:
    """Nanoseconds to the wire's microsecond fields, saturating; -1 for unknown."""
    if ns is None:
        return -1
    return min(ns // 1000, _I32_MAX if signed else _U32_MAX)


@dataclass(frozen=True, slots=True)
class ModeSwitch:
    """Control of the plant changed hands at tick ``k``."""

    k: int
    old: Mode
    new: Mode


@dataclass(frozen=True, slots=True)
class TickResult:
    """What the caller must do at this tick."""

    u: float  # command for the drive, clamped
    mode: Mode
    choice: Choice
    datagrams: list[bytes]  # to send to the cloud
    switch: ModeSwitch | None
    guard: GuardVerdict | None = None  # None without a guard


@dataclass(slots=True)
class EdgeCounters:
    """Cumulative figures for STATUS lines and the benchmarks."""

    ticks: int = 0
    samples_sent: int = 0
    controls_accepted: int = 0
    controls_ignored: int = 0
    fallback_entries: int = 0
    fallback_ticks: int = 0
    guard_entries: int = 0  # the guard took the plant from the cloud or the fallback
    guard_ticks: int = 0
    rejects: int = 0
    drops: dict[DropReason, int] = field(default_factory=lambda: dict.fromkeys(DropReason, 0))


class EdgeCore:
    """One plant's edge logic: session, compensator and fallback.

    Parameters
    ----------
    session
        The cloud session (not yet started).
    compensator
        The delay compensator; its limits clamp every command.
    fallback
        Local PID used when the cloud's sequence is exhausted or the cloud is
        silent; its gains are the cloud's bootstrap gains by default.
    reference
        The fallback's reference until the first accepted CONTROL brings the cloud's.
    sample_period_ns
        Ts.
    guard
        The Simplex safety guard; ``None`` runs without one (tests of the
        compensator alone).
    """

    def __init__(
        self,
        *,
        session: EdgeSession,
        compensator: Compensator,
        fallback: Pid,
        reference: float,
        sample_period_ns: int,
        guard: SafetyGuard | None = None,
    ) -> None:
        self.session = session
        self.guard = guard
        self.compensator = compensator
        self.fallback = fallback
        self.reference = reference
        self._ts_ns = sample_period_ns
        self._dt = sample_period_ns / _NS
        self._mode = Mode.HOLD
        self._u_prev: float | None = None
        self._delay_ns: int | None = None
        self._answered_k = -1
        # u(k-1), u(k-2), ... of consecutive ticks, newest first: every SAMPLE carries them
        # so the cloud fills lost samples with what the plant got.
        self._applied: deque[float] = deque(maxlen=APPLIED_HISTORY)
        self._last_k: int | None = None
        self.counters = EdgeCounters()

    @property
    def mode(self) -> Mode:
        """Who controlled the plant at the last tick."""
        return self._mode

    @property
    def last_delay_ns(self) -> int | None:
        """Total delay of the newest valid control sequence."""
        return self._delay_ns

    def start(self, now_ns: int) -> list[bytes]:
        """Begin the session: the first HELLO."""
        return self.session.start(now_ns / _NS)

    def poll(self, now_ns: int) -> list[bytes]:
        """Datagrams whose session timers are due (HELLO retries and renewals)."""
        return self.session.poll(now_ns / _NS)

    def next_timer_ns(self) -> int | None:
        """When :meth:`poll` next has something to send."""
        due = self.session.next_timer()
        return None if due is None else int(due * _NS)

    def goodbye(self) -> bytes:
        """Close the session (on SIGTERM)."""
        return self.session.goodbye()

    def receive(self, datagram: bytes, source: NetTuple, now_ns: int) -> list[Bound | Rejected]:
        """Feed one datagram from the network; returns the events worth logging."""
        notable: list[Bound | Rejected] = []
        for event in self.session.receive(datagram, source, now_ns / _NS):
            if isinstance(event, ControlReceived):
                offer = self.compensator.offer(event.control, now_ns)
                if offer.delay_ns is not None:
                    self._delay_ns = offer.delay_ns
                    self._answered_k = event.control.k
                if offer.status is OfferStatus.ACCEPTED:
                    self.counters.controls_accepted += 1
                    # The newest sequence's reference: an older one (reordered) is stale.
                    self.reference = event.control.reference
                else:
                    self.counters.controls_ignored += 1
            elif isinstance(event, Dropped):
                self.counters.drops[event.reason] += 1
            elif isinstance(event, Rejected):
                self.counters.rejects += 1
                notable.append(event)
            elif isinstance(event, Bound):
                notable.append(event)
            else:
                assert isinstance(event, CloudGoodbye)
        return notable

    def tick(
        self, k: int, y: float, now_ns: int, *, jitter_ns: int = 0, serial_rtt_ns: int | None = None
    ) -> TickResult:
        """Choose and report the input of tick ``k`` given the measurement ``y(k)``."""
        self.counters.ticks += 1
        choice = self.compensator.choose(k, now_ns, self._u_prev)
        source = choice.source
        from_cloud = source is Source.FRESH or source is Source.CONTINUED
        limits = self.compensator.limits
        verdict = None
        if self.guard is not None:
            proposed = (
                choice.u
                if from_cloud
                else limits.clamp(
                    self.fallback.peek(self.reference, y, self._dt), self._u_prev, self._dt
                )
            )
            verdict = self.guard.update(k, y, proposed, self._u_prev)
        if verdict is not None and verdict.engaged:
            if verdict.entered:
                self.counters.guard_entries += 1
                # Not bumpless on purpose: the integral tracked the input that is running
                # the ball into an end; continuing it brakes too late (docs/edge.md).
                # The derivative filter kept tracking y, so braking starts at once.
                self.fallback.restart_integral()
            self.counters.guard_ticks += 1
            u = limits.clamp(
                self.fallback.update(self.reference, y, self._dt), self._u_prev, self._dt
            )
            mode = Mode.GUARD
            from_cloud = False
        elif from_cloud:
            assert choice.mode is not None
            u, mode = choice.u, choice.mode
            # Keep the fallback's state consistent with what the plant gets.
            self.fallback.track(u, self.reference, y, self._dt)
        else:
            if self._mode in (Mode.PID, Mode.DDPC):
                # Taking over from the cloud (start-up and the guard's hand-back are not
                # counted as a fallback).
                self.counters.fallback_entries += 1
            self.counters.fallback_ticks += 1
            # The output peek() gave the guard: same state, same arguments.
            u = limits.clamp(
                self.fallback.update(self.reference, y, self._dt), self._u_prev, self._dt
            )
            mode = Mode.FALLBACK
        switch = ModeSwitch(k, self._mode, mode) if mode is not self._mode else None
        self._mode = mode
        self._u_prev = u
        if self._last_k is None or k != self._last_k + 1:
            self._applied.clear()  # a skipped tick: the inputs before it are not u(k-1-i)
        applied = tuple(self._applied)
        self._applied.appendleft(u)
        self._last_k = k

        datagrams: list[bytes] = []
        if self.session.bound:
            sample = Sample(
                k=k,
                t_send_ns=now_ns,
                u=u,
                y=y,
                delay_us=_us(self._delay_ns),
                tau=choice.index if from_cloud and choice.index is not None else -1,
                losses=min(self.compensator.losses, _U32_MAX),
                jitter_us=_us(jitter_ns),
                serial_rtt_us=_us(serial_rtt_ns),
                mode=mode,
                source=source,
                answered_k=self._answered_k,
                applied=applied,
            )
            datagrams.append(self.session.sample(sample, now_ns / _NS))
            self.counters.samples_sent += 1
        return TickResult(u, mode, choice, datagrams, switch, verdict)

    def status_line(self) -> str:
        """One line for systemd's STATUS= and the logs."""
        bound = "bound" if self.session.bound else "binding"
        delay = "-" if self._delay_ns is None else f"{self._delay_ns / 1e6:.1f} ms"
        mapped = self.session.mapped
        nat = f" via {mapped}" if mapped is not None and mapped != self.session.internal else ""
        return (
            f"{self._mode.name} {bound}{nat}, delay {delay}, "
            f"losses {self.compensator.losses}, fallbacks {self.counters.fallback_entries}, "
            f"guard {self.counters.guard_entries}"
        )
