"""Why the SPD fit loses to a global linear fit on the simulated cup data, and the fix.

The Chen–McInroy estimator forces K symmetric.  In the library's wrench convention
(W at the origin of the cup frame C, docs/conventions.md) the true Jacobian dW/dX is
*not* symmetric: W differs from the conjugate force ∂E/∂X by the lever arm p × f and
the SO(3) Jacobian (``system.conjugate_force_map``).  Converting each sample's W to the
conjugate force Γ(X) W makes the Jacobian a Hessian (symmetric), and the SPD fit then
beats the global linear fit.  This script measures, on a held-out split:

* the global affine fit X ≈ A W + b,
* the local unconstrained affine fit on the k nearest neighbours (no symmetry),
* the local SPD fit on the physical W (what LocalLinearCup does today),
* the local SPD fit on the conjugate W (the proposed change),

and the relative asymmetry of the global Jacobian in both coordinates.

    python scripts/conjugate_fit_study.py [--dataset data/analytic_cup_dataset] [--k 20] [--test 600]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from cupjax.io.datasets import load_dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="data/analytic_cup_dataset", help="CupDataset checkpoint (SI)")
    ap.add_argument("--k", type=int, default=20, help="neighbours (count)")
    ap.add_argument("--test", type=int, default=600, help="held-out samples (count)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    import jax
    import jax.numpy as jnp

    import cupjax

    cupjax.configure()  # float64
    from cupjax.core import system as S
    from cupjax.core.cup import spd_geometric_fit

    ds = load_dataset(a.dataset)
    X, W = np.asarray(ds.X), np.asarray(ds.W)
    idx = np.random.default_rng(a.seed).permutation(len(X))
    te, tr = idx[: a.test], idx[a.test:]
    sw, sx = W[tr].std(0), X[tr].std(0)
    units = np.r_[1e3, 1e3, 1e3, np.degrees(1), np.degrees(1), np.degrees(1)]

    def rmse(P):
        return (np.sqrt(((P - X[te]) ** 2).mean(0)) * units).round(3).tolist()

    def knn(q):
        d = (((W[tr] - q) / sw) ** 2).sum(1)
        return tr[np.argpartition(d, a.k)[: a.k]]

    Gam = np.asarray(jax.vmap(S.conjugate_force_map)(jnp.asarray(X)))
    Wc = np.einsum("nij,nj->ni", Gam, W)
    out = {}
    A = np.c_[W[tr], np.ones(len(tr))]
    out["global_affine"] = rmse(np.c_[W[te], np.ones(len(te))] @ np.linalg.lstsq(A, X[tr], rcond=None)[0])
    P_aff, P_phys, P_conj = [], [], []
    for q in W[te]:
        nb = knn(q)
        b = np.linalg.lstsq(np.c_[W[nb] - q, np.ones(a.k)], X[nb], rcond=None)[0]
        P_aff.append(b[-1])
        xm = X[nb].mean(0)
        for src, qq, acc in ((W, q, P_phys), (Wc, np.asarray(S.conjugate_force_map(jnp.asarray(xm))) @ q, P_conj)):
            wm = src[nb].mean(0)
            K = np.asarray(spd_geometric_fit(jnp.asarray((X[nb] - xm) / sx), jnp.asarray((src[nb] - wm) * sx))[0])
            acc.append(xm + np.linalg.solve(K, (qq - wm) * sx) * sx)
    out["local_affine_unconstrained"] = rmse(np.array(P_aff))
    out["local_spd_physical_W"] = rmse(np.array(P_phys))
    out["local_spd_conjugate_W"] = rmse(np.array(P_conj))
    Ax = np.c_[X[tr], np.ones(len(tr))]
    for name, src in (("physical", W), ("conjugate", Wc)):
        J = np.linalg.lstsq(Ax, src[tr], rcond=None)[0][:6].T * sx[None, :] * sx[:, None]
        out[f"jacobian_asymmetry_{name}"] = float(np.linalg.norm(J - J.T) / np.linalg.norm(J))
    if a.json:
        print(json.dumps(out, indent=2))
        return
    print(f"held-out RMSE on {a.dataset} (N = {len(X)}, {a.test} held out, k = {a.k}); x,y,z mm, rx,ry,rz deg")
    for k, v in out.items():
        print(f"  {k:32s} {v}")


if __name__ == "__main__":
    main()
