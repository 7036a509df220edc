"""Dense linear-algebra kernels of the QP front end and the interior point (pure JAX).

Small, batched-friendly factorisations: row normalisation, triangular solves and Cholesky
factorisations (unrolled up to :data:`UNROLL_MAX` for the GPU path, LAPACK otherwise), the
inverse of a lower-triangular factor with a custom derivative, and a pivoted basis of a
matrix's row space (LAPACK QR, or Householder on the GPU path).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

__all__ = ["row_normalise", "lower_solve", "cholesky_solve_factor", "inv_lower", "inv3", "pivoted_basis", "UNROLL_MAX"]


def inv3(M: ArrayLike) -> jnp.ndarray:
    """Inverse of a 3×3 matrix (…, 3, 3) by its adjugate: the columns of ``M⁻¹`` are the cross
    products of ``M``'s rows, ``(r₁×r₂, r₂×r₀, r₀×r₁) / det M`` (elementwise: one fused kernel)."""
    M = jnp.asarray(M)
    r = [M[..., i, :] for i in range(3)]

    def cross(a, b):
        return jnp.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                          a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], -1)

    C = jnp.stack([cross(r[1], r[2]), cross(r[2], r[0]), cross(r[0], r[1])], -1)
    det = r[0][..., 0] * C[..., 0, 0] + r[0][..., 1] * C[..., 1, 0] + r[0][..., 2] * C[..., 2, 0]
    return C / det[..., None, None]


def row_normalise(A: ArrayLike, *rhs) -> tuple[jnp.ndarray, ...]:
    """``(A / n, *(r / n for r in rhs), n)`` with ``n`` the row norms of ``A`` (1 for a zero
    row).  An infinite entry of a right-hand side (an absent bound) stays infinite and
    carries no derivative: no ``0 · ∞`` reaches the gradient of ``A``."""
    nrm = jnp.linalg.norm(A, axis=-1)
    nrm = jnp.where(nrm > 1e-300, nrm, 1.0)

    def div(r):
        fin = jnp.isfinite(r)
        return jnp.where(fin, jnp.where(fin, r, 0.0) / nrm, r)

    return (A / nrm[:, None],) + tuple(div(r) for r in rhs) + (nrm,)


def lower_solve_unrolled(L: ArrayLike, Bm: ArrayLike) -> jnp.ndarray:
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


def cholesky_unrolled(M: ArrayLike) -> jnp.ndarray:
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


UNROLL_MAX = 12  # the GPU path unrolls dense factorisations up to this size


def lower_solve(L: ArrayLike, Bm: ArrayLike) -> jnp.ndarray:
    """``L⁻¹ Bm`` (L lower triangular): LAPACK ``trsm`` on the CPU; unrolled elsewhere
    (:func:`lower_solve_unrolled`) for n ≤ 2 · ``UNROLL_MAX``."""
    lapack = lambda L, Bm: jax.lax.linalg.triangular_solve(L, Bm, left_side=True, lower=True)
    if L.shape[-1] > 2 * UNROLL_MAX:
        return lapack(L, Bm)
    return jax.lax.platform_dependent(L, Bm, cpu=lapack, default=lower_solve_unrolled)


def cholesky_solve_factor(M: ArrayLike, Bm: ArrayLike) -> jnp.ndarray:
    """``X = L⁻¹ Bm`` with ``M = L Lᵀ`` (M SPD, lower triangle read): LAPACK ``potrf`` + ``trsm``
    on the CPU; unrolled (:func:`cholesky_unrolled`, :func:`lower_solve_unrolled`) elsewhere
    for n ≤ ``UNROLL_MAX``."""
    def lapack(M, Bm):
        L = jax.lax.linalg.cholesky(M, symmetrize_input=False)
        return jax.lax.linalg.triangular_solve(L, Bm, left_side=True, lower=True)

    if M.shape[-1] > UNROLL_MAX:
        return lapack(M, Bm)
    return jax.lax.platform_dependent(M, Bm, cpu=lapack,
                                      default=lambda M, Bm: lower_solve_unrolled(cholesky_unrolled(M), Bm))


@jax.custom_jvp
def inv_lower(M: ArrayLike) -> jnp.ndarray:
    """``M⁻¹`` for an ``M`` that is lower triangular at its value (``A_r V_r = R₁₁ᵀ`` of the
    pivoted QR, up to round-off in its upper part), by one triangular solve instead of an LU;
    the derivative is the general ``−M⁻¹ dM M⁻¹`` (the tangent ``dM`` is not triangular)."""
    return lower_solve(M, jnp.eye(M.shape[-1], dtype=M.dtype))


@inv_lower.defjvp
def inv_lower_jvp(primals: Any, tangents: Any) -> tuple[jnp.ndarray, jnp.ndarray]:
    (M,), (dM,) = primals, tangents
    Mi = inv_lower(M)
    return Mi, -Mi @ dM @ Mi


def pivoted_basis_lapack(A: ArrayLike, rank: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(Q (n, n), piv (rank,))`` of LAPACK's pivoted QR ``A[:, piv] = Q R`` (``geqp3`` + ``orgqr``)."""
    Q, _, piv = jax.scipy.linalg.qr(A, pivoting=True, mode="full")
    return Q, piv[:rank].astype(jnp.int32)


def pivoted_basis_householder(A: ArrayLike, rank: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The same basis as :func:`pivoted_basis_lapack`, by ``rank`` Householder steps with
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


def pivoted_basis(A: ArrayLike, rank: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Orthonormal ``Q`` (n, n) and pivots ``piv`` (rank,) of a rank-revealing QR of ``A`` (n, me):
    LAPACK on the CPU, :func:`pivoted_basis_householder` elsewhere (GPU)."""
    return jax.lax.platform_dependent(A, cpu=functools.partial(pivoted_basis_lapack, rank=rank),
                                      default=functools.partial(pivoted_basis_householder, rank=rank))


