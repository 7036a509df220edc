"""The local linear cup model: exact recovery, SPD-ness, degenerate data, jit/vmap/grad."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from cupjax import CupDataset, LocalLinearCup
from cupjax.core.cup import GlobalLinearCup, safe_eigh, spd_geometric_fit

XS = np.r_[[0.003] * 3, [0.1] * 3]  # typical deformation scale (m, rad)


def random_spd(rng, cond=30.0):
    """An SPD stiffness with SI-plausible blocks (N/m ~ 1e3, N·m/rad ~ 1)."""
    A = rng.normal(size=(6, 6))
    K = A @ A.T + (np.trace(A @ A.T) / 6 / cond) * np.eye(6)
    S = np.diag([30.0, 30, 30, 1, 1, 1])
    return S @ K @ S


def linear_data(rng, n=200, K=None):
    K = random_spd(rng) if K is None else K
    X = rng.normal(size=(n, 6)) * XS
    c = rng.normal(size=6) * np.r_[1, 1, 1, 0.01, 0.01, 0.01]
    W = X @ K.T + c
    return K, c, X, W


def test_exact_recovery_of_linear_data():
    rng = np.random.default_rng(0)
    K, c, X, W = linear_data(rng)
    m = LocalLinearCup.fit(CupDataset(X, W), k=8, clip=np.inf, guard=np.inf)
    Wq = W[:5] + 0.3 * (W[5:10] - W[:5])
    Kf, Xf = m.local_fit(Wq)
    assert np.max(np.abs(Kf - K)) / np.max(np.abs(K)) < 1e-8
    Xtrue = np.linalg.solve(K, (Wq - c).T).T
    np.testing.assert_allclose(Xf, Xtrue, rtol=0, atol=1e-12)
    # k = 6 neighbours in general position give a rank-5 centred set: one direction has
    # no data, so exact recovery needs k >= 7; check k = 7 too
    Kf7, _ = LocalLinearCup.fit(CupDataset(X, W), k=7).local_fit(Wq[0])
    assert np.max(np.abs(Kf7 - K)) / np.max(np.abs(K)) < 1e-8


def test_recovery_is_scale_invariant():
    """The SPD solution of K P K = M does not depend on the scaling (x̂ = X/s, ŵ = W s)."""
    rng = np.random.default_rng(1)
    K, _, X, W = linear_data(rng, n=50)
    ds = CupDataset(X, W)
    a = LocalLinearCup.fit(ds, k=12).local_fit(W[3])[0]
    b = LocalLinearCup.fit(ds, k=12, x_scale=np.r_[1, 2, 3, 4, 5, 6] * 0.01).local_fit(W[3])[0]
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * np.abs(K).max())
    # ... numerically it does: badly scaled coordinates (here 1e-3 m vs 50 rad per unit)
    # push a well-excited direction under the "no data" threshold
    bad = LocalLinearCup.fit(ds, k=12, x_scale=np.r_[1, 7, 0.1, 3, 1e-2, 50]).local_fit_info(W[3])
    assert int(bad.n_unexcited) == 1


def test_chen_mcinroy_formula_is_the_geometric_mean():
    """K = P^{-1/2}(P^{1/2} M P^{1/2})^{1/2} P^{-1/2} solves K P K = M, by scipy's sqrtm."""
    from scipy.linalg import sqrtm

    rng = np.random.default_rng(2)
    Xt, Wt = rng.normal(size=(20, 6)), rng.normal(size=(20, 6))
    Xt -= Xt.mean(0)
    Wt -= Wt.mean(0)
    K, Kinv, n_un = spd_geometric_fit(jnp.asarray(Xt), jnp.asarray(Wt))
    P, M = Xt.T @ Xt, Wt.T @ Wt
    Ph = np.real(sqrtm(P))
    Pmh = np.linalg.inv(Ph)
    Kref = Pmh @ np.real(sqrtm(Ph @ M @ Ph)) @ Pmh
    np.testing.assert_allclose(K, Kref, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(K @ P @ K, M, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(Kinv @ K, np.eye(6), atol=1e-9)
    assert int(n_un) == 0


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), k=st.sampled_from([2, 7, 15]), dup=st.integers(0, 4))
def test_K_is_symmetric_psd_for_arbitrary_data(seed, k, dup):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(30, 6)) * XS * rng.uniform(0, 1, size=6)
    W = rng.normal(size=(30, 6)) * np.r_[3, 3, 3, 0.05, 0.05, 0.05]
    X[:dup] = X[dup]  # some duplicate samples
    W[:dup] = W[dup]
    m = LocalLinearCup.fit(CupDataset(X, W), k=k)
    K, Xp = m.local_fit(W[:4] + rng.normal(size=(4, 6)) * 0.1)
    K = np.asarray(K)
    assert np.all(np.isfinite(K)) and np.all(np.isfinite(Xp))
    np.testing.assert_allclose(K, np.swapaxes(K, -1, -2), rtol=0, atol=1e-12 * np.abs(K).max())
    # eigenvalues in the power-preserving scaled coordinates (SI blocks differ by 1e6)
    s = np.asarray(m.x_scale)
    ev = np.linalg.eigvalsh(K * s[:, None] * s[None, :])
    assert np.all(ev >= -1e-9 * np.abs(ev).max(axis=-1, keepdims=True))


