"""The jitted step: closed loop on a quasi-static test plant, faults, jit / vmap / grad, compile-once.

The test plant here is deliberately tiny and independent of the controller's own
linearisations: a block pivoting about its +x bottom edge (both corners sticking),
a synthetic linear cup W = W0 + K X between the hand and the block, and the tilt
angle solved from the exact (nonlinear) moment balance about the pivot edge by
Newton iterations, with the table's unilateral support at zero tilt.
"""

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.core import controller as C
from cupjax.core import qp as Q
from cupjax.core import spatial as sp
from cupjax.core import system as S
from cupjax.core.plan import TiltPlan
from cupjax.core.task import box_task

TASK = box_task(0.108, (0.0384,) * 3, (0.02304, 0.0, 0.0384))
CUP = S.LinearCup.default()


def tilted_pose(task, phi):
    """The block rotated by phi (rad) about its pivot edge (world)."""
    pivot = 0.5 * (task.env_points[0] + task.env_points[1])
    axis = S.pivot_axis(task)
    R = sp.so3_exp(axis * phi)
    p0 = task.initial_object_pose().p
    piv = pivot + p0
    return sp.Pose(R, piv + R @ (p0 - piv))


def pivot_moment(task, cup, phi, g_h):
    """Moment (N·m) about the pivot axis of cup + gravity on the block at tilt phi."""
    g_o = tilted_pose(task, phi)
    X = S.deformation(task, g_o, g_h)
    lam = S.cup_wrench_map(X) @ cup.wrench(X)
    w = S.object_wrench_map(task, g_o)[:, -6:] @ lam + S.gravity_wrench(task, g_o)
    piv = g_o.p + g_o.R @ (0.5 * (task.env_points[0] + task.env_points[1]))
    return jnp.dot(w[3:] + jnp.cross(g_o.p - piv, w[:3]), S.pivot_axis(task))


@jax.jit
def plant(g_h, phi0, task=TASK, cup=CUP):
    """Equilibrium tilt (rad) and the true cup wrench W (C frame) for hand pose g_h."""
    dm = jax.grad(pivot_moment, argnums=2)

    def body(phi, _):
        return phi - pivot_moment(task, cup, phi, g_h) / dm(task, cup, phi, g_h), None

    phi, _ = jax.lax.scan(body, phi0, None, length=12)
    resting = pivot_moment(task, cup, 0.0, g_h) <= 0  # the table holds the block flat
    phi = jnp.where(resting & (phi < 1e-9), 0.0, phi)
    W = cup.wrench(S.deformation(task, tilted_pose(task, phi), g_h))
    return phi, W


def start_hand(task=TASK, compression=0.014):
    g_o0 = task.initial_object_pose()
    gC = sp.pose_compose(S.contact_frame(task, g_o0),
                         sp.pose_inverse(sp.deformation_pose(jnp.array([0, 0, -compression, 0, 0, 0.0]))))
    return sp.pose_compose(gC, sp.Pose(jnp.eye(3), -jnp.array([0, 0, 0.124])))


def observe(g_h, W, valid=True, sealed=True, task=TASK):
    return C.Observation.make(g_h.p, sp.matrix_to_quat(g_h.R), S.cup_to_flange_wrench(task, W), valid, sealed)


JSTEP = jax.jit(C.step)  # one jitted step shared by the tests (one compile per static config)


def run_loop(params, n, faults=None):
    """Closed loop for n steps; faults: {step: dict(valid=..., sealed=..., nan=...)}."""
    faults = faults or {}
    g_h = start_hand()
    phi, W = plant(g_h, 0.0)
    state = C.init(params, observe(g_h, W))
    step = JSTEP
    log = []
    for t in range(n):
        f = faults.get(t, {})
        Wm = jnp.full(6, jnp.nan) if f.get("nan") else W
        obs = observe(g_h, Wm, f.get("valid", True), f.get("sealed", True))
        phi_before = phi
        state, cmd, info = step(params, state, obs)
        log.append((phi_before, cmd, info))
        if bool(cmd.valid):
            g_h = sp.pose_from_quat(cmd.p, cmd.q)
        phi, W = plant(g_h, phi)
    return log, step, state


@pytest.fixture(scope="module")
def params_ip():
    return C.ControllerParams.make(TASK, CUP, TiltPlan.make(20.0, rate_deg=2.0, ramp_steps=2), backend="interior")


