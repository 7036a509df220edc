"""Figures and numbers for ``docs/plant.md``.

    python scripts/plant_figures.py [--json]

Both on the analytic cup law (``cup_truth``; the fitted law's own figures: ``cupjax plant-cup
eval`` and docs/plant.md §3b).

1. the analytic ground-truth cup law against the paper's real cup data (``cup_calibration.json``,
   read through ``read_paper_json`` in the project's convention): the true law
   is evaluated at the real deformations and compared with the real wrenches
   → ``docs/figures/plant_cup_vs_real.png``;
2. the open-loop 60° pivot tilt on both engines (C vs MJX), and an MJX ``vmap`` over
   table offsets → ``docs/figures/plant_engines.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np

import cupjax
from cupjax.config import low_latency_cpu
from cupjax.io.datasets import read_paper_json
from cupjax.paths import paper_hardware
from cupjax.sim import cup_truth as ct
from cupjax.sim import mjx_plant as M
from cupjax.sim.plant import MujocoPlant
from cupjax.sim.scene import Scenario, pivot_tilt_commands

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend choice)

low_latency_cpu()  # before the first computation (importing cupjax starts no backend)
cupjax.configure()  # float64

REPO = Path(__file__).resolve().parents[1]
PAPER = paper_hardware("calibration", "cup_calibration.json")
FIG = REPO / "docs" / "figures"


def cup_vs_real(out: dict) -> None:

    if not PAPER.exists():
        out["cup_vs_real"] = "paper data absent"
        return
    ds = read_paper_json(PAPER)
    X, W = np.asarray(ds.X), np.asarray(ds.W)
    P = Scenario.wood(cup=ct.CupTruthParams()).true_cup()
    Wt = np.asarray(jax.jit(jax.vmap(lambda x: ct.tip_wrench(P, x)))(jnp.asarray(X)))
    phi = np.degrees(np.linalg.norm(X[:, 3:5], axis=1))
    tq, tqt = np.linalg.norm(W[:, 3:5], axis=1), np.linalg.norm(Wt[:, 3:5], axis=1)
    rms = lambda a: float(np.sqrt(np.mean(a * a)))  # noqa: E731
    out["cup_vs_real"] = {
        "n": int(X.shape[0]),
        "rms_real_N_Nm": [rms(W[:, i]) for i in range(6)],
        "rms_truth_minus_real_N_Nm": [rms(Wt[:, i] - W[:, i]) for i in range(6)],
        "corr_truth_real": [float(np.corrcoef(Wt[:, i], W[:, i])[0, 1]) for i in range(6)],
        "rms_bending_torque_magnitude_real_truth": [rms(tq), rms(tqt)],
    }
    fig, ax = plt.subplots(1, 4, figsize=(16, 3.8))
    for a, i, lab in ((ax[0], 2, "z"), (ax[1], 0, "x"), (ax[2], 1, "y")):
        a.scatter(X[:, i] * 1e3, W[:, i], s=3, alpha=0.4, label="real cup (paper)")
        a.scatter(X[:, i] * 1e3, Wt[:, i], s=3, alpha=0.4, label="ground-truth law at the same X")
        a.set_xlabel(f"p_{lab} (mm)")
        a.set_ylabel(f"f_{lab} (N)")
    z = np.linspace(-24, -4, 100) * 1e-3
    Wz = np.asarray(jax.vmap(lambda zz: ct.tip_wrench(P, jnp.array([0, 0, zz, 0, 0, 0.0])))(jnp.asarray(z)))
    ax[0].plot(z * 1e3, Wz[:, 2], "k", lw=1, label="law, pure compression")
    ax[0].legend(fontsize=7)
    ax[3].scatter(phi, tq, s=3, alpha=0.4)
    ax[3].scatter(phi, tqt, s=3, alpha=0.4)
    a = np.radians(np.linspace(0, 60, 100))
    X0 = ct.rest_deformation(P)
    tb = np.asarray(jax.vmap(lambda t: ct.tip_wrench(P, X0.at[4].set(t)))(jnp.asarray(a)))
    ax[3].plot(np.degrees(a), np.abs(tb[:, 4]), "k", lw=1, label="law, pure bending at rest compression")
    ax[3].set_xlabel("bending |(θx, θy)| (deg)")
    ax[3].set_ylabel("|(τx, τy)| (N·m)")
    ax[3].legend(fontsize=7)
    fig.suptitle("Ground-truth cup law vs the paper's real cup (cup_calibration.json, 1357 samples)")
    fig.tight_layout()
    fig.savefig(FIG / "plant_cup_vs_real.png", dpi=110)


def engines(out: dict) -> None:
    sc = Scenario.wood(cup=ct.CupTruthParams())
    Pc, Qc = pivot_tilt_commands(sc, np.radians(60), 60)
    t0 = time.perf_counter()
    plant = MujocoPlant(sc)
    c = []
    for p, q in zip(Pc, Qc):
        plant.robot.command(p, q)
        plant.advance(sc.control_dt)
        c.append(plant.truth().tilt)
    t_c = time.perf_counter() - t0
    c = np.degrees(np.array(c))
    model = M.make_mjx_model(sc)
    roll = jax.jit(M.mjx_rollout)
    sa = M.scenario_arrays(sc)
    cmd = M.commands_from_poses(Pc, Qc)
    jax.block_until_ready(roll(model, sa, cmd))
    t0 = time.perf_counter()
    traj = jax.block_until_ready(roll(model, sa, cmd))
    t_m = time.perf_counter() - t0
    m = np.degrees(np.asarray(traj.tilt))
    offs = jnp.array([-0.002, -0.001, 0.0, 0.001, 0.002])
    import dataclasses

    sweep = jax.jit(jax.vmap(lambda o: M.mjx_rollout(model, dataclasses.replace(sa, table_offset=o), cmd).tilt))
    jax.block_until_ready(sweep(offs))
    t0 = time.perf_counter()
    tilts = np.degrees(np.asarray(jax.block_until_ready(sweep(offs))))
    t_v = time.perf_counter() - t0
    final = lambda o: M.mjx_rollout(model, dataclasses.replace(sa, table_offset=o), cmd).tilt[-1]  # noqa: E731
    t0 = time.perf_counter()
    _, dtilt = jax.jit(lambda o: jax.jvp(final, (o,), (jnp.ones(()),)))(jnp.asarray(0.0))
    t_jvp = time.perf_counter() - t0
    h = 2e-4
    fd = (roll(model, dataclasses.replace(sa, table_offset=jnp.asarray(h)), cmd).tilt[-1]
          - roll(model, dataclasses.replace(sa, table_offset=jnp.asarray(-h)), cmd).tilt[-1]) / (2 * h)
    out["derivative"] = {"d_final_tilt_d_table_offset_jvp_rad_per_m": float(dtilt),
                         "central_fd_h_0.2mm_rad_per_m": float(fd),
                         "rel_diff": float(abs(dtilt - fd) / abs(fd)), "jvp_wall_s_incl_compile": round(t_jvp, 1)}
    out["engines"] = {
        "final_tilt_C_deg": float(c[-1]), "final_tilt_MJX_deg": float(m[-1]),
        "max_abs_diff_deg": float(np.max(np.abs(c - m))),
        "wall_C_s (incl. build+settle)": round(t_c, 2), "wall_MJX_s (after compile)": round(t_m, 3),
        "sim_s": 60 * sc.control_dt,
        "vmap_offsets_mm": [float(o) * 1e3 for o in offs], "vmap_final_tilt_deg": tilts[:, -1].tolist(),
        "vmap_wall_s": round(t_v, 3), "warnings": plant.warnings(),
    }
    fig, ax = plt.subplots(1, 3, figsize=(14, 3.8))
    k = np.arange(1, 61)
    ax[0].plot(k, c, label="MuJoCo C")
    ax[0].plot(k, m, "--", label="MJX")
    ax[0].set_xlabel("control step")
    ax[0].set_ylabel("block tilt (deg)")
    ax[0].legend()
    ax[1].semilogy(k, np.abs(c - m) + 1e-16)
    ax[1].set_xlabel("control step")
    ax[1].set_ylabel("|C − MJX| (deg)")
    for i, o in enumerate(offs):
        ax[2].plot(k, tilts[i], label=f"table {1e3 * float(o):+.0f} mm")
    ax[2].set_xlabel("control step")
    ax[2].set_ylabel("tilt (deg), open loop")
    ax[2].legend(fontsize=7)
    fig.suptitle("Open-loop pivot tilt (kinematic rule), wooden cube: both engines; MJX vmap over table offsets")
    fig.tight_layout()
    fig.savefig(FIG / "plant_engines.png", dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    FIG.mkdir(parents=True, exist_ok=True)
    out: dict = {}
    cup_vs_real(out)
    engines(out)
    print(json.dumps(out, indent=1) if args.json else out)


if __name__ == "__main__":
    main()
