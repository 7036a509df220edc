"""The QP backends behind :func:`cupjax.core.qp.solve`, on the reduced problem :class:`Reduced`.

* :class:`BoxOSQPBackend` — jaxopt's ``BoxOSQP`` (ADMM), infeasibility detection on, with
  OSQP's guard on its certificates; implicit derivatives.  By default its iteration is fused
  for these small dense problems (below, "The fused iteration"), a problem it leaves unsolved
  is polished on its active set, and one still unsolved falls back to the interior point.
* :class:`InteriorPointBackend` — a dense Mehrotra primal–dual interior point that stops at
  convergence (or runs a fixed count), implicit or unrolled derivatives.

Scaling.  ADMM's convergence depends on the problem's scaling, an interior point's hardly.
:class:`BoxOSQPBackend` therefore solves the reduced problem equilibrated: variables
``z = d ⊙ z'`` with ``d = diag(H)^(-1/2)`` (Jacobi) and every row of ``G diag(d)`` (with its
bounds) divided by its norm — rows that were normalised in the full space can be short after
the projection onto the equality null space (norms down to 0.08 on the metal block's control
QP, where unscaled ADMM stalls at a dual residual of 1e-2 after 4000 iterations and the scaled
one converges in about 100).  The scale factors carry no derivative: the solution mapped back
does not depend on them.

The fused iteration.  jaxopt's ``BoxOSQP.update`` makes one ADMM step per pass of its while
loop, with its step-size update and termination test as conditionals on the iteration count:
about 27 XLA CPU kernels per step on these problems.  The default backend subclasses jaxopt's
solver and overrides ``update`` alone: a pass makes the five steps between two of jaxopt's
termination checks, each two products with one stacked factor (``[x̄; z̄] = TᵀT [σx − c; ρz − y]``,
``T = L⁻¹[I, Aᵀ]``, ``LLᵀ = Q + σI + ρAᵀA``, rebuilt when ρ changes) and elementwise work, then
jaxopt's own residuals, step-size update and termination and infeasibility tests.  The iterates,
ρ, iteration count, error and status are jaxopt's to round-off (tests/test_qp.py compares them
with ``iteration="jaxopt"`` after 6 and 1001 steps); ``run``, the state and the implicit derivatives
are jaxopt's (kernel counts and times: docs/performance.md).

Backends are hashable and static under jit; their solver objects are built once, outside jit.
:func:`parse_backend` is the one place a backend *name* becomes a backend.
"""

from __future__ import annotations

import enum
import functools
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp

from cupjax.core import linalg

if TYPE_CHECKING:  # annotations only (qp imports this module)
    from cupjax.core.qp import WarmStart

with warnings.catch_warnings():  # jaxopt 0.8.5 warns on import that it is no longer maintained
    warnings.simplefilter("ignore", DeprecationWarning)
    from jaxopt import BoxOSQP
    from jaxopt.base import KKTSolution, OptStep
    from jaxopt.tree_util import tree_inf_norm

__all__ = ["Reduced", "BoxOSQPBackend", "InteriorPointBackend", "parse_backend", "polish", "equilibrate", "solve_scalar", "Status", "UNSOLVED", "SOLVED",
           "DUAL_INFEASIBLE", "PRIMAL_INFEASIBLE", "INVALID"]


class Status(enum.IntEnum):
    """``Solution.status`` (and a backend's own status) of a QP solve."""

    UNSOLVED = 0  #: not converged (iteration cap)
    SOLVED = 1  #: converged and validated
    DUAL_INFEASIBLE = 2
    PRIMAL_INFEASIBLE = 3  #: BoxOSQP certificate; interior point: primal residual stuck; inconsistent equalities
    INVALID = 4  #: non-finite or constraint-violating result, whatever the backend reported


UNSOLVED, SOLVED, DUAL_INFEASIBLE, PRIMAL_INFEASIBLE, INVALID = (Status.UNSOLVED, Status.SOLVED,
                                                                 Status.DUAL_INFEASIBLE, Status.PRIMAL_INFEASIBLE,
                                                                 Status.INVALID)

BIG = 1e9  # |bound| ≥ this (in normalised units) counts as absent for the interior point


