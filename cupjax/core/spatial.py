"""Rigid-body geometry: SO(3)/SE(3) maps, Jacobians, twist and wrench transforms.

Conventions used everywhere in cupjax (see ``docs/conventions.md``):

* SI units (m, rad, N, N·m).
* A pose is ``Pose(R, p)``: rotation matrix ``R`` (…, 3, 3) and translation
  ``p`` (…, 3) of a frame B expressed in a parent frame A, i.e. ``x_A = R x_B + p``.
* Quaternions are w-first ``(w, x, y, z)`` like MuJoCo.
* Twists and wrenches are ordered (linear, angular): ``ξ = (v, ω)``, ``w = (f, τ)``.
* Generalized velocities of free bodies are *world-aligned* twists about the
  body origin: ``v`` is the velocity of the body origin and ``ω`` the angular
  velocity, both in world axes; the update over one step is
  ``p ← p + v``, ``R ← exp(ω) R`` (:func:`retract`).
* A cup deformation is ``X = (p, θ)`` with ``(R, p)`` the pose of the contact
  frame C' in the undeformed cup frame C and ``θ = log(R)`` its rotation vector
  (:func:`deformation`).

Everything is pure JAX, batched over leading axes, and differentiable (the
small-angle branches use Taylor series so gradients stay finite at zero).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

__all__ = [
    "Pose",
    "hat",
    "vee",
    "so3_exp",
    "so3_log",
    "so3_left_jacobian",
    "so3_left_jacobian_inv",
    "so3_right_jacobian",
    "so3_right_jacobian_inv",
    "quat_to_matrix",
    "matrix_to_quat",
    "pose_identity",
    "pose_compose",
    "pose_inverse",
    "pose_relative",
    "pose_apply",
    "pose_from_quat",
    "pose_to_quat",
    "twist_adjoint",
    "wrench_adjoint",
    "transform_wrench",
    "retract",
    "deformation",
    "deformation_pose",
    "deformation_conjugate_map",
    "mm",
    "mv",
    "cross",
]

_EPS = 1e-12


class Pose(NamedTuple):
    """Pose of a frame B in a parent frame A: ``x_A = R @ x_B + p`` (m)."""

    R: jnp.ndarray  # (..., 3, 3)
    p: jnp.ndarray  # (..., 3)


def mm(A: jnp.ndarray, B: jnp.ndarray) -> jnp.ndarray:
    """Small matrix product ``A @ B`` ((…, n, k) @ (…, k, m), batch axes broadcast) as the
    sum of k broadcast outer products ``A[…, :, i] B[…, i, :]``.

    Elementwise only, so XLA fuses it into the kernel of its consumer; a ``dot`` is a
    kernel of its own on CPU (≈ 0.5 µs whatever its size), and the control step is
    bound by its number of kernels (``docs/performance.md``).  Meant for k ≲ 12; the
    sum runs in index order (no FMA reassociation guarantees either way)."""
    A, B = jnp.asarray(A), jnp.asarray(B)
    out = A[..., :, 0:1] * B[..., 0:1, :]
    for i in range(1, A.shape[-1]):
        out = out + A[..., :, i:i + 1] * B[..., i:i + 1, :]
    return out


def mv(A: jnp.ndarray, x: jnp.ndarray) -> jnp.ndarray:
    """Small matrix–vector product ``A @ x`` ((…, n, k) @ (…, k) → (…, n), batch axes
    broadcast) as a sum of k scaled columns: elementwise, fused like :func:`mm`."""
    A, x = jnp.asarray(A), jnp.asarray(x)
    out = A[..., :, 0] * x[..., None, 0]
    for i in range(1, A.shape[-1]):
        out = out + A[..., :, i] * x[..., None, i]
    return out


def cross(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """``a × b`` (…, 3) as ``[a]× b`` in broadcast products (:func:`hat`, :func:`mv`): no
    stack/concatenate (``jnp.cross``), so it fuses into its consumers."""
    return mv(hat(a), b)


def hat(w: jnp.ndarray) -> jnp.ndarray:
    """Skew matrix ``[w]×`` (…, 3, 3) with ``hat(a) @ b == cross(a, b)``."""
    w = jnp.asarray(w)
    # Σ_k w_k E_k with the constant generators E_k (no stack/concatenate: broadcast
    # products only, which XLA fuses into any consumer, also one that reuses entries)
    E = _HAT_GEN.astype(w.dtype) if jnp.issubdtype(w.dtype, jnp.floating) else _HAT_GEN
    return w[..., 0, None, None] * E[0] + w[..., 1, None, None] * E[1] + w[..., 2, None, None] * E[2]


_HAT_GEN = np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],
                      [[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]],
                      [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])


def _root(x, ref):
    """``x`` unchanged (``x / (1 + 0·ref)``, exact for finite ``ref``), ending in a division.

    XLA does not fuse an expensive elementwise op (division, sqrt, sin, atan2, …) into a
    consumer that reads its entries more than once (a matrix product, a skew matrix);
    the costly parts of a map then become one kernel each.  With an expensive op at the
    root, the whole map fuses into that op's kernel, materialised once, and only cheap
    consumers fuse below it.  ``ref``: a finite array of ``x``'s shape (a zero times it
    keeps the simplifier from folding the division)."""
    return x / (1.0 + 0.0 * ref)


def vee(S: jnp.ndarray) -> jnp.ndarray:
    """Inverse of :func:`hat` (uses the skew part of ``S``)."""
    return 0.5 * jnp.stack(
        [S[..., 2, 1] - S[..., 1, 2], S[..., 0, 2] - S[..., 2, 0], S[..., 1, 0] - S[..., 0, 1]], -1
    )


def _theta2(w):  # |w|² without a reduction (a 3-term sum fuses into its consumer)
    return w[..., 0] * w[..., 0] + w[..., 1] * w[..., 1] + w[..., 2] * w[..., 2]


def _coeffs_of(t2):
    """(a, b, c) with a = sin θ/θ, b = (1−cos θ)/θ², c = (θ − sin θ)/θ³ of θ², Taylor-safe."""
    small = t2 < 1e-8
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    a = jnp.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - jnp.cos(t)) / t2s)
    c = jnp.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (t - jnp.sin(t)) / (t2s * t))
    return a, b, c


def _poly3(w, coeff):
    """``I + α W + β W²`` with ``W = [w]×`` and ``(α, β) = coeff(θ²)``, entry by entry.

    ``W² = w wᵀ − θ² I`` in closed form (no matrix product), and θ² and the
    coefficients are evaluated per entry of the 3×3 result: ``θ²`` is the scalar plus
    ``0·w wᵀ`` (a data-dependent zero), which keeps XLA's simplifier from hoisting the
    costly ``sqrt``/``sin``/``cos``/divisions back onto the scalar (a scalar result read
    by nine entries is not fused): the whole map is one kernel.
    """
    w = jnp.asarray(w)
    ww = w[..., :, None] * w[..., None, :]
    t2 = _theta2(w)[..., None, None] + 0.0 * ww
    alpha, beta = coeff(t2)
    eye = jnp.eye(3, dtype=ww.dtype)
    return _root(eye + alpha * hat(w) + beta * (ww - t2 * eye), t2)


def so3_exp(w: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrix of the rotation vector ``w`` (rad), Rodrigues' formula
    ``I + (sin θ/θ) W + ((1 − cos θ)/θ²) W²``."""
    return _poly3(w, lambda t2: _coeffs_of(t2)[:2])


