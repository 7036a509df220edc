"""Open-loop baseline: the max-margin wrench plan, the cup inversion, the flange poses, a short run."""

import cvxopt
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.core import qp as Q
from cupjax.core import seal as _seal
from cupjax.core import spatial as sp
from cupjax.core import system as S
from cupjax.core.plan import TiltPlan
from cupjax.core.task import box_task
from cupjax.experiments import baseline as B

OPTS = {"show_progress": False, "abstol": 1e-9, "reltol": 1e-9, "feastol": 1e-9}

TASK = box_task(0.108, (0.0384, 0.0384, 0.0384), (0.02304, 0.0, 0.0384))  # the paper's wooden cube
CUP = S.LinearCup.default()
PLAN = TiltPlan.make(goal_deg=40.0, rate_deg=4.0, ramp_steps=2)
W8 = B.BaselineWeights()


@pytest.fixture(scope="module")
def plan():
    return jax.tree_util.tree_map(np.asarray, jax.jit(B.plan_open_loop)(TASK, CUP, PLAN, W8))


def test_plan_satisfies_equilibrium_and_constraints(plan):
    """Checked with numpy from the poses, independent of the solver's own rows."""
    assert plan.qp_status.tolist() == [1] * len(plan.angles)
    m, g = 0.108, 9.81
    mu = float(TASK.mu)
    for t in range(len(plan.angles)):
        R, p = plan.obj_R[t], plan.obj_p[t]
        lam = plan.lam[t]
        F = np.array([0.0, 0.0, -m * g])
        M = np.zeros(3)  # about the world origin
        for i in range(2):
            f = lam[3 * i:3 * i + 3]  # table contact frame = world axes (n = +z)
            r = R @ np.asarray(TASK.env_points[i]) + p
            F += f
            M += np.cross(r, f)
            # octagon: d_k · f_t ≤ μ f_n for k = 1..8 (cone face distance ≥ margin ≥ 0)
            k = np.arange(1, 9) * np.pi / 4
            assert np.all(np.sin(k) * f[0] + np.cos(k) * f[1] <= mu * f[2] + 1e-8)
            assert f[2] >= float(W8.f_min) + plan.margin[t] - 1e-7
        M += np.cross(p, F - np.sum([lam[3 * i:3 * i + 3] for i in range(2)], 0))  # gravity at the centre
        # the cup's wrench λ_c at C' in C' axes, to the world
        Rc = R @ np.asarray(TASK.oc_R)
        pc = R @ np.asarray(TASK.oc_p) + p
        fc, tc = Rc @ lam[6:9], Rc @ lam[9:12]
        F += fc
        M += np.cross(pc, fc) + tc
        np.testing.assert_allclose(F, 0.0, atol=1e-7)
        np.testing.assert_allclose(M, 0.0, atol=1e-8)
        # seal: every face keeps at least the margin
        assert np.min(np.asarray(_seal.face_margins(TASK.seal, lam[6:]))) >= plan.margin[t] - 1e-7
        mg = B.margins(TASK, jnp.asarray(lam), W8)
        smin = min(float(np.min(mg["friction"])), float(np.min(mg["normal"])), float(mg["seal"]))
        np.testing.assert_allclose(smin, plan.margin[t], atol=1e-6)  # s is the smallest margin


def _cvxopt_qp(qp):
    P, q = np.asarray(qp.P), np.asarray(qp.q)
    C, l, u = np.asarray(qp.C), np.asarray(qp.l), np.asarray(qp.u)
    G = np.concatenate([C[np.isfinite(u)], -C[np.isfinite(l)]])
    h = np.concatenate([u[np.isfinite(u)], -l[np.isfinite(l)]])
    A, b = np.asarray(qp.A_eq), np.asarray(qp.b_eq)
    # the two sticking corners of one edge: 6 rows of rank 6 (λ_c spans all wrenches)
    sol = cvxopt.solvers.qp(cvxopt.matrix(P), cvxopt.matrix(q), cvxopt.matrix(G), cvxopt.matrix(h),
                            cvxopt.matrix(A), cvxopt.matrix(b), options=OPTS)
    assert sol["status"] == "optimal"
    return np.asarray(sol["x"]).ravel()


