"""The estimation–control step in numpy + CVXOPT: the paper's stack, side by side with the JAX step.

A second, independent implementation of :func:`cupjax.core.controller.step` for one
cycle (``energy`` / ``paper`` / ``fit`` estimator, cup finger), written the way the
paper's code is (numpy for the geometry and the cup model, ``cvxopt.solvers.qp``
for both QPs) but without handicaps:

* kNN: one vectorised weighted squared distance over the dataset and
  ``np.argpartition`` (no sort, no Python loop);
* the Chen–McInroy SPD fit with ``np.linalg.eigh`` (same formulas, guard and clip as
  :class:`cupjax.core.cup.LocalLinearCup`); in conjugate coordinates its own solve of the
  prediction (Newton with a finite-difference Jacobian, and past the clip ball its own
  continuation of the Newton-homotopy path to the exit point, ``docs/cup_model.md``);
* the estimation and control QPs with the **same** matrices, costs and constraints as
  ``cupjax.core.estimate.estimation_qp`` / ``cupjax.core.control.control_qp``; the Jacobians are
  written in closed form here (the JAX code uses forward-mode AD), derived in
  ``docs/performance.md`` §Reference;
* CVXOPT receives the equalities as ``A x = b`` and the two-sided rows as
  ``G x ≤ h`` (infinite bounds dropped).  CVXOPT needs a full-row-rank ``A``: the
  redundant contact rows (two sticking corners of one edge give 5 independent rows
  of 6) are combined with the SVD to ``eq_rank`` rows (the same structural rank the
  JAX front end uses), and the variables get the same diagonal scaling
  (``x_scale``) and unit-row normalisation, a preconditioning that leaves the
  solution unchanged.  Tolerances: ``abstol = reltol = feastol = 1e-9`` on that
  normalised problem (about 1e-6 relative accuracy of the command or better).

Pure numpy + cvxopt: this module imports neither JAX nor MuJoCo.  Build it once
from the JAX parameters (``ReferenceController(params)``: only ``np.asarray`` on
their leaves), then ``ref.step(state, obs) -> (command, info)``; ``state`` is the
JAX :class:`~cupjax.core.controller.State` (or anything with the same attributes),
``obs`` an :class:`~cupjax.core.controller.Observation`.  Units: SI throughout (m, rad,
N, N·m); poses world frame, quaternions w-first.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from cupjax.extras import require

__all__ = ["ReferenceController", "hat", "so3_exp", "so3_log", "quat_to_matrix", "matrix_to_quat",
           "deformation", "deformation_jacobian", "solve_qp_cvxopt", "RUN", "HOLD", "STOP", "BACKOFF"]

RUN, HOLD, STOP, BACKOFF = 0, 1, 2, 3
GRAVITY = 9.81
V_SCALE = np.array([1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2])
LC_SCALE = np.array([1.0, 1.0, 1.0, 0.02, 0.02, 0.02])
_CHECK_TOL = 1e-6
_BOX_CORNERS = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], float)
_k8 = np.arange(1, 9) * np.pi / 4
_OCT_DIRS = np.stack([np.sin(_k8), np.cos(_k8)], -1)


# ---------------------------------------------------------------------------------------------
# SO(3) / SE(3) in numpy (same conventions as cupjax.core.spatial)


def hat(w):
    """Skew matrix [w]× (3, 3)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _coeffs(w):
    t2 = float(w @ w)
    if t2 < 1e-8:
        return (1.0 - t2 / 6.0 + t2 * t2 / 120.0, 0.5 - t2 / 24.0 + t2 * t2 / 720.0,
                1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0)
    t = math.sqrt(t2)
    s = math.sin(t)
    return s / t, (1.0 - math.cos(t)) / t2, (t - s) / (t2 * t)


def so3_exp(w):
    """Rotation matrix of a rotation vector (rad)."""
    a, b, _ = _coeffs(w)
    W = hat(w)
    return np.eye(3) + a * W + b * (W @ W)


def so3_left_jacobian(w):
    _, b, c = _coeffs(w)
    W = hat(w)
    return np.eye(3) + b * W + c * (W @ W)


def so3_left_jacobian_inv(w):
    t2 = float(w @ w)
    if t2 < 1e-6:
        d = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0
    else:
        t = math.sqrt(t2)
        d = 1.0 / t2 - (1.0 + math.cos(t)) / (2.0 * t * math.sin(t))
    W = hat(w)
    return np.eye(3) - 0.5 * W + d * (W @ W)


