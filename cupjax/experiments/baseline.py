"""Open-loop trajectory-optimisation baseline (paper §7.4, DESIGN.md §3).

Given the desired object trajectory (a :class:`~cupjax.core.plan.TiltPlan`: the object
rotated about its pivot edge by θ_t at step t), the baseline

1. plans the contact wrenches of **every** step by maximising the robustness margin of
   Hou & Mason 2019 — one QP per step, all T steps in one ``vmap``-ed, jitted solve::

       maximise   s − ½ ε ‖λ / λ_scale‖² − ½ ε_s s²
       subject to T_o(g_o,t) λ + G_o(g_o,t) = 0                    object equilibrium
                  â_kᵀ f_i + w_fric s ≤ 0      k = 1..8, each i     friction-octagon distance
                  f_i,n − f_min ≥ w_normal s                      normal-force margin
                  Â_seal λ_c + w_seal s ≤ b̂_seal                  seal margin

   with λ = (f_1 … f_nc, λ_c) (env forces on the object in their contact frames, N; the
   cup's wrench on the object at C' in C' axes, N, N·m).  The rows â_k are the octagon
   rows (:func:`cupjax.core.contacts.friction_octagon`) normalised to unit length, so
   ``−â_kᵀ f`` is the Euclidean distance (N) of f from face k of the cone; the seal rows
   of :func:`cupjax.core.seal.constraints` are normalised so that ``b̂ − Â λ_c`` is the distance
   (N, torques scaled by the seal's length scale) to each face.  So s (N) is the smallest
   (weighted) distance of the plan from any boundary: friction cone, minimum normal
   force, seal.  ε (small) makes the solution unique (smallest wrenches among the
   max-margin ones), so the plan is a continuous function of the step's data.

2. inverts the local cup model for each planned λ_c: W = T_c(X)⁻¹ λ_c (the wrench the
   object exerts on the cup, at C in C axes; ``system.cup_wrench_map``) and
   X = X_kNN(W) (``cup.local_fit(W)``), iterated to a fixed point from X = X_kNN(−λ_c);

3. derives the flange pose g_h = g_C' · D(X)⁻¹ · g_hc⁻¹ with g_C' = g_o · g_oc and
   D(X) = ``spatial.deformation_pose(X)`` (C' in C), g_hc = (I, (0, 0, L)).

:func:`plan_open_loop` is the pure core (jit it; the cup model is a pytree argument).
:func:`run_open_loop` is the imperative shell: it sends the flange poses to the MuJoCo
plant one per control period with no feedback and returns an :class:`OpenLoopResult`
whose ``summary()`` has the keys of :meth:`cupjax.experiments.tilt.TiltResult.summary` plus
``offline_s``.  Derivation and timing: ``docs/baseline.md``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from cupjax.core import contacts as _contacts
from cupjax.core import qp as _qp
from cupjax.core import seal as _seal
from cupjax.core import spatial as sp
from cupjax.core import system as S
from cupjax.core.control import LC_SCALE
from cupjax.core.plan import TiltPlan
from cupjax.core.spatial import Pose
from cupjax.core.task import SLIDING, Task
from cupjax.experiments.config import (
    controller_cup,
    controller_dataset,
    controller_seal,
    make_scenario,
    make_task,
)
from cupjax.experiments.tilt import TiltResult, plot_tilt
from cupjax.sim import MujocoPlant

__all__ = ["BaselineWeights", "OpenLoopPlan", "object_trajectory", "margin_qp", "plan_wrenches", "invert_cup",
           "flange_pose", "plan_open_loop", "approach_poses", "margins", "OpenLoopResult", "run_open_loop", "plot_open_loop"]


@dataclass(frozen=True)
class BaselineWeights:
    """Settings of the margin QP (SI).

    f_min: minimum env normal force (N) the normal-force margin is measured from.
    w_fric, w_normal, w_seal: weights of s in each margin group (–): a constraint group
      with weight w must keep a distance ≥ w·s (N).
    s_cap: the margin asked for (N): s ≤ s_cap; beyond it the plan is made gentle instead.
    eps_cup: weight (N/J) of the cup's elastic energy ½ λ_cᵀ K₀⁻¹ λ_c (K₀ the local stiffness
      at W = 0); eps_env: weight (1/N) of ½‖f‖² of the env forces; eps_s: of ½ s² (1/N).
    inv_iters: Newton iterations of the cup inversion; inv_tol: its accepted residual
      max(|Δf| (N), |Δτ| / 0.01 m) of the cup wrench it reproduces.
    """

    f_min: jnp.ndarray = field(default_factory=lambda: jnp.asarray(0.05))
    w_fric: jnp.ndarray = field(default_factory=lambda: jnp.asarray(1.0))
    w_normal: jnp.ndarray = field(default_factory=lambda: jnp.asarray(1.0))
    w_seal: jnp.ndarray = field(default_factory=lambda: jnp.asarray(1.0))
    s_cap: jnp.ndarray = field(default_factory=lambda: jnp.asarray(0.25))
    eps_cup: jnp.ndarray = field(default_factory=lambda: jnp.asarray(0.1))
    eps_env: jnp.ndarray = field(default_factory=lambda: jnp.asarray(1e-3))
    eps_s: jnp.ndarray = field(default_factory=lambda: jnp.asarray(1e-3))
    inv_tol: jnp.ndarray = field(default_factory=lambda: jnp.asarray(0.02))
    inv_iters: int = 8


jax.tree_util.register_dataclass(
    BaselineWeights, data_fields=["f_min", "w_fric", "w_normal", "w_seal", "s_cap", "eps_cup", "eps_env", "eps_s", "inv_tol"],
    meta_fields=["inv_iters"])


class OpenLoopPlan(NamedTuple):
    """The offline plan, one row per plan step t = 0..T (SI).

    angles (T+1,) rad; obj_p (T+1, 3) m, obj_R (T+1, 3, 3): planned object poses (world);
    lam (T+1, 3 nc + 6): planned λ (env forces in contact frames, N; λ_c at C' in C' axes);
    margin (T+1,) N: the achieved s; W (T+1, 6): cup wrench (on the cup, at C, C axes);
    X (T+1, 6): cup deformation (m, rad); hand_p (T+1, 3) m, hand_q (T+1, 4) w-first:
    flange poses; qp_status (T+1,) int (1 = solved); inv_residual (T+1,): after the last
    Newton iteration, max(|Δf| N, |Δτ|/0.01 m) of the reproduced cup wrench; ok (T+1,) bool.
    """

    angles: jnp.ndarray
    obj_p: jnp.ndarray
    obj_R: jnp.ndarray
    lam: jnp.ndarray
    margin: jnp.ndarray
    W: jnp.ndarray
    X: jnp.ndarray
    hand_p: jnp.ndarray
    hand_q: jnp.ndarray
    qp_status: jnp.ndarray
    inv_residual: jnp.ndarray
    ok: jnp.ndarray


def object_trajectory(task: Task, angles: jnp.ndarray) -> Pose:
    """Object poses (batched Pose, (T, 3, 3), (T, 3)) rotated from the initial pose by
    ``angles`` (rad) about the pivot axis (world, through env contact 1)."""
    g0 = task.initial_object_pose()
    axis = S.pivot_axis(task)
    c = sp.pose_apply(g0, task.env_points[0])

    def one(th):
        R = sp.so3_exp(th * axis)
        return Pose(R @ g0.R, c + R @ (g0.p - c))

    return jax.vmap(one)(jnp.asarray(angles))


def _n_lam(task: Task) -> int:
    return 3 * task.n_contacts + 6


def margin_qp(task: Task, g_o: Pose, weights: BaselineWeights, compliance: jnp.ndarray) -> _qp.QP:
    """The margin QP of one step (module doc) in x = (λ, s); n = 3 nc + 7.
    compliance: K₀⁻¹ (6, 6) of the cup (SI) for the elastic-energy regulariser."""
    nc = task.n_contacts
    nl = _n_lam(task)
    n = nl + 1
    lam_scale = jnp.concatenate([jnp.ones(3 * nc), LC_SCALE])
    Cc = 0.5 * (compliance + compliance.T)
    P = jnp.zeros((n, n)).at[:3 * nc, :3 * nc].set(weights.eps_env * jnp.eye(3 * nc))
    P = P.at[3 * nc:nl, 3 * nc:nl].set(weights.eps_cup * Cc).at[-1, -1].set(weights.eps_s)
    q = jnp.zeros(n).at[-1].set(-1.0)
    A_eq = jnp.zeros((6, n)).at[:, :nl].set(S.object_wrench_map(task, g_o))
    b_eq = -S.gravity_wrench(task, g_o)
    rows, lo, hi = [], [], []
    octa = _contacts.friction_octagon(task.mu)
    octa = octa / jnp.linalg.norm(octa, axis=1, keepdims=True)
    for i, mode in enumerate(task.env_modes):
        sl = slice(3 * i, 3 * i + 3)
        if mode == SLIDING:  # on the cone edge opposing the motion: f_t = −μ f_n s (equality)
            sdir = task.slide_dirs[i]
            blk = jnp.concatenate([jnp.eye(2), (task.mu * sdir)[:, None]], 1)
            A_eq = jnp.concatenate([A_eq, jnp.zeros((2, n)).at[:, sl].set(blk)], 0)
            b_eq = jnp.concatenate([b_eq, jnp.zeros(2)])
        else:
            rows.append(jnp.zeros((8, n)).at[:, sl].set(octa).at[:, -1].set(weights.w_fric))
            lo.append(jnp.full(8, -jnp.inf))
            hi.append(jnp.zeros(8))
        # f_n − w s ≥ f_min
        rows.append(jnp.zeros((1, n)).at[0, 3 * i + 2].set(1.0).at[0, -1].set(-weights.w_normal))
        lo.append(jnp.broadcast_to(weights.f_min, (1,)))
        hi.append(jnp.full(1, jnp.inf))
    rows.append(jnp.zeros((1, n)).at[0, -1].set(1.0))  # s ≤ s_cap
    lo.append(jnp.full(1, -jnp.inf))
    hi.append(jnp.broadcast_to(weights.s_cap, (1,)))
    A_s, b_s = _seal.constraints(task.seal)
    rows.append(jnp.zeros((A_s.shape[0], n)).at[:, 3 * nc:nl].set(A_s).at[:, -1].set(weights.w_seal))
    lo.append(jnp.full(A_s.shape[0], -jnp.inf))
    hi.append(b_s)
    C = jnp.concatenate(rows, 0)
    x_scale = jnp.concatenate([lam_scale, jnp.ones(1)])
    n_slide = sum(m == SLIDING for m in task.env_modes)
    return _qp.QP.make(P, q, A_eq, b_eq, C, jnp.concatenate(lo), jnp.concatenate(hi), x_scale=x_scale,
                       eq_rank=6 + 2 * n_slide)


def margins(task: Task, lam: jnp.ndarray, weights: BaselineWeights | None = None) -> dict:
    """The margins of a plan λ (…, 3 nc + 6), computed directly (not from the solver), N:
    ``friction`` (…, nc) distance of each env force from its octagon cone boundary (min over
    faces), ``normal`` (…, nc) f_n − f_min, ``seal`` (…,) :func:`cupjax.core.seal.margin` of λ_c."""
    weights = BaselineWeights() if weights is None else weights
    nc = task.n_contacts
    f = lam[..., :3 * nc].reshape(lam.shape[:-1] + (nc, 3))
    octa = _contacts.friction_octagon(task.mu)
    octa = octa / jnp.linalg.norm(octa, axis=1, keepdims=True)
    fric = jnp.min(-jnp.einsum("kj,...cj->...ck", octa, f), axis=-1)
    return {"friction": fric, "normal": f[..., 2] - weights.f_min, "seal": _seal.margin(task.seal, lam[..., 3 * nc:])}


def plan_wrenches(task: Task, g_o: Pose, weights: BaselineWeights, compliance: jnp.ndarray,
                  backend: Any = None) -> tuple:
    """Solve the margin QP at every pose of the batched ``g_o`` (T, …) in one vmap.
    Returns (λ (T, 3 nc + 6), s (T,), status (T,))."""
    backend = _qp.InteriorPointBackend(iters=40) if backend is None else backend

    def one(R, p):
        sol = _qp.solve(margin_qp(task, Pose(R, p), weights, compliance), backend)
        return sol.x[:-1], sol.x[-1], sol.status

    return jax.vmap(one)(g_o.R, g_o.p)


_STEPS = np.array([1.0, 0.5, 0.25, 0.1])  # Newton line-search candidates
_RES_SCALE = np.array([1.0, 1.0, 1.0, 100.0, 100.0, 100.0])  # λ_c residual in N and (N·m)/0.01 m


def _lam_residual(cup, W, lam_c):
    """(K, X, r) with r = T_c(X(W)) W − λ_c (…, 6) at wrench(es) W."""
    K, X = cup.local_fit(W)
    r = jnp.einsum("...ij,...j->...i", jax.vmap(S.cup_wrench_map)(X.reshape(-1, 6)).reshape(X.shape + (6,)), W)
    return K, X, r - lam_c


def invert_cup(cup, lam_c: jnp.ndarray, iters: int = 8) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Deformation X (T, 6) (m, rad) and cup wrench W (T, 6) (on the cup at C, C axes) at which
    the cup exerts ``lam_c`` (T, 6) (on the object at C', C' axes): solves
    ``T_c(X(W)) W = λ_c`` with ``(K, X(W)) = cup.local_fit(W)`` by Newton's method in W
    (``∂λ_c/∂X = system.contact_wrench_stiffness``, ΔW = K ΔX) from W = −λ_c, with a line
    search over the step lengths ``_STEPS`` (the kNN model is only piecewise smooth).
    Also returns the final residual max(|Δf| (N), |Δτ| / 0.01 m) of ``T_c(X) W − λ_c``."""
    T = lam_c.shape[0]
    n_s = _STEPS.shape[0]

    def res_norm(r):
        return jnp.max(jnp.abs(r * _RES_SCALE), axis=-1)

    def body(W, _):
        K, X, r = _lam_residual(cup, W, lam_c)
        Kl = jax.vmap(lambda X_, W_, K_: S.contact_wrench_stiffness(X_, W_, 0.5 * (K_ + K_.T)))(X, W, K)
        dX = -jnp.linalg.solve(Kl, r[..., None])[..., 0]
        dX = jnp.where(jnp.all(jnp.isfinite(dX), -1, keepdims=True), dX, 0.0)
        dW = jnp.einsum("tij,tj->ti", K, dX)
        cand = W[:, None] + _STEPS[None, :, None] * dW[:, None]  # (T, n_s, 6)
        _, _, rc = _lam_residual(cup, cand.reshape(-1, 6), jnp.repeat(lam_c, n_s, 0))
        nc = res_norm(rc).reshape(T, n_s)
        best = jnp.argmin(nc, axis=1)
        better = nc[jnp.arange(T), best] < res_norm(r)
        Wn = jnp.where(better[:, None], cand[jnp.arange(T), best], W)
        return Wn, None

    W, _ = jax.lax.scan(body, -lam_c, None, length=iters)
    _, X, r = _lam_residual(cup, W, lam_c)
    return X, W, res_norm(r)


