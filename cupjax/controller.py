"""The jitted estimation–control step: ``init(params, obs0)`` and ``step(params, state, obs)``.

One step (pure JAX, compiled once, vmap-able, differentiable where smooth):

1. the wrist wrench (flange frame) → W in C (``system.flange_to_cup_wrench``);
2. the local cup model at W: ``K, X' = params.cup.local_fit(W)``;
3. the estimation QP (``cupjax.estimate``) → ĝ_o⁽ᵗ⁾;
4. the plan goal from the *estimated* tilt (``cupjax.plan.tilt_goal``);
5. the control QP (``cupjax.control``) → v_h, command ``retract(g_h⁽ᵗ⁾, v_h)``.

Fault logic (``docs/estimation_control.md`` §Faults).  A step is *good* when the
wrench is valid (flag set, finite, within ``wrench_limit``), the hand pose is
finite and within ``MAX_HAND_JUMP_M`` (20 mm) of the last good one, both QPs are
SOLVED and validated, and the command is finite.

* good → mode RUN, the command is the control QP's; it becomes the last safe command.
* not good → mode HOLD: the last safe command again, for at most ``max_hold``
  consecutive cycles; then STOP (latched; ``valid`` false, the pose is the last
  safe one).  The unconstrained or failed command is never output.
* preload (plan step 0 only, cup finger): before the object can move the cup must
  already carry the wrench that balances it on the pivot edge.  A light block needs
  little and the first control QP reaches it; a heavy one (the metal block: ≈ 0.26 N·m
  about the pivot) needs millimetres of shear and tens of degrees of bending, far beyond
  one step's ``v_bound``, so the first control QP is infeasible.  While the control QP
  is infeasible or unconverged at step 0 (not for an INVALID solve, nor a bad estimate)
  the step servoes the cup towards ``preload_X`` (:func:`preload_target`: a recorded
  sample whose wrench tips the object inside the seal, computed once in
  :meth:`ControllerParams.make`): ``ΔX = preload_gain · (preload_X − X_knn(W))`` — a
  secant step on the cup model's own inverse map, so the servo converges where the
  *measured* wrench reaches the target's even though one local stiffness extrapolates
  badly over such a deformation — then the hand twist that makes ΔX with the object
  still, scaled onto ``v_bound``.  The object rests on its whole bottom face meanwhile
  (the estimator's table rows keep it from sinking).  The plan starts at the first
  feasible control QP; more than ``max_preload`` preload steps count as bad steps.
* height observer (``init_height="observe"``, the default): after each good, sealed step
  :func:`height_update` refines the table height δ̂ and the contact point's offset ε̂ along
  the face normal from where the cup model puts the contact point; the next step's
  estimator and control QP use them (``docs/estimation_control.md`` §7).
* vacuum lost (``obs.sealed`` false) → BACKOFF (latched): stop tilting and retreat
  ``backoff`` (m) along the cup axis, away from the object, from the hand pose at
  the moment of the loss.
The plan index advances only on good steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import functools

import jax
import jax.numpy as jnp

from cupjax import control as _control
from cupjax import estimate as _estimate
from cupjax import qp as _qp
from cupjax import seal as _seal
from cupjax import spatial as sp
from cupjax import system as S
from cupjax.plan import TiltPlan, tilt_goal
from cupjax.spatial import Pose
from cupjax.task import Task

__all__ = ["ControllerParams", "State", "Observation", "Command", "Info", "init", "step", "specialize",
           "RUN", "HOLD", "STOP", "BACKOFF", "MAX_HAND_JUMP_M"]

RUN, HOLD, STOP, BACKOFF = 0, 1, 2, 3
#: largest plausible change of the measured hand position between two steps (m): four times the
#: control QP's per-step bound (3 mm per axis, ≈ 5.2 mm) — a larger jump is a bad measurement (HOLD)
MAX_HAND_JUMP_M = 0.02
MODE_NAMES = {RUN: "RUN", HOLD: "HOLD", STOP: "STOP", BACKOFF: "BACKOFF"}


def _backend(b):
    if b is None or b == "boxosqp":
        return _qp.BoxOSQPBackend()
    if b == "interior":
        return _qp.InteriorPointBackend()
    if b == "interior-fast":  # the default interior point (early exit) since it became differentiable
        return _qp.InteriorPointBackend(early_exit=True)
    if b == "interior-scan":
        return _qp.InteriorPointBackend(early_exit=False)
    return b


@dataclass(frozen=True)
class ControllerParams:
    """Everything the step needs besides its state (a pytree; strings/backends static).

    task: :class:`cupjax.task.Task`.  cup: a cup model with ``local_fit(W) -> (K, X)``
    (``cupjax.cup.LocalLinearCup`` or ``system.LinearCup``).  plan: :class:`TiltPlan`.
    est_weights / ctl_weights: QP weights.  max_hold: cycles to hold before STOP.
    backoff: retreat distance on vacuum loss (m).  init_height: what the step does with
    height errors (cup finger only; static): "observe" (default: the height observer,
    :func:`height_update`, estimates the table height δ, the contact point's offset ε
    along the face normal, the object's horizontal offset ξ across the pivot edge and the
    contact's compliance κ along the normal online, prior std ``height_prior``
    (2 mm, 4 mm, 0.5 mm, 0.5 mm/N; fewer entries drop the last unknowns), per-step noise
    ``height_noise`` 0.5 mm), "off" (nothing: the paper's method), or a one-off correction
    from the first wrench's height error Δz (:func:`initial_height`): "table" (the table is
    Δz higher: raise the object's resting pose and the table) or "pad" (the cup sits Δz
    above the nominal top face, e.g. on a foam pad: raise C' on the object).  preload_lambda: (3 nc + 6,) the static
    pivot equilibrium the preload servoes to (N, N·m; env forces in contact frames, λ_c at
    C').  preload_X: (6,) the cup model's deformation at that wrench (m, rad).
    preload_gain: fraction of the deformation error corrected per step (–).  max_preload:
    preload steps allowed (0 = no preload).  wrench_limit: (6,) |W| above which
    a reading counts as saturated (N, N·m).  estimator: "energy" | "paper" | "fit".
    finger: "cup" | "point".  est_backend / ctl_backend: QP backends (static).
    """

    task: Task
    cup: Any
    plan: TiltPlan
    est_weights: _estimate.EstimatorWeights
    ctl_weights: _control.ControlWeights
    max_hold: jnp.ndarray
    backoff: jnp.ndarray
    wrench_limit: jnp.ndarray
    preload_lambda: jnp.ndarray
    preload_X: jnp.ndarray
    preload_gain: jnp.ndarray
    max_preload: jnp.ndarray
    height_prior: jnp.ndarray
    height_noise: jnp.ndarray
    estimator: str = field(default="energy", metadata=dict(static=True))
    finger: str = field(default="cup", metadata=dict(static=True))
    est_backend: Any = field(default=None, metadata=dict(static=True))
    ctl_backend: Any = field(default=None, metadata=dict(static=True))
    est_rank: int | None = field(default=None, metadata=dict(static=True))
    ctl_rank: int | None = field(default=None, metadata=dict(static=True))
    init_height: str = field(default="observe", metadata=dict(static=True))

    @staticmethod
    def make(task: Task, cup: Any, plan: TiltPlan | None = None, *, estimator: str = "energy",
             finger: str = "cup", backend: Any = "boxosqp", est_backend: Any = None, ctl_backend: Any = None,
             est_weights: _estimate.EstimatorWeights | None = None,
             ctl_weights: _control.ControlWeights | None = None, max_hold: int = 5, backoff: float = 0.02,
             wrench_limit=(40.0, 40.0, 120.0, 2.0, 2.0, 2.0), preload_gain: float = 0.5,
             max_preload: int = 60, preload_margin: float = 0.8,
             init_height: str = "observe", height_prior=(2e-3, 4e-3, 5e-4, 5e-4), height_noise: float = 5e-4) -> "ControllerParams":
        """Build params (outside jit).  ``backend``: "boxosqp" (default, jaxopt BoxOSQP),
        "interior" (dense interior point, stops at convergence, implicit derivatives in both
        modes; "interior-fast" is the same), "interior-scan" (fixed 25 iterations, derivatives
        by unrolling) or a backend object; ``est_backend`` /
        ``ctl_backend`` override it per QP.  Wrench limits default to an ATI Mini40's
        range (N, N·m)."""
        if estimator not in _estimate.MODES:
            raise ValueError(f"estimator must be one of {_estimate.MODES}, got {estimator!r}")
        if finger not in ("cup", "point"):
            raise ValueError(f"finger must be 'cup' or 'point', got {finger!r}")
        if not hasattr(cup, "local_fit"):
            raise TypeError(f"cup model {type(cup).__name__} has no local_fit(W) -> (K, X)")
        if init_height not in INIT_HEIGHT_MODES:
            raise ValueError(f"init_height must be one of {INIT_HEIGHT_MODES}, got {init_height!r}")
        hp = jnp.asarray(height_prior, float)
        if hp.shape not in ((2,), (3,), (4,)) or not bool(jnp.all(hp > 0)) or not float(height_noise) > 0:
            raise ValueError(f"height_prior must be two to four positive std devs (δ m, ε m[, ξ m[, κ m/N]]) "
                             f"and height_noise > 0 (m); got {height_prior}, {height_noise}")
        if int(max_hold) < 0:
            raise ValueError(f"max_hold must be ≥ 0, got {max_hold}")
        if not (0.0 < float(preload_gain) <= 1.0) or int(max_preload) < 0 or not (0 < preload_margin <= 1):
            raise ValueError(f"need 0 < preload_gain ≤ 1, max_preload ≥ 0, 0 < preload_margin ≤ 1; got "
                             f"{preload_gain}, {max_preload}, {preload_margin}")
        env_rank = _estimate.env_velocity_rank(task)
        plan = TiltPlan.make() if plan is None else plan
        cw = _control.ControlWeights() if ctl_weights is None else ctl_weights
        if finger == "cup":
            lam_pre, X_pre = preload_target(task, cup, cw, preload_margin)
        else:
            lam_pre, X_pre = jnp.zeros(_control.n_variables(task) - 12), jnp.zeros(6)
        if finger == "cup" and not bool(jnp.all(jnp.isfinite(X_pre))):
            raise ValueError("ControllerParams.make: no static equilibrium on the pivot contacts within the seal "
                             "and friction margins (preload target); check the task's mass, seal and mu")
        return ControllerParams(
            task=task, cup=cup, plan=plan,
            est_weights=_estimate.EstimatorWeights() if est_weights is None else est_weights,
            ctl_weights=cw,
            max_hold=jnp.asarray(int(max_hold)), backoff=jnp.asarray(float(backoff)),
            wrench_limit=jnp.asarray(wrench_limit, float),
            preload_lambda=lam_pre, preload_X=jnp.asarray(X_pre, float), preload_gain=jnp.asarray(float(preload_gain)),
            max_preload=jnp.asarray(int(max_preload) if finger == "cup" else 0),
            height_prior=hp, height_noise=jnp.asarray(float(height_noise)),
            estimator=estimator, finger=finger,
            est_backend=_backend(est_backend if est_backend is not None else backend),
            ctl_backend=_backend(ctl_backend if ctl_backend is not None else backend),
            est_rank=env_rank, ctl_rank=_control.control_eq_rank(task, 1, env_rank),
            init_height=init_height if finger == "cup" else "off",
        )


jax.tree_util.register_dataclass(
    ControllerParams,
    data_fields=["task", "cup", "plan", "est_weights", "ctl_weights", "max_hold", "backoff", "wrench_limit",
                 "preload_lambda", "preload_X", "preload_gain", "max_preload", "height_prior", "height_noise"],
    meta_fields=["estimator", "finger", "est_backend", "ctl_backend", "est_rank", "ctl_rank", "init_height"],
)


class Observation(NamedTuple):
    """One cycle's measurements (SI).

    p: (3,) flange position in the world (m).  q: (4,) flange orientation, w-first.
    wrench: (6,) the cup's wrench on the flange, at the flange origin, flange axes
    (N, N·m; ``protocols.WrenchSample.wrench``).  wrench_valid: bool (fresh, status ok,
    not saturated).  sealed: bool (vacuum sensor).
    """

    p: jnp.ndarray
    q: jnp.ndarray
    wrench: jnp.ndarray
    wrench_valid: jnp.ndarray
    sealed: jnp.ndarray

    @staticmethod
    def make(p, q, wrench, wrench_valid=True, sealed=True) -> "Observation":
        """Fixed dtypes (float64 / bool), so the jitted step never recompiles."""
        f = jnp.float64 if jax.config.read("jax_enable_x64") else jnp.float32
        return Observation(jnp.asarray(p, f), jnp.asarray(q, f), jnp.asarray(wrench, f),
                           jnp.asarray(wrench_valid, bool), jnp.asarray(sealed, bool))


class Command(NamedTuple):
    """Flange pose target (m, w-first quaternion, world) + valid flag + mode (RUN/HOLD/STOP/BACKOFF).

    The shell sends ``(p, q)`` when ``valid``; on STOP (valid false) it stops the robot."""

    p: jnp.ndarray
    q: jnp.ndarray
    valid: jnp.ndarray
    mode: jnp.ndarray


class State(NamedTuple):
    """Controller state (pytree)."""

    g_o: Pose  # object pose estimate (world)
    g_h_prev: Pose  # hand pose at which g_o was estimated
    W_prev: jnp.ndarray  # (6,) last valid wrench in C
    lam_prev: jnp.ndarray  # (3 nc + 6,) last control QP forces
    safe_p: jnp.ndarray  # last safe command
    safe_q: jnp.ndarray
    backoff_p: jnp.ndarray  # back-off target (set on vacuum loss)
    backoff_q: jnp.ndarray
    hold: jnp.ndarray  # consecutive bad cycles
    t: jnp.ndarray  # plan step index
    preload: jnp.ndarray  # preload steps taken (step 0 only)
    mode: jnp.ndarray  # last mode (STOP / BACKOFF latch)
    R_h0: jnp.ndarray  # initial hand orientation
    anchors: jnp.ndarray  # (nc, 3) where the sticking contacts are (world)
    table_z: jnp.ndarray  # table height (m, world): task.table_z (+ Δz with "table", + δ̂ with "observe")
    oc_p: jnp.ndarray  # (3,) C' in the object frame (m): task.oc_p (+ Δz up with "pad", + ε̂ n with "observe")
    height: jnp.ndarray  # (nβ,) init_height="observe": (δ table height, ε contact offset along the face
    #   normal[, ξ horizontal object offset across the pivot edge[, κ contact compliance along the normal]])
    #   (m, m, m, m/N); nβ = len(height_prior)
    height_info: jnp.ndarray  # (nβ, nβ) their accumulated information (1/m²), prior excluded
    height_eta: jnp.ndarray  # (nβ,) accumulated information vector (1/m)
    est_warm: _qp.WarmStart
    ctl_warm: _qp.WarmStart


class Info(NamedTuple):
    """Per-step diagnostics (SI)."""

    est_status: jnp.ndarray
    ctl_status: jnp.ndarray
    est_residuals: jnp.ndarray  # (primal, dual)
    ctl_residuals: jnp.ndarray
    est_iterations: jnp.ndarray
    ctl_iterations: jnp.ndarray
    wrench_ok: jnp.ndarray
    good: jnp.ndarray
    tilt: jnp.ndarray  # estimated tilt (rad)
    tilt_plan: jnp.ndarray  # planned tilt for the next step (rad)
    v_goal: jnp.ndarray
    g_o_p: jnp.ndarray  # estimate (m, w-first)
    g_o_q: jnp.ndarray
    X: jnp.ndarray  # estimated deformation (m, rad)
    X_knn: jnp.ndarray  # kNN deformation at W
    W: jnp.ndarray  # wrench in C used
    K: jnp.ndarray
    v: jnp.ndarray  # control QP velocities (12,)
    env_forces: jnp.ndarray  # (nc, 3) predicted, contact frames (N)
    cup_wrench: jnp.ndarray  # (6,) predicted λ_c
    seal_margin: jnp.ndarray  # margin of the predicted λ_c (N)
    seal_margin_meas: jnp.ndarray  # margin of the measured λ_c = T_c W (N)
    hold: jnp.ndarray
    preload: jnp.ndarray  # True when this step was a preload step (plan not started)
    height: jnp.ndarray  # (nβ,) the height observer's (δ, ε[, ξ[, κ]]) after this step (m, m/N; zeros unless "observe")


def _initial_forces(task: Task, g_o: Pose, X, W):
    lam_c = S.cup_wrench_map(X) @ W
    T = S.object_wrench_map(task, g_o)
    nf = 3 * task.n_contacts
    f = jnp.linalg.lstsq(T[:, :nf], -S.gravity_wrench(task, g_o) - T[:, nf:] @ lam_c)[0]
    return jnp.concatenate([f, lam_c])


INIT_HEIGHT_MODES = ("off", "table", "pad", "observe")
MAX_INIT_HEIGHT = 0.01  # m: larger measured height corrections are clipped (a wrong wrench, not a table)


def measured_contact_point(task: Task, g_h: Pose, X) -> jnp.ndarray:
    """Where the hand pose and a cup deformation ``X`` (m, rad) put the contact frame's
    origin: ``p(C · X)`` (m, world), C the undeformed cup frame at the hand ``g_h``."""
    return sp.pose_compose(S.cup_frame(task, g_h), sp.deformation_pose(X)).p


def initial_height(params: ControllerParams, g_o: Pose, g_h: Pose, W) -> jnp.ndarray:
    """Height correction (m) of the object's resting pose from the first wrench: the cup
    model's deformation at W places the contact frame C' = C · X_knn(W) in the world; its
    height minus the nominal C' height is how far the table (or a pad on the top face)
    sits above nominal.  Clipped to ±``MAX_INIT_HEIGHT``."""
    c_meas = measured_contact_point(params.task, g_h, params.cup.local_fit(W)[1])
    dz = c_meas[2] - S.contact_frame(params.task, g_o).p[2]
    return jnp.clip(jnp.where(jnp.isfinite(dz), dz, 0.0), -MAX_INIT_HEIGHT, MAX_INIT_HEIGHT)


def _face_normal(task: Task) -> jnp.ndarray:
    """Outward normal of the face the cup sits on, object frame: −z of C' (C' z points into the object)."""
    return -task.oc_R[:, 2]


def _across_edge(task: Task, g_o: Pose) -> jnp.ndarray:
    """Unit horizontal direction (3,) across the pivot edge (world): ``e_t = a × e_z`` with a the
    pivot axis (``system.pivot_axis``, object frame) carried to the world by the object's
    orientation; horizontal while the object turns about its (horizontal) pivot edge."""
    a = sp.mv(g_o.R, S.pivot_axis(task))
    t = jnp.stack([a[1], -a[0], jnp.zeros_like(a[0])])
    return t / jnp.sqrt(t[0] * t[0] + t[1] * t[1] + 1e-30)


def height_rows(params: ControllerParams, task: Task, g_o: Pose, g_h: Pose, X_knn, anchors=None, W=None):
    """One measurement of the height observer (``init_height="observe"``): ``(A (3, nβ), r (3,))``.

    r = p(C' measured) − p(C' estimated) (m, world): the contact point the hand pose and the
    cup model's deformation at the measured wrench place, ``C · X_knn(W)``, minus the one of
    the estimated object pose.  Errors in the table height δ (world z) and in the contact
    point's offset ε along the face's outward normal n (a pad, a compression error of the
    cup model) and, with three or four unknowns (``len(params.height_prior)``), in the object's
    horizontal position ξ across the pivot edge (e_t, :func:`_across_edge`: the block placed
    or settled off its nominal pose) and, with four, a compliance κ (m/N) of the contact
    along the normal (a compressible pad, a cup softer or stiffer axially than its model:
    the offset along n grows with the measured axial force f = W_z) move the measured
    point by ``δ e_z + (ε + κ f) R_o n + ξ e_t``;
    the estimator absorbs whatever the object's free motion can explain (the null space of
    the contact rows: rotation about the pivot edge), so both the residual and the
    directions are projected onto its complement P⊥: ``P⊥ r ≈ A (β − β̂)``,
    ``A = P⊥ [e_z, R_o n, e_t, f R_o n]``.  At θ = 0 e_z and R_o n are alike (only δ + ε is seen);
    as the object tilts the directions part (docs/estimation_control.md §7)."""
    r = measured_contact_point(task, g_h, X_knn) - S.contact_frame(task, g_o).p
    A_eq = _estimate.env_velocity_rows(task, g_o, anchors)[0]
    k = 6 - (A_eq.shape[0] if params.est_rank is None else params.est_rank)
    dirs = [jnp.array([0.0, 0.0, 1.0]), sp.mv(g_o.R, _face_normal(task))]
    if params.height_prior.shape[0] >= 3:
        dirs.append(_across_edge(task, g_o))
    if params.height_prior.shape[0] == 4:
        dirs.append(dirs[1] * _axial_force(W))
    cols = jnp.stack(dirs, 1)
    if k > 0:
        # projectors by regularised inverses, not eigh/SVD: smooth, so forward- and reverse-mode
        # derivatives stay finite where eigenvalues coincide.  N = ε(AᵀA + εI)⁻¹ ≈ the projector
        # onto the null space of the contact rows (eigenvalues 1 there, ε/λ ≈ 1e-9 elsewhere).
        # Few kernels: small products elementwise (sp.mm), B = Jc N by a Cholesky solve of the
        # SPD AᵀA + εI (no explicit inverse), the 3×3 inverse by its adjugate (_inv3).
        AtA = sp.mm(A_eq.T, A_eq)
        e1 = 1e-9 * _trace(AtA)
        Jc = jnp.concatenate([jnp.eye(3), -sp.hat(sp.mv(g_o.R, task.oc_p))], 1)  # C' displacement per v_o
        B = e1 * _spd_solve(AtA + e1 * jnp.eye(6), Jc.T).T  # = Jc N (N symmetric)
        BBt = sp.mm(B, B.T)
        e2 = 1e-9 * _trace(BBt) + 1e-30
        P = e2 * _inv3(BBt + e2 * jnp.eye(3))  # ≈ I − projector onto B's columns
    else:
        P = jnp.eye(3)
    return sp.mm(P, cols), sp.mv(P, r)


def _trace(M):
    """Trace of a small square matrix as a sum of its diagonal entries (no reduction kernel)."""
    return sum(M[..., i, i] for i in range(M.shape[-1]))


def _spd_solve(M, Y):
    """``M⁻¹ Y`` for an SPD ``M`` (n, n) by Cholesky and two triangular solves (M read
    from its lower triangle)."""
    L = jax.lax.linalg.cholesky(M, symmetrize_input=False)
    Z = jax.lax.linalg.triangular_solve(L, Y, left_side=True, lower=True)
    return jax.lax.linalg.triangular_solve(L, Z, left_side=True, lower=True, transpose_a=True)


def _inv3(M):
    """Inverse of a 3×3 matrix by its adjugate: the columns of ``M⁻¹`` are the cross
    products of ``M``'s rows, ``(r₁×r₂, r₂×r₀, r₀×r₁) / det M`` (elementwise: one fused kernel)."""
    r0, r1, r2 = M[..., 0, :], M[..., 1, :], M[..., 2, :]
    C = jnp.stack([sp.cross(r1, r2), sp.cross(r2, r0), sp.cross(r0, r1)], -1)
    det = r0[..., 0] * C[..., 0, 0] + r0[..., 1] * C[..., 1, 0] + r0[..., 2] * C[..., 2, 0]
    return C / det[..., None, None]


