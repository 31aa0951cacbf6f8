"""HankelWindow: capacity, ring-buffer wrap-around, Hankel layout of eq. (6), plants, validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cloud_pool.ddpc.window import HankelWindow, column_layout


def naive_hankel(x: np.ndarray, first: int, horizon: int, columns: int) -> np.ndarray:
    """Block Hankel of x (T, width): block row i, column c is x[first + i + c] (eq. 6)."""
    width = x.shape[1]
    out = np.empty((horizon * width, columns))
    for i in range(horizon):
        for c in range(columns):
            out[i * width : (i + 1) * width, c] = x[first + i + c]
    return out


def filled(
    n: int, j: int, m: int, p: int, n_push: int, seed: int = 0
) -> tuple[HankelWindow, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((n_push, m))
    y = rng.standard_normal((n_push, p))
    win = HankelWindow(n, j, m, p)
    for k in range(n_push):
        win.push(u[k], y[k])
    return win, u, y


def test_capacity_is_2n_plus_j_minus_1_and_ready_flips_exactly_there() -> None:
    win = HankelWindow(4, 7, 1, 1)
    assert win.capacity == 2 * 4 + 7 - 1
    for k in range(win.capacity - 1):
        win.push(float(k), -float(k))
        assert not win.is_ready()
    win.push(1.0, 2.0)
    assert win.is_ready()
    assert win.n_complete_columns() == 7
    win.push(1.0, 2.0)
    assert win.n_samples() == win.capacity


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 5),
    j=st.integers(1, 9),
    m=st.integers(1, 3),
    p=st.integers(1, 3),
    extra=st.integers(0, 40),
)
def test_hankel_matches_naive_construction_after_wraparound(
    n: int, j: int, m: int, p: int, extra: int
) -> None:
    n_push = 2 * n + j - 1 + extra
    win, u, y = filled(n, j, m, p, n_push, seed=extra)
    first = n_push - win.capacity
    h = win.hankel()
    np.testing.assert_array_equal(h.up, naive_hankel(u, first, n, j))
    np.testing.assert_array_equal(h.uf, naive_hankel(u, first + n, n, j))
    np.testing.assert_array_equal(h.yp, naive_hankel(y, first, n, j))
    np.testing.assert_array_equal(h.yf, naive_hankel(y, first + n, n, j))
    assert h.up.shape == (n * m, j) and h.yf.shape == (n * p, j)
    np.testing.assert_array_equal(h.wp, np.vstack((h.yp, h.up)))
    np.testing.assert_array_equal(h.z, np.vstack((h.yp, h.up, h.uf)))
    # The newest column ends on the newest sample, u(k) and y(k).
    np.testing.assert_array_equal(h.uf[-m:, -1], u[-1])
    np.testing.assert_array_equal(h.yf[-p:, -1], y[-1])
    stacked = np.vstack((h.yp, h.up, h.uf, h.yf))
    np.testing.assert_array_equal(win.columns(), stacked)
    # w_p = [y(k-N+1..k); u(k-N+1..k)] stacked like Wp's rows.
    np.testing.assert_array_equal(win.past(), np.concatenate((y[-n:].ravel(), u[-n:].ravel())))
    su, sy = win.samples()
    np.testing.assert_array_equal(su, u[first:])
    np.testing.assert_array_equal(sy, y[first:])
    np.testing.assert_array_equal(win.last_input(), u[-1])


def test_columns_grow_while_filling() -> None:
    n, j = 3, 5
    win, _, y = filled(n, j, 2, 1, 2 * n + 1)
    assert win.n_complete_columns() == 2
    assert win.columns().shape == (2 * n * 3, 2)
    np.testing.assert_array_equal(win.columns()[: n * 1, 0], y[:n].ravel())
    with pytest.raises(RuntimeError, match="samples the Hankel matrices need"):
        win.hankel()


def test_column_layout_indexes_sample_major_rows() -> None:
    n, m, p = 2, 2, 1
    rows = np.arange(2 * n * (m + p)).reshape(2 * n, m + p).astype(float)  # [y, u1, u2]
    col = rows.reshape(-1)[column_layout(n, m, p)]
    expected = np.concatenate(
        (rows[:n, :p].ravel(), rows[:n, p:].ravel(), rows[n:, p:].ravel(), rows[n:, :p].ravel())
    )
    np.testing.assert_array_equal(col, expected)


@pytest.mark.parametrize(
    ("u", "y", "match"),
    [
        (np.nan, 0.0, "u must be finite"),
        (0.0, np.inf, "y must be finite"),
        ([0.0, 1.0], 0.0, r"u must have shape \(1,\)"),
        (0.0, [[1.0]], r"y must have shape \(1,\)"),
    ],
)
def test_push_rejects_bad_samples_and_keeps_state(u: object, y: object, match: str) -> None:
    win = HankelWindow(2, 3, 1, 1)
    win.push(1.0, 2.0)
    with pytest.raises(ValueError, match=match):
        win.push(u, y)  # type: ignore[arg-type]
    assert win.n_samples() == 1
    np.testing.assert_array_equal(win.last_input(), [1.0])


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_constructor_rejects_bad_dimensions(bad: object) -> None:
    with pytest.raises(ValueError, match="positive integer"):
        HankelWindow(bad, 10)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_outputs"):
        HankelWindow(2, 10, 1, bad)  # type: ignore[arg-type]


def test_past_and_last_input_need_data() -> None:
    win = HankelWindow(3, 4)
    with pytest.raises(RuntimeError, match="no sample"):
        win.last_input()
    win.push(0.0, 0.0)
    with pytest.raises(RuntimeError, match="w_p needs 3 samples"):
        win.past()


def test_plants_slide_independently_and_report_the_columns_that_move() -> None:
    """B plants in one window: each plant's matrices are its own samples'; a slide returns the
    leaving and entering columns of exactly the plants that were full (the Gram update's input)."""
    n, j, b = 2, 3, 3
    win = HankelWindow(n, j, 1, 1, n_plants=b)
    singles = [HankelWindow(n, j, 1, 1) for _ in range(b)]
    rng = np.random.default_rng(5)
    for k in range(3 * win.capacity):
        plants = np.array([0, 2] if k % 4 == 1 else [0, 1, 2], dtype=np.intp)
        u, y = rng.standard_normal(plants.size), rng.standard_normal(plants.size)
        was_full = win.ready[plants].copy()
        before = {int(p): win.columns(int(p)) for p in plants[was_full]}
        slide = win.push_rows(u, y, plants)
        for i, p in enumerate(plants):
            singles[p].push(u[i], y[i])
        np.testing.assert_array_equal(slide.moved, plants[was_full])
        for row, p in enumerate(slide.moved):
            np.testing.assert_array_equal(slide.leaving[row], before[int(p)][:, 0])
            np.testing.assert_array_equal(slide.entering[row], win.columns(int(p))[:, -1])
        for p in range(b):
            assert win.n_samples(p) == singles[p].n_samples()
            if singles[p].is_ready():
                np.testing.assert_array_equal(win.hankel(p).z, singles[p].hankel().z)
                np.testing.assert_array_equal(win.past(p), singles[p].past())
    win.reset(np.array([1], dtype=np.intp))
    assert win.n_samples(1) == 0 and win.is_ready(0)


@pytest.mark.parametrize(
    ("plants", "match"),
    [([0, 0], "distinct"), ([3], r"in 0\.\.2"), ([[0]], "1-D integer")],
)
def test_bad_plant_indices_are_refused(plants: object, match: str) -> None:
    win = HankelWindow(2, 3, 1, 1, n_plants=3)
    with pytest.raises(ValueError, match=match):
        win.push_rows(np.zeros(1), np.zeros(1), plants)  # type: ignore[arg-type]
    assert int(win.ready.sum()) == 0 and win.n_samples(0) == 0