def flange_pose(task: Task, g_o: Pose, X: jnp.ndarray) -> Pose:
    """g_h = g_o · g_oc · D(X)⁻¹ · g_hc⁻¹ (world), for one step or batched."""
    g_c1 = Pose(g_o.R @ task.oc_R, jnp.einsum("...ij,j->...i", g_o.R, task.oc_p) + g_o.p)
    g_C = sp.pose_compose(g_c1, sp.pose_inverse(sp.deformation_pose(X)))
    L = jnp.asarray(task.gripper_length, float)
    return Pose(g_C.R, g_C.p - L * g_C.R[..., :, 2])


def plan_open_loop(task: Task, cup, plan: TiltPlan, weights: BaselineWeights | None = None,
                   backend: Any = None) -> OpenLoopPlan:
    """The whole offline plan (pure; ``jax.jit`` it with ``backend`` static).

    task: the nominal task; cup: a model with ``local_fit(W) -> (K, X)`` (batched; e.g.
    :class:`cupjax.core.cup.LocalLinearCup` or :class:`cupjax.core.system.LinearCup`); plan: the tilt
    angles per step (rad)."""
    weights = BaselineWeights() if weights is None else weights
    g_o = object_trajectory(task, plan.angles)
    K0 = cup.local_fit(jnp.zeros(6))[0]
    lam, s, status = plan_wrenches(task, g_o, weights, jnp.linalg.inv(0.5 * (K0 + K0.T)), backend)
    nl = 3 * task.n_contacts
    X, W, res = invert_cup(cup, lam[:, nl:], weights.inv_iters)
    g_h = flange_pose(task, g_o, X)
    q = jax.vmap(sp.matrix_to_quat)(g_h.R)
    ok = (status == _qp.SOLVED) & (s > 0) & (res < weights.inv_tol) & jnp.all(jnp.isfinite(g_h.p), -1)
    return OpenLoopPlan(plan.angles, g_o.p, g_o.R, lam, s, W, X, g_h.p, q, status, res, ok)