def _quat_candidate(R: jnp.ndarray):
    """Unnormalised quaternion ``Q = 2√t (w, x, y, z)`` of ``R`` and its ``t ≥ 1``.

    Mike Day's "Converting a rotation matrix to a quaternion" (the construction jaxlie's
    ``SO3.from_matrix`` uses): of the four candidates ``Q = 4 q_i q`` (entries are sums
    and differences of ``R``'s entries) with ``t = 4 q_i²`` a signed sum of the diagonal,
    the one with the largest ``|q_i|`` is chosen from the signs of the diagonal, so
    ``t ≥ 1`` and ``q = Q / (2√t)`` is accurate everywhere, also at θ = π (``w = 0``).
    Returns ``((Q_w, Q_x, Q_y, Q_z), t)``, arrays of the batch shape; cheap ops only
    (adds and selects), which XLA recomputes inside each consumer kernel.
    """
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    s10, d10 = m10 + m01, m10 - m01
    s02, d02 = m02 + m20, m02 - m20
    s21, d21 = m21 + m12, m21 - m12
    tx = 1.0 + m00 - m11 - m22
    ty = 1.0 - m00 + m11 - m22
    tz = 1.0 - m00 - m11 + m22
    tw = 1.0 + m00 + m11 + m22
    c0 = m22 < 0
    c1 = m00 > m11
    c2 = m00 < -m11

    def pick(x, y, z, w):  # the candidate of the largest |x|, |y|, |z| or |w|
        return jnp.where(c0, jnp.where(c1, x, y), jnp.where(c2, z, w))

    Q = (pick(d21, d02, d10, tw), pick(tx, s10, s02, d21), pick(s10, ty, s21, d02), pick(s02, s21, tz, d10))
    return Q, pick(tx, ty, tz, tw)