def _lp_max_margin(qp):
    """The pure max-margin LP (no cap, no regulariser) by CVXOPT's LP solver."""
    C, l, u = np.asarray(qp.C), np.asarray(qp.l), np.asarray(qp.u)
    keep = ~((C[:, -1] == 1.0) & (np.abs(C[:, :-1]).sum(1) == 0))  # drop s ≤ s_cap
    C, l, u = C[keep], l[keep], u[keep]
    G = np.concatenate([C[np.isfinite(u)], -C[np.isfinite(l)]])
    h = np.concatenate([u[np.isfinite(u)], -l[np.isfinite(l)]])
    c = np.zeros(qp.n)
    c[-1] = -1.0
    sol = cvxopt.solvers.lp(cvxopt.matrix(c), cvxopt.matrix(G), cvxopt.matrix(h),
                            cvxopt.matrix(np.asarray(qp.A_eq)), cvxopt.matrix(np.asarray(qp.b_eq)),
                            options={"show_progress": False})
    assert sol["status"] == "optimal", sol["status"]
    return float(np.asarray(sol["x"]).ravel()[-1])


def test_margins_match_cvxopt(plan):
    K0 = CUP.local_fit(jnp.zeros(6))[0]
    comp = jnp.linalg.inv(K0)
    for t in (0, len(plan.angles) // 2, len(plan.angles) - 1):
        g_o = sp.Pose(jnp.asarray(plan.obj_R[t]), jnp.asarray(plan.obj_p[t]))
        qp = B.margin_qp(TASK, g_o, W8, comp)
        x = _cvxopt_qp(qp)
        np.testing.assert_allclose(plan.lam[t], x[:-1], atol=2e-5)
        np.testing.assert_allclose(plan.margin[t], x[-1], atol=1e-6)
        # maximal: the plan's margin is the LP optimum, up to the cap
        s_lp = _lp_max_margin(qp)
        assert plan.margin[t] >= min(float(W8.s_cap), s_lp) - 1e-3
        assert plan.margin[t] <= s_lp + 1e-6


def test_flange_trajectory_reproduces_planned_cup_wrench(plan):
    ok = plan.inv_residual < 1e-8  # N (exact Newton on the linear cup)
    assert ok.sum() >= len(ok) - 1
    for t in np.nonzero(ok)[0]:
        # forward: the model at the planned W gives back the X used
        K, X = CUP.local_fit(jnp.asarray(plan.W[t]))
        np.testing.assert_allclose(np.asarray(X), plan.X[t], atol=1e-9)
        # the cup at that deformation exerts the planned λ_c on the object
        np.testing.assert_allclose(np.asarray(S.cup_wrench_map(jnp.asarray(plan.X[t])) @ plan.W[t]),
                                   plan.lam[t, 6:], atol=1e-8)
        # the flange pose has exactly that deformation w.r.t. the planned object pose
        g_o = sp.Pose(jnp.asarray(plan.obj_R[t]), jnp.asarray(plan.obj_p[t]))
        g_h = sp.Pose(sp.quat_to_matrix(jnp.asarray(plan.hand_q[t])), jnp.asarray(plan.hand_p[t]))
        np.testing.assert_allclose(np.asarray(S.deformation(TASK, g_o, g_h)), plan.X[t], atol=1e-9)


def test_batched_solve_equals_loop(plan):
    K0 = CUP.local_fit(jnp.zeros(6))[0]
    comp = jnp.linalg.inv(K0)
    one = jax.jit(lambda R, p: Q.solve(B.margin_qp(TASK, sp.Pose(R, p), W8, comp), Q.InteriorPointBackend(iters=40)).x)
    for t in range(0, len(plan.angles), 3):
        x = np.asarray(one(jnp.asarray(plan.obj_R[t]), jnp.asarray(plan.obj_p[t])))
        np.testing.assert_allclose(x[:-1], plan.lam[t], atol=1e-10)
        np.testing.assert_allclose(x[-1], plan.margin[t], atol=1e-10)


def test_object_trajectory_rotates_about_the_pivot_edge():
    g = B.object_trajectory(TASK, jnp.array([0.0, 0.3, 0.7]))
    for i in range(3):
        c = np.asarray(sp.pose_apply(sp.Pose(g.R[i], g.p[i]), TASK.env_points))
        np.testing.assert_allclose(c, np.asarray(TASK.env_points) + [0, 0, float(TASK.half_sizes[2])], atol=1e-12)
    ang = jax.vmap(lambda R: S.tilt_angle(TASK, sp.Pose(R, jnp.zeros(3))))(g.R)
    np.testing.assert_allclose(np.asarray(ang), [0.0, 0.3, 0.7], atol=1e-12)


def test_short_open_loop_run_on_the_plant():
    from cupjax.experiments.config import TiltConfig

    res = B.run_open_loop(TiltConfig(goal_deg=10.0, rate_deg=2.0, settle_steps=0), cup=CUP, n_steps=3)
    s = res.summary()
    assert s["steps"] == 3 and np.isfinite(s["final_angle_deg"]) and s["offline_s"] > 0
    assert {"final_angle_deg", "peak_env_normal_force_N", "peak_cup_force_N", "seal_lost", "compile_s"} <= set(s)
