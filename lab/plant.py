"""Plant simulators: the paper's nonlinear ball-beam and a generic discrete LTI plant.

Stdlib only: the simulator runs inside the fake servo drive next to the edge
daemon, which must not import anything heavy. Sans-I/O: nothing here reads a
clock; :meth:`Plant.step` advances the simulation by the ``dt`` it is given,
holding the input constant over it (a zero-order hold, as a drive does).

Ball-beam (Section 5.1 of the paper)
------------------------------------
Eq. (19), with the paper's symbols::

    0 = (J_b/R^2 + m) gamma'' + m g sin(alpha) - m gamma alpha'^2,   alpha = theta d / L

``gamma`` is the ball's distance from the beam's pivot (the ``alpha'^2`` term is
the centrifugal force about the pivot, so it must be measured from there) and
``alpha > 0`` raises the beam's free end, the one the gear's lever lifts, so the
ball rolls back towards the pivot: ``gamma'' = -K theta`` near ``alpha = 0``
with ``K = m d g / (L (J_b/R^2 + m))`` (eq. 21), about 0.70 m/s^2 per rad.

**Sign convention.** The paper's ``theta`` (and ``alpha``) keep their sign and eq. (19)
is evaluated as printed; only the ball's position is measured from the other end.
The simulator's position, its state and its sensor, measure the ball from the lever end::

    y = L - gamma        so that        y'' = +K theta  (linearised)

A positive gear angle lifts the lever end and the ball rolls away from it, so
``y`` grows. With this orientation the paper's positive PID gains
(9.0, 3.0, 7.5) on ``e = r - y`` give negative feedback and the ball settles at
``r = 0.2 m``; with ``y = gamma`` they would push the ball off the beam. Both
ends are end stops: ``y = 0`` (lever end, ``gamma = L``) and ``y = L`` (pivot).

**The input is the commanded gear angle** ``theta_cmd`` in rad. The paper's
text sets "the motor gear angle theta as the control input u", but its
state-space matrix has ``x4' = u``, i.e. makes ``u`` the gear angle's
*acceleration*. A real drive accepts an angle set-point and closes its own
position loop, and the paper's PID gains only make sense against an angle
(``u = theta``: a PD loop around ``y'' = K theta``), so the simulator's input is
the angle command. A servo model turns it into the actual angle: a second-order
loop ``theta'' = wn^2 (theta_cmd - theta) - 2 zeta wn theta'`` with the command
and the angle clamped to ``+-servo_angle_limit`` and the rate to
``+-servo_rate_limit``. :func:`paper_state_space` keeps the paper's matrices as
printed; :func:`linearised_state_space` is the simulator's own linearisation.
"""

from __future__ import annotations

import enum
import math
import random
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

from common.schema import (
    Float,
    Int,
    OneOf,
    Source,
    build,
    check_keys,
    construct,
    load_toml,
    meta,
    validate,
)

#: A matrix as rows of floats (row-major); small enough that pure Python is fine.
Matrix = tuple[tuple[float, ...], ...]


@runtime_checkable
class Plant(Protocol):
    """What the drive, the tests and the demo need from a simulated plant."""

    @property
    def n_inputs(self) -> int:
        """Number of inputs m."""
        ...

    @property
    def n_outputs(self) -> int:
        """Number of measured outputs p."""
        ...

    def output(self) -> tuple[float, ...]:
        """Measured outputs now (idempotent: calling twice gives the same values)."""
        ...

    def step(self, u: Sequence[float], dt: float) -> None:
        """Advance by ``dt`` seconds holding the inputs ``u``."""
        ...

    def reset(self) -> None:
        """Return to the initial state (and re-seed any noise source)."""
        ...


# --------------------------------------------------------------------------- ranges


def _ranged(default: float, lo: float, hi: float, doc: str, *, lo_open: bool = False) -> float:
    """A dataclass field whose allowed range travels in its schema spec."""
    return field(default=default, metadata=meta(Float(lo, hi, lo_open=lo_open), doc))


#: A discrete plant's sample period (s).
_TS = Float(0.0, 3600.0, lo_open=True)
#: The plant file's selector.
_KIND = OneOf(("ball_beam", "lti"))


def _is_number(value: object) -> bool:
    # bool is an int subclass; "true" for a length is a typo, not a number.
    return isinstance(value, int | float) and not isinstance(value, bool)


