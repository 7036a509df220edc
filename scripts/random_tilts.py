"""Random robustness check on the C MuJoCo plant (the main job's plant) through `run_tilt`.

Scenarios drawn like `cupjax sweep --random`: table offset U(−3, 3) mm, pad U(0, 10) mm,
mass ×U(0.8, 1.2), cup stiffness ×U(0.7, 1.3), sensor seed = index; wooden cube, 60° goal,
all defaults.  Prints one JSON line per run and the success fraction (|final − 60°| ≤ 1°,
no seal loss).  About 5–10 s per run on one core — the MJX sweep (`cupjax sweep`) is the
batched version of the same experiment.

    python scripts/random_tilts.py --n 40 --seed 0                                         # the default (fitted) plant
    python scripts/random_tilts.py --n 40 --seed 0 --plant-cup analytic --stiffness-from wrench   # the analytic plant
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from cupjax.config import configure


def main(argv=None) -> int:
    configure()  # float64 and the compile cache (importing cupjax changes no JAX setting)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40, help="number of random scenarios")
    ap.add_argument("--seed", type=int, default=0, help="scenario sampling seed")
    ap.add_argument("--plant-cup", choices=("analytic", "fitted"), default=None,
                    help="the plant's cup law (TiltConfig.plant_cup; default the library's, cup_law.DEFAULT_PLANT_CUP)")
    ap.add_argument("--stiffness-from", choices=("wrench", "deformation"), default=None,
                    help="where the controller's stiffness K comes from (TiltConfig.stiffness_from; default the main job's)")
    a = ap.parse_args(argv)
    chosen = {k: v for k, v in (("plant_cup", a.plant_cup), ("stiffness_from", a.stiffness_from)) if v is not None}
    from cupjax.experiments.config import TiltConfig
    from cupjax.experiments.tilt import run_tilt

    rng = np.random.default_rng(a.seed)
    ok = 0
    for i in range(a.n):
        kw = dict(table_offset_mm=float(rng.uniform(-3, 3)), pad_mm=float(rng.uniform(0, 10)),
                  mass_scale=float(rng.uniform(0.8, 1.2)), stiffness_scale=float(rng.uniform(0.7, 1.3)), seed=i)
        r = run_tilt(TiltConfig(**chosen, **kw))
        t, e = np.degrees(r.true_tilt), np.degrees(r.est_tilt)
        success = bool(abs(t[-1] - 60.0) <= 1.0 and r.sealed.all())
        ok += success
        print(json.dumps(dict(i=i, scenario={k: round(v, 3) for k, v in kw.items()}, final_deg=round(float(t[-1]), 3),
                              max_est_err_deg=round(float(np.nanmax(np.abs(e - t))), 3), sealed=bool(r.sealed.all()),
                              success=success)), flush=True)
    print(json.dumps(dict(scenarios=a.n, success_fraction=ok / a.n)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
