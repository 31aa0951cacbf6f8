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
#: Chosen on the paper's ball-beam in SI units (m, rad; docs/plant.md) for the family
#: the robustness experiment runs (sensor noise up to 2 mm, starts 15 cm off, slower
#: servos, other balls; docs/ddpc.md, "A real sensor"): N = 20 (0.4 s); j = 400
#: columns, 2N + j - 1 = 439 samples (8.8 s of PID bootstrap), enough for the excitation
#: gate to keep a whole transient; lambda = 1e-3 settles a 5 cm step in about 2 s
#: (1e-4 is faster noise-free but turns a 1 mm sensor's noise into input).
HORIZON_N: Final = 20
WINDOW_J: Final = 400
LAMBDA: Final = 1e-3

#: Delay-aware DDPC (cloud_pool.ddpc.control): the first rows of each sequence are the
#: inputs the edge will already have applied when it arrives, so the rest is optimal given
#: them; with the edge's aligned compensator it is exact, and it degrades least with the
#: round trip (docs/ddpc.md, "Delay").
DDPC_DELAY_AWARE: Final = True

#: Excitation-gated data selection (cloud_pool.ddpc.selection): the predictor learns from the
#: j columns that carry information, the transients, instead of the last j samples; none is
#: kept longer than this, so a plant that changes at rest is relearnt within it.
DDPC_COLUMN_GATE: Final = True
DDPC_COLUMN_MAX_AGE_S: Final = 600.0
#: Cut-off of the 2nd-order Butterworth low-pass on y before it enters the DDPC window and
#: w_p (Hz; 0: off). 8 Hz is 8x the ball loop's bandwidth and passes its transients; it
#: takes a 1 mm sensor's noise off the past vector (docs/ddpc.md, "A real sensor").
DDPC_PREFILTER_HZ: Final = 8.0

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
#: DDPC. The paper has neither (0: off). Without the bootstrap's the closed-loop data do not
#: determine Lu and the pool refuses to switch; the one during DDPC keeps the excitation
#: check meaningful after a rest (docs/demo.md).
BOOTSTRAP_DITHER_RAD: Final = 0.01
DDPC_DITHER_RAD: Final = 0.005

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
#: Most rows a delay-aware node's horizon grows by from its measured round trips (12 Ts =
#: 240 ms at 50 Hz, the longest round trip the delay experiment covers).
DELAY_HORIZON_MAX_EXTRA: Final = 12
