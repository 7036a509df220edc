"""Identify the controller's seal model from its own self-supervised collection.

The controller is never handed the plant's seal: it respects the one it identified from
what a robot learns while collecting its cup dataset (``cupjax.sim.collect``):

* the **kept** pairs ``(X, W)``: the seal held at every one of them;
* the **slipped** attempts ``(slipped_X, slipped_W)``: the deformation and the sensed
  wrench last read before the seal loss was detected (a wrench the seal held just before
  it broke: on or just inside the boundary, never far outside it).

Both are carried to the constrained wrench ``λ_c = T_c(X) W`` (the cup on the object, at
C' in C' axes, :func:`cupjax.core.system.cup_wrench_map`), and a seal polytope of a family
(:class:`~cupjax.core.seal.BoxSeal`, :class:`~cupjax.core.seal.RingSeal`) is fitted by **maximum
likelihood** under a probit boundary model: a sample at signed margin ``m(θ, λ)``
(:func:`cupjax.core.seal.margin`, N) holds with probability ``Φ(m/σ)`` and slips with
``Φ(−m/σ)``, σ (N) the spread of the boundary (sensor noise, the record's few ms of
travel before the break, model mismatch)::

    −log L(θ, σ) = −Σ_kept log Φ(m(θ, λ_i)/σ) − Σ_slipped log Φ(−m(θ, λ_j)/σ)

θ and σ are fitted together (Powell's method on log parameters, from the smallest member of
the family that holds every kept wrench), σ floored at ``sigma_floor``.  A face no slip
bounds stays at the kept wrenches' extreme (box: every bound clipped to the kept range;
ring: κ without bending slips).  Then the faces the slips locate (the nearest face of some
slipped record) are **shrunk** by ``MARGIN_SE`` = 2 standard errors of their position (N;
from ``N_BOOT`` bootstrap refits, :func:`shrink`): the controller's face then lies inside
the true one with about 98 % confidence (one-sided, normal); the other faces sit at a wrench
the seal held.  (σ̂ says how blurred the boundary is, the family's misfit included; the
standard error how well the data locate it: the shrink is about the latter.)  The
controller's QP keeps its own ``ControlWeights.seal_margin`` from that
shrunk polytope for the error of its predicted wrench.  The derivation and the measured
fits are in ``docs/seal.md``.

Nothing here reads a plant value: the inputs are arrays a robot recorded, the lip radius
of the cup's catalogue (:data:`CUP_RADIUS`) and the stated constants below.

:func:`tightest_ring` is the other direction, used to choose the *plant's* seal: the
smallest ring containing a set of wrenches (the paper's real calibration samples).

Pure functions on arrays (numpy in, seal dataclasses out); the likelihood is jitted JAX.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import minimize

from cupjax.core import seal as _seal
from cupjax.core.seal import BoxSeal, RingSeal
from cupjax.core.system import cup_wrench_map

__all__ = [
    "CUP_RADIUS",
    "MARGIN_SE",
    "N_BOOT",
    "face_offsets",
    "SIGMA_FLOOR",
    "IdentifiedSeal",
    "contact_wrenches",
    "fit_box",
    "fit_ring",
    "identify",
    "neg_log_likelihood",
    "seal_samples",
    "shrink",
    "tightest_ring",
]

#: lip radius r (m) of the paper's 0.98-inch (25 mm) bellows cup: catalogue geometry, as the
#: controller knows it (not a plant value: the plant's seal takes the same catalogue number)
CUP_RADIUS = 0.01245
#: σ is floored at the wrist sensor's single-reading noise in the margin metric (N): 0.04 N on
#: the forces, 1.4–2·10⁻³ N·m on the bending torques = 0.11–0.16 N at ℓ = r (docs/plant.md §6)
SIGMA_FLOOR = 0.1
#: each face the slips locate is shrunk by MARGIN_SE bootstrap standard errors of its position
MARGIN_SE = 2.0
#: bootstrap resamples (kept and slipped resampled apart) for those standard errors, and their seed
N_BOOT = 20
BOOT_SEED = 0
#: names the identification procedure; change it when :func:`identify` changes, so that stored
#: identifications (:mod:`cupjax.io.seals`) made by an older procedure are not reused
PROCEDURE = "probit-ml, bootstrap-se shrink of the faces the slips locate, v1"


@dataclass(frozen=True)
class IdentifiedSeal:
    """The result of :func:`identify`.

    seal: the controller's seal (the fit shrunk by ``delta``); fit: the maximum-likelihood
    polytope; sigma (N): the fitted boundary spread; delta (N, one per face of
    :func:`cupjax.core.seal.constraints`): the shrink, ``MARGIN_SE`` bootstrap standard errors of
    the face's position on the faces the slips locate, 0 on the others; report: counts (kept,
    slipped, kept outside the fit / the shrunk seal, slipped inside them), the shrunk faces,
    the standard errors and the negative log-likelihood.
    """

    seal: BoxSeal | RingSeal
    fit: BoxSeal | RingSeal
    sigma: float
    delta: tuple
    report: dict = field(default_factory=dict)


def contact_wrenches(X, W) -> np.ndarray:
    """``λ_c = T_c(X) W`` (N, 6): the cup's wrench on the object at C' in C' axes (N, N·m)
    from deformations ``X`` (N, 6; m, rad) and cup-tip wrenches ``W`` (N, 6; N, N·m, C axes)."""
    X = jnp.asarray(np.asarray(X, float).reshape(-1, 6))
    W = jnp.asarray(np.asarray(W, float).reshape(-1, 6))
    if X.shape[0] == 0:
        return np.zeros((0, 6))
    return np.asarray(jnp.einsum("nij,nj->ni", jax.vmap(cup_wrench_map)(X), W))


def seal_samples(dataset) -> tuple[np.ndarray, np.ndarray]:
    """``(λ_kept, λ_slipped)`` of a :class:`~cupjax.core.cup.CupDataset` that records its slips.

    Raises ``ValueError`` for a dataset without a slip record (collected before slips were
    stored): re-collect it with ``cupjax collect``."""
    if not getattr(dataset, "slips_recorded", False):
        raise ValueError(f"{dataset!r} records no slipped samples (collected before slips were stored, or not a "
                         "self-supervised collection): re-collect it with `cupjax collect` to identify a seal")
    return contact_wrenches(dataset.X, dataset.W), contact_wrenches(dataset.slipped_X, dataset.slipped_W)


def _log_ndtr(x):
    return jax.scipy.special.log_ndtr(x)


@jax.jit
def _nll(seal, lam_kept, lam_slip, sigma):
    mk = _seal.margin(seal, lam_kept)
    ms = _seal.margin(seal, lam_slip)
    return -(jnp.sum(_log_ndtr(mk / sigma)) + jnp.sum(_log_ndtr(-ms / sigma)))


def neg_log_likelihood(seal, lam_kept, lam_slip, sigma) -> float:
    """The probit negative log-likelihood of the module docstring (–); λ (…, 6) in N, N·m; σ in N."""
    lk = jnp.asarray(np.asarray(lam_kept, float).reshape(-1, 6))
    ls = jnp.asarray(np.asarray(lam_slip, float).reshape(-1, 6))
    return float(_nll(seal, lk, ls, jnp.asarray(float(sigma))))


def _minimize(fun, x0, maxiter):
    best = None
    x = np.asarray(x0, float)
    for _ in range(3):  # restarts: Powell's derivative-free line searches on a piecewise-smooth objective
        res = minimize(fun, x, method="Powell", options=dict(maxiter=maxiter, xtol=1e-6, ftol=1e-10))
        if best is None or res.fun < best.fun - 1e-9:
            best = res
            x = res.x
        else:
            break
    return best


def _ring_start(lam_kept, radius) -> tuple[float, float, float]:
    """The smallest ring holding every kept wrench at V = 2 × the largest kept pull (or 1 N)."""
    fz = lam_kept[:, 2]
    V = max(2.0 * float(np.max(-fz, initial=0.0)), 1.0)
    u = math.sqrt(3.0) * np.maximum.reduce([np.abs(lam_kept[:, 0]), np.abs(lam_kept[:, 1]),
                                            np.abs(lam_kept[:, 5]) / radius])
    mu = max(float(np.max(u / (V + fz))), 1e-3)
    kap = max(math.sqrt(2.0) * float(np.max(np.abs(lam_kept[:, 3:5]))) / (math.pi * radius), 1e-3)
    return mu, V, kap


def fit_ring(lam_kept, lam_slip, radius: float = CUP_RADIUS, sigma_floor: float = SIGMA_FLOOR,
             maxiter: int = 4000) -> tuple[RingSeal, float, float]:
    """Maximum-likelihood :class:`RingSeal` ``(seal, σ̂ (N), −log L)`` with the lip radius fixed
    (m; ``length_scale = radius``); λ (…, 6) in N, N·m.  Fitted: μ, V (N), κ (N), σ (N).  When
    no slipped wrench is nearest to a bending face, κ is capped at the kept wrenches' largest
    bending torque (``πrκ = √2 max|τ_x,y|``): the data bound it no further."""
    lk = jnp.asarray(np.asarray(lam_kept, float).reshape(-1, 6))
    ls = jnp.asarray(np.asarray(lam_slip, float).reshape(-1, 6))
    r = float(radius)
    mu0, V0, k0 = _ring_start(np.asarray(lk), r)

    def make(z, xp=np):
        e = xp.exp if xp is jnp else (lambda v: float(np.exp(v)))
        return RingSeal(mu=e(z[0]), vacuum_force=e(z[1]), radius=r, kappa=e(z[2]), length_scale=r)

    def sig(z, xp=np):
        return sigma_floor + xp.exp(z[3])

    f = jax.jit(lambda z: _nll(make(z, jnp), lk, ls, sig(z, jnp)))

    def fun(z):
        v = float(f(jnp.asarray(z)))
        return v if np.isfinite(v) else 1e300

    res = _minimize(fun, [math.log(mu0), math.log(V0), math.log(k0), math.log(sigma_floor)], maxiter)
    z = np.asarray(res.x, float)
    # bending faces that no slip is nearest to are unbounded by the data (the likelihood only
    # grows with κ): they stay at the kept wrenches' largest bending torque
    if len(ls) == 0 or not np.any(np.isin(np.argmin(np.asarray(_seal.face_margins(make(z, jnp), ls)), -1), (6, 7, 8, 9))):
        z[2] = min(z[2], math.log(k0))
    return make([float(x) for x in z]), float(sig(z)), float(fun(z))


def fit_box(lam_kept, lam_slip, length_scale: float = CUP_RADIUS, sigma_floor: float = SIGMA_FLOOR,
            maxiter: int = 20000) -> tuple[BoxSeal, float, float]:
    """Maximum-likelihood :class:`BoxSeal` ``(seal, σ̂ (N), −log L)``: per-axis bounds
    ``lb < 0 < ub`` (N, N·m) and σ (N), from the range of the kept wrenches, then each bound
    clipped to that range (no face where no wrench was held); λ (…, 6) in N, N·m."""
    lk_np = np.asarray(lam_kept, float).reshape(-1, 6)
    lk = jnp.asarray(lk_np)
    ls = jnp.asarray(np.asarray(lam_slip, float).reshape(-1, 6))
    ell = float(length_scale)
    s = np.r_[1.0, 1.0, 1.0, ell, ell, ell]
    # bounds in the scaled space (N), as logs of their distance from 0 (keeps lb < 0 < ub)
    hi = np.maximum(lk_np.max(0) / s, 1e-3)
    lo = np.maximum(-lk_np.min(0) / s, 1e-3)

    def make(z, xp=np):
        return BoxSeal(lb=-xp.exp(z[6:12]) * s, ub=xp.exp(z[:6]) * s, length_scale=ell)

    f = jax.jit(lambda z: _nll(make(z, jnp), lk, ls, sigma_floor + jnp.exp(z[12])))

    def fun(z):
        v = float(f(jnp.asarray(z)))
        return v if np.isfinite(v) else 1e300

    res = _minimize(fun, np.r_[np.log(hi), np.log(lo), math.log(sigma_floor)], maxiter)
    z = np.asarray(res.x, float)
    # no face beyond the kept wrenches: the data say nothing of the seal past them
    z[:12] = np.minimum(z[:12], np.r_[np.log(hi), np.log(lo)])
    box = make(z)
    box = BoxSeal(lb=jnp.asarray(box.lb), ub=jnp.asarray(box.ub), length_scale=ell)
    return box, float(sigma_floor + np.exp(z[12])), float(f(jnp.asarray(z)))


def shrink(seal, delta, faces=None):
    """The seal with every face (or those of ``faces``, a boolean mask over the rows of
    :func:`cupjax.core.seal.constraints`) moved inward by ``delta`` (N, in the margin metric; a
    number or one per face) or more.

    Box: ``ub − δ·s``, ``lb + δ·s`` (s = 1 on forces, ℓ on torques). Ring (ℓ = r): the friction
    and torsion faces are at distance ``μ(V + f_z)/√(3 + μ²)`` (the same expression for both
    when ℓ = r), so ``V ← V − δ√(3 + μ²)/μ`` moves them by exactly δ and the pull face by
    ``δ√(3 + μ²)/μ > δ``; the bending faces are at distance ``πκ/√2 − |τ_x,y|/r``, so
    ``κ ← κ − √2 δ/π``.
    Raises ``ValueError`` when the shrink leaves no polytope (a bound would cross zero)."""
    n_faces = 12 if isinstance(seal, BoxSeal) else 11
    dv = np.broadcast_to(np.asarray(delta, float), (n_faces,)).copy()
    if np.any(dv < 0) or not np.all(np.isfinite(dv)):
        raise ValueError(f"shrink: delta must be finite and ≥ 0 N, got {delta}")
    if faces is not None:
        dv = dv * np.asarray(faces, bool).reshape(n_faces)
    d = float(dv.max())
    if isinstance(seal, BoxSeal):
        ell = float(seal.length_scale)
        s = np.r_[1.0, 1.0, 1.0, ell, ell, ell]
        ub = np.asarray(seal.ub, float) - dv[:6] * s
        lb = np.asarray(seal.lb, float) + dv[6:] * s
        if np.any(ub <= 0) or np.any(lb >= 0):
            raise ValueError(f"shrink: a margin of {d:.3g} N leaves no box around zero (ub {ub}, lb {lb})")
        return BoxSeal(lb=jnp.asarray(lb), ub=jnp.asarray(ub), length_scale=ell)
    if isinstance(seal, RingSeal):
        mu, V, kap = float(seal.mu), float(seal.vacuum_force), float(seal.kappa)
        if abs(float(seal.length_scale) - float(seal.radius)) > 1e-12:
            raise ValueError("shrink: a ring seal must have length_scale = radius")
        # V carries the friction, torsion and pull faces (rows 0–5, 10), κ the bending ones (6–9)
        V2 = V - max(float(dv[:6].max()) * math.sqrt(3.0 + mu * mu) / mu, float(dv[10]))
        k2 = kap - math.sqrt(2.0) * float(dv[6:10].max()) / math.pi
        if V2 <= 0 or k2 <= 0:
            raise ValueError(f"shrink: a margin of {d:.3g} N leaves no ring (V {V2:.3g} N, κ {k2:.3g} N)")
        return RingSeal(mu=mu, vacuum_force=V2, radius=float(seal.radius), kappa=k2, length_scale=float(seal.radius))
    raise TypeError(f"seal must be a BoxSeal or RingSeal, got {type(seal).__name__}")


def _counts(seal, lk, ls) -> dict:
    mk = np.asarray(_seal.margin(seal, jnp.asarray(lk))) if len(lk) else np.zeros(0)
    ms = np.asarray(_seal.margin(seal, jnp.asarray(ls))) if len(ls) else np.zeros(0)
    return dict(kept_outside=int(np.sum(mk < 0)), slipped_inside=int(np.sum(ms >= 0)))


def face_offsets(seal) -> np.ndarray:
    """Distance (N, margin metric) of each face of :func:`cupjax.core.seal.constraints` from zero wrench."""
    return np.asarray(_seal.constraints(seal)[1])


def identify(dataset, model: str = "ring", radius: float = CUP_RADIUS, sigma_floor: float = SIGMA_FLOOR,
             margin_se: float = MARGIN_SE, n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> IdentifiedSeal:
    """The controller's seal of family ``model`` ("ring" or "box") identified from a
    :class:`~cupjax.core.cup.CupDataset` with a slip record (module docstring): the maximum-
    likelihood polytope with each face the slips locate shrunk by ``margin_se`` standard errors
    of its position (``n_boot`` bootstrap refits, kept and slipped samples resampled apart,
    seed ``seed``).  radius (m): the cup's catalogue lip radius (also the torque length scale
    ℓ); sigma_floor (N); margin_se (–)."""
    if model not in ("ring", "box"):
        raise ValueError(f"seal model must be 'ring' or 'box', got {model!r}")
    lk, ls = seal_samples(dataset)
    if len(ls) == 0:
        raise ValueError(f"{dataset!r} recorded no slipped attempt: with nothing on the far side of the boundary "
                         "its seal cannot be identified (collect with larger deformations)")
    fitter = fit_ring if model == "ring" else fit_box
    fit, sigma, nll = fitter(lk, ls, radius, sigma_floor)
    rng = np.random.default_rng(int(seed))
    boots = [face_offsets(fitter(lk[rng.integers(0, len(lk), len(lk))], ls[rng.integers(0, len(ls), len(ls))],
                                 radius, sigma_floor)[0]) for _ in range(int(n_boot))]
    se = np.std(np.array(boots), axis=0, ddof=1) if int(n_boot) > 1 else np.zeros_like(face_offsets(fit))
    # the faces the slips locate (nearest face of some slipped record) carry the boundary's
    # uncertainty and are shrunk; a face no slip is near sits at the kept wrenches' extreme
    # (a wrench the seal held) and stays
    near = np.argmin(np.asarray(_seal.face_margins(fit, jnp.asarray(ls))), -1)
    faces = np.zeros(12 if model == "box" else 11, bool)
    faces[near] = True
    delta = float(margin_se) * se * faces
    sealed = shrink(fit, delta)
    rep = dict(model=model, kept=len(lk), slipped=len(ls), neg_log_likelihood=nll,
               shrunk_faces=[int(i) for i in np.nonzero(faces)[0]], face_se_N=se.round(5).tolist(),
               fit=_counts(fit, lk, ls), shrunk=_counts(sealed, lk, ls))
    return IdentifiedSeal(seal=sealed, fit=fit, sigma=float(sigma), delta=tuple(float(x) for x in delta),
                          report=rep)


def tightest_ring(lam, radius: float = CUP_RADIUS, vacuum_force: float | None = None,
                  v_max_factor: float = 4.0, n_grid: int = 2000) -> tuple[RingSeal, dict]:
    """The smallest :class:`RingSeal` (lip radius fixed, m) containing every wrench ``lam``
    (…, 6; N, N·m, λ_c convention) — used to choose a plant's seal from real samples.

    For a given V (N): ``μ = max_i √3 max(|f_x|, |f_y|, |τ_z|/r)_i / (V + f_z,i)`` and
    ``κ = √2 max_i |τ_x,y|_i / (π r)`` (each face through its farthest sample); this needs
    ``V`` above the largest pull ``max(−f_z)``.  ``vacuum_force=None`` chooses V on a grid
    from that pull to ``v_max_factor`` times it, minimising the friction cross-section over
    the samples' normal-force range, ``μ(V + f̄_z)`` with f̄_z the middle of that range.
    Returns ``(seal, info)``; info: the largest pull (N), the samples a given V cannot
    contain (pull ≥ V), and the minimum margin (N) of the samples (0 up to rounding)."""
    lam = np.asarray(lam, float).reshape(-1, 6)
    r = float(radius)
    fz = lam[:, 2]
    u = math.sqrt(3.0) * np.maximum.reduce([np.abs(lam[:, 0]), np.abs(lam[:, 1]), np.abs(lam[:, 5]) / r])
    pull = float(np.max(-fz))
    kap = math.sqrt(2.0) * float(np.max(np.abs(lam[:, 3:5]))) / (math.pi * r)
    info: dict = dict(max_pull_N=pull, n=len(lam))
    if vacuum_force is not None:
        V = float(vacuum_force)
        bad = fz <= -V
        info["cannot_contain"] = int(np.sum(bad))
        ok = ~bad
        mu = float(np.max(u[ok] / (V + fz[ok]))) if np.any(ok) else float("nan")
        info["note"] = (f"with V = {V:.3g} N, {int(np.sum(bad))} sample(s) pull ≥ V and lie outside every ring of that V; μ holds "
                        "the others" if np.any(bad) else "all samples contained")
    else:
        Vs = pull * (1.0 + np.geomspace(1e-3, v_max_factor - 1.0, n_grid))
        fmid = 0.5 * (float(fz.min()) + float(fz.max()))
        mus = np.array([np.max(u / (V + fz)) for V in Vs])
        j = int(np.argmin(mus * (Vs + fmid)))
        V, mu = float(Vs[j]), float(mus[j])
        info["cannot_contain"] = 0
    seal = RingSeal(mu=mu, vacuum_force=V, radius=r, kappa=kap, length_scale=r)
    m = np.asarray(_seal.margin(seal, jnp.asarray(lam)))
    info["min_margin_N"] = float(m.min())
    info["outside"] = int(np.sum(m < -1e-9))
    return seal, info
