"""The cup model's held-out accuracy (cupjax.core.cup_accuracy) and the height observer's per-step
noise built from it (cupjax.core.observer.measurement_information)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.core import controller as C
from cupjax.core import spatial as sp
from cupjax.core import system as S
from cupjax.core.cup import LocalLinearCup
from cupjax.core.cup_accuracy import force_error_prior, heldout_errors, model_errors
from cupjax.core.plan import TiltPlan
from cupjax.core.task import box_task
from cupjax.io.datasets import read_dataset
from cupjax.paths import shipped_analytic_dataset, shipped_dataset

TASK = box_task(0.108, (0.0384,) * 3, (0.02304, 0.0, 0.0384))


def _linear_pairs(n=600, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(6, 6))
    D = np.diag(np.sqrt([300.0, 300.0, 900.0, 0.5, 0.5, 0.2]))  # √(N/m) … √(N·m/rad)
    K = D @ (A @ A.T / 6.0 + np.eye(6)) @ D  # SPD, coupled
    X = rng.uniform(-1, 1, (n, 6)) * np.r_[3e-3, 3e-3, 5e-3, 0.3, 0.3, 0.05]
    W = X @ K.T
    return X + noise * rng.normal(size=X.shape) * np.r_[1, 1, 1, 0, 0, 0], W


def test_an_exactly_linear_cup_is_predicted_exactly_held_out():
    X, W = _linear_pairs()
    e = heldout_errors(X, W, k=20, coords="physical")
    assert e["n"] == 60
    assert np.all(e["deformation"] < 1e-9) and np.all(e["force"] < 1e-6)


def test_held_out_error_of_noisy_deformations_is_the_noise():
    """X read with Gaussian noise σ on the positions: the held-out RMS error is σ (the local
    fits average 20 neighbours, so they add ≈ 1/20 of it in variance)."""
    sigma = 2e-4
    X, W = _linear_pairs(n=3000, noise=sigma, seed=1)
    e = heldout_errors(X, W, k=20, coords="physical")["deformation"][:3]
    assert np.all((0.9 * sigma < e) & (e < 1.3 * sigma)), e / sigma


def test_bad_input_is_refused():
    X, W = _linear_pairs(n=50)
    with pytest.raises(ValueError, match="too few"):
        heldout_errors(X, W, holdout=0.1, k=20)
    with pytest.raises(ValueError, match="holdout"):
        heldout_errors(X, W, holdout=1.5)
    with pytest.raises(ValueError, match="cup_force_error"):
        force_error_prior(None, "guess")
    with pytest.raises(ValueError, match="cup_force_error"):
        force_error_prior(None, (1.0, 1.0, -1.0, 1.0, 1.0, 1.0))
    assert force_error_prior(S.LinearCup.default()).shape == (0,)  # a model without data: none


@pytest.mark.parametrize("path", [shipped_analytic_dataset(), shipped_dataset()], ids=["analytic", "fitted"])
def test_the_observers_noise_model_is_calibrated_held_out(path):
    """The per-step position uncertainty K⁻¹ diag(σ_w) (σ_w the held-out force error) predicts the
    size of the held-out deformation errors query by query: their RMS in units of the predicted
    std is ≈ 1 on both shipped collections (and on the fitted plant's, where the cup is soft on
    its plateau, it follows the queries: log-correlation > 0.3)."""
    ds = read_dataset(path)
    X, W = np.asarray(ds.X), np.asarray(ds.W)
    sig_w = heldout_errors(X, W, k=20, coords="conjugate")["force"]
    idx = np.random.default_rng(0).permutation(len(X))
    n = len(X) // 10
    te, tr = idx[:n], idx[n:]
    from cupjax.core.cup import CupDataset

    m = LocalLinearCup.fit(CupDataset(X[tr], W[tr], {}), k=20, coords="conjugate")
    K, Xp = (np.asarray(a) for a in jax.jit(jax.vmap(m.local_fit))(jnp.asarray(W[te])))
    e = (Xp - X[te])[:, :3]
    Ci = np.linalg.solve(K, np.broadcast_to(np.diag(sig_w), K.shape))[:, :3]
    pred = np.sqrt(np.sum(Ci**2, axis=2))
    ratio = np.sqrt(np.mean((e / pred) ** 2, axis=0))
    assert np.all((0.7 < ratio) & (ratio < 1.3)), ratio
    if "fitted" in str(path):
        assert np.corrcoef(np.log(pred[:, 2]), np.log(np.abs(e[:, 2]) + 1e-12))[0, 1] > 0.3


def test_measurement_information_closed_form():
    """With no free object motion (P = I) the step's information is the inverse of
    height_noise² I + R_C [K⁻¹ diag(σ_w²) K⁻ᵀ]_pp R_Cᵀ; without σ_w it is I/height_noise² on the
    range of P."""
    cup = S.LinearCup.default()
    sw = np.array([0.1, 0.12, 0.2, 0.008, 0.009, 0.002])
    params = C.ControllerParams.make(TASK, cup, TiltPlan.make(20.0), backend="interior", cup_force_error=sw)
    K = np.asarray(cup.local_fit(jnp.zeros(6))[0])
    g_h = sp.Pose(sp.so3_exp(jnp.array([0.2, -0.3, 0.1])), jnp.array([0.01, 0.0, 0.2]))
    R_c = np.asarray(S.cup_frame(TASK, g_h).R)
    Cp = np.linalg.solve(K, np.diag(sw))[:3]
    cov = float(params.height_noise) ** 2 * np.eye(3) + R_c @ Cp @ Cp.T @ R_c.T
    info = np.asarray(C.measurement_information(params, g_h, jnp.eye(3), jnp.asarray(K)))
    np.testing.assert_allclose(info, np.linalg.inv(cov), rtol=1e-9)
    # without σ_w, on a projector's range: 1/σ² there (the rows lie in it)
    off = C.ControllerParams.make(TASK, cup, TiltPlan.make(20.0), backend="interior")
    assert off.cup_force_error.shape == (0,)
    u = np.array([1.0, 2.0, 0.5]) / np.linalg.norm([1.0, 2.0, 0.5])
    P = np.eye(3) - np.outer(u, u)
    info = np.asarray(C.measurement_information(off, g_h, jnp.asarray(P), jnp.asarray(K)))
    np.testing.assert_allclose(P @ info @ P, P / float(off.height_noise) ** 2, rtol=1e-9, atol=1e-6)


def test_model_errors_are_cached_and_copied():
    ds = read_dataset(shipped_dataset())
    m = LocalLinearCup.fit(ds, k=20, coords="conjugate")
    a = model_errors(m)
    a["force"][:] = -1.0
    b = model_errors(m)
    assert np.all(b["force"] > 0) and b["n"] == round(0.1 * ds.n)