def matrix_to_quat(R):
    """w-first unit quaternion (w ≥ 0) of a rotation matrix (Shepperd's method)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def so3_log(R):
    """Rotation vector (rad, norm ≤ π) of a rotation matrix (through the quaternion)."""
    q = matrix_to_quat(R)
    w, v = q[0], q[1:]
    n2 = float(v @ v)
    if n2 < 1e-20:
        return (2.0 / w - 2.0 / 3.0 * n2 / w**3) * v
    n = math.sqrt(n2)
    return (2.0 * math.atan2(n, w) / n) * v


def quat_to_matrix(q):
    q = np.asarray(q, float)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _wrench_adjoint(R, p):
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, :3] = hat(p) @ R
    A[3:, 3:] = R
    return A


# ---------------------------------------------------------------------------------------------
# the system maps (closed forms of cupjax.core.system)


class _Geo:
    """Everything about the scene that the step needs, as numpy constants."""

    def __init__(self, task):
        a = lambda x: np.asarray(x, float)  # noqa: E731
        self.mass = float(task.mass)
        self.half = a(task.half_sizes)
        self.com = a(task.com)
        self.oc_R, self.oc_p = a(task.oc_R), a(task.oc_p)
        self.env_points = a(task.env_points).reshape(-1, 3)
        self.modes = tuple(task.env_modes)
        self.nc = len(self.modes)
        self.slide = a(task.slide_dirs).reshape(-1, 2)
        self.table_z = float(task.table_z)
        self.mu = float(task.mu)
        self.L = float(task.gripper_length)
        n = a(task.env_normals).reshape(-1, 3)
        n = n / np.linalg.norm(n, axis=1, keepdims=True)
        ref = np.where(np.abs(n[:, :1]) > 0.9, np.array([[0.0, 1.0, 0.0]]), np.array([[1.0, 0.0, 0.0]]))
        t1 = ref - np.sum(ref * n, 1, keepdims=True) * n
        t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
        self.Rc = np.stack([t1, np.cross(n, t1), n], -1)  # (nc, 3, 3) columns t1, t2, n
        ax = self.env_points[0] - self.env_points[1]
        self.pivot = ax / np.linalg.norm(ax)
        self.seal_A, self.seal_b = _seal_constraints(task.seal)
        self.octagon = np.concatenate([_OCT_DIRS, -self.mu * np.ones((8, 1))], 1)


def _seal_constraints(seal):
    """numpy port of ``cupjax.core.seal.constraints`` (BoxSeal / RingSeal)."""
    name = type(seal).__name__
    if name == "BoxSeal":
        A = np.concatenate([np.eye(6), -np.eye(6)])
        b = np.concatenate([np.asarray(seal.ub, float), -np.asarray(seal.lb, float)])
    elif name == "RingSeal":
        mu, V, r, kap = (float(seal.mu), float(seal.vacuum_force), float(seal.radius), float(seal.kappa))
        s3, s2 = 3**0.5, 2**0.5
        rows = [([s3, 0, -mu, 0, 0, 0], mu * V), ([-s3, 0, -mu, 0, 0, 0], mu * V),
                ([0, s3, -mu, 0, 0, 0], mu * V), ([0, -s3, -mu, 0, 0, 0], mu * V),
                ([0, 0, -r * mu, 0, 0, s3], r * mu * V), ([0, 0, -r * mu, 0, 0, -s3], r * mu * V),
                ([0, 0, 0, s2, 0, 0], np.pi * r * kap), ([0, 0, 0, -s2, 0, 0], np.pi * r * kap),
                ([0, 0, 0, 0, s2, 0], np.pi * r * kap), ([0, 0, 0, 0, -s2, 0], np.pi * r * kap),
                ([0, 0, -1, 0, 0, 0], V)]
        A = np.array([r_ for r_, _ in rows], float)
        b = np.array([b_ for _, b_ in rows], float)
    else:
        raise TypeError(f"seal params must be BoxSeal or RingSeal, got {name}")
    ell = float(seal.length_scale)
    s = np.array([1.0, 1.0, 1.0, ell, ell, ell])
    nrm = np.linalg.norm(A * s, axis=1)
    return A / nrm[:, None], b / nrm


def _frames(geo: _Geo, R_o, p_o, R_h, p_h):
    """Cup frame C and contact frame C' (world)."""
    p_C = p_h + R_h[:, 2] * geo.L
    R_c = R_o @ geo.oc_R
    r_oc = R_o @ geo.oc_p
    return p_C, R_c, r_oc + p_o, r_oc


def deformation(geo: _Geo, R_o, p_o, R_h, p_h):
    """X = (p (m), θ (rad)) of C' in C."""
    p_C, R_c, p_c, _ = _frames(geo, R_o, p_o, R_h, p_h)
    return np.concatenate([R_h.T @ (p_c - p_C), so3_log(R_h.T @ R_c)])


