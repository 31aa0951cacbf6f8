"""Per-node controller of Algorithm 2, "Preparing information": PID bootstrap, then DDPC.

One :class:`SwitchingController` serves one edge node. Each uplink sample ``(k, u(k), y(k))``
goes to :meth:`SwitchingController.step`, which answers with the input sequence for ticks
``k+1 .. k+N`` (element ``i`` for tick ``k+1+i``, as the CONTROL message carries it) and the
mode it was computed in. Pure: no clock, no I/O; the sample period is a parameter.

Phases
------
1. **Bootstrap (mode PID).** The paper's PID closes the loop while the DDPC window fills with
   ``2N + j - 1`` samples (what its Hankel matrices use; the paper counts ``2N + j``). A PID
   answer is its next input held over the horizon: if downlink packets are lost the edge
   keeps walking along the sequence, and holding is what the PID itself would do. An optional
   PRBS dither is added so the closed-loop data are persistently exciting: a PID's next
   input is otherwise nearly a function of the past data, which leaves ``Lu`` undetermined.
2. **Excitation check.** Once the window is full, the DDPC helper's
   :meth:`~cloud_pool.ddpc.controller.DdpcController.excitation` is consulted (then every
   ``recheck_every`` samples while it fails). If it is insufficient the controller stays on
   PID and reports :class:`ExcitationInsufficient` instead of switching blindly.
3. **Transfer.** The switch is bumpless by a short linear blend: over ``blend_samples``
   ticks the applied input moves from the PID's to the DDPC's (weights along the returned
   horizon continue the ramp, so every element is the blend for its own tick). A blend was
   chosen over anchoring DDPC's increment penalty to the last input because it bounds the
   input step by construction (``|u_ddpc - u_pid| / blend_samples`` per tick) without
   changing the DDPC's cost afterwards; a permanent increment penalty slows the loop and,
   with a short horizon on this double integrator, can destabilise it. During the blend both
   controllers run; DDPC learns from the inputs actually applied, so the blend is in its data.
4. **DDPC.** Eq. (17) on the sliding window; the sequence is clamped to the input limits and
   an optional PRBS dither keeps the window exciting (a quiet loop slowly loses the
   information that determines ``Lu``). The PID tracks every applied input, so falling back
   to PID (``set_mode(Mode.PID)``) is bumpless too.

Manual control: :meth:`set_mode` switches at once (DDPC only if the window is full and the
excitation check passes); choosing PID by hand also stops the automatic switch until DDPC is
chosen again. :meth:`set_reference` changes the reference of both controllers.

Lost samples. The window must hold consecutive samples. A gap of up to ``max_gap`` samples
is filled: the missing inputs are the ones this controller had sent for those ticks (what the
edge applies while it walks along the newest sequence), the missing outputs are interpolated
linearly between the neighbours. A longer gap restarts the bootstrap (the data no longer
describe one trajectory) with the PID taking over bumplessly from the last applied input,
its derivative run across the gap (:func:`take_over`).

PID per channel. For ``m = p > 1`` (a MIMO plant) the bootstrap is decentralised: input ``i``
is driven by a PID on output ``i``, with ``pid[i]``'s gains and limits; the limits are also
the actuator limits the DDPC sequence is clamped to.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from cloud_pool.ddpc.controller import DdpcController
from cloud_pool.ddpc.excitation import ExcitationReport
from cloud_pool.ddpc.window import FloatArray, IndexArray
from common.defaults import (
    DDPC_MIN_INNOVATION,
    DDPC_RIDGE,
    HORIZON_N,
    LAMBDA,
    REFERENCE_M,
    SAMPLE_PERIOD_S,
    WINDOW_J,
)
from common.pid import Pid, PidParams
from common.protocol import Mode

#: Length of the PRBS-15 sequence (maximal-length LFSR, x^15 + x^14 + 1).
PRBS_PERIOD = 2**15 - 1
_CHANNEL_SHIFT = PRBS_PERIOD // 8


@functools.cache
def _prbs15() -> tuple[float, ...]:
    """One period of PRBS-15 as +-1.0, shared by every controller of the process."""
    state, out = 1, []
    for _ in range(PRBS_PERIOD):
        bit = ((state >> 14) ^ (state >> 13)) & 1
        state = ((state << 1) | bit) & 0x7FFF
        out.append(1.0 if bit else -1.0)
    return tuple(out)


@functools.cache
def _prbs15_array() -> FloatArray:
    return np.array(_prbs15())


def prbs(tick: int, seed: int, channel: int = 0) -> float:
    """PRBS-15 value (+-1) for an absolute tick, so every sequence agrees about a tick's dither.

    ``seed`` and ``channel`` shift the phase: plants and channels get uncorrelated dithers.
    Channels are 4095 ticks apart (up to 8 channels), far beyond any Hankel depth ``2N``, so
    the inputs of a MIMO plant are not shifted copies of one another within a column.
    """
    table = _prbs15()
    return table[(tick + seed * 7919 + channel * _CHANNEL_SHIFT) % PRBS_PERIOD]


def take_over(
    pid: Pid, r: float, y_before: float, now: tuple[float, float], ticks: int, ts: float
) -> None:
    """Hand the plant to ``pid`` after a gap in the data: bumpless, velocity included.

    ``now = (u, y)`` is the first sample after the gap, ``y_before`` the last one before
    it, ``ticks`` periods ``ts`` earlier. The PID tracks ``u`` from ``y_before`` to the
    tick before ``now`` (``y`` interpolated there), so its derivative filter holds the
    output's velocity; the caller's :meth:`~common.pid.Pid.update` at ``now`` (``dt =
    ts``) then answers as a PID in charge since that tick would. Restarted at zero
    instead, the derivative would build up to ``-Kd dy/dt`` within a few samples and, in
    a transient (a gap in the middle of a step), brake the plant into an input limit.
    """
    u, y = now
    pid.track(u, r, y_before)
    pid.track(u, r, y_before + (y - y_before) * (ticks - 1) / ticks, (ticks - 1) * ts)


def prbs_rows(first_tick: IndexArray, seed: IndexArray, length: int) -> FloatArray:
    """:func:`prbs` (channel 0) of ticks ``first_tick[b] + i``, ``i < length``, one row per ``b``.

    The batched form, for many plants at once; element ``[b, i]`` equals
    ``prbs(first_tick[b] + i, seed[b])``.
    """
    phase = (first_tick + seed * 7919) % PRBS_PERIOD
    ticks = (phase[:, None] + np.arange(length)[None, :]) % PRBS_PERIOD
    rows: FloatArray = _prbs15_array()[ticks]
    return rows


@dataclass(frozen=True, slots=True)
class SwitchingParams:
    """Settings of :class:`SwitchingController`.

    Attributes
    ----------
    horizon, columns : int
        DDPC horizon ``N`` and Hankel columns ``j``.
    lam : float
        Input weight ``lambda`` of eq. (16) (SI units of ``u`` and ``y``).
    increment_penalty : float
        DDPC's input-increment weight ``mu`` (0: the paper's cost).
    ridge : float
        DDPC's relative ridge (:mod:`cloud_pool.ddpc`).
    pid : tuple of PidParams
        One per input; input ``i`` is driven from output ``i`` during the bootstrap. The
        limits are the actuator limits the DDPC sequence is clamped to as well.
    sample_period : float
        ``Ts`` (s), the PID's ``dt``.
    bootstrap_dither, ddpc_dither : float
        PRBS amplitude added to the input during the bootstrap and during DDPC (0: off).
    dither_seed : int
        Phase of the PRBS for this plant.
    blend_samples : int
        Ticks over which the input moves from the PID's to DDPC's at a switch (0: at once).
    min_innovation : float
        Least excitation of ``Uf`` beyond ``Wp`` accepted to switch (see
        :class:`~cloud_pool.ddpc.excitation.ExcitationReport`).
    recheck_every : int
        Samples between excitation checks while they fail (each costs a few SVDs).
    max_gap : int
        Longest run of lost samples that is filled in; a longer one restarts the bootstrap.
    auto_switch : bool
        Switch to DDPC by itself once the window is full and exciting.

    Raises
    ------
    ValueError
        On a value out of range.
    """

    horizon: int = HORIZON_N
    columns: int = WINDOW_J
    lam: float = LAMBDA
    increment_penalty: float = 0.0
    ridge: float = DDPC_RIDGE
    pid: tuple[PidParams, ...] = field(default_factory=lambda: (PidParams(),))
    sample_period: float = SAMPLE_PERIOD_S
    bootstrap_dither: float = 0.0
    ddpc_dither: float = 0.0
    dither_seed: int = 0
    blend_samples: int = 25
    min_innovation: float = DDPC_MIN_INNOVATION
    recheck_every: int = 25
    max_gap: int = 5
    auto_switch: bool = True

    def __post_init__(self) -> None:
        if not self.pid:
            raise ValueError("pid needs one PidParams per input")
        for name in ("horizon", "columns", "recheck_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("blend_samples", "max_gap", "dither_seed"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("bootstrap_dither", "ddpc_dither", "min_innovation"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if not (math.isfinite(self.sample_period) and self.sample_period > 0.0):
            raise ValueError(f"sample_period must be finite and > 0, got {self.sample_period!r}")


# --------------------------------------------------------------------------- events


class SwitchReason(enum.Enum):
    """Why the mode changed."""

    AUTO = "auto"  # the window filled and passed the excitation check
    MANUAL = "manual"  # set_mode


@dataclass(frozen=True, slots=True)
class Switched:
    """The mode changed after sample ``k`` (the answer to ``k`` is in the new mode)."""

    k: int
    mode: Mode
    reason: SwitchReason
    excitation: ExcitationReport | None  # the check that allowed DDPC; None for PID


@dataclass(frozen=True, slots=True)
class ExcitationInsufficient:
    """A switch to DDPC was due (or asked for) but the data do not determine the predictor."""

    k: int
    report: ExcitationReport


@dataclass(frozen=True, slots=True)
class SwitchRefused:
    """``set_mode(Mode.DDPC)`` refused: the window is not full yet."""

    samples: int
    needed: int


@dataclass(frozen=True, slots=True)
class SampleGap:
    """Samples ``first .. last`` never arrived; ``filled`` tells how they were handled."""

    first: int
    last: int
    filled: bool  # True: interpolated into the window; False: bootstrap restarted


class RejectReason(enum.Enum):
    """Why a sample was dropped."""

    STALE = "stale"  # k not after the newest accepted sample (duplicate or reordered)
    SHAPE = "shape"  # wrong number of inputs or outputs
    NOT_FINITE = "not_finite"


@dataclass(frozen=True, slots=True)
class SampleRejected:
    """A sample was dropped; the controller's state did not change."""

    k: int
    reason: RejectReason


