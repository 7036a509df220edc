"""The plant's cup fitted to the paper's real cup: one convex strain energy, fitted with optax.

**Never read by the controller** (the plant's ground truth, like ``cup_truth``).

The law is a massless element between the undeformed cup frame C and the contact frame
C' with deformation ``X = (p, θ)`` (m, rad), as ``cup_truth``; wrenches follow from one
strain energy by ``jax.grad`` through the same frame maps (``cupjax.sim.cup_law``).
The energy (J), in the scaled coordinates ``u = X / σ_X``, ``y = √e ⊙ u`` and
``v = √(e/ē) ⊙ (X − X̄)/σ_X``, with ``e_i = σ_X,i σ_W,i`` (J) the natural energy scale of
axis i and ``ē = mean(e)`` (σ, X̄: the training data's spread and mean; ``docs/plant.md``
§3b says why)::

    E_s(X) = V p_z + s · Ē(X),     Ē(X) = f(X) − f(0) − ∇f(0)·X       (pinned: no elastic wrench at X = 0)

    f(X) = ½ |Lᵀy|² + ½ ε |y|²                                       PSD quadratic (Cholesky factor L, floor ε)
         + Σ_j k_j w² softplus((c_j − p_z)/w)                         axial: a monotone force curve in compression
         + ē/H Σ_m softplus(ω_m) z2_m                                  input-convex network:
             z1 = softplus(W1ᵀv + b1),  z2 = softplus(softplus(W2)ᵀ z1 / H + A2ᵀv + b2)
         + ¼ Σ_i γ_i e_i (u_i / 3)⁴                                    quartic growth outside the data

with ``k_j, γ_i = softplus(raw) ≥ 0``.  Every term is convex in X, so E has one minimum
(the rest pose), a Hessian ≥ ε·diag(σ_W/σ_X) everywhere, and grows at least
quadratically (quartically along each axis) outside the data: no spurious wells by
construction.  ``V p_z`` is the suction (V = 12 N, the paper's cup): at X = 0 the cup
pulls the object with ``W = (0, 0, V, 0, 0, 0)``; the rest deformation is where
``∂E/∂X = 0``.  ``s`` is the stiffness scale (scenario error).

Seal broken: the lip can only push, ``E_u = s · Ē(0, 0, −c(δ), 0, 0, 0)`` with ``δ`` the
undeformed tip's depth below the object face (as ``cup_truth``) and ``c`` a smooth max.

A compliant pad in series (``pad_compliance`` > 0: axial m/N, bending rad/(N·m) about
x and y) is an inner minimisation ``E(X) = min_s E_cup(X − B s) + ½ sᵀ C⁻¹ s`` solved
by ``pad_iters`` Newton steps with a line search (the gradient is the envelope's, exact at
convergence).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cupjax.core import spatial

__all__ = [
    "NO_SPREAD",
    "PAD_ITERS",
    "VACUUM_FORCE",
    "FitResult",
    "FittedCupParams",
    "default_path",
    "elastic_energy",
    "energy",
    "evaluate",
    "fit",
    "holdout_split",
    "init_params",
    "knn_forward",
    "load",
    "normalised_hessian",
    "predict_tip_wrench",
    "rest_deformation",
    "save",
    "scaled_coordinates",
    "sealed_energy",
    "unsealed_energy",
    "working_box",
]

#: suction of the paper's cup (N): ``paper-hardware/README.md`` ("about 12 N of suction")
VACUUM_FORCE = 12.0
#: a deformation axis whose std is at most this (m or rad) has no spread: far below any robot's
#: resolution; float round-off leaves ~1e-17 on an axis a recorder held at 0 (``knn_forward``)
NO_SPREAD = 1e-9
#: Newton steps of the series pad's inner minimisation that a plant with a pad runs
#: (``Scenario.true_cup``, the MJX episodes' ``plant_arrays``); a static count
PAD_ITERS = 12
KIND = "PlantCup"
_ARRAYS = ("x_centre", "x_scale", "e_scale", "chol", "floor", "axial_centres", "axial_width", "axial_raw", "w1", "b1", "w2", "a2", "b2", "w3", "quartic_raw",
           "vacuum_force", "stiffness_scale", "damping_linear", "damping_angular", "smooth", "pad_compliance")


@dataclass(frozen=True, eq=False)
class FittedCupParams:
    """Parameters of the fitted cup law (SI).  A pytree; every leaf an array (may be traced).

    x_scale (6,) m, m, m, rad, rad, rad: σ_X, the coordinate scales;
    e_scale (6,) J: e_i = σ_X,i σ_W,i, the per-axis energy scales;
    chol (6, 6) –: the quadratic's Cholesky factor L (lower triangle used); floor () –: ε;
    x_centre (6,) m, rad: X̄, the centre of the network's coordinates v;
    axial_centres (n_a,) m, axial_width () m, axial_raw (n_a,) –: the axial ridges
    (stiffness ``k_j = softplus(raw)·e_z/σ_z²`` N/m);
    w1 (6, H), b1 (H,), w2 (H, H) (raw: softplus(w2) ≥ 0 used), a2 (6, H), b2 (H,),
    w3 (H,) (raw: softplus(w3) ≥ 0 used), all –: the input-convex network;
    quartic_raw (6,) –: quartic growth;
    vacuum_force () N: V; stiffness_scale () –: s;
    damping_linear () N·s/m, damping_angular () N·m·s/rad: viscous (not fitted: no data);
    smooth () m: width of the unsealed lip's smooth max;
    pad_compliance (3,): series pad, axial (m/N), bending about x, y (rad/(N·m)); 0 = none.
    pad_iters (static int): Newton steps of the pad's inner minimisation (0 when no pad).

    Compared by identity (``eq=False``), so a :class:`~cupjax.sim.scene.Scenario` holding
    one stays hashable.
    """

    x_centre: jnp.ndarray
    x_scale: jnp.ndarray
    e_scale: jnp.ndarray
    chol: jnp.ndarray
    floor: jnp.ndarray
    axial_centres: jnp.ndarray
    axial_width: jnp.ndarray
    axial_raw: jnp.ndarray
    w1: jnp.ndarray
    b1: jnp.ndarray
    w2: jnp.ndarray
    a2: jnp.ndarray
    b2: jnp.ndarray
    w3: jnp.ndarray
    quartic_raw: jnp.ndarray
    vacuum_force: jnp.ndarray
    stiffness_scale: jnp.ndarray
    damping_linear: jnp.ndarray
    damping_angular: jnp.ndarray
    smooth: jnp.ndarray
    pad_compliance: jnp.ndarray
    pad_iters: int = 0

    def replace(self, **kw) -> FittedCupParams:
        import dataclasses

        return dataclasses.replace(self, **kw)

    def validate(self) -> FittedCupParams:
        """Raise ValueError naming the first bad parameter (shape, non-finite, sign)."""
        shapes = {"x_centre": (6,), "x_scale": (6,), "e_scale": (6,), "chol": (6, 6), "floor": (), "quartic_raw": (6,),
                  "vacuum_force": (), "stiffness_scale": (), "damping_linear": (), "damping_angular": (), "smooth": (),
                  "pad_compliance": (3,)}
        for f in fields(self):
            if f.name == "pad_iters":
                continue
            v = getattr(self, f.name)
            if isinstance(v, jax.core.Tracer):
                return self  # traced: not checked
            a = np.asarray(v)
            if f.name in shapes and a.shape != shapes[f.name]:
                raise ValueError(f"FittedCupParams.{f.name} must have shape {shapes[f.name]}, got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"FittedCupParams.{f.name} must be finite")
        if np.shape(self.axial_raw) != np.shape(self.axial_centres) or np.ndim(self.axial_raw) != 1:
            raise ValueError(f"FittedCupParams.axial_raw {np.shape(self.axial_raw)} must match axial_centres "
                             f"{np.shape(self.axial_centres)}")
        for name in ("x_scale", "e_scale", "floor", "axial_width", "vacuum_force", "stiffness_scale", "smooth"):
            if not np.all(np.asarray(getattr(self, name)) > 0):
                raise ValueError(f"FittedCupParams.{name} must be positive, got {np.asarray(getattr(self, name))}")
        for name in ("damping_linear", "damping_angular", "pad_compliance"):
            if not np.all(np.asarray(getattr(self, name)) >= 0):
                raise ValueError(f"FittedCupParams.{name} must be ≥ 0, got {np.asarray(getattr(self, name))}")
        h = np.shape(self.b1)
        if (np.shape(self.w1) != (6,) + h or np.shape(self.w2) != h + h or np.shape(self.b2) != h
                or np.shape(self.a2) != (6,) + h
                or np.shape(self.w3) != h or len(h) != 1):
            raise ValueError(f"FittedCupParams network shapes disagree: w1 {np.shape(self.w1)}, b1 {h}, "
                             f"w2 {np.shape(self.w2)}, b2 {np.shape(self.b2)}, w3 {np.shape(self.w3)}")
        if int(self.pad_iters) < 0 or (np.any(np.asarray(self.pad_compliance) > 0) and int(self.pad_iters) < 1):
            raise ValueError(f"FittedCupParams.pad_iters={self.pad_iters} must be ≥ 1 with a pad")
        return self

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(getattr(self, k)) for k in _ARRAYS}


jax.tree_util.register_dataclass(FittedCupParams, data_fields=list(_ARRAYS), meta_fields=["pad_iters"])


# ----------------------------------------------------------------------------- energy
def _smax(u, w):
    return w * jax.nn.softplus(u / w)


def scaled_coordinates(P: FittedCupParams, X: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(u, v): ``u = X/σ_X`` and the balanced ``v = √(e/ē) ⊙ (X − X̄)/σ_X`` (–) of the module doc."""
    u = X / P.x_scale
    v = jnp.sqrt(P.e_scale / jnp.mean(P.e_scale)) * (X - P.x_centre) / P.x_scale
    return u, v