def deformation_jacobian(geo: _Geo, R_o, p_o, R_h, p_h):
    """(X, J_X (6, 12)) for v = (v_o, v_h) world-aligned twists; closed form (see module doc)."""
    p_C, R_c, p_c, r_oc = _frames(geo, R_o, p_o, R_h, p_h)
    RT = R_h.T
    th = so3_log(RT @ R_c)
    X = np.concatenate([RT @ (p_c - p_C), th])
    Jli = so3_left_jacobian_inv(th) @ RT
    J = np.zeros((6, 12))
    J[:3, 0:3] = RT
    J[:3, 3:6] = -RT @ hat(r_oc)
    J[:3, 6:9] = -RT
    J[:3, 9:12] = RT @ hat(p_c - p_h)
    J[3:, 3:6] = Jli
    J[3:, 9:12] = -Jli
    return X, J


def _gravity_gradient(geo: _Geo, R_o):
    c = R_o @ geo.com
    g = np.zeros(12)
    g[:6] = geo.mass * GRAVITY * np.array([0.0, 0.0, 1.0, c[1], -c[0], 0.0])
    return g


def _env_rows(geo: _Geo, R_o, p_o, anchors):
    """A_eq v_o = b_eq, C_ge v_o ≥ 0 (estimate.env_velocity_rows)."""
    r = geo.env_points @ R_o.T  # (nc, 3) world offsets
    eq, rhs, ge = [], [], []
    for i, mode in enumerate(geo.modes):
        Jp = np.concatenate([np.eye(3), -hat(r[i])], 1)
        Ji = geo.Rc[i].T @ Jp
        drift = np.zeros(3) if anchors is None else geo.Rc[i].T @ (r[i] + p_o - anchors[i])
        if mode == "sliding":
            s = geo.slide[i]
            perp = np.array([-s[1], s[0]])
            eq += [Ji[2], perp @ Ji[:2]]
            rhs += [-drift[2], 0.0]
            ge.append(s @ Ji[:2])
        else:
            eq += [Ji[0], Ji[1], Ji[2]]
            rhs += [-drift[0], -drift[1], -drift[2]]
    A = np.array(eq).reshape(-1, 6)
    b = np.array(rhs, float)
    C = np.array(ge).reshape(-1, 6)
    return A, b, C


def _table_rows(geo: _Geo, R_o, p_o, slack=1e-4):
    r = (_BOX_CORNERS * geo.half) @ R_o.T  # (8, 3)
    Jz = np.zeros((8, 6))
    Jz[:, 2] = 1.0
    Jz[:, 3] = r[:, 1]
    Jz[:, 4] = -r[:, 0]
    lo = geo.table_z - (p_o[2] + r[:, 2]) - slack
    return Jz, lo


def _conjugate_force_map(X):
    JlT = so3_left_jacobian(X[3:]).T
    G = np.zeros((6, 6))
    G[:3, :3] = np.eye(3)
    G[3:, :3] = -JlT @ hat(X[:3])
    G[3:, 3:] = JlT
    return G


def _ad_cc(X):
    """Ad⁻ᵀ(g_C'C) (wrench at C in C axes → at C' in C' axes) and R = exp(θ)."""
    R = so3_exp(X[3:])
    RT = R.T
    return _wrench_adjoint(RT, -RT @ X[:3]), R


def _contact_wrench_stiffness(X, W, Ks):
    """∂λ_c/∂X = −Ad⁻ᵀ K − ∂(Ad⁻ᵀ(X) W)/∂X, closed form:
    Ad⁻ᵀ W = (Rᵀf, Rᵀ(τ − p×f)), ∂(Rᵀa)/∂θ = Rᵀ[a]× J_l(θ), ∂(Rᵀ(τ − p×f))/∂p = Rᵀ[f]×."""
    ad, R = _ad_cc(X)
    RT = R.T
    f, tau, p = W[:3], W[3:], X[:3]
    Jl = so3_left_jacobian(X[3:])
    geo = np.zeros((6, 6))
    geo[:3, 3:] = RT @ hat(f) @ Jl
    geo[3:, :3] = RT @ hat(f)
    geo[3:, 3:] = RT @ hat(tau - np.cross(p, f)) @ Jl
    return -ad @ Ks - geo


def _object_wrench_map(geo: _Geo, R_o):
    r = geo.env_points @ R_o.T
    cols = [np.concatenate([geo.Rc[i], hat(r[i]) @ geo.Rc[i]], 0) for i in range(geo.nc)]
    cols.append(_wrench_adjoint(R_o @ geo.oc_R, R_o @ geo.oc_p))
    return np.concatenate(cols, 1)


def _gravity_wrench(geo: _Geo, R_o):
    f = np.array([0.0, 0.0, -geo.mass * GRAVITY])
    return np.concatenate([f, np.cross(R_o @ geo.com, f)])


# ---------------------------------------------------------------------------------------------
# the QP through CVXOPT


def _row_normalise(A, *rhs):
    nrm = np.linalg.norm(A, axis=1)
    nrm = np.where(nrm > 1e-300, nrm, 1.0)
    return (A / nrm[:, None],) + tuple(r / nrm for r in rhs)


