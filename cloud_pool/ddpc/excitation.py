"""The excitation check: do the window's data determine the predictor? (Algorithm 2's switch test)

The paper switches from the PID to DDPC once ``2N + j`` samples exist. That count is necessary
but not sufficient: a PID's next input is nearly a function of the past data, so closed-loop
data without dither leave ``Lu`` undetermined. :func:`check_excitation` measures the rank of the
inputs and how far ``Uf`` is excited beyond the row space of ``Wp``; the switch policy
(:mod:`cloud_pool.switching`) switches only when it says ``sufficient``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cloud_pool.ddpc.window import FloatArray, HankelMatrices
from common.defaults import DDPC_MIN_INNOVATION


@dataclass(frozen=True, slots=True)
class ExcitationReport:
    """How well the window's data determine the predictor (see :func:`check_excitation`).

    Attributes
    ----------
    sufficient
        True when the inputs are persistently exciting and ``Uf`` is excited beyond ``Wp``.
    rank, n_rows
        Numerical rank of ``Z = [Wp; Uf]`` and its number of rows ``N (p + 2m)``. Noise-free data
        of an order-``n`` plant give ``rank = 2Nm + n < n_rows``, which is fine.
    cond
        ``sigma_max / sigma_min`` of ``Z`` (``inf`` when rank deficient or ``j < n_rows``).
    input_rank, input_rows
        Rank and row count ``2Nm`` of ``[Up; Uf]``.
    innovation
        Smallest singular value of ``Uf`` after projecting out the row space of ``Wp``, over
        ``sigma_max(Z)``. It is ~0 when the future inputs are a function of the past data
        (closed loop without dither), and it bounds how well ``Lu`` is determined.
    reason
        One line for a log or a refusal message.
    """

    sufficient: bool
    rank: int
    n_rows: int
    cond: float
    input_rank: int
    input_rows: int
    innovation: float
    reason: str


def check_excitation(
    hankel: HankelMatrices,
    *,
    min_innovation: float = DDPC_MIN_INNOVATION,
    rtol: float | None = None,
) -> ExcitationReport:
    """Rank and conditioning of ``[Wp; Uf]``: may the controller switch to DDPC?

    Parameters
    ----------
    hankel
        The window's Hankel matrices.
    min_innovation
        Least :attr:`ExcitationReport.innovation` accepted.
    rtol
        Relative singular-value threshold for the ranks; default ``max(shape) * eps``.

    Returns
    -------
    ExcitationReport
    """
    z = hankel.z
    n_z, j = z.shape
    n_u = hankel.uf.shape[0]
    eps = float(np.finfo(np.float64).eps)

    def svals(a: FloatArray) -> FloatArray:
        return np.asarray(np.linalg.svd(a, compute_uv=False), dtype=np.float64)

    def rank_of(s: FloatArray, shape: tuple[int, ...]) -> int:
        if s.size == 0 or s[0] == 0.0:
            return 0
        tol = (rtol if rtol is not None else max(shape) * eps) * s[0]
        return int(np.count_nonzero(s > tol))

    s_z = svals(z)
    smax = float(s_z[0])
    rank = rank_of(s_z, z.shape)
    cond = smax / float(s_z[-1]) if j >= n_z and rank == n_z else float("inf")
    inputs = np.vstack((hankel.up, hankel.uf))
    input_rank = rank_of(svals(inputs), inputs.shape)

    innovation = 0.0
    if smax > 0.0:
        _, s_w, vt = np.linalg.svd(hankel.wp, full_matrices=False)
        basis = vt[: rank_of(s_w, hankel.wp.shape)]
        resid = hankel.uf - (hankel.uf @ basis.T) @ basis
        s_r = svals(resid)
        if s_r.size == n_u:
            innovation = float(s_r[-1]) / smax

    if input_rank < inputs.shape[0]:
        reason = f"inputs not persistently exciting: rank [Up; Uf] = {input_rank} < {2 * n_u}"
    elif innovation < min_innovation:
        reason = (
            f"Uf barely excited beyond Wp: innovation {innovation:.3g} < {min_innovation:.3g}"
            " (closed-loop data without dither?)"
        )
    else:
        reason = f"ok: rank {rank}/{n_z}, cond {cond:.3g}, innovation {innovation:.3g}"
    return ExcitationReport(
        sufficient=reason.startswith("ok"),
        rank=rank,
        n_rows=n_z,
        cond=cond,
        input_rank=input_rank,
        input_rows=inputs.shape[0],
        innovation=innovation,
        reason=reason,
    )