def _f(P: FittedCupParams, X: jnp.ndarray) -> jnp.ndarray:
    """The unpinned elastic energy f(X) (J) of the module doc (one X (6,))."""
    e = P.e_scale
    u, v = scaled_coordinates(P, X)
    y = jnp.sqrt(e) * u
    Ly = jnp.tril(P.chol).T @ y
    quad = 0.5 * jnp.sum(Ly * Ly) + 0.5 * P.floor * jnp.sum(y * y)
    w = P.axial_width
    k = jax.nn.softplus(P.axial_raw) * e[2] / P.x_scale[2] ** 2  # N/m
    axial = jnp.sum(k * w * w * jax.nn.softplus((P.axial_centres - X[2]) / w))
    # input-convex network: softplus is convex and non-decreasing, the weights on hidden units are ≥ 0
    H = P.b1.shape[-1]
    z1 = jax.nn.softplus(v @ P.w1 + P.b1)
    z2 = jax.nn.softplus(z1 @ jax.nn.softplus(P.w2) / H + v @ P.a2 + P.b2)
    net = jnp.mean(e) * (z2 @ jax.nn.softplus(P.w3)) / H
    quart = 0.25 * jnp.sum(jax.nn.softplus(P.quartic_raw) * e * (u / 3.0) ** 4)
    return quad + axial + net + quart