def _axial_force(W) -> jnp.ndarray:
    """f (N): the axial component W_z of the measured tip wrench (C axes) that κ multiplies."""
    if W is None:
        raise ValueError("the height observer's fourth unknown κ (len(height_prior) == 4) needs the measured "
                         "tip wrench: pass W (N, N·m, C axes) to height_rows / height_update / _apply_height")
    return W[2]


def height_update(params: ControllerParams, task: Task, g_o: Pose, g_h: Pose, X_knn, anchors, beta, info, eta, W=None):
    """Recursive least squares of β = (δ, ε[, ξ[, κ]]) (m, m/N) over the steps so far (prior N(0,
    diag(height_prior²)), per-step noise ``height_noise`` per axis): returns
    ``(β̂, info, eta)``, β̂ clipped to ±``MAX_INIT_HEIGHT``."""
    A, r = height_rows(params, task, g_o, g_h, X_knn, anchors, W)
    w = 1.0 / params.height_noise**2
    info = info + w * sp.mm(A.T, A)
    eta = eta + w * sp.mv(A.T, r + sp.mv(A, beta))
    M = jnp.diag(1.0 / params.height_prior**2) + info
    if beta.shape[0] == 2:  # the 2×2 solve by Cramer's rule (elementwise, no LU kernels)
        det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
        beta_n = jnp.stack([M[1, 1] * eta[0] - M[0, 1] * eta[1], M[0, 0] * eta[1] - M[1, 0] * eta[0]]) / det
    else:  # M is SPD (prior + information): Cholesky
        beta_n = _spd_solve(M, eta[:, None])[:, 0]
    ok = jnp.all(jnp.isfinite(beta_n))
    beta_n = jnp.clip(jnp.where(ok, beta_n, beta), -MAX_INIT_HEIGHT, MAX_INIT_HEIGHT)
    return beta_n, info, eta