def test_invariance_to_neighbour_order():
    rng = np.random.default_rng(3)
    Xt, Wt = rng.normal(size=(12, 6)), rng.normal(size=(12, 6))
    perm = rng.permutation(12)
    a = spd_geometric_fit(jnp.asarray(Xt - Xt.mean(0)), jnp.asarray(Wt - Wt.mean(0)))
    b = spd_geometric_fit(jnp.asarray((Xt - Xt.mean(0))[perm]), jnp.asarray((Wt - Wt.mean(0))[perm]))
    np.testing.assert_allclose(a[0], b[0], rtol=1e-10, atol=1e-12)
    # and the whole model: shuffling the dataset leaves the prediction unchanged
    K, c, X, W = linear_data(rng, n=60)
    W = W + rng.normal(size=W.shape) * 0.05  # not exactly linear
    p = rng.permutation(60)
    q = W[7] + 0.01
    m1 = LocalLinearCup.fit(CupDataset(X, W), k=10)
    m2 = LocalLinearCup.fit(CupDataset(X[p], W[p]), k=10)
    np.testing.assert_allclose(m1.local_fit(q)[1], m2.local_fit(q)[1], rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("case", ["duplicates", "collinear", "no_variance_in_one_axis", "constant_W"])
def test_degenerate_neighbourhoods_stay_finite(case):
    rng = np.random.default_rng(4)
    n = 12
    X = rng.normal(size=(n, 6)) * XS
    W = rng.normal(size=(n, 6)) * np.r_[3, 3, 3, 0.05, 0.05, 0.05]
    if case == "duplicates":
        X[:] = X[0]
        W[:] = W[0]
    elif case == "collinear":
        t = rng.normal(size=(n, 1))
        X = t * X[:1]
        W = t * W[:1]
    elif case == "no_variance_in_one_axis":
        X[:, 5] = 0.01
    else:
        W[:] = W[0]
    m = LocalLinearCup.fit(CupDataset(X, W), k=n)
    q = jnp.asarray(W[0] + 0.1 * rng.normal(size=6) * np.r_[1, 1, 1, 0.01, 0.01, 0.01])
    info = m.local_fit_info(q)
    assert np.all(np.isfinite(info.K)) and np.all(np.isfinite(info.X))
    g = jax.jit(jax.grad(lambda w: jnp.sum(m.local_fit(w)[1]) + jnp.sum(m.local_fit(w)[0])))(q)
    assert np.all(np.isfinite(g))
    gd = jax.jit(jax.grad(lambda mm: jnp.sum(mm.local_fit(q)[0])))(m)
    assert np.all(np.isfinite(gd.X)) and np.all(np.isfinite(gd.W))
    if case == "no_variance_in_one_axis":
        # the unexcited torsion direction gets unexcited_factor × the typical stiffness:
        # the step along it scales exactly as 1 / factor
        assert int(info.n_unexcited) == 1
        soft = LocalLinearCup.fit(CupDataset(X, W), k=n, unexcited_factor=1.0, clip=np.inf).local_fit_info(q)
        stiff = LocalLinearCup.fit(CupDataset(X, W), k=n, unexcited_factor=1e3, clip=np.inf).local_fit_info(q)
        np.testing.assert_allclose(stiff.X[5] - 0.01, 1e-3 * (soft.X[5] - 0.01), rtol=1e-6)
        assert abs(float(soft.X[5] - 0.01)) > 0
        np.testing.assert_allclose(stiff.X[:5], soft.X[:5], rtol=1e-8, atol=1e-12)
    if case in ("duplicates", "collinear"):
        assert int(info.n_unexcited) >= 5


def test_k_larger_than_dataset_is_a_clear_error():
    rng = np.random.default_rng(5)
    ds = CupDataset(rng.normal(size=(10, 6)) * XS, rng.normal(size=(10, 6)) * 0.01)
    with pytest.raises(ValueError, match=r"k = 30 neighbours but the dataset has only N = 10 samples"):
        LocalLinearCup.fit(ds, k=30)
    with pytest.raises(ValueError, match="unexcited must be 'rigid' or 'free'"):
        LocalLinearCup.fit(ds, k=5, unexcited="soft")
    with pytest.raises(ValueError, match="fixed_axes must be X axes 0..5"):
        LocalLinearCup.fit(ds, k=5, fixed_axes=(6,))


def test_fixed_axis_rigid_vs_free():
    rng = np.random.default_rng(6)
    K, c, X, W = linear_data(rng, n=80)
    ds = CupDataset(X, W)
    q = W[2] + 0.2 * (W[3] - W[2])
    rigid = LocalLinearCup.fit(ds, k=20, fixed_axes=(5,)).local_fit_info(q)
    free = LocalLinearCup.fit(ds, k=20, fixed_axes=(5,), unexcited="free").local_fit_info(q)
    full = LocalLinearCup.fit(ds, k=20).local_fit_info(q)
    for info in (rigid, free):
        np.testing.assert_allclose(info.K[5, :5], 0.0, atol=1e-12)
        assert int(info.n_unexcited) == 1
    s5 = float(LocalLinearCup.fit(ds, k=20).x_scale[5])
    kr, kf = float(rigid.K[5, 5]) * s5**2, float(free.K[5, 5]) * s5**2
    assert kr > 1e5 * kf  # 1e3 vs 1e-3 times the typical (scaled) stiffness
    assert abs(float(rigid.X[5] - rigid.Xbar[5])) < 1e-3 * abs(float(full.X[5] - full.Xbar[5])) + 1e-12


def test_extrapolation_guard_flags_and_clips():
    rng = np.random.default_rng(7)
    K, c, X, W = linear_data(rng, n=100)
    m = LocalLinearCup.fit(CupDataset(X, W), k=15, clip=2.0, guard=3.0)
    near = m.local_fit_info(W[0])
    assert not bool(near.extrapolated) and float(near.distance) < 3.0
    far = m.local_fit_info(W[0] + 100 * W.std(0))
    assert bool(far.extrapolated) and bool(far.clipped) and float(far.distance) > 3.0
    s = np.asarray(m.x_scale)
    Xk = np.asarray(m.X)[np.asarray(far.index)]
    spread = np.sqrt(np.mean(np.sum(((Xk - Xk.mean(0)) / s) ** 2, -1)))
    step = np.linalg.norm((np.asarray(far.X) - np.asarray(far.Xbar)) / s)
    np.testing.assert_allclose(step, 2.0 * spread, rtol=1e-9)


def test_jit_vmap_and_batch_shapes_agree():
    rng = np.random.default_rng(8)
    K, c, X, W = linear_data(rng, n=100)
    W = W + 0.02 * rng.normal(size=W.shape)
    m = LocalLinearCup.fit(CupDataset(X, W), k=12)
    q = jnp.asarray(W[:6].reshape(2, 3, 6) * 1.01)
    Kb, Xb = jax.jit(lambda mm, w: mm.local_fit(w))(m, q)
    assert Kb.shape == (2, 3, 6, 6) and Xb.shape == (2, 3, 6)
    Kv, Xv = jax.vmap(jax.vmap(m.local_fit))(q)
    K1, X1 = m.local_fit(q[1, 2])
    np.testing.assert_allclose(Kb, Kv, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(Xb[1, 2], X1, rtol=1e-12, atol=1e-15)


def test_gradients_match_finite_differences():
    rng = np.random.default_rng(9)
    K, c, X, W = linear_data(rng, n=60)
    W = W + 0.05 * rng.normal(size=W.shape) * np.r_[1, 1, 1, 0.01, 0.01, 0.01]
    m = LocalLinearCup.fit(CupDataset(X, W), k=12)
    q = jnp.asarray(W[4] * 0.98)
    # w.r.t. the query (the neighbour set is piecewise constant; the step stays inside)
    check_grads(jax.jit(lambda w: m.local_fit(w)[1]), (q,), order=1, modes=["rev", "fwd"], eps=1e-6, rtol=1e-4)
    # w.r.t. the dataset values (K and X depend smoothly on the neighbours' X and W):
    # forward and reverse mode against central differences along directions scaled to
    # the data (X ~ mm / 0.1 rad, W ~ N / 0.01 N·m)
    @jax.jit
    def f(Xd, Wd):
        mm = LocalLinearCup(Xd, Wd, m.dist_weight, m.x_scale, m.unexcited_factor, k=m.k)
        Kf, Xf = mm.local_fit(q)
        return jnp.concatenate([Kf.ravel() * 1e-3, Xf * 1e3])

    args = (jnp.asarray(X), jnp.asarray(W))
    dX = jnp.asarray(rng.normal(size=X.shape) * XS)
    dW = jnp.asarray(rng.normal(size=W.shape) * np.r_[1, 1, 1, 0.01, 0.01, 0.01])
    eps = 1e-5
    fd = (f(X + eps * dX, W + eps * dW) - f(X - eps * dX, W - eps * dW)) / (2 * eps)
    y, jv = jax.jvp(f, args, (dX, dW))
    np.testing.assert_allclose(jv, fd, rtol=1e-5, atol=1e-6 * float(jnp.abs(fd).max()))
    ct = jnp.asarray(rng.normal(size=y.shape))
    gX, gW = jax.vjp(f, *args)[1](ct)
    np.testing.assert_allclose(jnp.vdot(gX, dX) + jnp.vdot(gW, dW), jnp.vdot(ct, fd), rtol=1e-6)
    # the SPD fit itself, second order
    Xt, Wt = rng.normal(size=(10, 6)), rng.normal(size=(10, 6))
    spd = jax.jit(lambda a, b: spd_geometric_fit(a - a.mean(0), b - b.mean(0))[0])
    check_grads(spd, (Xt, Wt), order=2, eps=1e-5, rtol=1e-3)


def test_safe_eigh_gradient_finite_at_repeated_eigenvalues():
    A = jnp.diag(jnp.array([1.0, 1.0, 2.0]))
    g = jax.jacfwd(lambda a: safe_eigh(a)[1])(A)
    assert np.all(np.isfinite(g))
    gplain = jax.jacfwd(lambda a: jnp.linalg.eigh(a)[1])(A)
    assert not np.all(np.isfinite(gplain))  # what the guard is for
    # well separated: same eigenvalue derivatives as jnp.linalg.eigh
    B = jnp.array([[2.0, 0.3, 0.1], [0.3, 1.0, 0.2], [0.1, 0.2, 3.0]])
    check_grads(lambda a: safe_eigh(0.5 * (a + a.T))[0], (B,), order=1, eps=1e-6)
    np.testing.assert_allclose(jax.jacfwd(lambda a: safe_eigh(a)[0])(B), jax.jacfwd(lambda a: jnp.linalg.eigh(a)[0])(B),
                               rtol=1e-9, atol=1e-12)


def test_global_linear_baseline_recovers_a_linear_map():
    rng = np.random.default_rng(10)
    K, c, X, W = linear_data(rng, n=50)
    g = GlobalLinearCup.fit(CupDataset(X, W))
    np.testing.assert_allclose(g.A, np.linalg.inv(K), rtol=1e-7, atol=1e-9 * np.abs(np.linalg.inv(K)).max())
    np.testing.assert_allclose(g.predict(W), X, atol=1e-12)


def test_model_is_a_pytree_jit_argument_without_recompiling():
    rng = np.random.default_rng(11)
    _, _, X, W = linear_data(rng, n=40)
    f = jax.jit(lambda mm, w: mm.local_fit(w)[1])
    m1 = LocalLinearCup.fit(CupDataset(X, W), k=8)
    m2 = LocalLinearCup.fit(CupDataset(X * 0.5, W), k=8)
    f(m1, W[0])
    n0 = f._cache_size()
    f(m2, W[0])
    assert f._cache_size() == n0


def test_blocked_knn_matches_top_k():
    from cupjax.core.cup import smallest_k

    rng = np.random.default_rng(12)
    for n, chunk in ((50, None), (3000, None), (3000, 64), (10_000, None)):  # below / above the tournament
        d = jnp.asarray(rng.exponential(size=n))                           # threshold; 64: a padded last chunk
        ref = np.sort(np.asarray(jax.lax.top_k(-d, 20)[1]))
        got = np.asarray(jax.jit(lambda x: smallest_k(x, 20, chunk))(d))  # noqa: B023  (used at once)
        np.testing.assert_array_equal(np.sort(got), ref)
        assert np.all(np.diff(np.asarray(d)[got]) >= 0)  # ascending
    # ties and several of the k smallest in one chunk: the values are the k smallest, no index twice
    d = np.round(rng.exponential(size=3000), 1)
    d[64:80] = -1.0
    got = np.asarray(jax.jit(lambda x: smallest_k(x, 20))(jnp.asarray(d)))
    assert len(set(got.tolist())) == 20
    np.testing.assert_array_equal(d[got], np.sort(d)[:20])
    _, _, X, W = linear_data(rng, n=3000)
    ds = CupDataset(X, W + rng.normal(size=W.shape) * 0.01)
    q = jnp.asarray(W[:70] * 1.01)  # > one query block
    a = LocalLinearCup.fit(ds, k=20).local_fit_info(q)
    b = LocalLinearCup.fit(ds, k=20, knn="top_k").local_fit_info(q)
    np.testing.assert_array_equal(np.sort(a.index, -1), np.sort(b.index, -1))
    np.testing.assert_allclose(a.X, b.X, rtol=1e-9, atol=1e-14)


def test_blocked_knn_order_equals_a_stable_argsort_with_ties():
    """Exact order, not just the set: the first k of a stable argsort (ties by lowest index),
    on random data with and without ties, +inf entries, padded last chunks, and under vmap."""
    from cupjax.core.cup import smallest_k

    rng = np.random.default_rng(7)
    for trial in range(12):
        n = (10_000, 3001, 3000)[trial % 3]
        d = (rng.random(n) if trial % 4 == 0 else
             rng.integers(0, (2, 5, 40, 1000)[trial % 4], n).astype(float))
        if trial % 5 == 0:
            d[rng.integers(0, n, 40)] = np.inf
        for chunk in (None, 64):
            got = np.asarray(jax.jit(lambda x: smallest_k(x, 20, chunk))(jnp.asarray(d)))  # noqa: B023  (used at once)
            np.testing.assert_array_equal(got, np.argsort(d, kind="stable")[:20])
    D = np.round(rng.exponential(size=(3, 3000)), 1)
    got = np.asarray(jax.jit(jax.vmap(lambda x: smallest_k(x, 20)))(jnp.asarray(D)))
    np.testing.assert_array_equal(got, np.argsort(D, -1, kind="stable")[:, :20])


def test_conjugate_coordinates_recover_the_energy_hessian():
    """Data from a quadratic strain energy E = ½ XᵀHX, sampled as the *physical* wrench
    W = Γ(X)⁻¹ ∂E/∂X: the conjugate-coordinate fit returns H and X' (the physical one
    cannot, since dW/dX is not symmetric)."""
    from cupjax.core.spatial import deformation_conjugate_map

    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    H = A @ A.T + 6 * np.eye(6)
    H = H * np.sqrt(np.outer([1e3] * 3 + [0.1] * 3, [1e3] * 3 + [0.1] * 3)) / 10
    X0 = np.array([0.002, -0.001, -0.012, 0.3, -0.2, 0.05])
    X = X0 + rng.normal(size=(40, 6)) * np.r_[[1e-4] * 3, [2e-3] * 3]
    G = np.asarray(deformation_conjugate_map(jnp.asarray(X)))
    W = np.linalg.solve(G, (X @ H)[..., None])[..., 0]
    ds = CupDataset(X=X, W=W)
    conj = LocalLinearCup.fit(ds, k=40, coords="conjugate")
    phys = LocalLinearCup.fit(ds, k=40)
    Wq = W[7]
    K_c, X_c = conj.local_fit(jnp.asarray(Wq))
    K_p, X_p = phys.local_fit(jnp.asarray(Wq))
    np.testing.assert_allclose(K_c, H, rtol=1e-5)
    # X' is a fixed point of X̄ + K⁻¹(Γ(X')W' − mean ΓW): converged to ~1e-4 relative after
    # the model's sweeps on this strongly coupled H; the physical fit is off by percent
    np.testing.assert_allclose(X_c, X[7], rtol=1e-3, atol=1e-7)
    assert np.max(np.abs(np.asarray(X_p) - X[7])) > 10 * np.max(np.abs(np.asarray(X_c) - X[7]))
    assert np.linalg.norm(np.asarray(K_p) - H) / np.linalg.norm(H) > 1e-3


def test_coords_is_validated():
    ds = CupDataset(X=np.random.default_rng(0).normal(size=(30, 6)) * 1e-3, W=np.random.default_rng(1).normal(size=(30, 6)))
    with pytest.raises(ValueError, match="coords"):
        LocalLinearCup.fit(ds, k=10, coords="body")


def test_stiffness_from_deformation_recovers_linear_data_and_keeps_the_prediction():
    """On exactly linear data both neighbourhoods give the true K; X' is the wrench fit's in
    both modes (only K's source changes)."""
    rng = np.random.default_rng(4)
    K, c, X, W = linear_data(rng, n=300)
    ds = CupDataset(X, W)
    w = LocalLinearCup.fit(ds, k=12, clip=np.inf, guard=np.inf)
    d = LocalLinearCup.fit(ds, k=12, clip=np.inf, guard=np.inf, stiffness_from="deformation")
    Wq = jnp.asarray(W[:6] + 0.3 * (W[6:12] - W[:6]))
    (Kw, Xw), (Kd, Xd) = w.local_fit(Wq), d.local_fit(Wq)
    for Kf in (Kw, Kd):
        assert np.max(np.abs(np.asarray(Kf) - K)) / np.max(np.abs(K)) < 1e-8
    np.testing.assert_allclose(np.asarray(Xd), np.asarray(Xw), rtol=1e-12, atol=1e-15)  # one program apart
    # the neighbours of K are the k samples nearest to X' in scaled deformation space
    sx = np.asarray(d.x_scale)
    near = np.argsort(np.sum(((X - np.asarray(Xd[0])) / sx) ** 2, 1))[:12]
    Kref = spd_geometric_fit(jnp.asarray((X[near] - X[near].mean(0)) / sx), jnp.asarray((W[near] - W[near].mean(0)) * sx))[0]
    np.testing.assert_allclose(np.asarray(Kd[0]), np.asarray(Kref) / np.outer(sx, sx), rtol=1e-10)


def test_stiffness_from_deformation_is_the_tangent_of_a_bent_force_curve():
    """On the fitted plant's own collection (data/cup_dataset) against the plant law's
    exact tangent ∂W/∂X (an independent reference): along the pure-compression line through the
    knee (1–5 mm past the rest, 3–7.6 N) the wrench-space fit's axial stiffness is 0.5–0.7 of
    the tangent, so a force step planned with it moves the cup 1.4–1.9 times as far as planned
    (the loop gain K_true/K_model); the deformation-space fit keeps that gain below 1.3."""
    from cupjax.io.datasets import read_dataset
    from cupjax.paths import shipped_dataset
    from cupjax.sim.cup_law import plant_cup_params, rest_deformation, tip_wrench

    P = plant_cup_params("fitted")
    ds = read_dataset(shipped_dataset())
    X0 = np.asarray(rest_deformation(P))
    Xq = X0 + np.outer(-np.arange(1.0, 5.5, 1.0) * 1e-3, np.eye(6)[2])
    Wq = jax.vmap(lambda x: tip_wrench(P, x))(jnp.asarray(Xq))
    Kt = np.asarray(jax.vmap(jax.jacfwd(lambda x: tip_wrench(P, x)))(jnp.asarray(Xq)))[:, 2, 2]
    ratio = {s: np.asarray(LocalLinearCup.fit(ds, k=20, stiffness_from=s).local_fit(Wq)[0])[:, 2, 2] / Kt
             for s in ("wrench", "deformation")}
    gain = {s: 1.0 / r for s, r in ratio.items()}
    assert np.all(gain["wrench"] > 1.4), gain
    assert np.all(gain["deformation"] < 1.3), gain


def test_stiffness_from_is_validated():
    ds = CupDataset(X=np.random.default_rng(0).normal(size=(30, 6)) * 1e-3, W=np.random.default_rng(1).normal(size=(30, 6)))
    with pytest.raises(ValueError, match="stiffness_from"):
        LocalLinearCup.fit(ds, k=10, stiffness_from="torque")
