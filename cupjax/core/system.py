"""Kinematics and statics of the cup–object–environment system (pure JAX).

State ``x = (g_o, g_h)``: object pose and hand (flange) pose in the world.
Generalized velocity ``v = (v_o, v_h)`` ∈ R¹²: world-aligned twists about each
body's origin per step (``spatial.retract``).  Frames, signs and derivations:
``docs/conventions.md`` and ``docs/estimation_control.md``.

Main maps (all at a given state):

* ``deformation_jacobian``  J_X (6, 12) = ∂X(retract(x, v))/∂v at v = 0.
* ``env_jacobian``          J_env (3 nc, 6): contact-point displacements in the
  contact frames, ``J_env v_o``.
* ``gravity_gradient``      ∂(m g h)/∂v (12,) (zero hand part).
* ``object_wrench_map``     T_o (6, 3 nc + 6) and ``gravity_wrench`` G_o (6,): the
  total wrench on the object, **world axes, moments about the object origin**,
  is ``T_o λ + G_o`` with ``λ = (f_1 … f_nc in contact frames, λ_c)``.
* ``cup_wrench_map``        T_c(X) (6, 6): ``λ_c = T_c W = −Ad⁻ᵀ(g_C'C) W``, the cup's
  wrench on the object at C' in C' axes from the measured W (on the cup, at C, C axes).
* ``conjugate_force_map``   Γ(X) (6, 6): ``∂E/∂X = Γ W = (f, J_l(θ)ᵀ(τ − p × f))``.
* ``contact_wrench_stiffness`` ∂λ_c/∂X (6, 6) = ``−Ad⁻ᵀ K − ∂(Ad⁻ᵀ W)/∂X``.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from cupjax.core import contacts as _contacts
from cupjax.core import spatial as sp
from cupjax.core.spatial import Pose
from cupjax.core.task import Task

__all__ = [
    "GRAVITY",
    "cup_frame",
    "contact_frame",
    "deformation",
    "deformation_jacobian",
    "env_points_world",
    "env_frames",
    "env_jacobian",
    "com_height",
    "gravity_gradient",
    "object_wrench_map",
    "gravity_wrench",
    "cup_wrench_map",
    "conjugate_force_map",
    "contact_wrench_stiffness",
    "flange_to_cup_wrench",
    "pivot_axis",
    "tilt_angle",
    "LinearCup",
]

GRAVITY = 9.81


def _hc(task: Task) -> Pose:
    z = jnp.zeros(())
    return Pose(jnp.eye(3), jnp.stack([z, z, jnp.asarray(task.gripper_length, float)]))


def cup_frame(task: Task, g_h: Pose) -> Pose:
    """Undeformed cup frame C = g_h · (I, (0, 0, L)) in the world."""
    return sp.pose_compose(g_h, _hc(task))


def contact_frame(task: Task, g_o: Pose) -> Pose:
    """Contact frame C' = g_o · g_oc in the world."""
    return sp.pose_compose(g_o, task.g_oc)


def deformation(task: Task, g_o: Pose, g_h: Pose) -> jnp.ndarray:
    """Cup deformation X = (p (m), θ (rad)) of C' in C."""
    return sp.deformation(cup_frame(task, g_h), contact_frame(task, g_o))


def deformation_jacobian(task: Task, g_o: Pose, g_h: Pose) -> jnp.ndarray:
    """J_X (6, 12): ∂X/∂v for v = (v_o, v_h) world-aligned twists (m, rad per step)."""

    def f(v):
        return deformation(task, sp.retract(g_o, v[:6]), sp.retract(g_h, v[6:]))

    return jax.jacfwd(f)(jnp.zeros(12, dtype=g_o.p.dtype))


def env_points_world(task: Task, g_o: Pose) -> jnp.ndarray:
    """Environment contact points (nc, 3) on the object, world frame (m)."""
    return sp.pose_apply(g_o, task.env_points)


def env_frames(task: Task) -> jnp.ndarray:
    """Contact frames (nc, 3, 3), columns (t1, t2, n), world axes."""
    return _contacts.contact_frame(task.env_normals)


def env_jacobian(task: Task, g_o: Pose) -> jnp.ndarray:
    """J_env (3 nc, 6): displacement of each contact point, in its contact frame
    (t1, t2, n per contact, stacked), per object twist v_o."""
    r = env_points_world(task, g_o) - g_o.p
    Jp = _contacts.point_velocity_jacobian(r)  # (nc, 3, 6)
    Rc = env_frames(task)
    return sp.mm(jnp.swapaxes(Rc, -1, -2), Jp).reshape((-1, 6))


def com_height(task: Task, g_o: Pose) -> jnp.ndarray:
    """Height (m) of the object's centre of mass."""
    return sp.pose_apply(g_o, task.com)[2]


def gravity_gradient(task: Task, g_o: Pose) -> jnp.ndarray:
    """∂(m g h)/∂v (12,) (J per unit of v; hand part zero)."""
    gh = jax.jacfwd(lambda v: com_height(task, sp.retract(g_o, v)))(jnp.zeros(6, dtype=g_o.p.dtype))
    return jnp.concatenate([task.mass * GRAVITY * gh, jnp.zeros(6, gh.dtype)])


