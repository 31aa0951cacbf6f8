"""The one PID of the system: cloud bootstrap (Algorithm 2) and edge fallback.

Stdlib only and sans-I/O: the sample interval is passed to :meth:`Pid.update`,
never read from a clock. Parallel form with a filtered derivative on the
measurement::

    u = Kp e + Ki integral(e) - Kd s / (1 + s Tf) y,    e = r - y,    Tf = Kd / (Kp N)

Differentiating ``y`` instead of ``e`` gives the same loop poles but no
derivative kick when ``r`` steps (the paper's experiment changes the reference at
the PID-to-DDPC switch). The derivative filter is discretised by backward Euler,
stable for any ``dt``; the integral by forward Euler.

Anti-windup is conditional integration: the integral is frozen while the output
is clamped at a limit and the error would drive it further into that limit.
It needs no tuning constant (back-calculation needs a tracking time) and,
unlike clamping the integral, lets the integral unwind as soon as the error
changes sign.

Bumpless transfer: while another controller is in charge, :meth:`Pid.track`
loads the integral so that the PID's output equals the input actually applied;
the first :meth:`Pid.update` after the handover then starts from that input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.defaults import PID_DERIVATIVE_FILTER_N, PID_KD, PID_KI, PID_KP


@dataclass(frozen=True, slots=True)
class PidParams:
    """Gains and output limits of :class:`Pid`.

    Attributes
    ----------
    kp, ki, kd : float
        Proportional, integral (1/s) and derivative (s) gains, all >= 0; the
        paper's (9.0, 3.0, 7.5) by default.
    derivative_filter_n : float
        ``N`` of the derivative filter, ``Tf = Kd / (Kp N)`` (> 0).
    u_min, u_max : float
        Output limits, ``u_min < u_max``; infinite by default. Set them to the
        actuator's limits so the anti-windup knows when the actuator saturates.

    Raises
    ------
    ValueError
        A gain is negative or non-finite, ``kd > 0`` with ``kp = 0`` (no filter
        time constant), or the limits are not ordered.
    """

    kp: float = PID_KP
    ki: float = PID_KI
    kd: float = PID_KD
    derivative_filter_n: float = PID_DERIVATIVE_FILTER_N
    u_min: float = -math.inf
    u_max: float = math.inf

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd", "derivative_filter_n"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if self.derivative_filter_n == 0.0:
            raise ValueError("derivative_filter_n must be > 0")
        if self.kd > 0.0 and self.kp == 0.0:
            raise ValueError("kd > 0 needs kp > 0: the filter time Kd/(Kp N) is undefined")
        if math.isnan(self.u_min) or math.isnan(self.u_max) or not self.u_min < self.u_max:
            raise ValueError(f"need u_min < u_max, got {self.u_min!r}, {self.u_max!r}")

    @property
    def filter_time(self) -> float:
        """Derivative filter time constant ``Tf = Kd / (Kp N)`` (s); 0 without derivative."""
        return self.kd / (self.kp * self.derivative_filter_n) if self.kd > 0.0 else 0.0


class Pid:
    """Parallel PID with filtered derivative on measurement, anti-windup and bumpless transfer.

    Parameters
    ----------
    params : PidParams, optional
        Gains and limits; the paper's gains, unlimited, by default.
    """

    def __init__(self, params: PidParams | None = None) -> None:
        self._p = params if params is not None else PidParams()
        self._tf = self._p.filter_time  # the params are frozen: once, not per sample
        self.reset_to(0.0)

    @property
    def params(self) -> PidParams:
        """Gains and limits."""
        return self._p

    @property
    def integral(self) -> float:
        """The integral term's contribution to the output (``Ki integral(e)``)."""
        return self._integral

    def reset_to(self, u: float) -> None:
        """Forget the history; the output continues from ``u`` if the error is then zero.

        The integral term is set to ``u`` and the derivative restarts, so the
        next :meth:`update` returns ``u + Kp e`` plus a derivative term that only
        sees the change of ``y`` from then on. Prefer :meth:`track` when ``r`` and
        ``y`` are known: it is bumpless whatever the error.
        """
        self._integral = self._clamp(u)
        self._derivative = 0.0
        self._y_prev: float | None = None

    def restart_integral(self) -> None:
        """Empty the integral, keeping the derivative filter (it holds the ball's velocity).

        For a takeover that must not continue the input applied so far: the next
        :meth:`update` is the proportional and derivative action on the measured
        state alone (the safety guard's takeover from a wrong cloud).
        """
        self._integral = 0.0

    def track(self, u_applied: float, r: float, y: float, dt: float | None = None) -> None:
        """Follow an input applied by someone else, so that taking over is bumpless.

        After the call, an :meth:`update` with the same ``r`` and ``y`` and no
        elapsed time would return ``u_applied``.

        Parameters
        ----------
        u_applied : float
            The input actually applied to the plant at this sample.
        r, y : float
            Reference and measurement at this sample.
        dt : float, optional
            Time since the previous sample. When given (tracking every sample),
            the derivative filter keeps running on ``y``, so it already holds the
            ball's velocity at the handover; when omitted (a one-off handover),
            the derivative restarts from ``y``.
        """
        self._derivative = 0.0 if dt is None else self._derivative_at(y, dt)
        self._y_prev = y
        self._integral = self._clamp(u_applied) - self._p.kp * (r - y) - self._derivative

    def update(self, r: float, y: float, dt: float) -> float:
        """One sample: the control input for reference ``r`` and measurement ``y``.

        Parameters
        ----------
        r, y : float
            Reference and measurement at this sample.
        dt : float
            Time since the previous sample (s), > 0.

        Returns
        -------
        float
            The input, within ``[u_min, u_max]``.

        Raises
        ------
        ValueError
            ``dt`` is not finite and positive, or ``r`` or ``y`` is not finite.
        """
        self._check(r, y, dt)
        p = self._p
        self._derivative = self._derivative_at(y, dt)
        self._y_prev = y
        e = r - y
        unclamped = p.kp * e + self._integral + self._derivative
        u = self._clamp(unclamped)
        # Conditional integration: do not integrate further into a saturated limit.
        winding_up = (unclamped > p.u_max and e > 0.0) or (unclamped < p.u_min and e < 0.0)
        if not winding_up:
            self._integral += p.ki * e * dt
        return u

    def peek(self, r: float, y: float, dt: float) -> float:
        """The input :meth:`update` would return now, leaving the state as it is.

        For the safety guard, which judges a command before it is applied.
        Arguments and errors as for :meth:`update`.
        """
        self._check(r, y, dt)
        return self._clamp(self._p.kp * (r - y) + self._integral + self._derivative_at(y, dt))

    @staticmethod
    def _check(r: float, y: float, dt: float) -> None:
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        if not (math.isfinite(r) and math.isfinite(y)):
            raise ValueError(f"r and y must be finite, got {r!r}, {y!r}")

    def _derivative_at(self, y: float, dt: float) -> float:
        """The derivative term once the filter has seen ``y``, ``dt`` after the last sample."""
        if self._y_prev is None:
            return self._derivative
        tf = self._tf
        # Backward Euler of D(s) = -Kd s / (1 + s Tf) acting on y.
        return (tf * self._derivative - self._p.kd * (y - self._y_prev)) / (tf + dt)

    def _clamp(self, u: float) -> float:
        return min(max(u, self._p.u_min), self._p.u_max)