class Reduced(NamedTuple):
    """The reduced problem ``min ½zᵀHz + gᵀz  s.t. lr ≤ G z ≤ ur`` a backend solves, and what the
    front end (:func:`cupjax.core.qp.solve`) needs to map its solution back (normalised units)."""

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


# ---------------------------------------------------------------------------------------------
# backends (hashable, static; solver objects are built once, outside jit)


@dataclass(frozen=True)
class BoxOSQPBackend:
    """jaxopt ``BoxOSQP`` on the reduced problem, infeasibility detection on.

    tol: absolute/relative KKT tolerance in the normalised units of the reduced problem.
    maxiter: iteration cap (no max-iter status: it returns UNSOLVED); the fused iteration
      rounds it up to the next 1 + 5j.
    eq_qp_solve: 'lu' (dense, exact; default at these sizes) or 'cg'; used by
      ``iteration="jaxopt"`` (the fused iteration has its own dense solve).
    iteration: "fused" (default: jaxopt's ``BoxOSQP`` with its iteration fused for the small
      dense reduced problem, module doc: the same iterates, stopping tests, step-size updates
      and status, five ADMM steps per loop pass) or "jaxopt" (jaxopt's own ``BoxOSQP.update``,
      one step per pass: the reference the fused one is tested against).
    polish: OSQP's solution polishing (:func:`polish`) after ADMM: "unsolved" (default: only
      where ADMM did not report SOLVED — on one problem the polish then costs nothing when
      ADMM converged; under vmap both branches run), "always", or "never" (ADMM alone).
    fallback: what solves a problem that ADMM (and the polish) leave UNSOLVED: "interior"
      (default: the :class:`InteriorPointBackend` on the same reduced problem, taken where it
      reports SOLVED: Newton steps do not stall where ADMM's first-order iteration can,
      docs/estimation_control.md §6) or "none".  It runs in a
      ``lax.cond``: on one problem it costs nothing where ADMM converged; under vmap both
      branches run.  An infeasibility certificate of ADMM's stands (the problem has no
      solution to fall back to).
    """

    tol: float = 1e-8
    maxiter: int = 4000
    eq_qp_solve: str = "lu"
    polish: str = "unsolved"
    iteration: str = "fused"
    fallback: str = "interior"

    def __post_init__(self):
        if self.polish not in ("unsolved", "always", "never"):
            raise ValueError(f"BoxOSQPBackend.polish must be 'unsolved', 'always' or 'never', got {self.polish!r}")
        if self.iteration not in ("fused", "jaxopt"):
            raise ValueError(f"BoxOSQPBackend.iteration must be 'fused' or 'jaxopt', got {self.iteration!r}")
        if self.fallback not in ("interior", "none"):
            raise ValueError(f"BoxOSQPBackend.fallback must be 'interior' or 'none', got {self.fallback!r}")

    def solver(self):
        if self.iteration == "fused":
            return _fused_boxosqp(self.tol, self.maxiter)
        return _boxosqp(self.tol, self.maxiter, self.eq_qp_solve)

    def run(self, red: Reduced, init: WarmStart | None):
        solver = self.solver()
        Hs, gs, Gs, ls, us, d, s = equilibrate(red)
        params_obj, params_ineq = (Hs, gs), (ls, us)
        if init is None:
            sol = solver.run(None, params_obj=params_obj, params_eq=Gs, params_ineq=params_ineq)
        else:
            z0 = _project_init(red, init.x) / d
            y0 = _scale_duals_in(red, init.y) * s
            Gz = Gs @ z0
            init_params = KKTSolution((z0, jnp.clip(Gz, *params_ineq)), y0,
                                      (jnp.minimum(y0, 0.0), jnp.maximum(y0, 0.0)))
            sol = solver.run(init_params, params_obj=params_obj, params_eq=Gs, params_ineq=params_ineq)
        zs, ys, status = sol.params.primal[0], sol.params.dual_eq, sol.state.status
        if self.polish == "always":
            zs, ys, status = polish(*params_obj, Gs, *params_ineq, zs, ys, status, self.tol)
        elif self.polish == "unsolved":
            zs, ys, status = jax.lax.cond(
                status == SOLVED, lambda a: a,
                lambda a: polish(*params_obj, Gs, *params_ineq, *a, self.tol), (zs, ys, status))
        z = d * zs
        y = ys / s  # multipliers of l ≤ Gz ≤ u (OSQP sign)
        if self.fallback == "interior":
            def interior(a):
                zi, yi, si, _ = InteriorPointBackend().run(red, init)
                ok = si == SOLVED
                return jnp.where(ok, zi, a[0]), jnp.where(ok, yi, a[1]), jnp.where(ok, si.astype(a[2].dtype), a[2])

            z, y, status = jax.lax.cond(status == UNSOLVED, interior, lambda a: a, (z, y, status))
        return z, y, status, sol.state.iter_num


