"""The plant's cup law, whichever it is: one interface over the analytic and the fitted law.

The plant's cup is a massless element between the undeformed cup frame C (on the hand)
and the contact frame C' (on the object), with deformation ``X = (p, θ)`` of C' in C
(``docs/conventions.md``; m, rad).  Two laws implement it, each one strain energy
``E(X)`` (J):

* :class:`~cupjax.sim.cup_truth.CupTruthParams` — the analytic law (``cup_truth``);
* :class:`~cupjax.sim.cup_fitted.FittedCupParams` — the law fitted to the paper's real
  cup (``cup_fitted``).

The functions here dispatch on the parameters' type (a static pytree structure, so the
dispatch is resolved at trace time and both engines — the C plant's jitted kernel and
MJX's ``lax.scan`` — run one definition).  Everything else derives from ``E`` by
``jax.grad``, with the same frame maps for both laws:

``λ_c = −blockdiag(Rᵀ, J_r(θ)⁻ᵀ) ∂E/∂X`` (:func:`object_wrench`: the cup's wrench on the
object at C', C' axes) and ``W = −Ad*(g_CC') λ_c`` (:func:`tip_wrench`: the object's wrench
on the cup tip, C axes, moment about C — the quantity of the cup dataset).

:func:`plant_cup_params` names the laws (``"analytic"``, ``"fitted"``) for options and
configuration; :class:`CupElement` is the cup as a reusable element between any two
frames of any scene (``docs/plant.md`` §3a).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cupjax.core import seal as seal_mod
from cupjax.core import spatial
from cupjax.sim import cup_fitted, cup_truth
from cupjax.sim.cup_fitted import FittedCupParams
from cupjax.sim.cup_truth import CupTruthParams

__all__ = [
    "DEFAULT_PLANT_CUP",
    "PLANT_CUPS",
    "CupElement",
    "CupParams",
    "ElementWrench",
    "damping_wrench_world",
    "energy",
    "object_wrench",
    "plant_cup_name",
    "plant_cup_params",
    "rest_deformation",
    "shift_wrench",
    "tip_wrench",
    "wrenches_from_gradient",
]

CupParams = CupTruthParams | FittedCupParams

#: the plant cup laws by name
PLANT_CUPS = ("analytic", "fitted")
#: the law a :class:`~cupjax.sim.scene.Scenario` gets when none is given
DEFAULT_PLANT_CUP = "fitted"


def plant_cup_params(name: str = DEFAULT_PLANT_CUP, path=None) -> CupParams:
    """The parameters of a named plant cup law: ``"analytic"`` (``CupTruthParams()``) or
    ``"fitted"`` (the shipped fit ``data/plant_cup``, or the orbax checkpoint ``path``)."""
    if name == "analytic":
        if path is not None:
            raise ValueError("plant cup 'analytic' takes no parameter file")
        return CupTruthParams()
    if name == "fitted":
        return cup_fitted.load(path)
    raise ValueError(f"plant cup must be one of {PLANT_CUPS}, got {name!r}")


def plant_cup_name(params: CupParams) -> str:
    """``"analytic"`` or ``"fitted"`` for a parameter object."""
    if isinstance(params, FittedCupParams):
        return "fitted"
    if isinstance(params, CupTruthParams):
        return "analytic"
    raise TypeError(f"not a plant cup law: {type(params).__name__}")


def energy(params: CupParams, X: jnp.ndarray, sealed: jnp.ndarray | float = 1.0) -> jnp.ndarray:
    """Strain energy (J) of either law: ``sealed·E_s + (1 − sealed)·E_u`` (sealed ∈ {0, 1})."""
    if isinstance(params, FittedCupParams):
        return cup_fitted.energy(params, X, sealed)
    return cup_truth.energy(params, X, sealed)


def wrenches_from_gradient(X: jnp.ndarray, dE: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(λ_c, W)`` from ``∂E/∂X`` at one deformation X (N, N·m); see the module doc."""
    R = spatial.so3_exp(X[3:])
    Jri = spatial.so3_right_jacobian_inv(X[3:])
    lam = -jnp.concatenate([R.T @ dE[:3], Jri.T @ dE[3:]])
    return lam, -spatial.transform_wrench(spatial.deformation_pose(X), lam)


def object_wrench(params: CupParams, X: jnp.ndarray, sealed: jnp.ndarray | float = 1.0) -> jnp.ndarray:
    """λ_c (6,): elastic wrench (N, N·m) the cup exerts on the object, at C', in C' axes."""
    return wrenches_from_gradient(X, jax.grad(energy, argnums=1)(params, X, sealed))[0]


def tip_wrench(params: CupParams, X: jnp.ndarray, sealed: jnp.ndarray | float = 1.0) -> jnp.ndarray:
    """W (6,): wrench (N, N·m) the object exerts on the cup tip, C axes, moment about C."""
    return wrenches_from_gradient(X, jax.grad(energy, argnums=1)(params, X, sealed))[1]


