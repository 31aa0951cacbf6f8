"""The low-pass on ``y`` before it enters the DDPC window and the past vector ``w_p``.

The control law reads the plant's state from ``w_p`` through ``Lw``, which behaves like a
differentiator of the past outputs: white sensor noise on ``y`` goes straight into every input
it computes. A second-order Butterworth low-pass well above the loop's bandwidth (the default
8 Hz against the ball loop's ~1 Hz, with Ts = 20 ms) takes most of that noise out while
passing the transients. The filter is part of what the data show: the predictor identifies the
map from ``u`` to the *filtered* output, so nothing else has to know about it. Its DC gain is
1, so the reference is tracked unchanged. The bootstrap PID reads the filtered ``y`` too:
its derivative would turn raw noise into input noise correlated with the output noise in the
window, the closed-loop bias of least squares (docs/ddpc.md, "A real sensor").

Pure: one instance per node, state in four floats.
"""

from __future__ import annotations

import math


class OutputPrefilter:
    """A 2nd-order Butterworth low-pass (bilinear transform, pre-warped), one sample per call.

    Parameters
    ----------
    cutoff_hz
        -3 dB frequency, in ``(0, 1 / (2 sample_period_s))``.
    sample_period_s
        ``Ts``.

    Raises
    ------
    ValueError
        If the cut-off is not positive and below the Nyquist frequency.
    """

    __slots__ = ("_a1", "_a2", "_b0", "_b1", "_b2", "_x1", "_x2", "_y1", "_y2", "cutoff_hz")

    def __init__(self, cutoff_hz: float, sample_period_s: float) -> None:
        nyquist = 0.5 / sample_period_s
        if not 0.0 < cutoff_hz < nyquist:
            raise ValueError(
                f"cut-off must be in (0, {nyquist:g}) Hz for Ts = {sample_period_s:g} s, "
                f"got {cutoff_hz!r}"
            )
        self.cutoff_hz = float(cutoff_hz)
        w = math.tan(math.pi * cutoff_hz * sample_period_s)
        k, q = w * w, math.sqrt(2.0) * w
        a0 = 1.0 + q + k
        self._b0 = k / a0
        self._b1 = 2.0 * k / a0
        self._b2 = k / a0
        self._a1 = 2.0 * (k - 1.0) / a0
        self._a2 = (1.0 - q + k) / a0
        self._x1 = self._x2 = self._y1 = self._y2 = math.nan  # NaN: not started

    def reset(self) -> None:
        """Forget the past: the next sample starts the filter at rest on it."""
        self._x1 = self._x2 = self._y1 = self._y2 = math.nan

    def step(self, y: float) -> float:
        """The filtered value of ``y``, the next sample of the output."""
        if math.isnan(self._y1):
            # Start at steady state on the first sample, so there is no start-up transient.
            self._x1 = self._x2 = self._y1 = self._y2 = y
        out = (
            self._b0 * y
            + self._b1 * self._x1
            + self._b2 * self._x2
            - self._a1 * self._y1
            - self._a2 * self._y2
        )
        self._x2, self._x1 = self._x1, y
        self._y2, self._y1 = self._y1, out
        return out