def solve_scalar(H, g, G, l, u, tol: float = 1e-9):
    """The reduced problem in ONE variable, exactly: ``min ½Hz² + gz  s.t.  l ≤ G z ≤ u``
    (``H`` (1, 1), ``g`` (1,), ``G`` (m, 1)).  The rows bound z to one interval
    ``[lo, hi]`` (a row ``l_i ≤ G_i z ≤ u_i`` gives ``[l_i, u_i] / G_i``, swapped where
    ``G_i < 0``); z is the unconstrained minimiser ``−g/H`` clipped to it.  The multiplier of
    the row that sets the active end takes the whole stationarity residual (OSQP sign:
    ``y > 0`` on an upper bound, ``y < 0`` on a lower), the others are 0.  Status:
    PRIMAL_INFEASIBLE where ``lo > hi`` by more than ``tol·(1 + |lo| + |hi|)`` or a zero row's
    bounds exclude 0; DUAL_INFEASIBLE where ``H ≤ 0`` and the interval is open on the side
    ``g`` descends to.  Derivatives (in H, g, G and the bounds) are those of the clip, exact
    away from a kink; an absent (infinite) bound contributes none.  Returns
    ``(z (1,), y (m,), status)``."""
    h, c, a = H[0, 0], g[0], G[:, 0]
    zero = jnp.abs(a) <= 1e-12 * jnp.maximum(jnp.max(jnp.abs(a)), 1e-300)
    a_s = jnp.where(zero, 1.0, a)

    def ratio(b, absent):  # b / a where b is finite, else ±inf (no inf·0 in the derivative)
        fin = jnp.isfinite(b) & ~zero
        return jnp.where(fin, jnp.where(fin, b, 0.0) / a_s, absent)

    lo_i = jnp.where(a > 0, ratio(l, -jnp.inf), ratio(u, -jnp.inf))
    hi_i = jnp.where(a > 0, ratio(u, jnp.inf), ratio(l, jnp.inf))
    i_lo, i_hi = jnp.argmax(lo_i), jnp.argmin(hi_i)
    lo, hi = lo_i[i_lo], hi_i[i_hi]
    convex = h > 0.0
    z_free = jnp.where(convex, -c / jnp.where(convex, h, 1.0),
                       jnp.where(c > 0, -jnp.inf, jnp.where(c < 0, jnp.inf, 0.0)))
    z = jnp.minimum(jnp.maximum(z_free, lo), hi)
    r = h * z + c  # stationarity residual, carried by the row at the active end
    at_hi = (z >= hi) & (z_free > hi)
    at_lo = (z <= lo) & (z_free < lo) & ~at_hi
    row = jnp.where(at_hi, i_hi, i_lo)
    y = jnp.where((at_hi | at_lo) & (jnp.arange(a.shape[0]) == row), -r / a_s[row], 0.0)
    zero_bad = jnp.any(zero & ((l > tol) | (u < -tol)))
    infeasible = (lo - hi > tol * (1.0 + jnp.abs(lo) + jnp.abs(hi))) | zero_bad
    unbounded = ~jnp.isfinite(z)
    status = jnp.where(infeasible, PRIMAL_INFEASIBLE, jnp.where(unbounded, DUAL_INFEASIBLE, SOLVED))
    return jnp.where(jnp.isfinite(z), z, 0.0)[None], jnp.where(jnp.isfinite(y), y, 0.0), status


POLISH_ITERS = 8  #: the most active-set corrections :func:`polish` makes


