"""Discrete LTI test plants and data for the DDPC tests and benchmark (numpy).

Strictly proper only (``y(k) = C x(k)``), which is the alignment :mod:`cloud_pool.ddpc` assumes:
sample ``k`` is ``(u(k), y(k))`` with ``y(k)`` measured before ``u(k)`` is applied.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class DiscreteLti:
    """``x(k+1) = A x(k) + B u(k)``, ``y(k) = C x(k)``.

    Attributes
    ----------
    a, b, c : numpy.ndarray
        Shapes ``(n, n)``, ``(n, m)``, ``(p, n)``.
    """

    a: FloatArray
    b: FloatArray
    c: FloatArray

    @property
    def n_inputs(self) -> int:
        """``m``."""
        return int(self.b.shape[1])

    @property
    def n_outputs(self) -> int:
        """``p``."""
        return int(self.c.shape[0])

    def simulate(
        self, u: FloatArray, x0: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Open-loop run.

        Parameters
        ----------
        u
            ``(T, m)`` inputs ``u(0) .. u(T-1)``.
        x0
            ``x(0)``; default zero.

        Returns
        -------
        y, x_next : numpy.ndarray
            ``(T, p)`` outputs ``y(0) .. y(T-1)`` and the state ``x(T)``.
        """
        x = np.zeros(self.a.shape[0]) if x0 is None else np.array(x0, dtype=np.float64)
        y = np.empty((u.shape[0], self.n_outputs))
        for k in range(u.shape[0]):
            y[k] = self.c @ x
            x = self.a @ x + self.b @ u[k]
        return y, x

    def predict(self, x: FloatArray, u_future: FloatArray) -> FloatArray:
        """Outputs ``y(k0) .. y(k0+N-1)`` from ``x(k0)`` under ``u(k0) .. u(k0+N-1)``.

        Parameters
        ----------
        x
            ``x(k0)``.
        u_future
            ``(N, m)``.

        Returns
        -------
        numpy.ndarray
            ``(N, p)``.
        """
        return self.simulate(u_future, x)[0]


def random_stable_lti(
    n_states: int, n_inputs: int, n_outputs: int, rng: np.random.Generator, radius: float = 0.9
) -> DiscreteLti:
    """A random plant whose eigenvalues lie in ``0.3 radius <= |z| <= radius``.

    Parameters
    ----------
    n_states, n_inputs, n_outputs
        ``n``, ``m``, ``p``.
    rng
        Random source.
    radius
        Largest eigenvalue modulus.

    Returns
    -------
    DiscreteLti
    """
    # Real block-diagonal form (2x2 rotation blocks plus a real pole if n is odd), then a
    # random similarity so A is dense.
    blocks = np.zeros((n_states, n_states))
    i = 0
    while i < n_states:
        r = rng.uniform(0.3 * radius, radius)
        if i + 1 < n_states:
            th = rng.uniform(0.1, 1.2)
            blocks[i : i + 2, i : i + 2] = r * np.array(
                [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
            )
            i += 2
        else:
            blocks[i, i] = r
            i += 1
    t = rng.standard_normal((n_states, n_states)) + 2.0 * np.eye(n_states)
    a = t @ blocks @ np.linalg.inv(t)
    b = rng.standard_normal((n_states, n_inputs))
    c = rng.standard_normal((n_outputs, n_states))
    return DiscreteLti(a=a, b=b, c=c)


def closed_loop_data(
    plant: DiscreteLti,
    n_samples: int,
    rng: np.random.Generator,
    *,
    gain: float = 0.3,
    dither: float = 0.1,
    noise: float = 0.01,
    reference: float = 1.0,
) -> tuple[FloatArray, FloatArray]:
    """Samples of the plant under ``u(k) = gain K (r - y_meas(k)) + dither s(k)``.

    ``K`` is the pseudo-inverse of the DC gain (so the loop is decoupled at DC), ``s`` a random
    +-1 sequence, ``y_meas = y + noise * N(0, 1)``. The reference steps between ``reference`` and
    ``-reference`` every 200 samples so the data are not stationary.

    Parameters
    ----------
    plant
        The plant.
    n_samples
        ``T``.
    rng
        Random source.
    gain, dither, noise, reference
        As above.

    Returns
    -------
    u, y_meas : numpy.ndarray
        ``(T, m)`` and ``(T, p)``: sample ``k`` is ``(u(k), y_meas(k))``.

    Raises
    ------
    ValueError
        If the loop is unstable for this gain.
    """
    n = plant.a.shape[0]
    dc = plant.c @ np.linalg.solve(np.eye(n) - plant.a, plant.b)
    k_fb = gain * np.linalg.pinv(dc)
    a_cl = plant.a - plant.b @ k_fb @ plant.c
    if np.max(np.abs(np.linalg.eigvals(a_cl))) >= 1.0:
        raise ValueError(f"closed loop unstable with gain {gain}")
    x = np.zeros(n)
    u = np.empty((n_samples, plant.n_inputs))
    y = np.empty((n_samples, plant.n_outputs))
    for k in range(n_samples):
        r = reference if (k // 200) % 2 == 0 else -reference
        y[k] = plant.c @ x + noise * rng.standard_normal(plant.n_outputs)
        u[k] = k_fb @ (r - y[k]) + dither * rng.choice((-1.0, 1.0), plant.n_inputs)
        x = plant.a @ x + plant.b @ u[k]
    return u, y