def test_closed_loop_reaches_goal_and_tracks(params_ip):
    n0 = JSTEP._cache_size()
    log, step, _ = run_loop(params_ip, 16)
    n1 = JSTEP._cache_size()
    true = np.degrees([l[0] for l in log])
    est = np.degrees([float(l[2].tilt) for l in log])
    modes = [int(l[1].mode) for l in log]
    assert all(m == C.RUN for m in modes)
    assert abs(true[-1] - 20.0) < 0.2
    assert np.max(np.abs(true[1:] - est[1:])) < 0.1  # estimation error along the tilt
    assert n1 - n0 <= 1  # compiled (at most) once for this configuration ...
    run_loop(params_ip, 3, faults={1: dict(nan=True)})
    assert JSTEP._cache_size() == n1  # ... and never again, faults included
    assert all(float(l[2].seal_margin) > 0 for l in log)


def test_specialized_step_gives_the_step_s_commands(params_ip):
    """controller.specialize (parameters baked in as constants) against jax.jit(step) along a
    closed loop with a NaN-wrench fault: the same commands and modes, compiled once."""
    log, _, _ = run_loop(params_ip, 6, faults={3: dict(nan=True)})
    sstep = C.specialize(params_ip)
    g_h = start_hand()
    phi, W = plant(g_h, 0.0)
    state = s_state = C.init(params_ip, observe(g_h, W))
    for t in range(6):
        obs = observe(g_h, jnp.full(6, jnp.nan) if t == 3 else W)
        state, cmd, info = JSTEP(params_ip, state, obs)
        s_state, s_cmd, s_info = sstep(s_state, obs)
        np.testing.assert_allclose(np.asarray(s_cmd.p), np.asarray(cmd.p), rtol=0, atol=1e-10)  # m
        # the same rotation: q and −q (the flange points down, w ≈ 0, so roundoff picks the sign)
        sq, q = np.asarray(s_cmd.q), np.asarray(cmd.q)
        assert min(np.max(np.abs(sq - q)), np.max(np.abs(sq + q))) < 1e-10, (sq, q)
        assert int(s_cmd.mode) == int(cmd.mode) == int(log[t][1].mode)
        np.testing.assert_allclose(float(s_info.tilt), float(info.tilt), rtol=0, atol=1e-10)  # rad
        if bool(cmd.valid):
            g_h = sp.pose_from_quat(cmd.p, cmd.q)
        phi, W = plant(g_h, phi)
    assert sstep._cache_size() == 1


@pytest.fixture(scope="module")
def params_box(params_ip):
    return C.ControllerParams.make(TASK, CUP, params_ip.plan, backend="boxosqp")


def test_boxosqp_backend_closed_loop(params_box):
    log, _, _ = run_loop(params_box, 4)
    assert all(int(l[1].mode) == C.RUN for l in log)
    true = np.degrees([l[0] for l in log])
    plan = np.degrees(np.asarray(params_box.plan.angles[:4]))
    np.testing.assert_allclose(true, plan, atol=0.1)


def test_nan_wrench_holds_then_resumes(params_ip):
    log, _, _ = run_loop(params_ip, 8, faults={3: dict(nan=True), 4: dict(valid=False)})
    modes = [int(l[1].mode) for l in log]
    assert modes[3] == C.HOLD and modes[4] == C.HOLD and modes[5] == C.RUN
    # the held command is the last safe (RUN) command
    np.testing.assert_allclose(log[3][1].p, log[2][1].p)
    np.testing.assert_allclose(log[4][1].p, log[2][1].p)
    assert not bool(log[3][2].wrench_ok)


def test_hold_is_bounded_then_stop(params_ip):
    p = dataclasses.replace(params_ip, max_hold=jnp.asarray(2))
    log, _, state = run_loop(p, 8, faults={t: dict(nan=True) for t in range(2, 8)})
    modes = [int(l[1].mode) for l in log]
    assert modes[:2] == [C.RUN, C.RUN]
    assert modes[2:4] == [C.HOLD, C.HOLD]
    assert modes[4:] == [C.STOP] * 4
    assert not any(bool(l[1].valid) for l in log[4:])