# --------------------------------------------------------------------------- ball-beam

#: Ball-beam state ``(y, y', theta, theta')``: sensor coordinate ``y = L - gamma``.
_State = tuple[float, float, float, float]


def _shifted(s: _State, k: _State, h: float) -> _State:
    return (s[0] + h * k[0], s[1] + h * k[1], s[2] + h * k[2], s[3] + h * k[3])


@dataclass(frozen=True, slots=True)
class BallBeamParams:
    """Ball-beam parameters: the paper's Table "Symbol description and parameter" plus servo,
    sensor and integration settings chosen here.

    Every field is range-checked on construction by its schema spec
    (:class:`~common.schema.ConfigError`, a :class:`ValueError`, naming the field and
    what is allowed), as a plant file is. SI units throughout; angles in rad.

    Attributes
    ----------
    beam_length : float
        ``L``, length of the beam (m). Paper: 0.4.
    gear_radius : float
        ``d``, radius of the gear (lever arm) (m), below ``beam_length``. Paper: 0.04.
    ball_radius : float
        ``R``, radius of the ball (m). Paper: 0.015.
    ball_inertia : float
        ``J_b``, moment of inertia of the ball (kg m^2). Paper: 9.9e-6.
    ball_mass : float
        ``m``, mass of the ball (kg). Paper: 0.11.
    gravity : float
        ``g`` (m/s^2). Paper: 9.81.
    servo_natural_frequency : float
        ``wn`` of the drive's angle loop (rad/s). 40 rad/s (6.4 Hz, about 0.8 rad per
        20 ms sample) is a typical hobby/industrial servo and is 20x faster than the
        ball loop (about 2 rad/s), so the paper's PID still sees "u = theta".
    servo_damping : float
        ``zeta`` of the drive's angle loop. 0.8: 1.5 % overshoot, no ringing.
    servo_angle_limit : float
        Symmetric limit of the commanded and of the actual gear angle (rad). 45 deg,
        i.e. a beam angle of at most 4.5 deg, where ``sin(alpha) ~ alpha`` still holds.
    servo_rate_limit : float
        Limit of the gear angle rate (rad/s). 10 rad/s (about 0.1 s per 60 deg, a
        common servo rating); a full 0 to 45 deg step at ``wn`` = 40 would peak near
        13 rad/s, so large steps are rate limited, small ones are not.
    noise_std : float
        Standard deviation of the additive Gaussian sensor noise (m); 0 is noise-free.
    quantisation : float
        Sensor quantisation step (m), applied after the noise; 0 is no quantisation.
    seed : int
        Seed of the sensor noise generator (``random.Random``); :meth:`BallBeam.reset`
        re-seeds it, so a run is reproducible.
    initial_position : float
        Ball position ``y`` after reset (m), in ``[0, beam_length]``, at rest, beam level.
    substep : float
        Longest internal RK4 step (s). 1 ms resolves the 40 rad/s servo (``wn h`` =
        0.04, far inside RK4's stability region) and the end-stop impacts.
    """

    beam_length: float = _ranged(0.4, 0.0, 10.0, "Beam length L (m).", lo_open=True)
    gear_radius: float = _ranged(
        0.04, 0.0, 10.0, "Gear radius d (m); below beam_length.", lo_open=True
    )
    ball_radius: float = _ranged(0.015, 0.0, 1.0, "Ball radius R (m).", lo_open=True)
    ball_inertia: float = _ranged(9.9e-6, 0.0, 1.0, "Ball moment of inertia J_b (kg m^2).")
    ball_mass: float = _ranged(0.11, 0.0, 100.0, "Ball mass m (kg).", lo_open=True)
    gravity: float = _ranged(9.81, 0.0, 100.0, "Gravity g (m/s^2).", lo_open=True)
    servo_natural_frequency: float = _ranged(
        40.0, 0.0, 500.0, "Servo angle loop wn (rad/s).", lo_open=True
    )
    servo_damping: float = _ranged(0.8, 0.0, 10.0, "Servo angle loop zeta.", lo_open=True)
    servo_angle_limit: float = _ranged(
        math.radians(45.0), 0.0, math.pi / 2, "Gear angle limit (rad).", lo_open=True
    )
    servo_rate_limit: float = _ranged(
        10.0, 0.0, 1000.0, "Gear angle rate limit (rad/s).", lo_open=True
    )
    noise_std: float = _ranged(0.0, 0.0, 1.0, "Sensor noise standard deviation (m).")
    quantisation: float = _ranged(0.0, 0.0, 1.0, "Sensor quantisation step (m).")
    seed: int = field(default=0, metadata=meta(Int(0, 2**63 - 1), "Sensor noise seed."))
    initial_position: float = _ranged(
        0.1, 0.0, 10.0, "Ball position after reset (m); at most beam_length."
    )
    substep: float = _ranged(0.001, 0.0, 0.01, "Longest RK4 step (s).", lo_open=True)

    def __post_init__(self) -> None:
        validate(self, Source(Path(type(self).__name__)))

    def _check(self) -> Iterator[tuple[str, str]]:
        if self.gear_radius >= self.beam_length:
            yield (
                "gear_radius",
                f"got {self.gear_radius!r}; allowed: below beam_length = {self.beam_length:g}",
            )
        if self.initial_position > self.beam_length:
            yield (
                "initial_position",
                f"got {self.initial_position!r}; allowed: at most beam_length = "
                f"{self.beam_length:g}",
            )

    @property
    def acceleration_gain(self) -> float:
        """``K = m d g / (L (J_b/R^2 + m))`` of eq. (21) (m/s^2 per rad of gear angle)."""
        effective_mass = self.ball_inertia / self.ball_radius**2 + self.ball_mass
        return (
            self.ball_mass * self.gear_radius * self.gravity / (self.beam_length * effective_mass)
        )


