"""The multi-step predictor ``y_f = Lw w_p + Lu u_f`` by least squares (paper eqs. 14–15).

Reference path
--------------
:func:`reference_predictor` is eq. (15) literally: ``[Lw Lu] = Yf Z^+`` by an SVD least-squares
solve, or, with ``ridge > 0``, ``Yf Z^T (Z Z^T + rho I)^-1`` by a least-squares solve of the
augmented system ``[Z^T; sqrt(rho) I]``. ``rho = ridge * trace(Z Z^T) / rows(Z)`` -- the ridge is
relative, so it means the same for any signal scale, and both paths use this definition.

Fast path (:class:`GramPredictor`, the default)
-----------------------------------------------
It keeps the Gram matrix ``S = C C^T`` of the stacked columns ``C = [Yp; Up; Uf; Yf]``
(``n_c = 2N(m+p)`` rows). A push adds the new column's outer product and subtracts the leaving
column's: an exact rank-2 change of ``S``, never of a factor (while the window fills nothing is
accumulated; ``S`` is computed exactly when it becomes full). Each (re)computation then does one
Cholesky (LAPACK ``potrf``) of the ``(n_c+1)``-square matrix ``[[S + rho I, v], [v^T, beta]]``
with ``v = [w_p; 0]``. Its factor holds ``R_zz`` and ``R_yz = (Yf Z^T) R_zz^-T``, so
``[Lw Lu] = R_yz R_zz^-1``; its last row is ``R_zz^-1 [w_p; 0]``, so
``Lw w_p = R_yz (R_zz^-1 [w_p; 0])`` comes free, and because ``Uf`` is last in ``Z``,
``Lu = R_yu R_uu^-1`` needs one small ``Nm``-square triangular solve. ``Lw`` is never formed on
the hot path (:meth:`GramPredictor.explicit` forms it on demand).

Numerical behaviour. The rank-1 add/remove of ``S`` has no instability: each step adds rounding
of order ``eps * |c|^2``, so the error grows additively with the steps and is cleared by
recomputing ``S`` from the window every ``refresh_every`` pushes (cost: one ``n_c x j`` product,
~1% of the steps' work at the default), or at once when ``trace(S)`` drops below 1e-3 of its
peak since the last refresh (a decayed transient would leave its rounding behind, large relative
to the new, small ``S``). Refreshes are staggered over the plants so no single step refreshes
them all. The Gram route's forward error is about ``eps * cond(Z Z^T + rho I)``, the square of
the QR route's; the relative ridge caps that condition number at about ``1 + rows(Z) / ridge``,
and with the default ridge the fast path agrees with the reference path to better than 1e-6
relative over 10,000 steps, also when ``j`` is close to ``rows(Z)`` (tests).
Rejected alternatives: updating an economic QR factor loses orthogonality within a few thousand
steps; Sherman-Morrison downdating of ``(Z Z^T)^-1`` cancels catastrophically when the leaving
column carries much of a direction's energy, which is the normal case near ``j ~ 3N``; up/down-
dating a Cholesky factor is ``O(n^2)`` but a sequential loop that numpy runs slower than one
``potrf`` at these sizes, and its hyperbolic downdate is only conditionally stable.

Per plant only ``potrf`` and the small triangular solve (``trsm``) are called, straight into
LAPACK on a cache-sized scratch block (measured faster than numpy's stacked
``cholesky``/``solve``, which copy each matrix column by column); the rest is vectorised over
the plants.
"""

from __future__ import annotations

from typing import Final

import numpy as np
import scipy.linalg
import scipy.linalg.blas
from scipy.linalg import lapack

from cloud_pool.ddpc.selection import ColumnStore
from cloud_pool.ddpc.window import Dims, FloatArray, HankelMatrices, HankelWindow, IndexArray, Slide
from common.defaults import DDPC_REFRESH_EVERY, DDPC_RIDGE

# Recompute the Gram matrix at once when its trace falls below this fraction of its peak.
_TRACE_DROP: Final = 1e-3
_POTRF = lapack.dpotrf
_TRSM = scipy.linalg.blas.dtrsm


def ridge_rho(trace: FloatArray, rows: int, ridge: float) -> FloatArray:
    """Absolute ridge ``rho = ridge * trace(Z Z^T) / rows(Z)`` per plant.

    All-zero data have no scale; any positive ``rho`` then gives the zero predictor.
    """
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
        rho = float(ridge_rho(np.array([np.sum(z * z)]), n_z, ridge)[0])
        lhs = np.vstack((lhs, np.sqrt(rho) * np.eye(n_z)))
        rhs = np.vstack((rhs, np.zeros((n_z, rhs.shape[1]))))
    x = np.linalg.lstsq(lhs, rhs, rcond=None)[0].T
    n_w = hankel.wp.shape[0]
    return np.ascontiguousarray(x[:, :n_w]), np.ascontiguousarray(x[:, n_w:])


