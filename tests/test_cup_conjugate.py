"""The conjugate-coordinate prediction (``LocalLinearCup(coords="conjugate")``): the Newton
solve satisfies its fixed-point equation, and its derivatives match finite differences."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.core.cup import CupDataset, LocalLinearCup, conjugate_solve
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


def _G(Kinvh, Wq, Wfbar, Xbar, sx, u):  # an independent evaluation of the solve's equation
    return np.asarray(u - Kinvh @ ((deformation_conjugate_map(Xbar + sx * u) @ Wq - Wfbar) * sx))


def test_affine_equation_gives_the_root_or_its_radial_clip(solve_inputs):
    """With W' = 0, Γ(X)W' = 0 and G is affine: the path is the segment from 0 to the root
    u* = −K̂⁻¹(mean ΓW·sx), so the solve returns u* inside the ball and its radial clip outside."""
    Kinvh, _, Wfbar, Xbar, sx = solve_inputs()
    ustar = -np.asarray(Kinvh) @ (np.asarray(Wfbar) * np.asarray(sx))
    n = np.linalg.norm(ustar)
    inside = conjugate_solve(Kinvh, jnp.zeros(6), Wfbar, Xbar, sx, 2.0 * n)
    assert not bool(inside.clipped) and not bool(inside.unsolved)
    assert np.allclose(np.asarray(inside.u), ustar, rtol=1e-12, atol=1e-12 * n)
    out = conjugate_solve(Kinvh, jnp.zeros(6), Wfbar, Xbar, sx, 0.4 * n)
    assert bool(out.clipped) and not bool(out.unsolved)
    assert np.allclose(np.asarray(out.u), 0.4 * ustar, rtol=1e-10, atol=1e-10 * n)


def test_root_and_exit_point_lie_on_the_homotopy_path(solve_inputs):
    """Nonlinear G: inside the ball the result is a root; with a smaller ball it is a point of
    the sphere where G(u) = λ G(0) with 0 < λ < 1 (checked with an independent G)."""
    args = solve_inputs()
    g0 = _G(*args, np.zeros(6))
    root = conjugate_solve(*args, 1e3)
    assert not bool(root.unsolved) and not bool(root.clipped)
    assert np.max(np.abs(_G(*args, root.u))) < 1e-12 * np.max(np.abs(g0))
    assert np.max(np.abs(np.asarray(root.u) + g0)) > 0.1 * np.max(np.abs(g0))  # the nonlinearity matters here
    L = 0.5 * float(np.linalg.norm(root.u))
    ex = conjugate_solve(*args, L)
    assert bool(ex.clipped) and not bool(ex.unsolved)
    u = np.asarray(ex.u)
    assert abs(np.linalg.norm(u) - L) < 1e-12 * L
    r = _G(*args, u)
    lam = r @ g0 / (g0 @ g0)
    assert 0.0 < lam < 1.0
    assert np.max(np.abs(r - lam * g0)) < 1e-12 * np.max(np.abs(g0))


@pytest.mark.parametrize("clip", [False, True])
@pytest.mark.parametrize("mode", ["fwd", "rev"])
def test_solve_derivatives_match_finite_differences(mode, clip, solve_inputs):
    """d u / d W′ of the root and of the exit point (the bordered system's implicit derivative)."""
    Kinvh, Wq, Wfbar, Xbar, sx = solve_inputs()
    L = 1e3 if not clip else 0.5 * float(np.linalg.norm(conjugate_solve(Kinvh, Wq, Wfbar, Xbar, sx, 1e3).u))
    v = jnp.asarray(np.random.default_rng(5).standard_normal(6))

    def f(w):
        sol = conjugate_solve(Kinvh, w, Wfbar, Xbar, sx, L)
        return jnp.dot(sol.u, v)

    assert bool(conjugate_solve(Kinvh, Wq, Wfbar, Xbar, sx, L).clipped) == clip
    for seed in range(3):
        d = jnp.asarray(np.random.default_rng(6 + seed).standard_normal(6)) * jnp.abs(Wq)
        h = 1e-6
        fd = (f(Wq + h * d) - f(Wq - h * d)) / (2 * h)
        g = jax.jvp(f, (Wq,), (d,))[1] if mode == "fwd" else jnp.dot(jax.grad(f)(Wq), d)
        assert abs(float(g - fd)) <= 1e-6 * max(1.0, abs(float(fd)))


def test_unsettled_solve_is_flagged_and_stays_in_the_ball(solve_inputs):
    """One step cannot settle a nonlinear G: unsolved, and u is kept within the ball."""
    args = solve_inputs()
    L = 0.5 * float(np.linalg.norm(conjugate_solve(*args, 1e3).u))
    for lim in (1e3, L):
        sol = conjugate_solve(*args, lim, steps=1)
        assert bool(sol.unsolved)
        assert np.linalg.norm(np.asarray(sol.u)) <= lim * (1 + 1e-12)


def test_unsolved_queries_are_extrapolated(model):
    info = dataclasses.replace(model, conj_steps=1).local_fit_info(_queries(model))
    uns = np.asarray(info.unsolved)
    assert uns.any()
    assert np.all(np.asarray(info.extrapolated)[uns])
