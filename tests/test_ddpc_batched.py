"""BatchedDdpc gives the per-plant numbers, for subsets, delays, MIMO; its validation."""

from __future__ import annotations

import numpy as np
import pytest

from cloud_pool.ddpc.batched import BatchedDdpc
from cloud_pool.ddpc.controller import DdpcController
from lab.lti import closed_loop_data, random_stable_lti


def plant_data(n_plants: int, m: int, p: int, n_samples: int, seed: int) -> list[np.ndarray]:
    """Per plant, one (n_samples, m + p) array [u, y] of noisy closed-loop data."""
    out = []
    s = seed
    while len(out) < n_plants:
        rng = np.random.default_rng(s)
        s += 1
        plant = random_stable_lti(3, m, p, rng)
        try:
            u, y = closed_loop_data(plant, n_samples, rng, noise=0.02)
        except ValueError:
            continue
        out.append(np.hstack((u, y)))
    return out


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.mark.parametrize(("m", "p"), [(1, 1), (2, 2)], ids=["siso", "mimo2x2"])
def test_batched_equals_per_plant_over_refreshes(m: int, p: int) -> None:
    n, j, n_plants, refresh = 6, 40, 5, 37
    steps = 2 * n + j - 1 + 300
    data = plant_data(n_plants, m, p, steps, seed=40 + m)
    opts = {"lam": 0.2, "increment_penalty": 0.1, "refresh_every": refresh}
    batch = BatchedDdpc(n_plants, n, j, m, p, **opts)  # type: ignore[arg-type]
    singles = [DdpcController(n, j, m, p, **opts) for _ in range(n_plants)]  # type: ignore[arg-type]
    r_prev = np.linspace(-1.0, 1.0, n_plants * n * p).reshape(n_plants, n, p)
    worst = 0.0
    for k in range(steps):
        sample = np.stack([d[k] for d in data])
        batch.push(sample[:, :m], sample[:, m:])
        for b, ctrl in enumerate(singles):
            ctrl.push(sample[b, :m], sample[b, m:])
        np.testing.assert_array_equal(batch.ready, [c.ready for c in singles])
        if not singles[0].ready:
            continue
        out = batch.compute(r_prev)
        assert out.shape == (n_plants, n, m)
        for b, ctrl in enumerate(singles):
            worst = max(worst, rel(out[b], ctrl.compute(r_prev[b])))
    # Same kernels; the staggered refreshes of plants 1..B-1 only move the last bits.
    assert worst < 1e-9, worst
    for b in (0, n_plants - 1):
        for got, want in zip(batch.predictor(b), singles[b].predictor(), strict=True):
            assert rel(got, want) < 1e-9
        h_b, h_s = batch.hankel(b), singles[b].window.hankel()
        np.testing.assert_array_equal(h_b.z, h_s.z)
        np.testing.assert_array_equal(h_b.yf, h_s.yf)
        assert batch.excitation(b) == singles[b].excitation()


def test_subsets_delays_and_u_last_per_plant() -> None:
    n, j, n_plants = 5, 30, 4
    L = 2 * n + j - 1
    data = plant_data(n_plants, 1, 1, L + 60, seed=7)
    opts = {"increment_penalty": 0.3}
    batch = BatchedDdpc(n_plants, n, j, **opts)  # type: ignore[arg-type]
    singles = [DdpcController(n, j, **opts) for _ in range(n_plants)]  # type: ignore[arg-type]
    # Plants join at different times: plant b starts receiving samples at step 5 b.
    for k in range(L + 60):
        active = np.array([b for b in range(n_plants) if k >= 5 * b], dtype=np.intp)
        if k % 2:
            active = active[::-1].copy()  # any order
        rows = np.stack([data[b][k - 5 * b] for b in active])
        batch.push(rows[:, 0], rows[:, 1], plants=active)
        for b in active:
            singles[b].push(data[b][k - 5 * b, 0], data[b][k - 5 * b, 1])
    np.testing.assert_array_equal(batch.ready, [True] * n_plants)
    order = np.array([2, 0, 3], dtype=np.intp)
    committed = np.arange(3 * 2, dtype=float).reshape(3, 2) / 10.0
    n_committed = np.array([2, 0, 1])
    u_last = np.array([[0.5], [-0.5], [0.0]])
    r = np.array([[0.3], [-0.2], [0.1]])
    out = batch.compute(
        r, plants=order, committed=committed, n_committed=n_committed, u_last=u_last
    )
    for i, b in enumerate(order):
        want = singles[b].compute(r[i], committed=committed[i, : n_committed[i]], u_last=u_last[i])
        np.testing.assert_allclose(out[i], want, rtol=1e-10, atol=1e-13)
        np.testing.assert_array_equal(out[i, : n_committed[i], 0], committed[i, : n_committed[i]])