def solve_qp_cvxopt(P, q, A, b, C, lo, hi, x_scale, eq_rank=None, tol=1e-9):
    """``min ½xᵀPx + qᵀx  s.t.  A x = b,  lo ≤ C x ≤ hi`` with ``cvxopt.solvers.qp``.

    Same preconditioning as ``cupjax.core.qp`` (variables scaled by ``x_scale``, rows
    normalised, cost divided by its largest Hessian diagonal); redundant equality rows
    combined to ``eq_rank`` rows by an SVD (CVXOPT needs a full-row-rank A).
    Returns ``(x, ok, iterations)``; ``ok``: CVXOPT reports optimal **and** the point
    satisfies the constraints to 1e-6 (normalised units), as ``cupjax.core.qp.solve`` checks.
    """
    require("cvxopt", "the numpy + CVXOPT reference controller")
    from cvxopt import matrix, solvers  # optional: the `reference` extra

    D = x_scale
    Pt = D[:, None] * P * D[None, :]
    Pt = 0.5 * (Pt + Pt.T)
    cs = max(float(np.max(np.abs(np.diag(Pt)))), 1e-300)
    Pt /= cs
    qt = D * q / cs
    At, bt = _row_normalise(A * D[None, :], b)
    Ct, lt, ut = _row_normalise(C * D[None, :], lo, hi)
    me = At.shape[0]
    r = me if eq_rank is None else int(eq_rank)
    if me and r < me:
        U, _, _ = np.linalg.svd(At)
        Ar, br = U[:, :r].T @ At, U[:, :r].T @ bt
    else:
        Ar, br = At, bt
    up, dn = np.isfinite(ut), np.isfinite(lt)
    G = np.concatenate([Ct[up], -Ct[dn]], 0)
    h = np.concatenate([ut[up], -lt[dn]])
    opts = {"show_progress": False, "abstol": tol, "reltol": tol, "feastol": tol, "maxiters": 100}
    args = [matrix(Pt), matrix(qt), matrix(G), matrix(h)]
    if r:
        args += [matrix(Ar), matrix(br)]
    try:
        sol = solvers.qp(*args, options=opts)
    except (ValueError, ArithmeticError):  # CVXOPT raises on some infeasible / singular problems
        return np.full(D.shape, np.nan), False, -1
    xt = np.array(sol["x"]).ravel()
    cx = Ct @ xt
    viol = max(np.max(np.abs(At @ xt - bt), initial=0.0),
               np.max(np.maximum(np.maximum(lt - cx, cx - ut), 0.0), initial=0.0))
    ok = sol["status"] == "optimal" and bool(np.all(np.isfinite(xt))) and viol <= _CHECK_TOL
    return D * xt, ok, int(sol["iterations"])


# ---------------------------------------------------------------------------------------------
# the cup model (kNN + Chen–McInroy), numpy port of LocalLinearCup


def _conjugate_solve(Kinvh, W, Wfbar, Xbar, sx, limit, tol=1e-13, max_steps=50, stages=40):
    """``(u, clipped)``: the scaled correction u of the conjugate-coordinate prediction
    X' = X̄ + sx u, for ``G(u) = u − K̂⁻¹(Γ(X̄ + sx u)W − mean ΓW)·sx`` and the clip ball
    |u| ≤ ``limit`` (``docs/cup_model.md`` §The conjugate solve), computed independently of
    ``cupjax.core.cup.conjugate_solve`` (its fixed step count, closed-form Jacobian and Woodbury
    solve): the Jacobian here is by central differences.

    * Newton from the linearisation at X̄, a step halved while it does not reduce |G|, iterated
      until |G| < ``tol`` (scaled units). A root inside the ball is the prediction.
    * Otherwise the Newton-homotopy path ``G(u) = λ G(0)`` is followed from u = 0 (λ = 1) in
      ``stages`` equal steps of λ, two Newton corrections each, until it leaves the ball; the
      prediction is the exit point, solved by Newton on the bordered system
      ``G(u) − λ G(0) = 0``, ``|u|² = limit²`` (u and λ unknown) to ``tol``, and ``clipped`` is
      True. A path that stays inside ends on its root (λ = 0, Newton to ``tol``)."""
    def G(u):
        return u - Kinvh @ ((_conjugate_force_map(Xbar + sx * u) @ W - Wfbar) * sx)

    def jac(u, h=1e-6):
        return np.stack([(G(u + h * e) - G(u - h * e)) / (2 * h) for e in np.eye(6)], 1)

    def newton(u, lam, g0):
        r = G(u) - lam * g0
        for _ in range(max_steps):
            if np.max(np.abs(r)) < tol:
                break
            du = np.linalg.solve(jac(u), r)
            for _ in range(30):
                un = u - du
                rn = G(un) - lam * g0
                if rn @ rn < r @ r:
                    break
                du = 0.5 * du
            u, r = un, rn
        return u

    g0 = G(np.zeros(6))
    u = newton(-g0, 0.0, g0)
    if np.linalg.norm(u) <= limit:
        return u, False
    u, lam_in = np.zeros(6), 1.0
    for lam in np.linspace(1.0, 0.0, stages + 1)[1:]:
        v = u.copy()
        for _ in range(2):
            v = v - np.linalg.solve(jac(v), G(v) - lam * g0)
        if np.linalg.norm(v) > limit:
            break
        u, lam_in = v, lam
    else:
        return newton(u, 0.0, g0), False
    # the exit point: the bordered system from the last point inside, projected onto the sphere
    start = u if np.linalg.norm(u) > 0.0 else v  # (v: the first stage already left the ball)
    z = np.r_[start * (limit / np.linalg.norm(start)), lam_in]
    for _ in range(max_steps):
        uu, lam = z[:6], z[6]
        F = np.r_[G(uu) - lam * g0, 0.5 * (uu @ uu - limit * limit)]
        if np.max(np.abs(F)) < tol:
            break
        Jb = np.zeros((7, 7))
        Jb[:6, :6], Jb[:6, 6], Jb[6, :6] = jac(uu), -g0, uu
        z = z - np.linalg.solve(Jb, F)
    return z[:6], True


