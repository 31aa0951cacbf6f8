"""The sliding block-Hankel window of input/output samples (paper eqs. 6–11), for B plants.

Index conventions
-----------------
A sample is the pair ``(u(k), y(k))`` with ``m`` inputs and ``p`` outputs. With ``N`` block
rows (the horizon) and ``j`` columns, the Hankel matrices need exactly ``L = 2N + j - 1``
consecutive samples: column ``c`` (``c = 0`` oldest) uses the ``2N`` samples ``s_c .. s_c + 2N - 1``
of the window, where ``s_c`` is the window position of its first sample::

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
stop at ``u(2N+j-2)``; ``2N + j - 1`` is what the matrices use and what is kept here.

Storage: one doubled ring buffer per plant, all plants in one ``(B, 2L, p + m)`` array. Each
sample is written at ``pos`` and ``pos + L`` so the last ``L`` samples are always one contiguous
slice, and any Hankel column is one gather of fixed offsets (:func:`column_layout`) from it; a
push of one sample to each of ``K`` plants is a few vectorised calls. :meth:`HankelWindow.slide`
returns the column that leaves and the one that enters, which the predictor's Gram update
(:mod:`cloud_pool.ddpc.predictor`) needs. The single-plant controller is the ``B = 1`` case.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, NamedTuple

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import ArrayLike, NDArray

from common.defaults import HORIZON_N, WINDOW_J

FloatArray = NDArray[np.float64]
IndexArray = NDArray[np.intp]

# Bytes of scratch per factorisation chunk: the chunk stays in the L2 cache.
_CHUNK_BYTES: Final = 2 << 20


@dataclass(frozen=True, slots=True)
class Dims:
    """Sizes of one DDPC problem ``(N, j, m, p)``.

    Fields, not properties, because the hot path reads them often.
    """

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


def dims_of(horizon: int, columns: int, n_inputs: int, n_outputs: int) -> Dims:
    """The :class:`Dims` of ``N = horizon``, ``j = columns``, ``m``, ``p`` (unchecked)."""
    n, m, p = horizon, n_inputs, n_outputs
    n_u, n_y = n * m, n * p
    n_c = 2 * (n_u + n_y)
    chunk = max(1, _CHUNK_BYTES // (8 * (n_c + 1) ** 2))
    return Dims(n, columns, m, p, n_u, n_y, n_u + n_y, 2 * n_u + n_y, n_c, chunk)


def check_dims(horizon: int, columns: int, n_inputs: int, n_outputs: int) -> None:
    """Raise ValueError unless every dimension is a positive int.

    Parameters
    ----------
    horizon, columns, n_inputs, n_outputs
        ``N``, ``j``, ``m``, ``p``.
    """
    for name, value in (
        ("horizon", horizon),
        ("columns", columns),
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


def column_layout(horizon: int, n_inputs: int, n_outputs: int) -> IndexArray:
    """Offsets of one stacked Hankel column in sample-major storage.

    Samples are stored as rows ``[y (p values), u (m values)]`` of width ``q = m + p``; the
    stacked column ``[Yp; Up; Uf; Yf][:, c]`` whose first sample is row ``s`` is
    ``flat[s * q + layout]``. The first ``N (p + m)`` offsets give ``w_p`` from the row ``N``
    samples before the end.

    Parameters
    ----------
    horizon, n_inputs, n_outputs
        ``N``, ``m``, ``p``.

    Returns
    -------
    numpy.ndarray
        ``2N(m+p)`` integer offsets.
    """
    n, m, p = horizon, n_inputs, n_outputs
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
    rows: FloatArray, horizon: int, columns: int, n_outputs: int
) -> HankelMatrices:
    """Hankel matrices of ``2N + j - 1`` consecutive sample rows ``[y (p values), u (m values)]``.

    Parameters
    ----------
    rows
        Shape ``(2N + j - 1, p + m)``, oldest first.
    horizon, columns, n_outputs
        ``N``, ``j``, ``p``.

    Returns
    -------
    HankelMatrices
        Contiguous copies.
    """
    n, j, p = horizon, columns, n_outputs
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


class Slide(NamedTuple):
    """What one :meth:`HankelWindow.slide` changed, for the predictor's Gram update.

    Attributes
    ----------
    pushed
        The plants that got a sample.
    moved
        The plants whose window was full and slid (a subset of ``pushed``).
    leaving, entering
        ``(len(moved), 2N(m+p))``: per moved plant, the stacked column that left and the one
        that entered.
    filled
        Plants whose window became full with this sample (None: no plant was filling).
    every
        True when ``pushed`` and ``moved`` are all plants ``0 .. B-1`` in order.
    """

    pushed: IndexArray
    moved: IndexArray
    leaving: FloatArray
    entering: FloatArray
    filled: IndexArray | None
    every: bool


class HankelWindow:
    """Ring buffers of the last ``2N + j - 1`` samples of ``B`` plants of one ``(N, j, m, p)``.

    Plants are numbered ``0 .. B-1``; ``plants`` arguments select distinct indices (None: all,
    in order). Per-plant reads take ``plant`` (0 by default, the single-plant case).

    Parameters
    ----------
    horizon
        ``N``, block rows of each Hankel matrix (the prediction horizon).
    columns
        ``j``, Hankel columns.
    n_inputs, n_outputs
        ``m`` and ``p``.
    n_plants
        ``B``.

    Raises
    ------
    ValueError
        If a dimension is not a positive integer.
    """

    def __init__(
        self,
        horizon: int = HORIZON_N,
        columns: int = WINDOW_J,
        n_inputs: int = 1,
        n_outputs: int = 1,
        *,
        n_plants: int = 1,
    ) -> None:
        check_dims(horizon, columns, n_inputs, n_outputs)
        if isinstance(n_plants, bool) or not isinstance(n_plants, int) or n_plants < 1:
            raise ValueError(f"n_plants must be a positive integer, got {n_plants!r}")
        d = dims_of(int(horizon), int(columns), int(n_inputs), int(n_outputs))
        self.dims = d
        self._b = int(n_plants)
        self._cap = 2 * d.n + d.j - 1
        self._q = d.m + d.p
        self._buf = np.zeros((self._b, 2 * self._cap, self._q))
        self._flat = self._buf.reshape(-1)
        self._stride = 2 * self._cap * self._q
        self._layout = column_layout(d.n, d.m, d.p)
        self._pos = np.zeros(self._b, dtype=np.intp)
        self._count = np.zeros(self._b, dtype=np.intp)

    # ------------------------------------------------------------------ sizes

    @property
    def n_plants(self) -> int:
        """``B``."""
        return self._b

    @property
    def capacity(self) -> int:
        """Samples the Hankel matrices need, ``2N + j - 1``."""
        return self._cap

    @property
    def ready(self) -> NDArray[np.bool_]:
        """``(B,)``: which plants hold ``2N + j - 1`` samples (all ``j`` columns exist)."""
        return np.asarray(self._count == self._cap)

    def is_ready(self, plant: int = 0) -> bool:
        """True once ``plant`` holds ``2N + j - 1`` samples."""
        return bool(self._count[plant] == self._cap)

    def n_samples(self, plant: int = 0) -> int:
        """Samples ``plant`` holds now (at most :attr:`capacity`)."""
        return int(self._count[plant])

    def n_complete_columns(self, plant: int = 0) -> int:
        """Columns of ``plant`` whose ``2N`` samples are all held (``j`` when ready)."""
        return max(0, int(self._count[plant]) - 2 * self.dims.n + 1)

    # ------------------------------------------------------------------ arguments

    def index(self, plants: ArrayLike | None) -> IndexArray:
        """``plants`` as distinct in-range indices (None: all, in order).

        Raises
        ------
        ValueError
            Not a 1-D integer array, out of range or repeated.
        """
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

    @staticmethod
    def rows(value: ArrayLike, k: int, width: int, name: str) -> FloatArray:
        """``value`` as ``(k, width)`` floats (``(k,)`` accepted when ``width == 1``).

        Raises
        ------
        ValueError
            On another shape.
        """
        arr = np.asarray(value, dtype=np.float64)
        if width == 1 and arr.shape == (k,):
            arr = arr[:, None]
        if arr.shape != (k, width):
            raise ValueError(f"{name} must have shape ({k}, {width}), got {arr.shape}")
        return arr

    def require_ready(self, idx: IndexArray) -> None:
        """Raise RuntimeError unless every plant of ``idx`` holds ``2N + j - 1`` samples."""
        not_ready = idx[self._count[idx] != self._cap]
        if not_ready.size:
            if self._b == 1:
                raise RuntimeError(
                    f"DDPC needs {self._cap} samples, has {int(self._count[0])}: the window "
                    "holds fewer than the Hankel matrices need"
                )
            raise RuntimeError(f"plants {not_ready.tolist()} hold fewer than {self._cap} samples")

    # ------------------------------------------------------------------ pushes

    def push(self, u: ArrayLike, y: ArrayLike, plant: int = 0) -> Slide:
        """Append sample ``k`` of one plant: ``y(k)`` measured before ``u(k)`` was applied.

        Parameters
        ----------
        u
            ``u(k)``, shape ``(m,)`` (a scalar when ``m == 1``).
        y
            ``y(k)``, shape ``(p,)`` (a scalar when ``p == 1``).
        plant
            Which plant.

        Raises
        ------
        ValueError
            On a wrong shape, a bad plant or a non-finite value; the window is left unchanged.
        """
        d = self.dims
        idx = self.index([plant])
        uu = coerce_vector(u, d.m, "u")
        yy = coerce_vector(y, d.p, "y")
        return self.slide(idx, np.concatenate((yy, uu))[None], every=self._b == 1)

    def push_rows(self, u: ArrayLike, y: ArrayLike, plants: ArrayLike | None = None) -> Slide:
        """Append one sample to each selected plant.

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
        d = self.dims
        idx = self.index(plants)
        uu = self.rows(u, idx.size, d.m, "u")
        yy = self.rows(y, idx.size, d.p, "y")
        bad = ~(np.isfinite(uu).all(axis=1) & np.isfinite(yy).all(axis=1))
        if bad.any():
            raise ValueError(f"non-finite sample for plants {idx[bad].tolist()}")
        return self.slide(idx, np.concatenate((yy, uu), axis=1), every=plants is None)

    def slide(self, idx: IndexArray, sample: FloatArray, every: bool = False) -> Slide:
        """:meth:`push_rows` without its checks, for a caller that has made them.

        ``idx`` holds distinct plant indices in range, ``sample`` the finite ``(K, p + m)``
        rows ``[y(k), u(k)]``; ``every`` says ``idx`` is ``0 .. B-1`` in order.
        """
        d = self.dims
        cap = self._cap
        pos = self._pos[idx]
        count = self._count[idx]
        full = count == cap
        filled: IndexArray | None = None
        if full.all():  # the steady state: every window slides
            moved, pos_out = idx, pos
        else:
            moved, pos_out = idx[full], pos[full]
            count = np.minimum(count + 1, cap)
            self._count[idx] = count
            filled = idx[~full & (count == cap)]
        # The leaving column is read before the write that overwrites its first sample.
        leaving = self._gather(moved, pos_out, self._layout)
        self._buf[idx, pos] = sample
        self._buf[idx, pos + cap] = sample
        pos += 1
        pos[pos == cap] = 0
        self._pos[idx] = pos
        if filled is not None:
            pos = pos[full]
        entering = self._gather(moved, pos + cap - 2 * d.n, self._layout)
        return Slide(idx, moved, leaving, entering, filled, every and moved.size == self._b)

    def reset(self, idx: IndexArray) -> None:
        """Forget the data of the plants ``idx`` (a slot handed to a new plant starts empty)."""
        self._buf[idx] = 0.0
        self._pos[idx] = 0
        self._count[idx] = 0

    # ------------------------------------------------------------------ reads

    def _gather(self, idx: IndexArray, first_row: IndexArray, offsets: IndexArray) -> FloatArray:
        # Per plant, the values at buffer row first_row (+ offsets in sample-major units).
        base = idx * self._stride + first_row * self._q
        values: FloatArray = self._flat[base[:, None] + offsets[None, :]]
        return values

    def past_rows(self, idx: IndexArray) -> FloatArray:
        """``(K, N (p + m))``: :meth:`past` of each plant of ``idx`` (unchecked)."""
        d = self.dims
        return self._gather(idx, self._pos[idx] + self._cap - d.n, self._layout[: d.n_w])

    def last_inputs(self, idx: IndexArray) -> FloatArray:
        """``(K, m)``: the newest input ``u(k)`` of each plant of ``idx`` (unchecked)."""
        values: FloatArray = self._buf[idx, self._pos[idx] + self._cap - 1, self.dims.p :]
        return values

    def past(self, plant: int = 0) -> FloatArray:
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
        count = self.n_samples(plant)
        if count < self.dims.n:
            raise RuntimeError(f"w_p needs {self.dims.n} samples, window holds {count}")
        past: FloatArray = self.past_rows(np.array([plant], dtype=np.intp))[0]
        return past

    def last_input(self, plant: int = 0) -> FloatArray:
        """``u(k)``, the newest input of ``plant``, shape ``(m,)``.

        Raises
        ------
        RuntimeError
            If nothing has been pushed.
        """
        if self._count[plant] == 0:
            raise RuntimeError("no sample has been pushed")
        last: FloatArray = self.last_inputs(np.array([plant], dtype=np.intp))[0].copy()
        return last

    def _first_row(self, plant: int) -> int:
        # Buffer row of the oldest held sample; the held samples are contiguous from it.
        return int(self._pos[plant] + self._cap - self._count[plant])

    def samples(self, plant: int = 0) -> tuple[FloatArray, FloatArray]:
        """Held samples of ``plant``, oldest first.

        Returns
        -------
        u, y : numpy.ndarray
            Copies of shape ``(n_samples, m)`` and ``(n_samples, p)``.
        """
        first = self._first_row(plant)
        rows = self._buf[plant, first : first + self._count[plant]]
        return rows[:, self.dims.p :].copy(), rows[:, : self.dims.p].copy()

    def hankel(self, plant: int = 0) -> HankelMatrices:
        """Hankel matrices ``Up, Uf, Yp, Yf`` of the full window of ``plant``.

        Raises
        ------
        RuntimeError
            If fewer than ``2N + j - 1`` samples are held.
        """
        if not self.is_ready(plant):
            raise RuntimeError(
                f"window holds {self.n_samples(plant)} of the {self._cap} samples the Hankel "
                "matrices need"
            )
        pos = int(self._pos[plant])
        rows = self._buf[plant, pos : pos + self._cap]
        return hankel_from_rows(rows, self.dims.n, self.dims.j, self.dims.p)

    def columns(self, plant: int = 0) -> FloatArray:
        """All complete stacked columns ``[Yp; Up; Uf; Yf]`` of ``plant``, oldest first.

        Returns
        -------
        numpy.ndarray
            Shape ``(2N (m + p), n_complete_columns)``.
        """
        first = plant * self._stride // self._q + self._first_row(plant)
        starts = first + np.arange(self.n_complete_columns(plant))
        cols: FloatArray = self._flat[starts[None, :] * self._q + self._layout[:, None]]
        return cols
