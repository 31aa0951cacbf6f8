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

#: DDPC horizon (block rows) and Hankel columns, and the input weight lambda.
HORIZON_N: Final = 10
WINDOW_J: Final = 100
LAMBDA: Final = 0.1

#: Bootstrap PID of the paper's experiment (parallel form).
PID_KP: Final = 9.0
PID_KI: Final = 3.0
PID_KD: Final = 7.5
#: Derivative filter time constant as a fraction of Kd/Kp (N in Kd*s/(1+s*Kd/(Kp*N))).
PID_DERIVATIVE_FILTER_N: Final = 10.0

#: The paper's reference for the ball position (m).
REFERENCE_M: Final = 0.2
