"""Online DDPC for one plant, built from the window, the predictor and the control law.

:class:`DdpcController` is the ``B = 1`` case of the same parts :class:`~cloud_pool.ddpc.batched.
BatchedDdpc` uses (one :class:`~cloud_pool.ddpc.window.HankelWindow`, one
:class:`~cloud_pool.ddpc.predictor.GramPredictor`, :func:`~cloud_pool.ddpc.control.solve_control`),
so the two give the same numbers bit for bit. It also offers the paper's literal path
(``method="reference"``: eq. (15) by least squares every step), the oracle of the tests and the
baseline of ``benchmarks/ddpc_step.py``.
"""

from __future__ import annotations

from typing import Final, Literal

import numpy as np
from numpy.typing import ArrayLike

from cloud_pool.ddpc.control import (
    check_weights,
    coerce_committed,
    penalty_matrix,
    solve_control,
    stack_reference,
)
from cloud_pool.ddpc.excitation import ExcitationReport, check_excitation
from cloud_pool.ddpc.predictor import GramPredictor, check_options, reference_predictor
from cloud_pool.ddpc.window import FloatArray, HankelWindow, coerce_vector
from common.defaults import (
    DDPC_MIN_INNOVATION,
    DDPC_REFRESH_EVERY,
    DDPC_RIDGE,
    HORIZON_N,
    LAMBDA,
    WINDOW_J,
)

_PLANT: Final = np.zeros(1, dtype=np.intp)  # the one plant of the window


class DdpcController:
    """Online DDPC for one plant: push a sample each period, then compute the input sequence.

    Parameters
    ----------
    horizon
        ``N``, horizon and Hankel block rows.
    columns
        ``j``, Hankel columns.
    n_inputs, n_outputs
        ``m`` and ``p``.
    lam
        Input weight ``lambda`` of eq. (16).
    increment_penalty
        ``mu >= 0``, weight of the input increments (from the last applied input on).
    ridge
        Relative ridge (:mod:`cloud_pool.ddpc.predictor`); must be ``> 0`` for ``method="fast"``.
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
        horizon: int = HORIZON_N,
        columns: int = WINDOW_J,
        n_inputs: int = 1,
        n_outputs: int = 1,
        *,
        lam: float = LAMBDA,
        increment_penalty: float = 0.0,
        ridge: float = DDPC_RIDGE,
        refresh_every: int = DDPC_REFRESH_EVERY,
        method: Literal["fast", "reference"] = "fast",
    ) -> None:
        self._window = HankelWindow(horizon, columns, n_inputs, n_outputs)
        check_weights(lam, increment_penalty)
        check_options(ridge, refresh_every, method)
        self._dims = self._window.dims
        self._ridge = float(ridge)
        self._mu = float(increment_penalty)
        self._penalty = penalty_matrix(self._dims, lam, self._mu)
        self._gram = (
            GramPredictor(self._window, ridge=ridge, refresh_every=refresh_every)
            if method == "fast"
            else None
        )
        self._lu = np.zeros((1, self._dims.n_y, self._dims.n_u))
        self._lw_wp = np.zeros((1, self._dims.n_y))
        self._stale = True  # reference path: the cached terms are out of date

    @property
    def window(self) -> HankelWindow:
        """The sample window (read it, do not push to it directly)."""
        return self._window

    @property
    def ready(self) -> bool:
        """True once ``2N + j - 1`` samples are held."""
        return self._window.is_ready()

    @property
    def n_refreshes(self) -> int:
        """Gram computations from the window so far, the first included (fast path; else 0)."""
        return 0 if self._gram is None else self._gram.n_refreshes()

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
        slide = self._window.push(u, y)
        if self._gram is not None:
            self._gram.update(slide)
        self._stale = True

    def _terms(self) -> tuple[FloatArray, FloatArray]:
        if self._gram is not None:
            return self._gram.terms(_PLANT)
        if self._stale:
            lw, lu = reference_predictor(self._window.hankel(), self._ridge)
            self._lu, self._lw_wp = lu[None], (lw @ self._window.past())[None]
            self._stale = False
        return self._lu, self._lw_wp

    def predictor(self) -> tuple[FloatArray, FloatArray]:
        """``(Lw, Lu)`` of the current window, shapes ``(N p, N (p+m))`` and ``(N p, N m)``.

        Raises
        ------
        RuntimeError
            If the window is not full.
        """
        self._window.require_ready(_PLANT)
        if self._gram is None:
            return reference_predictor(self._window.hankel(), self._ridge)
        return self._gram.explicit(0)

    def prediction_terms(self) -> tuple[FloatArray, FloatArray]:
        """``(Lu, Lw w_p)`` as the control law uses them (cached until the next push).

        Raises
        ------
        RuntimeError
            If the window is not full.
        """
        self._window.require_ready(_PLANT)
        lu, lw_wp = self._terms()
        return lu[0].copy(), lw_wp[0].copy()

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
        self._window.require_ready(_PLANT)
        d = self._dims
        r = stack_reference(r_f, d, None)
        last = self._window.last_input() if u_last is None else coerce_vector(u_last, d.m, "u_last")
        c, nc = coerce_committed(committed, d)
        lu, lw_wp = self._terms()
        out: FloatArray = solve_control(
            lu, lw_wp, r[None], last[None], c, nc, d, self._penalty, self._mu
        )[0]
        return out

    def excitation(
        self, *, min_innovation: float = DDPC_MIN_INNOVATION, rtol: float | None = None
    ) -> ExcitationReport:
        """:func:`~cloud_pool.ddpc.excitation.check_excitation` of the current window.

        Raises
        ------
        RuntimeError
            If the window is not full.
        """
        self._window.require_ready(_PLANT)
        return check_excitation(self._window.hankel(), min_innovation=min_innovation, rtol=rtol)
