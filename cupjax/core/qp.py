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

The backends and their linear algebra live in :mod:`cupjax.core.qp_backends` and
:mod:`cupjax.core.linalg`; :func:`cupjax.core.qp_backends.parse_backend` turns a backend name
into a backend.

Status codes (``Solution.status``, :class:`Status`): 0 UNSOLVED (not converged), 1 SOLVED,
2 DUAL_INFEASIBLE, 3 PRIMAL_INFEASIBLE (BoxOSQP: certificate; interior point:
primal residual did not converge, or inconsistent equalities), 4 INVALID
(non-finite or constraint-violating result, whatever the backend reported).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from cupjax.core import linalg
from cupjax.core.qp_backends import (
    DUAL_INFEASIBLE,
    INVALID,
    PRIMAL_INFEASIBLE,
    SOLVED,
    UNSOLVED,
    BoxOSQPBackend,
    InteriorPointBackend,
    Reduced,
    Status,
    parse_backend,
    solve_scalar,
)

__all__ = [
    "QP",
    "Solution",
    "WarmStart",
    "BoxOSQPBackend",
    "InteriorPointBackend",
    "parse_backend",
    "solve",
    "Status",
    "UNSOLVED",
    "SOLVED",
    "DUAL_INFEASIBLE",
    "PRIMAL_INFEASIBLE",
    "INVALID",
]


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
    def make(P: ArrayLike, q: ArrayLike, A_eq: ArrayLike=None, b_eq: ArrayLike=None, C: ArrayLike=None, l: ArrayLike=None, u: ArrayLike=None, x_scale: ArrayLike=None, eq_rank: ArrayLike=None,
             sides: ArrayLike=None) -> QP:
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


def reduce_qp(qp: QP) -> Reduced:
    n = qp.n
    D = qp.x_scale
    Pt = D[:, None] * qp.P * D[None, :]
    Pt = 0.5 * (Pt + Pt.T)
    qt = D * qp.q
    cost_scale = jnp.maximum(jnp.max(jnp.abs(jnp.diag(Pt))), 1e-300)
    cost_scale = jnp.where(jnp.isfinite(cost_scale), cost_scale, 1.0)
    Pt = Pt / cost_scale
    qt = qt / cost_scale
    At, bt, eq_norm = linalg.row_normalise(qp.A_eq * D[None, :], qp.b_eq)
    Ct, lt, ut, in_norm = linalg.row_normalise(qp.C * D[None, :], qp.l, qp.u)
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
        Qf, piv = linalg.pivoted_basis(jax.lax.stop_gradient(At).T, rank)
        Ur = jax.nn.one_hot(piv[:rank], me, dtype=At.dtype).T  # (me, rank) row selection
        Vr = Qf[:, :rank]  # (n, rank) row space
        V0 = Qf[:, rank:]  # (n, n - rank) null space
        Ar = Ur.T @ At  # (rank, n), full row rank
        br = Ur.T @ bt
        M = Ar @ Vr  # (rank, rank), invertible; = R₁₁ᵀ (lower triangular) at these data
        Minv = linalg.inv_lower(M)  # one triangular solve for x0, B and the equality multipliers
        x0 = Vr @ (Minv @ br)
        B = V0 - Vr @ (Minv @ (Ar @ V0))  # Ar B = 0 exactly; B = V0 at these data
        eq_res = jnp.max(jnp.abs(At @ x0 - bt))
    H = B.T @ Pt @ B
    H = 0.5 * (H + H.T)
    g = B.T @ (Pt @ x0 + qt)
    G = Ct @ B
    c0 = Ct @ x0
    return Reduced(H, g, G, lt - c0, ut - c0, x0, B, D, Pt, qt, At, bt, Ct, lt, ut, eq_norm, in_norm,
                    cost_scale, eq_res, V0, Ur, Vr, Minv, qp.sides)



# ---------------------------------------------------------------------------------------------


def solve(qp: QP, backend: Any = None, init: WarmStart | None = None, check_tol: float = 1e-6) -> Solution:
    """Solve ``qp`` with ``backend`` (default :class:`BoxOSQPBackend`), warm-started from ``init``.

    check_tol: tolerance of the independent validation (normalised units: a unit
      row of a constraint, variables in units of ``x_scale``).
    Pure JAX: jit / vmap (over the data) / grad (BoxOSQP: implicit differentiation;
    interior point: unrolled) all work; ``backend`` must be static under jit.  A reduced
    problem without inequality rows is one linear solve, and one with a single variable left
    is solved exactly by :func:`~cupjax.core.qp_backends.solve_scalar` (no backend runs;
    ``iterations`` 0).
    """
    backend = BoxOSQPBackend() if backend is None else backend
    red = reduce_qp(qp)
    if qp.n_ineq == 0:  # equality-constrained only: one linear solve
        z = jnp.linalg.solve(red.H, -red.g)
        y, bstatus, iters = jnp.zeros((0,), z.dtype), jnp.asarray(SOLVED), jnp.asarray(1)
    elif red.H.shape[-1] == 1:  # one variable left after the equalities: the clip to an interval
        z, y, bstatus = solve_scalar(red.H, red.g, red.G, red.lr, red.ur)
        iters = jnp.asarray(0)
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


def replace(obj: Any, **kw) -> Any:
    """dataclasses.replace re-exported for pytrees defined here."""
    return dataclasses.replace(obj, **kw)