def test_impossible_goal_is_infeasible_and_never_commanded(params_ip, params_box):
    # the plan asks for 30° in one step: the control QP is infeasible (|v_h| and seal bounds)
    n = params_ip.plan.angles.shape[0]
    plan = TiltPlan(jnp.radians(jnp.full(n, 30.0).at[0].set(0.0)), jnp.radians(30.0))
    for base in (params_ip, params_box):
        # no preload: this checks the hold/stop path of an infeasible QP (preload: test_preload_*)
        params = dataclasses.replace(base, plan=plan, max_hold=jnp.asarray(1), max_preload=jnp.asarray(0))
        log, _, _ = run_loop(params, 3)
        st = [int(l[2].ctl_status) for l in log]
        assert st[0] == Q.PRIMAL_INFEASIBLE, (base.ctl_backend, st)
        modes = [int(l[1].mode) for l in log]
        assert modes == [C.HOLD, C.STOP, C.STOP]
        g_h0 = start_hand()
        np.testing.assert_allclose(log[0][1].p, g_h0.p)  # the initial (safe) pose, not the QP's
        np.testing.assert_allclose(log[0][1].q, sp.matrix_to_quat(g_h0.R), atol=1e-12)


@dataclass(frozen=True)
class _Lying:
    """Backend that claims SOLVED but returns NaN."""

    def run(self, red, init):
        return (jnp.full(red.H.shape[0], jnp.nan), jnp.zeros(red.lr.shape), jnp.asarray(Q.SOLVED), jnp.asarray(1))


def test_solved_but_invalid_control_is_held(params_ip):
    params = dataclasses.replace(params_ip, ctl_backend=_Lying())
    log, _, _ = run_loop(params, 2)
    assert int(log[0][2].ctl_status) == Q.INVALID
    assert int(log[0][1].mode) == C.HOLD
    assert np.all(np.isfinite(np.asarray(log[0][1].p)))


def test_vacuum_loss_backs_off(params_ip):
    log, _, _ = run_loop(params_ip, 6, faults={3: dict(sealed=False)})
    modes = [int(l[1].mode) for l in log]
    assert modes[3:] == [C.BACKOFF] * 3
    cmd = log[3][1]
    g_prev = sp.pose_from_quat(log[2][1].p, log[2][1].q)  # the hand pose at the loss
    np.testing.assert_allclose(cmd.p, g_prev.p - 0.02 * g_prev.R[:, 2], atol=1e-12)
    np.testing.assert_allclose(log[5][1].p, cmd.p)
    assert bool(cmd.valid)


@pytest.mark.slow
def test_vmap_over_states_and_grad_against_fd(params_ip):
    g_h = start_hand()
    phi, W = plant(g_h, 0.0)
    obs0 = observe(g_h, W)
    state = C.init(params_ip, obs0)
    state, cmd, _ = JSTEP(params_ip, state, obs0)
    g1 = sp.pose_from_quat(cmd.p, cmd.q)
    phi, W = plant(g1, phi)
    # a batch of observations with different wrench readings
    dW = jnp.array([[0, 0, 0, 0, 0, 0], [0.05, 0, 0, 0, 0, 0], [0, 0, -0.1, 0, 0, 0.0]])
    obs_b = jax.vmap(lambda d: observe(g1, W + d))(dW)
    st_b = jax.tree.map(lambda a: jnp.stack([a] * 3), state)
    f = jax.jit(jax.vmap(C.step, in_axes=(None, 0, 0)))
    _, cmd_b, info_b = f(params_ip, st_b, obs_b)
    for i in range(3):
        _, c_i, _ = JSTEP(params_ip, state, jax.tree.map(lambda a: a[i], obs_b))  # noqa: B023  (used at once)
        np.testing.assert_allclose(cmd_b.p[i], c_i.p, atol=1e-10)
    assert np.all(np.asarray(info_b.good))

    # gradients of the commanded hand orientation and of the predicted cup wrench w.r.t.
    # the measured shear force, against central differences
    def outputs(fx):
        _, c, inf = C.step(params_ip, state, observe(g1, W + jnp.array([fx, 0, 0, 0, 0, 0])))
        return jnp.stack([sp.quat_to_matrix(c.q)[0, 2], inf.cup_wrench[0], inf.g_o_p[0]])  # (q has a sign flip at w = 0)

    jac = jax.jit(jax.jacrev(outputs))(0.0)
    out = jax.jit(outputs)
    eps = 1e-4
    fd = (out(eps) - out(-eps)) / (2 * eps)
    assert np.all(np.isfinite(jac)) and np.all(np.abs(fd) > 1e-7)
    np.testing.assert_allclose(jac, fd, rtol=2e-3)


