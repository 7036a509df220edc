"""cupjax.core.qp against CVXOPT; infeasibility; independent validation; jit/vmap/grad."""

from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.core import linalg as LA
from cupjax.core import qp as Q

cvxopt = pytest.importorskip("cvxopt")
cvxopt.solvers.options["show_progress"] = False
cvxopt.solvers.options["abstol"] = 1e-11
cvxopt.solvers.options["reltol"] = 1e-11
cvxopt.solvers.options["feastol"] = 1e-11

BACKENDS = [Q.BoxOSQPBackend(tol=1e-9, maxiter=20000), Q.InteriorPointBackend(iters=30)]


def cvx_solve(P, q, A, b, C, l, u):
    """Reference: CVXOPT coneqp on the same data (inequalities as Gx ≤ h)."""
    rows, h = [], []
    for i in range(C.shape[0]):
        if np.isfinite(u[i]):
            rows.append(C[i])
            h.append(u[i])
        if np.isfinite(l[i]):
            rows.append(-C[i])
            h.append(-l[i])
    G = np.array(rows)
    h = np.array(h)
    m = cvxopt.matrix
    # drop redundant equality rows for CVXOPT (it needs full row rank)
    if A.shape[0]:
        _, s, Vt = np.linalg.svd(A.T, full_matrices=False)
        Uq, R = np.linalg.qr(A.T)
        r = int(np.sum(s > 1e-9 * s[0]))
        # pick independent rows greedily
        idx = []
        for i in range(A.shape[0]):
            if np.linalg.matrix_rank(A[idx + [i]], tol=1e-9) > len(idx):
                idx.append(i)
        A, b = A[idx], b[idx]
        assert len(idx) == r
        sol = cvxopt.solvers.qp(m(P), m(q), m(G), m(h), m(A), m(b))
    else:
        sol = cvxopt.solvers.qp(m(P), m(q), m(G), m(h))
    assert sol["status"] == "optimal"
    return np.array(sol["x"]).ravel()


def random_qp(seed, n=10, me=4, mi=12, redundant=True):
    """Badly scaled strictly convex QP with a redundant equality row and active bounds."""
    rng = np.random.default_rng(seed)
    scale = 10.0 ** rng.uniform(-3, 0, n)  # variables of size 1e-3 .. 1 (m vs N)
    M = rng.normal(size=(n, n))
    P = (M @ M.T + 0.1 * np.eye(n)) / scale[:, None] / scale[None, :]
    q = rng.normal(size=n) / scale * 3
    A = rng.normal(size=(me, n)) / scale[None, :]
    if redundant:
        A = np.vstack([A, A[0] + 2 * A[1]])
    x_feas = rng.normal(size=n) * scale * 0.1
    b = A @ x_feas
    C = rng.normal(size=(mi, n)) / scale[None, :]
    cx = C @ x_feas
    l = cx - rng.uniform(0.05, 0.5, mi)
    u = cx + rng.uniform(0.05, 0.5, mi)
    l[:2] = -np.inf
    u[2:4] = np.inf
    qp = Q.QP.make(P, q, A, b, C, l, u, x_scale=scale, eq_rank=me)
    return qp, (P, q, A, b, C, l, u), scale


