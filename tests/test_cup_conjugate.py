"""The conjugate-coordinate prediction (``LocalLinearCup(coords="conjugate")``): the Newton
solve satisfies its fixed-point equation, and its derivatives match finite differences."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.core.cup import CupDataset, LocalLinearCup
from cupjax.core.spatial import deformation_conjugate_map


@pytest.fixture(scope="module")
def model():
    # a nonlinear synthetic cup: W from a stiffness at the conjugate force, so Γ(X) matters
    rng = np.random.default_rng(0)
    X = rng.standard_normal((400, 6)) * np.array([2e-3, 2e-3, 3e-3, 0.2, 0.2, 0.02]) + np.array([0, 0, -0.01, 0, 0, 0])
    K = np.diag([900.0, 900.0, 800.0, 0.3, 0.3, 1.0])
    F = X @ K.T
    G = np.asarray(deformation_conjugate_map(jnp.asarray(X)))
    W = np.linalg.solve(G, F[..., None])[..., 0]  # Γ(X) W = K X
    W += 0.01 * W.std(0) * rng.standard_normal(W.shape)
    return LocalLinearCup.fit(CupDataset(X, W), k=20, coords="conjugate")


def _queries(model, n=8):
    rng = np.random.default_rng(1)
    W = np.asarray(model.W)
    return jnp.asarray(W[rng.integers(0, len(W), n)] * (1 + 0.03 * rng.standard_normal((n, 6))))


def test_prediction_solves_the_fixed_point(model):
    """X' = X̄ + K⁻¹(Γ(X')W' − mean ΓW), checked on the returned X with an independent evaluation."""
    Wq = _queries(model)
    info = model.local_fit_info(Wq)
    for i in range(len(Wq)):
        if bool(info.clipped[i]) or bool(info.unsolved[i]):
            continue
        idx = np.asarray(info.index[i])
        Wfbar = np.asarray(model.Wfit)[idx].mean(0)
        lhs = np.asarray(info.K[i]) @ (np.asarray(info.X[i]) - np.asarray(info.Xbar[i]))
        rhs = np.asarray(deformation_conjugate_map(info.X[i])) @ np.asarray(Wq[i]) - Wfbar
        assert np.allclose(lhs, rhs, rtol=1e-7, atol=1e-9 * np.abs(rhs).max())


def test_more_steps_change_nothing(model):
    Wq = _queries(model)
    a = model.predict(Wq)
    b = dataclasses.replace(model, conj_steps=30).predict(Wq)
    assert np.max(np.abs(np.asarray(a - b))) < 1e-10


@pytest.mark.parametrize("mode", ["fwd", "rev"])
def test_gradient_matches_finite_differences(model, mode):
    Wq = _queries(model, 3)
    v = jnp.asarray(np.random.default_rng(2).standard_normal(6))

    def f(w):
        return jnp.sum(model.predict(w) * jnp.array([1e3, 1e3, 1e3, 1.0, 1.0, 1.0]) * v)

    for w in Wq:
        h = 1e-6 * jnp.abs(w).max()
        d = jnp.asarray(np.random.default_rng(3).standard_normal(6))
        fd = (f(w + h * d) - f(w - h * d)) / (2 * h)
        g = jax.jvp(f, (w,), (d,))[1] if mode == "fwd" else jnp.dot(jax.grad(f)(w), d)
        assert abs(float(g - fd)) <= 1e-5 * max(1.0, abs(float(fd)))
