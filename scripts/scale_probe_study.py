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
mean``), a secant match along the axis over a grid of ŝ: the library's own probe and
identification (``cupjax.experiments.probe``, ``cupjax.core.cup_scale.identify_scale``).  Done twice: with the law's suction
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


def probe(scale: float, depth: float, seed: int):
    """Run the library's probe (``cupjax.experiments.probe.probe_cup_scale``) on the default
    plant with the cup ×``scale``: ``(ProbeResult, max true tilt (rad), nominal cup model)``."""
    from cupjax.experiments.config import TiltConfig, make_controller, make_scenario
    from cupjax.experiments.probe import probe_cup_scale
    from cupjax.sim.plant import MujocoPlant

    cfg = TiltConfig(stiffness_scale=scale, seed=seed)
    sc = make_scenario(cfg)
    params = make_controller(cfg, sc)
    plant = MujocoPlant(sc)
    tilt = [0.0]

    def wait():
        plant.advance(sc.control_dt)
        tilt[0] = max(tilt[0], abs(float(plant.truth().tilt)))  # evaluation only

    return probe_cup_scale(plant.robot, plant.ft, params.task, params.cup, depth, wait), tilt[0], params.cup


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
    import jax

    from cupjax.core import cup_scale as CS
    from cupjax.sim import cup_fitted

    grid = (0.6, 1.6, 101)
    pulls = np.linspace(0.0, 30.0, 31)
    V = float(cup_fitted.VACUUM_FORCE)
    identify = jax.jit(CS.identify_scale, static_argnames="grid")
    print(f"| cup scale | probe W_z (N) | probe X_z (mm) | max true tilt (°) | ŝ, V = {V:g} N given | "
          "ŝ, V found jointly: V̂ (N) / ŝ | axial residual per step, given / joint (µm) |")
    print("|---|---|---|---|---|---|---|")
    for s in a.scales:
        res, tilt, cup = probe(s, a.depth_mm * 1e-3, a.seed)
        X, W = res.X, res.W
        s_known, r_known = identify(cup, X, W, V, grid=grid)
        joint = [(float(r), v, float(sh)) for v in pulls for sh, r in [identify(cup, X, W, v, grid=grid)]]
        r_joint, v_joint, s_joint = min(joint)
        print(f"| ×{s:g} | {W[:, 2].min():.2f} … {W[:, 2].max():.2f} | {1e3 * X[:, 2].min():.2f} … "
              f"{1e3 * X[:, 2].max():.2f} | {np.degrees(tilt):.3f} | {float(s_known):.3f} | {v_joint:.0f} / {s_joint:.3f} | "
              f"{1e6 * float(r_known):.1f} / {1e6 * r_joint:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