def check_options(ridge: float, refresh_every: int, method: str) -> None:
    """Raise ValueError on a bad predictor ``method``, ``ridge`` or ``refresh_every``.

    ``method`` is ``"fast"`` (:class:`GramPredictor`, needs ``ridge > 0``) or ``"reference"``
    (:func:`reference_predictor`, ``ridge >= 0``).
    """
    if method not in ("fast", "reference"):
        raise ValueError(f"method must be 'fast' or 'reference', got {method!r}")
    lowest = 0.0 if method == "reference" else np.finfo(np.float64).eps
    if not (np.isfinite(ridge) and ridge >= lowest):
        raise ValueError(
            f"ridge must be finite and >= {lowest:g} for method {method!r}, got {ridge!r}"
        )
    if isinstance(refresh_every, bool) or not isinstance(refresh_every, int) or refresh_every < 1:
        raise ValueError(f"refresh_every must be a positive integer, got {refresh_every!r}")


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
    dims: Dims,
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
    rho = ridge_rho(diag[:, :n_z].sum(axis=1), n_z, ridge)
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
    dims: Dims,
    ridge: float,
    plant_ids: IndexArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    # Returns Lu (K, Np, Nm), Lw w_p (K, Np) and the factor (see the module docstring).
    a = _factorise(scratch, gram, wp, dims, ridge, plant_ids)
    n_c, n_z, n_w = dims.n_c, dims.n_z, dims.n_w
    lw_wp = np.einsum("kij,kj->ki", a[:, n_z:n_c, :n_z], a[:, n_c, :n_z])
    lu = np.empty((gram.shape[0], dims.n_y, dims.n_u))
    for i in range(gram.shape[0]):
        # Lu R_uu = R_yu: a right-sided triangular solve (BLAS trsm; LAPACK trtrs is 2x slower
        # here because it wants the transposed right-hand side copied).
        lu[i] = _TRSM(1.0, a[i, n_w:n_z, n_w:n_z], a[i, n_z:n_c, n_w:n_z], side=1, lower=1)
    return lu, np.asarray(lw_wp, dtype=np.float64), a