def elastic_energy(P: FittedCupParams, X: jnp.ndarray) -> jnp.ndarray:
    """Ē(X) (J): the pinned convex elastic energy (zero value and gradient at X = 0), unscaled."""
    z = jnp.zeros(6, X.dtype)
    g0 = jax.grad(_f, argnums=1)(P, z)
    return _f(P, X) - _f(P, z) - g0 @ X


def _cup_sealed(P: FittedCupParams, X: jnp.ndarray) -> jnp.ndarray:
    return P.vacuum_force * X[2] + P.stiffness_scale * elastic_energy(P, X)


_PAD_B = np.zeros((6, 3))
_PAD_B[2, 0] = _PAD_B[3, 1] = _PAD_B[4, 2] = 1.0  # the pad deforms in p_z, θ_x, θ_y


def sealed_energy(P: FittedCupParams, X: jnp.ndarray) -> jnp.ndarray:
    """E_s(X) (J), sealed; with a pad, the series combination (inner Newton, module doc).

    A zero ``pad_compliance`` with ``pad_iters`` > 0 (a batch where only some scenarios have a
    pad) is exactly the pad-free energy, value and derivatives: the pad's deformation stays
    at 0 (masked gradient, identity Hessian) and its term vanishes."""
    if int(P.pad_iters) == 0:
        return _cup_sealed(P, X)
    B = jnp.asarray(_PAD_B, X.dtype)
    cinv = 1.0 / jnp.maximum(P.pad_compliance, 1e-300)
    on = (P.pad_compliance > 0).astype(X.dtype)

    def phi(s, Xc):
        s = s * on
        return _cup_sealed(P, Xc - B @ s) + 0.5 * jnp.sum(on * cinv * s * s)

    Xs = jax.lax.stop_gradient(X)
    s = jnp.zeros(3, X.dtype)
    ts = 0.5 ** jnp.arange(8.0)
    for _ in range(int(P.pad_iters)):
        g = jax.grad(phi)(s, Xs) * on
        H = jax.hessian(phi)(s, Xs) * jnp.outer(on, on) + jnp.diag(1.0 - on)
        cand = s[None, :] - ts[:, None] * jnp.linalg.solve(H, g)[None, :]
        e = jax.vmap(lambda c: phi(c, Xs))(cand)  # line search: the best of 8 halvings (φ is convex)
        s = jnp.where(jnp.min(e) < phi(s, Xs), cand[jnp.argmin(e)], s)
    s = jax.lax.stop_gradient(s)
    return phi(s, X)


