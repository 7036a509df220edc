"""The suction-cup model (paper §4): a deformation–wrench dataset and a locally linear fit.

* :class:`CupDataset` — N pairs ``(X, W)`` in SI: deformation ``X = (p, θ)`` (m, rad) of
  the contact frame C' in the undeformed cup frame C (``θ`` a rotation vector), and the
  wrench ``W = (f, τ)`` (N, N·m) the object exerts on the cup tip, in C axes, moment about
  C's origin (``docs/conventions.md``). An immutable pytree, validated on construction
  and on load (shapes, finiteness, plausible units).
* :class:`LocalLinearCup` — the paper's local model: the k nearest neighbours of a
  wrench query in the dataset (weighted distance), the Chen–McInroy SPD stiffness ``K``
  of the centred neighbours (``K P K = W̃W̃ᵀ``), and ``X' = K⁻¹(W' − W̄ₖ) + X̄ₖ``, with an
  explicit treatment of unexcited directions and an extrapolation guard. Pure JAX:
  batched, jit-able, vmap-able, differentiable. Derivation in ``docs/cup_model.md``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cupjax.core.spatial import cross, deformation_conjugate_map, hat, mm, mv

__all__ = ["CupDataset", "validate_cup_arrays", "LocalLinearCup", "LocalFit", "GlobalLinearCup",
           "safe_eigh", "spd_geometric_fit", "smallest_k", "conjugate_solve",
           "ConjugateSolve", "STIFFNESS_FROM"]

#: where :class:`LocalLinearCup` takes its stiffness K from (``stiffness_from``)
STIFFNESS_FROM = ("wrench", "deformation")

# plausibility limits for SI data (the paper's cup: |p| ≲ 25 mm, |θ| ≲ 40°, |τ| ≲ 0.5 N·m)
MAX_TRANSLATION_M = 0.2
MAX_ROTATION_RAD = np.pi + 1e-6
MAX_FORCE_N = 5.0e3
MAX_TORQUE_NM = 20.0
MAX_LEVER_M = 1.0  # p90 |τ| / p90 |f|: a cup's moments come from forces within ~0.1 m


def rows_text(idx: np.ndarray, limit: int = 10) -> str:
    idx = [int(i) for i in idx]
    s = ", ".join(map(str, idx[:limit]))
    return s + (f", … ({len(idx)} rows)" if len(idx) > limit else "")


def validate_cup_arrays(X: Any, W: Any, *, what: str = "CupDataset") -> tuple[np.ndarray, np.ndarray]:
    """Check and convert a deformation/wrench pair of arrays (SI) to float64 numpy.

    ``X`` (N, 6): translation (m) + rotation vector (rad) of C' in C; ``W`` (N, 6): force (N)
    + torque (N·m) on the cup tip in C axes about C's origin. Raises ``ValueError`` naming
    the problem: wrong shape, mismatched lengths, empty, NaN/Inf rows (by index),
    translations that look like mm, rotations that look like degrees, torques that look
    like N·mm, implausible forces.
    """
    try:
        X = np.asarray(X, dtype=np.float64)
        W = np.asarray(W, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what}: X and W must be numeric arrays: {e}") from e
    for name, a in (("X", X), ("W", W)):
        if a.ndim != 2 or a.shape[1] != 6:
            raise ValueError(f"{what}: {name} must have shape (N, 6), got shape {a.shape}")
    if X.shape[0] != W.shape[0]:
        raise ValueError(f"{what}: X and W have different numbers of samples ({X.shape[0]} vs {W.shape[0]})")
    if X.shape[0] == 0:
        raise ValueError(f"{what}: the dataset is empty (0 samples)")
    for name, a in (("X", X), ("W", W)):
        bad = np.nonzero(~np.all(np.isfinite(a), axis=1))[0]
        if bad.size:
            raise ValueError(f"{what}: {name} has NaN/Inf in row(s) {rows_text(bad)}")
    t = np.abs(X[:, :3]).max()
    if t > MAX_TRANSLATION_M:
        raise ValueError(
            f"{what}: translations up to {t:.4g} m exceed {MAX_TRANSLATION_M} m — this looks like "
            "millimetres; X must be in metres (divide by 1000)"
        )
    r = np.linalg.norm(X[:, 3:], axis=1).max()
    if r > MAX_ROTATION_RAD:
        raise ValueError(
            f"{what}: rotation-vector norms up to {r:.4g} exceed π rad — this looks like degrees; "
            "the rotation must be a rotation vector in radians"
        )
    f = np.abs(W[:, :3]).max()
    if f > MAX_FORCE_N:
        raise ValueError(f"{what}: forces up to {f:.4g} N are implausible for a suction cup (limit {MAX_FORCE_N} N)")
    tq = np.abs(W[:, 3:]).max()
    if tq > MAX_TORQUE_NM:
        raise ValueError(
            f"{what}: torques up to {tq:.4g} exceed {MAX_TORQUE_NM} N·m — this looks like N·mm; "
            "W's torques must be in N·m (divide by 1000)"
        )
    fn = np.percentile(np.linalg.norm(W[:, :3], axis=1), 90)
    tn = np.percentile(np.linalg.norm(W[:, 3:], axis=1), 90)
    if fn > 0.5 and tn > MAX_LEVER_M * fn:
        raise ValueError(
            f"{what}: torques (p90 {tn:.4g}) are more than {MAX_LEVER_M} m × the forces (p90 {fn:.4g} N) — "
            "this looks like N·mm; W's torques must be in N·m (divide by 1000)"
        )
    return X, W


def _freeze_meta(meta: Mapping[str, Any] | None) -> tuple[tuple[str, str], ...]:
    """Metadata as a hashable, JSON-encoded tuple of pairs (static pytree aux data)."""
    if not meta:
        return ()
    return tuple(sorted((str(k), json.dumps(v, sort_keys=True)) for k, v in dict(meta).items()))


@jax.tree_util.register_pytree_with_keys_class
class CupDataset:
    """N deformation–wrench pairs of a suction cup, in SI units. Immutable pytree.

    ``X`` (N, 6): deformation ``(p, θ)`` of the contact frame C' in the undeformed cup
    frame C — translation p (m, C axes; compression is ``p_z < 0``) and rotation vector
    θ (rad). ``W`` (N, 6): the wrench ``(f, τ)`` (N, N·m) the object exerts on the cup tip,
    C axes, moment about C's origin (``f_z < 0`` when compressed; the vacuum appears as
    ``f_z ≈ +V``). ``meta``: JSON-able metadata (source, units of the original file, …),
    carried as static aux data.

    ``slipped_X``, ``slipped_W`` (M, 6) or None: the attempts of a self-supervised collection
    whose seal broke (``cupjax.sim.collect``): the deformation (m, rad) and the sensed wrench
    (N, N·m; same frames as ``X``, ``W``) last read before the slip was detected. ``None``:
    not recorded (datasets collected before slips were stored, the paper's files); an
    (0, 6) array: recorded, none slipped. They are what :mod:`cupjax.core.seal_id` identifies the
    controller's seal from, together with the kept pairs.

    Construction validates (see :func:`validate_cup_arrays`); pytree unflattening (inside
    jit/vmap) does not, so traced datasets work.
    """

    __slots__ = ("X", "W", "slipped_X", "slipped_W", "_meta")

    def __init__(self, X: Any, W: Any, meta: Mapping[str, Any] | None = None,
                 slipped_X: Any = None, slipped_W: Any = None):
        X, W = validate_cup_arrays(X, W)
        if (slipped_X is None) != (slipped_W is None):
            raise ValueError("CupDataset: slipped_X and slipped_W must be given together (or neither)")
        if slipped_X is not None:
            sX = np.asarray(slipped_X, np.float64).reshape(-1, 6) if np.size(slipped_X) == 0 else slipped_X
            sW = np.asarray(slipped_W, np.float64).reshape(-1, 6) if np.size(slipped_W) == 0 else slipped_W
            if np.size(sX) or np.size(sW):
                sX, sW = validate_cup_arrays(sX, sW, what="CupDataset slipped samples")
            slipped_X, slipped_W = sX, sW
        object.__setattr__(self, "X", X)
        object.__setattr__(self, "W", W)
        object.__setattr__(self, "slipped_X", slipped_X)
        object.__setattr__(self, "slipped_W", slipped_W)
        object.__setattr__(self, "_meta", _freeze_meta(meta))

    # -- immutability / pytree -------------------------------------------------------
    def __setattr__(self, name, value):
        raise AttributeError("CupDataset is immutable")

    def tree_flatten_with_keys(self):
        K = jax.tree_util.GetAttrKey
        return ((K("X"), self.X), (K("W"), self.W), (K("slipped_X"), self.slipped_X),
                (K("slipped_W"), self.slipped_W)), self._meta

    @classmethod
    def tree_unflatten(cls, aux, children):
        obj = object.__new__(cls)
        for name, c in zip(("X", "W", "slipped_X", "slipped_W"), children):
            object.__setattr__(obj, name, c)
        object.__setattr__(obj, "_meta", aux)
        return obj

    @property
    def slips_recorded(self) -> bool:
        """Whether the dataset records its slipped attempts (``slipped_X`` is not None)."""
        return self.slipped_X is not None

    # -- basics ----------------------------------------------------------------------
    @property
    def meta(self) -> dict[str, Any]:
        """The metadata as a dict."""
        return {k: json.loads(v) for k, v in self._meta}

    @property
    def n(self) -> int:
        """Number of samples N."""
        return int(self.X.shape[0])

    def __len__(self) -> int:
        return self.n

    def __repr__(self) -> str:
        src = self.meta.get("source", "")
        return f"CupDataset(n={self.n}{', source=' + repr(src) if src else ''})"

    def subset(self, idx: Any) -> CupDataset:
        """The samples ``idx`` (index array or boolean mask), same metadata."""
        idx = np.asarray(idx)
        return CupDataset(np.asarray(self.X)[idx], np.asarray(self.W)[idx], self.meta, self.slipped_X, self.slipped_W)

    def folds(self, k: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
        """``k`` shuffled cross-validation splits ``[(train_idx, test_idx), …]``."""
        if not 2 <= k <= self.n:
            raise ValueError(f"folds must be between 2 and the number of samples ({self.n}), got {k}")
        perm = np.random.default_rng(seed).permutation(self.n)
        parts = np.array_split(perm, k)
        return [(np.sort(np.concatenate(parts[:i] + parts[i + 1 :])), np.sort(parts[i])) for i in range(k)]


# =====================================================================================
# The local linear model (pure JAX)
# =====================================================================================



@jax.custom_jvp
def safe_eigh(A: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Symmetric eigendecomposition ``(λ ascending, U)`` with finite derivatives.

    The usual eigenvector derivative has ``1/(λ_j − λ_i)``, infinite for repeated
    eigenvalues; here it is broadened to ``(λ_j − λ_i)/((λ_j − λ_i)² + ε²)`` with
    ``ε = 1e-9 · max|λ|`` (exact when the gap ≫ ε, finite always).
    """
    lam, U = jnp.linalg.eigh(A)
    return lam, U


@safe_eigh.defjvp
def _safe_eigh_jvp(primals, tangents):
    (A,), (dA,) = primals, tangents
    lam, U = safe_eigh(A)  # recursive: higher derivatives use this rule too
    dAp = jnp.swapaxes(U, -1, -2) @ dA @ U
    dlam = jnp.diagonal(dAp, axis1=-2, axis2=-1)
    gap = lam[..., None, :] - lam[..., :, None]  # λ_j − λ_i
    eps = 1e-9 * jnp.max(jnp.abs(lam), axis=-1, keepdims=True)[..., None] + 1e-300
    offdiag = ~np.eye(A.shape[-1], dtype=bool)
    F = jnp.where(offdiag, gap / jnp.where(offdiag, gap * gap + eps * eps, 1.0), 0.0)
    dU = U @ (F * dAp)
    return (lam, U), (dlam, dU)


def _smallest_k_scan(d: jnp.ndarray, k: int) -> jnp.ndarray:
    """Indices of the k smallest entries of ``d`` (n,), ascending, by k min-reductions.

    Two plain reductions per pass (min value, then the first index holding it), which
    XLA's CPU backend vectorizes, unlike its ``top_k``/sort (~15× slower at n = 10⁴).
    """
    n = d.shape[-1]
    iota = jnp.arange(n)

    def body(i, carry):
        d, idx = carry
        m = jnp.min(d)
        j = jnp.min(jnp.where(d == m, iota, n))
        return jnp.where(iota == j, jnp.inf, d), idx.at[i].set(j)

    return jax.lax.fori_loop(0, k, body, (d, jnp.zeros(k, iota.dtype)))[1]


def _chunk_for(n: int, target: int = 64) -> int:
    """The divisor of n in [32, 128] closest to ``target`` (no padding: the blocks are then a
    reshape, not a padded copy; 3× faster batched at n = 10⁴), else ``target``."""
    divs = [c for c in range(32, 129) if n % c == 0]
    return min(divs, key=lambda c: (abs(c - target), c)) if divs else target


def _two_smallest(row: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """``(min, first index of the min, min of the rest)`` of ``row`` (m,) in ONE variadic
    reduction (the rest: ``row`` without that one entry, so a tied value counts).  The
    combiner merges two ``(v₁, i₁, v₂)`` summaries by the key ``(v, i)``; it is associative
    and commutative, so any reduction tree gives the same result."""
    m = row.shape[-1]

    def merge(a, b):
        a1, ai, a2 = a
        b1, bi, b2 = b
        af = (a1 < b1) | ((a1 == b1) & (ai < bi))
        return (jnp.where(af, a1, b1), jnp.where(af, ai, bi),
                jnp.where(af, jnp.minimum(a2, b1), jnp.minimum(b2, a1)))

    inf = jnp.asarray(jnp.inf, row.dtype)
    return jax.lax.reduce((row, jnp.arange(m, dtype=jnp.int32), jnp.full_like(row, jnp.inf)),
                          (inf, jnp.int32(m), inf), merge, (0,))


def smallest_k(d: jnp.ndarray, k: int, chunk: int | None = None) -> jnp.ndarray:
    """Exact indices of the k smallest entries of ``d`` (n,), ascending (ties: lowest index first).

    A tournament over blocks: split ``d`` into chunks of ``chunk`` and keep each chunk's
    minimum; each of the k rounds takes the chunk with the smallest minimum (one argmin
    over n/chunk values), its smallest entry and the smallest of its other entries (one
    variadic reduction over ``chunk``, :func:`_two_smallest`), removes that entry (one
    element written) and sets that chunk's minimum to the second value (``chunk`` None:
    :func:`_chunk_for`).  k rounds of a few small kernels instead of the 2k full passes of a
    selection scan (XLA's CPU ``top_k``/sort is ~15× slower still at n = 10⁴).  Same set as
    ``jax.lax.top_k(-d, k)`` (up to ties).
    """
    n = d.shape[-1]
    chunk = _chunk_for(n) if chunk is None else int(chunk)
    if n <= 4 * chunk:
        return _smallest_k_scan(d, k)
    blocks = jnp.pad(d, (0, (-n) % chunk), constant_values=jnp.inf).reshape(-1, chunk)
    hole = jnp.full((1, 1), jnp.inf, blocks.dtype)

    def body(i, carry):
        blocks, cmin, idx = carry
        c = jnp.argmin(cmin).astype(jnp.int32)
        _, j, rest = _two_smallest(jax.lax.dynamic_index_in_dim(blocks, c, 0, keepdims=False))
        return (jax.lax.dynamic_update_slice(blocks, hole, (c, j)), cmin.at[c].set(rest),
                idx.at[i].set(c * chunk + j))

    carry = (blocks, jnp.min(blocks, axis=-1), jnp.zeros(k, jnp.int32))
    return jax.lax.fori_loop(0, k, body, carry)[2]


class LocalFit(NamedTuple):
    """Diagnostics of one local fit (SI units; leading batch axes as the query).

    ``K`` (…, 6, 6) the local SPD stiffness (∂W/∂X: N/m, N/rad, N·m/m, N·m/rad);
    ``X`` (…, 6) the predicted deformation (m, rad); ``Xbar``/``Wbar`` (…, 6) the
    neighbour means; ``distance`` (…,) the weighted distance from the query to ``Wbar``
    divided by the neighbours' RMS spread around ``Wbar`` (dimensionless; ≲ 1 inside the
    neighbourhood); ``extrapolated`` (…,) bool, ``distance > guard`` or the correction was
    clipped; ``clipped`` (…,) bool, the K⁻¹ correction was shortened to ``clip`` × the
    neighbourhood's X spread; ``n_unexcited`` (…,) how many directions got the
    unexcited-direction stiffness; ``index`` (…, k) neighbour indices into the dataset;
    ``unsolved`` (…,) bool, ``coords="conjugate"`` only: the conjugate solve found no root or
    exit point on its path (:func:`conjugate_solve`; also sets ``extrapolated``).
    """

    K: jnp.ndarray
    X: jnp.ndarray
    Xbar: jnp.ndarray
    Wbar: jnp.ndarray
    distance: jnp.ndarray
    extrapolated: jnp.ndarray
    clipped: jnp.ndarray
    n_unexcited: jnp.ndarray
    index: jnp.ndarray
    unsolved: jnp.ndarray


def spd_geometric_fit(
    Xt: jnp.ndarray,
    Wt: jnp.ndarray,
    *,
    unexcited_stiffness_factor: float | jnp.ndarray = 1e3,
    excite_tol: float = 1e-8,
    eig_floor: float = 1e-12,
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Chen–McInroy SPD fit of centred samples, in whatever (consistent) units they come.

    ``Xt``, ``Wt`` (k, n): centred deformations and wrenches (rows = samples). Returns
    ``(K, K⁻¹, n_unexcited)``: K the SPD solution of ``K P K = M`` with ``P = X̃ᵀX̃``,
    ``M = W̃ᵀW̃``, i.e. ``K = P^{-1/2} (P^{1/2} M P^{1/2})^{1/2} P^{-1/2}`` (the geometric
    mean of ``P⁻¹`` and ``M``), computed as ``U_P Σ_P⁻¹ U_Q Σ_Q U_Qᵀ Σ_P⁻¹ U_Pᵀ``.

    Directions of P's eigenbasis with ``λ ≤ excite_tol · λ_max`` (no data) are decoupled
    and given the stiffness ``unexcited_stiffness_factor · κ_ref`` with
    ``κ_ref = sqrt(tr M_e / tr P_e)`` the typical stiffness of the excited part (factor
    ≫ 1: rigid; ≪ 1: free). ``eig_floor`` (relative) floors the eigenvalues of P and Q.
    """
    P = Xt.T @ Xt
    M = Wt.T @ Wt
    lamP, UP = safe_eigh(P)
    lmax = jnp.maximum(jnp.max(lamP), 1e-300)
    excited = lamP > excite_tol * lmax
    n_un = jnp.sum(~excited)
    # project M onto the excited subspace (in P's eigenbasis)
    Mp = UP.T @ M @ UP
    e = excited.astype(P.dtype)
    Mp_e = Mp * e[:, None] * e[None, :]
    lamP_e = jnp.where(excited, jnp.maximum(lamP, eig_floor * lmax), 1.0)
    kref2 = jnp.trace(Mp_e) / jnp.maximum(jnp.sum(jnp.where(excited, lamP, 0.0)), 1e-300)
    kref = jnp.sqrt(jnp.maximum(kref2, 1e-300))
    kun = unexcited_stiffness_factor * kref
    # unexcited block: P = 1, M = κ² → K = κ there
    Mp_full = Mp_e + jnp.diag((1.0 - e) * kun * kun)
    sP = jnp.sqrt(lamP_e)
    Q = sP[:, None] * Mp_full * sP[None, :]  # Σ_P U_Pᵀ M U_P Σ_P
    lamQ, UQ = safe_eigh(Q)
    qmax = jnp.maximum(jnp.max(lamQ), 1e-300)
    sQ = jnp.sqrt(jnp.maximum(lamQ, eig_floor * qmax))
    A = UQ / sP[:, None]  # Σ_P⁻¹ U_Q (in P's eigenbasis)
    Kp = (A * sQ[None, :]) @ A.T
    B = UQ * sP[:, None]  # Σ_P U_Q
    Kinvp = (B / sQ[None, :]) @ B.T
    K = UP @ Kp @ UP.T
    Kinv = UP @ Kinvp @ UP.T
    return 0.5 * (K + K.T), 0.5 * (Kinv + Kinv.T), n_un


def _safe_norm(v: jnp.ndarray) -> jnp.ndarray:
    s = jnp.sum(v * v, axis=-1)
    pos = s > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["X", "W", "dist_weight", "x_scale", "unexcited_factor", "Wfit"],
    meta_fields=["k", "unexcited", "fixed_axes", "excite_tol", "eig_floor", "guard", "clip", "knn", "coords",
                 "conj_steps", "stiffness_from"],
)
@dataclasses.dataclass(frozen=True)
class LocalLinearCup:
    """The paper's locally linear cup model (kNN in wrench space + Chen–McInroy SPD fit).

    A pytree: the dataset ``X``, ``W`` (N, 6; SI as in :class:`CupDataset`) and the
    array-valued settings are leaves (so a model can be a jit argument and is
    differentiable w.r.t. the data); the rest is static.

    * ``dist_weight`` (6,): per-axis weights of the wrench distance
      ``d² = Σ_a (w_a (W_a − W'_a))²`` (1/N, 1/(N·m)); default 1/std of the dataset's W.
    * ``x_scale`` (6,): the fit runs in scaled coordinates ``x̂ = X / x_scale``,
      ``ŵ = W · x_scale`` (power-preserving, so K̂ stays symmetric); default std of X (m, rad).
    * ``k``: number of neighbours (static). ``fixed_axes``: X axes (0..5) excluded from the
      fit and given the unexcited stiffness (the paper: ``(5,)``, torsion rigid).
    * ``unexcited``: ``"rigid"`` or ``"free"`` — what a direction with no data (P's
      eigenvalue ≤ ``excite_tol`` · max, or a fixed axis) gets: the stiffness
      ``unexcited_factor`` × the neighbourhood's typical stiffness (default factor 1e3 for
      rigid, 1e-3 for free; a free direction's K⁻¹ correction is then bounded by ``clip``).
    * ``knn``: ``"blocked"`` (default; exact, :func:`smallest_k`, fast on CPU) or
      ``"top_k"`` (``jax.lax.top_k`` on the negative squared distances; same neighbours).
    * ``coords``: ``"physical"`` (default: K is fitted to the measured W, as in the paper) or
      ``"conjugate"``: each sample's W is first mapped to the force conjugate to X,
      ``Γ(X) W`` (:func:`cupjax.core.spatial.deformation_conjugate_map`), whose Jacobian is the
      symmetric Hessian of the cup's strain energy — so the SPD constraint is exact rather
      than a bias (``docs/cup_model.md`` §Known limitation).  The neighbours are still found
      by the measured W; the prediction solves ``X' = X̄ + K⁻¹(Γ(X')W' − mean ΓW)``: the
      root on the Newton-homotopy path from X̄, or where that path leaves the clip ball
      (``clipped``), by ``conj_steps`` Newton steps (:func:`conjugate_solve`, differentiated
      implicitly); where the path folds or the steps do not settle, ``unsolved`` (and
      ``extrapolated``) is set.  K is then ``∂²E/∂X²`` (N/m, N, N·m/rad).
    * ``stiffness_from``: where the returned K comes from.  ``"wrench"`` (default; the
      paper's): the SPD fit of the k neighbours of the query in wrench space, the same fit
      that predicts X'.  ``"deformation"``: X' is predicted as with ``"wrench"``, then K is
      the SPD fit of the k samples nearest to X' in scaled deformation space
      (``Σ_a ((X_a − X'_a)/x_scale_a)²``) — the tangent stiffness at X'.  A wrench-space
      neighbourhood on a cup whose force curve bends (a knee, a plateau) spans a wide range
      of deformations and averages the stiffness across it; a deformation-space one is the
      local tangent (``docs/cup_model.md`` §Where K comes from; ``scripts/local_stiffness_study.py``).
      One more neighbour search and SPD fit per query.  ``index`` stays the wrench-space one.
    * ``eig_floor``: relative eigenvalue floor. ``guard``: query-to-neighbourhood distance
      (in neighbour-spread units) above which ``extrapolated`` is raised. ``clip``: the K⁻¹
      correction is limited to ``clip`` × the neighbours' RMS X spread (scaled coordinates).
    """

    X: jnp.ndarray
    W: jnp.ndarray
    dist_weight: jnp.ndarray
    x_scale: jnp.ndarray
    unexcited_factor: jnp.ndarray
    Wfit: jnp.ndarray | None = None  # (N, 6) Γ(X) W for coords="conjugate"; None otherwise
    k: int = 20
    unexcited: str = "rigid"
    fixed_axes: tuple[int, ...] = ()
    excite_tol: float = 1e-8
    eig_floor: float = 1e-12
    guard: float = 3.0
    clip: float = 3.0
    knn: str = "blocked"
    coords: str = "physical"
    conj_steps: int = 7
    stiffness_from: str = "wrench"

    # -- construction (imperative shell: validation happens here, never under jit) --------
    @classmethod
    def fit(
        cls,
        ds: CupDataset,
        k: int = 20,
        *,
        dist_weight: Any = None,
        x_scale: Any = None,
        unexcited: str = "rigid",
        unexcited_factor: float | None = None,
        fixed_axes: tuple[int, ...] = (),
        excite_tol: float = 1e-8,
        eig_floor: float = 1e-12,
        guard: float = 3.0,
        clip: float = 3.0,
        knn: str = "blocked",
        coords: str = "physical",
        stiffness_from: str = "wrench",
    ) -> LocalLinearCup:
        """Build the model from a :class:`CupDataset` (k neighbours; see the class doc).

        Raises ``ValueError`` if ``k`` is not in ``[2, N]`` (with N the number of samples),
        for unknown ``unexcited`` modes, bad axes, or non-positive weights/scales.
        """
        if not isinstance(ds, CupDataset):
            raise TypeError(f"LocalLinearCup.fit needs a CupDataset, got {type(ds).__name__}")
        k = int(k)
        if k > ds.n:
            raise ValueError(f"k = {k} neighbours but the dataset has only N = {ds.n} samples (need k ≤ N)")
        if k < 2:
            raise ValueError(f"k must be at least 2 (k ≥ 7 for a full 6D fit), got {k}")
        if knn not in ("blocked", "top_k"):
            raise ValueError(f"knn must be 'blocked' or 'top_k', got {knn!r}")
        if coords not in ("physical", "conjugate"):
            raise ValueError(f"coords must be 'physical' or 'conjugate', got {coords!r}")
        if unexcited not in ("rigid", "free"):
            raise ValueError(f"unexcited must be 'rigid' or 'free', got {unexcited!r}")
        if stiffness_from not in STIFFNESS_FROM:
            raise ValueError(f"stiffness_from must be one of {STIFFNESS_FROM}, got {stiffness_from!r}")
        fixed_axes = tuple(sorted(set(int(a) for a in fixed_axes)))
        if any(a < 0 or a > 5 for a in fixed_axes):
            raise ValueError(f"fixed_axes must be X axes 0..5, got {fixed_axes}")
        X, W = np.asarray(ds.X), np.asarray(ds.W)

        def _scale(v, default, name):
            v = default if v is None else np.broadcast_to(np.asarray(v, float), (6,)).copy()
            if not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ValueError(f"{name} must be 6 positive finite numbers, got {v}")
            return v

        wstd, xstd = W.std(0), X.std(0)
        dw = _scale(dist_weight, 1.0 / np.where(wstd > 1e-12, wstd, 1.0), "dist_weight")
        xs = _scale(x_scale, np.where(xstd > 1e-12, xstd, 1.0), "x_scale")
        if unexcited_factor is None:
            unexcited_factor = 1e3 if unexcited == "rigid" else 1e-3
        if not unexcited_factor > 0:
            raise ValueError(f"unexcited_factor must be positive, got {unexcited_factor}")
        Wfit = None if coords == "physical" else jnp.asarray(np.einsum(
            "nij,nj->ni", np.asarray(deformation_conjugate_map(jnp.asarray(X))), W))
        return cls(
            X=jnp.asarray(X), W=jnp.asarray(W), Wfit=Wfit, dist_weight=jnp.asarray(dw),
            x_scale=jnp.asarray(xs),
            unexcited_factor=jnp.asarray(float(unexcited_factor)), k=k, unexcited=unexcited,
            fixed_axes=fixed_axes, excite_tol=float(excite_tol), eig_floor=float(eig_floor),
            guard=float(guard), clip=float(clip), knn=knn, coords=coords, stiffness_from=stiffness_from,
        )

    @property
    def n(self) -> int:
        return int(self.X.shape[0])

    # -- pure functional core ---------------------------------------------------------
    def neighbours(self, W: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        """Exact weighted kNN of queries ``W`` (…, 6): ``(index (…, k), squared distance (…, k))``.

        ``d² = Σ_a (w_a (W_a − W'_a))²`` over the dataset, ascending.
        """
        W = jnp.asarray(W)
        return self._nearest(jnp.asarray(self.W), W, self.dist_weight)

    def _nearest(self, data: jnp.ndarray, q: jnp.ndarray, weight: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        """The k rows of ``data`` (N, 6) nearest to ``q`` (…, 6) in ``Σ_a (w_a (q_a − d_a))²``."""
        wt = (data * weight).T  # (6, N): contiguous rows vectorize well
        qs = q * weight
        d2 = sum((wt[a] - qs[..., a, None]) ** 2 for a in range(6))  # (…, N)
        if self.knn == "top_k":
            neg, idx = jax.lax.top_k(-d2, self.k)
            return idx, -neg
        flat = d2.reshape((-1, d2.shape[-1]))
        if flat.shape[0] == 1:  # one query (the control step): no batched gathers/scatters in the rounds
            idx = smallest_k(flat[0], self.k).reshape(d2.shape[:-1] + (self.k,))
        else:
            idx = jax.vmap(lambda d: smallest_k(d, self.k))(flat).reshape(d2.shape[:-1] + (self.k,))
        return idx, jnp.take_along_axis(d2, idx, axis=-1)

    def _block(self, Wq: jnp.ndarray) -> LocalFit:
        idx, _ = self.neighbours(jax.lax.stop_gradient(Wq))
        return jax.vmap(self._one)(Wq, idx)

    def _fit(self, idx: jnp.ndarray):
        """The SPD fit of the samples ``idx`` (k,): ``(K̂, K̂⁻¹, n_unexcited, X̃ (k, 6) scaled and
        centred, X̄, mean of the fitted wrenches)`` (:func:`spd_geometric_fit`, scaled coordinates)."""
        Xk = jnp.asarray(self.X)[idx]
        Wf = jnp.asarray(self.W if self.coords == "physical" else self.Wfit)[idx]
        Xbar, Wfbar = jnp.mean(Xk, 0), jnp.mean(Wf, 0)
        sx = self.x_scale
        mask = np.ones(6)
        mask[list(self.fixed_axes)] = 0.0
        Xt = (Xk - Xbar) / sx * mask
        Kh, Kinvh, n_un = spd_geometric_fit(
            Xt, (Wf - Wfbar) * sx * mask, unexcited_stiffness_factor=self.unexcited_factor,
            excite_tol=self.excite_tol, eig_floor=self.eig_floor,
        )
        return Kh, Kinvh, n_un, Xt, Xbar, Wfbar

    def _one(self, Wq: jnp.ndarray, idx: jnp.ndarray) -> LocalFit:
        Kh, Kinvh, n_un, Xt, Xbar, Wfbar = self._fit(idx)
        Wk = jnp.asarray(self.W)[idx]
        Wbar = jnp.mean(Wk, 0)
        sx = self.x_scale
        # extrapolation guard (weighted wrench metric; X spread in scaled units)
        dq = (Wq - Wbar) * self.dist_weight
        spread = jnp.sqrt(jnp.mean(jnp.sum(((Wk - Wbar) * self.dist_weight) ** 2, -1)))
        dist = _safe_norm(dq) / jnp.maximum(spread, 1e-300)
        xspread = jnp.sqrt(jnp.mean(jnp.sum(Xt * Xt, -1)))
        limit = self.clip * xspread

        def finish(dxh):  # the extrapolation clip of the scaled correction
            nrm = _safe_norm(dxh)
            clipped = nrm > limit
            scale = jnp.where(clipped, limit / jnp.where(clipped, nrm, 1.0), 1.0)
            return Xbar + dxh * scale * sx, clipped

        if self.coords == "physical":
            Xq, clipped = finish(Kinvh @ ((Wq - Wfbar) * sx))
            unsolved = jnp.zeros((), bool)
        else:  # X' = X̄ + K⁻¹(Γ(X')W' − mean ΓW) on the homotopy path from X̄, inside the clip ball
            sol = conjugate_solve(Kinvh, Wq, Wfbar, Xbar, sx, limit, self.conj_steps)
            Xq, clipped, unsolved = Xbar + sol.u * sx, sol.clipped, sol.unsolved
        if self.stiffness_from == "deformation":  # the tangent at X': the k samples nearest to it in X
            Kh = self._fit(self._nearest(jnp.asarray(self.X), jax.lax.stop_gradient(Xq), 1.0 / sx)[0])[0]
        K = Kh / (sx[:, None] * sx[None, :])
        extrap = (dist > self.guard) | clipped | unsolved
        return LocalFit(K, Xq, Xbar, Wbar, dist, extrap, clipped, n_un, idx, unsolved)

    def local_fit_info(self, W: jnp.ndarray) -> LocalFit:
        """Local fit at wrench queries ``W`` (…, 6) (N, N·m; C axes about C's origin).

        Returns :class:`LocalFit` (K, X, Xbar, Wbar, distance, flags, neighbour index),
        batched over the leading axes. Pure, jit-/vmap-/grad-able.
        """
        W = jnp.asarray(W)
        if W.shape[-1] != 6:
            raise ValueError(f"wrench queries must have shape (..., 6), got {W.shape}")
        return _local_fit_info(self, W)

    def local_fit(self, W: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        """``(K (…, 6, 6), X (…, 6))``: local SPD stiffness (SI) and deformation (m, rad) at ``W`` (…, 6)."""
        info = self.local_fit_info(W)
        return info.K, info.X

    def predict(self, W: jnp.ndarray) -> jnp.ndarray:
        """Deformation X (…, 6) (m, rad) at wrenches W (…, 6) (N, N·m)."""
        return self.local_fit_info(W).X


_QUERY_BLOCK = 64


class ConjugateSolve(NamedTuple):
    """Result of :func:`conjugate_solve` (scaled coordinates, ``X' = X̄ + sx·u``)."""

    u: jnp.ndarray  # (6,) the scaled correction, |u| ≤ limit
    clipped: jnp.ndarray  # bool: the path leaves the ball |u| ≤ limit; u is its exit point
    unsolved: jnp.ndarray  # bool: no converged root/exit point on the path (folded or not settled)


def _jl_coeffs(t2: jnp.ndarray) -> jnp.ndarray:
    """``(a, b, a′/φ, b′/φ)`` of φ² = ``t2`` (…,) stacked last, for ``J_l(θ)ᵀ = I − a[θ]× + b[θ]×²``:
    ``a = (1 − cos φ)/φ²``, ``b = (φ − sin φ)/φ³`` (their Taylor series below φ = 0.1)."""
    small = t2 < 1e-2
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    s_, c_ = jnp.sin(t), jnp.cos(t)
    big = jnp.stack([(1.0 - c_) / t2s, (t - s_) / (t2s * t), (t * s_ - 2.0 * (1.0 - c_)) / (t2s * t2s),
                     ((1.0 - c_) * t - 3.0 * (t - s_)) / (t2s * t2s * t)], -1)
    x = t2[..., None]
    ser = jnp.stack([0.5 - t2 / 24.0 + t2 * t2 / 720.0 - t2 ** 3 / 40320.0,
                     1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0 - t2 ** 3 / 362880.0,
                     -1.0 / 12.0 + t2 / 180.0 - t2 * t2 / 6720.0 + t2 ** 3 / 453600.0,
                     -1.0 / 60.0 + t2 / 1260.0 - t2 * t2 / 60480.0 + t2 ** 3 / 4989600.0], -1)
    return jnp.where(small[..., None] + 0.0 * x > 0, ser, big) / (1.0 + 0.0 * x)


def _dot(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    # Σ a_i b_i over the last axis as a sum of products (no reduce kernel)
    out = a[..., 0] * b[..., 0]
    for i in range(1, a.shape[-1]):
        out = out + a[..., i] * b[..., i]
    return out


def _moment_rows(X: jnp.ndarray, Wq: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The rows of ``Γ(X)W′`` that depend on X (:func:`cupjax.core.spatial.deformation_conjugate_map`),
    ``m = J_l(θ)ᵀ(τ − p × f)`` (3,), and their Jacobian ``∂m/∂X`` (3, 6), in closed form:
    ``∂m/∂p = J_lᵀ[f]×``; with ``v = τ + f × p``, ``w = θ × v``,
    ``∂m/∂θ = a[v]× − b([w]× + [θ]×[v]×) + (b′/φ · θ×w − a′/φ · w) θᵀ``."""
    p, th, f = X[:3], X[3:], Wq[:3]
    v = Wq[3:] + cross(f, p)
    a, b, ap, bp = (c for c in jnp.moveaxis(_jl_coeffs(_dot(th, th)), -1, 0))
    w = cross(th, v)
    tw = cross(th, w)
    m = v - a * w + b * tw
    T, F, V = hat(th), hat(f), hat(v)
    TF = mm(T, F)
    dp = F - a * TF + b * mm(T, TF)
    dth = a * V - b * (hat(w) + mm(T, V)) + (bp * tw - ap * w)[:, None] * th[None, :]
    return m, jnp.concatenate([dp, dth], -1)


def conjugate_solve(Kinvh, Wq, Wfbar, Xbar, sx, limit, steps: int = 7) -> ConjugateSolve:
    """The scaled correction ``u`` (6,) of the conjugate-coordinate prediction ``X' = X̄ + sx·u``
    (``docs/cup_model.md`` §The conjugate solve): the end of the Newton-homotopy path from X̄.

    ``G(u) = u − K̂⁻¹ (Γ(X̄ + sx·u) W′ − mean ΓW)·sx``; the path is ``G(u) = λ G(0)``, λ from 1
    (``u = 0``) to 0 (a root), inside the trust ball ``|u| ≤ limit``.  ``u`` is the path's
    root, or (``clipped``) the point where it leaves the ball (for an affine G the path is the
    segment from 0 to the root, so this is the radial clip of the root).  Where the path
    folds (``det ∂G/∂u`` at the end has another sign than at X̄) or the steps have not
    settled, ``unsolved`` is set and ``u`` is the last iterate, clipped to the ball.

    ``steps`` Newton steps from ``u = 0``, the first aimed at λ = ½, the others at λ = 0; a
    step that would leave the ball is replaced by the projection onto the sphere (first) or a
    bordered Newton step on ``G(u) − λG(0) = 0``, ``|u|² = limit²`` (λ free).  The Jacobian
    ``J = I − C D`` (only the moment rows of ``Γ(X)W′`` depend on X: ``C = K̂⁻¹[:, 3:]``, D
    their 3 × 6 scaled Jacobian, :func:`_moment_rows`) is solved by Woodbury,
    ``J⁻¹r = r + C(I₃ − DC)⁻¹Dr`` (the 3 × 3 inverse by its adjugate).  All steps but the last
    run without gradient; the last one, from the stopped iterate with the live G, carries the
    implicit derivative (of the root, or of the exit point: the bordered system), forward and
    reverse.  ``Kinvh`` (6, 6) the scaled compliance, ``Wq`` (6,) the query (N, N·m),
    ``Wfbar`` (6,) the neighbours' mean ΓW, ``Xbar`` (6,) their mean X (m, rad), ``sx`` (6,)
    the X scales, ``limit`` the ball's radius (scaled units)."""
    if steps < 1:
        raise ValueError(f"conj_steps must be at least 1 (Newton steps), got {steps}")
    sg = jax.lax.stop_gradient
    dt = Xbar.dtype

    def make(Kinvh, Wq, Wfbar, Xbar, sx, limit):
        # G(u) = u − c0 − C ((m(X̄ + sx u) − M̄) sx₃), and the moment rows' scaled Jacobian D
        C = Kinvh[:, 3:]
        c0 = mv(Kinvh[:, :3], (Wq[:3] - Wfbar[:3]) * sx[:3])

        def lin(u):  # G(u) and D at u
            m, dm = _moment_rows(Xbar + sx * u, Wq)
            return u - c0 - mv(C, (m - Wfbar[3:]) * sx[3:]), sx[3:, None] * dm * sx[None, :]

        return C, lin, limit

    C, lin, L = make(*(sg(a) for a in (Kinvh, Wq, Wfbar, Xbar, sx, limit)))
    _, lin_live, L_live = make(Kinvh, Wq, Wfbar, Xbar, sx, limit)

    def step(u, g0, lam, Gu, D, L):
        # one step aimed at G = lam·g0: the new u, whether it left the ball, det J = det(I₃ − DC)
        M = jnp.eye(3, dtype=dt) - mm(D, C)
        r0, r1, r2 = M[0], M[1], M[2]
        a0, a1_, a2 = cross(r1, r2), cross(r2, r0), cross(r0, r1)  # adj(M)'s columns
        det = _dot(r0, a0)
        rdet = 1.0 / det

        def solve(r):  # J⁻¹ r
            z = mv(D, r)
            return r + mv(C, (a0 * z[0] + a1_ * z[1] + a2 * z[2]) * rdet)

        a1, b1 = solve(Gu), solve(g0)
        base = u - a1  # every candidate is u − J⁻¹(G(u) − μ g0): ui with μ = lam, the bordered step with
        ui = base + lam * b1  # μ from |u|² + 2uᵀ(μ b1 − a1) = L² (the linearised sphere; λ drops out)
        nu2, ni2, ub1 = _dot(u, u), _dot(ui, ui), _dot(u, b1)
        mu = (L * L - nu2 + 2.0 * _dot(u, a1)) / jnp.where(ub1 != 0, 2.0 * ub1, 1.0)
        on_sphere = nu2 > (L * (1 - 1e-3)) ** 2
        ubd = jnp.where(on_sphere, base + mu * b1, ui * (L / jnp.sqrt(jnp.where(ni2 > 0, ni2, 1.0))))
        out = ni2 > L * L
        return jnp.where(out, ubd, ui), out, det

    z = jnp.zeros(6, dt)
    g0, D = lin(z)
    lams = [0.5] + [0.0] * (steps - 1) if steps > 1 else [0.0]  # the targets λ
    u, Gu, d0 = z, g0, None
    for lam in lams[:-1]:
        u, _, det = step(u, g0, lam, Gu, D, L)
        d0 = det if d0 is None else d0
        Gu, D = lin(u)
    # the last step from the stopped iterate with the live G (its derivative is the implicit one)
    un, out, det = step(u, lin_live(z)[0], lams[-1], lin_live(u)[0], D, L_live)
    d0 = det if d0 is None else d0
    d = sg(un) - u
    tol = jnp.maximum(1e-7, 50 * jnp.finfo(dt).eps) * (1.0 + L)
    ok = jnp.all(jnp.isfinite(d)) & (jnp.sign(det) == jnp.sign(d0)) & (jnp.max(jnp.abs(d)) <= tol)
    n2 = _dot(sg(un), sg(un))
    shrink = jnp.where(n2 > L * L, L / jnp.sqrt(jnp.where(n2 > 0, n2, 1.0)), 1.0)
    un = jnp.where(ok, un, jnp.where(jnp.all(jnp.isfinite(un)), sg(un) * shrink, z))
    return ConjugateSolve(un, out, ~ok)


@jax.jit
def _local_fit_info(model: LocalLinearCup, W: jnp.ndarray) -> LocalFit:
    # jitted so that eager calls are fast too (inlined when called under an outer jit)
    batch = W.shape[:-1]
    flat = W.reshape((-1, 6))
    nq = flat.shape[0]
    if nq > _QUERY_BLOCK:  # bound the (queries × N) distance temporaries
        pad = (-nq) % _QUERY_BLOCK
        blocks = jnp.pad(flat, ((0, pad), (0, 0)), mode="edge").reshape(-1, _QUERY_BLOCK, 6)
        out = jax.lax.map(model._block, blocks)
        out = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:])[:nq], out)
    else:
        out = model._block(flat)
    return jax.tree.map(lambda a: a.reshape(batch + a.shape[1:]), out)


@partial(jax.tree_util.register_dataclass, data_fields=["A", "b"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class GlobalLinearCup:
    """Baseline: one global least-squares map ``X ≈ A W + b`` (A (6, 6): m/N …; b (6,): m, rad)."""

    A: jnp.ndarray
    b: jnp.ndarray

    @classmethod
    def fit(cls, ds: CupDataset) -> GlobalLinearCup:
        X, W = np.asarray(ds.X), np.asarray(ds.W)
        if ds.n < 7:
            raise ValueError(f"the global linear fit needs at least 7 samples, got N = {ds.n}")
        Aug = np.c_[W, np.ones(len(W))]
        sol, *_ = np.linalg.lstsq(Aug, X, rcond=None)
        return cls(A=jnp.asarray(sol[:6].T), b=jnp.asarray(sol[6]))

    def predict(self, W: jnp.ndarray) -> jnp.ndarray:
        """Deformation X (…, 6) (m, rad) at wrenches W (…, 6) (N, N·m)."""
        return jnp.asarray(W) @ self.A.T + self.b