def _apply_height(params: ControllerParams, beta_old, beta, g_o: Pose, anchors, W=None):
    """Table height, C' on the object, the object pose and the anchors for a new β̂: the
    object and its sticking points move with the table (δ) and across the pivot edge (ξ);
    C' moves on the object along the face normal by ε + κ f (f = W_z, N)."""
    task = params.task
    shift = jnp.array([0.0, 0.0, 1.0]) * (beta[0] - beta_old[0])
    if beta.shape[0] >= 3:
        shift = shift + _across_edge(task, g_o) * (beta[2] - beta_old[2])
    eps = beta[1] + (beta[3] * _axial_force(W) if beta.shape[0] == 4 else 0.0)
    return (jnp.asarray(task.table_z + beta[0]), task.oc_p + eps * _face_normal(task),
            Pose(g_o.R, g_o.p + shift), anchors + shift)


def init(params: ControllerParams, obs0: Observation, g_o0: Pose | None = None) -> State:
    """Initial state: the object at ``g_o0`` (default: at rest on the table; see
    ``ControllerParams.init_height`` for the height correction), the hand at obs0."""
    task = params.task
    g_o = task.initial_object_pose() if g_o0 is None else g_o0
    g_h = sp.pose_from_quat(obs0.p, obs0.q)
    W = S.flange_to_cup_wrench(task, obs0.wrench)
    w_ok = jnp.all(jnp.isfinite(W)) & obs0.wrench_valid
    W = jnp.where(w_ok, W, jnp.zeros(6))
    dz = jnp.zeros((), g_o.p.dtype)
    oc_p = task.oc_p
    if params.init_height in ("table", "pad") and g_o0 is None:
        dz = jnp.where(w_ok, initial_height(params, g_o, g_h, W), 0.0)
        up = jnp.array([0.0, 0.0, 1.0]) * dz
        if params.init_height == "table":
            g_o = Pose(g_o.R, g_o.p + up)
        else:
            oc_p = oc_p + g_o.R.T @ up
            dz = jnp.zeros_like(dz)
            task = _qp.replace(task, oc_p=oc_p)
    f = obs0.p.dtype
    nb = params.height_prior.shape[0]
    beta, h_info, h_eta = jnp.zeros(nb, f), jnp.zeros((nb, nb), f), jnp.zeros(nb, f)
    anchors = S.env_points_world(task, g_o)
    if params.init_height == "observe" and g_o0 is None:
        X_knn = params.cup.local_fit(W)[1]
        b1, i1, e1 = height_update(params, task, g_o, g_h, X_knn, anchors, beta, h_info, h_eta, W)
        beta, h_info, h_eta = _sel(w_ok, (b1, i1, e1), (beta, h_info, h_eta))
        tz, oc_p, g_o, anchors = _apply_height(params, jnp.zeros(nb, f), beta, g_o, anchors, W)
        dz = tz - task.table_z
        task = _qp.replace(task, oc_p=oc_p)
    X = S.deformation(task, g_o, g_h)
    lam = _initial_forces(task, g_o, X, W)
    n = _control.n_variables(task)
    m_est = 6 + 8 + sum(m == "sliding" for m in task.env_modes)
    return _strong(State(
        g_o=g_o, g_h_prev=g_h, W_prev=W, lam_prev=lam,
        safe_p=obs0.p, safe_q=obs0.q, backoff_p=obs0.p, backoff_q=obs0.q,
        hold=jnp.asarray(0), t=jnp.asarray(0), preload=jnp.asarray(0), mode=jnp.asarray(RUN), R_h0=g_h.R,
        anchors=anchors, table_z=jnp.asarray(task.table_z + dz, g_o.p.dtype),
        oc_p=jnp.asarray(oc_p, g_o.p.dtype), height=beta, height_info=h_info, height_eta=h_eta,
        est_warm=_qp.WarmStart(jnp.zeros(6, f), jnp.zeros(m_est, f)),
        ctl_warm=_qp.WarmStart(jnp.zeros(n, f), jnp.zeros(_n_ctl_ineq(params), f)),
    ))


