"""How accurately a local cup model predicts the deformation, measured on its own data.

The height observer (:mod:`cupjax.core.observer`) reads the contact point off the cup model's
deformation ``X'(W)``; how far that reading can be trusted is a property of the model and its
data, not a tuning choice.  :func:`heldout_errors` measures it the way a robot can: fit the same
model (same ``k``, same wrench coordinates) on part of the collection, predict the rest, and
take per axis the RMS of the deformation error ``e = X'(W) − X`` and of the same error in the
model's own force units, ``K(W) e`` — the *force error*, which is about uniform over the
working range where the deformation error is not (on the fitted plant's collection
``X'(W)`` is 5–20× less certain where the cup is soft, on its plateau).  The observer's
per-step noise is then ``K⁻¹ diag(σ_w²) K⁻ᵀ`` at the step's own stiffness (docs/estimation_control.md §7).

Pure functions of arrays (numpy in, numpy out; the prediction is one jitted ``vmap``).
"""

from __future__ import annotations

import hashlib

import jax
import jax.numpy as jnp
import numpy as np

from cupjax.core.cup import CupDataset, LocalLinearCup

__all__ = ["HOLDOUT", "SPLIT_SEED", "heldout_errors", "model_errors", "force_error_prior"]

#: share of the collection held out (–) and the seed of the split (a permutation)
HOLDOUT = 0.1
SPLIT_SEED = 0

_CACHE: dict = {}


@jax.jit
def _predict(model, W):
    """(K, X') of ``model`` at each wrench of W (N, 6); the model an argument, not a constant, so
    one compiled program serves every collection of the same shape (and the persistent cache)."""
    return jax.vmap(model.local_fit)(W)


def heldout_errors(X, W, holdout: float = HOLDOUT, seed: int = SPLIT_SEED, **fit_kw) -> dict:
    """Held-out accuracy of a :class:`~cupjax.core.cup.LocalLinearCup` (:meth:`~LocalLinearCup.fit`
    with ``fit_kw``: ``k``, ``coords``, …) fitted on all but a share ``holdout`` of the pairs
    ``(X (N, 6) m, rad; W (N, 6) N, N·m)`` (a permutation with ``seed``) and queried at the rest:
    ``{"deformation": (6,) RMS of X'(W) − X (m, rad), "force": (6,) RMS of K(W)(X'(W) − X)
    (N, N·m), "n": queries}``.  ValueError for fewer than 10 pairs held out or ``k`` too large
    for the training part."""
    X = np.asarray(X, float).reshape(-1, 6)
    W = np.asarray(W, float).reshape(-1, 6)
    if X.shape != W.shape:
        raise ValueError(f"heldout_errors: X and W must have the same shape, got {X.shape} and {W.shape}")
    if not 0.0 < float(holdout) < 1.0:
        raise ValueError(f"heldout_errors: holdout must lie in (0, 1), got {holdout}")
    k = int(fit_kw.get("k", 20))
    idx = np.random.default_rng(int(seed)).permutation(len(X))
    n_te = int(round(float(holdout) * len(X)))
    te, tr = idx[:n_te], idx[n_te:]
    if n_te < 10 or len(tr) <= k:
        raise ValueError(f"heldout_errors: {len(X)} pairs are too few for a {holdout:g} hold-out with k = {k}")
    model = LocalLinearCup.fit(CupDataset(X[tr], W[tr], {}), **fit_kw)
    K, Xp = _predict(model, jnp.asarray(W[te]))
    e = np.asarray(Xp) - X[te]
    fe = np.einsum("nij,nj->ni", np.asarray(K), e)
    return {"deformation": np.sqrt(np.mean(e**2, axis=0)), "force": np.sqrt(np.mean(fe**2, axis=0)), "n": int(n_te)}


def model_errors(model: LocalLinearCup, holdout: float = HOLDOUT, seed: int = SPLIT_SEED) -> dict:
    """:func:`heldout_errors` of a fitted model's own data with its own settings (k, wrench
    coordinates, stiffness source, unexcited handling, guards).  Computed once per data and settings in a process
    (cached by a digest of the arrays)."""
    kw = dict(k=int(model.k), unexcited=model.unexcited, fixed_axes=tuple(model.fixed_axes),
              excite_tol=float(model.excite_tol), eig_floor=float(model.eig_floor), guard=float(model.guard),
              clip=float(model.clip), knn=model.knn, coords=model.coords, stiffness_from=model.stiffness_from)
    X, W = np.asarray(model.X, float), np.asarray(model.W, float)
    h = hashlib.sha256(np.ascontiguousarray(X).tobytes() + np.ascontiguousarray(W).tobytes())
    key = (h.hexdigest(), float(holdout), int(seed), tuple(sorted(kw.items())))
    if key not in _CACHE:
        _CACHE[key] = heldout_errors(X, W, holdout, seed, **kw)
    return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in _CACHE[key].items()}


def force_error_prior(cup, value="measured", observing: bool = True) -> jnp.ndarray:
    """The observer's cup force error σ_w (N, N·m; (6,) C axes, or (0,) for none) from ``value``:
    "measured" — :func:`model_errors` ``["force"]`` of ``cup`` when it is a
    :class:`~cupjax.core.cup.LocalLinearCup` and ``observing``, else none —, None (none) or six
    positive numbers.  ValueError naming the value otherwise."""
    if isinstance(value, str):
        if value != "measured":
            raise ValueError(f"cup_force_error must be 'measured', None or six std devs (N, N·m), got {value!r}")
        value = model_errors(cup)["force"] if observing and isinstance(cup, LocalLinearCup) else None
    v = jnp.zeros(0) if value is None else jnp.asarray(value, float).reshape(-1)
    if v.shape not in ((0,), (6,)) or not bool(jnp.all(v > 0)):
        raise ValueError(f"cup_force_error must be 'measured', None or six positive std devs of the cup model's "
                         f"force error (N, N, N, N·m, N·m, N·m; C axes); got {value}")
    return v