def so3_log(R: jnp.ndarray) -> jnp.ndarray:
    """Rotation vector (rad, norm ≤ π) of a rotation matrix; robust near 0 and π.

    From the quaternion ``Q = (Q_w, Q_v)`` of :func:`_quat_candidate` (any positive
    multiple of the unit quaternion), sign-flipped so that ``Q_w ≥ 0``:
    ``θ = 2 atan2(|Q_v|, Q_w)`` and ``log R = (θ / |Q_v|) Q_v`` — both invariant to the
    scale of ``Q``, so no normalisation is needed.  For ``|Q_v|² < 10⁻¹⁰ Q_w²`` the
    Taylor form ``θ / |Q_v| = 2/Q_w − (2/3)|Q_v|²/Q_w³`` (error O(θ⁴)) keeps values and
    derivatives finite at the identity; near π, ``Q_w → 0`` and ``atan2`` is well
    conditioned.  The same function of the 3×3 entries as jaxlie's
    ``SO3.from_matrix(R).log()`` (same quaternion, whose log is scale invariant), hence
    the same values and derivatives, but elementwise only: the costly operations
    (``sqrt``, ``atan2``, divisions) run per output component, after the broadcast, so
    XLA fuses the whole map into one kernel (jaxlie's route: ≈ 15 kernels per call).
    """
    R = jnp.asarray(R)
    (qw, qx, qy, qz), _ = _quat_candidate(R)
    flip = qw < 0
    qw, qx, qy, qz = (jnp.where(flip, -c, c) for c in (qw, qx, qy, qz))
    v = jnp.stack([qx, qy, qz], -1)
    # per-component copies of |Q_v|² and Q_w; "+ 0·v" keeps XLA from hoisting the costly
    # ops below back onto the scalars (its simplifier sinks broadcasts of a scalar past
    # elementwise ops, and a scalar sqrt / atan2 read by three components is not fused)
    zero = 0.0 * R[..., 0, :]
    n2 = (qx * qx + qy * qy + qz * qz)[..., None] + zero
    qw = qw[..., None] + zero
    small = n2 < 1e-10 * qw * qw
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    w_safe = jnp.where(small, qw, 1.0)
    factor = jnp.where(small, 2.0 / w_safe - (2.0 / 3.0) * n2 / (w_safe * w_safe * w_safe),
                       2.0 * jnp.arctan2(n, qw) / n)
    return _root(factor * v, n2)


def so3_left_jacobian(w: jnp.ndarray) -> jnp.ndarray:
    """Left Jacobian ``J_l(w)``: ``exp(w + δ) ≈ exp(J_l δ) exp(w)``;
    ``J_l = I + ((1 − cos θ)/θ²) W + ((θ − sin θ)/θ³) W²``."""
    return _poly3(w, lambda t2: _coeffs_of(t2)[1:])