def _n_ctl_ineq(params: ControllerParams) -> int:
    task = params.task
    n = 0
    for m in task.env_modes:
        n += 1 + (0 if m == "sliding" else 8) + (1 if m == "sliding" else 0)
    if params.finger == "cup":
        n += _seal.constraints(task.seal)[0].shape[0]
    else:
        n += 9
    return n + 6


def _strong(tree):
    """Drop weak types so that a state from :func:`init` and one from :func:`step` share one
    compiled signature (weak-typed Python scalars would otherwise trigger a recompile)."""
    return jax.tree.map(lambda a: jnp.asarray(a, dtype=jnp.asarray(a).dtype), tree)


def _all(x):
    """``jnp.all`` over a short last axis as a chain of ``&`` (elementwise: fuses into its
    consumers, where a reduction would be a kernel of its own)."""
    out = x[..., 0]
    for i in range(1, x.shape[-1]):
        out = out & x[..., i]
    return out


def _sel(c, a, b):
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


def preload_equilibrium(task: Task, weights: _control.ControlWeights, margin: float = 0.8, K=None):
    """λ* (3 nc + 6,): forces that hold the object at rest on its pivot contacts alone, with
    the seal bounds shrunk to ``margin`` of their size, friction ``margin·μ`` and normal
    forces ≥ ``f_min / margin`` (N, N·m; λ_c at C', C' axes).  Of those, the one with the
    least cup strain energy ``½ λ_cᵀ K⁻¹ λ_c`` when the cup stiffness ``K`` (6, 6; at rest)
    is given — the cup bends far more easily than it shears, so this is the preload that
    needs the least deformation — else the smallest in natural units (``LC_SCALE``)."""
    from cupjax import contacts as _contacts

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


