"""The preload phase of the controller (plan step 0, cup finger; ``docs/estimation_control.md``).

Before the object can move the cup must already carry the wrench that balances it on the
pivot edge.  While the control QP is infeasible or unconverged at step 0 (not for an
INVALID solve, nor a bad estimate) the step servoes the cup towards ``preload_X``
(:func:`preload_target`, computed once in ``ControllerParams.make``) with
:func:`preload_command`; more than ``max_preload`` preload steps count as bad steps.  Its
state is :class:`PreloadState` (the preload steps taken).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from cupjax.core import contacts as _contacts
from cupjax.core import control as _control
from cupjax.core import estimate as _estimate
from cupjax.core import qp as _qp
from cupjax.core import seal as _seal
from cupjax.core import spatial as sp
from cupjax.core import system as S
from cupjax.core.spatial import Pose
from cupjax.core.task import Task

if TYPE_CHECKING:  # annotations only (the parameters module imports this one)
    from cupjax.core.controller_params import ControllerParams

__all__ = ["PreloadState", "preload_init", "preloading", "preload_ok", "preload_update", "preload_command",
           "preload_target", "preload_equilibrium"]


class PreloadState(NamedTuple):
    """``steps``: preload steps taken (count; plan step 0 only)."""

    steps: jnp.ndarray


def preload_init() -> PreloadState:
    return PreloadState(jnp.asarray(0))


def preloading(params: ControllerParams, t: ArrayLike, ctl_status: ArrayLike, est_good: ArrayLike) -> jnp.ndarray:
    """Whether this step is a preload step: plan step 0, preload allowed, the control QP
    infeasible or unconverged, the estimate good."""
    infeasible = (ctl_status == _qp.PRIMAL_INFEASIBLE) | (ctl_status == _qp.UNSOLVED)
    return (t == 0) & (params.max_preload > 0) & infeasible & est_good


def preload_ok(params: ControllerParams, ps: PreloadState, is_preloading: ArrayLike, ctl_ok: ArrayLike) -> jnp.ndarray:
    """A preload step is acceptable while fewer than ``max_preload`` were taken; otherwise the
    control QP's own verdict."""
    return jnp.where(is_preloading, ps.steps < params.max_preload, ctl_ok)


def preload_update(ps: PreloadState, run: ArrayLike, is_preloading: ArrayLike) -> PreloadState:
    """Count a preload step that was sent (mode RUN)."""
    return PreloadState(ps.steps + (run & is_preloading).astype(ps.steps.dtype))


def preload_equilibrium(task: Task, weights: _control.ControlWeights, margin: float = 0.8, K: ArrayLike=None) -> jnp.ndarray:
    """λ* (3 nc + 6,): forces that hold the object at rest on its pivot contacts alone, with
    the seal bounds shrunk to ``margin`` of their size, friction ``margin·μ`` and normal
    forces ≥ ``f_min / margin`` (N, N·m; λ_c at C', C' axes).  Of those, the one with the
    least cup strain energy ``½ λ_cᵀ K⁻¹ λ_c`` when the cup stiffness ``K`` (6, 6; at rest)
    is given — the cup bends far more easily than it shears, so this is the preload that
    needs the least deformation — else the smallest in natural units (``LC_SCALE``)."""

    g_o = task.initial_object_pose()
    nc = task.n_contacts
    nf = 3 * nc
    n = nf + 6
    scale = jnp.concatenate([jnp.ones(nf), _control.LC_SCALE])
    T_o = S.object_wrench_map(task, g_o)
    rows, lo, hi = [], [], []
    for i in range(nc):
        blk = jnp.zeros((9, n)).at[:8, 3 * i:3 * i + 3].set(_contacts.friction_octagon(margin * task.mu))
        blk = blk.at[8, 3 * i:3 * i + 3].set(_contacts.normal_force_row())
        rows.append(blk)
        lo.append(jnp.concatenate([jnp.full(8, -jnp.inf), jnp.atleast_1d(weights.f_min / margin)]))
        hi.append(jnp.concatenate([jnp.zeros(8), jnp.full(1, jnp.inf)]))
    A_s, b_s = _seal.constraints(task.seal)
    rows.append(jnp.zeros((A_s.shape[0], n)).at[:, nf:].set(A_s))
    lo.append(jnp.full(A_s.shape[0], -jnp.inf))
    hi.append(margin * b_s)
    P = jnp.diag(1.0 / scale**2)
    if K is not None:
        Ks = 0.5 * (K + K.T)
        Ks = Ks + 1e-9 * jnp.trace(Ks) * jnp.eye(6)
        C_cup = jnp.linalg.inv(Ks)  # compliance (m/N, rad/(N·m))
        C_cup = 0.5 * (C_cup + C_cup.T)
        P = P.at[:nf, :nf].multiply(1e-6 * jnp.trace(C_cup[:3, :3]) / 3.0).at[nf:, nf:].set(C_cup)
    qp = _qp.QP.make(P, jnp.zeros(n), T_o, -S.gravity_wrench(task, g_o),
                     jnp.concatenate(rows, 0), jnp.concatenate(lo), jnp.concatenate(hi), x_scale=scale)
    sol = _qp.solve(qp, _qp.InteriorPointBackend())
    return jnp.where(sol.ok, sol.x, jnp.nan)


