"""Sliding block-Hankel window of input/output samples for DDPC (paper eqs. 6–11).

Index conventions
-----------------
A sample is the pair ``(u(k), y(k))`` with ``m`` inputs and ``p`` outputs. With ``N`` block
rows and ``j`` columns, the Hankel matrices need exactly ``L = 2N + j - 1`` consecutive
samples: column ``c`` (``c = 0`` oldest) uses the ``2N`` samples ``s_c .. s_c + 2N - 1`` of
the window, where ``s_c`` is the window position of its first sample::

    Yp[:, c] = [y(s_c); ...; y(s_c + N - 1)]            (N p rows)
    Up[:, c] = [u(s_c); ...; u(s_c + N - 1)]            (N m rows)
    Uf[:, c] = [u(s_c + N); ...; u(s_c + 2N - 1)]       (N m rows)
    Yf[:, c] = [y(s_c + N); ...; y(s_c + 2N - 1)]       (N p rows)

so block row ``i`` of ``Up`` is ``[u(i), u(i+1), ..., u(i+j-1)]`` exactly as in eq. (6) and the
last column ends on the newest sample. ``Wp = [Yp; Up]`` (eq. 8) and ``Z = [Wp; Uf]``.

After pushing sample ``k`` the window holds ``k-2N-j+2 .. k``; the newest column is anchored at
``k0 = k-N+1`` (its ``Uf``/``Yf`` part ends with ``u(k)``, ``y(k)``) and :meth:`HankelWindow.past`
returns ``w_p(k+1) = [y(k-N+1); ...; y(k); u(k-N+1); ...; u(k)]``, the past vector of the
sequence that starts at ``k+1`` (see :mod:`cloud_pool.ddpc` for the whole alignment).

The paper's "2N + j" samples (Algorithm 2) count ``u(0) .. u(2N+j-1)`` but its Hankel matrices
stop at ``u(2N+j-2)``; ``2N + j - 1`` is what the matrices use and what is kept here. The fast
DDPC path needs the column that leaves on a push, so it reads column 0 *before* pushing.

Storage is a doubled ring buffer: each sample is written at ``pos`` and ``pos + L`` so the last
``L`` samples are always one contiguous slice, and any Hankel column is one gather of fixed
offsets (:func:`column_layout`) from it; a push costs ``O(m + p)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import ArrayLike, NDArray

from common.defaults import HORIZON_N, WINDOW_J

FloatArray = NDArray[np.float64]
IndexArray = NDArray[np.intp]


def check_dims(n_block_rows: int, n_columns: int, n_inputs: int, n_outputs: int) -> None:
    """Raise ValueError unless every dimension is a positive int.

    Parameters
    ----------
    n_block_rows, n_columns, n_inputs, n_outputs
        ``N``, ``j``, ``m``, ``p``.
    """
    for name, value in (
        ("n_block_rows", n_block_rows),
        ("n_columns", n_columns),
        ("n_inputs", n_inputs),
        ("n_outputs", n_outputs),
    ):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")


def coerce_vector(value: ArrayLike, size: int, name: str) -> FloatArray:
    """Return ``value`` as a finite float vector of length ``size``.

    A scalar is accepted when ``size == 1``.

    Parameters
    ----------
    value
        Scalar or 1-D array-like.
    size
        Required length.
    name
        Used in the error message.

    Raises
    ------
    ValueError
        On a wrong shape or a NaN/inf entry.
    """
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0 and size == 1:
        arr = arr.reshape(1)
    if arr.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def column_layout(n_block_rows: int, n_inputs: int, n_outputs: int) -> IndexArray:
    """Offsets of one stacked Hankel column in sample-major storage.

    Samples are stored as rows ``[y (p values), u (m values)]`` of width ``q = m + p``; the
    stacked column ``[Yp; Up; Uf; Yf][:, c]`` whose first sample is row ``s`` is
    ``flat[s * q + layout]``. The first ``N (p + m)`` offsets give ``w_p`` from the row ``N``
    samples before the end.

    Parameters
    ----------
    n_block_rows, n_inputs, n_outputs
        ``N``, ``m``, ``p``.

    Returns
    -------
    numpy.ndarray
        ``2N(m+p)`` integer offsets.
    """
    n, m, p = n_block_rows, n_inputs, n_outputs
    q = m + p
    rows = np.arange(n)[:, None] * q
    yp = rows + np.arange(p)[None, :]
    up = rows + p + np.arange(m)[None, :]
    return np.concatenate(
        (yp.ravel(), up.ravel(), (up + n * q).ravel(), (yp + n * q).ravel())
    ).astype(np.intp)


@dataclass(frozen=True, slots=True)
class HankelMatrices:
    """Block Hankel matrices of one window (paper eqs. 6–11).

    Attributes
    ----------
    up, uf : numpy.ndarray
        ``Up`` and ``Uf``, shape ``(N m, j)``.
    yp, yf : numpy.ndarray
        ``Yp`` and ``Yf``, shape ``(N p, j)``.
    """

    up: FloatArray
    uf: FloatArray
    yp: FloatArray
    yf: FloatArray

    @property
    def wp(self) -> FloatArray:
        """``Wp = [Yp; Up]``, shape ``(N (p + m), j)`` (eq. 8)."""
        return np.vstack((self.yp, self.up))

    @property
    def z(self) -> FloatArray:
        """``Z = [Wp; Uf]``, the regressor of eq. (14), shape ``(N (p + 2m), j)``."""
        return np.vstack((self.yp, self.up, self.uf))


def hankel_from_rows(
    rows: FloatArray, n_block_rows: int, n_columns: int, n_outputs: int
) -> HankelMatrices:
    """Hankel matrices of ``2N + j - 1`` consecutive sample rows ``[y (p values), u (m values)]``.

    Parameters
    ----------
    rows
        Shape ``(2N + j - 1, p + m)``, oldest first.
    n_block_rows, n_columns, n_outputs
        ``N``, ``j``, ``p``.

    Returns
    -------
    HankelMatrices
        Contiguous copies.
    """
    n, j, p = n_block_rows, n_columns, n_outputs
    m = rows.shape[1] - p
    # view[i, a, c] = x(i + c)[a]: block row i, component a, column c of eq. (6).
    yv = sliding_window_view(rows[:, :p], j, axis=0)
    uv = sliding_window_view(rows[:, p:], j, axis=0)
    return HankelMatrices(
        up=np.ascontiguousarray(uv[:n].reshape(n * m, j)),
        uf=np.ascontiguousarray(uv[n:].reshape(n * m, j)),
        yp=np.ascontiguousarray(yv[:n].reshape(n * p, j)),
        yf=np.ascontiguousarray(yv[n:].reshape(n * p, j)),
    )


class HankelWindow:
    """Ring buffer of the last ``2N + j - 1`` samples and the Hankel matrices built from it.

    Parameters
    ----------
    n_block_rows
        ``N``, block rows of each Hankel matrix (the prediction horizon).
    n_columns
        ``j``, Hankel columns.
    n_inputs, n_outputs
        ``m`` and ``p``.

    Raises
    ------
    ValueError
        If a dimension is not a positive integer.
    """

    def __init__(
        self,
        n_block_rows: int = HORIZON_N,
        n_columns: int = WINDOW_J,
        n_inputs: int = 1,
        n_outputs: int = 1,
    ) -> None:
        check_dims(n_block_rows, n_columns, n_inputs, n_outputs)
        self._n = int(n_block_rows)
        self._j = int(n_columns)
        self._m = int(n_inputs)
        self._p = int(n_outputs)
        self._q = self._m + self._p
        self._cap = 2 * self._n + self._j - 1
        self._buf = np.zeros((2 * self._cap, self._q))
        self._flat = self._buf.reshape(-1)
        self._pos = 0
        self._count = 0
        self._pushed = 0
        self._layout = column_layout(self._n, self._m, self._p)

    @property
    def n_block_rows(self) -> int:
        """``N``."""
        return self._n

    @property
    def n_columns(self) -> int:
        """``j``."""
        return self._j

    @property
    def n_inputs(self) -> int:
        """``m``."""
        return self._m

    @property
    def n_outputs(self) -> int:
        """``p``."""
        return self._p

    @property
    def capacity(self) -> int:
        """Samples the Hankel matrices need, ``2N + j - 1``."""
        return self._cap

    @property
    def n_samples(self) -> int:
        """Samples held now (at most :attr:`capacity`)."""
        return self._count

    @property
    def n_pushed(self) -> int:
        """Samples pushed since construction."""
        return self._pushed

    @property
    def ready(self) -> bool:
        """True once the window holds ``2N + j - 1`` samples (all ``j`` columns exist)."""
        return self._count == self._cap

    @property
    def n_complete_columns(self) -> int:
        """Columns whose ``2N`` samples are all held (``j`` when ready)."""
        return max(0, self._count - 2 * self._n + 1)

    def push(self, u: ArrayLike, y: ArrayLike) -> None:
        """Append sample ``k``: ``y(k)`` measured before ``u(k)`` was applied.

        Parameters
        ----------
        u
            ``u(k)``, shape ``(m,)`` (a scalar when ``m == 1``).
        y
            ``y(k)``, shape ``(p,)`` (a scalar when ``p == 1``).

        Raises
        ------
        ValueError
            On a wrong shape or a non-finite value; the window is left unchanged.
        """
        uu = coerce_vector(u, self._m, "u")
        yy = coerce_vector(y, self._p, "y")
        for row in (self._pos, self._pos + self._cap):
            self._buf[row, : self._p] = yy
            self._buf[row, self._p :] = uu
        self._pos = (self._pos + 1) % self._cap
        self._count = min(self._count + 1, self._cap)
        self._pushed += 1

    def _first_row(self) -> int:
        # Buffer row of the oldest held sample; the held samples are contiguous from it.
        return self._pos + self._cap - self._count

    def samples(self) -> tuple[FloatArray, FloatArray]:
        """Held samples, oldest first.

        Returns
        -------
        u, y : numpy.ndarray
            Copies of shape ``(n_samples, m)`` and ``(n_samples, p)``.
        """
        rows = self._buf[self._first_row() : self._first_row() + self._count]
        return rows[:, self._p :].copy(), rows[:, : self._p].copy()

    def last_input(self) -> FloatArray:
        """``u(k)``, the newest input, shape ``(m,)``.

        Raises
        ------
        RuntimeError
            If nothing has been pushed.
        """
        if self._count == 0:
            raise RuntimeError("no sample has been pushed")
        return self._buf[self._pos + self._cap - 1, self._p :].copy()

    def hankel(self) -> HankelMatrices:
        """Hankel matrices ``Up, Uf, Yp, Yf`` of the full window.

        Raises
        ------
        RuntimeError
            If fewer than ``2N + j - 1`` samples are held.
        """
        if not self.ready:
            raise RuntimeError(
                f"window holds {self._count} of the {self._cap} samples the Hankel matrices need"
            )
        return hankel_from_rows(
            self._buf[self._pos : self._pos + self._cap], self._n, self._j, self._p
        )

    def past(self) -> FloatArray:
        """``w_p = [y(k-N+1); ...; y(k); u(k-N+1); ...; u(k)]`` after sample ``k``.

        Returns
        -------
        numpy.ndarray
            Shape ``(N (p + m),)``, ordered like the rows of ``Wp``.

        Raises
        ------
        RuntimeError
            If fewer than ``N`` samples are held.
        """
        if self._count < self._n:
            raise RuntimeError(f"w_p needs {self._n} samples, window holds {self._count}")
        start = self._pos + self._cap - self._n
        n_w = self._n * self._q
        return self._flat[start * self._q + self._layout[:n_w]]

    def column(self, index: int) -> FloatArray:
        """Stacked column ``[Yp; Up; Uf; Yf][:, index]`` (0 is the oldest).

        Parameters
        ----------
        index
            ``0 <= index < n_complete_columns``.

        Returns
        -------
        numpy.ndarray
            Shape ``(2N (m + p),)``.

        Raises
        ------
        IndexError
            If the column is not complete.
        """
        if not 0 <= index < self.n_complete_columns:
            raise IndexError(
                f"column {index} does not exist ({self.n_complete_columns} complete columns)"
            )
        return self._flat[(self._first_row() + index) * self._q + self._layout]

    def columns(self) -> FloatArray:
        """All complete stacked columns ``[Yp; Up; Uf; Yf]``.

        Returns
        -------
        numpy.ndarray
            Shape ``(2N (m + p), n_complete_columns)``.
        """
        starts = self._first_row() + np.arange(self.n_complete_columns)
        cols: FloatArray = self._flat[starts[None, :] * self._q + self._layout[:, None]]
        return cols
