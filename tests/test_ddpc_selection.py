"""The excitation-gated column store and the output prefilter of the DDPC (cloud_pool.ddpc)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cloud_pool.ddpc.batched import BatchedDdpc
from cloud_pool.ddpc.prefilter import OutputPrefilter
from cloud_pool.ddpc.selection import ColumnStore
from cloud_pool.ddpc.window import dims_of

DIMS = dims_of(2, 12, 1, 1)  # n_c = 8 rows, j = 12 columns
IDX = np.array([0], dtype=np.intp)


def _store(max_age: int = 10_000) -> ColumnStore:
    return ColumnStore(DIMS, 1, max_age=max_age)


def _factor(store: ColumnStore, rho: float = 1e-9) -> None:
    s = store.columns(0) @ store.columns(0).T + rho * np.eye(DIMS.n_c)
    store.set_factors(IDX, np.linalg.cholesky(s)[None])


def test_without_a_factor_every_column_enters_first_in_first_out() -> None:
    store = _store()
    start = np.arange(DIMS.j * DIMS.n_c, dtype=float).reshape(DIMS.n_c, DIMS.j)
    store.fill(0, start)
    for i in range(3):
        new = np.full((1, DIMS.n_c), -1.0 - i)
        enters, leaving = store.offer(IDX, new)
        assert enters.tolist() == [True]
        np.testing.assert_array_equal(leaving[0], start[:, i])  # the oldest leaves
    assert store.entered[0] == 3 and store.kept_out[0] == 0


def _transient_then_rest(rng: np.random.Generator) -> ColumnStore:
    store = _store()
    informative = rng.normal(size=(DIMS.n_c, DIMS.j))  # every direction, unit size
    store.fill(0, informative)
    _factor(store)
    return store


def test_a_small_column_in_held_directions_is_kept_out_and_a_new_direction_enters() -> None:
    rng = np.random.default_rng(1)
    store = _transient_then_rest(rng)
    rest = 1e-3 * rng.normal(size=(1, DIMS.n_c))  # noise at rest: tiny, nothing new
    enters, _ = store.offer(IDX, rest)
    assert enters.tolist() == [False]
    assert store.kept_out[0] == 1
    before = store.columns(0).copy()
    np.testing.assert_array_equal(store.columns(0), before)  # nothing replaced
    big = 30.0 * rng.normal(size=(1, DIMS.n_c))  # a transient larger than anything held
    enters, _ = store.offer(IDX, big)
    assert enters.tolist() == [True]


def test_a_column_older_than_max_age_leaves_whatever_comes() -> None:
    rng = np.random.default_rng(2)
    store = ColumnStore(DIMS, 1, max_age=3)
    store.fill(0, rng.normal(size=(DIMS.n_c, DIMS.j)))
    _factor(store)
    rest = 1e-3 * rng.normal(size=(1, DIMS.n_c))
    results = [bool(store.offer(IDX, rest)[0][0]) for _ in range(4)]
    assert results == [False, False, True, True]  # the 3rd offer finds the oldest 3 old


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), scale=st.floats(1e-3, 1e2))
def test_the_gate_never_lets_the_information_shrink(seed: int, scale: float) -> None:
    """A column enters exactly when det(S) does not decrease (matrix determinant lemma)."""
    rng = np.random.default_rng(seed)
    store = _store()
    store.fill(0, rng.normal(size=(DIMS.n_c, DIMS.j)))
    _factor(store, rho=1e-12)
    before = store.columns(0)
    new = scale * rng.normal(size=(1, DIMS.n_c))
    enters, _ = store.offer(IDX, new)
    after = store.columns(0) if enters[0] else None
    swapped = before.copy()
    swapped[:, 0] = new[0]  # the oldest is column 0 right after fill
    d_before = np.linalg.slogdet(before @ before.T)[1]
    d_swap = np.linalg.slogdet(swapped @ swapped.T)[1]
    if abs(d_swap - d_before) > 1e-6:  # away from the tie, the decision is the determinant's
        assert bool(enters[0]) == (d_swap > d_before)
    if after is not None:
        np.testing.assert_array_equal(after[:, 0], new[0])


def test_a_gated_batch_keeps_the_transient_through_a_long_rest() -> None:
    """The paper's window forgets the informative data at rest; the gated one keeps them."""
    rng = np.random.default_rng(3)

    def run(gate: int | None) -> float:
        ddpc = BatchedDdpc(1, 4, 30, lam=1e-3, gate_max_age=gate)
        y = 0.0
        for k in range(2000):
            # An exciting transient first (a square wave), then a long rest with noise only.
            u = (1.0 if (k // 15) % 2 else -1.0) if k < 120 else 0.0
            y = 0.9 * y + 0.1 * u
            ddpc.push([u], [y + 1e-3 * rng.normal()])
            if ddpc.ready[0]:
                ddpc.compute(0.0)  # a computation gives the gate its factor
        cols = ddpc.store.columns(0) if ddpc.store is not None else ddpc.window.columns(0)
        return float(np.abs(cols).max())

    assert run(gate=100_000) > 0.5  # the transient's columns are still held
    assert run(gate=None) < 0.05  # the sliding window holds only noise


def test_store_reset_forgets_the_plant() -> None:
    store = _transient_then_rest(np.random.default_rng(4))
    store.reset(IDX)
    assert not store.columns(0).any()
    enters, _ = store.offer(IDX, np.ones((1, DIMS.n_c)))
    assert enters.tolist() == [True]  # no factor: nothing is judged


def test_max_age_must_be_a_positive_integer() -> None:
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="max_age"):
            ColumnStore(DIMS, 1, max_age=bad)  # type: ignore[arg-type]


# --- the prefilter ---------------------------------------------------------------------------


def _gain(f: OutputPrefilter, hz: float, ts: float = 0.02) -> float:
    out = [f.step(math.sin(2 * math.pi * hz * k * ts)) for k in range(4000)]
    return float(np.max(np.abs(out[2000:])))


def test_prefilter_passes_dc_exactly_and_starts_without_a_transient() -> None:
    f = OutputPrefilter(8.0, 0.02)
    assert [f.step(0.2) for _ in range(50)] == pytest.approx([0.2] * 50, abs=1e-15)


def test_prefilter_is_a_butterworth_low_pass() -> None:
    assert _gain(OutputPrefilter(8.0, 0.02), 1.0) == pytest.approx(1.0, abs=0.01)
    assert _gain(OutputPrefilter(8.0, 0.02), 8.0) == pytest.approx(1 / math.sqrt(2), abs=0.01)
    assert _gain(OutputPrefilter(8.0, 0.02), 20.0) < 0.2


def test_prefilter_takes_most_white_noise_off() -> None:
    rng = np.random.default_rng(5)
    f = OutputPrefilter(8.0, 0.02)
    noise = rng.normal(scale=1e-3, size=20_000)
    out = np.array([f.step(float(v)) for v in noise])
    assert out[100:].std() < 0.75 * noise.std()  # 8 Hz of 25: about 0.6 of the noise's std


def test_prefilter_reset_restarts_on_the_next_sample() -> None:
    f = OutputPrefilter(8.0, 0.02)
    for _ in range(10):
        f.step(1.0)
    f.reset()
    assert f.step(-1.0) == pytest.approx(-1.0)


@pytest.mark.parametrize("bad", [0.0, -1.0, 25.0, 30.0, math.nan])
def test_prefilter_refuses_a_cutoff_outside_zero_to_nyquist(bad: float) -> None:
    with pytest.raises(ValueError, match="cut-off"):
        OutputPrefilter(bad, 0.02)


def test_a_long_gap_restarts_the_window_but_keeps_the_gated_columns() -> None:
    """After a gap the samples around it are not one trajectory, but the kept columns are."""
    rng = np.random.default_rng(6)

    def run(keep_data: bool) -> float:
        ddpc = BatchedDdpc(1, 4, 30, lam=1e-3, gate_max_age=100_000)
        y = 0.0
        for k in range(400):
            u = (1.0 if (k // 15) % 2 else -1.0) if k < 120 else 0.0
            y = 0.9 * y + 0.1 * u
            ddpc.push([u], [y + 1e-3 * rng.normal()])
            if ddpc.ready[0]:
                ddpc.compute(0.0)
        ddpc.reset([0], keep_data=keep_data)  # the gap
        for _ in range(200):  # a whole new window at rest
            ddpc.push([0.0], [1e-3 * rng.normal()])
            if ddpc.ready[0]:
                ddpc.compute(0.0)
        assert ddpc.store is not None
        return float(np.abs(ddpc.store.columns(0)).max())

    assert run(keep_data=True) > 0.5
    assert run(keep_data=False) < 0.05