class EndStop(enum.Enum):
    """Which end stop the ball rests against, if any."""

    NONE = "none"
    LOW = "low"  # y = 0, the lever end
    HIGH = "high"  # y = L, the pivot end


@dataclass(frozen=True, slots=True)
class ServoStatus:
    """The drive's view of the gear after the last step.

    Attributes
    ----------
    command : float
        Commanded gear angle held over the last step, as given (rad).
    angle : float
        Actual gear angle ``theta`` (rad).
    rate : float
        Actual gear angle rate (rad/s).
    angle_limited : bool
        The command was clamped, or the gear sat at its angle limit, during the last step.
    rate_limited : bool
        The rate limit was active during the last step.
    """

    command: float
    angle: float
    rate: float
    angle_limited: bool
    rate_limited: bool


class BallBeam:
    """The nonlinear ball-beam of eq. (19) behind a servo, with end stops and a noisy sensor.

    See the module docstring for the coordinates: input ``u = (theta_cmd,)`` in rad,
    output ``y = L - gamma`` in m.

    Parameters
    ----------
    params : BallBeamParams, optional
        Physical, servo and sensor parameters; the paper's Table by default.

    Notes
    -----
    Each :meth:`step` is split into equal RK4 substeps no longer than
    ``params.substep``. The servo limits and the end stops are applied as
    projections after every substep (clamp, and zero the velocity pointing into
    the limit): an inelastic stop, exact to first order in the substep.
    """

    def __init__(self, params: BallBeamParams | None = None) -> None:
        self._p = params if params is not None else BallBeamParams()
        self._rng = random.Random()
        self.reset()

    @property
    def params(self) -> BallBeamParams:
        """The parameters this plant was built with."""
        return self._p

    @property
    def n_inputs(self) -> int:
        """One input: the commanded gear angle (rad)."""
        return 1

    @property
    def n_outputs(self) -> int:
        """One output: the measured ball position (m)."""
        return 1

    def reset(self) -> None:
        """Ball at rest at ``initial_position``, beam level, noise generator re-seeded."""
        self._y = self._p.initial_position
        self._y_dot = 0.0
        self._theta = 0.0
        self._theta_dot = 0.0
        self._command = 0.0
        self._angle_limited = False
        self._rate_limited = False
        self._end_stop = EndStop.NONE
        self._end_stop_hits = 0
        self._rng.seed(self._p.seed)
        self._update_stop()
        self._measure()

    def output(self) -> tuple[float, ...]:
        """Measured position ``(y,)`` (m), with the configured noise and quantisation.

        Sampled once at the end of each :meth:`step` (and at :meth:`reset`), so
        repeated calls between steps agree.
        """
        return (self._y_measured,)

    @property
    def true_position(self) -> float:
        """Noise-free ball position ``y = L - gamma`` (m)."""
        return self._y

    @property
    def velocity(self) -> float:
        """Ball velocity ``y'`` (m/s)."""
        return self._y_dot

    @property
    def gear_angle(self) -> float:
        """Actual gear angle ``theta`` (rad)."""
        return self._theta

    @property
    def servo(self) -> ServoStatus:
        """Command, actual angle and rate, and limit flags of the servo."""
        return ServoStatus(
            command=self._command,
            angle=self._theta,
            rate=self._theta_dot,
            angle_limited=self._angle_limited,
            rate_limited=self._rate_limited,
        )

    @property
    def end_stop(self) -> EndStop:
        """The end stop the ball rests against now."""
        return self._end_stop

    @property
    def end_stop_hits(self) -> int:
        """Impacts on either end stop since :meth:`reset`."""
        return self._end_stop_hits

    def step(self, u: Sequence[float], dt: float) -> None:
        """Advance by ``dt`` seconds holding the gear angle command ``u[0]`` (rad).

        Raises
        ------
        ValueError
            ``u`` is not one finite number, or ``dt`` is not finite and positive.
        """
        if len(u) != 1 or not math.isfinite(u[0]):
            raise ValueError(f"u must be one finite gear angle command (rad), got {u!r}")
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        p = self._p
        self._command = float(u[0])
        target = min(max(self._command, -p.servo_angle_limit), p.servo_angle_limit)
        self._angle_limited = target != self._command
        self._rate_limited = False
        n = max(1, math.ceil(dt / p.substep - 1e-9))
        h = dt / n
        for _ in range(n):
            self._rk4(target, h)
            self._project()
        self._measure()

    # ----------------------------------------------------------------- internals

    def _derivatives(self, s: _State, target: float) -> _State:
        y, y_dot, theta, theta_dot = s
        p = self._p
        ratio = p.gear_radius / p.beam_length
        alpha = theta * ratio
        alpha_dot = theta_dot * ratio
        effective_mass = p.ball_inertia / p.ball_radius**2 + p.ball_mass
        # Eq. (19) solved for gamma'' with gamma = L - y (centrifugal alpha'^2 term
        # kept, about the pivot), then y'' = -gamma''.
        gamma_ddot = (
            p.ball_mass * (p.beam_length - y) * alpha_dot**2
            - p.ball_mass * p.gravity * math.sin(alpha)
        ) / effective_mass
        wn = p.servo_natural_frequency
        theta_ddot = wn * wn * (target - theta) - 2.0 * p.servo_damping * wn * theta_dot
        return y_dot, -gamma_ddot, theta_dot, theta_ddot

    def _rk4(self, target: float, h: float) -> None:
        s = (self._y, self._y_dot, self._theta, self._theta_dot)
        k1 = self._derivatives(s, target)
        k2 = self._derivatives(_shifted(s, k1, 0.5 * h), target)
        k3 = self._derivatives(_shifted(s, k2, 0.5 * h), target)
        k4 = self._derivatives(_shifted(s, k3, h), target)
        self._y, self._y_dot, self._theta, self._theta_dot = (
            s[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in range(4)
        )

    def _project(self) -> None:
        p = self._p
        if abs(self._theta_dot) > p.servo_rate_limit:
            self._theta_dot = math.copysign(p.servo_rate_limit, self._theta_dot)
            self._rate_limited = True
        if abs(self._theta) >= p.servo_angle_limit:
            self._theta = math.copysign(p.servo_angle_limit, self._theta)
            if self._theta * self._theta_dot > 0.0:
                self._theta_dot = 0.0
            self._angle_limited = True
        before = self._end_stop
        self._update_stop()
        if self._end_stop is not EndStop.NONE and before is EndStop.NONE:
            self._end_stop_hits += 1

    def _update_stop(self) -> None:
        # Inelastic stops: clamp the ball and drop any velocity pointing into the stop.
        length = self._p.beam_length
        if self._y <= 0.0:
            self._y = 0.0
            self._y_dot = max(self._y_dot, 0.0)
            self._end_stop = EndStop.LOW
        elif self._y >= length:
            self._y = length
            self._y_dot = min(self._y_dot, 0.0)
            self._end_stop = EndStop.HIGH
        else:
            self._end_stop = EndStop.NONE

    def _measure(self) -> None:
        p = self._p
        y = self.true_position
        if p.noise_std > 0.0:
            y += self._rng.gauss(0.0, p.noise_std)
        if p.quantisation > 0.0:
            y = p.quantisation * math.floor(y / p.quantisation + 0.5)
        self._y_measured = y


# --------------------------------------------------------------------------- linear models


@dataclass(frozen=True, slots=True)
class StateSpace:
    """State-space matrices ``(A, B, C, D)``; ``ts`` is None for a continuous-time model.

    Attributes
    ----------
    a, b, c, d : Matrix
        ``n x n``, ``n x m``, ``p x n`` and ``p x m``, row-major.
    ts : float or None
        Sample period (s) of a discrete model, None for ``x' = A x + B u``.
    """

    a: Matrix
    b: Matrix
    c: Matrix
    d: Matrix
    ts: float | None = None


def paper_state_space(params: BallBeamParams | None = None) -> StateSpace:
    """The paper's linearised state-space model (eqs. 20-21), exactly as printed.

    State ``[gamma, gamma', theta, theta']``, output ``gamma``, and, as printed,
    input ``u = theta''`` (the matrix's last row is ``x4' = u``) with
    ``gamma'' = -K theta``. Note that this is *not* the simulator's input or
    output convention; see :func:`linearised_state_space`.
    """
    k = (params if params is not None else BallBeamParams()).acceleration_gain
    return StateSpace(
        a=((0.0, 1.0, 0.0, 0.0), (0.0, 0.0, -k, 0.0), (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 0.0)),
        b=((0.0,), (0.0,), (0.0,), (1.0,)),
        c=((1.0, 0.0, 0.0, 0.0),),
        d=((0.0,),),
    )


def linearised_state_space(params: BallBeamParams | None = None) -> StateSpace:
    """The simulator's linearisation about a level beam with the ball at rest (any position).

    State ``[y, y', theta, theta']``, input ``theta_cmd`` (rad), output ``y`` (m):
    eq. (21) in the sensor coordinate (``y'' = +K theta``) behind the linear servo
    ``theta'' = wn^2 (theta_cmd - theta) - 2 zeta wn theta'``. Valid while no
    servo limit or end stop is active; ``sin(alpha) ~ alpha`` and ``alpha'^2 ~ 0``.
    """
    p = params if params is not None else BallBeamParams()
    k = p.acceleration_gain
    wn = p.servo_natural_frequency
    return StateSpace(
        a=(
            (0.0, 1.0, 0.0, 0.0),
            (0.0, 0.0, k, 0.0),
            (0.0, 0.0, 0.0, 1.0),
            (0.0, 0.0, -wn * wn, -2.0 * p.servo_damping * wn),
        ),
        b=((0.0,), (0.0,), (0.0,), (wn * wn,)),
        c=((1.0, 0.0, 0.0, 0.0),),
        d=((0.0,),),
    )


def _matmul(x: Matrix, y: Matrix) -> Matrix:
    columns = tuple(zip(*y, strict=True))
    return tuple(
        tuple(math.fsum(a * b for a, b in zip(row, col, strict=True)) for col in columns)
        for row in x
    )


def _expm(x: Matrix) -> Matrix:
    """Matrix exponential by scaling and squaring with a Taylor series (small matrices only)."""
    n = len(x)
    norm = max((sum(abs(v) for v in row) for row in x), default=0.0)
    # Scale so that the norm is at most 1/2: 20 Taylor terms then reach double precision.
    squarings = max(0, math.ceil(math.log2(norm)) + 1) if norm > 0.0 else 0
    scaled = tuple(tuple(v / 2.0**squarings for v in row) for row in x)
    identity = tuple(tuple(1.0 if i == j else 0.0 for j in range(n)) for i in range(n))
    result, term = identity, identity
    for order in range(1, 21):
        term = tuple(tuple(v / order for v in row) for row in _matmul(term, scaled))
        result = tuple(
            tuple(a + b for a, b in zip(r, t, strict=True))
            for r, t in zip(result, term, strict=True)
        )
    for _ in range(squarings):
        result = _matmul(result, result)
    return result


def discretise_zoh(model: StateSpace, ts: float) -> StateSpace:
    """Zero-order-hold discretisation of a continuous model with period ``ts``.

    ``[[Ad, Bd], [0, I]] = expm([[A, B], [0, 0]] ts)``; ``C`` and ``D`` are unchanged.

    Raises
    ------
    ValueError
        ``model`` is already discrete, or ``ts`` is not finite and positive.
    """
    if model.ts is not None:
        raise ValueError("model is already discrete")
    if not (math.isfinite(ts) and ts > 0.0):
        raise ValueError(f"ts must be finite and > 0, got {ts!r}")
    n, m = len(model.a), len(model.b[0])
    augmented = tuple(
        tuple(v * ts for v in (*model.a[i], *model.b[i])) if i < n else (0.0,) * (n + m)
        for i in range(n + m)
    )
    phi = _expm(augmented)
    return StateSpace(
        a=tuple(row[:n] for row in phi[:n]),
        b=tuple(row[n:] for row in phi[:n]),
        c=model.c,
        d=model.d,
        ts=ts,
    )


class LtiPlant:
    """A discrete LTI plant ``x(k+1) = A x(k) + B u(k)``, ``y = C x + D u``, any m and p.

    Parameters
    ----------
    a, b, c : sequence of sequences of float
        ``n x n``, ``n x m`` and ``p x n`` matrices, row-major.
    d : sequence of sequences of float, optional
        ``p x m`` feedthrough; zeros (strictly proper) by default.
    ts : float
        Sample period (s): every :meth:`step` must advance by exactly this much.
    x0 : sequence of float, optional
        State after :meth:`reset`; zeros by default.

    Notes
    -----
    The sensor is read before the next input is applied, so :meth:`output` returns
    ``C x + D u_held`` where ``u_held`` is the input of the last :meth:`step`
    (zero after reset): the value still on the hold when the sample is taken.

    Raises
    ------
    ValueError
        A matrix has the wrong shape or a non-finite entry, or ``ts`` is not in (0, 3600]
        (then a :class:`~common.schema.ConfigError` naming ``Ts``).
    """

    def __init__(
        self,
        a: Sequence[Sequence[float]],
        b: Sequence[Sequence[float]],
        c: Sequence[Sequence[float]],
        d: Sequence[Sequence[float]] | None = None,
        *,
        ts: float,
        x0: Sequence[float] | None = None,
    ) -> None:
        self._a = _matrix("A", a, "n x n")
        n = len(self._a)
        if any(len(row) != n for row in self._a):
            raise ValueError(
                f"'A' must be square (n x n), got {n} rows of lengths {_lengths(self._a)}"
            )
        self._b = _matrix("B", b, "n x m", rows=n)
        m = len(self._b[0])
        self._c = _matrix("C", c, "p x n", cols=n)
        p = len(self._c)
        self._d = _matrix("D", d, "p x m", rows=p, cols=m) if d is not None else ((0.0,) * m,) * p
        self._ts = _TS.number(ts, Source(Path(type(self).__name__)), "Ts")
        if x0 is not None and (not isinstance(x0, Sequence) or len(x0) != n):
            raise ValueError(f"'x0' must be a list of n = {n} numbers, got {x0!r}")
        self._x0 = _matrix("x0", [x0], "1 x n", cols=n)[0] if x0 is not None else (0.0,) * n
        self.reset()

    @classmethod
    def from_state_space(cls, model: StateSpace, x0: Sequence[float] | None = None) -> LtiPlant:
        """Plant from a discrete :class:`StateSpace` (e.g. from :func:`discretise_zoh`)."""
        if model.ts is None:
            raise ValueError("model is continuous; discretise it first")
        return cls(model.a, model.b, model.c, model.d, ts=model.ts, x0=x0)

    @property
    def n_inputs(self) -> int:
        """Number of inputs m."""
        return len(self._b[0])

    @property
    def n_outputs(self) -> int:
        """Number of outputs p."""
        return len(self._c)

    @property
    def ts(self) -> float:
        """Sample period (s)."""
        return self._ts

    @property
    def state(self) -> tuple[float, ...]:
        """State x."""
        return self._x

    def reset(self) -> None:
        """State back to ``x0``, held input back to zero."""
        self._x = self._x0
        self._u: tuple[float, ...] = (0.0,) * self.n_inputs

    def output(self) -> tuple[float, ...]:
        """``C x + D u_held``."""
        return tuple(
            math.fsum(
                (
                    *(c * x for c, x in zip(crow, self._x, strict=True)),
                    *(d * u for d, u in zip(drow, self._u, strict=True)),
                )
            )
            for crow, drow in zip(self._c, self._d, strict=True)
        )

    def step(self, u: Sequence[float], dt: float) -> None:
        """Advance one sample holding ``u``.

        Raises
        ------
        ValueError
            ``dt`` is not the plant's period, or ``u`` is not m finite numbers.
        """
        if not math.isclose(dt, self._ts, rel_tol=1e-9, abs_tol=0.0):
            raise ValueError(f"dt must equal the plant's period Ts = {self._ts!r}, got {dt!r}")
        if len(u) != self.n_inputs or not all(math.isfinite(v) for v in u):
            raise ValueError(f"u must be {self.n_inputs} finite numbers, got {u!r}")
        self._u = tuple(float(v) for v in u)
        self._x = tuple(
            math.fsum(
                (
                    *(a * x for a, x in zip(arow, self._x, strict=True)),
                    *(b * v for b, v in zip(brow, self._u, strict=True)),
                )
            )
            for arow, brow in zip(self._a, self._b, strict=True)
        )


def _lengths(rows: Sequence[Sequence[float]]) -> list[int]:
    return [len(row) for row in rows]


def _matrix(
    name: str, value: object, shape: str, *, rows: int | None = None, cols: int | None = None
) -> Matrix:
    """Validate a non-empty rectangular matrix of finite numbers; ``shape`` names its dimensions."""
    dims = f"{rows if rows is not None else 'any'} x {cols if cols is not None else 'any'}"
    shape = f"{shape} = {dims}"
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) == 0:
        raise ValueError(f"'{name}' must be a non-empty list of rows ({shape}), got {value!r}")
    matrix: list[tuple[float, ...]] = []
    for row in value:
        if not isinstance(row, Sequence) or isinstance(row, str) or len(row) == 0:
            raise ValueError(
                f"'{name}' must be a list of non-empty rows ({shape}), got row {row!r}"
            )
        if not all(_is_number(v) and math.isfinite(v) for v in row):
            raise ValueError(f"'{name}' entries must be finite numbers, got row {row!r}")
        matrix.append(tuple(float(v) for v in row))
    width = len(matrix[0])
    if any(len(row) != width for row in matrix):
        raise ValueError(f"'{name}' rows must all have one length, got {_lengths(matrix)}")
    if (rows is not None and len(matrix) != rows) or (cols is not None and width != cols):
        raise ValueError(f"'{name}' must be {shape}, got {len(matrix)} x {width}")
    return tuple(matrix)


