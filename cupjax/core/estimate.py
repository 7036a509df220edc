"""The state-estimation QP (paper §5): the object's motion over one step.

Known at step t: the measured cup wrench W⁽ᵗ⁾ (on the cup, at C, C axes), the
hand poses g_h⁽ᵗ⁻¹⁾, g_h⁽ᵗ⁾ (so the hand twist v_h), the previous estimate
ĝ_o⁽ᵗ⁻¹⁾ and the local cup model at W⁽ᵗ⁾: stiffness K and the kNN deformation
X'(W⁽ᵗ⁾).  Unknown: the object twist v_o.  Everything is linearised at
x⁽ᵗ⁻¹⁾ = (ĝ_o⁽ᵗ⁻¹⁾, g_h⁽ᵗ⁻¹⁾), where ``J_X``, ``J_env``, ``∇h`` and Γ are evaluated;
``ΔX = J_X v`` and ``d = X'(W⁽ᵗ⁾) − X⁽ᵗ⁻¹⁾`` (the kNN displacement).

Modes (static):

* ``"energy"`` (default, consistent): the local quadratic energy of the cup model
  fitted at W⁽ᵗ⁾, ``E(X) = E₀ + W⁽ᵗ⁾ᵀ(X − X') + ½(X − X')ᵀK(X − X')`` in conjugate
  coordinates, expanded at x⁽ᵗ⁻¹⁾::

      ΔE(v) = m g ∇h·v + F⁽ᵗ⁾ᵀ ΔX + ½ (ΔX − d)ᵀ K (ΔX − d) + v_oᵀ Q_v v_o,
      F⁽ᵗ⁾ = Γ(X⁽ᵗ⁻¹⁾) W⁽ᵗ⁾   (conjugate force: lever arm p × f and J_l(θ)ᵀ)

  Its gradient at the linearisation point is the model's wrench there,
  ``W⁽ᵗ⁾ − K d``, not the measured W⁽ᵗ⁻¹⁾; its minimiser moves the state to the
  measured deformation ``d`` corrected by the force imbalance ``m g ∇h + J_Xᵀ F⁽ᵗ⁾``
  left in the free directions (zero when the measurement is consistent with an
  equilibrium).  ``docs/estimation_control.md`` derives it.
* ``"paper"``: eq. (6) as printed: ``m g ∇h·v + W⁽ᵗ⁾ᵀ ΔX + ½ ΔXᵀ K ΔX + v_oᵀQ_v v_o``
  (W not converted to the conjugate force; the quadratic centred at the previous
  state).  Kept for comparison.
* ``"fit"``: the paper's hardware code: ``‖v_o‖²_{Q_fit} + ‖ΔX − d‖²_{W_fit}``.

Constraints: the environment contacts keep their modes (sticking: ``J_env v_o = 0``;
sliding: zero normal and cross velocity, forward motion), and a trust region
``|v_o| ≤ v_bound`` (per component, m and rad per step).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from cupjax.core import contacts as _contacts
from cupjax.core import qp as _qp
from cupjax.core import spatial as sp
from cupjax.core import system as S
from cupjax.core.spatial import Pose
from cupjax.core.task import SLIDING, Task

__all__ = ["EstimatorWeights", "Estimate", "estimation_qp", "estimate", "hand_twist", "env_velocity_rows",
           "V_SCALE"]

#: natural sizes of a twist per step (m, rad): QP variable scaling
V_SCALE = np.array([1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2])

MODES = ("energy", "paper", "fit")


@dataclass(frozen=True)
class EstimatorWeights:
    """Weights of the estimation QP (SI).

    Q_v: (6,) regularisation of v_o in the energy modes (J/m², J/rad²).
    Q_fit: (6,) weight of v_o in the fit mode (1/m², 1/rad²).
    W_fit: (6,) weight of ΔX − d in the fit mode (1/m², 1/rad²); default 1/(1 mm)², 1/(1°)².
    v_bound: (6,) trust region |v_o| ≤ v_bound per step (m, rad).
    """

    Q_v: jnp.ndarray = field(default_factory=lambda: jnp.array([1.0, 1.0, 1.0, 1e-3, 1e-3, 1e-3]))
    Q_fit: jnp.ndarray = field(default_factory=lambda: jnp.array([1.0, 1.0, 1.0, 0.01, 0.01, 0.01]))
    W_fit: jnp.ndarray = field(default_factory=lambda: jnp.concatenate(
        [jnp.full(3, 1.0 / 1e-3**2), jnp.full(3, 1.0 / jnp.deg2rad(1.0) ** 2)]))
    v_bound: jnp.ndarray = field(default_factory=lambda: jnp.array([5e-3, 5e-3, 5e-3, 0.1, 0.1, 0.1]))


jax.tree_util.register_dataclass(EstimatorWeights, data_fields=["Q_v", "Q_fit", "W_fit", "v_bound"],
                                 meta_fields=[])


class Estimate(NamedTuple):
    """Estimator output: the new object pose, its deformation, the twist and the QP solution."""

    g_o: Pose
    X: jnp.ndarray  # (6,) deformation at (ĝ_o⁽ᵗ⁾, g_h⁽ᵗ⁾)
    v_o: jnp.ndarray  # (6,)
    solution: _qp.Solution

    @property
    def ok(self) -> jnp.ndarray:
        return self.solution.ok


def hand_twist(g_prev: Pose, g_now: Pose) -> jnp.ndarray:
    """World-aligned twist (6,) with ``retract(g_prev, v) = g_now``."""
    return jnp.concatenate([g_now.p - g_prev.p, sp.so3_log(sp.mm(g_now.R, g_prev.R.T))])


def deformation_and_jacobian(task: Task, g_o: Pose, g_h: Pose) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(X (6,), J_X (6, 12))``: :func:`cupjax.core.system.deformation` and its Jacobian in closed form.

    Same values as ``system.deformation_jacobian`` (forward-mode AD through ``so3_log``)
    with one ``so3_log``: with ``C = (R_h, p_h + L R_h e_z)``, ``C' = (R_o R_oc, p_o + R_o p_oc)``,
    ``r_oc = R_o p_oc``, ``θ = log(R_hᵀ R_C')`` and world-aligned twists per step:
    ``∂p/∂(δp_o, ω_o, δp_h, ω_h) = R_hᵀ (I, −[r_oc]×, −I, [p_C' − p_h]×)`` and
    ``∂θ/∂ω_o = −∂θ/∂ω_h = J_l(θ)⁻¹ R_hᵀ`` (``docs/performance.md`` §Reference).
    Units: X in m, rad; J_X per m and rad of the twists."""
    RT = g_h.R.T
    p_C = g_h.p + g_h.R[:, 2] * task.gripper_length
    R_c = sp.mm(g_o.R, task.oc_R)
    r_oc = sp.mv(g_o.R, task.oc_p)
    p_c = g_o.p + r_oc
    th = sp.so3_log(sp.mm(RT, R_c))
    X = jnp.concatenate([sp.mv(RT, p_c - p_C), th])
    Jli = sp.mm(sp.so3_left_jacobian_inv(th), RT)
    Z = jnp.zeros((3, 3), RT.dtype)
    top = jnp.concatenate([RT, -sp.mm(RT, sp.hat(r_oc)), -RT, sp.mm(RT, sp.hat(p_c - g_h.p))], 1)
    bot = jnp.concatenate([Z, Jli, Z, -Jli], 1)
    return X, jnp.concatenate([top, bot], 0)


