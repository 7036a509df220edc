"""The jitted estimation–control step: ``init(params, obs0)`` and ``step(params, state, obs)``.

The step composes small parts, each with its own module and state: the parameters
(:mod:`cupjax.core.controller_params`), the height observer (:mod:`cupjax.core.observer`),
the preload phase (:mod:`cupjax.core.preload`) and the modes and fault logic
(:mod:`cupjax.core.modes`).  Their public names are re-exported here.

One step (pure JAX, compiled once, vmap-able, differentiable where smooth):

1. the wrist wrench (flange frame) → W in C (``system.flange_to_cup_wrench``);
2. the local cup model at W: ``K, X' = params.cup.local_fit(W)``;
3. the estimation QP (``cupjax.core.estimate``) → ĝ_o⁽ᵗ⁾;
4. the plan goal from the *estimated* tilt (``cupjax.core.plan.tilt_goal``);
5. the control QP (``cupjax.core.control``) → v_h, command ``retract(g_h⁽ᵗ⁾, v_h)``.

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

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from cupjax.core import control as _control
from cupjax.core import estimate as _estimate
from cupjax.core import qp as _qp
from cupjax.core import seal as _seal
from cupjax.core import spatial as sp
from cupjax.core import system as S
from cupjax.core.controller_params import ControllerParams
from cupjax.core.modes import BACKOFF, HOLD, MODE_NAMES, RUN, STOP, Mode, ModeState, modes_init, modes_update
from cupjax.core.observer import (
    INIT_HEIGHT_MODES,
    MAX_INIT_HEIGHT,
    HeightState,
    apply_height,
    height_rows,
    height_update,
    initial_height,
    measured_contact_point,
    measurement_information,
    observer_init,
)
from cupjax.core.plan import tilt_goal
from cupjax.core.preload import (
    PreloadState,
    preload_command,
    preload_equilibrium,
    preload_init,
    preload_ok,
    preload_target,
    preload_update,
    preloading,
)
from cupjax.core.spatial import Pose
from cupjax.core.task import Task

#: largest plausible change of the measured hand position between two steps (m): four times the
#: control QP's per-step bound (3 mm per axis, ≈ 5.2 mm) — a larger jump is a bad measurement (HOLD)
MAX_HAND_JUMP_M = 0.02

__all__ = ["ControllerParams", "State", "Observation", "Command", "Info", "init", "step", "specialize",
           "MAX_HAND_JUMP_M",
           "Mode", "MODE_NAMES", "RUN", "HOLD", "STOP", "BACKOFF", "ModeState", "PreloadState", "HeightState",
           "height_update", "height_rows", "measurement_information", "initial_height", "measured_contact_point",
           "preload_target",
           "preload_equilibrium", "INIT_HEIGHT_MODES", "MAX_INIT_HEIGHT"]


class Observation(NamedTuple):
    """One cycle's measurements (SI).

    p: (3,) flange position in the world (m).  q: (4,) flange orientation, w-first.
    wrench: (6,) the cup's wrench on the flange, at the flange origin, flange axes
    (N, N·m; ``cupjax.types.WrenchSample.wrench``).  wrench_valid: bool (fresh, status ok,
    not saturated).  sealed: bool (vacuum sensor).
    """

    p: jnp.ndarray
    q: jnp.ndarray
    wrench: jnp.ndarray
    wrench_valid: jnp.ndarray
    sealed: jnp.ndarray

    @staticmethod
    def make(p: ArrayLike, q: ArrayLike, wrench: ArrayLike, wrench_valid: ArrayLike=True, sealed: ArrayLike=True) -> Observation:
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
    """Controller state (pytree): the estimate and plan position, and the parts' own states
    (:class:`~cupjax.core.modes.ModeState`, :class:`~cupjax.core.preload.PreloadState`,
    :class:`~cupjax.core.observer.HeightState`)."""

    g_o: Pose  # object pose estimate (world)
    g_h_prev: Pose  # hand pose at which g_o was estimated
    W_prev: jnp.ndarray  # (6,) last valid wrench in C
    lam_prev: jnp.ndarray  # (3 nc + 6,) last control QP forces
    t: jnp.ndarray  # plan step index
    R_h0: jnp.ndarray  # initial hand orientation
    anchors: jnp.ndarray  # (nc, 3) where the sticking contacts are (world)
    table_z: jnp.ndarray  # table height (m, world): task.table_z (+ Δz with "table", + δ̂ with "observe")
    oc_p: jnp.ndarray  # (3,) C' in the object frame (m): task.oc_p (+ Δz up with "pad", + ε̂ n with "observe")
    modes: ModeState  # hold count, mode latch, last safe command, back-off target
    preload: PreloadState  # preload steps taken (step 0 only)
    observer: HeightState  # init_height="observe": β = (δ, ε[, ξ[, κ]]) and its information
    est_warm: _qp.WarmStart
    ctl_warm: _qp.WarmStart

    # the parts' fields, read through (the numpy reference and the shells read them so)
    hold = property(lambda self: self.modes.hold)
    mode = property(lambda self: self.modes.mode)
    safe_p = property(lambda self: self.modes.safe_p)
    safe_q = property(lambda self: self.modes.safe_q)
    backoff_p = property(lambda self: self.modes.backoff_p)
    backoff_q = property(lambda self: self.modes.backoff_q)
    height = property(lambda self: self.observer.beta)
    height_info = property(lambda self: self.observer.info)
    height_eta = property(lambda self: self.observer.eta)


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
    h = observer_init(nb, f)
    beta, h_info, h_eta = h.beta, h.info, h.eta
    anchors = S.env_points_world(task, g_o)
    if params.init_height == "observe" and g_o0 is None:
        K0, X_knn = params.cup.local_fit(W)
        b1, i1, e1 = height_update(params, task, g_o, g_h, X_knn, anchors, beta, h_info, h_eta, W, K0)
        beta, h_info, h_eta = _sel(w_ok, (b1, i1, e1), (beta, h_info, h_eta))
        tz, oc_p, g_o, anchors = apply_height(params, jnp.zeros(nb, f), beta, g_o, anchors, W)
        dz = tz - task.table_z
        task = _qp.replace(task, oc_p=oc_p)
    X = S.deformation(task, g_o, g_h)
    lam = _initial_forces(task, g_o, X, W)
    n = _control.n_variables(task)
    m_est = 6 + 8 + sum(m == "sliding" for m in task.env_modes)
    return _strong(State(
        g_o=g_o, g_h_prev=g_h, W_prev=W, lam_prev=lam, t=jnp.asarray(0), R_h0=g_h.R,
        anchors=anchors, table_z=jnp.asarray(task.table_z + dz, g_o.p.dtype),
        oc_p=jnp.asarray(oc_p, g_o.p.dtype),
        modes=modes_init(obs0.p, obs0.q), preload=preload_init(), observer=HeightState(beta, h_info, h_eta),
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
    is_preloading = preloading(params, state.t, ctl.solution.status, est_good)
    g_h_cmd = ctl.g_h_cmd
    if params.finger == "cup":
        # only a preload step pays for the preload command (under vmap, cond becomes a select)
        g_h_cmd = jax.lax.cond(is_preloading, lambda: preload_command(params, task, X_knn, g_o, g_h),
                               lambda: g_h_cmd)
    cmd_p, cmd_q = sp.pose_to_quat(g_h_cmd)
    ctl_ok = preload_ok(params, state.preload, is_preloading, ctl.ok)
    good = est_good & ctl_ok & _all(jnp.isfinite(cmd_p)) & _all(jnp.isfinite(cmd_q))

    # ---- fault logic (modes) ------------------------------------------------------
    modes, out_p, out_q, mode, run, latched = modes_update(state.modes, good, obs.sealed, g_h, cmd_p, cmd_q,
                                                           params.max_hold, params.backoff)
    command = Command(out_p, out_q, mode != STOP, mode.astype(jnp.int32))

    table_z, oc_p, g_o_next, anchors = state.table_z, state.oc_p, g_o, state.anchors
    beta, h_info, h_eta = state.observer
    if params.init_height == "observe" and params.finger == "cup":
        # the observer learns only from good, sealed steps (its update is skipped otherwise)
        learn = good & obs.sealed & ~latched
        b1, i1, e1 = height_update(params, task, g_o, g_h, X_knn, state.anchors, beta, h_info, h_eta, W, K)
        tz1, oc1, go1, an1 = apply_height(params, beta, b1, g_o, state.anchors, W)
        (beta, h_info, h_eta, table_z, oc_p, g_o_next, anchors) = _sel(
            learn, (b1, i1, e1, tz1, oc1, go1, an1), (beta, h_info, h_eta, table_z, oc_p, g_o_next, anchors))
    new_state = _strong(State(
        g_o=g_o_next,
        g_h_prev=_sel(est_good, g_h, state.g_h_prev),
        W_prev=W,
        lam_prev=jnp.where(run, jnp.where(is_preloading, params.preload_lambda, ctl.lam), state.lam_prev),
        t=jnp.where(run & ~is_preloading, state.t + 1, state.t),
        R_h0=state.R_h0, anchors=anchors, table_z=table_z, oc_p=oc_p,
        modes=modes, preload=preload_update(state.preload, run, is_preloading),
        observer=HeightState(beta, h_info, h_eta),
        est_warm=_sel(est.ok, est.solution.warm(), state.est_warm),
        ctl_warm=_sel(ctl.ok, ctl.solution.warm(), state.ctl_warm),
    ))
    nf = 3 * task.n_contacts
    lam_c = ctl.lam[nf:]
    # the control QP's deformation and wrench transport at (g_o, g_h), the same expressions
    # (closed forms), so XLA computes them once (CSE) instead of again through system.*
    X_est = _estimate.deformation_and_jacobian(task, g_o, g_h)[0]
    T_c = _control.cup_wrench_maps(X_est, W, K)[0]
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
        hold=modes.hold, preload=is_preloading, height=beta,
    )
    return new_state, command, info


def specialize(params: ControllerParams) -> Callable[[State, Observation], tuple[State, Command, Info]]:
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