def preload_target(task: Task, cup: Any, weights: _control.ControlWeights, margin: float = 0.8) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(λ* (3 nc + 6,), X* (6,))``: the preload's target forces and cup deformation.

    With a data-backed cup model (``cup.X``, ``cup.W``: a kNN model) the target is a
    **recorded sample**: of the samples whose wrench tips the object about its pivot
    (moment about the pivot axis ≥ gravity's) with the pivot forces inside the friction
    octagon and above ``f_min``, the one with the largest seal margin (``task.seal``).
    A heavy block needs a wrench at the edge of what the cup can do (the metal block:
    ≈ 8 N shear, 6 N push, 0.055 N·m bending), where a local linear model extrapolated
    from the rest state is wrong; a sample is a wrench the cup is known to make.  If no
    sample qualifies (or the model has no data) :func:`preload_equilibrium` gives λ* and
    ``X* = cup.local_fit(W*)``.  Computed once, outside jit."""
    nf = 3 * task.n_contacts
    g_o = task.initial_object_pose()
    if hasattr(cup, "X") and hasattr(cup, "W"):

        T = S.object_wrench_map(task, g_o)
        G = S.gravity_wrench(task, g_o)
        axis = g_o.R @ S.pivot_axis(task)
        piv = g_o.p + g_o.R @ task.env_points[0]
        oct_ = _contacts.friction_octagon(task.mu)

        def score(X, W):
            lam_c = S.cup_wrench_map(X) @ W
            w = T[:, nf:] @ lam_c + G  # cup + gravity about the object origin
            moment = jnp.dot(w[3:] + jnp.cross(g_o.p - piv, w[:3]), axis)
            f = jnp.linalg.lstsq(T[:, :nf], -w)[0].reshape(-1, 3)
            ok = (moment >= 0) & jnp.all(f @ oct_.T <= 0) & jnp.all(f[:, 2] >= weights.f_min)
            m = _seal.margin(task.seal, lam_c)
            return jnp.where(ok & (m > 0), m, -jnp.inf), jnp.concatenate([f.reshape(-1), lam_c])

        sc, lam = jax.jit(jax.vmap(score))(jnp.asarray(cup.X), jnp.asarray(cup.W))
        i = int(jnp.argmax(sc))
        if bool(jnp.isfinite(sc[i])):
            return lam[i], jnp.asarray(cup.X)[i]
    K0 = cup.local_fit(jnp.zeros(6))[0]
    lam = preload_equilibrium(task, weights, margin, K0)
    return lam, cup.local_fit(-lam[nf:])[1]


def preload_command(params: ControllerParams, task: Task, X_knn: ArrayLike, g_o: Pose, g_h: Pose) -> Pose:
    """One preload step: move the hand (object still) by ``preload_gain`` of the cup model's
    deformation error ``X_knn(W*) − X_knn(W)``; twist scaled onto v_bound."""
    dX = params.preload_gain * (params.preload_X - X_knn)
    Jh = _estimate.deformation_and_jacobian(task, g_o, g_h)[1][:, 6:]  # closed form
    v_h = jnp.linalg.solve(Jh, dX)
    vb = params.ctl_weights.v_bound
    v_h = v_h / jnp.maximum(jnp.max(jnp.abs(v_h) / vb), 1.0)
    return sp.retract(g_h, jnp.where(jnp.all(jnp.isfinite(v_h)), v_h, 0.0))
