"""Fitting through the differentiable plant and the differentiable cup model (optax).

**Scenario calibration** (:func:`calibrate_scenario`).  From a logged run — the flange
targets the robot was commanded ``(p_t, R_t)`` per control step and the wrist wrenches
``W_t`` (flange axes, tared) read at each step — recover unknown scenario parameters
θ (default: the table offset (m) and the cup stiffness scale) by replaying the logged
targets open loop on the MJX plant (``rollout.replay_open_loop``) and minimising the
least-squares wrench misfit

    L(θ) = ½ Σ_t ‖ D (Ŵ_t(θ) − W_t) ‖²,     D = diag(1 / σ_axis)

(σ_axis: the std of one reading — the sensor's noise std, or less through its
on-board low-pass, ``rollout.reading_noise_std`` — so each axis counts in units of
its noise).  The plant
is differentiable in forward mode only, so the Gauss–Newton normal equations are
built from the forward Jacobian ``J = ∂Ŵ/∂θ`` (``jax.jacfwd``, one tangent per
parameter); the step is then taken by optax (``optax.scale_by_lbfgs``-free: a plain
``optax.sgd`` on the Gauss–Newton direction with a backtracking line search —
``optax.contrib`` is not needed).  θ is scaled per parameter (mm for the offset) so the
problem is well conditioned.

**Cup-model fitting** (:func:`fit_cup_model`).  The local linear cup model's free
parameters — ``x_scale`` (6,) (the fit's coordinate scaling) and a per-axis correction
``c`` (6,) of the local compliance (``X = X̄ + c ⊙ (X_model − X̄)``) — are fitted by
optax Adam to the X-prediction error on a validation split, with the model's kNN data
the training split.  The kNN distance weights ``dist_weight`` only choose neighbours
(a discrete selection, ``stop_gradient`` in ``LocalLinearCup``): their gradient is zero,
so they are tuned by a per-axis multiplicative search (×½, ×2) on the same
validation loss.  The held-out test split is never used while fitting.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from cupjax.core import spatial
from cupjax.core.cup import LocalLinearCup
from cupjax.experiments.rollout import (
    carries_pad,
    check_pad,
    episode_fn,
    episode_jit,
    episode_scenario,
    reading_noise_std,
    replay_open_loop,
)
from cupjax.io.checkpoint import load_arrays, save_arrays
from cupjax.sim.plant import MujocoPlant
from cupjax.sim.sensor import FTSensorModel

__all__ = ["CalibrationLog", "CalibrationResult", "calibrate_scenario", "simulate_log", "simulate_log_c",
           "save_calibration",
           "load_calibration", "CupFitResult", "fit_cup_model", "cup_rmse", "CAL_PARAMS"]

#: parameters calibrate_scenario can fit → unit scale (fitted value = scale × internal variable)
CAL_PARAMS = dict(table_offset=1e-3, pad=1e-3, mass_scale=1.0, stiffness_scale=1.0, friction=1.0)


class CalibrationLog(NamedTuple):
    """A logged run: commanded flange targets p (T, 3) m, R (T, 3, 3); the wrench read at
    the start of each step W (T, 6) (flange axes, N, N·m, tared)."""

    p: jnp.ndarray
    R: jnp.ndarray
    W: jnp.ndarray


def simulate_log(episode, truth, p, R, seed: int = 0, noise: bool = True) -> CalibrationLog:
    """A log with known truth: replay targets (p, R) on the plant of ``truth``
    (``rollout.EpisodeScenario``), plus sensor noise (std of one reading,
    ``rollout.reading_noise_std(episode.base)``: ``sensor.NOISE_STD`` for raw samples,
    less through the sensor's low-pass)."""

    W, _ = _replay_jvp_fn(episode, _DEFAULT_NAMES)(truth, jnp.asarray(p), jnp.asarray(R))
    if noise:
        W = W + jnp.asarray(reading_noise_std(episode.base)) * jax.random.normal(jax.random.PRNGKey(seed), W.shape)
    return CalibrationLog(jnp.asarray(p), jnp.asarray(R), W)


def simulate_log_c(base, p, q, table_offset: float = 0.0, stiffness_scale: float = 1.0, seed: int = 0,
                   noise: bool = True, settle: float = 0.3) -> CalibrationLog:
    """A log with known truth from the **C-engine** plant (``sim.plant.MujocoPlant``, an
    engine independent of the MJX replay the fit uses): the nominal ``base`` Scenario
    with the true ``table_offset`` (m) and ``stiffness_scale`` (–); at each control step
    the wrist sensor's tared reading (its own model: MA(1) noise of ``sensor_seed`` = seed,
    the on-board low-pass, the 200-sample tare at rest; ``noise=False``: noise-free, tared
    at the bias) is logged, then the step's target (p (T, 3) m, q (T, 4) w-first) is
    commanded and held for one control period.  ``settle`` (s) as ``make_episode``."""

    p, q = np.asarray(p, float), np.asarray(q, float)
    if p.ndim != 2 or p.shape[1] != 3 or q.shape != (len(p), 4):
        raise ValueError(f"simulate_log_c: need p (T, 3) and q (T, 4), got {p.shape} and {q.shape}")
    plant = MujocoPlant(base.replace(table_offset=float(table_offset), cup_stiffness_scale=float(stiffness_scale),
                                     sensor_seed=int(seed)), settle=settle)
    if not noise:
        plant.sensor_model = FTSensorModel(seed=0, std=np.zeros(6))
        plant.sensor_model.tare(plant.sensor_model.bias)
        plant._ft_lp = None
        plant._emit_ft()  # restart the filter on a noise-free sample
    W = []
    for k in range(len(p)):
        W.append(plant.ft.read().wrench)
        if not plant.robot.command(p[k], q[k]):
            raise ValueError(f"simulate_log_c: the robot refused target {k} (outside its limits)")
        plant.advance(base.control_dt)
    return CalibrationLog(jnp.asarray(p), spatial.quat_to_matrix(jnp.asarray(q)), jnp.asarray(np.asarray(W)))


@dataclass(frozen=True)
class CalibrationResult:
    """Fitted parameters (SI), their 1σ standard errors from the Gauss–Newton Hessian
    (SI), the final cost (½ Σ residual², noise units), RMS residual per axis (N, N·m),
    iterations and the loss history."""

    values: dict
    stderr: dict
    cost: float
    rms: np.ndarray
    iterations: int
    history: np.ndarray


#: the parameters :func:`simulate_log` differentiates (the default fit's), so that the log
#: and a default calibration share one compiled program
_DEFAULT_NAMES = ("table_offset", "stiffness_scale")


def _replay_jvp_fn(episode, names):
    """jit of (es, p, R) → (W (T, 6), dW (T, 6, k)): the open-loop replay's wrench readings
    at scenario ``es`` and their forward derivatives w.r.t. the k scaled parameters
    z_i = θ_i / ``CAL_PARAMS[names[i]]`` (one ``vmap`` of ``jvp`` over the k unit tangents; the
    primal is computed once, as ``jax.jacfwd`` does, and is exactly the replay at ``es``).
    One program serves :func:`simulate_log`, the Gauss–Newton steps and the line searches;
    compiled once per episode, names and log length."""

    names = tuple(names)
    scale = jnp.asarray([CAL_PARAMS[n] for n in names])

    def build():
        def replay_jvp(es, p, R):
            def W_of(dz):
                return replay_open_loop(episode, dataclasses.replace(
                    es, **{n: getattr(es, n) + dz[i] * scale[i] for i, n in enumerate(names)}), p, R)[0]

            eye = jnp.eye(len(names), dtype=jnp.float64)
            return jax.vmap(lambda t: jax.jvp(W_of, (jnp.zeros(len(names), jnp.float64),), (t,)),
                            out_axes=(None, -1))(eye)

        return episode_jit(episode, replay_jvp)

    return episode_fn("calibrate.replay_jvp", episode, names, build)


def calibrate_scenario(episode, log: CalibrationLog, names=("table_offset", "stiffness_scale"), init=None,
                       base=None, iters: int = 8, weights=None, progress: bool = False) -> CalibrationResult:
    """Gauss–Newton least squares (forward-mode Jacobians, optax update) of ``names``.

    episode: ``rollout.make_episode`` (nominal plant).  base: the other scenario values
    (``EpisodeScenario``; default nominal).  init: starting values (SI; default nominal).
    weights: (6,) residual weights (default 1/std of one reading,
    ``rollout.reading_noise_std(episode.base)``).
    """


    bad = [n for n in names if n not in CAL_PARAMS]
    if bad or not names:
        raise ValueError(f"calibrate: unknown parameters {bad}; choose from {list(CAL_PARAMS)}")
    T = int(log.W.shape[0])
    if log.p.shape != (T, 3) or log.R.shape != (T, 3, 3) or log.W.shape != (T, 6):
        raise ValueError(f"calibrate: log shapes p {log.p.shape}, R {log.R.shape}, W {log.W.shape}; need (T,3),(T,3,3),(T,6)")
    base = episode_scenario() if base is None else base
    if "pad" in names and not carries_pad(episode):
        raise ValueError("calibrate: fitting the pad needs an episode that carries one (make_episode(..., pad=True))")
    check_pad(episode, base.pad)
    scale = jnp.asarray([CAL_PARAMS[n] for n in names])
    init = {} if init is None else dict(init)
    z0 = jnp.asarray([float(init.get(n, getattr(base, n))) for n in names]) / scale
    wts = jnp.asarray(1.0 / reading_noise_std(episode.base) if weights is None else weights)

    fn = _replay_jvp_fn(episode, names)

    def replay(z):
        return fn(dataclasses.replace(base, **{n: z[i] * scale[i] for i, n in enumerate(names)}), log.p, log.R)

    def res_jac(z):  # the weighted residual (T·6,) and its Jacobian (T·6, k) w.r.t. z
        W, dW = replay(z)
        return ((W - log.W) * wts).ravel(), (dW * wts[:, None]).reshape(T * 6, len(names))

    def cost_fn(z):
        W, _ = replay(z)
        return 0.5 * jnp.sum(((W - log.W) * wts) ** 2)

    opt = optax.sgd(1.0)  # the update is the Gauss–Newton step times a line-searched factor
    z, st = z0, opt.init(z0)
    hist = []
    bar = None
    if progress:

        bar = tqdm(total=iters, desc="calibrate", unit="it")
    it = 0
    for it in range(1, int(iters) + 1):  # noqa: B007  (it: the count after the loop)
        r, J = res_jac(z)
        c = 0.5 * float(jnp.sum(r**2))
        hist.append(c)
        H = J.T @ J
        g = J.T @ r
        step = -jnp.linalg.solve(H + 1e-9 * jnp.trace(H) * jnp.eye(len(z)), g)
        # backtracking on the cost (the plant is nonlinear: contacts, stiffening)
        a = 1.0
        while a > 1e-3 and float(cost_fn(z + a * step)) > c:
            a *= 0.5
        upd, st = opt.update(-a * step, st)  # sgd(lr=1): the update is −grad → pass −Δ
        z = optax.apply_updates(z, upd)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(cost=f"{c:.4g}")
        if float(jnp.max(jnp.abs(a * step))) < 1e-6:
            break
    if bar is not None:
        bar.close()
    r, J = res_jac(z)
    hist.append(0.5 * float(jnp.sum(r**2)))
    dof = max(1, r.shape[0] - len(z))
    s2 = float(jnp.sum(r**2)) / dof
    cov = np.linalg.inv(np.asarray(J.T @ J)) * s2
    vals = {n: float(z[i] * scale[i]) for i, n in enumerate(names)}
    se = {n: float(np.sqrt(max(cov[i, i], 0.0)) * scale[i]) for i, n in enumerate(names)}
    rms = np.sqrt(np.mean((np.asarray(r).reshape(T, 6) / np.asarray(wts)) ** 2, axis=0))
    return CalibrationResult(vals, se, hist[-1], rms, it, np.asarray(hist))


def save_calibration(path, result: CalibrationResult, truth: dict | None = None):
    """Save calibrated parameters (SI) with ``cupjax.io.checkpoint.save_arrays`` (orbax, atomic)."""

    arrays = {n: np.asarray(v) for n, v in result.values.items()}
    arrays.update({f"{n}_stderr": np.asarray(v) for n, v in result.stderr.items()})
    meta = dict(cost=result.cost, iterations=result.iterations, units="SI (m, –)")
    if truth:
        meta["truth"] = {k: float(v) for k, v in truth.items()}
    return save_arrays(path, arrays, kind="ScenarioCalibration", meta=meta)


def load_calibration(path) -> tuple[dict, dict]:
    """``(values (SI), meta)`` of a calibration checkpoint."""

    arrays, meta = load_arrays(path, kind="ScenarioCalibration")
    return {k: float(v) for k, v in arrays.items()}, meta


# ----------------------------------------------------------------------------- cup model fitting
class CupFitResult(NamedTuple):
    """The fitted model (``LocalLinearCup`` with fitted ``x_scale`` / ``dist_weight``), the
    per-axis compliance correction c (6,), and RMS X errors (m, rad; per axis (6,)) of the
    default and the fitted model on validation and held-out test splits."""

    model: object
    correction: np.ndarray
    default_val: np.ndarray
    fitted_val: np.ndarray
    default_test: np.ndarray
    fitted_test: np.ndarray
    history: np.ndarray


def _predict(model, c, W):
    info = model.local_fit_info(W)
    return info.Xbar + c * (info.X - info.Xbar)


def cup_rmse(model, W, X, correction=None) -> np.ndarray:
    """Per-axis RMS error (m, m, m, rad, rad, rad) of the model's X at W against X."""
    c = jnp.ones(6) if correction is None else jnp.asarray(correction)
    return np.sqrt(np.mean((np.asarray(_predict(model, c, jnp.asarray(W))) - np.asarray(X)) ** 2, axis=0))


def _norm_loss(e, scale):
    return float(np.sum((np.asarray(e) / scale) ** 2))


def fit_cup_model(ds, k: int = 20, *, split=(0.6, 0.2), seed: int = 0, steps: int = 150, lr: float = 0.05,
                  search_rounds: int = 1, progress: bool = False) -> CupFitResult:
    """Fit ``x_scale``, the compliance correction and ``dist_weight`` of a
    :class:`~cupjax.core.cup.LocalLinearCup` to ``ds`` (``CupDataset``).

    The data are split (seeded) into train (the model's kNN data), validation (the loss)
    and test (reported only).  The loss is the validation X error, each axis normalised
    by the default model's validation RMS on it (so millimetres and radians count alike).
    """


    n = ds.n
    rng = np.random.default_rng(int(seed))
    perm = rng.permutation(n)
    n_tr, n_va = int(split[0] * n), int(split[1] * n)
    if n_tr < k or n_va < 1 or n - n_tr - n_va < 1:
        raise ValueError(f"fit_cup_model: {n} samples are too few for split {split} with k = {k}")
    tr, va, te = perm[:n_tr], perm[n_tr:n_tr + n_va], perm[n_tr + n_va:]
    X, W = np.asarray(ds.X), np.asarray(ds.W)
    m0 = LocalLinearCup.fit(ds.subset(tr), k=k)
    Wv, Xv, Wt, Xt = (jnp.asarray(a) for a in (W[va], X[va], W[te], X[te]))
    d_val, d_test = cup_rmse(m0, Wv, Xv), cup_rmse(m0, Wt, Xt)
    norm = jnp.asarray(np.maximum(d_val, 1e-12))

    def loss(theta, model):
        mdl = dataclasses.replace(model, x_scale=model.x_scale * jnp.exp(theta["log_xs"]))
        Xp = _predict(mdl, jnp.exp(theta["log_c"]), Wv)
        return jnp.mean(jnp.sum(((Xp - Xv) / norm) ** 2, -1))

    vg = jax.jit(jax.value_and_grad(loss))
    theta = dict(log_xs=jnp.zeros(6), log_c=jnp.zeros(6))
    model = m0
    hist = []
    bar = None
    if progress:

        bar = tqdm(total=steps * (search_rounds + 1), desc="fit cup", unit="step")

    def adam(theta, model):
        opt = optax.adam(lr)
        st = opt.init(theta)
        best = (float(loss(theta, model)), theta)
        for _ in range(int(steps)):
            val, g = vg(theta, model)
            hist.append(float(val))
            if float(val) < best[0]:
                best = (float(val), theta)
            upd, st = opt.update(g, st)
            theta = optax.apply_updates(theta, upd)
            if bar is not None:
                bar.update(1)
        return best[1]

    theta = adam(theta, model)
    for _ in range(int(search_rounds)):
        # dist_weight: zero gradient (neighbour choice) → per-axis multiplicative search
        cur = float(loss(theta, model))
        for a in range(6):
            for f in (0.5, 2.0):
                cand = dataclasses.replace(model, dist_weight=model.dist_weight.at[a].multiply(f))
                v = float(loss(theta, cand))
                if v < cur:
                    cur, model = v, cand
        theta = adam(theta, model)
    if bar is not None:
        bar.close()
    fitted = dataclasses.replace(model, x_scale=model.x_scale * jnp.exp(theta["log_xs"]))
    c = np.asarray(jnp.exp(theta["log_c"]))
    return CupFitResult(fitted, c, d_val, cup_rmse(fitted, Wv, Xv, c), d_test, cup_rmse(fitted, Wt, Xt, c),
                        np.asarray(hist))
