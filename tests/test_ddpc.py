"""DDPC predictor, control law, alignment, fast path vs reference path, excitation check."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from cloud_pool.ddpc.control import control_law
from cloud_pool.ddpc.controller import DdpcController
from cloud_pool.ddpc.excitation import check_excitation
from cloud_pool.ddpc.predictor import reference_predictor
from common.defaults import DDPC_RIDGE
from lab.lti import DiscreteLti, closed_loop_data, random_stable_lti


def open_loop_window(
    plant: DiscreteLti, n: int, j: int, seed: int, method: str = "reference", ridge: float = 0.0
) -> tuple[DdpcController, np.ndarray]:
    """A full window of noise-free open-loop data under white Gaussian input; returns x(k+1)."""
    rng = np.random.default_rng(seed)
    steps = 2 * n + j - 1 + 7
    u = rng.standard_normal((steps, plant.n_inputs))
    y, x_next = plant.simulate(u)
    ctrl = DdpcController(
        n,
        j,
        plant.n_inputs,
        plant.n_outputs,
        method=method,
        ridge=ridge,  # type: ignore[arg-type]
    )
    for k in range(steps):
        ctrl.push(u[k], y[k])
    return ctrl, x_next


@pytest.mark.parametrize(("m", "p"), [(1, 1), (2, 2)], ids=["siso", "mimo2x2"])
def test_reference_predictor_reproduces_true_prediction_noise_free(m: int, p: int) -> None:
    n_states, n, j = 4, 10, 150
    plant = random_stable_lti(n_states, m, p, np.random.default_rng(11))
    ctrl, x_next = open_loop_window(plant, n, j, seed=12)
    lw, lu = ctrl.predictor()
    assert lw.shape == (n * p, n * (p + m)) and lu.shape == (n * p, n * m)
    rng = np.random.default_rng(13)
    for _ in range(5):
        u_f = rng.standard_normal((n, m))
        y_true = plant.predict(x_next, u_f).ravel()
        y_hat = lw @ ctrl.window.past() + lu @ u_f.ravel()
        np.testing.assert_allclose(y_hat, y_true, rtol=0, atol=1e-8 * np.abs(y_true).max())


def test_predictor_fails_when_alignment_is_shifted() -> None:
    # Guard that the exactness test can fail: a w_p one sample late predicts badly.
    plant = random_stable_lti(4, 1, 1, np.random.default_rng(11))
    ctrl, x_next = open_loop_window(plant, 10, 150, seed=12)
    lw, lu = ctrl.predictor()
    u_f = np.ones((10, 1))
    y_true = plant.predict(x_next, u_f).ravel()
    wp = ctrl.window.past()
    shifted = np.concatenate((np.roll(wp[:10], 1), np.roll(wp[10:], 1)))
    assert np.abs(lw @ shifted + lu @ u_f.ravel() - y_true).max() > 1e-3


def cost(
    u: np.ndarray,
    lu: np.ndarray,
    b: np.ndarray,
    r: np.ndarray,
    lam: float,
    mu: float = 0.0,
    u_last: np.ndarray | None = None,
    m: int = 1,
) -> float:
    """Eq. (16) plus the increment penalty, written out term by term."""
    e = r - b - lu @ u
    j = float(e @ e + lam * u @ u)
    if mu:
        assert u_last is not None
        prev = np.concatenate((u_last, u[:-m]))
        j += mu * float(np.sum((u - prev) ** 2))
    return j


@pytest.mark.parametrize(("m", "p"), [(1, 1), (2, 2)], ids=["siso", "mimo2x2"])
def test_control_law_equals_bruteforce_minimum_of_eq16(m: int, p: int) -> None:
    n, j, lam = 10, 150, 0.1
    plant = random_stable_lti(4, m, p, np.random.default_rng(21))
    ctrl, _ = open_loop_window(plant, n, j, seed=22)
    ctrl_lam = DdpcController(n, j, m, p, method="reference", ridge=0.0, lam=lam)
    su, sy = ctrl.window.samples()
    for k in range(su.shape[0]):
        ctrl_lam.push(su[k], sy[k])
    r_prev = np.sin(np.arange(n * p) / 3.0).reshape(n, p)
    u_f = ctrl_lam.compute(r_prev)
    assert u_f.shape == (n, m)
    lw, lu = ctrl_lam.predictor()
    b = lw @ ctrl_lam.window.past()
    r = r_prev.ravel()
    res = minimize(
        cost,
        np.zeros(n * m),
        args=(lu, b, r, lam),
        jac=lambda u, *_: 2.0 * (lu.T @ (lu @ u + b - r) + lam * u),
        method="BFGS",
        options={"gtol": 1e-13, "maxiter": 10_000},
    )
    np.testing.assert_allclose(u_f.ravel(), res.x, rtol=0, atol=1e-8 * np.abs(res.x).max())
    # An independent route: least squares on [Lu; sqrt(lam) I] u = [r - b; 0].
    a = np.vstack((lu, np.sqrt(lam) * np.eye(n * m)))
    ls = np.linalg.lstsq(a, np.concatenate((r - b, np.zeros(n * m))), rcond=None)[0]
    np.testing.assert_allclose(u_f.ravel(), ls, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("d", [0, 1, 3, 6])
@pytest.mark.parametrize("mu", [0.0, 0.7])
def test_committed_rows_and_increment_penalty_match_bruteforce(d: int, mu: float) -> None:
    n, m, p, lam = 6, 2, 1, 0.05
    rng = np.random.default_rng(100 + d)
    lu = rng.standard_normal((n * p, n * m))
    b = rng.standard_normal(n * p)
    r = rng.standard_normal(n * p)
    u_last = rng.standard_normal(m)
    committed = rng.standard_normal((d, m))
    out = control_law(
        lu, b, r, m, lam=lam, increment_penalty=mu, u_last=u_last, committed=committed
    )
    np.testing.assert_array_equal(out[:d], committed)
    fixed = committed.ravel()

    def j_free(v: np.ndarray) -> float:
        return cost(np.concatenate((fixed, v)), lu, b, r, lam, mu, u_last, m)

    if d == n:
        return
    res = minimize(j_free, np.zeros((n - d) * m), method="BFGS", options={"gtol": 1e-12})
    np.testing.assert_allclose(out[d:].ravel(), res.x, rtol=0, atol=1e-6)
    # Exact check: the gradient of J in the free inputs vanishes at the result.
    h = 1e-6
    v = out[d:].ravel()
    grad = [(j_free(v + h * e) - j_free(v - h * e)) / (2 * h) for e in np.eye(v.size)]
    assert np.abs(grad).max() < 1e-7


def test_closed_loop_regulation_mimo_and_prediction_alignment() -> None:
    # 2x2 plant: open-loop data, then DDPC in the loop. The sequence computed after sample k
    # drives y(k+1..k+N) as predicted, and the outputs settle on the reference.
    n, j = 10, 150
    rng = np.random.default_rng(5)
    plant = random_stable_lti(4, 2, 2, rng)
    ctrl = DdpcController(n, j, 2, 2, lam=0.0, increment_penalty=0.05)
    r = np.array([1.0, -0.5])
    x = np.zeros(4)
    u_next = np.zeros(2)
    y = np.zeros(2)
    for _ in range(2 * n + j - 1 + 80):
        y = plant.c @ x
        u = rng.standard_normal(2) if not ctrl.ready else u_next
        ctrl.push(u, y)
        x = plant.a @ x + plant.b @ u  # x(k+1)
        if ctrl.ready:
            u_f = ctrl.compute(r)
            assert u_f.shape == (n, 2)
            lu, lw_wp = ctrl.prediction_terms()
            y_true = plant.predict(x, u_f).ravel()
            np.testing.assert_allclose(lw_wp + lu @ u_f.ravel(), y_true, atol=1e-6)
            u_next = u_f[0]
    np.testing.assert_allclose(y, r, atol=1e-6)


def loop_data(
    seed: int, n_samples: int, noise: float = 0.01, dither: float = 0.1
) -> tuple[DiscreteLti, np.ndarray, np.ndarray]:
    """Noisy closed-loop data of the first random plant from ``seed`` on that the loop holds."""
    for s in range(seed, seed + 50):
        rng = np.random.default_rng(s)
        plant = random_stable_lti(4, 1, 1, rng)
        try:
            return plant, *closed_loop_data(plant, n_samples, rng, noise=noise, dither=dither)
        except ValueError:
            continue
    raise AssertionError("no stable loop found")


AGREEMENT_CASES = [
    # (N, j, reference checked every `stride` steps); strides are coprime with the refresh
    # period so every phase of the Gram drift between refreshes is checked.
    (10, 100, 3),
    (20, 200, 23),
    (30, 400, 47),
    (10, 32, 1),  # near square: Z is 30 x 32
    (30, 92, 13),  # near square: Z is 90 x 92
]


@pytest.mark.parametrize(("n", "j", "stride"), AGREEMENT_CASES)
def test_fast_path_matches_reference_over_10000_steps(n: int, j: int, stride: int) -> None:
    steps = 10_000
    _, u, y = loop_data(1000 + n + j, 2 * n + j - 1 + steps, noise=0.02)
    ctrl = DdpcController(n, j, lam=0.1)
    r_f = 0.5 + 0.3 * np.sin(np.arange(n) / 4.0)[:, None]
    worst_u = worst_lu = worst_b = 0.0
    checked = 0
    for k in range(u.shape[0]):
        ctrl.push(u[k], y[k])
        if not ctrl.ready:
            continue
        u_fast = ctrl.compute(r_f)
        step = k - (2 * n + j - 2)
        if step % stride and step != steps:
            continue
        lw, lu = reference_predictor(ctrl.window.hankel(), DDPC_RIDGE)
        b = lw @ ctrl.window.past()
        u_ref = control_law(lu, b, r_f.ravel(), lam=0.1)
        lu_fast, b_fast = ctrl.prediction_terms()
        worst_u = max(worst_u, np.linalg.norm(u_fast - u_ref) / np.linalg.norm(u_ref))
        worst_lu = max(worst_lu, np.linalg.norm(lu_fast - lu) / np.linalg.norm(lu))
        worst_b = max(worst_b, np.linalg.norm(b_fast - b) / np.linalg.norm(b))
        checked += 1
    assert checked >= steps // stride
    assert ctrl.n_refreshes >= steps // 500
    assert worst_u < 1e-6, worst_u
    assert worst_lu < 1e-6, worst_lu
    assert worst_b < 1e-6, worst_b
    lw_fast, lu_fast_full = ctrl.predictor()
    lw, lu = reference_predictor(ctrl.window.hankel(), DDPC_RIDGE)
    np.testing.assert_allclose(lw_fast, lw, rtol=0, atol=1e-6 * np.abs(lw).max())
    np.testing.assert_allclose(lu_fast_full, lu, rtol=0, atol=1e-6 * np.abs(lu).max())


def test_decayed_transient_triggers_refresh_and_keeps_accuracy() -> None:
    # 1e4 times larger data leave rounding residue in S; the trace-drop refresh removes it.
    n, j = 10, 50
    _, u, y = loop_data(8, 400)
    scale = np.where(np.arange(400) < 150, 1e4, 1.0)[:, None]
    ctrl = DdpcController(n, j, refresh_every=10_000)
    for k in range(400):
        ctrl.push(u[k] * scale[k], y[k] * scale[k])
    assert ctrl.n_refreshes >= 1
    _, lu = reference_predictor(ctrl.window.hankel(), DDPC_RIDGE)
    lu_fast, _ = ctrl.prediction_terms()
    assert np.linalg.norm(lu_fast - lu) / np.linalg.norm(lu) < 1e-9


def test_reference_method_equals_oracle_and_fast_path() -> None:
    n, j = 8, 60
    _, u, y = loop_data(9, 2 * n + j + 20)
    ref = DdpcController(n, j, method="reference", ridge=DDPC_RIDGE)
    fast = DdpcController(n, j)
    for k in range(u.shape[0]):
        ref.push(u[k], y[k])
        fast.push(u[k], y[k])
    np.testing.assert_allclose(fast.compute(0.3), ref.compute(0.3), rtol=1e-8)
    np.testing.assert_allclose(fast.predictor()[1], ref.predictor()[1], rtol=1e-8, atol=1e-12)


def test_excitation_report() -> None:
    n, j = 8, 80
    plant = random_stable_lti(4, 1, 1, np.random.default_rng(3))
    pe, _ = open_loop_window(plant, n, j, seed=4)
    rep = pe.excitation()
    assert rep.sufficient, rep.reason
    assert rep.input_rank == rep.input_rows == 2 * n
    assert rep.rank == 2 * n + 4  # noise-free order-4 data: rank 2Nm + n < N(p + 2m)
    assert rep.n_rows == 3 * n and rep.cond == np.inf
    # Noise-free closed loop without dither: u is a function of past data.
    rng = np.random.default_rng(5)
    u, y = closed_loop_data(plant, 2 * n + j + 200, rng, dither=0.0, noise=0.0)
    loop = DdpcController(n, j)
    for k in range(u.shape[0]):
        loop.push(u[k], y[k])
    bad = loop.excitation()
    assert not bad.sufficient and bad.innovation < 1e-8, bad
    # Excited by sensor noise only: inputs have full rank, Uf is barely excited beyond Wp.
    u, y = closed_loop_data(plant, 2 * n + j + 200, rng, dither=0.0, noise=1e-7)
    faint = DdpcController(n, j)
    for k in range(u.shape[0]):
        faint.push(u[k], y[k])
    weak = faint.excitation()
    assert not weak.sufficient and weak.input_rank == 2 * n, weak
    assert "dither" in weak.reason
    # Constant input: not persistently exciting at all.
    const = DdpcController(n, j)
    for k in range(2 * n + j - 1):
        const.push(1.0, float(k))
    rep_c = check_excitation(const.window.hankel())
    assert not rep_c.sufficient and rep_c.input_rank == 1
    assert "persistently exciting" in rep_c.reason


def test_validation_errors() -> None:
    with pytest.raises(ValueError, match="lam or increment_penalty"):
        DdpcController(lam=0.0)
    with pytest.raises(ValueError, match="ridge"):
        DdpcController(ridge=0.0)
    with pytest.raises(ValueError, match="ridge"):
        DdpcController(ridge=float("nan"), method="reference")
    with pytest.raises(ValueError, match="method"):
        DdpcController(method="magic")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="refresh_every"):
        DdpcController(refresh_every=0)
    with pytest.raises(ValueError, match="lam must be finite"):
        DdpcController(lam=-1.0)
    with pytest.raises(ValueError, match="horizon"):
        DdpcController(0)
    ctrl = DdpcController(3, 10, 2, 1)
    with pytest.raises(RuntimeError, match="needs 15 samples"):
        ctrl.compute(0.0)
    with pytest.raises(ValueError, match=r"u must have shape \(2,\)"):
        ctrl.push(1.0, 1.0)
    with pytest.raises(ValueError, match="y must be finite"):
        ctrl.push([1.0, 2.0], np.nan)
    rng = np.random.default_rng(0)
    for _ in range(15):
        ctrl.push(rng.standard_normal(2), rng.standard_normal(1))
    with pytest.raises(ValueError, match="r_f must have shape"):
        ctrl.compute(np.zeros(2))
    with pytest.raises(ValueError, match="r_f must be finite"):
        ctrl.compute(np.full((3, 1), np.inf))
    with pytest.raises(ValueError, match="committed must be"):
        ctrl.compute(0.0, committed=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="committed must be finite"):
        ctrl.compute(0.0, committed=np.full((1, 2), np.nan))
    with pytest.raises(ValueError, match="u_last must be finite"):
        ctrl.compute(0.0, u_last=[0.0, np.nan])
    with pytest.raises(ValueError, match="u_last is required"):
        control_law(np.eye(3), np.zeros(3), np.zeros(3), increment_penalty=1.0)
    with pytest.raises(ValueError, match="ridge must be finite"):
        reference_predictor(ctrl.window.hankel(), -1.0)
    out = ctrl.compute(np.ones((3, 1)), committed=np.ones((2, 2)))
    np.testing.assert_array_equal(out[:2], np.ones((2, 2)))
