"""Seal (sticking) conditions of a suction cup as linear inequalities on its wrench.

The wrench constrained is ``λ_c = (f, τ)``: the wrench the **cup exerts on the
object**, at the origin of the contact frame C', in C' axes (N, N·m).  C' is the
seal frame: its z axis points **into the object** (``docs/conventions.md``), so
``f_z > 0`` pushes the object and ``f_z < 0`` pulls it off the surface.

Two models, each an immutable pytree dataclass:

* :class:`BoxSeal` — the paper's box bounds ``lb ≤ λ_c ≤ ub``.
* :class:`RingSeal` — the ring-of-contacts model of Dex-Net 3.0 (Mahler et al.,
  ICRA 2018) with the seal preload ``f_N = V − f_pull = V + f_z``::

      √3 |f_x| ≤ μ f_N,   √3 |f_y| ≤ μ f_N,   √3 |τ_z| ≤ r μ f_N,
      √2 |τ_x| ≤ π r κ,   √2 |τ_y| ≤ π r κ,   f_pull = −f_z ≤ V.

Every model gives ``constraints(params) -> (A, b)`` with ``A λ ≤ b`` (rows
normalised, see below) and ``margin(params, λ)``: the signed distance (N) from
``λ`` to the nearest face, positive inside, zero on the boundary, negative when
violated.  Distances are measured in the scaled wrench space ``(f, τ / ℓ)`` with
``ℓ = params.length_scale`` (m), so a torque margin of ``ℓ·1 N`` counts like 1 N
of force.  Inside the polytope the min over faces is the exact Euclidean
distance to the boundary in that space; outside it is minus the largest face
violation (a lower bound on the true distance).

All functions are pure JAX (jit / vmap / grad).  Derivations and the check
against Dex-Net 3.0 are in ``docs/plant.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

__all__ = [
    "BoxSeal",
    "RingSeal",
    "PAPER_BOX",
    "constraints",
    "margin",
    "face_margins",
]

_SQ3 = 3.0**0.5
_SQ2 = 2.0**0.5


@dataclass(frozen=True)
class BoxSeal:
    """Box bounds ``lb ≤ λ_c ≤ ub`` on ``λ_c = (f, τ)`` (N, N·m), C' axes at C'.

    lb, ub: (6,) arrays, ``lb < 0 < ub`` expected (zero wrench inside).
    length_scale: ℓ (m) that converts torques to forces in the margin metric.
    """

    lb: jnp.ndarray
    ub: jnp.ndarray
    length_scale: float | jnp.ndarray = 0.01

    @staticmethod
    def symmetric(f_max: ArrayLike, tau_max: ArrayLike, length_scale: float = 0.01) -> BoxSeal:
        """``|f| ≤ f_max`` (N, (3,)) and ``|τ| ≤ tau_max`` (N·m, (3,))."""
        ub = jnp.concatenate([jnp.asarray(f_max, float), jnp.asarray(tau_max, float)])
        return BoxSeal(lb=-ub, ub=ub, length_scale=length_scale)


@dataclass(frozen=True)
class RingSeal:
    """Dex-Net 3.0 ring-of-contacts seal model (SI).

    mu: friction coefficient between the cup lip and the object (–).
    vacuum_force: V, the suction force at the nominal pressure (N).
    radius: r, the cup (ring) radius (m); 12.45 mm for the 0.98-inch cup.
    kappa: κ, ring stiffness parameter (N): ``√2 |τ_x,y| ≤ π r κ``.
    length_scale: ℓ (m) of the margin metric; the natural choice is ``r``.
    """

    mu: float | jnp.ndarray = 0.65
    vacuum_force: float | jnp.ndarray = 12.0
    radius: float | jnp.ndarray = 0.01245
    kappa: float | jnp.ndarray = 4.4
    length_scale: float | jnp.ndarray = 0.01245


for _cls, _fields in ((BoxSeal, ["lb", "ub", "length_scale"]),
                      (RingSeal, ["mu", "vacuum_force", "radius", "kappa", "length_scale"])):
    jax.tree_util.register_dataclass(_cls, data_fields=_fields, meta_fields=[])

#: The published block-tilting example: |f| ≤ (4.5, 4.5, 10) N, |τ| ≤ (0.054, 0.056, 0.028) N·m.
#: (numpy float64 leaves: a module constant must not depend on JAX's precision setting at import)
_PAPER_UB = np.array([4.5, 4.5, 10.0, 0.054, 0.056, 0.028])
PAPER_BOX = BoxSeal(lb=-_PAPER_UB, ub=_PAPER_UB)


def _raw(params) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Un-normalised (A, b) with ``A λ ≤ b``."""
    if isinstance(params, BoxSeal):
        eye = jnp.eye(6)
        A = jnp.concatenate([eye, -eye], 0)
        b = jnp.concatenate([jnp.asarray(params.ub, float), -jnp.asarray(params.lb, float)])
        return A, b
    if isinstance(params, RingSeal):
        mu = jnp.asarray(params.mu, float)
        V = jnp.asarray(params.vacuum_force, float)
        r = jnp.asarray(params.radius, float)
        kap = jnp.asarray(params.kappa, float)
        z = jnp.zeros_like(mu)
        o = jnp.ones_like(mu)

        def row(fx=z, fy=z, fz=z, tx=z, ty=z, tz=z):
            return jnp.stack([fx, fy, fz, tx, ty, tz])

        # f_N = V + f_z:  √3 (±f_x) − μ f_z ≤ μ V  etc.
        rows = [
            (row(fx=_SQ3 * o, fz=-mu), mu * V),
            (row(fx=-_SQ3 * o, fz=-mu), mu * V),
            (row(fy=_SQ3 * o, fz=-mu), mu * V),
            (row(fy=-_SQ3 * o, fz=-mu), mu * V),
            (row(tz=_SQ3 * o, fz=-r * mu), r * mu * V),
            (row(tz=-_SQ3 * o, fz=-r * mu), r * mu * V),
            (row(tx=_SQ2 * o), jnp.pi * r * kap),
            (row(tx=-_SQ2 * o), jnp.pi * r * kap),
            (row(ty=_SQ2 * o), jnp.pi * r * kap),
            (row(ty=-_SQ2 * o), jnp.pi * r * kap),
            (row(fz=-o), V),  # f_pull = −f_z ≤ V
        ]
        A = jnp.stack([a for a, _ in rows])
        b = jnp.stack([bb for _, bb in rows])
        return A, b
    raise TypeError(f"seal params must be BoxSeal or RingSeal, got {type(params).__name__}")