def polish(H, g, G, l, u, z, y, status, tol: float, iters: int = POLISH_ITERS, rho: float = 1e4,
           refine: int = 8):
    """OSQP's solution polishing, continued as a primal–dual active-set method.

    The rows taken active are OSQP's (Stellato et al. 2020, §5.2): lower where
    ``Gz − l < −y``, upper where ``u − Gz < y``, first at ADMM's point.  On them the
    equality-constrained QP ``min ½zᵀHz + gᵀz s.t. G_A z = b_A`` is solved by the method of
    multipliers with penalty ``rho`` (in the problem's normalised units, where H has unit
    diagonal): ``refine`` solves with ONE Cholesky factor of ``H + rho G_Aᵀ G_A`` (nz × nz),
    each ``z ← argmin ½zᵀHz + gᵀz + y_Aᵀ(G_A z − b_A) + ½ rho‖G_A z − b_A‖²``,
    ``y_A ← y_A + rho (G_A z − b_A)``: the multiplier error shrinks by
    ``1 / (1 + rho σ)`` per solve, σ the smallest eigenvalue of ``G_A H⁻¹ G_Aᵀ`` (the role of
    OSQP's regularised KKT solve with iterative refinement, at the reduced problem's size).
    ``rho = 1e4`` keeps the factor's condition (≈ rho · cond H) low enough for the polished
    value to be accurate to ≈ 1e-12, which central differences of a solution need; a point
    not converged after ``refine`` (≥ 1) solves fails the acceptance test: the point is
    accepted when it is finite, satisfies every row and stationarity to ``tol`` and its
    multipliers have the right sign (to ``tol``).  If not, the same rule applied at the
    polished point gives the next active set — a violated row joins, a row whose multiplier
    has the wrong sign leaves: the primal–dual active-set (semismooth Newton) step of
    Hintermüller, Ito & Kunisch (2002) — for at most ``iters`` sets.  An accepted point replaces ADMM's and the status becomes SOLVED;
    otherwise ADMM's point and status stand.

    Derivatives: the active set carries none; through the final solve they are the QP's
    implicit derivatives on that active set (strict complementarity); the fallback keeps
    jaxopt's.  Returns ``(z, y, status)``."""
    fl, fu = jnp.isfinite(l), jnp.isfinite(u)
    sg = jax.lax.stop_gradient
    Hc, gc, Gc, lc, uc = sg(H), sg(g), sg(G), sg(l), sg(u)

    def active(zq, yq):
        Gz = Gc @ zq
        return fl & (Gz - lc < -yq), fu & (uc - Gz < yq)

    def eq_qp(H, g, G, l, u, lo, up):
        a = (lo | up).astype(H.dtype)
        b = jnp.where(lo, jnp.where(fl, l, 0.0), jnp.where(up, jnp.where(fu, u, 0.0), 0.0))
        Ga = G * a[:, None]
        X = linalg.cholesky_solve_factor(H + rho * (Ga.T @ Ga), jnp.eye(H.shape[0], dtype=H.dtype))
        Minv = X.T @ X  # (H + rho G_AᵀG_A)⁻¹: the solves below are matrix–vector products
        ya = jnp.zeros_like(b)
        for _ in range(refine):
            zq = Minv @ (-g - Ga.T @ (ya - rho * b))
            ya = ya + rho * (Ga @ zq - a * b)
        return zq, ya

    def accept(zp, yp, lo, up):
        zq, yq = sg(zp), sg(yp)
        Gz = Gc @ zq
        viol = jnp.max(jnp.maximum(jnp.maximum(lc - Gz, Gz - uc), 0.0), initial=0.0)
        stat = jnp.max(jnp.abs(Hc @ zq + gc + Gc.T @ yq))
        sign = jnp.max(jnp.concatenate([jnp.where(lo & ~up, yq, 0.0), jnp.where(up & ~lo, -yq, 0.0)]),
                       initial=0.0)
        return jnp.isfinite(viol + stat + sign) & (viol <= tol) & (stat <= tol) & (sign <= tol)

    lo, up = active(sg(z), sg(y))
    zp, yp = eq_qp(H, g, G, l, u, lo, up)
    ok = accept(zp, yp, lo, up)

    def corrected(_):
        def body(c):
            lo, up, zq, yq, it, _ = c
            lo, up = active(zq, yq)
            zq, yq = eq_qp(Hc, gc, Gc, lc, uc, lo, up)
            return lo, up, zq, yq, it + 1, accept(zq, yq, lo, up)

        c = (lo, up, sg(zp), sg(yp), jnp.asarray(1), jnp.asarray(False))
        lo2, up2, *_, ok2 = jax.lax.while_loop(lambda c: ~c[-1] & (c[-2] < iters), body, c)
        z2, y2 = eq_qp(H, g, G, l, u, lo2, up2)  # the derivative's solve, on the final set
        return z2, y2, ok2

    zp, yp, ok = jax.lax.cond(ok, lambda _: (zp, yp, ok), corrected, None)
    return (jnp.where(ok, zp, z), jnp.where(ok, yp, y),
            jnp.where(ok, jnp.asarray(SOLVED, jnp.asarray(status).dtype), status))


