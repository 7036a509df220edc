"""Replay every paper hardware run through the estimator and print markdown tables.

    python scripts/replay_all.py [--runs ../shared/data/paper-hardware/runs] [--out FILE.md]
                                 [--estimators energy paper fit] [--json FILE.json]
    python scripts/replay_all.py --results docs/replay_results.md   # against the paper's measured angles
    python scripts/replay_all.py --results FILE.md --stiffness-from deformation   # K from the deformation-space neighbours

Table 1: per run, the paper's recorded final tilt and, per estimator mode, our final
tilt and the largest per-step |ours − paper's| (deg).  Table 2: frame/unit evidence read
off each log (``docs/replay.md`` §Hardware logs): the first robot pose against the task's
``actual_start`` (mm), the height of the flange above the block's top face at step 0
(mm), how far the paper's estimated pivot corners move during the run (mm), the largest
robot–wrench header-stamp gap (ms), and the hand's total rotation (deg).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from cupjax.config import configure

REPO = Path(__file__).resolve().parents[1]
HW = REPO.parent / "shared" / "data" / "paper-hardware"


def task_for(run: str) -> str:
    """The task file of a run (README of the hardware data)."""
    if run.startswith("heavy"):
        return "task_heavy.json"
    if run.startswith("normal_contact"):
        return f"task_{run}.json"
    if run.startswith("openloop"):
        return "task_openloop.json"
    return "task_normal.json"


def evidence(tf, run) -> dict:
    """Frame facts of one loaded run (numbers for docs/replay.md)."""
    import jax.numpy as jnp

    from cupjax.core import spatial as sp

    out = {"dt_median_s": float(np.median(np.diff(run.t))) if run.steps > 1 else None}
    fn = np.percentile(np.linalg.norm(run.wrench[:, :3], axis=1), 90)
    out["lever_mm"] = float(np.percentile(np.linalg.norm(run.wrench[:, 3:], axis=1), 90) / fn * 1e3)
    if not run.has_pose:
        return out
    task = tf.task
    top = 2 * float(task.half_sizes[2])
    out["start_minus_actual_start_mm"] = run.meta.get("start_minus_actual_start_mm")
    out["flange_above_top_mm"] = float(run.hand_p[0, 2] - top) * 1e3
    Ro = np.asarray(sp.quat_to_matrix(jnp.asarray(run.paper_q)))
    pts = np.einsum("nij,cj->nci", Ro, np.asarray(task.env_points)) + run.paper_p[:, None]  # (N, nc, 3)
    out["pivot_drift_mm"] = float(np.max(np.linalg.norm(pts - pts[:1], axis=-1))) * 1e3
    out["stamp_gap_ms"] = run.meta["max_stamp_gap_robot_wrench_s"] * 1e3
    R = np.asarray(sp.quat_to_matrix(jnp.asarray(run.hand_q)))
    out["hand_z0"] = R[0, :, 2].round(3).tolist()
    out["hand_rotation_deg"] = float(np.degrees(np.linalg.norm(np.asarray(sp.so3_log(jnp.asarray(R[-1] @ R[0].T))))))
    rv = np.asarray(sp.so3_log(jnp.asarray(R[-1] @ R[0].T)))
    out["hand_rotation_axis"] = (rv / max(np.linalg.norm(rv), 1e-12)).round(3).tolist()
    return out


def statics_fit(tf, run) -> dict:
    """Where along the tool axis is the recorded moment taken?  With the paper's angles θ
    (> 3°, only the pivot edge on the table), the moment about the pivot edge of the
    recorded wrench (tool axes, moment about flange + s·z) must balance gravity's,
    ``m g (lx sin θ − lz cos θ)``; fit s (mm) by least squares (scale fixed to 1)."""
    import jax.numpy as jnp

    from cupjax.core import spatial as sp

    task = tf.task
    m, (lx, _, lz) = float(task.mass), np.asarray(task.half_sizes)
    R = np.asarray(sp.quat_to_matrix(jnp.asarray(run.hand_q)))
    F = np.einsum("nij,nj->ni", R, run.wrench[:, :3])
    T = np.einsum("nij,nj->ni", R, run.wrench[:, 3:])
    th = np.asarray(R_paper_tilt(task, run))
    tg = m * 9.81 * (lx * np.sin(th) - lz * np.cos(th))
    sel = th > np.radians(3.0)
    pivot = np.array([lx, 0.0, 0.0])

    def moment(s):
        return (T + np.cross(run.hand_p + s * R[:, :, 2] - pivot, F))[:, 1]

    ss = np.arange(0.0, 0.2, 5e-4)
    rms = np.array([np.sqrt(np.mean((moment(s)[sel] - tg[sel]) ** 2)) for s in ss])
    i = int(np.argmin(rms))
    M = moment(0.124)[sel]
    return {"s_mm": ss[i] * 1e3, "rms_Nmm": rms[i] * 1e3, "tau_g_min_Nmm": tg[sel].min() * 1e3,
            "tau_g_max_Nmm": tg[sel].max() * 1e3, "scale_at_124": float(M @ tg[sel] / (M @ M))}


#: what the paper measured by hand (§7.4): the metal block's actual final angle over 10 runs
#: (deg, mean and standard deviation); the calibration-error runs are not among the bags here
MEASURED = {"heavy": (62.19, 2.11)}
GROUPS = [("heavy", "metal block, `heavy_1..11`", lambda n: n.startswith("heavy")),
          ("contact", "wooden cube, `normal_contact1..6`", lambda n: n.startswith("normal_contact")),
          ("fast", "wooden cube, fast, `normal_fast_*`", lambda n: n.startswith("normal_fast")),
          ("largedeform", "wooden cube, large deformation, `normal_largedeform_*`",
           lambda n: n.startswith("normal_largedeform"))]
#: the estimators of the results table: (column label, estimation QP mode, height observer)
VARIANTS = [("energy", "energy", False), ("energy + observer (online, as the controller)", "energy", True),
            ("fit", "fit", False)]


RESULTS_HEADER = """## Replay against the paper's measured angles

