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
#: Edge: token bucket of the downlink datagrams other than CONTROLs that are
#: authenticated (BIND_REPLY, KEEPALIVE, REJECT, GOODBYE): a cloud that lost the
#: bind REJECTs each sample (50/s at Ts = 20 ms), a flood must not buy more HMACs.
DOWNLINK_VERIFY_RATE_PER_S: Final = 100.0
DOWNLINK_VERIFY_BURST: Final = 20.0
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
