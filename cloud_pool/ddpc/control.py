"""The control law: eq. (17) with the increment penalty and the delay-aware variant.

With ``b = Lw w_p`` (:mod:`cloud_pool.ddpc.predictor`) and ``r_f`` stacked like ``y_f`` (a
constant or an ``(N, p)`` preview),
``J = |r_f - b - Lu u_f|^2 + lam |u_f|^2 + mu |D u_f - e|^2`` where ``D u_f - e`` stacks
``u(k+1) - u_last, u(k+2) - u(k+1), ...`` (``u_last`` defaults to ``u(k)``, the input applied
last) and ``mu`` is the increment penalty. ``mu = 0`` gives eq. (17),
``u_f = (lam I + Lu^T Lu)^-1 Lu^T (r_f - b)``.

Delay. If the sequence computed from sample ``k`` reaches the edge when it has already applied
(or committed to) ``u(k+1) .. u(k+d)`` from earlier sequences, pass those ``d`` rows as
``committed``: rows ``0 .. d-1`` of the result are exactly them and rows ``d .. N-1`` minimise
the cost given them. The edge's compensator then uses row ``d``. Committed rows are eliminated:
with ``M = Lu^T Lu + lam I + mu D^T D`` and ``g = Lu^T (r_f - b) + mu E0 u_last`` the free part
solves ``M_FF u_F = g_F - M_FC c`` (one ``Nm x Nm`` solve, committed rows pinned by identity rows
so plants with different ``d`` share one batched solve).

:func:`solve_control` is the stacked kernel both controllers call; :func:`control_law` is its
checked one-plant form. For up to four plants the solve is LAPACK ``posv`` per plant (numpy's
stacked solve costs more in wrapping than a few LAPACK calls).
"""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import lapack

from cloud_pool.ddpc.window import Dims, FloatArray, IndexArray, coerce_vector, dims_of
from common.defaults import LAMBDA

# Up to this many plants the control law is solved plant by plant (posv) rather than stacked.
_POSV_PLANTS: Final = 4
_POSV = lapack.dposv


def penalty_matrix(dims: Dims, lam: float, mu: float) -> FloatArray:
    """``lam I + mu D^T D``, ``D`` the block first difference.

    Block row 0 of ``D u_f`` is ``u(k+1) - u_last``.
    """
    n_u, m = dims.n_u, dims.m
    d = np.eye(n_u) - np.eye(n_u, k=-m)
    return np.asarray(lam * np.eye(n_u) + mu * (d.T @ d), dtype=np.float64)


def solve_control(
    lu: FloatArray,
    lw_wp: FloatArray,
    r: FloatArray,
    u_last: FloatArray,
    committed: FloatArray | None,
    n_committed: IndexArray | None,
    dims: Dims,
    penalty: FloatArray,
    mu: float,
) -> FloatArray:
    """Minimise the cost for ``K`` plants at once (unchecked; both controllers call it).

    ``lu`` is ``(K, Np, Nm)``, ``lw_wp`` and ``r`` ``(K, Np)``, ``u_last`` ``(K, m)``,
    ``committed`` ``(K, d, m)`` with ``n_committed`` ``(K,)`` rows used (or both None);
    ``penalty`` is :func:`penalty_matrix` and ``mu`` the increment penalty in it. Returns
    ``(K, N, m)``.

    Raises
    ------
    numpy.linalg.LinAlgError
        If a plant's matrix is singular.
    """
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
    increment_penalty: float = 0.0,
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
    increment_penalty
        ``mu``, weight of ``|u(k+1) - u_last|^2 + sum |u(k+i+1) - u(k+i)|^2``.
    u_last
        Input applied last, shape ``(m,)``; needed when ``increment_penalty > 0``.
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
    dims = dims_of(n, 1, n_inputs, lu_a.shape[0] // n)
    check_weights(lam, increment_penalty)
    if not np.all(np.isfinite(lu_a)):
        raise ValueError("lu must be finite")
    b = coerce_vector(lw_wp, dims.n_y, "lw_wp")
    r = coerce_vector(r_f, dims.n_y, "r_f")
    if u_last is None:
        if increment_penalty > 0.0:
            raise ValueError("u_last is required when increment_penalty > 0")
        last = np.zeros(dims.m)
    else:
        last = coerce_vector(u_last, dims.m, "u_last")
    c, nc = coerce_committed(committed, dims)
    out = solve_control(
        lu_a[None],
        b[None],
        r[None],
        last[None],
        c,
        nc,
        dims,
        penalty_matrix(dims, lam, increment_penalty),
        increment_penalty,
    )
    first: FloatArray = out[0]
    return first


def check_weights(lam: float, increment_penalty: float) -> None:
    """Raise ValueError unless ``lam`` and ``increment_penalty`` are finite, ``>= 0``, not both 0.

    ``u(k+N)`` reaches no predicted output, so ``J`` is singular without an input penalty.
    """
    for name, value in (("lam", lam), ("increment_penalty", increment_penalty)):
        if not (np.isfinite(value) and value >= 0.0):
            raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    if lam == 0.0 and increment_penalty == 0.0:
        raise ValueError(
            "lam or increment_penalty must be > 0: u(k+N) reaches no predicted output, so J "
            "is singular without an input penalty"
        )


def coerce_committed(
    committed: ArrayLike | None, dims: Dims
) -> tuple[FloatArray | None, IndexArray | None]:
    """``committed`` as the ``(1, d, m)`` rows and ``(1,)`` count :func:`solve_control` takes.

    Raises
    ------
    ValueError
        On a wrong shape or a non-finite value.
    """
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


def stack_reference(r_f: ArrayLike, dims: Dims, k: int | None) -> FloatArray:
    """The reference stacked like ``y_f``: ``(N p,)`` (``k`` None) or ``(k, N p)``.

    One plant (``k`` None): a scalar, ``(p,)`` or ``(N, p)``; ``k`` plants: a scalar,
    ``(k, p)`` or ``(k, N, p)``.

    Raises
    ------
    ValueError
        On another shape or a non-finite value.
    """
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