def unsealed_energy(P: FittedCupParams, X: jnp.ndarray) -> jnp.ndarray:
    """E_u(X) (J): seal broken, the lip only pushes along the face normal of C'."""
    R = spatial.so3_exp(X[3:])
    delta = -(R.T @ X[:3])[2]  # depth of C's origin below the face, C' z (into the object)
    c = _smax(delta, P.smooth)
    return P.stiffness_scale * elastic_energy(P, jnp.zeros(6, X.dtype).at[2].set(-c))


def energy(P: FittedCupParams, X: jnp.ndarray, sealed: jnp.ndarray | float = 1.0) -> jnp.ndarray:
    """Strain energy (J): ``sealed·E_s + (1 − sealed)·E_u`` for one deformation X (6,)."""
    return sealed * sealed_energy(P, X) + (1.0 - sealed) * unsealed_energy(P, X)


def rest_deformation(P: FittedCupParams, iters: int = 60, X0=None) -> jnp.ndarray:
    """Rest deformation X* (m, rad) of the sealed cup: ``∂E_s/∂X = 0``, by Newton steps with
    an exact-enough line search (the best of 16 halvings of the step, by energy).  E_s is
    strictly convex, so this is its unique minimum.  ``X0``: start (default 12 mm compression)."""
    g = jax.grad(sealed_energy, argnums=1)
    H = jax.hessian(sealed_energy, argnums=1)
    ts = 0.5 ** jnp.arange(16.0)

    def body(X, _):
        step = jnp.linalg.solve(H(P, X), g(P, X))
        cand = X[None, :] - ts[:, None] * step[None, :]
        e = jax.vmap(lambda x: sealed_energy(P, x))(cand)
        best = cand[jnp.argmin(e)]
        return jnp.where(jnp.min(e) < sealed_energy(P, X), best, X), None

    X = jnp.zeros(6).at[2].set(-0.012) if X0 is None else jnp.asarray(X0, jnp.float64)
    X, _ = jax.lax.scan(body, X, None, length=iters)
    return X


# ----------------------------------------------------------------------------- files
def default_path() -> Path:
    """The fitted parameters shipped with the repository: ``<repo>/data/plant_cup``."""
    from cupjax.paths import shipped_plant_cup

    return shipped_plant_cup()


def save(path, params: FittedCupParams, meta: dict | None = None, overwrite: bool = False) -> Path:
    """Save the parameters as a cupjax orbax checkpoint (kind ``PlantCup``), atomically."""
    from cupjax.io.checkpoint import save_arrays

    params.validate()
    return save_arrays(path, params.arrays(), kind=KIND, meta=dict(meta or {}), overwrite=overwrite)


