"""The cup's elastic scale, identified online by an axial probe (``docs/plant.md`` §3c).

A cup's wrench is its suction pull plus its elastic response, ``W = V e_z + s W_el(X)``: the
rubber's modulus scales the elastic part (a softer or stiffer cup of the same shape, wear,
temperature) and not the pull. A cup model learned on a cup of scale 1 then reads the
wrench of a cup of scale s as the deformation ``X₀(W_eff)``, ``W_eff = V e_z + (W − V e_z)/s``,
with stiffness ``s K₀(W_eff)``: :class:`ScaledCup`.

The scale is identified before the task from a press and release along the cup axis with
the object at rest (:data:`PROBE_PROFILE`): the hand's measured motion is then the change of
the deformation, and the scale is the one whose ``X₀(W_eff)`` changes as the hand did
(:func:`identify_scale`, axial and centred, so the table height and the contact's offset
drop out). ``V`` must be known: the scale and the pull cannot be told apart from such a probe
(``scripts/scale_probe_study.py``); :data:`NOMINAL_PULL` is the paper hardware's stated
suction. Pure JAX.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

__all__ = ["NOMINAL_PULL", "PROBE_PROFILE", "SCALE_GRID", "ScaledCup", "identify_scale", "probe_offsets"]

#: the cup's suction pull (N): the paper hardware's "about 12 N of suction" (``paper-hardware/README.md``)
NOMINAL_PULL = 12.0
#: the probe's hand offsets along the cup axis, in units of its depth (+: towards the object),
#: each held one control period; it ends where it started
PROBE_PROFILE = (0.0, 1.0, 0.0, -1.0, 0.0, 2.0, 0.0, -2.0, 0.0)
#: the scales :func:`identify_scale` searches (–): ×0.5 … ×2 in steps of 0.01, refined between grid points
SCALE_GRID = (0.5, 2.0, 151)


@partial(jax.tree_util.register_dataclass, data_fields=["cup", "scale", "pull"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class ScaledCup:
    """A cup model of scale ``scale`` built on a nominal one (anything with ``local_fit``).

    ``local_fit(W)`` → ``(scale · K₀, X₀)`` at ``W_eff = pull e_z + (W − pull e_z)/scale``
    (N, N·m; C axes). ``scale`` (–) and ``pull`` (N) are leaves (traced: a new scale does not
    recompile)."""

    cup: Any
    scale: jnp.ndarray
    pull: jnp.ndarray

    def effective_wrench(self, W: ArrayLike) -> jnp.ndarray:
        """The nominal cup's wrench at the same deformation: ``pull e_z + (W − pull e_z)/scale``."""
        W = jnp.asarray(W)
        ez = jnp.zeros(6, W.dtype).at[2].set(self.pull)
        return ez + (W - ez) / self.scale

    def local_fit(self, W: ArrayLike) -> tuple[jnp.ndarray, jnp.ndarray]:
        K, X = self.cup.local_fit(self.effective_wrench(W))
        return self.scale * K, X

    def predict(self, W: ArrayLike) -> jnp.ndarray:
        return self.local_fit(W)[1]

    def __getattr__(self, name):  # the nominal model's data (dataset, k, …) read through
        if name in ("cup", "scale", "pull"):
            raise AttributeError(name)
        return getattr(self.cup, name)


def probe_offsets(depth: float) -> jnp.ndarray:
    """The probe's hand offsets along the cup axis (m), one per control period: ``depth`` (m) × :data:`PROBE_PROFILE`."""
    if not depth > 0:
        raise ValueError(f"probe depth must be > 0 m, got {depth}")
    return jnp.asarray(PROBE_PROFILE) * depth


def identify_scale(cup: Any, X: ArrayLike, W: ArrayLike, pull: ArrayLike = NOMINAL_PULL,
                   grid: tuple = SCALE_GRID) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(ŝ, rms)``: the cup's elastic scale from a probe with the object at rest.

    ``X`` (n, 6): the deformation from the geometry at each probe step (m, rad; the nominal
    object pose and the measured hand pose: ``system.deformation``); ``W`` (n, 6): the
    measured wrench in C (N, N·m); ``pull``: the cup's suction pull (N); ``cup``: the nominal
    cup model. ŝ minimises the centred axial mismatch ``Σ ((X₀,z(W_eff,i) − mean) − (X_z,i −
    mean))²`` over ``grid = (lo, hi, n)`` (–), refined by the parabola through the best grid
    point and its neighbours; ``rms`` (m) is the grid minimum's residual per step. Pure
    (jit-/vmap-able over probes)."""
    X, W = jnp.asarray(X), jnp.asarray(W)
    lo, hi, n = grid
    s = jnp.linspace(lo, hi, int(n), dtype=W.dtype)
    ez = jnp.zeros(6, W.dtype).at[2].set(pull)
    q = ez + (W[None] - ez) / s[:, None, None]  # (n_s, n, 6)
    Xp = cup.local_fit(q.reshape(-1, 6))[1].reshape(q.shape)[..., 2]
    d = (Xp - Xp.mean(1, keepdims=True)) - (X[:, 2] - X[:, 2].mean())[None]
    cost = jnp.sum(d * d, axis=1)
    i = jnp.clip(jnp.argmin(cost), 1, int(n) - 2)
    c0, c1, c2 = cost[i - 1], cost[i], cost[i + 1]
    curv = c0 - 2.0 * c1 + c2
    h = s[1] - s[0]
    shift = jnp.where(curv > 0, 0.5 * (c0 - c2) / jnp.where(curv > 0, curv, 1.0), 0.0)
    s_hat = s[i] + h * jnp.clip(shift, -1.0, 1.0)
    return s_hat, jnp.sqrt(jnp.min(cost) / X.shape[0])
