"""The robust control QP (paper §6).

Variables ``x = (v, λ)``: ``v = (v_o, v_h)`` ∈ R¹² (world-aligned twists per step)
and ``λ = (f_1 … f_nc, λ_c)``: the environment contact forces on the object in
their contact frames (N) and the cup's wrench on the object at C' in C' axes
(N, N·m).  Linearised at the estimated current state x̂⁽ᵗ⁾ = (ĝ_o⁽ᵗ⁾, g_h⁽ᵗ⁾).
All forces are those *after* the step (the predicted equilibrium).

Constraints::

    S_v v = v_goal                         goal (plan + estimated state)
    contact modes on v_o (estimate.env_velocity_rows; drift-corrected)
    T_o λ + G_o = 0                        object equilibrium (world axes, about the object origin)
    λ_c = K_λ J_X v + T_c W⁽ᵗ⁾              finger equilibrium (cup; K_λ = ∂λ_c/∂X)
    octagon μ f_n ≥ d_kᵀ f_t, f_n ≥ thr    sticking contacts (sliding: f_t = −μ f_n s)
    A_seal λ_c ≤ b_seal                    cup seal (cupjax.core.seal box or ring)
    |v_h| ≤ v_bound                        per component, m and rad per step

Sign of the finger equilibrium: W is the wrench the object exerts on the cup
(at C, C axes); the cup exerts −W on the object, which at C' in C' axes is
``T_c W = −Ad⁻ᵀ(g_C'C) W``.  After the step ``W ≈ W⁽ᵗ⁾ + K ΔX``, so
``λ_c ≈ T_c W⁽ᵗ⁾ + K_λ ΔX`` with ``K_λ = −Ad⁻ᵀ K − ∂(Ad⁻ᵀ W)/∂X`` (the paper's
``K J_X v + T_c W`` with the action–reaction sign and the frame change made explicit).

Point finger (``finger="point"``, static): a rigid point contact at C' that can
only push: no finger compliance (no finger-equilibrium rows, no elastic energy),
the tip point (the origin of C) moves with the object point C' (3 rows),
``λ_c`` torques are zero (3 rows), ``λ_c,z ≥ 0`` (C' z points into the object)
and the friction octagon with ``mu_finger`` on (λ_c,x, λ_c,y).

Cost: ``ΔE(v) + (ω_h − ω_r)ᵀQ_ω(ω_h − ω_r) + (λ − λ⁽ᵗ⁻¹⁾)ᵀQ_dλ(λ − λ⁽ᵗ⁻¹⁾)
+ vᵀQ_vc v + λᵀQ_λ λ`` with ``ΔE = m g ∇h·v + F⁽ᵗ⁾ᵀJ_X v + ½ vᵀJ_XᵀKJ_X v`` and
``F⁽ᵗ⁾ = Γ(X̂⁽ᵗ⁾) W⁽ᵗ⁾`` (the linearisation point is where W⁽ᵗ⁾ was measured, so
here the measured wrench is the consistent gradient), ``ω_r = rot_gain ·
log(R_h0 R_hᵀ)`` the rotation back towards the initial hand orientation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from cupjax.core import contacts as _contacts
from cupjax.core import estimate as _estimate
from cupjax.core import qp as _qp
from cupjax.core import seal as _seal
from cupjax.core import spatial as sp
from cupjax.core import system as S
from cupjax.core.estimate import V_SCALE, env_velocity_rows
from cupjax.core.spatial import Pose
from cupjax.core.task import SLIDING, Task

__all__ = ["ControlWeights", "ControlResult", "control_qp", "control", "n_variables", "cup_wrench_maps", "LC_SCALE"]

LC_SCALE = np.array([1.0, 1.0, 1.0, 0.02, 0.02, 0.02])  # natural size of λ_c (N, N·m)


@dataclass(frozen=True)
class ControlWeights:
    """Weights and bounds of the control QP (SI; energies in J).

    Q_w: (3,) hand-rotation penalty (J/rad²); rot_gain: fraction of the way back to
    the initial hand orientation asked for per step.
    Q_dl_env: environment force change (J/N²); Q_dl_cup: (6,) cup wrench change (J/N², J/(N·m)²).
    The paper's C_ct "for more stable behavior" (eq. 16); its force weight (1e-2 J/N²) keeps the
    plan from trading a large cup-force change for the elastic energy its local-linear model
    predicts: on a cup whose force curve has a knee (the real cup's: ≈ 0.2 N/mm on the plateau
    beyond 11 mm of compression, ≈ 2–4 N/mm below it, docs/plant.md §3b), a model fitted on
    the plateau under-predicts the release of one 3 mm step more than tenfold and the cup pulls
    where the plan pushes.  The value is the geometric middle of the range in which the analytic
    plant's wooden cube and metal block both tilt (``scripts/control_weight_sweep.py``;
    docs/estimation_control.md, "The wrench-change weight"); the torque weights are 1e-4 J per
    LC_SCALE unit².
    Q_vc: (12,) velocity regularisation (J/m², J/rad²).
    Q_l_env, Q_l_cup: force regularisation (J/N²; (6,) for the cup).
    v_bound: (6,) |v_h| bound per step (m, rad).  f_min: minimum normal force (N).
    seal_margin: distance (N, in the seal's scaled space) the planned cup wrench keeps
    from every seal face (the model's wrench and the true one differ; at 0 the metal
    block's plan rides the seal limit and the true wrench breaks it).
    mu_finger: point-finger friction coefficient.
    """

    Q_w: jnp.ndarray = field(default_factory=lambda: jnp.full(3, 1e-3))
    rot_gain: jnp.ndarray = field(default_factory=lambda: jnp.asarray(0.2))
    Q_dl_env: jnp.ndarray = field(default_factory=lambda: jnp.asarray(1e-4))
    Q_dl_cup: jnp.ndarray = field(default_factory=lambda: jnp.array([1e-2, 1e-2, 1e-2, 0.25, 0.25, 0.25]))
    Q_vc: jnp.ndarray = field(default_factory=lambda: jnp.array([10.0] * 3 + [1e-3] * 3 + [10.0] * 3 + [1e-3] * 3))
    Q_l_env: jnp.ndarray = field(default_factory=lambda: jnp.asarray(1e-5))
    Q_l_cup: jnp.ndarray = field(default_factory=lambda: jnp.array([1e-5, 1e-5, 1e-5, 0.025, 0.025, 0.025]))
    v_bound: jnp.ndarray = field(default_factory=lambda: jnp.array([3e-3, 3e-3, 3e-3, 0.05, 0.05, 0.05]))
    f_min: jnp.ndarray = field(default_factory=lambda: jnp.asarray(0.05))
    seal_margin: jnp.ndarray = field(default_factory=lambda: jnp.asarray(1.0))
    mu_finger: jnp.ndarray = field(default_factory=lambda: jnp.asarray(0.5))


jax.tree_util.register_dataclass(
    ControlWeights,
    data_fields=["Q_w", "rot_gain", "Q_dl_env", "Q_dl_cup", "Q_vc", "Q_l_env", "Q_l_cup", "v_bound", "f_min",
                 "mu_finger", "seal_margin"],
    meta_fields=[],
)


class ControlResult(NamedTuple):
    """v (12,), λ (3 nc + 6,), the commanded hand pose retract(g_h, v_h), the QP solution."""

    v: jnp.ndarray
    lam: jnp.ndarray
    g_h_cmd: Pose
    solution: _qp.Solution

    @property
    def ok(self) -> jnp.ndarray:
        return self.solution.ok


def n_variables(task: Task) -> int:
    return 12 + 3 * task.n_contacts + 6


def control_qp(task: Task, K: ArrayLike, W: ArrayLike, g_o: Pose, g_h: Pose, R_h0: ArrayLike, S_v: ArrayLike, v_goal: ArrayLike, lam_prev: ArrayLike, weights: ControlWeights,
               finger: str = "cup", eq_rank: int | None = None, anchors: ArrayLike=None) -> _qp.QP:
    """Build the control QP (see module doc).  S_v (ng, 12), v_goal (ng,), lam_prev (3 nc + 6,)."""
    if finger not in ("cup", "point"):
        raise ValueError(f"finger must be 'cup' or 'point', got {finger!r}")
    nc = task.n_contacts
    nf = 3 * nc
    n = 12 + nf + 6
    X, JX = _estimate.deformation_and_jacobian(task, g_o, g_h)  # closed form (no jacfwd)
    Ks = 0.5 * (K + K.T)
    dt = JX.dtype

    def place(r, *blocks):
        """A row group (r, n) from ``(first column, block)`` pairs, zeros elsewhere (one
        concatenate instead of a zero matrix and scatters)."""
        parts, c = [], 0
        for c0, blk in sorted(blocks, key=lambda b: b[0]):
            if c0 > c:
                parts.append(jnp.zeros((r, c0 - c), dt))
            parts.append(jnp.asarray(blk, dt).reshape(r, -1))
            c = c0 + parts[-1].shape[1]
        if c < n:
            parts.append(jnp.zeros((r, n - c), dt))
        return jnp.concatenate(parts, 1)

    # ---- cost ------------------------------------------------------------------------
    grav = _estimate.gravity_gradient6(task, g_o)
    w_r = weights.rot_gain * sp.so3_log(sp.mm(R_h0, g_h.R.T))
    z3 = jnp.zeros(3, dt)
    d12 = 2.0 * (weights.Q_vc + jnp.concatenate([jnp.zeros(9, dt), weights.Q_w]))
    P12 = jnp.diag(d12)
    q12 = jnp.concatenate([grav, z3, -2.0 * weights.Q_w * w_r])
    if finger == "cup":
        F = sp.mv(S.conjugate_force_map(X), W)
        KJ = sp.mm(Ks, JX)  # small products elementwise (sp.mm / sp.mv): fused, no dot kernels
        P12 = P12 + sp.mm(JX.T, KJ)
        q12 = q12 + sp.mv(JX.T, F)
    q_dl = jnp.concatenate([jnp.full(nf, weights.Q_dl_env), weights.Q_dl_cup])
    q_l = jnp.concatenate([jnp.full(nf, weights.Q_l_env), weights.Q_l_cup])
    P = jnp.concatenate([jnp.concatenate([P12, jnp.zeros((12, n - 12), dt)], 1),
                         jnp.concatenate([jnp.zeros((n - 12, 12), dt), jnp.diag(2.0 * (q_dl + q_l))], 1)], 0)
    q = jnp.concatenate([q12, -2.0 * q_dl * lam_prev])

    # ---- equalities ------------------------------------------------------------------
    rows, rhs = [], []

    def add(A_rows, b_rows):
        rows.append(A_rows)
        rhs.append(b_rows)

    add(place(S_v.shape[0], (0, S_v)), v_goal)
    A_env, b_env, C_ge = env_velocity_rows(task, g_o, anchors)
    add(place(A_env.shape[0], (0, A_env)), b_env)
    T_o = S.object_wrench_map(task, g_o)
    add(place(6, (12, T_o)), -S.gravity_wrench(task, g_o))
    for i, mode in enumerate(task.env_modes):
        if mode == SLIDING:  # f_t + μ f_n s = 0
            s = task.slide_dirs[i]
            blk = jnp.concatenate([jnp.eye(2), (task.mu * s)[:, None]], 1)
            add(place(2, (12 + 3 * i, blk)), jnp.zeros(2))
    if finger == "cup":
        T_c, Kl = cup_wrench_maps(X, W, Ks)
        add(place(6, (0, -sp.mm(Kl, JX)), (12 + nf, jnp.eye(6))), sp.mv(T_c, W))
    else:
        add(place(3, (12 + nf + 3, jnp.eye(3))), jnp.zeros(3))
        tip_h = S.cup_frame(task, g_h).p
        tip_o = S.contact_frame(task, g_o).p
        Jh = _contacts.point_velocity_jacobian(tip_h - g_h.p)
        Jo = _contacts.point_velocity_jacobian(tip_o - g_o.p)
        add(place(3, (0, -Jo), (6, Jh)), tip_o - tip_h)  # also closes any gap between the two points
    A_eq = jnp.concatenate(rows, 0)
    b_eq = jnp.concatenate(rhs, 0)

    # ---- inequalities (l ≤ C x ≤ u) -------------------------------------------------
    crow, lo, hi, sides = [], [], [], []

    def ineq(Cr, l, u):
        crow.append(Cr)
        lo.append(jnp.broadcast_to(l, (Cr.shape[0],)))
        hi.append(jnp.broadcast_to(u, (Cr.shape[0],)))
        # which sides are finite is known here, statically (QP.sides)
        inf_u = isinstance(u, float) and u == float("inf")
        inf_l = isinstance(l, float) and l == -float("inf")
        side = "l" if inf_u else "u" if inf_l else "b"
        sides.append(side * Cr.shape[0])

    if C_ge.shape[0]:
        ineq(place(C_ge.shape[0], (0, C_ge)), 0.0, jnp.inf)
    oct_ = _contacts.friction_octagon(task.mu)
    nrm = _contacts.normal_force_row()
    for i, mode in enumerate(task.env_modes):
        if mode != SLIDING:
            ineq(place(8, (12 + 3 * i, oct_)), -jnp.inf, 0.0)
        ineq(place(1, (12 + 3 * i, nrm[None])), weights.f_min, jnp.inf)
    if finger == "cup":
        A_s, b_s = _seal.constraints(task.seal)
        ineq(place(A_s.shape[0], (12 + nf, A_s)), -jnp.inf, b_s - weights.seal_margin)
    else:
        ineq(place(8, (12 + nf, _contacts.friction_octagon(weights.mu_finger))), -jnp.inf, 0.0)
        ineq(place(1, (12 + nf, nrm[None])), 0.0, jnp.inf)
    ineq(place(6, (6, jnp.eye(6))), -weights.v_bound, weights.v_bound)
    C = jnp.concatenate(crow, 0)
    l = jnp.concatenate(lo, 0)
    u = jnp.concatenate(hi, 0)
    x_scale = jnp.concatenate([V_SCALE, V_SCALE, jnp.ones(nf), LC_SCALE])
    return _qp.QP.make(P, q, A_eq, b_eq, C, l, u, x_scale=x_scale, eq_rank=eq_rank, sides="".join(sides))


def cup_wrench_maps(X: ArrayLike, W: ArrayLike, Ks: ArrayLike) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(T_c, ∂λ_c/∂X)`` in closed form (``system.cup_wrench_map`` and
    ``system.contact_wrench_stiffness``): with ``R = exp(θ)``, ``T_c = −Ad⁻ᵀ(g_C'C)``,
    ``Ad⁻ᵀ W = (Rᵀf, Rᵀ(τ − p × f))`` and ``∂(Rᵀa)/∂θ = Rᵀ[a]× J_l(θ)``:
    ``∂λ_c/∂X = −Ad⁻ᵀ K − [[0, Rᵀ[f]× J_l], [Rᵀ[f]×, Rᵀ[τ − p×f]× J_l]]``.
    Units: λ_c, W in N, N·m; X in m, rad."""
    p, th = X[:3], X[3:]
    RT = sp.so3_exp(th).T
    f, tau = W[:3], W[3:]
    Jl = sp.so3_left_jacobian(th)
    Z = jnp.zeros((3, 3), X.dtype)
    ad = jnp.concatenate([jnp.concatenate([RT, Z], 1), jnp.concatenate([-sp.mm(sp.hat(sp.mv(RT, p)), RT), RT], 1)], 0)
    RTf = sp.mm(RT, sp.hat(f))
    geo = jnp.concatenate([jnp.concatenate([Z, sp.mm(RTf, Jl)], 1),
                           jnp.concatenate([RTf, sp.mm(sp.mm(RT, sp.hat(tau - sp.cross(p, f))), Jl)], 1)], 0)
    return -ad, -sp.mm(ad, Ks) - geo


def control_eq_rank(task: Task, n_goal: int, env_rank: int) -> int:
    """Structural rank of the control QP's equalities (goal rows independent of the contacts)."""
    n_slide = sum(m == SLIDING for m in task.env_modes)
    return n_goal + env_rank + 6 + 2 * n_slide + 6


def control(task: Task, K: ArrayLike, W: ArrayLike, g_o: Pose, g_h: Pose, R_h0: ArrayLike, S_v: ArrayLike, v_goal: ArrayLike, lam_prev: ArrayLike, weights: ControlWeights,
            finger: str = "cup", backend: Any=None, init: Any=None, eq_rank: int | None = None, anchors: ArrayLike=None) -> ControlResult:
    """Solve the control QP; the command is ``retract(g_h, v_h)`` (only meaningful if ``ok``)."""
    qp = control_qp(task, K, W, g_o, g_h, R_h0, S_v, v_goal, lam_prev, weights, finger, eq_rank, anchors)
    sol = _qp.solve(qp, backend, init)
    x = jnp.where(jnp.all(jnp.isfinite(sol.x)), sol.x, 0.0)
    v, lam = x[:12], x[12:]
    return ControlResult(v, lam, sp.retract(g_h, v[6:]), sol)
