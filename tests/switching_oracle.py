"""A second, independent implementation of Algorithm 2 for one node: the tests' oracle.

It is the per-node controller this project had before the switch policy
(:mod:`cloud_pool.switching`) and the fleet (:mod:`cloud_pool.fleet`) became the one
implementation, trimmed to what the tests use: PID bootstrap with PRBS dither, the excitation
check and its re-checks, the bumpless blend, DDPC with dither, short gaps filled. It shares no
code with the policy or the fleet: it runs one :class:`~cloud_pool.ddpc.controller.DdpcController`
per node on the *reference* predictor (eq. 15 by least squares, not the fleet's Gram path) and
keeps its own mode, blend and check state, so an error in the fleet's batching, in the policy or
in the fast predictor shows up as a difference. It also runs MIMO plants (a decentralised PID:
input i from output i), which the pool does not. Resume after long gaps is not in it (the
fleet's tests check that).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cloud_pool.ddpc.controller import DdpcController
from cloud_pool.switching import prbs
from common.defaults import DDPC_MIN_INNOVATION, DDPC_RIDGE
from common.pid import Pid, PidParams
from common.protocol import Mode


@dataclass(frozen=True)
class OracleParams:
    """Settings; the names are the ``[[nodes]]`` keys'."""

    horizon: int
    columns: int
    lam: float
    pid: tuple[PidParams, ...]
    increment_penalty: float = 0.0
    ridge: float = DDPC_RIDGE
    sample_period: float = 0.02
    dither: float = 0.0
    ddpc_dither: float = 0.0
    dither_seed: int = 0
    blend_samples: int = 25
    min_innovation: float = DDPC_MIN_INNOVATION
    recheck_every: int = 25
    max_gap: int = 5


class OracleController:
    """One node: ``step(k, u, y)`` answers with ``(mode, (N, m) sequence)`` for ``k+1 .. k+N``."""

    def __init__(self, params: OracleParams, reference: float | Sequence[float]) -> None:
        self.p = params
        self.m = len(params.pid)
        self.r = np.broadcast_to(np.asarray(reference, dtype=float), (self.m,)).copy()
        self.ddpc = DdpcController(
            params.horizon, params.columns, self.m, self.m, lam=params.lam,
            increment_penalty=params.increment_penalty, ridge=params.ridge, method="reference",
        )  # fmt: skip
        self.pids = [Pid(pp) for pp in params.pid]
        self.lo = np.array([pp.u_min for pp in params.pid])
        self.hi = np.array([pp.u_max for pp in params.pid])
        self.mode = Mode.PID
        self.blend_done = 0
        self.blending = False
        self.next_check = 0
        self.last_k: int | None = None
        self.last_y = np.zeros(self.m)
        self.sent = np.zeros((params.horizon, self.m))
        self.switched_at: int | None = None

    def dither(self, k: int, amplitude: float) -> np.ndarray:
        n, seed = self.p.horizon, self.p.dither_seed
        rows = [[prbs(k + 1 + i, seed, c) for c in range(self.m)] for i in range(n)]
        return amplitude * np.array(rows)

    def step(self, k: int, u: Sequence[float], y: Sequence[float]) -> tuple[Mode, np.ndarray]:
        uu, yy = np.array(u, dtype=float), np.array(y, dtype=float)
        ts = self.p.sample_period
        dt = ts if self.last_k is None else ts * (k - self.last_k)
        if self.last_k is not None and k > self.last_k + 1:
            missing = k - self.last_k - 1
            assert missing <= self.p.max_gap, "the oracle fills short gaps only"
            for i in range(missing):
                w = (i + 1) / (missing + 1)
                self.ddpc.push(
                    self.sent[min(i, len(self.sent) - 1)], (1 - w) * self.last_y + w * yy
                )
        self.ddpc.push(uu, yy)
        self.last_k, self.last_y = k, yy
        if self.mode is Mode.PID and self.ddpc.ready and k >= self.next_check:
            if self.ddpc.excitation(min_innovation=self.p.min_innovation).sufficient:
                self.mode = Mode.DDPC
                self.blending = self.p.blend_samples > 0
                self.blend_done = 0
                self.switched_at = k
            else:
                self.next_check = k + self.p.recheck_every
        n = self.p.horizon
        if self.mode is Mode.PID:
            pid_u = np.array(
                [c.update(r, float(v), dt) for c, r, v in zip(self.pids, self.r, yy, strict=True)]
            )
            seq = np.clip(np.tile(pid_u, (n, 1)) + self.dither(k, self.p.dither), self.lo, self.hi)
        else:
            seq = np.clip(self.ddpc.compute(self.r), self.lo, self.hi)
            if self.blending:
                pid_u = np.array(
                    [
                        c.update(r, float(v), dt)
                        for c, r, v in zip(self.pids, self.r, yy, strict=True)
                    ]
                )
                ramp = np.minimum(1.0, (self.blend_done + 1 + np.arange(n)) / self.p.blend_samples)
                seq = ramp[:, None] * seq + (1.0 - ramp[:, None]) * pid_u[None, :]
                self.blend_done += 1
                self.blending = self.blend_done < self.p.blend_samples
            seq = np.clip(seq + self.dither(k, self.p.ddpc_dither), self.lo, self.hi)
        self.sent = seq
        return self.mode, seq
