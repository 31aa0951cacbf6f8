"""Data-driven predictive control (paper Section 2, Algorithm 2): predictor, control law, batching.

Time alignment (strictly proper plant, ``y(k) = C x(k)``)
---------------------------------------------------------
The edge measures ``y(k)``, then applies ``u(k)``, and sends the pair as sample ``k``. So
``y(k)`` depends on ``u(.. k-1)`` only. After ``push(u(k), y(k))``:

* the window holds samples ``k-2N-j+2 .. k`` (``2N + j - 1`` of them, :mod:`cloud_pool.hankel`);
  Hankel column ``c = 0 .. j-1`` is anchored at ``k0_c = k-N-j+2+c``: its ``Wp`` part is
  ``w_p(k0_c)`` (samples ``k0_c-N .. k0_c-1``) and its ``Uf``/``Yf`` parts are samples
  ``k0_c .. k0_c+N-1``, as in eqs. (1)–(2) and (9)–(11);
* the current past vector is ``w_p(k+1) = [y(k-N+1); ...; y(k); u(k-N+1); ...; u(k)]``, i.e. the
  anchor of the new sequence is ``k0 = k + 1``;
* :meth:`DdpcController.compute` returns ``u_f(k+1)`` as an ``(N, m)`` array whose row ``i`` is
  ``u(k+1+i)``; the prediction it optimises is ``y_f(k+1) = [y(k+1); ...; y(k+N)]``.

Consequences: ``y(k+1)`` is fixed by ``w_p`` (``u(k)`` is in it), so the first block row of ``Lu``
is ~0, and ``u(k+N)`` reaches no predicted output, so the last block column of ``Lu`` is ~0 and
only ``lam`` (or the increment penalty) sets the last row of the result.

Delay. If the sequence computed from sample ``k`` reaches the edge when it has already applied
(or committed to) ``u(k+1) .. u(k+d)`` from earlier sequences, pass those ``d`` rows as
``committed``: rows ``0 .. d-1`` of the result are exactly them and rows ``d .. N-1`` minimise
eq. (16) given them (closed form, below). The edge's compensator then uses row ``d``.

Control law
-----------
With ``b = Lw w_p`` and ``r_f`` stacked like ``y_f`` (a constant or an ``(N, p)`` preview),
``J = |r_f - b - Lu u_f|^2 + lam |u_f|^2 + mu |D u_f - e|^2`` where ``D u_f - e`` stacks
``u(k+1) - u_last, u(k+2) - u(k+1), ...`` (``u_last`` defaults to ``u(k)``, the input applied
last). ``mu = 0`` gives eq. (17), ``u_f = (lam I + Lu^T Lu)^-1 Lu^T (r_f - b)``. Committed rows
are eliminated: with ``M = Lu^T Lu + lam I + mu D^T D`` and ``g = Lu^T (r_f - b) + mu E0 u_last``
the free part solves ``M_FF u_F = g_F - M_FC c`` (one ``Nm x Nm`` solve, committed rows pinned
by identity rows so plants with different ``d`` share one batched solve).

Predictor: reference and fast path
----------------------------------
:func:`reference_predictor` is eq. (15) literally: ``[Lw Lu] = Yf Z^+`` by an SVD least-squares
solve, or, with ``ridge > 0``, ``Yf Z^T (Z Z^T + rho I)^-1`` by a least-squares solve of the
augmented system ``[Z^T; sqrt(rho) I]``. ``rho = ridge * trace(Z Z^T) / rows(Z)`` -- the ridge is
relative, so it means the same for any signal scale, and both paths use this definition.

The fast path (the default) keeps the Gram matrix ``S = C C^T`` of the stacked columns
``C = [Yp; Up; Uf; Yf]`` (``n_c = 2N(m+p)`` rows). A push adds the new column's outer product
and subtracts the leaving column's: an exact rank-2 change of ``S``, never of a factor (while the
window fills nothing is accumulated; ``S`` is computed exactly when it becomes full). Each
(re)computation then does one Cholesky (LAPACK ``potrf``) of the ``(n_c+1)``-square matrix
``[[S + rho I, v], [v^T, beta]]`` with ``v = [w_p; 0]``. Its factor holds ``R_zz`` and
``R_yz = (Yf Z^T) R_zz^-T``, so ``[Lw Lu] = R_yz R_zz^-1``; its last row is ``R_zz^-1 [w_p; 0]``,
so ``Lw w_p = R_yz (R_zz^-1 [w_p; 0])`` comes free, and because ``Uf`` is last in ``Z``,
``Lu = R_yu R_uu^-1`` needs one small ``Nm``-square triangular solve. ``Lw`` is never formed on
the hot path (:meth:`DdpcController.predictor` forms it on demand).

Numerical behaviour. The rank-1 add/remove of ``S`` has no instability: each step adds rounding
of order ``eps * |c|^2``, so the error grows additively with the steps and is cleared by
recomputing ``S`` from the window every ``refresh_every`` pushes (cost: one ``n_c x j`` product,
~1% of the steps' work at the default), or at once when ``trace(S)`` drops below 1e-3 of its
peak since the last refresh (a decayed transient would leave its rounding behind, large relative
to the new, small ``S``). The Gram route's forward error is about ``eps * cond(Z Z^T + rho I)``,
the square of the QR route's; the relative ridge caps that condition number at about
``1 + rows(Z) / ridge``, and with the default ridge the fast path agrees with the reference path to
better than 1e-6 relative over 10,000 steps, also when ``j`` is close to ``rows(Z)`` (tests).
Rejected alternatives: updating an economic QR factor loses orthogonality within a few thousand
steps; Sherman-Morrison downdating of ``(Z Z^T)^-1`` cancels catastrophically when the leaving
column carries much of a direction's energy, which is the normal case near ``j ~ 3N``; up/down-
dating a Cholesky factor is ``O(n^2)`` but a sequential loop that numpy runs slower than one
``potrf`` at these sizes, and its hyperbolic downdate is only conditionally stable.

:class:`BatchedDdpc` keeps ``B`` plants of one ``(N, j, m, p)`` in stacked arrays: pushes, Gram
updates, ``Lw w_p`` and the control law are single vectorised calls for all plants; only
``potrf`` and the small triangular solve (``trsm``) are called per plant, straight into LAPACK on a
cache-sized scratch block (measured faster than numpy's stacked ``cholesky``/``solve``, which copy
each matrix column by column), and, for up to four plants, the control law's solve (``posv``:
numpy's stacked solve costs more in wrapping than a few LAPACK calls). Both classes run the same
kernels, so their numbers agree. The public methods check their arguments; the fleet, which has
made those checks already, calls unchecked twins (``push_unchecked``, ``compute_unchecked``)
so that a worker cycle with a few due nodes does not pay ``np.unique`` and shape checks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Literal

import numpy as np
import scipy.linalg
import scipy.linalg.blas
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import lapack

from cloud_pool.hankel import (
    FloatArray,
    HankelMatrices,
    HankelWindow,
    IndexArray,
    check_dims,
    coerce_vector,
    column_layout,
    hankel_from_rows,
)
from common.defaults import (
    DDPC_MIN_INNOVATION,
    DDPC_REFRESH_EVERY,
    DDPC_RIDGE,
    HORIZON_N,
    LAMBDA,
    WINDOW_J,
)

# Recompute the Gram matrix at once when its trace falls below this fraction of its peak.
_TRACE_DROP: Final = 1e-3
# Bytes of scratch per factorisation chunk: the chunk stays in the L2 cache.
_CHUNK_BYTES: Final = 2 << 20

# Up to this many plants the control law is solved plant by plant (posv) rather than stacked.
_POSV_PLANTS: Final = 4
_POTRF = lapack.dpotrf
_POSV = lapack.dposv
_SYR2 = scipy.linalg.blas.dsyr2
_TRSM = scipy.linalg.blas.dtrsm


@dataclass(frozen=True, slots=True)
class _Dims:
    # Sizes of one DDPC problem; fields, not properties, because the hot path reads them often.
    n: int
    j: int
    m: int
    p: int
    n_u: int  # rows of Uf (and Up)
    n_y: int  # rows of Yf (and Yp)
    n_w: int  # rows of Wp
    n_z: int  # rows of Z = [Wp; Uf]
    n_c: int  # rows of the stacked column [Yp; Up; Uf; Yf]
    chunk: int  # plants per factorisation chunk


def _dims(n: int, j: int, m: int, p: int) -> _Dims:
    n_u, n_y = n * m, n * p
    n_c = 2 * (n_u + n_y)
    chunk = max(1, _CHUNK_BYTES // (8 * (n_c + 1) ** 2))
    return _Dims(n, j, m, p, n_u, n_y, n_u + n_y, 2 * n_u + n_y, n_c, chunk)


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


def _ridge_rho(trace: FloatArray, rows: int, ridge: float) -> FloatArray:
    # All-zero data have no scale; any positive rho then gives the zero predictor.
    scale = trace * (ridge / rows)
    scale[scale <= 0.0] = ridge
    return scale


def reference_predictor(
    hankel: HankelMatrices, ridge: float = 0.0
) -> tuple[FloatArray, FloatArray]:
    """``[Lw Lu] = Yf [Wp; Uf]^+`` exactly as eqs. (14)–(15), optionally ridge-regularised.

    Parameters
    ----------
    hankel
        Hankel matrices of the window.
    ridge
        Relative ridge ``>= 0``; ``0`` is the plain pseudo-inverse (minimum-norm least squares),
        ``> 0`` solves ``min |Yf - X Z|_F^2 + rho |X|_F^2``, ``rho = ridge trace(Z Z^T) / rows``.

    Returns
    -------
    lw, lu : numpy.ndarray
        Shapes ``(N p, N (p + m))`` and ``(N p, N m)``.

    Raises
    ------
    ValueError
        If ``ridge`` is negative or not finite.
    """
    if not (np.isfinite(ridge) and ridge >= 0.0):
        raise ValueError(f"ridge must be finite and >= 0, got {ridge!r}")
    z = hankel.z
    n_z = z.shape[0]
    lhs, rhs = z.T, hankel.yf.T
    if ridge > 0.0:
        rho = float(_ridge_rho(np.array([np.sum(z * z)]), n_z, ridge)[0])
        lhs = np.vstack((lhs, np.sqrt(rho) * np.eye(n_z)))
        rhs = np.vstack((rhs, np.zeros((n_z, rhs.shape[1]))))
    x = np.linalg.lstsq(lhs, rhs, rcond=None)[0].T
    n_w = hankel.wp.shape[0]
    return np.ascontiguousarray(x[:, :n_w]), np.ascontiguousarray(x[:, n_w:])


def _penalty(dims: _Dims, lam: float, mu: float) -> FloatArray:
    # lam I + mu D^T D, D the block first difference (block row 0 is u(k+1) - u_last).
    n_u, m = dims.n_u, dims.m
    d = np.eye(n_u) - np.eye(n_u, k=-m)
    return np.asarray(lam * np.eye(n_u) + mu * (d.T @ d), dtype=np.float64)


def _control(
    lu: FloatArray,
    lw_wp: FloatArray,
    r: FloatArray,
    u_last: FloatArray,
    committed: FloatArray | None,
    n_committed: IndexArray | None,
    dims: _Dims,
    penalty: FloatArray,
    mu: float,
) -> FloatArray:
    # Stacked over K plants: lu (K, Np, Nm), lw_wp and r (K, Np), u_last (K, m),
    # committed (K, d, m) with n_committed (K,) rows used. Returns (K, N, m).
    k = lu.shape[0]
    if k == 1:  # 2-D products: the stacked forms cost a few us of dispatch each
        mat = (lu[0].T @ lu[0] + penalty)[None]
        g = (lu[0].T @ (r[0] - lw_wp[0]))[None]
    else:
        mat = np.matmul(lu.transpose(0, 2, 1), lu)
        mat += penalty
        g = np.einsum("kij,ki->kj", lu, r - lw_wp)
    if mu != 0.0:
        g[:, : dims.m] += mu * u_last
    if committed is not None and n_committed is not None:
        d = committed.shape[1]
        fixed = np.repeat(np.arange(dims.n)[None, :] < n_committed[:, None], dims.m, axis=1)
        c = np.zeros((k, dims.n_u))
        c[:, : d * dims.m] = committed.reshape(k, d * dims.m)
        c = np.where(fixed, c, 0.0)
        g = np.where(fixed, c, g - np.einsum("kij,kj->ki", mat, c))
        free = ~fixed
        mat *= free[:, :, None] & free[:, None, :]
        mat.reshape(k, -1)[:, :: dims.n_u + 1] += fixed
    if k <= _POSV_PLANTS:
        # Few plants: LAPACK per plant, numpy's stacked solve costs ~10 us of wrapping.
        u = np.empty((k, dims.n_u))
        for i in range(k):
            _, u[i], info = _POSV(mat[i], g[i], lower=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"control law matrix singular (posv info {info})")
    else:
        u = np.linalg.solve(mat, g[:, :, None])[:, :, 0]
    return np.asarray(u.reshape(k, dims.n, dims.m), dtype=np.float64)


def control_law(
    lu: ArrayLike,
    lw_wp: ArrayLike,
    r_f: ArrayLike,
    n_inputs: int = 1,
    *,
    lam: float = LAMBDA,
    increment_weight: float = 0.0,
    u_last: ArrayLike | None = None,
    committed: ArrayLike | None = None,
) -> FloatArray:
    """Minimise eq. (16) (plus the optional increment penalty) in closed form.

    Parameters
    ----------
    lu
        ``Lu``, shape ``(N p, N m)``.
    lw_wp
        ``Lw w_p``, shape ``(N p,)``.
    r_f
        Stacked reference ``[r(k+1); ...; r(k+N)]``, shape ``(N p,)``.
    n_inputs
        ``m``.
    lam
        Input weight ``lambda`` of eq. (16).
    increment_weight
        ``mu``, weight of ``|u(k+1) - u_last|^2 + sum |u(k+i+1) - u(k+i)|^2``.
    u_last
        Input applied last, shape ``(m,)``; needed when ``increment_weight > 0``.
    committed
        ``(d, m)`` inputs already committed for ``u(k+1) .. u(k+d)``.

    Returns
    -------
    numpy.ndarray
        ``(N, m)``; row ``i`` is ``u(k+1+i)``.

    Raises
    ------
    ValueError
        On inconsistent shapes, non-finite values or weights that leave ``J`` singular.
    """
    lu_a = np.asarray(lu, dtype=np.float64)
    if lu_a.ndim != 2 or lu_a.shape[1] % n_inputs:
        raise ValueError(f"lu must be (N p, N m) with m = {n_inputs}, got {lu_a.shape}")
    n = lu_a.shape[1] // n_inputs
    if lu_a.shape[0] % n:
        raise ValueError(f"lu rows {lu_a.shape[0]} are not a multiple of N = {n}")
    dims = _dims(n, 1, n_inputs, lu_a.shape[0] // n)
    _check_weights(lam, increment_weight)
    if not np.all(np.isfinite(lu_a)):
        raise ValueError("lu must be finite")
    b = coerce_vector(lw_wp, dims.n_y, "lw_wp")
    r = coerce_vector(r_f, dims.n_y, "r_f")
    if u_last is None:
        if increment_weight > 0.0:
            raise ValueError("u_last is required when increment_weight > 0")
        last = np.zeros(dims.m)
    else:
        last = coerce_vector(u_last, dims.m, "u_last")
    c, nc = _coerce_committed(committed, dims)
    out = _control(
        lu_a[None],
        b[None],
        r[None],
        last[None],
        c,
        nc,
        dims,
        _penalty(dims, lam, increment_weight),
        increment_weight,
    )
    first: FloatArray = out[0]
    return first


def _check_weights(lam: float, mu: float) -> None:
    for name, value in (("lam", lam), ("increment_weight", mu)):
        if not (np.isfinite(value) and value >= 0.0):
            raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    if lam == 0.0 and mu == 0.0:
        raise ValueError(
            "lam or increment_weight must be > 0: u(k+N) reaches no predicted output, so J "
            "is singular without an input penalty"
        )


def _check_options(ridge: float, refresh_every: int, method: str) -> None:
    if method not in ("fast", "reference"):
        raise ValueError(f"method must be 'fast' or 'reference', got {method!r}")
    lowest = 0.0 if method == "reference" else np.finfo(np.float64).eps
    if not (np.isfinite(ridge) and ridge >= lowest):
        raise ValueError(
            f"ridge must be finite and >= {lowest:g} for method {method!r}, got {ridge!r}"
        )
    if isinstance(refresh_every, bool) or not isinstance(refresh_every, int) or refresh_every < 1:
        raise ValueError(f"refresh_every must be a positive integer, got {refresh_every!r}")


def _coerce_committed(
    committed: ArrayLike | None, dims: _Dims
) -> tuple[FloatArray | None, IndexArray | None]:
    if committed is None:
        return None, None
    c = np.asarray(committed, dtype=np.float64)
    if dims.m == 1 and c.ndim == 1:
        c = c[:, None]
    if c.ndim != 2 or c.shape[1] != dims.m or c.shape[0] > dims.n:
        raise ValueError(f"committed must be (d, {dims.m}) with d <= {dims.n}, got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("committed must be finite")
    return c[None], np.array([c.shape[0]], dtype=np.intp)


def _stack_reference(r_f: ArrayLike, dims: _Dims, k: int | None) -> FloatArray:
    # Per plant (k None): scalar, (p,) or (N, p). Batched: scalar, (k, p) or (k, N, p).
    # Returns (N p,) or (k, N p), stacked like y_f.
    r = np.asarray(r_f, dtype=np.float64)
    lead = () if k is None else (k,)
    if r.ndim == 0:
        out = np.full((*lead, dims.n_y), float(r))
    elif r.shape == (*lead, dims.p):
        out = np.tile(r, (*(1 for _ in lead), dims.n))
    elif r.shape == (*lead, dims.n, dims.p):
        out = r.reshape(*lead, dims.n_y)
    else:
        shapes = f"(), {(*lead, dims.p)} or {(*lead, dims.n, dims.p)}"
        raise ValueError(f"r_f must have shape {shapes}, got {r.shape}")
    if not np.all(np.isfinite(out)):
        raise ValueError("r_f must be finite")
    return np.asarray(out, dtype=np.float64)


def _rank2(c_in: FloatArray, c_out: FloatArray) -> FloatArray:
    # c_in c_in^T - c_out c_out^T for stacked (K, n) columns, as one matmul.
    k, n = c_in.shape
    pair = np.empty((k, n, 2))
    pair[:, :, 0] = c_in
    pair[:, :, 1] = c_out
    signed = np.empty((k, 2, n))
    signed[:, 0] = c_in
    np.negative(c_out, out=signed[:, 1])
    return np.asarray(np.matmul(pair, signed), dtype=np.float64)


def _factorise(
    scratch: FloatArray,
    gram: FloatArray,
    wp: FloatArray,
    dims: _Dims,
    ridge: float,
    plant_ids: IndexArray,
) -> FloatArray:
    # Cholesky, in place in scratch[:K], of [[S + rho I, v], [v^T, beta]] per plant, v = [w_p; 0].
    # beta exceeds v^T (S + rho I)^-1 v <= |v|^2 / rho, so the last pivot is positive; it is unused.
    k = gram.shape[0]
    n_c, n_z, n_w = dims.n_c, dims.n_z, dims.n_w
    a = scratch[:k]
    a[:, :n_c, :n_c] = gram
    diag = a.reshape(k, -1)[:, :: n_c + 2]
    rho = _ridge_rho(diag[:, :n_z].sum(axis=1), n_z, ridge)
    diag[:, :n_c] += rho[:, None]
    a[:, n_c, :n_w] = wp
    a[:, n_c, n_w:n_c] = 0.0
    a[:, n_c, n_c] = 1.0 + 4.0 * np.einsum("kj,kj->k", wp, wp) / rho
    for i in range(k):
        # a[i].T is Fortran-ordered: LAPACK's upper factor there is the C-order lower factor.
        _, info = _POTRF(a[i].T, lower=0, overwrite_a=1, clean=0)
        if info != 0:
            raise np.linalg.LinAlgError(
                f"plant {int(plant_ids[i])}: Gram matrix not positive definite (potrf info "
                f"{info}); data too large or ridge {ridge:g} too small"
            )
    return a


def _predictor_parts(
    scratch: FloatArray,
    gram: FloatArray,
    wp: FloatArray,
    dims: _Dims,
    ridge: float,
    plant_ids: IndexArray,
) -> tuple[FloatArray, FloatArray]:
    # Returns Lu (K, Np, Nm) and Lw w_p (K, Np) from the factor (see the module docstring).
    a = _factorise(scratch, gram, wp, dims, ridge, plant_ids)
    n_c, n_z, n_w = dims.n_c, dims.n_z, dims.n_w
    lw_wp = np.einsum("kij,kj->ki", a[:, n_z:n_c, :n_z], a[:, n_c, :n_z])
    lu = np.empty((gram.shape[0], dims.n_y, dims.n_u))
    for i in range(gram.shape[0]):
        # Lu R_uu = R_yu: a right-sided triangular solve (BLAS trsm; LAPACK trtrs is 2x slower
        # here because it wants the transposed right-hand side copied).
        lu[i] = _TRSM(1.0, a[i, n_w:n_z, n_w:n_z], a[i, n_z:n_c, n_w:n_z], side=1, lower=1)
    return lu, np.asarray(lw_wp, dtype=np.float64)


def _explicit_predictor(
    gram: FloatArray, wp: FloatArray, dims: _Dims, ridge: float
) -> tuple[FloatArray, FloatArray]:
    # [Lw Lu] = R_yz R_zz^-1 from the same factor as the hot path.
    scratch = np.empty((1, dims.n_c + 1, dims.n_c + 1))
    a = _factorise(scratch, gram[None], wp[None], dims, ridge, np.zeros(1, dtype=np.intp))[0]
    r_zz = a[: dims.n_z, : dims.n_z]
    r_yz = a[dims.n_z : dims.n_c, : dims.n_z]
    x = scipy.linalg.solve_triangular(r_zz, r_yz.T, lower=True, trans="T").T
    return np.ascontiguousarray(x[:, : dims.n_w]), np.ascontiguousarray(x[:, dims.n_w :])


class DdpcController:
    """Online DDPC for one plant: push a sample each period, then compute the input sequence.

    Parameters
    ----------
    n_block_rows
        ``N``, horizon and Hankel block rows.
    n_columns
        ``j``, Hankel columns.
    n_inputs, n_outputs
        ``m`` and ``p``.
    lam
        Input weight ``lambda`` of eq. (16).
    increment_weight
        ``mu >= 0``, weight of the input increments (from the last applied input on).
    ridge
        Relative ridge (module docstring); must be ``> 0`` for ``method="fast"``.
    refresh_every
        Recompute the Gram matrix from the window every this many pushes (fast path).
    method
        ``"fast"`` (Gram + Cholesky, the default) or ``"reference"`` (eq. (15) by least squares
        every time, the oracle and the benchmark's baseline).

    Raises
    ------
    ValueError
        On invalid dimensions or options.
    """

    def __init__(
        self,
        n_block_rows: int = HORIZON_N,
        n_columns: int = WINDOW_J,
        n_inputs: int = 1,
        n_outputs: int = 1,
        *,
        lam: float = LAMBDA,
        increment_weight: float = 0.0,
        ridge: float = DDPC_RIDGE,
        refresh_every: int = DDPC_REFRESH_EVERY,
        method: Literal["fast", "reference"] = "fast",
    ) -> None:
        check_dims(n_block_rows, n_columns, n_inputs, n_outputs)
        _check_weights(lam, increment_weight)
        _check_options(ridge, refresh_every, method)
        self._dims = _dims(int(n_block_rows), int(n_columns), int(n_inputs), int(n_outputs))
        self._window = HankelWindow(n_block_rows, n_columns, n_inputs, n_outputs)
        self._method = method
        self._ridge = float(ridge)
        self._mu = float(increment_weight)
        self._penalty = _penalty(self._dims, lam, self._mu)
        self._refresh_every = refresh_every
        n_c = self._dims.n_c
        self._gram = np.zeros((1, n_c, n_c))
        self._gram_diag = self._gram.reshape(-1)[:: n_c + 1]
        self._scratch = np.empty((1, n_c + 1, n_c + 1))
        self._lu = np.zeros((1, self._dims.n_y, self._dims.n_u))
        self._lw_wp = np.zeros((1, self._dims.n_y))
        self._stale = True
        self._since_refresh = 0
        self._peak_trace = 0.0
        self._n_refreshes = 0

    @property
    def window(self) -> HankelWindow:
        """The sample window (read it, do not push to it directly)."""
        return self._window

    @property
    def ready(self) -> bool:
        """True once ``2N + j - 1`` samples are held."""
        return self._window.ready

    @property
    def n_refreshes(self) -> int:
        """Gram computations from the window so far, the first included (fast path)."""
        return self._n_refreshes

    def push(self, u: ArrayLike, y: ArrayLike) -> None:
        """Add sample ``k = (u(k), y(k))``, ``y(k)`` measured before ``u(k)`` was applied.

        Parameters
        ----------
        u
            ``u(k)``, shape ``(m,)`` (scalar when ``m == 1``).
        y
            ``y(k)``, shape ``(p,)`` (scalar when ``p == 1``).

        Raises
        ------
        ValueError
            On a wrong shape or a non-finite value (nothing is changed).
        """
        win = self._window
        if self._method == "reference" or not win.ready:
            win.push(u, y)
            if self._method == "fast" and win.ready:
                self._refresh_gram()  # the Gram is first needed now; build it exactly
        else:
            c_out = win.column(0)
            win.push(u, y)
            c_in = win.column(self._dims.j - 1)
            # In place on the lower triangle (all potrf reads): c_in c_in^T - c_out c_out^T
            # = a b^T + b a^T with a = (c_in + c_out) / 2, b = c_in - c_out.
            _SYR2(1.0, 0.5 * (c_in + c_out), c_in - c_out, a=self._gram[0].T, overwrite_a=1)
            self._since_refresh += 1
            trace = float(self._gram_diag[: self._dims.n_z].sum())
            self._peak_trace = max(self._peak_trace, trace)
            if self._since_refresh >= self._refresh_every or trace < _TRACE_DROP * self._peak_trace:
                self._refresh_gram()
        self._stale = True

    def _refresh_gram(self) -> None:
        cols = self._window.columns()
        self._gram[0] = cols @ cols.T
        self._since_refresh = 0
        self._peak_trace = float(self._gram_diag[: self._dims.n_z].sum())
        self._n_refreshes += 1

    def _refresh_predictor(self) -> None:
        if not self._stale:
            return
        wp = self._window.past()
        if self._method == "fast":
            lu, lw_wp = _predictor_parts(
                self._scratch, self._gram, wp[None], self._dims, self._ridge, np.zeros(1, np.intp)
            )
            self._lu, self._lw_wp = lu, lw_wp
        else:
            lw, lu_ref = reference_predictor(self._window.hankel(), self._ridge)
            self._lu, self._lw_wp = lu_ref[None], (lw @ wp)[None]
        self._stale = False

    def _require_ready(self) -> None:
        if not self.ready:
            raise RuntimeError(
                f"DDPC needs {self._window.capacity} samples, has {self._window.n_samples}"
            )

    def predictor(self) -> tuple[FloatArray, FloatArray]:
        """``(Lw, Lu)`` of the current window, shapes ``(N p, N (p+m))`` and ``(N p, N m)``.

        Raises
        ------
        RuntimeError
            If the window is not full.
        """
        self._require_ready()
        if self._method == "reference":
            return reference_predictor(self._window.hankel(), self._ridge)
        return _explicit_predictor(self._gram[0], self._window.past(), self._dims, self._ridge)

    def prediction_terms(self) -> tuple[FloatArray, FloatArray]:
        """``(Lu, Lw w_p)`` as the control law uses them (cached until the next push).

        Raises
        ------
        RuntimeError
            If the window is not full.
        """
        self._require_ready()
        self._refresh_predictor()
        return self._lu[0].copy(), self._lw_wp[0].copy()

    def compute(
        self,
        r_f: ArrayLike,
        committed: ArrayLike | None = None,
        u_last: ArrayLike | None = None,
    ) -> FloatArray:
        """Optimal input sequence ``u(k+1) .. u(k+N)`` after the latest sample ``k``.

        Parameters
        ----------
        r_f
            Reference: scalar, ``(p,)`` constant or ``(N, p)`` preview of ``r(k+1) .. r(k+N)``.
        committed
            ``(d, m)`` inputs ``u(k+1) .. u(k+d)`` already committed at the edge (delay-aware
            DDPC); a 1-D array is read as ``(d, 1)`` when ``m == 1``.
        u_last
            Input preceding ``u(k+1)`` for the increment penalty; default ``u(k)``.

        Returns
        -------
        numpy.ndarray
            ``(N, m)``; row ``i`` is ``u(k+1+i)``; rows ``< d`` equal ``committed``.

        Raises
        ------
        RuntimeError
            If the window is not full.
        ValueError
            On a wrong shape or a non-finite value.
        """
        self._require_ready()
        d = self._dims
        r = _stack_reference(r_f, d, None)
        last = self._window.last_input() if u_last is None else coerce_vector(u_last, d.m, "u_last")
        c, nc = _coerce_committed(committed, d)
        self._refresh_predictor()
        out: FloatArray = _control(
            self._lu, self._lw_wp, r[None], last[None], c, nc, d, self._penalty, self._mu
        )[0]
        return out

    def excitation(
        self, *, min_innovation: float = DDPC_MIN_INNOVATION, rtol: float | None = None
    ) -> ExcitationReport:
        """:func:`check_excitation` of the current window.

        Raises
        ------
        RuntimeError
            If the window is not full.
        """
        self._require_ready()
        return check_excitation(self._window.hankel(), min_innovation=min_innovation, rtol=rtol)


class BatchedDdpc:
    """``B`` fast-path DDPC controllers of one ``(N, j, m, p)`` advanced by vectorised calls.

    Plants are numbered ``0 .. B-1``. ``plants`` arguments select a subset (distinct indices, in
    the order the row-wise arguments and the results use); ``None`` means all plants in order.
    Gram refreshes are staggered over the plants so no single step refreshes them all.

    Parameters
    ----------
    n_plants
        ``B``.
    n_block_rows, n_columns, n_inputs, n_outputs, lam, increment_weight, ridge, refresh_every
        As for :class:`DdpcController` (fast path).

    Raises
    ------
    ValueError
        On invalid dimensions or options.
    """

    def __init__(
        self,
        n_plants: int,
        n_block_rows: int = HORIZON_N,
        n_columns: int = WINDOW_J,
        n_inputs: int = 1,
        n_outputs: int = 1,
        *,
        lam: float = LAMBDA,
        increment_weight: float = 0.0,
        ridge: float = DDPC_RIDGE,
        refresh_every: int = DDPC_REFRESH_EVERY,
    ) -> None:
        if isinstance(n_plants, bool) or not isinstance(n_plants, int) or n_plants < 1:
            raise ValueError(f"n_plants must be a positive integer, got {n_plants!r}")
        check_dims(n_block_rows, n_columns, n_inputs, n_outputs)
        _check_weights(lam, increment_weight)
        _check_options(ridge, refresh_every, "fast")
        d = _dims(int(n_block_rows), int(n_columns), int(n_inputs), int(n_outputs))
        self._dims = d
        self._b = int(n_plants)
        self._ridge = float(ridge)
        self._mu = float(increment_weight)
        self._penalty = _penalty(d, lam, self._mu)
        self._refresh_every = refresh_every
        self._cap = 2 * d.n + d.j - 1
        self._q = d.m + d.p
        self._buf = np.zeros((self._b, 2 * self._cap, self._q))
        self._flat = self._buf.reshape(-1)
        self._stride = 2 * self._cap * self._q
        self._layout = column_layout(d.n, d.m, d.p)
        self._pos = np.zeros(self._b, dtype=np.intp)
        self._count = np.zeros(self._b, dtype=np.intp)
        self._gram = np.zeros((self._b, d.n_c, d.n_c))
        self._diag = self._gram.reshape(self._b, -1)[:, :: d.n_c + 1]
        self._lu = np.zeros((self._b, d.n_y, d.n_u))
        self._lw_wp = np.zeros((self._b, d.n_y))
        self._stale = np.ones(self._b, dtype=bool)
        self._since_refresh = np.zeros(self._b, dtype=np.intp)
        self._peak_trace = np.zeros(self._b)
        self._scratch = np.empty((min(d.chunk, self._b), d.n_c + 1, d.n_c + 1))

    @property
    def n_plants(self) -> int:
        """``B``."""
        return self._b

    @property
    def ready(self) -> NDArray[np.bool_]:
        """``(B,)``: which plants hold ``2N + j - 1`` samples."""
        return np.asarray(self._count == self._cap)

    def _index(self, plants: ArrayLike | None) -> IndexArray:
        if plants is None:
            return np.arange(self._b, dtype=np.intp)
        idx = np.asarray(plants)
        if idx.ndim != 1 or not (idx.size == 0 or np.issubdtype(idx.dtype, np.integer)):
            raise ValueError(f"plants must be a 1-D integer array, got {idx!r}")
        idx = idx.astype(np.intp)
        if idx.size and (idx.min() < 0 or idx.max() >= self._b):
            raise ValueError(f"plants must be in 0..{self._b - 1}, got {idx.tolist()}")
        if np.unique(idx).size != idx.size:
            raise ValueError(f"plants must be distinct, got {idx.tolist()}")
        return idx

    def _rows(self, value: ArrayLike, k: int, width: int, name: str) -> FloatArray:
        arr = np.asarray(value, dtype=np.float64)
        if width == 1 and arr.shape == (k,):
            arr = arr[:, None]
        if arr.shape != (k, width):
            raise ValueError(f"{name} must have shape ({k}, {width}), got {arr.shape}")
        return arr

    def _gather(self, idx: IndexArray, first_row: IndexArray, offsets: IndexArray) -> FloatArray:
        # Per plant, the values at buffer row first_row (+ offsets in sample-major units).
        base = idx * self._stride + first_row * self._q
        values: FloatArray = self._flat[base[:, None] + offsets[None, :]]
        return values

    def push(self, u: ArrayLike, y: ArrayLike, plants: ArrayLike | None = None) -> None:
        """Add one sample to each selected plant.

        Parameters
        ----------
        u
            ``(K, m)`` inputs ``u(k)`` (``(K,)`` when ``m == 1``).
        y
            ``(K, p)`` outputs ``y(k)``, measured before ``u(k)`` (``(K,)`` when ``p == 1``).
        plants
            ``K`` distinct plant indices; default all.

        Raises
        ------
        ValueError
            On a wrong shape, bad indices or a non-finite value; the message names the plants
            and nothing is changed.
        """
        d = self._dims
        idx = self._index(plants)
        uu = self._rows(u, idx.size, d.m, "u")
        yy = self._rows(y, idx.size, d.p, "y")
        bad = ~(np.isfinite(uu).all(axis=1) & np.isfinite(yy).all(axis=1))
        if bad.any():
            raise ValueError(f"non-finite sample for plants {idx[bad].tolist()}")
        self.push_unchecked(idx, np.concatenate((yy, uu), axis=1), every=plants is None)

    def push_unchecked(self, idx: IndexArray, sample: FloatArray, every: bool = False) -> None:
        """:meth:`push` without its checks, for a caller that has made them (the fleet).

        ``idx`` holds distinct plant indices in range, ``sample`` the finite ``(K, p + m)``
        rows ``[y(k), u(k)]``; ``every`` says ``idx`` is ``0 .. B-1`` in order.
        """
        d = self._dims
        cap = self._cap
        pos = self._pos[idx]
        count = self._count[idx]
        full = count == cap
        filled: IndexArray | None = None
        if full.all():  # the steady state: every window slides
            upd, pos_out = idx, pos
        else:
            upd, pos_out = idx[full], pos[full]
            count = np.minimum(count + 1, cap)
            self._count[idx] = count
            filled = idx[~full & (count == cap)]
        c_out = self._gather(upd, pos_out, self._layout)
        self._buf[idx, pos] = sample
        self._buf[idx, pos + cap] = sample
        pos += 1
        pos[pos == cap] = 0
        self._pos[idx] = pos
        self._stale[idx] = True
        if filled is not None:
            # Plants still filling need no Gram; one that just filled gets it built exactly.
            for b in filled:
                # Phase b % refresh_every staggers later refreshes of plants that filled together.
                self._refresh(int(b), since=int(b) % self._refresh_every)
            pos = pos[full]
        c_in = self._gather(upd, pos + cap - 2 * d.n, self._layout)
        whole = every and upd.size == self._b
        for s in range(0, upd.size, d.chunk):
            # With every plant in natural order, slices avoid gather/scatter copies.
            sel: slice | IndexArray = slice(s, s + d.chunk) if whole else upd[s : s + d.chunk]
            self._gram[sel] += _rank2(c_in[s : s + d.chunk], c_out[s : s + d.chunk])
        since = self._since_refresh[upd] + 1
        self._since_refresh[upd] = since
        trace = self._diag[upd, : d.n_z].sum(axis=1)
        peak = np.maximum(self._peak_trace[upd], trace)
        self._peak_trace[upd] = peak
        due = (since >= self._refresh_every) | (trace < _TRACE_DROP * peak)
        if due.any():
            for b in upd[due]:
                self._refresh(int(b))

    def _refresh(self, b: int, since: int = 0) -> None:
        d = self._dims
        n_cols = int(self._count[b]) - 2 * d.n + 1
        first = self._pos[b] + self._cap - self._count[b] + np.arange(n_cols)
        cols = self._flat[b * self._stride + first[None, :] * self._q + self._layout[:, None]]
        self._gram[b] = cols @ cols.T
        self._since_refresh[b] = since
        self._peak_trace[b] = self._diag[b, : d.n_z].sum()

    def _require_ready(self, idx: IndexArray) -> None:
        not_ready = idx[self._count[idx] != self._cap]
        if not_ready.size:
            raise RuntimeError(f"plants {not_ready.tolist()} hold fewer than {self._cap} samples")

    def _past(self, idx: IndexArray) -> FloatArray:
        d = self._dims
        return self._gather(idx, self._pos[idx] + self._cap - d.n, self._layout[: d.n_w])

    def _refresh_predictors(self, idx: IndexArray) -> None:
        d = self._dims
        stale = idx[self._stale[idx]]
        # A run of consecutive plants (the usual case) is read through views, not gathers.
        run = (
            stale.size > 0
            and stale[-1] - stale[0] == stale.size - 1
            and (stale.size <= 2 or bool(np.all(np.diff(stale) == 1)))
        )
        for s in range(0, stale.size, d.chunk):
            part = stale[s : s + d.chunk]
            sel: slice | IndexArray = slice(part[0], part[-1] + 1) if run else part
            lu, lw_wp = _predictor_parts(
                self._scratch, self._gram[sel], self._past(part), d, self._ridge, part
            )
            self._lu[sel] = lu
            self._lw_wp[sel] = lw_wp
        self._stale[stale] = False

    def compute(
        self,
        r_f: ArrayLike,
        plants: ArrayLike | None = None,
        committed: ArrayLike | None = None,
        n_committed: ArrayLike | None = None,
        u_last: ArrayLike | None = None,
    ) -> FloatArray:
        """Input sequences ``u(k+1) .. u(k+N)`` of the selected plants.

        Parameters
        ----------
        r_f
            Scalar, ``(K, p)`` constant or ``(K, N, p)`` previewed references.
        plants
            ``K`` distinct plant indices; default all.
        committed
            ``(K, d, m)`` committed inputs (``(K, d)`` when ``m == 1``); plant ``i`` uses its
            first ``n_committed[i]`` rows.
        n_committed
            ``(K,)`` integers in ``0 .. d``; default ``d`` for all.
        u_last
            ``(K, m)`` inputs preceding ``u(k+1)``; default each plant's ``u(k)``.

        Returns
        -------
        numpy.ndarray
            ``(K, N, m)``, plant-wise as :meth:`DdpcController.compute`.

        Raises
        ------
        RuntimeError
            If a selected plant's window is not full.
        ValueError
            On a wrong shape, bad indices or a non-finite value.
        """
        d = self._dims
        idx = self._index(plants)
        k = idx.size
        self._require_ready(idx)
        r = _stack_reference(r_f, d, k)
        last: FloatArray | None = None
        if u_last is not None:
            last = self._rows(u_last, k, d.m, "u_last")
            if not np.all(np.isfinite(last)):
                raise ValueError("u_last must be finite")
        c: FloatArray | None = None
        nc: IndexArray | None = None
        if committed is not None:
            c = np.asarray(committed, dtype=np.float64)
            if d.m == 1 and c.ndim == 2:
                c = c[:, :, None]
            if c.ndim != 3 or c.shape[0] != k or c.shape[2] != d.m or c.shape[1] > d.n:
                raise ValueError(
                    f"committed must be ({k}, d, {d.m}) with d <= {d.n}, got {c.shape}"
                )
            if not np.all(np.isfinite(c)):
                raise ValueError("committed must be finite")
            nc = np.full(k, c.shape[1], dtype=np.intp)
            if n_committed is not None:
                nc = np.asarray(n_committed)
                if nc.shape != (k,) or not np.issubdtype(nc.dtype, np.integer):
                    raise ValueError(f"n_committed must be ({k},) integers, got {nc!r}")
                if nc.min(initial=0) < 0 or nc.max(initial=0) > c.shape[1]:
                    raise ValueError(f"n_committed must be in 0..{c.shape[1]}, got {nc.tolist()}")
                nc = nc.astype(np.intp)
        elif n_committed is not None:
            raise ValueError("n_committed given without committed")
        return self.compute_unchecked(idx, r, c, nc, last)

    def compute_unchecked(
        self,
        idx: IndexArray,
        r: FloatArray,
        committed: FloatArray | None = None,
        n_committed: IndexArray | None = None,
        u_last: FloatArray | None = None,
    ) -> FloatArray:
        """:meth:`compute` without its checks, for a caller that has made them (the fleet).

        ``idx`` holds distinct plant indices in range whose windows are full, ``r`` the finite
        ``(K, N p)`` references stacked like ``y_f``, ``committed`` ``(K, d, m)`` finite with
        ``n_committed`` ``(K,)`` intp in ``0 .. d`` (or both None), ``u_last`` ``(K, m)`` finite
        (None: each plant's ``u(k)``).
        """
        d = self._dims
        if u_last is None:
            u_last = self._buf[idx, self._pos[idx] + self._cap - 1, d.p :]
        self._refresh_predictors(idx)
        return _control(
            self._lu[idx], self._lw_wp[idx], r, u_last, committed, n_committed, d, self._penalty,
            self._mu,
        )  # fmt: skip

    def hankel(self, plant: int) -> HankelMatrices:
        """Hankel matrices of one plant's window.

        Raises
        ------
        RuntimeError
            If the plant's window is not full.
        """
        b = int(self._index([plant])[0])
        self._require_ready(np.array([b], dtype=np.intp))
        rows = self._buf[b, self._pos[b] : self._pos[b] + self._cap]
        return hankel_from_rows(rows, self._dims.n, self._dims.j, self._dims.p)

    def predictor(self, plant: int) -> tuple[FloatArray, FloatArray]:
        """``(Lw, Lu)`` of one plant, as :meth:`DdpcController.predictor`.

        Raises
        ------
        RuntimeError
            If the plant's window is not full.
        """
        b = np.array([int(self._index([plant])[0])], dtype=np.intp)
        self._require_ready(b)
        return _explicit_predictor(self._gram[b[0]], self._past(b)[0], self._dims, self._ridge)

    def excitation(
        self,
        plant: int,
        *,
        min_innovation: float = DDPC_MIN_INNOVATION,
        rtol: float | None = None,
    ) -> ExcitationReport:
        """:func:`check_excitation` of one plant's window."""
        return check_excitation(self.hankel(plant), min_innovation=min_innovation, rtol=rtol)

    def reset(self, plants: ArrayLike | None = None) -> None:
        """Forget the selected plants' data (a slot handed to a new plant starts empty).

        Parameters
        ----------
        plants
            Plant indices; default all.
        """
        idx = self._index(plants)
        self._buf[idx] = 0.0
        self._pos[idx] = 0
        self._count[idx] = 0
        self._gram[idx] = 0.0
        self._peak_trace[idx] = 0.0
        self._stale[idx] = True