def equilibrate(red: Reduced):
    """The reduced problem as BoxOSQP solves it (module doc, "Scaling"; ADMM is not invariant to
    scaling): ``(H', g', G', l', u', d, s)`` with ``z = d ⊙ z'``, ``H' = D H D``, ``g' = D g``
    and every row of ``G D`` (with its bounds) divided by its norm ``s``."""
    d, s = _admm_scaling(red.H, red.G)
    return (d[:, None] * red.H * d[None, :], d * red.g, red.G * d[None, :] / s[:, None], red.lr / s, red.ur / s,
            d, s)


def _admm_scaling(H, G):
    """``(d, s)``: the Jacobi variable scaling ``d = diag(H)^(-1/2)`` and the norms ``s`` of
    the rows of ``G diag(d)``, both without derivative (the solution, mapped back, does not
    depend on them).  A zero diagonal entry or row keeps scale 1 (rows: ``linalg.row_normalise``,
    the same normalisation the full problem gets)."""
    h = jax.lax.stop_gradient(jnp.diag(H))
    d = jnp.where(h > 1e-12 * jnp.max(h), jax.lax.rsqrt(jnp.maximum(h, 1e-300)), 1.0)
    s = linalg.row_normalise(jax.lax.stop_gradient(G) * d[None, :])[-1]
    return d, s


class _DenseStackedSolve:
    """The linear solve of BoxOSQP's ADMM step for a dense ``Q`` and ``A``, as one factor.

    jaxopt's step solves ``(Q + σI + ρAᵀA) x̄ = σx − c + Aᵀ(ρz − y)`` and sets ``z̄ = A x̄``.
    With ``P = [I; A]`` both come from two products: ``[x̄; z̄] = Tᵀ T [σx − c; ρz − y]``,
    ``T = L⁻¹Pᵀ`` (n × (n + m)), ``L`` the Cholesky factor of ``Q + σI + ρAᵀA`` (SPD: ``Q``
    PSD, ``σ > 0``), since ``P (LLᵀ)⁻¹ Pᵀ = TᵀT``.  ``T`` is rebuilt whenever jaxopt updates
    ``ρ`` (its ``update_stepsize``), as its LU factors are."""

    @staticmethod
    def stacked(Q, A, sigma, rho_bar):
        n = Q.shape[0]
        M = Q + sigma * jnp.eye(n, dtype=Q.dtype) + rho_bar * (A.T @ A)
        return linalg.cholesky_solve_factor(M, jnp.concatenate([jnp.eye(n, dtype=Q.dtype), A.T], axis=1))

    def init_state(self, init_params, params_Q, params_A, sigma, rho_bar):
        return (params_Q, params_A, sigma), self.stacked(params_Q, params_A, sigma, rho_bar)

    def update_stepsize(self, solver_state, rho_bar):
        (params_Q, params_A, sigma), _ = solver_state
        return (params_Q, params_A, sigma), self.stacked(params_Q, params_A, sigma, rho_bar)


#: jaxopt ``BoxOSQP`` settings both iterations share: infeasibility certificates on, at 1e-6
_BOXOSQP_OPTIONS = dict(check_primal_dual_infeasability=True, primal_infeasible_tol=1e-6, dual_infeasible_tol=1e-6,
                        jit=True)

FUSED_STEPS = 5  #: ADMM steps per pass of the fused iteration: jaxopt's termination-check period


