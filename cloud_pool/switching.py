"""Algorithm 2, "Preparing information": when a node runs its PID, when DDPC, and how it changes.

One :class:`SwitchPolicy` per node holds the switch's state (mode, the operator's choice, the
blend, the next excitation check, a predictor kept across a long gap) and decides; it computes
nothing numeric. :class:`~cloud_pool.fleet.Fleet` owns the numerics (the node's DDPC window in a
batch, its PID) and calls the policy at each step with the tick and the facts it needs; the
policy answers with a decision and the :class:`~cloud_pool.ipc.Event` records to report. Pure:
no clock (the tick ``k`` is passed in), no I/O.

Phases
------
1. **Bootstrap (mode PID).** The paper's PID closes the loop while the DDPC window fills with
   ``2N + j - 1`` samples (what its Hankel matrices use; the paper counts ``2N + j``). A PID
   answer is its next input held over the horizon: if downlink packets are lost the edge
   keeps walking along the sequence, and holding is what the PID itself would do. An optional
   PRBS dither (:func:`prbs`) is added so the closed-loop data are persistently exciting: a PID's
   next input is otherwise nearly a function of the past data, which leaves ``Lu`` undetermined.
2. **Excitation check.** Once the window is full, :mod:`cloud_pool.ddpc.excitation` is consulted
   (:meth:`SwitchPolicy.check_due`, then every ``recheck_every`` samples while it fails). If it is
   insufficient the node stays on PID and reports ``EXCITATION_LOW`` instead of switching blindly.
3. **Transfer.** The switch is bumpless by a short linear blend: over ``blend_samples``
   ticks the applied input moves from the PID's to the DDPC's (:meth:`SwitchPolicy.blend_weights`:
   weights along the returned horizon continue the ramp, so every element is the blend for its
   own tick). A blend was chosen over anchoring DDPC's increment penalty to the last input
   because it bounds the input step by construction (``|u_ddpc - u_pid| / blend_samples`` per
   tick) without changing the DDPC's cost afterwards; a permanent increment penalty slows the
   loop and, with a short horizon on this double integrator, can destabilise it. DDPC learns
   from the inputs actually applied, so the blend is in its data.
4. **DDPC.** Eq. (17) on the sliding window; an optional PRBS dither keeps the window exciting
   (a quiet loop slowly loses the information that determines ``Lu``).

Manual control (:meth:`SwitchPolicy.request`): PID at once, and it disarms the automatic switch
until DDPC is chosen again; DDPC as soon as the window is full and the excitation check passes.

Lost samples (:meth:`SwitchPolicy.gap`). The window must hold consecutive samples. A gap of up to
``max_gap`` samples is filled (the fleet puts in the inputs the edge applied for those ticks, as
its samples report them, and interpolates the outputs). A longer one restarts the bootstrap (the
data no longer describe one trajectory), the PID taking over bumplessly with the plant's velocity
(:func:`take_over`). If the node was in DDPC, the predictor ``(Lw, Lu)`` of its last full window
is kept (**resume**): the node is controlled by DDPC again on the kept predictor (``RESUMED``) as
soon as the fleet has a past vector ``w_p`` (at once when it knows the inputs of the gap's last
``N - 1`` ticks, else after ``N`` new samples), and once the fresh window is full it continues
on the live one.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cloud_pool.ddpc.excitation import ExcitationReport
from cloud_pool.ddpc.window import FloatArray, IndexArray
from cloud_pool.ipc import Event, EventKind, NodeParams
from common.defaults import (
    DDPC_MIN_INNOVATION,
    SWITCH_BLEND_SAMPLES,
    SWITCH_MAX_GAP,
    SWITCH_RECHECK_EVERY,
)
from common.pid import Pid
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
class SwitchParams:
    """One node's switch settings (the ``[[nodes]]`` keys of the same names).

    Attributes
    ----------
    blend_samples : int
        Ticks over which the input moves from the PID's to DDPC's at a switch (0: at once).
    recheck_every : int
        Samples between excitation checks while they fail (each costs a few SVDs).
    max_gap : int
        Longest run of lost samples that is filled in; a longer one restarts the bootstrap.
    min_innovation : float
        Least excitation of ``Uf`` beyond ``Wp`` accepted to switch (see
        :class:`~cloud_pool.ddpc.excitation.ExcitationReport`).

    Raises
    ------
    ValueError
        On a value out of range.
    """

    blend_samples: int = SWITCH_BLEND_SAMPLES
    recheck_every: int = SWITCH_RECHECK_EVERY
    max_gap: int = SWITCH_MAX_GAP
    min_innovation: float = DDPC_MIN_INNOVATION

    def __post_init__(self) -> None:
        if self.recheck_every < 1:
            raise ValueError(f"recheck_every must be >= 1, got {self.recheck_every!r}")
        for name in ("blend_samples", "max_gap"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not (math.isfinite(self.min_innovation) and self.min_innovation >= 0.0):
            raise ValueError(f"min_innovation must be finite and >= 0, got {self.min_innovation!r}")

    @classmethod
    def of(cls, params: NodeParams) -> SwitchParams:
        """The switch settings of a node's parameters."""
        return cls(
            params.blend_samples, params.recheck_every, params.max_gap, params.min_innovation
        )


