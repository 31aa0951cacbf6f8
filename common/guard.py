"""The edge's Simplex safety guard: can the ball still be stopped before an end? (sans-I/O).

Simplex architecture: a complex controller (the cloud's DDPC, or its bootstrap
PID over the network) runs the plant only while a simple, trusted one (the
edge's local PID) could still recover it; the moment that is no longer certain,
the trusted controller takes over, and it hands back only once the plant is
well inside the recoverable region again.

Each tick :meth:`SafetyGuard.update` takes the measured position ``y(k)``, the
command about to be applied, ``u(k)`` (clamped, as the drive will get it), and
the command applied at the previous tick, and answers whether the guard holds
the plant. Stdlib only, no clock: ``k`` is the tick index, times are multiples
of the sample period.

The switching rule (one step of look-ahead)
-------------------------------------------
"If ``u(k)`` is applied for this tick and the trusted controller brakes from the
next tick on, does the ball stop at least ``margin_m`` before either end?" If
not, the trusted controller takes over now, so ``u(k)`` is never applied. Each
tick the previous tick's answer (yes) is what keeps braking from now possible.

The guard is exact about what it knows and worst-case only about what it does
not:

* **The gear.** It follows the commands the edge applied, modelled as a servo
  that starts to follow a command ``reaction_time_s`` after the tick (the
  drive's round trip and the servo's lag ``2 zeta/wn``: the lag a second-order
  loop's step response has on average) and then slews at ``gear_rate_rad_s``
  until it is there (:func:`gear_path`). Before the first command, and over
  ticks the edge skipped, the gear is unknown: it may be anywhere, and the guard
  takes it at the angle limit towards the end it checks.
* **Braking.** From tick ``k + 1`` the command is the actuator's limit away
  from the end, reached in steps of the actuator's rate limit
  (``[actuator] max_rate_rad_s``) when it has one: the gear turns from where it
  is, ``(theta + theta_limit) / rate``, not always the full turn.
* **The ball.** The beam accelerates the ball by ``a(theta) = a_max theta /
  theta_a`` (``deceleration_m_s2`` at ``deceleration_angle_rad``); the angle
  limits come from the actuator's limits. Along the gear's piecewise-linear
  path the ball's motion is piecewise cubic and :func:`farthest_advance`
  integrates it exactly, up to the moment it stands.
* **The estimate** is not known exactly. It starts at the estimate's time (the
  window's mean time, in the past) from the position and velocity widened
  towards the end by :data:`CONFIDENCE_Z` standard errors each.

The guard trips when ``p + z sigma_p + advance(v + z sigma_v) > end - margin_m``
towards either end. Compared with taking ``+a_max`` towards the end over the
whole dead time whatever was commanded, this does not fire while the commands
in force accelerate the ball away from the end, or only gently towards it.

Estimation
----------
``p`` and ``v`` are the least-squares line through the last ``window`` samples
(position at the window's mean time, slope): on a constant acceleration the
slope is the exact velocity at that time, whatever the noise, and its error is
``sigma / sqrt(sum (t - t_c)^2)``. Until ``window`` samples exist the guard
judges the position alone at rest (a run starts with the ball lying still).

Hysteresis
----------
Once tripped the guard holds at least ``hold_s`` after the last tick whose
command it judged unsafe, and until the same condition, with
``release_margin_m`` (> ``margin_m``) in place of ``margin_m``, holds at both
ends for the command the cloud (or the fallback) proposes: a noisy estimate near
the trip line does not chatter, and the plant is handed back only to a command
that keeps it recoverable.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from common import defaults
from common.compensator import ActuatorLimits

#: Standard errors the estimate is widened by (one-sided 3 sigma: 0.13 % per tick).
CONFIDENCE_Z = 3.0

#: Samples older than this many windows are forgotten (a sensor that reports only
#: non-finite values leaves the guard without an estimate, as before the first sample).
_STALE_WINDOWS = 2


@dataclass(frozen=True, slots=True)
class GuardParams:
    """The plant's physical limits as the guard sees them (SI units, sensor coordinate).

    Defaults are the paper's ball-beam (:mod:`common.defaults` says how they follow).
    The gear's angle limits are the actuator's (:class:`SafetyGuard` takes them).

    Attributes
    ----------
    low_end_m, high_end_m
        Positions of the beam's two end stops as the sensor reports them.
    margin_m
        Least distance the predicted stopping point must keep from an end.
    release_margin_m
        The same distance required before the guard hands back (hysteresis).
    deceleration_m_s2
        Acceleration the beam gives the ball at the gear angle
        ``deceleration_angle_rad``, > 0; proportional to the angle below it.
    deceleration_angle_rad
        That gear angle, > 0.
    reaction_time_s
        Lag from reading ``y(k)`` until the gear follows the command of tick
        ``k``: the drive's round trip and the servo's lag ``2 zeta / wn``.
    gear_rate_rad_s
        Fastest the gear turns (the servo's rate limit), > 0.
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
    deceleration_angle_rad: float = defaults.GUARD_DECELERATION_ANGLE_RAD
    reaction_time_s: float = defaults.GUARD_REACTION_TIME_S
    gear_rate_rad_s: float = defaults.GUARD_GEAR_RATE_RAD_S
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
            "deceleration_angle_rad",
            "reaction_time_s",
            "gear_rate_rad_s",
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
        for name in ("deceleration_m_s2", "deceleration_angle_rad", "gear_rate_rad_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if min(self.reaction_time_s, self.position_noise_m, self.hold_s) < 0:
            raise ValueError("times and the noise must be >= 0")
        if self.window < 3:
            raise ValueError(f"window must be at least 3 samples, got {self.window}")

    @property
    def acceleration_per_rad(self) -> float:
        """The ball's acceleration per radian of gear angle (m/s^2/rad)."""
        return self.deceleration_m_s2 / self.deceleration_angle_rad


#: A gear angle over time: ``(t, theta)`` knots, linear between them, constant after the last.
GearPath = list[tuple[float, float]]


def _slew(theta: float, target: float, step: float) -> float:
    """The angle after turning at most ``step`` from ``theta`` towards ``target``."""
    if abs(target - theta) <= step:
        return target
    return theta + math.copysign(step, target - theta)


def gear_path(theta0: float, targets: Sequence[tuple[float, float]], rate: float) -> GearPath:
    """The guard's gear: slews at ``rate`` towards each target in turn.

    Parameters
    ----------
    theta0
        Angle at the first target's time (rad).
    targets
        ``(t, target)``: from time ``t`` the gear heads for ``target``; times
        non-decreasing; the last target holds for ever.
    rate
        Slew rate (rad/s), > 0; ``inf`` jumps.

    Returns
    -------
    GearPath
        Starts at ``(targets[0][0], theta0)``, ends where the gear reaches the last target.
    """
    t, theta = targets[0][0], theta0
    path: GearPath = [(t, theta)]
    for i, (_, target) in enumerate(targets):
        end = targets[i + 1][0] if i + 1 < len(targets) else math.inf
        if end <= t:
            continue
        arrive = t + abs(target - theta) / rate
        if arrive >= end:  # still turning when the next target comes
            theta = _slew(theta, target, rate * (end - t))
            t = end
            path.append((t, theta))
            continue
        if target != theta:
            path.append((arrive, target))
            theta = target
        if math.isfinite(end):
            path.append((end, theta))
        t = end
    return path


def _stationary_points(c2: float, c1: float, c0: float, h: float) -> list[float]:
    """Roots of ``c2 s^2 + c1 s + c0`` in ``(0, h)``."""
    if c2 == 0.0:
        roots = [] if c1 == 0.0 else [-c0 / c1]
    else:
        disc = c1 * c1 - 4.0 * c2 * c0
        if disc < 0.0:
            return []
        # The stable form: no cancellation between -c1 and the root of disc.
        q = -0.5 * (c1 + math.copysign(math.sqrt(disc), c1))
        roots = [q / c2] + ([c0 / q] if q != 0.0 else [])
    return [s for s in roots if 0.0 < s < h]


def farthest_advance(v0: float, t0: float, path: GearPath, gain: float) -> float:
    """Farthest the ball gets towards an end from time ``t0`` on, before it stands.

    Parameters
    ----------
    v0
        Velocity towards the end at ``t0`` (m/s); negative is away from it.
    t0
        Start time, at or after the path's first knot.
    path
        The gear angle (rad, positive accelerates towards the end); its last
        angle must brake (be negative), or the ball is never stopped.
    gain
        Acceleration per radian of gear angle (m/s^2/rad), > 0.

    Returns
    -------
    float
        The largest distance towards the end (m), >= 0; ``inf`` if the final
        angle does not brake.
    """
    # The angle at t0, on the segment that holds it.
    i = 0
    while i + 1 < len(path) and path[i + 1][0] <= t0:
        i += 1
    if i + 1 < len(path) and path[i + 1][0] > path[i][0]:
        (ta, tha), (tb, thb) = path[i], path[i + 1]
        theta = tha + (thb - tha) * (max(t0, ta) - ta) / (tb - ta)
    else:
        theta = path[i][1]
    t, a = t0, gain * theta
    x, v, best = 0.0, v0, 0.0
    for tk, thk in path[i + 1 :]:
        a_next = gain * thk
        h = tk - t
        if h > 0.0:
            jerk = (a_next - a) / h
            for s in _stationary_points(0.5 * jerk, a, v, h):
                best = max(best, x + v * s + a * s * s / 2 + jerk * s**3 / 6)
            x, v = x + v * h + a * h * h / 2 + jerk * h**3 / 6, v + a * h + jerk * h * h / 2
            best = max(best, x)
        t, a = tk, a_next
    # After the last knot the acceleration is constant.
    if v > 0.0:
        return max(best, x + v * v / (-2.0 * a)) if a < 0.0 else math.inf
    return best if a <= 0.0 else math.inf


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
        Smallest distance, over both ends, between the stopping point under the
        proposed command and the end (m); below ``margin_m`` it trips.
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
    limits
        The actuator's limits, as every command is clamped to: the gear's angle
        limits (braking is at the one away from the end) and the command's rate
        limit. They must lie either side of 0, or the guard could not brake.
    sample_period_s
        Ts, for the time axis of the velocity fit, the commands and the hold.
    """

    def __init__(self, params: GuardParams, limits: ActuatorLimits, sample_period_s: float) -> None:
        if not (math.isfinite(sample_period_s) and sample_period_s > 0.0):
            raise ValueError(f"sample period must be > 0, got {sample_period_s!r}")
        if not limits.u_min < 0.0 < limits.u_max:
            raise ValueError(
                f"the guard brakes at the actuator's limits: they must lie either side of 0, "
                f"got [{limits.u_min:g}, {limits.u_max:g}]"
            )
        self.params = params
        self.limits = limits
        self._ts = sample_period_s
        self._gain = params.acceleration_per_rad
        self._lag_ticks = params.reaction_time_s / sample_period_s
        self._hold_ticks = math.ceil(params.hold_s / sample_period_s - 1e-9)
        self._samples: deque[tuple[int, float]] = deque(maxlen=params.window)
        # Commands in force on the gear: (tick from which, command); None = unknown. The
        # first's segment holds the estimate's time; the gear's angle at the moment it
        # starts to act is bounded by ``_gear`` (upper, lower).
        self._commands: deque[tuple[int, float | None]] = deque()
        self._gear = (limits.u_max, limits.u_min)
        self._last_k: int | None = None
        self._engaged = False
        self._since = 0  # tick of the last trip
        self.entries = 0
        self.ticks = 0  # ticks the guard held the plant

    @property
    def engaged(self) -> bool:
        """Whether the trusted controller holds the plant (as of the last update)."""
        return self._engaged

    def _record(self, k: int, previous: float | None) -> None:
        """Append the command applied at the last tick; the gear is unknown over a gap."""
        if previous is not None and not math.isfinite(previous):
            previous = None
        last = self._last_k
        if last is None:
            self._commands.append((k - 1 - math.ceil(self._lag_ticks), None))
            if previous is not None:
                self._commands.append((k - 1, previous))
        else:
            if k <= last:
                raise ValueError(f"tick {k} does not follow tick {last}")
            self._commands.append((last, previous))
            if k > last + 1:
                self._commands.append((last + 1, None))
        self._last_k = k

    def _forget(self, k: int) -> None:
        """Drop stale samples, and the commands that ended before the oldest sample."""
        samples = self._samples
        while samples and samples[0][0] < k - _STALE_WINDOWS * self.params.window:
            samples.popleft()
        oldest = samples[0][0] if samples else k
        commands = self._commands
        lag, step = self._lag_ticks, self.params.gear_rate_rad_s * self._ts
        while len(commands) >= 2 and commands[1][0] + lag <= oldest:
            (j0, u), (j1, _) = commands.popleft(), commands[0]
            hi, lo = self._gear
            span = step * (j1 - j0)
            self._gear = (
                _slew(hi, self.limits.u_max if u is None else u, span),
                _slew(lo, self.limits.u_min if u is None else u, span),
            )

    def _estimate(self, k: int) -> tuple[float, float, float, float, float]:
        """Position, velocity, their standard errors, and the estimate's time (s, <= 0)."""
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
            (t_mean - k) * ts,
        )

    def _advance(self, toward: float, k: int, proposed: float, t_c: float, v: float) -> float:
        """Farthest advance towards the end ``toward`` (+1 high, -1 low) from ``t_c``."""
        limits, ts = self.limits, self._ts
        # Angles as seen from that end: positive accelerates the ball towards it.
        push, brake = (limits.u_max, limits.u_min) if toward > 0 else (-limits.u_min, -limits.u_max)
        theta0 = toward * self._gear[0 if toward > 0 else 1]
        lag = self.params.reaction_time_s
        targets = [
            ((j - k) * ts + lag, push if u is None else toward * u) for j, u in self._commands
        ]
        command = toward * proposed
        targets.append((lag, command))
        # The trusted controller's braking, in steps of the actuator's rate limit.
        step = limits.max_rate * ts
        m = 1
        while command > brake:
            command = max(brake, command - step)
            targets.append((m * ts + lag, command))
            m += 1
        path = gear_path(theta0, targets, self.params.gear_rate_rad_s)
        return farthest_advance(v, t_c, path, self._gain)

    def _clearance(
        self, k: int, proposed: float, p: float, v: float, sp: float, sv: float, t_c: float
    ) -> float:
        prm = self.params
        z = CONFIDENCE_Z
        high = prm.high_end_m - (p + z * sp + self._advance(1.0, k, proposed, t_c, v + z * sv))
        low = p - z * sp - self._advance(-1.0, k, proposed, t_c, -v + z * sv) - prm.low_end_m
        return min(high, low)

    def update(self, k: int, y: float, proposed: float, previous: float | None) -> GuardVerdict:
        """Judge tick ``k``: may ``proposed`` be applied now, given ``y(k)``?

        Parameters
        ----------
        k
            The tick, increasing across calls.
        y
            The measurement ``y(k)``; a non-finite one is not added to the
            estimate (the previous samples judge).
        proposed
            The command about to be applied at tick ``k``, clamped to the
            actuator's limits: the cloud's, or the fallback's.
        previous
            The command applied at the previous call's tick (at ``k - 1`` on the
            first call); ``None`` if none was (the gear is then unknown).

        Raises
        ------
        ValueError
            ``k`` does not increase, or ``proposed`` is not finite.
        """
        if not math.isfinite(proposed):
            raise ValueError(f"proposed command must be finite, got {proposed!r}")
        self._record(k, previous)
        if math.isfinite(y):
            self._samples.append((k, y))
        self._forget(k)
        if not self._samples:
            return GuardVerdict(self._engaged, False, False, math.nan, math.nan, math.nan)
        proposed = min(max(proposed, self.limits.u_min), self.limits.u_max)
        p, v, sp, sv, t_c = self._estimate(k)
        clearance = self._clearance(k, proposed, p, v, sp, sv, t_c)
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