class _Cup:
    def __init__(self, cup):
        if type(cup).__name__ != "LocalLinearCup":
            raise TypeError(f"the reference implements LocalLinearCup only, got {type(cup).__name__}")
        self.X = np.ascontiguousarray(np.asarray(cup.X, float))
        self.W = np.ascontiguousarray(np.asarray(cup.W, float))
        self.dw = np.asarray(cup.dist_weight, float)
        self.sx = np.asarray(cup.x_scale, float)
        self.Wd = np.ascontiguousarray(self.W * self.dw)  # (N, 6) pre-weighted
        self.k = int(cup.k)
        self.fac = float(cup.unexcited_factor)
        self.mask = np.ones(6)
        self.mask[list(cup.fixed_axes)] = 0.0
        self.excite_tol, self.eig_floor = float(cup.excite_tol), float(cup.eig_floor)
        self.guard, self.clip = float(cup.guard), float(cup.clip)
        self.conjugate = str(cup.coords) == "conjugate"
        self.deformation = str(cup.stiffness_from) == "deformation"
        # coords="conjugate": the fit's wrenches are each sample's conjugate force Γ(X)W (recomputed here)
        self.Wfit = (np.einsum("nij,nj->ni", np.stack([_conjugate_force_map(x) for x in self.X]), self.W)
                     if self.conjugate else self.W)

    def knn(self, W):
        d = self.Wd - W * self.dw
        d2 = np.einsum("ij,ij->i", d, d)
        return np.argpartition(d2, self.k - 1)[: self.k]

    def spd(self, idx):
        """The SPD fit of the samples ``idx`` (scaled): ``(K̂, K̂⁻¹, X̃, X̄, mean fitted wrench)``."""
        Xk, Wk = self.X[idx], self.Wfit[idx]
        Xbar, Wbar = Xk.mean(0), Wk.mean(0)
        sx = self.sx
        Xt = (Xk - Xbar) / sx * self.mask
        Wt = (Wk - Wbar) * sx * self.mask
        P, M = Xt.T @ Xt, Wt.T @ Wt
        lamP, UP = np.linalg.eigh(P)
        lmax = max(float(lamP.max()), 1e-300)
        exc = lamP > self.excite_tol * lmax
        Mp = UP.T @ M @ UP
        e = exc.astype(float)
        Mp_e = Mp * e[:, None] * e[None, :]
        lamP_e = np.where(exc, np.maximum(lamP, self.eig_floor * lmax), 1.0)
        kref2 = np.trace(Mp_e) / max(float(np.sum(np.where(exc, lamP, 0.0))), 1e-300)
        kun = self.fac * math.sqrt(max(kref2, 1e-300))
        Mp_full = Mp_e + np.diag((1.0 - e) * kun * kun)
        sP = np.sqrt(lamP_e)
        Q = sP[:, None] * Mp_full * sP[None, :]
        lamQ, UQ = np.linalg.eigh(Q)
        sQ = np.sqrt(np.maximum(lamQ, self.eig_floor * max(float(lamQ.max()), 1e-300)))
        A = UQ / sP[:, None]
        B = UQ * sP[:, None]
        Kh = UP @ ((A * sQ[None, :]) @ A.T) @ UP.T
        Kinvh = UP @ ((B / sQ[None, :]) @ B.T) @ UP.T
        Kh, Kinvh = 0.5 * (Kh + Kh.T), 0.5 * (Kinvh + Kinvh.T)
        return Kh, Kinvh, Xt, Xbar, Wbar

    def fit(self, W, idx):
        """``(K, X')`` at the wrench ``W`` from its neighbours ``idx``; with ``stiffness_from =
        "deformation"`` K is the fit of the k samples nearest to X' in X (scaled by 1/x_scale)."""
        Kh, Kinvh, Xt, Xbar, Wbar = self.spd(idx)
        sx = self.sx
        limit = self.clip * math.sqrt(float(np.mean(np.sum(Xt * Xt, 1))))
        if self.conjugate:  # the homotopy path's root, or its exit point from the ball
            dxh = _conjugate_solve(Kinvh, W, Wbar, Xbar, sx, limit)[0]
        else:  # the radial clip (the path of an affine G is the segment to its root)
            dxh = Kinvh @ ((W - Wbar) * sx)
            nrm = float(np.linalg.norm(dxh))
            dxh = dxh * (limit / nrm if nrm > limit else 1.0)
        Xq = Xbar + dxh * sx
        if self.deformation:
            d = (self.X - Xq) / sx
            Kh = self.spd(np.argpartition(np.einsum("ij,ij->i", d, d), self.k - 1)[: self.k])[0]
        return Kh / (sx[:, None] * sx[None, :]), Xq


