"""The one store of default values.

Every module that needs a default imports it from here, so a value is set in one
place (as python-control keeps its ``defaults``). Times are seconds unless the
name says otherwise.
"""

from __future__ import annotations

from typing import Final

#: Sample period of the loop (the paper's Ts).
SAMPLE_PERIOD_S: Final = 0.02

#: Lifetime of a cloud-side bind after the last authenticated packet (Algorithm 3).
BIND_LIFETIME_S: Final = 130.0
#: Edge re-sends HELLO this often, inside the bind lifetime and the 2-minute NAT
#: floor of RFC 4787 REQ-5.
HELLO_INTERVAL_S: Final = 60.0
#: Edge re-sends HELLO when no reply came for this long (doubled on each retry).
HELLO_RETRY_S: Final = 1.0
#: Upper bound of the HELLO retry backoff.
HELLO_RETRY_MAX_S: Final = 8.0
#: Most binds the cloud keeps; the least recently used is evicted beyond it.
BIND_TABLE_MAX: Final = 4096
#: Replay window width in packets (RFC 6479 style bitmap).
REPLAY_WINDOW: Final = 1024
#: Token bucket on unauthenticated traffic, per source tuple: sustained rate and burst.
UNAUTH_RATE_PER_S: Final = 20.0
UNAUTH_BURST: Final = 40.0
#: Buckets of that limiter: a fixed array indexed by the source's hash, so a
#: flood of spoofed tuples allocates nothing.
UNAUTH_LIMITER_SLOTS: Final = 1024
#: How long the cloud keeps the data of a node whose bind expired (quick resume).
SILENT_NODE_RETENTION_S: Final = 3600.0
#: The cloud pool's operator API socket (systemd's RuntimeDirectory=dpccs).
CONTROL_SOCKET: Final = "/run/dpccs/cloud.sock"

#: Read timeout for one reply of the servo drive (below the sample period).
SERIAL_TIMEOUT_S: Final = 0.005
#: Exchanges the clock-offset filter looks back over (1.28 s at 20 ms).
OFFSET_FILTER_WINDOW: Final = 64

#: DDPC horizon (block rows) and Hankel columns, and the input weight lambda.
#: Tuned on the paper's ball-beam in SI units (m, rad; see docs/plant.md): with
#: lambda = 0.1 the slowest closed-loop pole sits at 0.99996 (a 450 s time
#: constant) and N = 10 (0.2 s) overshoots 43 %; N = 20, lambda = 1e-4 settles a
#: 5 cm step in about 1 s. For a noisy sensor use N = 30, j = 500, lambda = 1e-3.
HORIZON_N: Final = 20
WINDOW_J: Final = 100
LAMBDA: Final = 1e-4

#: Relative ridge of the DDPC least squares: rho = RIDGE * trace(Z Z^T) / rows(Z).
DDPC_RIDGE: Final = 1e-8
#: Pushes between recomputing the DDPC Gram matrix from the window (bounds drift).
DDPC_REFRESH_EVERY: Final = 500
#: Least excitation of Uf beyond Wp (relative to sigma_max(Z)) before switching to DDPC.
DDPC_MIN_INNOVATION: Final = 1e-3

#: Algorithm 2's switch, per node: ticks of the PID-to-DDPC blend, samples between excitation
#: checks while they fail, and the longest run of lost samples filled in (a longer one restarts
#: the bootstrap, or resumes DDPC on the kept predictor).
SWITCH_BLEND_SAMPLES: Final = 25
SWITCH_RECHECK_EVERY: Final = 25
SWITCH_MAX_GAP: Final = 5

#: PRBS dither added by the cloud to the input (rad), during the PID bootstrap and during
#: DDPC. The paper has neither (0: off). A closed loop at rest slowly loses the excitation
#: that determines Lu: on the ball-beam 0.005-0.01 rad keeps a DDPC step from starting the
#: wrong way after seconds at rest (docs/demo.md).
BOOTSTRAP_DITHER_RAD: Final = 0.0
DDPC_DITHER_RAD: Final = 0.0

#: Bootstrap PID of the paper's experiment (parallel form).
PID_KP: Final = 9.0
PID_KI: Final = 3.0
PID_KD: Final = 7.5
#: Derivative filter time constant as a fraction of Kd/Kp (N in Kd*s/(1+s*Kd/(Kp*N))).
PID_DERIVATIVE_FILTER_N: Final = 10.0

#: The paper's reference for the ball position (m).
REFERENCE_M: Final = 0.2

#: The edge's safety guard (common/guard.py), from the paper's ball-beam (docs/plant.md):
#: a 0.4 m beam read from the lever end; at the gear's 45 degrees the beam accelerates the
#: ball by m/(m + J_b/R^2) g sin(d/L theta) = 0.714 * 9.81 * sin(0.1 * 45 deg) = 0.55 m/s^2
#: (about 5/7 g sin for a rolling ball), proportionally less at smaller angles; the gear
#: follows a command after the servo's lag 2 zeta/wn = 0.04 s plus the drive's round trip
#: (below the 5 ms serial timeout) and turns at 10 rad/s. A 1 mm sensor (quantisation
#: included), an 8-sample velocity fit.
GUARD_LOW_END_M: Final = 0.0
GUARD_HIGH_END_M: Final = 0.4
GUARD_MARGIN_M: Final = 0.01
GUARD_RELEASE_MARGIN_M: Final = 0.05
GUARD_DECELERATION_M_S2: Final = 0.55
GUARD_DECELERATION_ANGLE_RAD: Final = 0.785398  # 45 degrees
GUARD_REACTION_TIME_S: Final = 0.045
GUARD_GEAR_RATE_RAD_S: Final = 10.0
GUARD_POSITION_NOISE_M: Final = 0.001
GUARD_WINDOW: Final = 8
GUARD_HOLD_S: Final = 1.0
