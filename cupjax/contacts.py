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

from cupjax.spatial import hat

__all__ = [
    "contact_frame",
    "friction_octagon",
    "normal_force_row",
    "point_velocity_jacobian",
    "OCTAGON_DIRS",
]

_k = jnp.arange(1, 9) * jnp.pi / 4
#: d_k = (sin kπ/4, cos kπ/4), k = 1..8 (8, 2)
OCTAGON_DIRS = jnp.stack([jnp.sin(_k), jnp.cos(_k)], -1)


def contact_frame(n: jnp.ndarray) -> jnp.ndarray:
    """Rotation (…, 3, 3) with columns (t1, t2, n) for unit normals ``n`` (…, 3).

    ``t1`` is the world x axis projected on the tangent plane (the world y axis when
    n ∥ x), ``t2 = n × t1``: for the table (n = +z) the frame is the world frame.
    """
    n = _unit(jnp.asarray(n))
    ex = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0]), n.shape)
    ey = jnp.broadcast_to(jnp.array([0.0, 1.0, 0.0]), n.shape)
    ref = jnp.where(jnp.abs(n[..., :1]) > 0.9, ey, ex)
    t1 = _unit(ref - _dot3(ref, n)[..., None] * n)
    t2 = jnp.cross(n, t1)
    return jnp.stack([t1, t2, n], -1)


def _dot3(a, b):  # a·b over the last axis (3) without a reduction: fuses into its consumer
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _unit(v):  # v / |v| over the last axis (3); the norm per entry so XLA keeps one kernel
    return v / jnp.sqrt(_dot3(v, v)[..., None] + 0.0 * v)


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
