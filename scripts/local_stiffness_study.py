"""How well the local cup model's stiffness K matches the plant's tangent stiffness ∂W/∂X, by
where K comes from (``LocalLinearCup(stiffness_from=...)``; docs/cup_model.md, "Where K comes
from").

    python scripts/local_stiffness_study.py [--dataset data/cup_dataset] [--plant-cup fitted]
        [--k 20] [--queries 300] [--holdout 0.1] [--seed 0]

The plant's law is the reference (evaluation only: the controller never sees it).

1. **The compression line.** From the plant cup's rest deformation, pure compression in 1 mm
   steps: the true axial force and tangent stiffness, the model's K_zz at the true wrench, and
   the loop gain K_true/K_model of a force step planned with that K (above 1 the cup moves
   further than planned; a one-step force correction alternates above 1 and diverges above 2).
2. **Held out.** The model fitted on the collection less a held-out fraction, queried at the
   held-out wrenches: per translation axis the median and the 10 / 90 % quantiles of the loop
   gain K_true,ii/K_model,ii, and the median relative error ‖K − K_true‖/‖K_true‖ (scaled
   coordinates, where the axes weigh alike).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cupjax


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=Path, default=None,
                    help="the collection (CupDataset checkpoint; default: the shipped collection of --plant-cup)")
    ap.add_argument("--plant-cup", choices=("analytic", "fitted"), default="fitted",
                    help="the plant cup law the collection came from (the reference)")
    ap.add_argument("--k", type=int, default=20, help="neighbours of the local cup model (count)")
    ap.add_argument("--queries", type=int, default=300, help="held-out queries (count)")
    ap.add_argument("--holdout", type=float, default=0.1, help="held-out fraction of the collection (0–0.5)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the held-out split (integer)")
    a = ap.parse_args(argv)
    if not 7 <= a.k <= 200 or not 1 <= a.queries <= 10_000 or not 0 < a.holdout <= 0.5:
        print(f"--k must lie in [7, 200] (count), --queries in [1, 10000] (count) and --holdout in (0, 0.5], "
              f"got {a.k}, {a.queries}, {a.holdout}", file=sys.stderr)
        return 2
    cupjax.configure()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cupjax.core.cup import STIFFNESS_FROM, LocalLinearCup
    from cupjax.io.datasets import read_dataset
    from cupjax.paths import shipped_analytic_dataset, shipped_dataset
    from cupjax.sim.cup_law import plant_cup_params, rest_deformation, tip_wrench

    path = a.dataset or (shipped_dataset() if a.plant_cup == "fitted" else shipped_analytic_dataset())
    if not path.is_dir():
        print(f"--dataset: {path} is not a directory (a CupDataset checkpoint)", file=sys.stderr)
        return 2
    ds = read_dataset(path)
    P = plant_cup_params(a.plant_cup)
    wrench = jax.jit(jax.vmap(lambda x: tip_wrench(P, x)))
    tangent = jax.jit(jax.vmap(jax.jacfwd(lambda x: tip_wrench(P, x))))
    coords = "conjugate"  # the simulated main job's (TiltConfig); in physical coordinates the rows differ little
    print(f"{path}: {ds.n} samples; plant cup {a.plant_cup}; k = {a.k}; {coords} coordinates")

    # 1. the compression line
    X0 = np.asarray(rest_deformation(P))
    Xq = X0 + np.outer(-np.arange(0.0, 7.0, 1.0) * 1e-3, np.eye(6)[2])
    Wq, Kt = np.asarray(wrench(jnp.asarray(Xq))), np.asarray(tangent(jnp.asarray(Xq)))
    models = {s: LocalLinearCup.fit(ds, k=a.k, coords=coords, stiffness_from=s) for s in STIFFNESS_FROM}
    Kz = {s: np.asarray(jax.jit(m.local_fit)(jnp.asarray(Wq))[0])[:, 2, 2] for s, m in models.items()}
    print("\n1. pure compression from the rest deformation (true wrench as the query)\n")
    print("| compression past rest (mm) | true f_z (N) | true K_zz (N/mm) | "
          + " | ".join(f"K_zz {s} (N/mm) | loop gain {s}" for s in STIFFNESS_FROM) + " |")
    print("|---|---|---|" + "---|---|" * len(STIFFNESS_FROM))
    for i in range(len(Xq)):
        cells = " | ".join(f"{Kz[s][i] * 1e-3:.3f} | {Kt[i, 2, 2] / Kz[s][i]:.2f}" for s in STIFFNESS_FROM)
        print(f"| {1e3 * (X0[2] - Xq[i, 2]):.0f} | {Wq[i, 2]:.2f} | {Kt[i, 2, 2] * 1e-3:.3f} | {cells} |")

    # 2. held out
    rng = np.random.default_rng(a.seed)
    perm = rng.permutation(ds.n)
    n_out = max(1, int(round(a.holdout * ds.n)))
    test, train = perm[:n_out][:a.queries], perm[n_out:]
    sub = ds.subset(train)
    Xt, Wt = np.asarray(ds.X)[test], np.asarray(ds.W)[test]
    Ktrue = np.asarray(tangent(jnp.asarray(Xt)))
    print(f"\n2. held out: fitted on {len(train)}, queried at {len(test)} held-out wrenches\n")
    print("| K from | loop gain x: median (10 %, 90 %) | y | z | median ‖K − K_true‖/‖K_true‖ (scaled) |")
    print("|---|---|---|---|---|")
    for s in STIFFNESS_FROM:
        m = LocalLinearCup.fit(sub, k=a.k, coords=coords, stiffness_from=s)
        K = np.asarray(jax.jit(m.local_fit)(jnp.asarray(Wt))[0])
        sx = np.asarray(m.x_scale)
        S = np.outer(sx, sx)
        sym = 0.5 * (Ktrue + np.swapaxes(Ktrue, 1, 2))
        rel = np.linalg.norm((K - sym) * S, axis=(1, 2)) / np.linalg.norm(sym * S, axis=(1, 2))
        cells = []
        for ax in range(3):
            g = Ktrue[:, ax, ax] / K[:, ax, ax]
            q10, q50, q90 = np.quantile(g, (0.1, 0.5, 0.9))
            cells.append(f"{q50:.2f} ({q10:.2f}, {q90:.2f})")
        print(f"| {s} | " + " | ".join(cells) + f" | {np.median(rel):.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
