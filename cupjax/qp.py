"""One small dense QP container and a pluggable, jittable ``solve``.

The problem (all arrays dense, float64)::

    minimize    ½ xᵀ P x + qᵀ x
    subject to  A_eq x = b_eq             (me rows)
                l ≤ C x ≤ u               (mi rows; ±inf allowed)

``solve(qp, backend)`` never raises inside jit: it returns a :class:`Solution`
whose ``status`` says whether ``x`` may be used.  The front end is shared by
every backend (``docs/estimation_control.md`` §QP):

1. **Scaling.**  Variables are scaled by ``x = diag(x_scale) x̃`` (the caller
   gives the natural size of each variable: m, rad, N, N·m); every equality and
   inequality row is normalised to unit length in x̃; the cost is divided by the
   largest diagonal entry of its Hessian.
2. **Null-space elimination of the equalities.**  ``x̃ = x̃₀ + B z``.  A pivoted QR
   of Ãᵀ taken without gradient gives the row-space basis ``V_r`` (``eq_rank`` columns),
   the null-space basis ``V₀`` and ``U_r`` selecting ``eq_rank`` independent rows; with
   ``A_r = U_rᵀÃ`` and ``M = A_r V_r``: ``x̃₀ = V_r M⁻¹ U_rᵀ b̃`` and
   ``B = V₀ − V_r M⁻¹ A_r V₀`` (so ``A_r B = 0`` exactly, ``B = V₀`` at the given
   data, and derivatives go through linear solves only).  ``eq_rank`` is static (the
   builder knows the structural rank, e.g. two sticking corners of one edge give
   5 independent rows out of 6).  Inconsistent equalities show up as a large
   residual ``‖Ã x̃₀ − b̃‖`` and make the status PRIMAL_INFEASIBLE.
3. The reduced problem ``min ½zᵀHz + gᵀz  s.t. l_r ≤ G z ≤ u_r`` goes to the
   backend: :class:`BoxOSQPBackend` (jaxopt's ``BoxOSQP``, infeasibility
   detection on; the default) or :class:`InteriorPointBackend` (a dense
   Mehrotra primal–dual interior point that stops at convergence: fast on CPU
   at these sizes, vmap-friendly, differentiable implicitly or by unrolling).
   Rows whose bounds are one-sided by construction (``QP.sides``) enter the
   interior point once, not as a two-sided pair with a dummy side.
4. **Independent validation.**  Whatever the backend says, the returned ``x`` is
   checked for finiteness, equality residual and bound violation (in the
   normalised row units of step 1).  A backend "solved" that fails these checks
   becomes ``INVALID``; ``Solution.ok`` is true only for a validated solve.

Status codes (``Solution.status``): 0 UNSOLVED (not converged), 1 SOLVED,
2 DUAL_INFEASIBLE, 3 PRIMAL_INFEASIBLE (BoxOSQP: certificate; interior point:
primal residual did not converge, or inconsistent equalities), 4 INVALID
(non-finite or constraint-violating result, whatever the backend reported).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

__all__ = [
    "QP",
    "Solution",
    "WarmStart",
    "BoxOSQPBackend",
    "InteriorPointBackend",
    "solve",
    "UNSOLVED",
    "SOLVED",
    "DUAL_INFEASIBLE",
    "PRIMAL_INFEASIBLE",
    "INVALID",
]

UNSOLVED, SOLVED, DUAL_INFEASIBLE, PRIMAL_INFEASIBLE, INVALID = 0, 1, 2, 3, 4

_BIG = 1e9  # |bound| ≥ this (in normalised units) counts as absent for the interior point


@dataclass(frozen=True)
class QP:
    """Dense QP data (see module doc).  Units are the caller's (SI).

    P: (n, n) symmetric PSD.  q: (n,).
    A_eq: (me, n), b_eq: (me,).  C: (mi, n), l, u: (mi,), ±inf allowed.
    x_scale: (n,) natural size of each variable (e.g. 1e-3 for m, 1 for N).
    eq_rank: static structural rank of ``A_eq`` (None: ``me``, full row rank).
    sides: static string of length ``mi`` or None: per inequality row, which bounds
      may be finite: ``"l"`` (only ``l``; ``u`` is +inf), ``"u"`` (only ``u``) or ``"b"``
      (either or both, checked at run time).  The builder knows this statically; the
      interior point then carries one row per finite side instead of two per row (an
      absent bound otherwise becomes a dummy ``0·z ≤ 1`` row).  A bound declared absent
      but finite is ignored by the interior point and caught by the validation
      (status INVALID).  None: every row ``"b"``.
    """

    P: jnp.ndarray
    q: jnp.ndarray
    A_eq: jnp.ndarray
    b_eq: jnp.ndarray
    C: jnp.ndarray
    l: jnp.ndarray
    u: jnp.ndarray
    x_scale: jnp.ndarray
    eq_rank: int | None = field(default=None, metadata=dict(static=True))
    sides: str | None = field(default=None, metadata=dict(static=True))

    @property
    def n(self) -> int:
        return self.q.shape[-1]

    @property
    def n_eq(self) -> int:
        return self.b_eq.shape[-1]

    @property
    def n_ineq(self) -> int:
        return self.l.shape[-1]

    @staticmethod
    def make(P, q, A_eq=None, b_eq=None, C=None, l=None, u=None, x_scale=None, eq_rank=None,
             sides=None) -> "QP":
        """Build a QP, filling absent blocks with empty arrays; checks shapes (and, for
        concrete bounds, that ``sides`` matches them)."""
        P = jnp.asarray(P, float)
        q = jnp.asarray(q, float)
        n = q.shape[-1]
        if P.shape[-2:] != (n, n):
            raise ValueError(f"QP: P has shape {P.shape}, expected (..., {n}, {n}) to match q {q.shape}")
        A_eq = jnp.zeros((0, n)) if A_eq is None else jnp.asarray(A_eq, float)
        b_eq = jnp.zeros((A_eq.shape[-2],)) if b_eq is None else jnp.asarray(b_eq, float)
        C = jnp.zeros((0, n)) if C is None else jnp.asarray(C, float)
        mi = C.shape[-2]
        l = -jnp.inf * jnp.ones((mi,)) if l is None else jnp.asarray(l, float)
        u = jnp.inf * jnp.ones((mi,)) if u is None else jnp.asarray(u, float)
        x_scale = jnp.ones((n,)) if x_scale is None else jnp.asarray(x_scale, float)
        if A_eq.shape[-1] != n or C.shape[-1] != n:
            raise ValueError(f"QP: A_eq {A_eq.shape} / C {C.shape} must have {n} columns")
        if b_eq.shape[-1] != A_eq.shape[-2] or l.shape[-1] != mi or u.shape[-1] != mi:
            raise ValueError(f"QP: rhs shapes b_eq {b_eq.shape}, l {l.shape}, u {u.shape} do not match "
                             f"A_eq {A_eq.shape}, C {C.shape}")
        if eq_rank is not None and not 0 <= eq_rank <= min(A_eq.shape[-2], n):
            raise ValueError(f"QP: eq_rank={eq_rank} impossible for A_eq of shape {A_eq.shape}")
        if sides is not None:
            sides = str(sides)
            if len(sides) != mi or set(sides) - set("lub"):
                raise ValueError(f"QP: sides must be a string of {mi} characters from 'l', 'u', 'b', got {sides!r}")
            if not isinstance(l, jax.core.Tracer) and not isinstance(u, jax.core.Tracer) and l.ndim == 1:
                import numpy as np

                ln, un = np.asarray(l), np.asarray(u)
                bad = [i for i, c in enumerate(sides) if (c == "l" and np.isfinite(un[i]))
                       or (c == "u" and np.isfinite(ln[i]))]
                if bad:
                    raise ValueError(f"QP: rows {bad} have a finite bound that sides={sides!r} declares absent")
        return QP(P, q, A_eq, b_eq, C, l, u, x_scale, eq_rank, sides)


jax.tree_util.register_dataclass(QP, data_fields=["P", "q", "A_eq", "b_eq", "C", "l", "u", "x_scale"],
                                 meta_fields=["eq_rank", "sides"])


class WarmStart(NamedTuple):
    """Backend-independent warm start: primal x (n,) and inequality duals y (mi,), original units."""

    x: jnp.ndarray
    y: jnp.ndarray


class Solution(NamedTuple):
    """Result of :func:`solve` (original units).

    x: (n,) primal solution.
    duals: (eq (me,), ineq (mi,)) multipliers; ineq > 0 means the upper bound is
      active, < 0 the lower one (sign convention of OSQP).
    status: int code (module doc).  ok: SOLVED and validated.
    primal_residual: max normalised violation of equalities and bounds.
    dual_residual: ∞-norm of the stationarity residual of the reduced problem.
    iterations: backend iterations.
    backend_status: what the backend itself reported (before validation).
    """

    x: jnp.ndarray
    duals: tuple[jnp.ndarray, jnp.ndarray]
    status: jnp.ndarray
    primal_residual: jnp.ndarray
    dual_residual: jnp.ndarray
    iterations: jnp.ndarray
    backend_status: jnp.ndarray

    @property
    def ok(self) -> jnp.ndarray:
        return self.status == SOLVED

    def warm(self) -> WarmStart:
        return WarmStart(self.x, self.duals[1])


def cold_start(qp: QP) -> WarmStart:
    """A zero warm start of the right shapes."""
    return WarmStart(jnp.zeros_like(qp.q), jnp.zeros_like(qp.l))


# ---------------------------------------------------------------------------------------------
# front end: scaling and null-space elimination


class _Reduced(NamedTuple):
    H: jnp.ndarray  # (nz, nz)
    g: jnp.ndarray  # (nz,)
    G: jnp.ndarray  # (mi, nz)
    lr: jnp.ndarray  # (mi,)
    ur: jnp.ndarray
    x0: jnp.ndarray  # (n,) scaled particular solution
    B: jnp.ndarray  # (n, nz) scaled null-space basis
    D: jnp.ndarray  # (n,) variable scales
    Pt: jnp.ndarray  # scaled, cost-normalised P
    qt: jnp.ndarray
    At: jnp.ndarray  # normalised equality rows (scaled variables)
    bt: jnp.ndarray
    Ct: jnp.ndarray  # normalised inequality rows
    lt: jnp.ndarray
    ut: jnp.ndarray
    eq_norm: jnp.ndarray
    in_norm: jnp.ndarray
    cost_scale: jnp.ndarray
    eq_res: jnp.ndarray  # residual of the particular solution (inconsistency)
    V0: jnp.ndarray  # (n, nz) orthonormal null-space basis (no gradient); B = V0 at the data
    Ur: jnp.ndarray  # (me, r) row combination; Vr (n, r) row space; Minv = (A_r V_r)⁻¹ (r, r)
    Vr: jnp.ndarray
    Minv: jnp.ndarray
    sides: str | None = None  # static (QP.sides)


def _row_normalise(A, *rhs):
    nrm = jnp.linalg.norm(A, axis=-1)
    nrm = jnp.where(nrm > 1e-300, nrm, 1.0)
    return (A / nrm[:, None],) + tuple(r / nrm for r in rhs) + (nrm,)


def _lower_solve_unrolled(L, Bm):
    """``L⁻¹ Bm`` for lower-triangular ``L`` (n, n), by forward substitution unrolled over the
    n rows (element-wise products and sums of rows: fuses on a GPU, where a batched
    ``trsm`` is a cuBLAS call per solve)."""
    n = L.shape[-1]
    X = []
    for i in range(n):
        r = Bm[i]
        for k in range(i):
            r = r - L[i, k] * X[k]
        X.append(r / L[i, i])
    return jnp.stack(X)


def _cholesky_unrolled(M):
    """The lower Cholesky factor of the SPD ``M`` (n, n), column by column, unrolled (reads the
    lower triangle; NaN where M is not positive definite, as LAPACK's through jax)."""
    n = M.shape[-1]
    rows = jnp.arange(n)
    cols = []
    for j in range(n):
        c = M[:, j]
        for k in range(j):
            c = c - cols[k] * cols[k][j]
        cols.append(jnp.where(rows >= j, c / jnp.sqrt(c[j]), 0.0))
    return jnp.stack(cols, axis=1)


_UNROLL_MAX = 12  # the GPU path unrolls dense factorisations up to this size


def _lower_solve(L, Bm):
    """``L⁻¹ Bm`` (L lower triangular): LAPACK ``trsm`` on the CPU; unrolled elsewhere
    (:func:`_lower_solve_unrolled`) for n ≤ 2 · ``_UNROLL_MAX``."""
    lapack = lambda L, Bm: jax.lax.linalg.triangular_solve(L, Bm, left_side=True, lower=True)
    if L.shape[-1] > 2 * _UNROLL_MAX:
        return lapack(L, Bm)
    return jax.lax.platform_dependent(L, Bm, cpu=lapack, default=_lower_solve_unrolled)


def _cholesky_solve_factor(M, Bm):
    """``X = L⁻¹ Bm`` with ``M = L Lᵀ`` (M SPD, lower triangle read): LAPACK ``potrf`` + ``trsm``
    on the CPU; unrolled (:func:`_cholesky_unrolled`, :func:`_lower_solve_unrolled`) elsewhere
    for n ≤ ``_UNROLL_MAX``."""
    def lapack(M, Bm):
        L = jax.lax.linalg.cholesky(M, symmetrize_input=False)
        return jax.lax.linalg.triangular_solve(L, Bm, left_side=True, lower=True)

    if M.shape[-1] > _UNROLL_MAX:
        return lapack(M, Bm)
    return jax.lax.platform_dependent(M, Bm, cpu=lapack,
                                      default=lambda M, Bm: _lower_solve_unrolled(_cholesky_unrolled(M), Bm))


@jax.custom_jvp
def _inv_lower(M):
    """``M⁻¹`` for an ``M`` that is lower triangular at its value (``A_r V_r = R₁₁ᵀ`` of the
    pivoted QR, up to round-off in its upper part), by one triangular solve instead of an LU;
    the derivative is the general ``−M⁻¹ dM M⁻¹`` (the tangent ``dM`` is not triangular)."""
    return _lower_solve(M, jnp.eye(M.shape[-1], dtype=M.dtype))


@_inv_lower.defjvp
def _inv_lower_jvp(primals, tangents):
    (M,), (dM,) = primals, tangents
    Mi = _inv_lower(M)
    return Mi, -Mi @ dM @ Mi


def _pivoted_basis_lapack(A, rank: int):
    """``(Q (n, n), piv (rank,))`` of LAPACK's pivoted QR ``A[:, piv] = Q R`` (``geqp3`` + ``orgqr``)."""
    Q, _, piv = jax.scipy.linalg.qr(A, pivoting=True, mode="full")
    return Q, piv[:rank].astype(jnp.int32)


def _pivoted_basis_householder(A, rank: int):
    """The same basis as :func:`_pivoted_basis_lapack`, by ``rank`` Householder steps with
    column pivoting written as plain element-wise ops and reductions (no solver call).

    Step k takes the unused column of largest norm below row k (its rows ≥ k), reflects it
    onto ``e_k`` and accumulates ``Q = H₁ ⋯ H_k``.  Columns are never permuted (the chosen
    one is masked as used), so everything is masks and one-hot sums: on a GPU each step
    fuses into a few kernels, where XLA's pivoted QR runs on the host (``hybrid_geqp3``:
    LAPACK on the CPU, with a device↔host copy) and ``orgqr`` loops over the batch.  The
    first ``rank`` columns of Q span the chosen columns (so ``A[:, piv]ᵀ Q[:, :rank]`` is
    lower triangular), the others their orthogonal complement; only that rank-``rank``
    split is used by :func:`_reduce`, and the QP's solution does not depend on the bases
    chosen within the two subspaces (the interior point is equivariant under an orthogonal
    change of the reduced variables)."""
    n, me = A.shape
    dt = A.dtype
    rows, cols = jnp.arange(n), jnp.arange(me)
    Q = jnp.eye(n, dtype=dt)
    R = A
    used = jnp.zeros((me,), bool)
    piv = []
    for k in range(rank):
        below = (rows >= k)[:, None]
        nrm2 = jnp.where(used, -1.0, jnp.sum(jnp.where(below, R * R, 0.0), axis=0))
        p = jnp.argmax(nrm2).astype(jnp.int32)  # first of the largest, as LAPACK's idamax
        hot = cols == p
        x = jnp.sum(jnp.where(hot[None, :] & below, R, 0.0), axis=1)  # column p, zero above row k
        nx = jnp.sqrt(jnp.sum(x * x))
        alpha = jnp.where(x[k] >= 0, -nx, nx)
        v = jnp.where(rows == k, x - alpha, x)
        vv = jnp.sum(v * v)
        beta = jnp.where(vv > 0, 2.0 / jnp.where(vv > 0, vv, 1.0), 0.0)
        R = R - (beta * v)[:, None] * jnp.sum(v[:, None] * R, axis=0)[None, :]
        Q = Q - jnp.sum(Q * v[None, :], axis=1)[:, None] * (beta * v)[None, :]
        used = used | hot
        piv.append(p)
    return Q, jnp.stack(piv)


def _pivoted_basis(A, rank: int):
    """Orthonormal ``Q`` (n, n) and pivots ``piv`` (rank,) of a rank-revealing QR of ``A`` (n, me):
    LAPACK on the CPU, :func:`_pivoted_basis_householder` elsewhere (GPU)."""
    return jax.lax.platform_dependent(A, cpu=functools.partial(_pivoted_basis_lapack, rank=rank),
                                      default=functools.partial(_pivoted_basis_householder, rank=rank))


def _reduce(qp: QP) -> _Reduced:
    n = qp.n
    D = qp.x_scale
    Pt = D[:, None] * qp.P * D[None, :]
    Pt = 0.5 * (Pt + Pt.T)
    qt = D * qp.q
    cost_scale = jnp.maximum(jnp.max(jnp.abs(jnp.diag(Pt))), 1e-300)
    cost_scale = jnp.where(jnp.isfinite(cost_scale), cost_scale, 1.0)
    Pt = Pt / cost_scale
    qt = qt / cost_scale
    At, bt, eq_norm = _row_normalise(qp.A_eq * D[None, :], qp.b_eq)
    Ct, lt, ut, in_norm = _row_normalise(qp.C * D[None, :], qp.l, qp.u)
    me = qp.n_eq
    rank = me if qp.eq_rank is None else qp.eq_rank
    if me == 0 or rank == 0:
        x0 = jnp.zeros((n,), Pt.dtype)
        B = jnp.eye(n, dtype=Pt.dtype)
        V0 = B
        Ur = jnp.zeros((me, 0), Pt.dtype)
        Vr = jnp.zeros((n, 0), Pt.dtype)
        Minv = jnp.zeros((0, 0), Pt.dtype)
        eq_res = jnp.max(jnp.abs(bt), initial=0.0)
    else:
        # bases from a factorisation taken without gradient; the maps below are exact for
        # the current data and differentiate through linear solves only (an SVD derivative
        # is singular for repeated singular values)
        # (pivoted QR of Ãᵀ: 3x cheaper than an SVD here; the first `rank` pivots pick
        # independent rows, the last n − rank columns of Q span the null space)
        Qf, piv = _pivoted_basis(jax.lax.stop_gradient(At).T, rank)
        Ur = jax.nn.one_hot(piv[:rank], me, dtype=At.dtype).T  # (me, rank) row selection
        Vr = Qf[:, :rank]  # (n, rank) row space
        V0 = Qf[:, rank:]  # (n, n - rank) null space
        Ar = Ur.T @ At  # (rank, n), full row rank
        br = Ur.T @ bt
        M = Ar @ Vr  # (rank, rank), invertible; = R₁₁ᵀ (lower triangular) at these data
        Minv = _inv_lower(M)  # one triangular solve for x0, B and the equality multipliers
        x0 = Vr @ (Minv @ br)
        B = V0 - Vr @ (Minv @ (Ar @ V0))  # Ar B = 0 exactly; B = V0 at these data
        eq_res = jnp.max(jnp.abs(At @ x0 - bt))
    H = B.T @ Pt @ B
    H = 0.5 * (H + H.T)
    g = B.T @ (Pt @ x0 + qt)
    G = Ct @ B
    c0 = Ct @ x0
    return _Reduced(H, g, G, lt - c0, ut - c0, x0, B, D, Pt, qt, At, bt, Ct, lt, ut, eq_norm, in_norm,
                    cost_scale, eq_res, V0, Ur, Vr, Minv, qp.sides)


# ---------------------------------------------------------------------------------------------
# backends (hashable, static; solver objects are built once, outside jit)


@dataclass(frozen=True)
class BoxOSQPBackend:
    """jaxopt ``BoxOSQP`` on the reduced problem, infeasibility detection on.

    tol: absolute/relative KKT tolerance in the normalised units of the reduced problem.
    maxiter: iteration cap (no max-iter status: it returns UNSOLVED).
    eq_qp_solve: 'lu' (dense, exact; default at these sizes) or 'cg'.
    """

    tol: float = 1e-8
    maxiter: int = 4000
    eq_qp_solve: str = "lu"

    def solver(self):
        return _boxosqp(self.tol, self.maxiter, self.eq_qp_solve)

    def run(self, red: _Reduced, init: WarmStart | None):
        solver = self.solver()
        params_obj = (red.H, red.g)
        params_ineq = (red.lr, red.ur)
        if init is None:
            sol = solver.run(None, params_obj=params_obj, params_eq=red.G, params_ineq=params_ineq)
        else:
            from jaxopt._src.base import KKTSolution

            z0 = _project_init(red, init.x)
            y0 = _scale_duals_in(red, init.y)
            Gz = red.G @ z0
            init_params = KKTSolution((z0, jnp.clip(Gz, red.lr, red.ur)), y0,
                                      (jnp.minimum(y0, 0.0), jnp.maximum(y0, 0.0)))
            sol = solver.run(init_params, params_obj=params_obj, params_eq=red.G, params_ineq=params_ineq)
        z = sol.params.primal[0]
        y = sol.params.dual_eq  # multipliers of l ≤ Gz ≤ u (OSQP sign)
        return z, y, sol.state.status, sol.state.iter_num




@functools.lru_cache(maxsize=None)
def _boxosqp_class():
    """BoxOSQP with OSQP's guard on its infeasibility certificates.

    jaxopt 0.8.5 declares a problem primal (dual) infeasible whenever the dual (primal)
    iterate did not change between two checks, because its test ``‖Aᵀδy‖ ≤ tol·‖δy‖``
    holds trivially for ``δy = 0`` (e.g. no active constraint, or an exactly converged
    iterate).  OSQP itself only tests certificates with ``‖δ‖ > 0``; so do we."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from jaxopt import BoxOSQP
        from jaxopt.tree_util import tree_inf_norm

    class _GuardedBoxOSQP(BoxOSQP):
        def _check_primal_infeasability(self, error, status, delta_y, ATdy, l, u):
            e2, s2 = super()._check_primal_infeasability(error, status, delta_y, ATdy, l, u)
            real = tree_inf_norm(delta_y) > 1e-12
            return jnp.where(real, e2, error), jnp.where(real, s2, status)

        def _check_dual_infeasability(self, error, status, delta_x, Q, c, Adx, l, u):
            e2, s2 = super()._check_dual_infeasability(error, status, delta_x, Q, c, Adx, l, u)
            real = tree_inf_norm(delta_x) > 1e-12
            return jnp.where(real, e2, error), jnp.where(real, s2, status)

    return _GuardedBoxOSQP


@functools.lru_cache(maxsize=None)
def _boxosqp(tol: float, maxiter: int, eq_qp_solve: str):
    return _boxosqp_class()(tol=tol, maxiter=maxiter, check_primal_dual_infeasability=True,
                            eq_qp_solve=eq_qp_solve, primal_infeasible_tol=1e-6, dual_infeasible_tol=1e-6,
                            jit=True)


@dataclass(frozen=True)
class InteriorPointBackend:
    """Dense Mehrotra predictor–corrector interior point on the reduced problem.

    iters: the most Newton iterations (each: one Cholesky of the reduced Hessian).
    tol: convergence tolerance on normalised residuals and the duality measure.
    early_exit: True (default): ``lax.while_loop`` until converged (at most ``iters``),
      differentiated implicitly (a custom JVP that solves the iteration's own Newton
      system at the solution: forward and reverse mode; under vmap the loop runs until
      the slowest lane converges).  False: a ``lax.scan`` of exactly ``iters`` iterations,
      differentiated by unrolling; a converged iteration is skipped with ``lax.cond``
      (costs a residual check on one problem, a full select under vmap).
    Either way the answer does not depend on ``iters`` once it suffices.  At convergence
    the duality measure is < tol, so the central-path bias of the derivatives is of that
    order (compare qpax's ``target_kappa`` smoothing, 1e-3 by default).
    """

    iters: int = 25
    tol: float = 1e-9
    early_exit: bool = True

    def run(self, red: _Reduced, init: WarmStart | None):
        return _interior_point(red, init, self.iters, self.tol, self.early_exit)


def _runs(idx):
    """The static index list as contiguous ``(start, stop)`` runs; None if more than 8."""
    runs = []
    for i in idx:
        if runs and runs[-1][1] == i:
            runs[-1][1] = i + 1
        else:
            runs.append([i, i + 1])
    return runs if len(runs) <= 8 else None


def _take_rows(A, idx):
    """``A[idx]`` for a static index list, as slices of its contiguous runs (which XLA
    fuses into the consumer) instead of a gather kernel."""
    runs = _runs(idx)
    if runs is None:
        return A[jnp.asarray(idx, int)]
    if not runs:
        return A[:0]
    return jnp.concatenate([A[a:b] for a, b in runs], 0)


def _put_rows(x, idx, n):
    """The length-``n`` vector with ``x`` at the static rows ``idx`` (unique) and zeros
    elsewhere: pads of its contiguous runs instead of a scatter kernel."""
    runs = _runs(idx)
    if runs is None:
        return jnp.zeros((n,), x.dtype).at[jnp.asarray(idx, int)].add(x)
    out, k = jnp.zeros((n,), x.dtype), 0
    for a, b in runs:
        out = out + jnp.pad(x[k:k + b - a], (a, n - b))
        k += b - a
    return out


def _two_sided(red: _Reduced):
    """One-sided form ``G₁z ≤ h₁`` and the signed map back to the duals of ``l ≤ Gz ≤ u``.

    Rows declared ``"u"`` (``"l"``) in ``QP.sides`` give one row ``Gz ≤ u`` (``−Gz ≤ −l``);
    ``"b"`` rows give both, and a side that is absent at run time becomes ``0·z ≤ 1``.
    Returns ``(G₁, h₁, up, lo)``: the inequality rows carrying an upper / lower side
    (static index lists), in the order of ``G₁``'s rows."""
    mi = red.lr.shape[0]
    sides = "b" * mi if red.sides is None else red.sides
    up = [i for i, c in enumerate(sides) if c in "ub"]
    lo = [i for i, c in enumerate(sides) if c in "lb"]
    Gu, Gl = _take_rows(red.G, up), _take_rows(red.G, lo)
    hu, hl = _take_rows(red.ur, up), _take_rows(red.lr, lo)
    bu = jnp.asarray([sides[i] == "b" for i in up], bool)
    bl = jnp.asarray([sides[i] == "b" for i in lo], bool)
    fu = ~bu | (jnp.abs(hu) < _BIG)  # declared one-sided rows are finite by construction
    fl = ~bl | (jnp.abs(hl) < _BIG)
    G1 = jnp.concatenate([jnp.where(fu[:, None], Gu, 0.0), jnp.where(fl[:, None], -Gl, 0.0)], 0)
    h1 = jnp.concatenate([jnp.where(fu, hu, 1.0), jnp.where(fl, -hl, 1.0)], 0)
    return G1, h1, up, lo


def _ip_residuals(H, g, G, h, z, s, y):
    rd = H @ z + g + G.T @ y
    rp = G @ z + s - h
    mu = jnp.dot(s, y) / G.shape[0]
    return rd, rp, mu


def _ip_converged(rd, rp, mu, tol):
    return (jnp.max(jnp.abs(rd)) < tol) & (jnp.max(jnp.abs(rp)) < tol) & (mu < tol)


def _ip_loop(H, g, G, h, z, iters: int, tol: float, early_exit: bool):
    """Mehrotra predictor–corrector on ``min ½zᵀHz + gᵀz s.t. Gz ≤ h`` from ``z``.

    early_exit False: ``lax.scan`` of ``iters`` iterations; a converged iteration is
    skipped by a ``lax.cond`` (on one problem only the taken branch runs, so a spare
    iteration costs one residual check; under vmap the cond is a select).  True:
    ``lax.while_loop`` until convergence (at most ``iters``).  Returns (z, s, y, done, it)."""
    m, nz = G.shape
    s = jnp.maximum(h - G @ z, 1.0)
    y = jnp.ones((m,), H.dtype)
    eye = 1e-14 * jnp.eye(nz, dtype=H.dtype)

    def residuals(z, s, y):
        return _ip_residuals(H, g, G, h, z, s, y)

    def converged(rd, rp, mu):
        return _ip_converged(rd, rp, mu, tol)

    def max_step(v, dv):
        ratio = jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
        return jnp.minimum(1.0, jnp.min(ratio))

    def newton_update(z, s, y, rd, rp, mu):
        """One Mehrotra predictor–corrector step from a point that has not converged."""
        w = y / s
        M = H + (G.T * w[None, :]) @ G
        M = 0.5 * (M + M.T) + eye
        L = jnp.linalg.cholesky(M)

        def newton(rc):
            rhs = -rd + G.T @ ((rc - y * rp) / s)
            dz = jax.scipy.linalg.cho_solve((L, True), rhs)
            ds = -rp - G @ dz
            dy = -(rc + y * ds) / s
            return dz, ds, dy

        dz_a, ds_a, dy_a = newton(s * y)
        a_aff = jnp.minimum(max_step(s, ds_a), max_step(y, dy_a))
        mu_aff = jnp.dot(s + a_aff * ds_a, y + a_aff * dy_a) / m
        sigma = jnp.clip((mu_aff / jnp.maximum(mu, 1e-300)) ** 3, 0.0, 1.0)
        dz, ds, dy = newton(s * y + ds_a * dy_a - sigma * mu)
        a = 0.99 * jnp.minimum(max_step(s, ds), max_step(y, dy))
        a = jnp.minimum(a, 1.0)
        ok = jnp.all(jnp.isfinite(dz)) & jnp.all(jnp.isfinite(ds)) & jnp.all(jnp.isfinite(dy))
        z2 = jnp.where(ok, z + a * dz, z)
        s2 = jnp.where(ok, jnp.maximum(s + a * ds, 1e-300), s)
        y2 = jnp.where(ok, jnp.maximum(y + a * dy, 1e-300), y)
        return z2, s2, y2, ok

    def frozen(ops):
        z, s, y, *_ = ops
        return z, s, y, jnp.asarray(False)

    def unfrozen(ops):
        z, s, y, rd, rp, mu, done = ops
        # vmap turns the cond into a select that evaluates this branch for converged
        # lanes too: feed it harmless values there (the "double where"), so that neither
        # the discarded value nor its derivative sees inf/NaN
        s = jnp.where(done, 1.0, s)
        y = jnp.where(done, 1.0, y)
        rd = jnp.where(done, 0.0, rd)
        rp = jnp.where(done, 0.0, rp)
        mu = jnp.where(done, 1.0, mu)
        return newton_update(z, s, y, rd, rp, mu)

    def body(carry, _):
        z, s, y, done, it = carry
        rd, rp, mu = residuals(z, s, y)
        done = done | converged(rd, rp, mu)
        z, s, y, upd = jax.lax.cond(done, frozen, unfrozen, (z, s, y, rd, rp, mu, done))
        it = it + upd.astype(it.dtype)
        # a non-finite step (upd false while not done) leaves the point unchanged
        return (z, s, y, done, it), None

    carry0 = (z, s, y, jnp.asarray(False), jnp.asarray(0))
    if not early_exit:
        (z, s, y, done, it), _ = jax.lax.scan(body, carry0, None, length=iters)
        return z, s, y, done, it
    z, s, y, done, it, _ = _ip_while(H, g, G, h, z, iters, tol)
    return z, s, y, done, it


def _ip_while(H, g, G, h, z, iters: int, tol: float):
    """The early-exit Mehrotra loop, written for few XLA kernels per iteration.

    The iterate travels packed as one vector ``v = (z, s, y)`` and its residuals as one
    ``r = (r_d, r_p) = K v + (g, −h)`` with the constant ``K = [[H, 0, Gᵀ], [G, I, 0]]``
    (one matrix–vector product); they are computed once at the end of each iteration,
    where they also serve as the finiteness test of the step.  The whole loop state
    ``(v, r, μ, iterations, converged, finite)`` is one vector, so the end of an
    iteration is one select (and the predicate reads its last entries).  The residual
    norm and each step-length ratio test (over ``s`` and ``y`` together) are one
    reduction each.

    Newton system: with ``M = H + Gᵀ diag(y/s) G = L Lᵀ``, formed by ONE product
    ``[Gᵀ diag(y/s) | H] [G; I]``, and ``X = L⁻¹ [Gᵀ | I]`` (one triangular solve per
    iteration), the step for a right-hand side ``u = (r_c − y∘r_p)/s`` is
    ``t = X (u, −r_d) = L⁻¹(Gᵀu − r_d)`` and ``Xᵀ t = (G dz, dz)`` with
    ``dz = M⁻¹(Gᵀu − r_d)``: two matrix–vector products per solve, and ``G dz``
    comes with ``dz``.
    Returns (z, s, y, converged, iterations, max primal residual)."""
    m, nz = G.shape
    dt = H.dtype
    s = jnp.maximum(h - G @ z, 1.0)
    y = jnp.ones((m,), dt)
    eye_n = jnp.eye(nz, dtype=dt)
    Hr = H + 1e-14 * eye_n
    GI = jnp.concatenate([G, eye_n], 0)          # (m + nz, nz)
    GtI = jnp.concatenate([G.T, eye_n], 1)       # (nz, m + nz)
    K = jnp.concatenate([jnp.concatenate([H, jnp.zeros((nz, m), dt), G.T], 1),
                         jnp.concatenate([G, jnp.eye(m, dtype=dt), jnp.zeros((m, m), dt)], 1)], 0)
    k0 = jnp.concatenate([g, -h])
    floor = jnp.concatenate([jnp.full((nz,), -jnp.inf, dt), jnp.full((2 * m,), 1e-300, dt)])
    nv, nr = nz + 2 * m, nz + m
    idx = jnp.arange(nv + nr + 4)
    tail, at_it = idx >= nv + nr + 2, idx == nv + nr + 1  # the flags; the iteration count

    def res(v):  # r, μ = sᵀy / m and max |r|: one variadic reduction for both norms
        r = K @ v + k0
        rmax, sy = jax.lax.reduce((jnp.abs(r), jnp.pad(v[nz:nz + m] * v[nz + m:], (0, nz))), (0.0, 0.0),
                                  lambda p, q: (jnp.maximum(p[0], q[0]), p[1] + q[1]), (0,))
        return r, sy / m, rmax

    def ratio(v, dv):  # v + a dv ≥ 0 for a ≤ this (inf where dv ≥ 0)
        return jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)

    def pack(v, r, mu, it, conv, ok):
        return jnp.concatenate([v, r, jnp.stack([mu, it, conv, ok]).astype(dt)])

    def cond(c):  # not converged, last step finite, fewer than iters iterations
        return (c[-2] < 0.5) & (c[-1] > 0.5) & (c[-3] < iters)

    def body(c):
        v, r, mu = c[:nv], c[nv:nv + nr], c[nv + nr]
        s, y = v[nz:nz + m], v[nz + m:]
        rd, rp = r[:nz], r[nz:]
        M = jnp.concatenate([G.T * y[None, :] / s[None, :], Hr], 1) @ GI
        if nz == 1:  # one reduced variable (e.g. the estimation QP): L = √M, elementwise
            X = GtI / jnp.sqrt(M)
        else:
            X = _cholesky_solve_factor(M, GtI)  # L⁻¹[Gᵀ | I], M = L Lᵀ (reads the lower triangle)

        def newton(rc):
            t = X @ jnp.concatenate([(rc - y * rp) / s, -rd])
            o = t @ X                                  # (G dz, dz)
            dz, ds = o[m:], -rp - o[:m]
            return dz, ds, -(rc + y * ds) / s

        # predictor; its step length and μ_aff = (s + a ds)ᵀ(y + a dy) / m = (1 − a) μ + a² dsᵀdy / m
        # (the predictor's y∘ds + s∘dy = −s∘y) from one reduction
        dz_a, ds_a, dy_a = newton(s * y)
        a_s, a_y, c2 = jax.lax.reduce(
            (ratio(s, ds_a), ratio(y, dy_a), ds_a * dy_a), (jnp.inf, jnp.inf, 0.0),
            lambda p, q: (jnp.minimum(p[0], q[0]), jnp.minimum(p[1], q[1]), p[2] + q[2]), (0,))
        a_aff = jnp.minimum(1.0, jnp.minimum(a_s, a_y))
        mu_aff = (1.0 - a_aff) * mu + a_aff * a_aff * c2 / m
        sigma = jnp.clip((mu_aff / jnp.maximum(mu, 1e-300)) ** 3, 0.0, 1.0)
        dz, ds, dy = newton(s * y + ds_a * dy_a - sigma * mu)
        a_s, a_y = jax.lax.reduce((ratio(s, ds), ratio(y, dy)), (jnp.inf, jnp.inf),
                                  lambda p, q: (jnp.minimum(p[0], q[0]), jnp.minimum(p[1], q[1])), (0,))
        a = 0.99 * jnp.minimum(1.0, jnp.minimum(a_s, a_y))
        v2 = jnp.maximum(v + a * jnp.concatenate([dz, ds, dy]), floor)
        r2, mu2, rmax2 = res(v2)
        ok = jnp.isfinite(rmax2 + mu2)  # a non-finite step leaves the point unchanged and stops
        conv = ok & (rmax2 < tol) & (mu2 < tol)
        # a failed step keeps c but clears its converged / finite flags; c is read only
        # elementwise (the count as c + 1 at its own index), so the state updates in place
        new = pack(v2, r2, mu2, 0.0, conv, ok) + jnp.where(at_it, c + 1.0, 0.0)
        return jnp.where(ok, new, jnp.where(tail, 0.0, c))

    v = jnp.concatenate([z, s, y])
    r, mu, rmax = res(v)
    c = jax.lax.while_loop(cond, body, pack(v, r, mu, 0.0, (rmax < tol) & (mu < tol), True))
    v, r = c[:nv], c[nv:nv + nr]
    conv, it = c[-2] > 0.5, c[-3].astype(jnp.int32)
    return v[:nz], v[nz:nz + m], v[nz + m:], conv, it, jnp.max(jnp.abs(r[nz:]))


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _ip_implicit(iters: int, tol: float, H, g, G, h, z0):
    """The early-exit interior point, differentiated implicitly (custom JVP: forward and,
    through its linear transpose, reverse mode).  Returns (z, s, y, iterations, converged (both as float), max |primal residual|); the last three carry zero tangents."""
    z, s, y, conv, it, rpmax = _ip_while(H, g, G, h, z0, iters, tol)
    return z, s, y, it.astype(H.dtype), conv.astype(H.dtype), rpmax


@_ip_implicit.defjvp
def _ip_implicit_jvp(iters, tol, primals, tangents):
    """Tangent of the solution from the perturbed optimality conditions at the computed point:
    ``H dz + Gᵀ dy = −(dH z + dg + dGᵀ y)``, ``G dz + ds = dh − dG z``, ``y ds + s dy = 0``
    (complementarity at the final, fixed duality measure μ < tol), i.e. the Newton system of
    the iteration itself: ``(H + Gᵀ diag(y/s) G) dz = −r₁ + Gᵀ diag(y/s) r₂``.  The weights
    ``y/s`` are capped at 1e14 (an active row becomes an equality to 1e-14)."""
    H, g, G, h, z0 = primals
    dH, dg, dG, dh, _ = tangents
    z, s, y, itf, convf, rpmax = _ip_implicit(iters, tol, H, g, G, h, z0)
    w = jnp.minimum(y / s, 1e14)
    M = H + (G.T * w[None, :]) @ G
    M = 0.5 * (M + M.T) + 1e-14 * jnp.eye(H.shape[0], dtype=H.dtype)
    L = jnp.linalg.cholesky(M)
    r1 = dH @ z + dg + dG.T @ y
    r2 = dh - dG @ z
    dz = jax.scipy.linalg.cho_solve((L, True), -r1 + G.T @ (w * r2))
    dy = w * (G @ dz - r2)
    ds = r2 - G @ dz
    zero = jnp.zeros_like(itf)
    return (z, s, y, itf, convf, rpmax), (dz, ds, dy, zero, zero, zero)


def _interior_point(red: _Reduced, init: WarmStart | None, iters: int, tol: float, early_exit: bool = False):
    H, g = red.H, red.g
    G, h, up, lo = _two_sided(red)
    m, nz = G.shape
    mi = red.lr.shape[0]
    z = jnp.zeros((nz,), H.dtype) if init is None else _project_init(red, init.x)
    if m == 0:
        z = jnp.linalg.solve(H, -g)
        return z, jnp.zeros((mi,)), jnp.asarray(SOLVED), jnp.asarray(1)
    if early_exit:
        z, s, y, itf, convf, rpmax = _ip_implicit(iters, tol, H, g, G, h, z)
        it = itf.astype(jnp.int32)
        conv = convf > 0.5
    else:
        z, s, y, done, it = _ip_loop(H, g, G, h, z, iters, tol, False)
        rd, rp, mu = _ip_residuals(H, g, G, h, z, s, y)
        conv = done | _ip_converged(rd, rp, mu, tol)
        rpmax = jnp.max(jnp.abs(rp))
    rp_bad = rpmax > 1e3 * tol
    status = jnp.where(conv, SOLVED, jnp.where(rp_bad, PRIMAL_INFEASIBLE, UNSOLVED))
    # OSQP sign: + upper active, − lower active
    nu_ = len(up)
    y2 = _put_rows(y[:nu_], up, mi) - _put_rows(y[nu_:], lo, mi)
    return z, y2, status, it


def _project_init(red: _Reduced, x):
    """Reduced coordinates of a warm-start x (original units): least squares on B."""
    # a warm start carries no derivative; B = V0 (orthonormal) at the data, so z = V0ᵀ x̃
    xt = jax.lax.stop_gradient(x / red.D - red.x0)
    z = red.V0.T @ xt
    return jnp.where(jnp.all(jnp.isfinite(z)), z, 0.0)


def _scale_duals_in(red: _Reduced, y):
    y = jax.lax.stop_gradient(y * red.in_norm / red.cost_scale)
    return jnp.where(jnp.isfinite(y), y, 0.0)


# ---------------------------------------------------------------------------------------------


def solve(qp: QP, backend: Any = None, init: WarmStart | None = None, check_tol: float = 1e-6) -> Solution:
    """Solve ``qp`` with ``backend`` (default :class:`BoxOSQPBackend`), warm-started from ``init``.

    check_tol: tolerance of the independent validation (normalised units: a unit
      row of a constraint, variables in units of ``x_scale``).
    Pure JAX: jit / vmap (over the data) / grad (BoxOSQP: implicit differentiation;
    interior point: unrolled) all work; ``backend`` must be static under jit.
    """
    backend = BoxOSQPBackend() if backend is None else backend
    red = _reduce(qp)
    if qp.n_ineq == 0:  # equality-constrained only: one linear solve
        z = jnp.linalg.solve(red.H, -red.g)
        y, bstatus, iters = jnp.zeros((0,), z.dtype), jnp.asarray(SOLVED), jnp.asarray(1)
    else:
        z, y, bstatus, iters = backend.run(red, init)
    xt = red.x0 + red.B @ z
    x = red.D * xt
    # independent validation, in normalised units: the primal and dual residual norms and
    # the finiteness of (x, y) by ONE variadic max-reduction (zero-padded to one length)
    cx = red.Ct @ xt
    viol = jnp.concatenate([jnp.abs(red.At @ xt - red.bt), jnp.maximum(jnp.maximum(red.lt - cx, cx - red.ut), 0.0)])
    dres = jnp.abs(red.H @ z + red.g + red.G.T @ y)
    bad = jnp.where(jnp.isfinite(jnp.concatenate([x, y])), 0.0, 1.0)
    npad = max(viol.shape[0], dres.shape[0], bad.shape[0])
    pad = lambda a: jnp.pad(jax.lax.stop_gradient(a), (0, npad - a.shape[0]))  # diagnostics: no derivative
    primal_res, dual_res, nbad = jax.lax.reduce(
        (pad(viol), pad(dres), pad(bad)), (0.0, 0.0, 0.0),
        lambda p, q: (jnp.maximum(p[0], q[0]), jnp.maximum(p[1], q[1]), jnp.maximum(p[2], q[2])), (0,))
    finite = (nbad == 0.0) & jnp.isfinite(dual_res)
    valid = finite & (primal_res <= check_tol)
    bstatus = jnp.asarray(bstatus)
    status = jnp.where(
        red.eq_res > check_tol,
        PRIMAL_INFEASIBLE,
        jnp.where(bstatus == SOLVED, jnp.where(valid, SOLVED, INVALID), bstatus),
    )
    # duals in original units
    y_orig = y * red.cost_scale / red.in_norm
    # equality multipliers from the stationarity of the full scaled problem (least squares)
    if qp.n_eq:
        r = red.Pt @ xt + red.qt + red.Ct.T @ y
        # Ãᵀν = −r on the row space: ν = −U_r M⁻ᵀ V_rᵀ r (diagnostic; no derivative)
        r = jax.lax.stop_gradient(r)
        nu = -red.Ur @ (red.Minv.T @ (red.Vr.T @ r)) if red.Minv.shape[0] else jnp.zeros(qp.n_eq)
        nu_orig = nu * red.cost_scale / red.eq_norm
    else:
        nu_orig = jnp.zeros((0,), x.dtype)
    return Solution(x, (nu_orig, y_orig), status.astype(jnp.int32), primal_res, dual_res,
                    jnp.asarray(iters), bstatus.astype(jnp.int32))


def replace(obj, **kw):
    """dataclasses.replace re-exported for pytrees defined here."""
    return dataclasses.replace(obj, **kw)
