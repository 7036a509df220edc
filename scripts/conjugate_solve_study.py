"""How converged is the conjugate-coordinate cup prediction (``LocalLinearCup(coords="conjugate")``)?

Queries: the 10⁴ wrenches of ``data/cup_dataset`` and the same wrenches perturbed by 5 %
(Gaussian, seed 0).  For each ``conj_steps`` the prediction X is compared with a
100-step reference (``conj_steps=100``), whose own residual ``|G(u)|`` (scaled units) tells
whether the reference itself converged.  Split by the model's ``extrapolated`` flag.
Prints the worst |ΔX| (m, rad) and how many queries are further than 1e-6 from the reference.

    python scripts/conjugate_solve_study.py [--steps 0 1 2 3 4 5 6 8]
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from cupjax.core.cup import LocalLinearCup
from cupjax.io.datasets import read_dataset
from cupjax.paths import shipped_dataset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5, 6, 8])
    ap.add_argument("--reference-steps", type=int, default=100)
    ap.add_argument("--perturb", type=float, default=0.05)
    a = ap.parse_args()
    ds = read_dataset(shipped_dataset())
    model = LocalLinearCup.fit(ds, k=20, coords="conjugate")
    W = np.asarray(ds.W)
    Wp = W * (1.0 + a.perturb * np.random.default_rng(0).standard_normal(W.shape))
    Q = jnp.asarray(np.concatenate([W, Wp]))

    def run(n):
        info = jax.jit(lambda m, q: m.local_fit_info(q))(dataclasses.replace(model, conj_steps=n), Q)
        return np.asarray(info.X), np.asarray(info.extrapolated)

    ref, flag = run(a.reference_steps)
    n_q = len(Q)
    print(f"queries: {n_q} ({len(W)} dataset wrenches + the same perturbed by {a.perturb:.0%}); "
          f"flagged extrapolated (reference): {int(flag.sum())}")
    print("| Newton steps | worst |ΔX| all queries (m / rad) | further than 1e-6 | worst, not extrapolated (m / rad) | further than 1e-6, not extrapolated |")
    print("|---|---|---|---|---|")
    for n in a.steps:
        X, _ = run(n)
        d = np.abs(X - ref)
        far = (d[:, :3].max(1) > 1e-6) | (d[:, 3:].max(1) > 1e-6)
        ok = ~flag
        print(f"| {n} | {d[:, :3].max():.1e} / {d[:, 3:].max():.1e} | {int(far.sum())} | "
              f"{d[ok, :3].max():.1e} / {d[ok, 3:].max():.1e} | {int((far & ok).sum())} |", flush=True)


if __name__ == "__main__":
    main()