_CACHE: dict = {}


def load(path=None, with_meta: bool = False):
    """Load fitted parameters (default :func:`default_path`); validated.  ``with_meta``:
    also return the checkpoint's metadata (the fit report)."""
    from cupjax.io.checkpoint import load_arrays

    p = Path(default_path() if path is None else path).absolute()
    key = (str(p), p.stat().st_mtime_ns if p.exists() else None)
    if key not in _CACHE:
        arrays, meta = load_arrays(p, kind=KIND, required=_ARRAYS)
        P = FittedCupParams(**{k: jnp.asarray(arrays[k], jnp.float64) for k in _ARRAYS}).validate()
        _CACHE[key] = (P, meta)
    P, meta = _CACHE[key]
    return (P, meta) if with_meta else P


# ----------------------------------------------------------------------------- fit
def holdout_split(n: int, holdout: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, test) indices: a seeded permutation, the first ``round(holdout·n)`` held out."""
    perm = np.random.default_rng(int(seed)).permutation(int(n))
    n_te = round(float(holdout) * n)
    return np.sort(perm[n_te:]), np.sort(perm[:n_te])


def init_params(X: np.ndarray, W: np.ndarray, seed: int = 0, hidden: int = 64, floor: float = 0.02,
                n_axial: int = 32) -> FittedCupParams:
    """Initial parameters from training data (SI): scales and centre from the data, the
    quadratic at the natural stiffness σ_W/σ_X per axis, a random network (seeded)."""
    X, W = np.asarray(X, float), np.asarray(W, float)
    sx, sw = X.std(0), W.std(0)
    rng = np.random.default_rng(int(seed))
    f = lambda a: jnp.asarray(a, jnp.float64)
    H = int(hidden)
    centres = np.linspace(min(float(X[:, 2].min()), 0.0) - 2 * sx[2], 0.002, int(n_axial))
    return FittedCupParams(
        x_centre=f(X.mean(0)), x_scale=f(sx), e_scale=f(sx * sw), chol=f(np.eye(6)), floor=f(floor),
        axial_centres=f(centres), axial_width=f(centres[1] - centres[0]), axial_raw=f(np.full(int(n_axial), -2.0)),
        w1=f(rng.normal(size=(6, H))), b1=f(rng.normal(size=H)), w2=f(rng.normal(size=(H, H)) - 2.0),
        a2=f(rng.normal(size=(6, H))), b2=f(rng.normal(size=H)), w3=f(np.full(H, -2.0)), quartic_raw=f(np.full(6, -2.0)),
        vacuum_force=f(VACUUM_FORCE), stiffness_scale=f(1.0), damping_linear=f(10.0), damping_angular=f(0.01),
        smooth=f(0.002), pad_compliance=f(np.zeros(3)))


#: the far box of the Hessian penalty and of the growth tests: the data's span widened by this on each side
FAR_MARGIN = 1.5
_TRAINED = ("chol", "axial_raw", "w1", "b1", "w2", "a2", "b2", "w3", "quartic_raw")


def working_box(X: np.ndarray, margin: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (m, rad): the data's range per axis widened by ``margin`` of its span on each
    side, with p_z extended up to +2 mm (the undeformed cup and the suction side)."""
    X = np.asarray(X, float)
    lo, hi = X.min(0), X.max(0)
    span = hi - lo
    lo, hi = lo - margin * span, hi + margin * span
    hi[2] = max(hi[2], 0.002)
    return lo, hi


def normalised_hessian(P: FittedCupParams, X: jnp.ndarray) -> jnp.ndarray:
    """The sealed energy's Hessian in the balanced coordinates v over ē (–, ≈ I at the
    natural stiffness): ``S ∂²E/∂X² S / ē`` with ``S = diag(∂X/∂v)``."""
    S = P.x_scale / jnp.sqrt(P.e_scale / jnp.mean(P.e_scale))
    H = jax.hessian(sealed_energy, argnums=1)(P, X)
    return S[:, None] * H * S[None, :] / jnp.mean(P.e_scale)