def gravity_gradient6(task: Task, g_o: Pose) -> jnp.ndarray:
    """∂(m g h)/∂v_o (6,) in closed form: ``m g (0, 0, 1, c_y, −c_x, 0)``, ``c = R_o com``
    (J per m and rad; ``system.gravity_gradient`` without its zero hand part)."""
    c = sp.mv(g_o.R, task.com)
    z = jnp.zeros((), c.dtype)
    return task.mass * S.GRAVITY * jnp.stack([z, z, jnp.ones((), c.dtype), c[1], -c[0], z])


def env_velocity_rows(task: Task, g_o: Pose, anchors: ArrayLike=None) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Contact-mode velocity constraints on v_o: ``A_eq v_o = b_eq`` and ``C_ge v_o ≥ 0``.

    Sticking: the contact point's displacement is zero (3 rows, contact axes);
    sliding along s: zero normal and cross displacement (2 rows), ``s·Δ ≥ 0`` (1 row).
    anchors: optional (nc, 3) world positions where the contact points should be
    (the sticking points' initial positions); ``b_eq`` then removes the drift that the
    first-order retraction accumulates (normal direction only for sliding contacts).
    """
    J = S.env_jacobian(task, g_o).reshape(task.n_contacts, 3, 6)
    if anchors is None:
        drift = jnp.zeros((task.n_contacts, 3))
    else:
        Rc = S.env_frames(task)
        drift = sp.mv(jnp.swapaxes(Rc, -1, -2), S.env_points_world(task, g_o) - anchors)
    # row blocks sliced from one array each (one concatenate, not a kernel per scalar)
    nd = -drift
    eq, rhs, ge = [], [], []
    for i, mode in enumerate(task.env_modes):
        if mode == SLIDING:
            s = task.slide_dirs[i]
            eq += [J[i, 2:3], (s[0] * J[i, 1] - s[1] * J[i, 0])[None]]  # normal; across s: (−s_y, s_x)·J_t
            rhs += [nd[i, 2:3], jnp.zeros(1, nd.dtype)]
            ge.append((s[0] * J[i, 0] + s[1] * J[i, 1])[None])
        else:
            eq.append(J[i])
            rhs.append(nd[i])
    A = jnp.concatenate(eq, 0) if eq else jnp.zeros((0, 6))
    b = jnp.concatenate(rhs, 0) if rhs else jnp.zeros((0,))
    C = jnp.concatenate(ge, 0) if ge else jnp.zeros((0, 6))
    return A, b, C


BOX_CORNERS = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], float)


def table_rows(task: Task, g_o: Pose, slack: float = 1e-4) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Non-penetration of the table by the box's 8 corners: ``C v_o ≥ lo`` (8 rows).

    ``C`` holds the corners' height gradients, ``lo = z_table − z_corner − slack``; the
    slack (m) keeps the rows of the corners already on the table (the pivot corners,
    held by the equality rows) from fighting the equalities through round-off."""
    r = sp.mv(g_o.R, BOX_CORNERS * task.half_sizes)  # world offsets (8, 3)
    Jz = _contacts.point_velocity_jacobian(r)[:, 2, :]
    lo = task.table_z - (g_o.p[2] + r[:, 2]) - slack
    return Jz, lo


def env_velocity_rank(task: Task) -> int:
    """Structural rank of :func:`env_velocity_rows` (concrete task; outside jit)."""

    A, _, _ = env_velocity_rows(task, jax.device_get(task.initial_object_pose()))
    return int(np.linalg.matrix_rank(np.asarray(A), tol=1e-9)) if A.shape[0] else 0


def estimation_qp(task: Task, K: ArrayLike, X_knn: ArrayLike, W: ArrayLike, g_o_prev: Pose, g_h_prev: Pose, g_h: Pose,
                  weights: EstimatorWeights, mode: str = "energy", eq_rank: int | None = None, anchors: ArrayLike=None) -> _qp.QP:
    """Build the estimation QP in v_o (6,).  Returns ``(qp, v_h, X_prev)``."""
    if mode not in MODES:
        raise ValueError(f"estimator mode must be one of {MODES}, got {mode!r}")
    v_h = hand_twist(g_h_prev, g_h)
    X_prev, J = deformation_and_jacobian(task, g_o_prev, g_h_prev)
    Jo, Jh = J[:, :6], J[:, 6:]
    Ks = 0.5 * (K + K.T)
    d = X_knn - X_prev
    # small products elementwise (sp.mm / sp.mv): fused, no dot kernels
    dXh = sp.mv(Jh, v_h)  # deformation change from the hand alone
    grav = gravity_gradient6(task, g_o_prev)
    JoT = Jo.T
    if mode == "energy":
        F = sp.mv(S.conjugate_force_map(X_prev), W)
        KJ = sp.mm(Ks, Jo)
        P = sp.mm(JoT, KJ) + 2.0 * jnp.diag(weights.Q_v)
        q = grav + sp.mv(JoT, F + sp.mv(Ks, dXh - d))
    elif mode == "paper":
        KJ = sp.mm(Ks, Jo)
        P = sp.mm(JoT, KJ) + 2.0 * jnp.diag(weights.Q_v)
        q = grav + sp.mv(JoT, W + sp.mv(Ks, dXh))
    else:  # fit
        WJ = weights.W_fit[:, None] * Jo
        P = 2.0 * (jnp.diag(weights.Q_fit) + sp.mm(JoT, WJ))
        q = 2.0 * sp.mv(JoT, weights.W_fit * (dXh - d))
    A_eq, b_eq, C_ge = env_velocity_rows(task, g_o_prev, anchors)
    C_t, lo_t = table_rows(task, g_o_prev)
    C = jnp.concatenate([C_ge, C_t, jnp.eye(6)], 0)
    lo = jnp.concatenate([jnp.zeros(C_ge.shape[0]), lo_t, -weights.v_bound])
    hi = jnp.concatenate([jnp.full(C_ge.shape[0] + C_t.shape[0], jnp.inf), weights.v_bound])
    sides = "l" * (C_ge.shape[0] + C_t.shape[0]) + "b" * 6
    qp = _qp.QP.make(P, q, A_eq, b_eq, C, lo, hi, x_scale=V_SCALE, eq_rank=eq_rank, sides=sides)
    return qp, v_h, X_prev


def estimate(task: Task, K: ArrayLike, X_knn: ArrayLike, W: ArrayLike, g_o_prev: Pose, g_h_prev: Pose, g_h: Pose,
             weights: EstimatorWeights, mode: str = "energy", backend: Any=None, init: Any=None,
             eq_rank: int | None = None, anchors: ArrayLike=None) -> Estimate:
    """Solve the estimation QP and retract: ĝ_o⁽ᵗ⁾ = retract(ĝ_o⁽ᵗ⁻¹⁾, v_o).

    K (6, 6) and X_knn (6,) come from ``cup.local_fit(W)``; W (6,) is the measured
    wrench in C (N, N·m).  ``eq_rank``: static rank of the contact rows (see
    :func:`env_velocity_rank`; None = full row rank); ``anchors`` (nc, 3): see
    :func:`env_velocity_rows`."""
    qp, _, _ = estimation_qp(task, K, X_knn, W, g_o_prev, g_h_prev, g_h, weights, mode, eq_rank, anchors)
    sol = _qp.solve(qp, backend, init)
    v_o = jnp.where(jnp.all(jnp.isfinite(sol.x)), sol.x, 0.0)
    g_o = sp.retract(g_o_prev, v_o)
    return Estimate(g_o, S.deformation(task, g_o, g_h), v_o, sol)
