"""Excitation-gated data selection: the ``j`` columns the predictor learns from.

Why
---
The paper's window slides by one column per sample, so after ``2N + j - 1`` samples at rest it
holds nothing but the dither and the sensor's noise. With a real sensor (about 1 mm of noise, a
0.5 mm ADC step) the least squares then fit ``Lu`` to noise, and a reference step after a rest
can start the wrong way or overshoot by centimetres (docs/ddpc.md, "A real sensor", has the
figures). Longer windows only postpone this. The informative data are the transients — the
bootstrap's, each reference step's — and they should stay until better data replace them.

What
----
:class:`ColumnStore` keeps, per plant, the ``j`` stacked Hankel columns ``[Yp; Up; Uf; Yf]``
that make the Gram matrix, first in first out, and decides for every new column (the one the
sample window just completed) whether it enters. The decision is D-optimal: the new column
``a`` replaces the oldest kept column ``b`` when that does not shrink the information
``det(S)``. With the Cholesky factor ``L`` of ``S + rho I`` and ``a' = L^-1 a``, ``b' = L^-1 b``,
the matrix determinant lemma gives, for ``S + a a^T - b b^T``::

    det ratio = (1 + a'.a') (1 - b'.b') + (a'.b')^2

and the column enters when the ratio is at least 1. At rest the new columns lie in directions
the store already holds (ratio below 1) while the oldest may be a transient (large ``b'.b'``),
so the store keeps the transient; a new transient brings directions the store lacks and enters.
A column older than ``max_age`` samples leaves whatever comes, so a plant that changes while at
rest is relearnt within that time. The factor is the one the last DDPC computation made (the
Gram has changed by few columns since), so the gate costs two triangular solves per sample;
before the first computation (the PID bootstrap) every column enters and the store slides like
the paper's window.

The sample window (:class:`~cloud_pool.ddpc.window.HankelWindow`) still slides every sample: it
forms the new columns and the past vector ``w_p`` of the control law.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg.blas
from numpy.typing import NDArray

from cloud_pool.ddpc.window import Dims, FloatArray, IndexArray

_TRSM = scipy.linalg.blas.dtrsm


class ColumnStore:
    """Per plant, the ``j`` columns of the predictor's data, first in first out, gated.

    Parameters
    ----------
    dims
        The problem's sizes (``j`` columns of ``n_c`` rows).
    n_plants
        ``B``.
    max_age
        A kept column older than this many samples is replaced by the next one, informative
        or not (positive).

    Raises
    ------
    ValueError
        If ``max_age`` is not a positive integer.
    """

    def __init__(self, dims: Dims, n_plants: int, *, max_age: int) -> None:
        if isinstance(max_age, bool) or not isinstance(max_age, int) or max_age < 1:
            raise ValueError(f"max_age must be a positive integer, got {max_age!r}")
        self._dims = dims
        self._max_age = max_age
        self._cols = np.zeros((n_plants, dims.j, dims.n_c))
        self._head = np.zeros(n_plants, dtype=np.intp)  # the oldest kept column
        self._birth = np.zeros((n_plants, dims.j), dtype=np.int64)
        self._clock = np.zeros(n_plants, dtype=np.int64)  # columns offered so far
        self._factor = np.zeros((n_plants, dims.n_c, dims.n_c))  # lower triangle: chol(S+rho I)
        self._has_factor = np.zeros(n_plants, dtype=bool)
        #: Per plant: columns that entered / were kept out by the gate since the store filled.
        self.entered = np.zeros(n_plants, dtype=np.int64)
        self.kept_out = np.zeros(n_plants, dtype=np.int64)

    def fill(self, b: int, columns: FloatArray) -> None:
        """Start plant ``b``'s store with the ``(n_c, j)`` columns of its full window."""
        self._cols[b] = columns.T
        self._head[b] = 0
        self._birth[b] = self._clock[b]
        self._has_factor[b] = False

    def columns(self, b: int) -> FloatArray:
        """``(n_c, j)``: plant ``b``'s kept columns (in store order, not time order)."""
        return np.ascontiguousarray(self._cols[b].T)

    def set_factors(self, idx: IndexArray, factors: FloatArray) -> None:
        """Keep the lower Cholesky factors ``(K, n_c, n_c)`` of ``S + rho I`` just computed."""
        self._factor[idx] = factors
        self._has_factor[idx] = True

    def offer(self, idx: IndexArray, entering: FloatArray) -> tuple[NDArray[np.bool_], FloatArray]:
        """Offer each plant of ``idx`` its newest column (``(K, n_c)`` rows of ``entering``).

        Returns
        -------
        enters, leaving
            Which columns entered, and per plant the column each replaced (rows of plants
            whose column did not enter are unspecified).
        """
        k = idx.size
        enters = np.ones(k, dtype=bool)
        heads = self._head[idx]
        leaving = self._cols[idx, heads]
        clock = self._clock[idx] + 1
        self._clock[idx] = clock
        young = clock - self._birth[idx, heads] < self._max_age
        pair = np.empty((self._dims.n_c, 2))
        for i in np.flatnonzero(young & self._has_factor[idx]):
            pair[:, 0] = entering[i]
            pair[:, 1] = leaving[i]
            w = _TRSM(1.0, self._factor[idx[i]], pair, lower=1)
            aa = float(w[:, 0] @ w[:, 0])
            bb = float(w[:, 1] @ w[:, 1])
            ab = float(w[:, 0] @ w[:, 1])
            enters[i] = (1.0 + aa) * (1.0 - bb) + ab * ab >= 1.0
        moved = idx[enters]
        self._cols[moved, heads[enters]] = entering[enters]
        self._birth[moved, heads[enters]] = clock[enters]
        self._head[moved] = (heads[enters] + 1) % self._dims.j
        self.entered[moved] += 1
        self.kept_out[idx[~enters]] += 1
        return enters, leaving

    def reset(self, idx: IndexArray) -> None:
        """Forget plants ``idx`` (their window was reset)."""
        self._cols[idx] = 0.0
        self._head[idx] = 0
        self._has_factor[idx] = False
        self.entered[idx] = 0
        self.kept_out[idx] = 0