@functools.cache
def _fused_boxosqp_class():
    """jaxopt's ``BoxOSQP`` (with the infeasibility guard) whose ``update`` runs five ADMM steps.

    jaxopt's ``update`` makes one ADMM step per pass of its while loop and runs its step-size
    update and termination test as conditionals on ``iter_num``; on this library's problems
    (tens of variables and rows, dense) every pass costs about 27 XLA kernels, most of them
    the operators' small products and the conditionals.  Here one pass makes the steps
    between two of jaxopt's termination checks (``FUSED_STEPS``; the first pass the single
    step before the first check), each step two products with :class:`_DenseStackedSolve`'s
    ``T`` and elementwise work, then the residuals, jaxopt's own step-size update (when its
    period falls on the pass's last step) and jaxopt's own termination and infeasibility
    tests.  The iterates, ``ρ``, ``iter_num``, error and status are jaxopt's (to round-off:
    the solve is by Cholesky instead of LU), checked by the tests against ``iteration="jaxopt"``;
    ``run``, the implicit derivatives and the state are jaxopt's, unchanged."""

    class FusedBoxOSQP(_boxosqp_class()):
        def __post_init__(self):
            super().__post_init__()
            if self.stepsize_updates_frequency % FUSED_STEPS or self.termination_check_frequency != FUSED_STEPS:
                raise ValueError("the fused BoxOSQP iteration needs termination_check_frequency = "
                                 f"{FUSED_STEPS} and a step-size update period that is a multiple of it")
            self._eq_qp_solve_impl = _DenseStackedSolve()

        def update(self, params, state, params_obj, params_eq, params_ineq):
            Q_params, c = params_obj  # dense (Q, c): the solver is built without matvec_Q or fun
            Q, A = self.matvec_Q(Q_params), self.matvec_A(params_eq)
            l, u = params_ineq
            x, z = params.primal
            y = params.dual_eq
            rho = state.rho_bar
            T = state.solver_state[1]
            n = x.shape[-1]
            sigma, alpha = self.sigma, self.momentum

            def step(x, z, y):
                v = jnp.concatenate([sigma * x - c, rho * z - y])
                t = jnp.sum(T * v[None, :], axis=1)  # broadcast sums: they fuse with v's producers
                w = jnp.sum(T * t[:, None], axis=0)  # [x̄; z̄] = Tᵀ T v
                xb, zb = w[:n], w[n:]
                x_next = x + alpha * (xb - x)
                z_mom = z + alpha * (zb - z)
                z_next = jnp.clip(z_mom + y / rho, l, u)
                return x_next, z_next, y + rho * (z_mom - z_next)

            first = state.iter_num == 0  # jaxopt's first check follows its first step
            for _ in range(FUSED_STEPS - 1):
                xs, zs, ys = step(x, z, y)
                x, z, y = jnp.where(first, x, xs), jnp.where(first, z, zs), jnp.where(first, y, ys)
            prev = KKTSolution((x, z), y, None)
            x, z, y = step(x, z, y)
            k = jnp.where(first, 0, state.iter_num + FUSED_STEPS - 1)  # jaxopt's iter_num of the last step
            primal_residuals, dual_residuals = self._compute_residuals(Q, c, A, x, z, y)
            rho, solver_state = jax.lax.cond(
                k % self.stepsize_updates_frequency == 0,
                lambda _: self._update_stepsize(rho, state.solver_state, primal_residuals, dual_residuals, Q, c, A,
                                                x, y),
                lambda _: (rho, state.solver_state), None)
            sol = BoxOSQP._get_full_KKT_solution(primal=(x, z), y=y)
            error, status = self._check_termination_conditions(primal_residuals, dual_residuals, prev, sol, Q, c, A,
                                                               l, u)
            return OptStep(params=sol, state=state._replace(
                iter_num=k + 1, error=error, status=status, primal_residuals=primal_residuals,
                dual_residuals=dual_residuals, rho_bar=rho, solver_state=solver_state))

    return FusedBoxOSQP