# ------------------------------------------------------------------------------------------------
# imperative shell: the open loop on the MuJoCo plant


@dataclass
class OpenLoopResult:
    """A :class:`cupjax.experiments.tilt.TiltResult` plus the plan and the offline timing (s)."""

    tilt: Any  # TiltResult
    plan: OpenLoopPlan
    offline_s: float

    def summary(self) -> dict:
        s = self.tilt.summary()
        s["offline_s"] = float(self.offline_s)
        s["plan_steps"] = int(np.asarray(self.plan.ok).shape[0])
        s["plan_ok_steps"] = int(np.sum(np.asarray(self.plan.ok)))
        s["plan_min_margin_N"] = float(np.min(np.asarray(self.plan.margin)))
        return s


def _compiled_planner(task, cup, plan, weights):
    fn = jax.jit(plan_open_loop)
    t0 = time.perf_counter()
    out = fn(task, cup, plan, weights)
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t0
    return fn, compile_s


def approach_poses(p0, q0, p1, q1, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` flange poses (positions (n, 3) m, w-first quaternions (n, 4)) from (p0, q0) to
    (p1, q1) inclusive: straight line, rotation about one axis (geodesic), equal steps."""
    R0 = np.asarray(sp.quat_to_matrix(jnp.asarray(q0)))
    R1 = np.asarray(sp.quat_to_matrix(jnp.asarray(q1)))
    w = np.asarray(sp.so3_log(jnp.asarray(R1 @ R0.T)))
    a = np.arange(1, n + 1) / n
    ps = np.asarray(p0)[None] + a[:, None] * (np.asarray(p1) - np.asarray(p0))[None]
    qs = np.stack([np.asarray(sp.matrix_to_quat(sp.so3_exp(jnp.asarray(ai * w)) @ R0)) for ai in a])
    return ps, qs


def run_open_loop(cfg, progress: bool = False, cup=None, weights: BaselineWeights | None = None,
                  n_steps: int | None = None, approach_steps: int = 5) -> OpenLoopResult:
    """Plan offline, then execute on the MuJoCo plant with no feedback (``cfg``: a
    :class:`cupjax.experiments.config.TiltConfig`; only the scenario, plan, dataset and k fields
    are used).  ``n_steps`` truncates the execution (tests).

    The plant starts at the scenario's start flange pose; the first ``approach_steps``
    control periods move it in equal steps to the plan's pose at θ = 0 (planned angle 0),
    then the plan's poses 1..T follow, then the last pose is held ``cfg.settle_steps``.

    The open loop has no estimator: its belief is the plan, so ``est_tilt`` is the planned
    angle and ``max_abs_estimation_error_deg`` is the execution error |plan − truth|.
    ``compile_s`` is the planner's compile time; ``step_ms`` the host time per command."""

    t_wall = time.perf_counter()
    weights = BaselineWeights() if weights is None else weights
    sc = make_scenario(cfg)
    dataset = controller_dataset(cfg)
    task = make_task(sc, controller_seal(cfg), seal_data=cfg.seal_data, dataset=dataset)
    cup = controller_cup(cfg) if cup is None else cup
    plan = TiltPlan.make(goal_deg=float(cfg.goal_deg), rate_deg=float(cfg.rate_deg))
    fn, compile_s = _compiled_planner(task, cup, plan, weights)
    t0 = time.perf_counter()
    pl = fn(task, cup, plan, weights)
    jax.block_until_ready(pl)
    offline_s = time.perf_counter() - t0
    pl = jax.tree_util.tree_map(np.asarray, pl)

    plant = MujocoPlant(sc)
    T = plan.n_steps
    na = int(approach_steps)
    p_start, q_start = sc.start_hand_pose()
    ap, aq = approach_poses(p_start, q_start, pl.hand_p[0], pl.hand_q[0], na) if na > 0 else (
        np.zeros((0, 3)), np.zeros((0, 4)))
    cmd_p = np.concatenate([ap, pl.hand_p[1:], np.repeat(pl.hand_p[-1:], int(cfg.settle_steps), 0)])
    cmd_q = np.concatenate([aq, pl.hand_q[1:], np.repeat(pl.hand_q[-1:], int(cfg.settle_steps), 0)])
    idx = np.concatenate([np.zeros(na, int), np.arange(1, T + 1), np.full(int(cfg.settle_steps), T)])
    if n_steps is not None:
        cmd_p, cmd_q, idx = cmd_p[:int(n_steps)], cmd_q[:int(n_steps)], idx[:int(n_steps)]
    true, fn_, wr, sealed, step_ms, refused = [], [], [], [], [], 0
    bar = None
    if progress:

        bar = tqdm(total=len(idx), desc="open loop", unit="step", leave=False)
    for p_cmd, q_cmd in zip(cmd_p, cmd_q):
        c0 = time.perf_counter()
        ok = plant.robot.command(p_cmd, q_cmd)
        step_ms.append((time.perf_counter() - c0) * 1e3)
        refused += int(not ok)
        plant.advance(sc.control_dt)
        tr = plant.truth()  # evaluation only
        true.append(tr.tilt)
        fn_.append(tr.table_normal_force)
        wr.append(tr.cup_wrench)
        sealed.append(tr.sealed)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    st = np.where(pl.ok[idx], 1, 0)
    res = TiltResult(
        config=cfg,
        true_tilt=np.asarray(true),
        est_tilt=pl.angles[idx],
        plan_tilt=pl.angles[idx],
        cup_wrench=np.asarray(wr).reshape(-1, 6),
        pred_cup_wrench=pl.lam[idx, 3 * task.n_contacts:],
        env_normal=np.asarray(fn_),
        sealed=np.asarray(sealed, bool),
        modes=np.zeros(len(idx), int),
        cmd_p=np.asarray(cmd_p),
        cmd_q=np.asarray(cmd_q),
        est_status=st,
        ctl_status=st,
        step_ms=np.asarray(step_ms),
        compile_s=compile_s,
        loop={"final_state": "OPEN_LOOP", "stop_reason": None if refused == 0 else f"{refused} commands refused"},
        wall_s=time.perf_counter() - t_wall,
        warnings=plant.warnings(),
    )
    return OpenLoopResult(res, pl, offline_s)


def plot_open_loop(result: OpenLoopResult, path):
    """The tilt figure of :func:`cupjax.experiments.tilt.plot_tilt` for the open loop, plus the plan margin."""

    return plot_tilt(result.tilt, path)