def _main():  # pragma: no cover - measurement script: `python tests/test_controller.py [--bench]`
    import sys
    import time

    if "--bench" in sys.argv:
        from cupjax.core.cup import CupDataset, LocalLinearCup

        rng = np.random.default_rng(0)
        N = 10000
        X = np.c_[rng.normal(0, 3e-3, (N, 2)), rng.uniform(-0.022, -0.007, N), rng.normal(0, 0.15, (N, 2)),
                  rng.normal(0, 0.01, N)]
        W = np.asarray(CUP.wrench(jnp.asarray(X))) + rng.normal(0, 0.02, (N, 6)) * [1, 1, 1, 0.01, 0.01, 0.01]
        model = LocalLinearCup.fit(CupDataset(X, W), k=20)
        for be in ("interior-fast", "interior", "boxosqp"):
            params = C.ControllerParams.make(TASK, model, TiltPlan.make(20.0), backend=be)
            g_h = start_hand()
            phi, Wt = plant(g_h, 0.0)
            st = C.init(params, observe(g_h, Wt))
            f = jax.jit(C.step)
            st, cmd, _ = f(params, st, observe(g_h, Wt))
            g1 = sp.pose_from_quat(cmd.p, cmd.q)
            phi, W1 = plant(g1, phi)
            obs = observe(g1, W1)
            jax.block_until_ready(f(params, st, obs))
            ts = []
            for _ in range(500):
                t0 = time.perf_counter()
                jax.block_until_ready(f(params, st, obs))
                ts.append(time.perf_counter() - t0)
            ts = 1e3 * np.array(ts)
            print(f"step [{be}] N={N} k=20: median {np.median(ts):.3f} ms, p99 {np.percentile(ts, 99):.3f} ms")
        return
    for est in ("energy", "fit", "paper"):
        params = C.ControllerParams.make(TASK, CUP, TiltPlan.make(60.0), backend="interior-fast", estimator=est)
        log, _, _ = run_loop(params, params.plan.n_steps + 5)
        true = np.degrees([l[0] for l in log])
        tilt = np.degrees([float(l[2].tilt) for l in log])
        modes = {int(l[1].mode) for l in log}
        print(f"estimator={est}: final tilt {true[-1]:.2f} deg (goal 60), max |estimate - truth| "
              f"{np.max(np.abs(tilt[1:] - true[1:])):.3f} deg, modes {sorted(modes)}, "
              f"min seal margin {min(float(l[2].seal_margin) for l in log):.2f} N")


if __name__ == "__main__":
    _main()


METAL = box_task(0.978, (0.02725, 0.031, 0.025), (0.013625, 0.0, 0.025))


def test_preload_equilibrium_balances_the_object_within_margins():
    from cupjax.core import contacts as CN
    from cupjax.core import control as CT
    from cupjax.core import seal as SE

    w = CT.ControlWeights()
    lam = C.preload_equilibrium(METAL, w, margin=0.8)
    g_o = METAL.initial_object_pose()
    # independent check of every condition it promises
    resid = S.object_wrench_map(METAL, g_o) @ lam + S.gravity_wrench(METAL, g_o)
    np.testing.assert_allclose(resid, 0.0, atol=1e-6)
    A, b = SE.constraints(METAL.seal)
    assert np.all(np.asarray(A @ lam[6:]) <= 0.8 * np.asarray(b) + 1e-6)
    for f in np.asarray(lam[:6]).reshape(2, 3):
        assert f[2] >= float(w.f_min) / 0.8 - 1e-6
        assert np.all(np.asarray(CN.friction_octagon(0.8 * METAL.mu)) @ f <= 1e-6)
    # the metal block needs a pull and a shear towards the pivot: ≈ 0.26 N·m about the edge
    pivot = np.array([0.02725, 0.0, -0.025])
    r = np.array([0.013625, 0.0, 0.025]) - pivot
    f_obj = np.asarray(METAL.oc_R) @ np.asarray(lam[6:9])
    t_obj = np.asarray(METAL.oc_R) @ np.asarray(lam[9:])
    moment_y = np.cross(r, f_obj)[1] + t_obj[1]
    np.testing.assert_allclose(moment_y, 0.978 * 9.81 * 0.02725, rtol=1e-4)
    # an impossible block (30 kg) has no such equilibrium: make() says so
    heavy = box_task(30.0, (0.02725, 0.031, 0.025), (0.013625, 0.0, 0.025))
    with pytest.raises(ValueError, match="static equilibrium"):
        C.ControllerParams.make(heavy, CUP, TiltPlan.make(10.0), backend="interior")