def _jl_inv_coeffs(t2):
    # coefficient of W²: 1/θ² − (1 + cos θ) / (2 θ sin θ)
    small = t2 < 1e-6
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    d_big = 1.0 / t2s - (1.0 + jnp.cos(t)) / (2.0 * t * jnp.sin(t))
    d = jnp.where(small, 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0, d_big)
    return -0.5 + 0.0 * t2, d


def so3_left_jacobian_inv(w: jnp.ndarray) -> jnp.ndarray:
    """Inverse left Jacobian: ``δ = J_l(w)^{-1} ω`` for ``exp(ω) exp(w) = exp(w + δ)``;
    ``J_l⁻¹ = I − W/2 + (1/θ² − (1 + cos θ)/(2θ sin θ)) W²``."""
    return _poly3(w, _jl_inv_coeffs)


def so3_right_jacobian(w: jnp.ndarray) -> jnp.ndarray:
    """Right Jacobian ``J_r(w) = J_l(−w)``: ``exp(w + δ) ≈ exp(w) exp(J_r δ)``."""
    return so3_left_jacobian(-jnp.asarray(w))


def so3_right_jacobian_inv(w: jnp.ndarray) -> jnp.ndarray:
    """Inverse right Jacobian ``J_r(w)^{-1} = J_l(−w)^{-1}``."""
    return so3_left_jacobian_inv(-jnp.asarray(w))


