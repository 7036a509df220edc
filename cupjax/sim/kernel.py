"""The per-physics-step computations shared by both engines (pure JAX, one definition).

Each physics step, before the engine integrates:

1. :func:`hand_step` moves the actual flange pose toward the streamed target through
   a first-order lag (time constant τ) with speed and rotation-rate limits — the
   ABB-style position-controlled robot (the engine's mocap body is set to it).
2. :func:`coupling` evaluates the ground-truth cup (``cup_truth``) between the hand's
   cup frame C and the block's contact frame C', adds viscous damping on their relative
   velocity, checks the true ring seal (``cupjax.core.seal``) and latches a break, and returns
   the wrench to apply to the block (world axes, about its centre of mass — MuJoCo's
   ``xfrc_applied``) and the wrench the cup exerts on the flange (flange axes, at the
   flange origin — the wrist sensor's quantity before noise).

The C-engine plant calls the jitted :func:`substep` once per ``mj_step``; the MJX plant
calls the same function inside ``lax.scan``.  SI units throughout.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cupjax.core import seal as seal_mod
from cupjax.core import spatial
from cupjax.core.seal import RingSeal
from cupjax.sim.cup_truth import CupTruthParams, damping_wrench_world, object_wrench

__all__ = ["KernelParams", "kernel_params", "hand_step", "coupling", "substep", "Coupling"]


@dataclass(frozen=True)
class KernelParams:
    """Arrays the per-step kernel needs (all traced: vmap/grad over any of them).

    cup, seal: the true cup law and seal; R_oc, p_oc: true C' in the block body frame;
    L: gripper length (m); dt: physics step (s); tau (s), vmax (m/s), wmax (rad/s): hand lag.
    """

    cup: CupTruthParams
    seal: RingSeal
    R_oc: jnp.ndarray
    p_oc: jnp.ndarray
    L: jnp.ndarray
    dt: jnp.ndarray
    tau: jnp.ndarray
    vmax: jnp.ndarray
    wmax: jnp.ndarray


jax.tree_util.register_dataclass(
    KernelParams, data_fields=["cup", "seal", "R_oc", "p_oc", "L", "dt", "tau", "vmax", "wmax"], meta_fields=[]
)


def kernel_params(sc) -> KernelParams:
    """KernelParams of a :class:`~cupjax.sim.scene.Scenario` (its true values)."""
    R_oc, p_oc = sc.true_contact_in_object()
    cup = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), sc.true_cup())
    sl = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), sc.seal)
    f = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    return KernelParams(cup, sl, f(R_oc), f(p_oc), f(sc.gripper_length), f(sc.physics_dt), f(sc.hand_tau),
                        f(sc.hand_max_speed), f(sc.hand_max_rate))


def _clip_norm(x, m):
    n = jnp.sqrt(jnp.sum(x * x) + 1e-30)
    return x * jnp.minimum(1.0, m / n)


def hand_step(kp: KernelParams, p, R, p_t, R_t):
    """One physics step of the hand: first-order lag toward (p_t, R_t), rate limited.

    Returns ``(p', R', v, ω)``: new flange pose and its world velocity (m/s, rad/s).
    """
    a = jnp.minimum(kp.dt / kp.tau, 1.0)
    dp = _clip_norm(a * (p_t - p), kp.vmax * kp.dt)
    dw = _clip_norm(a * spatial.so3_log(R_t @ R.T), kp.wmax * kp.dt)
    return p + dp, spatial.so3_exp(dw) @ R, dp / kp.dt, dw / kp.dt


class Coupling(NamedTuple):
    """Per-step outputs of :func:`coupling` (SI)."""

    X: jnp.ndarray  # (6,) true deformation of C' in C
    lam: jnp.ndarray  # (6,) total cup wrench on the object at C', C' axes (elastic + damping)
    margin: jnp.ndarray  # () true ring-seal margin (N) of lam
    sealed: jnp.ndarray  # () 1.0 while sealed (latched 0 after a break)
    xfrc: jnp.ndarray  # (6,) force, torque (world) on the block about its COM
    flange: jnp.ndarray  # (6,) wrench the cup exerts on the flange, flange axes, at the flange


def coupling(kp: KernelParams, p_h, R_h, v_h, w_h, p_o, R_o, v_o, w_o, sealed) -> Coupling:
    """Cup element between hand (flange pose p_h, R_h; world velocity v_h, w_h) and the
    block (pose p_o, R_o; velocity of its origin v_o and angular velocity w_o, world)."""
    R_c1 = R_o @ kp.R_oc
    p_c1 = R_o @ kp.p_oc + p_o
    R_c = R_h
    p_c = p_h + R_h @ jnp.array([0.0, 0.0, 1.0]) * kp.L
    rel = spatial.pose_relative(spatial.Pose(R_c, p_c), spatial.Pose(R_c1, p_c1))
    X = jnp.concatenate([rel.p, spatial.so3_log(rel.R)])
    lam_el = object_wrench(kp.cup, X, sealed)
    # relative velocity at the material points that coincide at C' (world axes)
    dv = (v_o + jnp.cross(w_o, p_c1 - p_o)) - (v_h + jnp.cross(w_h, p_c1 - p_h))
    dwv = w_o - w_h
    damp_w = damping_wrench_world(kp.cup, dv, dwv)  # world axes, about C'
    f_w = R_c1 @ lam_el[:3] + damp_w[:3]
    t_w = R_c1 @ lam_el[3:] + damp_w[3:]  # about C'
    lam = jnp.concatenate([R_c1.T @ f_w, R_c1.T @ t_w])
    m = seal_mod.margin(kp.seal, lam)
    sealed_new = sealed * (m >= 0.0).astype(lam.dtype)
    xfrc = jnp.concatenate([f_w, t_w + jnp.cross(p_c1 - p_o, f_w)])
    # the hand receives (−f, −τ) at C'; carry to the flange origin, flange axes
    t_h = -t_w + jnp.cross(p_c1 - p_h, -f_w)
    flange = jnp.concatenate([R_h.T @ (-f_w), R_h.T @ t_h])
    return Coupling(X, lam, m, sealed_new, xfrc, flange)


def substep(kp: KernelParams, p_h, R_h, p_t, R_t, qpos, qvel, sealed):
    """Everything before one engine step, from the block's free-joint state.

    qpos (7,): block position + w-first quaternion; qvel (6,): MuJoCo free-joint velocity
    (linear world velocity of the body origin, angular velocity in the body frame).
    Returns ``(p_h', R_h', mocap_quat', Coupling)``; the coupling is evaluated at the new
    hand pose, with the seal flag to carry to the next step in ``Coupling.sealed``.
    """
    p_h2, R_h2, v_h, w_h = hand_step(kp, p_h, R_h, p_t, R_t)
    R_o = spatial.quat_to_matrix(qpos[3:])
    w_o = R_o @ qvel[3:]
    c = coupling(kp, p_h2, R_h2, v_h, w_h, qpos[:3], R_o, qvel[:3], w_o, sealed)
    return p_h2, R_h2, spatial.matrix_to_quat(R_h2), c


def tilt_angle(R_o) -> jnp.ndarray:
    """Tilt (rad) of the block about world +y: ``atan2(R[0,2], R[2,2])`` (positive over the +x edge)."""
    return jnp.arctan2(R_o[..., 0, 2], R_o[..., 2, 2])


def np64(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)