# --------------------------------------------------------------------------- configuration


def plant_from_mapping(
    config: Mapping[str, object], source: str = "<mapping>"
) -> BallBeam | LtiPlant:
    """Build a plant from a configuration mapping (the parsed form of a plant file).

    ``kind = "ball_beam"`` takes any :class:`BallBeamParams` field as a key (the
    rest keep the paper's values); ``kind = "lti"`` takes ``A``, ``B``, ``C``,
    ``Ts`` and optionally ``D`` and ``x0``. See ``docs/plant.md``.

    Parameters
    ----------
    config : Mapping[str, object]
        The keys and values.
    source : str
        Where ``config`` came from, named in error messages as a file is.

    Raises
    ------
    ConfigError
        Missing or unknown ``kind``, an unknown key, a wrong type or an out-of-range
        value; the message names ``source``, the key and what is allowed.
    """
    return _plant(dict(config), Source(Path(source)))


def _plant(config: dict[str, object], source: Source) -> BallBeam | LtiPlant:
    if "kind" not in config:
        raise source.error("kind", f"required key missing; allowed: {_KIND.describe()}")
    kind = _KIND.parse(config.pop("kind"), source, "kind")
    if kind == "ball_beam":
        return BallBeam(build(BallBeamParams, config, source))
    check_keys(config, source, "", ("A", "B", "C", "Ts"), ("D", "x0"))
    return construct(
        source,
        "",
        LtiPlant,
        config["A"],
        config["B"],
        config["C"],
        config.get("D"),
        ts=config["Ts"],
        x0=config.get("x0"),
    )


def load_plant(path: str | Path) -> BallBeam | LtiPlant:
    """Build a plant from a TOML plant file (format in ``docs/plant.md``).

    Raises
    ------
    ConfigError
        The file cannot be read, is not valid TOML or describes no valid plant; the
        message names the file, the key and what is allowed.
    """
    source, config = load_toml(path)
    return _plant(config, source)
