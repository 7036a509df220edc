"""Point contacts between the object and the environment: frames, friction, velocities.

A contact frame has columns ``(t1, t2, n)`` in world axes: ``n`` is the
environment's surface normal pointing into the object, ``t1, t2`` span the
tangent plane.  The contact force on the object, in that frame, is
``f = (f_t1, f_t2, f_n)`` (N); it is a world force ``R_c f``.

* Friction (paper eq. 9): the octagonal cone ``μ f_n ≥ d_kᵀ (f_t1, f_t2)``,
  ``d_k = (sin kπ/4, cos kπ/4)``, k = 1..8: 8 rows ``a_k f ≤ 0``.  The octagon is
  inscribed in the circle: it is conservative (cos 22.5° ≈ 0.924 of the disc).
* Minimum normal force (eq. 10): ``f_n ≥ thr``.
* STICKING: the contact point's velocity is zero (3 rows, contact axes).
* SLIDING along the unit tangent direction ``s`` (contact frame): zero normal
  velocity and zero velocity across ``s`` (2 equality rows), velocity along ``s`` ≥ 0
  (1 inequality row), and friction on the cone edge opposing the motion:
  ``f_t = −μ f_n s`` (2 equality rows).

Velocities use the world-aligned twist of the object about its origin,
``v_o = (Δp, ω)``: a point at world offset ``r`` from the origin moves by
``Δp + ω × r = [I, −[r]×] v_o``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from cupjax.core.spatial import hat

__all__ = [
    "contact_frame",
    "friction_octagon",
    "normal_force_row",
    "point_velocity_jacobian",
    "OCTAGON_DIRS",
]

_k = np.arange(1, 9) * np.pi / 4
#: d_k = (sin kπ/4, cos kπ/4), k = 1..8 (8, 2)
OCTAGON_DIRS = np.stack([np.sin(_k), np.cos(_k)], -1)


def contact_frame(n: jnp.ndarray) -> jnp.ndarray:
    """Rotation (…, 3, 3) with columns (t1, t2, n) for unit normals ``n`` (…, 3).

    ``t1`` is the world x axis projected on the tangent plane (the world y axis when
    n ∥ x), ``t2 = n × t1``: for the table (n = +z) the frame is the world frame.
    """
    # For m = n unnormalised, s = |m|², c = ref·m (|ref| = 1):
    #   n = m/√s,  t1 = (s ref − c m)/√(s (s − c²)),  t2 = n × t1 = (m × ref)/√(s − c²):
    # numerators and squared norms are cheap products, so the frame is one division of two
    # stacks (one kernel; XLA would not fuse the separate normalisations into the crosses).
    m = jnp.asarray(n)
    ex = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0], m.dtype), m.shape)
    ey = jnp.broadcast_to(jnp.array([0.0, 1.0, 0.0], m.dtype), m.shape)
    s = _dot3(m, m)[..., None]
    ref = jnp.where(m[..., :1] * m[..., :1] > 0.81 * s, ey, ex)  # |n_x| > 0.9
    c = _dot3(ref, m)[..., None]
    num = jnp.stack([s * ref - c * m, jnp.cross(m, ref), m], -1)
    den2 = jnp.stack([s * (s - c * c), s - c * c, s], -1) + 0.0 * num
    return num / jnp.sqrt(den2)


def _dot3(a, b):  # a·b over the last axis (3) without a reduction: fuses into its consumer
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def friction_octagon(mu: jnp.ndarray) -> jnp.ndarray:
    """Rows (8, 3) of ``d_kᵀ f_t − μ f_n ≤ 0`` on a contact force ``(f_t1, f_t2, f_n)``."""
    mu = jnp.asarray(mu, float)
    return jnp.concatenate([OCTAGON_DIRS, -mu * jnp.ones((8, 1))], -1)


def normal_force_row() -> jnp.ndarray:
    """Row (3,) selecting ``f_n`` (use as ``f_n ≥ thr``)."""
    return jnp.array([0.0, 0.0, 1.0])


def point_velocity_jacobian(r: jnp.ndarray) -> jnp.ndarray:
    """(…, 3, 6) map from the world-aligned twist ``(Δp, ω)`` about the body origin to the
    displacement of a point at world offset ``r`` (m) from that origin: ``[I, −[r]×]``."""
    r = jnp.asarray(r)
    eye = jnp.broadcast_to(jnp.eye(3), r.shape[:-1] + (3, 3))
    return jnp.concatenate([eye, -hat(r)], -1)
