"""Why the estimator ends where it does on the paper's hardware runs: one row per run, the
final tilt each independent channel of information gives (deg), for docs/replay.md
§ "Against the measured angles".

    python scripts/replay_diagnosis.py [--runs heavy_1 heavy_2 ...] [--axes] [--json FILE]
    python scripts/replay_diagnosis.py --axes >> docs/replay_results.md   # its § Diagnosis
    python scripts/replay_diagnosis.py --friction       # the pivot's friction (docs/replay.md)

Channels (all at the last recorded step, the paper's measured truth for the metal block being
62.19° ± 2.11°):

* ``energy``: the library's estimation QP as replayed by default (`cupjax replay`).
* ``twist share``: the fraction of that QP's curvature along the one free direction (the
  rotation about the pivot edge), ``nᵀJ_XᵀKJ_Xn``, that comes from the cup's torsion row,
  median over the run: the local model gives torsion, unexcited in every neighbourhood of the
  calibration, 10³ × the neighbourhood's typical stiffness (``LocalLinearCup`` "rigid").
* ``energy, measured torsion``: the same QP with the torsion stiffness replaced by the one the
  calibration measures (least squares of τ_z on X over all 1357 samples, N·m/rad), so that the
  translation and bending rows carry the estimate.
* ``translation``: the tilt at which the geometric cup-tip position (recorded hand pose, tool
  length 124 mm + the start alignment's δ) is nearest the cup model's X'(W), per step; no QP.
* ``statics``: the tilt at which gravity's moment about the pivot edge balances the recorded
  wrench's, moment taken ``--moment-point-mm`` along the tool axis (the median of
  ``replay_all.py --statics``); no cup model.
* ``shear at 62°``: the cup-tip shear X_x (mm, C axes) the nominal geometry needs at the last
  step if the block were at the measured 62.19°, beside the cup model's X'_x from the recorded
  wrench there.
* ``fit, axes turned``: the ``fit`` QP with the recorded wrench turned 180° about the tool y axis
  (the convention that makes the model's reading at rest agree with the geometry, ``--axes``):
  final tilt and the largest |ours − the paper's log| (log one step late).
* ``bend at rest``: |bending| (deg) the cup model reads from the first wrench, where the
  geometry (block at rest, hand turned ≈ 1°) says ≈ 1°.

``--friction`` (this table only): per run, the friction ratio |F_t|/F_n the table must supply at the pivot edge
to hold the block, from the recorded wrench alone (turned into world axes by the recorded hand
orientation; the table force is ``m g ẑ + R_h f``, no cup model), over the steps where the
paper's tilt is 3–15° (median) and over the run (max, last step); and the translation channel
of the last step with the pivot free to slide along world x (θ and the slide s fitted together
on a grid, −5…90° × −5…25 mm), beside the sticking-pivot one.

``--axes``: a second table over the 17 metal-block and contact runs: the recorded wrench's axes
turned by a candidate rotation before the cup model reads it, and what the model then says at
rest (step 0: identical geometry on every run of a task) — the median and largest bending, the
spread of the compression over the metal-block runs — and, over the steps with the paper's tilt
above 30°, the mean bending error (rx, ry) against the geometry at the paper's tilt.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
HW = REPO.parent / "shared" / "data" / "paper-hardware"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", default=[f"heavy_{i}" for i in range(1, 12)], help="run names (bag stems)")
    ap.add_argument("--moment-point-mm", type=float, default=139.5,
                    help="distance of the recorded moment's reference point from the flange along the tool axis (mm)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    ap.add_argument("--axes", action="store_true", help="also tabulate candidate wrench-axis conventions (see above)")
    ap.add_argument("--friction", action="store_true",
                    help="only tabulate the pivot's friction ratio and the translation channel with a sliding pivot (see above)")
    a = ap.parse_args(argv)
    if not HW.is_dir():
        print(f"replay_diagnosis: {HW} not found (the paper's hardware data is not present)", file=sys.stderr)
        return 2
    import jax
    import jax.numpy as jnp

    sys.path.insert(0, str(REPO / "scripts"))
    from replay_all import task_for

    from cupjax.config import configure
    from cupjax.core import estimate as E
    from cupjax.core import spatial as sp
    from cupjax.core import system as S
    from cupjax.core.cup import LocalLinearCup
    from cupjax.experiments.replay import paper_tilt, replay_run, replay_scan, start_offset
    from cupjax.io.datasets import read_paper_json

    configure()  # float64 and the compile cache (importing cupjax changes no JAX setting)

    ds = read_paper_json(HW / "calibration" / "cup_calibration.json")
    cup = LocalLinearCup.fit(ds, k=20)
    if a.friction:
        friction_table(HW, cup, task_for, a.runs)
        return 0
    X, Wd = np.asarray(ds.X), np.asarray(ds.W)
    k_t = float(np.linalg.lstsq(np.c_[X, np.ones(len(X))], Wd[:, 5], rcond=None)[0][5])  # N·m/rad

    @dataclass(frozen=True)
    class TorsionCup:
        """The local model with the torsion row/column replaced by a measured stiffness."""

        base: LocalLinearCup
        k_t: jnp.ndarray

        def local_fit(self, W):
            K, Xk = self.base.local_fit(W)
            K = K.at[..., 5, :].set(0.0).at[..., :, 5].set(0.0).at[..., 5, 5].set(self.k_t)
            return K, Xk

    jax.tree_util.register_dataclass(TorsionCup, data_fields=["base", "k_t"], meta_fields=[])
    tcup = TorsionCup(cup, jnp.asarray(k_t))

    def tilted(task, th):
        lx, lz = task.half_sizes[0], task.half_sizes[2]
        piv = jnp.array([lx, 0.0, 0.0])
        R = sp.so3_exp(jnp.stack([0.0, th, 0.0]))
        return sp.Pose(R, piv + R @ (jnp.array([0.0, 0.0, lz]) - piv))

    ths = jnp.radians(jnp.arange(-5.0, 90.0, 0.1))
    geo = jax.jit(jax.vmap(lambda task, p, q, th: S.deformation(task, tilted(task, th), sp.pose_from_quat(p, q)),
                           (None, None, None, 0)))
    rows = []
    for name in a.runs:
        tf, task, run, W, hp, hq, R = load_run(HW, name, task_for)
        d = start_offset(task, cup, hp[0], hq[0], W[0])
        hpa = hp + R @ d
        base = replay_run(tf, cup, run)
        rank = E.env_velocity_rank(task)
        tr = jax.device_get(replay_scan(task, cup, E.EstimatorWeights(), jnp.asarray(hpa), jnp.asarray(hq),
                                        jnp.asarray(W), eq_rank=rank))
        trt = jax.device_get(replay_scan(task, tcup, E.EstimatorWeights(), jnp.asarray(hpa), jnp.asarray(hq),
                                         jnp.asarray(W), eq_rank=rank))
        # torsion share of the QP's curvature along the free direction, per step
        shares, k_rz, comp = [], [], []
        for t in range(1, run.steps):
            go = sp.pose_from_quat(jnp.asarray(tr.g_o_p[t - 1]), jnp.asarray(tr.g_o_q[t - 1]))
            gh = sp.pose_from_quat(jnp.asarray(hpa[t - 1]), jnp.asarray(hq[t - 1]))
            J = np.asarray(E.deformation_and_jacobian(task, go, gh)[1][:, :6])
            piv = np.array([float(task.half_sizes[0]), 0.0, 0.0])
            n = np.r_[np.cross([0.0, 1.0, 0.0], np.asarray(go.p) - piv), [0.0, 1.0, 0.0]]
            K = np.asarray(cup.local_fit(jnp.asarray(W[t]))[0])
            Ks = 0.5 * (K + K.T)
            Jn = J @ n
            shares.append(Jn[5] ** 2 * Ks[5, 5] / (Jn @ Ks @ Jn))
            k_rz.append(Ks[5, 5])
            comp.append(abs(Jn[5]) / np.linalg.norm(Jn[3:]))
        # translation channel at the last step
        Xk = np.asarray(cup.local_fit(jnp.asarray(W))[1])
        Xg = np.asarray(geo(task, jnp.asarray(hpa[-1]), jnp.asarray(hq[-1]), ths))
        th_tr = float(np.degrees(ths[np.argmin(np.linalg.norm(Xg[:, :3] - Xk[-1, :3], axis=1))]))
        # statics channel at the last step
        m, (lx, _, lz) = float(task.mass), np.asarray(task.half_sizes)
        s = a.moment_point_mm * 1e-3
        F, T = R[-1] @ run.wrench[-1, :3], R[-1] @ run.wrench[-1, 3:]
        M = (T + np.cross(hp[-1] + s * R[-1][:, 2] - np.array([lx, 0.0, 0.0]), F))[1]
        th_st = float(np.degrees(np.arcsin(np.clip(M / (m * S.GRAVITY * np.hypot(lx, lz)), -1, 1)) + np.arctan2(lz, lx)))
        bend0 = float(np.degrees(np.linalg.norm(Xk[0, 3:5])))
        Xg62 = np.asarray(geo(task, jnp.asarray(hpa[-1]), jnp.asarray(hq[-1]), jnp.radians(jnp.array([62.19]))))[0]
        Wt = np.c_[W[:, :3] * np.r_[-1.0, 1.0, -1.0], W[:, 3:] * np.r_[-1.0, 1.0, -1.0]]
        trf = jax.device_get(replay_scan(task, cup, E.EstimatorWeights(), jnp.asarray(hpa), jnp.asarray(hq),
                                         jnp.asarray(Wt), mode="fit", eq_rank=rank))
        pt = np.degrees(paper_tilt(task, run))
        rows.append({"run": name, "paper_final_deg": float(np.degrees(paper_tilt(task, run)[-1])),
                     "energy_final_deg": base["estimated_final_angle_deg"],
                     "twist_share_median": float(np.median(shares)),
                     "torsion_stiffness_median_Nm_per_rad": float(np.median(k_rz)),
                     "twist_component_range": [float(np.min(comp)), float(np.max(comp))],
                     "energy_measured_torsion_final_deg": float(np.degrees(trt.tilt[-1])),
                     "translation_final_deg": th_tr, "statics_final_deg": th_st,
                     "geometric_shear_at_62_mm": float(Xg62[0] * 1e3), "knn_shear_final_mm": float(Xk[-1, 0] * 1e3),
                     "fit_axes_turned_final_deg": float(np.degrees(trf.tilt[-1])),
                     "fit_axes_turned_max_dev_deg": float(np.max(np.abs(np.degrees(trf.tilt[:-1]) - pt[1:]))),
                     "knn_bend_at_rest_deg": bend0})
    G = np.linalg.lstsq(np.c_[X, np.ones(len(X))], Wd, rcond=None)[0]
    print("\n## Diagnosis\n\nWhich channel of information sets the tilt (`docs/replay.md` § \"Against the measured "
          "angles\"; columns: the docstring of `scripts/replay_diagnosis.py`). Regenerate:\n\n"
          "    python scripts/replay_diagnosis.py --axes >> docs/replay_results.md\n")
    print(f"torsion stiffness measured on the calibration (τ_z on X, least squares): {k_t:.4f} N·m/rad; "
          f"shear stiffness f_x/x, f_y/y: {G[0, 0]:.0f}, {G[1, 1]:.0f} N/m")
    print()
    for r in rows:
        print(f"- {r['run']}: the local model's torsion stiffness (median over the run) "
              f"{r['torsion_stiffness_median_Nm_per_rad']:.3g} N·m/rad; the tilt's component along the cup axis "
              f"{r['twist_component_range'][0]:.3f}–{r['twist_component_range'][1]:.3f}")
    print()
    print("| run | paper's logged final (°) | `energy` final (°) | twist share of the QP curvature (median) | "
          "`energy`, measured torsion, final (°) | translation only, final (°) | statics only, final (°) | "
          "shear at 62°: geometry / cup model (mm) | `fit`, axes turned: final / max \\|Δ paper\\| (°) | "
          "cup model's bending at rest (°) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['run']} | {r['paper_final_deg']:.2f} | {r['energy_final_deg']:.2f} | {r['twist_share_median']:.3f} | "
              f"{r['energy_measured_torsion_final_deg']:.2f} | {r['translation_final_deg']:.1f} | "
              f"{r['statics_final_deg']:.1f} | {r['geometric_shear_at_62_mm']:.1f} / {r['knn_shear_final_mm']:.1f} | "
              f"{r['fit_axes_turned_final_deg']:.2f} / {r['fit_axes_turned_max_dev_deg']:.2f} | {r['knn_bend_at_rest_deg']:.1f} |")
    keys = ["paper_final_deg", "energy_final_deg", "twist_share_median", "energy_measured_torsion_final_deg",
            "translation_final_deg", "statics_final_deg", "geometric_shear_at_62_mm", "fit_axes_turned_final_deg",
            "knn_bend_at_rest_deg"]
    print("| **mean ± sd** | " + " | ".join(f"{np.mean([r[k] for r in rows]):.2f} ± {np.std([r[k] for r in rows], ddof=1):.2f}"
                                          for k in keys) + " |")
    if a.axes:
        axes_table(HW, cup, task_for, tilted)
    if a.json:
        a.json.write_text(json.dumps({"torsion_stiffness_Nm_per_rad": k_t, "rows": rows}, indent=1))
    return 0


def load_run(hw, name, task_for):
    """``(task file, task, run, W, hand p, hand q, hand R)`` of the bag ``name`` (SI; W: the
    recorded wrench on the cup at C, C axes)."""
    import jax.numpy as jnp

    from cupjax.core import spatial as sp
    from cupjax.core.task import load_task_file
    from cupjax.experiments.replay import cup_wrench, load_bag_run

    tf = load_task_file(hw / "tasks" / task_for(name))
    run = load_bag_run(hw / "runs" / f"{name}.bag", tf)
    hp, hq = np.asarray(run.hand_p), np.asarray(run.hand_q)
    return tf, tf.task, run, cup_wrench(tf.task, run), hp, hq, np.asarray(sp.quat_to_matrix(jnp.asarray(hq)))


def friction_rows(hw, cup, task_for, runs) -> list[dict]:
    """Per run: the pivot's friction ratio from the recorded wrench (median over the paper's
    tilt 3–15°, max, last step) and the last step's translation channel with a sticking and
    with a sliding pivot (deg; the slide in mm)."""
    import jax
    import jax.numpy as jnp

    from cupjax.core import spatial as sp
    from cupjax.core import system as S
    from cupjax.experiments.replay import paper_tilt, start_offset

    ths = jnp.radians(jnp.arange(-5.0, 90.0, 0.25))
    ss = jnp.arange(-0.005, 0.025, 0.0005)
    TH, SS = (a.ravel() for a in jnp.meshgrid(ths, ss, indexing="ij"))

    def slid(task, th, s):  # the block tilted by th about its pivot edge, the edge moved by s along x
        piv = jnp.array([task.half_sizes[0], 0.0, 0.0])
        R = sp.so3_exp(jnp.stack([0.0, th, 0.0]))
        return sp.Pose(R, piv + R @ (jnp.array([0.0, 0.0, task.half_sizes[2]]) - piv) + jnp.stack([s, 0.0, 0.0]))

    geo = jax.jit(lambda task, p, q: jax.vmap(lambda th, s: S.deformation(task, slid(task, th, s),
                                                                       sp.pose_from_quat(p, q)))(TH, SS))
    rows = []
    for name in runs:
        _, task, run, W, hp, hq, R = load_run(hw, name, task_for)
        F = float(task.mass) * S.GRAVITY * np.r_[0.0, 0.0, 1.0] + np.einsum("nij,nj->ni", R, W[:, :3])
        ratio = np.hypot(F[:, 0], F[:, 1]) / F[:, 2]
        pt = np.degrees(paper_tilt(task, run))
        early = (pt >= 3.0) & (pt <= 15.0)
        hpa = hp + R @ start_offset(task, cup, hp[0], hq[0], W[0])
        Xk = np.asarray(cup.local_fit(jnp.asarray(W[-1]))[1])
        e = np.linalg.norm(np.asarray(geo(task, jnp.asarray(hpa[-1]), jnp.asarray(hq[-1])))[:, :3] - Xk[:3], axis=1)
        i = int(np.argmin(e))
        stick = np.abs(np.asarray(SS)) < 1e-9
        j = int(np.flatnonzero(stick)[np.argmin(e[stick])])
        rows.append({"run": name, "ratio_early_median": float(np.median(ratio[early])), "ratio_max": float(ratio.max()),
                     "ratio_last": float(ratio[-1]), "translation_sticking_deg": float(np.degrees(TH[j])),
                     "translation_sliding_deg": float(np.degrees(TH[i])), "slide_mm": float(SS[i]) * 1e3})
    return rows


def friction_table(hw, cup, task_for, runs) -> None:
    """The table of :func:`friction_rows` (markdown)."""
    print("\n| run | pivot friction ratio \\|F_t\\|/F_n: median at 3–15° / max / last | translation, sticking pivot: "
          "final (°) | translation, pivot sliding along x: final (°) / slide (mm) |")
    print("|---|---|---|---|")
    for r in friction_rows(hw, cup, task_for, runs):
        print(f"| {r['run']} | {r['ratio_early_median']:.2f} / {r['ratio_max']:.2f} / {r['ratio_last']:.2f} | "
              f"{r['translation_sticking_deg']:.1f} | {r['translation_sliding_deg']:.1f} / {r['slide_mm']:.1f} |")


def axes_table(hw, cup, task_for, tilted) -> None:
    """The cup model's reading at rest and late in the tilt under candidate wrench-axis rotations."""
    import jax
    import jax.numpy as jnp

    from cupjax.core import spatial as sp
    from cupjax.core import system as S
    from cupjax.core.task import load_task_file
    from cupjax.experiments.replay import cup_wrench, load_bag_run, paper_tilt

    names = [f"heavy_{i}" for i in range(1, 12)] + [f"normal_contact{i}" for i in range(1, 7)]
    runs = []
    for n in names:
        tf = load_task_file(hw / "tasks" / task_for(n))
        run = load_bag_run(hw / "runs" / f"{n}.bag", tf)
        pap = np.asarray(paper_tilt(tf.task, run))
        f = jax.vmap(lambda p, q, th, task=tf.task: S.deformation(task, tilted(task, th), sp.pose_from_quat(p, q)))
        Xg = np.asarray(f(jnp.asarray(run.hand_p), jnp.asarray(run.hand_q), jnp.asarray(pap)))
        runs.append((n, cup_wrench(tf.task, run), np.degrees(pap), Xg))

    def Rz(deg):
        c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    cands = [("as recorded", np.eye(3))] + [(f"turned {a}° about z", Rz(a)) for a in (22.5, 45, 90, 112.5, 180, 270)]
    cands.append(("turned 180° about y: diag(−1, 1, −1)", np.diag([-1.0, 1.0, -1.0])))
    print("\n| recorded wrench axes | bending at rest, median / max (°) | compression at rest, sd over the metal block (mm) | "
          "late bending − geometry at the paper's tilt, rx / ry (°) | kNN extrapolated (%) |")
    print("|---|---|---|---|---|")
    for lab, M in cands:
        b0, z0, erx, ery, ext = [], [], [], [], []
        for n, W, pap, Xg in runs:
            W2 = np.c_[W[:, :3] @ M.T, W[:, 3:] @ M.T]
            info = cup.local_fit_info(jnp.asarray(W2))
            X = np.asarray(info.X)
            b0.append(np.degrees(np.linalg.norm(X[0, 3:5])))
            if n.startswith("heavy"):
                z0.append(X[0, 2] * 1e3)
            late = pap > 30
            erx.append(np.degrees(np.mean(X[late, 3] - Xg[late, 3])))
            ery.append(np.degrees(np.mean(X[late, 4] - Xg[late, 4])))
            ext.append(np.asarray(info.extrapolated).mean())
        print(f"| {lab} | {np.median(b0):.1f} / {np.max(b0):.1f} | {np.std(z0, ddof=1):.2f} | "
              f"{np.mean(erx):+.1f} / {np.mean(ery):+.1f} | {100 * np.mean(ext):.1f} |")


if __name__ == "__main__":
    raise SystemExit(main())
