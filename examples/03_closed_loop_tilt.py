"""03 — The closed-loop tilt, with a plot.

What: the paper's main experiment on the simulated plant.  The suction cup, pressed on the top
of a wooden cube (76.8 mm, 108 g), tilts it about its bottom edge to the goal angle while the
block stays on the table: every control period (100 ms) the jitted step estimates the block's
pose from the cup's deformation and the wrist wrench, then chooses the next hand pose by the
robust control QP.  The plant (MuJoCo, with a ground-truth cup fitted to the paper's real cup, a
breakable seal and a noisy wrist sensor) is reached only through the hardware protocols, by the same host loop
that drives the robot (``cupjax.hw.loop.run_loop``, on a simulated clock).

Why: this is ``cupjax tilt`` as a library call, :func:`cupjax.run_tilt`, with a plant error the
controller is not told (the table 2 mm higher than nominal).  The estimator's geometry is then
wrong; the online height observer estimates the table height (and the contact offset) from the
wrenches while the block tilts, and the feedback keeps the final angle within 1°.  On this
plant the observer's table estimate is not the table's error: it also absorbs the cup model's
own error, which on the fitted cup is of the same size (docs/plant.md §3c); on the analytic
plant (``TiltConfig(plant_cup="analytic", stiffness_from="wrench")``) it moves toward the 2 mm.

What to look at: the final angle (plant truth) beside the estimate, the largest estimation
error, the seal, the observer's table height, and the PNG — tilt true / estimated / planned per step, the estimation and
execution errors, the table's normal force and the cup wrench per axis (true vs planned).

Run: ``python examples/03_closed_loop_tilt.py [OUT_DIR]`` (default ``examples/out``).
"""

import sys
from pathlib import Path

import cupjax
from cupjax.experiments.tilt import plot_tilt

cupjax.configure()
out_dir = Path(sys.argv[1] if len(sys.argv) > 1 else "examples/out")

cfg = cupjax.TiltConfig(goal_deg=30.0, table_offset_mm=2.0)  # 30 steps of 1°, the table 2 mm high
result = cupjax.run_tilt(cfg)
s = result.summary()
png = plot_tilt(result, out_dir / "03_tilt.png")

print(f"{cfg.block} block, goal {cfg.goal_deg:.0f}°, table {cfg.table_offset_mm:+.1f} mm off (unknown to the controller)")
print(f"final angle (plant truth): {s['final_angle_deg']:.2f} deg; estimated {s['estimated_final_angle_deg']:.2f} deg")
print(f"max |estimation error|: {s['max_abs_estimation_error_deg']:.2f} deg; seal lost: {s['seal_lost']}; "
      f"QP failures: {s['qp_failures']}")
print(f"height observer: table {s['height_estimate_mm'][0]:+.2f} mm (true {cfg.table_offset_mm:+.2f} mm)")
print(f"step time median {s['step_ms_median']:.2f} ms; {s['steps']} steps; plot: {png}")