def damping_wrench_world(params: CupParams, dv: jnp.ndarray, dw: jnp.ndarray) -> jnp.ndarray:
    """Viscous wrench on the object (world axes, about C'): ``(−c_l Δv, −c_a Δω)`` (N, N·m)."""
    return jnp.concatenate([-params.damping_linear * dv, -params.damping_angular * dw])


def rest_deformation(params: CupParams) -> jnp.ndarray:
    """The sealed cup's rest deformation (m, rad): ``∂E/∂X = 0`` (zero wrench)."""
    if isinstance(params, FittedCupParams):
        return cup_fitted.rest_deformation(params)
    return cup_truth.rest_deformation(params)


class ElementWrench(NamedTuple):
    """Outputs of :meth:`CupElement.wrenches` (SI, world axes unless said)."""

    X: jnp.ndarray  # (6,) deformation of the lip frame C' in the base frame C (m, rad)
    on_lip: jnp.ndarray  # (6,) force (N), torque (N·m) on the lip's body, world axes, about the lip origin
    on_base: jnp.ndarray  # (6,) = −on_lip: on the base's body, world axes, about the lip origin
    lam: jnp.ndarray  # (6,) the cup's wrench on the object at C', C' axes (what the seal limits)
    margin: jnp.ndarray  # () seal margin (N) of lam; < 0: the seal breaks
    sealed: jnp.ndarray  # () 1.0 while sealed, latched 0 after a break


class CupElement(NamedTuple):
    """The suction cup as a reusable force element between two frames of any scene.

    ``cup``: a cup law (:class:`CupTruthParams` or :class:`FittedCupParams`); ``seal``: the
    seal limits it breaks on (a :class:`cupjax.core.seal.RingSeal` or ``BoxSeal``).  A pytree (a
    NamedTuple): pass it into jit/vmap as an argument.

    :meth:`wrenches` takes the two frames in one parent (world) frame — the cup **base**
    C (rigidly on the hand: its z axis out of the cup, towards the object; origin at the
    undeformed lip) and the **lip** C' (rigidly on the object: z into the object) — with
    the velocities of both bodies' material points there, and returns the equal and
    opposite wrench pair (elastic + viscous damping), the seal margin and the latched seal
    state; both wrenches have their moment about the lip origin (:func:`shift_wrench` moves
    it).  To attach it to a MuJoCo scene, apply ``on_lip`` (moved to the body's centre of
    mass) to the object's ``xfrc_applied`` and ``on_base`` to the hand's, every physics
    step (``tests/test_plant_cup.py`` hangs a cylinder under a fixed cup this way).
    """

    cup: CupParams
    seal: object

    def wrenches(self, base: spatial.Pose, lip: spatial.Pose, v_base=None, w_base=None, v_lip=None, w_lip=None,
                 sealed=1.0) -> ElementWrench:
        """Wrench pair of the cup between ``base`` (C) and ``lip`` (C'), poses in world (m).

        v_* (m/s), w_* (rad/s): world velocities of each body's material point at the lip
        origin and its angular velocity (default 0: no damping).  ``sealed``: the state
        carried from the previous step (1.0 / 0.0).
        """
        z3 = jnp.zeros(3)
        v_base, w_base, v_lip, w_lip = (z3 if v is None else jnp.asarray(v) for v in (v_base, w_base, v_lip, w_lip))
        rel = spatial.pose_relative(base, lip)
        X = jnp.concatenate([rel.p, spatial.so3_log(rel.R)])
        lam_el = object_wrench(self.cup, X, sealed)
        damp = damping_wrench_world(self.cup, v_lip - v_base, w_lip - w_base)
        f_w = lip.R @ lam_el[:3] + damp[:3]
        t_w = lip.R @ lam_el[3:] + damp[3:]  # about the lip origin
        lam = jnp.concatenate([lip.R.T @ f_w, lip.R.T @ t_w])
        m = seal_mod.margin(self.seal, lam)
        sealed_new = jnp.asarray(sealed, lam.dtype) * (m >= 0.0).astype(lam.dtype)
        on_lip = jnp.concatenate([f_w, t_w])
        return ElementWrench(X, on_lip, -on_lip, lam, m, sealed_new)


def shift_wrench(w: jnp.ndarray, p_from: jnp.ndarray, p_to: jnp.ndarray) -> jnp.ndarray:
    """The wrench ``w = (f, τ)`` (N, N·m, world axes) with its moment moved from the point
    ``p_from`` to ``p_to`` (m): ``τ' = τ + (p_from − p_to) × f`` (e.g. to a body's COM)."""
    return jnp.concatenate([w[:3], w[3:] + jnp.cross(p_from - p_to, w[:3])])

