"""Can an axial probe identify the cup's elastic scale online? (docs/plant.md §3c, "A stiffer cup")

The plant's cup law is ``E(X) = V X_z + s E_el(X)`` (``cupjax.sim.cup_fitted``): a suction pull V
and an elastic energy that a scenario scales by s (``--stiffness-scale``), which the controller
does not know.  Its cup model was learned on the nominal cup (s = 1), so on a cup of scale s the
wrench W reads as the deformation ``X₀(W_eff)``, ``W_eff = V e_z + (W − V e_z)/s``.

This study presses and releases the cup along its axis on the C plant before any tilt, the
block at rest on the table (hand offsets ``0, +d, 0, −d, 0, +2d, 0, −2d, 0`` along the cup
axis, each held one control period), reads the wrist sensor and the robot's pose (the
controller's inputs, nothing of the plant's truth), and finds the scale ŝ whose ``X₀(W_eff)``
changes as the geometry says the deformation changed (the block still: ``ΔX = X(g_o, g_h) −
mean``), a secant match along the axis over a grid of ŝ.  Done twice: with the law's suction
pull V given (``cup_fitted.VACUUM_FORCE``: the plant's value, so this row is what the probe
could do if V were known), and with V found jointly over a grid.  The true tilt is printed as
the check that the block stayed at rest.

    python scripts/scale_probe_study.py [--scales 0.8 1.0 1.2] [--depth-mm 1.5]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from cupjax.config import configure

PROFILE = (0, 1, 0, -1, 0, 2, 0, -2, 0)  # hand offsets along the cup axis, in units of --depth-mm (+: towards the block)


def secant_scale(predict, X, W, V, scales):
    """``(ŝ, cost)``: the scale of ``scales`` whose centred axial deformations
    ``X₀(V e_z + (W − V e_z)/ŝ)`` best match the centred measured ones ``X`` (n, 6).

    ``predict``: W (m, 6) → X₀ (m, 6), the nominal cup model; ``W`` (n, 6) the probe's wrenches
    (N, N·m; C axes); ``V`` the suction pull (N).  ``cost`` (len(scales),): the sum of squared
    axial residuals (m²)."""
    X, W, scales = np.asarray(X, float), np.asarray(W, float), np.asarray(scales, float)
    ez = np.zeros(6)
    ez[2] = V
    q = (ez + (W[None] - ez) / scales[:, None, None]).reshape(-1, 6)
    Xp = np.asarray(predict(q)).reshape(len(scales), len(W), 6)
    d = (Xp[..., 2] - Xp[..., 2].mean(1, keepdims=True)) - (X[:, 2] - X[:, 2].mean())
    cost = (d * d).sum(1)
    return float(scales[int(np.argmin(cost))]), cost


def probe(scale: float, depth: float, seed: int):
    """Run the probe on the default plant with the cup ×``scale``: ``(X (n, 6), W (n, 6),
    max true tilt (rad), predict)``."""
    import jax
    import jax.numpy as jnp

    from cupjax.core import spatial as sp
    from cupjax.core import system as S
    from cupjax.experiments.config import TiltConfig, make_controller, make_scenario
    from cupjax.sim.plant import MujocoPlant

    cfg = TiltConfig(stiffness_scale=scale, seed=seed)
    sc = make_scenario(cfg)
    params = make_controller(cfg, sc)
    task = params.task
    plant = MujocoPlant(sc)
    g_o = task.initial_object_pose()  # the block at rest: what the controller assumes before the tilt
    r0 = plant.robot.read()
    axis = np.asarray(spatial_axis(r0.pose_q))
    X, W, tilt = [], [], 0.0
    for off in PROFILE:
        plant.robot.command(np.asarray(r0.pose_p) + axis * depth * off, np.asarray(r0.pose_q))
        plant.advance(sc.control_dt)
        r, w = plant.robot.read(), plant.ft.read()
        g_h = sp.pose_from_quat(jnp.asarray(r.pose_p), jnp.asarray(r.pose_q))
        X.append(np.asarray(S.deformation(task, g_o, g_h)))
        W.append(np.asarray(S.flange_to_cup_wrench(task, jnp.asarray(w.wrench))))
        tilt = max(tilt, abs(float(plant.truth().tilt)))  # evaluation only
    predict = jax.jit(lambda q: params.cup.local_fit(q)[1])
    return np.array(X), np.array(W), tilt, predict


def spatial_axis(q):
    """The cup axis (the flange's z axis) in the world for the w-first quaternion ``q``."""
    from cupjax.core import spatial as sp

    return np.asarray(sp.quat_to_matrix(np.asarray(q, float)))[:, 2]


def main(argv=None) -> int:
    configure()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scales", type=float, nargs="+", default=[0.8, 1.0, 1.2],
                    help="the plant cup's elastic scales to probe (ratio, > 0)")
    ap.add_argument("--depth-mm", type=float, default=1.5, help="the probe's step along the cup axis (mm, > 0)")
    ap.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    a = ap.parse_args(argv)
    if not a.depth_mm > 0:
        ap.error(f"--depth-mm must be > 0 mm, got {a.depth_mm}")
    bad = [s for s in a.scales if not s > 0]
    if bad:
        ap.error(f"--scales must be > 0 (ratio), got {bad[0]}")
    from cupjax.sim import cup_fitted

    scales = np.linspace(0.6, 1.6, 101)
    pulls = np.linspace(0.0, 30.0, 31)
    V = float(cup_fitted.VACUUM_FORCE)
    print(f"| cup scale | probe W_z (N) | probe X_z (mm) | max true tilt (°) | ŝ, V = {V:g} N given | "
          "ŝ, V found jointly: V̂ (N) / ŝ | axial residual, given / joint (mm², sum) |")
    print("|---|---|---|---|---|---|---|")
    for s in a.scales:
        X, W, tilt, predict = probe(s, a.depth_mm * 1e-3, a.seed)
        s_known, c_known = secant_scale(predict, X, W, V, scales)
        joint = [(float(np.min(c)), v, sh) for v in pulls for sh, c in [secant_scale(predict, X, W, v, scales)]]
        c_joint, v_joint, s_joint = min(joint)
        print(f"| ×{s:g} | {W[:, 2].min():.2f} … {W[:, 2].max():.2f} | {1e3 * X[:, 2].min():.2f} … "
              f"{1e3 * X[:, 2].max():.2f} | {np.degrees(tilt):.3f} | {s_known:.3f} | {v_joint:.0f} / {s_joint:.3f} | "
              f"{1e6 * float(np.min(c_known)):.3f} / {1e6 * c_joint:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
