"""The height observer against the paper's method under the calibration errors (docs/results.md).

Runs the main job (`cupjax.experiments.tilt.run_tilt`, wooden cube, 60° goal) for every condition
(table offsets ±1–3 mm, foam pads 4–10 mm, cup stiffness 0.7/1.3, no error), several
sensor seeds, with ``init_height="observe"`` (the default) and ``"off"`` (the paper's
method), and prints a markdown table: final angle per seed (truth), max |estimation error|,
seal loss.  ``--json PATH`` keeps every run.  About 5–10 s per run on one core.

    python scripts/height_study.py --seeds 0 1 2 --json /tmp/height_study.json       # the default (fitted) plant
    python scripts/height_study.py --plant-cup analytic --stiffness-from wrench      # the analytic plant
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import numpy as np

from cupjax.config import configure

CONDITIONS = [
    ("no error", {}),
    ("table −3 mm", dict(table_offset_mm=-3.0)), ("table −2 mm", dict(table_offset_mm=-2.0)),
    ("table −1 mm", dict(table_offset_mm=-1.0)), ("table +1 mm", dict(table_offset_mm=1.0)),
    ("table +2 mm", dict(table_offset_mm=2.0)), ("table +3 mm", dict(table_offset_mm=3.0)),
    ("4 mm pad", dict(pad_mm=4.0)), ("8 mm pad", dict(pad_mm=8.0)), ("10 mm pad", dict(pad_mm=10.0)),
    ("stiffness ×0.7", dict(stiffness_scale=0.7)), ("stiffness ×1.3", dict(stiffness_scale=1.3)),
]


def main(argv=None) -> int:
    configure()  # float64 and the compile cache (importing cupjax changes no JAX setting)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="sensor-noise seeds")
    ap.add_argument("--modes", nargs="+", default=["off", "observe"], help="init_height modes to compare")
    ap.add_argument("--json", default=None, help="write every run's numbers here (JSON)")
    ap.add_argument("--conditions", nargs="+", default=None, metavar="NAME",
                    help="only these conditions, by name (default: all): " + ", ".join(f"'{n}'" for n, _ in CONDITIONS))
    ap.add_argument("--plant-cup", choices=("analytic", "fitted"), default=None,
                    help="the plant's cup law (TiltConfig.plant_cup; default the library's, cup_law.DEFAULT_PLANT_CUP)")
    ap.add_argument("--stiffness-from", choices=("wrench", "deformation"), default=None,
                    help="where the controller's stiffness K comes from (TiltConfig.stiffness_from; default the main job's)")
    a = ap.parse_args(argv)
    names = [n for n, _ in CONDITIONS]
    unknown = [c for c in (a.conditions or []) if c not in names]
    if unknown:
        ap.error(f"--conditions: unknown {', '.join(map(repr, unknown))}; choose from {', '.join(map(repr, names))}")
    conditions = [c for c in CONDITIONS if a.conditions is None or c[0] in a.conditions]
    chosen = {k: v for k, v in (("plant_cup", a.plant_cup), ("stiffness_from", a.stiffness_from)) if v is not None}
    from tqdm import tqdm

    from cupjax.experiments.config import TiltConfig
    from cupjax.experiments.tilt import run_tilt

    rows = []
    bar = tqdm(total=len(conditions) * len(a.seeds) * len(a.modes), unit="run")
    cup = None
    for name, kw in conditions:
        for mode in a.modes:
            for seed in a.seeds:
                bar.set_postfix_str(f"{name} {mode} seed {seed}")
                r = run_tilt(TiltConfig(init_height=mode, seed=seed, **chosen, **kw), cup=cup)
                t, e = np.degrees(r.true_tilt), np.degrees(r.est_tilt)
                rows.append(dict(condition=name, mode=mode, seed=seed, final_deg=float(t[-1]),
                                 max_est_err_deg=float(np.nanmax(np.abs(e - t))), seal_lost=bool(not r.sealed.all()),
                                 height_mm=(r.height[-1] * 1e3).tolist() if len(r.height) else None))
                bar.update(1)
    bar.close()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    print(f"\ncommit {commit}, seeds {a.seeds}; final angle per seed (max |est. error|), ! = seal lost\n")
    print("| condition | " + " | ".join(f"`{m}`" for m in a.modes) + " |")
    print("|---|" + "---|" * len(a.modes))
    for name, _ in conditions:
        cells = []
        for mode in a.modes:
            rs = [r for r in rows if r["condition"] == name and r["mode"] == mode]
            f = " / ".join(f"{r['final_deg']:.2f}" + ("!" if r["seal_lost"] else "") for r in rs)
            ok = all(abs(r["final_deg"] - 60) <= 1 and not r["seal_lost"] for r in rs)
            cells.append(f"{'**' if ok else ''}{f}{'**' if ok else ''} ({max(r['max_est_err_deg'] for r in rs):.2f}°)")
        print(f"| {name} | " + " | ".join(cells) + " |")
    for mode in a.modes:
        rs = [r for r in rows if r["mode"] == mode]
        n_ok = sum(abs(r["final_deg"] - 60) <= 1 and not r["seal_lost"] for r in rs)
        print(f"\n`{mode}`: {n_ok}/{len(rs)} runs within 1° without seal loss")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(dict(commit=commit, rows=rows), fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