Event = Switched | ExcitationInsufficient | SampleGap


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """The answer to sample ``k``.

    Attributes
    ----------
    k : int
        The sample answered.
    mode : Mode
        Mode the sequence was computed in (``Mode.DDPC`` from the switch on, blend included).
    sequence : tuple of tuple of float
        ``N`` rows of ``m`` inputs; row ``i`` is for tick ``k+1+i``. Within the limits.
    events : tuple of Event
        What happened while handling this sample.
    """

    k: int
    mode: Mode
    sequence: tuple[tuple[float, ...], ...]
    events: tuple[Event, ...] = ()


@dataclass(frozen=True, slots=True)
class ControllerStatus:
    """Snapshot for an operator or telemetry.

    Attributes
    ----------
    mode : Mode
        Current mode.
    samples, needed : int
        Samples in the DDPC window and the ``2N + j - 1`` it needs.
    blend_remaining : int
        Ticks left of a PID-to-DDPC blend (0 when none).
    auto_switch : bool
        Whether the automatic switch is armed.
    excitation : ExcitationReport or None
        The latest excitation check.
    reference : tuple of float
        Current reference, one per output.
    """

    mode: Mode
    samples: int
    needed: int
    blend_remaining: int
    auto_switch: bool
    excitation: ExcitationReport | None
    reference: tuple[float, ...]