@pytest.mark.parametrize("backend", BACKENDS, ids=["boxosqp", "interior"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_against_cvxopt(backend, seed):
    qp, data, scale = random_qp(seed)
    x_ref = cvx_solve(*data)
    sol = jax.jit(Q.solve, static_argnums=1)(qp, backend)
    assert int(sol.status) == Q.SOLVED, sol
    x = np.asarray(sol.x)
    # within 1e-4 in each variable's natural unit (and absolute)
    np.testing.assert_allclose(x / scale, x_ref / scale, atol=1e-4)
    np.testing.assert_allclose(x, x_ref, atol=1e-4)
    P, q, A, b, C, l, u = data
    assert np.max(np.abs(A @ x - b) / np.linalg.norm(A, axis=1)) < 1e-6
    cx = C @ x
    nrm = np.linalg.norm(C, axis=1)
    assert np.all((cx - u) / nrm < 1e-6) and np.all((l - cx) / nrm < 1e-6)
    # some bound is active, so the test exercises the inequalities
    assert np.min(np.minimum(u - cx, cx - l) / nrm) < 1e-5


@pytest.mark.parametrize("backend", BACKENDS, ids=["boxosqp", "interior"])
def test_infeasible_bounds_reported(backend):
    # x1 + x2 = 1 with 0 ≤ x ≤ 0.3: infeasible
    qp = Q.QP.make(np.eye(2), np.zeros(2), [[1.0, 1.0]], [1.0], np.eye(2), [0.0, 0.0], [0.3, 0.3])
    sol = Q.solve(qp, backend)
    assert int(sol.status) == Q.PRIMAL_INFEASIBLE
    assert not bool(sol.ok)


def test_inconsistent_equalities_reported():
    # x1 = 1 and x1 = 2 with structural rank 1 declared: inconsistent
    qp = Q.QP.make(np.eye(2), np.zeros(2), [[1.0, 0.0], [1.0, 0.0]], [1.0, 2.0], eq_rank=1)
    for backend in BACKENDS:
        sol = Q.solve(qp, backend)
        assert int(sol.status) == Q.PRIMAL_INFEASIBLE


@dataclass(frozen=True)
class _LyingBackend:
    """Claims SOLVED but returns garbage (NaN or a constraint-violating point)."""

    value: float

    def run(self, red, init):
        nz = red.H.shape[0]
        return (jnp.full((nz,), self.value), jnp.zeros(red.lr.shape), jnp.asarray(Q.SOLVED), jnp.asarray(1))


@pytest.mark.parametrize("value", [np.nan, 50.0])
def test_solved_but_invalid_detected(value):
    qp = Q.QP.make(np.eye(2), np.zeros(2), None, None, np.eye(2), [-1.0, -1.0], [1.0, 1.0])
    sol = Q.solve(qp, _LyingBackend(value))
    assert int(sol.backend_status) == Q.SOLVED
    assert int(sol.status) == Q.INVALID
    assert not bool(sol.ok)


def test_vmap_and_warm_start():
    qps = [random_qp(s, redundant=False)[0] for s in range(3)]
    batch = jax.tree.map(lambda *a: jnp.stack(a), *qps)
    for backend in BACKENDS:
        sols = jax.jit(jax.vmap(lambda p: Q.solve(p, backend)))(batch)  # noqa: B023  (used at once)
        assert np.all(np.asarray(sols.status) == Q.SOLVED)
        for i, p in enumerate(qps):
            np.testing.assert_allclose(sols.x[i], Q.solve(p, backend).x, atol=1e-7)
    # warm start from the solution: BoxOSQP converges in fewer iterations
    b = BACKENDS[0]
    cold = Q.solve(qps[0], b)
    warm = Q.solve(qps[0], b, init=cold.warm())
    assert int(warm.status) == Q.SOLVED
    assert int(warm.iterations) < int(cold.iterations)
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-6)


@pytest.mark.parametrize("backend", BACKENDS, ids=["boxosqp", "interior"])
def test_grad_matches_finite_differences(backend):
    qp, _, _ = random_qp(4, n=6, me=2, mi=6, redundant=False)
    w = jnp.linspace(0.5, 1.5, qp.n)

    def f(theta):
        # move the linear cost and one equality rhs: both the active set and the
        # null-space particular solution depend on theta
        p = Q.QP(qp.P, qp.q + theta * w, qp.A_eq, qp.b_eq.at[0].add(0.3 * theta), qp.C, qp.l, qp.u,
                 qp.x_scale, qp.eq_rank)
        return jnp.sum(Q.solve(p, backend).x * w)

    g = jax.grad(f)(0.0)
    eps = 1e-5
    fd = (f(eps) - f(-eps)) / (2 * eps)
    np.testing.assert_allclose(g, fd, rtol=2e-3, atol=1e-8)


def test_boxosqp_no_false_infeasibility_when_no_bound_is_active():
    # jaxopt's certificate test fires for an unchanged dual (δy = 0); ours must not
    qp = Q.QP.make(np.diag([2.0, 1.0]), [1.0, -1.0], None, None, np.eye(2), [-10.0, -10.0], [10.0, 10.0])
    for backend in BACKENDS:
        sol = Q.solve(qp, backend)
        assert int(sol.status) == Q.SOLVED
        np.testing.assert_allclose(sol.x, [-0.5, 1.0], atol=1e-6)


def test_sides_checked_and_both_interior_modes_agree():
    qp, data, _ = random_qp(5)
    l, u = np.asarray(qp.l), np.asarray(qp.u)
    sides = "".join("u" if np.isinf(a) else "l" if np.isinf(b) else "b" for a, b in zip(l, u))
    x_ref = cvx_solve(*data)
    declared = Q.QP.make(qp.P, qp.q, qp.A_eq, qp.b_eq, qp.C, qp.l, qp.u, qp.x_scale, qp.eq_rank, sides=sides)
    for b in (Q.InteriorPointBackend(early_exit=True), Q.InteriorPointBackend(iters=30, early_exit=False)):
        sol = Q.solve(declared, b)
        assert int(sol.status) == Q.SOLVED
        np.testing.assert_allclose(np.asarray(sol.x) / np.asarray(qp.x_scale), x_ref / np.asarray(qp.x_scale),
                                   atol=1e-5)
    with pytest.raises(ValueError, match="declares absent"):
        Q.QP.make(qp.P, qp.q, qp.A_eq, qp.b_eq, qp.C, qp.l, qp.u, qp.x_scale, qp.eq_rank, sides="l" * len(sides))
    with pytest.raises(ValueError, match="sides must be"):
        Q.QP.make(qp.P, qp.q, qp.A_eq, qp.b_eq, qp.C, qp.l, qp.u, qp.x_scale, qp.eq_rank, sides="x")


def test_scan_interior_point_grad_matches_finite_differences():
    """The fixed-count scan (derivatives by unrolling) beside the default implicit ones."""
    qp, _, _ = random_qp(4, n=6, me=2, mi=6, redundant=False)
    w = jnp.linspace(0.5, 1.5, qp.n)

    def f(theta, backend):
        p = Q.QP(qp.P, qp.q + theta * w, qp.A_eq, qp.b_eq.at[0].add(0.3 * theta), qp.C, qp.l, qp.u,
                 qp.x_scale, qp.eq_rank)
        return jnp.sum(Q.solve(p, backend).x * w)

    scan, implicit = Q.InteriorPointBackend(iters=30, early_exit=False), Q.InteriorPointBackend()
    fd = (f(1e-5, scan) - f(-1e-5, scan)) / 2e-5
    for b in (scan, implicit):
        np.testing.assert_allclose(jax.grad(f)(0.0, b), fd, rtol=2e-3, atol=1e-8)
        np.testing.assert_allclose(jax.jacfwd(f)(0.0, b), fd, rtol=2e-3, atol=1e-8)


def test_gpu_linear_algebra_paths_match_lapack():
    """The element-wise pivoted QR, Cholesky and triangular solve that the GPU path uses
    (they run on the CPU too when called directly) against LAPACK: the same row-space /
    null-space split (full rank and rank-deficient), a lower-triangular ``A_r V_r``, and
    the same ``L⁻¹B``."""
    rng = np.random.default_rng(11)
    for n, me, r in [(24, 19, 19), (24, 19, 16), (6, 6, 5), (6, 6, 6), (3, 1, 1)]:
        A = rng.normal(size=(me, n))
        if r < me:  # dependent rows: combinations of the first r
            A[r:] = rng.normal(size=(me - r, r)) @ A[:r]
        A /= np.linalg.norm(A, axis=1, keepdims=True)
        Ql, pl = LA.pivoted_basis_lapack(jnp.asarray(A.T), r)
        Qh, ph = jax.jit(LA.pivoted_basis_householder, static_argnums=1)(jnp.asarray(A.T), r)
        Ql, Qh = np.asarray(Ql), np.asarray(Qh)
        np.testing.assert_allclose(Qh.T @ Qh, np.eye(n), atol=1e-13)
        np.testing.assert_allclose(Qh[:, :r] @ Qh[:, :r].T, Ql[:, :r] @ Ql[:, :r].T, atol=1e-12)
        assert np.max(np.abs(A @ Qh[:, r:]), initial=0.0) < 1e-13  # null space of every row
        Ar = A[np.asarray(ph)]
        assert np.linalg.matrix_rank(Ar) == r  # the chosen rows are independent
        assert np.max(np.abs(np.triu(Ar @ Qh[:, :r], 1))) < 1e-13
        assert len(set(np.asarray(pl).tolist())) == len(set(np.asarray(ph).tolist())) == r  # (unit rows: ties)
    for n in (2, 5, 6, 12):
        Mh = rng.normal(size=(n, n))
        M = Mh @ Mh.T + 0.1 * np.eye(n)
        Bm = rng.normal(size=(n, 30))
        L = np.linalg.cholesky(M)
        np.testing.assert_allclose(LA.cholesky_unrolled(jnp.asarray(M)), L, atol=1e-13)
        np.testing.assert_allclose(LA.lower_solve_unrolled(jnp.asarray(L), jnp.asarray(Bm)),
                                   np.linalg.solve(L, Bm), rtol=1e-11, atol=1e-12)
    assert np.all(np.isnan(np.asarray(LA.cholesky_unrolled(-jnp.eye(3)))[:, 0]))  # not PD: NaN, as LAPACK


def test_gpu_path_solves_the_same_qps(monkeypatch):
    """The whole solve with the GPU path's linear algebra forced on the CPU: the same
    solutions as the LAPACK path (and CVXOPT), redundant equality rows included, under vmap."""
    qps = [random_qp(s) for s in (0, 1, 2)]
    backend = Q.InteriorPointBackend(iters=30)
    ref = [np.asarray(jax.jit(Q.solve, static_argnums=1)(qp, backend).x) for qp, _, _ in qps]
    monkeypatch.setattr(LA, "pivoted_basis", LA.pivoted_basis_householder)
    monkeypatch.setattr(LA, "lower_solve", LA.lower_solve_unrolled)
    monkeypatch.setattr(LA, "cholesky_solve_factor", lambda M, Bm: LA.lower_solve_unrolled(LA.cholesky_unrolled(M), Bm))
    batch = jax.tree.map(lambda *a: jnp.stack(a), *[qp for qp, _, _ in qps])
    sol = jax.jit(jax.vmap(lambda qp: Q.solve(qp, backend)))(batch)
    assert np.all(np.asarray(sol.status) == Q.SOLVED)
    for i, (_, data, scale) in enumerate(qps):
        x = np.asarray(sol.x[i])
        np.testing.assert_allclose(x / scale, ref[i] / scale, atol=1e-7)
        np.testing.assert_allclose(x / scale, cvx_solve(*data) / scale, atol=1e-4)


def test_parse_backend_names():
    """One parser for every backend name (controller, benchmarks, command line); objects pass."""
    assert Q.parse_backend(None) == Q.BoxOSQPBackend() == Q.parse_backend("boxosqp")
    assert Q.parse_backend("boxosqp:1e-6") == Q.BoxOSQPBackend(tol=1e-6)
    assert Q.parse_backend("boxosqp-admm") == Q.BoxOSQPBackend(polish="never", fallback="none")
    assert Q.parse_backend("boxosqp-admm:1e-4") == Q.BoxOSQPBackend(tol=1e-4, polish="never", fallback="none")
    assert Q.parse_backend("boxosqp-jaxopt") == Q.BoxOSQPBackend(iteration="jaxopt")
    assert Q.parse_backend("boxosqp-jaxopt:1e-6") == Q.BoxOSQPBackend(tol=1e-6, iteration="jaxopt")
    assert Q.parse_backend("interior") == Q.InteriorPointBackend()
    assert Q.parse_backend("interior:12") == Q.InteriorPointBackend(iters=12)
    assert Q.parse_backend("interior-fast") == Q.InteriorPointBackend(early_exit=True)
    assert Q.parse_backend("interior-scan") == Q.InteriorPointBackend(early_exit=False)
    assert Q.parse_backend("interior-scan:7") == Q.InteriorPointBackend(iters=7, early_exit=False)
    b = Q.InteriorPointBackend(iters=3)
    assert Q.parse_backend(b) is b
    for bad in ("osqp", "interior:x", "boxosqp:", "boxosqp-admm:", "interior-fast:3", ""):
        with pytest.raises(ValueError, match="unknown QP backend"):
            Q.parse_backend(bad)


def test_boxosqp_solves_the_metal_blocks_control_qp_with_short_reduced_rows():
    """The metal block's control QP at its first plan step (saved from a tilt with the cup-force
    change weight at 1e-2 J/N², tests/data/metal_control_qp.npz): after the projection onto the
    equality null space one inequality row is short (norm 0.08 against a median of 0.52), and ADMM on the
    unscaled reduced problem stalled at a dual residual of 1e-2.  The equilibrated BoxOSQP must
    solve it, agreeing with CVXOPT and with the interior point."""
    d = np.load(Path(__file__).parent / "data" / "metal_control_qp.npz")
    data = tuple(d[k] for k in ("P", "q", "A_eq", "b_eq", "C", "l", "u"))
    qp = Q.QP.make(*data, x_scale=d["x_scale"], eq_rank=int(d["eq_rank"]), sides=str(d["sides"]))
    red = Q.reduce_qp(qp)
    rows = np.linalg.norm(np.asarray(red.G), axis=1)
    assert rows.min() < 0.2 * np.median(rows)  # the case the scaling is for: one row 6× shorter than the median
    x_ref = cvx_solve(*data)
    for backend in BACKENDS:
        sol = Q.solve(qp, backend)
        assert int(sol.status) == Q.SOLVED, (backend, sol.status, sol.iterations)
        np.testing.assert_allclose(np.asarray(sol.x) / d["x_scale"], x_ref / d["x_scale"], atol=1e-4)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_polish_makes_a_loose_admm_solution_exact(seed):
    """OSQP's polishing (qp_backends.polish): ADMM stopped at tol 1e-3 leaves the solution 1e-4
    off CVXOPT's; the KKT solve on its active set recovers it to 1e-9 and reports SOLVED."""
    qp, data, scale = random_qp(seed)
    x_ref = cvx_solve(*data)
    loose = Q.solve(qp, Q.BoxOSQPBackend(tol=1e-3, polish="never"))
    assert np.max(np.abs(np.asarray(loose.x) - x_ref) / scale) > 1e-5  # ADMM alone is not exact
    sol = Q.solve(qp, Q.BoxOSQPBackend(tol=1e-3, polish="always"))
    assert int(sol.status) == Q.SOLVED
    assert int(sol.iterations) == int(loose.iterations)
    np.testing.assert_allclose(np.asarray(sol.x) / scale, x_ref / scale, atol=1e-9)


def test_polish_corrects_a_wrong_active_set():
    """After 10 ADMM iterations OSQP's active-set guess is wrong (the polished point is rejected
    with no correction); the primal–dual active-set steps of polish reach CVXOPT's solution."""
    from cupjax.core import qp_backends as QB

    qp, data, scale = random_qp(0)
    x_ref = cvx_solve(*data)
    red = Q.reduce_qp(qp)
    *prob, d, _ = QB.equilibrate(red)
    sol = Q.BoxOSQPBackend(maxiter=10).solver().run(None, params_obj=prob[:2], params_eq=prob[2],
                                                    params_ineq=prob[3:])
    z, y, status = sol.params.primal[0], sol.params.dual_eq, sol.state.status
    assert int(status) == Q.UNSOLVED
    assert int(QB.polish(*prob, z, y, status, 1e-8, iters=0)[2]) == Q.UNSOLVED  # the first set is wrong
    zp, _, status = QB.polish(*prob, z, y, status, 1e-8)
    assert int(status) == Q.SOLVED
    x = np.asarray(red.D * (red.x0 + red.B @ (d * zp)))
    np.testing.assert_allclose(x / scale, x_ref / scale, atol=1e-9)


def test_polish_solves_the_fitted_plants_stalled_control_qp():
    """A control QP on which ADMM stalls (saved by ``python scripts/boxosqp_failures.py --seed 4
    --save tests/data/fitted_control_qp.npz``: the fitted plant cup, deformation-space stiffness;
    the reduced problem in BoxOSQP's equilibrated units): 4000 ADMM iterations end UNSOLVED at a
    cost off CVXOPT's, the polished point is CVXOPT's."""
    from cupjax.core import qp_backends as QB

    d = np.load(Path(__file__).parent / "data" / "fitted_control_qp.npz")
    H, g, G, lr, ur = (d[k] for k in ("H", "g", "G", "lr", "ur"))
    fu, fl = np.isfinite(ur), np.isfinite(lr)
    Gi, hi = np.vstack([G[fu], -G[fl]]), np.concatenate([ur[fu], -lr[fl]])
    ref = cvxopt.solvers.qp(cvxopt.matrix(H), cvxopt.matrix(g), cvxopt.matrix(Gi), cvxopt.matrix(hi))
    z_ref = np.array(ref["x"]).ravel()
    J = jnp.asarray
    sol = Q.BoxOSQPBackend().solver().run(None, params_obj=(J(H), J(g)), params_eq=J(G), params_ineq=(J(lr), J(ur)))
    assert int(sol.state.status) == Q.UNSOLVED
    z, _, status = QB.polish(J(H), J(g), J(G), J(lr), J(ur), sol.params.primal[0], sol.params.dual_eq,
                             sol.state.status, 1e-8)
    assert int(status) == Q.SOLVED
    np.testing.assert_allclose(np.asarray(z), z_ref, atol=1e-7)
    # through the front end: the default BoxOSQP polishes what ADMM leaves unsolved
    qp = Q.QP.make(H, g, C=G, l=lr, u=ur)
    assert int(Q.solve(qp, Q.BoxOSQPBackend(polish="never", fallback="none")).status) == Q.UNSOLVED
    sol = Q.solve(qp, Q.BoxOSQPBackend(fallback="none"))
    assert int(sol.status) == Q.SOLVED
    np.testing.assert_allclose(np.asarray(sol.x), z_ref, atol=1e-7)
    with pytest.raises(ValueError, match="polish"):
        Q.solve(qp, Q.BoxOSQPBackend(polish="sometimes"))


@pytest.mark.parametrize("carried_by", ["polish", "fallback"])
def test_polished_and_fallback_gradients_match_finite_differences(carried_by):
    """The derivative through the polished solve (the KKT system on the active set; ADMM stopped
    early at tol 1e-3 so that the polish carries it) and through the interior-point fallback
    (its implicit derivative; ADMM capped at 6 steps, unpolished, so that the fallback carries
    every evaluation) against central differences."""
    qp, _, _ = random_qp(4, n=6, me=2, mi=6, redundant=False)
    w = jnp.linspace(0.5, 1.5, qp.n)
    if carried_by == "polish":
        backend = Q.BoxOSQPBackend(tol=1e-3, polish="always")
    else:
        backend = Q.BoxOSQPBackend(maxiter=6, polish="never")
        assert int(Q.solve(qp, Q.BoxOSQPBackend(maxiter=6, polish="never", fallback="none")).status) == Q.UNSOLVED

    def f(theta):
        p = Q.QP(qp.P, qp.q + theta * w, qp.A_eq, qp.b_eq.at[0].add(0.3 * theta), qp.C, qp.l + 0.1 * theta,
                 qp.u, qp.x_scale, qp.eq_rank)
        sol = Q.solve(p, backend)
        return jnp.sum(sol.x * w), sol.status

    (_, status), g = jax.value_and_grad(f, has_aux=True)(0.0)
    assert int(status) == Q.SOLVED
    eps = 1e-6
    fd = (f(eps)[0] - f(-eps)[0]) / (2 * eps)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("seed", [0, 1])
def test_interior_fallback_solves_what_admm_leaves_unsolved(seed):
    """ADMM capped at 6 steps, unpolished, ends UNSOLVED; the default fallback (the interior point
    on the same reduced problem) returns its solution, CVXOPT's to the interior point's accuracy
    (as test_against_cvxopt), SOLVED, with ADMM's iteration count;
    with ``fallback="none"`` ADMM's point and status stand.  Also under jit and vmap."""
    qp, data, scale = random_qp(seed)
    x_ref = cvx_solve(*data)
    alone = Q.solve(qp, Q.BoxOSQPBackend(maxiter=6, polish="never", fallback="none"))
    assert int(alone.status) == Q.UNSOLVED
    assert np.max(np.abs(np.asarray(alone.x) - x_ref) / scale) > 1e-3
    backend = Q.BoxOSQPBackend(maxiter=6, polish="never")
    sol = jax.jit(lambda p: Q.solve(p, backend))(qp)
    assert int(sol.status) == Q.SOLVED
    assert int(sol.iterations) == int(alone.iterations)
    ip = Q.solve(qp, Q.InteriorPointBackend())  # the fallback is the interior point's answer ...
    np.testing.assert_allclose(np.asarray(sol.x), np.asarray(ip.x), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(sol.x) / scale, x_ref / scale, atol=1e-5)  # ... to its accuracy
    batch = jax.tree.map(lambda a: jnp.stack([a, a]), qp)
    solv = jax.vmap(lambda p: Q.solve(p, backend))(batch)
    assert np.all(np.asarray(solv.status) == Q.SOLVED)
    np.testing.assert_allclose(np.asarray(solv.x[1]), np.asarray(sol.x), rtol=1e-9, atol=1e-12)


def test_interior_fallback_keeps_admms_infeasibility_and_checks_its_option():
    """A primal-infeasible problem keeps ADMM's certificate (there is nothing to fall back to);
    an unknown fallback is refused naming the option."""
    qp = Q.QP.make(np.eye(2), np.zeros(2), None, None, [[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]], [1.0, 0.0, 0.0],
                   [np.inf, 0.3, 0.3])  # x1 + x2 ≥ 1 with 0 ≤ x ≤ 0.3
    assert int(Q.solve(qp, Q.BoxOSQPBackend()).status) == Q.PRIMAL_INFEASIBLE
    with pytest.raises(ValueError, match="fallback"):
        Q.BoxOSQPBackend(fallback="cvxopt")


def _boxosqp_problems():
    """Equilibrated reduced problems (H, g, G, l, u) as BoxOSQP gets them: random badly scaled
    QPs, the metal block's control QP, the fitted plant's stalled control QP, an infeasible one."""
    from cupjax.core import qp_backends as QB

    out = {f"random{s}": QB.equilibrate(Q.reduce_qp(random_qp(s)[0]))[:5] for s in range(3)}
    d = np.load(Path(__file__).parent / "data" / "metal_control_qp.npz")
    qp = Q.QP.make(*(d[k] for k in ("P", "q", "A_eq", "b_eq", "C", "l", "u")), x_scale=d["x_scale"],
                   eq_rank=int(d["eq_rank"]), sides=str(d["sides"]))
    out["metal"] = QB.equilibrate(Q.reduce_qp(qp))[:5]
    d = np.load(Path(__file__).parent / "data" / "fitted_control_qp.npz")
    out["fitted_stalled"] = tuple(jnp.asarray(d[k]) for k in ("H", "g", "G", "lr", "ur"))
    qp = Q.QP.make(np.eye(2), np.zeros(2), None, None, [[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]], [1.0, 0.0, 0.0],
                   [np.inf, 0.3, 0.3])  # x1 + x2 ≥ 1 with 0 ≤ x ≤ 0.3
    out["infeasible"] = QB.equilibrate(Q.reduce_qp(qp))[:5]
    return out


@pytest.mark.parametrize("maxiter", [6, 1001])
def test_fused_boxosqp_iteration_is_jaxopts(maxiter):
    """The fused BoxOSQP iteration (five ADMM steps per pass, one stacked product per step) makes
    jaxopt's own iterates: at every check of jaxopt's schedule the primal and dual iterates,
    ρ, the iteration count, the error and the status agree with ``iteration="jaxopt"``, on every
    problem kind (converging, stalled at the cap, primal infeasible), cold and warm started, and
    under vmap."""
    from jaxopt.base import KKTSolution

    from cupjax.core import qp_backends as QB

    def run(it, prob, init):
        H, g, G, l, u = prob
        solver = Q.BoxOSQPBackend(iteration=it, maxiter=maxiter, tol=1e-8).solver()
        sol = solver.run(init, params_obj=(H, g), params_eq=G, params_ineq=(l, u))
        return sol.params.primal[0], sol.params.primal[1], sol.params.dual_eq, sol.state

    seen = set()
    for name, prob in _boxosqp_problems().items():
        H, g, G, l, u = prob
        z0 = 0.1 * jnp.ones(H.shape[0])
        y0 = 0.05 * jnp.linspace(-1, 1, G.shape[0])
        warm = KKTSolution((z0, jnp.clip(G @ z0, l, u)), y0, (jnp.minimum(y0, 0), jnp.maximum(y0, 0)))
        for init in (None, warm):
            a, b = (jax.jit(lambda p, i, it=it: run(it, p, i))(prob, init) for it in ("jaxopt", "fused"))
            sa, sb = a[3], b[3]
            assert int(sa.iter_num) == int(sb.iter_num), name
            assert int(sa.status) == int(sb.status), name
            seen.add(int(sa.status))
            if name == "fitted_stalled" and maxiter > 100:
                continue  # 1000 steps that do not converge amplify the Cholesky-vs-LU round-off to 1e-5
            for va, vb in zip(a[:3], b[:3]):
                np.testing.assert_allclose(vb, va, atol=1e-9, rtol=1e-9, err_msg=name)
            # ρ is a ratio of residuals: near convergence their round-off moves it by ~1e-6
            np.testing.assert_allclose(float(sb.rho_bar), float(sa.rho_bar), rtol=1e-4, err_msg=name)
            np.testing.assert_allclose(float(sb.error), float(sa.error), rtol=1e-5, atol=1e-14, err_msg=name)
    if maxiter == 1001:
        assert seen == {Q.UNSOLVED, Q.SOLVED, Q.PRIMAL_INFEASIBLE}  # every ending is covered
    # under vmap: the same problems as one batch give the unbatched iterates
    probs = [QB.equilibrate(Q.reduce_qp(random_qp(s, redundant=False)[0]))[:5] for s in range(3)]
    batch = jax.tree.map(lambda *a: jnp.stack(a), *probs)
    zb = jax.jit(jax.vmap(lambda p: run("fused", p, None)[0]))(batch)
    for i, p in enumerate(probs):
        np.testing.assert_allclose(zb[i], jax.jit(lambda p: run("jaxopt", p, None)[0])(p), atol=1e-9)


def test_fused_boxosqp_rejects_a_schedule_it_cannot_fuse():
    from cupjax.core import qp_backends as QB

    with pytest.raises(ValueError, match="termination_check_frequency"):
        QB._fused_boxosqp_class()(termination_check_frequency=3)
    with pytest.raises(ValueError, match="iteration"):
        Q.BoxOSQPBackend(iteration="unrolled")


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_one_variable_qps_are_solved_exactly_against_cvxopt(seed):
    """Three equalities on four variables leave one: the front end clips the unconstrained
    minimiser to the rows' interval (``qp_backends.solve_scalar``), for every backend alike."""
    qp, data, scale = random_qp(seed, n=4, me=3, mi=8, redundant=False)
    x_ref = cvx_solve(*data)
    for backend in BACKENDS:
        sol = jax.jit(Q.solve, static_argnums=1)(qp, backend)
        assert int(sol.status) == Q.SOLVED and int(sol.iterations) == 0
        np.testing.assert_allclose(np.asarray(sol.x) / scale, x_ref / scale, atol=1e-7)
        assert float(sol.dual_residual) < 1e-9 and float(sol.primal_residual) < 1e-9


def test_solve_scalar_cases():
    """Each end of the interval, the interior, a zero row, infeasibility and unboundedness,
    with the multipliers' OSQP signs and stationarity ``H z + g + Gᵀ y = 0``."""
    from cupjax.core.qp_backends import solve_scalar

    # rows: 2z ≤ 2; −3 ≤ −z ≤ 4; a zero row with 0 ∈ [−1, 1]; z ≥ −2: the interval [−2, 1]
    G = jnp.array([[2.0], [-1.0], [0.0], [1.0]])
    l, u = jnp.array([-jnp.inf, -3.0, -1.0, -2.0]), jnp.array([2.0, 4.0, 1.0, jnp.inf])
    for g, rows, z_want, row, sign in [(-5.0, 4, 1.0, 0, 1.0),  # row 0 at its upper bound
                                       (9.0, 4, -2.0, 3, -1.0),  # row 3 at its lower bound
                                       (9.0, 3, -4.0, 1, 1.0),  # without row 3: −z at its upper bound 4
                                       (-0.5, 4, 0.5, None, 0.0)]:
        z, y, st = solve_scalar(jnp.array([[1.0]]), jnp.array([g]), G[:rows], l[:rows], u[:rows])
        assert int(st) == Q.SOLVED and abs(float(z[0]) - z_want) < 1e-14
        assert abs(float(z[0]) + g + float(G[:rows, 0] @ y)) < 1e-12
        if row is None:
            assert not np.any(np.asarray(y))
        else:
            assert np.sign(float(y[row])) == sign and np.count_nonzero(np.asarray(y)) == 1
    G, l, u = G[:3], l[:3], u[:3]
    _, _, st = solve_scalar(jnp.array([[1.0]]), jnp.array([0.0]), G, jnp.array([1.5, -3.0, -1.0]), u)  # 2z ∈ [1.5, 2]: z ∈ [0.75, 1]
    assert int(st) == Q.SOLVED
    _, _, st = solve_scalar(jnp.array([[1.0]]), jnp.array([0.0]), G, jnp.array([3.0, -3.0, -1.0]), u)  # z ≥ 1.5 > 1
    assert int(st) == Q.PRIMAL_INFEASIBLE
    _, _, st = solve_scalar(jnp.array([[1.0]]), jnp.array([0.0]), G, l, jnp.array([2.0, 4.0, -0.5]))  # 0 ∉ [−1, −0.5]
    assert int(st) == Q.PRIMAL_INFEASIBLE
    _, _, st = solve_scalar(jnp.array([[0.0]]), jnp.array([1.0]), G[:1], l[:1], u[:1])  # linear, open below
    assert int(st) == Q.DUAL_INFEASIBLE


@pytest.mark.parametrize("active", [True, False])
def test_one_variable_qp_gradient_matches_finite_differences(active):
    """d x / d (q, C) through the clip, on an active bound and in the interior, with a row whose
    bound is absent (an infinite bound must not turn the derivative into NaN)."""
    P = np.diag([1.0, 2.0])
    A, b = np.array([[1.0, -1.0]]), np.array([0.0])  # x1 = x2: one variable left
    l, u = np.array([-1.0, -np.inf]), np.array([0.2 if active else 5.0, 7.0])
    v = np.array([0.3, -0.7])

    def f(q, C):
        return jnp.dot(Q.solve(Q.QP.make(P, q, A, b, C, l, u), BACKENDS[0]).x, v)

    q0, C0 = jnp.array([-1.0, -1.5]), jnp.array([[1.0, 0.0], [0.5, 0.5]])
    sol = Q.solve(Q.QP.make(P, q0, A, b, C0, l, u), BACKENDS[0])
    assert int(sol.status) == Q.SOLVED
    assert (abs(float(sol.x[0]) - 0.2) < 1e-12) == active
    dq, dC = jnp.array([0.4, -0.9]), jnp.array([[0.3, -0.2], [0.1, 0.25]])
    h = 1e-6
    fd = (f(q0 + h * dq, C0 + h * dC) - f(q0 - h * dq, C0 - h * dC)) / (2 * h)
    gq, gC = jax.grad(f, argnums=(0, 1))(q0, C0)
    assert np.all(np.isfinite(np.asarray(gC)))
    assert abs(float(jnp.dot(gq, dq) + jnp.sum(gC * dC)) - float(fd)) < 1e-8
    assert (abs(float(jnp.sum(gC * dC))) > 1e-6) == active  # C matters only through the active row


@pytest.mark.parametrize("backend", BACKENDS, ids=["boxosqp", "interior"])
def test_gradient_through_a_row_with_an_absent_bound_matches_finite_differences(backend):
    """d x / d C with an infinite bound on an inactive row: the row normalisation divides the
    bounds by the row norm, and an infinite bound must carry no derivative (not 0 · ∞ = NaN)."""
    P = np.diag([1.0, 2.0])
    l, u = np.array([-1.0, -np.inf]), np.array([0.2, 7.0])
    v = np.array([0.3, -0.7])

    def f(C):
        return jnp.dot(Q.solve(Q.QP.make(P, jnp.array([-1.0, -1.5]), None, None, C, l, u), backend).x, v)

    C0, dC = jnp.array([[1.0, 0.0], [0.5, 0.5]]), jnp.array([[0.3, -0.2], [0.1, 0.25]])
    g = jax.grad(f)(C0)
    assert np.all(np.isfinite(np.asarray(g)))
    h = 1e-6
    fd = (f(C0 + h * dC) - f(C0 - h * dC)) / (2 * h)
    assert abs(float(jnp.sum(g * dC) - fd)) < 1e-6
