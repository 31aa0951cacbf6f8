"""The edge's Simplex safety guard: can the ball still be stopped before an end? (sans-I/O).

Simplex architecture: a complex controller (the cloud's DDPC, or its bootstrap
PID over the network) runs the plant only while a simple, trusted one (the
edge's local PID) could still recover it; the moment that is no longer certain,
the trusted controller takes over, and it hands back only once the plant is
well inside the recoverable region again.

Each tick :meth:`SafetyGuard.update` takes the measured position ``y(k)`` and
answers whether the guard holds the plant. Stdlib only, no clock: ``k`` is the
tick index, times are multiples of the sample period.

Stopping condition
------------------
Towards the high end (the low end is the mirror image), from an estimated
position ``p`` and velocity ``v`` at time ``t_c``, the worst the cloud's last
command can do is keep accelerating the ball towards the end at ``a`` (the
largest acceleration the beam gives, ``deceleration_m_s2``) until the trusted
controller's braking acts. That takes

* a dead time ``T_d``: the estimate's age (``t_c`` lies ``lag`` before now)
  plus ``reaction_time_s`` (the tick, the drive's round trip, the servo's lag),
  spent at ``+a``; then
* the gear's turn from one angle limit to the other, ``turn_time_s``, over which
  the acceleration ramps from ``+a`` to ``-a`` (a rate-limited servo); then
* full braking at ``-a``.

The distance covered is, with ``v+ = max(v, 0)`` (moving away only helps)::

    v1 = v+ + a T_d
    d  = v+ T_d + a T_d^2 / 2  +  v1 T_t + a T_t^2 / 6  +  v1^2 / (2 a)

The guard trips when ``p + z sigma_p + d(v + z sigma_v) > end - margin_m``,
``sigma_p`` and ``sigma_v`` being the estimate's standard errors from the
sensor noise (``position_noise_m``) and ``z`` = :data:`CONFIDENCE_Z`.

Estimation
----------
``p`` and ``v`` are the least-squares line through the last ``window`` samples
(position at the window's mean time, slope): on a constant acceleration the
slope is the exact velocity at that time, whatever the noise, and its error is
``sigma / sqrt(sum (t - t_c)^2)``. Until ``window`` samples exist the guard
judges the position alone at rest (a run starts with the ball lying still).

Hysteresis
----------
Once tripped the guard holds at least ``hold_s`` after the last tick it judged
unsafe, and until the same condition,
with ``release_margin_m`` (> ``margin_m``) in place of ``margin_m``, holds at
both ends: a noisy estimate near the trip line does not chatter.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from common import defaults

#: Standard errors the estimate is widened by (one-sided 3 sigma: 0.13 % per tick).
CONFIDENCE_Z = 3.0


@dataclass(frozen=True, slots=True)
class GuardParams:
    """The plant's physical limits as the guard sees them (SI units, sensor coordinate).

    Defaults are the paper's ball-beam (:mod:`common.defaults` says how they follow).

    Attributes
    ----------
    low_end_m, high_end_m
        Positions of the beam's two end stops as the sensor reports them.
    margin_m
        Least distance the predicted stopping point must keep from an end.
    release_margin_m
        The same distance required before the guard hands back (hysteresis).
    deceleration_m_s2
        Largest acceleration the beam can give the ball, > 0.
    reaction_time_s
        Dead time from measuring ``y`` until the trusted controller's command
        moves the gear.
    turn_time_s
        Time the gear takes from one angle limit to the other.
    position_noise_m
        Standard deviation of the sensor, quantisation included.
    window
        Samples of the velocity fit, >= 3.
    hold_s
        Least time the guard keeps the plant once it took over.

    Raises
    ------
    ValueError
        A value out of its range (see ``docs/configuration.md``).
    """

    low_end_m: float = defaults.GUARD_LOW_END_M
    high_end_m: float = defaults.GUARD_HIGH_END_M
    margin_m: float = defaults.GUARD_MARGIN_M
    release_margin_m: float = defaults.GUARD_RELEASE_MARGIN_M
    deceleration_m_s2: float = defaults.GUARD_DECELERATION_M_S2
    reaction_time_s: float = defaults.GUARD_REACTION_TIME_S
    turn_time_s: float = defaults.GUARD_TURN_TIME_S
    position_noise_m: float = defaults.GUARD_POSITION_NOISE_M
    window: int = defaults.GUARD_WINDOW
    hold_s: float = defaults.GUARD_HOLD_S

    def __post_init__(self) -> None:
        for name in (
            "low_end_m",
            "high_end_m",
            "margin_m",
            "release_margin_m",
            "deceleration_m_s2",
            "reaction_time_s",
            "turn_time_s",
            "position_noise_m",
            "hold_s",
        ):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")
        if not self.low_end_m < self.high_end_m:
            raise ValueError(f"low_end_m {self.low_end_m} must be below high_end_m")
        if not 0.0 <= self.margin_m < self.release_margin_m:
            raise ValueError("need 0 <= margin_m < release_margin_m")
        if 2.0 * self.release_margin_m >= self.high_end_m - self.low_end_m:
            raise ValueError("release_margin_m leaves no room between the ends")
        if not self.deceleration_m_s2 > 0.0:
            raise ValueError("deceleration_m_s2 must be > 0")
        if min(self.reaction_time_s, self.turn_time_s, self.position_noise_m, self.hold_s) < 0:
            raise ValueError("times and the noise must be >= 0")
        if self.window < 3:
            raise ValueError(f"window must be at least 3 samples, got {self.window}")


def stopping_distance(v: float, dead_s: float, turn_s: float, a: float) -> float:
    """Worst distance the ball covers towards an end before it stands (module docstring).

    Parameters
    ----------
    v
        Velocity towards the end (m/s); negative is away from it.
    dead_s
        Time at full acceleration towards the end before braking starts to act.
    turn_s
        Time over which the acceleration ramps from ``+a`` to ``-a``.
    a
        Largest acceleration either way (m/s^2), > 0.
    """
    v = max(v, 0.0)
    v1 = v + a * dead_s
    return v * dead_s + 0.5 * a * dead_s**2 + v1 * turn_s + a * turn_s**2 / 6.0 + v1 * v1 / (2 * a)


@dataclass(frozen=True, slots=True)
class GuardVerdict:
    """The guard's decision at one tick.

    Attributes
    ----------
    engaged
        The trusted controller holds the plant at this tick.
    entered
        It took over at this tick.
    released
        It handed back at this tick (``engaged`` is then False).
    position, velocity
        The estimate the decision was made on (at the window's mean time).
    clearance
        Smallest distance, over both ends, between the worst stopping point and
        the end (m); below ``margin_m`` it trips.
    """

    engaged: bool
    entered: bool
    released: bool
    position: float
    velocity: float
    clearance: float


class SafetyGuard:
    """Decides each tick whether the trusted local controller must hold the plant.

    Parameters
    ----------
    params
        Limits and margins.
    sample_period_s
        Ts, for the time axis of the velocity fit and the hold.
    """

    def __init__(self, params: GuardParams, sample_period_s: float) -> None:
        if not (math.isfinite(sample_period_s) and sample_period_s > 0.0):
            raise ValueError(f"sample period must be > 0, got {sample_period_s!r}")
        self.params = params
        self._ts = sample_period_s
        self._hold_ticks = math.ceil(params.hold_s / sample_period_s - 1e-9)
        self._samples: deque[tuple[int, float]] = deque(maxlen=params.window)
        self._engaged = False
        self._since = 0  # tick of the last trip
        self.entries = 0
        self.ticks = 0  # ticks the guard held the plant

    @property
    def engaged(self) -> bool:
        """Whether the trusted controller holds the plant (as of the last update)."""
        return self._engaged

    def _estimate(self, k: int) -> tuple[float, float, float, float, float]:
        """Position, velocity, their standard errors, and the estimate's age (s)."""
        samples = self._samples
        n = len(samples)
        sigma = self.params.position_noise_m
        if n < self.params.window:
            _, y = samples[-1]
            return y, 0.0, sigma, 0.0, 0.0
        t_mean = sum(s[0] for s in samples) / n
        y_mean = sum(s[1] for s in samples) / n
        sxx = sum((s[0] - t_mean) ** 2 for s in samples)
        sxy = sum((s[0] - t_mean) * (s[1] - y_mean) for s in samples)
        ts = self._ts
        velocity = sxy / sxx / ts
        return (
            y_mean,
            velocity,
            sigma / math.sqrt(n),
            sigma / math.sqrt(sxx) / ts,
            (k - t_mean) * ts,
        )

    def _clearance(self, p: float, v: float, sp: float, sv: float, age: float) -> float:
        prm = self.params
        z = CONFIDENCE_Z
        dead = age + prm.reaction_time_s
        a = prm.deceleration_m_s2
        turn = prm.turn_time_s
        high = prm.high_end_m - (p + z * sp + stopping_distance(v + z * sv, dead, turn, a))
        low = (p - z * sp - stopping_distance(-v + z * sv, dead, turn, a)) - prm.low_end_m
        return min(high, low)

    def update(self, k: int, y: float) -> GuardVerdict:
        """Judge tick ``k`` on the measurement ``y(k)``; ``k`` increases across calls.

        A non-finite ``y`` is not added to the estimate (the previous samples judge).
        """
        if math.isfinite(y):
            self._samples.append((k, y))
        if not self._samples:
            return GuardVerdict(self._engaged, False, False, math.nan, math.nan, math.nan)
        p, v, sp, sv, age = self._estimate(k)
        clearance = self._clearance(p, v, sp, sv, age)
        prm = self.params
        entered = released = False
        if clearance < prm.margin_m:
            # The hold runs from the last tick judged unsafe.
            self._since = k
            if not self._engaged:
                self._engaged = entered = True
                self.entries += 1
        elif (
            self._engaged
            and k - self._since >= self._hold_ticks
            and (clearance >= prm.release_margin_m)
        ):
            self._engaged = False
            released = True
        if self._engaged:
            self.ticks += 1
        return GuardVerdict(self._engaged, entered, released, p, v, clearance)
