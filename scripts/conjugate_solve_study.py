"""How converged is the conjugate-coordinate cup prediction (``LocalLinearCup(coords="conjugate")``)?

The prediction is the end of the Newton-homotopy path ``G(u) = λ G(0)`` from X̄ (λ: 1 → 0)
inside the clip ball ``|u| ≤ limit``: its root, or the point where it leaves the ball
(``docs/cup_model.md`` §The conjugate solve).  The reference follows the same path finely and
independently of ``cup.conjugate_solve``: ``--stages`` λ-stages of two Newton corrections each
(the 6 × 6 Jacobian by ``jax.jacfwd`` of ``spatial.deformation_conjugate_map``, ``jnp.linalg.solve``),
on the sphere once the path has left the ball (bordered Newton), then 20 final steps; it has
no root where ``det ∂G/∂u`` changes sign along the path before its end (a fold) or the end
does not settle (residual above 1e-10).  Its inputs (K̂⁻¹, X̄, mean ΓW, limit) are rebuilt
from the model's public outputs (``LocalFit.K``, ``Xbar``, ``index``).

Queries: the 10⁴ wrenches of ``data/analytic_cup_dataset`` and the same wrenches perturbed by 5 %
(Gaussian, seed 0).  For each ``conj_steps`` the table gives the worst |ΔX| (m, rad) from the
reference and how many queries are further than 1e-6, over the queries both solve; how many
the model flags ``unsolved`` though the reference has a root; and how many the model solves
where the reference path folds.  float64 (``cupjax.configure()``).

    python scripts/conjugate_solve_study.py [--steps 5 6 7 8]
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import cupjax
from cupjax.core.cup import LocalLinearCup
from cupjax.core.spatial import deformation_conjugate_map
from cupjax.io.datasets import read_dataset
from cupjax.paths import shipped_analytic_dataset


def reference_solve(Kinvh, Wq, Wfbar, Xbar, sx, limit, stages: int, final: int = 20):
    """``(u, no_root)`` of one query: the path G(u) = λ G(0) followed in ``stages`` λ-stages."""
    def G(u):
        return u - Kinvh @ ((deformation_conjugate_map(Xbar + sx * u) @ Wq - Wfbar) * sx)

    g0 = G(jnp.zeros(6))
    d0 = jnp.linalg.det(jax.jacfwd(G)(jnp.zeros(6)))

    def body(carry, lam):
        u, out, fold = carry
        Jm = jax.jacfwd(G)(u)
        fold = fold | ((jnp.sign(jnp.linalg.det(Jm)) != jnp.sign(d0)) & ~out)
        a = jnp.linalg.solve(Jm, G(u))
        b = jnp.linalg.solve(Jm, g0)
        ui = u - a + lam * b
        mu = (limit ** 2 - u @ u + 2 * u @ a) / (2 * u @ b)  # bordered step on |u| = limit
        ub = jnp.where(out, u - a + mu * b, ui * limit / jnp.linalg.norm(ui))
        leave = out | (ui @ ui > limit ** 2)
        return (jnp.where(leave, ub, ui), leave, fold), None

    lams = jnp.concatenate([jnp.repeat(jnp.linspace(1.0, 0.0, stages + 1)[1:], 2), jnp.zeros(final)])
    (u, out, fold), _ = jax.lax.scan(body, (jnp.zeros(6), False, False), lams)
    r = G(u)
    r = jnp.where(out, r - (g0 @ r) / (g0 @ g0) * g0, r)  # on the sphere: G ∥ G(0)
    det = jnp.linalg.det(jax.jacfwd(G)(u))
    no_root = fold | ~(jnp.max(jnp.abs(r)) < 1e-10) | (jnp.sign(det) != jnp.sign(d0))
    return u, out, no_root


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, nargs="+", default=[5, 6, 7, 8])
    ap.add_argument("--stages", type=int, default=400, help="the reference's λ-stages")
    ap.add_argument("--perturb", type=float, default=0.05)
    a = ap.parse_args()
    cupjax.configure()
    ds = read_dataset(shipped_analytic_dataset())
    model = LocalLinearCup.fit(ds, k=20, coords="conjugate")
    W = np.asarray(ds.W)
    Wp = W * (1.0 + a.perturb * np.random.default_rng(0).standard_normal(W.shape))
    Q = jnp.asarray(np.concatenate([W, Wp]))

    fit = jax.jit(lambda m, q: m.local_fit_info(q))
    info = fit(model, Q)
    # the solve's inputs from the public outputs
    sx = np.asarray(model.x_scale)
    idx = np.asarray(info.index)
    Xbar = np.asarray(info.Xbar)
    Kinvh = np.linalg.inv(np.asarray(info.K) * sx[:, None] * sx[None, :])
    Wfbar = np.asarray(model.Wfit)[idx].mean(1)
    mask = np.ones(6)
    mask[list(model.fixed_axes)] = 0.0
    Xt = (np.asarray(model.X)[idx] - Xbar[:, None]) / sx * mask
    limit = model.clip * np.sqrt(np.mean(np.sum(Xt * Xt, -1), -1))
    ref = jax.jit(jax.vmap(lambda *x: reference_solve(*x, stages=a.stages)))
    outs = []
    for i in range(0, len(Q), 1000):
        s = slice(i, i + 1000)
        outs.append(jax.device_get(ref(*(jnp.asarray(v[s]) for v in (Kinvh, Q, Wfbar, Xbar)),
                                       jnp.broadcast_to(jnp.asarray(sx), (len(Q[s]), 6)), jnp.asarray(limit[s]))))
    u_ref, out_ref, no_root = (np.concatenate(x) for x in zip(*outs))
    X_ref = Xbar + u_ref * sx
    solved = ~no_root
    print(f"queries: {len(Q)} ({len(W)} dataset wrenches + the same perturbed by {a.perturb:.0%}); reference "
          f"({a.stages} λ-stages): root or exit point for {int(solved.sum())} (exit point {int((solved & out_ref).sum())}), "
          f"path folds for {int(no_root.sum())}")
    print("| Newton steps | worst \\|ΔX\\|, both solved (m / rad) | further than 1e-6, both solved | "
          "unsolved, reference solved | solved, reference folds | clipped / unsolved |")
    print("|---|---|---|---|---|---|")
    for n in a.steps:
        info = fit(dataclasses.replace(model, conj_steps=n), Q)
        X, uns, clp = np.asarray(info.X), np.asarray(info.unsolved), np.asarray(info.clipped)
        both = solved & ~uns
        d = np.abs(X - X_ref)[both]
        far = (d[:, :3].max(1) > 1e-6) | (d[:, 3:].max(1) > 1e-6)
        print(f"| {n} | {d[:, :3].max():.1e} / {d[:, 3:].max():.1e} | {int(far.sum())} | {int((solved & uns).sum())} | "
              f"{int((no_root & ~uns).sum())} | {int(clp.sum())} / {int(uns.sum())} |", flush=True)


if __name__ == "__main__":
    main()