@pytest.mark.slow
def test_preload_servoes_then_tilts_the_heavy_block():
    """Metal block on the quasi-static test plant: the first control QP is infeasible (the
    cup carries nothing yet); the step preloads — RUN, plan held at 0, hand twist within
    v_bound — until the control QP becomes feasible, then tilts."""
    params = C.ControllerParams.make(METAL, CUP, TiltPlan.make(10.0, rate_deg=1.0, ramp_steps=2),
                                     backend="interior")
    g_h = start_hand(METAL, compression=0.004)
    phi, W = plant(g_h, 0.0, METAL)
    state = C.init(params, observe(g_h, W, task=METAL))
    pre, tilt, modes = [], [], []
    for _ in range(70):
        state, cmd, info = JSTEP(params, state, observe(g_h, W, task=METAL))
        modes.append(int(cmd.mode))
        pre.append(bool(info.preload))
        g_new = sp.pose_from_quat(cmd.p, cmd.q)
        if pre[-1]:
            dp = np.abs(np.asarray(g_new.p - g_h.p))
            assert np.all(dp <= np.asarray(params.ctl_weights.v_bound[:3]) + 1e-9)
            assert int(state.t) == 0
        g_h = g_new
        phi, W = plant(g_h, phi, METAL)
        tilt.append(float(phi))
    assert pre[0], "the heavy block's first step should be a preload step"
    n_pre = pre.index(False)
    assert 1 < n_pre < int(params.max_preload)
    assert not any(pre[n_pre:])  # preload happens only before the plan starts
    assert all(m == C.RUN for m in modes)
    assert max(tilt[:n_pre]) < 1e-6  # the block did not move while preloading
    assert abs(np.degrees(tilt[-1]) - 10.0) < 0.5


@pytest.mark.slow
def test_initial_height_recovers_a_raised_table():
    """With an exact cup model the first wrench says how far the table sits above nominal."""
    params = C.ControllerParams.make(TASK, CUP, TiltPlan.make(20.0, rate_deg=2.0, ramp_steps=2),
                                     backend="interior", init_height="table")
    g_h = start_hand()
    g0 = TASK.initial_object_pose()
    tilts = []
    for dz in (0.0, 0.002, -0.0015):
        g_true = sp.Pose(g0.R, g0.p + jnp.array([0.0, 0.0, dz]))
        W = CUP.wrench(S.deformation(TASK, g_true, g_h))
        np.testing.assert_allclose(float(C.initial_height(params, g0, g_h, W)), dz, atol=1e-9)
        st = C.init(params, observe(g_h, W))
        np.testing.assert_allclose(np.asarray(st.g_o.p), np.asarray(g_true.p), atol=1e-9)
        np.testing.assert_allclose(float(st.table_z), float(TASK.table_z) + dz, atol=1e-9)
        # the step from there: the block is at rest; the estimate moves as little as on the
        # nominal table (it may sink by the table rows' 0.1 mm slack: ≈ 1.3 mrad)
        st2, cmd, info = JSTEP(params, st, observe(g_h, W))
        assert int(info.est_status) == Q.SOLVED and abs(float(info.tilt)) < 2e-3
        tilts.append(float(info.tilt))
    np.testing.assert_allclose(tilts, tilts[0], atol=2e-4)
    # "pad": the same Δz put on the cup's contact point (object frame), the object left alone
    pad_task = dataclasses.replace(TASK, oc_p=TASK.oc_p + jnp.array([0.0, 0.0, 0.003]))
    W_pad = CUP.wrench(S.deformation(pad_task, g0, g_h))
    st = C.init(dataclasses.replace(params, init_height="pad"), observe(g_h, W_pad))
    np.testing.assert_allclose(np.asarray(st.oc_p), np.asarray(pad_task.oc_p), atol=1e-9)
    np.testing.assert_allclose(np.asarray(st.g_o.p), np.asarray(g0.p), atol=1e-12)
    np.testing.assert_allclose(float(st.table_z), float(TASK.table_z), atol=1e-12)
    with pytest.raises(ValueError, match="init_height"):
        C.ControllerParams.make(TASK, CUP, TiltPlan.make(5.0), backend="interior", init_height="both")
    # off by default: the nominal resting pose, whatever the wrench says
    st = C.init(dataclasses.replace(params, init_height="off"), observe(g_h, W))
    np.testing.assert_allclose(np.asarray(st.g_o.p), np.asarray(g0.p), atol=1e-12)
    # a wildly wrong wrench is clipped, not believed
    W_bad = CUP.wrench(S.deformation(TASK, sp.Pose(g0.R, g0.p + jnp.array([0, 0, 0.05])), g_h))
    assert abs(float(C.initial_height(params, g0, g_h, W_bad))) == pytest.approx(C.MAX_INIT_HEIGHT)