Every closed-loop run of `../shared/data/paper-hardware/runs/` through three estimators with one
set of defaults (no per-run setting): `energy` (the library's estimation QP, as `cupjax replay`),
`energy + observer` (the controller's online estimator: the same QP with the height observer,
`cupjax replay --observer`) and `fit` (our reading of the paper's hardware code). "max step": the
largest change of the estimate between two steps; "max |Δ paper|": the largest |ours − the
paper's logged estimate| along the run, the log taken one step late (`docs/replay.md` §Timing).
The truth is the paper's hand measurement (§7.4: metal block, 10 runs); the paper gives none for
the wooden cube's final angles. Why the estimates end where they do: `docs/replay.md`
§ "Against the measured angles". Regenerate (about 9 minutes on the shared 2-core x86_64 VM at a load average of ≈ 15):

    python scripts/replay_all.py --results docs/replay_results.md
    python scripts/replay_diagnosis.py --axes >> docs/replay_results.md    # § Diagnosis (≈ 6 minutes)

"""


def results_table(summaries: dict, variants=VARIANTS) -> str:
    """Markdown for docs/replay_results.md: per run the final estimates and the paper's logged
    final; per group mean ± sample sd of the finals, against the measured truth where the paper
    gives one, the largest step-to-step change and the largest |ours − paper's| along the run
    (the paper's log compared one step late, docs/replay.md §Timing)."""
    labels = [v[0] for v in variants]
    head = ("| run | paper's logged final (°) | " + " | ".join(f"{lab}: final (°) / max step (°) / max \\|Δ paper\\| (°)"
                                                              for lab in labels) + " |")
    lines = [head, "|" + "---|" * (2 + len(labels))]
    closed = {n: s for n, s in summaries.items() if s[labels[0]]["pose_available"]}
    for n, s in closed.items():
        cells = [f"{s[lab]['estimated_final_angle_deg']:.2f} / {s[lab]['max_step_jump_deg']:.2f} / "
                 f"{s[lab]['max_abs_difference_lagged_deg']:.2f}" for lab in labels]
        lines.append(f"| {n} | {s[labels[0]]['paper_final_angle_deg']:.2f} | " + " | ".join(cells) + " |")
    lines += ["", "| group | runs | measured truth (°) | paper's logged final (°) | "
              + " | ".join(f"{lab}: final mean ± sd (°), mean − truth, max step, max \\|Δ paper\\|" for lab in labels)
              + " |", "|" + "---|" * (4 + len(labels))]
    for key, title, sel in GROUPS:
        names = [n for n in closed if sel(n)]
        if not names:
            continue
        pap = np.array([closed[n][labels[0]]["paper_final_angle_deg"] for n in names])
        truth = MEASURED.get(key)
        cells = []
        for lab in labels:
            fin = np.array([closed[n][lab]["estimated_final_angle_deg"] for n in names])
            jump = max(closed[n][lab]["max_step_jump_deg"] for n in names)
            dev = max(closed[n][lab]["max_abs_difference_lagged_deg"] for n in names)
            sd = fin.std(ddof=1) if fin.size > 1 else 0.0
            bias = f"{fin.mean() - truth[0]:+.2f}" if truth else "–"
            cells.append(f"{fin.mean():.2f} ± {sd:.2f} (range {fin.min():.2f}–{fin.max():.2f}), {bias}, {jump:.2f}, {dev:.2f}")
        tr = f"{truth[0]:.2f} ± {truth[1]:.2f}" if truth else "not measured"
        lines.append(f"| {title} | {len(names)} | {tr} | {pap.mean():.2f} ± {pap.std(ddof=1) if pap.size > 1 else 0:.2f} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines)


def R_paper_tilt(task, run):
    from cupjax.experiments.replay import paper_tilt

    return paper_tilt(task, run)


def main(argv=None) -> int:
    configure()  # float64 and the compile cache (importing cupjax changes no JAX setting)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, default=HW / "runs", help="folder of the paper's run bags")
    ap.add_argument("--tasks", type=Path, default=HW / "tasks", help="folder of the paper's task JSON files")
    ap.add_argument("--dataset", type=Path, default=HW / "calibration" / "cup_calibration.json",
                    help="cup calibration JSON (mm, N·mm)")
    ap.add_argument("--estimators", nargs="+", default=["energy", "paper", "fit"], help="estimator modes")
    ap.add_argument("--k", type=int, default=20, help="neighbours of the local cup model (count)")
    ap.add_argument("--stiffness-from", choices=("wrench", "deformation"), default="wrench",
                    help="where the cup model's stiffness K comes from (docs/cup_model.md, 'Where K comes from')")
    ap.add_argument("--out", type=Path, default=None, help="also write the markdown here")
    ap.add_argument("--json", type=Path, default=None, help="also write all summaries as JSON here")
    ap.add_argument("--results", type=Path, default=None,
                    help="write the estimator comparison against the paper's measured angles (the table of "
                         "docs/replay_results.md: energy, energy + height observer, fit) to this markdown file")
    ap.add_argument("--study", action="store_true",
                    help="also compare wrench conventions (sign ±1, moment about the lip or the flange) and the "
                         "start alignment, energy mode, over the closed-loop runs")
    ap.add_argument("--statics", action="store_true",
                    help="also fit, per run, the distance along the tool axis of the point the recorded moment "
                         "is about, from the block's moment balance about the pivot edge (paper's angles)")
    a = ap.parse_args(argv)
    if not a.runs.is_dir():
        print(f"replay_all: {a.runs} not found (the paper's hardware data is not present)", file=sys.stderr)
        return 2
    import jax.numpy as jnp
    from tqdm import tqdm

    from cupjax.cli.replay import load_cup
    from cupjax.core.task import load_task_file
    from cupjax.experiments.replay import cup_wrench, load_bag_run, replay_run

    cup = load_cup(a.dataset, a.k, a.stiffness_from)
    bags = sorted(a.runs.glob("*.bag"))
    if a.results is not None:
        res: dict = {}
        for bag in tqdm(bags, desc="results", unit="run"):
            tf = load_task_file(a.tasks / task_for(bag.stem))
            run = load_bag_run(bag, tf)
            res[bag.stem] = {lab: replay_run(tf, cup, run, estimator=m, observe=o) for lab, m, o in VARIANTS}
        text = RESULTS_HEADER + results_table(res)
        print(text)
        a.results.write_text(text + "\n")
        if a.json:
            a.json.write_text(json.dumps(res, indent=1))
        return 0
    rows, ev, summaries = [], [], {}
    for bag in tqdm(bags, desc="replay", unit="run"):
        tf = load_task_file(a.tasks / task_for(bag.stem))
        run = load_bag_run(bag, tf)
        res = {m: replay_run(tf, cup, run, estimator=m) for m in a.estimators}
        summaries[bag.stem] = res
        first = res[a.estimators[0]]
        e = evidence(tf, run)
        ev.append((bag.stem, e))
        if not run.has_pose:
            rows.append(f"| {bag.stem} | {task_for(bag.stem)} | {run.steps} | no pose in log | "
                        + " | ".join("–" for _ in a.estimators for _ in (0, 1)) + " |")
            continue
        cells = []
        for m in a.estimators:
            cells += [f"{res[m]['estimated_final_angle_deg']:.2f}", f"{res[m]['max_abs_difference_deg']:.2f}"]
        rows.append(f"| {bag.stem} | {task_for(bag.stem)} | {run.steps} | {first['paper_final_angle_deg']:.2f} | "
                    + " | ".join(cells) + " |")
    head = "| run | task | steps | paper's recorded final (°) | " + " | ".join(
        f"ours `{m}` final (°) | `{m}` max \\|Δ\\| (°)" for m in a.estimators) + " |"
    sep = "|" + "---|" * (4 + 2 * len(a.estimators))
    lines = [head, sep] + rows
    # mean over closed-loop runs
    closed = [s for s in summaries.values() if s[a.estimators[0]]["pose_available"]]
    if closed:
        cells = []
        for m in a.estimators:
            fin = np.array([s[m]["estimated_final_angle_deg"] - s[m]["paper_final_angle_deg"] for s in closed])
            mx = np.array([s[m]["max_abs_difference_deg"] for s in closed])
            cells += [f"Δ mean {fin.mean():+.2f} (sd {fin.std():.2f})", f"median {np.median(mx):.2f}"]
        lines.append(f"| **{len(closed)} closed-loop runs** | | | | " + " | ".join(cells) + " |")
    lines += ["", "| run | start − actual_start (mm) | flange above block top (mm) | paper's pivot drift (mm) | "
              "max robot–wrench stamp gap (ms) | median step (s) | p90\\|τ\\|/p90\\|f\\| (mm) | hand rotation (°) about |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, e in ev:
        if "flange_above_top_mm" not in e:
            lines.append(f"| {name} | – | – | – | – | {e['dt_median_s']:.3f} | {e['lever_mm']:.1f} | – | – |")
            continue
        lines.append(f"| {name} | {e['start_minus_actual_start_mm']} | {e['flange_above_top_mm']:.2f} | "
                     f"{e['pivot_drift_mm']:.3f} | {e['stamp_gap_ms']:.1f} | {e['dt_median_s']:.3f} | {e['lever_mm']:.1f} | "
                     f"{e['hand_rotation_deg']:.1f} | {e['hand_rotation_axis']} |")
    if a.study:
        lines += ["", "| wrench sign | moment about | align start | median max \\|Δ\\| (°) | mean final Δ (°) | "
                  "QP failures | p95 \\|τ\\| at C (N·mm) | kNN extrapolated (%) |", "|---|---|---|---|---|---|---|---|"]
        for sign, point, align in [(1.0, "lip", True), (1.0, "lip", False), (-1.0, "lip", True),
                                   (1.0, "flange", True), (-1.0, "flange", True)]:
            mx, fin, nf, taus, ext = [], [], 0, [], []
            for bag in bags:
                tf = load_task_file(a.tasks / task_for(bag.stem))
                run = load_bag_run(bag, tf)
                if not run.has_pose:
                    continue
                r = replay_run(tf, cup, run._replace(wrench_point=point), estimator="energy",
                               align_start=align, wrench_sign=sign)
                mx.append(r["max_abs_difference_deg"])
                fin.append(r["estimated_final_angle_deg"] - r["paper_final_angle_deg"])
                nf += r["qp_failures"]
                W = cup_wrench(tf.task, run._replace(wrench_point=point), sign)
                taus.append(np.abs(W[:, 3:]).max(1))
                ext.append(np.asarray(cup.local_fit_info(jnp.asarray(W)).extrapolated))
            lines.append(f"| {sign:+.0f} | {point} | {align} | {np.median(mx):.2f} | {np.mean(fin):+.2f} | {nf} | "
                         f"{1e3 * np.percentile(np.concatenate(taus), 95):.1f} | {100 * np.mean(np.concatenate(ext)):.1f} |")
    if a.statics:
        lines += ["", "| run | moment point from the flange (mm) | rms moment residual (N·mm) | "
                  "gravity moment range (N·mm) | scale at 124 mm |", "|---|---|---|---|---|"]
        for bag in bags:
            tf = load_task_file(a.tasks / task_for(bag.stem))
            run = load_bag_run(bag, tf)
            if run.has_pose:
                st = statics_fit(tf, run)
                lines.append(f"| {bag.stem} | {st['s_mm']:.1f} | {st['rms_Nmm']:.1f} | "
                             f"{st['tau_g_min_Nmm']:.0f} … {st['tau_g_max_Nmm']:.0f} | {st['scale_at_124']:.2f} |")
    text = "\n".join(lines)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")
    if a.json:
        a.json.write_text(json.dumps({"summaries": summaries, "evidence": dict(ev)}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
