"""The QPs ADMM leaves unsolved in a simulated tilt, captured and examined (docs/plant.md §3c,
"Where the stiffness comes from"; docs/estimation_control.md §6, "Polishing").

    python scripts/boxosqp_failures.py [--plant-cup fitted] [--stiffness-from deformation] [--seed 0]
        [--block wood] [--limit 6] [--no-polish] [--save FILE.npz]

Runs ``cupjax tilt``'s closed loop with those options (the other settings the main job's; with
``--no-polish`` its BoxOSQP runs ADMM alone, without the polish and the interior-point fallback), records every reduced problem
(``cupjax.core.qp_backends.Reduced``: ``min ½zᵀHz + gᵀz``, ``lr ≤ Gz ≤ ur``, in the equilibrated
units BoxOSQP is given them) on which ADMM alone (BoxOSQP without polishing) ends not SOLVED,
and for up to ``--limit`` of them prints: the size, the condition number of H, what CVXOPT's
interior point says of the same problem (status, optimal cost, rows within 1e-5 of their bound),
ADMM restarted cold with 4000 and 20 000 iterations (status, iterations, cost, largest row
violation), and the polished point of the 4000-iteration run (``qp_backends.polish``: status,
cost, violation).  The capture wraps ``BoxOSQPBackend.run`` with a host callback (one ADMM run
beside the loop's own); nothing of the controller changes.  ``--save`` writes the first captured
problem (H, g, G, lr, ur) to an npz file.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import cupjax


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--plant-cup", choices=("analytic", "fitted"), default="fitted", help="the plant's cup law")
    ap.add_argument("--stiffness-from", choices=("wrench", "deformation"), default="deformation",
                    help="where the controller's cup stiffness K comes from")
    ap.add_argument("--block", choices=("wood", "metal"), default="wood", help="the block")
    ap.add_argument("--seed", type=int, default=0, help="sensor-noise seed (integer)")
    ap.add_argument("--limit", type=int, default=6, help="unsolved QPs examined (count)")
    ap.add_argument("--no-polish", action="store_true", help="the loop's BoxOSQP runs ADMM alone (no polish, no interior-point fallback)")
    ap.add_argument("--save", default=None, help="npz file for the first captured problem")
    a = ap.parse_args(argv)
    if not 1 <= a.limit <= 100:
        print(f"--limit must lie in [1, 100] (count), got {a.limit}", file=sys.stderr)
        return 2
    cupjax.configure()
    import cvxopt
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cupjax.core import qp_backends as QB
    from cupjax.experiments.config import TiltConfig
    from cupjax.experiments.tilt import run_tilt

    saved: list[dict] = []
    run0 = QB.BoxOSQPBackend.run

    def run(self, red, init):
        admm_alone = dataclasses.replace(self, polish="never", fallback="none")
        z, y, status, it = run0(admm_alone if a.no_polish else self, red, init)
        status_admm = run0(admm_alone, red, init)[2]

        def keep(H, g, G, lr, ur, st, n):
            if int(st) != 1:
                saved.append(dict(H=np.asarray(H), g=np.asarray(g), G=np.asarray(G), lr=np.asarray(lr),
                                  ur=np.asarray(ur), status=int(st), iters=int(n)))

        jax.debug.callback(keep, *QB.equilibrate(red)[:5], status_admm, it)  # the problem as BoxOSQP gets it
        return z, y, status, it

    QB.BoxOSQPBackend.run = run
    try:
        cfg = TiltConfig(block=a.block, plant_cup=a.plant_cup, stiffness_from=a.stiffness_from, seed=a.seed)
        s = run_tilt(cfg).summary()
    finally:
        QB.BoxOSQPBackend.run = run0
    print(f"tilt: final {s['final_angle_deg']:.2f}°, estimate {s['estimated_final_angle_deg']:.2f}°, "
          f"{s['qp_failures']} QP failures; {len(saved)} problems ADMM alone leaves not SOLVED "
          f"(statuses {sorted({q['status'] for q in saved})})")
    if a.save and saved:
        np.savez(a.save, **{k: saved[0][k] for k in ("H", "g", "G", "lr", "ur")})
        print(f"wrote {a.save}")
    cvxopt.solvers.options["show_progress"] = False
    print("\n| # | variables | rows | cond(H) | CVXOPT | CVXOPT cost | active rows | BoxOSQP in the loop | "
          "cold, 4000 it: status, iterations, cost, violation | cold, 20 000 it: status, iterations, cost, violation | "
          "4000 it polished: status, cost, violation |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for i, q in enumerate(saved[:a.limit]):
        H, g, G, lr, ur = q["H"], q["g"], q["G"], q["lr"], q["ur"]
        Hs = 0.5 * (H + H.T)
        ev = np.linalg.eigvalsh(Hs)
        fu, fl = np.abs(ur) < QB.BIG, np.abs(lr) < QB.BIG
        Gi, hi = np.vstack([G[fu], -G[fl]]), np.concatenate([ur[fu], -lr[fl]])
        ref = cvxopt.solvers.qp(cvxopt.matrix(Hs), cvxopt.matrix(g), cvxopt.matrix(Gi), cvxopt.matrix(hi))
        zr = np.array(ref["x"]).ravel()
        def cost(z, Hs=Hs, g=g):
            return float(0.5 * z @ Hs @ z + g @ z)

        def viol(z, Gi=Gi, hi=hi):
            return max(0.0, float(np.max(Gi @ z - hi)))

        cells, pol = [], ""
        for iters in (4000, 20000):
            sol = QB.BoxOSQPBackend(maxiter=iters).solver().run(
                None, params_obj=(jnp.asarray(H), jnp.asarray(g)), params_eq=jnp.asarray(G),
                params_ineq=(jnp.asarray(lr), jnp.asarray(ur)))
            z = np.asarray(sol.params.primal[0])
            cells.append(f"{int(sol.state.status)}, {int(sol.state.iter_num)}, {cost(z):.6g}, {viol(z):.1e}")
            if iters == 4000:
                zp, _, st = QB.polish(jnp.asarray(H), jnp.asarray(g), jnp.asarray(G), jnp.asarray(lr),
                                      jnp.asarray(ur), sol.params.primal[0], sol.params.dual_eq, sol.state.status, 1e-8)
                zp = np.asarray(zp)
                pol = f"{int(st)}, {cost(zp):.6g}, {viol(zp):.1e}"
        cells.append(pol)
        print(f"| {i} | {H.shape[0]} | {G.shape[0]} | {ev[-1] / max(ev[0], 1e-300):.3g} | {ref['status']} | "
              f"{cost(zr):.6g} | {int(np.sum(np.abs(Gi @ zr - hi) < 1e-5))} | ADMM status {q['status']}, "
          f"{q['iters']} it | "
              + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