def quat_to_matrix(q: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrix of a w-first quaternion ``(w, x, y, z)`` (normalized first)."""
    q = jnp.asarray(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # the unit quaternion's matrix with q/|q|: every entry's products carry 1/|q|², so
    # s = 2/|q|² scales them (no reduction, no sqrt; per entry, so XLA keeps one kernel)
    M = jnp.stack(
        [
            jnp.stack([-(y * y + z * z), x * y - w * z, x * z + w * y], -1),
            jnp.stack([x * y + w * z, -(x * x + z * z), y * z - w * x], -1),
            jnp.stack([x * z - w * y, y * z + w * x, -(x * x + y * y)], -1),
        ],
        -2,
    )
    s = 2.0 / ((w * w + x * x + y * y + z * z)[..., None, None] + 0.0 * M)
    return jnp.eye(3, dtype=M.dtype) + s * M


def matrix_to_quat(R: jnp.ndarray) -> jnp.ndarray:
    """w-first unit quaternion of a rotation matrix, with ``w ≥ 0`` (:func:`_quat_candidate`)."""
    (qw, qx, qy, qz), t = _quat_candidate(jnp.asarray(R))
    Q = jnp.stack([qw, qx, qy, qz], -1)
    half = jnp.where(qw < 0, -0.5, 0.5)[..., None]
    # ends in the division, √t per entry: the whole map is one kernel
    return half * Q / jnp.sqrt(t[..., None] + 0.0 * Q)


def pose_identity(dtype: Any=jnp.float64) -> Pose:
    """The identity pose."""
    return Pose(jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype=dtype))


def pose_compose(a: Pose, b: Pose) -> Pose:
    """``a ∘ b``: pose of frame C in A given ``a`` = B in A and ``b`` = C in B."""
    return Pose(mm(a.R, b.R), mv(a.R, b.p) + a.p)


def pose_inverse(a: Pose) -> Pose:
    """Inverse pose: A in B given B in A."""
    Rt = jnp.swapaxes(a.R, -1, -2)
    return Pose(Rt, -mv(Rt, a.p))


def pose_relative(a: Pose, b: Pose) -> Pose:
    """``a⁻¹ ∘ b``: pose of frame b expressed in frame a (both given in one parent)."""
    return pose_compose(pose_inverse(a), b)


def pose_apply(a: Pose, x: jnp.ndarray) -> jnp.ndarray:
    """Map points ``x`` (…, 3) from the child frame to the parent frame."""
    return mv(a.R, x) + a.p


def pose_from_quat(p: jnp.ndarray, q_wxyz: jnp.ndarray) -> Pose:
    """Pose from a position (m) and a w-first quaternion."""
    return Pose(quat_to_matrix(q_wxyz), jnp.asarray(p))


def pose_to_quat(a: Pose) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(position (m), w-first quaternion) of a pose."""
    return a.p, matrix_to_quat(a.R)


def twist_adjoint(a: Pose) -> jnp.ndarray:
    """6×6 adjoint mapping a body twist ``(v, ω)`` of frame B to frame A.

    ``ξ_A = Ad(a) ξ_B`` with ``Ad = [[R, [p]× R], [0, R]]``.
    """
    R, p = a.R, a.p
    Z = jnp.zeros_like(R)
    top = jnp.concatenate([R, mm(hat(p), R)], -1)
    bot = jnp.concatenate([Z, R], -1)
    return jnp.concatenate([top, bot], -2)


def wrench_adjoint(a: Pose) -> jnp.ndarray:
    """6×6 map of a wrench ``(f, τ)`` at B's origin in B axes to A's origin in A axes.

    ``w_A = Ad(a)^{-T} w_B = [[R, 0], [[p]× R, R]] w_B``; it preserves power with
    :func:`twist_adjoint`: ``w_Aᵀ ξ_A = w_Bᵀ ξ_B``.
    """
    R, p = a.R, a.p
    Z = jnp.zeros_like(R)
    top = jnp.concatenate([R, Z], -1)
    bot = jnp.concatenate([mm(hat(p), R), R], -1)
    return jnp.concatenate([top, bot], -2)


def transform_wrench(a: Pose, w: jnp.ndarray) -> jnp.ndarray:
    """Apply :func:`wrench_adjoint` to a wrench ``w`` (…, 6)."""
    return mv(wrench_adjoint(a), w)


def retract(a: Pose, xi: jnp.ndarray) -> Pose:
    """Advance a pose by a world-aligned twist ``ξ = (v, ω)`` over one step.

    ``p ← p + v`` and ``R ← exp(ω) R``: ``v`` is the displacement of the frame
    origin (m) and ``ω`` the rotation vector (rad), both in parent axes.
    """
    xi = jnp.asarray(xi)
    return Pose(mm(so3_exp(xi[..., 3:]), a.R), a.p + xi[..., :3])


def deformation(g_cup: Pose, g_contact: Pose) -> jnp.ndarray:
    """Cup deformation ``X = (p, θ)`` (m, rad) of contact frame C' in cup frame C.

    ``(R, p) = g_cup⁻¹ g_contact``; ``θ = log(R)``.  Both poses in one parent frame.
    """
    rel = pose_relative(g_cup, g_contact)
    return jnp.concatenate([rel.p, so3_log(rel.R)], -1)


def deformation_pose(X: jnp.ndarray) -> Pose:
    """Inverse of :func:`deformation`: the pose of C' in C for ``X = (p, θ)``."""
    X = jnp.asarray(X)
    return Pose(so3_exp(X[..., 3:]), X[..., :3])


def deformation_conjugate_map(X: jnp.ndarray) -> jnp.ndarray:
    """Γ(X) (…, 6, 6) mapping a wrench W at C's origin (C axes) to the force conjugate to X.

    For a strain energy E(X) with ``X = (p, θ)`` (:func:`deformation`), the wrench the
    object exerts on the cup tip at C's origin, ``W = (f, τ)``, and ``∂E/∂X`` are related by
    ``∂E/∂X = Γ(X) W = (f, J_l(θ)ᵀ (τ − p × f))`` (the moment moved to C' and the SO(3)
    Jacobian of the rotation vector).  ``∂(Γ W)/∂X`` is the symmetric Hessian of E.
    """
    X = jnp.asarray(X)
    p, th = X[..., :3], X[..., 3:]
    JlT = jnp.swapaxes(so3_left_jacobian(th), -1, -2)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=X.dtype), JlT.shape)
    Z = jnp.zeros_like(JlT)
    top = jnp.concatenate([eye, Z], -1)
    bot = jnp.concatenate([-mm(JlT, hat(p)), JlT], -1)
    return jnp.concatenate([top, bot], -2)