class GramPredictor:
    """The fast path's predictor state of the plants of one :class:`HankelWindow`.

    Per plant: the Gram matrix ``S`` and the cached ``Lu`` and ``Lw w_p``, recomputed only for
    plants that got a sample since they were last asked for.

    Parameters
    ----------
    window
        The window whose data it follows; call :meth:`update` with each of its slides.
    ridge
        Relative ridge ``> 0`` (module docstring).
    refresh_every
        Recompute ``S`` from the window every this many pushes.
    store
        Excitation-gated data selection (:mod:`cloud_pool.ddpc.selection`): ``S`` is the Gram
        of the store's columns, which the gate lets in, instead of the window's last ``j``.
        None: the paper's sliding window.
    """

    def __init__(
        self,
        window: HankelWindow,
        *,
        ridge: float = DDPC_RIDGE,
        refresh_every: int = DDPC_REFRESH_EVERY,
        store: ColumnStore | None = None,
    ) -> None:
        check_options(ridge, refresh_every, "fast")
        d = window.dims
        b = window.n_plants
        self._window = window
        self._store = store
        self._dims = d
        self._b = b
        self._ridge = float(ridge)
        self._refresh_every = refresh_every
        self._gram = np.zeros((b, d.n_c, d.n_c))
        self._diag = self._gram.reshape(b, -1)[:, :: d.n_c + 1]
        self._lu = np.zeros((b, d.n_y, d.n_u))
        self._lw_wp = np.zeros((b, d.n_y))
        self._stale = np.ones(b, dtype=bool)
        self._held = np.zeros(b, dtype=bool)  # the store outlives a window restart (hold)
        self._has_data = np.zeros(b, dtype=bool)  # the store was filled once
        self._since_refresh = np.zeros(b, dtype=np.intp)
        self._peak_trace = np.zeros(b)
        self._n_refreshes = np.zeros(b, dtype=np.intp)
        self._scratch = np.empty((min(d.chunk, b), d.n_c + 1, d.n_c + 1))

    def n_refreshes(self, plant: int = 0) -> int:
        """Gram computations of ``plant`` from the window so far, the first included."""
        return int(self._n_refreshes[plant])

    def update(self, slide: Slide) -> None:
        """Follow one :meth:`HankelWindow.slide`: rank-2 Gram updates, refreshes when due."""
        d = self._dims
        self._stale[slide.pushed] = True
        if slide.filled is not None:
            # Plants still filling need no Gram; one that just filled gets it built exactly.
            for b in slide.filled:
                if self._store is not None and not self._held[b]:
                    self._store.fill(int(b), self._window.columns(int(b)))
                self._held[b] = False
                self._has_data[b] = True
                # Phase b % refresh_every staggers later refreshes of plants that filled together.
                self.refresh(int(b), since=int(b) % self._refresh_every)
        moved = slide.moved
        c_in, c_out = slide.entering, slide.leaving
        every = slide.every
        if self._store is not None and moved.size:
            enters, c_out = self._store.offer(moved, c_in)
            if not enters.all():
                moved, c_in, c_out, every = moved[enters], c_in[enters], c_out[enters], False
        for s in range(0, moved.size, d.chunk):
            # With every plant in natural order, slices avoid gather/scatter copies.
            sel: slice | IndexArray = slice(s, s + d.chunk) if every else moved[s : s + d.chunk]
            self._gram[sel] += _rank2(c_in[s : s + d.chunk], c_out[s : s + d.chunk])
        since = self._since_refresh[moved] + 1
        self._since_refresh[moved] = since
        trace = self._diag[moved, : d.n_z].sum(axis=1)
        peak = np.maximum(self._peak_trace[moved], trace)
        self._peak_trace[moved] = peak
        due = (since >= self._refresh_every) | (trace < _TRACE_DROP * peak)
        if due.any():
            for b in moved[due]:
                self.refresh(int(b))

    def refresh(self, b: int, since: int = 0) -> None:
        """Recompute plant ``b``'s Gram matrix from its data (``since``: the stagger phase)."""
        d = self._dims
        cols = self._window.columns(b) if self._store is None else self._store.columns(b)
        self._gram[b] = cols @ cols.T
        self._since_refresh[b] = since
        self._peak_trace[b] = self._diag[b, : d.n_z].sum()
        self._n_refreshes[b] += 1

    def terms(self, idx: IndexArray) -> tuple[FloatArray, FloatArray]:
        """``(Lu, Lw w_p)`` of the plants ``idx`` (full windows): ``(K, Np, Nm)``, ``(K, Np)``.

        Raises
        ------
        numpy.linalg.LinAlgError
            If a plant's regularised Gram matrix is not positive definite.
        """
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
            lu, lw_wp, factor = _predictor_parts(
                self._scratch, self._gram[sel], self._window.past_rows(part), d, self._ridge, part
            )
            self._lu[sel] = lu
            self._lw_wp[sel] = lw_wp
            if self._store is not None:
                self._store.set_factors(part, factor[:, : d.n_c, : d.n_c])
        self._stale[stale] = False
        return self._lu[idx], self._lw_wp[idx]

    def explicit(self, b: int) -> tuple[FloatArray, FloatArray]:
        """``(Lw, Lu)`` of plant ``b`` (full window) from the same factor as the hot path."""
        d = self._dims
        scratch = np.empty((1, d.n_c + 1, d.n_c + 1))
        idx = np.array([b], dtype=np.intp)
        wp = self._window.past_rows(idx)
        a = _factorise(scratch, self._gram[idx], wp, d, self._ridge, idx)[0]
        r_zz = a[: d.n_z, : d.n_z]
        r_yz = a[d.n_z : d.n_c, : d.n_z]
        x = scipy.linalg.solve_triangular(r_zz, r_yz.T, lower=True, trans="T").T
        return np.ascontiguousarray(x[:, : d.n_w]), np.ascontiguousarray(x[:, d.n_w :])

    def hold(self, idx: IndexArray) -> None:
        """Keep the data of plants ``idx`` whose window restarts (a long gap in their samples).

        With a column store the kept columns are whole trajectories, still valid: the Gram
        matrix stays, and when the new window is full its columns go through the gate
        instead of replacing the store. Without one, the same as :meth:`reset`.
        """
        empty = idx[~self._has_data[idx]] if self._store is not None else idx
        self.reset(empty)
        kept = idx[self._has_data[idx]] if self._store is not None else idx[:0]
        self._held[kept] = True
        self._stale[kept] = True

    def reset(self, idx: IndexArray) -> None:
        """Forget the plants ``idx`` (their window was reset)."""
        self._held[idx] = False
        self._has_data[idx] = False
        if self._store is not None:
            self._store.reset(idx)
        self._gram[idx] = 0.0
        self._peak_trace[idx] = 0.0
        self._stale[idx] = True