# ---------------------------------------------------------------------------------------------
# the step


def _a(x):
    return np.asarray(x, float)


class ReferenceController:
    """numpy + CVXOPT twin of the JAX step, built from a :class:`cupjax.core.controller.ControllerParams`.

    Supports the ``energy`` / ``paper`` / ``fit`` estimators and the cup finger (the
    point finger raises ``NotImplementedError``).  ``step(state, obs, timings=None)``
    returns ``(command, info)`` dicts; ``timings`` (a dict) accumulates seconds per
    component: ``knn``, ``spd_fit``, ``est_build``, ``est_solve``, ``ctl_build``,
    ``ctl_solve``, ``total``.  The state is not advanced (the benchmark replays the JAX
    step's states; the command is what is compared).
    """

    def __init__(self, params: Any, tol: float = 1e-9):
        if params.finger != "cup":
            raise NotImplementedError("the numpy + CVXOPT reference implements finger='cup' only")
        self.geo = _Geo(params.task)
        self.cup = _Cup(params.cup)
        self.estimator = params.estimator
        ew, cw = params.est_weights, params.ctl_weights
        self.ew = {k: _a(getattr(ew, k)) for k in ("Q_v", "Q_fit", "W_fit", "v_bound")}
        self.cw = {k: _a(getattr(cw, k)) for k in ("Q_w", "rot_gain", "Q_dl_env", "Q_dl_cup", "Q_vc", "Q_l_env",
                                                     "Q_l_cup", "v_bound", "f_min", "mu_finger", "seal_margin")}
        self.angles = _a(params.plan.angles)
        self.max_step = float(params.plan.max_step)
        self.max_hold = int(params.max_hold)
        self.backoff = float(params.backoff)
        self.wrench_limit = _a(params.wrench_limit)
        self.est_rank, self.ctl_rank = params.est_rank, params.ctl_rank
        self.tol = tol

    # -- the two QPs -----------------------------------------------------------------
    def estimation_qp(self, K, X_knn, W, R_o, p_o, R_hp, p_hp, R_h, p_h, anchors):
        geo, w = self.geo, self.ew
        v_h = np.concatenate([p_h - p_hp, so3_log(R_h @ R_hp.T)])
        X_prev, J = deformation_jacobian(geo, R_o, p_o, R_hp, p_hp)
        Jo, Jh = J[:, :6], J[:, 6:]
        Ks = 0.5 * (K + K.T)
        d = X_knn - X_prev
        dXh = Jh @ v_h
        grav = _gravity_gradient(geo, R_o)[:6]
        if self.estimator == "energy":
            F = _conjugate_force_map(X_prev) @ W
            P = Jo.T @ Ks @ Jo + 2.0 * np.diag(w["Q_v"])
            q = grav + Jo.T @ F + Jo.T @ Ks @ (dXh - d)
        elif self.estimator == "paper":
            P = Jo.T @ Ks @ Jo + 2.0 * np.diag(w["Q_v"])
            q = grav + Jo.T @ W + Jo.T @ Ks @ dXh
        else:
            Wf = np.diag(w["W_fit"])
            P = 2.0 * (np.diag(w["Q_fit"]) + Jo.T @ Wf @ Jo)
            q = 2.0 * Jo.T @ Wf @ (dXh - d)
        A, b, C_ge = _env_rows(geo, R_o, p_o, anchors)
        C_t, lo_t = _table_rows(geo, R_o, p_o)
        C = np.concatenate([C_ge, C_t, np.eye(6)], 0)
        lo = np.concatenate([np.zeros(C_ge.shape[0]), lo_t, -w["v_bound"]])
        hi = np.concatenate([np.full(C_ge.shape[0] + 8, np.inf), w["v_bound"]])
        return P, q, A, b, C, lo, hi, V_SCALE

    def control_qp(self, K, W, R_o, p_o, R_h, p_h, R_h0, axis, v_goal, lam_prev, anchors):
        geo, w = self.geo, self.cw
        nf = 3 * geo.nc
        n = 12 + nf + 6
        X, JX = deformation_jacobian(geo, R_o, p_o, R_h, p_h)
        Ks = 0.5 * (K + K.T)
        P = np.zeros((n, n))
        q = np.zeros(n)
        q[:12] += _gravity_gradient(geo, R_o) + JX.T @ (_conjugate_force_map(X) @ W)
        P[:12, :12] += JX.T @ Ks @ JX + 2.0 * np.diag(w["Q_vc"])
        w_r = w["rot_gain"] * so3_log(R_h0 @ R_h.T)
        P[9:12, 9:12] += 2.0 * np.diag(w["Q_w"])
        q[9:12] += -2.0 * w["Q_w"] * w_r
        q_dl = np.concatenate([np.full(nf, w["Q_dl_env"]), w["Q_dl_cup"]])
        q_l = np.concatenate([np.full(nf, w["Q_l_env"]), w["Q_l_cup"]])
        P[12:, 12:] += 2.0 * np.diag(q_dl + q_l)
        q[12:] += -2.0 * q_dl * lam_prev
        # equalities: goal, contact modes, object equilibrium, sliding friction, finger equilibrium
        A_env, b_env, C_ge = _env_rows(geo, R_o, p_o, anchors)
        n_sl = sum(m == "sliding" for m in geo.modes)
        me = 1 + A_env.shape[0] + 6 + 2 * n_sl + 6
        A = np.zeros((me, n))
        b = np.zeros(me)
        A[0, 3:6] = axis
        b[0] = v_goal
        r0 = 1
        A[r0:r0 + A_env.shape[0], :6] = A_env
        b[r0:r0 + A_env.shape[0]] = b_env
        r0 += A_env.shape[0]
        A[r0:r0 + 6, 12:] = _object_wrench_map(geo, R_o)
        b[r0:r0 + 6] = -_gravity_wrench(geo, R_o)
        r0 += 6
        for i, mode in enumerate(geo.modes):
            if mode == "sliding":
                A[r0:r0 + 2, 12 + 3 * i:14 + 3 * i] = np.eye(2)
                A[r0:r0 + 2, 14 + 3 * i] = geo.mu * geo.slide[i]
                r0 += 2
        Kl = _contact_wrench_stiffness(X, W, Ks)
        A[r0:r0 + 6, 12 + nf:] = np.eye(6)
        A[r0:r0 + 6, :12] = -Kl @ JX
        b[r0:r0 + 6] = -_ad_cc(X)[0] @ W
        # inequalities
        rows, lo, hi = [], [], []

        def ineq(Cr, l_, u_):
            rows.append(Cr)
            lo.append(np.broadcast_to(l_, (Cr.shape[0],)))
            hi.append(np.broadcast_to(u_, (Cr.shape[0],)))

        if C_ge.shape[0]:
            Cr = np.zeros((C_ge.shape[0], n))
            Cr[:, :6] = C_ge
            ineq(Cr, 0.0, np.inf)
        for i, mode in enumerate(geo.modes):
            sl = slice(12 + 3 * i, 15 + 3 * i)
            if mode != "sliding":
                Cr = np.zeros((8, n))
                Cr[:, sl] = geo.octagon
                ineq(Cr, -np.inf, 0.0)
            Cr = np.zeros((1, n))
            Cr[0, 14 + 3 * i] = 1.0
            ineq(Cr, float(w["f_min"]), np.inf)
        Cr = np.zeros((geo.seal_A.shape[0], n))
        Cr[:, 12 + nf:] = geo.seal_A
        ineq(Cr, -np.inf, geo.seal_b - float(w["seal_margin"]))
        Cr = np.zeros((6, n))
        Cr[:, 6:12] = np.eye(6)
        ineq(Cr, -w["v_bound"], w["v_bound"])
        x_scale = np.concatenate([V_SCALE, V_SCALE, np.ones(nf), LC_SCALE])
        return P, q, A, b, np.concatenate(rows), np.concatenate(lo), np.concatenate(hi), x_scale

    # -- one cycle -------------------------------------------------------------------
    def step(self, state, obs, timings: dict | None = None):
        """One control cycle from the JAX state (not advanced).  Returns ``(command, info)``:
        command ``p`` (3,) m, ``q`` (4,) w-first, ``valid``, ``mode``; info: ``g_o_p``/``g_o_R``
        estimate, ``v_o``, ``v`` (12,), ``lam``, ``K``, ``X_knn``, ``W``, QP flags and iterations."""
        tick = time.perf_counter
        t_all = tick()
        geo = self.geo
        # the table height and C' on the object travel in the state (the height observer)
        geo.table_z, geo.oc_p = float(state.table_z), _a(state.oc_p)
        g_o_R, g_o_p = _a(state.g_o.R), _a(state.g_o.p)
        hp_R, hp_p = _a(state.g_h_prev.R), _a(state.g_h_prev.p)
        anchors = _a(state.anchors)
        p_obs, q_obs, wr = _a(obs.p), _a(obs.q), _a(obs.wrench)
        pose_ok = bool(np.all(np.isfinite(p_obs)) and np.all(np.isfinite(q_obs)) and np.linalg.norm(q_obs) > 0.5)
        R_h, p_h = (quat_to_matrix(q_obs), p_obs) if pose_ok else (hp_R, hp_p)
        w0 = np.where(np.isfinite(wr), wr, 0.0)
        W_raw = np.concatenate([w0[:3], w0[3:] + np.cross([0.0, 0.0, -geo.L], w0[:3])])
        wrench_ok = bool(obs.wrench_valid) and bool(np.all(np.isfinite(wr))) and bool(
            np.all(np.abs(wr) <= self.wrench_limit))
        W = W_raw if wrench_ok else _a(state.W_prev)

        t0 = tick()
        idx = self.cup.knn(W)
        t1 = tick()
        K, X_knn = self.cup.fit(W, idx)
        t2 = tick()
        est = self.estimation_qp(K, X_knn, W, g_o_R, g_o_p, hp_R, hp_p, R_h, p_h, anchors)
        t3 = tick()
        v_o, est_ok, est_it = solve_qp_cvxopt(*est, eq_rank=self.est_rank, tol=self.tol)
        t4 = tick()
        v_o = np.where(np.isfinite(v_o).all(), v_o, 0.0)
        est_good = est_ok and wrench_ok and pose_ok
        if est_good:
            g_o_R, g_o_p = so3_exp(v_o[3:]) @ g_o_R, g_o_p + v_o[:3]
        t = int(state.t)
        th = float(so3_log(g_o_R) @ geo.pivot)
        tn = min(max(t + 1, 0), self.angles.shape[0] - 1)
        v_goal = float(np.clip(self.angles[tn] - th, -self.max_step, self.max_step))
        t5 = tick()
        ctl = self.control_qp(K, W, g_o_R, g_o_p, R_h, p_h, _a(state.R_h0), geo.pivot, v_goal,
                              _a(state.lam_prev), anchors)
        t6 = tick()
        x, ctl_ok, ctl_it = solve_qp_cvxopt(*ctl, eq_rank=self.ctl_rank, tol=self.tol)
        t7 = tick()
        x = np.where(np.isfinite(x).all(), x, 0.0)
        v = x[:12]
        cmd_p = p_h + v[6:9]
        cmd_q = matrix_to_quat(so3_exp(v[9:12]) @ R_h)
        good = est_good and ctl_ok and bool(np.all(np.isfinite(cmd_p)) and np.all(np.isfinite(cmd_q)))
        # fault logic (controller.step)
        hold = 0 if good else int(state.hold) + 1
        mode = RUN if good else (HOLD if hold <= self.max_hold else STOP)
        if not bool(obs.sealed):
            mode = BACKOFF
        if int(state.mode) in (STOP, BACKOFF):
            mode = int(state.mode)
        if mode == BACKOFF and int(state.mode) != BACKOFF:
            out_p, out_q = p_h - self.backoff * R_h[:, 2], matrix_to_quat(R_h)
        elif mode == BACKOFF:
            out_p, out_q = _a(state.backoff_p), _a(state.backoff_q)
        elif mode == RUN:
            out_p, out_q = cmd_p, cmd_q
        else:
            out_p, out_q = _a(state.safe_p), _a(state.safe_q)
        t_end = tick()
        if timings is not None:
            for key, dt in (("knn", t1 - t0), ("spd_fit", t2 - t1), ("est_build", t3 - t2),
                            ("est_solve", t4 - t3), ("ctl_build", t6 - t5), ("ctl_solve", t7 - t6),
                            ("total", t_end - t_all)):
                timings.setdefault(key, []).append(dt)
        command = {"p": out_p, "q": out_q, "valid": mode != STOP, "mode": mode}
        info = {"g_o_p": g_o_p, "g_o_R": g_o_R, "v_o": v_o, "v": v, "lam": x[12:], "K": K, "X_knn": X_knn,
                "W": W, "est_ok": est_ok, "ctl_ok": ctl_ok, "est_iterations": est_it,
                "ctl_iterations": ctl_it, "good": good, "tilt": th, "neighbours": idx}
        return command, info
