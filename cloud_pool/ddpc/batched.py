"""``B`` DDPC controllers of one ``(N, j, m, p)`` advanced by vectorised calls (the fleet's).

:class:`BatchedDdpc` keeps ``B`` plants in one :class:`~cloud_pool.ddpc.window.HankelWindow` and
one :class:`~cloud_pool.ddpc.predictor.GramPredictor`: pushes, Gram updates, ``Lw w_p`` and the
control law (:func:`~cloud_pool.ddpc.control.solve_control`) are single vectorised calls for all
plants; only ``potrf`` and the small triangular solve are called per plant. It runs the same
parts as :class:`~cloud_pool.ddpc.controller.DdpcController`, so their numbers agree. The public
methods check their arguments; the fleet, which has made those checks already, calls unchecked
twins (``push_unchecked``, ``compute_unchecked``) so that a worker cycle with a few due nodes
does not pay ``np.unique`` and shape checks.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cloud_pool.ddpc.control import check_weights, penalty_matrix, solve_control, stack_reference
from cloud_pool.ddpc.excitation import ExcitationReport, check_excitation
from cloud_pool.ddpc.predictor import GramPredictor
from cloud_pool.ddpc.selection import ColumnStore
from cloud_pool.ddpc.window import FloatArray, HankelMatrices, HankelWindow, IndexArray
from common.defaults import (
    DDPC_MIN_INNOVATION,
    DDPC_REFRESH_EVERY,
    DDPC_RIDGE,
    HORIZON_N,
    LAMBDA,
    WINDOW_J,
)


class BatchedDdpc:
    """``B`` fast-path DDPC controllers of one ``(N, j, m, p)`` advanced by vectorised calls.

    Plants are numbered ``0 .. B-1``. ``plants`` arguments select a subset (distinct indices, in
    the order the row-wise arguments and the results use); ``None`` means all plants in order.
    Gram refreshes are staggered over the plants so no single step refreshes them all.

    Parameters
    ----------
    n_plants
        ``B``.
    horizon, columns, n_inputs, n_outputs, lam, increment_penalty, ridge, refresh_every
        As for :class:`~cloud_pool.ddpc.controller.DdpcController` (fast path).
    gate_max_age
        None: the predictor learns from the last ``j`` columns (the paper's sliding window).
        An int: from the ``j`` columns an excitation gate kept, none older than this many
        samples (:mod:`cloud_pool.ddpc.selection`).

    Raises
    ------
    ValueError
        On invalid dimensions or options.
    """

    def __init__(
        self,
        n_plants: int,
        horizon: int = HORIZON_N,
        columns: int = WINDOW_J,
        n_inputs: int = 1,
        n_outputs: int = 1,
        *,
        lam: float = LAMBDA,
        increment_penalty: float = 0.0,
        ridge: float = DDPC_RIDGE,
        refresh_every: int = DDPC_REFRESH_EVERY,
        gate_max_age: int | None = None,
    ) -> None:
        self._window = HankelWindow(horizon, columns, n_inputs, n_outputs, n_plants=n_plants)
        check_weights(lam, increment_penalty)
        self.store = (
            None
            if gate_max_age is None
            else ColumnStore(self._window.dims, self._window.n_plants, max_age=gate_max_age)
        )
        self._predictor = GramPredictor(
            self._window, ridge=ridge, refresh_every=refresh_every, store=self.store
        )
        self._dims = self._window.dims
        self._b = self._window.n_plants
        self._mu = float(increment_penalty)
        self._penalty = penalty_matrix(self._dims, lam, self._mu)

    @property
    def n_plants(self) -> int:
        """``B``."""
        return self._b

    @property
    def window(self) -> HankelWindow:
        """The plants' sample windows (read it, do not push to it directly)."""
        return self._window

    @property
    def ready(self) -> NDArray[np.bool_]:
        """``(B,)``: which plants hold ``2N + j - 1`` samples."""
        return self._window.ready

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
        self._predictor.update(self._window.push_rows(u, y, plants))

    def push_unchecked(self, idx: IndexArray, sample: FloatArray, every: bool = False) -> None:
        """:meth:`push` without its checks, for a caller that has made them (the fleet).

        ``idx`` holds distinct plant indices in range, ``sample`` the finite ``(K, p + m)``
        rows ``[y(k), u(k)]``; ``every`` says ``idx`` is ``0 .. B-1`` in order.
        """
        self._predictor.update(self._window.slide(idx, sample, every))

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
        idx = self._window.index(plants)
        k = idx.size
        self._window.require_ready(idx)
        r = stack_reference(r_f, d, k)
        last: FloatArray | None = None
        if u_last is not None:
            last = self._window.rows(u_last, k, d.m, "u_last")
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
        if u_last is None:
            u_last = self._window.last_inputs(idx)
        lu, lw_wp = self._predictor.terms(idx)
        return solve_control(
            lu, lw_wp, r, u_last, committed, n_committed, self._dims, self._penalty, self._mu
        )

    def _one(self, plant: int) -> int:
        b = int(self._window.index([plant])[0])
        self._window.require_ready(np.array([b], dtype=np.intp))
        return b

    def hankel(self, plant: int) -> HankelMatrices:
        """Hankel matrices of one plant's window.

        Raises
        ------
        RuntimeError
            If the plant's window is not full.
        """
        return self._window.hankel(self._one(plant))

    def predictor(self, plant: int) -> tuple[FloatArray, FloatArray]:
        """``(Lw, Lu)`` of one plant, as :meth:`DdpcController.predictor
        <cloud_pool.ddpc.controller.DdpcController.predictor>`.

        Raises
        ------
        RuntimeError
            If the plant's window is not full.
        """
        return self._predictor.explicit(self._one(plant))

    def excitation(
        self,
        plant: int,
        *,
        min_innovation: float = DDPC_MIN_INNOVATION,
        rtol: float | None = None,
    ) -> ExcitationReport:
        """:func:`~cloud_pool.ddpc.excitation.check_excitation` of one plant's window."""
        return check_excitation(self.hankel(plant), min_innovation=min_innovation, rtol=rtol)

    def reset(self, plants: ArrayLike | None = None, *, keep_data: bool = False) -> None:
        """Forget the selected plants' data (a slot handed to a new plant starts empty).

        Parameters
        ----------
        plants
            Plant indices; default all.
        keep_data
            Restart only the sample window (a long gap: the samples on both sides are
            not one trajectory) and keep the gated store's columns, which still are
            (:meth:`GramPredictor.hold <cloud_pool.ddpc.predictor.GramPredictor.hold>`).
        """
        idx = self._window.index(plants)
        self._window.reset(idx)
        if keep_data:
            self._predictor.hold(idx)
        else:
            self._predictor.reset(idx)