@functools.cache
def _fused_boxosqp(tol: float, maxiter: int):
    """The fused solver; ``maxiter`` ADMM steps become passes (the first one step, then
    ``FUSED_STEPS`` each), rounded up."""
    passes = 1 + -(-(maxiter - 1) // FUSED_STEPS)
    return _fused_boxosqp_class()(tol=tol, maxiter=passes, termination_check_frequency=FUSED_STEPS,
                                  **_BOXOSQP_OPTIONS)


@functools.cache
def _boxosqp_class():
    """BoxOSQP with OSQP's guard on its infeasibility certificates.

    jaxopt 0.8.5 declares a problem primal (dual) infeasible whenever the dual (primal)
    iterate did not change between two checks, because its test ``‖Aᵀδy‖ ≤ tol·‖δy‖``
    holds trivially for ``δy = 0`` (e.g. no active constraint, or an exactly converged
    iterate).  OSQP itself only tests certificates with ``‖δ‖ > 0``; so do we."""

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


@functools.cache
def _boxosqp(tol: float, maxiter: int, eq_qp_solve: str):
    return _boxosqp_class()(tol=tol, maxiter=maxiter, eq_qp_solve=eq_qp_solve, **_BOXOSQP_OPTIONS)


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

    def run(self, red: Reduced, init: WarmStart | None):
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


def _two_sided(red: Reduced):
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
    fu = ~bu | (jnp.abs(hu) < BIG)  # declared one-sided rows are finite by construction
    fl = ~bl | (jnp.abs(hl) < BIG)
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
            X = linalg.cholesky_solve_factor(M, GtI)  # L⁻¹[Gᵀ | I], M = L Lᵀ (reads the lower triangle)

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


def _interior_point(red: Reduced, init: WarmStart | None, iters: int, tol: float, early_exit: bool = False):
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


def _project_init(red: Reduced, x):
    """Reduced coordinates of a warm-start x (original units): least squares on B."""
    # a warm start carries no derivative; B = V0 (orthonormal) at the data, so z = V0ᵀ x̃
    xt = jax.lax.stop_gradient(x / red.D - red.x0)
    z = red.V0.T @ xt
    return jnp.where(jnp.all(jnp.isfinite(z)), z, 0.0)


def _scale_duals_in(red: Reduced, y):
    y = jax.lax.stop_gradient(y * red.in_norm / red.cost_scale)
    return jnp.where(jnp.isfinite(y), y, 0.0)


#: BoxOSQP variants by name: the default; ADMM alone (no polish, no fallback); jaxopt's own
#: one-step iteration (the fused one's reference)
_BOXOSQP_NAMES = {"boxosqp": {}, "boxosqp-admm": {"polish": "never", "fallback": "none"},
                  "boxosqp-jaxopt": {"iteration": "jaxopt"}}


def parse_backend(spec: Any = None) -> Any:
    """A QP backend from its name (a backend object is returned as it is).

    ``None`` / ``"boxosqp"``: :class:`BoxOSQPBackend`; ``"boxosqp:TOL"``: with tolerance TOL;
    ``"boxosqp-admm"`` / ``"boxosqp-admm:TOL"``: its ADMM alone (``polish="never"``,
    ``fallback="none"``);
    ``"boxosqp-jaxopt"`` / ``"boxosqp-jaxopt:TOL"``: jaxopt's own iteration (``iteration="jaxopt"``);
    ``"interior"`` / ``"interior-fast"``: :class:`InteriorPointBackend` (early exit);
    ``"interior:ITERS"``: early exit, at most ITERS iterations; ``"interior-scan"`` /
    ``"interior-scan:ITERS"``: a fixed iteration count (unrolled derivatives).
    ValueError naming the name otherwise."""
    if spec is None:
        return BoxOSQPBackend()
    if not isinstance(spec, str):
        return spec
    name, sep, arg = spec.partition(":")
    try:
        if sep and not arg:
            pass
        elif name in _BOXOSQP_NAMES:
            return BoxOSQPBackend(**_BOXOSQP_NAMES[name], **({"tol": float(arg)} if arg else {}))
        elif name == "interior" and not arg:
            return InteriorPointBackend()
        elif name == "interior":
            return InteriorPointBackend(iters=int(arg))
        elif name == "interior-fast" and not arg:  # the default interior point (early exit)
            return InteriorPointBackend(early_exit=True)
        elif name == "interior-scan":
            return InteriorPointBackend(iters=int(arg), early_exit=False) if arg else InteriorPointBackend(early_exit=False)
    except ValueError:
        pass
    raise ValueError(f"unknown QP backend {spec!r} (boxosqp, boxosqp:TOL, boxosqp-admm, boxosqp-admm:TOL, "
                     "boxosqp-jaxopt, boxosqp-jaxopt:TOL, interior, "
                     "interior:ITERS, interior-fast, "
                     "interior-scan, interior-scan:ITERS)")
