"""The height observer (``init_height="observe"``, the default) and the one-off height
corrections ("table", "pad") of the controller (``docs/estimation_control.md`` §7).

After each good, sealed step :func:`height_update` refines β = (δ table height, ε contact
offset along the face normal[, ξ object offset across the pivot edge[, κ contact compliance
along the normal]]) (m, m, m, m/N) from where the cup model puts the contact point, by
recursive least squares; :func:`apply_height` moves the table, C' and the object estimate by
the new β̂.  Its state is :class:`HeightState` (``observer_init`` / ``observer_update``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from cupjax.core import estimate as _estimate
from cupjax.core import spatial as sp
from cupjax.core import system as S
from cupjax.core.linalg import inv3 as _inv3
from cupjax.core.spatial import Pose
from cupjax.core.task import Task

if TYPE_CHECKING:  # annotations only (the parameters module imports this one)
    from cupjax.core.controller_params import ControllerParams

__all__ = ["HeightState", "observer_init", "observer_update", "height_update", "height_rows", "measurement_information",
           "apply_height",
           "initial_height", "measured_contact_point", "INIT_HEIGHT_MODES", "MAX_INIT_HEIGHT"]


class HeightState(NamedTuple):
    """The observer's state: ``beta`` (nβ,) the estimate (m, m, m, m/N; nβ = len(height_prior)),
    ``info`` (nβ, nβ) the accumulated information (1/m², prior excluded), ``eta`` (nβ,) the
    accumulated information vector (1/m)."""

    beta: jnp.ndarray
    info: jnp.ndarray
    eta: jnp.ndarray


def observer_init(n: int, dtype: Any) -> HeightState:
    """No information yet: β = 0 (nominal heights), n unknowns."""
    return HeightState(jnp.zeros(n, dtype), jnp.zeros((n, n), dtype), jnp.zeros(n, dtype))


def observer_update(params: ControllerParams, task: Task, h: HeightState, g_o: Pose, g_h: Pose, X_knn: ArrayLike, anchors: ArrayLike,
                    W: ArrayLike=None, K: ArrayLike=None) -> HeightState:
    """:func:`height_update` on a :class:`HeightState`."""
    return HeightState(*height_update(params, task, g_o, g_h, X_knn, anchors, h.beta, h.info, h.eta, W, K))


INIT_HEIGHT_MODES = ("off", "table", "pad", "observe")
MAX_INIT_HEIGHT = 0.01  # m: larger measured height corrections are clipped (a wrong wrench, not a table)


def measured_contact_point(task: Task, g_h: Pose, X: ArrayLike) -> jnp.ndarray:
    """Where the hand pose and a cup deformation ``X`` (m, rad) put the contact frame's
    origin: ``p(C · X)`` (m, world), C the undeformed cup frame at the hand ``g_h``."""
    return sp.pose_compose(S.cup_frame(task, g_h), sp.deformation_pose(X)).p


def initial_height(params: ControllerParams, g_o: Pose, g_h: Pose, W: ArrayLike) -> jnp.ndarray:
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


def height_rows(params: ControllerParams, task: Task, g_o: Pose, g_h: Pose, X_knn: ArrayLike, anchors: ArrayLike=None, W: ArrayLike=None) -> tuple[jnp.ndarray, jnp.ndarray]:
    """One measurement of the height observer (``init_height="observe"``): ``(A (3, nβ), r (3,))``
    (:func:`_projected_rows`, which also returns the projector)."""
    A, r, _ = _projected_rows(params, task, g_o, g_h, X_knn, anchors, W)
    return A, r


def _projected_rows(params: ControllerParams, task: Task, g_o: Pose, g_h: Pose, X_knn: ArrayLike, anchors: ArrayLike=None, W: ArrayLike=None) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """``(A (3, nβ), r (3,), P (3, 3))``: the rows, the residual and the projector P⊥ below.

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
    return sp.mm(P, cols), sp.mv(P, r), P


def _trace(M):
    """Trace of a small square matrix as a sum of its diagonal entries (no reduction kernel)."""
    return sum(M[..., i, i] for i in range(M.shape[-1]))