def object_wrench_map(task: Task, g_o: Pose) -> jnp.ndarray:
    """T_o (6, 3 nc + 6): λ ↦ wrench on the object, world axes, moment about the object origin.

    λ = (f_1, …, f_nc, λ_c): f_i in contact frame i (N), λ_c = the cup's wrench on the
    object at C' in C' axes (N, N·m)."""
    r = env_points_world(task, g_o) - g_o.p
    Rc = env_frames(task)
    cols = [jnp.concatenate([Rc[i], sp.mm(sp.hat(r[i]), Rc[i])], 0) for i in range(task.n_contacts)]
    gc = contact_frame(task, g_o)
    cols.append(sp.wrench_adjoint(Pose(gc.R, gc.p - g_o.p)))
    return jnp.concatenate(cols, 1)


def gravity_wrench(task: Task, g_o: Pose) -> jnp.ndarray:
    """G_o (6,): gravity on the object, world axes, moment about the object origin."""
    f = jnp.array([0.0, 0.0, -1.0]) * task.mass * GRAVITY
    c = sp.mv(g_o.R, task.com)
    return jnp.concatenate([f, sp.cross(c, f)])


def _ad_cc(X: jnp.ndarray) -> jnp.ndarray:
    """Ad⁻ᵀ(g_C'C): wrench at C in C axes → at C' in C' axes."""
    return sp.wrench_adjoint(sp.pose_inverse(sp.deformation_pose(X)))


def cup_wrench_map(X: jnp.ndarray) -> jnp.ndarray:
    """T_c (6, 6): λ_c = T_c W = −Ad⁻ᵀ(g_C'C) W (action–reaction, carried to C')."""
    return -_ad_cc(X)


def conjugate_force_map(X: jnp.ndarray) -> jnp.ndarray:
    """Γ(X) (6, 6): the conjugate force ∂E/∂X = Γ W = (f, J_l(θ)ᵀ (τ − p × f))."""
    return sp.deformation_conjugate_map(X)


def contact_wrench_stiffness(X: jnp.ndarray, W: jnp.ndarray, K: jnp.ndarray) -> jnp.ndarray:
    """∂λ_c/∂X (6, 6) with W(X) ≈ W + K ΔX: ``−Ad⁻ᵀ K − ∂(Ad⁻ᵀ(X) W)/∂X``."""
    geo = jax.jacfwd(lambda x: _ad_cc(x) @ W)(X)
    return -_ad_cc(X) @ K - geo


def flange_to_cup_wrench(task: Task, w_flange: jnp.ndarray) -> jnp.ndarray:
    """W (…, 6) at C in C axes from the wrist reading (cup on flange, at the flange, flange axes)."""
    return sp.transform_wrench(sp.pose_inverse(_hc(task)), w_flange)


def cup_to_flange_wrench(task: Task, W: jnp.ndarray) -> jnp.ndarray:
    """Inverse of :func:`flange_to_cup_wrench` (what an ideal wrist sensor reads)."""
    return sp.transform_wrench(_hc(task), W)


def pivot_axis(task: Task) -> jnp.ndarray:
    """Unit axis (3,) of the pivot edge, object frame: from contact 2 to contact 1."""
    a = task.env_points[0] - task.env_points[1]
    return a / jnp.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2] + 0.0 * a)  # per entry: one kernel


def tilt_angle(task: Task, g_o: Pose, R0: jnp.ndarray | None = None) -> jnp.ndarray:
    """Rotation (rad) of the object from orientation R0 (default identity) about the
    pivot axis (``pivot_axis`` carried to the world by R0)."""
    R0 = jnp.eye(3) if R0 is None else R0
    w = sp.so3_log(sp.mm(g_o.R, R0.T))
    a = sp.mv(R0, pivot_axis(task))
    return w[..., 0] * a[0] + w[..., 1] * a[1] + w[..., 2] * a[2]


@dataclass(frozen=True)
class LinearCup:
    """A synthetic linear cup with the ``LocalLinearCup.local_fit`` interface.

    ``W = W0 + K X``: K (6, 6) SPD (N/m, N, N·m/rad), W0 (6,) the wrench at zero
    deformation (the vacuum pull appears as W0_z = +V).  ``local_fit(W)`` returns
    ``(K, K⁻¹ (W − W0))``.
    """

    K: jnp.ndarray
    W0: jnp.ndarray

    @staticmethod
    def default(k_f: ArrayLike=(1000.0, 1000.0, 1000.0), k_t: ArrayLike=(0.1, 0.1, 10.0), vacuum_force: float = 12.0) -> LinearCup:
        """diag(1000, 1000, 1000 N/m, 0.1, 0.1 N·m/rad, 10 N·m/rad torsion); at rest X_z = −V/k_z."""
        K = jnp.diag(jnp.asarray(tuple(k_f) + tuple(k_t), float))
        return LinearCup(K, jnp.array([0.0, 0.0, vacuum_force, 0.0, 0.0, 0.0]))

    def wrench(self, X: jnp.ndarray) -> jnp.ndarray:
        return self.W0 + jnp.einsum("ij,...j->...i", self.K, X)

    def local_fit(self, W: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        W = jnp.asarray(W)
        X = jnp.linalg.solve(self.K, (W - self.W0)[..., None])[..., 0]
        return jnp.broadcast_to(self.K, W.shape[:-1] + (6, 6)), X


jax.tree_util.register_dataclass(LinearCup, data_fields=["K", "W0"], meta_fields=[])
