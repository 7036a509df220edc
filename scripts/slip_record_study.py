"""Where a collection's slip records sit against the plant's true seal, and why (docs/seal.md,
"How conservative the identified seal is").

    python scripts/slip_record_study.py [--dataset data/cup_dataset] [--plant-cup fitted]
        [--bend-deg 25] [--rate 2.0]

1. **Records.** The plant's true seal margin (N, :func:`cupjax.core.seal.margin` of the plant's own
   seal, ``cupjax.sim.scene.plant_seal``; evaluation only) of the collection's kept samples and of
   its slip records (the last wrench read before the vacuum saw the break), as quantiles, per face
   nearest to each record.
2. **Ripple.** The cup on the collection's fixture, bent about the lip's x axis at ``--rate``
   rad/s by flange targets streamed at the robot rate to a hand with the collection's lag
   (``CollectConfig.hand_tau``; as ``cupjax.sim.collect`` streams them),
   the plant's true seal margin read every physics step: its mean, and the spread within each
   robot period (max − min), against the same quantity read only at the robot's ticks, where the
   collection's slip record is taken.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cupjax


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=Path, default=None,
                    help="collection with its slip record (default: the shipped data/cup_dataset)")
    ap.add_argument("--plant-cup", choices=("analytic", "fitted"), default="fitted",
                    help="the plant cup law the collection came from (its true seal is the reference)")
    ap.add_argument("--bend-deg", type=float, default=25.0, help="bend of the ripple run (deg)")
    ap.add_argument("--rate", type=float, default=2.0, help="bending rate of the ripple run (rad/s; the collection's)")
    a = ap.parse_args(argv)
    if not 0 < a.bend_deg <= 45 or not 0 < a.rate <= 10:
        print(f"--bend-deg must lie in (0, 45] deg and --rate in (0, 10] rad/s, got {a.bend_deg}, {a.rate}",
              file=sys.stderr)
        return 2
    cupjax.configure()
    import jax.numpy as jnp
    import numpy as np

    from cupjax.core import seal as S
    from cupjax.core import seal_id, spatial
    from cupjax.io.datasets import read_dataset
    from cupjax.paths import shipped_dataset
    from cupjax.sim.collect import CollectConfig
    from cupjax.sim.cup_law import plant_cup_params
    from cupjax.sim.plant import MujocoPlant
    from cupjax.sim.scene import Scenario, plant_seal

    path = a.dataset or shipped_dataset()
    if not path.is_dir():
        print(f"--dataset: {path} is not a directory (a CupDataset checkpoint)", file=sys.stderr)
        return 2
    cup = plant_cup_params(a.plant_cup)
    true = plant_seal(cup)
    lk, ls = seal_id.seal_samples(read_dataset(path))
    q = (0.05, 0.25, 0.5, 0.75, 0.95)
    fm = np.asarray(S.face_margins(true, jnp.asarray(ls)))
    print(f"{path}: {len(lk)} kept, {len(ls)} slip records; the plant's seal {true}")
    print(f"  kept samples, true margin (N): min {float(np.min(np.asarray(S.margin(true, jnp.asarray(lk))))):.3f}")
    print("  slip records, true margin (N), quantiles " + "/".join(f"{x:g}" for x in q) + ": "
          + " ".join(f"{v:.3f}" for v in np.quantile(fm.min(1), q)))
    print("  | nearest face | records | median (N) | 10 % | 90 % |\n  |---|---|---|---|---|")
    near = fm.argmin(1)
    for f in np.unique(near):
        m = fm.min(1)[near == f]
        print(f"  | {f} | {len(m)} | {np.median(m):.3f} | {np.quantile(m, 0.1):.3f} | {np.quantile(m, 0.9):.3f} |")

    # 2. the ripple: stream a bend at the robot rate and read the true margin every physics step
    sc = Scenario(cup=cup, hand_tau=float(CollectConfig().hand_tau))  # the collection's hand lag
    plant = MujocoPlant(sc, fixture=True, settle=0.05)
    Ro, po = sc.nominal_object_pose()
    R_oc, p_oc = sc.nominal_contact_in_object()
    g_c1 = spatial.Pose(jnp.asarray(Ro @ R_oc), jnp.asarray(Ro @ p_oc + po))
    L = float(sc.gripper_length)

    def flange(X):
        g_c = spatial.pose_compose(g_c1, spatial.pose_inverse(spatial.deformation_pose(jnp.asarray(X))))
        return np.asarray(g_c.p - g_c.R[:, 2] * L), np.asarray(spatial.matrix_to_quat(g_c.R))

    X0 = np.array([0.0, 0.0, -0.015, 0.0, 0.0, 0.0])
    plant.robot.command(*flange(X0))
    plant.advance(0.3)
    n_tick = int(round(sc.robot_dt / sc.physics_dt))
    n = int(np.ceil(np.radians(a.bend_deg) / a.rate / sc.robot_dt))
    fine, ticks, spread = [], [], []
    for i in range(1, n + 1):
        X = X0 + np.r_[0.0, 0.0, 0.0, np.radians(a.bend_deg) * i / n, 0.0, 0.0]
        plant.robot.command(*flange(X))
        per = []
        for _ in range(n_tick):
            plant.advance(sc.physics_dt)
            per.append(plant.truth().seal_margin)
        if i > n // 3 and plant.truth().sealed:  # past the start transient
            fine += per
            ticks.append(per[-1])
            spread.append(max(per) - min(per))
    if not ticks:
        print("the seal broke before the ripple could be measured: lower --bend-deg", file=sys.stderr)
        return 1
    print(f"ripple: bend to {a.bend_deg:g}° at {a.rate:g} rad/s, targets every {sc.robot_dt * 1e3:g} ms, "
          f"physics {sc.physics_dt * 1e3:g} ms, hand lag {sc.hand_tau * 1e3:g} ms (the collection's), "
          f"cup damping {float(cup.damping_angular):g} N·m·s/rad")
    print(f"  true margin within a robot period: max − min median {np.median(spread):.3f} N, max {np.max(spread):.3f} N")
    print(f"  mean over every physics step {np.mean(fine):.3f} N; at the robot's ticks {np.mean(ticks):.3f} N "
          f"(the ticks read {np.mean(ticks) - np.mean(fine):+.3f} N from the mean)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
