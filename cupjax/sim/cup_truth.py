"""The simulated plant's ground-truth suction cup: a nonlinear, conservative 6D elastic law.

**Never read by the controller.**  The controller only sees the wrist-sensor wrench
and its own dataset collected from the plant (``cupjax.sim.collect``).

The cup is a massless element between the undeformed cup frame C (on the hand) and
the contact frame C' (on the object).  Its state is the deformation
``X = (p, θ)`` of C' in C (``docs/conventions.md``; m, rad).  Everything derives
from one strain energy ``E(X)`` (J) by ``jax.grad`` (derivation in ``docs/plant.md``):

Sealed (vacuum on)::

    E_s(X) = V p_z + s·[ ½ k_z p_z² + k_z/(3 d_z) c(−p_z)³                  axial, stiffens in compression
                        + ½ k_s (1 + c(−p_z)/d_s) (p_x² + p_y²)            shear, stiffer when compressed
                        + ½ k_b φ² + k_b φ⁴ / (4 φ_0²)                      bending, φ² = θ_x² + θ_y²
                        + k_c (p_x θ_y − p_y θ_x)                           shear–bending coupling
                        + ½ k_t θ_z² ]                                       near-rigid torsion

with ``c(u) = w·softplus(u/w)`` a smooth ``max(u, 0)`` and ``s`` the stiffness scale.
The suction term ``V p_z`` makes the cup sit compressed at zero external wrench.

Seal broken (vacuum lost): the cup can only push.  With ``q = −Rᵀp`` the undeformed
tip's position in C' (z into the object), the penetration ``δ = q_z`` gives
``E_u = s·[½ k_z c(δ)² + k_z/(3 d_z) c(δ)³]`` — a frictionless lip on the face plane.

Wrenches.  A body perturbation ξ = (v, ω) of C' (``g_C' ← g_C' exp(ξ)``) changes X by
``dX = blockdiag(R, J_r(θ)⁻¹) ξ``, so the wrench the cup exerts on the object at C' in
C' axes is ``λ_c = −blockdiag(Rᵀ, J_r(θ)⁻ᵀ) ∂E/∂X`` (:func:`object_wrench`).  The cup is
massless, so the hand receives the opposite wrench; carried to C it is the wrench the
object exerts on the cup tip, ``W = −Ad*(g_CC') λ_c`` (:func:`tip_wrench`), the quantity
the controller's dataset stores.  Viscous damping (not in E) acts on the relative
velocity of the two frames (:func:`damping_wrench_world`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import jax
import jax.numpy as jnp

from cupjax.core import spatial

__all__ = [
    "CupTruthParams",
    "energy",
    "sealed_energy",
    "unsealed_energy",
    "object_wrench",
    "tip_wrench",
    "damping_wrench_world",
    "rest_deformation",
]


@dataclass(frozen=True)
class CupTruthParams:
    """Parameters of the ground-truth cup law (SI).  All leaves may be traced arrays.

    vacuum_force: V (N), suction at nominal pressure.
    k_axial: k_z (N/m), axial stiffness at zero deformation.
    axial_stiffening: d_z (m): the axial stiffness is ``k_z (1 + 2 c/d_z)`` at compression c.
    k_shear: k_s (N/m); shear_stiffening: d_s (m), shear grows by ``c/d_s`` with compression.
    k_bend: k_b (N·m/rad); bend_stiffening: φ_0 (rad): bending stiffness ``k_b (1 + 3φ²/φ_0²)``.
    k_couple: k_c (N/rad), shear–bending coupling (``k_c² < k_s k_b`` keeps E convex at 0);
        the sign makes a lip tilted by θ_y > 0 relax toward p_x < 0, as in the real cup data
        (its natural bending mode has p_x ≈ −(k_c/k_s) θ_y, ~6 mm/rad).
    k_torsion: k_t (N·m/rad), near-rigid torsion.
    smooth: w (m), width of the smooth max in ``c(u)``.
    damping_linear (N·s/m), damping_angular (N·m·s/rad): viscous, on the relative velocity.
    stiffness_scale: s (–), scales every elastic term (not V): a scenario error.
    """

    vacuum_force: float | jnp.ndarray = 12.0
    k_axial: float | jnp.ndarray = 800.0
    axial_stiffening: float | jnp.ndarray = 0.06
    k_shear: float | jnp.ndarray = 900.0
    shear_stiffening: float | jnp.ndarray = 0.04
    k_bend: float | jnp.ndarray = 0.1
    bend_stiffening: float | jnp.ndarray = 1.5
    k_couple: float | jnp.ndarray = 7.0
    k_torsion: float | jnp.ndarray = 1.0
    smooth: float | jnp.ndarray = 0.002
    damping_linear: float | jnp.ndarray = 10.0
    damping_angular: float | jnp.ndarray = 0.01
    stiffness_scale: float | jnp.ndarray = 1.0

    def validate(self) -> CupTruthParams:
        """Raise ValueError naming the first bad parameter (non-finite, non-positive, non-convex)."""

        for f in fields(self):
            v = getattr(self, f.name)
            try:
                x = float(v)
            except TypeError:
                continue  # traced / batched: not checked
            if not math.isfinite(x):
                raise ValueError(f"CupTruthParams.{f.name} must be finite, got {x}")
            if x < 0 or (x == 0 and f.name not in ("k_couple", "damping_linear", "damping_angular")):
                raise ValueError(f"CupTruthParams.{f.name} must be positive, got {x}")
        if float(self.k_couple) ** 2 >= float(self.k_shear) * float(self.k_bend):
            raise ValueError(
                f"CupTruthParams.k_couple={float(self.k_couple)} too large: need k_couple² < k_shear·k_bend "
                f"= {float(self.k_shear) * float(self.k_bend):.4g} for a stable cup"
            )
        return self


jax.tree_util.register_dataclass(CupTruthParams, data_fields=[f.name for f in fields(CupTruthParams)], meta_fields=[])


def _smax(u, w):
    """Smooth max(u, 0) of width w: w·softplus(u/w)."""
    return w * jax.nn.softplus(u / w)


def _axial(k, d, w, u):
    """Elastic axial energy as a function of the compression u (m) (both signs)."""
    c = _smax(u, w)
    return 0.5 * k * u * u + k / (3.0 * d) * c**3


def sealed_energy(params: CupTruthParams, X: jnp.ndarray) -> jnp.ndarray:
    """E_s(X) (J), sealed cup, X = (p (m), θ (rad)) of C' in C."""
    P = params
    px, py, pz, tx, ty, tz = (X[..., i] for i in range(6))
    c = _smax(-pz, P.smooth)
    phi2 = tx * tx + ty * ty
    el = (
        _axial(P.k_axial, P.axial_stiffening, P.smooth, -pz)
        + 0.5 * P.k_shear * (1.0 + c / P.shear_stiffening) * (px * px + py * py)
        + 0.5 * P.k_bend * phi2
        + P.k_bend * phi2 * phi2 / (4.0 * P.bend_stiffening**2)
        + P.k_couple * (px * ty - py * tx)
        + 0.5 * P.k_torsion * tz * tz
    )
    return P.vacuum_force * pz + P.stiffness_scale * el