def predict_tip_wrench(P: FittedCupParams, X: jnp.ndarray) -> jnp.ndarray:
    """W (N, 6) of the sealed law at deformations X (N, 6) (vmapped ``cup_law.tip_wrench``)."""
    from cupjax.sim.cup_law import tip_wrench

    return jax.vmap(lambda x: tip_wrench(P, x))(X)


@dataclass(frozen=True)
class FitResult:
    """The fitted parameters and the training record."""

    params: FittedCupParams
    train: np.ndarray
    test: np.ndarray
    loss: np.ndarray  # (steps,) training objective
    bias: np.ndarray  # (6,) the recording's wrench bias (N, N·m; forces 0): not part of the law
    box: tuple  # working_box of the training data (lo, hi), m and rad


def fit(X, W, *, seed: int = 0, holdout: float = 0.2, steps: int = 3000, lr: float = 1e-2, weight_decay: float = 1e-4,
        pd_weight: float = 0.0, pd_min: float = 0.01, pd_points: int = 256, axis_weight: float = 1.0, progress=None,
        **init_kw) -> FitResult:
    """Fit the law to (X, W) pairs (SI, our convention) by AdamW (optax), full batch.

    Objective: mean over training pairs and axes of ``((W_law − W)/σ_W)²``, plus
    ``pd_weight · mean(relu(pd_min − λ_min)²)`` with λ_min the smallest eigenvalue of
    :func:`normalised_hessian` at ``pd_points``/2 training deformations and at fresh
    uniform samples (every step, seeded) of :func:`working_box` and of the far box (``margin = FAR_MARGIN``: 1.5
    spans beyond the data on each side) (keeps the Hessian positive definite over the
    working range and well beyond it; further out the network's curvature decays and the
    quadratic floor and quartic terms dominate), plus ``axis_weight`` × the mean squared shear forces and torques (over
    σ_W) of the law under pure compression over the data's p_z range (the cup is
    axisymmetric: this separates the law from the recording's constant torque bias, fitted
    alongside and returned as ``FitResult.bias``), plus AdamW's decoupled weight decay on
    the network.  ``holdout`` of
    the pairs (seeded permutation, :func:`holdout_split`) is never seen.
    ``progress(i, n, loss)``: optional callback after each chunk of 100 steps.
    """
    import optax

    X, W = np.asarray(X, float), np.asarray(W, float)
    tr, te = holdout_split(len(X), holdout, seed)
    P0 = init_params(X[tr], W[tr], seed=seed, **init_kw)
    Xt, Wt = jnp.asarray(X[tr]), jnp.asarray(W[tr])
    sw = jnp.asarray(W[tr].std(0))
    lo, hi = working_box(X[tr])
    rng = np.random.default_rng(int(seed) + 1)
    flo, fhi = working_box(X[tr], margin=FAR_MARGIN)
    n_pd = int(pd_points)
    Xpd_data = jnp.asarray(X[tr][rng.permutation(len(tr))[:n_pd // 2]])
    box_lo = jnp.asarray(np.concatenate([np.tile(lo, (n_pd // 4, 1)), np.tile(flo, (n_pd - n_pd // 2 - n_pd // 4, 1))]))
    box_hi = jnp.asarray(np.concatenate([np.tile(hi, (n_pd // 4, 1)), np.tile(fhi, (n_pd - n_pd // 2 - n_pd // 4, 1))]))
    theta0 = {k: getattr(P0, k) for k in _TRAINED}
    theta0["torque_bias"] = jnp.zeros(3)
    # pure compression over the data's range: an axisymmetric cup has no shear force or torque there
    Xax = jnp.zeros((16, 6)).at[:, 2].set(jnp.linspace(float(X[tr, 2].min()), float(X[tr, 2].max()), 16))

    def objective(theta, key):
        P = P0.replace(**{k: v for k, v in theta.items() if k != "torque_bias"})
        bias = jnp.concatenate([jnp.zeros(3), theta["torque_bias"]])
        r = (predict_tip_wrench(P, Xt) + bias - Wt) / sw
        loss = jnp.mean(r * r)
        if axis_weight > 0:
            ra = (predict_tip_wrench(P, Xax) / sw)[:, jnp.array([0, 1, 3, 4, 5])]
            loss = loss + axis_weight * jnp.mean(ra * ra)
        if pd_weight > 0:  # fresh uniform box samples every step (a fixed set is overfitted between its points)
            Xpd = jnp.concatenate([Xpd_data, box_lo + (box_hi - box_lo) * jax.random.uniform(key, box_lo.shape)])
            lam = jax.vmap(lambda x: jnp.linalg.eigvalsh(normalised_hessian(P, x))[0])(Xpd)
            loss = loss + pd_weight * jnp.mean(jax.nn.relu(pd_min - lam) ** 2)
        return loss

    sched = optax.warmup_cosine_decay_schedule(0.0, lr, max(1, steps // 20), steps, lr * 1e-2)
    mask = {k: k in ("w1", "a2") for k in theta0}
    opt = optax.adamw(sched, weight_decay=weight_decay, mask=mask)
    chunk = 100

    @jax.jit
    def run(theta, state, keys):
        def body(c, key):
            th, st = c
            val, g = jax.value_and_grad(objective)(th, key)
            upd, st = opt.update(g, st, th)
            return (optax.apply_updates(th, upd), st), val

        (theta, state), vals = jax.lax.scan(body, (theta, state), keys)
        return theta, state, vals

    theta, state = theta0, opt.init(theta0)
    losses = []
    n_chunks = max(1, math.ceil(steps / chunk))
    key = jax.random.PRNGKey(int(seed))
    for i in range(n_chunks):
        key, sub = jax.random.split(key)
        theta, state, vals = run(theta, state, jax.random.split(sub, chunk))
        losses.append(np.asarray(vals))
        if progress is not None:
            progress(i + 1, n_chunks, float(vals[-1]))
    bias = np.concatenate([np.zeros(3), np.asarray(theta.pop("torque_bias"))])
    return FitResult(P0.replace(**theta), tr, te, np.concatenate(losses), bias, (lo, hi))


def evaluate(W_pred, W_real) -> dict:
    """Per-axis metrics of predicted vs real wrenches (N, 6): n, rel_rms =
    RMS(pred − real)/std(real), corr (Pearson), rms (N, N·m), std_real (N, N·m)."""
    Wp, Wr = np.asarray(W_pred, float), np.asarray(W_real, float)
    e = Wp - Wr
    rms = np.sqrt(np.mean(e * e, 0))
    sd = Wr.std(0)
    corr = [float(np.corrcoef(Wp[:, i], Wr[:, i])[0, 1]) for i in range(6)]
    return {"n": len(Wr), "rel_rms": [float(x) for x in rms / sd], "corr": corr,
            "rms": [float(x) for x in rms], "std_real": [float(x) for x in sd]}


def knn_forward(X_train, W_train, X_query, k: int = 20, ridge: float = 1e-3) -> np.ndarray:
    """Reference: kNN local-linear forward regression X → W (numpy).  Neighbours by the
    Euclidean distance in X / std(X_train); an affine least-squares fit of W on the k
    neighbours' centred scaled X (ridge ``ridge`` on the normal matrix); predicted at the query.
    An axis without spread in ``X_train`` (std ≤ :data:`NO_SPREAD`: e.g. no torsion in a
    training part) keeps its own units (scale 1) and gets no coefficient to speak of (its
    centred column is at round-off; the ridge keeps the solve regular), so it changes nothing
    for queries at that constant."""
    A = np.asarray(X_train, float)
    s = A.std(0)
    s = np.where(s > NO_SPREAD, s, 1.0)
    A = A / s
    Wt = np.asarray(W_train, float)
    Q = np.asarray(X_query, float) / s
    out = np.empty((len(Q), Wt.shape[1]))
    for i, q in enumerate(Q):
        idx = np.argpartition(np.sum((A - q) ** 2, 1), k - 1)[:k]
        a, w = A[idx], Wt[idx]
        am, wm = a.mean(0), w.mean(0)
        G = (a - am).T @ (a - am) + ridge * np.eye(A.shape[1])
        out[i] = wm + (q - am) @ np.linalg.solve(G, (a - am).T @ (w - wm))
    return out