def _scale(params) -> jnp.ndarray:
    ell = jnp.asarray(params.length_scale, float)
    one = jnp.ones_like(ell)
    return jnp.stack([one, one, one, ell, ell, ell])


def constraints(params: Any) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(A, b)`` with ``A λ_c ≤ b``; λ_c in N, N·m (C' axes at C').

    Rows are normalised to unit length in the scaled space ``(f, τ/ℓ)``:
    ``b_i − A_i λ`` is the signed distance (N) of ``λ`` from face i.
    Shapes: Box (12, 6), (12,); Ring (11, 6), (11,).
    """
    A, b = _raw(params)
    s = _scale(params)  # λ = diag(s) λ̂ with λ̂ = (f, τ/ℓ)
    As = A * s
    # squared row norms as a 6-term sum, the square root per entry: no reduction and no
    # broadcast of a costly result, so A and b are one fused kernel each
    n2 = sum(As[:, j] * As[:, j] for j in range(6))
    return A / jnp.sqrt(n2[:, None] + 0.0 * A), b / jnp.sqrt(n2)


def face_margins(params: Any, wrench: jnp.ndarray) -> jnp.ndarray:
    """Signed distance (N) of ``wrench`` (…, 6) from every face; (…, n_faces)."""
    A, b = constraints(params)
    return b - jnp.einsum("ij,...j->...i", A, jnp.asarray(wrench))


def margin(params: Any, wrench: jnp.ndarray) -> jnp.ndarray:
    """Seal margin (N): min over faces of the signed distance; < 0 means the seal breaks."""
    return jnp.min(face_margins(params, wrench), axis=-1)