@pytest.mark.parametrize("prior", [(2e-3, 4e-3), (2e-3, 4e-3, 1e-3), (2e-3, 4e-3, 1e-3, 5e-4)],
                         ids=["delta-eps", "delta-eps-xi", "delta-eps-xi-kappa"])
def test_height_observer_least_squares_against_the_geometry(prior):
    """height_update on exact measurements: the contact point of a truth whose table is δ higher,
    whose C' sits ε further out along the face normal, (three unknowns) whose object sits
    ξ off its nominal place across the pivot edge and (four) whose contact gives κ per newton
    of the measured axial force f = W_z (varied along the tilt), seen at tilts 0…60° about
    the pivot edge; the estimate at each tilt is the nominal pose at the true angle, moved
    by the current β̂.  The recursive least squares converges to (δ, ε[, ξ[, κ]]); with two
    unknowns, at θ = 0 alone only δ + ε is observable."""
    params = C.ControllerParams.make(TASK, CUP, TiltPlan.make(20.0), backend="interior", init_height="observe",
                                     height_noise=1e-5, height_prior=prior)
    nb = len(prior)
    delta, eps, xi, kappa = 0.0015, -0.0025, (0.0007 if nb >= 3 else 0.0), (2e-4 if nb == 4 else 0.0)
    n_out = -TASK.oc_R[:, 2]
    edge = np.asarray(TASK.env_points[0] - TASK.env_points[1])  # the pivot axis (world: the object starts upright)
    e_t = np.cross(edge / np.linalg.norm(edge), [0.0, 0.0, 1.0])  # horizontal, across the edge
    upd = jax.jit(C.height_update)
    beta, info, eta = jnp.zeros(nb), jnp.zeros((nb, nb)), jnp.zeros(nb)
    for k, th in enumerate(np.radians(np.linspace(0.0, 60.0, 31))):
        g_o = tilted_pose(TASK, th)
        g_true = sp.Pose(g_o.R, g_o.p + jnp.array([0.0, 0.0, delta]) + xi * e_t)
        f = 4.0 + 3.0 * np.sin(0.7 * k)  # N, the measured axial force
        W = jnp.array([0.0, 0.0, f, 0.0, 0.0, 0.0])
        truth = dataclasses.replace(TASK, oc_p=TASK.oc_p + (eps + kappa * f) * n_out)
        c_true = S.contact_frame(truth, g_true)
        # any hand pose: X_knn is what places the measured contact point at the true one
        g_h = sp.pose_compose(sp.Pose(c_true.R, c_true.p - c_true.R @ jnp.array([0, 0, 0.14])), sp.Pose(jnp.eye(3), jnp.zeros(3)))
        X_knn = sp.deformation(S.cup_frame(TASK, g_h), c_true)
        eps_k = beta[1] + (beta[3] * f if nb == 4 else 0.0)
        task_k = dataclasses.replace(TASK, table_z=TASK.table_z + beta[0], oc_p=TASK.oc_p + eps_k * n_out)
        g_est = sp.Pose(g_o.R, g_o.p + jnp.array([0.0, 0.0, 1.0]) * beta[0] + (beta[2] * e_t if nb >= 3 else 0.0))
        beta, info, eta = upd(params, task_k, g_est, g_h, X_knn, None, beta, info, eta, W)
        if k == 0 and nb == 2:
            np.testing.assert_allclose(float(beta[0] + beta[1]), delta + eps, atol=1e-7)  # the sum only
            assert abs(float(beta[0]) - delta) > 1e-4
        if k == 0 and nb >= 3:
            assert abs(float(beta[2]) - xi) > 1e-4  # one step cannot tell ξ from δ + ε
    np.testing.assert_allclose(np.asarray(beta), [delta, eps, xi, kappa][:nb], atol=2e-5)  # m, m, m, m/N
    if nb == 4:  # κ multiplies the measured axial force: without the wrench it is refused by name
        with pytest.raises(ValueError, match="needs the measured tip wrench"):
            C.height_update(params, task_k, g_est, g_h, X_knn, None, beta, info, eta)