# --------------------------------------------------------------------------- controller


class SwitchingController:
    """PID bootstrap, excitation-checked bumpless switch, then online DDPC, for one node.

    Parameters
    ----------
    params : SwitchingParams, optional
        Settings; the defaults of :mod:`common.defaults` and one SISO PID otherwise.
    n_outputs : int, optional
        ``p``; defaults to ``m = len(params.pid)``. The decentralised PID needs ``p == m``.
    reference : float or sequence of float
        Initial reference, a scalar for every output or one per output.

    Raises
    ------
    ValueError
        On inconsistent dimensions or a non-finite reference.
    """

    def __init__(
        self,
        params: SwitchingParams | None = None,
        n_outputs: int | None = None,
        reference: float | Sequence[float] = REFERENCE_M,
    ) -> None:
        self._p = params if params is not None else SwitchingParams()
        self._m = len(self._p.pid)
        self._n_y = self._m if n_outputs is None else n_outputs
        if self._n_y != self._m:
            raise ValueError(
                f"the decentralised PID pairs input i with output i: need p == m = {self._m}, "
                f"got p = {self._n_y}"
            )
        self._u_min = np.array([pid.u_min for pid in self._p.pid])
        self._u_max = np.array([pid.u_max for pid in self._p.pid])
        self._r: tuple[float, ...] = ()
        self.set_reference(reference)
        self._auto = self._p.auto_switch
        self._restart()

    def _restart(self) -> None:
        p = self._p
        self._ddpc = DdpcController(
            p.horizon,
            p.columns,
            self._m,
            self._n_y,
            lam=p.lam,
            increment_penalty=p.increment_penalty,
            ridge=p.ridge,
        )
        self._pids = [Pid(params) for params in p.pid]
        self._mode = Mode.PID
        self._blend_done = 0
        self._blending = False
        self._excitation: ExcitationReport | None = None
        self._next_check = 0
        self._last_k: int | None = None
        self._last_y: FloatArray | None = None  # y of the newest sample
        self._sent: FloatArray | None = None  # the newest answer, (N, m)

    # ------------------------------------------------------------------ properties

    @property
    def params(self) -> SwitchingParams:
        """Settings."""
        return self._p

    @property
    def mode(self) -> Mode:
        """Current mode (``Mode.PID`` or ``Mode.DDPC``)."""
        return self._mode

    @property
    def ddpc(self) -> DdpcController:
        """The DDPC controller (read it; do not push to it)."""
        return self._ddpc

    @property
    def status(self) -> ControllerStatus:
        """Mode, data count, blend progress and the latest excitation check."""
        window = self._ddpc.window
        remaining = self._p.blend_samples - self._blend_done if self._blending else 0
        return ControllerStatus(
            mode=self._mode,
            samples=window.n_samples(),
            needed=window.capacity,
            blend_remaining=remaining,
            auto_switch=self._auto,
            excitation=self._excitation,
            reference=self._r,
        )

    # ------------------------------------------------------------------ operator

    def set_reference(self, reference: float | Sequence[float]) -> None:
        """New reference: a scalar for every output or one value per output.

        Raises
        ------
        ValueError
            Wrong length or a non-finite value.
        """
        values = (
            (float(reference),) * self._n_y
            if isinstance(reference, int | float)
            else tuple(float(v) for v in reference)
        )
        if len(values) != self._n_y or not all(math.isfinite(v) for v in values):
            raise ValueError(f"reference must be {self._n_y} finite numbers, got {reference!r}")
        self._r = values

    def set_mode(
        self, mode: Mode, k: int | None = None
    ) -> Switched | SwitchRefused | ExcitationInsufficient | None:
        """Switch by hand; the next answer is in the new mode.

        Parameters
        ----------
        mode : Mode
            ``Mode.PID`` or ``Mode.DDPC``.
        k : int, optional
            Sample index to stamp the event with; defaults to the newest sample.

        Returns
        -------
        Switched, SwitchRefused, ExcitationInsufficient or None
            What happened; None if already in ``mode``.

        Raises
        ------
        ValueError
            ``mode`` is neither PID nor DDPC.
        """
        if mode not in (Mode.PID, Mode.DDPC):
            raise ValueError(f"the cloud controller runs PID or DDPC, not {mode!r}")
        stamp = k if k is not None else (self._last_k if self._last_k is not None else -1)
        if mode is Mode.PID:
            self._auto = False  # the operator's choice holds until DDPC is chosen again
            if self._mode is Mode.PID:
                self._blending = False
                return None
            self._mode = Mode.PID
            self._blending = False
            return Switched(stamp, Mode.PID, SwitchReason.MANUAL, None)
        self._auto = self._p.auto_switch
        if self._mode is Mode.DDPC:
            return None
        window = self._ddpc.window
        if not window.is_ready():
            return SwitchRefused(window.n_samples(), window.capacity)
        report = self._check()
        if not report.sufficient:
            return ExcitationInsufficient(stamp, report)
        self._enter_ddpc()
        return Switched(stamp, Mode.DDPC, SwitchReason.MANUAL, report)

    # ------------------------------------------------------------------ the loop

    def step(
        self,
        k: int,
        u: Sequence[float],
        y: Sequence[float],
        committed: Sequence[Sequence[float]] | None = None,
    ) -> ControlOutput | SampleRejected:
        """Consume sample ``k`` and answer with the inputs for ticks ``k+1 .. k+N``.

        Parameters
        ----------
        k : int
            Tick index of the sample.
        u : sequence of float
            ``u(k)``, the ``m`` inputs the edge applied at tick ``k``.
        y : sequence of float
            ``y(k)``, the ``p`` outputs measured at tick ``k`` before ``u(k)`` acted.
        committed : sequence of sequence of float, optional
            Delay-aware DDPC: ``d`` rows of inputs the edge will apply at ``k+1 .. k+d``
            whatever this answer says; the answer repeats them and optimises the rest.

        Returns
        -------
        ControlOutput or SampleRejected
            The answer, or why the sample was dropped (no state changed).
        """
        if self._last_k is not None and k <= self._last_k:
            return SampleRejected(k, RejectReason.STALE)
        if len(u) != self._m or len(y) != self._n_y:
            return SampleRejected(k, RejectReason.SHAPE)
        uu = np.array(u, dtype=np.float64)
        yy = np.array(y, dtype=np.float64)
        if not (np.all(np.isfinite(uu)) and np.all(np.isfinite(yy))):
            return SampleRejected(k, RejectReason.NOT_FINITE)
        events: list[Event] = []
        # Time since the previous sample, for the PIDs (more than Ts after a filled gap).
        dt = self._p.sample_period * (1 if self._last_k is None else k - self._last_k)
        if self._last_k is not None and k > self._last_k + 1:
            gap = self._fill_gap(k, uu, yy)
            events.append(gap)
            if not gap.filled:
                dt = self._p.sample_period  # take_over tracked up to the tick before k
        self._ddpc.push(uu, yy)
        self._last_k = k
        self._last_y = yy

        due = self._mode is Mode.PID and self._auto and k >= self._next_check
        if due and self._ddpc.ready:
            report = self._check()
            if report.sufficient:
                self._enter_ddpc()
                events.append(Switched(k, Mode.DDPC, SwitchReason.AUTO, report))
            else:
                self._next_check = k + self._p.recheck_every
                events.append(ExcitationInsufficient(k, report))

        sequence = self._answer(k, uu, yy, dt, committed)
        self._sent = sequence
        return ControlOutput(
            k=k,
            mode=self._mode,
            sequence=tuple(tuple(float(v) for v in row) for row in sequence),
            events=tuple(events),
        )

    # ------------------------------------------------------------------ internals

    def _check(self) -> ExcitationReport:
        self._excitation = self._ddpc.excitation(min_innovation=self._p.min_innovation)
        return self._excitation

    def _enter_ddpc(self) -> None:
        self._mode = Mode.DDPC
        self._blending = self._p.blend_samples > 0
        self._blend_done = 0

    def _pid_inputs(self, y: FloatArray, dt: float) -> FloatArray:
        return np.array(
            [pid.update(r, float(v), dt) for pid, r, v in zip(self._pids, self._r, y, strict=True)]
        )

    def _dither(self, k: int, amplitude: float) -> FloatArray:
        """``(N, m)`` PRBS for ticks ``k+1 .. k+N``."""
        n, seed = self._p.horizon, self._p.dither_seed
        signs: FloatArray = np.array(
            [[prbs(k + 1 + i, seed, c) for c in range(self._m)] for i in range(n)]
        )
        return amplitude * signs

    def _answer(
        self,
        k: int,
        u: FloatArray,
        y: FloatArray,
        dt: float,
        committed: Sequence[Sequence[float]] | None,
    ) -> FloatArray:
        p = self._p
        n = p.horizon
        if self._mode is Mode.PID:
            held = np.tile(self._pid_inputs(y, dt), (n, 1))
            dithered = held + self._dither(k, p.bootstrap_dither)
            return np.asarray(np.clip(dithered, self._u_min, self._u_max), dtype=np.float64)
        r_f = np.array(self._r)
        fixed = None if committed is None else np.array(committed, dtype=np.float64)
        if fixed is not None and fixed.size == 0:
            fixed = None
        seq = np.clip(self._ddpc.compute(r_f, committed=fixed), self._u_min, self._u_max)
        if self._blending:
            pid_u = self._pid_inputs(y, dt)
            ramp = np.minimum(1.0, (self._blend_done + 1 + np.arange(n)) / p.blend_samples)
            seq = ramp[:, None] * seq + (1.0 - ramp[:, None]) * pid_u[None, :]
            self._blend_done += 1
            self._blending = self._blend_done < p.blend_samples
        else:
            for pid, uk, r, yk in zip(self._pids, u, self._r, y, strict=True):
                pid.track(float(uk), r, float(yk), dt)
        seq = seq + self._dither(k, p.ddpc_dither)
        if fixed is not None:
            # Committed rows go back exactly (no blend, no dither): the edge applies them.
            seq[: fixed.shape[0]] = fixed
        return np.asarray(np.clip(seq, self._u_min, self._u_max), dtype=np.float64)

    def _fill_gap(self, k: int, u: FloatArray, y: FloatArray) -> SampleGap:
        assert self._last_k is not None and self._last_y is not None and self._sent is not None
        first, last = self._last_k + 1, k - 1
        missing = last - first + 1
        if missing > self._p.max_gap:
            # Too long to describe one trajectory: collect a fresh window. The PIDs take
            # over from the input just applied, bumplessly.
            y_before = self._last_y
            self._restart()
            ts = self._p.sample_period
            for pid, uk, r, yk, yb in zip(self._pids, u, self._r, y, y_before, strict=True):
                take_over(pid, r, float(yb), (float(uk), float(yk)), missing + 1, ts)
            return SampleGap(first, last, filled=False)
        y_prev = self._last_y
        for i in range(missing):
            # The edge walked along the newest sequence: element i is what it applied.
            row = min(i, self._sent.shape[0] - 1)
            weight = (i + 1) / (missing + 1)
            self._ddpc.push(self._sent[row], (1.0 - weight) * y_prev + weight * y)
        return SampleGap(first, last, filled=True)