def test_reset_and_not_ready_plants() -> None:
    n, j = 3, 10
    batch = BatchedDdpc(3, n, j)
    rng = np.random.default_rng(0)
    for _ in range(2 * n + j - 1):
        batch.push(rng.standard_normal(3), rng.standard_normal(3))
    assert batch.ready.all()
    before = batch.compute(0.0, plants=[1])
    batch.reset([0, 2])
    np.testing.assert_array_equal(batch.ready, [False, True, False])
    np.testing.assert_array_equal(batch.compute(0.0, plants=[1]), before)
    with pytest.raises(RuntimeError, match=r"plants \[0, 2\]"):
        batch.compute(0.0)


def test_validation_names_the_plants_and_changes_nothing() -> None:
    batch = BatchedDdpc(3, 2, 5)
    batch.push([1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"non-finite sample for plants \[1\]"):
        batch.push([1.0, np.nan, 3.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="non-finite sample for plants"):
        batch.push([1.0, 2.0], [0.0, np.inf], plants=[2, 0])
    h_ok = BatchedDdpc(3, 2, 5)
    h_ok.push([1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    for b in range(3):  # nothing was written
        for got, want in zip(batch.window.samples(b), h_ok.window.samples(b), strict=True):
            np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="distinct"):
        batch.push([1.0, 1.0], [0.0, 0.0], plants=[1, 1])
    with pytest.raises(ValueError, match=r"in 0\.\.2"):
        batch.push([1.0], [0.0], plants=[3])
    with pytest.raises(ValueError, match=r"u must have shape \(3, 1\)"):
        batch.push([1.0, 2.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="n_plants"):
        BatchedDdpc(0)
    with pytest.raises(ValueError, match="ridge"):
        BatchedDdpc(2, ridge=0.0)
    rng = np.random.default_rng(1)
    for _ in range(2 * 2 + 5 - 1):
        batch.push(rng.standard_normal(3), rng.standard_normal(3))
    with pytest.raises(ValueError, match="r_f must have shape"):
        batch.compute(np.zeros(3))
    with pytest.raises(ValueError, match="committed must be"):
        batch.compute(0.0, committed=np.zeros((2, 1)))
    with pytest.raises(ValueError, match="n_committed must be in"):
        batch.compute(0.0, committed=np.zeros((3, 1)), n_committed=[0, 2, 1])
    with pytest.raises(ValueError, match="n_committed given without"):
        batch.compute(0.0, n_committed=[0, 0, 0])
    with pytest.raises(ValueError, match="u_last must be finite"):
        batch.compute(0.0, u_last=[0.0, np.nan, 0.0])


def test_one_plant_batch_is_the_single_controller_bit_for_bit() -> None:
    """Both controllers are built from one window, one predictor update and one control law."""
    n, j = 4, 20
    data = plant_data(1, 1, 1, 2 * n + j - 1 + 200, seed=3)[0]
    opts = {"lam": 0.05, "increment_penalty": 0.02, "refresh_every": 30}
    batch = BatchedDdpc(1, n, j, **opts)  # type: ignore[arg-type]
    single = DdpcController(n, j, **opts)  # type: ignore[arg-type]
    for k, (u, y) in enumerate(data):
        batch.push([u], [y])
        single.push(u, y)
        if single.ready:
            committed = np.full((1, k % 3, 1), 0.1)
            got = batch.compute(0.2, committed=committed)[0]
            assert got.tobytes() == single.compute(0.2, committed=committed[0]).tobytes()
    for got, want in zip(batch.predictor(0), single.predictor(), strict=True):
        assert got.tobytes() == want.tobytes()