def _run_truth(params, truth, n):
    """Closed loop where the plant's task (``truth``) differs from the controller's."""
    g_h = start_hand(truth)
    phi, W = plant(g_h, 0.0, truth)
    state = C.init(params, observe(g_h, W))
    for _ in range(n):
        state, cmd, info = JSTEP(params, state, observe(g_h, W))
        g_h = sp.pose_from_quat(cmd.p, cmd.q)
        phi, W = plant(g_h, phi, truth)
    return float(phi), state, info


@pytest.mark.slow
@pytest.mark.parametrize("delta, eps", [(0.002, 0.0), (0.0, 0.004)])
def test_height_observer_closed_loop(delta, eps):
    """init_height="observe" in the closed loop, a table 2 mm higher or the cup's contact point
    4 mm further out along the top face's normal (a pad), unknown to the controller: the
    first wrench's height error δ + ε is taken up at once (exact cup model), the tilt runs on
    plan with the estimate within 0.5°."""
    truth = dataclasses.replace(TASK, table_z=jnp.asarray(delta), oc_p=TASK.oc_p + jnp.array([0.0, 0.0, eps]))
    plan = TiltPlan.make(20.0, rate_deg=2.0, ramp_steps=2)
    out = {}
    for mode in ("off", "observe"):
        params = C.ControllerParams.make(TASK, CUP, plan, backend="interior", init_height=mode)
        g_h = start_hand(truth)
        state0 = C.init(params, observe(g_h, plant(g_h, 0.0, truth)[1]))
        out[mode] = (state0,) + _run_truth(params, truth, plan.n_steps + 2)
    state0, phi, state, info = out["observe"]
    # the contact point's height the first step puts up: table (δ̂) + C' along the top face's normal
    # (ε̂ + κ̂ f, however the observer splits it)
    n_out = -np.asarray(TASK.oc_R[:, 2])
    rise = float(state0.table_z - TASK.table_z) + float(np.dot(np.asarray(state0.oc_p - TASK.oc_p), n_out))
    np.testing.assert_allclose(rise, delta + eps, atol=2e-4)  # m
    assert abs(np.degrees(phi) - 20.0) < 0.5
    err_obs = abs(np.degrees(float(info.tilt) - phi))
    err_off = abs(np.degrees(float(out["off"][3].tilt) - out["off"][1]))
    assert err_obs < 0.5 and err_off < 1.0
    # (a pad is told apart from a table only as the block turns away from upright, ~40–60°;
    # at 20° the observer still holds the prior's split of δ + ε: the geometry test above
    # checks the separation; docs/results.md §Height study the full 60° tilts)
    np.testing.assert_array_equal(np.asarray(out["off"][2].height), 0.0)


def test_measured_hand_pose_jump_is_held_not_followed(params_ip):
    """A 0.3 m jump of the measured hand position (beyond MAX_HAND_JUMP_M) is a bad measurement:
    HOLD on the last safe command; the true pose again resumes RUN."""
    g_h = start_hand()
    _, W = plant(g_h, 0.0)
    state = C.init(params_ip, observe(g_h, W))
    state, cmd, _ = JSTEP(params_ip, state, observe(g_h, W))
    assert int(cmd.mode) == C.RUN
    far = sp.Pose(g_h.R, g_h.p + jnp.array([0.3, 0.0, 0.0]))
    assert float(jnp.linalg.norm(far.p - g_h.p)) > C.MAX_HAND_JUMP_M
    state, held, _ = JSTEP(params_ip, state, observe(far, W))
    assert int(held.mode) == C.HOLD
    np.testing.assert_allclose(held.p, cmd.p)  # the last safe command, not one towards the jump
    state, back, _ = JSTEP(params_ip, state, observe(g_h, W))
    assert int(back.mode) == C.RUN