def unsealed_energy(params: CupTruthParams, X: jnp.ndarray) -> jnp.ndarray:
    """E_u(X) (J): seal broken, the lip can only push on the face plane of C'."""
    P = params
    R = spatial.so3_exp(X[..., 3:])
    q = -jnp.einsum("...ji,...j->...i", R, X[..., :3])  # C's origin in C' coordinates
    delta = q[..., 2]  # > 0: the undeformed tip would be inside the object
    c = _smax(delta, P.smooth)
    return P.stiffness_scale * (0.5 * P.k_axial * c * c + P.k_axial / (3.0 * P.axial_stiffening) * c**3)


def energy(params: CupTruthParams, X: jnp.ndarray, sealed: jnp.ndarray | float = 1.0) -> jnp.ndarray:
    """Strain energy (J): ``sealed·E_s + (1 − sealed)·E_u`` (sealed ∈ {0, 1}, may be traced)."""
    return sealed * sealed_energy(params, X) + (1.0 - sealed) * unsealed_energy(params, X)


def object_wrench(params: CupTruthParams, X: jnp.ndarray, sealed: jnp.ndarray | float = 1.0) -> jnp.ndarray:
    """λ_c (6,): elastic wrench (N, N·m) the cup exerts on the object, at C', in C' axes.

    ``λ_c = −blockdiag(Rᵀ, J_r(θ)⁻ᵀ) ∂E/∂X``.  Single deformation (vmap for batches).
    """
    dE = jax.grad(energy, argnums=1)(params, X, sealed)
    R = spatial.so3_exp(X[3:])
    Jri = spatial.so3_right_jacobian_inv(X[3:])
    return -jnp.concatenate([R.T @ dE[:3], Jri.T @ dE[3:]])


def tip_wrench(params: CupTruthParams, X: jnp.ndarray, sealed: jnp.ndarray | float = 1.0) -> jnp.ndarray:
    """W (6,): wrench (N, N·m) the object exerts on the cup tip, C axes, moment about C.

    The quantity the cup dataset stores: ``W = −Ad*(g_CC') λ_c`` with g_CC' = (R(θ), p).
    """
    lam = object_wrench(params, X, sealed)
    return -spatial.transform_wrench(spatial.deformation_pose(X), lam)


def damping_wrench_world(params: CupTruthParams, dv: jnp.ndarray, dw: jnp.ndarray) -> jnp.ndarray:
    """Viscous wrench on the object (world axes, about C'): ``(−c_l Δv, −c_a Δω)``.

    dv (m/s): velocity of the object's material point at C' minus the hand's material
    point there; dw (rad/s): object angular velocity minus the hand's, both world axes.
    """
    return jnp.concatenate([-params.damping_linear * dv, -params.damping_angular * dw])


def rest_deformation(params: CupTruthParams, iters: int = 60) -> jnp.ndarray:
    """The sealed cup's rest deformation ``(0, 0, p_z*, 0, 0, 0)`` with zero wrench (Newton on p_z)."""

    def dEdz(z):
        return jax.grad(lambda zz: sealed_energy(params, jnp.array([0.0, 0.0, zz, 0.0, 0.0, 0.0])))(z)

    d2 = jax.grad(dEdz)

    def body(z, _):
        return z - dEdz(z) / d2(z), None

    z0 = -jnp.asarray(params.vacuum_force, float) / jnp.asarray(params.k_axial, float) / 2.0
    z, _ = jax.lax.scan(body, z0, None, length=iters)
    return jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).at[2].set(z)