def preload_target(task: Task, cup, weights: _control.ControlWeights, margin: float = 0.8):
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
        from cupjax import contacts as _contacts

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


def _preload_command(params: ControllerParams, task: Task, X_knn, g_o: Pose, g_h: Pose) -> Pose:
    """One preload step: move the hand (object still) by ``preload_gain`` of the cup model's
    deformation error ``X_knn(W*) − X_knn(W)``; twist scaled onto v_bound."""
    dX = params.preload_gain * (params.preload_X - X_knn)
    Jh = _estimate.deformation_and_jacobian(task, g_o, g_h)[1][:, 6:]  # closed form
    v_h = jnp.linalg.solve(Jh, dX)
    vb = params.ctl_weights.v_bound
    v_h = v_h / jnp.maximum(jnp.max(jnp.abs(v_h) / vb), 1.0)
    return sp.retract(g_h, jnp.where(jnp.all(jnp.isfinite(v_h)), v_h, 0.0))


def step(params: ControllerParams, state: State, obs: Observation) -> tuple[State, Command, Info]:
    """One control cycle (pure).  Returns ``(new_state, command, info)``."""
    task = _qp.replace(params.task, table_z=state.table_z, oc_p=state.oc_p)
    g_h_obs = sp.pose_from_quat(obs.p, obs.q)
    q2 = obs.q[0] * obs.q[0] + obs.q[1] * obs.q[1] + obs.q[2] * obs.q[2] + obs.q[3] * obs.q[3]
    pose_ok = _all(jnp.isfinite(obs.p)) & _all(jnp.isfinite(obs.q)) & (q2 > 0.25)  # |q| > 0.5
    # a measured hand position further than MAX_HAND_JUMP_M from the last good one is not trusted (HOLD)
    jump = obs.p - state.g_h_prev.p
    pose_ok = pose_ok & (jnp.sum(jump * jump) <= MAX_HAND_JUMP_M * MAX_HAND_JUMP_M)
    g_h = _sel(pose_ok, g_h_obs, state.g_h_prev)
    W_raw = S.flange_to_cup_wrench(task, jnp.where(jnp.isfinite(obs.wrench), obs.wrench, 0.0))
    wrench_ok = (obs.wrench_valid & _all(jnp.isfinite(obs.wrench))
                 & _all(jnp.abs(obs.wrench) <= params.wrench_limit))
    W = jnp.where(wrench_ok, W_raw, state.W_prev)

    K, X_knn = params.cup.local_fit(W)
    est = _estimate.estimate(task, K, X_knn, W, state.g_o, state.g_h_prev, g_h, params.est_weights,
                             params.estimator, params.est_backend, state.est_warm, params.est_rank,
                             state.anchors)
    est_good = est.ok & wrench_ok & pose_ok
    g_o = _sel(est_good, est.g_o, state.g_o)

    S_v, v_goal, th = tilt_goal(params.plan, task, state.t, g_o)
    ctl = _control.control(task, K, W, g_o, g_h, state.R_h0, S_v, v_goal, state.lam_prev, params.ctl_weights,
                           params.finger, params.ctl_backend, state.ctl_warm, params.ctl_rank, state.anchors)
    infeasible = (ctl.solution.status == _qp.PRIMAL_INFEASIBLE) | (ctl.solution.status == _qp.UNSOLVED)
    preloading = (state.t == 0) & (params.max_preload > 0) & infeasible & est_good
    g_h_cmd = ctl.g_h_cmd
    if params.finger == "cup":
        # only a preload step pays for the preload command (under vmap, cond becomes a select)
        g_h_cmd = jax.lax.cond(preloading, lambda: _preload_command(params, task, X_knn, g_o, g_h),
                               lambda: g_h_cmd)
    cmd_p, cmd_q = sp.pose_to_quat(g_h_cmd)
    ctl_ok = jnp.where(preloading, state.preload < params.max_preload, ctl.ok)
    good = est_good & ctl_ok & _all(jnp.isfinite(cmd_p)) & _all(jnp.isfinite(cmd_q))

    # ---- fault logic -------------------------------------------------------------
    hold = jnp.where(good, 0, state.hold + 1)
    mode = jnp.where(good, RUN, jnp.where(hold <= params.max_hold, HOLD, STOP))
    mode = jnp.where(obs.sealed, mode, BACKOFF)
    latched = (state.mode == STOP) | (state.mode == BACKOFF)
    mode = jnp.where(latched, state.mode, mode)
    # back-off target, fixed at the first BACKOFF step: retreat along −z of C (away from the object)
    first_backoff = (mode == BACKOFF) & (state.mode != BACKOFF)
    retreat = g_h.p - params.backoff * g_h.R[:, 2]
    backoff_p = jnp.where(first_backoff, retreat, state.backoff_p)
    backoff_q = jnp.where(first_backoff, sp.matrix_to_quat(g_h.R), state.backoff_q)
    run = mode == RUN
    out_p = jnp.where(run, cmd_p, jnp.where(mode == BACKOFF, backoff_p, state.safe_p))
    out_q = jnp.where(run, cmd_q, jnp.where(mode == BACKOFF, backoff_q, state.safe_q))
    command = Command(out_p, out_q, mode != STOP, mode.astype(jnp.int32))

    table_z, oc_p, g_o_next, anchors = state.table_z, state.oc_p, g_o, state.anchors
    beta, h_info, h_eta = state.height, state.height_info, state.height_eta
    if params.init_height == "observe" and params.finger == "cup":
        # the observer learns only from good, sealed steps (its update is skipped otherwise)
        learn = good & obs.sealed & ~latched
        b1, i1, e1 = height_update(params, task, g_o, g_h, X_knn, state.anchors, beta, h_info, h_eta, W)
        tz1, oc1, go1, an1 = _apply_height(params, beta, b1, g_o, state.anchors, W)
        (beta, h_info, h_eta, table_z, oc_p, g_o_next, anchors) = _sel(
            learn, (b1, i1, e1, tz1, oc1, go1, an1), (beta, h_info, h_eta, table_z, oc_p, g_o_next, anchors))
    new_state = _strong(State(
        g_o=g_o_next,
        g_h_prev=_sel(est_good, g_h, state.g_h_prev),
        W_prev=W,
        lam_prev=jnp.where(run, jnp.where(preloading, params.preload_lambda, ctl.lam), state.lam_prev),
        safe_p=jnp.where(run, cmd_p, state.safe_p), safe_q=jnp.where(run, cmd_q, state.safe_q),
        backoff_p=backoff_p, backoff_q=backoff_q,
        hold=hold, t=jnp.where(run & ~preloading, state.t + 1, state.t),
        preload=state.preload + (run & preloading).astype(state.preload.dtype), mode=mode.astype(state.mode.dtype),
        R_h0=state.R_h0, anchors=anchors, table_z=table_z, oc_p=oc_p,
        height=beta, height_info=h_info, height_eta=h_eta,
        est_warm=_sel(est.ok, est.solution.warm(), state.est_warm),
        ctl_warm=_sel(ctl.ok, ctl.solution.warm(), state.ctl_warm),
    ))
    nf = 3 * task.n_contacts
    lam_c = ctl.lam[nf:]
    # the control QP's deformation and wrench transport at (g_o, g_h), the same expressions
    # (closed forms), so XLA computes them once (CSE) instead of again through system.*
    X_est = _estimate.deformation_and_jacobian(task, g_o, g_h)[0]
    T_c = _control._cup_wrench_maps(X_est, W, K)[0]
    go_p, go_q = sp.pose_to_quat(g_o)
    info = Info(
        est_status=est.solution.status, ctl_status=ctl.solution.status,
        est_residuals=jnp.stack([est.solution.primal_residual, est.solution.dual_residual]),
        ctl_residuals=jnp.stack([ctl.solution.primal_residual, ctl.solution.dual_residual]),
        est_iterations=est.solution.iterations, ctl_iterations=ctl.solution.iterations,
        wrench_ok=wrench_ok, good=good, tilt=th, tilt_plan=params.plan.angle(state.t + 1), v_goal=v_goal[0],
        g_o_p=go_p, g_o_q=go_q, X=X_est, X_knn=X_knn, W=W, K=K, v=ctl.v,
        env_forces=ctl.lam[:nf].reshape(task.n_contacts, 3), cup_wrench=lam_c,
        seal_margin=_seal.margin(task.seal, lam_c) if params.finger == "cup" else jnp.asarray(jnp.inf),
        seal_margin_meas=_seal.margin(task.seal, sp.mv(T_c, W)),
        hold=hold, preload=preloading, height=beta,
    )
    return new_state, command, info


def specialize(params: ControllerParams):
    """The step compiled for one controller: ``jax.jit(partial(step, params))``, a function of
    ``(state, obs)`` only, with ``params`` (task, cup dataset, plan, weights) baked into the
    executable as constants.

    For live control, where the parameters do not change during a run: each call passes and
    checks 30 argument buffers instead of 76 (the dataset alone is two), and XLA folds what
    depends on the parameters only.  The same commands as :func:`step` (to 1e-10 in
    ``tests/test_controller.py``; constant folding reorders some arithmetic, which moves the
    height observer's ill-conditioned information matrix by ≈ 1e-8 relative); each new
    ``params`` compiles anew (≈ 7 s on a 2-core CPU),
    so batch studies and sweeps keep ``jax.jit(step)``, which compiles once per shape.
    Measured in docs/performance.md (``cupjax bench``: ``specialized_ms_median``)."""
    return jax.jit(functools.partial(step, params))
