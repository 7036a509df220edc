"""SE(3)/SO(3) helpers: closed forms, round trips, Jacobians against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cupjax.core import spatial as sp

vec3 = arrays(np.float64, 3, elements=st.floats(-3.0, 3.0))


@settings(max_examples=40, deadline=None)
@given(vec3)
def test_exp_log_round_trip(w):
    n = np.linalg.norm(w)
    if n > np.pi - 1e-3:
        w = w / n * (np.pi - 1e-3)
    R = sp.so3_exp(w)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(sp.so3_log(R), w, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(vec3, arrays(np.float64, 4, elements=st.floats(-1, 1)))
def test_quaternion_round_trip(p, q):
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0, 0, 0])
    q = q / np.linalg.norm(q)
    q = q if q[0] >= 0 else -q
    pose = sp.pose_from_quat(p, q)
    p2, q2 = sp.pose_to_quat(pose)
    np.testing.assert_allclose(p2, p)
    # q and -q are the same rotation; w >= 0 picks one unless w == 0
    np.testing.assert_allclose(sp.quat_to_matrix(q2), sp.quat_to_matrix(q), atol=1e-12)


def test_quaternion_closed_form():
    # 90 degrees about z, w-first
    q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(sp.quat_to_matrix(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(sp.so3_log(sp.quat_to_matrix(q)), [0, 0, np.pi / 2], atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(vec3, vec3, vec3, vec3)
def test_pose_compose_inverse(w1, p1, w2, p2):
    a = sp.Pose(sp.so3_exp(w1), jnp.asarray(p1))
    b = sp.Pose(sp.so3_exp(w2), jnp.asarray(p2))
    ident = sp.pose_compose(a, sp.pose_inverse(a))
    np.testing.assert_allclose(ident.R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(ident.p, 0, atol=1e-12)
    rel = sp.pose_relative(a, sp.pose_compose(a, b))
    np.testing.assert_allclose(rel.R, b.R, atol=1e-12)
    np.testing.assert_allclose(rel.p, b.p, atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(vec3, vec3, arrays(np.float64, 6, elements=st.floats(-2, 2)), arrays(np.float64, 6, elements=st.floats(-2, 2)))
def test_adjoints_preserve_power(w, p, xi, wr):
    a = sp.Pose(sp.so3_exp(w), jnp.asarray(p))
    xa = sp.twist_adjoint(a) @ xi
    wa = sp.wrench_adjoint(a) @ wr
    np.testing.assert_allclose(wa @ xa, wr @ xi, rtol=1e-10, atol=1e-10)


def test_wrench_transform_closed_form():
    # a force (0, 0, -1) at a child origin 0.1 m along x gives moment (0, 0.1, 0) at the parent origin
    a = sp.Pose(jnp.eye(3), jnp.array([0.1, 0.0, 0.0]))
    w = sp.transform_wrench(a, jnp.array([0, 0, -1.0, 0, 0, 0]))
    np.testing.assert_allclose(w, [0, 0, -1, 0, 0.1, 0], atol=1e-15)


@settings(max_examples=20, deadline=None)
@given(vec3)
def test_left_jacobian_matches_finite_differences(w):
    n = np.linalg.norm(w)
    if n > 2.5:
        w = w / n * 2.5
    w = jnp.asarray(w)
    Jl = sp.so3_left_jacobian(w)
    # exp(w + d) exp(w)^T ≈ exp(Jl d)  ->  d/d(d) log(exp(w+d) exp(w)^T) = Jl
    f = lambda d: sp.so3_log(sp.so3_exp(w + d) @ sp.so3_exp(w).T)
    J = jax.jacfwd(f)(jnp.zeros(3))
    np.testing.assert_allclose(J, Jl, atol=1e-8)
    np.testing.assert_allclose(sp.so3_left_jacobian_inv(w) @ Jl, np.eye(3), atol=1e-8)
    np.testing.assert_allclose(sp.so3_right_jacobian_inv(w) @ sp.so3_right_jacobian(w), np.eye(3), atol=1e-8)


def test_small_angle_gradients_finite():
    g = jax.grad(lambda w: jnp.sum(sp.so3_exp(w) ** 2) + jnp.sum(sp.so3_left_jacobian_inv(w)))(jnp.zeros(3))
    assert np.all(np.isfinite(g))


def test_deformation_round_trip_and_batch():
    key = jax.random.PRNGKey(0)
    X = jax.random.normal(key, (5, 6)) * jnp.array([0.01, 0.01, 0.01, 0.3, 0.3, 0.05])
    gC = sp.Pose(jnp.broadcast_to(sp.so3_exp(jnp.array([np.pi, 0, 0])), (5, 3, 3)), jnp.zeros((5, 3)) + 0.3)
    gCp = sp.pose_compose(gC, sp.deformation_pose(X))
    np.testing.assert_allclose(jax.jit(sp.deformation)(gC, gCp), X, atol=1e-12)


def test_retract_is_world_aligned():
    a = sp.Pose(jnp.eye(3), jnp.array([1.0, 0, 0]))
    b = sp.retract(a, jnp.array([0, 0, 0.5, 0, 0, np.pi / 2]))
    # the origin only translates; the rotation is applied in world axes
    np.testing.assert_allclose(b.p, [1, 0, 0.5])
    np.testing.assert_allclose(b.R, sp.so3_exp(jnp.array([0, 0, np.pi / 2])), atol=1e-15)


def _rotations_near_0_and_pi():
    """Rotation vectors at random axes: generic angles, tiny angles and angles near π."""
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(12, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = [0.0, 1e-12, 1e-7, 1e-5, 1e-3, 0.7, 2.0, np.pi - 1e-2, np.pi - 1e-5, np.pi - 1e-8]
    return np.concatenate([a * axes for a in angles] + [np.eye(3) * np.pi - 1e-9 * np.eye(3)])


def test_so3_log_matches_jaxlie_values_and_matrix_derivatives():
    # the closed form against jaxlie's SO3.from_matrix(R).log(): values everywhere, and the
    # derivative with respect to the raw 3x3 matrix (jacfwd) away from the cut at pi
    import jaxlie

    W = jnp.asarray(_rotations_near_0_and_pi())
    Rs = sp.so3_exp(W)
    ours = jax.jit(sp.so3_log)(Rs)
    ref = jax.vmap(lambda m: jaxlie.SO3.from_matrix(m).log())(Rs)
    np.testing.assert_allclose(ours, ref, atol=5e-15)
    np.testing.assert_allclose(ours, W, atol=1e-8)  # log(exp(w)) = w below pi
    assert np.all(np.linalg.norm(ours, axis=-1) <= np.pi + 1e-12)
    q_ref = jax.vmap(lambda m: jaxlie.SO3.from_matrix(m).wxyz)(Rs)
    q_ref = jnp.where(q_ref[:, :1] < 0, -q_ref, q_ref)
    np.testing.assert_allclose(jax.jit(sp.matrix_to_quat)(Rs), q_ref, atol=5e-16)
    J = jax.jit(jax.vmap(jax.jacfwd(sp.so3_log)))(Rs)
    J_ref = jax.vmap(jax.jacfwd(lambda m: jaxlie.SO3.from_matrix(m).log()))(Rs)
    assert np.all(np.isfinite(J))
    np.testing.assert_allclose(J, J_ref, rtol=1e-10, atol=1e-9)


def test_so3_log_at_pi_is_a_valid_log():
    # exactly pi about the axes and a generic axis: |log| = pi and exp(log R) = R
    u = np.array([1.0, 2.0, -2.0]) / 3.0
    for w in [np.array([np.pi, 0, 0]), np.array([0, np.pi, 0]), np.array([0, 0, np.pi]), np.pi * u]:
        R = sp.so3_exp(jnp.asarray(w))
        v = sp.so3_log(R)
        np.testing.assert_allclose(np.linalg.norm(v), np.pi, atol=1e-12)
        np.testing.assert_allclose(sp.so3_exp(v), R, atol=1e-12)


def test_so3_log_tangent_derivative_is_inverse_left_jacobian():
    # d/dd log(exp(d) exp(w)) at d = 0 is J_l(w)^-1: central differences and forward- and
    # reverse-mode AD, at tiny angles, generic ones and 1e-2 below pi
    f_all = jax.jit(jax.vmap(lambda w, d: sp.so3_log(sp.so3_exp(d) @ sp.so3_exp(w))))
    W = _rotations_near_0_and_pi()
    W = W[np.linalg.norm(W, axis=1) <= np.pi - 1e-2 + 1e-12]
    Jinv = np.asarray(sp.so3_left_jacobian_inv(jnp.asarray(W)))
    h = 1e-6
    fd = np.stack([(f_all(W, np.broadcast_to(h * e, W.shape)) - f_all(W, np.broadcast_to(-h * e, W.shape))) / (2 * h)
                   for e in np.eye(3)], -1)
    np.testing.assert_allclose(fd, Jinv, atol=2e-6 * np.abs(Jinv).max())
    f = lambda w, d: sp.so3_log(sp.so3_exp(d) @ sp.so3_exp(w))
    jf = jax.jit(jax.vmap(lambda w: jax.jacfwd(lambda d: f(w, d))(jnp.zeros(3))))(W)
    jr = jax.jit(jax.vmap(lambda w: jax.jacrev(lambda d: f(w, d))(jnp.zeros(3))))(W)
    np.testing.assert_allclose(jf, Jinv, atol=1e-8 * np.abs(Jinv).max())
    np.testing.assert_allclose(jr, Jinv, atol=1e-8 * np.abs(Jinv).max())


def test_so3_log_gradient_finite_at_identity():
    g = jax.grad(lambda R: jnp.sum(sp.so3_log(R) ** 2) + sp.so3_log(R)[0])(jnp.eye(3))
    assert np.all(np.isfinite(g))
    # at the identity d log / dR is the skew part: d(log R)_0 / dR = (E_21 - E_12) / 2
    np.testing.assert_allclose(g, np.array([[0, 0, 0], [0, 0, -0.5], [0, 0.5, 0]]), atol=1e-15)