#: The predictor ``(Lw, Lu)`` kept across a long gap (the fleet's arrays; the policy only holds it).
KeptPredictor = tuple[FloatArray, FloatArray]


class GapAction(enum.Enum):
    """What to do with a run of lost samples (:meth:`SwitchPolicy.gap`)."""

    FILL = "fill"  # put the sent inputs and interpolated outputs into the window
    RESTART = "restart"  # fresh window, PID; no predictor to keep
    KEEP = "keep"  # fresh window, PID; the predictor kept from an earlier gap stays
    SNAPSHOT = "snapshot"  # fresh window, PID; keep the live window's predictor if there is one


class SwitchPolicy:
    """Algorithm 2's state machine for one node.

    Parameters
    ----------
    node_id : int
        Stamped on the events.
    params : SwitchParams
        The node's switch settings.
    auto_switch : bool
        Switch to DDPC by itself once the window is full and exciting (False: the operator
        chose PID).
    """

    __slots__ = ("_blend_done", "_blending", "_kept", "_mode", "_next_check", "auto", "node_id",
                 "params")  # fmt: skip

    def __init__(self, node_id: int, params: SwitchParams, *, auto_switch: bool = True) -> None:
        self.node_id = node_id
        self.params = params
        #: Whether the automatic switch is armed.
        self.auto = auto_switch
        self.restart()

    def restart(self) -> None:
        """Back to the bootstrap: PID, no blend, no kept predictor (a fresh window)."""
        self._mode = Mode.PID
        self._blending = False
        self._blend_done = 0
        self._next_check = 0
        self._kept: KeptPredictor | None = None

    @property
    def mode(self) -> Mode:
        """The mode the next answer is computed in (DDPC from the switch on, blend included)."""
        return self._mode

    @property
    def kept(self) -> KeptPredictor | None:
        """The predictor kept across a long gap while a fresh window fills (None: none)."""
        return self._kept

    @property
    def blending(self) -> bool:
        """True while a PID-to-DDPC blend runs."""
        return self._blending

    def _event(self, k: int, kind: EventKind, mode: Mode, value: float) -> Event:
        return Event(self.node_id, k, kind, mode, value)

    def _enter_ddpc(self) -> None:
        self._mode = Mode.DDPC
        self._blending = self.params.blend_samples > 0
        self._blend_done = 0

    # ------------------------------------------------------------------ the automatic switch

    def check_due(self, k: int, *, window_full: bool) -> bool:
        """Whether the excitation check is due at sample ``k`` (PID, armed, full window)."""
        return self._mode is Mode.PID and self.auto and window_full and k >= self._next_check

    def checked(self, k: int, report: ExcitationReport) -> Event:
        """The outcome of a due check: switch (``SWITCHED_AUTO``) or check again later."""
        if report.sufficient:
            self._enter_ddpc()
            return self._event(k, EventKind.SWITCHED_AUTO, Mode.DDPC, report.cond)
        self._next_check = k + self.params.recheck_every
        return self._event(k, EventKind.EXCITATION_LOW, Mode.PID, report.innovation)

    def blend_weights(self, length: int) -> list[float] | None:
        """DDPC's weight for each of the next ``length`` ticks while blending, and one tick on.

        Element ``i`` is for tick ``k + 1 + i``; the answer is ``w u_ddpc + (1 - w) u_pid``.
        None when no blend runs (the answer is DDPC's).
        """
        if not self._blending:
            return None
        n = self.params.blend_samples
        done = self._blend_done + 1
        self._blend_done = done
        self._blending = done < n
        return [min(1.0, (done + i) / n) for i in range(length)]

    # ------------------------------------------------------------------ the operator

    def request(
        self,
        k: int,
        mode: Mode,
        *,
        samples: int,
        needed: int,
        check: Callable[[], ExcitationReport],
    ) -> list[Event]:
        """``set-mode`` by hand, after sample ``k``.

        PID: at once, and the automatic switch stays off until DDPC is chosen again. DDPC:
        refused while the window holds ``samples < needed``, or if ``check()`` (the excitation
        check, called only then) finds the data insufficient; otherwise at once (with a blend).

        Returns
        -------
        list of Event
            ``SWITCHED_MANUAL`` when the mode changed, ``SWITCH_REFUSED`` / ``EXCITATION_LOW``
            when DDPC was refused; empty when already in ``mode``.
        """
        if mode is Mode.PID:
            self.auto = False
            was = self._mode
            self._mode, self._blending = Mode.PID, False
            # A resume on the kept predictor would switch back to DDPC by itself.
            self._kept = None
            if was is Mode.DDPC:
                return [self._event(k, EventKind.SWITCHED_MANUAL, Mode.PID, 0.0)]
            return []
        self.auto = True
        if self._mode is Mode.DDPC:
            return []
        if samples < needed:
            return [self._event(k, EventKind.SWITCH_REFUSED, Mode.PID, float(samples))]
        report = check()
        if not report.sufficient:
            return [self._event(k, EventKind.EXCITATION_LOW, Mode.PID, report.innovation)]
        self._enter_ddpc()
        return [self._event(k, EventKind.SWITCHED_MANUAL, Mode.DDPC, report.cond)]

    def restore(self, mode: Mode, *, window_full: bool) -> None:
        """A node rebuilt from its history: DDPC at once (no blend) if it was in DDPC and full."""
        if mode is Mode.DDPC and window_full:
            self._mode = Mode.DDPC

    # ------------------------------------------------------------------ lost samples, resume

    def gap(self, missing: int, *, can_fill: bool) -> GapAction:
        """What to do with ``missing`` lost samples (``can_fill``: a sent sequence covers them)."""
        if missing <= self.params.max_gap and can_fill:
            return GapAction.FILL
        if self._kept is not None:
            return GapAction.KEEP
        return GapAction.SNAPSHOT if self._mode is Mode.DDPC else GapAction.RESTART

    def filled(self, k: int, missing: int) -> Event:
        """The event of a filled gap ending before sample ``k``."""
        return self._event(k, EventKind.GAP_FILLED, self._mode, float(missing))

    def restarted(self, k: int, missing: int, kept: KeptPredictor | None) -> Event:
        """After a long gap: bootstrap again, resuming on ``kept`` if given.

        Returns ``GAP_RESUME`` (a predictor is kept) or ``GAP_RESTART``.
        """
        self.restart()
        self._kept = kept
        kind = EventKind.GAP_RESTART if kept is None else EventKind.GAP_RESUME
        return self._event(k, kind, Mode.PID, float(missing))

    def refilled(self) -> None:
        """The fresh window after a resume is full: DDPC goes on, on the live predictor."""
        self._kept = None
        self._mode = Mode.DDPC

    def resumed(self, k: int) -> list[Event]:
        """DDPC answered on the kept predictor at sample ``k`` (``RESUMED`` the first time)."""
        if self._mode is Mode.DDPC:
            return []
        self._mode = Mode.DDPC
        return [self._event(k, EventKind.RESUMED, Mode.DDPC, 0.0)]

    def failed(self, k: int) -> Event:
        """The numerics raised at sample ``k``: back to PID (the fleet resets the data if needed).

        ``FAILED``; a resume is abandoned until the fresh window is full and passes the check.
        """
        self._mode = Mode.PID
        self._blending = False
        self._kept = None
        return self._event(k, EventKind.FAILED, Mode.PID, 0.0)