def _spd_solve(M, Y):
    """``M⁻¹ Y`` for an SPD ``M`` (n, n) by Cholesky and two triangular solves (M read
    from its lower triangle)."""
    L = jax.lax.linalg.cholesky(M, symmetrize_input=False)
    Z = jax.lax.linalg.triangular_solve(L, Y, left_side=True, lower=True)
    return jax.lax.linalg.triangular_solve(L, Z, left_side=True, lower=True, transpose_a=True)


def _axial_force(W) -> jnp.ndarray:
    """f (N): the axial component W_z of the measured tip wrench (C axes) that κ multiplies."""
    if W is None:
        raise ValueError("the height observer's fourth unknown κ (len(height_prior) == 4) needs the measured "
                         "tip wrench: pass W (N, N·m, C axes) to height_rows / height_update / _apply_height")
    return W[2]


def measurement_information(params: ControllerParams, g_h: Pose, P: ArrayLike, K: ArrayLike=None) -> jnp.ndarray:
    """(3, 3) the information (1/m²) of one projected measurement ``P r``: the inverse of its
    covariance on the range of P.  The covariance is ``height_noise² I`` plus, with
    ``params.cup_force_error`` σ_w (6,) and the step's stiffness ``K`` (6, 6), the cup model's
    own uncertainty of the contact point at this operating point, ``R_C [K⁻¹ diag(σ_w²) K⁻ᵀ]_pp R_Cᵀ``
    (m², world; R_C the cup frame at the hand): where the cup is soft its deformation, and so
    the contact point it places, is that much less certain (docs/estimation_control.md §7)."""
    P = jnp.asarray(P)
    S_ = params.height_noise**2 * jnp.eye(3)
    if params.cup_force_error.shape[0] and K is not None:
        C = jnp.linalg.solve(jnp.asarray(K), jnp.diag(params.cup_force_error))[:3]  # K⁻¹ diag(σ_w), position rows
        R_c = S.cup_frame(params.task, g_h).R
        RC = sp.mm(R_c, C)
        S_ = S_ + sp.mm(RC, RC.T)
    # P S Pᵀ is singular off the range of P; c (I − P) fills it (c = the mean variance, so M stays
    # well conditioned), and the inverse acts as the pseudo-inverse on the projected rows (which
    # lie in P's range)
    c = _trace(S_) / 3.0
    M = sp.mm(sp.mm(P, S_), P.T) + c * (jnp.eye(3) - P)
    return _inv3(0.5 * (M + M.T))


def height_update(params: ControllerParams, task: Task, g_o: Pose, g_h: Pose, X_knn: ArrayLike, anchors: ArrayLike, beta: ArrayLike, info: ArrayLike, eta: ArrayLike, W: ArrayLike=None, K: ArrayLike=None) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Recursive least squares of β = (δ, ε[, ξ[, κ]]) (m, m/N) over the steps so far (prior N(0,
    diag(height_prior²)), per-step information :func:`measurement_information` — ``height_noise``
    per axis, plus the cup model's uncertainty at the step's stiffness ``K`` when
    ``params.cup_force_error`` is set): returns ``(β̂, info, eta)``, β̂ clipped to ±``MAX_INIT_HEIGHT``."""
    A, r, P = _projected_rows(params, task, g_o, g_h, X_knn, anchors, W)
    Wm = measurement_information(params, g_h, P, K)
    WA = sp.mm(Wm, A)
    info = info + sp.mm(A.T, WA)
    eta = eta + sp.mv(WA.T, r + sp.mv(A, beta))
    M = jnp.diag(1.0 / params.height_prior**2) + info
    if beta.shape[0] == 2:  # the 2×2 solve by Cramer's rule (elementwise, no LU kernels)
        det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
        beta_n = jnp.stack([M[1, 1] * eta[0] - M[0, 1] * eta[1], M[0, 0] * eta[1] - M[1, 0] * eta[0]]) / det
    else:  # M is SPD (prior + information): Cholesky
        beta_n = _spd_solve(M, eta[:, None])[:, 0]
    ok = jnp.all(jnp.isfinite(beta_n))
    beta_n = jnp.clip(jnp.where(ok, beta_n, beta), -MAX_INIT_HEIGHT, MAX_INIT_HEIGHT)
    return beta_n, info, eta


def apply_height(params: ControllerParams, beta_old: ArrayLike, beta: ArrayLike, g_o: Pose, anchors: ArrayLike, W: ArrayLike=None) -> tuple[jnp.ndarray, jnp.ndarray, Pose, jnp.ndarray]:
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
