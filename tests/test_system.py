"""Task loading, kinematic Jacobians vs finite differences, statics in closed form."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.core import spatial as sp
from cupjax.core import system as S
from cupjax.core.task import box_task, load_task, load_task_file

WOOD = dict(mass=0.108, half_sizes=(0.0384,) * 3, cup_position=(0.02304, 0.0, 0.0384))


def _state(seed=0, tilt=0.3):
    """A tilted block and a hand near its cup frame (generic, not aligned)."""
    rng = np.random.default_rng(seed)
    task = box_task(**WOOD)
    ax = np.array([0.0, 1.0, 0.0])
    pivot = np.array([0.0384, 0.0, 0.0])
    R = np.asarray(sp.so3_exp(jnp.asarray(ax * tilt)))
    c0 = np.array([0.0, 0.0, 0.0384])
    p = pivot + R @ (c0 - pivot)
    g_o = sp.Pose(jnp.asarray(R), jnp.asarray(p))
    gC = S.contact_frame(task, g_o)
    # hand: C near C' with some deformation
    X = jnp.asarray(np.r_[rng.normal(0, 3e-3, 3) + [0, 0, -0.01], rng.normal(0, 0.2, 3)])
    gCp_in_C = sp.deformation_pose(X)
    gC_world = sp.pose_compose(gC, sp.pose_inverse(gCp_in_C))
    g_h = sp.pose_compose(gC_world, sp.pose_inverse(sp.Pose(jnp.eye(3), jnp.array([0, 0, 0.124]))))
    return task, g_o, g_h, X


def _fd(f, n, eps=1e-6):
    cols = []
    for i in range(n):
        e = jnp.zeros(n).at[i].set(eps)
        cols.append((f(e) - f(-e)) / (2 * eps))
    return jnp.stack(cols, -1)


def test_state_construction_roundtrip():
    task, g_o, g_h, X = _state()
    np.testing.assert_allclose(S.deformation(task, g_o, g_h), X, atol=1e-12)


def test_deformation_jacobian_fd():
    task, g_o, g_h, _ = _state(1)
    J = S.deformation_jacobian(task, g_o, g_h)
    fd = _fd(lambda v: S.deformation(task, sp.retract(g_o, v[:6]), sp.retract(g_h, v[6:])), 12)
    np.testing.assert_allclose(J, fd, atol=1e-7)
    # moving hand and object together leaves X unchanged
    v = jnp.array([1e-3, -2e-3, 0.5e-3, 0, 0, 0])
    np.testing.assert_allclose(J @ jnp.concatenate([v, v]), 0.0, atol=1e-12)


def test_env_jacobian_fd():
    task, g_o, _, _ = _state(2)
    J = S.env_jacobian(task, g_o)
    Rc = S.env_frames(task)

    def pts(v):
        P = S.env_points_world(task, sp.retract(g_o, v))
        return jnp.einsum("cji,cj->ci", Rc, P).reshape(-1)

    np.testing.assert_allclose(J, _fd(pts, 6), atol=1e-8)
    # rotation about the pivot edge leaves both corners in place
    ax = g_o.R @ S.pivot_axis(task)
    corner = S.env_points_world(task, g_o)[0]
    v = jnp.concatenate([-jnp.cross(ax, corner - g_o.p), ax]) * 1e-2
    np.testing.assert_allclose(J @ v, 0.0, atol=1e-14)
    assert np.linalg.matrix_rank(np.asarray(J), tol=1e-9) == 5


def test_gravity_gradient_fd():
    task, g_o, _, _ = _state(3)
    task = box_task(**WOOD)
    task = jax.tree.map(lambda a: a, task)
    import dataclasses

    task = dataclasses.replace(task, com=jnp.array([0.003, -0.002, 0.005]))
    g = S.gravity_gradient(task, g_o)
    fd = _fd(lambda v: task.mass * S.GRAVITY * S.com_height(task, sp.retract(g_o, v)), 6)
    np.testing.assert_allclose(g[:6], fd, atol=1e-9)
    assert np.all(g[6:] == 0)
    # gravity wrench is minus the gradient in the same (power-conjugate) coordinates
    np.testing.assert_allclose(S.gravity_wrench(task, g_o), -g[:6], atol=1e-12)


def test_block_at_rest_contact_forces_sum_to_weight():
    h = 0.0384
    corners = [[sx * h, sy * h, -h] for sx in (1, -1) for sy in (1, -1)]
    task = box_task(**WOOD, env_points=corners)
    g_o = task.initial_object_pose()
    T = S.object_wrench_map(task, g_o)[:, :12]  # no cup force
    G = S.gravity_wrench(task, g_o)
    lam = jnp.linalg.lstsq(T, -G)[0]  # min-norm equilibrium forces
    f = lam.reshape(4, 3)
    np.testing.assert_allclose(T @ lam + G, 0.0, atol=1e-12)
    np.testing.assert_allclose(jnp.sum(f[:, 2]), task.mass * S.GRAVITY, rtol=1e-12)
    np.testing.assert_allclose(f[:, 2], task.mass * S.GRAVITY / 4, rtol=1e-9)
    np.testing.assert_allclose(f[:, :2], 0.0, atol=1e-12)


def test_cup_wrench_map_and_conjugate_force_match_energy_derivatives():
    """For a strain energy E(X): the cup's wrench on the object (T_c W) and on the hand
    are minus the derivatives of E along object / hand twists, with W = Γ⁻¹ ∂E/∂X."""
    task, g_o, g_h, X = _state(4)
    rng = np.random.default_rng(0)
    M = rng.normal(size=(6, 6))
    S6 = jnp.asarray(M @ M.T + np.eye(6))
    c = jnp.asarray(rng.normal(size=6))

    def E(x):
        return 0.5 * x @ S6 @ x + c @ x + 0.1 * jnp.sum(x**3)

    F = jax.grad(E)(X)
    W = jnp.linalg.solve(S.conjugate_force_map(X), F)
    lam_c = S.cup_wrench_map(X) @ W
    T = S.object_wrench_map(task, g_o)
    w_obj = T[:, -6:] @ lam_c  # wrench on object, world axes about its origin
    dE_o = _fd(lambda v: E(S.deformation(task, sp.retract(g_o, v), g_h)), 6)
    np.testing.assert_allclose(w_obj, -dE_o, rtol=1e-6, atol=1e-8)
    # hand: the cup pushes the flange with W carried from C to the flange, world axes
    gC = S.cup_frame(task, g_h)
    w_hand = sp.transform_wrench(sp.Pose(gC.R, gC.p - g_h.p), W)
    dE_h = _fd(lambda v: E(S.deformation(task, g_o, sp.retract(g_h, v))), 6)
    np.testing.assert_allclose(w_hand, -dE_h, rtol=1e-6, atol=1e-8)
    # and the chain rule J_Xᵀ Γ W reproduces both
    J = S.deformation_jacobian(task, g_o, g_h)
    np.testing.assert_allclose(J.T @ F, jnp.concatenate([dE_o, dE_h]), rtol=1e-6, atol=1e-8)


def test_contact_wrench_stiffness_fd():
    _, _, _, X = _state(5)
    cup = S.LinearCup.default()
    W = cup.wrench(X)
    Kl = S.contact_wrench_stiffness(X, W, cup.K)
    fd = _fd(lambda d: S.cup_wrench_map(X + d) @ cup.wrench(X + d), 6)
    np.testing.assert_allclose(Kl, fd, rtol=1e-6, atol=1e-7)


def test_flange_wrench_roundtrip():
    task = box_task(**WOOD)
    w = jnp.array([1.0, -2.0, 3.0, 0.01, 0.02, -0.03])
    W = S.flange_to_cup_wrench(task, w)
    np.testing.assert_allclose(S.cup_to_flange_wrench(task, W), w, atol=1e-14)
    # a lateral force f_x at the flange has moment τ_C = −(0, 0, L) × f = (0, −L f_x, 0) about C
    Wx = S.flange_to_cup_wrench(task, jnp.array([1.0, 0, 0, 0, 0, 0]))
    np.testing.assert_allclose(Wx, [1.0, 0, 0, 0, -0.124, 0], atol=1e-12)


def test_tilt_angle():
    task, g_o, _, _ = _state(6, tilt=0.4)
    np.testing.assert_allclose(S.tilt_angle(task, g_o), 0.4, atol=1e-12)


def test_load_paper_tasks(hardware_dir):
    files = sorted((hardware_dir / "tasks").glob("task_*.json"))
    assert len(files) == 9
    for f in files:
        tf = load_task_file(f)
        t = tf.task
        assert t.n_contacts == 2
        assert 0.05 < float(t.mass) < 1.5
        assert np.all(np.asarray(t.half_sizes) < 0.05)
        np.testing.assert_allclose(float(t.gripper_length), 0.124)
        # first trajectory point is the block at rest on the table
        np.testing.assert_allclose(tf.trajectory_p[0], [0, 0, float(t.half_sizes[2])], atol=1e-9)
        # the last point is a tilt about +y of ~60°, consistent with pivoting about the edge
        g_end = sp.pose_from_quat(jnp.asarray(tf.trajectory_p[-1]), jnp.asarray(tf.trajectory_q[-1]))
        ang = float(S.tilt_angle(t, g_end))
        assert 55 < np.degrees(ang) < 61
        corners0 = S.env_points_world(t, t.initial_object_pose())
        np.testing.assert_allclose(S.env_points_world(t, g_end), corners0, atol=2e-4)
    heavy = load_task(hardware_dir / "tasks" / "task_heavy.json")
    np.testing.assert_allclose(np.asarray(heavy.oc_p), [0.013625, 0, 0.025])


def test_load_task_refuses_bad_files(tmp_path):
    good = {
        "object_mass": 0.1, "object_lx": 38.4, "object_ly": 38.4, "object_lz": 38.4, "fric_coef": 1,
        "finger_contact_position": [[23.04], [0], [38.4]],
        "finger_contact_rotm": [[1, 0, 0], [0, -1, 0], [0, 0, -1]], "gripper_length": 124,
        "env_contact1": [[38.4], [38.4], [-38.4]], "env_contact2": [[38.4], [-38.4], [-38.4]],
        "origin": [[0], [0], [0]], "object_trajectory": [[0]] * 3 + [[1], [0], [0], [0]],
    }
    p = tmp_path / "t.json"
    p.write_text(json.dumps(good))
    assert load_task(p).n_contacts == 2
    bad = dict(good)
    del bad["fric_coef"], bad["env_contact2"]
    p.write_text(json.dumps(bad))
    with pytest.raises(ValueError, match=r"missing key.*fric_coef.*env_contact2"):
        load_task(p)
    metres = dict(good, object_lx=0.0384, object_ly=0.0384, object_lz=0.0384)
    p.write_text(json.dumps(metres))
    with pytest.raises(ValueError, match="look like metres"):
        load_task(p)
    rot = dict(good, finger_contact_rotm=[[1, 0, 0], [0, 1, 0], [0, 0, 2]])
    p.write_text(json.dumps(rot))
    with pytest.raises(ValueError, match="rotation"):
        load_task(p)
